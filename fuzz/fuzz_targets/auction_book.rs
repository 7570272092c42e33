//! Fuzz target `auction_book`: arbitrary bytes as an auction book and an action, through
//! `Book::validate`, `observation::encode`, `run_auction` and the firmware's `Auctioneer`.
//! The checks are in `robocluster_fuzz::targets::auction_book`; docs/fuzzing.md.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| robocluster_fuzz::targets::auction_book(data));
