//! Why Market fails (docs/model.md, section 3): the "balls into bins" maximum.
//!
//! Only a moving task's server moves (issue 14, point 7), and the server is whichever USV drew
//! the task, so the USV that happens to serve the most moving tasks drains first. For each
//! task set this runs Market missions (raw mission seeds `0..N`; `evaluate` derives its own
//! from `--seed`) and prints, per count of moving tasks served by
//! the busiest server, how many missions ended there and how many of them failed.
//!
//! `cargo run --release -p robocluster-shared --example market_bins -- [MISSIONS]`

use std::collections::BTreeMap;

use robocluster_shared::action::Action;
use robocluster_shared::auction::{run_auction, TaskStatus};
use robocluster_shared::mission::{Mission, Mode};
use robocluster_shared::settings::{Settings, TaskSet, MAX_USVS};

fn main() {
    let missions: u64 = match std::env::args().nth(1).map(|a| a.parse()) {
        None => 1000,
        Some(Ok(n)) => n,
        Some(Err(e)) => {
            eprintln!("MISSIONS must be a count: {e}");
            std::process::exit(2);
        }
    };
    for set in [TaskSet::Set1, TaskSet::Set2, TaskSet::Set3] {
        let settings = Settings::paper(set).validate().expect("paper settings");
        // busiest server's moving tasks -> (missions, failed)
        let mut by_max = BTreeMap::<usize, (u32, u32)>::new();
        let (mut moving, mut energy) = (0usize, 0.0);
        for seed in 0..missions {
            let mut m = Mission::new(&settings, seed, Mode::Distributed);
            let mut served = [0usize; MAX_USVS];
            while !m.is_done() {
                let book = m.open_auction().clone();
                let alloc = run_auction(&book, &Action::KEEP_ALL);
                for (req, out) in book.tasks.iter().zip(alloc.tasks.iter()) {
                    if out.status == TaskStatus::Staffed && req.kind.moves() {
                        served[req.server as usize] += 1;
                    }
                }
                m.close_auction(&Action::KEEP_ALL);
            }
            moving += served.iter().sum::<usize>();
            energy += m.metrics().energy_used_wh;
            let e = by_max
                .entry(served.iter().copied().max().unwrap_or(0))
                .or_default();
            e.0 += 1;
            e.1 += u32::from(!m.metrics().success());
        }
        let n = missions.max(1) as f64;
        println!(
            "set {}: {:.1} moving tasks and {:.0} Wh per mission; busiest server's moving tasks: missions (failed)",
            u8::from(set),
            moving as f64 / n,
            energy / n
        );
        for (k, (count, failed)) in by_max {
            println!("  {k:2}: {count:4} ({failed})");
        }
    }
}
