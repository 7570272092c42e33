//! Quick look at the baselines: `cargo run --release -p robocluster-shared --example calibrate`.
use robocluster_shared::mission::{run_local_mission, run_mission, Market};
use robocluster_shared::settings::{Settings, TaskSet};

fn main() {
    let n: u64 = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(200);
    for set in [TaskSet::Set1, TaskSet::Set2, TaskSet::Set3] {
        for (name, battery) in [("market", 325.0), ("local", 325.0), ("local", 3250.0)] {
            let mut s = Settings { battery_wh: battery, ..Settings::paper(set) };
            let env = |k: &str, d: f64| std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d);
            s.speed_cruise_kmh = env("CRUISE", s.speed_cruise_kmh);
            s.speed_exploration_kmh = env("EXPL", s.speed_exploration_kmh);
            s.speed_rescue_kmh = env("RESC", s.speed_rescue_kmh);
            let (mut fail, mut it, mut tasks, mut cpu, mut fb) = (0, 0.0, [0.0; 5], 0.0, 0.0);
            let (mut canc, mut disq, mut timeouts) = (0.0, 0.0, 0);
            for seed in 0..n {
                let m = if name == "market" { run_mission(&s, seed, &mut Market::default()) } else { run_local_mission(&s, seed) }.unwrap();
                if !m.success() { fail += 1; }
                if m.outcome.map(|o| o.name()) == Some("timeout") { timeouts += 1; }
                it += m.iterations as f64;
                for k in 0..5 { tasks[k] += m.tasks_executed[k] as f64; }
                cpu += m.mean_cpu_load();
                fb += m.final_battery_wh[1];
                canc += m.tasks_cancelled as f64;
                disq += m.tasks_disqualified as f64;
            }
            let nf = n as f64;
            println!("set {} {name:6} {battery:6}: fail {:5.1}% (timeouts {timeouts}) iters {:6.1} tasks {:?} cpu {:.2} final-mean {:.1} Wh cancelled {:.1} disq {:.1}",
                set.number(), 100.0 * fail as f64 / nf, it / nf, tasks.map(|t| (t / nf * 10.0).round() / 10.0), cpu / nf, fb / nf, canc / nf, disq / nf);
        }
    }
}
