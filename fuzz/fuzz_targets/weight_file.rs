//! Fuzz target `weight_file`: arbitrary bytes as an int8 weight file, through
//! `robocluster_firmware::format::check`, `Model::load_into` and forward passes.
//! The checks are in `robocluster_fuzz::targets::weight_file`; docs/fuzzing.md.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| robocluster_fuzz::targets::weight_file(data));
