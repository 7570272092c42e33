//! # robocluster-shared
//!
//! The mission model of Gautier, Laurent and Diguet, *Deep Q-Learning-based Dynamic
//! Management of a Robotic Cluster* (IEEE T-ASE, 2022), as one `no_std` crate that the host
//! trainer and the on-board firmware both build. One model, two targets.
//!
//! The layers, bottom up (each module names the table or equation it implements):
//!
//! | module | paper | what |
//! |---|---|---|
//! | [`rng`] | — | a seeded generator with the same bits on every target |
//! | [`settings`] | Tables VI, VIII | fixed parameters, task sets, and every open choice |
//! | [`area`] | Table I, eqs. 8-10 | the area, the needs Np and Nm, the penalty |
//! | [`task`] | Tables III, IV | task types, which task a USV starts, what a task does |
//! | [`energy`] | eqs. 11, 12 | power of a USV |
//! | [`action`] | IV-B | the 7-dimension action grid (9 x 9 x 7 x 7 x 7 x 7 x 6) |
//! | [`auction`] | IV-A | the book, the filter, the double-auction matching |
//! | [`faults`] | III-A-2 | fault injection: auctioneer failure and backup, lost messages |
//! | [`mission`] | III-A-3, VI | the iteration loop, the Market and Local baselines, metrics |
//! | [`observation`] | IV-B | the state vector, built from the auction book |
//!
//! Nothing here allocates, panics on input, or uses floating-point functions from `std`:
//! transcendental functions come from `libm`, so x86-64 and aarch64 give the same bits.
#![no_std]
#![forbid(unsafe_code)]
#![deny(missing_docs)]
// Nothing outside the tests may panic on an input: each exception below carries a comment
// proving it cannot fire (as in the firmware).
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing
    )
)]

pub mod action;
pub mod area;
pub mod auction;
pub mod energy;
pub mod faults;
pub mod mission;
pub mod observation;
pub mod rng;
pub mod settings;
pub mod task;
