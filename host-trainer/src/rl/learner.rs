//! The [`Learner`] trait and its one episode loop ([`train`]). BDQ ([`super::bdq::Bdq`]) and
//! the multi-agent learners MA-S and MA-T ([`super::multi::MultiAgent`]) differ in their
//! networks, not in how an episode runs: act epsilon-greedily, step the environment, observe
//! the transition, until the episode ends or is cut.

use std::path::Path;

use robocluster_shared::rng::derive_seed;

use super::bdq::{EpisodeStats, LearnStats};
use super::env::Env;
use super::net::{NetError, NetHealth};
use super::replay::{ReplayMemory, Transition};

/// A learner that trains on an [`Env`] episode by episode and saves its state.
pub trait Learner {
    /// Length of the state vector it takes.
    fn state_len(&self) -> usize;

    /// Sub-actions per action dimension it chooses among.
    fn sub_actions(&self) -> &[usize];

    /// Epsilon-greedy action for `state`, written into `action` (one index per dimension).
    fn act(&mut self, state: &[f32], action: &mut [usize]);

    /// Records one transition (learning and copying the target network when due); the
    /// loss if a learning step ran.
    fn observe(&mut self, t: Transition<'_>) -> Option<f32>;

    /// Keep `demos` (transitions of a demonstrator, with the environment's actions) for
    /// learning from demonstrations ([`super::bdq::DemoConfig`]).
    fn set_demonstrations(&mut self, demos: &ReplayMemory) -> Result<(), NetError>;

    /// Learn on the demonstrations alone before the first episode (DQfD's pre-training,
    /// [`super::bdq::DemoConfig::pretrain_steps`]); the mean loss, `None` if nothing was
    /// learned.
    fn pretrain(&mut self) -> Option<f32>;

    /// The current exploration rate.
    fn epsilon(&self) -> f32;

    /// Iterations observed so far.
    fn steps(&self) -> u64;

    /// Episodes completed so far.
    fn episodes(&self) -> u64;

    /// Counts one more completed episode.
    fn finish_episode(&mut self);

    /// The seed its episodes' seeds derive from (episode `k` is reset with
    /// `derive_seed(episode_seed_root, k)`).
    fn episode_seed_root(&self) -> u64;

    /// Iterations after which an episode is cut (0: never).
    fn max_episode_steps(&self) -> usize;

    /// Saves the final model under `dir` as `name` (a file or a directory, as the learner
    /// stores it).
    fn save_model(&self, dir: &Path, name: &str) -> Result<(), NetError>;

    /// Saves its whole resumable state under `dir` (networks, optimizer, replay memory,
    /// counters).
    fn save_state(&self, dir: &Path) -> Result<(), NetError>;

    /// Greedy action for `state` (no exploration, no generator drawn), into `action`.
    fn act_greedy(&mut self, state: &[f32], action: &mut [usize]);

    /// Its network's (networks') health on the probe states `probe` (row-major
    /// `[n][state_len]`).
    fn health(&mut self, probe: &[f32]) -> NetHealth;

    /// What its learning steps did since the last call, resetting the count.
    fn take_learn_stats(&mut self) -> LearnStats;
}

/// Runs one greedy episode of `learner` on `env` from `seed`, without learning or touching
/// any of the learner's generators or counters (model selection, issue 22); cut after
/// [`Learner::max_episode_steps`] iterations (if not 0). Returns the iterations run; the
/// caller reads the episode's outcome from `env`.
pub fn run_greedy<L: Learner + ?Sized, E: Env + ?Sized>(
    learner: &mut L,
    env: &mut E,
    seed: u64,
) -> usize {
    let mut state = Vec::with_capacity(learner.state_len());
    let mut next = Vec::with_capacity(learner.state_len());
    let mut action = vec![0; learner.sub_actions().len()];
    let max_steps = learner.max_episode_steps();
    env.reset(seed, &mut state);
    let mut steps = 0;
    loop {
        learner.act_greedy(&state, &mut action);
        let step = env.step(&action, &mut next);
        steps += 1;
        if step.done || (max_steps > 0 && steps >= max_steps) {
            return steps;
        }
        std::mem::swap(&mut state, &mut next);
    }
}

/// Trains `learner` for `episodes` episodes on `env`, calling `on_episode` after each.
/// Episode `k` of the learner's life is reset with seed
/// `derive_seed(learner.episode_seed_root(), k)` and cut after
/// [`Learner::max_episode_steps`] iterations (if not 0).
///
/// # Panics
///
/// If `env`'s sizes are not the learner's.
pub fn train<L: Learner + ?Sized, E: Env + ?Sized>(
    learner: &mut L,
    env: &mut E,
    episodes: usize,
    mut on_episode: impl FnMut(&EpisodeStats),
) -> Vec<EpisodeStats> {
    assert_eq!(env.state_len(), learner.state_len(), "state length");
    assert_eq!(env.sub_actions(), learner.sub_actions(), "sub-actions");
    let seeds = learner.episode_seed_root();
    let max_steps = learner.max_episode_steps();
    let mut state = Vec::with_capacity(learner.state_len());
    let mut next = Vec::with_capacity(learner.state_len());
    let mut action = vec![0; learner.sub_actions().len()];
    let mut all = Vec::with_capacity(episodes);
    for _ in 0..episodes {
        env.reset(derive_seed(seeds, learner.episodes()), &mut state);
        let (mut steps, mut ret, mut loss_sum, mut updates) = (0usize, 0.0f32, 0.0f64, 0usize);
        loop {
            learner.act(&state, &mut action);
            let step = env.step(&action, &mut next);
            let t = Transition {
                state: &state,
                action: &action,
                reward: step.reward,
                next_state: &next,
                done: step.done,
            };
            if let Some(l) = learner.observe(t) {
                loss_sum += l as f64;
                updates += 1;
            }
            ret += step.reward;
            steps += 1;
            if step.done || (max_steps > 0 && steps >= max_steps) {
                break;
            }
            std::mem::swap(&mut state, &mut next);
        }
        let stats = EpisodeStats {
            episode: learner.episodes(),
            steps,
            total_steps: learner.steps(),
            episode_return: ret,
            epsilon: learner.epsilon(),
            mean_loss: (updates > 0).then(|| (loss_sum / updates as f64) as f32),
            updates,
        };
        learner.finish_episode();
        on_episode(&stats);
        all.push(stats);
    }
    all
}
