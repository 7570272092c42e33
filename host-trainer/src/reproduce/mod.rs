//! `robocluster reproduce`: section VI of the paper end to end, and what it only argued.
//!
//! Phases, each a pure function of its settings and seeds:
//! 1. **baselines**: Local at 325 Wh and at 3250 Wh, Market, on each set;
//! 2. **tuned static**: the best fixed action by coordinate descent on training seeds;
//! 3. **train**: BDQ, MA-T and MA-S on each set, for several training seeds, under each
//!    training protocol of the plan (`paper`: Table VII and 40 missions; `robocluster`: our
//!    recipe, [`crate::protocol`], with its demonstrator searched per training seed);
//! 4. **evaluate**: every trained model on the evaluation seeds (greedy, no learning);
//! 5. **firmware**: every trained BDQ exported to int8 and run by the firmware crate (host
//!    build) on the evaluation seeds, beside its float network;
//! 6. **sweep** (Fig. 11): set 1, BDQ and Market, initial battery 250..400 Wh;
//! 7. **report**: `REPORT.md`, the figures (PNG and SVG), every mission's row in CSV.
//!
//! The run is resumable: a phase whose outputs exist and whose recorded settings equal the
//! current ones is not redone (`phases/NAME.json` holds both).
//!
//! Seeds: evaluation missions use the run's seed directly (mission `i` of a phase is seeded
//! `derive_seed(seed ^ phase tag, i)` so every phase is independent, the same phase on two
//! methods uses the same missions); training seed `k` of a learner is `derive_seed(seed, 1000 +
//! k)`; the static search uses its own tag (`static_search::SEARCH_SEED_TAG`).

mod phases;
mod report;
mod spec;

pub use report::pct;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget};
use rayon::prelude::*;
use robocluster_shared::action::Action;
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::{Settings, TaskSet, ValidSettings};
use serde::{Deserialize, Serialize};

use crate::eval::{progress_bar, run_missions, summarize, Runner, Summary};
use crate::method::{Decider, Method, Source};
use crate::protocol::Protocol;
use crate::static_search::Budget;
use crate::train::{self, LearnerKind, TrainPlan};
use phases::{Phase, Phases};
pub use spec::{phase_list, PlanLine, Spec, Worker, STAGES};

/// What a reproduction runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReproducePlan {
    /// Seed of the whole run.
    pub seed: u64,
    /// Training missions per learner (the paper: 40).
    pub train_missions: usize,
    /// Training seeds per learner and set.
    pub train_seeds: usize,
    /// Evaluation missions per method and set (the paper: 1000).
    pub eval_missions: usize,
    /// Missions per trial of the static search (training seeds).
    pub static_missions: usize,
    /// Coordinate-descent passes of the static search.
    pub static_passes: usize,
    /// Initial batteries of the Fig. 11 sweep, Wh.
    pub sweep_wh: Vec<f64>,
    /// Missions per point of the sweep.
    pub sweep_missions: usize,
    /// The learners trained.
    pub learners: Vec<LearnerKind>,
    /// The task sets.
    pub sets: Vec<u8>,
    /// Learner settings file applied to every training (as `train --learner`).
    pub learner_file: Option<PathBuf>,
    /// The training protocols every learner is trained under, in report order (runs
    /// recorded before protocols existed read `paper` alone).
    #[serde(default = "paper_only")]
    pub protocols: Vec<Protocol>,
    /// The sizes of the `robocluster` protocol's trainings.
    #[serde(default = "RoboclusterSizes::protocol")]
    pub robocluster: RoboclusterSizes,
    /// Calibration missions of each int8 export.
    pub calibration_missions: usize,
    /// Version of robocluster.
    pub version: String,
}

impl ReproducePlan {
    /// The full reproduction: the paper's protocol (40 training missions, 1000 evaluation
    /// missions) and the `robocluster` protocol at its own sizes, 5 training seeds per
    /// learner, set and protocol (issue 15), the 250-400 Wh sweep.
    pub fn full(seed: u64) -> Self {
        ReproducePlan {
            seed,
            train_missions: 40,
            train_seeds: 5,
            eval_missions: 1000,
            static_missions: 200,
            static_passes: 2,
            sweep_wh: (0..7).map(|i| 250.0 + 25.0 * i as f64).collect(),
            sweep_missions: 1000,
            learners: vec![LearnerKind::Bdq, LearnerKind::MaT, LearnerKind::MaS],
            sets: vec![1, 2, 3],
            learner_file: None,
            protocols: Protocol::ALL.to_vec(),
            robocluster: RoboclusterSizes::PROTOCOL,
            calibration_missions: crate::export::DEFAULT_CALIBRATION_MISSIONS,
            version: env!("CARGO_PKG_VERSION").into(),
        }
    }

    /// The trainings, protocols first, then sets, learners and training seeds.
    pub fn training_jobs(&self) -> Vec<TrainJob> {
        let mut jobs = Vec::new();
        for &protocol in &self.protocols {
            for &set in &self.sets {
                for &learner in &self.learners {
                    jobs.extend((0..self.train_seeds).map(|seed| TrainJob {
                        set,
                        learner,
                        seed,
                        protocol,
                    }));
                }
            }
        }
        jobs
    }

    /// `--quick`: the same code paths on fewer missions.
    pub fn quick(seed: u64) -> Self {
        ReproducePlan {
            train_missions: 8,
            train_seeds: 2,
            eval_missions: 100,
            static_missions: 40,
            static_passes: 1,
            sweep_wh: vec![250.0, 325.0, 400.0],
            sweep_missions: 100,
            calibration_missions: 20,
            robocluster: RoboclusterSizes {
                missions: 4,
                select_missions: 10,
                search_missions: 10,
                pretrain_steps: 50,
            },
            ..Self::full(seed)
        }
    }

    /// The training plan of `job`: seed `derive_seed(seed, 1000 + k)` for training seed `k`;
    /// the paper protocol at the plan's training missions, or the `robocluster` protocol at
    /// the plan's [`RoboclusterSizes`] (its demonstrator still to be searched); then the
    /// learner file, as `train --learner` applies it.
    pub fn train_plan(&self, job: TrainJob) -> Result<TrainPlan> {
        let p = self;
        let seed = derive_seed(p.seed, 1000 + job.seed as u64);
        let settings = paper_settings(job.set)?;
        let mut tp = match job.protocol {
            Protocol::Paper => TrainPlan::new(job.learner, settings, p.train_missions, seed),
            Protocol::Robocluster => {
                let sizes = p.robocluster;
                let mut tp = TrainPlan::with_protocol(job.learner, settings, job.protocol, seed);
                tp.set_missions(sizes.missions);
                tp.selection.missions = sizes.select_missions;
                tp.bdq.demo.pretrain_steps = sizes.pretrain_steps;
                tp.multi.agent.demo.pretrain_steps = sizes.pretrain_steps;
                tp
            }
        };
        if let Some(f) = &p.learner_file {
            train::apply_learner_file(&mut tp, f)?;
        }
        Ok(tp)
    }
}

/// One training of a reproduction: seed `seed` of `learner` on `set` under `protocol`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct TrainJob {
    /// Task set.
    pub set: u8,
    /// The learner.
    pub learner: LearnerKind,
    /// Training seed index.
    pub seed: usize,
    /// The training protocol.
    pub protocol: Protocol,
}

/// The sizes of a reproduction's `robocluster` trainings: the protocol's own in the full run
/// ([`RoboclusterSizes::PROTOCOL`], so that each training is `train --protocol robocluster`
/// with the reproduction's training seed), smaller in `--quick`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RoboclusterSizes {
    /// Training missions.
    pub missions: usize,
    /// Greedy training-side missions per model selection.
    pub select_missions: usize,
    /// Missions per trial of the demonstrator's search (on the training seed's side).
    pub search_missions: usize,
    /// Pre-training steps on the demonstrations.
    pub pretrain_steps: u64,
}

/// The protocols of runs recorded before protocols existed.
fn paper_only() -> Vec<Protocol> {
    vec![Protocol::Paper]
}

impl RoboclusterSizes {
    /// [`RoboclusterSizes::PROTOCOL`], as a function (serde's default).
    pub const fn protocol() -> Self {
        Self::PROTOCOL
    }

    /// The protocol's own sizes.
    pub const PROTOCOL: RoboclusterSizes = RoboclusterSizes {
        missions: crate::protocol::ROBOCLUSTER_MISSIONS,
        select_missions: crate::protocol::ROBOCLUSTER_SELECT_MISSIONS,
        search_missions: crate::demos::TUNED_BUDGET.missions,
        pretrain_steps: crate::protocol::ROBOCLUSTER_PRETRAIN_STEPS,
    };

    /// The demonstrator search's budget: the protocol's, at `search_missions` per trial.
    pub fn search_budget(&self) -> Budget {
        Budget {
            missions: self.search_missions,
            ..crate::demos::TUNED_BUDGET
        }
    }
}

/// The paper's figures that the report puts beside ours (section VI; Table IX). Only values
/// the paper states in numbers are here.
pub mod paper {
    use crate::method::Method;

    /// Table IX, set 1: tasks executed per mission, per method, in the order exploration,
    /// search, rescue, path planning, merging.
    pub const TABLE_IX_SET1: [(Method, [f64; 5]); 4] = [
        (Method::Bdq, [50.0, 53.7, 49.6, 66.1, 79.6]),
        (Method::MaT, [45.9, 52.4, 48.6, 54.0, 102.0]),
        (Method::MaS, [50.4, 55.1, 48.8, 62.3, 71.3]),
        (Method::Market, [49.1, 53.8, 48.8, 72.0, 108.5]),
    ];
    /// Table IX, set 2 (MA-S completed none).
    pub const TABLE_IX_SET2: [(Method, [f64; 5]); 3] = [
        (Method::Bdq, [49.0, 49.6, 50.0, 55.3, 69.0]),
        (Method::MaT, [47.6, 55.0, 50.7, 56.0, 70.0]),
        (Method::Market, [51.8, 55.6, 50.9, 71.7, 89.6]),
    ];
    /// Table IX, set 3 (MA-S completed none).
    pub const TABLE_IX_SET3: [(Method, [f64; 5]); 3] = [
        (Method::Bdq, [50.0, 59.9, 50.3, 56.4, 71.2]),
        (Method::MaT, [51.8, 60.0, 46.2, 55.5, 72.1]),
        (Method::Market, [50.2, 54.2, 49.0, 70.4, 91.0]),
    ];
    /// Failure rates the text states: Market 69-78 % (conclusion, VI-B); on an unbalanced
    /// set BDQ 31.8 %, MA-T 19 %, Market 77.8 % (VI-B); MA-S completes nothing on sets 2, 3.
    pub const FAILURE_TEXT: &str = "Market 69-78 % on every set; BDQ and MA-T much lower (up to 30x lower on set 1); on an unbalanced set BDQ 31.8 %, MA-T 19 %, Market 77.8 %; MA-S > 50 % on set 1 and 100 % on sets 2 and 3; BDQ 0 % from 325 Wh up on set 1 (Fig. 11)";
}

/// One evaluated method on one set: its summary, and where its rows are.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Evaluated {
    /// The method.
    pub method: Method,
    /// Task set.
    pub set: u8,
    /// Initial battery, Wh.
    pub battery_wh: f64,
    /// Training seed index for learned methods.
    pub train_seed: Option<usize>,
    /// The training protocol of a learned method (`paper` for every other).
    #[serde(default)]
    pub protocol: Protocol,
    /// The summary over the evaluation missions.
    pub summary: Summary,
    /// The CSV file with every mission's row, relative to the output directory.
    pub csv: String,
}

/// The task set's paper settings with its initial battery at `battery_wh`, validated.
fn settings_for(set: u8, battery_wh: f64) -> Result<ValidSettings> {
    let s = Settings {
        battery_wh,
        ..paper_settings(set)?.into_inner()
    };
    s.validate()
        .with_context(|| format!("settings of set {set} at {battery_wh} Wh"))
}

/// The paper's settings of task set `set` (Table VI, VIII and docs/model.md's choices),
/// validated.
fn paper_settings(set: u8) -> Result<ValidSettings> {
    let set = TaskSet::from_number(set)?;
    Ok(Settings::paper(set).validate()?)
}

/// Evaluation seed of a phase: independent per (set, battery), shared by every method.
fn eval_seed(seed: u64, set: u8, battery_wh: f64) -> u64 {
    derive_seed(derive_seed(seed, set as u64), battery_wh.to_bits())
}

/// One evaluation phase: which method, where, and under which name its rows are kept.
struct EvalJob {
    name: String,
    method: Method,
    set: u8,
    battery_wh: f64,
    train_seed: Option<usize>,
    protocol: Protocol,
}

impl EvalJob {
    fn new(spec: &Spec, method: Method, set: u8, battery_wh: f64, seed: Option<usize>) -> Self {
        EvalJob {
            name: spec.name(),
            method,
            set,
            battery_wh,
            train_seed: seed,
            protocol: Protocol::Paper,
        }
    }
}

fn evaluate_into(
    out: &Path,
    job: EvalJob,
    runner: &Runner<'_>,
    missions: usize,
    seed: u64,
    pb: &ProgressBar,
) -> Result<Evaluated> {
    let settings = settings_for(job.set, job.battery_wh)?;
    pb.set_length(missions as u64);
    pb.set_position(0);
    pb.set_prefix(job.name.clone());
    let rows = run_missions(
        &settings,
        runner,
        missions,
        eval_seed(seed, job.set, job.battery_wh),
        Some(pb),
    )?;
    let summary = summarize(&rows);
    let csv = format!("missions/{}.csv", job.name);
    crate::eval::write_results(&out.join(&csv), &summary, &rows)?;
    Ok(Evaluated {
        method: job.method,
        set: job.set,
        battery_wh: job.battery_wh,
        train_seed: job.train_seed,
        protocol: job.protocol,
        summary,
        csv,
    })
}

/// One trained BDQ exported to int8 (`export-weights`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ExportSummary {
    /// Task set.
    pub set: u8,
    /// Training seed index.
    pub train_seed: usize,
    /// The weight file, relative to the output directory.
    pub file: String,
    /// Its size.
    pub file_bytes: usize,
    /// The float parameters' size.
    pub float_bytes: usize,
    /// Calibration states.
    pub calibration_states: usize,
    /// Share of branch decisions equal to the float network's on the calibration states.
    pub branch_agreement: f64,
    /// Share of states where all seven branches agree.
    pub all_branch_agreement: f64,
}

impl ExportSummary {
    /// The summary of the export of training seed `k` on `set` into `file` (relative to the
    /// output directory).
    fn new(set: u8, k: usize, file: String, r: &crate::export::ExportReport) -> Self {
        ExportSummary {
            set,
            train_seed: k,
            file,
            file_bytes: r.file_bytes,
            float_bytes: r.float_bytes,
            calibration_states: r.calibration_states,
            branch_agreement: r.branch_agreement,
            all_branch_agreement: r.all_branch_agreement,
        }
    }
}

/// The result of a whole run (also written as `summary.json`): a pure function of the
/// plan, whoever computed its phases (wall times are in `timing.json`, [`Timing`]).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Reproduction {
    /// The plan.
    pub plan: ReproducePlan,
    /// Every evaluation.
    pub evaluations: Vec<Evaluated>,
    /// Every int8 export of a trained BDQ.
    pub exports: Vec<ExportSummary>,
    /// The tuned static action per set, as levels.
    pub static_actions: BTreeMap<u8, [u8; 7]>,
}

/// The model directory of a training (the paper protocol's keep the names of runs made
/// before protocols existed).
fn model_dir(out: &Path, job: TrainJob) -> PathBuf {
    out.join("models").join(job_name(job))
}

/// A training's name: `LEARNER-setS-seedK`, prefixed `robocluster-` under that protocol.
pub fn job_name(job: TrainJob) -> String {
    let prefix = match job.protocol {
        Protocol::Paper => "",
        Protocol::Robocluster => "robocluster-",
    };
    format!("{prefix}{}-set{}-seed{}", job.learner.name(), job.set, job.seed)
}

/// The paper protocol's BDQ of seed `k` on `set` (the one exported and swept).
fn paper_bdq(set: u8, seed: usize) -> TrainJob {
    TrainJob {
        set,
        learner: LearnerKind::Bdq,
        seed,
        protocol: Protocol::Paper,
    }
}

/// The key of a training: its plan, and under the `robocluster` protocol the budget its
/// demonstrator is searched with (a `paper` training's key is its plan alone).
#[derive(Serialize)]
struct TrainKey<'a> {
    #[serde(flatten)]
    plan: &'a TrainPlan,
    #[serde(skip_serializing_if = "Option::is_none")]
    demonstrator_search: Option<Budget>,
}

/// The greedy policy of the model a learner trained in `dir`.
fn learned(learner: LearnerKind, dir: &Path) -> Result<Decider> {
    Method::of_learner(learner).build(Source {
        model: Some(dir),
        ..Source::default()
    })
}

/// The key of an evaluation: its missions.
#[derive(Serialize)]
struct MissionsKey<'a> {
    seed: u64,
    missions: usize,
    version: &'a str,
}

/// The key of an evaluation of something computed before (an action, a trained model, an
/// exported file): its missions and that thing's key.
#[derive(Serialize)]
struct EvalKey<'a, U: Serialize> {
    eval: MissionsKey<'a>,
    #[serde(flatten)]
    of: U,
}

/// The key of a static search.
#[derive(Serialize)]
struct SearchKey<'a> {
    seed: u64,
    missions: usize,
    passes: usize,
    version: &'a str,
}

/// The key of an int8 export: the trained model, the calibration, the format and the
/// exporter's scheme (a change of any of them redoes the export and its evaluation).
#[derive(Serialize)]
struct ExportKey<'a> {
    train: &'a TrainPlan,
    calibration_missions: usize,
    version: &'a str,
    format: u16,
    scheme: crate::export::Scheme,
}

/// Names the key of what an evaluation depends on.
#[derive(Serialize)]
#[serde(rename_all = "snake_case")]
enum Upstream<'a> {
    Action([u8; 7]),
    Train(&'a TrainKey<'a>),
    Export(&'a ExportKey<'a>),
}

/// A reproduction under way: its plan, output directory, phases and progress bars.
struct Run<'a> {
    plan: &'a ReproducePlan,
    out: &'a Path,
    phases: Phases,
    mp: MultiProgress,
    overall: ProgressBar,
    pb: ProgressBar,
}

/// What one phase gives the report.
enum Output {
    /// An evaluation.
    Eval(Box<Evaluated>),
    /// A static search's best action.
    Search([u8; 7]),
    /// A training (its model is in `models/`).
    Train,
    /// An int8 export.
    Export(ExportSummary),
}

impl Output {
    fn eval(e: Evaluated) -> Self {
        Output::Eval(Box::new(e))
    }
}

impl<'a> Run<'a> {
    fn new(plan: &'a ReproducePlan, out: &'a Path, show: bool, phases: usize) -> Self {
        let mp = MultiProgress::with_draw_target(if show {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        });
        let overall = mp.add(progress_bar(phases as u64, "reproduce"));
        let pb = mp.add(progress_bar(0, ""));
        Run {
            plan,
            out,
            phases: Phases::new(out),
            mp,
            overall,
            pb,
        }
    }

    fn missions_key(&self, missions: usize) -> MissionsKey<'a> {
        MissionsKey {
            seed: self.plan.seed,
            missions,
            version: &self.plan.version,
        }
    }

    /// The cache key of `spec`, where it is known before anything runs: every phase but a
    /// static evaluation, whose key holds the action its search found.
    fn key(&self, spec: &Spec) -> Result<Option<serde_json::Value>> {
        let p = self.plan;
        Ok(Some(match *spec {
            Spec::Baseline { .. } => serde_json::to_value(self.missions_key(p.eval_missions))?,
            Spec::Search { .. } => serde_json::to_value(&SearchKey {
                seed: p.seed,
                missions: p.static_missions,
                passes: p.static_passes,
                version: &p.version,
            })?,
            Spec::StaticEval { .. } => return Ok(None),
            Spec::Train { job } => {
                serde_json::to_value(self.train_key(job, &self.train_plan(job)?))?
            }
            Spec::LearnedEval { job } => serde_json::to_value(&EvalKey {
                eval: self.missions_key(p.eval_missions),
                of: Upstream::Train(&self.train_key(job, &self.train_plan(job)?)),
            })?,
            Spec::Export { set, seed } => {
                serde_json::to_value(self.export_key(&self.bdq_plan(set, seed)?))?
            }
            Spec::FirmwareEval { set, seed } => serde_json::to_value(&EvalKey {
                eval: self.missions_key(p.eval_missions),
                of: Upstream::Export(&self.export_key(&self.bdq_plan(set, seed)?)),
            })?,
            Spec::Sweep { method, .. } => match method {
                Method::Bdq => serde_json::to_value(&EvalKey {
                    eval: self.missions_key(p.sweep_missions),
                    of: Upstream::Train(&self.train_key(paper_bdq(1, 0), &self.bdq_plan(1, 0)?)),
                })?,
                _ => serde_json::to_value(self.missions_key(p.sweep_missions))?,
            },
        }))
    }

    /// Computes `spec`, or reuses its record.
    fn run_spec(&self, spec: &Spec) -> Result<Output> {
        let key = || -> Result<serde_json::Value> {
            self.key(spec)?
                .with_context(|| format!("phase {}: no key", spec.name()))
        };
        Ok(match *spec {
            Spec::Baseline { method, set } => {
                let job = EvalJob::new(
                    spec,
                    method,
                    set,
                    method.battery_wh(&*paper_settings(set)?),
                    None,
                );
                let missions = self.plan.eval_missions;
                Output::eval(
                    self.evaluation(job, &key()?, missions, || method.build(Source::default()))?,
                )
            }
            Spec::Search { set } => Output::Search(self.search(spec, set, &key()?)?),
            Spec::StaticEval { set } => Output::eval(self.static_evaluation(spec, set)?),
            Spec::Train { job } => {
                self.train(spec, job)?;
                Output::Train
            }
            Spec::LearnedEval { job: t } => {
                let dir = model_dir(self.out, t);
                let method = Method::of_learner(t.learner);
                let battery = paper_settings(t.set)?.battery_wh;
                let job = EvalJob {
                    protocol: t.protocol,
                    ..EvalJob::new(spec, method, t.set, battery, Some(t.seed))
                };
                let missions = self.plan.eval_missions;
                Output::eval(self.evaluation(job, &key()?, missions, || learned(t.learner, &dir))?)
            }
            Spec::Export { set, seed } => Output::Export(self.export(spec, set, seed)?),
            Spec::FirmwareEval { set, seed } => {
                let file = self.out.join(firmware_file(set, seed));
                let battery = paper_settings(set)?.battery_wh;
                let job = EvalJob::new(spec, Method::Firmware, set, battery, Some(seed));
                let missions = self.plan.eval_missions;
                Output::eval(self.evaluation(job, &key()?, missions, || {
                    Method::Firmware.build(Source {
                        model: Some(&file),
                        ..Source::default()
                    })
                })?)
            }
            Spec::Sweep { method, battery_wh } => {
                let seed = (method == Method::Bdq).then_some(0);
                let job = EvalJob::new(spec, method, 1, battery_wh, seed);
                let dir = model_dir(self.out, paper_bdq(1, 0));
                let missions = self.plan.sweep_missions;
                Output::eval(self.evaluation(job, &key()?, missions, || match method {
                    Method::Bdq => learned(LearnerKind::Bdq, &dir),
                    _ => method.build(Source::default()),
                })?)
            }
        })
    }

    /// The evaluation phase of `job` on `missions` missions, `decider` deciding.
    fn evaluation<K: Serialize>(
        &self,
        job: EvalJob,
        key: &K,
        missions: usize,
        decider: impl FnOnce() -> Result<Decider>,
    ) -> Result<Evaluated> {
        self.overall.set_message(job.name.clone());
        let name = job.name.clone();
        let (out, seed, pb) = (self.out, self.plan.seed, &self.pb);
        let phase = Phase::new(name, key, move || {
            let decider = decider()?;
            evaluate_into(out, job, &decider.runner(false)?, missions, seed, pb)
        })?;
        self.phases.run(phase)
    }

    /// The best fixed action on `set` by coordinate descent on training seeds.
    fn search(&self, spec: &Spec, set: u8, key: &serde_json::Value) -> Result<[u8; 7]> {
        let p = self.plan;
        let settings = paper_settings(set)?;
        let name = spec.name();
        self.overall.set_message(name.clone());
        self.pb.set_prefix(name.clone());
        self.pb.set_length(0);
        self.pb.set_position(0);
        let pb = &self.pb;
        let search = Phase::new(name, key, || {
            crate::static_search::search(
                &settings,
                p.static_missions,
                p.seed,
                p.static_passes,
                |t| {
                    pb.inc(1);
                    pb.set_message(format!("{:?} {:.0} %", t.levels, 100.0 * t.failure_rate));
                },
            )
        })?;
        Ok(self.phases.run(search)?.best.levels)
    }

    /// The searched action of `set` on the evaluation seeds (the search's record is read
    /// back: it ran in an earlier stage).
    fn static_evaluation(&self, spec: &Spec, set: u8) -> Result<Evaluated> {
        let search = Spec::Search { set };
        let levels = match self.run_spec(&search)? {
            Output::Search(levels) => levels,
            _ => anyhow::bail!("phase {}: not a search", search.name()),
        };
        let action = Action::new(levels)?;
        let battery = paper_settings(set)?.battery_wh;
        let job = EvalJob::new(spec, Method::Static, set, battery, None);
        let key = EvalKey {
            eval: self.missions_key(self.plan.eval_missions),
            of: Upstream::Action(levels),
        };
        self.evaluation(job, &key, self.plan.eval_missions, || {
            Method::Static.build(Source {
                action: Some(action),
                ..Source::default()
            })
        })
    }

    /// The training plan of `job` ([`ReproducePlan::train_plan`]).
    fn train_plan(&self, job: TrainJob) -> Result<TrainPlan> {
        self.plan.train_plan(job)
    }

    /// The key of training `job` whose plan is `tp`.
    fn train_key<'k>(&self, job: TrainJob, tp: &'k TrainPlan) -> TrainKey<'k> {
        TrainKey {
            plan: tp,
            demonstrator_search: (job.protocol == Protocol::Robocluster)
                .then(|| self.plan.robocluster.search_budget()),
        }
    }

    fn bdq_plan(&self, set: u8, k: usize) -> Result<TrainPlan> {
        self.train_plan(paper_bdq(set, k))
    }

    /// One training (each learner is single-threaded; a stage runs two at a time). Under the
    /// `robocluster` protocol its demonstrator is searched first, on the training seed's
    /// side ([`train::resolve_demonstrator`]); `models/NAME/train.json` records the action.
    fn train(&self, spec: &Spec, job: TrainJob) -> Result<()> {
        let tp = self.train_plan(job)?;
        let dir = model_dir(self.out, job);
        let log = dir.join("train_log.csv");
        let key = self.train_key(job, &tp);
        let phase = Phase::new(spec.name(), &key, || {
            let t = Instant::now();
            let resolved = match key.demonstrator_search {
                Some(budget) => train::resolve_demonstrator(&tp, &budget)?,
                None => tp.clone(),
            };
            train::train(&resolved, &dir, false)?;
            Ok(t.elapsed().as_secs_f64())
        })?;
        self.phases.run(phase.output(log))?;
        Ok(())
    }

    /// The key of an int8 export of `tp`'s model.
    fn export_key<'k>(&'k self, tp: &'k TrainPlan) -> ExportKey<'k> {
        ExportKey {
            train: tp,
            calibration_missions: self.plan.calibration_missions,
            version: &self.plan.version,
            format: robocluster_firmware::format::VERSION,
            scheme: crate::export::Scheme::default(),
        }
    }

    /// Seed `k` of the BDQ of `set` exported to int8 (calibrated on its training settings,
    /// on seeds of the exporter's own).
    fn export(&self, spec: &Spec, set: u8, k: usize) -> Result<ExportSummary> {
        let p = self.plan;
        let tp = self.bdq_plan(set, k)?;
        let dir = model_dir(self.out, paper_bdq(set, k));
        let rel = firmware_file(set, k);
        let file = self.out.join(&rel);
        let name = spec.name();
        self.overall.set_message(name.clone());
        let export = Phase::new(name, &self.export_key(&tp), || {
            let r = crate::export::export_weights(
                &dir,
                &file,
                p.calibration_missions,
                crate::export::DEFAULT_CALIBRATION_SEED,
                &tp.settings,
            )?;
            Ok(ExportSummary::new(set, k, rel.clone(), &r))
        })?;
        self.phases.run(export.output(self.out.join(&rel)))
    }

    /// Computes this worker's share of `stage`: trainings two at a time, then the rest in
    /// order. In a run of several workers, first waits for the records of the phases the
    /// share needs (other workers compute them).
    fn stage(&self, list: &[Spec], stage: u8, worker: Worker, wait: Duration) -> Result<()> {
        let share = worker.share(list, stage);
        if worker.count > 1 {
            for need in share.iter().flat_map(Spec::needs) {
                self.phases
                    .wait_for(&need.name(), Duration::from_secs(1), wait)?;
            }
        }
        let (trainings, rest): (Vec<Spec>, Vec<Spec>) =
            share.into_iter().partition(Spec::is_training);
        if !trainings.is_empty() {
            self.overall.set_message("training".to_string());
            let bar = self.mp.add(progress_bar(trainings.len() as u64, "train"));
            trainings.par_iter().try_for_each(|spec| -> Result<()> {
                self.run_spec(spec)?;
                bar.inc(1);
                self.overall.inc(1);
                Ok(())
            })?;
            bar.finish_and_clear();
        }
        for spec in &rest {
            self.run_spec(spec)?;
            self.overall.inc(1);
        }
        Ok(())
    }

    /// Every phase's result, in list order, all of them computed before (in this process or
    /// by workers).
    fn collect(&self, list: &[Spec]) -> Result<Reproduction> {
        let mut rep = Reproduction {
            plan: self.plan.clone(),
            evaluations: Vec::new(),
            exports: Vec::new(),
            static_actions: BTreeMap::new(),
        };
        for spec in list {
            match self.run_spec(spec)? {
                Output::Eval(e) => rep.evaluations.push(*e),
                Output::Search(levels) => {
                    if let Spec::Search { set } = spec {
                        rep.static_actions.insert(*set, levels);
                    }
                }
                Output::Train => {}
                Output::Export(x) => rep.exports.push(x),
            }
        }
        Ok(rep)
    }
}

/// The int8 weight file of seed `k` of the BDQ of `set`, relative to the output directory.
fn firmware_file(set: u8, k: usize) -> String {
    format!("firmware/bdq-set{set}-seed{k}.rcq8")
}

/// The wall times of one invocation, written to `timing.json` (kept out of REPORT.md and
/// summary.json, which are a pure function of the results: a run by several workers renders
/// the same bytes as a single process).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Timing {
    /// Wall time of this invocation, seconds.
    pub seconds: f64,
    /// Phases computed by this invocation.
    pub phases_run: usize,
    /// Phases reused from records.
    pub phases_reused: usize,
    /// The recorded wall time of every phase this invocation ran or reused, by name
    /// (phases that ran in parallel count each).
    pub phase_seconds: BTreeMap<String, f64>,
}

impl Timing {
    /// The sum of the phases' recorded times.
    pub fn total_phase_seconds(&self) -> f64 {
        self.phase_seconds.values().sum()
    }

    /// The sum of the recorded times of `plan`'s trainings (its [`Spec::Train`] phases, by
    /// their names).
    pub fn training_seconds(&self, plan: &ReproducePlan) -> f64 {
        phase_list(plan)
            .iter()
            .filter(|s| matches!(s, Spec::Train { .. }))
            .filter_map(|s| self.phase_seconds.get(&s.name()))
            .sum()
    }
}

/// How one invocation of `reproduce` takes part in a run.
#[derive(Clone, Copy, Debug)]
pub struct Invocation {
    /// Its share of the phases (every phase: [`Worker::ALL`]).
    pub worker: Worker,
    /// Only this stage (`None`: every stage in order).
    pub stage: Option<u8>,
    /// How long a worker waits for a phase another worker computes.
    pub wait: Duration,
    /// Draw progress bars on stderr.
    pub show: bool,
}

impl Invocation {
    /// A single process computing everything.
    pub fn single(show: bool) -> Self {
        Invocation {
            worker: Worker::ALL,
            stage: None,
            wait: Duration::from_secs(0),
            show,
        }
    }
}

/// What an invocation did: the reproduction (when it rendered the report) and its timing.
pub struct Outcome {
    /// The results, when every phase was done and the report written.
    pub reproduction: Option<Reproduction>,
    /// Its wall times.
    pub timing: Timing,
}

/// `reproduce --plan`: every phase of `plan`, in order, with its stage, needs and key.
pub fn plan_lines(plan: &ReproducePlan, out: &Path) -> Result<Vec<PlanLine>> {
    let run = Run::new(plan, out, false, 0);
    phase_list(plan)
        .into_iter()
        .map(|spec| {
            Ok(PlanLine {
                name: spec.name(),
                stage: spec.stage(),
                needs: spec.needs().iter().map(Spec::name).collect(),
                key: run.key(&spec)?,
                spec,
            })
        })
        .collect()
}

/// Run the reproduction into `out` in one process. `show` draws progress bars on stderr.
pub fn reproduce(plan: &ReproducePlan, out: &Path, show: bool) -> Result<Reproduction> {
    run(plan, out, Invocation::single(show))?
        .reproduction
        .context("reproduce: the report was not rendered")
}

/// Run `inv`'s share of the reproduction into `out`; a single process (or worker 0 of a
/// run whose every phase is done) then renders the report.
pub fn run(plan: &ReproducePlan, out: &Path, inv: Invocation) -> Result<Outcome> {
    let t0 = Instant::now();
    anyhow::ensure!(plan.train_seeds >= 1 && plan.eval_missions >= 1 && plan.train_missions >= 1, "reproduce: the plan needs at least one training seed, training mission and evaluation mission");
    anyhow::ensure!(
        !plan.protocols.is_empty(),
        "reproduce: the plan needs at least one training protocol"
    );
    if let Some(s) = inv.stage {
        anyhow::ensure!(
            (1..=STAGES).contains(&s),
            "--stage {s}: stages are 1 to {STAGES}"
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let list = phase_list(plan);
    let stages: Vec<u8> = match inv.stage {
        Some(s) => vec![s],
        None => (1..=STAGES).collect(),
    };
    let mine: usize = stages
        .iter()
        .map(|&s| inv.worker.share(&list, s).len())
        .sum();
    let run = Run::new(plan, out, inv.show, mine);
    for &stage in &stages {
        run.stage(&list, stage, inv.worker, inv.wait)?;
    }
    // The report: by a single process, or by worker 0 once every phase is done.
    let render = inv.worker.count == 1 && inv.stage.is_none();
    let reproduction = if render {
        let rep = run.collect(&list)?;
        report::write_report(out, &rep)?;
        Some(rep)
    } else {
        None
    };
    run.pb.finish_and_clear();
    run.overall.finish_and_clear();
    let tally = run.phases.tally();
    let timing = Timing {
        seconds: t0.elapsed().as_secs_f64(),
        phases_run: tally.run,
        phases_reused: tally.reused,
        phase_seconds: run.phases.seconds(),
    };
    if render {
        let bytes = serde_json::to_vec_pretty(&timing)?;
        crate::fsutil::write_atomic(&out.join("timing.json"), &bytes)?;
    }
    Ok(Outcome {
        reproduction,
        timing,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A full run's `robocluster` training is `train --protocol robocluster` with the
    /// reproduction's training seed, and its key names the protocol's demonstrator search; a
    /// `paper` training's key is its plan alone (the records of runs made before protocols
    /// existed stay valid), and `--quick` shrinks only the sizes it names.
    #[test]
    fn robocluster_trainings_are_the_protocols_and_paper_keys_are_unchanged() {
        let dir = tempfile::tempdir().unwrap();
        let plan = ReproducePlan::full(3);
        let run = Run::new(&plan, dir.path(), false, 0);
        let job = |protocol| TrainJob {
            set: 2,
            learner: LearnerKind::MaT,
            seed: 4,
            protocol,
        };
        let rc = run.train_plan(job(Protocol::Robocluster)).unwrap();
        let settings = paper_settings(2).unwrap();
        let direct =
            TrainPlan::with_protocol(LearnerKind::MaT, settings, Protocol::Robocluster, derive_seed(3, 1004));
        let json = |p: &TrainPlan| serde_json::to_value(p).unwrap();
        assert_eq!(json(&rc), json(&direct));
        let key = serde_json::to_value(run.train_key(job(Protocol::Robocluster), &rc)).unwrap();
        assert_eq!(key["demonstrator_search"]["missions"], 1000);
        let paper = run.train_plan(job(Protocol::Paper)).unwrap();
        let key = serde_json::to_value(run.train_key(job(Protocol::Paper), &paper)).unwrap();
        assert_eq!(key, json(&paper));
        assert_eq!(paper.missions, 40);

        let quick = ReproducePlan::quick(3);
        let run = Run::new(&quick, dir.path(), false, 0);
        let small = run.train_plan(job(Protocol::Robocluster)).unwrap();
        assert_eq!((small.missions, small.selection.missions), (4, 10));
        assert_eq!(small.multi.agent.demo.pretrain_steps, 50);
        assert_eq!(small.selection.ties, crate::train::Ties::Earlier);
        assert_eq!(job_name(job(Protocol::Robocluster)), "robocluster-ma-t-set2-seed4");
        assert_eq!(job_name(job(Protocol::Paper)), "ma-t-set2-seed4");
    }
}
