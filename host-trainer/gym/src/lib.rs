//! # robocluster-gym
//!
//! The robocluster mission as a [Gymnasium](https://gymnasium.farama.org) environment, for
//! reinforcement-learning researchers working in Python. One step is one auction: the
//! observation is the 43-feature state vector of `robocluster_shared::observation`, the
//! action the 7-dimension `robocluster_shared::action::Action` (`MultiDiscrete([9, 9, 7, 7,
//! 7, 7, 6])`), the reward the learners' team reward (`robocluster_trainer::mission_env`).
//! Nothing of the model is computed here: the crate drives the trainer's `MissionEnv` over
//! the shared simulator, so a mission run from Python is bit for bit the mission
//! `robocluster evaluate` runs.
//!
//! - [`upstream`]: the one module that names the other crates' items;
//! - [`env`]: Gymnasium's episode rules (seeding, terminated and truncated, checked actions)
//!   and the vectorized form (rayon);
//! - `py` (feature `python`, built by maturin): the PyO3 module `robocluster._core`, under
//!   the pure-Python `robocluster` package of `python/robocluster`.
//!
//! Without the `python` feature the crate needs no Python, so `cargo test --workspace` tests
//! the core; the Python side is tested by `tests/test_gym.py` (scripts/test.sh).
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod env;
#[cfg(feature = "python")]
mod py;
pub mod upstream;

/// Why a call was refused. Each becomes a Python exception with this message.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum GymError {
    /// A bad value: an action out of range, a wrong shape, a wrong seed count (`ValueError`).
    Value(String),
    /// Bad settings or reward weights (`ValueError`).
    Config(String),
    /// A call out of order: a step before a reset or after the episode ended
    /// (`RuntimeError`).
    State(String),
    /// A file could not be written (`OSError`).
    Io(String),
    /// A broken invariant of this crate (`RuntimeError`); never expected.
    Internal(String),
}

impl GymError {
    /// The same error, said of sub-environment `i` of a vector environment.
    pub fn in_env(self, i: usize) -> Self {
        match self {
            GymError::Value(m) => GymError::Value(format!("environment {i}: {m}")),
            GymError::State(m) => GymError::State(format!("environment {i}: {m}")),
            other => other,
        }
    }
}

impl std::fmt::Display for GymError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            GymError::Value(m)
            | GymError::Config(m)
            | GymError::State(m)
            | GymError::Io(m)
            | GymError::Internal(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for GymError {}
