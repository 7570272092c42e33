//! Learner speed: one BDQ experience-replay step on a batch of 32 (targets from the target
//! network, backward, Adam) and one greedy action at batch 1, on the reference network
//! (trunk 512-256, value and branches 128, outputs 9, 9, 7, 7, 7, 7, 6).
//!
//! `cargo bench -p robocluster-trainer --bench learner`
use std::time::Instant;

use robocluster_shared::action::SUB_ACTIONS;
use robocluster_shared::observation::STATE_LEN;
use robocluster_shared::rng::Rng;
use robocluster_trainer::rl::bdq::{Bdq, BdqConfig};

fn main() {
    let device = burn::tensor::Device::flex();
    let mut bdq =
        Bdq::new(BdqConfig::default(), STATE_LEN, &SUB_ACTIONS, &device).expect("learner");
    let mut rng = Rng::new(1);
    let mut s = vec![0.0f32; STATE_LEN];
    let mut s2 = vec![0.0f32; STATE_LEN];
    let mut a = vec![0usize; SUB_ACTIONS.len()];
    for _ in 0..256 {
        s.iter_mut().for_each(|x| *x = rng.next_f64() as f32);
        s2.iter_mut().for_each(|x| *x = rng.next_f64() as f32);
        for (ai, &n) in a.iter_mut().zip(SUB_ACTIONS.iter()) {
            *ai = rng.below(n as u64) as usize;
        }
        bdq.observe(&s, &a, rng.next_f64() as f32, &s2, false);
    }
    let time = |name: &str, n: usize, f: &mut dyn FnMut()| {
        for _ in 0..n / 10 {
            f();
        }
        let t0 = Instant::now();
        for _ in 0..n {
            f();
        }
        let us = t0.elapsed().as_secs_f64() * 1e6 / n as f64;
        println!("{name:40} {us:10.1} us");
    };
    time("replay step, batch 32 (learn_step)", 200, &mut || {
        bdq.learn_step();
    });
    time("greedy action, batch 1 (act_greedy)", 2000, &mut || {
        bdq.act_greedy(&s, &mut a)
    });
    time("observe + learn + act (one iteration)", 200, &mut || {
        bdq.act(&s, &mut a);
        bdq.observe(&s, &a, 0.1, &s2, false);
    });
}
