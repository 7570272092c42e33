//! Failure rate of a few fixed actions: `cargo run --release -p robocluster-shared --example static_actions -- SET N L0 L1 ... L6`.
use robocluster_shared::action::Action;
use robocluster_shared::mission::{run_mission, Market};
use robocluster_shared::settings::{Settings, TaskSet};

fn main() {
    let a: Vec<u64> = std::env::args().skip(1).map(|x| x.parse().unwrap()).collect();
    let set = TaskSet::from_number(a[0] as u8).unwrap();
    let n = a[1];
    let levels: [u8; 7] = core::array::from_fn(|i| a[2 + i] as u8);
    let mut p = Market { action: Action::new(levels).unwrap() };
    let s = Settings::paper(set);
    let (mut fail, mut it) = (0, 0.0);
    for seed in 0..n {
        let m = run_mission(&s, seed, &mut p).unwrap();
        fail += !m.success() as u32;
        it += m.iterations as f64;
    }
    println!("{levels:?}: fail {:.1}% iters {:.1}", 100.0 * fail as f64 / n as f64, it / n as f64);
}
