//! The environment interface every learner of [`crate::rl`] trains on.
//!
//! An environment has a fixed-length `f32` state vector and a factored discrete action: one
//! sub-action per dimension, dimension `d` taking values `0..sub_actions()[d]`. The mission
//! simulator's auctioneer is one (7 dimensions, `[9, 9, 7, 7, 7, 7, 6]`, paper IV-B); the
//! synthetic bandits of [`crate::rl::synthetic`] are another.
//!
//! Buffers are passed in by the caller and overwritten (cleared, then filled), so a training
//! loop reuses the same two state vectors for the whole run.

/// The outcome of one environment step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// The reward for the transition.
    pub reward: f32,
    /// `true` if the episode ended with this step (a terminal state: the learner does not
    /// bootstrap from the next state).
    pub done: bool,
}

/// A discrete-action, factored environment.
pub trait Env {
    /// Length of the state vector.
    fn state_len(&self) -> usize;

    /// Number of sub-actions per action dimension (one entry per dimension, each `>= 1`).
    fn sub_actions(&self) -> &[usize];

    /// Start a new episode from `seed` and write the initial state into `state` (cleared
    /// first, then filled with exactly [`state_len`](Env::state_len) values).
    fn reset(&mut self, seed: u64, state: &mut Vec<f32>);

    /// Apply `action` (one index per dimension, `action[d] < sub_actions()[d]`), write the
    /// next state into `next_state` (cleared first, then filled with exactly
    /// [`state_len`](Env::state_len) values) and return the reward and whether the episode
    /// ended. After a step with `done == true` the next call must be [`reset`](Env::reset).
    fn step(&mut self, action: &[usize], next_state: &mut Vec<f32>) -> Step;
}
