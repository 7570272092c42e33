//! Issue 23: the cost of a growing fleet. For fleets of 5 to 256 USVs (those the build's
//! capacity allows), Market missions of task set 1 at 325 Wh per USV, mission `i` seeded
//! with `derive_seed(1, i)` like `robocluster evaluate`:
//!
//! - missions per second on one core (sequential) and on a rayon pool of `--threads`
//!   threads (default 2), min and median over `--batches` batches (default 5);
//! - microseconds per simulated iteration (one core, median batch), the figure the growth
//!   is fitted on (missions get longer or shorter with the fleet, iterations do not);
//! - the mean iterations and the failure rate over the missions run;
//! - the memory of one mission: `size_of::<Mission>()` (no heap: every buffer is a
//!   `heapless` vector sized by the build's `MAX_USVS`), and of the auction's `Book`.
//!
//! `--memory-only` prints the sizes and stops. At the end, the exponent `b` of `time per iteration = a * usvs^b`, least squares on
//! log-log over the fleets of 20 USVs and more.
//!
//! ```text
//! cargo run --release -p robocluster-shared --features fleet-256 --example fleet_scaling
//! ROBOCLUSTER_MAX_USVS=80 cargo run --release -p robocluster-shared --example fleet_scaling
//! ```
//! `docs/PERFORMANCE.md` ("Fleet size") has the figures.
use std::time::Instant;

use rayon::prelude::*;
use robocluster_shared::auction::Book;
use robocluster_shared::mission::{run_mission, Market, Metrics, Mission, Outcome};
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::{Settings, TaskSet, ValidSettings, MAX_USVS, MAX_USVS_SOURCE};

const FLEETS: [usize; 7] = [5, 10, 20, 40, 80, 160, 256];

fn mission(settings: &ValidSettings, i: u64) -> Metrics {
    run_mission(settings, derive_seed(1, i), &mut Market::default())
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn arg(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse().expect("a whole number"))
        .unwrap_or(default)
}

/// One fleet's figures: (missions/s one core min, median; all threads min, median;
/// us/iteration; mean iterations; failure rate).
fn measure(usvs: usize, batches: usize, pool: &rayon::ThreadPool) -> [f64; 7] {
    let settings = Settings {
        usvs,
        ..Settings::paper(TaskSet::Set1)
    }
    .validate()
    .expect("a fleet within the build's capacity");
    // About the same work per batch at every size.
    let n = (4000 / usvs).clamp(16, 400) as u64;
    let (mut one, mut all, mut per_iter) = (Vec::new(), Vec::new(), Vec::new());
    let (mut iters, mut failed, mut count) = (0u64, 0u64, 0u64);
    for b in 0..batches as u64 {
        let base = b * n;
        let t = Instant::now();
        let mut batch_iters = 0u64;
        for i in base..base + n {
            let m = mission(&settings, i);
            batch_iters += u64::from(m.iterations);
            failed += u64::from(m.outcome != Some(Outcome::Success));
            count += 1;
        }
        let s = t.elapsed().as_secs_f64();
        one.push(n as f64 / s);
        per_iter.push(s * 1e6 / batch_iters as f64);
        iters += batch_iters;
        let t = Instant::now();
        let k: u32 = pool.install(|| {
            (base..base + n)
                .into_par_iter()
                .map(|i| {
                    std::hint::black_box(mission(&settings, i))
                        .iterations
                        .min(1)
                })
                .sum()
        });
        assert_eq!(u64::from(k), n);
        all.push(n as f64 / t.elapsed().as_secs_f64());
    }
    let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    [
        min(&one),
        median(&mut one),
        min(&all),
        median(&mut all),
        median(&mut per_iter),
        iters as f64 / count as f64,
        failed as f64 / count as f64,
    ]
}

fn main() {
    let batches = arg("--batches", 5).max(1);
    let threads = arg("--threads", 2).max(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a thread pool");
    println!(
        "MAX_USVS = {MAX_USVS} ({MAX_USVS_SOURCE}); size_of Mission = {} B, Book = {} B",
        core::mem::size_of::<Mission>(),
        core::mem::size_of::<Book>()
    );
    if std::env::args().any(|a| a == "--memory-only") {
        return;
    }
    println!(
        "| USVs | missions/s, 1 core (min / median) | missions/s, {threads} threads (min / median) \
         | us per iteration | mean iterations | failure rate |"
    );
    println!("|---:|---:|---:|---:|---:|---:|");
    let mut fit = Vec::new();
    for usvs in FLEETS.into_iter().filter(|&u| u <= MAX_USVS) {
        let [m1, d1, ma, da, us, it, f] = measure(usvs, batches, &pool);
        println!(
            "| {usvs} | {m1:.0} / {d1:.0} | {ma:.0} / {da:.0} | {us:.2} | {it:.1} | {:.1} % |",
            100.0 * f
        );
        if usvs >= 20 {
            fit.push(((usvs as f64).ln(), us.ln()));
        }
    }
    if fit.len() >= 2 {
        let n = fit.len() as f64;
        let (sx, sy) = fit
            .iter()
            .fold((0.0, 0.0), |(a, b), &(x, y)| (a + x, b + y));
        let (mx, my) = (sx / n, sy / n);
        let sxy: f64 = fit.iter().map(|&(x, y)| (x - mx) * (y - my)).sum();
        let sxx: f64 = fit.iter().map(|&(x, _)| (x - mx) * (x - mx)).sum();
        let b = sxy / sxx;
        println!(
            "fit over >= 20 USVs: us per iteration = {:.4} * usvs^{b:.2}",
            (my - b * mx).exp()
        );
    }
}
