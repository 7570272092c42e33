//! Agreement of the int8 decisions (the firmware's code, built for the host) with the float
//! network's, branch by branch.

use rayon::prelude::*;
use robocluster_firmware::{Model, Scratch};
use robocluster_shared::action::DIMS;
use serde::{Deserialize, Serialize};

use super::State;
use crate::rl::net::BranchingQNet;

/// How often the int8 network decides as the float one, over a set of states.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Agreement {
    /// States compared.
    pub states: usize,
    /// Branch decisions compared (`states x 7`).
    pub branch_decisions: usize,
    /// Of which the int8 argmax equals the float argmax.
    pub branch_agree: usize,
    /// `branch_agree / branch_decisions`.
    pub branch_agreement: f64,
    /// Share of states where all seven branches agree.
    pub all_branch_agreement: f64,
    /// Agreement of each branch.
    pub per_branch: Vec<f64>,
    /// Float Q lost by the int8 choices, over the float Q spread (best minus worst), summed
    /// over all branch decisions: 0 when every choice is the float argmax.
    pub relative_regret: f64,
    /// Largest `|Q_float - Q_int8|` (dequantized) over all Q-values.
    pub max_q_error: f32,
    /// States the int8 network could not decide (0 for states of real missions).
    pub int8_errors: usize,
    /// FNV-1a digest of the int8 decisions, in order: the same file and states give the same
    /// digest on every target.
    pub int8_digest: u64,
}

/// Argmax, lowest index on ties (the firmware's and `greedy_from_q`'s rule).
fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

/// FNV-1a, 64 bits.
#[derive(Clone, Copy, Debug)]
struct Fnv(u64);

impl Fnv {
    const NEW: Fnv = Fnv(0xcbf2_9ce4_8422_2325);
    fn eat(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
}

/// The int8 decisions of `model` on `states` (`None` where the forward pass failed).
pub fn int8_decisions(model: &Model, states: &[State]) -> Vec<Option<[usize; DIMS]>> {
    let chunk = states
        .len()
        .div_ceil(rayon::current_num_threads().max(1))
        .max(1);
    states
        .par_chunks(chunk)
        .flat_map_iter(|part| {
            let mut scratch = Scratch::new();
            part.iter()
                .map(|s| {
                    model
                        .forward(s, &mut scratch)
                        .ok()
                        .and_then(|d| d.action_indices())
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Compares the int8 `model` with the float `net` on `states`, branch by branch.
pub fn agreement(net: &BranchingQNet, model: &Model, states: &[State]) -> Agreement {
    let subs = &net.config().sub_actions;
    let total: usize = subs.iter().sum();
    let branches = subs.len();
    let mut a = Agreement {
        states: states.len(),
        branch_decisions: 0,
        branch_agree: 0,
        branch_agreement: 0.0,
        all_branch_agreement: 0.0,
        per_branch: vec![0.0; branches],
        relative_regret: 0.0,
        max_q_error: 0.0,
        int8_errors: 0,
        int8_digest: Fnv::NEW.0,
    };
    let mut digest = Fnv::NEW;
    let mut per_branch = vec![0usize; branches];
    let (mut all, mut regret, mut spread) = (0usize, 0f64, 0f64);
    let mut scratch = Scratch::new();
    for batch in states.chunks(1024) {
        let flat: Vec<f32> = batch.iter().flatten().copied().collect();
        let q = net.q_values(&flat, batch.len());
        for (s, row) in batch.iter().zip(q.chunks_exact(total.max(1))) {
            let d = match model.forward(s, &mut scratch) {
                Ok(d) => d,
                Err(_) => {
                    a.int8_errors += 1;
                    continue;
                }
            };
            let mut every = true;
            let mut offset = 0;
            for (b, &n) in subs.iter().enumerate() {
                let fq = &row[offset..offset + n];
                offset += n;
                let best = argmax(fq);
                let chosen = d.indices().get(b).copied().unwrap_or(usize::MAX);
                digest.eat(&(chosen as u32).to_le_bytes());
                a.branch_decisions += 1;
                if chosen == best {
                    a.branch_agree += 1;
                    per_branch[b] += 1;
                } else {
                    every = false;
                }
                let lo = fq.iter().copied().fold(f32::INFINITY, f32::min);
                regret += f64::from(fq[best] - fq.get(chosen).copied().unwrap_or(lo));
                spread += f64::from(fq[best] - lo);
                for (qf, qi) in fq.iter().zip(d.q_values_f32(b)) {
                    a.max_q_error = a.max_q_error.max((qf - qi).abs());
                }
            }
            all += usize::from(every);
        }
    }
    let decided = (a.states - a.int8_errors).max(1) as f64;
    a.branch_agreement = a.branch_agree as f64 / a.branch_decisions.max(1) as f64;
    a.all_branch_agreement = all as f64 / decided;
    a.per_branch = per_branch.iter().map(|&k| k as f64 / decided).collect();
    a.relative_regret = if spread > 0.0 { regret / spread } else { 0.0 };
    a.int8_digest = digest.0;
    a
}
