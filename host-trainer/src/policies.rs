//! Learned policies as [`Policy`]s of the shared simulator: the book is encoded with the
//! shared observation function and the network decides greedily (no learning).

use robocluster_shared::action::{Action, DIMS};
use robocluster_shared::auction::Book;
use robocluster_shared::mission::Policy;
use robocluster_shared::observation::{encode, STATE_LEN};

use crate::rl::multi::MultiPolicy;
use crate::rl::net::BranchingQNet;

/// A frozen BDQ deciding every auction greedily (argmax per branch).
#[derive(Clone)]
pub struct BdqPolicy {
    net: BranchingQNet,
    state: Vec<f32>,
    action: Vec<usize>,
}

impl BdqPolicy {
    /// Wrap a network with [`STATE_LEN`] inputs and the 7 branches of the action grid.
    pub fn new(net: BranchingQNet) -> anyhow::Result<Self> {
        let c = net.config();
        anyhow::ensure!(
            c.inputs == STATE_LEN,
            "the network takes {} inputs, the state has {STATE_LEN}",
            c.inputs
        );
        anyhow::ensure!(
            c.sub_actions == robocluster_shared::action::SUB_ACTIONS,
            "the network's branches {:?} are not the action grid",
            c.sub_actions
        );
        Ok(BdqPolicy {
            net,
            state: vec![0.0; STATE_LEN],
            action: vec![0; DIMS],
        })
    }
}

impl Policy for BdqPolicy {
    fn decide(&mut self, book: &Book) -> Action {
        let _ = encode(book, &mut self.state);
        self.net.greedy(&self.state, &mut self.action);
        log::debug!("iteration {}: bdq action {:?}", book.iteration, self.action);
        Action::from_indices(&self.action).unwrap_or(Action::KEEP_ALL)
    }
}

/// A frozen multi-agent learner (MA-S or MA-T) deciding every auction greedily.
#[derive(Clone)]
pub struct MaPolicy {
    policy: MultiPolicy,
    state: Vec<f32>,
    action: Vec<usize>,
}

impl MaPolicy {
    /// Wrap a frozen multi-agent policy over the state and action grid of the mission.
    pub fn new(policy: MultiPolicy) -> anyhow::Result<Self> {
        anyhow::ensure!(
            policy.state_len() == STATE_LEN,
            "the sub-agents take {} inputs, the state has {STATE_LEN}",
            policy.state_len()
        );
        anyhow::ensure!(
            policy.grouping().sub_actions() == robocluster_shared::action::SUB_ACTIONS,
            "the grouping's dimensions {:?} are not the action grid",
            policy.grouping().sub_actions()
        );
        Ok(MaPolicy {
            policy,
            state: vec![0.0; STATE_LEN],
            action: vec![0; DIMS],
        })
    }
}

impl Policy for MaPolicy {
    fn decide(&mut self, book: &Book) -> Action {
        let _ = encode(book, &mut self.state);
        self.policy.greedy(&self.state, &mut self.action);
        Action::from_indices(&self.action).unwrap_or(Action::KEEP_ALL)
    }
}
