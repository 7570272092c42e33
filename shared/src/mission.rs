//! The mission: the iteration loop of III-A-3 over the area, the fleet and the running tasks,
//! with auctions every `auction_every` iterations, and the per-mission metrics.
//!
//! One auction round, as every policy sees it:
//! ```text
//! open_auction()          USVs start tasks (Table III) and open server jobs; the book is built
//!   policy(&book) -> a    any policy: Market, a learner, the firmware
//! close_auction(&a)       filter + match (auction::run_auction); staffed tasks run;
//!                         then `auction_every` iterations: tasks, robots, area, in that order
//! ```
//! The Local method skips the auction: [`Mission::local_round`].
//!
//! Loads are kept in integer thousandths of a USV's resources, so that adding and removing
//! jobs never drifts and every target computes the same bits.

use heapless::Vec;

use crate::action::Action;
use crate::area::Area;
use crate::auction::{
    capacity_bids, run_auction_into, Allocation, Book, Offer, TaskRequest, TaskStatus, UsvStatus,
};
use crate::energy::{energy_wh, engine_power_mw, power_mw_with_engine};
use crate::faults::{
    fault_rng, FailureTime, FaultCounts, FaultError, Faults, Replicated, Takeover, Transfer,
};
use crate::rng::Rng;
use crate::settings::{AreaView, FleetIndex, Needs, ValidSettings, MAX_USVS, MAX_WORKERS};
use crate::task::{apply_effect, choose_task, StartSnapshot, TaskType};

/// Compile-time capacity: tasks running at once. A running task holds at least one server
/// and one worker job of at least 0.1 CPU each, so a fleet of `MAX_USVS` runs at most
/// `5 * MAX_USVS` of them.
pub const MAX_ACTIVE: usize = 5 * MAX_USVS;

/// How the fleet runs its tasks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum Mode {
    /// The robotic cluster: tasks are distributed by double auction.
    Distributed,
    /// No distribution (VI-A): each USV runs its own tasks on its own resources, with as
    /// many local worker jobs as fit, no server job and no communication.
    Local,
}

/// How a mission ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum Outcome {
    /// R reached 1 before any battery emptied.
    Success,
    /// A USV's battery emptied first.
    BatteryEmpty,
    /// The iteration cap was reached first.
    Timeout,
}

impl Outcome {
    /// The snake_case name used in CSV and JSON output.
    pub const fn name(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::BatteryEmpty => "battery_empty",
            Outcome::Timeout => "timeout",
        }
    }
}

/// Everything measured over one mission.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Metrics {
    /// Iterations run.
    pub iterations: u32,
    /// Auctions held (or local rounds).
    pub auctions: u32,
    /// How it ended (`None` while running).
    pub outcome: Option<Outcome>,
    /// Tasks completed, per type (Table IX).
    pub tasks_executed: [u32; 5],
    /// Tasks that started running, per type.
    pub tasks_started: [u32; 5],
    /// Tasks cancelled for want of workers.
    pub tasks_cancelled: u32,
    /// Tasks removed by the action (count or battery threshold).
    pub tasks_disqualified: u32,
    /// Sum over iterations of the fleet's mean CPU load.
    pub cpu_load_sum: f64,
    /// Sum over iterations of the fleet's mean memory load.
    pub mem_load_sum: f64,
    /// Energy drawn by the whole fleet, Wh.
    pub energy_used_wh: f64,
    /// Final battery, Wh: lowest, mean, highest over the fleet.
    pub final_battery_wh: [f64; 3],
    /// A digest of the whole trace (area and batteries after every iteration).
    pub trace_digest: u64,
    /// Faults ([`crate::faults`]): the iteration at whose end the auctioneer's USV failed
    /// (`None`: no failure, or the mission ended first).
    pub auctioneer_failed_at: Option<u32>,
    /// Faults: how the backup took over (`None`: no failover).
    pub takeover: Option<Takeover>,
    /// Faults: what they cost the mission (lost tasks, jobs and messages, transfers).
    pub faults: FaultCounts,
}

impl Metrics {
    /// Mean CPU load of the fleet over the mission, in `[0, 1]`.
    pub fn mean_cpu_load(&self) -> f64 {
        if self.iterations == 0 {
            0.0
        } else {
            self.cpu_load_sum / self.iterations as f64
        }
    }
    /// Mean memory load of the fleet over the mission, in `[0, 1]`.
    pub fn mean_mem_load(&self) -> f64 {
        if self.iterations == 0 {
            0.0
        } else {
            self.mem_load_sum / self.iterations as f64
        }
    }
    /// Whether the mission succeeded.
    pub fn success(&self) -> bool {
        self.outcome == Some(Outcome::Success)
    }
}

/// What one auction round (or local round) did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepReport {
    /// Iterations run in this round.
    pub iterations: u32,
    /// Mission progress (mean of E, S, R) before and after.
    pub progress: (f64, f64),
    /// Lowest battery fraction in the fleet before and after.
    pub min_battery: (f64, f64),
    /// Tasks staffed, cancelled, disqualified at this auction.
    pub staffed: u32,
    /// Tasks cancelled for want of workers.
    pub cancelled: u32,
    /// Tasks disqualified by the action.
    pub disqualified: u32,
    /// Set when the mission ended in this round.
    pub outcome: Option<Outcome>,
}

#[derive(Clone, Copy, Debug, PartialEq, Default)]
struct UsvState {
    battery_wh: f64,
    cpu_milli: u32,
    mem_milli: u32,
    jobs: u32,
    /// Speed of the specific path it follows, if any.
    path_speed: Option<f64>,
    /// The area as this USV last heard it (`AreaView::LastHeard`).
    view: Area,
    /// It failed and left the fleet (fault injection).
    failed: bool,
}

#[derive(Clone, Debug, PartialEq)]
struct ActiveTask {
    kind: TaskType,
    server: FleetIndex,
    /// Worker USVs (distributed), or empty for a local task.
    workers: Vec<FleetIndex, MAX_WORKERS>,
    /// Worker jobs on the server itself (local tasks).
    local_workers: u32,
    needs: (u32, u32),
    remaining: u32,
    start: StartSnapshot,
}

impl ActiveTask {
    fn worker_count(&self) -> usize {
        self.workers.len() + self.local_workers as usize
    }
}

fn milli(x: f64) -> u32 {
    let m = libm::round(x * 1000.0);
    if m > 0.0 {
        m as u32
    } else {
        0
    }
}

/// The fault state of a mission: what is injected, its own stream, who is auctioneer.
#[derive(Clone, Debug)]
struct FaultState {
    faults: Faults,
    rng: Rng,
    /// The iteration at whose end the auctioneer's USV fails (cleared once it has).
    fail_at: Option<u32>,
    /// Fleet index of the auctioneer's USV and of its backup.
    auctioneer: FleetIndex,
    backup: FleetIndex,
    /// A failure happened; the backup takes over at the next auction.
    failover_pending: bool,
    /// The backup (now the auctioneer) decides.
    backup_acting: bool,
}

/// A mission in progress.
#[derive(Clone, Debug)]
pub struct Mission {
    settings: ValidSettings,
    mode: Mode,
    rng: Rng,
    area: Area,
    usvs: Vec<UsvState, MAX_USVS>,
    active: Vec<ActiveTask, MAX_ACTIVE>,
    iteration: u32,
    metrics: Metrics,
    book: Book,
    book_open: bool,
    moving_jobs_this_cycle: usize,
    server_milli: (u32, u32),
    /// Local CPU load in thousandths: off a specific path, on one (III-A).
    local_milli: (u32, u32),
    /// Fleet index of each USV of the book (the live USVs, in fleet order).
    fleet_of_book: Vec<FleetIndex, MAX_USVS>,
    fault: FaultState,
    /// Eq. 12's engine term at the settings' three speeds, computed once.
    engine: EnginePower,
}

/// Eq. 12's engine term ([`engine_power_mw`]) at the speeds of the settings (cruise,
/// exploration, rescue), computed when the mission is built: a USV moves at one of them, and
/// the exponential at each USV and iteration was 8 % of a mission's time. A speed not in the
/// table is computed on the spot, so the result is always that of [`engine_power_mw`].
#[derive(Clone, Copy, Debug)]
struct EnginePower {
    /// `(speed's bits, engine term)` for each of the three speeds.
    at: [(u64, f64); 3],
}

impl EnginePower {
    fn new(settings: &ValidSettings) -> Self {
        let entry = |nu: f64| (nu.to_bits(), engine_power_mw(nu));
        EnginePower {
            at: [
                entry(settings.speed_cruise_kmh),
                entry(settings.speed_exploration_kmh),
                entry(settings.speed_rescue_kmh),
            ],
        }
    }

    fn mw(&self, nu: f64) -> f64 {
        let bits = nu.to_bits();
        self.at
            .iter()
            .find(|(b, _)| *b == bits)
            .map_or_else(|| engine_power_mw(nu), |(_, p)| *p)
    }
}

impl Mission {
    /// A new mission with `settings`, every random draw from `seed`. H and D are drawn first.
    /// The settings were checked once, when they became a [`ValidSettings`].
    pub fn new(settings: &ValidSettings, seed: u64, mode: Mode) -> Self {
        Self::build(settings, seed, mode, &Faults::NONE)
    }

    /// A new mission suffering `faults`, drawn from the mission's own fault stream
    /// ([`fault_rng`]); with [`Faults::NONE`] it is the mission of [`Mission::new`], bit for
    /// bit. The USV of index 0 is the auctioneer, index 1 its backup. Faults do not apply to
    /// the Local method (no auction, no communication).
    pub fn with_faults(
        settings: &ValidSettings,
        seed: u64,
        mode: Mode,
        faults: &Faults,
    ) -> Result<Self, FaultError> {
        faults.validate(settings)?;
        if mode == Mode::Local && faults.any() {
            return Err(FaultError {
                key: "faults",
                problem: "do not apply to the Local method (no auction, no communication)",
            });
        }
        Ok(Self::build(settings, seed, mode, faults))
    }

    /// [`Mission::with_faults`] once `faults` are checked against `settings` and `mode`.
    fn build(settings: &ValidSettings, seed: u64, mode: Mode, faults: &Faults) -> Self {
        let mut frng = fault_rng(seed);
        let fail_at = match faults.auctioneer {
            Some(FailureTime::Uniform { last }) => Some(1 + frng.below(last as u64) as u32),
            Some(FailureTime::At(i)) => Some(i),
            None => None,
        };
        let mut rng = Rng::new(seed);
        let hazard = rng.uniform(settings.hazard_min, settings.hazard_max);
        let density = rng.uniform(settings.density_min, settings.density_max);
        let area = Area::new(hazard, density);
        let mut usvs = Vec::new();
        for _ in 0..settings.usvs {
            let usv = UsvState {
                battery_wh: settings.battery_wh,
                view: area,
                ..UsvState::default()
            };
            // Cannot fail: `Settings::validate`, the only way to a `ValidSettings`, refuses
            // more than MAX_USVS USVs, the capacity of `usvs`.
            if usvs.push(usv).is_err() {
                break;
            }
        }
        Mission {
            settings: *settings,
            mode,
            rng,
            area,
            usvs,
            active: Vec::new(),
            iteration: 0,
            metrics: Metrics {
                trace_digest: 0xCBF2_9CE4_8422_2325,
                ..Metrics::default()
            },
            book: Book::new(area, 0, settings.max_iterations, settings.min_workers as u8),
            book_open: false,
            moving_jobs_this_cycle: 0,
            server_milli: (milli(settings.server_cpu), milli(settings.server_mem)),
            local_milli: (milli(settings.local_cpu), milli(settings.local_cpu_path)),
            fleet_of_book: Vec::new(),
            engine: EnginePower::new(settings),
            fault: FaultState {
                faults: *faults,
                rng: frng,
                fail_at,
                auctioneer: 0,
                backup: 1,
                failover_pending: false,
                backup_acting: false,
            },
        }
    }

    /// The settings in force.
    pub fn settings(&self) -> &ValidSettings {
        &self.settings
    }
    /// The distribution mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }
    /// The area now.
    pub fn area(&self) -> &Area {
        &self.area
    }
    /// Iterations elapsed.
    pub fn iteration(&self) -> u32 {
        self.iteration
    }
    /// The metrics so far (final once [`Mission::is_done`]).
    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }
    /// Whether the mission has ended.
    pub fn is_done(&self) -> bool {
        self.metrics.outcome.is_some()
    }
    /// The book of the auction in progress (empty before the first one).
    pub fn book(&self) -> &Book {
        &self.book
    }
    /// Every USV's battery in Wh (the USVs still in the fleet).
    pub fn batteries_wh(&self) -> impl Iterator<Item = f64> + '_ {
        self.live().map(|u| u.battery_wh)
    }
    /// Lowest battery fraction in the fleet.
    pub fn min_battery_fraction(&self) -> f64 {
        self.live()
            .map(|u| u.battery_wh)
            .fold(f64::INFINITY, f64::min)
            .max(0.0)
            / self.settings.battery_wh
    }
    /// Each USV's (CPU, memory) load in `[0, 1]` (the USVs still in the fleet).
    pub fn loads(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.live()
            .map(|u| (u.cpu_milli as f64 / 1000.0, u.mem_milli as f64 / 1000.0))
    }

    /// The USVs still in the fleet.
    fn live(&self) -> impl Iterator<Item = &UsvState> + '_ {
        self.usvs.iter().filter(|u| !u.failed)
    }

    /// Fleet index of the USV of book index `b`.
    fn fleet_index(&self, b: FleetIndex) -> FleetIndex {
        self.fleet_of_book
            .get(b as usize)
            .copied()
            .unwrap_or(FleetIndex::MAX)
    }

    /// Fleet index of the acting auctioneer's USV.
    pub fn auctioneer(&self) -> FleetIndex {
        self.fault.auctioneer
    }

    /// Fleet index of the backup's USV.
    pub fn backup(&self) -> FleetIndex {
        self.fault.backup
    }

    /// Whether the USV of fleet index `i` has failed and left the fleet.
    pub fn has_failed(&self, i: FleetIndex) -> bool {
        self.usvs.get(i as usize).is_some_and(|u| u.failed)
    }

    /// Call after [`open_auction`](Self::open_auction): `true` once, at the first auction
    /// after the auctioneer's USV failed; the caller then fails over to the backup
    /// ([`Replicated::fail_over`]) and reports how with [`record_takeover`](Self::record_takeover).
    pub fn take_failover(&mut self) -> bool {
        let due = self.fault.failover_pending && self.book_open;
        if due {
            self.fault.failover_pending = false;
            self.fault.backup_acting = true;
        }
        due
    }

    /// Record how the backup took over.
    pub fn record_takeover(&mut self, t: Takeover) {
        self.metrics.takeover = Some(t);
    }

    /// Call after the open auction is decided: the transfer of the weight file to the backup
    /// due at this auction, if any (every `replicate_every` auctions from the first, when the
    /// auctioneer's failure is injected), with the link's corruption drawn from the fault
    /// stream. Report the backup's answer with [`record_transfer`](Self::record_transfer).
    pub fn transfer_due(&mut self) -> Option<Transfer> {
        let f = &mut self.fault;
        if f.faults.auctioneer.is_none() || !self.book_open {
            return None;
        }
        if self.metrics.auctions % f.faults.replicate_every.max(1) != 0 {
            return None;
        }
        let corrupt =
            if f.faults.transfer_corruption > 0.0 && f.rng.chance(f.faults.transfer_corruption) {
                Some(f.rng.next_u64())
            } else {
                None
            };
        Some(Transfer {
            seq: self.metrics.faults.transfers + 1,
            corrupt,
        })
    }

    /// Record a transfer and whether the backup accepted it.
    pub fn record_transfer(&mut self, accepted: bool) {
        self.metrics.faults.transfers += 1;
        if !accepted {
            self.metrics.faults.transfers_rejected += 1;
        }
    }

    /// A bid or offer is lost on the radio (fault stream).
    fn message_lost(rng: &mut Rng, faults: &Faults) -> bool {
        faults.message_loss > 0.0 && rng.chance(faults.message_loss)
    }

    /// What the auctioneer sees of `u`; `on_path` may anticipate a path it is about to take.
    /// Its CPU use counts its local load (III-A), so its bids offer only what is left.
    fn status(&self, u: &UsvState, on_path: bool) -> UsvStatus {
        UsvStatus {
            battery: crate::area::clamp01(u.battery_wh / self.settings.battery_wh),
            cpu_used: (self.cpu_total_milli(u, on_path) as f64 / 1000.0).min(1.0),
            mem_used: (u.mem_milli as f64 / 1000.0).min(1.0),
            on_path,
        }
    }

    /// The local CPU load of a USV (III-A: navigation, obstacle avoidance), in thousandths:
    /// `local_cpu_path` on a specific path, else `local_cpu`.
    fn local_load_milli(&self, on_path: bool) -> u32 {
        if on_path {
            self.local_milli.1
        } else {
            self.local_milli.0
        }
    }

    /// Local plus distributed CPU load of `u`, in thousandths (may exceed 1000 when a path
    /// taken after the auction raised the local load; eq. 12's rho is capped at 100 %).
    fn cpu_total_milli(&self, u: &UsvState, on_path: bool) -> u32 {
        u.cpu_milli + self.local_load_milli(on_path)
    }

    /// The area `u` draws its tasks from (III-B-2, [`AreaView`]).
    fn view_of(&self, u: &UsvState) -> Area {
        match (self.settings.area_view, self.mode) {
            (AreaView::LastHeard, Mode::Distributed) => u.view,
            _ => self.area,
        }
    }

    fn needs_milli(&self, t: TaskType) -> (u32, u32) {
        let n = self.settings.task_set.worker_needs(t);
        (milli(n.cpu), milli(n.mem))
    }

    fn smallest_needs(&self) -> Needs {
        let mut s = Needs { cpu: 1.0, mem: 1.0 };
        for t in TaskType::ALL {
            let n = self.settings.task_set.worker_needs(t);
            s.cpu = s.cpu.min(n.cpu);
            s.mem = s.mem.min(n.mem);
        }
        s
    }

    /// A random order of the fleet: the order USVs start tasks in (and so the book order).
    fn shuffled_fleet(&mut self) -> Vec<FleetIndex, MAX_USVS> {
        let mut order: Vec<FleetIndex, MAX_USVS> = (0..self.usvs.len() as FleetIndex).collect();
        self.rng.shuffle(&mut order);
        order
    }

    /// Open an auction: every USV with room for a server job draws a task (Table III, from
    /// the area as broadcast at this auction; no exploration or rescue while it already
    /// follows a specific path), opens its server job, and publishes its
    /// worker-job offers; every USV publishes its capacity bids. Returns the book.
    pub fn open_auction(&mut self) -> &Book {
        self.reset_book();
        if self.is_done() {
            self.book_open = false;
            return &self.book;
        }
        let order = self.shuffled_fleet();
        let book_index = self.index_book_fleet();
        let tentative_path = self.open_tasks(&order, &book_index);
        self.publish_bids(&book_index, &tentative_path);
        for t in &self.active {
            *t.kind.entry_mut(&mut self.book.running) += 1;
        }
        self.book_open = true;
        &self.book
    }

    /// Empties the book for this auction, in place: a `Book` is sized by the build's capacity
    /// (88 KB at 256 USVs), and moving a new one in at every auction cost more than the
    /// auction (issue 23).
    fn reset_book(&mut self) {
        self.book.reset(
            self.area,
            self.iteration,
            self.settings.max_iterations,
            self.settings.min_workers as u8,
        );
        self.book.workers_follow_path = self.settings.workers_follow_path;
        self.book.relative_thresholds = self.settings.relative_thresholds;
    }

    /// The book lists the USVs still in the fleet: fills `fleet_of_book` (book to fleet
    /// indices) and returns its inverse, fleet to book indices (`FleetIndex::MAX` for a failed
    /// USV; the identity while no USV has failed).
    fn index_book_fleet(&mut self) -> [FleetIndex; MAX_USVS] {
        let mut book_index = [FleetIndex::MAX; MAX_USVS];
        self.fleet_of_book.clear();
        for (i, u) in self.usvs.iter().enumerate() {
            if !u.failed {
                let b = self.fleet_of_book.len() as FleetIndex;
                // Cannot fail: `fleet_of_book` has the capacity of `usvs`, MAX_USVS, and takes
                // at most one entry per USV.
                if self.fleet_of_book.push(i as FleetIndex).is_err() {
                    break;
                }
                if let Some(slot) = book_index.get_mut(i) {
                    *slot = b;
                }
            }
        }
        book_index
    }

    /// In `order`, every USV with room for a server job draws a task (Table III), opens its
    /// server job and publishes its worker-job offers. Returns which USVs opened a moving
    /// task: they are on its path as far as this auction goes.
    fn open_tasks(
        &mut self,
        order: &[FleetIndex],
        book_index: &[FleetIndex; MAX_USVS],
    ) -> [bool; MAX_USVS] {
        let (scpu, smem) = self.server_milli;
        let mut tentative_path = [false; MAX_USVS];
        for &i in order {
            let Some(u) = self.usvs.get(i as usize).copied() else {
                continue;
            };
            let on_path = u.path_speed.is_some();
            if u.failed
                || self.cpu_total_milli(&u, on_path) + scpu > 1000
                || u.mem_milli + smem > 1000
            {
                continue;
            }
            let view = self.view_of(&u);
            let Some(kind) = choose_task(
                &mut self.rng,
                &view,
                on_path,
                self.settings.p_none,
                self.settings.p_none_as_weight,
            ) else {
                continue;
            };
            if let Some(u) = self.usvs.get_mut(i as usize) {
                u.cpu_milli += scpu;
                u.mem_milli += smem;
                u.jobs += 1;
            }
            if kind.moves() {
                if let Some(p) = tentative_path.get_mut(i as usize) {
                    *p = true;
                }
            }
            let needs = self.settings.task_set.worker_needs(kind);
            let task = self.book.tasks.len() as FleetIndex;
            if self
                .book
                .tasks
                .push(TaskRequest {
                    kind,
                    server: book_index
                        .get(i as usize)
                        .copied()
                        .unwrap_or(FleetIndex::MAX),
                    needs,
                })
                .is_err()
            {
                break;
            }
            self.publish_offers(task, needs);
        }
        tentative_path
    }

    /// The `max_workers` worker-job offers of book task `task`, each lost on the radio with
    /// the fault stream's draw.
    fn publish_offers(&mut self, task: FleetIndex, needs: Needs) {
        for _ in 0..self.settings.max_workers {
            if Self::message_lost(&mut self.fault.rng, &self.fault.faults) {
                self.metrics.faults.offers_lost += 1;
                continue;
            }
            let offer = Offer {
                task,
                price: needs.cpu + needs.mem,
            };
            // Cannot fail: the book holds at most MAX_TASKS tasks (`open_tasks` stops at the
            // first that does not fit), each with at most `max_workers` offers, at most
            // MAX_WORKERS (`Settings::validate`, the only way to the mission's `ValidSettings`;
            // the settings never change after), and MAX_OFFERS >= MAX_TASKS * MAX_WORKERS (auction.rs).
            if self.book.offers.push(offer).is_err() {
                break;
            }
        }
    }

    /// Every USV still in the fleet enters the book with its status and publishes its
    /// capacity bids, each lost on the radio with the fault stream's draw.
    fn publish_bids(&mut self, book_index: &[FleetIndex; MAX_USVS], tentative_path: &[bool]) {
        let step = self.settings.task_set.mean_worker_needs();
        let smallest = self.smallest_needs();
        for (i, u) in self.usvs.iter().enumerate() {
            if u.failed {
                continue;
            }
            let on_path = u.path_speed.is_some() || tentative_path.get(i).copied().unwrap_or(false);
            let status = self.status(u, on_path);
            // Cannot fail: `book.usvs` has the capacity of `usvs`, MAX_USVS, one entry per USV.
            if self.book.usvs.push(status).is_err() {
                break;
            }
            let b = book_index.get(i).copied().unwrap_or(FleetIndex::MAX);
            for bid in capacity_bids(b, &status, step, smallest) {
                if Self::message_lost(&mut self.fault.rng, &self.fault.faults) {
                    self.metrics.faults.bids_lost += 1;
                    continue;
                }
                // Cannot fail: at most MAX_USVS USVs bid, each at most MAX_BIDS_PER_USV times
                // (the capacity of what `capacity_bids` returns), and MAX_BIDS >= MAX_USVS *
                // MAX_BIDS_PER_USV (auction.rs).
                if self.book.bids.push(bid).is_err() {
                    break;
                }
            }
        }
    }

    /// Close the open auction under `action`: run the matching, start the staffed tasks,
    /// release the rest, then run the iterations until the next auction.
    pub fn close_auction(&mut self, action: &Action) -> StepReport {
        let before = (self.area.progress(), self.min_battery_fraction());
        if !self.book_open || self.is_done() {
            return self.report(before, 0, (0, 0, 0));
        }
        self.book_open = false;
        let mut alloc = Allocation::default();
        run_auction_into(&self.book, action, &mut alloc);
        let counts = self.apply_allocation(&alloc);
        self.metrics.auctions += 1;
        if self.fault.backup_acting {
            self.metrics.faults.backup_auctions += 1;
        }
        let ran = self.run_iterations();
        self.report(before, ran, counts)
    }

    fn apply_allocation(&mut self, alloc: &Allocation) -> (u32, u32, u32) {
        let (scpu, smem) = self.server_milli;
        let (mut staffed, mut cancelled, mut disq) = (0, 0, 0);
        // The area sent with the results to the USVs given a job (AreaView::LastHeard).
        let heard = self.book.area;
        for (k, out) in alloc.tasks.iter().enumerate() {
            let Some(req) = self.book.tasks.get(k).copied() else {
                break;
            };
            let server = self.fleet_index(req.server);
            if out.status == TaskStatus::Staffed && !self.active.is_full() {
                staffed += 1;
                let needs = self.needs_milli(req.kind);
                let mut workers: Vec<FleetIndex, MAX_WORKERS> = Vec::new();
                if let Some(u) = self.usvs.get_mut(server as usize) {
                    u.view = heard;
                }
                for &b in &out.workers {
                    let w = self.fleet_index(b);
                    if let Some(u) = self.usvs.get_mut(w as usize) {
                        // Cannot fail: `workers` has the capacity of `out.workers`,
                        // MAX_WORKERS, one entry per worker. Were it full, the job would not
                        // be taken.
                        if workers.push(w).is_err() {
                            break;
                        }
                        u.cpu_milli += needs.0;
                        u.mem_milli += needs.1;
                        u.jobs += 1;
                        u.view = heard;
                    }
                }
                self.start_task(req.kind, server, workers, 0, needs);
            } else {
                if out.status == TaskStatus::Cancelled {
                    cancelled += 1;
                } else {
                    disq += 1;
                }
                if let Some(u) = self.usvs.get_mut(server as usize) {
                    u.cpu_milli = u.cpu_milli.saturating_sub(scpu);
                    u.mem_milli = u.mem_milli.saturating_sub(smem);
                    u.jobs = u.jobs.saturating_sub(1);
                }
            }
        }
        self.metrics.tasks_cancelled += cancelled;
        self.metrics.tasks_disqualified += disq;
        (staffed, cancelled, disq)
    }

    fn start_task(
        &mut self,
        kind: TaskType,
        server: FleetIndex,
        workers: Vec<FleetIndex, MAX_WORKERS>,
        local_workers: u32,
        needs: (u32, u32),
    ) {
        let task = ActiveTask {
            kind,
            server,
            workers,
            local_workers,
            needs,
            remaining: self.settings.task_iterations,
            start: StartSnapshot::of(&self.area),
        };
        // Cannot fail: both callers (`apply_allocation`, `local_round`) check first that
        // `active` is not full. Were it full, the task would not start and nothing would change.
        if self.active.push(task).is_err() {
            return;
        }
        let speed = match kind {
            TaskType::Exploration => Some(self.settings.speed_exploration_kmh),
            TaskType::Rescue => Some(self.settings.speed_rescue_kmh),
            _ => None,
        };
        if let (Some(_), Some(t)) = (speed, self.active.last()) {
            // The server job of a moving task follows its specific path, and so do its worker
            // jobs when the settings say so (Table IV).
            let movers = if self.settings.workers_follow_path {
                t.workers.len()
            } else {
                0
            };
            for &i in core::iter::once(&t.server).chain(t.workers.iter().take(movers)) {
                if let Some(u) = self.usvs.get_mut(i as usize) {
                    u.path_speed = speed;
                    self.moving_jobs_this_cycle += 1;
                }
            }
        }
        *kind.entry_mut(&mut self.metrics.tasks_started) += 1;
    }

    /// The Local method's round (VI-A): each USV draws a task (Table III) and runs it alone, with as many local worker jobs as fit in its resources (at most
    /// `max_workers`), no server job and no communication; then the iterations until the next
    /// round.
    pub fn local_round(&mut self) -> StepReport {
        let before = (self.area.progress(), self.min_battery_fraction());
        if self.is_done() {
            return self.report(before, 0, (0, 0, 0));
        }
        let order = self.shuffled_fleet();
        let mut staffed = 0;
        for &i in &order {
            let Some(u) = self.usvs.get(i as usize).copied() else {
                continue;
            };
            let on_path = u.path_speed.is_some();
            let view = self.view_of(&u);
            let Some(kind) = choose_task(
                &mut self.rng,
                &view,
                on_path,
                self.settings.p_none,
                self.settings.p_none_as_weight,
            ) else {
                continue;
            };
            let needs = self.needs_milli(kind);
            let local = self.local_load_milli(on_path || kind.moves());
            let fit_cpu = (1000 - (u.cpu_milli + local).min(1000)) / needs.0.max(1);
            let fit_mem = (1000 - u.mem_milli.min(1000)) / needs.1.max(1);
            let w = fit_cpu.min(fit_mem).min(self.settings.max_workers as u32);
            if w == 0 || self.active.is_full() {
                continue;
            }
            if let Some(u) = self.usvs.get_mut(i as usize) {
                u.cpu_milli += w * needs.0;
                u.mem_milli += w * needs.1;
            }
            self.start_task(kind, i, Vec::new(), w, needs);
            staffed += 1;
        }
        self.metrics.auctions += 1;
        let ran = self.run_iterations();
        self.report(before, ran, (staffed, 0, 0))
    }

    fn report(&self, before: (f64, f64), iterations: u32, counts: (u32, u32, u32)) -> StepReport {
        StepReport {
            iterations,
            progress: (before.0, self.area.progress()),
            min_battery: (before.1, self.min_battery_fraction()),
            staffed: counts.0,
            cancelled: counts.1,
            disqualified: counts.2,
            outcome: self.metrics.outcome,
        }
    }

    fn run_iterations(&mut self) -> u32 {
        let mut ran = 0;
        while ran < self.settings.auction_every && !self.is_done() {
            self.iterate();
            ran += 1;
            if !self.is_done() && self.fault.fail_at == Some(self.iteration) {
                self.fail_auctioneer();
            }
        }
        ran
    }

    /// The auctioneer's USV fails at the end of this iteration (fault injection): its jobs
    /// are lost, it leaves the fleet, the backup will take over at the next auction, and the
    /// next USV still in the fleet becomes the backup.
    fn fail_auctioneer(&mut self) {
        let dead = self.fault.auctioneer;
        self.fault.fail_at = None;
        self.metrics.auctioneer_failed_at = Some(self.iteration);
        let mut still: Vec<ActiveTask, MAX_ACTIVE> = Vec::new();
        for mut t in core::mem::take(&mut self.active) {
            let mut lost = t.server == dead;
            if !lost {
                if let Some(pos) = t.workers.iter().position(|&w| w == dead) {
                    t.workers.remove(pos);
                    self.metrics.faults.worker_jobs_lost += 1;
                    // A task left without a worker computes nothing: lost too.
                    lost = t.worker_count() == 0;
                }
            }
            if !lost {
                // Cannot fail: `still` has the capacity of `active`, MAX_ACTIVE, and takes each
                // of its tasks at most once. Were it full, the task would be released as lost,
                // so that the fleet's loads stay those of the tasks that run.
                match still.push(t) {
                    Ok(()) => continue,
                    Err(back) => t = back,
                }
            }
            self.metrics.faults.tasks_lost += 1;
            // A lost task was auctioned (fault injection runs distributed missions only).
            self.release(&t, false);
        }
        self.active = still;
        if let Some(u) = self.usvs.get_mut(dead as usize) {
            *u = UsvState {
                battery_wh: u.battery_wh,
                failed: true,
                ..UsvState::default()
            };
        }
        let new_auctioneer = self.fault.backup;
        self.fault.auctioneer = new_auctioneer;
        self.fault.backup = (0..self.usvs.len() as FleetIndex)
            .find(|&i| i != new_auctioneer && !self.has_failed(i))
            .unwrap_or(new_auctioneer);
        self.fault.failover_pending = true;
    }

    /// Gives back what task `t` holds: its server's share (the whole task's load on the server
    /// when it ran `local`ly, else the server's coordination share and one job) and each
    /// worker's job; a moving task ends its server's path, and its workers' when they follow
    /// it. Used when a task completes and when it is lost with a failed USV.
    fn release(&mut self, t: &ActiveTask, local: bool) {
        self.releaser(local).apply(&mut self.usvs, t);
    }

    /// What [`Mission::release`] needs of the mission, apart from the fleet.
    fn releaser(&self, local: bool) -> Release {
        Release {
            server_milli: self.server_milli,
            follow: self.settings.workers_follow_path,
            local,
        }
    }
}

/// Gives back what a task holds ([`Mission::release`]), borrowing only the fleet.
#[derive(Clone, Copy)]
struct Release {
    server_milli: (u32, u32),
    follow: bool,
    local: bool,
}

impl Release {
    fn apply(&self, usvs: &mut [UsvState], t: &ActiveTask) {
        let (c, m) = t.needs;
        let (scpu, smem) = self.server_milli;
        let (follow, local) = (self.follow, self.local);
        if let Some(u) = usvs.get_mut(t.server as usize) {
            if local {
                u.cpu_milli = u.cpu_milli.saturating_sub(t.local_workers * c);
                u.mem_milli = u.mem_milli.saturating_sub(t.local_workers * m);
            } else {
                u.cpu_milli = u.cpu_milli.saturating_sub(scpu);
                u.mem_milli = u.mem_milli.saturating_sub(smem);
                u.jobs = u.jobs.saturating_sub(1);
            }
            if t.kind.moves() {
                u.path_speed = None;
            }
        }
        for &w in &t.workers {
            if let Some(u) = usvs.get_mut(w as usize) {
                u.cpu_milli = u.cpu_milli.saturating_sub(c);
                u.mem_milli = u.mem_milli.saturating_sub(m);
                u.jobs = u.jobs.saturating_sub(1);
                if t.kind.moves() && follow {
                    u.path_speed = None;
                }
            }
        }
    }
}

impl Mission {
    /// One iteration; at its end tasks, then robots, then the area are updated (III-A-3).
    fn iterate(&mut self) {
        // Loads during this iteration, for the energy and the metrics.
        let n = self.live().count().max(1) as f64;
        let mut power: Vec<f64, MAX_USVS> = Vec::new();
        let (cpu_sum, mem_sum) = self.fleet_power(&mut power);
        self.metrics.cpu_load_sum += cpu_sum / n;
        self.metrics.mem_load_sum += mem_sum / n;

        // 1. Tasks: advance; the completed ones release their jobs.
        let local = self.mode == Mode::Local;
        // In place, in order: the active tasks' buffer is sized by the build's capacity, and
        // moving it out and back at every iteration cost more than the iteration (issue 23).
        let mut completed: Vec<(TaskType, usize, StartSnapshot), MAX_ACTIVE> = Vec::new();
        let release = self.releaser(local);
        let usvs = &mut self.usvs;
        self.active.retain_mut(|t| {
            t.remaining = t.remaining.saturating_sub(1);
            if t.remaining > 0 {
                return true;
            }
            // Cannot fail: `completed` has the capacity of `active`, MAX_ACTIVE, one entry per
            // task. Were it full, the task would stay and complete at the next iteration.
            if completed.push((t.kind, t.worker_count(), t.start)).is_err() {
                return true;
            }
            release.apply(usvs, t);
            false
        });

        // 2. Robots: energy for the iteration.
        let empty = self.draw_energy(&power);

        // 3. Area: task effects (Table III), then the needs (eqs. 8, 9).
        self.apply_completed(&completed);

        self.iteration += 1;
        self.metrics.iterations = self.iteration;
        self.digest();
        self.end_if_over(empty, n);
    }

    /// Each USV's power in mW during this iteration (eq. 12; 0 for a failed USV) into
    /// `power`, in fleet order; returns the sums of the live USVs' CPU and memory loads.
    fn fleet_power(&self, power: &mut Vec<f64, MAX_USVS>) -> (f64, f64) {
        let (mut cpu_sum, mut mem_sum) = (0.0, 0.0);
        for u in &self.usvs {
            let p = if u.failed {
                0.0
            } else {
                // Eq. 12's rho: local plus distributed load, in percent (III-A).
                let rho = (self.cpu_total_milli(u, u.path_speed.is_some()).min(1000) as f64) / 10.0;
                let omega = if self.mode == Mode::Local {
                    0.0
                } else {
                    u.jobs as f64
                };
                let nu = u.path_speed.unwrap_or(self.settings.speed_cruise_kmh);
                cpu_sum += u.cpu_milli.min(1000) as f64 / 1000.0;
                mem_sum += u.mem_milli.min(1000) as f64 / 1000.0;
                power_mw_with_engine(rho, omega, self.engine.mw(nu))
            };
            // Cannot fail: `power` has the capacity of `usvs`, MAX_USVS, one entry per USV.
            if power.push(p).is_err() {
                break;
            }
        }
        (cpu_sum, mem_sum)
    }

    /// Each live USV draws the energy of one iteration at its `power` (eq. 11); returns
    /// whether a battery emptied (it is left at 0).
    fn draw_energy(&mut self, power: &[f64]) -> bool {
        let minutes = self.settings.iteration_minutes;
        let mut empty = false;
        for (u, p) in self.usvs.iter_mut().zip(power.iter()) {
            if u.failed {
                continue;
            }
            let e = energy_wh(*p, minutes);
            u.battery_wh -= e;
            self.metrics.energy_used_wh += e;
            if u.battery_wh <= 0.0 {
                u.battery_wh = 0.0;
                empty = true;
            }
        }
        empty
    }

    /// The effects of the tasks completed in this iteration on the area (Table III), then
    /// the merge and path needs they and this cycle's moving jobs add (eqs. 8, 9).
    fn apply_completed(&mut self, completed: &[(TaskType, usize, StartSnapshot)]) {
        let s = &self.settings;
        let mut mission_done = 0;
        for (kind, workers, start) in completed {
            apply_effect(s, &mut self.area, *kind, *workers, start);
            *kind.entry_mut(&mut self.metrics.tasks_executed) += 1;
            if kind.is_mission() {
                mission_done += 1;
            }
        }
        self.area
            .add_merge_need(s.lambda_m, mission_done, s.merge_need_per_task);
        self.area
            .add_path_need(s.lambda_p, self.moving_jobs_this_cycle, s.path_need_per_job);
        self.moving_jobs_this_cycle = 0;
    }

    /// Sets the outcome once the mission is over (a battery emptied, the area is complete,
    /// or the iteration cap is reached), and then the final batteries over the `n` USVs of
    /// this iteration.
    fn end_if_over(&mut self, empty: bool, n: f64) {
        self.metrics.outcome = if empty {
            Some(Outcome::BatteryEmpty)
        } else if self.area.is_complete() {
            Some(Outcome::Success)
        } else if self.iteration >= self.settings.max_iterations {
            Some(Outcome::Timeout)
        } else {
            None
        };
        if self.is_done() {
            let mut fb = [f64::INFINITY, 0.0, f64::NEG_INFINITY];
            for u in self.usvs.iter().filter(|u| !u.failed) {
                fb[0] = fb[0].min(u.battery_wh);
                fb[1] += u.battery_wh / n;
                fb[2] = fb[2].max(u.battery_wh);
            }
            self.metrics.final_battery_wh = fb;
        }
    }

    fn digest(&mut self) {
        let a = &self.area;
        let mut h = self.metrics.trace_digest;
        let mut mix = |x: u64| {
            h ^= x;
            h = h.wrapping_mul(0x0000_0100_0000_01B3);
        };
        for v in [a.exploration, a.search, a.rescue, a.path_need, a.merge_need] {
            mix(v.to_bits());
        }
        for u in self.usvs.iter().filter(|u| !u.failed) {
            mix(u.battery_wh.to_bits());
            mix(((u.cpu_milli as u64) << 32) | u.mem_milli as u64);
        }
        self.metrics.trace_digest = h;
    }
}

/// Anything that decides an auction: Market, the learners, the firmware.
pub trait Policy {
    /// Decide the action for this book.
    fn decide(&mut self, book: &Book) -> Action;

    /// Decide the auctions of several missions at once, `out[i]` for `books[i]` (missions
    /// stepped in lockstep, the host's evaluations). Each decision must be the one
    /// [`decide`](Self::decide) makes for that book alone: a policy overrides this only to
    /// do the same work faster (the learned policies' one batched forward pass). The
    /// provided method decides the books one by one; extra entries of the longer slice are
    /// left alone.
    fn decide_batch(&mut self, books: &[&Book], out: &mut [Action]) {
        for (book, action) in books.iter().zip(out.iter_mut()) {
            *action = self.decide(book);
        }
    }

    /// Whether [`decide_batch`](Self::decide_batch) is faster than deciding the books one by
    /// one, so that a runner should step missions in lockstep (false unless overridden).
    fn batches(&self) -> bool {
        false
    }
}

/// The static Market auction (VI): one fixed action at every auction; by default keep every
/// task and set no battery threshold.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Market {
    /// The fixed action.
    pub action: Action,
}

impl Default for Market {
    fn default() -> Self {
        Market {
            action: Action::KEEP_ALL,
        }
    }
}

impl Policy for Market {
    fn decide(&mut self, _book: &Book) -> Action {
        self.action
    }
}

/// Run a whole distributed mission with `policy` deciding every auction.
pub fn run_mission<P: Policy + ?Sized>(
    settings: &ValidSettings,
    seed: u64,
    policy: &mut P,
) -> Metrics {
    let mut m = Mission::new(settings, seed, Mode::Distributed);
    while !m.is_done() {
        let action = policy.decide(m.open_auction());
        m.close_auction(&action);
    }
    *m.metrics()
}

/// Run a whole distributed mission suffering `faults` (docs/model.md, "Faults"): at each
/// auction the acting auctioneer of `r` decides, the weight file is sent to the backup when a
/// transfer is due, and after the auctioneer's USV fails the backup takes over at the next
/// auction. With [`Faults::NONE`] this is [`run_mission`], bit for bit.
pub fn run_mission_with_faults<R: Replicated + ?Sized>(
    settings: &ValidSettings,
    seed: u64,
    faults: &Faults,
    r: &mut R,
) -> Result<Metrics, FaultError> {
    let mut m = Mission::with_faults(settings, seed, Mode::Distributed, faults)?;
    while !m.is_done() {
        m.open_auction();
        if m.take_failover() {
            let t = r.fail_over();
            m.record_takeover(t);
        }
        let action = r.decide(m.book());
        if let Some(t) = m.transfer_due() {
            let accepted = r.replicate(t);
            m.record_transfer(accepted);
        }
        m.close_auction(&action);
    }
    Ok(*m.metrics())
}

/// A policy with no backup copy: it never replicates, so after a failover the backup runs the
/// static Market auction ([`Takeover::Market`]). For runs whose faults are only lost
/// messages, and as the baseline of a backup without replication.
pub struct NoBackup<'a, P: Policy + ?Sized> {
    policy: &'a mut P,
    failed_over: bool,
}

impl<'a, P: Policy + ?Sized> NoBackup<'a, P> {
    /// Wrap `policy`.
    pub fn new(policy: &'a mut P) -> Self {
        NoBackup {
            policy,
            failed_over: false,
        }
    }
}

impl<P: Policy + ?Sized> Replicated for NoBackup<'_, P> {
    fn decide(&mut self, book: &Book) -> Action {
        if self.failed_over {
            Action::KEEP_ALL
        } else {
            self.policy.decide(book)
        }
    }
    fn replicate(&mut self, _transfer: Transfer) -> bool {
        false
    }
    fn fail_over(&mut self) -> Takeover {
        self.failed_over = true;
        Takeover::Market
    }
}

/// Run a whole mission with the Local method.
pub fn run_local_mission(settings: &ValidSettings, seed: u64) -> Metrics {
    let mut m = Mission::new(settings, seed, Mode::Local);
    while !m.is_done() {
        m.local_round();
    }
    *m.metrics()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::auction::run_auction;

    /// The engine terms a mission computes once are eq. 12's at each speed of its settings,
    /// and a speed outside them is computed on the spot.
    #[test]
    fn a_missions_engine_table_is_eq12s_engine_term() {
        let mut raw = Settings::paper(TaskSet::Set1);
        raw.speed_cruise_kmh = 2.5;
        raw.speed_rescue_kmh = 6.5;
        let engine = EnginePower::new(&raw.validate().unwrap());
        for nu in [2.5, raw.speed_exploration_kmh, 6.5, 4.0] {
            assert_eq!(
                engine.mw(nu).to_bits(),
                engine_power_mw(nu).to_bits(),
                "{nu} km/h"
            );
        }
    }
    use crate::settings::{Settings, TaskSet};

    /// The same seed gives the same mission, bit for bit. The literal was computed on x86-64;
    /// this test runs on aarch64 under qemu too and must give the same value.
    #[test]
    fn market_trace_digest_is_fixed() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let m = run_mission(&s, 7, &mut Market::default());
        let again = run_mission(&s, 7, &mut Market::default());
        assert_eq!(m, again);
        assert_eq!(
            (m.trace_digest, m.iterations, m.outcome),
            (DIGEST_SET1_SEED7, ITERS_SET1_SEED7, OUTCOME_SET1_SEED7)
        );
    }

    /// Issue 23: a fleet as large as the build allows (32 by default, 256 with `fleet-256`,
    /// which the host trainer enables) runs a Market mission; every book it opens is well
    /// formed (indices inside the fleet and the book, running counts summing to the active
    /// tasks), so no index type wrapped.
    #[test]
    fn a_fleet_at_capacity_runs_a_market_mission() {
        let s = Settings {
            usvs: MAX_USVS,
            ..Settings::paper(TaskSet::Set1)
        }
        .validate()
        .unwrap();
        let mut m = Mission::new(&s, 3, Mode::Distributed);
        let mut market = Market::default();
        let mut auctions = 0;
        let mut largest_server = 0usize;
        while !m.is_done() {
            let book = m.open_auction().clone();
            book.validate().unwrap();
            assert_eq!(book.usvs.len(), MAX_USVS);
            let running: usize = book.running.iter().map(|&r| r as usize).sum();
            assert_eq!(running, m.active.len());
            for t in &book.tasks {
                largest_server = largest_server.max(t.server as usize);
            }
            let action = market.decide(&book);
            let alloc = run_auction(&book, &action);
            for w in alloc.tasks.iter().flat_map(|t| t.workers.iter()) {
                assert!((*w as usize) < MAX_USVS);
            }
            m.close_auction(&action);
            auctions += 1;
        }
        assert!(auctions > 1 && m.metrics().outcome.is_some());
        // The shuffled book order reaches the last USVs of the fleet.
        assert!(largest_server >= MAX_USVS - 8, "{largest_server}");
    }

    const DIGEST_SET1_SEED7: u64 = 6_642_209_105_425_477_795;
    const ITERS_SET1_SEED7: u32 = 152;
    const OUTCOME_SET1_SEED7: Option<Outcome> = Some(Outcome::Success);

    #[test]
    fn local_trace_digest_is_fixed() {
        let s = Settings {
            battery_wh: 3250.0,
            ..Settings::paper(TaskSet::Set2)
        }
        .validate()
        .unwrap();
        let m = run_local_mission(&s, 11);
        assert_eq!(
            (m.trace_digest, m.iterations, m.outcome),
            (DIGEST_LOCAL, ITERS_LOCAL, Some(Outcome::Success))
        );
    }

    const DIGEST_LOCAL: u64 = 6_275_781_239_472_173_454;
    const ITERS_LOCAL: u32 = 372;

    /// III-A: the local load enters eq. 12's rho and the capacity a USV offers. With
    /// `p_none = 1` nobody starts a task: every USV carries its local load only (5 % CPU off
    /// a path), offers 95 % of its CPU, and draws C_T(5, 0, 5 km/h) = 0.68 * 25 + 42.62 * 5 +
    /// 3485.93 + 22.918 e^5.635 = 10134.42 mW for 3 minutes: 0.506721 Wh.
    #[test]
    fn local_load_enters_rho_and_the_offered_capacity() {
        let s = Settings {
            p_none: 1.0,
            ..Settings::paper(TaskSet::Set1)
        }
        .validate()
        .unwrap();
        let mut m = Mission::new(&s, 1, Mode::Distributed);
        let book = m.open_auction().clone();
        assert!(book.tasks.is_empty());
        for u in &book.usvs {
            assert_eq!(u.cpu_used, 0.05);
        }
        assert!(book
            .bids
            .iter()
            .filter(|b| b.rank == 0)
            .all(|b| b.cpu == 0.95));
        m.close_auction(&Action::KEEP_ALL);
        let drop = s.battery_wh - m.batteries_wh().next().unwrap();
        let want = 10_134.420_266_919_755 / 1000.0 * 3.0 / 60.0 * 2.0; // two iterations
        assert!((drop - want).abs() < 1e-9, "{drop} {want}");
    }

    /// III-B-2 and III-A-2: a USV draws its tasks from the area as it last heard it, which it
    /// hears only when an auction gives it a job (server of a staffed task, or worker).
    #[test]
    fn a_usv_knows_the_area_it_last_heard() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let mut m = Mission::new(&s, 4, Mode::Distributed);
        let mut stale = 0;
        for _ in 0..30 {
            let book = m.open_auction().clone();
            let before: Vec<Area, MAX_USVS> = m.usvs.iter().map(|u| u.view).collect();
            let alloc = run_auction(&book, &Action::KEEP_ALL);
            m.close_auction(&Action::KEEP_ALL);
            let mut given = [false; MAX_USVS];
            for (t, o) in book.tasks.iter().zip(alloc.tasks.iter()) {
                if o.status == TaskStatus::Staffed {
                    given[t.server as usize] = true;
                    for &w in &o.workers {
                        given[w as usize] = true;
                    }
                }
            }
            for (i, u) in m.usvs.iter().enumerate() {
                if given[i] {
                    assert_eq!(u.view, book.area);
                } else {
                    assert_eq!(u.view, before[i]);
                    stale += usize::from(u.view != book.area);
                }
            }
            if m.is_done() {
                break;
            }
        }
        assert!(stale > 0, "some USV should have missed an auction's news");
    }

    #[test]
    fn different_seeds_differ() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let a = run_mission(&s, 1, &mut Market::default());
        let b = run_mission(&s, 2, &mut Market::default());
        assert_ne!(a.trace_digest, b.trace_digest);
    }

    #[test]
    fn a_mission_ends_and_accounts_for_its_tasks() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let mut m = Mission::new(&s, 3, Mode::Distributed);
        let mut rounds = 0;
        while !m.is_done() {
            let book = m.open_auction().clone();
            assert!(book.validate().is_ok());
            let r = m.close_auction(&Action::KEEP_ALL);
            assert_eq!(
                r.staffed + r.cancelled + r.disqualified,
                book.tasks.len() as u32
            );
            rounds += 1;
        }
        let mt = m.metrics();
        assert_eq!(mt.auctions, rounds);
        assert!(mt.outcome.is_some());
        let started: u32 = mt.tasks_started.iter().sum();
        let executed: u32 = mt.tasks_executed.iter().sum();
        assert!(executed <= started && started - executed <= MAX_ACTIVE as u32);
        assert!(
            mt.final_battery_wh[0] <= mt.final_battery_wh[1]
                && mt.final_battery_wh[1] <= mt.final_battery_wh[2]
        );
        // Energy drawn adds up to what the batteries lost.
        let lost: f64 = m.batteries_wh().map(|b| s.battery_wh - b).sum();
        if mt.outcome == Some(Outcome::Success) {
            assert!((lost - mt.energy_used_wh).abs() < 1e-6);
        }
    }

    fn failure_at(i: u32) -> Faults {
        Faults {
            auctioneer: Some(FailureTime::At(i)),
            ..Faults::NONE
        }
    }

    /// Faults off, or faults that never act (no message loss, a failure after the mission's
    /// end), give the fault-free mission bit for bit.
    #[test]
    fn inactive_faults_are_bit_identical() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        for seed in [1, 7, 9] {
            let plain = run_mission(&s, seed, &mut Market::default());
            let mut p = Market::default();
            let none = run_mission_with_faults(&s, seed, &Faults::NONE, &mut NoBackup::new(&mut p))
                .unwrap();
            assert_eq!(plain, none);
            let zero = Faults {
                message_loss: 0.0,
                ..Faults::NONE
            };
            let z = run_mission_with_faults(&s, seed, &zero, &mut NoBackup::new(&mut p)).unwrap();
            assert_eq!(plain, z);
            let late = run_mission_with_faults(
                &s,
                seed,
                &failure_at(s.max_iterations + 1),
                &mut NoBackup::new(&mut p),
            )
            .unwrap();
            assert_eq!(late.auctioneer_failed_at, None);
            assert!(late.faults.transfers > 0);
            assert_eq!(
                Metrics {
                    faults: FaultCounts {
                        transfers: 0,
                        transfers_rejected: 0,
                        ..late.faults
                    },
                    ..late
                },
                plain
            );
        }
    }

    #[test]
    fn message_loss_changes_the_mission_and_is_deterministic() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let f = Faults {
            message_loss: 0.1,
            ..Faults::NONE
        };
        let mut p = Market::default();
        let plain = run_mission(&s, 7, &mut p);
        let a = run_mission_with_faults(&s, 7, &f, &mut NoBackup::new(&mut p)).unwrap();
        let b = run_mission_with_faults(&s, 7, &f, &mut NoBackup::new(&mut p)).unwrap();
        assert_eq!(a, b);
        assert_ne!(a.trace_digest, plain.trace_digest);
        assert!(a.faults.bids_lost > 0 && a.faults.offers_lost > 0, "{a:?}");
        // About one message in ten: bids and offers lost against those sent.
        let mut m = Mission::with_faults(&s, 7, Mode::Distributed, &f).unwrap();
        let (mut sent, mut lost) = (0u32, 0u32);
        while !m.is_done() {
            let before = m.metrics().faults.bids_lost + m.metrics().faults.offers_lost;
            let book = m.open_auction().clone();
            let now = m.metrics().faults.bids_lost + m.metrics().faults.offers_lost;
            lost += now - before;
            sent += (book.bids.len() + book.offers.len()) as u32 + (now - before);
            m.close_auction(&Action::KEEP_ALL);
        }
        let rate = lost as f64 / sent as f64;
        assert!((0.07..0.13).contains(&rate), "loss rate {rate}");
    }

    /// The auctioneer's USV fails at the end of iteration 10: from the next auction it is out
    /// of the book, its jobs are gone, the backup (USV 1) decides and USV 2 is the new backup.
    #[test]
    fn auctioneer_failure_removes_the_usv_and_hands_over() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let mut m = Mission::with_faults(&s, 3, Mode::Distributed, &failure_at(10)).unwrap();
        assert_eq!((m.auctioneer(), m.backup()), (0, 1));
        let mut failovers = 0;
        let mut auctions_after = 0;
        while !m.is_done() {
            let n = m.open_auction().usvs.len();
            if m.take_failover() {
                failovers += 1;
                assert_eq!(m.iteration(), 10);
                m.record_takeover(Takeover::Market);
            }
            if m.iteration() >= 10 {
                auctions_after += 1;
                assert_eq!(n, s.usvs - 1);
                assert!(m.has_failed(0) && !m.has_failed(1));
                assert_eq!((m.auctioneer(), m.backup()), (1, 2));
                assert!(m.book().validate().is_ok());
            } else {
                assert_eq!(n, s.usvs);
            }
            m.close_auction(&Action::KEEP_ALL);
        }
        let mt = *m.metrics();
        assert_eq!(failovers, 1);
        assert_eq!(mt.auctioneer_failed_at, Some(10));
        assert_eq!(mt.takeover, Some(Takeover::Market));
        assert_eq!(mt.faults.backup_auctions, auctions_after);
        // USV 0 ran jobs at iteration 10 in this mission (20 USVs, Market keeps everything).
        assert!(
            mt.faults.tasks_lost + mt.faults.worker_jobs_lost > 0,
            "{mt:?}"
        );
        assert_eq!(m.batteries_wh().count(), s.usvs - 1);
        // The same seed gives the same faulty mission (the loop above made no transfers).
        let mut p = Market::default();
        let again =
            run_mission_with_faults(&s, 3, &failure_at(10), &mut NoBackup::new(&mut p)).unwrap();
        assert_eq!(
            Metrics {
                faults: FaultCounts {
                    transfers: 0,
                    transfers_rejected: 0,
                    ..again.faults
                },
                ..again
            },
            mt
        );
    }

    #[test]
    fn random_failure_time_comes_from_the_fault_stream() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let f = Faults {
            auctioneer: Some(FailureTime::Uniform { last: 40 }),
            ..Faults::NONE
        };
        let mut p = Market::default();
        let mut times = [0u32; 8];
        for (seed, t) in times.iter_mut().enumerate() {
            let m =
                run_mission_with_faults(&s, seed as u64, &f, &mut NoBackup::new(&mut p)).unwrap();
            *t = m.auctioneer_failed_at.unwrap();
            assert!((1..=40).contains(t));
        }
        assert!(times.iter().any(|&t| t != times[0]), "{times:?}");
    }

    #[test]
    fn transfers_every_k_auctions_with_drawn_corruption() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let f = Faults {
            auctioneer: Some(FailureTime::At(s.max_iterations)),
            transfer_corruption: 1.0,
            replicate_every: 3,
            ..Faults::NONE
        };
        let mut m = Mission::with_faults(&s, 5, Mode::Distributed, &f).unwrap();
        let mut seqs = [0u32; 3];
        for (k, seq) in seqs.iter_mut().enumerate() {
            for a in 0..3 {
                m.open_auction();
                let t = m.transfer_due();
                assert_eq!(t.is_some(), a == 0, "auction {}", 3 * k + a);
                if let Some(t) = t {
                    assert!(t.corrupt.is_some());
                    *seq = t.seq;
                    m.record_transfer(false);
                }
                m.close_auction(&Action::KEEP_ALL);
            }
        }
        assert_eq!(seqs, [1, 2, 3]);
        assert_eq!(m.metrics().faults.transfers_rejected, 3);
    }

    #[test]
    fn faults_do_not_apply_to_local() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let e = Mission::with_faults(&s, 0, Mode::Local, &failure_at(3)).unwrap_err();
        assert_eq!(e.key, "faults");
        assert!(Mission::with_faults(&s, 0, Mode::Local, &Faults::NONE).is_ok());
    }
}
