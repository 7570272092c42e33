//! The double auction (IV-A): the book of worker-job offers and capacity bids, the filter the
//! auctioneer's [`Action`] applies to it, and the matching.
//!
//! The matching lives here, once: the host's simulator and the firmware's auctioneer run this
//! very code. Every function takes any [`Book`] without panicking; [`Book::validate`] says
//! whether a book received from elsewhere is well formed.
//!
//! One auction, in order:
//! 1. **Filter** ([`Action`]): a task whose server's battery is below its listing's threshold
//!    is disqualified; then, per type, only the first `keep(type)` tasks in book order stay.
//! 2. **Sort**: worker-job offers by price (the job's computational need, CPU + RAM)
//!    descending; capacity bids by value (free CPU + free RAM) descending, so the least
//!    loaded USVs are served first (load balancing, IV-A-2).
//! 3. **Match**: each offer takes the first bid whose owner passes the listing's battery
//!    threshold, is not the task's server nor already one of its workers, still has room for
//!    the job, and, when worker jobs of moving tasks follow the task's path
//!    ([`Book::workers_follow_path`]), follows no specific path yet (one path at a time).
//! 4. **Cancel**: a task with fewer than `min_workers` workers is cancelled (Fig. 5).

use heapless::Vec;

use crate::action::{Action, Listing};
use crate::area::Area;
use crate::settings::{FleetIndex, Needs, MAX_USVS, MAX_WORKERS};
use crate::task::TaskType;

/// At most one new task per USV per auction.
pub const MAX_TASKS: usize = MAX_USVS;
/// At most `MAX_WORKERS` worker-job offers per task.
pub const MAX_OFFERS: usize = MAX_TASKS * MAX_WORKERS;
/// At most this many capacity bids per USV.
pub const MAX_BIDS_PER_USV: usize = 5;
/// At most this many capacity bids in a book.
pub const MAX_BIDS: usize = MAX_USVS * MAX_BIDS_PER_USV;
/// Tolerance when checking that a job fits in the capacity left (sums of tenths in binary64).
pub const FIT_EPS: f64 = 1e-9;

// The capacities' arithmetic that the pushes filling a book rely on (`mission`, each push
// says which): one task per USV, `MAX_WORKERS` offers per task, `MAX_BIDS_PER_USV` bids per
// USV.
const _: () = assert!(MAX_TASKS >= MAX_USVS);
const _: () = assert!(MAX_OFFERS >= MAX_TASKS * MAX_WORKERS);
const _: () = assert!(MAX_BIDS >= MAX_USVS * MAX_BIDS_PER_USV);

/// What the auctioneer knows of one USV at auction time (Table II, as broadcast with its bids).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct UsvStatus {
    /// Battery left, as a fraction of capacity.
    pub battery: f64,
    /// CPU share in use (including a server job it just opened).
    pub cpu_used: f64,
    /// Memory share in use.
    pub mem_used: f64,
    /// Whether it follows a specific path.
    pub on_path: bool,
}

/// A task a USV has just started: its server job is open and it asks for workers.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct TaskRequest {
    /// The task's type.
    pub kind: TaskType,
    /// Index of the USV running the server job.
    pub server: FleetIndex,
    /// What one worker job needs (Table VIII).
    pub needs: Needs,
}

impl TaskRequest {
    /// The listing the task's jobs are offered in.
    pub const fn listing(&self) -> Listing {
        if self.kind.moves() {
            Listing::Moving
        } else {
            Listing::Static
        }
    }
}

/// One worker-job offer: "an offer is published for each possible worker job", its price the
/// job's computational need.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Offer {
    /// Index of the task in [`Book::tasks`].
    pub task: FleetIndex,
    /// Price: CPU + RAM the job needs.
    pub price: f64,
}

/// One capacity bid: a USV's `rank`-th bid, valued by the resources it would still have
/// after `rank` average jobs, and carrying its battery level.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Bid {
    /// Index of the bidding USV.
    pub usv: FleetIndex,
    /// 0 for its first bid, then 1, 2, ... with decreasing values.
    pub rank: u8,
    /// CPU share offered.
    pub cpu: f64,
    /// Memory share offered.
    pub mem: f64,
    /// The owner's battery fraction (the bid's second valuation).
    pub battery: f64,
}

impl Bid {
    /// The bid's value for sorting: free CPU plus free memory.
    pub fn value(&self) -> f64 {
        self.cpu + self.mem
    }
}

/// One auction's book: what the auctioneer sees and matches.
#[derive(Clone, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Book {
    /// The area as known at this auction.
    pub area: Area,
    /// Iterations elapsed in the mission.
    pub iteration: u32,
    /// The mission's iteration cap.
    pub max_iterations: u32,
    /// Fewest workers a task needs.
    pub min_workers: u8,
    /// Every USV of the fleet.
    pub usvs: Vec<UsvStatus, MAX_USVS>,
    /// The tasks started at this auction.
    pub tasks: Vec<TaskRequest, MAX_TASKS>,
    /// The worker-job offers.
    pub offers: Vec<Offer, MAX_OFFERS>,
    /// The capacity bids.
    pub bids: Vec<Bid, MAX_BIDS>,
    /// Tasks of each type running from earlier auctions (for the observation).
    pub running: [FleetIndex; 5],
    /// Whether worker jobs of moving tasks follow the task's path (then a USV already on a
    /// path cannot take one).
    pub workers_follow_path: bool,
    /// Whether the action's battery thresholds are fractions of the fleet's mean battery
    /// (`true`) or of the battery capacity (`false`); see [`Book::threshold`].
    pub relative_thresholds: bool,
}

/// Why a book is malformed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BookError {
    /// No USV in the book.
    NoUsv,
    /// A number is NaN, infinite, or outside `[0, 1]`.
    OutOfRange,
    /// A task, offer or bid names a USV or task that is not in the book.
    BadIndex,
    /// A task has more offers than `MAX_WORKERS`.
    TooManyOffers,
    /// `min_workers` is above `MAX_WORKERS`.
    BadMinWorkers,
}

impl core::fmt::Display for BookError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            BookError::NoUsv => "no USV",
            BookError::OutOfRange => "a value is not finite or out of range",
            BookError::BadIndex => "an index points outside the book",
            BookError::TooManyOffers => "a task has too many offers",
            BookError::BadMinWorkers => "min_workers is above MAX_WORKERS",
        })
    }
}

impl core::error::Error for BookError {}

fn fraction_ok(x: f64) -> bool {
    (0.0..=1.0).contains(&x)
}

impl Book {
    /// An empty book for `area`.
    pub fn new(area: Area, iteration: u32, max_iterations: u32, min_workers: u8) -> Self {
        Book {
            area,
            iteration,
            max_iterations,
            min_workers,
            usvs: Vec::new(),
            tasks: Vec::new(),
            offers: Vec::new(),
            bids: Vec::new(),
            running: [0; 5],
            workers_follow_path: false,
            relative_thresholds: true,
        }
    }

    /// Makes this book what [`Book::new`] returns, in place: the vectors are cleared, not
    /// replaced, so their buffers (sized by the build's capacity) are not copied.
    pub fn reset(&mut self, area: Area, iteration: u32, max_iterations: u32, min_workers: u8) {
        self.area = area;
        self.iteration = iteration;
        self.max_iterations = max_iterations;
        self.min_workers = min_workers;
        self.usvs.clear();
        self.tasks.clear();
        self.offers.clear();
        self.bids.clear();
        self.running = [0; 5];
        self.workers_follow_path = false;
        self.relative_thresholds = true;
    }

    /// The fleet's mean battery fraction (0 for an empty fleet; values clamped to [0, 1]).
    pub fn mean_battery(&self) -> f64 {
        if self.usvs.is_empty() {
            return 0.0;
        }
        let sum: f64 = self
            .usvs
            .iter()
            .map(|u| crate::area::clamp01(u.battery))
            .sum();
        sum / self.usvs.len() as f64
    }

    /// The minimum battery fraction a server or a bidder needs to enter `listing` under
    /// `action`: `level / 10`, of the fleet's mean battery when
    /// [`relative_thresholds`](Book::relative_thresholds) is set, else of the capacity.
    pub fn threshold(&self, action: &Action, listing: Listing) -> f64 {
        let t = action.battery_threshold(listing);
        if self.relative_thresholds {
            t * self.mean_battery()
        } else {
            t
        }
    }

    /// Check that every index points into the book and every value is in range.
    pub fn validate(&self) -> Result<(), BookError> {
        if self.usvs.is_empty() {
            return Err(BookError::NoUsv);
        }
        if self.min_workers as usize > MAX_WORKERS {
            return Err(BookError::BadMinWorkers);
        }
        let a = &self.area;
        let area_ok = [
            a.hazard,
            a.density,
            a.exploration,
            a.search,
            a.rescue,
            a.path_need,
            a.merge_need,
        ]
        .iter()
        .all(|&x| fraction_ok(x));
        if !area_ok {
            return Err(BookError::OutOfRange);
        }
        for u in &self.usvs {
            if !(fraction_ok(u.battery) && fraction_ok(u.cpu_used) && fraction_ok(u.mem_used)) {
                return Err(BookError::OutOfRange);
            }
        }
        for t in &self.tasks {
            if t.server as usize >= self.usvs.len() {
                return Err(BookError::BadIndex);
            }
            if !(fraction_ok(t.needs.cpu) && fraction_ok(t.needs.mem)) {
                return Err(BookError::OutOfRange);
            }
        }
        let mut per_task = [0u8; MAX_TASKS];
        for o in &self.offers {
            let count = per_task
                .get_mut(o.task as usize)
                .ok_or(BookError::BadIndex)?;
            if o.task as usize >= self.tasks.len() {
                return Err(BookError::BadIndex);
            }
            *count += 1;
            if *count as usize > MAX_WORKERS {
                return Err(BookError::TooManyOffers);
            }
            if !(o.price.is_finite() && (0.0..=2.0).contains(&o.price)) {
                return Err(BookError::OutOfRange);
            }
        }
        for b in &self.bids {
            if b.usv as usize >= self.usvs.len() {
                return Err(BookError::BadIndex);
            }
            if !(fraction_ok(b.cpu) && fraction_ok(b.mem) && fraction_ok(b.battery)) {
                return Err(BookError::OutOfRange);
            }
        }
        Ok(())
    }
}

/// The capacity bids of one USV (IV-A-1): "several bids with decreasing values in order to
/// ensure that it is still able to execute the job". Bid `k` offers the free resources minus
/// `k` average jobs (`step`), and is published while it still covers the smallest job
/// (`smallest`), at most [`MAX_BIDS_PER_USV`].
pub fn capacity_bids(
    usv: FleetIndex,
    status: &UsvStatus,
    step: Needs,
    smallest: Needs,
) -> Vec<Bid, MAX_BIDS_PER_USV> {
    let mut bids = Vec::new();
    let free_cpu = 1.0 - status.cpu_used;
    let free_mem = 1.0 - status.mem_used;
    for k in 0..MAX_BIDS_PER_USV {
        let cpu = free_cpu - k as f64 * step.cpu;
        let mem = free_mem - k as f64 * step.mem;
        if cpu + FIT_EPS < smallest.cpu || mem + FIT_EPS < smallest.mem {
            break;
        }
        let bid = Bid {
            usv,
            rank: k as u8,
            cpu: clamp(cpu),
            mem: clamp(mem),
            battery: status.battery,
        };
        if bids.push(bid).is_err() {
            break;
        }
    }
    bids
}

fn clamp(x: f64) -> f64 {
    crate::area::clamp01(x)
}

/// What became of one task of the book.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum TaskStatus {
    /// Kept and staffed: it runs.
    Staffed,
    /// Kept but left with fewer than `min_workers` workers: cancelled.
    Cancelled,
    /// Removed by the action's count for its type.
    DisqualifiedCount,
    /// Removed because its server's battery is below its listing's threshold.
    DisqualifiedBattery,
}

/// The result for one task.
#[derive(Clone, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct TaskOutcome {
    /// What happened to it.
    pub status: TaskStatus,
    /// The USVs that run its worker jobs (empty unless staffed).
    pub workers: Vec<FleetIndex, MAX_WORKERS>,
}

/// The auction's result: one outcome per task of the book, in book order.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Allocation {
    /// Outcome of `book.tasks[i]`.
    pub tasks: Vec<TaskOutcome, MAX_TASKS>,
}

impl Allocation {
    /// How many tasks ended with `status`.
    pub fn count(&self, status: TaskStatus) -> usize {
        self.tasks.iter().filter(|t| t.status == status).count()
    }
}

/// Resolution of the auction's sort keys: prices and bid values are compared in millionths.
pub const SORT_RESOLUTION: f64 = 1e6;

/// The key an offer's price or a bid's value sorts by: the value in millionths, rounded.
///
/// Prices and values are sums of Table VIII's shares (tenths and hundredths), and binary64
/// sums of equal amounts are not always equal: `0.2 + 0.4` is `0.6000000000000001` while
/// `0.35 + 0.25` is `0.6`. Sorted on the raw sums, set 2's exploration and search jobs
/// (0.2 + 0.4, 0.4 + 0.2) would outrank its path-planning and merging jobs (0.35 + 0.25,
/// 0.25 + 0.35) at every auction, and set 3's the reverse, though every worker job of
/// Table VIII costs 0.6: a rounding error would decide which tasks the market serves.
/// Rounded to millionths, equal prices tie and book order decides (docs/model.md, point 9).
/// NaN and out-of-range values map to the ends of `i64` (a saturating cast), never panic.
pub fn sort_key(x: f64) -> i64 {
    libm::round(x * SORT_RESOLUTION) as i64
}

/// Run the auction on `book` under `action`: filter, sort, match, cancel (module docs).
///
/// Never panics; indices that do not point into the book are skipped (a validated book has
/// none).
pub fn run_auction(book: &Book, action: &Action) -> Allocation {
    let mut alloc = Allocation::default();
    run_auction_into(book, action, &mut alloc);
    alloc
}

/// [`run_auction`] into `alloc`, which is cleared first: an [`Allocation`] is sized by the
/// build's capacity (8 KB at 256 USVs), and a simulator that keeps one buffer saves copying
/// it out at every auction.
pub fn run_auction_into(book: &Book, action: &Action, alloc: &mut Allocation) {
    // 1. Filter.
    filter_tasks(book, action, alloc);

    // 2. Sort offers (price desc, then task, then book order) and bids (value desc, then USV,
    //    rank, then book order), prices and values compared in millionths ([`sort_key`]),
    //    each key computed once per entry rather than at every comparison. Both buffers are
    //    sized by the build's capacity, so they stay here rather than be returned by value.
    // (price key, task, index in book.offers)
    let mut offers: Vec<(i64, FleetIndex, u16), MAX_OFFERS> = Vec::new();
    for (i, o) in book.offers.iter().enumerate() {
        let live = alloc
            .tasks
            .get(o.task as usize)
            .is_some_and(|t| t.status == TaskStatus::Cancelled);
        // Cannot fail: `offers` has the capacity of `book.offers`, MAX_OFFERS, and takes at
        // most one entry per offer of the book.
        if live && offers.push((sort_key(o.price), o.task, i as u16)).is_err() {
            break;
        }
    }
    offers.sort_unstable_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    // (value key, usv, rank, index in book.bids)
    let mut bids: Vec<(i64, FleetIndex, u8, usize), MAX_BIDS> = Vec::new();
    for (i, b) in book.bids.iter().enumerate() {
        // Cannot fail: `bids` has the capacity of `book.bids`, MAX_BIDS, one entry per bid.
        if bids.push((sort_key(b.value()), b.usv, b.rank, i)).is_err() {
            break;
        }
    }
    bids.sort_unstable_by(|a, b| {
        b.0.cmp(&a.0)
            .then(a.1.cmp(&b.1))
            .then(a.2.cmp(&b.2))
            .then(a.3.cmp(&b.3))
    });

    // 3. Match.
    match_offers(book, action, &offers, &mut bids, alloc);
    // 4. Cancel what is understaffed.
    cancel_understaffed(book, alloc);
}

/// Step 1, the filter: one outcome per task of the book, `DisqualifiedBattery` when its
/// server's battery is below its listing's threshold, else `DisqualifiedCount` past the
/// action's count for its type, else `Cancelled` until it is staffed.
fn filter_tasks(book: &Book, action: &Action, alloc: &mut Allocation) {
    alloc.tasks.clear();
    let mut kept_of_type = [0usize; 5];
    for t in &book.tasks {
        let server_battery = book.usvs.get(t.server as usize).map_or(0.0, |u| u.battery);
        let status = if server_battery + FIT_EPS < book.threshold(action, t.listing()) {
            TaskStatus::DisqualifiedBattery
        } else {
            let k = t.kind.entry_mut(&mut kept_of_type);
            match action.keep(t.kind) {
                Some(limit) if *k >= limit => TaskStatus::DisqualifiedCount,
                _ => {
                    *k += 1;
                    TaskStatus::Cancelled // until staffed
                }
            }
        };
        let outcome = TaskOutcome {
            status,
            workers: Vec::new(),
        };
        // Cannot fail: `alloc.tasks` has the capacity of `book.tasks`, MAX_TASKS, one outcome
        // per task of the book.
        if alloc.tasks.push(outcome).is_err() {
            break;
        }
    }
}

/// Step 3, the match: each offer, in `offers`' order, takes the first bid of `bids`' order
/// that passes the listing's threshold, is not the task's server nor one of its workers, is
/// not on a path when the job follows one, and still has room for the job. Taken bids are
/// removed from `bids`.
fn match_offers(
    book: &Book,
    action: &Action,
    offers: &[(i64, FleetIndex, u16)],
    bids: &mut Vec<(i64, FleetIndex, u8, usize), MAX_BIDS>,
    alloc: &mut Allocation,
) {
    // Per-USV tables cover exactly the fleet: a bid naming a USV outside it finds no entry
    // and is skipped (found by fuzzing, shared/tests/fuzz_regressions.rs).
    let fleet = book.usvs.len();
    let mut free_all: [(f64, f64); MAX_USVS] = [(0.0, 0.0); MAX_USVS];
    let mut path_all = [false; MAX_USVS];
    for ((f, p), u) in free_all
        .iter_mut()
        .zip(path_all.iter_mut())
        .zip(book.usvs.iter())
    {
        *f = (1.0 - u.cpu_used, 1.0 - u.mem_used);
        *p = u.on_path;
    }
    let free = free_all.get_mut(..fleet).unwrap_or(&mut []);
    let on_path = path_all.get_mut(..fleet).unwrap_or(&mut []);
    // A taken bid leaves `bids`, so each offer scans only the free ones: the bids, and the
    // order, of a scan over all of them that skips the taken ones (which was most of an
    // auction's time).
    for &(_, task, _) in offers {
        let Some(req) = book.tasks.get(task as usize) else {
            continue;
        };
        let threshold = book.threshold(action, req.listing());
        let moves = req.kind.moves() && book.workers_follow_path;
        let Some(outcome) = alloc.tasks.get_mut(task as usize) else {
            continue;
        };
        if outcome.workers.is_full() {
            continue;
        }
        let fits = |bi: usize| {
            let Some(b) = book.bids.get(bi) else {
                return false;
            };
            if b.battery + FIT_EPS < threshold
                || b.usv == req.server
                || outcome.workers.contains(&b.usv)
            {
                return false;
            }
            let (Some(&path), Some(room)) = (on_path.get(b.usv as usize), free.get(b.usv as usize))
            else {
                return false;
            };
            !(moves && path || room.0 + FIT_EPS < req.needs.cpu || room.1 + FIT_EPS < req.needs.mem)
        };
        let Some(pos) = bids.iter().position(|&(.., bi)| fits(bi)) else {
            continue;
        };
        let Some(b) = bids.get(pos).and_then(|&(.., bi)| book.bids.get(bi)) else {
            continue;
        };
        // Cannot fail: `outcome.workers` was not full (checked above). Were it full, the bid
        // would stay free and the room untouched.
        if outcome.workers.push(b.usv).is_err() {
            continue;
        }
        if let (Some(path), Some(room)) = (
            on_path.get_mut(b.usv as usize),
            free.get_mut(b.usv as usize),
        ) {
            room.0 -= req.needs.cpu;
            room.1 -= req.needs.mem;
            *path |= moves;
        }
        bids.remove(pos);
    }
}

/// Step 4, the cancel: a task left with fewer than `min_workers` workers (or none) is
/// cancelled and loses them; the others are staffed.
fn cancel_understaffed(book: &Book, alloc: &mut Allocation) {
    for t in alloc.tasks.iter_mut() {
        if t.status == TaskStatus::Cancelled {
            if t.workers.len() >= book.min_workers as usize && !t.workers.is_empty() {
                t.status = TaskStatus::Staffed;
            } else {
                t.workers.clear();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn usv(battery: f64, cpu: f64) -> UsvStatus {
        UsvStatus {
            battery,
            cpu_used: cpu,
            mem_used: cpu,
            on_path: false,
        }
    }

    fn book_with(usvs: &[UsvStatus], tasks: &[(TaskType, FleetIndex)], min_workers: u8) -> Book {
        let mut b = Book::new(Area::new(0.0, 0.0), 0, 100, min_workers);
        let step = Needs { cpu: 0.3, mem: 0.3 };
        for (i, u) in usvs.iter().enumerate() {
            b.usvs.push(*u).unwrap();
            for bid in capacity_bids(i as FleetIndex, u, step, step) {
                b.bids.push(bid).unwrap();
            }
        }
        for (k, &(kind, server)) in tasks.iter().enumerate() {
            b.tasks
                .push(TaskRequest {
                    kind,
                    server,
                    needs: step,
                })
                .unwrap();
            for _ in 0..5 {
                b.offers
                    .push(Offer {
                        task: k as FleetIndex,
                        price: 0.6,
                    })
                    .unwrap();
            }
        }
        b
    }

    #[test]
    fn reset_is_new() {
        let mut b = book_with(&[usv(0.5, 0.1), usv(0.9, 0.2)], &[(TaskType::Search, 1)], 3);
        b.running = [1, 2, 3, 4, 5];
        b.workers_follow_path = true;
        b.relative_thresholds = false;
        let area = Area::new(0.4, 0.3);
        b.reset(area, 7, 90, 2);
        assert_eq!(b, Book::new(area, 7, 90, 2));
    }

    #[test]
    fn bids_decrease_by_the_mean_job() {
        // Free 0.9 / 0.9 with steps of 0.3: bids 0.9, 0.6, 0.3 (a fourth, 0.0, covers nothing).
        let bids = capacity_bids(
            4,
            &usv(0.5, 0.1),
            Needs { cpu: 0.3, mem: 0.3 },
            Needs { cpu: 0.3, mem: 0.3 },
        );
        let values: [f64; 3] = [bids[0].cpu, bids[1].cpu, bids[2].cpu];
        assert_eq!(bids.len(), 3);
        assert!(
            (values[0] - 0.9).abs() < 1e-12
                && (values[1] - 0.6).abs() < 1e-12
                && (values[2] - 0.3).abs() < 1e-12
        );
        assert!(bids.iter().all(|b| b.usv == 4 && b.battery == 0.5));
    }

    #[test]
    fn matching_by_hand() {
        // USV 0 serves a search task; USVs 1..3 are free (3 bids each of 0.3-jobs), USV 0 has
        // 0.1 in use. Offers: 5 jobs. Sorted bids: USV 1, 2, 3 rank 0 (value 2.0), USV 0 rank 0
        // (1.8), ... The task takes one job from each of USVs 1, 2, 3 (a USV works at most once
        // per task) and none from its own server: 3 workers.
        let usvs = [usv(1.0, 0.1), usv(1.0, 0.0), usv(1.0, 0.0), usv(1.0, 0.0)];
        let book = book_with(&usvs, &[(TaskType::Search, 0)], 3);
        book.validate().unwrap();
        let alloc = run_auction(&book, &Action::KEEP_ALL);
        assert_eq!(alloc.tasks[0].status, TaskStatus::Staffed);
        assert_eq!(&alloc.tasks[0].workers[..], &[1, 2, 3]);
        // With min_workers = 4 the same task is cancelled.
        let book = book_with(&usvs, &[(TaskType::Search, 0)], 4);
        let alloc = run_auction(&book, &Action::KEEP_ALL);
        assert_eq!(alloc.tasks[0].status, TaskStatus::Cancelled);
        assert!(alloc.tasks[0].workers.is_empty());
    }

    /// Table VIII's worker jobs all cost 0.6, but `0.35 + 0.25` and `0.2 + 0.4` differ in
    /// binary64. Book: a path-planning task (0.35 / 0.25, book index 0) then an exploration
    /// task (0.2 / 0.4, index 1), each wanting one worker; one bidder with room for one job.
    /// Equal prices tie and book order decides: the path-planning task is staffed. (Sorted on
    /// the raw sums the exploration task, priced 0.6000000000000001, would take the room.)
    #[test]
    fn equal_prices_tie_whatever_their_rounding() {
        assert_ne!(0.35_f64 + 0.25, 0.2_f64 + 0.4);
        assert_eq!(sort_key(0.35 + 0.25), sort_key(0.2 + 0.4));
        assert_eq!(sort_key(0.6), 600_000);
        assert_eq!(sort_key(f64::NAN), 0);
        assert_eq!(sort_key(f64::INFINITY), i64::MAX);

        let mut b = Book::new(Area::new(0.0, 0.0), 0, 100, 1);
        // USV 2 is the only bidder: 0.5 CPU and 0.5 memory free, room for one job of either.
        for _ in 0..2 {
            b.usvs.push(usv(1.0, 1.0)).unwrap();
        }
        b.usvs.push(usv(1.0, 0.5)).unwrap();
        let bid = Bid {
            usv: 2,
            rank: 0,
            cpu: 0.5,
            mem: 0.5,
            battery: 1.0,
        };
        b.bids.push(bid).unwrap();
        let jobs = [
            (TaskType::PathPlanning, 0, 0.35, 0.25),
            (TaskType::Exploration, 1, 0.2, 0.4),
        ];
        for (k, &(kind, server, cpu, mem)) in jobs.iter().enumerate() {
            let needs = Needs { cpu, mem };
            b.tasks
                .push(TaskRequest {
                    kind,
                    server,
                    needs,
                })
                .unwrap();
            b.offers
                .push(Offer {
                    task: k as FleetIndex,
                    price: cpu + mem,
                })
                .unwrap();
        }
        b.validate().unwrap();
        let alloc = run_auction(&b, &Action::KEEP_ALL);
        assert_eq!(alloc.tasks[0].status, TaskStatus::Staffed);
        assert_eq!(&alloc.tasks[0].workers[..], &[2]);
        assert_eq!(alloc.tasks[1].status, TaskStatus::Cancelled);
    }

    #[test]
    fn filter_by_count_and_battery() {
        let usvs = [
            usv(0.15, 0.1),
            usv(0.9, 0.1),
            usv(0.9, 0.1),
            usv(0.9, 0.0),
            usv(0.9, 0.0),
            usv(0.25, 0.0),
        ];
        let tasks = [
            (TaskType::Exploration, 0),
            (TaskType::Exploration, 1),
            (TaskType::Exploration, 2),
        ];
        let mut book = book_with(&usvs, &tasks, 1);
        book.relative_thresholds = false;
        // Moving threshold 0.2: the task of USV 0 (battery 0.15) is out. Keep one exploration:
        // the task of USV 1 stays, USV 2's is disqualified by count.
        let action = Action::new([2, 0, 1, 6, 6, 6, 5]).unwrap();
        let alloc = run_auction(&book, &action);
        let st: [TaskStatus; 3] = [
            alloc.tasks[0].status,
            alloc.tasks[1].status,
            alloc.tasks[2].status,
        ];
        assert_eq!(
            st,
            [
                TaskStatus::DisqualifiedBattery,
                TaskStatus::Staffed,
                TaskStatus::DisqualifiedCount
            ]
        );
        // Workers of the kept task pass the threshold too: USV 0 (0.15) never works it, and
        // USV 5 (0.25) does.
        let w = &alloc.tasks[1].workers;
        assert!(
            !w.contains(&0) && !w.contains(&1) && w.contains(&5),
            "{w:?}"
        );
        assert_eq!(alloc.count(TaskStatus::Staffed), 1);
        // Relative to the fleet's mean battery (4.0 / 6 here), level 2 is 0.133: USV 0 (0.15)
        // passes and its task is kept; level 4 (0.267) excludes USV 5 (0.25) as a worker.
        book.relative_thresholds = true;
        assert!((book.mean_battery() - 4.0 / 6.0).abs() < 1e-12);
        let alloc = run_auction(&book, &action);
        assert_eq!(alloc.tasks[0].status, TaskStatus::Staffed);
        let action = Action::new([4, 0, 6, 6, 6, 6, 5]).unwrap();
        let alloc = run_auction(&book, &action);
        assert!(alloc.tasks.iter().all(|t| !t.workers.contains(&5)));
    }

    #[test]
    fn malformed_books_are_rejected_not_panicked_on() {
        let usvs = [usv(1.0, 0.0), usv(1.0, 0.0)];
        let mut book = book_with(&usvs, &[(TaskType::Search, 0)], 1);
        book.offers[0].task = 9;
        assert_eq!(book.validate(), Err(BookError::BadIndex));
        let _ = run_auction(&book, &Action::KEEP_ALL); // still no panic
        let mut book = book_with(&usvs, &[(TaskType::Search, 0)], 1);
        book.bids[0].usv = 7;
        assert_eq!(book.validate(), Err(BookError::BadIndex));
        let _ = run_auction(&book, &Action::KEEP_ALL);
        let mut book = book_with(&usvs, &[(TaskType::Search, 0)], 1);
        book.usvs[1].battery = f64::NAN;
        assert_eq!(book.validate(), Err(BookError::OutOfRange));
        let _ = run_auction(&book, &Action::KEEP_ALL);
        let empty = Book::new(Area::new(0.0, 0.0), 0, 1, 1);
        assert_eq!(empty.validate(), Err(BookError::NoUsv));
        assert!(run_auction(&empty, &Action::KEEP_ALL).tasks.is_empty());
    }
}
