//! An auction [`Book`] and an [`Action`] from the fuzz input, and the invariants every
//! auction must keep.
//!
//! # Input layout (read with [`Reader`], so every input is some book)
//!
//! ```text
//! action      7 x u8      levels; out-of-range levels are tried with Action::new, then
//!                         taken modulo SUB_ACTIONS
//! flags       u8          bit 0 workers_follow_path, bit 1 relative_thresholds
//! min_workers u8          raw (above MAX_WORKERS is a malformed book)
//! iteration   u32, max_iterations u32, running 5 x u8 (raw)
//! area        7 x value   H, D, E, S, R, Np, Nm
//! usvs        count(MAX_USVS)   then per USV: battery, cpu_used, mem_used (values), on_path u8
//! tasks       count(MAX_TASKS)  then per task: kind u8 (% 5), server index(usvs), cpu, mem
//! offers      count(MAX_OFFERS) then per offer: task index(tasks), price value on scale 2
//! bids        count(MAX_BIDS)   then per bid: usv index(usvs), rank u8, cpu, mem, battery
//! ```
//!
//! `value`, `index` and `count` are [`Reader::value`], [`Reader::index`] and
//! [`Reader::count`]: values are mostly fractions but can be NaN, infinite or out of range,
//! indices are mostly in range but can point past the end, and an all-ones count fills a
//! vector to its compile-time capacity.

use robocluster_shared::action::{Action, Listing, DIMS, SUB_ACTIONS};
use robocluster_shared::area::Area;
use robocluster_shared::auction::{
    Allocation, Bid, Book, Offer, TaskRequest, TaskStatus, UsvStatus, FIT_EPS, MAX_BIDS,
    MAX_OFFERS, MAX_TASKS,
};
use robocluster_shared::observation::{encode, STATE_LEN};
use robocluster_shared::settings::{FleetIndex, Needs, MAX_USVS};
use robocluster_shared::task::TaskType;

use crate::bytes::{Reader, Writer};

/// An action from seven raw levels: [`Action::new`] when they are in range, else each level
/// modulo its dimension's size. Also checks the round trips of the action's encodings.
pub fn action_from(levels: [u8; DIMS]) -> Action {
    let action = match Action::new(levels) {
        Ok(a) => a,
        Err(e) => {
            assert!(usize::from(e.dim) < DIMS, "{e:?}");
            let mut l = levels;
            for (x, &n) in l.iter_mut().zip(SUB_ACTIONS.iter()) {
                *x = (usize::from(*x) % n) as u8;
            }
            Action::new(l).expect("levels reduced modulo SUB_ACTIONS")
        }
    };
    assert_eq!(Action::from_joint_index(action.joint_index()), Some(action));
    let idx: Vec<usize> = action.levels().iter().map(|&l| usize::from(l)).collect();
    assert_eq!(Action::from_indices(&idx), Ok(action));
    action
}

/// Reads an action and a book (module docs for the layout).
pub fn read_book(r: &mut Reader<'_>) -> (Book, Action) {
    let action = action_from(r.array());
    let flags = r.u8();
    let min_workers = r.u8();
    let iteration = r.u32();
    let max_iterations = r.u32();
    let running = r.array::<5>();
    let area = Area {
        hazard: r.value(1.0),
        density: r.value(1.0),
        exploration: r.value(1.0),
        search: r.value(1.0),
        rescue: r.value(1.0),
        path_need: r.value(1.0),
        merge_need: r.value(1.0),
    };
    let mut book = Book::new(area, iteration, max_iterations, min_workers);
    book.running = running.map(FleetIndex::from);
    book.workers_follow_path = flags & 1 != 0;
    book.relative_thresholds = flags & 2 != 0;
    for _ in 0..r.count(MAX_USVS) {
        let u = UsvStatus {
            battery: r.value(1.0),
            cpu_used: r.value(1.0),
            mem_used: r.value(1.0),
            on_path: r.u8() & 1 != 0,
        };
        book.usvs.push(u).expect("count <= MAX_USVS");
    }
    for _ in 0..r.count(MAX_TASKS) {
        let kind = TaskType::from_index(usize::from(r.u8()) % 5).expect("index < 5");
        let server = FleetIndex::from(r.index(book.usvs.len()));
        let needs = Needs {
            cpu: r.value(1.0),
            mem: r.value(1.0),
        };
        let t = TaskRequest {
            kind,
            server,
            needs,
        };
        book.tasks.push(t).expect("count <= MAX_TASKS");
    }
    for _ in 0..r.count(MAX_OFFERS) {
        let o = Offer {
            task: FleetIndex::from(r.index(book.tasks.len())),
            price: r.value(2.0),
        };
        book.offers.push(o).expect("count <= MAX_OFFERS");
    }
    for _ in 0..r.count(MAX_BIDS) {
        let b = Bid {
            usv: FleetIndex::from(r.index(book.usvs.len())),
            rank: r.u8(),
            cpu: r.value(1.0),
            mem: r.value(1.0),
            battery: r.value(1.0),
        };
        book.bids.push(b).expect("count <= MAX_BIDS");
    }
    (book, action)
}

/// A fleet index or running count as the layout's one byte. The layout's indices are one
/// byte whatever `FleetIndex` is (u8 by default; u16 when the trainer's `fleet-256` is
/// unified in): [`Reader::index`] never returns more than 255, so every book read from bytes
/// converts back exactly; a larger value (a book built by hand for a wider fleet) is written
/// as 255, the layout's out-of-range index.
#[allow(clippy::useless_conversion)] // u8 -> u8 in the default build
fn byte(i: FleetIndex) -> u8 {
    u8::try_from(i).unwrap_or(u8::MAX)
}

/// Writes `book` and `action` in the layout [`read_book`] reads (for seeds).
pub fn write_book(w: &mut Writer, book: &Book, action: &Action) {
    w.raw(&action.levels());
    w.u8(u8::from(book.workers_follow_path) | (u8::from(book.relative_thresholds) << 1));
    w.u8(book.min_workers);
    w.u32(book.iteration);
    w.u32(book.max_iterations);
    w.raw(&book.running.map(byte));
    let a = &book.area;
    for x in [
        a.hazard,
        a.density,
        a.exploration,
        a.search,
        a.rescue,
        a.path_need,
        a.merge_need,
    ] {
        w.value(x, 1.0);
    }
    w.count(book.usvs.len(), MAX_USVS);
    for u in &book.usvs {
        w.value(u.battery, 1.0);
        w.value(u.cpu_used, 1.0);
        w.value(u.mem_used, 1.0);
        w.u8(u8::from(u.on_path));
    }
    w.count(book.tasks.len(), MAX_TASKS);
    for t in &book.tasks {
        w.u8(t.kind as u8);
        w.index(byte(t.server), book.usvs.len());
        w.value(t.needs.cpu, 1.0);
        w.value(t.needs.mem, 1.0);
    }
    w.count(book.offers.len(), MAX_OFFERS);
    for o in &book.offers {
        w.index(byte(o.task), book.tasks.len());
        w.value(o.price, 2.0);
    }
    w.count(book.bids.len(), MAX_BIDS);
    for b in &book.bids {
        w.index(byte(b.usv), book.usvs.len());
        w.u8(b.rank);
        w.value(b.cpu, 1.0);
        w.value(b.mem, 1.0);
        w.value(b.battery, 1.0);
    }
}

/// The state vector of any book: [`STATE_LEN`] finite values in `[0, 1]`, wrong lengths
/// rejected, and (up to float rounding) the same for the fleet listed in reverse order
/// (the module docs of `observation` promise invariance under permutation of the USVs).
pub fn check_observation(book: &Book) -> [f32; STATE_LEN] {
    let mut out = [f32::NAN; STATE_LEN];
    encode(book, &mut out).expect("a buffer of STATE_LEN");
    for (i, &x) in out.iter().enumerate() {
        assert!(
            x.is_finite() && (0.0..=1.0).contains(&x),
            "feature {i} = {x}"
        );
    }
    assert!(encode(book, &mut []).is_err());
    assert!(encode(book, &mut [0.0; STATE_LEN + 1]).is_err());

    let n = book.usvs.len();
    let flip = |i: FleetIndex| -> FleetIndex {
        if usize::from(i) < n {
            FleetIndex::try_from(n - 1 - usize::from(i)).expect("below the fleet's length")
        } else {
            i
        }
    };
    let mut rev = book.clone();
    rev.usvs.reverse();
    for t in rev.tasks.iter_mut() {
        t.server = flip(t.server);
    }
    for b in rev.bids.iter_mut() {
        b.usv = flip(b.usv);
    }
    let mut out_rev = [0.0f32; STATE_LEN];
    encode(&rev, &mut out_rev).expect("a buffer of STATE_LEN");
    for (i, (&a, &b)) in out.iter().zip(out_rev.iter()).enumerate() {
        assert!(
            (a - b).abs() <= 1e-5,
            "feature {i} changes when the fleet is reversed: {a} vs {b}"
        );
    }
    out
}

/// The invariants of [`run_auction`](robocluster_shared::auction::run_auction)'s result on
/// any book, and, for a book that passed [`Book::validate`] (`validated`), those that need
/// the book to be well formed.
///
/// Any book: one outcome per task; only staffed tasks have workers, at least `min_workers`
/// and at least one; no USV twice in a task; the server never its own worker; every worker
/// is a USV of the book; no more workers than the task has offers; kept tasks per type
/// within the action's count; thresholds finite in `[0, 0.8]`.
///
/// Validated books also: a task is disqualified by battery iff its server is below its
/// listing's threshold, and by count only once its type's quota is full; every worker has
/// a bid of its own above the threshold, no USV works more jobs than it has bids, no USV's
/// jobs exceed its free CPU or memory, and (when workers follow paths) no USV already on a
/// path works a moving task and none works two.
pub fn check_allocation(book: &Book, action: &Action, alloc: &Allocation, validated: bool) {
    assert_eq!(alloc.tasks.len(), book.tasks.len());
    let n = book.usvs.len();
    for listing in [Listing::Moving, Listing::Static] {
        let t = book.threshold(action, listing);
        assert!(t.is_finite() && (0.0..=0.8 + 1e-12).contains(&t), "{t}");
    }
    let mut offers_of = [0usize; 256];
    for o in &book.offers {
        offers_of[usize::from(o.task)] += 1;
    }
    let mut kept = [0usize; 5];
    let mut jobs = [0usize; MAX_USVS];
    let mut cpu = [0.0f64; MAX_USVS];
    let mut mem = [0.0f64; MAX_USVS];
    let mut moving = [0usize; MAX_USVS];
    for (i, (t, o)) in book.tasks.iter().zip(alloc.tasks.iter()).enumerate() {
        let k = t.kind as usize;
        let threshold = book.threshold(action, t.listing());
        match o.status {
            TaskStatus::Staffed => {
                assert!(!o.workers.is_empty(), "task {i} staffed without workers");
                assert!(
                    o.workers.len() >= usize::from(book.min_workers),
                    "task {i} staffed with {} < min_workers {}",
                    o.workers.len(),
                    book.min_workers
                );
            }
            _ => assert!(o.workers.is_empty(), "task {i} {:?} has workers", o.status),
        }
        if matches!(o.status, TaskStatus::Staffed | TaskStatus::Cancelled) {
            kept[k] += 1;
            if let Some(limit) = action.keep(t.kind) {
                assert!(kept[k] <= limit, "type {k} keeps {} > {limit}", kept[k]);
            }
        }
        assert!(
            o.workers.len() <= offers_of[i],
            "task {i}: more workers than offers"
        );
        for (j, &w) in o.workers.iter().enumerate() {
            assert!(!o.workers[..j].contains(&w), "task {i}: USV {w} twice");
            assert_ne!(w, t.server, "task {i}: the server is its own worker");
            // Found by this target: bids from USVs past the fleet were matched (fixed in
            // shared 9e318ca; fuzz/regressions/auction_book/out_of_fleet_worker*.bin).
            assert!(
                usize::from(w) < n,
                "task {i}: worker {w} not in the fleet of {n}"
            );
        }
        if !validated {
            continue;
        }
        let server_battery = book.usvs[usize::from(t.server)].battery;
        let below = server_battery + FIT_EPS < threshold;
        assert_eq!(
            o.status == TaskStatus::DisqualifiedBattery,
            below,
            "task {i}: server battery {server_battery}, threshold {threshold}, {:?}",
            o.status
        );
        if o.status == TaskStatus::DisqualifiedCount {
            assert_eq!(
                action.keep(t.kind),
                Some(kept[k]),
                "task {i} disqualified early"
            );
        }
        for &w in &o.workers {
            let w = usize::from(w);
            assert!(
                book.bids
                    .iter()
                    .any(|b| usize::from(b.usv) == w && b.battery + FIT_EPS >= threshold),
                "task {i}: worker {w} has no bid above the threshold {threshold}"
            );
            jobs[w] += 1;
            cpu[w] += t.needs.cpu;
            mem[w] += t.needs.mem;
            if t.kind.moves() && book.workers_follow_path {
                assert!(
                    !book.usvs[w].on_path,
                    "task {i}: worker {w} already on a path"
                );
                moving[w] += 1;
            }
        }
    }
    if !validated {
        return;
    }
    for (w, u) in book.usvs.iter().enumerate() {
        let bids = book.bids.iter().filter(|b| usize::from(b.usv) == w).count();
        assert!(jobs[w] <= bids, "USV {w}: {} jobs on {bids} bids", jobs[w]);
        let slack = 2.0 * FIT_EPS;
        assert!(
            cpu[w] <= 1.0 - u.cpu_used + slack && mem[w] <= 1.0 - u.mem_used + slack,
            "USV {w} over capacity: jobs need {} cpu / {} mem, free {} / {}",
            cpu[w],
            mem[w],
            1.0 - u.cpu_used,
            1.0 - u.mem_used
        );
        assert!(moving[w] <= 1, "USV {w} follows {} paths", moving[w]);
    }
}
