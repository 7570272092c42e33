//! Evaluation: run N missions of a method, in parallel over cores, and summarise them in the
//! schema every method shares (`{"summary": {...}, "missions": [...]}` or one CSV row per
//! mission).
//!
//! Mission `i` of a run seeded `S` is seeded `derive_seed(S, i)`, and each mission is computed
//! on its own, so the results are identical whatever the number of threads.
//! [`closed_loop`] compares the float BDQ and its int8 export on the same missions.

#[cfg(feature = "learn")]
pub mod closed_loop;

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use robocluster_shared::action::Action;
use robocluster_shared::auction::Book;
use robocluster_shared::faults::{FaultCounts, Faults, Takeover};
use robocluster_shared::mission::{
    run_local_mission, run_mission, run_mission_with_faults, Metrics, Mission, Mode, NoBackup,
    Policy,
};
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::ValidSettings;
use robocluster_shared::task::TaskType;
use serde::{Deserialize, Serialize};

use crate::failover::Failover;
use crate::fsutil::write_atomic_with;

/// A mission's fault columns (present only in runs with `--faults`; docs/results.md): the
/// failover's, then the simulator's counts as they are, one column each.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FaultRow {
    /// How the auctioneer failed and the backup took over.
    #[serde(flatten)]
    pub failover: FailoverColumns,
    /// What the faults cost the mission.
    #[serde(flatten)]
    pub counts: FaultCounts,
}

/// The failover's columns of a [`FaultRow`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FailoverColumns {
    /// Iteration at whose end the auctioneer's USV failed (empty: no failure before the end).
    pub auctioneer_failed_at: Option<u32>,
    /// How the backup took over: `none`, `copy` (its last good copy) or `market` (no good
    /// copy: the static Market auction).
    pub takeover: String,
    /// Sequence number of the copy the backup took over with.
    pub takeover_seq: Option<u32>,
}

impl FaultRow {
    /// The fault columns of metrics `m`.
    pub fn of(m: &Metrics) -> Self {
        let (takeover, takeover_seq) = match m.takeover {
            None => ("none", None),
            Some(Takeover::Copy(s)) => ("copy", Some(s)),
            Some(Takeover::Market) => ("market", None),
        };
        FaultRow {
            failover: FailoverColumns {
                auctioneer_failed_at: m.auctioneer_failed_at,
                takeover: takeover.to_string(),
                takeover_seq,
            },
            counts: m.faults,
        }
    }
}

/// One mission's results (one CSV row).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MissionRow {
    /// Index of the mission in the run.
    pub mission: usize,
    /// The mission's own seed.
    pub seed: u64,
    /// Whether R reached 1 before any battery emptied.
    pub success: bool,
    /// `success`, `battery_empty` or `timeout`.
    pub outcome: String,
    /// Iterations run.
    pub iterations: u32,
    /// Auctions held.
    pub auctions: u32,
    /// Exploration tasks completed.
    pub exploration: u32,
    /// Search tasks completed.
    pub search: u32,
    /// Rescue tasks completed.
    pub rescue: u32,
    /// Path-planning tasks completed.
    pub path_planning: u32,
    /// Merging tasks completed.
    pub merging: u32,
    /// Tasks cancelled for want of workers.
    pub cancelled: u32,
    /// Tasks disqualified by the action.
    pub disqualified: u32,
    /// Mean CPU load of the fleet.
    pub mean_cpu_load: f64,
    /// Mean memory load of the fleet.
    pub mean_memory_load: f64,
    /// Lowest final battery, Wh.
    pub final_battery_min_wh: f64,
    /// Mean final battery, Wh.
    pub final_battery_mean_wh: f64,
    /// Highest final battery, Wh.
    pub final_battery_max_wh: f64,
    /// Energy drawn by the fleet, Wh.
    pub energy_wh: f64,
    /// The fault columns, in runs with `--faults` only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub faults: Option<FaultRow>,
}

impl MissionRow {
    /// The row for mission `mission` seeded `seed` with metrics `m`.
    pub fn new(mission: usize, seed: u64, m: &Metrics) -> Self {
        let t = |k: TaskType| m.tasks_executed[k as usize];
        MissionRow {
            mission,
            seed,
            success: m.success(),
            outcome: m.outcome.map_or("running", |o| o.name()).to_string(),
            iterations: m.iterations,
            auctions: m.auctions,
            exploration: t(TaskType::Exploration),
            search: t(TaskType::Search),
            rescue: t(TaskType::Rescue),
            path_planning: t(TaskType::PathPlanning),
            merging: t(TaskType::Merging),
            cancelled: m.tasks_cancelled,
            disqualified: m.tasks_disqualified,
            mean_cpu_load: m.mean_cpu_load(),
            mean_memory_load: m.mean_mem_load(),
            final_battery_min_wh: m.final_battery_wh[0],
            final_battery_mean_wh: m.final_battery_wh[1],
            final_battery_max_wh: m.final_battery_wh[2],
            energy_wh: m.energy_used_wh,
            faults: None,
        }
    }

    /// The row of a mission run with faults: [`MissionRow::new`] and the fault columns.
    pub fn with_faults(mission: usize, seed: u64, m: &Metrics) -> Self {
        MissionRow {
            faults: Some(FaultRow::of(m)),
            ..MissionRow::new(mission, seed, m)
        }
    }

    fn tasks(&self) -> [u32; 5] {
        [
            self.exploration,
            self.search,
            self.rescue,
            self.path_planning,
            self.merging,
        ]
    }
}

/// Lowest, mean and highest of a quantity.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct MinMeanMax {
    /// Lowest.
    pub min: f64,
    /// Mean.
    pub mean: f64,
    /// Highest.
    pub max: f64,
}

impl MinMeanMax {
    fn of(xs: impl Iterator<Item = f64>) -> Self {
        let (mut lo, mut hi, mut sum, mut n) = (f64::INFINITY, f64::NEG_INFINITY, 0.0, 0usize);
        for x in xs {
            lo = lo.min(x);
            hi = hi.max(x);
            sum += x;
            n += 1;
        }
        if n == 0 {
            MinMeanMax::default()
        } else {
            MinMeanMax {
                min: lo,
                mean: sum / n as f64,
                max: hi,
            }
        }
    }
}

/// Tasks completed per type, averaged over missions (Table IX).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct TasksPerType {
    /// Exploration.
    pub exploration: f64,
    /// Search.
    pub search: f64,
    /// Rescue.
    pub rescue: f64,
    /// Path planning.
    pub path_planning: f64,
    /// Merging.
    pub merging: f64,
}

impl TasksPerType {
    /// As an array in [`TaskType::ALL`] order.
    pub fn as_array(&self) -> [f64; 5] {
        [
            self.exploration,
            self.search,
            self.rescue,
            self.path_planning,
            self.merging,
        ]
    }
}

/// The summary of a run, the same for every method.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Missions run.
    pub missions: usize,
    /// Missions that did not succeed.
    pub failures: usize,
    /// Of which: a battery emptied.
    pub battery_failures: usize,
    /// Of which: the iteration cap was reached.
    pub timeouts: usize,
    /// failures / missions.
    pub failure_rate: f64,
    /// 95 % Wilson interval of the failure rate: [low, high].
    pub failure_rate_ci95: [f64; 2],
    /// Mean iterations over successful missions (all missions when none succeeded).
    pub mean_iterations: f64,
    /// Iterations to complete, over successful missions (Fig. 9).
    pub iterations: MinMeanMax,
    /// Tasks completed per type, averaged over successful missions (all when none did).
    pub tasks_per_type: TasksPerType,
    /// Whether `tasks_per_type`, `iterations` and `final_battery_wh` are over successful
    /// missions (`"successful"`) or all of them (`"all"`, when none succeeded).
    pub averaged_over: String,
    /// Mean CPU load of the fleet over all missions (Fig. 12).
    pub mean_cpu_load: f64,
    /// Mean memory load of the fleet over all missions (Fig. 12).
    pub mean_memory_load: f64,
    /// Final battery per USV, Wh, after successful missions (Fig. 13): the lowest USV's
    /// minimum, the fleet mean's mean, the highest USV's maximum.
    pub final_battery_wh: MinMeanMax,
    /// Tasks cancelled per mission.
    pub mean_cancelled: f64,
    /// Tasks disqualified per mission.
    pub mean_disqualified: f64,
    /// What the faults did, in runs with `--faults` only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub faults: Option<FaultSummary>,
}

/// What the faults of a run did (runs with `--faults` only).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct FaultSummary {
    /// The `--faults` specification, every key spelled out.
    pub spec: String,
    /// Missions in which the auctioneer's USV failed before the mission ended.
    pub failovers: usize,
    /// Of which the backup took over with a good copy of the weight file.
    pub takeovers_from_copy: usize,
    /// Of which the backup held no good copy and ran the static Market auction.
    pub takeovers_to_market: usize,
    /// Failure rate of the missions with a failover (0 when none).
    pub failure_rate_with_failover: f64,
    /// Auctions decided by the backup, per mission.
    pub mean_backup_auctions: f64,
    /// Running tasks lost with the failed USV, per mission.
    pub mean_tasks_lost: f64,
    /// Worker jobs lost with the failed USV, per mission.
    pub mean_worker_jobs_lost: f64,
    /// Capacity bids lost, per mission.
    pub mean_bids_lost: f64,
    /// Worker-job offers lost, per mission.
    pub mean_offers_lost: f64,
    /// Transfers of the weight file, over the run.
    pub transfers: u64,
    /// Transfers the backup rejected, over the run.
    pub transfers_rejected: u64,
}

fn summarize_faults(rows: &[MissionRow]) -> Option<FaultSummary> {
    let f: Vec<(&MissionRow, &FaultRow)> = rows
        .iter()
        .filter_map(|r| r.faults.as_ref().map(|f| (r, f)))
        .collect();
    if f.is_empty() {
        return None;
    }
    let n = f.len() as f64;
    let mean =
        |g: fn(&FaultCounts) -> u32| f.iter().map(|(_, x)| g(&x.counts) as f64).sum::<f64>() / n;
    let takeover = |x: &FaultRow, how: &str| x.failover.takeover == how;
    let over: Vec<&(&MissionRow, &FaultRow)> =
        f.iter().filter(|(_, x)| !takeover(x, "none")).collect();
    Some(FaultSummary {
        spec: String::new(),
        failovers: over.len(),
        takeovers_from_copy: over.iter().filter(|(_, x)| takeover(x, "copy")).count(),
        takeovers_to_market: over.iter().filter(|(_, x)| takeover(x, "market")).count(),
        failure_rate_with_failover: if over.is_empty() {
            0.0
        } else {
            over.iter().filter(|(r, _)| !r.success).count() as f64 / over.len() as f64
        },
        mean_backup_auctions: mean(|x| x.backup_auctions),
        mean_tasks_lost: mean(|x| x.tasks_lost),
        mean_worker_jobs_lost: mean(|x| x.worker_jobs_lost),
        mean_bids_lost: mean(|x| x.bids_lost),
        mean_offers_lost: mean(|x| x.offers_lost),
        transfers: f.iter().map(|(_, x)| x.counts.transfers as u64).sum(),
        transfers_rejected: f
            .iter()
            .map(|(_, x)| x.counts.transfers_rejected as u64)
            .sum(),
    })
}

/// A failure rate and its 95 % interval `[low, high]` in percent, as every report prints
/// them: `[rate, low, high]`.
pub fn percent_with_ci(rate: f64, ci95: [f64; 2]) -> [f64; 3] {
    [100.0 * rate, 100.0 * ci95[0], 100.0 * ci95[1]]
}

/// 95 % Wilson score interval for `k` successes in `n` trials.
pub fn wilson95(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let z = 1.959_963_984_540_054;
    let nf = n as f64;
    let p = k as f64 / nf;
    let denom = 1.0 + z * z / nf;
    let centre = (p + z * z / (2.0 * nf)) / denom;
    let half = z * (p * (1.0 - p) / nf + z * z / (4.0 * nf * nf)).sqrt() / denom;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// Summarise mission rows.
pub fn summarize(rows: &[MissionRow]) -> Summary {
    let n = rows.len();
    let failures = rows.iter().filter(|r| !r.success).count();
    let ok: Vec<&MissionRow> = rows.iter().filter(|r| r.success).collect();
    let (over, sel): (&str, Vec<&MissionRow>) = if ok.is_empty() {
        ("all", rows.iter().collect())
    } else {
        ("successful", ok)
    };
    let m = sel.len().max(1) as f64;
    let mut tasks = [0.0; 5];
    for r in &sel {
        for (t, x) in tasks.iter_mut().zip(r.tasks()) {
            *t += x as f64 / m;
        }
    }
    let iterations = MinMeanMax::of(sel.iter().map(|r| r.iterations as f64));
    let nf = n.max(1) as f64;
    Summary {
        missions: n,
        failures,
        battery_failures: rows.iter().filter(|r| r.outcome == "battery_empty").count(),
        timeouts: rows.iter().filter(|r| r.outcome == "timeout").count(),
        failure_rate: failures as f64 / nf,
        failure_rate_ci95: wilson95(failures, n),
        mean_iterations: iterations.mean,
        iterations,
        tasks_per_type: TasksPerType {
            exploration: tasks[0],
            search: tasks[1],
            rescue: tasks[2],
            path_planning: tasks[3],
            merging: tasks[4],
        },
        averaged_over: over.to_string(),
        mean_cpu_load: rows.iter().map(|r| r.mean_cpu_load).sum::<f64>() / nf,
        mean_memory_load: rows.iter().map(|r| r.mean_memory_load).sum::<f64>() / nf,
        final_battery_wh: MinMeanMax {
            min: MinMeanMax::of(sel.iter().map(|r| r.final_battery_min_wh)).min,
            mean: MinMeanMax::of(sel.iter().map(|r| r.final_battery_mean_wh)).mean,
            max: MinMeanMax::of(sel.iter().map(|r| r.final_battery_max_wh)).max,
        },
        mean_cancelled: rows.iter().map(|r| r.cancelled as f64).sum::<f64>() / nf,
        mean_disqualified: rows.iter().map(|r| r.disqualified as f64).sum::<f64>() / nf,
        faults: summarize_faults(rows),
    }
}

/// Missions a greedy evaluation steps in lockstep, their auctions decided by one batched
/// forward pass per round ([`run_missions_lockstep`] here, model selection in
/// `train`). Each mission's decisions are those it would get alone; 64 states per pass cost
/// about a sixth of 64 passes at batch 1 for the reference network (docs/PERFORMANCE.md,
/// "Lockstep missions").
pub const LOCKSTEP_MISSIONS: usize = 64;

/// What decides the missions of a run.
pub enum Runner<'a> {
    /// The Local method (no auction).
    Local,
    /// A policy deciding every auction; the closure makes one per worker thread. Policies
    /// must decide from the book alone (no state carried between auctions or missions): a
    /// policy that [batches](Policy::batches) steps [`LOCKSTEP_MISSIONS`] missions at a time
    /// in lockstep ([`run_missions_lockstep`]), so its decisions interleave, and results do
    /// not depend on how missions are spread over threads.
    Policy(&'a (dyn Fn() -> Box<dyn Policy + Send> + Sync)),
    /// A policy with a weight file and a backup (the auctioneer's failure needs one); the
    /// closure makes a fresh auctioneer and backup for every mission.
    Replicated(&'a (dyn Fn() -> Failover + Sync)),
}

/// A progress bar for `len` items, with a message and a time estimate; hidden when stderr
/// is not a terminal.
pub fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(
            "{prefix:>12} [{bar:40}] {pos}/{len} {msg} ({elapsed}, eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    pb.set_prefix(what.to_string());
    pb
}

/// Run `missions` missions seeded from `seed` and return their rows in mission order.
pub fn run_missions(
    settings: &ValidSettings,
    runner: &Runner<'_>,
    missions: usize,
    seed: u64,
    pb: Option<&ProgressBar>,
) -> Result<Vec<MissionRow>> {
    run_missions_with_faults(settings, runner, &Faults::NONE, missions, seed, pb)
}

/// [`run_missions`] with `faults` injected into every mission (each mission draws its faults
/// from its own fault stream). With [`Faults::NONE`] the rows are those of [`run_missions`];
/// otherwise they carry the fault columns.
pub fn run_missions_with_faults(
    settings: &ValidSettings,
    runner: &Runner<'_>,
    faults: &Faults,
    missions: usize,
    seed: u64,
    pb: Option<&ProgressBar>,
) -> Result<Vec<MissionRow>> {
    faults.validate(settings)?;
    let run = Missions {
        settings,
        faults,
        missions,
        seed,
        pb,
    };
    if faults.any() {
        return run.faulty(runner);
    }
    let one = |policy: Option<&mut Box<dyn Policy + Send>>, i: usize| -> Result<MissionRow> {
        let s = run.seed_of(i);
        let m = match policy {
            None => run_local_mission(settings, s),
            Some(p) => run_mission(settings, s, p.as_mut()),
        };
        Ok(run.row(i, s, &m))
    };
    match runner {
        Runner::Local => (0..missions)
            .into_par_iter()
            .map(|i| one(None, i))
            .collect(),
        Runner::Policy(make) => run.policy_rows(*make, 0..missions),
        // No fault: the auctioneer alone decides, as any policy.
        Runner::Replicated(make) => (0..missions)
            .into_par_iter()
            .map_init(
                || Box::new(PlainFailover(make())) as Box<dyn Policy + Send>,
                |p, i| one(Some(p), i),
            )
            .collect(),
    }
}

/// Missions `range` of the run [`run_missions`] makes with `make`'s policies and `seed`
/// (mission `i` seeded `derive_seed(seed, i)`, no fault): the same rows it gives for those
/// indices, so that a run can be played in parts and stopped between them (the demonstrator
/// search's cut trials, [`crate::static_search`]).
pub fn run_policy_missions_range(
    settings: &ValidSettings,
    make: &(dyn Fn() -> Box<dyn Policy + Send> + Sync),
    range: std::ops::Range<usize>,
    seed: u64,
) -> Result<Vec<MissionRow>> {
    let run = Missions {
        settings,
        faults: &Faults::NONE,
        missions: range.end,
        seed,
        pb: None,
    };
    run.policy_rows(make, range)
}

/// Runs one distributed mission per seed with `policy`, the missions in lockstep: at every
/// round the open auctions of the missions still running are decided together
/// ([`Policy::decide_batch`]: the learned policies' one batched forward pass), then closed.
/// Each mission's metrics are [`run_mission`]'s for its seed (test below).
pub fn run_missions_lockstep<P: Policy + ?Sized>(
    settings: &ValidSettings,
    seeds: &[u64],
    policy: &mut P,
) -> Vec<Metrics> {
    let mut missions: Vec<Mission> = seeds
        .iter()
        .map(|&s| Mission::new(settings, s, Mode::Distributed))
        .collect();
    let mut actions = vec![Action::KEEP_ALL; missions.len()];
    // The missions still running, in order.
    let mut live: Vec<usize> = (0..missions.len()).collect();
    live.retain(|&i| !missions[i].is_done());
    while !live.is_empty() {
        for &i in &live {
            missions[i].open_auction();
        }
        let books: Vec<&Book> = live.iter().map(|&i| missions[i].book()).collect();
        policy.decide_batch(&books, &mut actions[..live.len()]);
        for (&i, a) in live.iter().zip(&actions) {
            missions[i].close_auction(a);
        }
        live.retain(|&i| !missions[i].is_done());
    }
    missions.iter().map(|m| *m.metrics()).collect()
}

/// The run of [`run_missions_with_faults`]: what every mission shares.
struct Missions<'a> {
    settings: &'a ValidSettings,
    faults: &'a Faults,
    missions: usize,
    seed: u64,
    pb: Option<&'a ProgressBar>,
}

impl Missions<'_> {
    /// Mission `i`'s seed.
    fn seed_of(&self, i: usize) -> u64 {
        derive_seed(self.seed, i as u64)
    }

    /// Mission `i`'s row (with the fault columns when some fault is injected), the progress
    /// bar moved on.
    fn row(&self, i: usize, s: u64, m: &Metrics) -> MissionRow {
        if let Some(pb) = self.pb {
            pb.inc(1);
        }
        if self.faults.any() {
            MissionRow::with_faults(i, s, m)
        } else {
            MissionRow::new(i, s, m)
        }
    }

    /// Missions `range` with the policies `make` builds, in mission order:
    /// [`LOCKSTEP_MISSIONS`] at a time per thread from `range.start`, in lockstep for a
    /// policy that decides in batches (the same rows as one mission at a time:
    /// `Policy::decide_batch` decides each book as `decide` would).
    fn policy_rows(
        &self,
        make: &(dyn Fn() -> Box<dyn Policy + Send> + Sync),
        range: std::ops::Range<usize>,
    ) -> Result<Vec<MissionRow>> {
        let settings = self.settings;
        let chunks: Vec<Vec<MissionRow>> = (0..range.len().div_ceil(LOCKSTEP_MISSIONS))
            .into_par_iter()
            .map_init(make, |p, c| {
                let first = range.start + c * LOCKSTEP_MISSIONS;
                let ids: Vec<usize> = (first..range.end.min(first + LOCKSTEP_MISSIONS)).collect();
                let seeds: Vec<u64> = ids.iter().map(|&i| self.seed_of(i)).collect();
                let metrics = if p.batches() {
                    run_missions_lockstep(settings, &seeds, p.as_mut())
                } else {
                    seeds
                        .iter()
                        .map(|&s| run_mission(settings, s, p.as_mut()))
                        .collect()
                };
                ids.iter()
                    .zip(seeds.iter().zip(&metrics))
                    .map(|(&i, (&s, m))| self.row(i, s, m))
                    .collect()
            })
            .collect();
        Ok(chunks.into_iter().flatten().collect())
    }

    /// The missions when some fault is injected (`faults.any()`).
    fn faulty(&self, runner: &Runner<'_>) -> Result<Vec<MissionRow>> {
        let (settings, faults) = (self.settings, self.faults);
        match runner {
            Runner::Local => anyhow::bail!(
                "--faults does not apply to the Local method (no auction, no communication)"
            ),
            Runner::Policy(make) => {
                anyhow::ensure!(
                    faults.auctioneer.is_none(),
                    "this method has no weight file to replicate: the auctioneer's failure is available for market, static, bdq and firmware"
                );
                (0..self.missions)
                    .into_par_iter()
                    .map_init(make, |p, i| {
                        let s = self.seed_of(i);
                        let mut backup = NoBackup::new(p.as_mut());
                        let m = run_mission_with_faults(settings, s, faults, &mut backup)?;
                        Ok(self.row(i, s, &m))
                    })
                    .collect()
            }
            Runner::Replicated(make) => (0..self.missions)
                .into_par_iter()
                .map(|i| {
                    let s = self.seed_of(i);
                    let mut f = make();
                    let m = run_mission_with_faults(settings, s, faults, &mut f)?;
                    Ok(self.row(i, s, &m))
                })
                .collect(),
        }
    }
}

/// A [`Failover`] used as a plain policy (no fault: the auctioneer decides every auction).
struct PlainFailover(Failover);

impl Policy for PlainFailover {
    fn decide(
        &mut self,
        book: &robocluster_shared::auction::Book,
    ) -> robocluster_shared::action::Action {
        robocluster_shared::faults::Replicated::decide(&mut self.0, book)
    }
}

/// Write the rows (and summary) to `path`: JSON `{"summary", "missions"}` for `.json`, one
/// CSV row per mission for `.csv`. Atomic.
pub fn write_results(path: &Path, summary: &Summary, rows: &[MissionRow]) -> Result<()> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    match ext.as_str() {
        "json" => {
            #[derive(Serialize)]
            struct Out<'a> {
                summary: &'a Summary,
                missions: &'a [MissionRow],
            }
            let text = serde_json::to_string_pretty(&Out {
                summary,
                missions: rows,
            })?;
            write_atomic_with(path, |f| Ok(f.write_all(text.as_bytes())?))
        }
        "csv" => write_atomic_with(path, |f| {
            let mut w = csv::Writer::from_writer(f);
            for r in rows {
                match &r.faults {
                    // The fault columns after the others (csv flattens a tuple of structs, not
                    // serde's `flatten`).
                    Some(fr) => w.serialize((
                        MissionRow {
                            faults: None,
                            ..r.clone()
                        },
                        &fr.failover,
                        fr.counts,
                    ))?,
                    None => w.serialize(r)?,
                }
            }
            w.flush()?;
            Ok(())
        }),
        _ => anyhow::bail!(
            "--out {}: the file name must end in .json or .csv",
            path.display()
        ),
    }
    .with_context(|| format!("writing {}", path.display()))
}

/// The summary as a human-readable table.
pub fn format_summary(name: &str, s: &Summary) -> String {
    let t = s.tasks_per_type;
    let [rate, lo, hi] = percent_with_ci(s.failure_rate, s.failure_rate_ci95);
    format!(
        "{name}: {} missions\n  failure rate      {rate:.1} % (95 % CI {lo:.1}-{hi:.1} %; battery {}, timeout {})\n  iterations        min {:.0}  mean {:.1}  max {:.0}  ({} missions)\n  tasks per type    exploration {:.1}  search {:.1}  rescue {:.1}  path planning {:.1}  merging {:.1}\n  load              CPU {:.1} %  memory {:.1} %\n  final battery Wh  min {:.1}  mean {:.1}  max {:.1}\n  per mission       cancelled {:.1}  disqualified {:.1}\n",
        s.missions,
        s.battery_failures,
        s.timeouts,
        s.iterations.min,
        s.iterations.mean,
        s.iterations.max,
        s.averaged_over,
        t.exploration,
        t.search,
        t.rescue,
        t.path_planning,
        t.merging,
        100.0 * s.mean_cpu_load,
        100.0 * s.mean_memory_load,
        s.final_battery_wh.min,
        s.final_battery_wh.mean,
        s.final_battery_wh.max,
        s.mean_cancelled,
        s.mean_disqualified,
    ) + &s.faults.as_ref().map_or(String::new(), |f| {
        if !f.spec.contains("auctioneer") {
            return format!(
                "  faults            {}\n  lost per mission  bids {:.1}  offers {:.1}\n",
                f.spec, f.mean_bids_lost, f.mean_offers_lost
            );
        }
        format!(
            "  faults            {}\n  failover          {} missions ({} from a copy, {} to Market), failure rate among them {:.1} %; backup decided {:.1} auctions per mission\n  lost per mission  tasks {:.2}  worker jobs {:.2}  bids {:.1}  offers {:.1}\n  transfers         {} ({} rejected)\n",
            f.spec,
            f.failovers,
            f.takeovers_from_copy,
            f.takeovers_to_market,
            100.0 * f.failure_rate_with_failover,
            f.mean_backup_auctions,
            f.mean_tasks_lost,
            f.mean_worker_jobs_lost,
            f.mean_bids_lost,
            f.mean_offers_lost,
            f.transfers,
            f.transfers_rejected,
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use robocluster_shared::mission::Market;
    use robocluster_shared::settings::{Settings, TaskSet};

    #[test]
    fn wilson_by_hand() {
        // 0 of 10: [0, 0.2775]; 5 of 10: [0.2366, 0.7634] (standard tables).
        let a = wilson95(0, 10);
        assert!(a[0] == 0.0 && (a[1] - 0.2775).abs() < 1e-4, "{a:?}");
        let b = wilson95(5, 10);
        assert!(
            (b[0] - 0.2366).abs() < 1e-4 && (b[1] - 0.7634).abs() < 1e-4,
            "{b:?}"
        );
    }

    #[test]
    fn same_results_whatever_the_thread_count() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let make = || Box::new(Market::default()) as Box<dyn Policy + Send>;
        let runner = Runner::Policy(&make);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let a = one
            .install(|| run_missions(&s, &runner, 12, 5, None))
            .unwrap();
        let b = two
            .install(|| run_missions(&s, &runner, 12, 5, None))
            .unwrap();
        assert_eq!(a, b);
        let l1 = one
            .install(|| run_missions(&s, &Runner::Local, 4, 5, None))
            .unwrap();
        let l2 = two
            .install(|| run_missions(&s, &Runner::Local, 4, 5, None))
            .unwrap();
        assert_eq!(l1, l2);
    }

    /// Missions in lockstep (70: two chunks of [`LOCKSTEP_MISSIONS`], the second short)
    /// give every mission [`run_mission`]'s metrics for its seed, trace digest included,
    /// with the learned policies' batched decisions (a BDQ and an MA-T, freshly initialised)
    /// and with a policy deciding book by book; so do all 70 in one lockstep batch.
    #[test]
    fn lockstep_missions_are_the_missions_alone() {
        use crate::policies::{BdqPolicy, MaPolicy};
        use crate::rl::multi::{MultiAgent, MultiConfig};
        use crate::rl::net::BranchingNetConfig;
        use burn::tensor::Device;
        use robocluster_shared::action::SUB_ACTIONS;
        use robocluster_shared::observation::STATE_LEN;

        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let d = Device::flex();
        let net = BranchingNetConfig::new(STATE_LEN, SUB_ACTIONS.to_vec())
            .with_trunk(vec![32])
            .with_value_hidden(16)
            .with_branch_hidden(16)
            .init(4, &d)
            .unwrap();
        let bdq = BdqPolicy::new(net).unwrap();
        let mut config = MultiConfig::default();
        // Seed 4 (both networks): missions of different lengths, none at the iteration cap.
        config.agent.seed = 4;
        let mut ma = MultiAgent::new(config, STATE_LEN, &SUB_ACTIONS, &d).unwrap();
        let ma = MaPolicy::new(ma.policy()).unwrap();
        let make_bdq = move || Box::new(bdq.clone()) as Box<dyn Policy + Send>;
        let make_ma = move || Box::new(ma.clone()) as Box<dyn Policy + Send>;
        let make_market = || Box::new(Market::default()) as Box<dyn Policy + Send>;
        let makers: [&(dyn Fn() -> Box<dyn Policy + Send> + Sync); 3] =
            [&make_bdq, &make_ma, &make_market];
        let missions = LOCKSTEP_MISSIONS + 6;
        for make in makers {
            let rows = run_missions(&s, &Runner::Policy(make), missions, 21, None).unwrap();
            let seeds: Vec<u64> = (0..missions).map(|i| derive_seed(21, i as u64)).collect();
            let all_at_once = run_missions_lockstep(&s, &seeds, make().as_mut());
            let mut p = make();
            let mut iterations = Vec::new();
            for (i, row) in rows.iter().enumerate() {
                let alone = run_mission(&s, seeds[i], p.as_mut());
                assert_eq!(all_at_once[i], alone, "mission {i}");
                assert_eq!(*row, MissionRow::new(i, seeds[i], &alone), "mission {i}");
                iterations.push(alone.iterations);
            }
            iterations.sort();
            iterations.dedup();
            assert!(
                iterations.len() > 3,
                "the missions must differ in length: {iterations:?}"
            );
        }
    }

    #[test]
    fn summary_by_hand() {
        let m = |success: bool, it: u32, expl: u32| MissionRow {
            success,
            outcome: if success { "success" } else { "battery_empty" }.into(),
            iterations: it,
            exploration: expl,
            final_battery_min_wh: 10.0,
            final_battery_mean_wh: 20.0,
            final_battery_max_wh: 30.0,
            mean_cpu_load: 0.5,
            ..MissionRow::new(0, 0, &Metrics::default())
        };
        let rows = [
            m(true, 100, 40),
            m(false, 50, 10),
            m(true, 120, 60),
            m(false, 70, 0),
        ];
        let s = summarize(&rows);
        assert_eq!((s.missions, s.failures, s.battery_failures), (4, 2, 2));
        assert_eq!(s.failure_rate, 0.5);
        assert_eq!(
            s.iterations,
            MinMeanMax {
                min: 100.0,
                mean: 110.0,
                max: 120.0
            }
        );
        assert_eq!(s.tasks_per_type.exploration, 50.0);
        assert_eq!(s.averaged_over, "successful");
        assert_eq!(s.mean_cpu_load, 0.5);
    }

    #[test]
    fn output_files_by_extension() {
        let dir = tempfile::tempdir().unwrap();
        let rows = vec![MissionRow::new(0, 1, &Metrics::default())];
        let s = summarize(&rows);
        write_results(&dir.path().join("r.json"), &s, &rows).unwrap();
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("r.json")).unwrap()).unwrap();
        for key in [
            "missions",
            "failures",
            "failure_rate",
            "mean_iterations",
            "tasks_per_type",
            "mean_cpu_load",
            "mean_memory_load",
            "final_battery_wh",
        ] {
            assert!(v["summary"].get(key).is_some(), "summary lacks {key}");
        }
        for key in [
            "exploration",
            "search",
            "rescue",
            "path_planning",
            "merging",
        ] {
            assert!(v["summary"]["tasks_per_type"].get(key).is_some());
        }
        write_results(&dir.path().join("r.csv"), &s, &rows).unwrap();
        let csv = std::fs::read_to_string(dir.path().join("r.csv")).unwrap();
        assert_eq!(csv.lines().count(), 2);
        let e = write_results(&dir.path().join("r.txt"), &s, &rows).unwrap_err();
        assert!(e.to_string().contains(".json or .csv"));
        assert!(!dir.path().join("r.txt").exists());
    }
}
