//! The two named training protocols (issue 15): `paper` and `robocluster`.
//!
//! A protocol is the plan a training run starts from; `train --missions`, `--select-every`,
//! `--select-missions` and a learner file (`train --learner`) overlay it, and `train.json`
//! records which one it was.
//!
//! * **`paper`**: Table VII's learner settings and the paper's 40 training missions, with
//!   the model selection of issue 22 (every 5 missions on 20 training-side missions). This is
//!   what `TrainPlan::new` builds.
//! * **`robocluster`**: our recipe, chosen on training seeds only (docs/results.md, "The
//!   robocluster protocol"): [`ROBOCLUSTER_MISSIONS`] training missions; Adam's learning rate
//!   1e-4, the Huber TD loss, Xavier-uniform weights with zero biases and learning from the
//!   1000th transition (the BDQ reference's values, issue 22's ablation); a replay memory of
//!   [`ROBOCLUSTER_MEMORY`] transitions; the target network copied every
//!   [`ROBOCLUSTER_TARGET_EVERY`] iterations; one learning step every
//!   [`ROBOCLUSTER_TRAIN_EVERY`] iterations; demonstrations, DQfD's way
//!   ([`crate::demos`], [`crate::rl::bdq::DemoConfig`]): [`ROBOCLUSTER_DEMO_MISSIONS`]
//!   missions of the best fixed rule `tune-static` finds on the run's training side,
//!   [`ROBOCLUSTER_PRETRAIN_STEPS`] pre-training steps on them, then a quarter of every batch
//!   with the large-margin loss (weight 1, margin 0.8); and a greedy evaluation on
//!   [`ROBOCLUSTER_SELECT_MISSIONS`] training-side missions every
//!   [`ROBOCLUSTER_SELECT_EVERY`] training missions, which is both the learning curve
//!   (`selection.csv`) and the model selection, a later model replacing the selected one
//!   only by failing fewer of them ([`Ties::Earlier`]). Every learner (BDQ, MA-S, MA-T) gets the
//!   same changes: for the multi-agent learners they apply to each sub-agent.

use serde::{Deserialize, Serialize};

use crate::demos::{DemoPolicy, Demonstrator};
use crate::rl::bdq::{BdqConfig, DemoConfig, TdLoss};
use crate::rl::net::InitScheme;
use crate::train::{Pick, Selection, Ties, TrainPlan};

/// A named training protocol (see the module documentation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Protocol {
    /// Table VII and the paper's 40 training missions.
    #[default]
    Paper,
    /// Our recipe, chosen on training seeds (module documentation).
    Robocluster,
}

/// Training missions of the paper's protocol (IV-C: 40).
pub const PAPER_MISSIONS: usize = 40;

/// Training missions of the `robocluster` protocol (issue 15's budget: at most 400; the
/// learning curves on training seeds had flattened by 200, docs/results.md).
pub const ROBOCLUSTER_MISSIONS: usize = 200;

/// Replay memory of the `robocluster` protocol, in transitions (Table VII: 256, about four
/// missions of auctions; this holds about 150).
pub const ROBOCLUSTER_MEMORY: usize = 10_000;

/// The `robocluster` protocol's target-network period, in environment iterations (Table VII:
/// 40, i.e. 20 learner steps; this is 1000 learner steps).
pub const ROBOCLUSTER_TARGET_EVERY: u64 = 2000;

/// Demonstration missions of the `robocluster` protocol (the tuned static rule's).
pub const ROBOCLUSTER_DEMO_MISSIONS: usize = 20;

/// Pre-training steps of the `robocluster` protocol on the demonstrations alone.
pub const ROBOCLUSTER_PRETRAIN_STEPS: u64 = 2000;

/// The `robocluster` protocol's evaluation period, in training missions: the learning
/// curve's step (issue 15: every 20 missions).
pub const ROBOCLUSTER_SELECT_EVERY: usize = 20;

/// The `robocluster` protocol's learning period, in environment iterations: one replay step
/// every 4th auction (Table VII: every auction; Mnih et al.'s update frequency of 4). At this
/// period every selected model of 30 trainings on training seeds was the same as at every
/// auction, and a training costs 0.59-0.72 of one at every auction (docs/results.md, "A
/// learning step every 4th auction").
pub const ROBOCLUSTER_TRAIN_EVERY: u64 = 4;

/// Greedy training-side missions per evaluation of the `robocluster` protocol. Issue 15's
/// curve asks for 100 held-out missions; at 100, a model failing 2-4 % of the evaluation
/// missions failed none of them and was selected (docs/results.md, "Model selection's
/// tie-break"), so the protocol evaluates on 300.
pub const ROBOCLUSTER_SELECT_MISSIONS: usize = 300;

impl Protocol {
    /// Its name in outputs and files (`paper`, `robocluster`).
    pub const fn name(self) -> &'static str {
        match self {
            Protocol::Paper => "paper",
            Protocol::Robocluster => "robocluster",
        }
    }

    /// Both, in report order.
    pub const ALL: [Protocol; 2] = [Protocol::Paper, Protocol::Robocluster];

    /// Its training missions.
    pub const fn missions(self) -> usize {
        match self {
            Protocol::Paper => PAPER_MISSIONS,
            Protocol::Robocluster => ROBOCLUSTER_MISSIONS,
        }
    }

    /// Its model selection (and learning curve).
    pub const fn selection(self) -> Selection {
        match self {
            Protocol::Paper => Selection::standard(),
            Protocol::Robocluster => Selection {
                every: ROBOCLUSTER_SELECT_EVERY,
                missions: ROBOCLUSTER_SELECT_MISSIONS,
                model: Pick::Best,
                ties: Ties::Earlier,
            },
        }
    }

    /// The learner settings of the protocol, applied to one BDQ (or one sub-agent): nothing
    /// for `paper`; for `robocluster` the recipe of the module documentation. Seeds, the
    /// auction period and the exploration schedule (set from the missions by the plan) are
    /// left as they are.
    pub fn tune_learner(self, c: &mut BdqConfig) {
        if self == Protocol::Robocluster {
            c.learning_rate = 1e-4;
            c.loss = TdLoss::Huber(1.0);
            c.init = InitScheme::XavierZeroBias;
            c.learning_starts = 1000;
            c.memory_capacity = ROBOCLUSTER_MEMORY;
            c.target_update_every = ROBOCLUSTER_TARGET_EVERY;
            c.train_every = ROBOCLUSTER_TRAIN_EVERY;
            c.demo = DemoConfig {
                margin_weight: 1.0,
                margin: 0.8,
                pretrain_steps: ROBOCLUSTER_PRETRAIN_STEPS,
                batch_share: 0.25,
            };
        }
    }

    /// The protocol's demonstrations: none for `paper`; for `robocluster`
    /// [`ROBOCLUSTER_DEMO_MISSIONS`] missions of the tuned static rule (searched on the run's
    /// training side, [`crate::demos`]).
    pub const fn demonstrator(self) -> Option<Demonstrator> {
        match self {
            Protocol::Paper => None,
            Protocol::Robocluster => Some(Demonstrator {
                policy: DemoPolicy::TunedStatic,
                missions: ROBOCLUSTER_DEMO_MISSIONS,
            }),
        }
    }

    /// `plan` (built by [`TrainPlan::new`], the paper's protocol) turned into this
    /// protocol's: its missions (and with them the exploration schedule), selection and
    /// learner settings, and the protocol recorded.
    pub fn apply(self, plan: &mut TrainPlan) {
        plan.protocol = self;
        plan.set_missions(self.missions());
        plan.selection = self.selection();
        plan.demonstrator = self.demonstrator();
        self.tune_learner(&mut plan.bdq);
        self.tune_learner(&mut plan.multi.agent);
    }
}

/// A protocol name that is neither `paper` nor `robocluster` (the name given).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown protocol `{0}` (paper or robocluster)")]
pub struct UnknownProtocol(pub String);

impl std::str::FromStr for Protocol {
    type Err = UnknownProtocol;

    fn from_str(s: &str) -> Result<Self, UnknownProtocol> {
        Protocol::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| UnknownProtocol(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::LearnerKind;
    use robocluster_shared::settings::Settings;

    #[test]
    fn paper_protocol_is_what_new_builds() {
        let base = TrainPlan::new(
            LearnerKind::Bdq,
            Settings::default().validate().unwrap(),
            40,
            3,
        );
        let mut p = base.clone();
        Protocol::Paper.apply(&mut p);
        assert_eq!(
            serde_json::to_value(&p).ok(),
            serde_json::to_value(&base).ok()
        );
        assert_eq!(p.protocol, Protocol::Paper);
    }

    #[test]
    fn robocluster_protocol_changes_every_learner_and_the_schedule() {
        for kind in [LearnerKind::Bdq, LearnerKind::MaS, LearnerKind::MaT] {
            let mut p = TrainPlan::new(kind, Settings::default().validate().unwrap(), 40, 3);
            Protocol::Robocluster.apply(&mut p);
            assert_eq!(p.missions, 200);
            assert_eq!(
                p.demonstrator.map(|d| d.policy),
                Some(DemoPolicy::TunedStatic)
            );
            assert_eq!(p.selection.every, 20);
            assert_eq!(p.selection.missions, 300);
            assert_eq!(p.selection.ties, Ties::Earlier);
            for c in [&p.bdq, &p.multi.agent] {
                assert_eq!(c.learning_rate, 1e-4);
                assert_eq!(c.loss, TdLoss::Huber(1.0));
                assert_eq!(c.memory_capacity, ROBOCLUSTER_MEMORY);
                // Exploration decays over 4/5 of the 200 missions, counted in missions.
                assert_eq!(c.epsilon.decay_episodes, 160);
                assert_eq!(c.target_update_every, 2000);
                assert_eq!(c.train_every, 4);
                assert_eq!(c.demo.pretrain_steps, 2000);
                assert_eq!(c.seed, 3);
            }
        }
    }

    #[test]
    fn names_round_trip_and_unknown_ones_are_refused() {
        for p in Protocol::ALL {
            assert_eq!(p.name().parse::<Protocol>(), Ok(p));
        }
        let e = "table-vii".parse::<Protocol>().unwrap_err().to_string();
        assert!(e.contains("table-vii") && e.contains("robocluster"), "{e}");
    }
}
