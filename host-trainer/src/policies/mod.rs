//! Learned policies as [`Policy`]s of the shared simulator: the book is encoded with the
//! shared observation function and the network decides greedily (no learning); and the
//! firmware's int8 auctioneer ([`FirmwarePolicy`]).

mod firmware;

pub use firmware::FirmwarePolicy;

use std::path::Path;
use std::sync::{Arc, OnceLock};

use anyhow::Context;

use burn::tensor::Device;
use robocluster_shared::action::{Action, DIMS, SUB_ACTIONS};
use robocluster_shared::auction::Book;
use robocluster_shared::mission::Policy;
use robocluster_shared::observation::{encode, STATE_LEN};

use crate::failover::{ReplicaPolicy, WeightFile};
use crate::rl::bdq::greedy_batch;
use crate::rl::multi::MultiPolicy;
use crate::rl::net::{BranchingNetConfig, BranchingQNet, LayerWeights};
use crate::run_dir;
use crate::train::{model_path, multi_model_dir, LearnerKind};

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

    /// Loads the final BDQ of a training directory (`DIR/model.bpk` and its `.json`), with a
    /// clear error when there is none, after verifying the directory's manifest (a BDQ's, every
    /// file intact: [`run_dir::verify_model`]), and checks that it is an auctioneer's network
    /// with finite weights.
    pub fn load_net(model_dir: &Path) -> anyhow::Result<BranchingQNet> {
        let manifest = run_dir::verify_model(model_dir, &[LearnerKind::Bdq])?;
        let path = model_path(model_dir);
        anyhow::ensure!(
            path.is_file(),
            "no BDQ model at {} (train one with `robocluster train --method bdq --out {}`)",
            path.display(),
            model_dir.display()
        );
        for f in ["model.bpk", "model.json"] {
            manifest.require(model_dir, f)?;
        }
        let net = BranchingQNet::load(&path, &Device::flex())
            .with_context(|| format!("loading {}", path.display()))?;
        run_dir::check_finite(&net, &path)?;
        let c = net.config();
        anyhow::ensure!(
            c.inputs == STATE_LEN && c.sub_actions == SUB_ACTIONS,
            "{}: the network takes {} inputs with branches {:?}; the auctioneer needs {STATE_LEN} \
             inputs and the action grid {SUB_ACTIONS:?}",
            path.display(),
            c.inputs,
            c.sub_actions
        );
        Ok(net)
    }

    /// The greedy policy of the final BDQ of a training directory ([`Self::load_net`]).
    pub fn load(model_dir: &Path) -> anyhow::Result<Self> {
        Self::new(Self::load_net(model_dir)?)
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
        let f: FloatWeightFile =
            postcard::from_bytes(bytes).context("not a float BDQ weight file")?;
        anyhow::ensure!(
            f.magic == FLOAT_MAGIC,
            "not a float BDQ weight file (bad magic)"
        );
        let net = BranchingQNet::from_layers(f.config, &f.layers, &Device::flex())
            .context("float BDQ weight file")?;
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
        let action = decide_alone(self, book);
        log::debug!("iteration {}: bdq action {action:?}", book.iteration);
        action
    }

    /// Yes: one forward pass at batch 64 costs about a sixth of 64 at batch 1.
    fn batches(&self) -> bool {
        true
    }

    /// Every book's greedy action from one forward pass at batch `books.len()`.
    fn decide_batch(&mut self, books: &[&Book], out: &mut [Action]) {
        let net = &self.net;
        decide_rows(books, out, &mut self.state, &mut self.action, |states, indices| {
            greedy_batch(net, states, None, indices)
        });
    }
}

/// A learned policy's decision of one book: its batched decision of a batch of one.
fn decide_alone(policy: &mut impl Policy, book: &Book) -> Action {
    let mut action = [Action::KEEP_ALL];
    policy.decide_batch(&[book], &mut action);
    action[0]
}

/// A learned policy's batched decision: the states of `books` encoded into `states`
/// (row-major `[rows][STATE_LEN]`), `greedy` writing each row's per-dimension indices into
/// `indices` (`[rows][DIMS]`), and those decoded into `out`; an index off the grid (none the
/// networks produce) decides [`Action::KEEP_ALL`]. `rows` is the shorter of `books` and
/// `out`.
fn decide_rows(
    books: &[&Book],
    out: &mut [Action],
    states: &mut Vec<f32>,
    indices: &mut Vec<usize>,
    greedy: impl FnOnce(&[f32], &mut [usize]),
) {
    let rows = books.len().min(out.len());
    states.resize(rows * STATE_LEN, 0.0);
    for (book, row) in books.iter().zip(states.chunks_exact_mut(STATE_LEN)) {
        // The buffer is STATE_LEN long: encode cannot fail.
        let _ = encode(book, row);
    }
    indices.resize(rows * DIMS, 0);
    greedy(states, indices);
    for (row, a) in indices.chunks_exact(DIMS).zip(out.iter_mut()) {
        *a = Action::from_indices(row).unwrap_or(Action::KEEP_ALL);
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

impl MaPolicy {
    /// The greedy policy of the final multi-agent model (MA-S or MA-T) of a training
    /// directory.
    pub fn load(dir: &Path) -> anyhow::Result<Self> {
        Self::load_as(dir, &[LearnerKind::MaS, LearnerKind::MaT])
    }

    /// [`load`](Self::load), the directory's manifest verified first and its learner required
    /// to be one of `kinds` (an error naming both otherwise); weights required finite.
    pub fn load_as(dir: &Path, kinds: &[LearnerKind]) -> anyhow::Result<Self> {
        let manifest = run_dir::verify_model(dir, kinds)?;
        let path = multi_model_dir(dir);
        anyhow::ensure!(
            path.join("multi.json").exists(),
            "no multi-agent model in {} (train one with `robocluster train --method ma-t --out {}`)",
            path.display(),
            dir.display()
        );
        manifest.require(dir, "model")?;
        let policy = MultiPolicy::load(&path, &Device::flex())
            .with_context(|| format!("loading {}", path.display()))?;
        for (g, net) in policy.nets().iter().enumerate() {
            run_dir::check_finite(net, &path.join(format!("sub-agent {g}")))?;
        }
        Self::new(policy)
    }
}

impl Policy for MaPolicy {
    fn decide(&mut self, book: &Book) -> Action {
        decide_alone(self, book)
    }

    /// Yes: one forward pass at batch 64 costs about a sixth of 64 at batch 1.
    fn batches(&self) -> bool {
        true
    }

    /// Every book's greedy action from one forward pass per sub-agent at batch
    /// `books.len()`.
    fn decide_batch(&mut self, books: &[&Book], out: &mut [Action]) {
        let policy = &self.policy;
        decide_rows(books, out, &mut self.state, &mut self.action, |states, indices| {
            policy.greedy_batch(states, indices)
        });
    }
}
