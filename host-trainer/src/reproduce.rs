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

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget};
use rayon::prelude::*;
use robocluster_shared::action::Action;
use robocluster_shared::mission::{Market, Policy};
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::{Settings, TaskSet};
use serde::{Deserialize, Serialize};

use crate::eval::{progress_bar, run_missions, summarize, Runner, Summary};
use crate::fsutil::write_atomic;
use crate::plots::{bar_chart, line_chart, Bar, BarChart, LineChart};
use crate::policies::{BdqPolicy, MaPolicy};
use crate::rl::multi::MultiPolicy;
use crate::rl::net::BranchingQNet;
use crate::train::{self, LearnerKind, TrainPlan};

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
    /// Table IX, set 1: tasks executed per mission, per method, in the order exploration,
    /// search, rescue, path planning, merging.
    pub const TABLE_IX_SET1: [(&str, [f64; 5]); 4] = [
        ("bdq", [50.0, 53.7, 49.6, 66.1, 79.6]),
        ("ma-t", [45.9, 52.4, 48.6, 54.0, 102.0]),
        ("ma-s", [50.4, 55.1, 48.8, 62.3, 71.3]),
        ("market", [49.1, 53.8, 48.8, 72.0, 108.5]),
    ];
    /// Table IX, set 2 (MA-S completed none).
    pub const TABLE_IX_SET2: [(&str, [f64; 5]); 3] = [
        ("bdq", [49.0, 49.6, 50.0, 55.3, 69.0]),
        ("ma-t", [47.6, 55.0, 50.7, 56.0, 70.0]),
        ("market", [51.8, 55.6, 50.9, 71.7, 89.6]),
    ];
    /// Table IX, set 3 (MA-S completed none).
    pub const TABLE_IX_SET3: [(&str, [f64; 5]); 3] = [
        ("bdq", [50.0, 59.9, 50.3, 56.4, 71.2]),
        ("ma-t", [51.8, 60.0, 46.2, 55.5, 72.1]),
        ("market", [50.2, 54.2, 49.0, 70.4, 91.0]),
    ];
    /// Failure rates the text states: Market 69-78 % (conclusion, VI-B); on an unbalanced
    /// set BDQ 31.8 %, MA-T 19 %, Market 77.8 % (VI-B); MA-S completes nothing on sets 2, 3.
    pub const FAILURE_TEXT: &str = "Market 69-78 % on every set; BDQ and MA-T much lower (up to 30x lower on set 1); on an unbalanced set BDQ 31.8 %, MA-T 19 %, Market 77.8 %; MA-S > 50 % on set 1 and 100 % on sets 2 and 3; BDQ 0 % from 325 Wh up on set 1 (Fig. 11)";
}

/// One evaluated method on one set: its summary, and where its rows are.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Evaluated {
    /// Method name (`local`, `local-10x`, `market`, `static`, `bdq`, `ma-t`, `ma-s`,
    /// `firmware`).
    pub method: String,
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

#[derive(Serialize, Deserialize, PartialEq)]
struct PhaseRecord<T> {
    key: serde_json::Value,
    result: T,
    /// Wall time the phase took when it was computed (0 in records of older versions).
    #[serde(default)]
    seconds: f64,
}

/// Runs phases into an output directory, skipping those already done with the same key.
struct Phases {
    dir: PathBuf,
    done: usize,
    redone: usize,
    /// The recorded wall time of every phase, computed now or reused.
    seconds: f64,
}

impl Phases {
    fn path(&self, name: &str) -> PathBuf {
        self.dir.join("phases").join(format!("{name}.json"))
    }

    fn run<T, K>(&mut self, name: &str, key: &K, f: impl FnOnce() -> Result<T>) -> Result<T>
    where
        T: Serialize + for<'de> Deserialize<'de>,
        K: Serialize,
    {
        let key = serde_json::to_value(key)?;
        let path = self.path(name);
        if let Ok(bytes) = std::fs::read(&path) {
            if let Ok(rec) = serde_json::from_slice::<PhaseRecord<T>>(&bytes) {
                if rec.key == key {
                    self.done += 1;
                    self.seconds += rec.seconds;
                    log::info!("phase {name}: done before, skipped");
                    return Ok(rec.result);
                }
            }
        }
        let t = Instant::now();
        let result = f().with_context(|| format!("phase {name}"))?;
        let seconds = t.elapsed().as_secs_f64();
        write_atomic(
            &path,
            &serde_json::to_vec_pretty(&PhaseRecord {
                key,
                result: &result,
                seconds,
            })?,
        )?;
        self.redone += 1;
        self.seconds += seconds;
        Ok(result)
    }
}

fn settings_for(set: u8, battery_wh: f64) -> Result<Settings> {
    let set = TaskSet::from_number(set).map_err(|e| anyhow::anyhow!("{e}"))?;
    let s = Settings {
        battery_wh,
        ..Settings::paper(set)
    };
    s.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(s)
}

/// Evaluation seed of a phase: independent per (set, battery), shared by every method.
fn eval_seed(seed: u64, set: u8, battery_wh: f64) -> u64 {
    derive_seed(derive_seed(seed, set as u64), battery_wh.to_bits())
}

/// One evaluation phase: which method, where, and under which name its rows are kept.
struct EvalJob<'a> {
    name: &'a str,
    method: &'a str,
    set: u8,
    battery_wh: f64,
    train_seed: Option<usize>,
}

impl<'a> EvalJob<'a> {
    fn new(
        name: &'a str,
        method: &'a str,
        set: u8,
        battery_wh: f64,
        train_seed: Option<usize>,
    ) -> Self {
        EvalJob {
            name,
            method,
            set,
            battery_wh,
            train_seed,
        }
    }
}

fn evaluate_into(
    out: &Path,
    job: EvalJob<'_>,
    runner: &Runner<'_>,
    missions: usize,
    seed: u64,
    pb: &ProgressBar,
) -> Result<Evaluated> {
    let settings = settings_for(job.set, job.battery_wh)?;
    pb.set_length(missions as u64);
    pb.set_position(0);
    pb.set_prefix(job.name.to_string());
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
        method: job.method.into(),
        set: job.set,
        battery_wh: job.battery_wh,
        train_seed: job.train_seed,
        summary,
        csv,
    })
}

fn market_maker() -> impl Fn() -> Box<dyn Policy + Send> + Sync {
    || Box::new(Market::default()) as Box<dyn Policy + Send>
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

fn learned_runner(
    learner: LearnerKind,
    dir: &Path,
) -> Result<Box<dyn Fn() -> Box<dyn Policy + Send> + Sync>> {
    let device = burn::tensor::Device::flex();
    Ok(match learner {
        LearnerKind::Bdq => {
            let net = BranchingQNet::load(&train::model_path(dir), &device)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            let p = BdqPolicy::new(net)?;
            Box::new(move || Box::new(p.clone()) as Box<dyn Policy + Send>)
        }
        LearnerKind::MaS | LearnerKind::MaT => {
            let m = MultiPolicy::load(&train::multi_model_dir(dir), &device)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            let p = MaPolicy::new(m)?;
            Box::new(move || Box::new(p.clone()) as Box<dyn Policy + Send>)
        }
    })
}

/// Run the reproduction into `out`. `show` draws progress bars on stderr.
pub fn reproduce(plan: &ReproducePlan, out: &Path, show: bool) -> Result<Reproduction> {
    let t0 = Instant::now();
    anyhow::ensure!(plan.train_seeds >= 1 && plan.eval_missions >= 1 && plan.train_missions >= 1, "reproduce: the plan needs at least one training seed, training mission and evaluation mission");
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mp = MultiProgress::with_draw_target(if show {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    });
    let bdq_trained = plan.learners.contains(&LearnerKind::Bdq);
    let firmware_phases = if bdq_trained { 2 * plan.train_seeds } else { 0 };
    let total_phases = plan.sets.len()
        * (4 + plan.learners.len() * plan.train_seeds * 2 + firmware_phases)
        + plan.sweep_wh.len() * 2
        + 2;
    let overall = mp.add(progress_bar(total_phases as u64, "reproduce"));
    let pb = mp.add(progress_bar(0, ""));
    let mut phases = Phases {
        dir: out.to_path_buf(),
        done: 0,
        redone: 0,
        seconds: 0.0,
    };
    let mut evals: Vec<Evaluated> = Vec::new();
    let market = market_maker();
    let key_eval = |missions: usize| serde_json::json!({"seed": plan.seed, "missions": missions, "version": plan.version});
    let eval = |job: EvalJob<'_>, runner: &Runner<'_>, missions: usize| {
        evaluate_into(out, job, runner, missions, plan.seed, &pb)
    };

    // 1. Baselines.
    for &set in &plan.sets {
        for (method, wh) in [("local", 325.0), ("local-10x", 3250.0), ("market", 325.0)] {
            let name = format!("{method}-set{set}");
            overall.set_message(name.clone());
            let runner = if method == "market" {
                Runner::Policy(&market)
            } else {
                Runner::Local
            };
            let e = phases.run(&name, &key_eval(plan.eval_missions), || {
                eval(
                    EvalJob::new(&name, method, set, wh, None),
                    &runner,
                    plan.eval_missions,
                )
            })?;
            evals.push(e);
            overall.inc(1);
        }
    }

    // 2. Tuned static baseline, searched on training seeds, evaluated on evaluation seeds.
    let mut static_actions = BTreeMap::new();
    for &set in &plan.sets {
        let name = format!("static-search-set{set}");
        overall.set_message(name.clone());
        let key = serde_json::json!({"seed": plan.seed, "missions": plan.static_missions, "passes": plan.static_passes, "version": plan.version});
        let settings = settings_for(set, 325.0)?;
        pb.set_prefix(name.clone());
        pb.set_length(0);
        pb.set_position(0);
        let found = phases.run(&name, &key, || {
            crate::static_search::search(
                &settings,
                plan.static_missions,
                plan.seed,
                plan.static_passes,
                |t| {
                    pb.inc(1);
                    pb.set_message(format!("{:?} {:.0} %", t.levels, 100.0 * t.failure_rate));
                },
            )
        })?;
        let action = Action::new(found.best.levels).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        static_actions.insert(set, found.best.levels);
        overall.inc(1);
        let name = format!("static-set{set}");
        let make = move || Box::new(Market { action }) as Box<dyn Policy + Send>;
        let e = phases.run(
            &name,
            &serde_json::json!({"eval": key_eval(plan.eval_missions), "action": found.best.levels}),
            || {
                eval(
                    EvalJob::new(&name, "static", set, 325.0, None),
                    &Runner::Policy(&make),
                    plan.eval_missions,
                )
            },
        )?;
        evals.push(e);
        overall.inc(1);
    }

    // 3. Training, two runs at a time (each learner is single-threaded).
    let mut jobs = Vec::new();
    for &set in &plan.sets {
        for &learner in &plan.learners {
            for k in 0..plan.train_seeds {
                jobs.push((set, learner, k));
            }
        }
    }
    let train_key =
        |set: u8, learner: LearnerKind, k: usize| -> Result<(TrainPlan, serde_json::Value)> {
            let mut tp = TrainPlan::new(
                learner,
                settings_for(set, 325.0)?,
                plan.train_missions,
                derive_seed(plan.seed, 1000 + k as u64),
            );
            if let Some(f) = &plan.learner_file {
                train::apply_learner_file(&mut tp, f)?;
            }
            let key = serde_json::to_value(&tp)?;
            Ok((tp, key))
        };
    overall.set_message("training".to_string());
    let train_bar = mp.add(progress_bar(jobs.len() as u64, "train"));
    // (name, recorded seconds, computed now rather than reused)
    let trained: Vec<Result<(String, f64, bool)>> = jobs
        .par_iter()
        .map(|&(set, learner, k)| {
            let name = format!("train-{}-set{set}-seed{k}", learner.name());
            let (tp, key) = train_key(set, learner, k)?;
            let dir = model_dir(out, learner, set, k);
            let marker = out.join("phases").join(format!("{name}.json"));
            let done = std::fs::read(&marker)
                .ok()
                .and_then(|b| serde_json::from_slice::<PhaseRecord<f64>>(&b).ok())
                .filter(|r| r.key == key && dir.join("train_log.csv").exists());
            if let Some(r) = done {
                train_bar.inc(1);
                return Ok((name, r.result, false));
            }
            let t = Instant::now();
            train::train(&tp, &dir, false)?;
            let secs = t.elapsed().as_secs_f64();
            write_atomic(
                &marker,
                &serde_json::to_vec_pretty(&PhaseRecord {
                    key,
                    result: secs,
                    seconds: secs,
                })?,
            )?;
            train_bar.inc(1);
            train_bar.set_message(format!("{name} in {secs:.0} s"));
            Ok((name, secs, true))
        })
        .collect();
    let mut train_seconds = BTreeMap::new();
    for r in trained {
        let (name, secs, fresh) = r?;
        phases.seconds += secs;
        if fresh {
            train_seconds.insert(name, secs);
            phases.redone += 1;
        } else {
            phases.done += 1;
        }
        overall.inc(1);
    }
    train_bar.finish_and_clear();

    // 4. Evaluation of every trained model.
    for &(set, learner, k) in &jobs {
        let name = format!("{}-set{set}-seed{k}", learner.name());
        overall.set_message(name.clone());
        let dir = model_dir(out, learner, set, k);
        let (_, tkey) = train_key(set, learner, k)?;
        let e = phases.run(
            &name,
            &serde_json::json!({"eval": key_eval(plan.eval_missions), "train": tkey}),
            || {
                let make = learned_runner(learner, &dir)?;
                eval(
                    EvalJob::new(&name, learner.name(), set, 325.0, Some(k)),
                    &Runner::Policy(make.as_ref()),
                    plan.eval_missions,
                )
            },
        )?;
        evals.push(e);
        overall.inc(1);
    }

    // 5. The int8 firmware: every BDQ exported (calibrated on its training settings, seeds
    // of the exporter's own), then evaluated on the evaluation seeds beside its float network.
    let mut exports = Vec::new();
    for &set in plan.sets.iter().filter(|_| bdq_trained) {
        for k in 0..plan.train_seeds {
            let dir = model_dir(out, LearnerKind::Bdq, set, k);
            let (_, tkey) = train_key(set, LearnerKind::Bdq, k)?;
            let file = out
                .join("firmware")
                .join(format!("bdq-set{set}-seed{k}.rcq8"));
            let name = format!("export-bdq-set{set}-seed{k}");
            overall.set_message(name.clone());
            // The file depends on the trained model, the calibration, the format and the
            // exporter's scheme: a change of any of them redoes the export (and its evaluation).
            let key = serde_json::json!({
                "train": tkey,
                "calibration_missions": plan.calibration_missions,
                "version": plan.version,
                "format": robocluster_firmware::format::VERSION,
                "scheme": crate::export::Scheme::default(),
            });
            let report = phases.run(&name, &key, || {
                let r = crate::export::export_weights(
                    &dir,
                    &file,
                    plan.calibration_missions,
                    crate::export::DEFAULT_CALIBRATION_SEED,
                    &settings_for(set, 325.0)?,
                )?;
                Ok(ExportSummary {
                    set,
                    train_seed: k,
                    file: format!("firmware/bdq-set{set}-seed{k}.rcq8"),
                    file_bytes: r.file_bytes,
                    float_bytes: r.float_bytes,
                    calibration_states: r.calibration_states,
                    branch_agreement: r.branch_agreement,
                    all_branch_agreement: r.all_branch_agreement,
                })
            })?;
            exports.push(report);
            overall.inc(1);
            let name = format!("firmware-set{set}-seed{k}");
            overall.set_message(name.clone());
            let e = phases.run(
                &name,
                &serde_json::json!({"eval": key_eval(plan.eval_missions), "export": key}),
                || {
                    let policy = crate::export::FirmwarePolicy::load(&file)?;
                    let make = move || Box::new(policy.clone()) as Box<dyn Policy + Send>;
                    eval(
                        EvalJob::new(&name, "firmware", set, 325.0, Some(k)),
                        &Runner::Policy(&make),
                        plan.eval_missions,
                    )
                },
            )?;
            evals.push(e);
            overall.inc(1);
        }
    }

    // 6. Fig. 11: set 1, BDQ (training seed 0) and Market against the initial battery.
    if plan.sets.contains(&1) {
        let bdq_dir = model_dir(out, LearnerKind::Bdq, 1, 0);
        let (_, tkey) = train_key(1, LearnerKind::Bdq, 0)?;
        for &wh in &plan.sweep_wh {
            let name = format!("sweep-market-{wh:.0}wh");
            let e = phases.run(&name, &key_eval(plan.sweep_missions), || {
                eval(
                    EvalJob::new(&name, "market", 1, wh, None),
                    &Runner::Policy(&market),
                    plan.sweep_missions,
                )
            })?;
            evals.push(e);
            overall.inc(1);
            if plan.learners.contains(&LearnerKind::Bdq) {
                let name = format!("sweep-bdq-{wh:.0}wh");
                let e = phases.run(
                    &name,
                    &serde_json::json!({"eval": key_eval(plan.sweep_missions), "train": tkey}),
                    || {
                        let make = learned_runner(LearnerKind::Bdq, &bdq_dir)?;
                        eval(
                            EvalJob::new(&name, "bdq", 1, wh, Some(0)),
                            &Runner::Policy(make.as_ref()),
                            plan.sweep_missions,
                        )
                    },
                )?;
                evals.push(e);
            }
            overall.inc(1);
        }
    }
    pb.finish_and_clear();
    overall.finish_and_clear();

    let rep = Reproduction {
        plan: plan.clone(),
        evaluations: evals,
        exports,
        static_actions,
        train_seconds,
        seconds: t0.elapsed().as_secs_f64(),
        phases_skipped: phases.done,
        phase_seconds: phases.seconds,
    };
    write_report(out, &rep)?;
    Ok(rep)
}

// ---------------------------------------------------------------------------------------
// The report.

const METHOD_ORDER: [&str; 8] = [
    "local",
    "local-10x",
    "market",
    "static",
    "bdq",
    "ma-t",
    "ma-s",
    "firmware",
];

fn label(method: &str) -> &str {
    match method {
        "local" => "Local 325 Wh",
        "local-10x" => "Local 3250 Wh",
        "market" => "Market",
        "static" => "Tuned static",
        "bdq" => "BDQ",
        "ma-t" => "MA-T",
        "ma-s" => "MA-S",
        "firmware" => "BDQ int8 (firmware)",
        other => other,
    }
}

/// The evaluations of the main comparison (325 Wh and Local's 3250 Wh, no sweep), grouped by
/// (method, set): learned methods have one entry per training seed.
fn main_table(rep: &Reproduction) -> BTreeMap<(usize, u8), Vec<&Evaluated>> {
    let mut t: BTreeMap<(usize, u8), Vec<&Evaluated>> = BTreeMap::new();
    for e in &rep.evaluations {
        if e.csv.contains("sweep-") {
            continue;
        }
        if let Some(i) = METHOD_ORDER.iter().position(|m| *m == e.method) {
            t.entry((i, e.set)).or_default().push(e);
        }
    }
    t
}

fn mean_sd(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let m = xs.iter().sum::<f64>() / n;
    let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0).max(1.0);
    (m, if xs.len() > 1 { v.sqrt() } else { 0.0 })
}

/// Format a percentage as the report does (one decimal).
pub fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

/// The evaluations of the report, by (index in `METHOD_ORDER`, task set).
type Table<'a> = BTreeMap<(usize, u8), Vec<&'a Evaluated>>;

/// A per-method figure of the report: a Markdown table with a row per method (in
/// `METHOD_ORDER`, skipping methods without any evaluation) whose cells `cell` writes, one
/// per set, each returning its bar; and the bar chart of those bars. `header` gives a set's
/// header cells, `rule` their separator cells.
fn method_figure(
    r: &mut String,
    (table, sets): (&Table<'_>, &[u8]),
    (title, y_label): (&str, &str),
    (header, rule): (fn(u8) -> String, &str),
    mut cell: impl FnMut(&mut String, Option<&Vec<&Evaluated>>) -> Result<Option<Bar>>,
) -> Result<BarChart> {
    write!(r, "| method |")?;
    for &s in sets {
        r.push_str(&header(s));
    }
    writeln!(r)?;
    writeln!(r, "|---|{}", rule.repeat(sets.len()))?;
    let mut chart = BarChart {
        title: title.into(),
        y_label: y_label.into(),
        groups: sets.iter().map(|s| format!("set {s}")).collect(),
        series: vec![],
        bars: vec![],
    };
    for (i, m) in METHOD_ORDER.iter().enumerate() {
        let cells: Vec<Option<&Vec<&Evaluated>>> =
            sets.iter().map(|&s| table.get(&(i, s))).collect();
        if cells.iter().all(Option::is_none) {
            continue;
        }
        write!(r, "| {} |", label(m))?;
        let mut bars = vec![];
        for c in cells {
            bars.push(cell(r, c)?);
        }
        writeln!(r)?;
        chart.series.push(label(m).into());
        chart.bars.push(bars);
    }
    Ok(chart)
}

fn write_report(out: &Path, rep: &Reproduction) -> Result<()> {
    let table = main_table(rep);
    let sets: Vec<u8> = rep.plan.sets.clone();
    let mut r = String::new();
    let p = &rep.plan;
    writeln!(
        r,
        "# robocluster: reproduction of Gautier et al. (T-ASE 2022), section VI\n"
    )?;
    writeln!(r, "- robocluster {} ; seed {} ; training: {} missions x {} seeds per learner and set ; evaluation: {} missions per method and set ; sweep: {} missions per point", p.version, p.seed, p.train_missions, p.train_seeds, p.eval_missions, p.sweep_missions)?;
    writeln!(r, "- evaluation missions of set s at battery b are seeded `derive_seed(derive_seed({}, s), bits(b))`, mission i with `derive_seed(that, i)`: every method meets the same missions", p.seed)?;
    writeln!(r, "- training seed k of a learner: `derive_seed({}, 1000 + k)`; static search on seeds tagged `SEARCH_SEED_TAG` (never evaluation seeds)", p.seed)?;
    writeln!(
        r,
        "- wall time of this invocation: {:.0} s ({} phases reused from an earlier run); the phases' recorded times sum to {:.0} s (the trainings ran two at a time)",
        rep.seconds, rep.phases_skipped, rep.phase_seconds
    )?;
    writeln!(r, "- settings: the paper's (Table VI, VIII) and docs/model.md's choices; `robocluster config --default --set N` prints them\n")?;
    writeln!(r, "Learned methods are shown as the mean over training seeds, with the standard deviation across seeds after `±`; each seed's own evaluation is in `summary.json` and `missions/`.\n")?;

    // Fig. 10.
    writeln!(
        r,
        "## Fig. 10: failure rate (%) per method and set, 95 % Wilson interval\n"
    )?;
    let fig10 = method_figure(
        &mut r,
        (&table, &sets),
        ("Fig. 10: failure rate", "failure rate (%)"),
        (|s| format!(" set {s} |"), "---|"),
        |r, c| {
            Ok(match c {
                None => {
                    write!(r, " — |")?;
                    None
                }
                Some(es) if es.len() == 1 => {
                    let s = &es[0].summary;
                    write!(
                        r,
                        " {} ({}-{}) |",
                        pct(s.failure_rate),
                        pct(s.failure_rate_ci95[0]),
                        pct(s.failure_rate_ci95[1])
                    )?;
                    Some(Bar {
                        value: 100.0 * s.failure_rate,
                        whisker: Some((
                            100.0 * s.failure_rate_ci95[0],
                            100.0 * s.failure_rate_ci95[1],
                        )),
                    })
                }
                Some(es) => {
                    let rates: Vec<f64> = es.iter().map(|e| e.summary.failure_rate).collect();
                    let (mean, sd) = mean_sd(&rates);
                    let lo = rates.iter().cloned().fold(f64::INFINITY, f64::min);
                    let hi = rates.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    write!(
                        r,
                        " {} ± {} (seeds {}) |",
                        pct(mean),
                        pct(sd),
                        rates.iter().map(|x| pct(*x)).collect::<Vec<_>>().join(", ")
                    )?;
                    Some(Bar {
                        value: 100.0 * mean,
                        whisker: Some((100.0 * lo, 100.0 * hi)),
                    })
                }
            })
        },
    )?;
    writeln!(r, "\nThe paper: {}.\n", paper::FAILURE_TEXT)?;
    writeln!(
        r,
        "Learned methods' whiskers in the figure span the training seeds (min-max).\n"
    )?;
    writeln!(r, "![Fig. 10](fig10_failure_rate.png)\n")?;
    bar_chart(&out.join("fig10_failure_rate"), &fig10)?;

    // Generic per-method table helper for Figs. 9, 12, 13.
    type Pick = fn(&Summary) -> (f64, f64, f64);
    let min_mean_max = |title: &str,
                        fig: &str,
                        stem: &str,
                        unit: &str,
                        pick: Pick,
                        r: &mut String|
     -> Result<()> {
        writeln!(r, "## {title}\n")?;
        let chart = method_figure(
            r,
            (&table, &sets),
            (fig, unit),
            (|s| format!(" set {s} (min / mean / max) |"), "---|"),
            |r, c| {
                let ok: Vec<&&Evaluated> = c
                    .map(|es| {
                        es.iter()
                            .filter(|e| e.summary.failures < e.summary.missions)
                            .collect()
                    })
                    .unwrap_or_default();
                if ok.is_empty() {
                    write!(r, " — |")?;
                    return Ok(None);
                }
                let v: Vec<(f64, f64, f64)> = ok.iter().map(|e| pick(&e.summary)).collect();
                let lo = v.iter().map(|x| x.0).fold(f64::INFINITY, f64::min);
                let mean = v.iter().map(|x| x.1).sum::<f64>() / v.len() as f64;
                let hi = v.iter().map(|x| x.2).fold(f64::NEG_INFINITY, f64::max);
                write!(r, " {lo:.1} / {mean:.1} / {hi:.1} |")?;
                Ok(Some(Bar {
                    value: mean,
                    whisker: Some((lo, hi)),
                }))
            },
        )?;
        writeln!(r, "\n![{fig}]({stem}.png)\n")?;
        bar_chart(&out.join(stem), &chart)?;
        Ok(())
    };
    min_mean_max(
        "Fig. 9: iterations to complete a mission (successful missions)",
        "Fig. 9: completion iterations",
        "fig9_iterations",
        "iterations",
        |s| (s.iterations.min, s.iterations.mean, s.iterations.max),
        &mut r,
    )?;
    min_mean_max(
        "Fig. 13: final battery per USV after successful missions, Wh",
        "Fig. 13: final battery",
        "fig13_final_battery",
        "Wh",
        |s| {
            (
                s.final_battery_wh.min,
                s.final_battery_wh.mean,
                s.final_battery_wh.max,
            )
        },
        &mut r,
    )?;

    // Fig. 12: loads.
    writeln!(r, "## Fig. 12: mean CPU and memory load of the fleet (%)\n")?;
    let fig12 = method_figure(
        &mut r,
        (&table, &sets),
        ("Fig. 12: mean CPU load", "CPU load (%)"),
        (|s| format!(" set {s} CPU | set {s} memory |"), "---|---|"),
        |r, c| {
            let Some(es) = c else {
                write!(r, " — | — |")?;
                return Ok(None);
            };
            let cpu = es.iter().map(|e| e.summary.mean_cpu_load).sum::<f64>() / es.len() as f64;
            let mem = es.iter().map(|e| e.summary.mean_memory_load).sum::<f64>() / es.len() as f64;
            write!(r, " {} | {} |", pct(cpu), pct(mem))?;
            Ok(Some(Bar {
                value: 100.0 * cpu,
                whisker: None,
            }))
        },
    )?;
    writeln!(r, "\n![Fig. 12](fig12_load.png)\n")?;
    bar_chart(&out.join("fig12_load"), &fig12)?;

    // Table IX.
    writeln!(
        r,
        "## Table IX: tasks executed per mission (successful missions; paper in brackets)\n"
    )?;
    let names = [
        "exploration",
        "search",
        "rescue",
        "path planning",
        "merging",
    ];
    for &s in &sets {
        writeln!(r, "Set {s}:\n")?;
        writeln!(r, "| method | {} |", names.join(" | "))?;
        writeln!(r, "|---|{}", "---|".repeat(5))?;
        let paper_rows: &[(&str, [f64; 5])] = match s {
            1 => &paper::TABLE_IX_SET1,
            2 => &paper::TABLE_IX_SET2,
            _ => &paper::TABLE_IX_SET3,
        };
        for (i, m) in METHOD_ORDER.iter().enumerate() {
            let Some(es) = table.get(&(i, s)) else {
                continue;
            };
            let ok: Vec<&&Evaluated> = es
                .iter()
                .filter(|e| e.summary.failures < e.summary.missions)
                .collect();
            write!(r, "| {} |", label(m))?;
            let paper_row = paper_rows.iter().find(|(n, _)| n == m).map(|(_, v)| v);
            for k in 0..5 {
                let ours = if ok.is_empty() {
                    "—".to_string()
                } else {
                    format!(
                        "{:.1}",
                        ok.iter()
                            .map(|e| e.summary.tasks_per_type.as_array()[k])
                            .sum::<f64>()
                            / ok.len() as f64
                    )
                };
                match paper_row {
                    Some(v) => write!(r, " {ours} ({:.1}) |", v[k])?,
                    None => write!(r, " {ours} |")?,
                }
            }
            writeln!(r)?;
        }
        writeln!(r)?;
    }

    // Fig. 11.
    let sweep: Vec<&Evaluated> = rep
        .evaluations
        .iter()
        .filter(|e| e.csv.contains("sweep-"))
        .collect();
    if !sweep.is_empty() {
        writeln!(
            r,
            "## Fig. 11: failure rate (%) against initial battery, set 1\n"
        )?;
        writeln!(
            r,
            "| battery (Wh) | {} |",
            rep.plan
                .sweep_wh
                .iter()
                .map(|w| format!("{w:.0}"))
                .collect::<Vec<_>>()
                .join(" | ")
        )?;
        writeln!(r, "|---|{}", "---|".repeat(rep.plan.sweep_wh.len()))?;
        let mut lines = LineChart {
            title: "Fig. 11: failure rate against initial battery (set 1)".into(),
            x_label: "initial battery (Wh)".into(),
            y_label: "failure rate (%)".into(),
            xs: rep.plan.sweep_wh.clone(),
            series: vec![],
            ys: vec![],
        };
        for m in ["market", "bdq"] {
            let pts: Vec<&Evaluated> = rep
                .plan
                .sweep_wh
                .iter()
                .filter_map(|w| {
                    sweep
                        .iter()
                        .find(|e| e.method == m && e.battery_wh == *w)
                        .copied()
                })
                .collect();
            if pts.len() != rep.plan.sweep_wh.len() {
                continue;
            }
            writeln!(
                r,
                "| {} | {} |",
                label(m),
                pts.iter()
                    .map(|e| pct(e.summary.failure_rate))
                    .collect::<Vec<_>>()
                    .join(" | ")
            )?;
            lines.series.push(label(m).into());
            lines.ys.push(
                pts.iter()
                    .map(|e| Bar {
                        value: 100.0 * e.summary.failure_rate,
                        whisker: Some((
                            100.0 * e.summary.failure_rate_ci95[0],
                            100.0 * e.summary.failure_rate_ci95[1],
                        )),
                    })
                    .collect(),
            );
        }
        writeln!(
            r,
            "\nBDQ is training seed 0 of set 1. ![Fig. 11](fig11_battery_sweep.png)\n"
        )?;
        line_chart(&out.join("fig11_battery_sweep"), &lines)?;
    }

    // Beyond the paper.
    writeln!(r, "## Beyond the paper\n")?;
    writeln!(r, "### The best static rule\n")?;
    writeln!(r, "Coordinate descent over the 1 166 886-point action grid, on training seeds only ({} missions per trial), then evaluated on the evaluation seeds (row \"Tuned static\" above):\n", rep.plan.static_missions)?;
    for (set, levels) in &rep.static_actions {
        writeln!(r, "- set {set}: levels {:?} (moving threshold {:.0} %, static threshold {:.0} %, keep exploration {}, search {}, rescue {}, path planning {}, merging {})", levels, 10.0 * levels[0] as f64, 10.0 * levels[1] as f64, keep(levels[2], 6), keep(levels[3], 6), keep(levels[4], 6), keep(levels[5], 6), keep(levels[6], 5))?;
    }
    writeln!(r)?;
    if !rep.exports.is_empty() {
        writeln!(
            r,
            "### The int8 firmware auctioneer
"
        )?;
        writeln!(r, "Each BDQ exported by `export-weights` (int8 weights per output channel, int32 biases, int16 activations in the heads, fixed-point requantization; calibrated on its own missions, seed {:#x}), then run by the `no_std` firmware crate (host build) on the evaluation seeds: row \"BDQ int8 (firmware)\" in Fig. 10.\n", crate::export::DEFAULT_CALIBRATION_SEED)?;
        writeln!(r, "| set | training seed | file (bytes) | float (bytes) | calibration states | branch agreement (%) | all 7 branches (%) | failure float (%) | failure int8 (%) |")?;
        writeln!(r, "|---|---|---|---|---|---|---|---|---|")?;
        let failure = |method: &str, set: u8, k: usize| {
            rep.evaluations
                .iter()
                .find(|e| {
                    e.method == method
                        && e.set == set
                        && e.train_seed == Some(k)
                        && !e.csv.contains("sweep-")
                })
                .map_or("-".to_string(), |e| pct(e.summary.failure_rate))
        };
        for x in &rep.exports {
            writeln!(
                r,
                "| {} | {} | {} | {} | {} | {:.2} | {:.2} | {} | {} |",
                x.set,
                x.train_seed,
                x.file_bytes,
                x.float_bytes,
                x.calibration_states,
                100.0 * x.branch_agreement,
                100.0 * x.all_branch_agreement,
                failure("bdq", x.set, x.train_seed),
                failure("firmware", x.set, x.train_seed)
            )?;
        }
        writeln!(r)?;
    }
    if !rep.train_seconds.is_empty() {
        let total: f64 = rep.train_seconds.values().sum();
        writeln!(r, "### Training time\n\n{} training runs took {:.0} s of compute in total (two at a time).\n", rep.train_seconds.len(), total)?;
    }
    writeln!(r, "## Where we differ from the paper\n")?;
    for line in differences(rep, &table) {
        writeln!(r, "- {line}")?;
    }
    writeln!(r, "\nEvery number above comes from `summary.json` and the per-mission CSVs in `missions/` of this directory; `all_missions.csv` holds every row with its phase.")?;
    write_atomic(&out.join("REPORT.md"), r.as_bytes())?;
    write_atomic(&out.join("summary.json"), &serde_json::to_vec_pretty(rep)?)?;
    write_all_missions(out, rep)?;
    Ok(())
}

fn keep(level: u8, top: u8) -> String {
    if level == top {
        "all".into()
    } else {
        format!("<= {level}")
    }
}

fn mean_rate(table: &BTreeMap<(usize, u8), Vec<&Evaluated>>, method: &str, set: u8) -> Option<f64> {
    let i = METHOD_ORDER.iter().position(|m| *m == method)?;
    let es = table.get(&(i, set))?;
    Some(es.iter().map(|e| e.summary.failure_rate).sum::<f64>() / es.len() as f64)
}

/// Statements comparing our numbers with the paper's, generated from the numbers.
fn differences(rep: &Reproduction, table: &BTreeMap<(usize, u8), Vec<&Evaluated>>) -> Vec<String> {
    let mut d = Vec::new();
    for &s in &rep.plan.sets {
        if let Some(m) = mean_rate(table, "market", s) {
            let verdict = if (0.69..=0.78).contains(&m) {
                "inside"
            } else if m < 0.69 {
                "below"
            } else {
                "above"
            };
            d.push(format!(
                "Market fails {} % of missions on set {s}, {verdict} the paper's 69-78 %.",
                pct(m)
            ));
        }
        if let (Some(b), Some(m)) = (mean_rate(table, "bdq", s), mean_rate(table, "market", s)) {
            if b < m {
                d.push(format!("BDQ ({} %) fails fewer missions than Market ({} %) on set {s}, as in the paper{}.", pct(b), pct(m), if b > 0.0 { format!(" (ratio {:.1}x)", m / b) } else { String::new() }));
            } else {
                d.push(format!("BDQ ({} %) does NOT fail fewer missions than Market ({} %) on set {s}: the paper's central result does not hold here with {} training missions.", pct(b), pct(m), rep.plan.train_missions));
            }
        }
        if let (Some(st), Some(b)) = (mean_rate(table, "static", s), mean_rate(table, "bdq", s)) {
            let who = if st <= b {
                "beats or matches"
            } else {
                "is beaten by"
            };
            d.push(format!(
                "The tuned static rule ({} %) {who} BDQ ({} %) on set {s}.",
                pct(st),
                pct(b)
            ));
        }
        if let (Some(a), Some(t)) = (mean_rate(table, "ma-s", s), mean_rate(table, "ma-t", s)) {
            d.push(format!(
                "MA-S fails {} % and MA-T {} % on set {s} (the paper: MA-S the worst learner).",
                pct(a),
                pct(t)
            ));
        }
        if let (Some(q), Some(b)) = (mean_rate(table, "firmware", s), mean_rate(table, "bdq", s)) {
            d.push(format!(
                "Beyond the paper: the int8 firmware auctioneer fails {} % on set {s}, its float BDQ {} % ({:+.1} percentage points).",
                pct(q),
                pct(b),
                100.0 * (q - b)
            ));
        }
        if let Some(l) = mean_rate(table, "local", s) {
            d.push(format!(
                "Local at 325 Wh fails {} % on set {s} (the paper: every mission).",
                pct(l)
            ));
        }
    }
    d
}

fn write_all_missions(out: &Path, rep: &Reproduction) -> Result<()> {
    crate::fsutil::write_atomic_with(&out.join("all_missions.csv"), |f| {
        let mut w = csv::Writer::from_writer(f);
        let mut header_done = false;
        for e in &rep.evaluations {
            let mut rd = csv::Reader::from_path(out.join(&e.csv))
                .with_context(|| format!("reading {}", e.csv))?;
            if !header_done {
                let mut h = csv::StringRecord::from(vec![
                    "phase",
                    "method",
                    "set",
                    "battery_wh",
                    "train_seed",
                ]);
                h.extend(rd.headers()?.iter());
                w.write_record(&h)?;
                header_done = true;
            }
            let phase = e
                .csv
                .trim_start_matches("missions/")
                .trim_end_matches(".csv");
            let seed = e.train_seed.map(|k| k.to_string()).unwrap_or_default();
            for rec in rd.records() {
                let rec = rec?;
                let mut out_rec = csv::StringRecord::from(vec![
                    phase.to_string(),
                    e.method.clone(),
                    e.set.to_string(),
                    e.battery_wh.to_string(),
                    seed.clone(),
                ]);
                out_rec.extend(rec.iter());
                w.write_record(&out_rec)?;
            }
        }
        w.flush()?;
        Ok(())
    })
}
