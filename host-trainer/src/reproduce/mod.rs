//! `robocluster reproduce`: section VI of the paper end to end, and what it only argued.
//!
//! Phases, each a pure function of its settings and seeds:
//! 1. **baselines**: Local at 325 Wh and at 3250 Wh, Market, on each set;
//! 2. **tuned static**: the best fixed action by coordinate descent on training seeds;
//! 3. **train**: BDQ, MA-T and MA-S on each set, for several training seeds;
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

pub use report::pct;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget};
use rayon::prelude::*;
use robocluster_shared::action::Action;
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::{Settings, TaskSet};
use serde::{Deserialize, Serialize};

use crate::eval::{progress_bar, run_missions, summarize, Runner, Summary};
use crate::method::{Decider, Method, Source};
use crate::train::{self, LearnerKind, TrainPlan};
use phases::{Done, Phase, Phases};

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
    /// Calibration missions of each int8 export.
    pub calibration_missions: usize,
    /// Version of robocluster.
    pub version: String,
}

impl ReproducePlan {
    /// The full reproduction: the paper's protocol (40 training missions, 1000 evaluation
    /// missions), 3 training seeds, the 250-400 Wh sweep.
    pub fn full(seed: u64) -> Self {
        ReproducePlan {
            seed,
            train_missions: 40,
            train_seeds: 3,
            eval_missions: 1000,
            static_missions: 200,
            static_passes: 2,
            sweep_wh: (0..7).map(|i| 250.0 + 25.0 * i as f64).collect(),
            sweep_missions: 1000,
            learners: vec![LearnerKind::Bdq, LearnerKind::MaT, LearnerKind::MaS],
            sets: vec![1, 2, 3],
            learner_file: None,
            calibration_missions: crate::export::DEFAULT_CALIBRATION_MISSIONS,
            version: env!("CARGO_PKG_VERSION").into(),
        }
    }

    /// The trainings: (task set, learner, training seed), sets first.
    pub fn training_jobs(&self) -> Vec<(u8, LearnerKind, usize)> {
        let mut jobs = Vec::new();
        for &set in &self.sets {
            for &learner in &self.learners {
                jobs.extend((0..self.train_seeds).map(|k| (set, learner, k)));
            }
        }
        jobs
    }

    /// The phases the plan runs (the progress bar's length).
    fn phase_count(&self) -> usize {
        let bdq = usize::from(self.learners.contains(&LearnerKind::Bdq));
        let per_set =
            3 + 2 + self.learners.len() * self.train_seeds * 2 + bdq * 2 * self.train_seeds;
        let sweep = usize::from(self.sets.contains(&1)) * self.sweep_wh.len() * (1 + bdq);
        self.sets.len() * per_set + sweep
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
            ..Self::full(seed)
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
    /// The summary over the evaluation missions.
    pub summary: Summary,
    /// The CSV file with every mission's row, relative to the output directory.
    pub csv: String,
}

/// The task set's paper settings with its initial battery at `battery_wh`, validated.
fn settings_for(set: u8, battery_wh: f64) -> Result<Settings> {
    let s = Settings {
        battery_wh,
        ..paper_settings(set)?
    };
    s.validate()
        .map_err(|e| anyhow::anyhow!("settings of set {set} at {battery_wh} Wh: {e}"))?;
    Ok(s)
}

/// The paper's settings of task set `set` (Table VI, VIII and docs/model.md's choices).
fn paper_settings(set: u8) -> Result<Settings> {
    let set = TaskSet::from_number(set).map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(Settings::paper(set))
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

/// The result of a whole run (also written as `summary.json`).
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
    /// Training time per learner run, seconds (absent for runs skipped on resume).
    pub train_seconds: BTreeMap<String, f64>,
    /// Wall time of this invocation, seconds.
    pub seconds: f64,
    /// Phases skipped because they were done before.
    pub phases_skipped: usize,
    /// The recorded wall time of every phase, those of this invocation and those reused
    /// (phases that ran in parallel count each; records of older versions count 0).
    #[serde(default)]
    pub phase_seconds: f64,
}

fn model_dir(out: &Path, learner: LearnerKind, set: u8, k: usize) -> PathBuf {
    out.join("models")
        .join(format!("{}-set{set}-seed{k}", learner.name()))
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
    Train(&'a TrainPlan),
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

impl<'a> Run<'a> {
    fn new(plan: &'a ReproducePlan, out: &'a Path, show: bool) -> Self {
        let mp = MultiProgress::with_draw_target(if show {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        });
        let overall = mp.add(progress_bar(plan.phase_count() as u64, "reproduce"));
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
        let e = self.phases.run(phase)?.value;
        self.overall.inc(1);
        Ok(e)
    }

    /// An evaluation on the plan's evaluation missions of what `upstream` computed.
    fn evaluation_of(
        &self,
        job: EvalJob,
        upstream: Upstream<'_>,
        decider: impl FnOnce() -> Result<Decider>,
    ) -> Result<Evaluated> {
        let missions = self.plan.eval_missions;
        let key = EvalKey {
            eval: self.missions_key(missions),
            of: upstream,
        };
        self.evaluation(job, &key, missions, decider)
    }

    /// Phase 1: Local at the paper's battery and at ten times it, and Market, on `set`.
    fn baselines(&self, set: u8) -> Result<Vec<Evaluated>> {
        let settings = paper_settings(set)?;
        [Method::Local, Method::Local10x, Method::Market]
            .into_iter()
            .map(|method| {
                let job = EvalJob {
                    name: format!("{method}-set{set}"),
                    method,
                    set,
                    battery_wh: method.battery_wh(&settings),
                    train_seed: None,
                };
                let key = self.missions_key(self.plan.eval_missions);
                self.evaluation(job, &key, self.plan.eval_missions, || {
                    method.build(Source::default())
                })
            })
            .collect()
    }

    /// Phase 2: the best fixed action on `set` by coordinate descent on training seeds, then
    /// its evaluation on the evaluation seeds.
    fn tuned_static(&self, set: u8) -> Result<([u8; 7], Evaluated)> {
        let p = self.plan;
        let settings = paper_settings(set)?;
        let name = format!("static-search-set{set}");
        self.overall.set_message(name.clone());
        self.pb.set_prefix(name.clone());
        self.pb.set_length(0);
        self.pb.set_position(0);
        let key = SearchKey {
            seed: p.seed,
            missions: p.static_missions,
            passes: p.static_passes,
            version: &p.version,
        };
        let pb = &self.pb;
        let search = Phase::new(name, &key, || {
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
        let levels = self.phases.run(search)?.value.best.levels;
        self.overall.inc(1);
        let action = Action::new(levels).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let job = EvalJob {
            name: format!("static-set{set}"),
            method: Method::Static,
            set,
            battery_wh: settings.battery_wh,
            train_seed: None,
        };
        let e = self.evaluation_of(job, Upstream::Action(levels), || {
            Method::Static.build(Source {
                action: Some(action),
                ..Source::default()
            })
        })?;
        Ok((levels, e))
    }

    /// The training plan of seed `k` of `learner` on `set`.
    fn train_plan(&self, set: u8, learner: LearnerKind, k: usize) -> Result<TrainPlan> {
        let p = self.plan;
        let seed = derive_seed(p.seed, 1000 + k as u64);
        let mut tp = TrainPlan::new(learner, paper_settings(set)?, p.train_missions, seed);
        if let Some(f) = &p.learner_file {
            train::apply_learner_file(&mut tp, f)?;
        }
        Ok(tp)
    }

    /// Phase 3: every training, two runs at a time (each learner is single-threaded). The
    /// time of each training computed now, by name.
    fn trainings(&self, jobs: &[(u8, LearnerKind, usize)]) -> Result<BTreeMap<String, f64>> {
        self.overall.set_message("training".to_string());
        let bar = self.mp.add(progress_bar(jobs.len() as u64, "train"));
        let trained: Vec<Result<(String, Done<f64>)>> = jobs
            .par_iter()
            .map(|&(set, learner, k)| {
                let name = format!("train-{}-set{set}-seed{k}", learner.name());
                let tp = self.train_plan(set, learner, k)?;
                let dir = model_dir(self.out, learner, set, k);
                let log = dir.join("train_log.csv");
                let phase = Phase::new(name.clone(), &tp, || {
                    let t = Instant::now();
                    train::train(&tp, &dir, false)?;
                    Ok(t.elapsed().as_secs_f64())
                })?;
                let done = self.phases.run(phase.output(log))?;
                bar.inc(1);
                if done.fresh {
                    bar.set_message(format!("{name} in {:.0} s", done.value));
                }
                Ok((name, done))
            })
            .collect();
        let mut seconds = BTreeMap::new();
        for r in trained {
            let (name, done) = r?;
            if done.fresh {
                seconds.insert(name, done.value);
            }
            self.overall.inc(1);
        }
        bar.finish_and_clear();
        Ok(seconds)
    }

    /// Phase 4: the evaluation of seed `k` of `learner` trained on `set`.
    fn learned_evaluation(&self, set: u8, learner: LearnerKind, k: usize) -> Result<Evaluated> {
        let tp = self.train_plan(set, learner, k)?;
        let dir = model_dir(self.out, learner, set, k);
        let job = EvalJob {
            name: format!("{}-set{set}-seed{k}", learner.name()),
            method: Method::of_learner(learner),
            set,
            battery_wh: tp.settings.battery_wh,
            train_seed: Some(k),
        };
        self.evaluation_of(job, Upstream::Train(&tp), || learned(learner, &dir))
    }

    /// Phase 5: seed `k` of the BDQ of `set` exported to int8 (calibrated on its training
    /// settings, on seeds of the exporter's own), then evaluated beside its float network.
    fn firmware(&self, set: u8, k: usize) -> Result<(ExportSummary, Evaluated)> {
        let p = self.plan;
        let tp = self.train_plan(set, LearnerKind::Bdq, k)?;
        let dir = model_dir(self.out, LearnerKind::Bdq, set, k);
        let rel = format!("firmware/bdq-set{set}-seed{k}.rcq8");
        let file = self.out.join(&rel);
        let name = format!("export-bdq-set{set}-seed{k}");
        self.overall.set_message(name.clone());
        let key = ExportKey {
            train: &tp,
            calibration_missions: p.calibration_missions,
            version: &p.version,
            format: robocluster_firmware::format::VERSION,
            scheme: crate::export::Scheme::default(),
        };
        let export = Phase::new(name, &key, || {
            let r = crate::export::export_weights(
                &dir,
                &file,
                p.calibration_missions,
                crate::export::DEFAULT_CALIBRATION_SEED,
                &tp.settings,
            )?;
            Ok(ExportSummary::new(set, k, rel, &r))
        })?;
        let summary = self.phases.run(export)?.value;
        self.overall.inc(1);
        let job = EvalJob {
            name: format!("firmware-set{set}-seed{k}"),
            method: Method::Firmware,
            set,
            battery_wh: tp.settings.battery_wh,
            train_seed: Some(k),
        };
        let e = self.evaluation_of(job, Upstream::Export(&key), || {
            Method::Firmware.build(Source {
                model: Some(&file),
                ..Source::default()
            })
        })?;
        Ok((summary, e))
    }

    /// Phase 6 (Fig. 11): set 1, Market and BDQ (training seed 0) against the initial
    /// battery.
    fn sweep(&self) -> Result<Vec<Evaluated>> {
        let p = self.plan;
        let bdq = p.learners.contains(&LearnerKind::Bdq);
        let tp = self.train_plan(1, LearnerKind::Bdq, 0)?;
        let dir = model_dir(self.out, LearnerKind::Bdq, 1, 0);
        let key = self.missions_key(p.sweep_missions);
        let mut evals = Vec::new();
        for &wh in &p.sweep_wh {
            let job = |method: Method, train_seed| EvalJob {
                name: format!("sweep-{method}-{wh:.0}wh"),
                method,
                set: 1,
                battery_wh: wh,
                train_seed,
            };
            let market = job(Method::Market, None);
            evals.push(self.evaluation(market, &key, p.sweep_missions, || {
                Method::Market.build(Source::default())
            })?);
            if bdq {
                let key = EvalKey {
                    eval: self.missions_key(p.sweep_missions),
                    of: Upstream::Train(&tp),
                };
                evals.push(self.evaluation(
                    job(Method::Bdq, Some(0)),
                    &key,
                    p.sweep_missions,
                    || learned(LearnerKind::Bdq, &dir),
                )?);
            }
        }
        Ok(evals)
    }
}

/// Run the reproduction into `out`. `show` draws progress bars on stderr.
pub fn reproduce(plan: &ReproducePlan, out: &Path, show: bool) -> Result<Reproduction> {
    let t0 = Instant::now();
    anyhow::ensure!(plan.train_seeds >= 1 && plan.eval_missions >= 1 && plan.train_missions >= 1, "reproduce: the plan needs at least one training seed, training mission and evaluation mission");
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let run = Run::new(plan, out, show);
    let mut evals = Vec::new();
    for &set in &plan.sets {
        evals.extend(run.baselines(set)?);
    }
    let mut static_actions = BTreeMap::new();
    for &set in &plan.sets {
        let (levels, e) = run.tuned_static(set)?;
        static_actions.insert(set, levels);
        evals.push(e);
    }
    let jobs = plan.training_jobs();
    let train_seconds = run.trainings(&jobs)?;
    for &(set, learner, k) in &jobs {
        evals.push(run.learned_evaluation(set, learner, k)?);
    }
    let mut exports = Vec::new();
    if plan.learners.contains(&LearnerKind::Bdq) {
        for &set in &plan.sets {
            for k in 0..plan.train_seeds {
                let (x, e) = run.firmware(set, k)?;
                exports.push(x);
                evals.push(e);
            }
        }
    }
    if plan.sets.contains(&1) {
        evals.extend(run.sweep()?);
    }
    run.pb.finish_and_clear();
    run.overall.finish_and_clear();
    let tally = run.phases.tally();
    let rep = Reproduction {
        plan: plan.clone(),
        evaluations: evals,
        exports,
        static_actions,
        train_seconds,
        seconds: t0.elapsed().as_secs_f64(),
        phases_skipped: tally.reused,
        phase_seconds: tally.seconds,
    };
    report::write_report(out, &rep)?;
    Ok(rep)
}
