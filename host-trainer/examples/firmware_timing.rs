//! A cross-check of the `inference` bench that a noisy shared machine cannot blur: the
//! reference BDQ's forward pass timed in 60 rounds of many calls each, every variant in
//! every round, and the minimum and the median of the rounds printed (criterion reports a
//! mean, which a neighbour's load moves by 50 % here).
//!
//! Variants: the firmware with the default export (16x8 heads), the firmware with int8 heads
//! (`Scheme::INT8`), and burn f32 (`BranchingQNet::q_values`), all on the same network and
//! the states of 8 real missions, as in `benches/inference.rs`.
//!
//! ```sh
//! RUSTFLAGS="-C target-cpu=native" cargo run --release -p robocluster-trainer --example firmware_timing
//! ```

use std::hint::black_box;
use std::time::Instant;

use burn::tensor::Device;
use robocluster_firmware::{Model, Scratch};
use robocluster_shared::action::SUB_ACTIONS;
use robocluster_shared::observation::STATE_LEN;
use robocluster_shared::settings::{Settings, TaskSet};
use robocluster_trainer::export::{calibration_states, quantize_net, Scheme};
use robocluster_trainer::rl::net::BranchingNetConfig;

const ROUNDS: usize = 60;

fn main() -> anyhow::Result<()> {
    let device = Device::flex();
    let settings = Settings::paper(TaskSet::Set1).validate()?;
    let config = BranchingNetConfig::new(STATE_LEN, SUB_ACTIONS.to_vec());
    let net = config.init(7, &device)?;
    let states = calibration_states(&net, &settings, 8, 11)?;
    let mut models = Vec::new();
    for (name, scheme) in [
        ("firmware, 16x8 heads (default)", Scheme::default()),
        ("firmware, int8 heads", Scheme::INT8),
    ] {
        let mut m = Box::new(Model::new());
        m.load_into(&quantize_net(&net, &states, &scheme)?.encode()?)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        models.push((name, m));
    }
    println!(
        "VNNI kernel: {}; {} states; {ROUNDS} rounds",
        robocluster_firmware::model::VNNI_KERNEL,
        states.len()
    );
    let mut scratch = Scratch::new();
    let mut rounds: Vec<Vec<f64>> = vec![Vec::new(); models.len() + 1];
    for _ in 0..ROUNDS {
        for ((_, m), r) in models.iter().zip(rounds.iter_mut()) {
            let t = Instant::now();
            let mut acc = 0i64;
            for k in 0..2000 {
                let d = m.forward(black_box(&states[k % states.len()]), &mut scratch);
                acc += i64::from(d.map_err(|e| anyhow::anyhow!("{e}"))?.value());
            }
            black_box(acc);
            r.push(t.elapsed().as_secs_f64() / 2000.0 * 1e6);
        }
        let t = Instant::now();
        for k in 0..200 {
            black_box(net.q_values(black_box(&states[k % states.len()]), 1));
        }
        if let Some(r) = rounds.last_mut() {
            r.push(t.elapsed().as_secs_f64() / 200.0 * 1e6);
        }
    }
    let names = models
        .iter()
        .map(|(n, _)| *n)
        .chain(["burn f32 (flex)"])
        .collect::<Vec<_>>();
    let mut medians = Vec::new();
    for (name, r) in names.iter().zip(rounds.iter_mut()) {
        r.sort_by(f64::total_cmp);
        let (min, median) = (r[0], r[r.len() / 2]);
        medians.push(median);
        println!("{name}: min {min:.2} us, median {median:.2} us per forward pass");
    }
    if let [a, b, burn] = medians[..] {
        println!(
            "burn / firmware (medians): {:.1}x with 16x8 heads, {:.1}x with int8 heads",
            burn / a,
            burn / b
        );
    }
    Ok(())
}
