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

/// The items of feature `learn`: each gets `#[cfg(feature = "learn")]`, written once here.
macro_rules! with_learn {
    ($($item:item)*) => { $( #[cfg(feature = "learn")] $item )* };
}

pub mod action_groups;
pub mod eval;
pub mod failover;
pub mod fault_spec;
pub mod fsutil;
pub mod mission_env;
pub mod rl;
pub mod settings_io;
pub mod static_search;
pub mod switch_search;

// Everything that needs burn, plots or the CLI.
with_learn! {
    // mimalloc as the allocator of every binary that learns: burn allocates and frees every
    // intermediate tensor of a learning step, and glibc's malloc returned the larger ones to
    // the kernel and faulted them back in at every step (docs/PERFORMANCE.md, "The
    // allocator").
    #[global_allocator]
    static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

    pub mod curves;
    pub mod demos;
    pub mod export;
    pub mod learner_file;
    pub mod manifest;
    pub mod method;
    pub mod plots;
    pub mod policies;
    pub mod protocol;
    pub mod reproduce;
    pub mod run_dir;
    pub mod scaling;
    pub mod train;
}
