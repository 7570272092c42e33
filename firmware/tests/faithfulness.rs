//! Faithfulness of the quantization: a float BDQ (eq. 13, plain f32 loops) against its int8
//! export, calibrated on 512 states and evaluated on 2 000 others.
//!
//! The network is random (He-initialised), so more of its decisions are near ties than a
//! trained network's. Measured on x86-64, and the same digits on aarch64 under qemu (the
//! network and the states from shared's `rng::Rng`): per-branch argmax agreement 98.99 %
//! (13 858 of 14 000), all seven branches agreeing on 93.00 % of the states, and the
//! Q-value lost by a disagreeing choice is 0.003 % of the branch's Q spread (mean regret /
//! mean spread); the largest Q error is 0.24 for a mean spread of 2.05. With 16x8 heads:
//! 98.98 % (13 857), 93.00 %, 0.003 %. The assertions keep a margin under these figures.
//!
//! On random networks the 16x8 heads' gain in agreement is small and not systematic: over
//! the eight networks of seeds 0xf10a7 to 0xf10ae (this test's and the next seven, release
//! build), the per-branch agreement was higher with 16x8 heads on 6, lower on 2 (this one by
//! one decision in 14 000; mean 99.13 % against 99.07 %), and the relative regret lower on
//! all 8. A random network's error is mostly its int8 weights; on trained networks the heads'
//! activations dominate (docs/firmware.md, "Measured agreement"). So the 16x8 test asserts
//! the lower regret, not a higher agreement.

mod common;

use common::{argmax, load, quantize_fnet, FNet, Rng};
use robocluster_firmware::quant::ActivationWidth;
use robocluster_firmware::Scratch;
use robocluster_shared::action::SUB_ACTIONS;

fn states(seed: u64, n: usize, inputs: usize) -> Vec<Vec<f32>> {
    let mut g = Rng::new(seed);
    (0..n)
        .map(|_| (0..inputs).map(|_| g.signed_unit_f32()).collect())
        .collect()
}

/// Agreement of the export with heads of width `heads` with the float network.
struct Faithfulness {
    per_branch: f64,
    joint: f64,
    rel_regret: f64,
}

fn measure(heads: ActivationWidth) -> Faithfulness {
    let inputs = 32;
    let f = FNet::random(0xf10a7, inputs, &[128, 64], 32, &SUB_ACTIONS);
    let net = quantize_fnet(&f, &states(1, 512, inputs), heads);
    let model = load(&net.encode().unwrap());
    assert_eq!(model.head_activations(), heads);
    let mut s = Scratch::new();

    let eval = states(2, 2000, inputs);
    let (mut agree, mut all_agree, mut total) = (0usize, 0usize, 0usize);
    let (mut regret, mut spread) = (0f64, 0f64);
    let mut max_q_err = 0f32;
    for x in &eval {
        let fo = f.forward(x);
        let d = model.forward(x, &mut s).unwrap();
        let mut all = true;
        for (b, fq) in fo.q.iter().enumerate() {
            let best = argmax(fq);
            let chosen = d.indices()[b];
            total += 1;
            if chosen == best {
                agree += 1;
            } else {
                all = false;
            }
            let lo = fq.iter().cloned().fold(f32::INFINITY, f32::min);
            regret += f64::from(fq[best] - fq[chosen]);
            spread += f64::from(fq[best] - lo);
            for (qf, qi) in fq.iter().zip(d.q_values_f32(b)) {
                max_q_err = max_q_err.max((qf - qi).abs());
            }
        }
        all_agree += usize::from(all);
    }
    let m = Faithfulness {
        per_branch: agree as f64 / total as f64,
        joint: all_agree as f64 / eval.len() as f64,
        rel_regret: regret / spread,
    };
    println!(
        "{heads} heads: per-branch agreement {}/{} = {:.4}, all branches {:.4}, regret/spread \
         {:.5}, max |dQ| {:.4}, mean spread {:.4}",
        agree,
        total,
        m.per_branch,
        m.joint,
        m.rel_regret,
        max_q_err,
        spread / total as f64
    );
    m
}

#[test]
fn int8_decisions_agree_with_the_float_network() {
    let m = measure(ActivationWidth::I8);
    assert!(
        m.per_branch >= 0.98,
        "per-branch agreement {}",
        m.per_branch
    );
    assert!(m.joint >= 0.90, "joint agreement {}", m.joint);
    assert!(m.rel_regret <= 0.001, "relative regret {}", m.rel_regret);
}

#[test]
fn int16_heads_lose_less_than_int8_heads() {
    let (m8, m16) = (measure(ActivationWidth::I8), measure(ActivationWidth::I16));
    assert!(
        m16.per_branch >= 0.98,
        "per-branch agreement {}",
        m16.per_branch
    );
    assert!(m16.joint >= 0.90, "joint agreement {}", m16.joint);
    assert!(
        m16.rel_regret < m8.rel_regret,
        "relative regret {} vs {}",
        m16.rel_regret,
        m8.rel_regret
    );
}
