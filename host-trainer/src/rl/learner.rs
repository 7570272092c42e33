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

    /// Greedy action for `state` (no exploration, no generator drawn), into `action`: the
    /// batch of one of [`act_greedy_batch`](Self::act_greedy_batch).
    fn act_greedy(&mut self, state: &[f32], action: &mut [usize]) {
        self.act_greedy_batch(state, action);
    }

    /// Greedy actions for several states at once (no exploration, no generator drawn):
    /// `states` row-major `[rows][state_len]`, `action` `[rows][dims]`, each row's action the
    /// one that state gets alone (missions in lockstep, [`run_greedy_lockstep`]).
    fn act_greedy_batch(&mut self, states: &[f32], action: &mut [usize]);

    /// Its network's (networks') health on the probe states `probe` (row-major
    /// `[n][state_len]`).
    fn health(&mut self, probe: &[f32]) -> NetHealth;

    /// What its learning steps did since the last call, resetting the count.
    fn take_learn_stats(&mut self) -> LearnStats;
}

/// Runs one greedy episode of `learner` on each of `envs`, episode `i` from `seeds[i]`, the
/// episodes stepped in lockstep: at every round the states of the episodes still running are
/// decided together ([`Learner::act_greedy_batch`], one batched forward pass), then each of
/// those environments steps. No learning, and none of the learner's generators or counters
/// is touched (model selection, issue 22). An episode is cut after
/// [`Learner::max_episode_steps`] iterations (if not 0). Each episode runs exactly as it
/// would alone: the batch changes how fast, not what is decided. Returns the iterations of
/// each episode; the caller reads the outcomes from `envs`.
///
/// # Panics
///
/// If `seeds` and `envs` differ in length.
pub fn run_greedy_lockstep<L: Learner + ?Sized, E: Env>(
    learner: &mut L,
    envs: &mut [E],
    seeds: &[u64],
) -> Vec<usize> {
    assert_eq!(envs.len(), seeds.len(), "one seed per environment");
    let (n, dims) = (learner.state_len(), learner.sub_actions().len());
    let max_steps = learner.max_episode_steps();
    let mut states = vec![0.0; envs.len() * n];
    let mut state = Vec::with_capacity(n);
    for (env, (&seed, row)) in envs
        .iter_mut()
        .zip(seeds.iter().zip(states.chunks_exact_mut(n)))
    {
        env.reset(seed, &mut state);
        row.copy_from_slice(&state);
    }
    let mut steps = vec![0usize; envs.len()];
    // The episodes still running, in order; their states are packed at the front of `states`.
    let mut live: Vec<usize> = (0..envs.len()).collect();
    let mut actions = vec![0usize; envs.len() * dims];
    while !live.is_empty() {
        let k = live.len();
        learner.act_greedy_batch(&states[..k * n], &mut actions[..k * dims]);
        let mut kept = 0;
        for slot in 0..k {
            let i = live[slot];
            let step = envs[i].step(&actions[slot * dims..(slot + 1) * dims], &mut state);
            steps[i] += 1;
            if step.done || (max_steps > 0 && steps[i] >= max_steps) {
                continue;
            }
            live[kept] = i;
            states[kept * n..(kept + 1) * n].copy_from_slice(&state);
            kept += 1;
        }
        live.truncate(kept);
    }
    steps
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mission_env::{MissionEnv, RewardWeights};
    use crate::rl::bdq::{Bdq, BdqConfig};
    use crate::rl::multi::{MultiAgent, MultiConfig, MultiKind};
    use burn::tensor::Device;
    use robocluster_shared::action::SUB_ACTIONS;
    use robocluster_shared::observation::STATE_LEN;
    use robocluster_shared::rng::Rng;
    use robocluster_shared::settings::{Settings, TaskSet};

    fn agent(seed: u64, max_episode_steps: usize) -> BdqConfig {
        BdqConfig {
            seed,
            trunk: vec![64],
            value_hidden: 32,
            branch_hidden: 32,
            max_episode_steps,
            ..BdqConfig::default()
        }
    }

    /// A BDQ with an action mask, and an MA-T (its groups masked), both freshly
    /// initialised: their greedy choices vary with the state.
    fn learners(max_episode_steps: usize) -> Vec<Box<dyn Learner>> {
        let d = Device::flex();
        let mut bdq = Bdq::new(agent(7, max_episode_steps), STATE_LEN, &SUB_ACTIONS, &d).unwrap();
        // Every branch forbids its sub-actions 1, 4, 7.
        let mask = SUB_ACTIONS
            .iter()
            .map(|&n| (0..n).map(|a| a % 3 != 1).collect())
            .collect();
        bdq.set_action_mask(Some(mask)).unwrap();
        let ma_t = MultiConfig {
            kind: MultiKind::MaT,
            agent: agent(8, max_episode_steps),
            ..MultiConfig::default()
        };
        let ma_t = MultiAgent::new(ma_t, STATE_LEN, &SUB_ACTIONS, &d).unwrap();
        vec![Box::new(bdq), Box::new(ma_t)]
    }

    /// A batch of states decides every row as that state alone does, bit for bit (the
    /// batched forward pass changes no Q-value), and the test sees several actions.
    #[test]
    fn a_batch_decides_each_row_as_alone() {
        let mut rng = Rng::new(3);
        let rows = 70;
        let states: Vec<f32> = (0..rows * STATE_LEN)
            .map(|_| rng.uniform(0.0, 1.0) as f32)
            .collect();
        for mut l in learners(0) {
            let dims = l.sub_actions().len();
            let mut batch = vec![0; rows * dims];
            l.act_greedy_batch(&states, &mut batch);
            let mut alone = vec![0; rows * dims];
            for (s, a) in states
                .chunks_exact(STATE_LEN)
                .zip(alone.chunks_exact_mut(dims))
            {
                l.act_greedy(s, a);
            }
            assert_eq!(batch, alone);
            let mut distinct: Vec<&[usize]> = batch.chunks_exact(dims).collect();
            distinct.sort();
            distinct.dedup();
            assert!(
                distinct.len() > 5,
                "only {} distinct actions",
                distinct.len()
            );
        }
    }

    /// Missions in lockstep end as each does alone (metrics and trace digest), cut or not.
    #[test]
    fn lockstep_missions_run_as_alone() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let seeds = [11, 12, 13, 14, 15];
        for cut in [0, 23] {
            for mut l in learners(cut) {
                let mut envs: Vec<MissionEnv> = seeds
                    .iter()
                    .map(|_| MissionEnv::new(s, RewardWeights::default()))
                    .collect();
                let steps = run_greedy_lockstep(l.as_mut(), &mut envs, &seeds);
                if cut == 0 {
                    let mut lengths = steps.clone();
                    lengths.sort();
                    lengths.dedup();
                    assert!(lengths.len() > 2, "missions of one length: {steps:?}");
                }
                for (i, &seed) in seeds.iter().enumerate() {
                    let mut one = [MissionEnv::new(s, RewardWeights::default())];
                    let alone = run_greedy_lockstep(l.as_mut(), &mut one, &[seed]);
                    assert_eq!(steps[i], alone[0]);
                    let m = |e: &MissionEnv| *e.mission().unwrap().metrics();
                    assert_eq!(m(&envs[i]), m(&one[0]), "mission {i}, cut {cut}");
                    if cut > 0 {
                        assert_eq!(steps[i], cut);
                    }
                }
            }
        }
    }
}
