//! Reinforcement learning: the branching dueling network, the BDQ learner, the multi-agent
//! learners, replay memory, and the environment interface they learn on.
//!
//! | module | paper | what |
//! |---|---|---|
//! | [`env`](mod@env) | — | the [`Env`](env::Env) trait the learners train on |
//! | [`net`] | IV-B-1, Fig. 6, eq. 13 | the branching dueling Q-network (BDQ: N branches; dueling DQN: 1) |
//! | [`replay`] | Table VII | ring replay memory (256) with uniform sampling into preallocated batches |
//! | [`bdq`] | IV-B-1, eqs. 13-14, Table VII | the BDQ learner |
//! | [`synthetic`] | — | independent contextual bandits for testing learners |

pub mod bdq;
pub mod env;
pub mod net;
pub mod replay;
pub mod synthetic;
