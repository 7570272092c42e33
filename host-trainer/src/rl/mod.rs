//! Reinforcement learning: the branching dueling network, the BDQ learner, the multi-agent
//! learners, replay memory, and the environment interface they learn on.
//!
//! | module | paper | what |
//! |---|---|---|
//! | [`env`](mod@env) | — | the [`Env`](env::Env) trait the learners train on |
//! | [`learner`] | — | the [`Learner`](learner::Learner) trait and its one episode loop (BDQ, MA-S, MA-T) |
//! | [`net`] | IV-B-1, Fig. 6, eq. 13 | the branching dueling Q-network (BDQ: N branches; dueling DQN: 1) |
//! | [`replay`] | Table VII | ring replay memory (256) with uniform sampling into preallocated batches |
//! | [`priority`] | — | proportional prioritized replay (Schaul et al. 2016): a sum tree, importance weights |
//! | [`adam`] | Table VII | Adam with per-tensor norm clipping, on host buffers, state serializable |
//! | [`bdq`] | IV-B-1, eqs. 13-14, Table VII | the BDQ learner |
//! | [`multi`] | IV-B-2, Figs. 7-8, Table VII | MA-S and MA-T: one dueling double DQN per group of dimensions |
//! | [`synthetic`] | — | independent contextual bandits for testing learners |
//! | [`threads`] | — | whether a learner may use a second core ([`Threads`](threads::Threads)) |

#[cfg(feature = "learn")]
pub mod adam;
#[cfg(feature = "learn")]
pub mod bdq;
pub mod env;
#[cfg(feature = "learn")]
pub mod learner;
#[cfg(feature = "learn")]
pub mod multi;
#[cfg(feature = "learn")]
pub mod net;
#[cfg(feature = "learn")]
pub mod priority;
pub mod replay;
pub mod synthetic;
#[cfg(feature = "learn")]
pub mod threads;

/// A saved learner state (replay memory, optimizer moments) that does not fit the learner
/// reading it; the message says how.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct StateMismatch(pub String);
