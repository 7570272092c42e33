//! Training runs: a learner on the mission environment, with a progress bar, a per-mission
//! CSV log, atomic checkpoints and a final model, all in one output directory.
//!
//! ```text
//! DIR/train.json              what was run: method, settings, seeds, learner config, version
//! DIR/train_log.csv           one row per training mission
//! DIR/checkpoints/000010/     a resumable checkpoint after 10 missions, every K missions:
//!     learner.bpk (+ .json, .target.bpk, .resume)   BDQ
//!     learner/                                      MA-S, MA-T (one set per sub-agent)
//!     progress.json                                 the log rows up to this mission
//!     MANIFEST                                      CRC-32 of each file, written last
//! DIR/model.bpk               BDQ: the final, frozen model (+ model.json)
//! DIR/model/                  MA-S, MA-T: the final model
//! DIR/MANIFEST                CRC-32 of every file but the checkpoints, after the model
//! DIR/.lock                   the run's advisory lock
//! ```
//!
//! Manifests, the lock, who owns a directory and how an edited plan is refused:
//! [`crate::run_dir`], [`crate::manifest`] and docs/files.md.
//!
//! # Crash safety
//!
//! A checkpoint is written into a hidden temporary directory, every file fsynced, and then
//! renamed to its final name (`checkpoints/NNNNNN`, the missions done) in one atomic step, so
//! a directory with a final name is always complete; the two newest are kept.
//! [`resume`] reads the plan from `train.json`, takes the newest checkpoint that loads (a
//! damaged one is reported and skipped), and goes on from there with the networks, Adam's
//! moments, the replay memory and the generators it saved. Missions are seeded by their
//! index, so a resumed run computes bit for bit what the uninterrupted run would have.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use robocluster_shared::settings::Settings;
use serde::{Deserialize, Serialize};

use crate::eval::progress_bar;
use crate::fsutil::write_atomic;
use crate::mission_env::{MissionEnv, RewardWeights};
use crate::rl::bdq::{Bdq, BdqConfig, EpisodeStats};
use crate::rl::learner::{self, Learner};
use crate::rl::multi::{MultiAgent, MultiConfig};

/// The three learners.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum LearnerKind {
    /// Branching dueling Q-network (IV-B-1).
    Bdq,
    /// Seven independent 3DQNs (IV-B-2-a, Fig. 7).
    MaS,
    /// Three sub-agents over grouped dimensions, with masks (IV-B-2-b, Fig. 8).
    MaT,
}

impl LearnerKind {
    /// The method's name in outputs (`bdq`, `ma-s`, `ma-t`).
    pub const fn name(self) -> &'static str {
        match self {
            LearnerKind::Bdq => "bdq",
            LearnerKind::MaS => "ma-s",
            LearnerKind::MaT => "ma-t",
        }
    }
}

/// Auctions per mission assumed when sizing the exploration schedule (a Market mission of
/// set 1 holds about 55).
pub const AUCTIONS_PER_MISSION: u64 = 50;

/// What a training run does.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainPlan {
    /// Which learner.
    pub method: LearnerKind,
    /// Mission settings.
    pub settings: Settings,
    /// Training missions (the paper's protocol: 40).
    pub missions: usize,
    /// Seed of the run.
    pub seed: u64,
    /// Checkpoint every this many missions.
    pub checkpoint_every: usize,
    /// Reward weights.
    pub reward: RewardWeights,
    /// The BDQ learner's settings (used when `method` is `bdq`).
    pub bdq: BdqConfig,
    /// The multi-agent learner's settings (used for `ma-s` and `ma-t`).
    pub multi: MultiConfig,
    /// Version of robocluster that ran it.
    pub version: String,
}

impl TrainPlan {
    /// A BDQ plan with the paper's settings: epsilon decays linearly from 1 to 0.05 over the
    /// first 80 % of the expected iterations (`missions x AUCTIONS_PER_MISSION`).
    pub fn bdq(settings: Settings, missions: usize, seed: u64) -> Self {
        Self::new(LearnerKind::Bdq, settings, missions, seed)
    }

    /// A plan for `method` with the paper's settings (Table VII: gamma 0.95 for BDQ, 0.90 for
    /// the multi-agent learners) and the exploration schedule of [`TrainPlan::bdq`].
    pub fn new(method: LearnerKind, settings: Settings, missions: usize, seed: u64) -> Self {
        let decay = (missions as u64 * AUCTIONS_PER_MISSION * 4 / 5).max(1);
        let iterations_per_step = u64::from(settings.auction_every);
        let mut bdq = BdqConfig {
            seed,
            iterations_per_step,
            ..BdqConfig::default()
        };
        bdq.epsilon.decay_steps = decay;
        let mut multi = match method {
            LearnerKind::MaS => MultiConfig::ma_s(),
            _ => MultiConfig::ma_t(),
        };
        multi.agent.seed = seed;
        multi.agent.iterations_per_step = iterations_per_step;
        multi.agent.epsilon.decay_steps = decay;
        TrainPlan {
            method,
            settings,
            missions,
            seed,
            checkpoint_every: 10,
            reward: RewardWeights::default(),
            bdq,
            multi,
            version: env!("CARGO_PKG_VERSION").into(),
        }
    }
}

/// One row of `train_log.csv`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct LogRow {
    /// Mission index.
    pub mission: u64,
    /// Auctions (learner iterations) in the mission.
    pub steps: usize,
    /// Undiscounted return.
    pub episode_return: f32,
    /// Whether the mission succeeded.
    pub success: bool,
    /// `success`, `battery_empty` or `timeout`.
    pub outcome: String,
    /// Iterations of the mission.
    pub iterations: u32,
    /// Epsilon at the mission's end.
    pub epsilon: f32,
    /// Mean TD loss over the mission's learning steps (empty before learning starts).
    pub mean_loss: Option<f32>,
}

/// Where the final BDQ model of a training directory is.
pub fn model_path(dir: &Path) -> PathBuf {
    dir.join("model.bpk")
}

/// Where the final multi-agent model of a training directory is (a directory).
pub fn multi_model_dir(dir: &Path) -> PathBuf {
    dir.join("model")
}

/// A fresh learner for `plan`.
fn new_learner(plan: &TrainPlan, env: &MissionEnv) -> Result<Box<dyn Learner>> {
    Ok(match plan.method {
        LearnerKind::Bdq => Box::new(Bdq::for_env(plan.bdq.clone(), env)?),
        LearnerKind::MaS | LearnerKind::MaT => {
            Box::new(MultiAgent::for_env(plan.multi.clone(), env)?)
        }
    })
}

/// Read the resumable checkpoint in `dir`, which must be of `plan`'s learner and settings.
fn load_learner(plan: &TrainPlan, dir: &Path) -> Result<Box<dyn Learner>> {
    let device = burn::tensor::Device::flex();
    let same = "its learner settings are not those of train.json";
    Ok(match plan.method {
        LearnerKind::Bdq => {
            let l = Bdq::load_resumable(&dir.join("learner.bpk"), &device)?;
            anyhow::ensure!(l.config() == &plan.bdq, same);
            check_finite_bdq(&l, &dir.join("learner.bpk"))?;
            Box::new(l)
        }
        LearnerKind::MaS | LearnerKind::MaT => {
            let l = MultiAgent::load_resumable(&dir.join("learner"), &device)?;
            anyhow::ensure!(l.config() == &plan.multi, same);
            for (g, a) in l.agents().iter().enumerate() {
                check_finite_bdq(a, &dir.join("learner").join(format!("agent {g}")))?;
            }
            Box::new(l)
        }
    })
}

/// Refuses a loaded BDQ whose online or target network is not finite (run_dir::check_finite).
fn check_finite_bdq(l: &Bdq, file: &Path) -> Result<()> {
    crate::run_dir::check_finite(l.online(), file)?;
    crate::run_dir::check_finite(l.target(), &file.with_extension("target.bpk"))
}

/// One training mission of `learner` on `env`.
fn train_one(learner: &mut dyn Learner, env: &mut MissionEnv) -> Option<EpisodeStats> {
    learner::train(learner, env, 1, |_| ()).pop()
}

/// Where a training directory's resumable checkpoints are.
pub fn checkpoints_dir(dir: &Path) -> PathBuf {
    dir.join("checkpoints")
}

/// Checkpoints kept: the newest and the one before it (should the newest not load).
const CHECKPOINTS_KEPT: usize = 2;

/// The log rows saved with a checkpoint.
#[derive(Serialize, Deserialize)]
struct Progress {
    format: String,
    rows: Vec<LogRow>,
}

const PROGRESS_FORMAT: &str = "robocluster-train-progress/1";

/// The finished checkpoints in `root`, newest first: (missions done, directory).
pub(crate) fn list_checkpoints(root: &Path) -> Vec<(usize, PathBuf)> {
    let mut found: Vec<(usize, PathBuf)> = std::fs::read_dir(root)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let done = (name.len() == 6 && name.bytes().all(|b| b.is_ascii_digit()))
                .then(|| name.parse().ok())??;
            Some((done, e.path()))
        })
        .collect();
    found.sort_by_key(|c| std::cmp::Reverse(c.0));
    found
}

fn sync_dir(dir: &Path) -> Result<()> {
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .with_context(|| format!("cannot sync {}", dir.display()))
}

/// Write a resumable checkpoint of `learner` after `rows.len()` missions (see the module
/// documentation), then drop all but the newest [`CHECKPOINTS_KEPT`].
fn save_checkpoint(
    dir: &Path,
    plan: &TrainPlan,
    learner: &dyn Learner,
    rows: &[LogRow],
) -> Result<()> {
    let root = checkpoints_dir(dir);
    let name = format!("{:06}", rows.len());
    let tmp = root.join(format!(".{name}.tmp"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)
            .with_context(|| format!("cannot remove {}", tmp.display()))?;
    }
    std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    learner
        .save_state(&tmp)
        .with_context(|| format!("saving a checkpoint in {}", tmp.display()))?;
    let progress = Progress {
        format: PROGRESS_FORMAT.into(),
        rows: rows.to_vec(),
    };
    write_atomic(&tmp.join("progress.json"), &serde_json::to_vec(&progress)?)?;
    crate::run_dir::seal(&tmp, dir, plan)?;
    // A multi-agent learner's state is a directory of its own.
    if tmp.join("learner").is_dir() {
        sync_dir(&tmp.join("learner"))?;
    }
    sync_dir(&tmp)?;
    let done = root.join(&name);
    if done.exists() {
        // A resumed run redoing missions after an older checkpoint.
        std::fs::remove_dir_all(&done)
            .with_context(|| format!("cannot remove {}", done.display()))?;
    }
    std::fs::rename(&tmp, &done)
        .with_context(|| format!("cannot rename {} onto {}", tmp.display(), done.display()))?;
    sync_dir(&root)?;
    for (_, old) in list_checkpoints(&root).into_iter().skip(CHECKPOINTS_KEPT) {
        std::fs::remove_dir_all(&old)
            .with_context(|| format!("cannot remove {}", old.display()))?;
    }
    Ok(())
}

/// The newest checkpoint of `dir` that loads for `plan`, with its log rows; damaged ones are
/// reported (log warning) and skipped.
fn latest_checkpoint(plan: &TrainPlan, dir: &Path) -> Option<(Box<dyn Learner>, Vec<LogRow>)> {
    for (done, path) in list_checkpoints(&checkpoints_dir(dir)) {
        let loaded = (|| -> Result<(Box<dyn Learner>, Vec<LogRow>)> {
            crate::run_dir::verify_checkpoint(&path, plan)?;
            let bytes = std::fs::read(path.join("progress.json"))?;
            let progress: Progress = serde_json::from_slice(&bytes)?;
            anyhow::ensure!(
                progress.format == PROGRESS_FORMAT,
                "unknown progress format"
            );
            let learner = load_learner(plan, &path)?;
            anyhow::ensure!(
                progress.rows.len() == done && learner.episodes() == done as u64,
                "its log and learner disagree on the missions done"
            );
            Ok((learner, progress.rows))
        })();
        match loaded {
            Ok(found) => return Some(found),
            Err(e) => log::warn!("skipping checkpoint {}: {e:#}", path.display()),
        }
    }
    None
}

fn write_log(path: &Path, rows: &[LogRow]) -> Result<()> {
    crate::fsutil::write_atomic_with(path, |f| {
        let mut w = csv::Writer::from_writer(f);
        for r in rows {
            w.serialize(r)?;
        }
        w.flush()?;
        Ok(())
    })
}

/// Train BDQ as `plan` says (see [`train`]).
pub fn train_bdq(plan: &TrainPlan, dir: &Path, show_progress: bool) -> Result<Vec<LogRow>> {
    anyhow::ensure!(
        plan.method == LearnerKind::Bdq,
        "train_bdq: the plan is for {}",
        plan.method.name()
    );
    train(plan, dir, show_progress)
}

/// The checks a plan passes before a run starts: valid settings within the host's limits, at
/// least one mission, a checkpoint period of at least one mission, learner values in range.
fn check_plan(plan: &TrainPlan) -> Result<()> {
    plan.settings
        .validate()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    anyhow::ensure!(plan.missions >= 1, "--missions must be at least 1");
    anyhow::ensure!(
        plan.checkpoint_every >= 1,
        "--checkpoint-every must be at least 1"
    );
    crate::settings_io::check_host_limits(&plan.settings)?;
    crate::learner_file::check(plan)
}

/// Train the learner of `plan`, writing everything into `dir`, a fresh run replacing any
/// earlier run in `dir` ([`train_with`] with `force`). Returns the log rows.
pub fn train(plan: &TrainPlan, dir: &Path, show_progress: bool) -> Result<Vec<LogRow>> {
    train_with(plan, dir, show_progress, true)
}

/// Train the learner of `plan` into `dir`, which it owns and locks for the run
/// ([`crate::run_dir::claim_fresh`]): a directory holding another run is refused unless
/// `force`, which clears it first. Returns the log rows.
pub fn train_with(
    plan: &TrainPlan,
    dir: &Path,
    show_progress: bool,
    force: bool,
) -> Result<Vec<LogRow>> {
    check_plan(plan)?;
    let env = MissionEnv::new(plan.settings, plan.reward)?;
    let learner = new_learner(plan, &env)?;
    let _lock = crate::run_dir::claim_fresh(dir, force)?;
    write_atomic(&dir.join("train.json"), &serde_json::to_vec_pretty(plan)?)?;
    run(plan, dir, env, learner, Vec::new(), show_progress)
}

/// Continue the training run in `dir` from its newest good checkpoint (see the module
/// documentation), with the plan of its `train.json`; from the start if no checkpoint loads.
/// A finished run only has its model and log written again. Returns all the log rows.
pub fn resume(dir: &Path, show_progress: bool) -> Result<(TrainPlan, Vec<LogRow>)> {
    let plan_path = dir.join("train.json");
    let bytes = std::fs::read(&plan_path).with_context(|| {
        format!(
            "{} is not a training directory: cannot read {}",
            dir.display(),
            plan_path.display()
        )
    })?;
    let plan: TrainPlan = serde_json::from_slice(&bytes)
        .with_context(|| format!("{} is not a training plan", plan_path.display()))?;
    check_plan(&plan).with_context(|| format!("{}", plan_path.display()))?;
    let _lock = crate::run_dir::lock(dir)?;
    crate::run_dir::check_plan_binding(dir, &plan, &bytes)?;
    let env = MissionEnv::new(plan.settings, plan.reward)?;
    let (learner, rows) = match latest_checkpoint(&plan, dir) {
        Some(found) => found,
        None => {
            log::warn!("no usable checkpoint in {}: starting over", dir.display());
            (new_learner(&plan, &env)?, Vec::new())
        }
    };
    anyhow::ensure!(
        rows.len() <= plan.missions,
        "the checkpoint has {} missions, the plan {}",
        rows.len(),
        plan.missions
    );
    log::info!("resuming {} after {} missions", dir.display(), rows.len());
    let rows = run(&plan, dir, env, learner, rows, show_progress)?;
    Ok((plan, rows))
}

/// The training loop from mission `rows.len()` to the plan's end: log, checkpoints, model.
fn run(
    plan: &TrainPlan,
    dir: &Path,
    mut env: MissionEnv,
    mut learner: Box<dyn Learner>,
    mut rows: Vec<LogRow>,
    show_progress: bool,
) -> Result<Vec<LogRow>> {
    let pb = progress_bar(
        plan.missions as u64,
        &format!("train {}", plan.method.name()),
    );
    if !show_progress {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    pb.set_position(rows.len() as u64);
    crate::run_dir::remove_manifest(dir)?;
    let log_path = dir.join("train_log.csv");
    write_log(&log_path, &rows)?;
    for k in rows.len()..plan.missions {
        let Some(s) = train_one(learner.as_mut(), &mut env) else {
            continue;
        };
        let m = env.mission().map(|m| *m.metrics()).unwrap_or_default();
        let row = LogRow {
            mission: s.episode,
            steps: s.steps,
            episode_return: s.episode_return,
            success: m.success(),
            outcome: m.outcome.map_or("running", |o| o.name()).into(),
            iterations: m.iterations,
            epsilon: s.epsilon,
            mean_loss: s.mean_loss,
        };
        pb.set_message(format!(
            "{} in {} it, return {:.2}, eps {:.2}",
            row.outcome, row.iterations, row.episode_return, row.epsilon
        ));
        pb.inc(1);
        log::info!("mission {k}: {row:?}");
        rows.push(row);
        write_log(&log_path, &rows)?;
        if (k + 1) % plan.checkpoint_every == 0 {
            save_checkpoint(dir, plan, learner.as_ref(), &rows)?;
        }
    }
    learner
        .save_model(dir, "model")
        .context("saving the model")?;
    crate::run_dir::seal(dir, dir, plan).context("writing the model's manifest")?;
    pb.finish_and_clear();
    Ok(rows)
}

/// Apply a learner settings file to `plan` ([`crate::learner_file`]): tables `[bdq]`,
/// `[multi]` (with `[multi.agent]`) and `[reward]`; keys given replace the plan's, keys left
/// out keep them; unknown keys and values out of range are refused by name.
pub fn apply_learner_file(plan: &mut TrainPlan, path: &Path) -> Result<()> {
    crate::learner_file::load(plan, path)
}
