//! Fuzz target `learner_file`: arbitrary bytes through the trainer's learner-file parser (`robocluster_trainer::learner_file::apply`).
//! The checks are in `robocluster_fuzz::targets::learner_file`; docs/fuzzing.md.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| robocluster_fuzz::targets::learner_file(data));
