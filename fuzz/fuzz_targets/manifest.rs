//! Fuzz target `manifest`: arbitrary bytes through the trainer's manifest parser (`robocluster_trainer::manifest::Manifest::parse`).
//! The checks are in `robocluster_fuzz::targets::manifest`; docs/fuzzing.md.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| robocluster_fuzz::targets::manifest(data));
