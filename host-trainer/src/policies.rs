//! Learned policies as [`Policy`]s of the shared simulator: the book is encoded with the
//! shared observation function and the network decides greedily (no learning).

use std::sync::{Arc, OnceLock};

use burn::tensor::Device;
use robocluster_shared::action::{Action, DIMS};
use robocluster_shared::auction::Book;
use robocluster_shared::mission::Policy;
use robocluster_shared::observation::{encode, STATE_LEN};

use crate::failover::{ReplicaPolicy, WeightFile};
use crate::rl::multi::MultiPolicy;
use crate::rl::net::{BranchingNetConfig, BranchingQNet, LayerWeights};

/// A frozen BDQ deciding every auction greedily (argmax per branch).
#[derive(Clone)]
pub struct BdqPolicy {
    net: BranchingQNet,
    state: Vec<f32>,
    action: Vec<usize>,
    /// The weight file, built once on first use and shared by clones (the net is frozen).
    file: Arc<OnceLock<Arc<[u8]>>>,
}

/// The first bytes of a float BDQ weight file.
pub const FLOAT_MAGIC: [u8; 4] = *b"RCBF";

/// A float BDQ's weight file (postcard): magic, sizes, every layer's `f32` weights and biases
/// in the order of [`BranchingNetConfig::layer_shapes`].
#[derive(serde::Serialize, serde::Deserialize)]
struct FloatWeightFile {
    magic: [u8; 4],
    config: BranchingNetConfig,
    layers: Vec<LayerWeights>,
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
            file: Arc::new(OnceLock::new()),
        })
    }

    /// The network.
    pub fn net(&self) -> &BranchingQNet {
        &self.net
    }

    /// The float weight file of a network: postcard of its sizes and layers, behind
    /// [`FLOAT_MAGIC`] (every parameter at full `f32` precision).
    pub fn weight_file_bytes(net: &BranchingQNet) -> anyhow::Result<Vec<u8>> {
        Ok(postcard::to_allocvec(&FloatWeightFile {
            magic: FLOAT_MAGIC,
            config: net.config().clone(),
            layers: net.layers(),
        })?)
    }

    /// A policy rebuilt from a weight file of [`weight_file_bytes`](Self::weight_file_bytes).
    pub fn from_weight_file(bytes: &[u8]) -> anyhow::Result<Self> {
        let f: FloatWeightFile = postcard::from_bytes(bytes)
            .map_err(|e| anyhow::anyhow!("not a float BDQ weight file: {e}"))?;
        anyhow::ensure!(
            f.magic == FLOAT_MAGIC,
            "not a float BDQ weight file (bad magic)"
        );
        let net = BranchingQNet::from_layers(f.config, &f.layers, &Device::flex())
            .map_err(|e| anyhow::anyhow!("float BDQ weight file: {e}"))?;
        Self::new(net)
    }

    /// [`from_weight_file`](Self::from_weight_file) as a [`crate::failover::Restore`].
    pub fn restore(bytes: &[u8]) -> anyhow::Result<Box<dyn ReplicaPolicy>> {
        Ok(Box::new(Self::from_weight_file(bytes)?))
    }
}

impl WeightFile for BdqPolicy {
    fn weight_file(&self) -> Arc<[u8]> {
        self.file
            .get_or_init(|| match Self::weight_file_bytes(&self.net) {
                Ok(b) => Arc::from(b),
                Err(e) => {
                    // Postcard cannot fail on plain vectors; an empty file would be rejected
                    // by restore, so the backup would run Market.
                    log::error!("cannot serialize the BDQ's weight file: {e:#}");
                    Arc::from(Vec::new())
                }
            })
            .clone()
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
