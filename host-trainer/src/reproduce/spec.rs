//! The phases of a reproduction as data: which phases a plan has, in which stage each runs,
//! what each needs, and which worker of N computes it.
//!
//! A plan's phase list is a pure function of the plan ([`phase_list`]). Stages order the
//! dependencies: every phase needs only phases of earlier stages, so the phases of one stage
//! can be computed in any order and by any number of workers at once (a Slurm job array per
//! stage, `--dependency=afterok` between them; scripts/slurm/).
//!
//! | stage | phases | needs |
//! |---|---|---|
//! | 1 | baselines, static searches, trainings, Market's sweep points | nothing |
//! | 2 | static evaluations, learned evaluations, int8 exports, BDQ's sweep points | a search or a training |
//! | 3 | firmware evaluations | an export |

use serde::Serialize;

use super::{ReproducePlan, TrainJob};
use crate::method::Method;

/// The last stage.
pub const STAGES: u8 = 3;

/// One phase of a reproduction.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Spec {
    /// Local, Local at ten times the battery, or Market, on the evaluation missions of `set`.
    Baseline {
        /// The baseline.
        method: Method,
        /// Task set.
        set: u8,
    },
    /// The best fixed action by coordinate descent on training seeds.
    Search {
        /// Task set.
        set: u8,
    },
    /// The searched action on the evaluation missions.
    StaticEval {
        /// Task set.
        set: u8,
    },
    /// One training of a learner.
    Train {
        /// Which training.
        #[serde(flatten)]
        job: TrainJob,
    },
    /// A trained model on the evaluation missions.
    LearnedEval {
        /// Which training's model.
        #[serde(flatten)]
        job: TrainJob,
    },
    /// A trained BDQ of the paper protocol quantized to int8 (`export-weights`).
    Export {
        /// Task set.
        set: u8,
        /// Training seed index.
        seed: usize,
    },
    /// The exported file run by the firmware crate on the evaluation missions.
    FirmwareEval {
        /// Task set.
        set: u8,
        /// Training seed index.
        seed: usize,
    },
    /// One point of Fig. 11's sweep on set 1: Market, or the paper protocol's BDQ of
    /// training seed 0.
    Sweep {
        /// Market or BDQ.
        method: Method,
        /// Initial battery, Wh.
        battery_wh: f64,
    },
}

impl Spec {
    /// The phase's name: its record is `phases/NAME.json`.
    pub fn name(&self) -> String {
        match *self {
            Spec::Baseline { method, set } => format!("{method}-set{set}"),
            Spec::Search { set } => format!("static-search-set{set}"),
            Spec::StaticEval { set } => format!("static-set{set}"),
            Spec::Train { job } => format!("train-{}", super::job_name(job)),
            Spec::LearnedEval { job } => super::job_name(job),
            Spec::Export { set, seed } => format!("export-bdq-set{set}-seed{seed}"),
            Spec::FirmwareEval { set, seed } => format!("firmware-set{set}-seed{seed}"),
            Spec::Sweep { method, battery_wh } => format!("sweep-{method}-{battery_wh:.0}wh"),
        }
    }

    /// The phases whose results this one needs (all of earlier stages).
    pub fn needs(&self) -> Vec<Spec> {
        match *self {
            Spec::StaticEval { set } => vec![Spec::Search { set }],
            Spec::LearnedEval { job } => vec![Spec::Train { job }],
            Spec::Export { set, seed } => vec![Spec::Train {
                job: super::paper_bdq(set, seed),
            }],
            Spec::FirmwareEval { set, seed } => vec![Spec::Export { set, seed }],
            Spec::Sweep {
                method: Method::Bdq,
                ..
            } => vec![Spec::Train {
                job: super::paper_bdq(1, 0),
            }],
            _ => Vec::new(),
        }
    }

    /// The stage it runs in: one more than the latest stage it needs.
    pub fn stage(&self) -> u8 {
        1 + self.needs().iter().map(Spec::stage).max().unwrap_or(0)
    }

    /// Whether it is a training (trainings of a stage run two at a time, each on one core).
    pub fn is_training(&self) -> bool {
        matches!(self, Spec::Train { .. })
    }
}

/// Every phase of `plan`, in the order their results enter the report (the order of
/// `Reproduction::evaluations`).
pub fn phase_list(plan: &ReproducePlan) -> Vec<Spec> {
    let mut list = Vec::new();
    for &set in &plan.sets {
        for method in [Method::Local, Method::Local10x, Method::Market] {
            list.push(Spec::Baseline { method, set });
        }
    }
    for &set in &plan.sets {
        list.extend([Spec::Search { set }, Spec::StaticEval { set }]);
    }
    let jobs = plan.training_jobs();
    list.extend(jobs.iter().map(|&job| Spec::Train { job }));
    list.extend(jobs.iter().map(|&job| Spec::LearnedEval { job }));
    let bdq = plan.learners.contains(&crate::train::LearnerKind::Bdq)
        && plan.protocols.contains(&crate::protocol::Protocol::Paper);
    if bdq {
        for &set in &plan.sets {
            for seed in 0..plan.train_seeds {
                list.extend([Spec::Export { set, seed }, Spec::FirmwareEval { set, seed }]);
            }
        }
    }
    if plan.sets.contains(&1) {
        for &battery_wh in &plan.sweep_wh {
            list.push(Spec::Sweep {
                method: Method::Market,
                battery_wh,
            });
            if bdq {
                list.push(Spec::Sweep {
                    method: Method::Bdq,
                    battery_wh,
                });
            }
        }
    }
    list
}

/// Which share of the phases one process computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Worker {
    /// This worker, `0..count`.
    pub index: usize,
    /// Workers in all.
    pub count: usize,
}

impl Worker {
    /// The one worker of a single-process run.
    pub const ALL: Worker = Worker { index: 0, count: 1 };

    /// Parses `K/N` (worker K of N, `0 <= K < N`).
    pub fn parse(s: &str) -> Result<Worker, BadWorker> {
        let bad = || BadWorker(s.to_string());
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) = (
            k.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Worker { index, count })
    }

    /// The phases of `stage` that fall to this worker: the stage's phases in list order,
    /// dealt round-robin (phase `i` of the stage to worker `i mod N`).
    pub fn share(&self, list: &[Spec], stage: u8) -> Vec<Spec> {
        list.iter()
            .filter(|s| s.stage() == stage)
            .enumerate()
            .filter(|(i, _)| i % self.count == self.index)
            .map(|(_, s)| *s)
            .collect()
    }
}

/// A `--worker` value that is not `K/N` with `0 <= K < N` (the value given).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("--worker {0:?}: expected K/N with 0 <= K < N, e.g. 0/4")]
pub struct BadWorker(pub String);

/// One line of `reproduce --plan`.
#[derive(Serialize)]
pub struct PlanLine {
    /// The phase's name (its record: `phases/NAME.json`).
    pub name: String,
    /// Its stage.
    pub stage: u8,
    /// What it is.
    #[serde(flatten)]
    pub spec: Spec,
    /// Names of the phases it needs.
    pub needs: Vec<String>,
    /// Its cache key, where it is known before anything runs (`null` for a static
    /// evaluation, whose key holds the action its search finds).
    pub key: Option<serde_json::Value>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_follow_the_needs() {
        let plan = ReproducePlan::quick(0);
        let list = phase_list(&plan);
        for s in &list {
            for n in s.needs() {
                assert!(n.stage() < s.stage(), "{} needs {}", s.name(), n.name());
                assert!(
                    list.contains(&n),
                    "{} needs {}, not in the plan",
                    s.name(),
                    n.name()
                );
            }
        }
        let count = |st| list.iter().filter(|s| s.stage() == st).count();
        // Quick: 3 sets x (3 baselines + 1 search + 2 protocols x 6 trainings) + 3 Market
        // sweep points; 3 x (1 + 2 x 6 + 2) + 3 BDQ sweep points; 3 x 2 firmware evaluations.
        assert_eq!((count(1), count(2), count(3)), (51, 48, 6));
        assert_eq!(list.len(), 105);
        let mut names: Vec<String> = list.iter().map(Spec::name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), list.len(), "names are unique");
    }

    #[test]
    fn workers_share_every_phase_once() {
        let list = phase_list(&ReproducePlan::quick(0));
        for count in 1..5 {
            let mut seen = Vec::new();
            for index in 0..count {
                for stage in 1..=STAGES {
                    seen.extend(Worker { index, count }.share(&list, stage));
                }
            }
            assert_eq!(seen.len(), list.len());
            assert!(list.iter().all(|s| seen.contains(s)));
        }
    }

    #[test]
    fn worker_flags_parse_or_say_why_not() {
        assert_eq!(Worker::parse("1/4"), Ok(Worker { index: 1, count: 4 }));
        for bad in ["4/4", "1", "a/2", "0/0", "-1/2", "1/2/3"] {
            let e = Worker::parse(bad).unwrap_err().to_string();
            assert!(e.contains("K/N"), "{bad}: {e}");
        }
    }
}
