//! # robocluster-trainer
//!
//! The host side of robocluster: runs the shared mission model, trains the learned
//! auctioneers with burn, evaluates every method, exports int8 weights and reproduces the
//! paper's experiments. The `robocluster` binary is a thin CLI over this library.
//!
//! Feature `learn` (default) holds everything that needs burn, plots or the CLI: the learners
//! ([`rl`]'s networks), training, export, the reproduction. Without it the crate is the
//! simulation-and-evaluation core: [`mission_env`] (with MA-T's [`action_groups`]), [`eval`],
//! [`static_search`], [`switch_search`], [`settings_io`], [`failover`], [`fault_spec`] and
//! [`rl::env`], [`rl::replay`] (the Gymnasium package's dependency, built without burn).
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod action_groups;
#[cfg(feature = "learn")]
pub mod curves;
#[cfg(feature = "learn")]
pub mod demos;
pub mod eval;
#[cfg(feature = "learn")]
pub mod export;
pub mod failover;
pub mod fault_spec;
pub mod fsutil;
#[cfg(feature = "learn")]
pub mod learner_file;
#[cfg(feature = "learn")]
pub mod manifest;
#[cfg(feature = "learn")]
pub mod method;
pub mod mission_env;
#[cfg(feature = "learn")]
pub mod plots;
#[cfg(feature = "learn")]
pub mod policies;
#[cfg(feature = "learn")]
pub mod protocol;
#[cfg(feature = "learn")]
pub mod reproduce;
pub mod rl;
#[cfg(feature = "learn")]
pub mod run_dir;
#[cfg(feature = "learn")]
pub mod scaling;
pub mod settings_io;
pub mod static_search;
pub mod switch_search;
#[cfg(feature = "learn")]
pub mod train;
