//! The Gymnasium semantics over the learners' environment: seeding, episodes, terminated
//! against truncated, checked actions, and the vectorized form.
//!
//! Seeding: [`GymEnv::seed`]`(S)` makes episode `k` after it the mission seeded
//! `derive_seed(S, k)`, which is mission `k` of `robocluster evaluate --seed S`. So
//! `reset(seed=S)` followed by plain `reset()`s walks the CLI's missions in order.

use rayon::prelude::*;

use crate::upstream::{self, Env, MissionEnv, MissionRow, Outcome, RewardWeights, ValidSettings};
use crate::upstream::{DIMS, STATE_LEN, SUB_ACTIONS};
use crate::GymError;

/// Where an environment is in its episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    /// No reset yet.
    NotReset,
    /// A mission is running.
    Running,
    /// The mission ended (terminated or truncated); only a reset may follow.
    Ended,
}

/// The episode in progress: its index since the last seeding and its mission seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Episode {
    /// Index since the last [`GymEnv::seed`] (0 for a mission given by its own seed).
    pub index: u64,
    /// The mission's seed.
    pub seed: u64,
}

/// What one step returned.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOut {
    /// The trainer's team reward (`robocluster_trainer::mission_env::reward`).
    pub reward: f32,
    /// The mission succeeded or a battery emptied.
    pub terminated: bool,
    /// The mission reached the iteration cap.
    pub truncated: bool,
}

/// One mission environment with Gymnasium's episode rules.
pub struct GymEnv {
    env: MissionEnv,
    base_seed: Option<u64>,
    next_index: u64,
    episode: Option<Episode>,
    phase: Phase,
    state: Vec<f32>,
}

/// Check an action: [`DIMS`] levels, level `d` in `0..SUB_ACTIONS[d]`.
pub fn check_action(action: &[i64]) -> Result<[usize; DIMS], GymError> {
    if action.len() != DIMS {
        return Err(GymError::Value(format!(
            "an action has {DIMS} levels (shape ({DIMS},)), got {}",
            action.len()
        )));
    }
    let mut out = [0usize; DIMS];
    for (d, (&a, o)) in action.iter().zip(out.iter_mut()).enumerate() {
        let n = SUB_ACTIONS[d];
        if a < 0 || a as u64 >= n as u64 {
            return Err(GymError::Value(format!(
                "action[{d}] = {a} is out of range: dimension {d} takes levels 0 to {} (action space MultiDiscrete({SUB_ACTIONS:?}))",
                n - 1
            )));
        }
        *o = a as usize;
    }
    Ok(out)
}

impl GymEnv {
    /// An environment running missions with `settings` and reward `weights`.
    pub fn new(settings: ValidSettings, weights: RewardWeights) -> Self {
        GymEnv {
            env: upstream::mission_env(settings, weights),
            base_seed: None,
            next_index: 0,
            episode: None,
            phase: Phase::NotReset,
            state: vec![0.0; STATE_LEN],
        }
    }

    /// Seed the episode stream: the next [`reset`](Self::reset) starts mission
    /// `derive_seed(base, 0)`, the one after it `derive_seed(base, 1)`, and so on.
    pub fn seed(&mut self, base: u64) {
        self.base_seed = Some(base);
        self.next_index = 0;
    }

    /// Whether the episode stream has been seeded.
    pub fn is_seeded(&self) -> bool {
        self.base_seed.is_some()
    }

    /// Start the next episode of the seeded stream.
    pub fn reset(&mut self) -> Result<Episode, GymError> {
        let base = self.base_seed.ok_or_else(|| {
            GymError::State("the episode stream is not seeded: call seed(S) first".into())
        })?;
        let index = self.next_index;
        self.next_index += 1;
        Ok(self.start(Episode {
            index,
            seed: upstream::derive_seed(base, index),
        }))
    }

    /// Start the mission seeded `mission_seed` itself (episode index 0); the seeded stream
    /// is left where it was.
    pub fn reset_to_mission(&mut self, mission_seed: u64) -> Episode {
        self.start(Episode {
            index: 0,
            seed: mission_seed,
        })
    }

    fn start(&mut self, e: Episode) -> Episode {
        self.env.reset(e.seed, &mut self.state);
        self.episode = Some(e);
        self.phase = Phase::Running;
        e
    }

    /// Decide the open auction with `action` (checked: nothing changes when it is bad), run
    /// the mission to the next auction, and return the reward and how the episode stands.
    pub fn step(&mut self, action: &[i64]) -> Result<StepOut, GymError> {
        let a = check_action(action)?;
        self.step_checked(&a)
    }

    fn step_checked(&mut self, a: &[usize; DIMS]) -> Result<StepOut, GymError> {
        match self.phase {
            Phase::NotReset => {
                return Err(GymError::State(
                    "step() before reset(): call reset() first".into(),
                ))
            }
            Phase::Ended => {
                return Err(GymError::State(
                    "the episode has ended (terminated or truncated): call reset() before step()"
                        .into(),
                ))
            }
            Phase::Running => {}
        }
        let step = self.env.step(a, &mut self.state);
        let outcome = upstream::metrics(&self.env).and_then(|m| m.outcome);
        if step.done {
            self.phase = Phase::Ended;
        }
        Ok(StepOut {
            reward: step.reward,
            terminated: matches!(outcome, Some(Outcome::Success | Outcome::BatteryEmpty)),
            truncated: outcome == Some(Outcome::Timeout),
        })
    }

    /// The state vector now (the next auction's, or the last one's at the end).
    pub fn state(&self) -> &[f32] {
        &self.state
    }

    /// The episode in progress or just ended.
    pub fn episode(&self) -> Option<Episode> {
        self.episode
    }

    /// Iterations and auctions so far in the mission, and the fleet's lowest battery fraction.
    pub fn progress(&self) -> (u32, u32, f64) {
        let (it, au) = upstream::metrics(&self.env).map_or((0, 0), |m| (m.iterations, m.auctions));
        (it, au, upstream::min_battery(&self.env))
    }

    /// The mission's row as `robocluster evaluate` writes it (`mission` = the episode index,
    /// `seed` = the mission seed); `outcome` is `running` until the end.
    pub fn row(&self) -> Option<MissionRow> {
        let e = self.episode?;
        let m = upstream::metrics(&self.env)?;
        Some(MissionRow::new(e.index as usize, e.seed, m))
    }

    /// Whether the episode has ended.
    pub fn ended(&self) -> bool {
        self.phase == Phase::Ended
    }
}

/// A sub-environment's episode that ended at a vector step: its last state and its row.
#[derive(Clone, Debug, PartialEq)]
pub struct Final {
    /// The state the episode ended in.
    pub state: Vec<f32>,
    /// The mission's row.
    pub row: MissionRow,
}

/// What one vector step returned; `states` is `num_envs x STATE_LEN`, row-major.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct VecStepOut {
    /// Every sub-environment's next state (after an automatic reset, the new episode's first).
    pub states: Vec<f32>,
    /// Rewards.
    pub rewards: Vec<f32>,
    /// Terminated flags.
    pub terminated: Vec<bool>,
    /// Truncated flags.
    pub truncated: Vec<bool>,
    /// For each sub-environment whose episode ended at this step, its end.
    pub finals: Vec<Option<Final>>,
}

/// `N` mission environments stepped in one call, in parallel (rayon). Episodes reset
/// automatically in the step that ends them (Gymnasium's same-step autoreset): the state
/// returned is the next episode's first, the ended one's is in [`VecStepOut::finals`].
/// Sub-environment `i` is exactly a [`GymEnv`] seeded with the `i`-th seed and reset after
/// each of its episodes.
pub struct VecGymEnv {
    envs: Vec<GymEnv>,
}

impl VecGymEnv {
    /// `n` environments (at least 1) with the same settings and weights.
    pub fn new(
        n: usize,
        settings: ValidSettings,
        weights: RewardWeights,
    ) -> Result<Self, GymError> {
        if n == 0 {
            return Err(GymError::Value("num_envs must be at least 1".into()));
        }
        let envs = (0..n).map(|_| GymEnv::new(settings, weights)).collect();
        Ok(VecGymEnv { envs })
    }

    /// Number of sub-environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Always `false` (at least one sub-environment).
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The sub-environments.
    pub fn envs(&self) -> &[GymEnv] {
        &self.envs
    }

    /// Seed sub-environment `i` with `seeds[i]` and start its first episode; `states` gets
    /// every first state (row-major).
    pub fn reset(&mut self, seeds: &[u64], states: &mut Vec<f32>) -> Result<(), GymError> {
        if seeds.len() != self.envs.len() {
            return Err(GymError::Value(format!(
                "{} seeds for {} environments",
                seeds.len(),
                self.envs.len()
            )));
        }
        states.clear();
        for (e, &s) in self.envs.iter_mut().zip(seeds) {
            e.seed(s);
            e.reset()?;
            states.extend_from_slice(e.state());
        }
        Ok(())
    }

    /// Step every sub-environment with its action (`actions` is `num_envs x DIMS`,
    /// row-major). Every action is checked first: on any error nothing has changed.
    pub fn step(&mut self, actions: &[i64], out: &mut VecStepOut) -> Result<(), GymError> {
        let n = self.envs.len();
        if actions.len() != n * DIMS {
            return Err(GymError::Value(format!(
                "actions have shape ({n}, {DIMS}) for {n} environments, got {} values",
                actions.len()
            )));
        }
        let mut checked = Vec::with_capacity(n);
        for (i, a) in actions.chunks_exact(DIMS).enumerate() {
            checked.push(check_action(a).map_err(|e| e.in_env(i))?);
        }
        if let Some(i) = self.envs.iter().position(|e| e.phase != Phase::Running) {
            return Err(GymError::State(format!(
                "environment {i} has no running episode: call reset() first"
            )));
        }
        let results: Vec<Result<(StepOut, Option<Final>), GymError>> = self
            .envs
            .par_iter_mut()
            .zip(checked.par_iter())
            .map(|(e, a)| {
                let s = e.step_checked(a)?;
                let fin = if e.ended() {
                    let row = e.row().ok_or_else(|| GymError::Internal("no row".into()))?;
                    let state = e.state().to_vec();
                    e.reset()?;
                    Some(Final { state, row })
                } else {
                    None
                };
                Ok((s, fin))
            })
            .collect();
        out.states.clear();
        out.rewards.clear();
        out.terminated.clear();
        out.truncated.clear();
        out.finals.clear();
        for (e, r) in self.envs.iter().zip(results) {
            let (s, fin) = r?;
            out.states.extend_from_slice(e.state());
            out.rewards.push(s.reward);
            out.terminated.push(s.terminated);
            out.truncated.push(s.truncated);
            out.finals.push(fin);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::upstream::{market_action, ConfigSource, Settings, TaskSet};

    fn market() -> Vec<i64> {
        market_action().iter().map(|&l| l as i64).collect()
    }

    fn env(settings: ValidSettings) -> GymEnv {
        GymEnv::new(settings, RewardWeights::default())
    }

    /// Runs one episode with `policy` (state -> action) and returns (rewards, states, row).
    fn episode(
        e: &mut GymEnv,
        mut policy: impl FnMut(&[f32]) -> Vec<i64>,
    ) -> (Vec<f32>, Vec<f32>, MissionRow, StepOut) {
        let (mut rewards, mut states) = (vec![], e.state().to_vec());
        loop {
            let a = policy(e.state());
            let s = e.step(&a).unwrap();
            rewards.push(s.reward);
            states.extend_from_slice(e.state());
            if s.terminated || s.truncated {
                return (rewards, states, e.row().unwrap(), s);
            }
        }
    }

    #[test]
    fn market_episodes_are_the_clis_missions() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let mut e = env(s);
        e.seed(1);
        let cli = upstream::market_rows(&s, 3, 1);
        for want in &cli {
            e.reset().unwrap();
            let (_, _, row, _) = episode(&mut e, |_| market());
            assert_eq!(&row, want);
        }
    }

    #[test]
    fn terminated_and_truncated_follow_the_outcome() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let mut e = env(s);
        e.seed(7);
        e.reset().unwrap();
        let (_, _, row, last) = episode(&mut e, |_| market());
        assert!(last.terminated && !last.truncated, "{row:?}");
        // An iteration cap of 20 truncates every mission.
        let capped = Settings {
            max_iterations: 20,
            ..s.into_inner()
        }
        .validate()
        .unwrap();
        let mut e = env(capped);
        e.seed(7);
        e.reset().unwrap();
        let (_, _, row, last) = episode(&mut e, |_| market());
        assert!(last.truncated && !last.terminated);
        assert_eq!(row.outcome, "timeout");
        assert_eq!(row.iterations, 20);
    }

    #[test]
    fn bad_use_is_an_error_and_changes_nothing() {
        let mut e = env(Settings::paper(TaskSet::Set1).validate().unwrap());
        assert!(matches!(e.step(&market()), Err(GymError::State(_))));
        assert!(matches!(e.reset(), Err(GymError::State(_))));
        e.seed(3);
        e.reset().unwrap();
        let before = e.state().to_vec();
        for bad in [
            vec![0; 6],
            vec![9, 0, 0, 0, 0, 0, 0],
            vec![0, 0, 0, 0, 0, 0, 6],
            vec![-1, 0, 0, 0, 0, 0, 0],
        ] {
            let err = e.step(&bad).unwrap_err();
            assert!(matches!(err, GymError::Value(_)), "{err}");
        }
        assert_eq!(e.state(), &before[..]);
        assert_eq!(e.progress().1, 0, "no auction was closed");
        let _ = episode(&mut e, |_| market());
        let err = e.step(&market()).unwrap_err();
        assert!(err.to_string().contains("has ended"), "{err}");
    }

    #[test]
    fn same_seed_same_episode() {
        let s = Settings::paper(TaskSet::Set2).validate().unwrap();
        let mut e = env(s);
        let run = |e: &mut GymEnv| {
            e.seed(11);
            e.reset().unwrap();
            let mut k = 0u64;
            // A policy that varies with the state and the step, so the actions matter.
            episode(e, move |st| {
                k += 1;
                (0..DIMS)
                    .map(|d| ((st[d] * 97.0) as i64 + k as i64 + d as i64) % SUB_ACTIONS[d] as i64)
                    .collect()
            })
        };
        let a = run(&mut e);
        let b = run(&mut e);
        assert_eq!(a, b);
        assert_eq!(
            e.episode(),
            Some(Episode {
                index: 0,
                seed: upstream::derive_seed(11, 0)
            })
        );
        assert_eq!(e.reset_to_mission(5).seed, 5);
    }

    #[test]
    fn the_vector_env_is_n_single_envs() {
        let s = Settings {
            max_iterations: 60,
            ..Settings::paper(TaskSet::Set1)
        }
        .validate()
        .unwrap();
        let seeds = [4u64, 9, 4];
        let n = seeds.len();
        let mut v = VecGymEnv::new(n, s, RewardWeights::default()).unwrap();
        let mut singles: Vec<GymEnv> = seeds
            .iter()
            .map(|&sd| {
                let mut e = env(s);
                e.seed(sd);
                e.reset().unwrap();
                e
            })
            .collect();
        let mut states = vec![];
        v.reset(&seeds, &mut states).unwrap();
        let want: Vec<f32> = singles.iter().flat_map(|e| e.state().to_vec()).collect();
        assert_eq!(states, want);
        let mut out = VecStepOut::default();
        let mut ended = 0;
        for t in 0..150i64 {
            // Different actions per environment and step.
            let actions: Vec<i64> = (0..n as i64)
                .flat_map(|i| {
                    (0..DIMS).map(move |d| (t + 3 * i + d as i64) % SUB_ACTIONS[d] as i64)
                })
                .collect();
            v.step(&actions, &mut out).unwrap();
            for (i, e) in singles.iter_mut().enumerate() {
                let st = e.step(&actions[i * DIMS..(i + 1) * DIMS]).unwrap();
                assert_eq!(out.rewards[i], st.reward);
                assert_eq!(
                    (out.terminated[i], out.truncated[i]),
                    (st.terminated, st.truncated)
                );
                if st.terminated || st.truncated {
                    let fin = out.finals[i].as_ref().unwrap();
                    assert_eq!(fin.state, e.state());
                    assert_eq!(Some(&fin.row), e.row().as_ref());
                    e.reset().unwrap();
                    ended += 1;
                } else {
                    assert!(out.finals[i].is_none());
                }
                assert_eq!(&out.states[i * STATE_LEN..(i + 1) * STATE_LEN], e.state());
            }
        }
        assert!(ended >= n, "every environment ended an episode ({ended})");
        // A bad action in one environment steps none of them.
        let before = out.states.clone();
        let mut bad = market().repeat(n);
        bad[DIMS + 2] = 7;
        let err = v.step(&bad, &mut out).unwrap_err();
        assert!(err.to_string().contains("environment 1"), "{err}");
        let mut probe = vec![];
        let now: Vec<f32> = v.envs().iter().flat_map(|e| e.state().to_vec()).collect();
        assert_eq!(now, before);
        assert!(v.reset(&[1, 2], &mut probe).is_err());
        assert!(VecGymEnv::new(0, s, RewardWeights::default()).is_err());
    }

    #[test]
    fn settings_and_weights_are_checked() {
        let e = upstream::settings(Some(4), None, &ConfigSource::Paper).unwrap_err();
        assert!(e.to_string().contains("set must be 1, 2 or 3"), "{e}");
        let e = upstream::settings(None, Some(-1.0), &ConfigSource::Paper).unwrap_err();
        assert!(e.to_string().contains("battery_wh"), "{e}");
        let t: toml::Table = "batery_wh = 3.0".parse().unwrap();
        let e = upstream::settings(None, None, &ConfigSource::Table(t)).unwrap_err();
        assert!(e.to_string().contains("unknown setting `batery_wh`"), "{e}");
        let t: toml::Table = "task_set = 3\nmax_iterations = 50".parse().unwrap();
        let s = upstream::settings(Some(2), Some(300.0), &ConfigSource::Table(t)).unwrap();
        assert_eq!(
            (s.task_set, s.battery_wh, s.max_iterations),
            (TaskSet::Set2, 300.0, 50)
        );
        let e = upstream::settings(None, None, &ConfigSource::File("/nonexistent.toml".into()))
            .unwrap_err();
        assert!(e.to_string().contains("/nonexistent.toml"), "{e}");
        let r: toml::Table = "progress = 1.5".parse().unwrap();
        let w = upstream::reward_weights(Some(&r)).unwrap();
        assert_eq!(
            w,
            RewardWeights {
                progress: 1.5,
                ..RewardWeights::default()
            }
        );
        let r: toml::Table = "progres = 1.5".parse().unwrap();
        assert!(upstream::reward_weights(Some(&r))
            .unwrap_err()
            .to_string()
            .contains("progres"));
        let r: toml::Table = "time = nan".parse().unwrap();
        let e = upstream::reward_weights(Some(&r)).unwrap_err();
        assert!(e.to_string().contains("`time` must be a finite"), "{e}");
    }
}
