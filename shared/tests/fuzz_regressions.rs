//! Regressions found by fuzzing (`scripts/fuzz.sh`, target `auction_book`; docs/fuzzing.md).
//!
//! Each test is a hand-reduced form of a fuzzer input. A test marked `#[ignore]` reproduces
//! a finding that is not fixed yet: it fails today, run it with
//! `cargo test -p robocluster-shared --test fuzz_regressions -- --ignored`, and drop the
//! `#[ignore]` with the fix.

use robocluster_shared::action::Action;
use robocluster_shared::area::Area;
use robocluster_shared::auction::{
    run_auction, Bid, Book, BookError, Offer, TaskRequest, TaskStatus, UsvStatus,
};
use robocluster_shared::settings::Needs;
use robocluster_shared::task::TaskType;

/// One USV serving a task whose worker jobs need nothing, and one bid from USV 5, which is
/// not in the fleet (the book is malformed: `validate` says `BadIndex`).
fn book_with_bid_from_outside_the_fleet() -> Book {
    let mut book = Book::new(Area::new(0.0, 0.0), 0, 100, 1);
    book.usvs
        .push(UsvStatus {
            battery: 1.0,
            cpu_used: 0.0,
            mem_used: 0.0,
            on_path: false,
        })
        .unwrap();
    book.tasks
        .push(TaskRequest {
            kind: TaskType::Search,
            server: 0,
            needs: Needs { cpu: 0.0, mem: 0.0 },
        })
        .unwrap();
    book.offers
        .push(Offer {
            task: 0,
            price: 0.0,
        })
        .unwrap();
    book.bids
        .push(Bid {
            usv: 5,
            rank: 0,
            cpu: 1.0,
            mem: 1.0,
            battery: 1.0,
        })
        .unwrap();
    book
}

/// Found by `auction_book` (fuzz/regressions/auction_book/out_of_fleet_worker*.bin).
///
/// `run_auction` documents that "indices that do not point into the book are skipped", but
/// a bid whose `usv` lies past the fleet yet below `MAX_USVS` is matched: the matching's
/// per-USV tables (`free`, `on_path`) have `MAX_USVS` entries, not `book.usvs.len()`, and
/// the missing USV's free room is `(0, 0)`, which a job of zero needs fits (and a job of
/// negative needs, the second regression input, then gives it room for any other job).
/// The task is then staffed by USV 5 of a one-USV fleet. Validated books are not affected
/// (`validate` rejects the bid), so neither the mission nor the firmware's `Auctioneer` is.
/// Fixed: the matching's tables now cover exactly the fleet.
#[test]
fn a_bid_from_outside_the_fleet_is_skipped() {
    let book = book_with_bid_from_outside_the_fleet();
    assert_eq!(book.validate(), Err(BookError::BadIndex));
    let alloc = run_auction(&book, &Action::KEEP_ALL);
    let out = &alloc.tasks[0];
    assert!(
        out.workers.iter().all(|&w| (w as usize) < book.usvs.len()),
        "worker outside the fleet: {:?} ({:?})",
        out.workers,
        out.status
    );
}

/// The same book with the bid's USV in the fleet's range is rejected differently and never
/// staffs the task with its own server (guards the reduction above).
#[test]
fn the_server_never_works_its_own_task() {
    let mut book = book_with_bid_from_outside_the_fleet();
    book.bids[0].usv = 0;
    assert_eq!(book.validate(), Ok(()));
    let alloc = run_auction(&book, &Action::KEEP_ALL);
    assert_eq!(alloc.tasks[0].status, TaskStatus::Cancelled);
    assert!(alloc.tasks[0].workers.is_empty());
}
