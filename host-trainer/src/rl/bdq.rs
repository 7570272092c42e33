//! The BDQ learner (paper IV-B-1, eqs. 13 and 14, Table VII), CleanRL style: everything a
//! training step does is in this file, in the order it happens.
//!
//! # One iteration
//!
//! An *iteration* is one environment step, i.e. one auction of the mission simulator. Every
//! count below (target update period, exploration schedule, learning start) is in iterations.
//!
//! 1. **Act** ([`Learner::act`] of [`Bdq`]): epsilon-greedy *per branch*. Each branch `d` independently
//!    explores with probability `epsilon` (a uniform sub-action of `0..n_d`) and otherwise
//!    takes `argmax_a Q_d(s, a)` of the online network (one forward pass at batch 1, skipped
//!    when every branch explores). `epsilon` decays linearly from `epsilon.start` to
//!    `epsilon.end` over `epsilon.decay_episodes` finished episodes (or, if that is 0,
//!    `epsilon.decay_steps` iterations), then stays at `epsilon.end` ([`EpsilonSchedule`]).
//! 2. **Store** the transition `(s, a, r, s', done)` in the ring replay memory (256).
//! 3. **Learn** ([`Bdq::learn_step`]), every `train_every` iterations once `learning_starts`
//!    transitions have been observed and the memory holds at least `batch_size`:
//!    1. draw a batch of 32 uniformly with replacement;
//!    2. **TD target, eq. 14** ([`mean_td_target`]), double Q with the 'mean' operator:
//!       `y = r + gamma * (1 - done) * (1/N) * sum_d Q_d^-(s', argmax_a Q_d(s', a))` — the
//!       online network chooses each branch's next sub-action, the target network evaluates
//!       it, and the N branches' values are averaged into one shared target (the target
//!       network's pass may run on a second thread beside the online network's passes:
//!       [`Bdq::set_threads`]);
//!    3. **Q-values, eq. 13**: `Q_d(s, ·) = V(s) + (A_d(s, ·) - mean A_d(s, ·))`
//!       ([`dueling_aggregate`]), computed with the trunk's gradient scaled by `1/(N+1)`
//!       (one share per stream: N advantage branches and the value stream), by the identity
//!       `h * s + detach(h) * (1 - s)` on the trunk output ([`scale_gradient`]);
//!    4. **loss** ([`branch_loss`]): per branch, the mean over the batch of the squared TD
//!       error `(Q_d(s, a_d) - y)^2` for the sub-action taken, then the mean over branches.
//!       Squared error is the BDQ reference's default; [`TdLoss::Huber`] is available;
//!    5. **step**: backward, each parameter tensor's gradient clipped to norm 10 (like the
//!       reference's `clip_by_norm` per variable), Adam with learning rate `1e-3`
//!       ([`super::adam`]: one in-place pass per tensor, subnormal moments flushed to zero).
//! 4. **Target update**: every 40 iterations the target network becomes a copy of the online
//!    network ([`target_update_due`]: iterations of the environment, `iterations_per_step` per
//!    learner step, so every 20 auctions on the mission).
//!
//! Issue 15's levers change these steps, each off by default (docs/model.md, "Ablation
//! options"): [`BdqConfig::exploration`] (step 1: the whole action explores or none of it,
//! or every branch draws from a softmax of its Q-values, [`Exploration::Boltzmann`], or the
//! action is the argmax under NoisyNet's noise, [`Exploration::Noisy`], which also puts noise
//! in step 3's forward passes), [`BdqConfig::branch_epsilon`] (step 1: one epsilon schedule
//! per branch),
//! [`BdqConfig::n_step`] (step 2 stores n-step windows, [`NStep`]; step 3.2 bootstraps with
//! `gamma^n`), [`BdqConfig::priority`] (step 3.1 draws by priority, step 3.4 weights each row
//! by its importance weight and step 3.5 sets the drawn rows' new priorities,
//! [`super::priority`]), [`BdqConfig::gradient_steps`] (step 3 runs that many times) and
//! [`BdqConfig::lr_decay`] (step 3.5's rate falls linearly in missions).
//!
//! Table VII fixes the learning rate (1e-3), gamma (0.95 for BDQ; 0.90 for the multi-agent
//! learners, a setting here), the target period (40), the memory (256) and the batch (32). The
//! exploration schedule, the network sizes (the BDQ reference's 512-256 trunk and 128-unit
//! heads) and Adam's epsilon (1e-8, TensorFlow's default, as the reference used) are ours.
//!
//! # Action masks
//!
//! A learner may carry an optional mask of allowed sub-actions per branch
//! ([`Bdq::set_action_mask`]; the multi-agent learners of [`super::multi`] use it to
//! disqualify joint sub-actions). A masked sub-action is never taken: exploration draws
//! uniformly among the allowed sub-actions, the greedy choice is the argmax over them
//! ([`greedy_from_q_masked`]), and the online argmax of eq. 14 is taken over them too
//! ([`mask_q`]), so the target never bootstraps from a masked sub-action. Without a mask
//! (the default) nothing changes, random streams included.
//!
//! # Determinism
//!
//! Everything follows from [`BdqConfig::seed`]: the network's parameters (drawn by
//! [`BranchingNetConfig::init`] from our generator), the exploration stream, the replay
//! sampling stream and the seed of every episode. The Flex backend computes on one thread in
//! a fixed order, so two runs with the same seed give the same bits.
//!
//! # Checkpoints
//!
//! [`Bdq::save`] writes the online network with burn's recorder (burnpack, f32) to the given
//! path and the configuration and counters as JSON next to it (same path, extension
//! `.json`), each atomically. [`Bdq::load`] restores the network (the target becomes a copy of
//! it) and the counters; the replay memory starts empty and Adam's moments start at zero.
//! [`BranchingQNet::load`] reads the same files as a bare network, for evaluation or export.

use std::path::Path;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use robocluster_shared::rng::{derive_seed, Rng};

use super::adam::{Adam, AdamConfig, AdamState};
use super::threads::Threads;
use serde::{Deserialize, Serialize};

use super::env::Env;
use super::learner::Learner;
use super::net::{self, BranchingNetConfig, BranchingQNet, InitScheme, NetError, NetHealth};
pub use super::net::{dueling_aggregate, scale_gradient};
use super::priority::{importance_weights, PriorityConfig, SumTree};
use super::replay::{Batch, NStep, ReplayMemory, Transition};

/// Linear epsilon decay, in iterations (environment steps) or in finished episodes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpsilonSchedule {
    /// Epsilon at iteration 0.
    pub start: f32,
    /// Epsilon from iteration `decay_steps` (or episode `decay_episodes`) on.
    pub end: f32,
    /// Length of the linear decay, in iterations (0: `end` from the start). Used when
    /// `decay_episodes` is 0. Omitted, 0 (so a schedule in episodes need not name it).
    #[serde(default)]
    pub decay_steps: u64,
    /// Length of the linear decay in finished episodes (0: decay in iterations, by
    /// `decay_steps`). Epsilon is constant within an episode and steps down when one ends, so
    /// the decay ends after exactly this many episodes whatever their lengths (issue 22:
    /// missions hold about 65 auctions, not an assumed 50). Files written before it existed
    /// read 0.
    #[serde(default)]
    pub decay_episodes: u64,
}

impl EpsilonSchedule {
    /// Epsilon after `step` iterations: `start + (end - start) * min(1, step / decay_steps)`
    /// (the iteration schedule, whatever `decay_episodes` says).
    pub fn at(&self, step: u64) -> f32 {
        self.linear(step, self.decay_steps)
    }

    /// Epsilon after `step` iterations and `episodes` finished episodes: by episodes,
    /// `start + (end - start) * min(1, episodes / decay_episodes)`, if `decay_episodes > 0`;
    /// else by iterations ([`at`](Self::at)).
    pub fn value(&self, step: u64, episodes: u64) -> f32 {
        let (done, length) = self.decay_count(step, episodes);
        self.linear(done, length)
    }

    /// How much of the decay is done after `step` iterations and `episodes` finished
    /// episodes, in `[0, 1]` (1 once it has ended, and for a decay of length 0); the same
    /// count [`value`](Self::value) uses.
    pub fn progress(&self, step: u64, episodes: u64) -> f64 {
        let (done, length) = self.decay_count(step, episodes);
        if length == 0 || done >= length {
            1.0
        } else {
            done as f64 / length as f64
        }
    }

    /// What the decay counts and its length: finished episodes if `decay_episodes > 0`,
    /// else iterations.
    fn decay_count(&self, step: u64, episodes: u64) -> (u64, u64) {
        if self.decay_episodes > 0 {
            (episodes, self.decay_episodes)
        } else {
            (step, self.decay_steps)
        }
    }

    fn linear(&self, done: u64, length: u64) -> f32 {
        if length == 0 || done >= length {
            return self.end;
        }
        let f = done as f32 / length as f32;
        self.start + (self.end - self.start) * f
    }
}

impl Default for EpsilonSchedule {
    /// 1.0 to 0.05 over 4000 iterations (about 40 missions of 100 auctions: ours, not the
    /// paper's). Training plans replace it with a decay in episodes.
    fn default() -> Self {
        EpsilonSchedule {
            start: 1.0,
            end: 0.05,
            decay_steps: 4000,
            decay_episodes: 0,
        }
    }
}

/// The per-sample TD loss.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum TdLoss {
    /// `e^2` (the BDQ reference's default).
    Squared,
    /// Huber with threshold `delta`: `e^2 / 2` for `|e| <= delta`, else
    /// `delta * (|e| - delta / 2)`.
    Huber(f32),
}

/// Settings of the BDQ learner, with Table VII's values as defaults. Serialisable (TOML or
/// JSON settings files); missing fields take their defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BdqConfig {
    /// Seed of everything random (parameters, exploration, replay, episodes).
    pub seed: u64,
    /// Adam's learning rate (Table VII: 1e-3).
    pub learning_rate: f64,
    /// Adam's epsilon (1e-8, TensorFlow's default, used by the BDQ reference).
    pub adam_epsilon: f32,
    /// Discount factor (Table VII: 0.95 for BDQ, 0.90 for the multi-agent learners).
    pub gamma: f32,
    /// Target network copied every this many iterations (Table VII: 40), counted in the
    /// environment's iterations: a learner step covers [`iterations_per_step`] of them.
    ///
    /// [`iterations_per_step`]: BdqConfig::iterations_per_step
    pub target_update_every: u64,
    /// Environment iterations one learner step covers (default 1). On the mission it is
    /// Table VI's auction period, `Settings::auction_every` (2): one step per auction, so
    /// Table VII's 40 iterations are 20 learner steps (issue 14, point 5). Set by the training
    /// plan from the settings, like the seed; runs stored before it existed read 1.
    pub iterations_per_step: u64,
    /// Replay memory capacity (Table VII: 256).
    pub memory_capacity: usize,
    /// Minibatch size (Table VII: 32).
    pub batch_size: usize,
    /// Learning starts once this many transitions have been observed (and the memory holds
    /// at least a batch). Default 32: one batch. Counted in transitions observed, not held,
    /// so it may exceed the memory (the BDQ reference's 1 000, issue 22); up to the memory's
    /// capacity the two counts are the same.
    pub learning_starts: usize,
    /// One learning step every this many iterations (default 1).
    pub train_every: u64,
    /// Per-parameter gradient norm clipping threshold (default 10; `0`: no clipping).
    pub grad_clip_norm: f32,
    /// Scale the trunk's gradient by `1/(N+1)` (default true, as the BDQ reference).
    pub scale_trunk_gradient: bool,
    /// The TD loss (default squared error).
    pub loss: TdLoss,
    /// Exploration schedule.
    pub epsilon: EpsilonSchedule,
    /// An episode is cut after this many iterations (0: never); a cut is not a terminal
    /// state (the last transition still bootstraps).
    pub max_episode_steps: usize,
    /// Trunk widths (default `[512, 256]`).
    pub trunk: Vec<usize>,
    /// Value-stream hidden width (default 128).
    pub value_hidden: usize,
    /// Branch hidden width (default 128).
    pub branch_hidden: usize,
    /// How the network's parameters are drawn (default [`InitScheme::Uniform`];
    /// `"xavier-zero-bias"`: the BDQ reference's Xavier-uniform weights and zero biases).
    pub init: InitScheme,
    /// Learning from demonstrations (default: off; see [`DemoConfig`]).
    pub demo: DemoConfig,
    /// n-step returns (default 1, the 1-step target of eq. 14): the replay memory holds
    /// `(s_t, a_t, r_t + ... + gamma^(n-1) r_{t+n-1}, s_{t+n}, done)` ([`NStep`]) and the
    /// target bootstraps with `gamma^n`. Demonstrations stay 1-step transitions bootstrapped
    /// with `gamma`. Issue 15's lever; files written before it read 1.
    #[serde(skip_serializing_if = "is_one")]
    pub n_step: usize,
    /// Learning steps per due step (default 1), each on a fresh batch: issue 15's "gradient
    /// steps per auction". Files written before it read 1.
    #[serde(skip_serializing_if = "is_one")]
    pub gradient_steps: u32,
    /// A linear decay of the learning rate (default: `final_fraction` 1, a constant rate as
    /// Table VII's). Files written before it read the constant rate.
    #[serde(skip_serializing_if = "LrDecay::is_constant")]
    pub lr_decay: LrDecay,
    /// How a step explores (default [`Exploration::PerBranch`], step 1 of the module
    /// documentation). Files written before it read per-branch.
    #[serde(skip_serializing_if = "Exploration::is_per_branch")]
    pub exploration: Exploration,
    /// One exploration schedule per branch, in branch order (default empty: every branch
    /// follows [`epsilon`](BdqConfig::epsilon)). Branch `d` then explores with probability
    /// `branch_epsilon[d]`'s value; only with [`Exploration::PerBranch`]. Issue 15's
    /// "per-branch epsilon schedules"; files written before it read the shared schedule. In
    /// TOML: `branch_epsilon = [{ start = 1.0, end = 0.05, decay_episodes = 200 }, ...]`,
    /// one entry per branch.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub branch_epsilon: Vec<EpsilonSchedule>,
    /// Prioritized replay (default `alpha` 0: uniform, [`super::priority`]). Files written
    /// before it read uniform.
    #[serde(skip_serializing_if = "PriorityConfig::is_uniform")]
    pub priority: PriorityConfig,
}

/// `n == 1`: a count left at its default (serde's `skip_serializing_if`).
fn is_one<T: PartialEq + From<u8>>(n: &T) -> bool {
    *n == T::from(1)
}

/// A linear learning-rate decay in finished episodes: `learning_rate * (1 - (1 -
/// final_fraction) * min(1, episodes / episodes_to_final))`, constant within an episode (as
/// the exploration schedule in episodes). `final_fraction` 1 (the default) is a constant rate.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LrDecay {
    /// The learning rate's share left at the end of the decay (e.g. 0.1).
    pub final_fraction: f64,
    /// Length of the decay in finished episodes (missions); `final_fraction` after it.
    pub episodes_to_final: u64,
}

impl Default for LrDecay {
    fn default() -> Self {
        LrDecay {
            final_fraction: 1.0,
            episodes_to_final: 0,
        }
    }
}

impl LrDecay {
    /// Whether it keeps the rate constant (`final_fraction` 1).
    pub fn is_constant(&self) -> bool {
        self.final_fraction == 1.0
    }

    /// The learning rate after `episodes` finished episodes, from `base`.
    pub fn rate(&self, base: f64, episodes: u64) -> f64 {
        if self.is_constant() {
            return base;
        }
        let f = if self.episodes_to_final == 0 {
            1.0
        } else {
            (episodes as f64 / self.episodes_to_final as f64).min(1.0)
        };
        base * (1.0 - (1.0 - self.final_fraction) * f)
    }
}

/// How a training step explores.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Exploration {
    /// Each branch explores on its own with probability epsilon (the BDQ reference).
    #[default]
    PerBranch,
    /// With probability epsilon every branch explores at once, else none does: the whole
    /// action is either uniform or greedy (a flat DQN's epsilon-greedy over the joint action).
    Joint,
    /// Boltzmann (softmax) exploration, per branch: branch `d` draws sub-action `a` with
    /// probability `exp(Q_d(s, a) / tau) / sum_b exp(Q_d(s, b) / tau)` over its allowed
    /// sub-actions ([`boltzmann_draw`]). The temperature `tau` falls geometrically from
    /// `start` to `end` along the epsilon schedule's decay ([`Exploration::temperature`]);
    /// epsilon itself is then unused. In TOML:
    /// `exploration = { boltzmann = { start = 1.0, end = 0.01 } }`.
    Boltzmann {
        /// Temperature at the start of the decay, in units of Q (> 0).
        start: f32,
        /// Temperature from the end of the decay on (> 0).
        end: f32,
    },
    /// NoisyNet (Fortunato et al., ICLR 2018), factorised Gaussian noise on the head layers
    /// ([`net::NoisyScales`]): every action is the argmax of the online network with fresh
    /// noise, every learning step draws fresh noise for each of its three forward passes
    /// (online on `s`, online and target on `s'`), and the noise scales `sigma` are learned
    /// with the weights, from `sigma_0 / sqrt(inputs)`. Epsilon is unused. The greedy policy
    /// (evaluation, model selection, export) is the mean network. In TOML:
    /// `exploration = { noisy = { sigma_0 = 0.5 } }`.
    Noisy {
        /// The paper's `sigma_0` (0.5 for factorised noise; > 0).
        sigma_0: f32,
    },
}

impl Exploration {
    fn is_per_branch(&self) -> bool {
        *self == Exploration::PerBranch
    }

    /// Boltzmann's temperature once a fraction `progress` (in `[0, 1]`) of the decay is
    /// done: `start * (end / start)^progress`, geometric so that each stretch of the decay
    /// divides the temperature by the same factor (1 to 0.01 is 0.1 halfway). `None` for
    /// the epsilon-greedy variants.
    pub fn temperature(&self, progress: f64) -> Option<f64> {
        match *self {
            Exploration::Boltzmann { start, end } => {
                let (s, e) = (f64::from(start), f64::from(end));
                Some(s * (e / s).powf(progress.clamp(0.0, 1.0)))
            }
            _ => None,
        }
    }

    /// Why these settings cannot train (a temperature not finite and positive), if so.
    fn problem(&self) -> Option<String> {
        match *self {
            Exploration::Boltzmann { start, end }
                if !(start.is_finite() && end.is_finite() && start > 0.0 && end > 0.0) =>
            {
                Some(format!(
                    "exploration.boltzmann temperatures must be finite and > 0 (start {start}, end {end})"
                ))
            }
            Exploration::Noisy { sigma_0 } if !(sigma_0.is_finite() && sigma_0 > 0.0) => Some(
                format!("exploration.noisy.sigma_0 must be finite and > 0 (got {sigma_0})"),
            ),
            _ => None,
        }
    }

    /// NoisyNet's `sigma_0`, for [`Exploration::Noisy`].
    pub fn noisy_sigma_0(&self) -> Option<f32> {
        match *self {
            Exploration::Noisy { sigma_0 } => Some(sigma_0),
            _ => None,
        }
    }
}

/// Why `config.branch_epsilon` cannot train a learner of `branches` branches, if so: a list
/// that is neither empty nor one schedule per branch, a rate outside `[0, 1]`, or branch
/// schedules beside an exploration that is not per branch.
fn branch_epsilon_problem(config: &BdqConfig, branches: usize) -> Option<String> {
    let schedules = &config.branch_epsilon;
    if schedules.is_empty() {
        return None;
    }
    if schedules.len() != branches {
        return Some(format!(
            "branch_epsilon has {} schedules for {branches} branches (one per branch, or none)",
            schedules.len()
        ));
    }
    if config.exploration != Exploration::PerBranch {
        return Some("branch_epsilon needs exploration = \"per-branch\"".into());
    }
    let rate = |e: f32| (0.0..=1.0).contains(&e);
    schedules
        .iter()
        .position(|e| !(rate(e.start) && rate(e.end)))
        .map(|d| {
            let e = schedules[d];
            format!(
                "branch_epsilon[{d}]: start {} and end {} must be in [0, 1]",
                e.start, e.end
            )
        })
}

/// One Boltzmann draw per branch from a flat row of Q-values (`[sum_d n_d]`, branches in
/// order) at temperature `tau`: branch `d` takes allowed sub-action `a` (`mask[d][a]`, every
/// one with `mask == None`) with probability `exp((Q_d(a) - m_d) / tau) / Z_d`, `m_d` the
/// branch's largest allowed Q (which changes no probability and keeps `exp` from
/// overflowing). One uniform draw of `rng` per branch, inverted through the cumulative
/// weights in sub-action order. A branch whose mask allows nothing gets sub-action 0.
pub fn boltzmann_draw(
    q: &[f32],
    sub_actions: &[usize],
    mask: Option<&[Vec<bool>]>,
    tau: f64,
    rng: &mut Rng,
    out: &mut [usize],
) {
    let allowed = |d: usize, a: usize| mask.is_none_or(|m| m[d][a]);
    let mut offset = 0;
    for (d, (&n, slot)) in sub_actions.iter().zip(out.iter_mut()).enumerate() {
        let row = &q[offset..offset + n];
        offset += n;
        let m = (0..n)
            .filter(|&a| allowed(d, a))
            .map(|a| f64::from(row[a]))
            .fold(f64::NEG_INFINITY, f64::max);
        let weight = |a: usize| {
            if allowed(d, a) {
                ((f64::from(row[a]) - m) / tau).exp()
            } else {
                0.0
            }
        };
        let total: f64 = (0..n).map(weight).sum();
        let u = rng.next_f64() * total;
        let (mut acc, mut pick) = (0.0, None);
        for a in 0..n {
            let w = weight(a);
            if w > 0.0 {
                acc += w;
                pick = Some(a);
                if u < acc {
                    break;
                }
            }
        }
        *slot = pick.unwrap_or(0);
    }
}

/// Learning from demonstrations, DQfD's way (Hester et al. 2018; issue 15): transitions of
/// a demonstrator's missions are kept apart from the replay memory for the whole run
/// ([`Bdq::set_demonstrations`]); its [`Learner::pretrain`] learns on them alone before the
/// first mission, and every later learning step draws [`batch_share`](Self::batch_share) of its
/// batch from them. On demonstration rows the loss adds `margin_weight` times the
/// large-margin loss of [`margin_loss`], which pushes the demonstrator's sub-action above
/// the others by `margin`. The defaults switch all of it off.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DemoConfig {
    /// Weight of the large-margin loss (DQfD: 1; default 0, none).
    pub margin_weight: f32,
    /// The margin `l(a_E, a)` for `a != a_E` (DQfD: 0.8).
    pub margin: f32,
    /// Learning steps on the demonstrations alone before the first mission (default 0).
    pub pretrain_steps: u64,
    /// Share of each later learning step's batch drawn from the demonstrations (default 0).
    pub batch_share: f32,
}

impl Default for DemoConfig {
    fn default() -> Self {
        DemoConfig {
            margin_weight: 0.0,
            margin: 0.8,
            pretrain_steps: 0,
            batch_share: 0.0,
        }
    }
}

impl DemoConfig {
    /// Rows of a batch of `batch` drawn from the demonstrations when the replay memory can
    /// also be sampled: `round(batch_share * batch)`, at most `batch`.
    pub fn demo_rows(&self, batch: usize) -> usize {
        ((self.batch_share.clamp(0.0, 1.0) * batch as f32).round() as usize).min(batch)
    }
}

/// Whether the target network is copied after learner step `step` (1-based): when the
/// iterations covered so far, `step * iterations_per_step`, cross a multiple of
/// `target_update_every` (Table VII: every 40 iterations).
pub fn target_update_due(config: &BdqConfig, step: u64) -> bool {
    let per_step = config.iterations_per_step.max(1);
    let period = config.target_update_every.max(1);
    step > 0 && (step * per_step) / period > ((step - 1) * per_step) / period
}

impl Default for BdqConfig {
    fn default() -> Self {
        BdqConfig {
            seed: 0,
            learning_rate: 1e-3,
            adam_epsilon: 1e-8,
            gamma: 0.95,
            target_update_every: 40,
            iterations_per_step: 1,
            memory_capacity: 256,
            batch_size: 32,
            learning_starts: 32,
            train_every: 1,
            grad_clip_norm: 10.0,
            scale_trunk_gradient: true,
            loss: TdLoss::Squared,
            epsilon: EpsilonSchedule::default(),
            max_episode_steps: 0,
            trunk: vec![512, 256],
            value_hidden: 128,
            branch_hidden: 128,
            init: InitScheme::Uniform,
            demo: DemoConfig::default(),
            n_step: 1,
            gradient_steps: 1,
            lr_decay: LrDecay::default(),
            exploration: Exploration::PerBranch,
            branch_epsilon: Vec::new(),
            priority: PriorityConfig::default(),
        }
    }
}

impl BdqConfig {
    /// Why these settings cannot train a learner of `branches` branches, if so: what
    /// [`Bdq::new`] refuses before it builds anything. `learner_file::check` asks it too,
    /// so that a learner file's bad lever is refused before a run directory exists.
    pub fn problem(&self, branches: usize) -> Option<String> {
        if self.batch_size == 0 || self.memory_capacity == 0 {
            return Some("batch_size and memory_capacity must be >= 1".into());
        }
        if self.n_step == 0 || self.gradient_steps == 0 {
            return Some("n_step and gradient_steps must be >= 1".into());
        }
        let d = self.lr_decay;
        if !(d.final_fraction.is_finite() && (0.0..=1.0).contains(&d.final_fraction)) {
            return Some(format!(
                "lr_decay.final_fraction {} is not in [0, 1]",
                d.final_fraction
            ));
        }
        self.priority
            .problem()
            .or_else(|| self.exploration.problem())
            .or_else(|| branch_epsilon_problem(self, branches))
    }

    /// The network these settings describe for `inputs` state features and the given
    /// sub-actions per branch.
    pub fn net_config(&self, inputs: usize, sub_actions: &[usize]) -> BranchingNetConfig {
        BranchingNetConfig::new(inputs, sub_actions.to_vec())
            .with_trunk(self.trunk.clone())
            .with_value_hidden(self.value_hidden)
            .with_branch_hidden(self.branch_hidden)
    }
}

/// What one training episode did, passed to the per-episode callback of [`super::learner::train`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    /// Index of the episode over the learner's life (0-based).
    pub episode: u64,
    /// Iterations in this episode.
    pub steps: usize,
    /// Iterations over the learner's life, at the end of this episode.
    pub total_steps: u64,
    /// Undiscounted sum of the episode's rewards.
    pub episode_return: f32,
    /// Exploration rate at the end of the episode.
    pub epsilon: f32,
    /// Mean loss of the learning steps of this episode (`None` if none ran).
    pub mean_loss: Option<f32>,
    /// Learning steps in this episode.
    pub updates: usize,
}

/// Eq. 14, the 'mean' TD target with double Q:
/// `y = r + gamma * not_done * (1/N) * sum_d Q_d^-(s', argmax_a Q_d(s', a))`.
///
/// `reward` and `not_done` (`1 - done`) are `[B, 1]`; `online_next[d]` and `target_next[d]`
/// are the online and target networks' `Q_d(s', ·)`, `[B, n_d]`. Returns `[B, 1]`. The inputs
/// should carry no gradient (the target is a constant of the loss).
pub fn mean_td_target(
    reward: Tensor<2>,
    not_done: Tensor<2>,
    gamma: f32,
    online_next: &[Tensor<2>],
    target_next: &[Tensor<2>],
) -> Tensor<2> {
    assert_eq!(
        online_next.len(),
        target_next.len(),
        "one target per branch"
    );
    assert!(!online_next.is_empty(), "at least one branch");
    let n = online_next.len() as f32;
    let sum = online_next
        .iter()
        .zip(target_next)
        .map(|(online, target)| {
            let best = online.clone().argmax(1);
            target.clone().gather(1, best)
        })
        .reduce(|a, b| a + b)
        .expect("at least one branch");
    reward + not_done * sum.mul_scalar(gamma / n)
}

/// `q` (`[B, n]`) with every sub-action not `allowed` (`allowed.len() == n`) set to minus
/// infinity, so that an argmax over the result only picks allowed sub-actions. Applied to the
/// online network's `Q_d(s', ·)` before eq. 14 when the learner has an action mask.
pub fn mask_q(q: Tensor<2>, allowed: &[bool]) -> Tensor<2> {
    let [b, n] = q.dims();
    assert_eq!(allowed.len(), n, "one flag per sub-action");
    let masked: Vec<bool> = allowed.iter().map(|&a| !a).collect();
    let mask = Tensor::<2, Bool>::from_data(TensorData::new(masked, [1, n]), &q.device());
    q.mask_fill(mask.expand([b, n]), f32::NEG_INFINITY)
}

/// The no-autodiff snapshot of `online` in `acting`, made on first use after a learning
/// step ([`Bdq::policy`]); a free function so that a caller can borrow the learner's other
/// fields beside it.
fn acting_snapshot<'a>(
    acting: &'a mut Option<BranchingQNet>,
    online: &BranchingQNet,
) -> &'a BranchingQNet {
    acting.get_or_insert_with(|| online.valid())
}

/// The greedy sub-actions of `net` for every row of `states` (row-major `[rows][inputs]`)
/// into `out` (`[rows][branches]`, `rows = out.len() / branches`): one forward pass at batch
/// `rows`, then [`greedy_from_q_masked`] row by row. A row's Q-values are the same bits at
/// any batch (`net.rs`'s test), so each row decides as that state alone would.
pub fn greedy_batch(
    net: &BranchingQNet,
    states: &[f32],
    mask: Option<&[Vec<bool>]>,
    out: &mut [usize],
) {
    let sub_actions = net.sub_actions();
    let rows = out.len() / sub_actions.len();
    let q = net.q_values(states, rows);
    let width: usize = sub_actions.iter().sum();
    for (row, a) in q
        .chunks_exact(width)
        .zip(out.chunks_exact_mut(sub_actions.len()))
    {
        greedy_from_q_masked(row, sub_actions, mask, a);
    }
}

/// Per-branch argmax of a flat row of Q-values (`[sum_d n_d]`, branches in order) over the
/// allowed sub-actions only (`mask[d][a]`; every sub-action with `mask == None`), lowest
/// index on ties. A branch whose mask allows nothing gets sub-action 0 (masks set through
/// [`Bdq::set_action_mask`] always allow one).
pub fn greedy_from_q_masked(
    q: &[f32],
    sub_actions: &[usize],
    mask: Option<&[Vec<bool>]>,
    out: &mut [usize],
) {
    let Some(mask) = mask else {
        net::greedy_from_q(q, sub_actions, out);
        return;
    };
    assert_eq!(out.len(), sub_actions.len(), "one output per branch");
    assert_eq!(mask.len(), sub_actions.len(), "one mask per branch");
    let mut offset = 0;
    for (d, &n) in sub_actions.iter().enumerate() {
        let row = &q[offset..offset + n];
        let mut best: Option<usize> = None;
        for (a, &v) in row.iter().enumerate() {
            if mask[d][a] && best.is_none_or(|b| v > row[b]) {
                best = Some(a);
            }
        }
        out[d] = best.unwrap_or(0);
        offset += n;
    }
}

/// The TD errors of the sub-actions taken, one `[B, 1]` tensor per branch:
/// `Q_d(s_b, a_{b,d}) - y_b`. `q[d]` is `[B, n_d]`, `actions` is `[B, N]`, `y` is `[B, 1]`.
pub fn td_errors(q: &[Tensor<2>], actions: Tensor<2, Int>, y: Tensor<2>) -> Vec<Tensor<2>> {
    q.iter()
        .enumerate()
        .map(|(d, q_d)| q_d.clone().gather(1, actions.clone().narrow(1, d, 1)) - y.clone())
        .collect()
}

/// The BDQ loss of the TD errors `e[d]` (`[B, 1]` per branch, [`td_errors`]):
/// `(1/N) sum_d mean_b l(e_{b,d})` with `l` the squared error or Huber. A one-element tensor.
pub fn loss_of_errors(errors: &[Tensor<2>], loss: TdLoss) -> Tensor<1> {
    let n = errors.len();
    let total = errors
        .iter()
        .map(|e| per_sample_loss(e.clone(), loss).mean())
        .reduce(|a, b| a + b)
        .expect("at least one branch");
    total.div_scalar(n as f32)
}

/// The BDQ loss of a matrix of TD errors `[N, B]` (or `[B, N]`): the mean of `l(e)` over every
/// entry, which, every branch having the same `B` errors, is [`loss_of_errors`]'s
/// `(1/N) sum_d mean_b l(e_{b,d})`. A one-element tensor.
pub fn loss_of_error_matrix(errors: Tensor<2>, loss: TdLoss) -> Tensor<1> {
    per_sample_loss(errors, loss).mean()
}

/// `l(e)` elementwise: the squared error or Huber.
fn per_sample_loss(e: Tensor<2>, loss: TdLoss) -> Tensor<2> {
    match loss {
        TdLoss::Squared => e.square(),
        TdLoss::Huber(delta) => {
            let abs = e.abs();
            let quad = abs.clone().clamp_max(delta);
            quad.clone().square().mul_scalar(0.5) + (abs - quad).mul_scalar(delta)
        }
    }
}

/// DQfD's large-margin loss (Hester et al. 2018, eq. 2) on rows of demonstrations, per
/// branch: `J_E = max_a [Q_d(s, a) + l(a_E, a)] - Q_d(s, a_E)` with `l(a_E, a) = margin` for
/// `a != a_E` and 0 for `a = a_E`, so that it is zero once the demonstrator's sub-action
/// leads every other by the margin; mean over the rows, then over the branches. `q[d]` is
/// `[R, n_d]` (the demonstration rows), `actions` the demonstrator's sub-actions, `[R][N]`
/// row-major; `allowed[d][a]` (if given) leaves disqualified sub-actions out of the max. A
/// one-element tensor.
pub fn margin_loss(
    q: &[Tensor<2>],
    actions: &[i64],
    margin: f32,
    allowed: Option<&[Vec<bool>]>,
) -> Tensor<1> {
    let dims = q.len();
    let total = q
        .iter()
        .enumerate()
        .map(|(d, q_d)| {
            let [rows, n] = q_d.dims();
            let mut l = vec![margin; rows * n];
            for r in 0..rows {
                let a_e = actions[r * dims + d] as usize;
                l[r * n + a_e] = 0.0;
                if let Some(mask) = allowed {
                    for (a, &ok) in mask[d].iter().enumerate() {
                        if !ok && a != a_e {
                            l[r * n + a] = -1e9;
                        }
                    }
                }
            }
            let l = Tensor::<2>::from_data(TensorData::new(l, [rows, n]), &q_d.device());
            let a_e: Vec<i64> = (0..rows).map(|r| actions[r * dims + d]).collect();
            let a_e = Tensor::<2, Int>::from_data(TensorData::new(a_e, [rows, 1]), &q_d.device());
            let best = (q_d.clone() + l).max_dim(1);
            (best - q_d.clone().gather(1, a_e)).mean()
        })
        .reduce(|a, b| a + b)
        .expect("at least one branch");
    total.div_scalar(dims as f32)
}

/// The BDQ loss: `(1/N) sum_d mean_b l(Q_d(s_b, a_{b,d}) - y_b)` with `l` the squared error or
/// Huber ([`td_errors`] then [`loss_of_errors`]).
///
/// `q[d]` is `[B, n_d]`, `actions` is `[B, N]` (sub-action indices), `y` is `[B, 1]`. Returns a
/// one-element tensor.
pub fn branch_loss(
    q: &[Tensor<2>],
    actions: Tensor<2, Int>,
    y: Tensor<2>,
    loss: TdLoss,
) -> Tensor<1> {
    loss_of_errors(&td_errors(q, actions, y), loss)
}

/// What the learning steps since the last [`Learner::take_learn_stats`] did, for the
/// training log (issue 22).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LearnStats {
    /// Learning steps counted.
    pub updates: u64,
    /// Sum over them of the mean `|TD error|` (over the batch and branches).
    pub td_abs_sum: f64,
    /// Sum over them of the global gradient norm before clipping.
    pub grad_norm_sum: f64,
}

impl LearnStats {
    /// Mean `|TD error|` per learning step (`None` without one).
    pub fn mean_td_error(&self) -> Option<f32> {
        (self.updates > 0).then(|| (self.td_abs_sum / self.updates as f64) as f32)
    }

    /// Mean gradient norm per learning step (`None` without one).
    pub fn mean_grad_norm(&self) -> Option<f32> {
        (self.updates > 0).then(|| (self.grad_norm_sum / self.updates as f64) as f32)
    }

    /// The sums of `self` and `other`.
    pub fn plus(self, other: LearnStats) -> LearnStats {
        LearnStats {
            updates: self.updates + other.updates,
            td_abs_sum: self.td_abs_sum + other.td_abs_sum,
            grad_norm_sum: self.grad_norm_sum + other.grad_norm_sum,
        }
    }
}

/// JSON written next to a checkpoint.
#[derive(Serialize, Deserialize)]
struct BdqMeta {
    format: String,
    net: BranchingNetConfig,
    bdq: BdqConfig,
    steps: u64,
    episodes: u64,
    updates: u64,
    /// The action mask, if any (absent from checkpoints of unmasked learners).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    mask: Option<Vec<Vec<bool>>>,
    /// Whether the network carries NoisyNet's noise scales (absent: false), read by
    /// [`BranchingQNet::load`] too.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    noisy: bool,
}

const META_FORMAT: &str = "robocluster-bdq/1";

/// What a resumable checkpoint holds beyond the model checkpoint: the rest of the learner's
/// future. Written as postcard followed by the CRC-32 of those bytes (little-endian).
#[derive(Serialize, Deserialize)]
struct ResumeState {
    format: String,
    adam: AdamState,
    memory: ReplayMemory,
    explore_rng: Rng,
    replay_rng: Rng,
}

const RESUME_FORMAT: &str = "robocluster-bdq-resume/1";

/// Step 3.2's online argmax (eq. 14): each branch's best allowed sub-action of `policy` on
/// the next states `next` (`[B, inputs]`), `[N, B, 1]`, with the head layers' `noise` if any.
/// The padding and the masked sub-actions are excluded by one mask.
fn next_argmax(
    policy: &BranchingQNet,
    next: Tensor<2>,
    mask: Option<&[Vec<bool>]>,
    noise: Option<&net::HeadNoise>,
    plain: &Device,
) -> Tensor<3, Int> {
    let [b, _] = next.dims();
    let (n, width) = (policy.sub_actions().len(), policy.padded_width());
    let excluded = policy.padding_mask(mask, plain).expand([n, b, width]);
    policy
        .q_padded_noisy(next, 1.0, noise)
        .mask_fill(excluded, f32::NEG_INFINITY)
        .argmax(2)
}

/// A host buffer of the batch as a `shape` tensor on `device`.
fn host_tensor(v: &[f32], shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::<2>::from_data(TensorData::new(v.to_vec(), shape), device)
}

/// The target network's file of the resumable checkpoint at `path`.
fn target_path(path: &Path) -> std::path::PathBuf {
    path.with_extension("target.bpk")
}

/// The optimizer, memory and generators' file of the resumable checkpoint at `path`.
fn resume_path(path: &Path) -> std::path::PathBuf {
    path.with_extension("resume")
}

/// The BDQ learner: online and target branching dueling networks, Adam, replay memory and the
/// exploration state. See the module documentation for the algorithm.
pub struct Bdq {
    config: BdqConfig,
    net_config: BranchingNetConfig,
    /// Autodiff device the online network trains on.
    device: Device,
    /// The same device without autodiff (target network, acting, targets).
    plain: Device,
    online: BranchingQNet,
    /// A no-autodiff snapshot of `online` for acting and for the online argmax of eq. 14;
    /// `None` after each optimizer step until needed.
    acting: Option<BranchingQNet>,
    target: BranchingQNet,
    optim: Adam,
    memory: ReplayMemory,
    /// The n-step windows of the running episode (`None` for 1-step returns).
    n_step: Option<NStep>,
    /// The replay memory's priorities (`None`: uniform replay).
    priorities: Option<SumTree>,
    /// Scratch of a prioritized draw: the slots and their probabilities.
    slots: Vec<usize>,
    probs: Vec<f64>,
    /// The demonstrations ([`DemoConfig`]), kept for the whole run.
    demos: Option<ReplayMemory>,
    batch: Batch,
    explore_rng: Rng,
    replay_rng: Rng,
    explore: Vec<bool>,
    greedy: Vec<usize>,
    /// Allowed sub-actions per branch (`None`: all), and their indices per branch.
    mask: Option<Vec<Vec<bool>>>,
    allowed: Vec<Vec<usize>>,
    steps: u64,
    episodes: u64,
    updates: u64,
    /// Diagnostics of the learning steps since the last `take_learn_stats` (not state).
    stats: LearnStats,
    /// Whether a learning step runs the target network's pass on a second thread (not
    /// state: no number depends on it; [`Bdq::set_threads`]).
    threads: Threads,
}

impl std::fmt::Debug for Bdq {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bdq")
            .field("config", &self.config)
            .field("net", &self.net_config)
            .field("steps", &self.steps)
            .field("episodes", &self.episodes)
            .field("updates", &self.updates)
            .finish_non_exhaustive()
    }
}

impl Bdq {
    /// A learner for states of `state_len` values and the given sub-actions per dimension, on
    /// `device` (autodiff is enabled on it if it is not already; `Device::flex()` is the
    /// pure-Rust CPU device).
    pub fn new(
        config: BdqConfig,
        state_len: usize,
        sub_actions: &[usize],
        device: &Device,
    ) -> Result<Self, NetError> {
        if let Some(why) = config.problem(sub_actions.len()) {
            return Err(NetError::Invalid(why));
        }
        let net_config = config.net_config(state_len, sub_actions);
        let device = device.clone().autodiff();
        let plain = device.clone().without_autodiff();
        let mut online = net_config.init_with(derive_seed(config.seed, 0), config.init, &device)?;
        if let Some(sigma_0) = config.exploration.noisy_sigma_0() {
            online = online.with_noise_scales(sigma_0);
        }
        let target = online.valid();
        let adam = AdamConfig::new(config.adam_epsilon, config.grad_clip_norm);
        let dims = sub_actions.len();
        Ok(Bdq {
            memory: ReplayMemory::new(config.memory_capacity, state_len, dims),
            n_step: (config.n_step > 1)
                .then(|| NStep::new(config.n_step, config.gamma, state_len, dims)),
            priorities: (!config.priority.is_uniform())
                .then(|| SumTree::new(config.memory_capacity)),
            slots: vec![0; config.batch_size],
            probs: vec![0.0; config.batch_size],
            demos: None,
            batch: Batch::new(config.batch_size, state_len, dims),
            explore_rng: Rng::new(derive_seed(config.seed, 1)),
            replay_rng: Rng::new(derive_seed(config.seed, 2)),
            explore: vec![false; dims],
            greedy: vec![0; dims],
            mask: None,
            allowed: Vec::new(),
            optim: Adam::new(adam),
            online,
            acting: None,
            target,
            device,
            plain,
            net_config,
            config,
            steps: 0,
            episodes: 0,
            updates: 0,
            stats: LearnStats::default(),
            threads: Threads::default(),
        })
    }

    /// A learner sized for `env`, on the Flex (pure-Rust CPU) device.
    pub fn for_env<E: Env + ?Sized>(config: BdqConfig, env: &E) -> Result<Self, NetError> {
        Self::new(config, env.state_len(), env.sub_actions(), &Device::flex())
    }

    /// The settings.
    pub fn config(&self) -> &BdqConfig {
        &self.config
    }

    /// The network sizes.
    pub fn net_config(&self) -> &BranchingNetConfig {
        &self.net_config
    }

    /// Learning steps taken so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The replay memory.
    pub fn memory(&self) -> &ReplayMemory {
        &self.memory
    }

    /// Restrict every choice to allowed sub-actions (see "Action masks" in the module
    /// documentation): `mask[d][a]` says whether sub-action `a` of branch `d` may be taken;
    /// `None` allows everything. Fails if the shape is not the network's or if a branch
    /// allows nothing.
    pub fn set_action_mask(&mut self, mask: Option<Vec<Vec<bool>>>) -> Result<(), NetError> {
        let Some(mask) = mask else {
            self.mask = None;
            self.allowed.clear();
            return Ok(());
        };
        let n = &self.net_config.sub_actions;
        if mask.len() != n.len() || mask.iter().zip(n).any(|(m, &n)| m.len() != n) {
            return Err(NetError::Invalid(format!(
                "action mask shape {:?}, sub-actions {n:?}",
                mask.iter().map(Vec::len).collect::<Vec<_>>()
            )));
        }
        if let Some(d) = mask.iter().position(|m| !m.contains(&true)) {
            return Err(NetError::Invalid(format!(
                "action mask allows no sub-action in branch {d}"
            )));
        }
        self.allowed = mask
            .iter()
            .map(|m| (0..m.len()).filter(|&a| m[a]).collect())
            .collect();
        self.mask = Some(mask);
        Ok(())
    }

    /// The action mask, if any: `mask[d][a]` is whether sub-action `a` of branch `d` is
    /// allowed.
    pub fn action_mask(&self) -> Option<&[Vec<bool>]> {
        self.mask.as_deref()
    }

    /// The online network, on the autodiff device.
    pub fn online(&self) -> &BranchingQNet {
        &self.online
    }

    /// The target network (no autodiff).
    pub fn target(&self) -> &BranchingQNet {
        &self.target
    }

    /// The online network without autodiff: what acts, what is evaluated and exported
    /// ([`BranchingQNet::layers`]). Cached until the next learning step.
    pub fn policy(&mut self) -> &BranchingQNet {
        acting_snapshot(&mut self.acting, &self.online)
    }

    /// Whether the learning steps may use a second thread ([`Threads`]; no number depends
    /// on it). With two, the target network's forward pass on `s'` (eq. 14's evaluation),
    /// which depends on nothing else in the step, runs on a scoped thread of its own beside
    /// the online network's two passes (eq. 14's argmax on `s'`, eq. 13 on `s` with its
    /// graph). It reads only the target network, which the step does not change, and its
    /// noise (NoisyNet) is drawn before it starts, in the same order
    /// (`tests::second_thread_changes_no_bit`).
    ///
    /// Only the target pass moves: the online network's passes stay on the learner's
    /// thread, because the optimizer then writes the parameters those passes read, and the
    /// cache traffic of parameters read on one core and written on the other cost more than
    /// the overlap saved (docs/PERFORMANCE.md, "The target network's pass on the second
    /// core, and the sub-agents split").
    pub fn set_threads(&mut self, threads: Threads) {
        self.threads = threads;
    }

    /// One learning step on a batch drawn from the replay memory (step 3 of the module
    /// documentation). Returns the loss before the update.
    ///
    /// # Panics
    ///
    /// If the replay memory is empty.
    pub fn learn_step(&mut self) -> f32 {
        let b = self.batch.size();
        // 3.1 a batch, copied into the preallocated host buffers; demonstration rows last
        // (all of them while the replay memory is empty: pre-training).
        let k = match &self.demos {
            Some(_) if self.memory.is_empty() => b,
            Some(_) => self.config.demo.demo_rows(b),
            None => 0,
        };
        let weights = match &self.priorities {
            Some(tree) if k < b => {
                // Prioritized replay: stratified draws by priority, importance weights (demo
                // rows weigh 1).
                let (slots, probs) = (&mut self.slots[..b - k], &mut self.probs[..b - k]);
                tree.sample(&mut self.replay_rng, self.memory.len(), slots, probs);
                self.memory.fill_rows(&mut self.batch, 0..b - k, slots);
                let beta = self.config.priority.beta(self.episodes);
                let mut w = importance_weights(probs, self.memory.len(), beta);
                w.resize(b, 1.0);
                Some(w)
            }
            _ => {
                if k < b {
                    self.memory
                        .sample_rows_into(&mut self.replay_rng, &mut self.batch, 0..b - k);
                }
                None
            }
        };
        if let Some(demos) = self.demos.as_ref().filter(|_| k > 0) {
            demos.sample_rows_into(&mut self.replay_rng, &mut self.batch, b - k..b);
        }
        let (loss, row_td) = self.learn_on_batch(k, weights.as_deref());
        // New priorities of the replay rows drawn: their mean |TD error| over the branches.
        let (alpha, eps) = (self.config.priority.alpha, self.config.priority.epsilon);
        if let (Some(tree), Some(row_td)) = (&mut self.priorities, row_td) {
            for (&slot, &td) in self.slots[..b - k].iter().zip(&row_td) {
                tree.set(slot, td as f64 + eps, alpha);
            }
        }
        loss
    }

    /// Steps 3.2 to 3.5 on the batch in `self.batch`, whose last `demo_rows` rows are
    /// demonstrations (the large-margin loss of [`margin_loss`] is added on them). With
    /// `weights` (prioritized replay's importance weights, one per row) each row's TD loss is
    /// weighted, and each row's mean `|TD error|` over the branches before the update comes
    /// back too.
    fn learn_on_batch(
        &mut self,
        demo_rows: usize,
        weights: Option<&[f32]>,
    ) -> (f32, Option<Vec<f32>>) {
        let (loss, abs_td, row_td) = self.batch_loss(demo_rows, weights);
        let row_td = row_td.map(|t| net::tensor_to_vec(t.into_data()));

        // 3.5 backward, per-parameter norm clipping and Adam (`super::adam`). The loss's value
        // is read and its graph dropped, and so is the acting snapshot, before the step: both
        // share the parameters' buffers, which Adam then updates in place instead of copying.
        let mut grads = GradientsParams::from_grads(loss.backward(), &self.online);
        let loss = loss.into_scalar::<f32>();
        self.acting = None;
        let online = std::mem::replace(&mut self.online, self.target.clone());
        let rate = self
            .config
            .lr_decay
            .rate(self.config.learning_rate, self.episodes);
        self.online = self.optim.step(rate, online, &mut grads);
        self.updates += 1;
        self.stats = self.stats.plus(LearnStats {
            updates: 1,
            td_abs_sum: abs_td.into_scalar::<f32>() as f64,
            grad_norm_sum: self.optim.last_grad_norm() as f64,
        });
        (loss, row_td)
    }

    /// Steps 3.2 to 3.4 on the batch in `self.batch`: the loss (on the autodiff device, the
    /// online network's graph attached) and the mean `|TD error|` (detached). With `weights`
    /// (one per row), each row's TD loss is weighted by it, and each row's mean `|TD error|`
    /// over the branches comes back too (`[1, B]`, detached).
    fn batch_loss(
        &mut self,
        demo_rows: usize,
        weights: Option<&[f32]>,
    ) -> (Tensor<1>, Tensor<1>, Option<Tensor<2>>) {
        let (b, sl, dims) = (self.batch.size(), self.batch.state_len(), self.batch.dims());
        // The three forward passes' noise (NoisyNet; `None` otherwise), drawn in one order
        // whichever thread runs which pass: eq. 14's online argmax, its target evaluation,
        // eq. 13's online pass.
        let (online_noise, target_noise) = (self.draw_noise(), self.draw_noise());
        let noise = self.draw_noise();
        let next = host_tensor(&self.batch.next_states, [b, sl], &self.plain);
        let states = host_tensor(&self.batch.states, [b, sl], &self.device);
        // 3.3 eq. 13 with the trunk's gradient scaled by 1/(N+1), padded form.
        let scale = if self.config.scale_trunk_gradient {
            net::trunk_gradient_scale(dims)
        } else {
            1.0
        };
        // 3.2 eq. 14's passes on s' (the online argmax over allowed sub-actions, the target's
        // evaluation; no gradient) and 3.3's online pass on s, the target's on a second
        // thread if allowed; both networks in the padded form, Q-values `[N, B, W]`.
        let target = &self.target;
        let target_pass = |next: Tensor<2>| target.q_padded_noisy(next, 1.0, target_noise.as_ref());
        let (online, mask, plain) = (&self.online, self.mask.as_deref(), &self.plain);
        let policy = acting_snapshot(&mut self.acting, online);
        let online_passes = |next: Tensor<2>| {
            let best = next_argmax(policy, next, mask, online_noise.as_ref(), plain);
            (best, online.q_padded_noisy(states, scale, noise.as_ref()))
        };
        let (target_q, (best, q)) = if self.threads.two() {
            std::thread::scope(|scope| {
                let next_target = next.clone();
                let target_q = scope.spawn(move || target_pass(next_target));
                let online = online_passes(next);
                let target_q = target_q
                    .join()
                    .unwrap_or_else(|e| std::panic::resume_unwind(e));
                (target_q, online)
            })
        } else {
            let online = online_passes(next.clone());
            (target_pass(next), online)
        };
        let y = self.td_target(target_q, best, demo_rows);

        // 3.4 the loss of the sub-actions taken, mean over the batch then over branches (one
        // mean over the `[N, B]` errors: every branch has B of them).
        let mut taken = vec![0i64; dims * b];
        for (row, a) in self.batch.actions.chunks_exact(dims).enumerate() {
            for (d, &a_d) in a.iter().enumerate() {
                taken[d * b + row] = a_d;
            }
        }
        let taken = Tensor::<3, Int>::from_data(TensorData::new(taken, [dims, b, 1]), &self.device);
        let errors = q.clone().gather(2, taken).reshape([dims, b]) - y.reshape([1, b]);
        let abs_td = errors.clone().detach().abs().mean();
        let (mut loss, row_td) = match weights {
            None => (loss_of_error_matrix(errors, self.config.loss), None),
            Some(w) => {
                let row_td = errors.clone().detach().abs().mean_dim(0);
                let w = host_tensor(w, [1, b], &self.device);
                let weighted = per_sample_loss(errors, self.config.loss) * w;
                (weighted.mean(), Some(row_td))
            }
        };
        let demo = &self.config.demo;
        if demo_rows > 0 && demo.margin_weight > 0.0 {
            let k = demo_rows;
            let rows = self.online.unpad(q.narrow(1, b - k, k));
            let a_e = &self.batch.actions[(b - k) * dims..];
            let j_e = margin_loss(&rows, a_e, demo.margin, self.mask.as_deref());
            loss = loss + j_e.mul_scalar(demo.margin_weight);
        }

        (loss, abs_td, row_td)
    }

    /// Step 3.2 on the batch in `self.batch` (whose last `demo_rows` rows are
    /// demonstrations): the TD target `y`, `[B, 1]`, on the device without autodiff, from the
    /// target network's padded Q-values on `s'` (`[N, B, W]`) and the online network's
    /// argmax there (`[N, B, 1]`, [`next_argmax`]): eq. 14, the mean over branches of the
    /// target's value of the online network's choice.
    fn td_target(&self, target_q: Tensor<3>, best: Tensor<3, Int>, demo_rows: usize) -> Tensor<2> {
        let (b, dims) = (self.batch.size(), self.batch.dims());
        let plain = &self.plain;
        let next_value = target_q.gather(2, best).sum_dim(0).reshape([b, 1]);
        let reward = host_tensor(&self.batch.rewards, [b, 1], plain);
        if self.config.n_step == 1 {
            let not_done = host_tensor(&self.batch.not_done, [b, 1], plain);
            reward + not_done * next_value.mul_scalar(self.config.gamma / dims as f32)
        } else {
            // n-step rows bootstrap with gamma^n, the demonstration rows (the last
            // `demo_rows`, 1-step transitions) with gamma.
            let g = self.config.gamma;
            let gn = g.powi(self.config.n_step as i32);
            let bootstrap: Vec<f32> = (0..b)
                .map(|row| {
                    let discount = if row < b - demo_rows { gn } else { g };
                    self.batch.not_done[row] * discount / dims as f32
                })
                .collect();
            reward + host_tensor(&bootstrap, [b, 1], plain) * next_value
        }
    }

    /// Keep `demos` as the run's demonstrations ([`DemoConfig`]); they must be transitions of
    /// this learner's state length and sub-actions.
    pub fn set_demonstrations(&mut self, demos: ReplayMemory) -> Result<(), NetError> {
        demos
            .validate(
                demos.capacity(),
                self.net_config.inputs,
                &self.net_config.sub_actions,
            )
            .map_err(|e| NetError::Invalid(format!("demonstrations: {}", e.0)))?;
        if demos.is_empty() {
            return Err(NetError::Invalid("demonstrations: none".into()));
        }
        self.demos = Some(demos);
        Ok(())
    }

    /// The demonstrations, if any.
    pub fn demonstrations(&self) -> Option<&ReplayMemory> {
        self.demos.as_ref()
    }

    /// Save a checkpoint: the online network with burn's recorder (burnpack, f32) at `path`,
    /// the configuration and counters as JSON at `path` with extension `.json`, each written
    /// atomically.
    pub fn save(&self, path: &Path) -> Result<(), NetError> {
        net::save_record(self.online.valid(), path)?;
        let meta = BdqMeta {
            format: META_FORMAT.to_string(),
            net: self.net_config.clone(),
            bdq: self.config.clone(),
            steps: self.steps,
            episodes: self.episodes,
            updates: self.updates,
            mask: self.mask.clone(),
            noisy: self.online.is_noisy(),
        };
        net::write_atomic(
            &path.with_extension("json"),
            &serde_json::to_vec_pretty(&meta)?,
        )
    }

    /// Load a checkpoint written by [`save`](Self::save) onto `device`: the network and the
    /// counters; the target network is a copy of the loaded network, the replay memory is
    /// empty and Adam starts afresh.
    pub fn load(path: &Path, device: &Device) -> Result<Self, NetError> {
        let meta_path = path.with_extension("json");
        let meta: BdqMeta = net::read_json(&meta_path)?;
        net::check_format(&meta_path, &meta.format, META_FORMAT)?;
        let mut bdq = Bdq::new(meta.bdq, meta.net.inputs, &meta.net.sub_actions, device)?;
        if bdq.net_config != meta.net {
            return Err(NetError::Invalid(
                "network sizes in the metadata disagree with the settings".into(),
            ));
        }
        bdq.online = net::load_record(bdq.online.clone(), path)?;
        bdq.target = bdq.online.valid();
        bdq.acting = None;
        bdq.steps = meta.steps;
        bdq.episodes = meta.episodes;
        bdq.updates = meta.updates;
        bdq.set_action_mask(meta.mask)?;
        Ok(bdq)
    }

    /// Save a *resumable* checkpoint: what [`save`](Self::save) writes, plus the target
    /// network (`path` with extension `target.bpk`) and the optimizer's moments, the replay
    /// memory and the exploration and replay generators (extension `resume`, postcard with a
    /// CRC-32), each file atomically. [`load_resumable`](Self::load_resumable) gives back a
    /// learner whose future is bit for bit this one's.
    pub fn save_resumable(&self, path: &Path) -> Result<(), NetError> {
        self.save(path)?;
        net::save_record(self.target.clone(), &target_path(path))?;
        let state = ResumeState {
            format: RESUME_FORMAT.into(),
            adam: self.optim.state().clone(),
            memory: self.memory.clone(),
            explore_rng: self.explore_rng.clone(),
            replay_rng: self.replay_rng.clone(),
        };
        write_sealed(&resume_path(path), &state)?;
        if let Some(tree) = &self.priorities {
            write_sealed(&priorities_path(path), tree)?;
        }
        match &self.demos {
            Some(d) => write_sealed(&demos_path(path), d),
            None => Ok(()),
        }
    }

    /// Load a checkpoint written by [`save_resumable`](Self::save_resumable) onto `device`,
    /// checking every part against the network it belongs to.
    pub fn load_resumable(path: &Path, device: &Device) -> Result<Self, NetError> {
        let mut bdq = Self::load(path, device)?;
        bdq.target = net::load_record(bdq.target.clone(), &target_path(path))?;
        let file = resume_path(path);
        let bad = |why: String| NetError::Invalid(format!("{}: {why}", file.display()));
        let mismatch = |why: super::StateMismatch| bad(why.0);
        let state: ResumeState = read_sealed(&file)?;
        net::check_format(&file, &state.format, RESUME_FORMAT)?;
        state
            .memory
            .validate(
                bdq.config.memory_capacity,
                bdq.net_config.inputs,
                &bdq.net_config.sub_actions,
            )
            .map_err(mismatch)?;
        state.adam.check(&bdq.online).map_err(mismatch)?;
        bdq.optim.set_state(state.adam);
        bdq.memory = state.memory;
        bdq.explore_rng = state.explore_rng;
        bdq.replay_rng = state.replay_rng;
        if bdq.priorities.is_some() {
            let file = priorities_path(path);
            let tree: SumTree = read_sealed(&file)?;
            tree.validate(bdq.config.memory_capacity)
                .map_err(|e| NetError::Invalid(format!("{}: {}", file.display(), e.0)))?;
            bdq.priorities = Some(tree);
        }
        let demos = demos_path(path);
        if demos.exists() {
            bdq.set_demonstrations(read_sealed(&demos)?)
                .map_err(|e| NetError::Invalid(format!("{}: {e}", demos.display())))?;
        }
        Ok(bdq)
    }
}

/// The priorities' file of the resumable checkpoint at `path` (only with prioritized
/// replay).
fn priorities_path(path: &Path) -> std::path::PathBuf {
    path.with_extension("priorities")
}

/// The demonstrations' file of the resumable checkpoint at `path` (only with
/// demonstrations).
fn demos_path(path: &Path) -> std::path::PathBuf {
    path.with_extension("demos")
}

/// Writes `value` as postcard followed by the CRC-32 of those bytes (little-endian),
/// atomically.
fn write_sealed<T: Serialize>(file: &Path, value: &T) -> Result<(), NetError> {
    let mut bytes = postcard::to_allocvec(value)
        .map_err(|e| NetError::Invalid(format!("encoding {}: {e}", file.display())))?;
    let crc = robocluster_firmware::format::crc32(&bytes);
    bytes.extend_from_slice(&crc.to_le_bytes());
    net::write_atomic(file, &bytes)
}

/// Reads what [`write_sealed`] wrote, the CRC checked first.
fn read_sealed<T: serde::de::DeserializeOwned>(file: &Path) -> Result<T, NetError> {
    let bad = |why: String| NetError::Invalid(format!("{}: {why}", file.display()));
    let bytes = net::read_file(file)?;
    let Some((payload, crc)) = bytes.split_last_chunk::<4>() else {
        return Err(bad("shorter than its CRC".into()));
    };
    if robocluster_firmware::format::crc32(payload) != u32::from_le_bytes(*crc) {
        return Err(bad("CRC mismatch: the file is corrupt".into()));
    }
    postcard::from_bytes(payload).map_err(|e| bad(format!("cannot decode: {e}")))
}

impl Bdq {
    /// Boltzmann's temperature now (`None` for epsilon-greedy exploration): the epsilon
    /// schedule's decay sets how far along it is.
    fn temperature(&self) -> Option<f64> {
        let progress = self.config.epsilon.progress(self.steps, self.episodes);
        self.config.exploration.temperature(progress)
    }

    /// Fresh NoisyNet noise for the head layers from the exploration generator, `None`
    /// without noisy exploration (and then no draw).
    fn draw_noise(&mut self) -> Option<net::HeadNoise> {
        self.config.exploration.noisy_sigma_0()?;
        Some(net::HeadNoise::draw(
            &self.net_config,
            &mut self.explore_rng,
        ))
    }
}

impl Learner for Bdq {
    fn state_len(&self) -> usize {
        self.net_config.inputs
    }

    fn sub_actions(&self) -> &[usize] {
        &self.net_config.sub_actions
    }

    /// Epsilon-greedy action for `state` at the current epsilon, each branch exploring
    /// independently (step 1 of the module documentation).
    fn act(&mut self, state: &[f32], action: &mut [usize]) {
        assert_eq!(
            action.len(),
            self.explore.len(),
            "one sub-action per branch"
        );
        if self.config.exploration.noisy_sigma_0().is_some() {
            let noise = self.draw_noise();
            let net = acting_snapshot(&mut self.acting, &self.online);
            let q = net.q_values_noisy(state, 1, noise.as_ref());
            greedy_from_q_masked(
                &q,
                &self.net_config.sub_actions,
                self.mask.as_deref(),
                action,
            );
            return;
        }
        if let Some(tau) = self.temperature() {
            let net = acting_snapshot(&mut self.acting, &self.online);
            let q = net.q_values(state, 1);
            let sub_actions = &self.net_config.sub_actions;
            let mask = self.mask.as_deref();
            boltzmann_draw(&q, sub_actions, mask, tau, &mut self.explore_rng, action);
            return;
        }
        let (step, episodes) = (self.steps, self.episodes);
        let shared = &self.config.epsilon;
        let mut any_greedy = false;
        match self.config.exploration {
            Exploration::PerBranch => {
                // Branch `d`'s own schedule, or the shared one (`Bdq::new` admits
                // `branch_epsilon` only empty or with one schedule per branch).
                let schedules = &self.config.branch_epsilon;
                for (d, e) in self.explore.iter_mut().enumerate() {
                    let eps = schedules.get(d).unwrap_or(shared).value(step, episodes);
                    *e = self.explore_rng.chance(f64::from(eps));
                    any_greedy |= !*e;
                }
            }
            Exploration::Joint => {
                let eps = f64::from(shared.value(step, episodes));
                let explore = self.explore_rng.chance(eps);
                self.explore.fill(explore);
                any_greedy = !explore;
            }
            Exploration::Boltzmann { .. } | Exploration::Noisy { .. } => {
                unreachable!("drawn above")
            }
        }
        if any_greedy {
            let mut greedy = std::mem::take(&mut self.greedy);
            self.act_greedy(state, &mut greedy);
            self.greedy = greedy;
        }
        let sub_actions = &self.net_config.sub_actions;
        for d in 0..action.len() {
            action[d] = if !self.explore[d] {
                self.greedy[d]
            } else if self.mask.is_some() {
                let allowed = &self.allowed[d];
                allowed[self.explore_rng.below(allowed.len() as u64) as usize]
            } else {
                self.explore_rng.below(sub_actions[d] as u64) as usize
            };
        }
    }

    /// Record one iteration's transition (steps 2 to 4 of the module documentation): store
    /// it, learn if due, copy the target network if due. Returns the loss if a learning step
    /// ran.
    fn observe(&mut self, t: Transition<'_>) -> Option<f32> {
        let slot = self.memory.next_slot();
        let stored = match &mut self.n_step {
            Some(acc) => acc.push(t, &mut self.memory),
            None => {
                self.memory.push(t);
                1
            }
        };
        if let Some(tree) = &mut self.priorities {
            // New transitions get the largest priority seen so far.
            let (p, alpha) = (tree.max_priority(), self.config.priority.alpha);
            for j in 0..stored {
                tree.set((slot + j) % self.memory.capacity(), p, alpha);
            }
        }
        self.steps += 1;
        let ready = self.steps >= self.config.learning_starts as u64
            && self.memory.len() >= self.config.batch_size;
        let loss = (ready && self.steps % self.config.train_every.max(1) == 0).then(|| {
            let n = self.config.gradient_steps.max(1);
            let sum: f32 = (0..n).map(|_| self.learn_step()).sum();
            if n == 1 {
                sum
            } else {
                sum / n as f32
            }
        });
        if target_update_due(&self.config, self.steps) {
            self.target = self.online.valid();
        }
        loss
    }

    fn set_demonstrations(&mut self, demos: &ReplayMemory) -> Result<(), NetError> {
        Bdq::set_demonstrations(self, demos.clone())
    }

    /// DQfD's pre-training: [`DemoConfig::pretrain_steps`] learning steps on the
    /// demonstrations alone, the target network copied on the schedule of
    /// [`target_update_due`] counted in these steps. Environment steps and epsilon do not
    /// move. Returns the mean loss (`None` without demonstrations or steps). Call it before
    /// the first mission (while the replay memory is empty).
    fn pretrain(&mut self) -> Option<f32> {
        let n = self.config.demo.pretrain_steps;
        if self.demos.is_none() || n == 0 {
            return None;
        }
        let b = self.batch.size();
        let mut sum = 0.0;
        for step in 1..=n {
            if let Some(demos) = &self.demos {
                demos.sample_rows_into(&mut self.replay_rng, &mut self.batch, 0..b);
            }
            sum += self.learn_on_batch(b, None).0;
            if target_update_due(&self.config, step) {
                self.target = self.online.valid();
            }
        }
        self.target = self.online.valid();
        Some(sum / n as f32)
    }

    /// The shared schedule's rate; with [`BdqConfig::branch_epsilon`], the mean of the
    /// branches' rates (what the training log reports); 0 with noisy exploration.
    fn epsilon(&self) -> f32 {
        if self.config.exploration.noisy_sigma_0().is_some() {
            return 0.0;
        }
        let (step, episodes) = (self.steps, self.episodes);
        let schedules = &self.config.branch_epsilon;
        if schedules.is_empty() {
            return self.config.epsilon.value(step, episodes);
        }
        let sum: f32 = schedules.iter().map(|e| e.value(step, episodes)).sum();
        sum / schedules.len() as f32
    }

    fn steps(&self) -> u64 {
        self.steps
    }

    fn episodes(&self) -> u64 {
        self.episodes
    }

    /// Counts the episode; an episode cut without a terminal state leaves n-step windows
    /// pending, which are dropped ([`NStep`]).
    fn finish_episode(&mut self) {
        self.episodes += 1;
        if let Some(acc) = &mut self.n_step {
            acc.clear();
        }
    }

    /// `derive_seed(seed, 3)`: episode `k` of the learner's life is reset with seed
    /// `derive_seed(derive_seed(seed, 3), k)`.
    fn episode_seed_root(&self) -> u64 {
        derive_seed(self.config.seed, 3)
    }

    fn max_episode_steps(&self) -> usize {
        self.config.max_episode_steps
    }

    fn save_model(&self, dir: &Path, name: &str) -> Result<(), NetError> {
        self.save(&dir.join(format!("{name}.bpk")))
    }

    fn save_state(&self, dir: &Path) -> Result<(), NetError> {
        self.save_resumable(&dir.join("learner.bpk"))
    }

    /// Greedy actions: `action[d] = argmax_a Q_d(state, a)` for every row (over the allowed
    /// sub-actions if there is a mask), from one forward pass at batch `rows`.
    fn act_greedy_batch(&mut self, states: &[f32], action: &mut [usize]) {
        // `policy()`'s snapshot, borrowed beside the mask.
        let net = acting_snapshot(&mut self.acting, &self.online);
        greedy_batch(net, states, self.mask.as_deref(), action);
    }

    fn health(&mut self, probe: &[f32]) -> NetHealth {
        let batch = probe.len() / self.net_config.inputs.max(1);
        self.policy().health(probe, batch)
    }

    fn take_learn_stats(&mut self) -> LearnStats {
        std::mem::take(&mut self.stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rl::learner::train;
    use crate::rl::net::tests::tiny;
    use crate::rl::net::{tensor_to_vec, LayerWeights};
    use crate::rl::synthetic::SyntheticBandits;

    fn t2(v: &[f32], shape: [usize; 2], d: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(v.to_vec(), shape), d)
    }

    /// The tiny network of the net tests (the online network here) and a variant (the target
    /// network): value out `1 * v + 0`, branch 1 out `[g, 2g]`.
    fn tiny_pair(d: &Device) -> (BranchingQNet, BranchingQNet) {
        let (config, layers) = tiny();
        let online = BranchingQNet::from_layers(config.clone(), &layers, d).unwrap();
        let mut t: Vec<LayerWeights> = layers;
        t[2].weight = vec![1.0];
        t[2].bias = vec![0.0];
        t[4].weight = vec![1.0, 2.0];
        let target = BranchingQNet::from_layers(config, &t, d).unwrap();
        (online, target)
    }

    /// Eq. 14 by hand. Next states s'_0 = [1, 2], s'_1 = [3, 0].
    ///
    /// Online: s'_0 -> Q_1 = [10, 4], Q_2 = [6, 6, 9]: argmax (0, 2);
    ///         s'_1 -> h = [3, 3.5], V = 14, Q_1 = [17, 11], Q_2 = [13, 16.5, 12.5]: (0, 1).
    /// Target: s'_0 -> h = [3, 0], V = 3, A_1 = [3, 6] -> Q_1 = [1.5, 4.5],
    ///                A_2 = [0, 0, 3] -> Q_2 = [2, 2, 5];  picks 1.5 and 5: mean 3.25
    ///         s'_1 -> V = 6.5, A_1 = [3, 6] -> Q_1 = [5, 8],
    ///                A_2 = [3.5, 7, 3] -> Q_2 = [5.5, 9, 5]; picks 5 and 9: mean 7.
    /// (Double Q matters: the target's own max in branch 1 would give 4.5 and 8.)
    /// r = [1, -1], gamma = 0.5: y = [1 + 0.5 * 3.25, -1 + 0.5 * 7] = [2.625, 2.5];
    /// with s'_1 terminal, y_1 = -1.
    #[test]
    fn eq14_mean_double_q_target_by_hand() {
        let d = Device::flex();
        let (online, target) = tiny_pair(&d);
        let next = t2(&[1.0, 2.0, 3.0, 0.0], [2, 2], &d);
        let on = online.forward(next.clone());
        let tg = target.forward(next);
        assert_eq!(
            tensor_to_vec(tg[0].clone().into_data()),
            vec![1.5, 4.5, 5.0, 8.0]
        );
        let r = t2(&[1.0, -1.0], [2, 1], &d);
        let y = mean_td_target(r.clone(), t2(&[1.0, 1.0], [2, 1], &d), 0.5, &on, &tg);
        assert_eq!(tensor_to_vec(y.into_data()), vec![2.625, 2.5]);
        let y = mean_td_target(r, t2(&[1.0, 0.0], [2, 1], &d), 0.5, &on, &tg);
        assert_eq!(tensor_to_vec(y.into_data()), vec![2.625, -1.0]);
    }

    /// The loss by hand, on the online tiny network. s_0 = [1, 2]: Q_1 = [10, 4],
    /// Q_2 = [6, 6, 9], actions (1, 0) -> 4, 6; s_1 = [3, 0]: Q_1 = [17, 11],
    /// Q_2 = [13, 16.5, 12.5], actions (0, 2) -> 17, 12.5; y = [2.625, 2.5].
    /// Errors: branch 1 [1.375, 14.5], branch 2 [3.375, 10].
    /// Squared: branch means (1.890625 + 210.25) / 2 = 106.0703125 and
    /// (11.390625 + 100) / 2 = 55.6953125, mean 80.8828125.
    /// Huber(2): branch 1 (0.9453125 + 2 * 13.5) / 2 = 13.97265625, branch 2
    /// (2 * 2.375 + 2 * 9) / 2 = 11.375, mean 12.673828125.
    #[test]
    fn loss_by_hand() {
        let d = Device::flex();
        let (online, _) = tiny_pair(&d);
        let q = online.forward(t2(&[1.0, 2.0, 3.0, 0.0], [2, 2], &d));
        let actions = Tensor::<2, Int>::from_data(TensorData::new(vec![1i64, 0, 0, 2], [2, 2]), &d);
        let y = t2(&[2.625, 2.5], [2, 1], &d);
        let l = branch_loss(&q, actions.clone(), y.clone(), TdLoss::Squared).into_scalar::<f32>();
        assert!((l - 80.882_81).abs() < 1e-4, "{l}");
        let l = branch_loss(&q, actions, y, TdLoss::Huber(2.0)).into_scalar::<f32>();
        assert!((l - 12.673_828).abs() < 1e-5, "{l}");
    }

    /// The padded learning step (issue 15: both networks on `s'` in the padded form, one mask
    /// for the padding and the action mask, the loss as one mean over the `[N, B]` TD errors)
    /// gives the loss and the gradient of every parameter of the per-branch step it replaced
    /// (eq. 14 by [`mean_td_target`] with [`mask_q`], eq. 13 branch by branch, [`td_errors`]
    /// and [`loss_of_errors`]), within 1e-5: the reference BDQ with and without an action
    /// mask, squared and Huber losses, and a masked single-branch sub-agent of MA-T's size.
    /// The online and target networks differ (the target is the copy of iteration 40, the
    /// online network has learned 24 steps since).
    #[test]
    fn padded_learning_step_equals_per_branch() {
        use crate::rl::net::tests::{
            assert_gradients_close, gradients_of, per_branch_forward, random_states,
        };
        let reference_dims = vec![9, 9, 7, 7, 7, 7, 6];
        let mut mask: Vec<Vec<bool>> = reference_dims.iter().map(|&n| vec![true; n]).collect();
        mask[0][0] = false;
        mask[2]
            .iter_mut()
            .skip(1)
            .step_by(2)
            .for_each(|a| *a = false);
        mask[6][5] = false;
        let joint: Vec<bool> = (0..343).map(|j| j % 3 != 1).collect();
        let cases = [
            (reference_dims.clone(), None, TdLoss::Squared),
            (reference_dims, Some(mask), TdLoss::Huber(0.5)),
            (vec![343], Some(vec![joint]), TdLoss::Squared),
        ];
        for (case, (sub_actions, mask, loss)) in cases.into_iter().enumerate() {
            let config = BdqConfig {
                seed: 3 + case as u64,
                loss,
                ..BdqConfig::default()
            };
            let sl = 43;
            let mut bdq = Bdq::new(config.clone(), sl, &sub_actions, &Device::flex()).unwrap();
            bdq.set_action_mask(mask.clone()).unwrap();
            let mut rng = Rng::new(9 + case as u64);
            let mut a = vec![0usize; sub_actions.len()];
            for i in 0..64 {
                let s = random_states(1, sl, 1000 + i);
                let s2 = random_states(1, sl, 2000 + i);
                bdq.act(&s, &mut a);
                let r = rng.uniform(-1.0, 1.0) as f32;
                bdq.observe(Transition {
                    state: &s,
                    action: &a,
                    reward: r,
                    next_state: &s2,
                    done: i % 7 == 6,
                });
            }
            bdq.memory.sample_into(&mut bdq.replay_rng, &mut bdq.batch);
            let (padded, _, _) = bdq.batch_loss(0, None);
            // Importance weights scale each row's loss: all ones give the same loss, a
            // weight of 3 on every row three times it, and each row's |TD error| comes back.
            let ones = vec![1.0f32; bdq.batch.size()];
            let (w1, _, rows) = bdq.batch_loss(0, Some(&ones));
            let (w3, _, _) = bdq.batch_loss(0, Some(&vec![3.0f32; bdq.batch.size()]));
            let (p, w1, w3) = (
                padded.clone().into_scalar::<f32>(),
                w1.into_scalar::<f32>(),
                w3.into_scalar::<f32>(),
            );
            assert!((w1 - p).abs() <= 1e-6 * p.abs().max(1.0), "{w1} {p}");
            assert!((w3 - 3.0 * p).abs() <= 1e-5 * p.abs().max(1.0), "{w3} {p}");
            assert_eq!(rows.map(|r| r.dims()), Some([1, bdq.batch.size()]));

            let (b, dims) = (bdq.batch.size(), sub_actions.len());
            let (plain, ad) = (bdq.plain.clone(), bdq.device.clone());
            let next = t2(&bdq.batch.next_states, [b, sl], &plain);
            let policy = bdq.online.valid();
            let mut on = per_branch_forward(&policy, next.clone(), 1.0);
            if let Some(m) = &mask {
                on = on.into_iter().zip(m).map(|(q, m)| mask_q(q, m)).collect();
            }
            let tg = per_branch_forward(&bdq.target, next, 1.0);
            let r = t2(&bdq.batch.rewards, [b, 1], &plain);
            let nd = t2(&bdq.batch.not_done, [b, 1], &plain);
            let y = mean_td_target(r, nd, config.gamma, &on, &tg);
            let q = per_branch_forward(
                &bdq.online,
                t2(&bdq.batch.states, [b, sl], &ad),
                net::trunk_gradient_scale(dims),
            );
            let actions = Tensor::<2, Int>::from_data(
                TensorData::new(bdq.batch.actions.clone(), [b, dims]),
                &ad,
            );
            let reference = loss_of_errors(&td_errors(&q, actions, y), loss);

            let (lf, lr) = (
                padded.clone().into_scalar::<f32>(),
                reference.clone().into_scalar::<f32>(),
            );
            assert!(lr > 1e-3, "case {case}: a non-trivial loss {lr}");
            assert!(
                (lf - lr).abs() <= 1e-5 * lr.max(1.0),
                "case {case}: {lf} vs {lr}"
            );
            let gf = GradientsParams::from_grads(padded.backward(), &bdq.online);
            let gr = GradientsParams::from_grads(reference.backward(), &bdq.online);
            assert_gradients_close(
                &gradients_of(&bdq.online, &gf),
                &gradients_of(&bdq.online, &gr),
                1e-5,
            );
        }
    }

    /// The trunk's gradient is scaled by the given factor; the heads' are not.
    #[test]
    fn trunk_gradient_is_scaled() {
        let d = Device::flex().autodiff();
        let (config, layers) = tiny();
        let grads_for = |scale: f32| {
            let net = BranchingQNet::from_layers(config.clone(), &layers, &d).unwrap();
            let q = net.forward_scaled(t2(&[1.0, 2.0, 3.0, 0.0], [2, 2], &d), scale);
            let actions =
                Tensor::<2, Int>::from_data(TensorData::new(vec![1i64, 0, 0, 2], [2, 2]), &d);
            let y = t2(&[2.625, 2.5], [2, 1], &d);
            let mut g = branch_loss(&q, actions, y, TdLoss::Squared).backward();
            let gp = GradientsParams::from_module(&mut g, &net);
            let trunk = gp.get::<2>(net.trunk_param_id(0)).unwrap();
            let head = gp.get::<2>(net.value_out_param_id()).unwrap();
            (
                tensor_to_vec(trunk.into_data()),
                tensor_to_vec(head.into_data()),
            )
        };
        let (t1, h1) = grads_for(1.0);
        let (t3, h3) = grads_for(1.0 / 3.0);
        assert!(t1.iter().any(|&g| g.abs() > 1e-3), "{t1:?}");
        for (a, b) in t1.iter().zip(&t3) {
            assert!((a / 3.0 - b).abs() < 1e-5, "{t1:?} {t3:?}");
        }
        assert_eq!(h1, h3);
    }

    #[test]
    fn epsilon_schedule_is_linear_then_flat() {
        let e = EpsilonSchedule {
            start: 1.0,
            end: 0.1,
            decay_steps: 100,
            decay_episodes: 0,
        };
        assert_eq!(e.at(0), 1.0);
        assert!((e.at(50) - 0.55).abs() < 1e-6);
        assert_eq!(e.at(100), 0.1);
        assert_eq!(e.at(1000), 0.1);
    }

    #[test]
    fn config_defaults_are_table_vii_and_serialise() {
        let c = BdqConfig::default();
        assert_eq!(
            (
                c.learning_rate,
                c.gamma,
                c.target_update_every,
                c.memory_capacity,
                c.batch_size
            ),
            (1e-3, 0.95, 40, 256, 32)
        );
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<BdqConfig>(&json).unwrap(), c);
        let partial: BdqConfig = serde_json::from_str(r#"{"gamma": 0.9, "seed": 4}"#).unwrap();
        assert_eq!(
            (partial.gamma, partial.seed, partial.batch_size),
            (0.9, 4, 32)
        );
    }

    /// `learning_starts` counts transitions observed, so it may exceed the memory: with a
    /// memory of 8, batches of 4 and a start at 20, the 19th transition learns nothing and
    /// the 20th does (under the old rule, "the memory holds 20", it never would). Per-episode
    /// epsilon: 1 during episode 0, halfway after 1 of 2 episodes, the floor after 2.
    #[test]
    fn learning_starts_counts_transitions_and_epsilon_counts_episodes() {
        let config = BdqConfig {
            memory_capacity: 8,
            batch_size: 4,
            learning_starts: 20,
            epsilon: EpsilonSchedule {
                start: 1.0,
                end: 0.2,
                decay_steps: 0,
                decay_episodes: 2,
            },
            ..small_config(5)
        };
        let mut bdq = Bdq::new(config, 3, &[2, 3], &Device::flex()).unwrap();
        let s = [0.1, 0.2, 0.3];
        for i in 1..=20 {
            let loss = bdq.observe(Transition {
                state: &s,
                action: &[1, 2],
                reward: 1.0,
                next_state: &s,
                done: false,
            });
            assert_eq!(loss.is_some(), i == 20, "transition {i}");
        }
        assert_eq!(bdq.epsilon(), 1.0);
        Learner::finish_episode(&mut bdq);
        assert!((bdq.epsilon() - 0.6).abs() < 1e-6);
        Learner::finish_episode(&mut bdq);
        assert_eq!(bdq.epsilon(), 0.2);
        let stats = Learner::take_learn_stats(&mut bdq);
        assert_eq!(stats.updates, 1);
        assert!(stats.mean_grad_norm().is_some_and(|g| g > 0.0));
        assert_eq!(Learner::take_learn_stats(&mut bdq).updates, 0);
    }

    /// DQfD's large-margin loss by hand, margin 0.8. Branch 0 (three sub-actions), row 1
    /// `q = [1, 2, 0.5]`, `a_E = 0`: `max(1 + 0, 2 + 0.8, 0.5 + 0.8) - 1 = 1.8`; row 2 the same
    /// `q`, `a_E = 1`: `max(1.8, 2, 1.3) - 2 = 0`; mean 0.9. Branch 1 (two), `q = [0, 0]` in
    /// both rows, `a_E = 1`: `max(0.8, 0) - 0 = 0.8`. Mean over the branches: 0.85. With
    /// sub-action 1 of branch 0 disqualified: row 1 `max(1, 1.3) - 1 = 0.3`, row 2 (the
    /// demonstrator's own sub-action stays) 0, branch 0's mean 0.15, the loss 0.475.
    #[test]
    fn margin_loss_by_hand() {
        let d = Device::flex();
        let q = vec![
            t2(&[1.0, 2.0, 0.5, 1.0, 2.0, 0.5], [2, 3], &d),
            t2(&[0.0, 0.0, 0.0, 0.0], [2, 2], &d),
        ];
        let actions = [0i64, 1, 1, 1];
        let l = margin_loss(&q, &actions, 0.8, None).into_scalar::<f32>();
        assert!((l - 0.85).abs() < 1e-6, "{l}");
        let mask = vec![vec![true, false, true], vec![true, true]];
        let l = margin_loss(&q, &actions, 0.8, Some(&mask)).into_scalar::<f32>();
        assert!((l - 0.475).abs() < 1e-6, "{l}");
        // Zero once the demonstrator's sub-action leads by the margin.
        let q = vec![t2(&[2.0, 1.0, 1.2], [1, 3], &d)];
        let l = margin_loss(&q, &[0], 0.8, None).into_scalar::<f32>();
        assert_eq!(l, 0.0);
    }

    /// Pre-training on demonstrations alone makes the demonstrator's action the greedy one
    /// in the states it was shown (a state-dependent demonstrator, so that the network has
    /// to read the state), moves neither the environment steps nor epsilon, and a learner
    /// with demonstrations saves and loads them with its resumable checkpoint.
    #[test]
    fn pretraining_on_demonstrations_imitates_them_and_resumes() {
        let config = BdqConfig {
            learning_rate: 1e-3,
            demo: DemoConfig {
                margin_weight: 1.0,
                margin: 0.8,
                pretrain_steps: 300,
                batch_share: 0.5,
            },
            ..small_config(11)
        };
        let mut bdq = Bdq::new(config, 3, &[3, 2], &Device::flex()).unwrap();
        assert_eq!(bdq.pretrain(), None, "no demonstrations, no pre-training");
        let states = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let demo_action = |i: usize| [i, i % 2];
        let mut demos = ReplayMemory::new(30, 3, 2);
        for k in 0..30 {
            let (i, j) = (k % 3, (k + 1) % 3);
            demos.push(Transition {
                state: &states[i],
                action: &demo_action(i),
                reward: 0.1,
                next_state: &states[j],
                done: k % 10 == 9,
            });
        }
        assert!(
            bdq.set_demonstrations(ReplayMemory::new(4, 3, 2)).is_err(),
            "empty"
        );
        assert!(
            bdq.set_demonstrations(ReplayMemory::new(4, 2, 2)).is_err(),
            "sizes"
        );
        bdq.set_demonstrations(demos).unwrap();
        let loss = bdq.pretrain().unwrap();
        assert!(loss.is_finite());
        assert_eq!((bdq.steps(), bdq.epsilon()), (0, 1.0));
        assert_eq!(bdq.updates(), 300);
        for (i, s) in states.iter().enumerate() {
            let mut a = [9, 9];
            bdq.act_greedy(s, &mut a);
            assert_eq!(a, demo_action(i), "state {i}");
        }
        // A later learning step mixes the memory and the demonstrations.
        for _ in 0..40 {
            bdq.observe(Transition {
                state: &states[0],
                action: &[2, 1],
                reward: -1.0,
                next_state: &states[1],
                done: false,
            });
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("l.bpk");
        bdq.save_resumable(&path).unwrap();
        let back = Bdq::load_resumable(&path, &Device::flex()).unwrap();
        assert_eq!(back.demonstrations(), bdq.demonstrations());
        // A damaged demonstrations file is refused by name.
        let demos_file = path.with_extension("demos");
        let mut bytes = std::fs::read(&demos_file).unwrap();
        bytes[3] ^= 0x40;
        std::fs::write(&demos_file, bytes).unwrap();
        let e = Bdq::load_resumable(&path, &Device::flex())
            .unwrap_err()
            .to_string();
        assert!(e.contains("l.demos") && e.contains("CRC"), "{e}");
    }

    fn small_config(seed: u64) -> BdqConfig {
        BdqConfig {
            seed,
            trunk: vec![64],
            value_hidden: 32,
            branch_hidden: 32,
            epsilon: EpsilonSchedule {
                start: 1.0,
                end: 0.05,
                decay_steps: 1500,
                decay_episodes: 0,
            },
            ..BdqConfig::default()
        }
    }

    /// BDQ learns 7 independent contextual bandits ([9, 9, 7, 7, 7, 7, 6] arms, 4 contexts,
    /// the best arm of each dimension different in every context): after 2500 one-step
    /// episodes its greedy policy picks the best arm in (at least) 27 of the 28
    /// (context, branch) pairs; with this seed, in all 28. Random play is right 1/n_d of the
    /// time (about 13 %), so passing by chance is out of the question.
    ///
    /// Why not always 28/28: with a 256-transition memory and 5 % exploration per branch, an
    /// arm almost never tried in a context has no sample in memory, and its Q-value drifts
    /// with the shared layers; when it drifts above the best arm, the greedy policy tries it
    /// and corrects it. Over 8 seeds the accuracy after 2500 episodes was 28/28 or 27/28.
    #[test]
    fn learns_independent_contextual_bandits() {
        let mut env = SyntheticBandits::new(vec![9, 9, 7, 7, 7, 7, 6], 4, 1, 21);
        let mut bdq = Bdq::for_env(small_config(5), &env).unwrap();
        let before = env.accuracy(|s, a| bdq.act_greedy(s, a));
        let stats = train(&mut bdq, &mut env, 2500, |_| {});
        let after = env.accuracy(|s, a| bdq.act_greedy(s, a));
        let late: f32 = stats[2400..].iter().map(|s| s.episode_return).sum::<f32>() / 100.0;
        assert!(before < 0.5, "accuracy before training {before}");
        assert!(
            after >= 27.0 / 28.0 - 1e-6,
            "greedy accuracy after training {after}"
        );
        assert!(late > 0.85, "mean return of the last 100 episodes {late}");
        assert_eq!(bdq.steps(), 2500);
        assert!(stats.last().unwrap().mean_loss.is_some());
    }

    /// The target network is the online network of the last multiple of 40 iterations.
    #[test]
    fn target_network_is_copied_every_40_iterations() {
        let env = SyntheticBandits::new(vec![3, 4, 2], 3, 1, 8);
        let mut bdq = Bdq::for_env(small_config(2), &env).unwrap();
        let states = [1.0f32, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        let (s, s2) = ([0.0f32, 1.0, 0.0, 0.0], [0.0f32, 0.0, 1.0, 0.0]);
        let mut target_q = bdq.target().q_values(&states, 2);
        assert_eq!(target_q, bdq.policy().q_values(&states, 2));
        let mut action = [0usize; 3];
        for i in 1..=100u64 {
            bdq.act(&s, &mut action);
            let learned = bdq.observe(Transition {
                state: &s,
                action: &action,
                reward: 0.5,
                next_state: &s2,
                done: true,
            });
            assert_eq!(learned.is_some(), i >= 32, "learning starts with one batch");
            let now = bdq.target().q_values(&states, 2);
            if i % 40 == 0 {
                assert_ne!(now, target_q, "copied at {i}");
                assert_eq!(now, bdq.policy().q_values(&states, 2));
                target_q = now;
            } else {
                assert_eq!(now, target_q, "unchanged at {i}");
            }
        }
    }

    /// Table VII's 40 iterations, on an environment with two iterations per step (the
    /// mission's auction period): a copy every 20 steps; with 3 per step, at steps 14, 27, 40
    /// (iterations 42, 81, 120 cross 40, 80, 120).
    #[test]
    fn target_update_counts_iterations_not_steps() {
        let due = |per_step, steps: u64| -> Vec<u64> {
            let c = BdqConfig {
                iterations_per_step: per_step,
                ..BdqConfig::default()
            };
            (1..=steps).filter(|&s| target_update_due(&c, s)).collect()
        };
        assert_eq!(due(1, 100), vec![40, 80]);
        assert_eq!(due(2, 60), vec![20, 40, 60]);
        assert_eq!(due(3, 40), vec![14, 27, 40]);
        assert_eq!(due(0, 40), vec![40], "0 reads as 1");
    }

    #[test]
    fn config_goes_through_toml() {
        let c = BdqConfig {
            loss: TdLoss::Huber(1.0),
            ..BdqConfig::default()
        };
        let text = toml::to_string(&c).unwrap();
        assert_eq!(toml::from_str::<BdqConfig>(&text).unwrap(), c);
        let partial: BdqConfig =
            toml::from_str("gamma = 0.9\n[epsilon]\nstart = 1.0\nend = 0.1\ndecay_steps = 10\n")
                .unwrap();
        assert_eq!((partial.gamma, partial.epsilon.end), (0.9, 0.1));
    }

    /// A learner can move to another thread (rayon over seeds or task sets).
    #[test]
    fn learner_is_send() {
        fn send<T: Send>() {}
        send::<Bdq>();
        send::<BranchingQNet>();
    }

    /// Issue 15's levers are off by default, absent from files that do not set them (so
    /// older `train.json` files and their digests are unchanged), read from files that do,
    /// and refused when impossible.
    #[test]
    fn levers_default_off_and_read_from_files() {
        let json = serde_json::to_string(&BdqConfig::default()).unwrap();
        for key in ["n_step", "gradient_steps", "lr_decay", "exploration"] {
            assert!(!json.contains(&format!("\"{key}\"")), "{key} in {json}");
        }
        let c: BdqConfig = serde_json::from_str(
            r#"{"n_step": 3, "gradient_steps": 2, "exploration": "joint",
                "lr_decay": {"final_fraction": 0.1, "episodes_to_final": 200}}"#,
        )
        .unwrap();
        assert_eq!((c.n_step, c.gradient_steps), (3, 2));
        assert_eq!(c.exploration, Exploration::Joint);
        assert_eq!(
            c.lr_decay,
            LrDecay {
                final_fraction: 0.1,
                episodes_to_final: 200
            }
        );
        let back: BdqConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        let env = SyntheticBandits::new(vec![3, 4, 2], 3, 1, 8);
        for bad in [
            BdqConfig {
                n_step: 0,
                ..small_config(1)
            },
            BdqConfig {
                gradient_steps: 0,
                ..small_config(1)
            },
            BdqConfig {
                lr_decay: LrDecay {
                    final_fraction: 1.5,
                    episodes_to_final: 10,
                },
                ..small_config(1)
            },
        ] {
            let e = Bdq::for_env(bad, &env).unwrap_err().to_string();
            assert!(e.contains("n_step") || e.contains("final_fraction"), "{e}");
        }
    }

    /// The linear learning-rate decay, by hand: 1e-4 to a tenth over 100 episodes.
    #[test]
    fn lr_decay_by_hand() {
        let d = LrDecay {
            final_fraction: 0.1,
            episodes_to_final: 100,
        };
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(d.rate(1e-4, 0), 1e-4));
        assert!(close(d.rate(1e-4, 50), 0.55e-4)); // 1 - 0.9 * 0.5
        assert!(close(d.rate(1e-4, 100), 1e-5));
        assert!(close(d.rate(1e-4, 400), 1e-5));
    }

    /// A 3-step learner with gamma g stores the 3-step windows of its episodes and takes the
    /// same learning step as a 1-step learner with gamma g^3 that is fed those windows.
    #[test]
    fn n_step_learner_is_a_one_step_learner_on_the_windows() {
        let env = SyntheticBandits::new(vec![3, 4, 2], 3, 1, 8);
        let g = 0.5f32;
        let three = BdqConfig {
            n_step: 3,
            gamma: g,
            ..small_config(4)
        };
        let mut a = Bdq::for_env(three, &env).unwrap();
        let mut b = Bdq::for_env(
            BdqConfig {
                gamma: g.powi(3),
                ..small_config(4)
            },
            &env,
        )
        .unwrap();
        let states: Vec<[f32; 4]> = (0..6).map(|k| [k as f32 * 0.1, 1.0, -0.5, 0.0]).collect();
        let rewards = [1.0f32, 2.0, 4.0, 8.0, 16.0];
        for k in 0..5 {
            a.observe(Transition {
                state: &states[k],
                action: &[k % 3, k % 4, k % 2],
                reward: rewards[k],
                next_state: &states[k + 1],
                done: k == 4,
            });
        }
        // Windows: s0 -> 1 + 1 + 1 = 3 (to s3), s1 -> 6 (s4), s2 -> 12 (s5, the terminal
        // one reached by the fifth), then the terminal flush s3 -> 8 + 8 = 16, s4 -> 16.
        let m = a.memory();
        let got: Vec<(f32, f32, bool)> = (0..m.len())
            .map(|i| {
                let (_, _, r, s2, d) = m.get(i);
                (r, s2[0], d)
            })
            .collect();
        let want = [
            (3.0, 0.3, false),
            (6.0, 0.4, false),
            (12.0, 0.5, true),
            (16.0, 0.5, true),
            (16.0, 0.5, true),
        ];
        assert_eq!(got.len(), want.len());
        for ((r, s2, d), (wr, ws2, wd)) in got.iter().zip(want) {
            assert!(
                (r - wr).abs() < 1e-6 && (s2 - ws2).abs() < 1e-6 && *d == wd,
                "{got:?}"
            );
        }
        for i in 0..m.len() {
            let (s, act, r, s2, done) = m.get(i);
            let act: Vec<usize> = act.iter().map(|&x| x as usize).collect();
            b.observe(Transition {
                state: s,
                action: &act,
                reward: r,
                next_state: s2,
                done,
            });
        }
        let (la, lb) = (a.learn_step(), b.learn_step());
        assert!((la - lb).abs() <= 1e-5 * lb.abs().max(1.0), "{la} {lb}");
        let q = [0.2f32, 1.0, -0.5, 0.0];
        let (qa, qb) = (a.policy().q_values(&q, 1), b.policy().q_values(&q, 1));
        for (x, y) in qa.iter().zip(&qb) {
            assert!((x - y).abs() < 1e-5, "{qa:?} {qb:?}");
        }
    }

    /// Joint exploration explores every branch or none; per-branch exploration mixes them.
    /// A constant schedule at rate `e`.
    fn constant_epsilon(e: f32) -> EpsilonSchedule {
        EpsilonSchedule {
            start: e,
            end: e,
            decay_steps: 0,
            decay_episodes: 0,
        }
    }

    /// With `branch_epsilon`, each branch explores at its own schedule's rate. Rates 1, 0
    /// and 1/2 on three branches, 2000 actions: branch 0 explores every time, branch 1
    /// never, branch 2 about 1000 times (binomial, standard deviation
    /// `sqrt(2000 / 4)` = 22.4; the bounds are 5 of them). The log's rate is the mean,
    /// (1 + 0 + 0.5) / 3 = 0.5.
    #[test]
    fn branch_epsilon_schedules_set_each_branch_rate() {
        let env = SyntheticBandits::new(vec![3, 4, 2], 3, 1, 8);
        let config = BdqConfig {
            branch_epsilon: vec![
                constant_epsilon(1.0),
                constant_epsilon(0.0),
                constant_epsilon(0.5),
            ],
            ..small_config(3)
        };
        let mut bdq = Bdq::for_env(config, &env).unwrap();
        assert!((bdq.epsilon() - 0.5).abs() < 1e-6);
        let mut action = [0usize; 3];
        let mut explored = [0usize; 3];
        for _ in 0..2000 {
            bdq.act(&[0.0, 1.0, 0.0, 0.0], &mut action);
            for (n, &e) in explored.iter_mut().zip(&bdq.explore) {
                *n += usize::from(e);
            }
        }
        assert_eq!(explored[..2], [2000, 0]);
        assert!((888..=1112).contains(&explored[2]), "{explored:?}");
    }

    /// Branch schedules that cannot train are refused by name: a list of the wrong length,
    /// a rate outside `[0, 1]`, or beside joint exploration.
    #[test]
    fn branch_epsilon_problems_are_refused() {
        let env = SyntheticBandits::new(vec![3, 4, 2], 3, 1, 8);
        let refused = |branch_epsilon: Vec<EpsilonSchedule>, exploration| {
            let config = BdqConfig {
                branch_epsilon,
                exploration,
                ..small_config(3)
            };
            match Bdq::for_env(config, &env) {
                Err(NetError::Invalid(why)) => why,
                other => panic!("accepted: {other:?}"),
            }
        };
        let per_branch = Exploration::PerBranch;
        let two = vec![constant_epsilon(0.1); 2];
        assert!(refused(two, per_branch).contains("2 schedules for 3 branches"));
        let mut high = vec![constant_epsilon(0.1); 3];
        high[1].start = 1.5;
        assert!(refused(high, per_branch).contains("branch_epsilon[1]"));
        let three = vec![constant_epsilon(0.1); 3];
        assert!(refused(three, Exploration::Joint).contains("per-branch"));
    }

    /// Several gradient steps per due step are that many updates.
    #[test]
    fn joint_exploration_and_gradient_steps() {
        let env = SyntheticBandits::new(vec![3, 4, 2], 3, 1, 8);
        let half = EpsilonSchedule {
            start: 0.5,
            end: 0.5,
            decay_steps: 0,
            decay_episodes: 0,
        };
        let flags = |exploration| {
            let mut bdq = Bdq::for_env(
                BdqConfig {
                    exploration,
                    epsilon: half,
                    ..small_config(3)
                },
                &env,
            )
            .unwrap();
            let mut action = [0usize; 3];
            (0..200)
                .map(|_| {
                    bdq.act(&[0.0, 1.0, 0.0, 0.0], &mut action);
                    bdq.explore.clone()
                })
                .collect::<Vec<_>>()
        };
        let joint = flags(Exploration::Joint);
        assert!(joint.iter().all(|f| f.iter().all(|&e| e == f[0])));
        assert!(joint.iter().any(|f| f[0]) && joint.iter().any(|f| !f[0]));
        let per_branch = flags(Exploration::PerBranch);
        assert!(per_branch.iter().any(|f| f.iter().any(|&e| e != f[0])));

        let mut bdq = Bdq::for_env(
            BdqConfig {
                gradient_steps: 3,
                learning_starts: 1,
                batch_size: 2,
                ..small_config(3)
            },
            &env,
        )
        .unwrap();
        let s = [0.0f32, 1.0, 0.0, 0.0];
        for k in 0..4u64 {
            let loss = bdq.observe(Transition {
                state: &s,
                action: &[0, 1, 0],
                reward: 1.0,
                next_state: &s,
                done: false,
            });
            assert_eq!(loss.is_some(), k >= 1, "step {k}");
        }
        assert_eq!(bdq.updates(), 9);
    }

    /// Boltzmann's temperature by hand: 1 to 0.01 is 0.1 halfway (geometric), the schedule's
    /// progress counted as epsilon counts it; epsilon-greedy variants have none.
    #[test]
    fn boltzmann_temperature_falls_geometrically() {
        let b = Exploration::Boltzmann {
            start: 1.0,
            end: 0.01,
        };
        let close = |x: Option<f64>, y: f64| (x.unwrap() - y).abs() < 1e-8;
        assert!(close(b.temperature(0.0), 1.0));
        assert!(close(b.temperature(0.5), 0.1));
        assert!(close(b.temperature(1.0), 0.01));
        assert!(close(b.temperature(7.0), 0.01));
        assert_eq!(Exploration::Joint.temperature(0.5), None);
        let e = EpsilonSchedule {
            start: 1.0,
            end: 0.0,
            decay_steps: 100,
            decay_episodes: 10,
        };
        assert_eq!(e.progress(99, 5), 0.5);
        assert_eq!(e.progress(0, 12), 1.0);
        assert_eq!(
            EpsilonSchedule {
                decay_episodes: 0,
                ..e
            }
            .progress(25, 5),
            0.25
        );
        assert_eq!(
            EpsilonSchedule {
                decay_steps: 0,
                decay_episodes: 0,
                ..e
            }
            .progress(0, 0),
            1.0
        );
    }

    /// The draws' frequencies are the softmax worked by hand: at tau 0.1, Q-values 0 and
    /// 0.1 ln 3 give 1/4 and 3/4; a masked sub-action is never drawn, however large its Q;
    /// near tau 0 the draw is the masked argmax.
    #[test]
    fn boltzmann_draws_follow_the_softmax() {
        let sub_actions = [2usize, 3];
        let q = [0.0f32, (0.1 * 3f64.ln()) as f32, 0.0, 0.0, 5.0];
        let mask = vec![vec![true, true], vec![true, true, false]];
        let mut rng = Rng::new(7);
        let (mut counts0, mut counts1) = ([0u32; 2], [0u32; 3]);
        let mut out = [0usize; 2];
        let n = 40_000;
        for _ in 0..n {
            boltzmann_draw(&q, &sub_actions, Some(&mask), 0.1, &mut rng, &mut out);
            counts0[out[0]] += 1;
            counts1[out[1]] += 1;
        }
        let share = |c: u32| f64::from(c) / f64::from(n);
        assert!((share(counts0[1]) - 0.75).abs() < 0.01, "{counts0:?}");
        assert!((share(counts1[0]) - 0.5).abs() < 0.01, "{counts1:?}");
        assert_eq!(counts1[2], 0);
        // Without the mask, Q = 5 at tau 0.1 is everything.
        boltzmann_draw(&q, &sub_actions, None, 0.1, &mut rng, &mut out);
        assert_eq!(out[1], 2);
        let q = [0.0f32, 0.2, 0.3, 0.1, 5.0];
        let mut greedy = [0usize; 2];
        greedy_from_q_masked(&q, &sub_actions, Some(&mask), &mut greedy);
        assert_eq!(greedy, [1, 0]);
        for _ in 0..100 {
            boltzmann_draw(&q, &sub_actions, Some(&mask), 1e-6, &mut rng, &mut out);
            assert_eq!(out, greedy);
        }
    }

    /// A learner with NoisyNet exploration acts by the argmax of its online network under
    /// the noise its exploration generator draws (so one state gets several actions), acts
    /// greedily by the mean network, learns its noise scales, saves and loads them, and
    /// refuses a `sigma_0` that is not positive.
    #[test]
    fn noisy_learner_explores_by_its_noise_and_learns_its_scales() {
        let env = SyntheticBandits::new(vec![3, 4, 2], 3, 1, 8);
        let config = BdqConfig {
            exploration: Exploration::Noisy { sigma_0: 0.5 },
            learning_starts: 8,
            batch_size: 8,
            ..small_config(3)
        };
        let mut bdq = Bdq::for_env(config.clone(), &env).unwrap();
        assert_eq!(bdq.epsilon(), 0.0);
        // Acting: the argmax of the online network under the noise the exploration
        // generator draws next, so the action varies for one state; the greedy action is
        // the mean network's.
        let s = [0.0f32, 1.0, 0.0, 0.0];
        let mut rng = bdq.explore_rng.clone();
        let (mut action, mut expected) = ([0usize; 3], [0usize; 3]);
        let mut distinct = std::collections::BTreeSet::new();
        for _ in 0..200 {
            bdq.act(&s, &mut action);
            let noise = net::HeadNoise::draw(&bdq.net_config, &mut rng);
            let q = bdq.policy().q_values_noisy(&s, 1, Some(&noise));
            net::greedy_from_q(&q, &[3, 4, 2], &mut expected);
            assert_eq!(action, expected);
            distinct.insert(action);
        }
        assert!(distinct.len() > 1, "{distinct:?}");
        let mean_q = bdq.policy().q_values(&s, 1);
        net::greedy_from_q(&mean_q, &[3, 4, 2], &mut expected);
        bdq.act_greedy(&s, &mut action);
        assert_eq!(action, expected);
        // Learning moves the noise scales, and a saved learner loads with them.
        let before = bdq.policy().noise_scales().unwrap();
        let mut e = SyntheticBandits::new(vec![3, 4, 2], 3, 1, 8);
        crate::rl::learner::train(&mut bdq, &mut e, 20, |_| {});
        let after = bdq.policy().noise_scales().unwrap();
        assert_ne!(before, after);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("noisy.bpk");
        bdq.save(&path).unwrap();
        let loaded = BranchingQNet::load(&path, &Device::flex()).unwrap();
        assert_eq!(loaded.noise_scales().unwrap(), after);
        assert_eq!(loaded.layers(), bdq.policy().layers());
        for sigma_0 in [0.0, -1.0, f32::NAN] {
            let bad = BdqConfig {
                exploration: Exploration::Noisy { sigma_0 },
                ..config.clone()
            };
            let err = Bdq::for_env(bad, &env).err().unwrap().to_string();
            assert!(err.contains("sigma_0 must be finite and > 0"), "{err}");
        }
    }

    /// A learner with Boltzmann exploration acts from the softmax of its own Q-values (the
    /// same draws as `boltzmann_draw` on them with the same stream), stays inside its mask,
    /// and refuses a temperature that is not positive.
    #[test]
    fn boltzmann_learner_acts_from_its_q_values() {
        let env = SyntheticBandits::new(vec![3, 4, 2], 3, 1, 8);
        let config = BdqConfig {
            exploration: Exploration::Boltzmann {
                start: 0.05,
                end: 0.05,
            },
            ..small_config(3)
        };
        let mut bdq = Bdq::for_env(config.clone(), &env).unwrap();
        let mask = vec![
            vec![true, false, true],
            vec![false, true, true, true],
            vec![true, true],
        ];
        bdq.set_action_mask(Some(mask.clone())).unwrap();
        let s = [0.0f32, 1.0, 0.0, 0.0];
        let q = bdq.policy().q_values(&s, 1);
        let mut rng = bdq.explore_rng.clone();
        let (mut action, mut expected) = ([0usize; 3], [0usize; 3]);
        let mut seen = [[false; 4]; 3];
        for _ in 0..300 {
            bdq.act(&s, &mut action);
            boltzmann_draw(&q, &[3, 4, 2], Some(&mask), 0.05, &mut rng, &mut expected);
            assert_eq!(action, expected);
            for (d, &a) in action.iter().enumerate() {
                assert!(mask[d][a], "branch {d} took masked {a}");
                seen[d][a] = true;
            }
        }
        assert!(
            seen.iter().any(|b| b.iter().filter(|&&x| x).count() > 1),
            "{seen:?}"
        );
        for (start, end) in [(0.0, 0.1), (1.0, -1.0), (f32::NAN, 0.1)] {
            let bad = BdqConfig {
                exploration: Exploration::Boltzmann { start, end },
                ..config.clone()
            };
            let err = Bdq::for_env(bad, &env).err().unwrap().to_string();
            assert!(err.contains("temperatures must be finite and > 0"), "{err}");
        }
    }

    /// Same seed, same run, bit for bit.
    #[test]
    fn training_is_deterministic() {
        let run = || {
            let mut env = SyntheticBandits::new(vec![3, 4, 2], 3, 2, 8);
            let mut bdq = Bdq::for_env(small_config(9), &env).unwrap();
            let stats = train(&mut bdq, &mut env, 60, |_| {});
            (stats, bdq.policy().layers())
        };
        assert_eq!(run(), run());
    }

    /// The target network's pass on a thread of its own gives the same run, bit for bit, as
    /// on the learner's thread: with epsilon-greedy exploration, with NoisyNet (whose noise
    /// is drawn before the passes start), and with an action mask and 3-step returns. Each
    /// run crosses target updates (every 40 iterations).
    #[test]
    fn second_thread_changes_no_bit() {
        let configs = [
            small_config(9),
            BdqConfig {
                exploration: Exploration::Noisy { sigma_0: 0.5 },
                ..small_config(4)
            },
            BdqConfig {
                n_step: 3,
                ..small_config(5)
            },
        ];
        for (k, config) in configs.into_iter().enumerate() {
            let run = |threads: Threads| {
                let mut env = SyntheticBandits::new(vec![3, 4, 2], 3, 2, 8);
                let mut bdq = Bdq::for_env(config.clone(), &env).unwrap();
                if k == 2 {
                    let mask = vec![vec![true, false, true], vec![true; 4], vec![false, true]];
                    bdq.set_action_mask(Some(mask)).unwrap();
                }
                bdq.set_threads(threads);
                let stats = train(&mut bdq, &mut env, 60, |_| {});
                let (updates, steps) = (bdq.updates(), bdq.steps());
                assert!(
                    updates > 50 && steps > 80,
                    "config {k}: {updates} updates, {steps} steps"
                );
                (
                    stats,
                    bdq.policy().layers(),
                    bdq.target().layers(),
                    bdq.online.noise_scales(),
                )
            };
            assert_eq!(run(Threads::One), run(Threads::Two), "config {k}");
        }
    }

    /// Save, load, same Q-values (bit for bit) and counters.
    #[test]
    fn checkpoint_round_trip() {
        let mut env = SyntheticBandits::new(vec![3, 4, 2], 3, 2, 8);
        let mut bdq = Bdq::for_env(small_config(9), &env).unwrap();
        let mut seen = 0;
        train(&mut bdq, &mut env, 40, |_| seen += 1);
        assert_eq!(seen, 40);
        assert!(bdq.updates() > 0);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bdq.bpk");
        bdq.save(&path).unwrap();
        assert!(path.with_extension("json").exists());
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 2, "no temporary file left: {names:?}");

        let states = [
            1.0f32, 0.0, 0.0, 0.5, 0.0, 0.0, 1.0, 0.0, 0.3, -0.2, 0.9, 0.1,
        ];
        let q0 = bdq.policy().q_values(&states, 3);
        let mut loaded = Bdq::load(&path, &Device::flex()).unwrap();
        assert_eq!(loaded.policy().q_values(&states, 3), q0);
        assert_eq!(loaded.target().q_values(&states, 3), q0);
        assert_eq!(
            (loaded.steps(), loaded.episodes(), loaded.updates()),
            (bdq.steps(), bdq.episodes(), bdq.updates())
        );
        assert_eq!(loaded.config(), bdq.config());
        let bare = BranchingQNet::load(&path, &Device::flex()).unwrap();
        assert_eq!(bare.q_values(&states, 3), q0);
        assert_eq!(bare.layers(), bdq.policy().layers());
    }

    /// A resumed learner's future is bit for bit the uninterrupted one's: same losses, same
    /// actions, same networks after more training.
    #[test]
    fn resumable_checkpoint_continues_bit_for_bit() {
        let mut env = SyntheticBandits::new(vec![3, 4, 2], 3, 2, 8);
        let mut bdq = Bdq::for_env(small_config(9), &env).unwrap();
        // Mid-period: the target network is not the online one at the checkpoint.
        train(&mut bdq, &mut env, 30, |_| {});
        assert_ne!(bdq.steps() % 40, 0);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bdq.bpk");
        bdq.save_resumable(&path).unwrap();
        let mut resumed = Bdq::load_resumable(&path, &Device::flex()).unwrap();
        let mut env2 = env.clone();
        let a = train(&mut bdq, &mut env, 25, |_| {});
        let b = train(&mut resumed, &mut env2, 25, |_| {});
        assert_eq!(a, b, "episode statistics");
        let states = [
            1.0f32, 0.0, 0.0, 0.5, 0.0, 0.0, 1.0, 0.0, 0.3, -0.2, 0.9, 0.1,
        ];
        assert_eq!(
            bdq.policy().q_values(&states, 3),
            resumed.policy().q_values(&states, 3)
        );
        assert_eq!(
            bdq.target().q_values(&states, 3),
            resumed.target().q_values(&states, 3)
        );
        // A plain model checkpoint would not have continued the same way (fresh Adam and
        // memory): the test can tell the difference.
        let mut plain = Bdq::load(&path, &Device::flex()).unwrap();
        let mut env3 = env2.clone();
        let c = train(&mut plain, &mut env3, 25, |_| {});
        assert_ne!(c, a);
    }

    /// Prioritized replay: new transitions get the largest priority, a learning step sets
    /// each drawn slot's priority to its mean |TD error| + epsilon (to the power alpha), and
    /// a resumed learner with the levers on (priorities, 3-step returns, two gradient steps,
    /// a decaying rate) continues bit for bit; a missing priorities file is named.
    #[test]
    fn prioritized_replay_updates_and_resumes() {
        let per = PriorityConfig {
            alpha: 0.6,
            beta_start: 0.4,
            beta_episodes: 20,
            epsilon: 1e-6,
        };
        let env = SyntheticBandits::new(vec![3, 4, 2], 3, 2, 8);
        let mut bdq = Bdq::for_env(
            BdqConfig {
                priority: per,
                learning_starts: 10_000,
                ..small_config(6)
            },
            &env,
        )
        .unwrap();
        let s = [0.0f32, 1.0, 0.0, 0.0];
        for k in 0..5usize {
            bdq.observe(Transition {
                state: &s,
                action: &[k % 3, k % 4, k % 2],
                reward: k as f32,
                next_state: &s,
                done: false,
            });
        }
        let tree = bdq.priorities.clone().unwrap();
        assert_eq!(tree.total(), 5.0, "five slots of priority 1");
        bdq.learn_step();
        let tree = bdq.priorities.as_ref().unwrap();
        assert!(tree.total() != 5.0);
        for &slot in &bdq.slots {
            let p = tree.get(slot);
            assert!(p > 0.0 && p != 1.0, "slot {slot}: {p}");
        }

        let config = BdqConfig {
            priority: per,
            n_step: 3,
            gradient_steps: 2,
            lr_decay: LrDecay {
                final_fraction: 0.1,
                episodes_to_final: 40,
            },
            ..small_config(9)
        };
        let mut env = SyntheticBandits::new(vec![3, 4, 2], 3, 2, 8);
        let mut bdq = Bdq::for_env(config, &env).unwrap();
        train(&mut bdq, &mut env, 30, |_| {});
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bdq.bpk");
        bdq.save_resumable(&path).unwrap();
        let mut resumed = Bdq::load_resumable(&path, &Device::flex()).unwrap();
        let mut env2 = env.clone();
        let a = train(&mut bdq, &mut env, 20, |_| {});
        let b = train(&mut resumed, &mut env2, 20, |_| {});
        assert_eq!(a, b, "episode statistics");
        assert_eq!(bdq.priorities, resumed.priorities);
        assert_eq!(bdq.policy().layers(), resumed.policy().layers());
        std::fs::remove_file(path.with_extension("priorities")).unwrap();
        let e = Bdq::load_resumable(&path, &Device::flex())
            .unwrap_err()
            .to_string();
        assert!(e.contains("bdq.priorities"), "{e}");
    }

    #[test]
    fn corrupt_resume_state_is_rejected() {
        let env = SyntheticBandits::new(vec![3, 4, 2], 3, 2, 8);
        let mut bdq = Bdq::for_env(small_config(9), &env).unwrap();
        let mut env2 = env.clone();
        train(&mut bdq, &mut env2, 20, |_| {});
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bdq.bpk");
        bdq.save_resumable(&path).unwrap();
        let file = path.with_extension("resume");
        let good = std::fs::read(&file).unwrap();
        let mut bytes = good.clone();
        bytes[good.len() / 2] ^= 0x10;
        std::fs::write(&file, &bytes).unwrap();
        let e = Bdq::load_resumable(&path, &Device::flex()).unwrap_err();
        assert!(e.to_string().contains("CRC mismatch"), "{e}");
        std::fs::write(&file, &good[..3]).unwrap();
        let e = Bdq::load_resumable(&path, &Device::flex()).unwrap_err();
        assert!(e.to_string().contains("shorter than its CRC"), "{e}");
        // A state for another network (bigger memory) is named, not used.
        let mut other = small_config(9);
        other.memory_capacity = 128;
        let bigger = Bdq::for_env(other, &env).unwrap();
        let path2 = dir.path().join("other.bpk");
        bigger.save_resumable(&path2).unwrap();
        std::fs::copy(path2.with_extension("resume"), &file).unwrap();
        let e = Bdq::load_resumable(&path, &Device::flex()).unwrap_err();
        assert!(e.to_string().contains("replay memory of 128"), "{e}");
    }
}
