//! # robocluster-fuzz
//!
//! The bodies of robocluster's libFuzzer targets and what they share. The targets in
//! `fuzz_targets/` are one line each (`fuzz_target!(|data| targets::weight_file(data))`), so
//! that the same code runs three ways:
//!
//! * under libFuzzer, instrumented: `scripts/fuzz.sh` or `cargo +nightly fuzz run TARGET`;
//! * on stable, replaying the committed seeds and regressions: `cargo test --manifest-path
//!   fuzz/Cargo.toml` (`tests/replay.rs`);
//! * from `examples/make_seeds.rs`, which writes the seed corpora of `fuzz/seeds/`.
//!
//! | module | what |
//! |---|---|
//! | [`bytes`] | the byte reader the targets decode their input with (and the writer of seeds) |
//! | [`nets`] | small valid int8 weight files, built from a seed (the firmware's test recipe) |
//! | [`book`] | an auction [`Book`](robocluster_shared::auction::Book) and an action from bytes; the allocation invariants |
//! | [`settings`] | mission [`Settings`](robocluster_shared::settings::Settings) from bytes |
//! | [`targets`] | the three target bodies: [`targets::weight_file`], [`targets::auction_book`], [`targets::mission_settings`] |
//!
//! Every check is an `assert!`: a violated invariant is a crash, and libFuzzer saves the input.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod book;
pub mod bytes;
pub mod nets;
pub mod settings;
pub mod targets;
