//! `robocluster`: the command-line front end. Logs go through `RUST_LOG` (default `warn`).
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use robocluster_shared::faults::Faults;
use robocluster_shared::settings::{Settings, TaskSet, ValidSettings};
use robocluster_trainer::eval;
use robocluster_trainer::learner_file::LearnerFile;
use robocluster_trainer::method::{Decider, Method, Source};
use robocluster_trainer::protocol::Protocol;
use robocluster_trainer::train::{self, LearnerKind, Pick, TrainPlan};
use robocluster_trainer::{fault_spec, settings_io, static_search};

/// Learned task distribution for a robotic cluster of USVs (Gautier et al., T-ASE 2022).
#[derive(Parser, Debug)]
#[command(name = "robocluster", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run N missions of a method and summarise them (failure rate, iterations, tasks, load,
    /// batteries).
    Evaluate(EvaluateArgs),
    /// Train a learned auctioneer on missions and save it.
    Train(TrainArgs),
    /// Find the best single fixed action by coordinate descent on training seeds.
    TuneStatic(TuneStaticArgs),
    /// The value of state dependence: the best static action against the best policy that
    /// switches between two actions on one state feature, same budget, training seeds;
    /// both then evaluated on evaluation seeds with 95 % intervals.
    StateValue(StateValueArgs),
    /// Quantize a trained BDQ to int8 (calibrated on real missions) and write the firmware's
    /// weight file (postcard, CRC-32).
    ExportWeights(ExportArgs),
    /// Print settings as TOML.
    Config(ConfigArgs),
    /// Failure rate and iterations against fleet size (issue 23): per task set and fleet
    /// size, tune the static rule, then evaluate Market, it, and optionally a BDQ trained on
    /// another size; writes scaling.json, scaling.csv and two figures into --out.
    Scaling(ScalingArgs),
    /// Learning curves of training runs: the greedy failure rate on each run's training-side
    /// selection missions (selection.csv), mean and min-max band over the runs of each
    /// learner, set and protocol; writes STEM.csv and STEM.{svg,png}.
    Curves(CurvesArgs),
    /// Reproduce the paper's experiments (section VI) and write a report (REPORT.md, figures,
    /// CSV) into a directory. Resumable: finished phases are reused.
    Reproduce(ReproduceArgs),
}

#[derive(Args, Debug)]
struct ExportArgs {
    /// The trained BDQ: the output directory of `train --method bdq`.
    #[arg(long)]
    model: PathBuf,
    /// The weight file to write.
    #[arg(long)]
    out: PathBuf,
    /// Missions whose states calibrate the activation ranges.
    #[arg(long, default_value_t = robocluster_trainer::export::DEFAULT_CALIBRATION_MISSIONS as u64, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    calibration_missions: u64,
    /// Width of the heads' hidden activations in the file.
    #[arg(long, value_enum, default_value_t = Heads::Int16)]
    heads: Heads,
}

/// The heads' activations `export-weights` writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Heads {
    /// int16 activations in the heads, int8 weights (TFLM's 16x8): the default scheme.
    Int16,
    /// int8 everywhere: the best all-int8 scheme (less faithful, docs/firmware.md).
    Int8,
}

#[derive(Args, Debug)]
struct TrainArgs {
    /// Which learner.
    #[arg(long, value_enum, required_unless_present = "resume")]
    method: Option<LearnerKind>,
    #[command(flatten)]
    mission: MissionArgs,
    /// The training protocol the plan starts from: `paper` (Table VII, 40 missions) or
    /// `robocluster` (our recipe, 200 missions; docs/results.md). A learner file's
    /// `protocol = "..."` chooses it too (the two must agree).
    #[arg(long, value_enum)]
    protocol: Option<Protocol>,
    /// Training missions [default: the protocol's: paper 40, robocluster 200].
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    missions: Option<u64>,
    /// Seed of the run (network, exploration, replay, missions).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory (log, checkpoints, model).
    #[arg(long, required_unless_present = "resume")]
    out: Option<PathBuf>,
    /// Checkpoint every this many missions.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    checkpoint_every: u64,
    /// A TOML file overriding the learner's settings: tables `[bdq]`, `[multi]` (with
    /// `[multi.agent]`), `[reward]`; see `train.json` of any run for every key.
    #[arg(long)]
    learner: Option<PathBuf>,
    /// Model selection and learning curve: evaluate the greedy policy every this many
    /// training missions (and after the last) on --select-missions missions of training-side
    /// seeds, keep the best (0: no selection, the last model only) [default: the
    /// protocol's: paper 5, robocluster 20].
    #[arg(long, value_parser = clap::value_parser!(u64).range(0..=1_000_000))]
    select_every: Option<u64>,
    /// Greedy missions per selection [default: the protocol's: paper 20, robocluster 300].
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    select_missions: Option<u64>,
    /// How selection breaks a tie in failures: `shorter` missions (then the earlier model)
    /// or always the `earlier` model [default: the protocol's: paper shorter, robocluster
    /// earlier].
    #[arg(long, value_enum)]
    select_ties: Option<train::Ties>,
    /// Which model `model.*` is: the best of the selections or the last (both are written,
    /// in `best/` and `last/`).
    #[arg(long, value_enum, default_value_t = Pick::Best)]
    pick: Pick,
    /// Continue the interrupted run in this directory from its newest good checkpoint, with
    /// the settings in its train.json (no other option may be given).
    #[arg(
        long,
        value_name = "DIR",
        conflicts_with_all = ["method", "protocol", "out", "missions", "seed", "checkpoint_every", "learner", "set", "battery", "config", "select_every", "select_missions", "select_ties", "pick", "force"]
    )]
    resume: Option<PathBuf>,
    /// Replace the training run already in `--out` (its files are removed first). Without
    /// it, a directory holding another run is refused.
    #[arg(long)]
    force: bool,
    /// Threads (default: all cores, or RAYON_NUM_THREADS): model selection's missions, the
    /// demonstrator search, and with two or more a second thread for the learner (BDQ's
    /// target-network pass, the multi-agent learners' sub-agents; docs/PERFORMANCE.md). 1
    /// keeps the run on one core. Results do not depend on it; allowed with --resume.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=1024))]
    threads: Option<u64>,
}

#[derive(Args, Debug)]
struct CurvesArgs {
    /// Output stem: STEM.csv, STEM.svg and STEM.png are written.
    #[arg(long)]
    out: PathBuf,
    /// Training run directories (each with train.json and selection.csv), each `DIR` (grouped
    /// by learner, set and protocol) or `LABEL=DIR` (grouped by the label).
    #[arg(required = true)]
    runs: Vec<String>,
}

/// Settings shared by every verb that runs missions.
#[derive(Args, Debug, Clone)]
struct MissionArgs {
    /// Task set of Table VIII (1, 2 or 3); overrides the settings file's.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=3))]
    set: Option<u8>,
    /// Initial battery per USV in Wh (Table VI: 325); overrides the settings file's.
    #[arg(long)]
    battery: Option<f64>,
    /// A TOML settings file (see `robocluster config --default`).
    #[arg(long)]
    config: Option<PathBuf>,
}

impl MissionArgs {
    /// The settings of `--config` (or the paper's), then `--set` and `--battery`, validated
    /// once they are all applied.
    fn settings(&self) -> Result<ValidSettings> {
        let mut s = match &self.config {
            Some(p) => settings_io::load(p)?.into_inner(),
            None => Settings::paper(TaskSet::Set1),
        };
        if let Some(n) = self.set {
            let file = s;
            s = Settings {
                task_set: TaskSet::from_number(n)?,
                ..file
            };
        }
        if let Some(b) = self.battery {
            s.battery_wh = b;
        }
        let s = s.validate()?;
        settings_io::check_host_limits(&s).context("--battery")?;
        Ok(s)
    }
}

#[derive(Args, Debug)]
struct EvaluateArgs {
    /// Which method decides the auctions.
    #[arg(long, value_enum)]
    method: Method,
    #[command(flatten)]
    mission: MissionArgs,
    /// Number of missions.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=10_000_000))]
    missions: u64,
    /// Seed of the run; mission i is seeded from (seed, i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write the per-mission rows: `.json` (with the summary) or `.csv`.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Worker threads (default: all cores). Results do not depend on it.
    #[arg(long)]
    threads: Option<usize>,
    /// The trained model: the output directory of `train` (for learned methods).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Which model of a training directory: the best of its selections or the last
    /// (default: its `model.*`, the one its plan chose).
    #[arg(long, value_enum)]
    pick: Option<Pick>,
    /// The fixed action of `--method static`: seven levels, e.g. `2,0,6,6,6,6,5`.
    #[arg(long)]
    action: Option<String>,
    /// Inject faults, e.g. `auctioneer,comms=0.1`: `auctioneer[=ITERATION]` (its USV fails,
    /// the backup takes over), `window=N`, `every=K`, `corrupt=P` (the backup's transfers),
    /// `comms=P` (each bid and offer lost with probability P), or `none`. See docs/model.md.
    #[arg(long, value_name = "SPEC", value_parser = fault_spec::parse)]
    faults: Option<Faults>,
}

#[derive(Args, Debug)]
struct TuneStaticArgs {
    #[command(flatten)]
    mission: MissionArgs,
    /// Missions per trial (on training seeds, never the evaluation seeds).
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    missions: u64,
    /// Seed of the search.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Coordinate-descent passes at most.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..=100))]
    passes: u64,
    /// Random restarts of the descent after the start from Market's action.
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=1000))]
    restarts: u64,
    /// Trials at most (0: no limit); the budget in missions is this times --missions.
    #[arg(long, default_value_t = 0)]
    max_trials: u64,
    /// Write every trial and the best action as JSON.
    #[arg(long)]
    out: Option<PathBuf>,
}

impl TuneStaticArgs {
    fn budget(&self) -> static_search::Budget {
        static_search::Budget {
            missions: self.missions as usize,
            passes: self.passes as usize,
            restarts: self.restarts as usize,
            max_trials: match self.max_trials {
                0 => usize::MAX,
                n => n as usize,
            },
        }
    }
}

#[derive(Args, Debug)]
struct StateValueArgs {
    /// The budget of each search (missions per trial, passes, restarts, trials).
    #[command(flatten)]
    search: TuneStaticArgs,
    /// Evaluation missions of each best policy (seeds `seed + i`, not the search's).
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    eval_missions: u64,
}

#[derive(Args, Debug)]
struct ScalingArgs {
    /// Fleet sizes, e.g. `--sizes 5,10,20,40,80,160,256` (at most the built capacity).
    #[arg(long, value_delimiter = ',', default_values_t = robocluster_trainer::scaling::DEFAULT_SIZES)]
    sizes: Vec<usize>,
    /// Task sets.
    #[arg(long, value_delimiter = ',', default_values_t = [1u8, 2, 3], value_parser = clap::value_parser!(u8).range(1..=3))]
    sets: Vec<u8>,
    /// Initial battery per USV in Wh.
    #[arg(long, default_value_t = 325.0)]
    battery: f64,
    /// Evaluation missions per set, size and method.
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    missions: u64,
    /// Seed of the evaluation (the static search derives its own seeds from it).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Missions per trial of the static rule's search (training seeds).
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    tune_missions: u64,
    /// Coordinate-descent passes of that search.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=100))]
    tune_passes: u64,
    /// A BDQ trained by `train --method bdq` (any fleet size), evaluated at every size too.
    #[arg(long)]
    bdq: Option<PathBuf>,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
struct ReproduceArgs {
    /// Fewer missions and seeds, the same code paths (about 5 minutes on 2 cores).
    #[arg(long)]
    quick: bool,
    /// Output directory.
    #[arg(long, default_value = "results")]
    out: PathBuf,
    /// Seed of the whole run.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Training missions per learner (the paper's protocol: 40).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    train_missions: Option<u64>,
    /// Training seeds per learner and set.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=100))]
    train_seeds: Option<u64>,
    /// Evaluation missions per method and set (the paper: 1000).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=10_000_000))]
    eval_missions: Option<u64>,
    /// Task sets to run, e.g. `--sets 1,3`.
    #[arg(long, value_delimiter = ',', value_parser = clap::value_parser!(u8).range(1..=3))]
    sets: Option<Vec<u8>>,
    /// A learner settings file applied to every training (see `train --learner`).
    #[arg(long)]
    learner: Option<PathBuf>,
    /// Training protocols every learner is trained under, e.g. `--protocols paper`
    /// [default: paper,robocluster]. The int8 exports and Fig. 11's BDQ are the paper
    /// protocol's.
    #[arg(long, value_delimiter = ',', value_enum)]
    protocols: Option<Vec<Protocol>>,
    /// Print the run's phases (name, stage, kind, the phases each needs, its key) as JSON
    /// lines, and run nothing.
    #[arg(long)]
    plan: bool,
    /// Compute only the phases that fall to worker K of N (`K/N`, 0 <= K < N), stage by
    /// stage, waiting for the other workers' records between stages. Without `--stage` it
    /// runs every stage; the report is then rendered by a plain `reproduce` on the directory,
    /// which computes nothing that is done. See docs/scale.md.
    #[arg(long, value_parser = robocluster_trainer::reproduce::Worker::parse)]
    worker: Option<robocluster_trainer::reproduce::Worker>,
    /// Only this stage (1: baselines, searches, trainings; 2: evaluations and exports; 3:
    /// firmware evaluations): one Slurm job array per stage.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=3))]
    stage: Option<u8>,
    /// How long a worker waits for a phase another worker computes, seconds.
    #[arg(long, default_value_t = 86_400, value_parser = clap::value_parser!(u64).range(1..))]
    wait: u64,
}

#[derive(Args, Debug)]
struct ConfigArgs {
    /// Print the built-in paper settings (Table VI and the documented choices).
    #[arg(long)]
    default: bool,
    /// Task set whose settings to print.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=3))]
    set: u8,
}

/// `evaluate`'s checks of its options against the settings (nothing runs before they pass);
/// sets up the thread pool. Returns the faults to inject.
fn evaluate_checks(args: &EvaluateArgs, settings: &Settings) -> Result<Faults> {
    let faults = args.faults.unwrap_or(Faults::NONE);
    faults.validate(settings).context("--faults")?;
    anyhow::ensure!(
        !(faults.any() && args.method == Method::Local),
        "--faults does not apply to --method local (no auction, no communication)"
    );
    if let Some(out) = &args.out {
        let ext = out.extension().and_then(|e| e.to_str()).unwrap_or("");
        anyhow::ensure!(
            ext.eq_ignore_ascii_case("json") || ext.eq_ignore_ascii_case("csv"),
            "--out {}: the file name must end in .json or .csv",
            out.display()
        );
    }
    if let Some(t) = args.threads {
        global_threads(t)?;
    }
    check_method_options(args)?;
    Ok(faults)
}

/// The decider `evaluate` runs (the method, its model or action) and, for a learned method,
/// which model of the training directory it is.
fn evaluate_decider(args: &EvaluateArgs) -> Result<(Decider, Option<String>)> {
    let action = match (args.method, args.action.as_deref()) {
        (Method::Static, Some(text)) => Some(static_search::parse_action(text)?),
        _ => None,
    };
    let learned = args.method.learner().is_some();
    anyhow::ensure!(
        args.pick.is_none() || learned,
        "--pick applies to learned methods (bdq, ma-t, ma-s), not --method {}",
        args.method.name()
    );
    let (model, which) = match (&args.model, learned) {
        (Some(dir), true) => {
            let (path, which) = train::model_source(dir, args.pick)?;
            (Some(path), Some(which))
        }
        (m, _) => (m.clone(), None),
    };
    let decider = args.method.build(Source {
        model: model.as_deref(),
        action,
    })?;
    Ok((decider, which))
}

fn evaluate(args: &EvaluateArgs) -> Result<()> {
    let settings = args.mission.settings()?;
    let faults = evaluate_checks(args, &settings)?;
    let (decider, which) = evaluate_decider(args)?;
    let runner = decider.runner(faults.auctioneer.is_some())?;
    let name = args.method.name();
    let pb = eval::progress_bar(args.missions, name);
    let t0 = std::time::Instant::now();
    let rows = eval::run_missions_with_faults(
        &settings,
        &runner,
        &faults,
        args.missions as usize,
        args.seed,
        Some(&pb),
    )?;
    pb.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    let mut summary = eval::summarize(&rows);
    if let Some(f) = summary.faults.as_mut() {
        f.spec = fault_spec::describe(&faults);
    }
    // Results reach the disk before anything is printed (a closed pipe cannot lose them).
    if let Some(out) = &args.out {
        eval::write_results(out, &summary, &rows)?;
    }
    let mut text = eval::format_summary(
        &format!(
            "{name}, set {}, {} Wh, seed {}",
            settings.task_set.number(),
            settings.battery_wh,
            args.seed
        ),
        &summary,
    );
    text += &format!(
        "  speed             {:.0} missions/s ({:.2} s)\n",
        rows.len() as f64 / secs,
        secs
    );
    if let Some(which) = &which {
        text += &format!("  model             {which}\n");
    }
    if let Some(out) = &args.out {
        text += &format!("  wrote             {}\n", out.display());
    }
    say(&text)
}

/// Options a method does not use are errors, not silently ignored: `--action` is for
/// `static` only, `--model` for the learned methods and `firmware`.
fn check_method_options(args: &EvaluateArgs) -> Result<()> {
    let m = args.method;
    anyhow::ensure!(
        args.action.is_none() || m == Method::Static,
        "--action is for --method static only; --method {m} does not use it"
    );
    anyhow::ensure!(
        args.model.is_none() || m.learner().is_some() || m == Method::Firmware,
        "--model is for the learned methods (bdq, ma-t, ma-s) and firmware; --method {m} does not use it"
    );
    Ok(())
}

/// Print to stdout; a closed pipe (`robocluster ... | head`) ends the output quietly.
fn say(text: &str) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|_| out.flush()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => Ok(r?),
    }
}

/// The protocol of a `train` run: `--protocol`, else the learner file's `protocol` key, else
/// `paper`; the two given and different is an error naming both.
fn train_protocol(args: &TrainArgs, learner: Option<&LearnerFile>) -> Result<Protocol> {
    let in_file = match learner {
        Some(file) => file.protocol()?,
        None => None,
    };
    match (args.protocol, in_file) {
        (Some(a), Some(b)) if a != b => anyhow::bail!(
            "--protocol {} disagrees with `protocol = \"{}\"` in the learner file {}",
            a.name(),
            b.name(),
            learner.map_or(String::new(), |f| f.path().display().to_string())
        ),
        (a, b) => Ok(a.or(b).unwrap_or_default()),
    }
}

/// `--threads T` of a verb: rayon's global pool with `T` threads (at least 1).
fn global_threads(t: usize) -> Result<()> {
    anyhow::ensure!(t >= 1, "--threads must be at least 1");
    rayon::ThreadPoolBuilder::new()
        .num_threads(t)
        .build_global()
        .context("thread pool")
}

fn train_cmd(args: &TrainArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    if let Some(t) = args.threads {
        global_threads(t as usize)?;
    }
    let (plan, rows, out) = match (&args.resume, args.method, &args.out) {
        (Some(dir), _, _) => {
            let (plan, rows) = train::resume(dir, true)?;
            (plan, rows, dir.clone())
        }
        (None, Some(method), Some(out)) => {
            let settings = args.mission.settings()?;
            let learner = args.learner.as_deref().map(LearnerFile::read).transpose()?;
            let protocol = train_protocol(args, learner.as_ref())?;
            let mut plan = TrainPlan::with_protocol(method, settings, protocol, args.seed);
            if let Some(m) = args.missions {
                plan.set_missions(m as usize);
            }
            plan.checkpoint_every = args.checkpoint_every as usize;
            let defaults = protocol.selection();
            plan.selection = train::Selection {
                every: args.select_every.map_or(defaults.every, |n| n as usize),
                missions: args
                    .select_missions
                    .map_or(defaults.missions, |n| n as usize),
                model: args.pick,
                ties: args.select_ties.unwrap_or(defaults.ties),
            };
            if let Some(file) = &learner {
                file.apply_to(&mut plan)?;
            }
            let rows = train::train_with(&plan, out, true, args.force)?;
            (plan, rows, out.clone())
        }
        // clap requires --method and --out unless --resume is given.
        _ => anyhow::bail!("train: give --method and --out, or --resume DIR"),
    };
    let ok = rows.iter().filter(|r| r.success).count();
    say(&format!(
        "trained {} on set {} for {} missions (seed {}) in {:.1} s: {} succeeded during training; model in {}/model* ({})\n",
        plan.method.name(),
        plan.settings.task_set.number(),
        rows.len(),
        plan.seed,
        t0.elapsed().as_secs_f64(),
        ok,
        out.display(),
        match plan.selection.every {
            0 => "the last model; also in last/".to_string(),
            _ => format!(
                "the {} of the selections; best/ and last/ beside it, selection.csv",
                plan.selection.model.name()
            ),
        }
    ))?;
    // The learning curve: the greedy failure rate on the training-side selection missions.
    let curve = out.join("selection.csv");
    if plan.selection.every > 0 {
        let text = std::fs::read_to_string(&curve)
            .with_context(|| format!("cannot read {}", curve.display()))?;
        say(&format!(
            "learning curve ({} greedy training-side missions every {} training missions):\n{text}",
            plan.selection.missions, plan.selection.every
        ))?;
    }
    Ok(())
}

fn export_cmd(args: &ExportArgs) -> Result<()> {
    use robocluster_trainer::export;
    let settings = export::training_settings(&args.model)?;
    let scheme = match args.heads {
        Heads::Int16 => export::Scheme::default(),
        Heads::Int8 => export::Scheme::INT8,
    };
    let report = export::export_weights_with(
        &args.model,
        &args.out,
        args.calibration_missions as usize,
        export::DEFAULT_CALIBRATION_SEED,
        &settings,
        &scheme,
    )?;
    say(&report.text())
}

fn tune_static(args: &TuneStaticArgs) -> Result<()> {
    let settings = args.mission.settings()?;
    check_json_out(args.out.as_deref())?;
    let pb = eval::progress_bar(0, "tune static");
    let budget = args.budget();
    let r = static_search::search_with_budget(&settings, args.seed, &budget, |t| {
        pb.inc(1);
        pb.set_message(format!("{:?}: {:.1} %", t.levels, 100.0 * t.failure_rate));
    })?;
    pb.finish_and_clear();
    if let Some(out) = &args.out {
        robocluster_trainer::fsutil::write_atomic(out, &serde_json::to_vec_pretty(&r)?)?;
    }
    let b = &r.best;
    say(&format!(
        "best static action on set {} ({} missions per trial, {} trials = {} missions, {} passes, {} restarts): {}\n  failure rate {:.1} %, mean iterations {:.1} (search seeds; evaluate it with --method static --action ...)\n",
        settings.task_set.number(),
        args.missions,
        r.trials.len(),
        r.trials.len() * budget.missions,
        r.passes,
        budget.restarts,
        b.levels.iter().map(|l| l.to_string()).collect::<Vec<_>>().join(","),
        100.0 * b.failure_rate,
        b.mean_iterations
    ))
}

fn scaling_cmd(args: &ScalingArgs) -> Result<()> {
    use robocluster_trainer::scaling;
    let t0 = std::time::Instant::now();
    let plan = scaling::ScalingPlan {
        sizes: args.sizes.clone(),
        sets: args.sets.clone(),
        battery_wh: args.battery,
        missions: args.missions as usize,
        seed: args.seed,
        tune: robocluster_trainer::static_search::Budget {
            missions: args.tune_missions as usize,
            passes: args.tune_passes as usize,
            restarts: 0,
            max_trials: usize::MAX,
        },
        bdq: args.bdq.clone(),
    };
    scaling::check(&plan)?;
    let total = plan.sizes.len() * plan.sets.len() * (2 + usize::from(plan.bdq.is_some()));
    let pb = eval::progress_bar(total as u64, "scaling");
    let points = scaling::run(&plan, |p| {
        pb.inc(1);
        let [rate, lo, hi] = eval::percent_with_ci(p.failure_rate, p.failure_rate_ci95);
        let line = format!(
            "set {} {:>4} USVs {:<7} failure {rate:5.1} % ({lo:5.1}-{hi:5.1}), mean iterations {:6.1}, action {:?}",
            p.set,
            p.usvs,
            p.method,
            p.mean_iterations,
            p.action
        );
        pb.suspend(|| eprintln!("{line}"));
    })?;
    pb.finish_and_clear();
    let files = scaling::write(&args.out, &plan, &points)?;
    for f in files {
        say(&format!("wrote {}\n", f.display()))?;
    }
    say(&format!(
        "scaling done in {:.0} s\n",
        t0.elapsed().as_secs_f64()
    ))
}

fn check_json_out(out: Option<&std::path::Path>) -> Result<()> {
    if let Some(out) = out {
        anyhow::ensure!(
            out.extension().is_some_and(|e| e == "json"),
            "--out {}: the file name must end in .json",
            out.display()
        );
    }
    Ok(())
}

fn state_value_cmd(args: &StateValueArgs) -> Result<()> {
    use robocluster_trainer::switch_search;
    let a = &args.search;
    let settings = a.mission.settings()?;
    check_json_out(a.out.as_deref())?;
    let pb = eval::progress_bar(0, "state value");
    let r = switch_search::state_value(
        &settings,
        &a.budget(),
        a.seed,
        args.eval_missions as usize,
        |which, f| {
            pb.inc(1);
            pb.set_message(format!("{which}: {:.1} %", 100.0 * f));
        },
    )?;
    pb.finish_and_clear();
    if let Some(out) = &a.out {
        robocluster_trainer::fsutil::write_atomic(out, &serde_json::to_vec_pretty(&r)?)?;
    }
    say(&switch_search::render(&r))
}

fn reproduce_cmd(args: &ReproduceArgs) -> Result<()> {
    use robocluster_trainer::reproduce::{self, ReproducePlan};
    let mut plan = if args.quick {
        ReproducePlan::quick(args.seed)
    } else {
        ReproducePlan::full(args.seed)
    };
    if let Some(n) = args.train_missions {
        plan.train_missions = n as usize;
    }
    if let Some(n) = args.train_seeds {
        plan.train_seeds = n as usize;
    }
    if let Some(n) = args.eval_missions {
        plan.eval_missions = n as usize;
        plan.sweep_missions = n as usize;
    }
    if let Some(s) = &args.sets {
        plan.sets = s.clone();
    }
    if let Some(f) = &args.learner {
        anyhow::ensure!(f.exists(), "--learner {}: no such file", f.display());
        plan.learner_file = Some(f.clone());
    }
    if let Some(ps) = &args.protocols {
        // Report order, each once.
        plan.protocols = Protocol::ALL
            .into_iter()
            .filter(|p| ps.contains(p))
            .collect();
    }
    if args.plan {
        let mut text = String::new();
        for line in reproduce::plan_lines(&plan, &args.out)? {
            text.push_str(&serde_json::to_string(&line)?);
            text.push('\n');
        }
        return say(&text);
    }
    let inv = reproduce::Invocation {
        worker: args.worker.unwrap_or(reproduce::Worker::ALL),
        stage: args.stage,
        wait: std::time::Duration::from_secs(args.wait),
        show: true,
    };
    let done = reproduce::run(&plan, &args.out, inv)?;
    let t = &done.timing;
    let what = match &done.reproduction {
        Some(_) => format!("report: {}", args.out.join("REPORT.md").display()),
        None => format!(
            "worker {}/{}{}: phases recorded in {}",
            inv.worker.index,
            inv.worker.count,
            inv.stage
                .map(|s| format!(", stage {s}"))
                .unwrap_or_default(),
            args.out.join("phases").display()
        ),
    };
    say(&format!(
        "reproduce: {:.0} s, {} phases run, {} reused (their recorded times: {:.0} s, trainings {:.0} s); {what}\n",
        t.seconds,
        t.phases_run,
        t.phases_reused,
        t.total_phase_seconds(),
        t.training_seconds(&plan)
    ))
}

fn run() -> Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let cli = Cli::parse();
    match cli.command {
        Command::Evaluate(a) => evaluate(&a),
        Command::Train(a) => train_cmd(&a),
        Command::TuneStatic(a) => tune_static(&a),
        Command::StateValue(a) => state_value_cmd(&a),
        Command::ExportWeights(a) => export_cmd(&a),
        Command::Config(a) => {
            anyhow::ensure!(
                a.default,
                "config: say --default to print the built-in settings"
            );
            let set = TaskSet::from_number(a.set)?;
            say(&settings_io::to_toml(&Settings::paper(set))?)
        }
        Command::Reproduce(a) => reproduce_cmd(&a),
        Command::Scaling(a) => scaling_cmd(&a),
        Command::Curves(a) => {
            let files = robocluster_trainer::curves::write(&a.out, &a.runs)?;
            let names: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
            say(&format!("wrote {}\n", names.join(", ")))
        }
    }
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(1)
        }
    }
}
