//! The learning environment over the shared simulator: one step per auction.
//!
//! The state is [`robocluster_shared::observation::encode`] of the auction's book (the very
//! function the firmware calls), the action is the 7-dimension [`Action`], and the reward is
//! the team reward of [`reward`] (docs/model.md gives the reasons).

use robocluster_shared::action::{Action, DIMS, SUB_ACTIONS};
use robocluster_shared::mission::{Mission, Mode, Outcome, StepReport};
use robocluster_shared::observation::{encode, STATE_LEN};
use robocluster_shared::settings::ValidSettings;

use crate::rl::env::{Env, Step};

/// Weights of the team reward (docs/model.md).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardWeights {
    /// Per unit of mission progress (mean of E, S, R), so a whole mission earns this much.
    pub progress: f32,
    /// Per iteration elapsed (a cost).
    pub time: f32,
    /// Per unit of the fleet's lowest battery fraction lost (a cost): the mission fails when
    /// any USV runs dry, so the weakest battery is the one to protect.
    pub min_battery: f32,
    /// On success.
    pub success: f32,
    /// On failure (a battery emptied or the iteration cap).
    pub failure: f32,
}

impl Default for RewardWeights {
    fn default() -> Self {
        RewardWeights {
            progress: 20.0,
            time: 0.05,
            min_battery: 5.0,
            success: 10.0,
            failure: -10.0,
        }
    }
}

/// The team reward of one auction round:
/// `progress * dProgress - time * iterations + min_battery * dMinBattery + terminal`.
pub fn reward(w: &RewardWeights, r: &StepReport) -> f32 {
    let d_progress = (r.progress.1 - r.progress.0) as f32;
    let d_battery = (r.min_battery.1 - r.min_battery.0) as f32;
    let terminal = match r.outcome {
        None => 0.0,
        Some(Outcome::Success) => w.success,
        Some(_) => w.failure,
    };
    w.progress * d_progress - w.time * r.iterations as f32 + w.min_battery * d_battery + terminal
}

/// The mission as an [`Env`] for the learners.
pub struct MissionEnv {
    settings: ValidSettings,
    weights: RewardWeights,
    mission: Option<Mission>,
}

impl MissionEnv {
    /// An environment running missions with `settings`.
    pub fn new(settings: ValidSettings, weights: RewardWeights) -> Self {
        MissionEnv {
            settings,
            weights,
            mission: None,
        }
    }

    /// The mission in progress (after [`Env::reset`]).
    pub fn mission(&self) -> Option<&Mission> {
        self.mission.as_ref()
    }

    fn observe(&mut self, out: &mut Vec<f32>) {
        out.clear();
        out.resize(STATE_LEN, 0.0);
        if let Some(m) = self.mission.as_mut() {
            let book = m.open_auction();
            let _ = encode(book, out);
        }
    }
}

impl Env for MissionEnv {
    fn state_len(&self) -> usize {
        STATE_LEN
    }

    fn sub_actions(&self) -> &[usize] {
        &SUB_ACTIONS
    }

    fn reset(&mut self, seed: u64, state: &mut Vec<f32>) {
        self.mission = Some(Mission::new(&self.settings, seed, Mode::Distributed));
        self.observe(state);
    }

    fn step(&mut self, action: &[usize], next_state: &mut Vec<f32>) -> Step {
        let action = Action::from_indices(action).unwrap_or(Action::KEEP_ALL);
        let Some(m) = self.mission.as_mut() else {
            next_state.clear();
            next_state.resize(STATE_LEN, 0.0);
            return Step {
                reward: 0.0,
                done: true,
            };
        };
        let report = m.close_auction(&action);
        let done = m.is_done();
        let r = reward(&self.weights, &report);
        self.observe(next_state);
        Step { reward: r, done }
    }
}

const _: () = assert!(DIMS == 7);

#[cfg(test)]
mod tests {
    use super::*;
    use robocluster_shared::settings::{Settings, TaskSet};

    #[test]
    fn reward_by_hand() {
        let w = RewardWeights::default();
        let r = StepReport {
            iterations: 2,
            progress: (0.10, 0.12),
            min_battery: (0.80, 0.78),
            staffed: 0,
            cancelled: 0,
            disqualified: 0,
            outcome: None,
        };
        // 20 * 0.02 - 0.05 * 2 + 5 * (-0.02) = 0.4 - 0.1 - 0.1 = 0.2
        assert!((reward(&w, &r) - 0.2).abs() < 1e-6);
        let fail = StepReport {
            outcome: Some(Outcome::BatteryEmpty),
            ..r
        };
        assert!((reward(&w, &fail) - (0.2 - 10.0)).abs() < 1e-5);
    }

    #[test]
    fn episodes_run_to_the_end_and_match_the_simulator() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let mut env = MissionEnv::new(s, RewardWeights::default());
        let (mut st, mut next) = (Vec::new(), Vec::new());
        env.reset(9, &mut st);
        assert_eq!(st.len(), STATE_LEN);
        let keep_all = Action::KEEP_ALL.levels().map(|l| l as usize);
        let mut steps = 0;
        loop {
            let step = env.step(&keep_all, &mut next);
            steps += 1;
            assert!(next.iter().all(|x| (0.0..=1.0).contains(x)));
            if step.done {
                break;
            }
        }
        let m = *env.mission().unwrap().metrics();
        let direct = robocluster_shared::mission::run_mission(
            &s,
            9,
            &mut robocluster_shared::mission::Market::default(),
        );
        assert_eq!(m, direct, "the env is the simulator");
        assert_eq!(steps as u32, m.auctions);
    }
}
