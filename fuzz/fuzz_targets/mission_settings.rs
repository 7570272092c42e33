//! Fuzz target `mission_settings`: arbitrary bytes as mission settings, a seed and a driver,
//! through `Settings::validate` and, if valid, a short `Mission` run.
//! The checks are in `robocluster_fuzz::targets::mission_settings`; docs/fuzzing.md.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| robocluster_fuzz::targets::mission_settings(data));
