//! Replays every committed seed and regression input through the target bodies, on stable
//! and without libFuzzer: `cargo test --manifest-path fuzz/Cargo.toml`.
//!
//! A crash that `scripts/fuzz.sh` found goes to `fuzz/regressions/<target>/` (docs/fuzzing.md)
//! and is replayed here, and by every later fuzzing run, from then on.

use std::fs;
use std::path::Path;

use robocluster_firmware::format;
use robocluster_fuzz::book::read_book;
use robocluster_fuzz::bytes::Reader;
use robocluster_fuzz::settings::read_settings;
use robocluster_fuzz::targets;
use robocluster_shared::settings::MAX_USVS;

/// The fleet capacity the committed auction-book seeds were written at (the firmware's book).
const SEEDS_MAX_USVS: usize = 32;

/// Every file under `fuzz/<kind>/<target>/` (none if the directory does not exist).
fn inputs(kind: &str, target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(kind)
        .join(target);
    let Ok(entries) = fs::read_dir(&dir) else {
        return Vec::new();
    };
    let mut out: Vec<(String, Vec<u8>)> = entries
        .filter_map(Result::ok)
        .filter(|e| e.path().is_file())
        .map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            (name, fs::read(e.path()).expect("read an input"))
        })
        .filter(|(name, _)| !name.starts_with('.') && !name.ends_with(".md"))
        .collect();
    out.sort();
    out
}

fn replay(target: &str, body: fn(&[u8])) -> usize {
    let mut n = 0;
    for kind in ["seeds", "regressions"] {
        for (name, bytes) in inputs(kind, target) {
            eprintln!("{kind}/{target}/{name}");
            body(&bytes);
            n += 1;
        }
    }
    n
}

#[test]
fn weight_file_seeds_and_regressions() {
    assert!(replay("weight_file", targets::weight_file) > 0, "no seeds");
    for (name, bytes) in inputs("seeds", "weight_file") {
        assert!(
            format::check(&bytes).is_ok(),
            "seed {name} is not a valid file"
        );
    }
}

#[test]
fn auction_book_seeds_and_regressions() {
    assert!(
        replay("auction_book", targets::auction_book) > 0,
        "no seeds"
    );
    // The seeds written from missions decode to valid books (the fractions are rounded).
    // They were written at the firmware's capacity (examples/make_seeds.rs, MAX_USVS = 32):
    // under a wider fleet (the trainer's `fleet-256`, feature `trainer`) a count of all ones
    // means another book, so their validity is checked only at that capacity; the replay
    // above (no panic on any input) holds at every capacity.
    if MAX_USVS != SEEDS_MAX_USVS {
        return;
    }
    for (name, bytes) in inputs("seeds", "auction_book") {
        let (book, _) = read_book(&mut Reader::new(&bytes));
        assert_eq!(
            book.validate().is_ok(),
            !name.starts_with("malformed"),
            "seed {name}"
        );
    }
}

#[test]
fn mission_settings_seeds_and_regressions() {
    assert!(
        replay("mission_settings", targets::mission_settings) > 0,
        "no seeds"
    );
    for (name, bytes) in inputs("seeds", "mission_settings") {
        let s = read_settings(&mut Reader::new(&bytes));
        if let Err(e) = s.validate() {
            panic!("seed {name}: {e}");
        }
    }
}

#[cfg(feature = "trainer")]
#[test]
fn learner_file_seeds_and_regressions() {
    assert!(
        replay("learner_file", targets::learner_file) > 0,
        "no seeds"
    );
    use robocluster_shared::settings::{Settings, TaskSet};
    use robocluster_trainer::train::{LearnerKind, TrainPlan};
    for (name, bytes) in inputs("seeds", "learner_file") {
        let mut plan = TrainPlan::new(
            LearnerKind::Bdq,
            Settings::paper(TaskSet::Set1).validate().unwrap(),
            4,
            0,
        );
        let text = String::from_utf8(bytes).expect("a text seed");
        let ok = robocluster_trainer::learner_file::apply(&mut plan, &text).is_ok();
        let bad = name.starts_with("typo") || name.starts_with("non_finite");
        assert_eq!(ok, !bad, "seed {name}");
    }
}

#[cfg(feature = "trainer")]
#[test]
fn manifest_seeds_and_regressions() {
    assert!(replay("manifest", targets::manifest) > 0, "no seeds");
    for (name, bytes) in inputs("seeds", "manifest") {
        let parsed = robocluster_trainer::manifest::Manifest::parse(&bytes);
        assert!(parsed.is_ok(), "seed {name}: {parsed:?}");
    }
}

#[test]
fn degenerate_inputs() {
    for data in [&[][..], &[0], &[0xFF; 64], &[0x00; 4096]] {
        targets::weight_file(data);
        targets::auction_book(data);
        targets::mission_settings(data);
        #[cfg(feature = "trainer")]
        {
            targets::learner_file(data);
            targets::manifest(data);
        }
    }
}
