//! Simulator speed: whole missions of the paper's setting (Table IV) on task set 1 with the
//! static Market policy (every task kept, no battery threshold), mission `i` seeded with
//! `derive_seed(1, i)` like `robocluster evaluate`.
//!
//! - `simulator/market_set1_mission`: one mission, one thread (throughput in missions/s);
//! - `simulator/market_set1_64_missions_rayon`: 64 missions spread over every core with rayon
//!   (throughput in missions/s over all cores; `RAYON_NUM_THREADS` limits the pool).
//!
//! `cargo bench -p robocluster-shared --bench simulator`; `docs/PERFORMANCE.md` has the
//! figures.
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use rayon::prelude::*;
use robocluster_shared::mission::{run_mission, Market};
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::{Settings, TaskSet, ValidSettings};

fn mission(settings: &ValidSettings, i: u64) -> u32 {
    let m = run_mission(settings, derive_seed(1, i), &mut Market::default());
    std::hint::black_box(&m);
    1
}

fn simulator(c: &mut Criterion) {
    let settings = Settings::paper(TaskSet::Set1)
        .validate()
        .expect("the paper's settings");
    let mut g = c.benchmark_group("simulator");
    g.throughput(Throughput::Elements(1));
    let mut i = 0u64;
    g.bench_function("market_set1_mission", |b| {
        b.iter(|| {
            i += 1;
            mission(&settings, i)
        })
    });
    const N: u64 = 64;
    g.throughput(Throughput::Elements(N));
    let mut base = 0u64;
    g.bench_function(format!("market_set1_{N}_missions_rayon"), |b| {
        b.iter(|| {
            base += N;
            (base..base + N)
                .into_par_iter()
                .map(|i| mission(&settings, i))
                .sum::<u32>()
        })
    });
    g.finish();
    println!("rayon threads: {}", rayon::current_num_threads());
}

criterion_group!(benches, simulator);
criterion_main!(benches);
