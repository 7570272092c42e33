//! Writes the seed corpora of `fuzz/seeds/` (committed; rerun after a change of the formats):
//!
//! ```text
//! cargo run --manifest-path fuzz/Cargo.toml --example make_seeds
//! ```
//!
//! * `weight_file/`: small valid int8 networks ([`robocluster_fuzz::nets::seed_files`]);
//! * `auction_book/`: books that real missions opened (three task sets, 20 and 32 USVs), one
//!   filled to every capacity, and two malformed ones, each with an action;
//! * `mission_settings/`: the paper's settings for the three task sets and variants, with
//!   each of the three drivers.

use std::fs;
use std::path::Path;

use robocluster_fuzz::book::write_book;
use robocluster_fuzz::bytes::Writer;
use robocluster_fuzz::nets;
use robocluster_fuzz::settings::write_settings;
use robocluster_shared::action::Action;
use robocluster_shared::auction::{
    Bid, Book, Offer, TaskRequest, UsvStatus, MAX_BIDS, MAX_BIDS_PER_USV, MAX_OFFERS, MAX_TASKS,
};
use robocluster_shared::mission::{Market, Mission, Mode, Policy};
use robocluster_shared::settings::{FleetIndex, Needs, Settings, TaskSet, MAX_USVS, MAX_WORKERS};
use robocluster_shared::task::TaskType;

fn write(dir: &Path, name: &str, bytes: &[u8]) {
    fs::create_dir_all(dir).expect("create the seed directory");
    let path = dir.join(name);
    fs::write(&path, bytes).expect("write a seed");
    println!("{} ({} bytes)", path.display(), bytes.len());
}

fn book_bytes(book: &Book, action: &Action) -> Vec<u8> {
    let mut w = Writer::new();
    write_book(&mut w, book, action);
    w.bytes
}

/// The book a mission opens at its `auction`-th auction (Market before it).
fn mission_book(settings: &Settings, seed: u64, auction: u32) -> Book {
    let settings = settings.validate().expect("valid settings");
    let mut m = Mission::new(&settings, seed, Mode::Distributed);
    let mut market = Market::default();
    for _ in 1..auction {
        let a = market.decide(m.open_auction());
        m.close_auction(&a);
    }
    m.open_auction().clone()
}

/// A valid book with every vector at its capacity.
fn full_book() -> Book {
    let mut area = robocluster_shared::area::Area::new(0.2, 0.1);
    area.exploration = 0.6;
    area.search = 0.4;
    area.rescue = 0.2;
    area.path_need = 0.3;
    area.merge_need = 0.1;
    let mut book = Book::new(area, 100, 1000, 2);
    book.workers_follow_path = true;
    for i in 0..MAX_USVS {
        let f = i as f64 / MAX_USVS as f64;
        book.usvs
            .push(UsvStatus {
                battery: 1.0 - f * 0.9,
                cpu_used: (f * 0.5 * 10.0).round() / 10.0,
                mem_used: 0.1,
                on_path: i % 5 == 0,
            })
            .unwrap();
    }
    for t in 0..MAX_TASKS {
        book.tasks
            .push(TaskRequest {
                kind: TaskType::ALL[t % 5],
                server: t as FleetIndex,
                needs: Needs { cpu: 0.3, mem: 0.2 },
            })
            .unwrap();
        for _ in 0..MAX_WORKERS {
            book.offers
                .push(Offer {
                    task: t as FleetIndex,
                    price: 0.5,
                })
                .unwrap();
        }
    }
    for u in 0..MAX_USVS {
        for k in 0..MAX_BIDS_PER_USV {
            let free = 0.9 - 0.15 * k as f64;
            book.bids
                .push(Bid {
                    usv: u as FleetIndex,
                    rank: k as u8,
                    cpu: free,
                    mem: free,
                    battery: book.usvs[u].battery,
                })
                .unwrap();
        }
    }
    assert_eq!(book.offers.len(), MAX_OFFERS);
    assert_eq!(book.bids.len(), MAX_BIDS);
    book.validate().expect("the full book is valid");
    book
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("seeds");

    let dir = root.join("weight_file");
    for (name, bytes) in nets::seed_files() {
        write(&dir, name, &bytes);
    }

    let dir = root.join("auction_book");
    let set1 = Settings::paper(TaskSet::Set1);
    let mut set2 = Settings::paper(TaskSet::Set2);
    set2.workers_follow_path = true;
    let mut set3 = Settings::paper(TaskSet::Set3);
    set3.usvs = MAX_USVS;
    set3.relative_thresholds = false;
    let cautious = Action::new([3, 2, 2, 3, 1, 1, 1]).unwrap();
    let strict = Action::new([8, 8, 0, 6, 0, 6, 0]).unwrap();
    let books = [
        (
            "set1_first_auction.bin",
            mission_book(&set1, 1, 1),
            Action::KEEP_ALL,
        ),
        ("set1_auction_30.bin", mission_book(&set1, 2, 30), cautious),
        (
            "set2_follow_path_auction_12.bin",
            mission_book(&set2, 3, 12),
            Action::KEEP_ALL,
        ),
        (
            "set3_32usvs_absolute_auction_8.bin",
            mission_book(&set3, 4, 8),
            strict,
        ),
        ("full_capacity.bin", full_book(), Action::KEEP_ALL),
    ];
    for (name, book, action) in &books {
        book.validate().expect("a mission's book is valid");
        write(&dir, name, &book_bytes(book, action));
    }
    let mut nan = books[0].1.clone();
    nan.usvs[1].battery = f64::NAN;
    nan.bids[0].cpu = f64::INFINITY;
    write(
        &dir,
        "malformed_nan.bin",
        &book_bytes(&nan, &Action::KEEP_ALL),
    );
    let mut bad = books[1].1.clone();
    if let Some(t) = bad.tasks.first_mut() {
        t.server = 200;
    }
    if let Some(o) = bad.offers.last_mut() {
        o.task = 255;
    }
    bad.min_workers = 9;
    write(&dir, "malformed_indices.bin", &book_bytes(&bad, &cautious));

    let dir = root.join("mission_settings");
    let mut local = Settings::paper(TaskSet::Set2);
    local.usvs = 8;
    let variants = [
        ("paper_set1_market.bin", set1, 0u8, 11u64),
        ("paper_set2_follow_path_actions.bin", set2, 1, 12),
        ("set3_32usvs_absolute_actions.bin", set3, 1, 13),
        ("set2_8usvs_local.bin", local, 2, 14),
    ];
    for (name, s, driver, seed) in variants {
        let mut w = Writer::new();
        write_settings(&mut w, &s);
        w.u64(seed);
        w.u8(driver);
        // Actions for the Actions driver: a cycle of a few points of the grid.
        for k in 0..24u8 {
            w.raw(&[k % 9, (k * 5) % 9, k % 7, 6, (k * 3) % 7, 6, k % 6]);
        }
        write(&dir, name, &w.bytes);
    }
}
