//! Learner speed: one BDQ experience-replay step on a batch of 32 (`Bdq::learn_step`: the
//! targets from the target network, the backward pass, Adam) on the reference network (43
//! inputs, trunk 512-256, value and branches 128, outputs 9, 9, 7, 7, 7, 7, 6), with the
//! Table VII settings (`BdqConfig::default`), the replay memory filled with 256 random
//! transitions; one greedy action at batch 1 (`Learner::act_greedy` of `Bdq`); and MA-T's replay step,
//! one learning step of each of its three sub-agents (single-branch networks of 159, 42 and
//! 45 allowed joint sub-actions out of 343, 42 and 81), memories filled the same way.
//!
//! - `learner/bdq_replay_step_batch32` (on one core: `Threads::One`)
//! - `learner/bdq_replay_step_batch32_target_thread`: the same step with the target
//!   network's pass on a thread of its own (`Threads::Two`), beside the online
//!   network's passes; wall clock, so on two cores (with `BENCH_CPU_TIME=1` it would count
//!   the learner's thread only)
//! - `learner/bdq_act_greedy`
//! - `learner/ma_t_replay_step_batch32`
//! - `learner/adam_reference_net_t1000` and `learner/adam_reference_net_t20000`: the Adam
//!   update alone (`rl::adam`) over parameter tensors of the reference network's sizes, at a
//!   step where the first moment's bias correction has rounded to 1 and at one where both
//!   have (a replay step's Adam runs in the first regime from its 165th step and in the
//!   second from its 17 321st).
//! - `learner/bdq_forward_plain_batch32` and `learner/bdq_forward_backward_batch32`: the parts
//!   of a replay step, on the same network and a batch of 32 states: one forward pass
//!   without autodiff (a step makes two, eq. 14's online argmax and the target network), and
//!   one forward pass with its graph and the backward pass of a loss (the mean of the padded
//!   Q-values; a step makes one). With Adam, these are where a step's time goes
//!   (docs/PERFORMANCE.md, "The replay step").
//!
//! The unfused network's figures (issue 15) come from this same file built on the commit
//! before the fusion, run in the same session (docs/PERFORMANCE.md).
//!
//! `cargo bench -p robocluster-trainer --bench learner` (wall clock; `BENCH_CPU_TIME=1` for
//! the thread's CPU time, which for burn's multi-threaded kernels counts this thread only);
//! `docs/PERFORMANCE.md` has the figures. Under `cargo test` each benchmark runs once.
#[macro_use]
#[path = "common/cpu_time.rs"]
mod cpu_time;

use std::time::Duration;

use burn::tensor::{Device, Tensor, TensorData};
use criterion::measurement::Measurement;
use criterion::Criterion;
use robocluster_shared::action::SUB_ACTIONS;
use robocluster_shared::observation::STATE_LEN;
use robocluster_shared::rng::Rng;
use robocluster_trainer::rl::adam::{Adam, AdamConfig, AdamState, Moments};
use robocluster_trainer::rl::bdq::{Bdq, BdqConfig};
use robocluster_trainer::rl::learner::Learner;
use robocluster_trainer::rl::multi::{MultiAgent, MultiConfig};
use robocluster_trainer::rl::net::trunk_gradient_scale;
use robocluster_trainer::rl::replay::Transition;
use robocluster_trainer::rl::threads::Threads;

fn learner<M: Measurement<Value = Duration>>(c: &mut Criterion<M>, _clock: &M) {
    let device = Device::flex();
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
        bdq.observe(Transition {
            state: &s,
            action: &a,
            reward: rng.next_f64() as f32,
            next_state: &s2,
            done: false,
        });
    }
    let mut ma_t = MultiAgent::new(MultiConfig::ma_t(), STATE_LEN, &SUB_ACTIONS, &device)
        .expect("MA-T learner");
    for _ in 0..256 {
        s.iter_mut().for_each(|x| *x = rng.next_f64() as f32);
        s2.iter_mut().for_each(|x| *x = rng.next_f64() as f32);
        ma_t.act(&s, &mut a);
        ma_t.observe(Transition {
            state: &s,
            action: &a,
            reward: rng.next_f64() as f32,
            next_state: &s2,
            done: false,
        });
    }
    let mut g = c.benchmark_group("learner");
    g.sample_size(30);
    // One core, as issue 15's target says; then the target network's pass on a thread of
    // its own (`Threads::Two`, what `train` does on a machine with a second core).
    bdq.set_threads(Threads::One);
    g.bench_function("bdq_replay_step_batch32", |b| b.iter(|| bdq.learn_step()));
    bdq.set_threads(Threads::Two);
    g.bench_function("bdq_replay_step_batch32_target_thread", |b| {
        b.iter(|| bdq.learn_step())
    });
    bdq.set_threads(Threads::One);
    g.bench_function("bdq_act_greedy", |b| {
        b.iter(|| {
            bdq.act_greedy(&s, &mut a);
            a[0]
        })
    });
    let states: Vec<f32> = (0..32 * STATE_LEN).map(|_| rng.next_f64() as f32).collect();
    let batch = |device: &Device| {
        Tensor::<2>::from_data(TensorData::new(states.clone(), [32, STATE_LEN]), device)
    };
    let plain = device.clone();
    g.bench_function("bdq_forward_plain_batch32", |b| {
        b.iter(|| bdq.target().q_padded(batch(&plain), 1.0).into_data())
    });
    let autodiff = device.clone().autodiff();
    let scale = trunk_gradient_scale(SUB_ACTIONS.len());
    g.bench_function("bdq_forward_backward_batch32", |b| {
        b.iter(|| {
            bdq.online()
                .q_padded(batch(&autodiff), scale)
                .mean()
                .backward()
        })
    });
    ma_t.set_threads(Threads::One);
    g.bench_function("ma_t_replay_step_batch32", |b| {
        b.iter(|| {
            ma_t.agents_mut()
                .iter_mut()
                .map(Bdq::learn_step)
                .sum::<f32>()
        })
    });
    // The reference network's parameter tensors (each layer's weights and biases), read from
    // the learner's own network.
    let lengths: Vec<usize> = bdq
        .target()
        .layers()
        .iter()
        .flat_map(|l| [l.weight.len(), l.bias.len()])
        .collect();
    let random = |n: usize, rng: &mut Rng| -> Vec<f32> {
        (0..n)
            .map(|_| (rng.next_f64() - 0.5) as f32 * 1e-2)
            .collect()
    };
    let params: Vec<Vec<f32>> = lengths.iter().map(|&n| random(n, &mut rng)).collect();
    let grads: Vec<Vec<f32>> = lengths.iter().map(|&n| random(n, &mut rng)).collect();
    for t in [1000, 20_000] {
        let start = AdamState {
            tensors: lengths
                .iter()
                .map(|&n| Moments {
                    time: t,
                    m: random(n, &mut rng),
                    v: random(n, &mut rng).iter().map(|x| x * x).collect(),
                })
                .collect(),
        };
        let mut adam = Adam::new(AdamConfig::new(1e-8, 10.0));
        let (mut ps, mut gs) = (params.clone(), grads.clone());
        let mut steps = 0u32;
        g.bench_function(format!("adam_reference_net_t{t}"), |b| {
            b.iter(|| {
                // Back to step `t` every 1000 updates, so that the bench stays in its regime
                // (the copy costs about one update per thousand).
                if steps % 1000 == 0 {
                    adam.set_state(start.clone());
                }
                steps += 1;
                for (i, (p, g)) in ps.iter_mut().zip(gs.iter_mut()).enumerate() {
                    adam.update(i, 1e-4, p, g);
                }
            })
        });
    }
    g.finish();
}

bench_main!(learner);
