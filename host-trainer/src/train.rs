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
//! DIR/model.bpk               BDQ: the model the plan uses (+ model.json): `best` or `last`
//! DIR/model/                  MA-S, MA-T: the model the plan uses
//! DIR/best/model.bpk|model/   the best model of the greedy selections (model selection)
//! DIR/last/model.bpk|model/   the model after the last training mission
//! DIR/selection.csv           the selection evaluations (mission, failure rate, iterations)
//! DIR/MANIFEST                CRC-32 of every file but the checkpoints, after the models
//! DIR/.lock                   the run's advisory lock
//! ```
//!
//! Each checkpoint also holds a `MANIFEST` (CRC-32 of each file, written last). Manifests,
//! the lock, who owns a directory and how an edited plan is refused: [`crate::run_dir`],
//! [`crate::manifest`] and docs/files.md.
//!
//! # Model selection (issue 22)
//!
//! Every `selection.every` training missions and after the last one, the greedy policy runs
//! `selection.missions` missions without learning; the model with the lowest failure rate is
//! kept in `best/`. Two models that fail as many of those missions are told apart by
//! `selection.ties` ([`Ties`]): the fewer mean iterations (then the earlier model), or always
//! the earlier model. Those missions
//! are seeded `derive_seed(derive_seed(seed, SELECTION_SEED_LABEL), i)`, `i < missions`, the
//! same missions at every selection: training-side seeds, never the evaluation seeds of
//! `evaluate` and `reproduce` (`derive_seed(eval_seed, i)`). `model.*` is the one
//! `selection.model` names; `train.json` gets a `result` with every evaluation.
//!
//! # The network's health
//!
//! After each training mission the log records the share of dead ReLU units per layer, mean
//! |Q| and the mean gap between each branch's two best sub-actions on a fixed *probe set*:
//! the first [`PROBE_STATES`] states of missions on training-side seeds
//! (`derive_seed(derive_seed(seed, PROBE_SEED_LABEL), 2 + i)`) played with uniform random
//! actions, i.e. the states training starts on (computed again on resume, never stored), and
//! the mean |TD error| and gradient norm of the mission's learning steps.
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
use robocluster_shared::action::SUB_ACTIONS;
use robocluster_shared::settings::ValidSettings;
use serde::{Deserialize, Serialize};

use crate::demos::{self, Demonstrator};
use crate::eval::{progress_bar, LOCKSTEP_MISSIONS};
use crate::fsutil::write_atomic;
use crate::mission_env::{MissionEnv, RewardWeights};
use crate::protocol::Protocol;
use crate::rl::bdq::{Bdq, BdqConfig, EpisodeStats};
use crate::rl::env::Env;
use crate::rl::learner::{self, Learner};
use crate::rl::multi::{MultiAgent, MultiConfig};
use robocluster_shared::rng::{derive_seed, Rng};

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

/// The share of a plan's training missions over which epsilon decays from 1 to 0.05 (then
/// stays at 0.05): 4/5, counted in finished missions (see [`exploration_episodes`]).
pub const EXPLORATION_FRACTION: (u64, u64) = (4, 5);

/// Missions over which a plan of `missions` training missions decays epsilon:
/// `round(missions x 4/5)`, at least 1. The schedule counts finished missions, not an assumed
/// number of auctions per mission (issue 22: missions hold about 65 auctions, and an
/// iteration schedule sized for 50 ended exploration at about 60 % of training).
pub fn exploration_episodes(missions: usize) -> u64 {
    let (num, den) = EXPLORATION_FRACTION;
    ((missions as u64 * num + den / 2) / den).max(1)
}

/// Label of the selection missions' seeds under the run's seed (see the module doc).
pub const SELECTION_SEED_LABEL: u64 = 0x5E1E_C710;

/// Label of the probe missions' seeds under the run's seed (see the module doc).
pub const PROBE_SEED_LABEL: u64 = 0x960B_E5E7;

/// States in the probe set of the network's health.
pub const PROBE_STATES: usize = 1024;

/// Default selection period, in training missions (8 selections in the paper's 40).
pub const DEFAULT_SELECT_EVERY: usize = 5;

/// Default greedy missions per selection.
pub const DEFAULT_SELECT_MISSIONS: usize = 20;

/// Which model of a run: the best of the selections, or the last.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Pick {
    /// The best model of the greedy selections.
    Best,
    /// The model after the last training mission.
    Last,
}

impl Pick {
    /// Its name, which is also its directory in a training directory (`best`, `last`).
    pub const fn name(self) -> &'static str {
        match self {
            Pick::Best => "best",
            Pick::Last => "last",
        }
    }
}

/// How model selection breaks a tie between two models that fail as many selection missions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Ties {
    /// The model whose missions were shorter (fewer mean iterations), then the earlier one
    /// (what runs stored before this choice existed did).
    #[default]
    Shorter,
    /// The earlier model: a later one replaces it only by failing fewer missions. Shorter
    /// missions are no evidence of a safer policy: a policy that drains batteries faster can
    /// finish sooner and fail more (docs/results.md, "Model selection's tie-break").
    Earlier,
}

/// Model selection during training (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Selection {
    /// Evaluate the greedy policy every this many training missions (0: never).
    pub every: usize,
    /// Greedy missions per evaluation.
    pub missions: usize,
    /// The model `model.*` is.
    pub model: Pick,
    /// How a tie in failures is broken (runs stored before this field existed read
    /// `shorter`).
    #[serde(default)]
    pub ties: Ties,
}

impl Default for Selection {
    /// No selection, the last model (what runs stored before selection existed did).
    fn default() -> Self {
        Selection {
            every: 0,
            missions: DEFAULT_SELECT_MISSIONS,
            model: Pick::Last,
            ties: Ties::Shorter,
        }
    }
}

impl Selection {
    /// The default of new plans: every [`DEFAULT_SELECT_EVERY`] missions on
    /// [`DEFAULT_SELECT_MISSIONS`], `model.*` the best.
    pub const fn standard() -> Self {
        Selection {
            every: DEFAULT_SELECT_EVERY,
            missions: DEFAULT_SELECT_MISSIONS,
            model: Pick::Best,
            ties: Ties::Shorter,
        }
    }

    /// Whether an evaluation (`failure_rate`, `mean_iterations`) beats the best so far
    /// (`incumbent`; none before the first evaluation).
    pub fn beats(&self, failure_rate: f64, mean_iterations: f64, incumbent: Option<&SelectionRow>) -> bool {
        incumbent.is_none_or(|b| match self.ties {
            Ties::Shorter => (failure_rate, mean_iterations) < (b.failure_rate, b.mean_iterations),
            Ties::Earlier => failure_rate < b.failure_rate,
        })
    }

    /// Whether a selection runs after `done` of `total` missions.
    pub fn due(&self, done: usize, total: usize) -> bool {
        self.every > 0 && self.missions > 0 && (done % self.every == 0 || done == total)
    }
}

/// One greedy evaluation of model selection.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SelectionRow {
    /// Training missions done when it ran.
    pub mission: usize,
    /// Missions that failed, as a share.
    pub failure_rate: f64,
    /// Mean iterations of the missions.
    pub mean_iterations: f64,
    /// Whether it became the best so far.
    pub best: bool,
}

/// What a training run does.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainPlan {
    /// Which learner.
    pub method: LearnerKind,
    /// Mission settings (a `train.json` with settings out of range does not parse).
    pub settings: ValidSettings,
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
    /// Model selection (runs stored before it existed read: none, the last model).
    #[serde(default)]
    pub selection: Selection,
    /// The protocol the plan was built from (runs stored before protocols existed read
    /// `paper`); see [`crate::protocol`].
    #[serde(default)]
    pub protocol: Protocol,
    /// Demonstrations the learner starts from ([`crate::demos`]; none when absent). Stored
    /// resolved: a tuned demonstrator is stored as the action its search found.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demonstrator: Option<Demonstrator>,
    /// Version of robocluster that ran it.
    pub version: String,
}

impl TrainPlan {
    /// A BDQ plan with the paper's settings: epsilon decays linearly from 1 to 0.05 over the
    /// first 80 % of the training missions ([`exploration_episodes`]), stepping down as each
    /// mission ends.
    pub fn bdq(settings: ValidSettings, missions: usize, seed: u64) -> Self {
        Self::new(LearnerKind::Bdq, settings, missions, seed)
    }

    /// A plan for `method` with the paper's settings (Table VII: gamma 0.95 for BDQ, 0.90 for
    /// the multi-agent learners) and the exploration schedule of [`TrainPlan::bdq`].
    pub fn new(method: LearnerKind, settings: ValidSettings, missions: usize, seed: u64) -> Self {
        let iterations_per_step = u64::from(settings.auction_every);
        let bdq = BdqConfig {
            seed,
            iterations_per_step,
            ..BdqConfig::default()
        };
        let mut multi = match method {
            LearnerKind::MaS => MultiConfig::ma_s(),
            _ => MultiConfig::ma_t(),
        };
        multi.agent.seed = seed;
        multi.agent.iterations_per_step = iterations_per_step;
        let mut plan = TrainPlan {
            method,
            settings,
            missions,
            seed,
            checkpoint_every: 10,
            reward: RewardWeights::default(),
            bdq,
            multi,
            selection: Selection::standard(),
            protocol: Protocol::Paper,
            demonstrator: None,
            version: env!("CARGO_PKG_VERSION").into(),
        };
        plan.set_missions(missions);
        plan
    }

    /// A plan for `method` under `protocol` (see [`crate::protocol`]).
    pub fn with_protocol(
        method: LearnerKind,
        settings: ValidSettings,
        protocol: Protocol,
        seed: u64,
    ) -> Self {
        let mut plan = Self::new(method, settings, protocol.missions(), seed);
        protocol.apply(&mut plan);
        plan
    }

    /// Sets the training missions and, with them, the exploration schedule of every learner
    /// ([`exploration_episodes`]).
    pub fn set_missions(&mut self, missions: usize) {
        let decay = exploration_episodes(missions);
        self.missions = missions;
        self.bdq.epsilon.decay_episodes = decay;
        self.multi.agent.epsilon.decay_episodes = decay;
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
    /// Mean |TD error| over the mission's learning steps (batch and branches).
    #[serde(default)]
    pub mean_td_error: Option<f32>,
    /// Mean global gradient norm (before clipping) over the mission's learning steps.
    #[serde(default)]
    pub grad_norm: Option<f32>,
    /// Share of dead units of the first trunk layer on the probe set.
    #[serde(default)]
    pub dead_trunk_in: f32,
    /// Share of dead units of the last trunk layer on the probe set.
    #[serde(default)]
    pub dead_trunk_out: f32,
    /// Share of dead units of the value stream's hidden layer on the probe set.
    #[serde(default)]
    pub dead_value: f32,
    /// Share of dead units of the branch hidden layers on the probe set.
    #[serde(default)]
    pub dead_branch: f32,
    /// Mean |Q| on the probe set.
    #[serde(default)]
    pub mean_abs_q: f32,
    /// Mean gap between the two best sub-actions of a branch on the probe set.
    #[serde(default)]
    pub mean_q_gap: f32,
}

/// Where the final BDQ model of a training directory is.
pub fn model_path(dir: &Path) -> PathBuf {
    dir.join("model.bpk")
}

/// Where the final multi-agent model of a training directory is (a directory).
pub fn multi_model_dir(dir: &Path) -> PathBuf {
    dir.join("model")
}

/// A fresh learner for `plan`, given the plan's demonstrations and pre-trained on them.
fn new_learner(plan: &TrainPlan, env: &MissionEnv) -> Result<Box<dyn Learner>> {
    let mut learner: Box<dyn Learner> = match plan.method {
        LearnerKind::Bdq => Box::new(Bdq::for_env(plan.bdq.clone(), env)?),
        LearnerKind::MaS | LearnerKind::MaT => {
            Box::new(MultiAgent::for_env(plan.multi.clone(), env)?)
        }
    };
    if let Some(demo) = &plan.demonstrator {
        let mut demo_env = MissionEnv::new(plan.settings, plan.reward);
        let (memory, succeeded) = demos::record(demo, &mut demo_env, plan.seed)?;
        learner.set_demonstrations(&memory)?;
        let loss = learner.pretrain();
        log::info!(
            "demonstrations: {:?} played {} missions ({succeeded} succeeded), {} transitions; \
             pre-training loss {loss:?}",
            demo.policy,
            demo.missions,
            memory.len()
        );
    }
    Ok(learner)
}

/// `plan` with its demonstrator resolved ([`demos::resolve`]) by a search of `budget`
/// ([`demos::TUNED_BUDGET`] for `train`), inside the action mask of the plan's learner
/// (MA-T's mission and energy masks; BDQ and MA-S have none).
pub fn resolve_demonstrator(
    plan: &TrainPlan,
    budget: &crate::static_search::Budget,
) -> Result<TrainPlan> {
    let mut plan = plan.clone();
    if let Some(d) = plan.demonstrator {
        let grouping = match plan.method {
            LearnerKind::Bdq => None,
            LearnerKind::MaS | LearnerKind::MaT => Some(plan.multi.grouping(&SUB_ACTIONS)?),
        };
        let allows = grouping.as_ref().map(|g| |levels: &[u8]| g.allows(levels));
        let allowed: Option<crate::static_search::Allowed<'_>> = allows.as_ref().map(|f| f as _);
        plan.demonstrator = Some(demos::resolve(
            d,
            &plan.settings,
            plan.seed,
            allowed,
            budget,
        )?);
    }
    Ok(plan)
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
    /// The selection evaluations so far.
    #[serde(default)]
    selections: Vec<SelectionRow>,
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
    selections: &[SelectionRow],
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
        selections: selections.to_vec(),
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
    prune_checkpoints(&root)
}

/// Remove all but the newest [`CHECKPOINTS_KEPT`] checkpoints of `root` (also on resume: a
/// run killed between a checkpoint's rename and this leaves one more).
fn prune_checkpoints(root: &Path) -> Result<()> {
    for (_, old) in list_checkpoints(root).into_iter().skip(CHECKPOINTS_KEPT) {
        std::fs::remove_dir_all(&old)
            .with_context(|| format!("cannot remove {}", old.display()))?;
    }
    Ok(())
}

/// A learner with the log rows and selection evaluations of its missions.
type Resumed = (Box<dyn Learner>, Vec<LogRow>, Vec<SelectionRow>);

/// The newest checkpoint of `dir` that loads for `plan`, with its log rows; damaged ones are
/// reported (log warning) and skipped.
fn latest_checkpoint(plan: &TrainPlan, dir: &Path) -> Option<Resumed> {
    for (done, path) in list_checkpoints(&checkpoints_dir(dir)) {
        let loaded = (|| -> Result<Resumed> {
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
            Ok((learner, progress.rows, progress.selections))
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

/// The checks a plan passes before a run starts: settings within the host's limits (valid by
/// their type), at least one mission, a checkpoint period of at least one mission, learner
/// values in range.
fn check_plan(plan: &TrainPlan) -> Result<()> {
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
    let env = MissionEnv::new(plan.settings, plan.reward);
    let _lock = crate::run_dir::claim_fresh(dir, force)?;
    let plan = &resolve_demonstrator(plan, &demos::TUNED_BUDGET)?;
    let learner = new_learner(plan, &env)?;
    write_atomic(&dir.join("train.json"), &serde_json::to_vec_pretty(plan)?)?;
    run(
        plan,
        dir,
        env,
        (learner, Vec::new(), Vec::new()),
        show_progress,
    )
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
    let env = MissionEnv::new(plan.settings, plan.reward);
    let resumed = match latest_checkpoint(&plan, dir) {
        Some(found) => found,
        None => {
            log::warn!("no usable checkpoint in {}: starting over", dir.display());
            (new_learner(&plan, &env)?, Vec::new(), Vec::new())
        }
    };
    let done = resumed.1.len();
    anyhow::ensure!(
        done <= plan.missions,
        "the checkpoint has {done} missions, the plan {}",
        plan.missions
    );
    log::info!("resuming {} after {done} missions", dir.display());
    let rows = run(&plan, dir, env, resumed, show_progress)?;
    Ok((plan, rows))
}

/// The training loop from mission `rows.len()` to the plan's end: log, health, selections,
/// checkpoints, models.
fn run(
    plan: &TrainPlan,
    dir: &Path,
    mut env: MissionEnv,
    resumed: Resumed,
    show_progress: bool,
) -> Result<Vec<LogRow>> {
    let (mut learner, mut rows, mut selections) = resumed;
    let pb = progress_bar(
        plan.missions as u64,
        &format!("train {}", plan.method.name()),
    );
    if !show_progress {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    pb.set_position(rows.len() as u64);
    restore_interrupted_swap(&dir.join(Pick::Best.name()))?;
    prune_checkpoints(&checkpoints_dir(dir))?;
    let probe = probe_states(plan, &mut env);
    crate::run_dir::remove_manifest(dir)?;
    let log_path = dir.join("train_log.csv");
    write_log(&log_path, &rows)?;
    // A pre-trained learner's curve starts at mission 0, and that model can be the best.
    if plan.demonstrator.is_some() && rows.is_empty() && plan.selection.every > 0 {
        select(plan, dir, learner.as_mut(), 0, &mut selections)?;
    }
    for k in rows.len()..plan.missions {
        let Some(s) = train_one(learner.as_mut(), &mut env) else {
            continue;
        };
        let row = log_row(&s, &env, learner.as_mut(), &probe);
        pb.set_message(format!(
            "{} in {} it, return {:.2}, eps {:.2}",
            row.outcome, row.iterations, row.episode_return, row.epsilon
        ));
        pb.inc(1);
        log::info!("mission {k}: {row:?}");
        log::debug!(
            "mission {k} health: dead trunk {:.3}/{:.3}, value {:.3}, branches {:.3}; mean |Q| {:.3}, gap {:.4}; |TD| {:?}, grad norm {:?}",
            row.dead_trunk_in, row.dead_trunk_out, row.dead_value, row.dead_branch,
            row.mean_abs_q, row.mean_q_gap, row.mean_td_error, row.grad_norm
        );
        rows.push(row);
        write_log(&log_path, &rows)?;
        if plan.selection.due(k + 1, plan.missions) {
            select(plan, dir, learner.as_mut(), k + 1, &mut selections)?;
        }
        if (k + 1) % plan.checkpoint_every == 0 {
            save_checkpoint(dir, plan, learner.as_ref(), &rows, &selections)?;
        }
    }
    finish(plan, dir, learner.as_ref(), &selections)?;
    crate::run_dir::seal(dir, dir, plan).context("writing the model's manifest")?;
    pb.finish_and_clear();
    Ok(rows)
}

/// The log row of a finished training mission: its outcome, the learning steps' statistics
/// and the network's health on `probe`.
fn log_row(s: &EpisodeStats, env: &MissionEnv, learner: &mut dyn Learner, probe: &[f32]) -> LogRow {
    let m = env.mission().map(|m| *m.metrics()).unwrap_or_default();
    let stats = learner.take_learn_stats();
    let h = learner.health(probe);
    LogRow {
        mission: s.episode,
        steps: s.steps,
        episode_return: s.episode_return,
        success: m.success(),
        outcome: m.outcome.map_or("running", |o| o.name()).into(),
        iterations: m.iterations,
        epsilon: s.epsilon,
        mean_loss: s.mean_loss,
        mean_td_error: stats.mean_td_error(),
        grad_norm: stats.mean_grad_norm(),
        dead_trunk_in: h.dead_trunk.first().copied().unwrap_or(0.0),
        dead_trunk_out: h.dead_trunk.last().copied().unwrap_or(0.0),
        dead_value: h.dead_value,
        dead_branch: h.dead_branch,
        mean_abs_q: h.mean_abs_q,
        mean_q_gap: h.mean_gap,
    }
}

/// The probe set of the network's health (see the module doc): [`PROBE_STATES`] states,
/// row-major.
fn probe_states(plan: &TrainPlan, env: &mut MissionEnv) -> Vec<f32> {
    let root = derive_seed(plan.seed, PROBE_SEED_LABEL);
    let mut rng = Rng::new(derive_seed(root, 1));
    let n = env.state_len();
    let sub_actions = env.sub_actions().to_vec();
    let mut probe = Vec::with_capacity(PROBE_STATES * n);
    let (mut state, mut next) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let mut action = vec![0; sub_actions.len()];
    for i in 0.. {
        env.reset(derive_seed(root, 2 + i), &mut state);
        loop {
            if probe.len() >= PROBE_STATES * n {
                return probe;
            }
            probe.extend_from_slice(&state);
            for (a, &k) in action.iter_mut().zip(&sub_actions) {
                *a = rng.below(k as u64) as usize;
            }
            if env.step(&action, &mut next).done {
                break;
            }
            std::mem::swap(&mut state, &mut next);
        }
    }
    probe
}

/// The seed of selection mission `i` of `plan` (see the module doc).
pub fn selection_seed(plan: &TrainPlan, i: usize) -> u64 {
    derive_seed(derive_seed(plan.seed, SELECTION_SEED_LABEL), i as u64)
}

/// One model selection after `done` missions: the greedy policy on the selection missions,
/// `best/` replaced if it beats every earlier evaluation, `selection.csv` rewritten.
fn select(
    plan: &TrainPlan,
    dir: &Path,
    learner: &mut dyn Learner,
    done: usize,
    selections: &mut Vec<SelectionRow>,
) -> Result<()> {
    let (mut failed, mut iterations) = (0usize, 0u64);
    let seeds: Vec<u64> = (0..plan.selection.missions)
        .map(|i| selection_seed(plan, i))
        .collect();
    for chunk in seeds.chunks(LOCKSTEP_MISSIONS) {
        let mut envs: Vec<MissionEnv> = chunk
            .iter()
            .map(|_| MissionEnv::new(plan.settings, plan.reward))
            .collect();
        learner::run_greedy_lockstep(learner, &mut envs, chunk);
        for env in &envs {
            let m = env.mission().map(|m| *m.metrics()).unwrap_or_default();
            failed += usize::from(!m.success());
            iterations += u64::from(m.iterations);
        }
    }
    let n = plan.selection.missions as f64;
    let (failure_rate, mean_iterations) = (failed as f64 / n, iterations as f64 / n);
    let incumbent = selections.iter().rfind(|r| r.best);
    let best = plan
        .selection
        .beats(failure_rate, mean_iterations, incumbent);
    if best {
        save_model_dir(learner, &dir.join(Pick::Best.name()))?;
    }
    let row = SelectionRow {
        mission: done,
        failure_rate,
        mean_iterations,
        best,
    };
    log::info!("selection after {done} missions: {row:?}");
    selections.push(row);
    crate::fsutil::write_atomic_with(&dir.join("selection.csv"), |f| {
        let mut w = csv::Writer::from_writer(f);
        for r in selections.iter() {
            w.serialize(r)?;
        }
        w.flush()?;
        Ok(())
    })
}

/// The directories of a model swap of `target`: its parent, the temporary sibling the new
/// model is written into (`.NAME.tmp`) and the one the old model is moved to (`.NAME.old`).
fn swap_paths(target: &Path) -> (&Path, PathBuf, PathBuf) {
    let parent = target.parent().unwrap_or(Path::new("."));
    let name = target
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("model");
    (
        parent,
        parent.join(format!(".{name}.tmp")),
        parent.join(format!(".{name}.old")),
    )
}

/// Save `learner`'s model as `model` in the directory `target`, replacing it whole: written
/// into a temporary sibling, then swapped in by renames ([`restore_interrupted_swap`] undoes
/// a swap cut in the middle).
fn save_model_dir(learner: &dyn Learner, target: &Path) -> Result<()> {
    let (parent, tmp, old) = swap_paths(target);
    for d in [&tmp, &old] {
        if d.exists() {
            std::fs::remove_dir_all(d).with_context(|| format!("cannot remove {}", d.display()))?;
        }
    }
    std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    learner
        .save_model(&tmp, "model")
        .with_context(|| format!("saving a model in {}", tmp.display()))?;
    if tmp.join("model").is_dir() {
        sync_dir(&tmp.join("model"))?;
    }
    sync_dir(&tmp)?;
    if target.exists() {
        std::fs::rename(target, &old)
            .with_context(|| format!("cannot rename {}", target.display()))?;
    }
    std::fs::rename(&tmp, target)
        .with_context(|| format!("cannot rename {} onto {}", tmp.display(), target.display()))?;
    sync_dir(parent)?;
    if old.exists() {
        std::fs::remove_dir_all(&old)
            .with_context(|| format!("cannot remove {}", old.display()))?;
    }
    Ok(())
}

/// Put back `target` if a [`save_model_dir`] was cut between its two renames.
fn restore_interrupted_swap(target: &Path) -> Result<()> {
    let (_, _, old) = swap_paths(target);
    if !target.exists() && old.exists() {
        std::fs::rename(&old, target)
            .with_context(|| format!("cannot rename {} back", old.display()))?;
    }
    Ok(())
}

/// What a finished run adds to `train.json`.
#[derive(Serialize)]
struct TrainRecord<'a> {
    #[serde(flatten)]
    plan: &'a TrainPlan,
    result: TrainResult<'a>,
}

/// The models a finished run wrote and the selections that chose them.
#[derive(Serialize)]
struct TrainResult<'a> {
    /// What `model.*` is.
    model: Pick,
    /// Training missions done when the best model was taken (`None`: no selection ran).
    best_mission: Option<usize>,
    /// Every selection evaluation.
    selections: &'a [SelectionRow],
}

/// The end of a run: `last/`, `model.*` (the best or the last, as the plan says) and
/// `train.json` with the result.
fn finish(
    plan: &TrainPlan,
    dir: &Path,
    learner: &dyn Learner,
    selections: &[SelectionRow],
) -> Result<()> {
    save_model_dir(learner, &dir.join(Pick::Last.name())).context("saving the last model")?;
    let best_mission = selections.iter().rfind(|r| r.best).map(|r| r.mission);
    let model = match best_mission {
        Some(_) => plan.selection.model,
        None => Pick::Last,
    };
    match model {
        Pick::Last => learner
            .save_model(dir, "model")
            .context("saving the model")?,
        Pick::Best => copy_model(&dir.join(Pick::Best.name()), dir)?,
    }
    let record = TrainRecord {
        plan,
        result: TrainResult {
            model,
            best_mission,
            selections,
        },
    };
    write_atomic(
        &dir.join("train.json"),
        &serde_json::to_vec_pretty(&record)?,
    )
}

/// Copy the model files of `from` (`model.bpk` + `model.json`, or the directory `model/`)
/// into `to`, each file atomically.
fn copy_model(from: &Path, to: &Path) -> Result<()> {
    let copy = |src: &Path, dst: &Path| -> Result<()> {
        let bytes = std::fs::read(src).with_context(|| format!("cannot read {}", src.display()))?;
        write_atomic(dst, &bytes)
    };
    for name in ["model.bpk", "model.json"] {
        if from.join(name).is_file() {
            copy(&from.join(name), &to.join(name))?;
        }
    }
    let sub = from.join("model");
    if sub.is_dir() {
        let dst = to.join("model");
        std::fs::create_dir_all(&dst)
            .with_context(|| format!("cannot create {}", dst.display()))?;
        for e in
            std::fs::read_dir(&sub).with_context(|| format!("cannot list {}", sub.display()))?
        {
            let e = e?;
            copy(&e.path(), &dst.join(e.file_name()))?;
        }
        sync_dir(&dst)?;
    }
    Ok(())
}

/// The model directory of a training directory `dir` to load for `pick` (`None`: `model.*`,
/// what the run's plan chose), with a sentence saying which model it is.
pub fn model_source(dir: &Path, pick: Option<Pick>) -> Result<(PathBuf, String)> {
    let record: serde_json::Value = std::fs::read(dir.join("train.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default();
    let result = &record["result"];
    let best_at = result["best_mission"].as_u64();
    let chosen = result["model"].as_str();
    Ok(match pick {
        Some(p) => {
            let sub = dir.join(p.name());
            anyhow::ensure!(
                sub.is_dir(),
                "{}: no {} model (trained before model selection existed, or not finished)",
                dir.display(),
                p.name()
            );
            let what = match (p, best_at) {
                (Pick::Best, Some(m)) => format!("the best model (selected after {m} missions)"),
                _ => format!("the {} model", p.name()),
            };
            (sub, format!("{what}, {}", dir.join(p.name()).display()))
        }
        None => {
            let what = match (chosen, best_at) {
                (Some("best"), Some(m)) => {
                    format!("model.* = the best model (selected after {m} missions)")
                }
                (Some(c), _) => format!("model.* = the {c} model"),
                _ => "model.* (a run without model selection: the last model)".into(),
            };
            (dir.to_path_buf(), format!("{what}, in {}", dir.display()))
        }
    })
}

/// Apply a learner settings file to `plan` ([`crate::learner_file`]): tables `[bdq]`,
/// `[multi]` (with `[multi.agent]`) and `[reward]`; keys given replace the plan's, keys left
/// out keep them; unknown keys and values out of range are refused by name.
pub fn apply_learner_file(plan: &mut TrainPlan, path: &Path) -> Result<()> {
    crate::learner_file::load(plan, path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use robocluster_shared::settings::{Settings, TaskSet};

    /// Exploration ends after 80 % of the plan's missions whatever their length: with 65
    /// auctions per mission (set 1's missions hold about that many) epsilon is still above its
    /// floor during mission 31 of 40 and reaches it when mission 32 ends. The old schedule,
    /// sized for 50 auctions per mission (1 600 iterations), had reached the floor by mission
    /// 25 (1 625 iterations) and fails this test.
    #[test]
    fn exploration_decays_over_four_fifths_of_the_missions_actually_run() {
        for method in [LearnerKind::Bdq, LearnerKind::MaT, LearnerKind::MaS] {
            let plan = TrainPlan::new(
                method,
                Settings::paper(TaskSet::Set1).validate().unwrap(),
                40,
                3,
            );
            let eps = match method {
                LearnerKind::Bdq => plan.bdq.epsilon,
                _ => plan.multi.agent.epsilon,
            };
            let auctions = 65;
            let at = |missions_done: u64| eps.value(missions_done * auctions, missions_done);
            assert_eq!(at(0), 1.0);
            assert!((at(16) - (1.0 - 0.95 * 0.5)).abs() < 1e-6, "{}", at(16));
            assert!(at(31) > eps.end + 0.02, "mission 31: {}", at(31));
            assert_eq!(at(32), eps.end);
            assert_eq!(at(40), eps.end);
        }
        assert_eq!(exploration_episodes(40), 32);
        assert_eq!(exploration_episodes(1), 1);
        assert_eq!(exploration_episodes(3), 2);
    }

    #[test]
    fn selection_is_due_every_k_missions_and_at_the_end() {
        let s = Selection::standard();
        let due: Vec<usize> = (1..=12).filter(|&d| s.due(d, 12)).collect();
        assert_eq!(due, vec![5, 10, 12]);
        assert!(!Selection::default().due(5, 12));
    }

    /// The two tie-breaks on the evaluations of docs/results.md's example (seed 2 of MA-T on
    /// set 2): no failures at mission 0 (131.14 iterations) and at mission 100 (130.74).
    #[test]
    fn selection_ties_shorter_takes_the_shorter_missions_earlier_keeps_the_incumbent() {
        let incumbent = SelectionRow {
            mission: 0,
            failure_rate: 0.0,
            mean_iterations: 131.14,
            best: true,
        };
        let shorter = Selection { ties: Ties::Shorter, ..Selection::standard() };
        let earlier = Selection { ties: Ties::Earlier, ..Selection::standard() };
        for s in [shorter, earlier] {
            assert!(s.beats(0.5, 200.0, None), "the first evaluation is the best so far");
            assert!(!s.beats(0.01, 100.0, Some(&incumbent)), "more failures never win");
            assert!(!s.beats(0.0, 131.14, Some(&incumbent)), "an exact tie keeps the earlier");
        }
        assert!(shorter.beats(0.0, 130.74, Some(&incumbent)));
        assert!(!earlier.beats(0.0, 130.74, Some(&incumbent)));
        let worse = SelectionRow { failure_rate: 0.02, ..incumbent };
        assert!(earlier.beats(0.01, 140.0, Some(&worse)), "fewer failures win");
    }

    /// A small run with a selection after every mission: `best/`, `last/`, `model.*` (the
    /// best's bytes), `selection.csv` and `train.json`'s result agree; `model_source` names
    /// each; the health columns are filled.
    #[test]
    fn train_writes_best_and_last_with_the_selections() {
        let tmp = tempfile::tempdir().unwrap();
        let mut plan = TrainPlan::bdq(Settings::paper(TaskSet::Set1).validate().unwrap(), 3, 4);
        plan.bdq.trunk = vec![16];
        plan.bdq.value_hidden = 8;
        plan.bdq.branch_hidden = 8;
        plan.selection = Selection {
            every: 1,
            missions: 2,
            model: Pick::Best,
            ties: Ties::Shorter,
        };
        let rows = train(&plan, tmp.path(), false).unwrap();
        assert_eq!(rows.len(), 3);
        assert!(rows
            .iter()
            .all(|r| r.mean_abs_q > 0.0 && r.dead_branch <= 1.0));
        assert!(rows.iter().any(|r| r.grad_norm.is_some()));
        let csv = std::fs::read_to_string(tmp.path().join("selection.csv")).unwrap();
        assert_eq!(csv.lines().count(), 1 + 3, "{csv}");
        let record: serde_json::Value =
            serde_json::from_slice(&std::fs::read(tmp.path().join("train.json")).unwrap()).unwrap();
        let best = record["result"]["best_mission"].as_u64().unwrap();
        assert_eq!(record["result"]["model"], "best");
        assert_eq!(record["result"]["selections"].as_array().unwrap().len(), 3);
        let read = |p: &str| std::fs::read(tmp.path().join(p)).unwrap();
        assert_eq!(read("model.bpk"), read("best/model.bpk"));
        assert!(tmp.path().join("last/model.bpk").is_file());
        let (dir, which) = model_source(tmp.path(), None).unwrap();
        assert_eq!(dir, tmp.path());
        assert!(
            which.contains(&format!("best model (selected after {best} missions)")),
            "{which}"
        );
        let (dir, which) = model_source(tmp.path(), Some(Pick::Last)).unwrap();
        assert_eq!(dir, tmp.path().join("last"));
        assert!(which.starts_with("the last model"), "{which}");
        // `evaluate --pick best|last` loads them, verified by the run's manifest: a byte
        // changed in last/ is refused, best/ still loads.
        for p in [Pick::Best, Pick::Last] {
            let (dir, _) = model_source(tmp.path(), Some(p)).unwrap();
            crate::policies::BdqPolicy::load(&dir).unwrap();
        }
        let bpk = tmp.path().join("last/model.bpk");
        let mut bytes = std::fs::read(&bpk).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 1;
        std::fs::write(&bpk, bytes).unwrap();
        let e = crate::policies::BdqPolicy::load_net(&tmp.path().join("last")).unwrap_err();
        assert!(format!("{e:#}").contains("last/model.bpk"), "{e:#}");
        crate::policies::BdqPolicy::load(&tmp.path().join("best")).unwrap();
        // The plan reads back from the train.json with its result.
        let plan_back: TrainPlan = serde_json::from_value(record).unwrap();
        assert_eq!(plan_back.selection, plan.selection);
    }

    /// A run with demonstrations: they are recorded and kept with every checkpoint, the
    /// pre-trained model is selected at mission 0 (the curve's first point), and
    /// `train.json` names the demonstrator. The pre-trained greedy policy plays the
    /// demonstrator's action on the missions it was shown.
    #[test]
    fn train_with_demonstrations_starts_the_curve_at_the_pretrained_model() {
        use crate::demos::{DemoPolicy, Demonstrator};
        let tmp = tempfile::tempdir().unwrap();
        let mut plan = TrainPlan::bdq(Settings::paper(TaskSet::Set1).validate().unwrap(), 2, 4);
        plan.bdq.trunk = vec![32];
        plan.bdq.value_hidden = 16;
        plan.bdq.branch_hidden = 16;
        plan.bdq.learning_starts = 64;
        plan.bdq.demo = crate::rl::bdq::DemoConfig {
            margin_weight: 1.0,
            margin: 0.8,
            pretrain_steps: 300,
            batch_share: 0.25,
        };
        let levels = [2, 1, 2, 1, 2, 1, 2];
        plan.demonstrator = Some(Demonstrator {
            policy: DemoPolicy::Static(levels),
            missions: 2,
        });
        plan.checkpoint_every = 1;
        plan.selection = Selection {
            every: 1,
            missions: 2,
            model: Pick::Best,
            ties: Ties::Shorter,
        };
        train(&plan, tmp.path(), false).unwrap();
        let csv = std::fs::read_to_string(tmp.path().join("selection.csv")).unwrap();
        assert!(csv.lines().nth(1).unwrap().starts_with("0,"), "{csv}");
        assert_eq!(csv.lines().count(), 1 + 3, "{csv}");
        let ckpt = checkpoints_dir(tmp.path()).join("000002");
        assert!(ckpt.join("learner.demos").is_file());
        let record: serde_json::Value =
            serde_json::from_slice(&std::fs::read(tmp.path().join("train.json")).unwrap()).unwrap();
        assert_eq!(record["demonstrator"]["missions"], 2);
        assert_eq!(record["demonstrator"]["policy"]["static"][0], 2);
        // The pre-trained model imitates: its greedy action in the first demonstration
        // mission's first state is the demonstrator's.
        let mut learner = new_learner(&plan, &MissionEnv::new(plan.settings, plan.reward)).unwrap();
        let mut env = MissionEnv::new(plan.settings, plan.reward);
        let mut state = Vec::new();
        let seed = derive_seed(derive_seed(plan.seed, crate::demos::DEMO_SEED_LABEL), 0);
        env.reset(seed, &mut state);
        let mut a = [0usize; 7];
        learner.act_greedy(&state, &mut a);
        assert_eq!(a.map(|x| x as u8), levels);
    }
}
