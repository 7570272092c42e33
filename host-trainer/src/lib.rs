//! # robocluster-trainer
//!
//! The host side of robocluster: runs the shared mission model, trains the learned
//! auctioneers with burn, evaluates every method, exports int8 weights and reproduces the
//! paper's experiments. The `robocluster` binary is a thin CLI over this library.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod demos;
pub mod eval;
pub mod export;
pub mod failover;
pub mod fault_spec;
pub mod fsutil;
pub mod learner_file;
pub mod manifest;
pub mod method;
pub mod mission_env;
pub mod plots;
pub mod policies;
pub mod protocol;
pub mod reproduce;
pub mod rl;
pub mod run_dir;
pub mod scaling;
pub mod settings_io;
pub mod static_search;
pub mod switch_search;
pub mod train;
