//! How often a NoisyNet model's noise changes its action (issue 15's noisy-layer lever): for
//! each BDQ model given (a checkpoint `model.bpk`, or a directory holding one), the share of
//! mission states at which the action under a fresh noise draw differs from the greedy (mean
//! network's) action, in any branch and per branch. This is how much a noisy learner
//! explores with that network: NoisyNet has no epsilon to read it from.
//!
//! ```text
//! cargo run --release -p robocluster-trainer --example noisy_actions -- [--sigma-0 S] SET MODEL...
//! ```
//!
//! With `--sigma-0 S` every model's noise scales are first set to NoisyNet's initial value for
//! `sigma_0 = S` (`sigma_0 / sqrt(p)`, `BranchingQNet::with_noise_scales`), and a model
//! without noise (any BDQ checkpoint) is taken too: what a NoisyNet started with that
//! `sigma_0` would explore on that network, such as a `robocluster` protocol's pre-trained one.
//!
//! The states are those of 20 missions of task set SET (the paper's settings, mission seeds
//! 1 to 20) played greedily by the model; at each state, 8 noise draws (a generator seeded
//! 1, the same for every model). Columns: model, states, draws, the share of draws whose
//! action differs from the greedy one in at least one branch, the mean over the branches of
//! the share that differ in that branch, the mean change of a sub-action's Q-value relative to
//! its branch's other sub-actions (`|d_a - mean_b d_b|` with `d = Q_noisy - Q`: how far the
//! noise moves what the argmax compares; a shift common to a branch, such as the value
//! stream's noise, moves nothing) and the mean gap between the two best sub-actions of a
//! branch in the mean network (how far it would have to move them). For comparison:
//! epsilon-greedy at rate `eps` changes branch `d`'s sub-action with probability
//! `eps (1 - 1/n_d)`.
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use robocluster_shared::rng::Rng;
use robocluster_shared::settings::{Settings, TaskSet};
use robocluster_trainer::mission_env::{MissionEnv, RewardWeights};
use robocluster_trainer::rl::env::Env;
use robocluster_trainer::rl::net::{self, greedy_from_q, HeadNoise};

mod common;

/// Missions whose states are measured, and noise draws per state.
const MISSIONS: u64 = 20;
const DRAWS: usize = 8;

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1).peekable();
    let usage = "usage: noisy_actions [--sigma-0 S] SET MODEL...";
    let sigma_0 = if args.peek().map(String::as_str) == Some("--sigma-0") {
        args.next();
        let s: f32 = args
            .next()
            .context(usage)?
            .parse()
            .context("--sigma-0 must be a number")?;
        anyhow::ensure!(
            s.is_finite() && s > 0.0,
            "--sigma-0 must be positive, not {s}"
        );
        Some(s)
    } else {
        None
    };
    let set: u8 = args
        .next()
        .context(usage)?
        .parse()
        .context("SET must be 1, 2 or 3")?;
    let task_set = TaskSet::try_from(set).map_err(|e| anyhow::anyhow!("SET {set}: {e:?}"))?;
    let settings = Settings::paper(task_set).validate()?;
    println!(
        "model,states,draws,any_branch_differs,branch_differs,mean_relative_q_change,mean_gap"
    );
    for arg in args {
        let (file, net) = match sigma_0 {
            None => common::load_noisy(&arg)?,
            Some(s) => {
                let (file, net) = common::load_any(&arg)?;
                (file, net.with_noise_scales(s))
            }
        };
        let mut env = MissionEnv::new(settings, RewardWeights::default());
        let sub_actions = net.sub_actions().to_vec();
        let branches = sub_actions.len();
        let mut noise_rng = Rng::new(1);
        let (mut state, mut next) = (Vec::new(), Vec::new());
        let (mut greedy, mut noisy) = (vec![0; branches], vec![0; branches]);
        let (mut states, mut any, mut per_branch) = (0u64, 0u64, 0u64);
        let (mut q_change, mut gap) = (0.0f64, 0.0f64);
        for seed in 1..=MISSIONS {
            env.reset(seed, &mut state);
            loop {
                let q_mean = net.q_values(&state, 1);
                greedy_from_q(&q_mean, &sub_actions, &mut greedy);
                gap += f64::from(net::q_spread(&q_mean, &sub_actions).1);
                for _ in 0..DRAWS {
                    let noise = HeadNoise::draw(net.config(), &mut noise_rng);
                    let q = net.q_values_noisy(&state, 1, Some(&noise));
                    greedy_from_q(&q, &sub_actions, &mut noisy);
                    q_change += relative_change(&q, &q_mean, &sub_actions);
                    let differ = greedy.iter().zip(&noisy).filter(|(g, n)| g != n).count();
                    any += u64::from(differ > 0);
                    per_branch += differ as u64;
                }
                states += 1;
                if env.step(&greedy, &mut next).done {
                    break;
                }
                std::mem::swap(&mut state, &mut next);
            }
        }
        let draws = states * DRAWS as u64;
        println!(
            "{},{states},{draws},{:.4},{:.4},{:.4},{:.4}",
            display(&file),
            any as f64 / draws as f64,
            per_branch as f64 / (draws * branches as u64) as f64,
            q_change / draws as f64,
            gap / states as f64
        );
    }
    Ok(())
}

/// The mean over branches and sub-actions of `|d_a - mean_b d_b|`, `d = noisy - mean`, the
/// mean taken within each branch.
fn relative_change(noisy: &[f32], mean: &[f32], sub_actions: &[usize]) -> f64 {
    let (mut sum, mut count, mut offset) = (0.0f64, 0usize, 0usize);
    for &n in sub_actions {
        let d = |i: usize| f64::from(noisy[i]) - f64::from(mean[i]);
        let branch = offset..offset + n;
        offset += n;
        let centre = branch.clone().map(d).sum::<f64>() / n as f64;
        sum += branch.map(|i| (d(i) - centre).abs()).sum::<f64>();
        count += n;
    }
    sum / count.max(1) as f64
}

/// The run directory and pick of a model file (`X6-set1-s1/best`), or its path.
fn display(p: &Path) -> String {
    let mut parts = p.components().rev().skip(1).take(2).collect::<Vec<_>>();
    parts.reverse();
    let s: PathBuf = parts.iter().collect();
    if s.as_os_str().is_empty() {
        p.display().to_string()
    } else {
        s.display().to_string()
    }
}
