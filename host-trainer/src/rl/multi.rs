//! The multi-agent learners of the paper (IV-B-2, Figs. 7 and 8): MA-S and MA-T.
//!
//! # The learner
//!
//! The action dimensions of the environment are partitioned into *groups* ([`Grouping`]).
//! Each group is one independent sub-agent, a dueling double DQN (3DQN, eq. 7): a [`Bdq`]
//! whose network has a *single* branch enumerating the joint sub-actions of the group's
//! dimensions. With one branch eq. 13 is the dueling aggregation of eq. 7 and eq. 14 is the
//! double-DQN target of eq. 6, so a sub-agent is trained exactly like BDQ: same replay memory,
//! Adam, gradient clipping, target copy every 40 iterations and epsilon schedule, with Table
//! VII's multi-agent settings (learning rate 1e-3, gamma 0.90, memory 256, batch 32). The
//! trunk's gradient is scaled by `1/(N+1) = 1/2`, the BDQ rule with `N = 1` (Wang et al.'s
//! dueling network used `1/sqrt(2)`; we keep BDQ's rule so that the only difference between
//! the learners is the architecture).
//!
//! * **Joint sub-actions.** A group with dimensions `[d_1, ..., d_k]` (in that order) has
//!   `n_{d_1} * ... * n_{d_k}` joint sub-actions, numbered in mixed radix, the first dimension
//!   slowest: `j = ((a_{d_1} * n_{d_2} + a_{d_2}) * n_{d_3} + ...) + a_{d_k}`
//!   ([`Grouping::encode`], [`Grouping::decode`]).
//! * **Masks.** A group may disqualify joint sub-actions ([`Group::allowed`]); the sub-agent
//!   then never takes one (exploration is uniform over the allowed ones, the greedy choice is
//!   the argmax over them) and never bootstraps from one (the online argmax of eq. 14 is taken
//!   over them): see "Action masks" in [`super::bdq`].
//! * **Acting.** Every sub-agent sees the full state and picks its joint sub-action
//!   epsilon-greedily (each sub-agent explores independently with probability epsilon, the
//!   per-branch rule of BDQ with one branch); the joint sub-actions are decoded into the
//!   environment's action.
//! * **Learning.** Independent learners with a team reward: every sub-agent stores the
//!   transition `(s, j_g, r, s', done)` with its own joint index `j_g`, the environment's
//!   reward `r` and done flag, in *its own* replay memory (the same transitions in every
//!   memory, each sampled by the sub-agent's own generator), and has its own online and
//!   target networks and optimizer. Nothing is shared but the state, the reward and the
//!   clock (all sub-agents observe every iteration, so their epsilon and target-copy
//!   schedules stay in step).
//!
//! # MA-S and MA-T
//!
//! * **MA-S** ([`MultiKind::MaS`], Fig. 7): seven groups of one dimension each, no mask.
//!   Sub-agents `[9, 9, 7, 7, 7, 7, 6]`.
//! * **MA-T** ([`MultiKind::MaT`], Fig. 8): three groups, in the paper's order,
//!
//!   | group | dims | joint sub-actions | allowed |
//!   |---|---|---|---|
//!   | `mission` | 2, 3, 4 (exploration, search, rescue) | 7 * 7 * 7 = 343 | 159 |
//!   | `regular` | 5, 6 (path planning, merging) | 7 * 6 = 42 | 42 |
//!   | `energy` | 0, 1 (moving, static thresholds) | 9 * 9 = 81 | 45 |
//!
//!   [`MultiKind::MaTUnmasked`] is the same grouping without masks (for environments other
//!   than the mission, e.g. the synthetic bandits, or as an ablation).
//!
//! The mission and energy masks, their rule and their counts are stated beside the mission
//! environment, in [`crate::action_groups`].
//!
//! ## Market's action
//!
//! `Action::KEEP_ALL` (no threshold, keep every task) is *not* an MA-T action: its mission
//! triple `(6, 6, 6)` is precisely the paper's example of a disqualified combination. Its
//! energy pair `(0, 0)` and regular pair `(6, 5)` are allowed, and the closest mission triples
//! promote one type and keep up to six tasks of the other two, e.g. `(6, 3, 3)` or `(6, 5, 1)`.
//! The Market baseline itself is a separate method; MA-S and BDQ can express `KEEP_ALL`.
//!
//! # Checkpoints
//!
//! [`MultiAgent::save`] writes, into a directory, one [`Bdq`] checkpoint per sub-agent
//! (`agent<g>_<name>.bpk` with its `.json`, masks included) and then `multi.json` (format,
//! settings, grouping with masks, file names, counters), each file atomically; `multi.json`
//! comes last, so a directory with a `multi.json` names complete checkpoints.
//! [`MultiAgent::load`] restores the learner (replay memories empty, Adam afresh, as
//! [`Bdq::load`]); [`MultiPolicy::load`] reads the same directory as a frozen greedy policy
//! for evaluation.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
pub use robocluster_shared::action::DIM_NAMES;
use robocluster_shared::action::SUB_ACTIONS;
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::{Settings, TaskSet};
use serde::{Deserialize, Deserializer, Serialize};

use crate::action_groups::{ma_t_mask, mission_budget, MA_T_GROUPS};

use super::bdq::{greedy_batch, Bdq, BdqConfig, LearnStats};
use super::env::Env;
use super::learner::Learner;
use super::net::{self, BranchingQNet, NetError, NetHealth};
use super::replay::{ReplayMemory, Transition};
use super::threads::Threads;

/// Table VII's discount factor for the multi-agent learners.
pub const MULTI_GAMMA: f32 = 0.90;

/// One sub-agent's share of the action: a group of dimensions and the joint sub-actions it
/// may take.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Group {
    /// A short name (file names, logs).
    pub name: String,
    /// The environment's dimensions of the group, in mixed-radix order (first slowest).
    pub dims: Vec<usize>,
    /// Which joint sub-actions may be taken (one flag per joint index; `None`: all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub allowed: Option<Vec<bool>>,
}

impl Group {
    /// A group without a mask.
    pub fn new(name: impl Into<String>, dims: Vec<usize>) -> Self {
        Group {
            name: name.into(),
            dims,
            allowed: None,
        }
    }

    /// The same group with a mask of allowed joint sub-actions.
    pub fn with_mask(mut self, allowed: Vec<bool>) -> Self {
        self.allowed = Some(allowed);
        self
    }
}

/// A partition of an environment's action dimensions into [`Group`]s, and the mixed-radix
/// code between the environment's action and the groups' joint sub-actions.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Grouping {
    sub_actions: Vec<usize>,
    groups: Vec<Group>,
}

impl Grouping {
    /// Check and build: every dimension of `sub_actions` in exactly one group, no group
    /// empty, each mask (if any) with one flag per joint sub-action and at least one allowed.
    pub fn new(sub_actions: &[usize], groups: Vec<Group>) -> Result<Self, NetError> {
        let bad = |m: String| Err(NetError::Invalid(m));
        if sub_actions.is_empty() || sub_actions.contains(&0) {
            return bad(format!("sub-actions {sub_actions:?}"));
        }
        let mut seen = vec![false; sub_actions.len()];
        for g in &groups {
            if g.dims.is_empty() {
                return bad(format!("group {:?} has no dimension", g.name));
            }
            for &d in &g.dims {
                if d >= sub_actions.len() || seen[d] {
                    return bad(format!(
                        "group {:?}: dimension {d} is out of range or in two groups",
                        g.name
                    ));
                }
                seen[d] = true;
            }
            let size = g
                .dims
                .iter()
                .try_fold(1usize, |p, &d| p.checked_mul(sub_actions[d]));
            let Some(size) = size else {
                return bad(format!("group {:?}: too many joint sub-actions", g.name));
            };
            if let Some(m) = &g.allowed {
                if m.len() != size {
                    return bad(format!(
                        "group {:?}: mask of {} flags for {size} joint sub-actions",
                        g.name,
                        m.len()
                    ));
                }
                if !m.contains(&true) {
                    return bad(format!("group {:?}: the mask allows nothing", g.name));
                }
            }
        }
        if let Some(d) = seen.iter().position(|s| !s) {
            return bad(format!("dimension {d} is in no group"));
        }
        Ok(Grouping {
            sub_actions: sub_actions.to_vec(),
            groups,
        })
    }

    /// MA-S (Fig. 7): one group per dimension, no mask. Groups are named after
    /// [`DIM_NAMES`] for a 7-dimension action, `dim<d>` otherwise.
    pub fn standard(sub_actions: &[usize]) -> Result<Self, NetError> {
        let groups = (0..sub_actions.len())
            .map(|d| {
                let name = if sub_actions.len() == DIM_NAMES.len() {
                    DIM_NAMES[d].to_string()
                } else {
                    format!("dim{d}")
                };
                Group::new(name, vec![d])
            })
            .collect();
        Grouping::new(sub_actions, groups)
    }

    /// MA-T (Fig. 8): [`MA_T_GROUPS`]. With `mission_budget = Some(b)` each group is masked by
    /// [`ma_t_mask`]`(g, b)` (the mission group by its budget rule, the energy group by its
    /// threshold rule, the regular group not at all); this needs the
    /// mission's action grid ([`SUB_ACTIONS`]). With `None` there is no mask and any
    /// 7-dimension action will do.
    pub fn tuned(sub_actions: &[usize], mission_budget: Option<usize>) -> Result<Self, NetError> {
        if sub_actions.len() != 7 {
            return Err(NetError::Invalid(format!(
                "MA-T groups 7 dimensions, the action has {}",
                sub_actions.len()
            )));
        }
        if mission_budget.is_some() && sub_actions != SUB_ACTIONS {
            return Err(NetError::Invalid(format!(
                "MA-T's masks are for the action grid {SUB_ACTIONS:?}, not {sub_actions:?}"
            )));
        }
        let groups = MA_T_GROUPS
            .iter()
            .enumerate()
            .map(|(g, (name, dims))| {
                let group = Group::new(*name, dims.to_vec());
                match mission_budget.and_then(|b| ma_t_mask(g, b)) {
                    Some(mask) => group.with_mask(mask),
                    None => group,
                }
            })
            .collect();
        Grouping::new(sub_actions, groups)
    }

    /// The environment's sub-actions per dimension.
    pub fn sub_actions(&self) -> &[usize] {
        &self.sub_actions
    }

    /// The groups.
    pub fn groups(&self) -> &[Group] {
        &self.groups
    }

    /// Number of joint sub-actions of group `g` (the product of its dimensions' sizes).
    pub fn joint_size(&self, g: usize) -> usize {
        self.groups[g]
            .dims
            .iter()
            .map(|&d| self.sub_actions[d])
            .product()
    }

    /// Number of allowed joint sub-actions of group `g`.
    pub fn allowed_count(&self, g: usize) -> usize {
        match &self.groups[g].allowed {
            Some(m) => m.iter().filter(|&&a| a).count(),
            None => self.joint_size(g),
        }
    }

    /// Whether joint sub-action `joint` of group `g` is allowed.
    pub fn is_allowed(&self, g: usize, joint: usize) -> bool {
        joint < self.joint_size(g) && self.groups[g].allowed.as_ref().is_none_or(|m| m[joint])
    }

    /// Whether every group's mask allows its joint sub-action of the action with these
    /// `levels` (one per dimension of the environment, as `Action::levels` gives them); false
    /// for the wrong number of levels or a level out of range.
    pub fn allows(&self, levels: &[u8]) -> bool {
        let action: Vec<usize> = levels.iter().map(|&l| usize::from(l)).collect();
        action.len() == self.sub_actions.len()
            && action.iter().zip(&self.sub_actions).all(|(a, n)| a < n)
            && (0..self.groups.len()).all(|g| self.is_allowed(g, self.encode(g, &action)))
    }

    /// Group `g`'s joint index of `action` (one index per dimension of the environment):
    /// mixed radix over the group's dimensions, the first slowest.
    pub fn encode(&self, g: usize, action: &[usize]) -> usize {
        self.groups[g].dims.iter().fold(0, |j, &d| {
            debug_assert!(action[d] < self.sub_actions[d], "sub-action out of range");
            j * self.sub_actions[d] + action[d]
        })
    }

    /// Write group `g`'s dimensions of the action whose joint index is `joint` into `action`
    /// (other dimensions untouched). The inverse of [`encode`](Self::encode).
    pub fn decode(&self, g: usize, mut joint: usize, action: &mut [usize]) {
        debug_assert!(joint < self.joint_size(g), "joint index out of range");
        for &d in self.groups[g].dims.iter().rev() {
            let n = self.sub_actions[d];
            action[d] = joint % n;
            joint /= n;
        }
    }

    /// Every group's joint index of `action` into `joints` (one per group).
    pub fn encode_all(&self, action: &[usize], joints: &mut [usize]) {
        assert_eq!(joints.len(), self.groups.len(), "one joint index per group");
        assert_eq!(
            action.len(),
            self.sub_actions.len(),
            "one index per dimension"
        );
        for (g, j) in joints.iter_mut().enumerate() {
            *j = self.encode(g, action);
        }
    }

    /// The environment's action from every group's joint index.
    pub fn decode_all(&self, joints: &[usize], action: &mut [usize]) {
        assert_eq!(joints.len(), self.groups.len(), "one joint index per group");
        assert_eq!(
            action.len(),
            self.sub_actions.len(),
            "one index per dimension"
        );
        for (g, &j) in joints.iter().enumerate() {
            self.decode(g, j, action);
        }
    }

    /// Every row's action from group-major joint indices (`joints[g * rows + r]` is group
    /// `g`'s joint index of row `r`, as the sub-agents' batched argmaxes write them) into
    /// `action` (`[rows][dims]`, `rows = action.len() / dims`).
    pub fn decode_rows(&self, joints: &[usize], action: &mut [usize]) {
        let dims = self.sub_actions.len();
        let rows = action.len() / dims;
        assert_eq!(
            joints.len(),
            rows * self.groups.len(),
            "one joint index per group and row"
        );
        let mut row = vec![0; self.groups.len()];
        for (r, a) in action.chunks_exact_mut(dims).enumerate() {
            for (g, j) in row.iter_mut().enumerate() {
                *j = joints[g * rows + r];
            }
            self.decode_all(&row, a);
        }
    }

    /// Group `g`'s mask in the per-branch form of [`Bdq::set_action_mask`] (one branch).
    fn branch_mask(&self, g: usize) -> Option<Vec<Vec<bool>>> {
        self.groups[g].allowed.clone().map(|m| vec![m])
    }
}

/// Which grouping a [`MultiAgent`] uses.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MultiKind {
    /// MA-S (Fig. 7): one 3DQN per dimension.
    MaS,
    /// MA-T (Fig. 8): mission, regular and energy sub-agents, with the mission and energy
    /// masks (the mission's action grid only).
    MaT,
    /// MA-T's grouping without masks (any 7-dimension action).
    MaTUnmasked,
    /// Any partition of the dimensions (each inner list a group, in mixed-radix order),
    /// no masks.
    Custom {
        /// The groups' dimensions.
        groups: Vec<Vec<usize>>,
    },
}

/// Settings of a multi-agent learner. Serialisable (TOML or JSON); missing fields take their
/// defaults, and a missing `agent.gamma` is [`MULTI_GAMMA`] (0.90), not BDQ's 0.95.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MultiConfig {
    /// The grouping (default MA-T).
    pub kind: MultiKind,
    /// MA-T's mission budget (default [`mission_budget`] of the paper's settings: 6).
    pub mission_budget: usize,
    /// Every sub-agent's settings: Table VII's multi-agent values by default (gamma 0.90).
    /// Sub-agent `g` is seeded with `derive_seed(agent.seed, 100 + g)`.
    #[serde(deserialize_with = "deserialize_agent")]
    pub agent: BdqConfig,
}

/// The sub-agents' default settings: [`BdqConfig::default`] with gamma 0.90.
pub fn multi_agent_defaults() -> BdqConfig {
    BdqConfig {
        gamma: MULTI_GAMMA,
        ..BdqConfig::default()
    }
}

impl Default for MultiConfig {
    fn default() -> Self {
        MultiConfig {
            kind: MultiKind::MaT,
            mission_budget: mission_budget(&Settings::paper(TaskSet::Set1)),
            agent: multi_agent_defaults(),
        }
    }
}

impl MultiConfig {
    /// MA-S with the default settings.
    pub fn ma_s() -> Self {
        MultiConfig {
            kind: MultiKind::MaS,
            ..MultiConfig::default()
        }
    }

    /// MA-T with the default settings.
    pub fn ma_t() -> Self {
        MultiConfig::default()
    }

    /// The grouping these settings describe for an action with `sub_actions`.
    pub fn grouping(&self, sub_actions: &[usize]) -> Result<Grouping, NetError> {
        match &self.kind {
            MultiKind::MaS => Grouping::standard(sub_actions),
            MultiKind::MaT => Grouping::tuned(sub_actions, Some(self.mission_budget)),
            MultiKind::MaTUnmasked => Grouping::tuned(sub_actions, None),
            MultiKind::Custom { groups } => Grouping::new(
                sub_actions,
                groups
                    .iter()
                    .enumerate()
                    .map(|(g, dims)| Group::new(format!("group{g}"), dims.clone()))
                    .collect(),
            ),
        }
    }
}

/// `agent` with [`MULTI_GAMMA`] where the input gives no gamma.
fn deserialize_agent<'de, D: Deserializer<'de>>(d: D) -> Result<BdqConfig, D::Error> {
    #[derive(Deserialize)]
    struct Patch {
        #[serde(default)]
        gamma: Option<f32>,
        #[serde(flatten)]
        rest: BdqConfig,
    }
    let p = Patch::deserialize(d)?;
    Ok(BdqConfig {
        gamma: p.gamma.unwrap_or(MULTI_GAMMA),
        ..p.rest
    })
}

/// `multi.json` of a checkpoint directory.
#[derive(Serialize, Deserialize)]
struct MultiMeta {
    format: String,
    config: MultiConfig,
    grouping: Grouping,
    state_len: usize,
    episodes: u64,
    /// One Bdq checkpoint per group, relative to the directory.
    agents: Vec<String>,
}

const MULTI_FORMAT: &str = "robocluster-multi/1";
const MULTI_META: &str = "multi.json";

fn read_meta(dir: &Path) -> Result<MultiMeta, NetError> {
    let path = dir.join(MULTI_META);
    let meta: MultiMeta = net::read_json(&path)?;
    net::check_format(&path, &meta.format, MULTI_FORMAT)?;
    if meta.agents.len() != meta.grouping.groups().len() {
        return Err(NetError::Invalid(format!(
            "{}: {} checkpoints for {} groups",
            path.display(),
            meta.agents.len(),
            meta.grouping.groups().len()
        )));
    }
    // Re-validate what was read.
    let grouping = Grouping::new(&meta.grouping.sub_actions, meta.grouping.groups.clone())?;
    Ok(MultiMeta { grouping, ..meta })
}

fn agent_file(g: usize, group: &Group) -> String {
    let name: String = group
        .name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!("agent{g}_{name}.bpk")
}

/// Check that a sub-agent network fits group `g` of `grouping` for `state_len` inputs.
fn check_net(
    net: &BranchingQNet,
    grouping: &Grouping,
    g: usize,
    state_len: usize,
) -> Result<(), NetError> {
    let c = net.config();
    if c.inputs != state_len || c.sub_actions != [grouping.joint_size(g)] {
        return Err(NetError::Invalid(format!(
            "sub-agent {g}: network with {} inputs and branches {:?}, expected {state_len} and [{}]",
            c.inputs,
            c.sub_actions,
            grouping.joint_size(g)
        )));
    }
    Ok(())
}

/// A multi-agent learner: one single-branch [`Bdq`] (a dueling double DQN) per group. See
/// the module documentation.
#[derive(Debug)]
pub struct MultiAgent {
    config: MultiConfig,
    grouping: Grouping,
    state_len: usize,
    agents: Vec<Bdq>,
    joints: Vec<usize>,
    episodes: u64,
    /// Whether the sub-agents' iterations are split over two threads (not state: no number
    /// depends on it; [`MultiAgent::set_threads`]).
    threads: Threads,
}

impl MultiAgent {
    /// A learner for states of `state_len` values and the given sub-actions per dimension,
    /// grouped as `config.kind` says, on `device` (see [`Bdq::new`]).
    pub fn new(
        config: MultiConfig,
        state_len: usize,
        sub_actions: &[usize],
        device: &Device,
    ) -> Result<Self, NetError> {
        let grouping = config.grouping(sub_actions)?;
        Self::with_grouping(config, grouping, state_len, device)
    }

    /// A learner sized for `env`, on the Flex (pure-Rust CPU) device.
    pub fn for_env<E: Env + ?Sized>(config: MultiConfig, env: &E) -> Result<Self, NetError> {
        Self::new(config, env.state_len(), env.sub_actions(), &Device::flex())
    }

    /// A learner with an explicit grouping (masks included); `config.kind` and
    /// `config.mission_budget` are recorded but not used.
    pub fn with_grouping(
        config: MultiConfig,
        grouping: Grouping,
        state_len: usize,
        device: &Device,
    ) -> Result<Self, NetError> {
        let agents = (0..grouping.groups().len())
            .map(|g| {
                let c = BdqConfig {
                    seed: derive_seed(config.agent.seed, 100 + g as u64),
                    ..config.agent.clone()
                };
                let mut a = Bdq::new(c, state_len, &[grouping.joint_size(g)], device)?;
                a.set_action_mask(grouping.branch_mask(g))?;
                Ok(a)
            })
            .collect::<Result<Vec<_>, NetError>>()?;
        Ok(MultiAgent {
            joints: vec![0; agents.len()],
            config,
            grouping,
            state_len,
            agents: on_one_thread(agents),
            episodes: 0,
            threads: Threads::default(),
        })
    }

    /// Whether the sub-agents' iterations (storing, learning steps, target copies) and their
    /// pre-training may be split over two threads ([`Threads`]; no number depends on it): the
    /// first half of the sub-agents on a scoped thread, the rest on the learner's thread,
    /// the same halves every time. The sub-agents share nothing (each has its networks,
    /// memory, optimizer and generators), and their losses are summed in group order, so
    /// the run is the same bit for bit (`tests::second_thread_changes_no_bit`). Each
    /// sub-agent's parameters are read and written by one thread, which is what made the
    /// split pay where moving a pass of one network to the other core did not
    /// (docs/PERFORMANCE.md, "The target network's pass on the second core, and the
    /// sub-agents split"). The sub-agents themselves then use one thread each.
    pub fn set_threads(&mut self, threads: Threads) {
        self.threads = threads;
    }

    /// The settings.
    pub fn config(&self) -> &MultiConfig {
        &self.config
    }

    /// The grouping (and masks).
    pub fn grouping(&self) -> &Grouping {
        &self.grouping
    }

    /// The sub-agents, in group order.
    pub fn agents(&self) -> &[Bdq] {
        &self.agents
    }

    /// The sub-agents, mutable (e.g. to inspect one's policy network).
    pub fn agents_mut(&mut self) -> &mut [Bdq] {
        &mut self.agents
    }

    /// Learning steps taken so far, summed over the sub-agents.
    pub fn updates(&self) -> u64 {
        self.agents.iter().map(Bdq::updates).sum()
    }

    /// A frozen greedy policy: a copy of every sub-agent's online network (no autodiff).
    pub fn policy(&mut self) -> MultiPolicy {
        let nets = self.agents.iter_mut().map(|a| a.policy().clone()).collect();
        MultiPolicy {
            grouping: self.grouping.clone(),
            nets,
        }
    }

    /// Save a checkpoint into directory `dir` (created if needed): one [`Bdq::save`] per
    /// sub-agent, then `multi.json`, each file atomically (module documentation).
    pub fn save(&self, dir: &Path) -> Result<(), NetError> {
        self.save_with(dir, false)
    }

    /// Save a *resumable* checkpoint into `dir`: as [`save`](Self::save), with every
    /// sub-agent written by [`Bdq::save_resumable`] (target network, Adam's moments, replay
    /// memory, generators).
    pub fn save_resumable(&self, dir: &Path) -> Result<(), NetError> {
        self.save_with(dir, true)
    }

    /// Load a checkpoint written by [`save_resumable`](Self::save_resumable): the learner
    /// continues bit for bit as the saved one would have.
    pub fn load_resumable(dir: &Path, device: &Device) -> Result<Self, NetError> {
        Self::load_with(dir, device, true)
    }

    fn save_with(&self, dir: &Path, resumable: bool) -> Result<(), NetError> {
        std::fs::create_dir_all(dir).map_err(|source| NetError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        let mut agents = Vec::with_capacity(self.agents.len());
        for (g, (agent, group)) in self.agents.iter().zip(self.grouping.groups()).enumerate() {
            let file = agent_file(g, group);
            if resumable {
                agent.save_resumable(&dir.join(&file))?;
            } else {
                agent.save(&dir.join(&file))?;
            }
            agents.push(file);
        }
        let meta = MultiMeta {
            format: MULTI_FORMAT.to_string(),
            config: self.config.clone(),
            grouping: self.grouping.clone(),
            state_len: self.state_len,
            episodes: self.episodes,
            agents,
        };
        net::write_atomic(&dir.join(MULTI_META), &serde_json::to_vec_pretty(&meta)?)
    }

    /// Load a checkpoint written by [`save`](Self::save) onto `device`: every sub-agent as
    /// [`Bdq::load`] does (network, mask and counters; empty replay memory, Adam afresh).
    pub fn load(dir: &Path, device: &Device) -> Result<Self, NetError> {
        Self::load_with(dir, device, false)
    }

    fn load_with(dir: &Path, device: &Device, resumable: bool) -> Result<Self, NetError> {
        let meta = read_meta(dir)?;
        let mut agents = Vec::with_capacity(meta.agents.len());
        for (g, file) in meta.agents.iter().enumerate() {
            let mut agent = if resumable {
                Bdq::load_resumable(&dir.join(file), device)?
            } else {
                Bdq::load(&dir.join(file), device)?
            };
            check_net(agent.policy(), &meta.grouping, g, meta.state_len)?;
            if agent.action_mask().map(<[Vec<bool>]>::to_vec) != meta.grouping.branch_mask(g) {
                return Err(NetError::Invalid(format!(
                    "sub-agent {g} ({file}): its mask is not the grouping's"
                )));
            }
            agents.push(agent);
        }
        if agents.windows(2).any(|w| w[0].steps() != w[1].steps()) {
            return Err(NetError::Invalid(
                "the sub-agents' step counters disagree".into(),
            ));
        }
        Ok(MultiAgent {
            joints: vec![0; agents.len()],
            config: meta.config,
            grouping: meta.grouping,
            state_len: meta.state_len,
            agents: on_one_thread(agents),
            episodes: meta.episodes,
            threads: Threads::default(),
        })
    }
}

/// Run `work` on every sub-agent of `agents`, in group order, the first half on a second
/// thread when `threads` allows one ([`MultiAgent::set_threads`]); each result lands in `out`
/// at its sub-agent's place.
fn each_agent<T: Send>(
    agents: &mut [Bdq],
    threads: Threads,
    out: &mut [T],
    work: impl Fn(usize, &mut Bdq) -> T + Sync,
) {
    let run = |first: usize, agents: &mut [Bdq], out: &mut [T]| {
        for (g, (agent, o)) in agents.iter_mut().zip(out).enumerate() {
            *o = work(first + g, agent);
        }
    };
    let half = agents.len() / 2;
    if half > 0 && threads.two() {
        let (early, late) = agents.split_at_mut(half);
        let (out_early, out_late) = out.split_at_mut(half);
        std::thread::scope(|scope| {
            let helper = scope.spawn(|| run(0, early, out_early));
            run(half, late, out_late);
            helper
                .join()
                .unwrap_or_else(|e| std::panic::resume_unwind(e));
        });
    } else {
        run(0, agents, out);
    }
}

/// Every sub-agent on one thread of its own: the multi-agent learner splits the sub-agents
/// instead ([`MultiAgent::set_threads`]).
fn on_one_thread(mut agents: Vec<Bdq>) -> Vec<Bdq> {
    for agent in &mut agents {
        agent.set_threads(Threads::One);
    }
    agents
}

/// The mean of the sub-agents' losses of one iteration, over those that learned (in group
/// order, in f64).
fn mean_loss(losses: &[Option<f32>]) -> Option<f32> {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for l in losses.iter().flatten() {
        sum += *l as f64;
        n += 1;
    }
    (n > 0).then(|| (sum / n as f64) as f32)
}

/// A frozen multi-agent policy for evaluation: one network per group, each choosing its
/// joint sub-action greedily among the allowed ones; no learning, no exploration.
#[derive(Clone, Debug)]
pub struct MultiPolicy {
    grouping: Grouping,
    nets: Vec<BranchingQNet>,
}

impl MultiPolicy {
    /// A policy from a grouping and one single-branch network per group (with
    /// `joint_size(g)` outputs, all with the same inputs).
    pub fn new(grouping: Grouping, nets: Vec<BranchingQNet>) -> Result<Self, NetError> {
        if nets.len() != grouping.groups().len() {
            return Err(NetError::Invalid(format!(
                "{} networks for {} groups",
                nets.len(),
                grouping.groups().len()
            )));
        }
        let inputs = nets[0].config().inputs;
        for (g, n) in nets.iter().enumerate() {
            check_net(n, &grouping, g, inputs)?;
        }
        Ok(MultiPolicy { grouping, nets })
    }

    /// Read a checkpoint directory written by [`MultiAgent::save`] as a frozen policy on
    /// `device` (the networks as [`BranchingQNet::load`] reads them).
    pub fn load(dir: &Path, device: &Device) -> Result<Self, NetError> {
        let meta = read_meta(dir)?;
        let nets = meta
            .agents
            .iter()
            .map(|f| BranchingQNet::load(&dir.join(f), device))
            .collect::<Result<Vec<_>, _>>()?;
        for (g, n) in nets.iter().enumerate() {
            check_net(n, &meta.grouping, g, meta.state_len)?;
        }
        MultiPolicy::new(meta.grouping, nets)
    }

    /// The grouping (and masks).
    pub fn grouping(&self) -> &Grouping {
        &self.grouping
    }

    /// The networks, in group order.
    pub fn nets(&self) -> &[BranchingQNet] {
        &self.nets
    }

    /// Length of the state vector.
    pub fn state_len(&self) -> usize {
        self.nets[0].config().inputs
    }

    /// Q-values of `batch` states (row-major `[batch][inputs]`) for every group: one vector
    /// per group, row-major `[batch][joint_size(g)]` (masked entries included, unmodified).
    pub fn q_values(&self, states: &[f32], batch: usize) -> Vec<Vec<f32>> {
        self.nets
            .iter()
            .map(|n| n.q_values(states, batch))
            .collect()
    }

    /// Greedy action for `state`, one index per dimension of the environment.
    pub fn greedy(&self, state: &[f32], action: &mut [usize]) {
        self.greedy_batch(state, action);
    }

    /// [`greedy`](Self::greedy) of every row of `states` (row-major `[rows][inputs]`) into
    /// `action` (`[rows][dims]`): one forward pass per group at batch `rows`, each group's
    /// argmax over its allowed joint sub-actions (lowest index on ties), decoded row by row.
    pub fn greedy_batch(&self, states: &[f32], action: &mut [usize]) {
        let rows = action.len() / self.grouping.sub_actions().len();
        let mut joints = vec![0; rows * self.nets.len()];
        for (g, (net, j)) in self
            .nets
            .iter()
            .zip(joints.chunks_exact_mut(rows.max(1)))
            .enumerate()
        {
            let mask = self.grouping.groups()[g].allowed.as_ref();
            greedy_batch(net, states, mask.map(std::slice::from_ref), j);
        }
        self.grouping.decode_rows(&joints, action);
    }
}

/// The file names a checkpoint directory written by [`MultiAgent::save`] holds (the
/// sub-agents' `.bpk` and `.json`, and `multi.json`), for tools that copy or list them.
pub fn checkpoint_files(dir: &Path) -> Result<Vec<PathBuf>, NetError> {
    let meta = read_meta(dir)?;
    let mut files = Vec::with_capacity(2 * meta.agents.len() + 1);
    for f in &meta.agents {
        let p = dir.join(f);
        files.push(p.with_extension("json"));
        files.push(p);
    }
    files.push(dir.join(MULTI_META));
    Ok(files)
}

impl Learner for MultiAgent {
    fn state_len(&self) -> usize {
        self.state_len
    }

    fn sub_actions(&self) -> &[usize] {
        self.grouping.sub_actions()
    }

    /// Epsilon-greedy action for `state`: every sub-agent explores independently (uniformly
    /// over its allowed joint sub-actions) with probability epsilon, else acts greedily.
    fn act(&mut self, state: &[f32], action: &mut [usize]) {
        for (agent, j) in self.agents.iter_mut().zip(self.joints.iter_mut()) {
            agent.act(state, std::slice::from_mut(j));
        }
        self.grouping.decode_all(&self.joints, action);
    }

    /// Record one iteration's transition for every sub-agent (its joint index of `action`,
    /// the team reward, the done flag): each stores it, learns if due and copies its target
    /// network if due. Returns the sub-agents' mean loss if they learned (so the
    /// `mean_loss` of [`super::learner::train`]'s episodes is over the learning steps of the
    /// episode of that mean, and its `updates` counts iterations that learned).
    ///
    /// # Panics
    ///
    /// If `action` has a masked joint sub-action for some group, or the wrong length.
    fn observe(&mut self, t: Transition<'_>) -> Option<f32> {
        self.grouping.encode_all(t.action, &mut self.joints);
        for (g, &j) in self.joints.iter().enumerate() {
            assert!(
                self.grouping.is_allowed(g, j),
                "group {g}: joint sub-action {j} is masked"
            );
        }
        let mut losses = vec![None; self.agents.len()];
        let joints = &self.joints;
        each_agent(&mut self.agents, self.threads, &mut losses, |g, agent| {
            agent.observe(Transition {
                action: &joints[g..=g],
                ..t
            })
        });
        mean_loss(&losses)
    }

    /// Keep `demos` (transitions with the environment's full actions) as every sub-agent's
    /// demonstrations ([`Bdq::set_demonstrations`]), each action encoded as the group's joint
    /// sub-action. An action a group's mask disqualifies is an error naming the group.
    fn set_demonstrations(&mut self, demos: &ReplayMemory) -> Result<(), NetError> {
        let mut per_agent: Vec<ReplayMemory> = (0..self.agents.len())
            .map(|_| ReplayMemory::new(demos.len().max(1), self.state_len, 1))
            .collect();
        let mut action = vec![0usize; self.grouping.sub_actions().len()];
        for i in 0..demos.len() {
            let (s, a, r, s2, done) = demos.get(i);
            for (dst, &x) in action.iter_mut().zip(a) {
                *dst = x as usize;
            }
            self.grouping.encode_all(&action, &mut self.joints);
            for (g, (memory, &j)) in per_agent.iter_mut().zip(&self.joints).enumerate() {
                if !self.grouping.is_allowed(g, j) {
                    return Err(NetError::Invalid(format!(
                        "demonstrations: action {action:?} is disqualified by the mask of group \
                         `{}`",
                        self.grouping.groups()[g].name
                    )));
                }
                memory.push(Transition {
                    state: s,
                    action: &[j],
                    reward: r,
                    next_state: s2,
                    done,
                });
            }
        }
        for (agent, memory) in self.agents.iter_mut().zip(per_agent) {
            agent.set_demonstrations(memory)?;
        }
        Ok(())
    }

    /// Every sub-agent's pre-training (the [`Learner::pretrain`] of each [`Bdq`]); the mean
    /// of their mean losses.
    fn pretrain(&mut self) -> Option<f32> {
        let mut losses = vec![None; self.agents.len()];
        each_agent(&mut self.agents, self.threads, &mut losses, |_, agent| {
            Learner::pretrain(agent)
        });
        let losses: Vec<f32> = losses.into_iter().flatten().collect();
        (!losses.is_empty()).then(|| losses.iter().sum::<f32>() / losses.len() as f32)
    }

    /// The same for every sub-agent.
    fn epsilon(&self) -> f32 {
        self.agents[0].epsilon()
    }

    /// The same for every sub-agent.
    fn steps(&self) -> u64 {
        self.agents[0].steps()
    }

    fn episodes(&self) -> u64 {
        self.episodes
    }

    fn finish_episode(&mut self) {
        self.episodes += 1;
        // Each sub-agent counts episodes too: its epsilon may decay per episode.
        for agent in &mut self.agents {
            Learner::finish_episode(agent);
        }
    }

    /// `derive_seed(agent.seed, 3)`, as a [`Bdq`] of the agents' settings.
    fn episode_seed_root(&self) -> u64 {
        derive_seed(self.config.agent.seed, 3)
    }

    fn max_episode_steps(&self) -> usize {
        self.config.agent.max_episode_steps
    }

    fn save_model(&self, dir: &Path, name: &str) -> Result<(), NetError> {
        self.save(&dir.join(name))
    }

    fn save_state(&self, dir: &Path) -> Result<(), NetError> {
        self.save_resumable(&dir.join("learner"))
    }

    /// Greedy actions for every row: each sub-agent's argmax over its allowed joint
    /// sub-actions (its [`Bdq`]'s batched greedy actions, one forward pass each), decoded
    /// row by row into one index per dimension.
    fn act_greedy_batch(&mut self, states: &[f32], action: &mut [usize]) {
        let rows = action.len() / self.grouping.sub_actions().len();
        let mut joints = vec![0; rows * self.agents.len()];
        for (agent, j) in self
            .agents
            .iter_mut()
            .zip(joints.chunks_exact_mut(rows.max(1)))
        {
            agent.act_greedy_batch(states, j);
        }
        self.grouping.decode_rows(&joints, action);
    }

    /// The mean over the sub-agents of their networks' health.
    fn health(&mut self, probe: &[f32]) -> NetHealth {
        let all: Vec<NetHealth> = self
            .agents
            .iter_mut()
            .map(|a| Learner::health(a, probe))
            .collect();
        NetHealth::mean(&all)
    }

    /// The sub-agents' learning steps together.
    fn take_learn_stats(&mut self) -> LearnStats {
        self.agents
            .iter_mut()
            .map(Learner::take_learn_stats)
            .fold(LearnStats::default(), LearnStats::plus)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action_groups::{mission_mask, PAPER_MISSION_BUDGET};
    use crate::rl::bdq::{greedy_from_q_masked, mask_q, mean_td_target, EpsilonSchedule};
    use crate::rl::learner::train;
    use crate::rl::net::tensor_to_vec;
    use crate::rl::synthetic::SyntheticBandits;
    use burn::tensor::{Tensor, TensorData};
    use robocluster_shared::action::{Action, JOINT_ACTIONS};
    use robocluster_shared::rng::Rng;

    fn small(kind: MultiKind, seed: u64, decay_steps: u64) -> MultiConfig {
        MultiConfig {
            kind,
            agent: BdqConfig {
                seed,
                trunk: vec![64],
                value_hidden: 32,
                branch_hidden: 32,
                epsilon: EpsilonSchedule {
                    start: 1.0,
                    end: 0.05,
                    decay_steps,
                    decay_episodes: 0,
                },
                ..multi_agent_defaults()
            },
            ..MultiConfig::default()
        }
    }

    /// MA-T's three groups: every joint index decodes and re-encodes to itself, and every
    /// one of the 1 166 886 actions maps to the independently computed per-group indices
    /// and back.
    #[test]
    fn ma_t_joint_codec_round_trips_exhaustively() {
        let gr = Grouping::tuned(&SUB_ACTIONS, Some(PAPER_MISSION_BUDGET)).unwrap();
        assert_eq!(
            (0..3).map(|g| gr.joint_size(g)).collect::<Vec<_>>(),
            vec![343, 42, 81]
        );
        for g in 0..3 {
            let mut a = [usize::MAX; 7];
            for j in 0..gr.joint_size(g) {
                gr.decode(g, j, &mut a);
                for (d, &x) in a.iter().enumerate() {
                    if gr.groups()[g].dims.contains(&d) {
                        assert!(x < SUB_ACTIONS[d]);
                    } else {
                        assert_eq!(x, usize::MAX, "decode writes only its dimensions");
                    }
                }
                assert_eq!(gr.encode(g, &a), j);
            }
        }
        let (mut joints, mut back) = ([0usize; 3], [0usize; 7]);
        for idx in 0..JOINT_ACTIONS {
            let l = Action::from_joint_index(idx).unwrap().levels();
            let a: [usize; 7] = l.map(usize::from);
            gr.encode_all(&a, &mut joints);
            let expected = [
                (a[2] * 7 + a[3]) * 7 + a[4],
                a[5] * 6 + a[6],
                a[0] * 9 + a[1],
            ];
            assert_eq!(joints, expected, "action {a:?}");
            gr.decode_all(&joints, &mut back);
            assert_eq!(back, a);
        }
    }

    /// MA-S's groups are the dimensions themselves; a custom grouping in mixed radix.
    #[test]
    fn ma_s_and_custom_codecs() {
        let gr = Grouping::standard(&SUB_ACTIONS).unwrap();
        assert_eq!(gr.groups().len(), 7);
        assert_eq!(gr.groups()[6].name, "merging");
        let a = [8usize, 3, 0, 6, 2, 5, 4];
        let mut j = [0; 7];
        gr.encode_all(&a, &mut j);
        assert_eq!(j, a);
        let gr = MultiConfig {
            kind: MultiKind::Custom {
                groups: vec![vec![2, 0], vec![1]],
            },
            ..MultiConfig::default()
        }
        .grouping(&[3, 4, 5])
        .unwrap();
        let mut j = [0; 2];
        gr.encode_all(&[2, 3, 4], &mut j);
        assert_eq!(j, [4 * 3 + 2, 3]);
        let mut back = [0; 3];
        gr.decode_all(&j, &mut back);
        assert_eq!(back, [2, 3, 4]);
        assert!(Grouping::new(&[3, 4], vec![Group::new("a", vec![0])]).is_err());
        assert!(Grouping::new(&[3, 4], vec![Group::new("a", vec![0, 1, 0])]).is_err());
        assert!(Grouping::new(
            &[3],
            vec![Group::new("a", vec![0]).with_mask(vec![false; 3])]
        )
        .is_err());
        assert!(Grouping::tuned(&[3, 4, 5, 6, 7, 8, 9], Some(6)).is_err());
        assert!(Grouping::tuned(&[3, 4, 5, 6, 7, 8, 9], None).is_ok());
    }

    /// The masks: the budget is 6 for the paper's settings and every task set; 159, 42 and
    /// 45 joint sub-actions remain; the paper's example (6, 6, 6) is out; each rule holds.
    /// `Grouping::allows` under MA-T's masks (budget 6), worked by hand on set 3's tuned
    /// static rule (2,1,3,4,3,2,2): its mission levels (3, 4, 3) sum to 10 > 6, so MA-T may
    /// not take it. The nearest allowed action in L1 distance is (2,1,3,6,3,2,2) at distance
    /// 2 (search kept whole: finite levels 3 + 3 = 6), the only one that close: lowering the
    /// finite levels to a sum of 6 costs 4, and making exploration or rescue whole leaves 7.
    #[test]
    fn allows_reads_every_group_mask() {
        let gr = Grouping::tuned(&SUB_ACTIONS, Some(6)).unwrap();
        assert!(!gr.allows(&[2, 1, 3, 4, 3, 2, 2]));
        assert!(gr.allows(&[2, 1, 3, 6, 3, 2, 2]));
        assert!(!gr.allows(&[1, 2, 3, 6, 3, 2, 2]), "static above moving");
        assert!(!gr.allows(&[2, 1, 3, 6, 3, 2]), "wrong length");
        assert!(!gr.allows(&[2, 1, 3, 6, 7, 2, 2]), "level out of range");
        assert!(Grouping::tuned(&SUB_ACTIONS, None)
            .unwrap()
            .allows(&[2, 1, 3, 4, 3, 2, 2]));
        assert_eq!(
            crate::static_search::nearest_allowed(&SUB_ACTIONS, &[2, 1, 3, 4, 3, 2, 2], |p| {
                gr.allows(p)
            }),
            Some(vec![2, 1, 3, 6, 3, 2, 2])
        );
    }

    #[test]
    fn masks_follow_their_rules() {
        for set in [TaskSet::Set1, TaskSet::Set2, TaskSet::Set3] {
            assert_eq!(mission_budget(&Settings::paper(set)), PAPER_MISSION_BUDGET);
        }
        assert_eq!(MultiConfig::default().mission_budget, 6);
        let gr = Grouping::tuned(&SUB_ACTIONS, Some(6)).unwrap();
        assert_eq!(
            (0..3).map(|g| gr.allowed_count(g)).collect::<Vec<_>>(),
            vec![159, 42, 45]
        );
        let mut a = [0usize; 7];
        for j in 0..343 {
            gr.decode(0, j, &mut a);
            let (e, s, r) = (a[2], a[3], a[4]);
            let tops = [e, s, r].iter().filter(|&&l| l == 6).count();
            let finite: usize = [e, s, r].iter().filter(|&&l| l < 6).sum();
            assert_eq!(gr.is_allowed(0, j), tops <= 1 && finite <= 6, "{e} {s} {r}");
        }
        let mission = |e: usize, s: usize, r: usize| gr.is_allowed(0, (e * 7 + s) * 7 + r);
        assert!(!mission(6, 6, 6), "the paper's example");
        assert!(!mission(6, 6, 0) && !mission(5, 1, 1) && !mission(6, 4, 3));
        assert!(mission(6, 0, 0) && mission(0, 6, 0) && mission(0, 0, 6) && mission(0, 0, 0));
        assert!(mission(6, 3, 3) && mission(2, 2, 2) && mission(5, 1, 0));
        for j in 0..81 {
            gr.decode(2, j, &mut a);
            assert_eq!(gr.is_allowed(2, j), a[1] <= a[0]);
        }
        // Action::KEEP_ALL: energy (0, 0) and regular (6, 5) allowed, mission (6, 6, 6) not.
        let keep_all = Action::KEEP_ALL.levels().map(usize::from);
        let mut joints = [0; 3];
        gr.encode_all(&keep_all, &mut joints);
        assert_eq!(
            [0, 1, 2].map(|g| gr.is_allowed(g, joints[g])),
            [false, true, true]
        );
        // A tighter budget masks more and never everything.
        assert_eq!(mission_mask(0).iter().filter(|&&x| x).count(), 4);
    }

    /// Demonstrations reach every sub-agent as its group's joint sub-action; an action that
    /// a group's mask disqualifies (all three mission tasks unbounded) is refused by the
    /// group's name and leaves the learner without demonstrations.
    #[test]
    fn demonstrations_are_split_into_joint_sub_actions() {
        let mut ma = MultiAgent::new(
            small(MultiKind::MaT, 3, 0),
            5,
            &SUB_ACTIONS,
            &Device::flex(),
        )
        .unwrap();
        let gr = ma.grouping().clone();
        let (s, s2) = ([0.1f32; 5], [0.2f32; 5]);
        let mut bad = ReplayMemory::new(2, 5, 7);
        bad.push(Transition {
            state: &s,
            action: &[2, 1, 6, 6, 6, 1, 2],
            reward: 1.0,
            next_state: &s2,
            done: false,
        });
        let e = ma.set_demonstrations(&bad).unwrap_err().to_string();
        assert!(e.contains("`mission`"), "{e}");
        assert!(ma.agents().iter().all(|a| a.demonstrations().is_none()));
        let action = [2usize, 1, 2, 1, 2, 1, 2];
        let mut good = ReplayMemory::new(3, 5, 7);
        good.push(Transition {
            state: &s,
            action: &action,
            reward: 1.0,
            next_state: &s2,
            done: false,
        });
        good.push(Transition {
            state: &s2,
            action: &action,
            reward: -1.0,
            next_state: &s,
            done: true,
        });
        ma.set_demonstrations(&good).unwrap();
        for (g, agent) in ma.agents().iter().enumerate() {
            let d = agent.demonstrations().unwrap();
            assert_eq!(d.len(), 2);
            let (st, a, r, st2, done) = d.get(1);
            assert_eq!(
                (st, a[0] as usize, r, st2, done),
                (&s2[..], gr.encode(g, &action), -1.0, &s[..], true)
            );
        }
    }

    /// No masked joint sub-action is ever taken: at epsilon 1 (every allowed one is drawn),
    /// at epsilon 0.3, and greedily over states where the unmasked argmax is often masked.
    #[test]
    fn masked_joint_actions_are_never_chosen() {
        let mut config = small(MultiKind::MaT, 3, 0);
        config.agent.epsilon = EpsilonSchedule {
            start: 1.0,
            end: 1.0,
            decay_steps: 0,
            decay_episodes: 0,
        };
        let mut ma = MultiAgent::new(config, 5, &SUB_ACTIONS, &Device::flex()).unwrap();
        let gr = ma.grouping().clone();
        let mut rng = Rng::new(4);
        let mut state = vec![0.0f32; 5];
        let (mut action, mut joints) = ([0usize; 7], [0usize; 3]);
        let mut seen: Vec<Vec<bool>> = (0..3).map(|g| vec![false; gr.joint_size(g)]).collect();
        for _ in 0..20_000 {
            state
                .iter_mut()
                .for_each(|x| *x = rng.uniform(-1.0, 1.0) as f32);
            ma.act(&state, &mut action);
            gr.encode_all(&action, &mut joints);
            for g in 0..3 {
                assert!(gr.is_allowed(g, joints[g]), "explored a masked action");
                seen[g][joints[g]] = true;
            }
        }
        for (g, s) in seen.iter().enumerate() {
            assert_eq!(s.iter().filter(|&&x| x).count(), gr.allowed_count(g));
        }
        let fresh = greedy_respects_mask(&mut ma, &mut rng);

        // Epsilon 0.3 (some greedy picks) after some learning, then greedy.
        let mut config = small(MultiKind::MaT, 5, 0);
        config.agent.epsilon = EpsilonSchedule {
            start: 0.3,
            end: 0.3,
            decay_steps: 0,
            decay_episodes: 0,
        };
        let mut ma = MultiAgent::new(config, 5, &SUB_ACTIONS, &Device::flex()).unwrap();
        let mut next = vec![0.0f32; 5];
        for i in 0..300 {
            state
                .iter_mut()
                .for_each(|x| *x = rng.uniform(-1.0, 1.0) as f32);
            next.iter_mut()
                .for_each(|x| *x = rng.uniform(-1.0, 1.0) as f32);
            ma.act(&state, &mut action);
            gr.encode_all(&action, &mut joints);
            assert!((0..3).all(|g| gr.is_allowed(g, joints[g])));
            ma.observe(Transition {
                state: &state,
                action: &action,
                reward: rng.uniform(0.0, 1.0) as f32,
                next_state: &next,
                done: i % 7 == 0,
            });
        }
        assert!(ma.updates() > 0);
        let trained = greedy_respects_mask(&mut ma, &mut rng);
        println!("unmasked argmax masked: {fresh} / 900 fresh, {trained} / 900 trained");
        assert!(fresh > 100, "the test must exercise the mask");
    }

    /// Greedy acting (learner and frozen policy) on 300 random states never takes a masked
    /// joint sub-action and is the argmax over the allowed ones. Returns how often the
    /// unmasked argmax would have been masked.
    fn greedy_respects_mask(ma: &mut MultiAgent, rng: &mut Rng) -> usize {
        let gr = ma.grouping().clone();
        let policy = ma.policy();
        let mut state = vec![0.0f32; ma.state_len()];
        let (mut action, mut frozen, mut joints) = ([0usize; 7], [0usize; 7], [0usize; 3]);
        let mut would_be_masked = 0;
        for _ in 0..300 {
            state
                .iter_mut()
                .for_each(|x| *x = rng.uniform(-3.0, 3.0) as f32);
            ma.act_greedy(&state, &mut action);
            gr.encode_all(&action, &mut joints);
            let q = policy.q_values(&state, 1);
            for g in 0..3 {
                assert!(gr.is_allowed(g, joints[g]), "greedy took a masked action");
                let best = (0..q[g].len())
                    .filter(|&j| gr.is_allowed(g, j))
                    .fold(None, |b: Option<usize>, j| match b {
                        Some(b) if q[g][b] >= q[g][j] => Some(b),
                        _ => Some(j),
                    })
                    .unwrap();
                assert_eq!(joints[g], best, "the argmax over the allowed ones");
                let raw = (0..q[g].len()).fold(0, |b, j| if q[g][j] > q[g][b] { j } else { b });
                would_be_masked += usize::from(!gr.is_allowed(g, raw));
            }
            policy.greedy(&state, &mut frozen);
            assert_eq!(frozen, action);
        }
        would_be_masked
    }

    /// The learning target's online argmax skips masked sub-actions. Online Q(s', ·) rows
    /// [5, 1, 3, 2] and [0, 9, 4, 8], target rows [10, 20, 30, 40] and [1, 2, 3, 4], sub-action
    /// 1 masked: unmasked double Q picks (0, 1) -> 10 and 2; masked it picks (0, 3) -> 10 and
    /// 4. r = [1, 1], gamma 0.5: y = [6, 2] unmasked, [6, 3] masked.
    #[test]
    fn masked_argmax_in_the_target() {
        let d = Device::flex();
        let t2 = |v: &[f32], shape: [usize; 2]| {
            Tensor::<2>::from_data(TensorData::new(v.to_vec(), shape), &d)
        };
        let online = t2(&[5.0, 1.0, 3.0, 2.0, 0.0, 9.0, 4.0, 8.0], [2, 4]);
        let target = t2(&[10.0, 20.0, 30.0, 40.0, 1.0, 2.0, 3.0, 4.0], [2, 4]);
        let allowed = [true, false, true, true];
        let masked = mask_q(online.clone(), &allowed);
        let m = tensor_to_vec(masked.clone().into_data());
        assert_eq!(m[1], f32::NEG_INFINITY);
        assert_eq!(m[5], f32::NEG_INFINITY);
        assert_eq!((m[0], m[3], m[7]), (5.0, 2.0, 8.0));
        assert_eq!(
            tensor_to_vec(masked.clone().argmax(1).float().into_data()),
            vec![0.0, 3.0]
        );
        let r = t2(&[1.0, 1.0], [2, 1]);
        let nd = t2(&[1.0, 1.0], [2, 1]);
        let y = mean_td_target(
            r.clone(),
            nd.clone(),
            0.5,
            &[online],
            std::slice::from_ref(&target),
        );
        assert_eq!(tensor_to_vec(y.into_data()), vec![6.0, 2.0]);
        let y = mean_td_target(r, nd, 0.5, &[masked], &[target]);
        assert_eq!(tensor_to_vec(y.into_data()), vec![6.0, 3.0]);
        // The host-side masked argmax agrees.
        let mut out = [0usize; 1];
        let mask = vec![allowed.to_vec()];
        greedy_from_q_masked(&[0.0, 9.0, 4.0, 8.0], &[4], Some(&mask), &mut out);
        assert_eq!(out, [3]);
    }

    /// The first seed from `from` whose bandits' best arms are all allowed by MA-T's masks in
    /// every context.
    fn bandits_allowed_by_ma_t(contexts: usize, from: u64) -> SyntheticBandits {
        let gr = Grouping::tuned(&SUB_ACTIONS, Some(PAPER_MISSION_BUDGET)).unwrap();
        let mut joints = [0; 3];
        (from..)
            .map(|seed| SyntheticBandits::new(SUB_ACTIONS.to_vec(), contexts, 1, seed))
            .find(|env| {
                (0..contexts).all(|c| {
                    gr.encode_all(env.best(c), &mut joints);
                    (0..3).all(|g| gr.is_allowed(g, joints[g]))
                })
            })
            .unwrap()
    }

    /// MA-T, masks on, learns the 7 contextual bandits of the BDQ test's sizes ([9, 9, 7, 7,
    /// 7, 7, 6] arms, 4 contexts, one-step episodes), on bandits whose best arms the masks
    /// allow (the first such seed from 21; with the masks on, MA-T could not score on arms
    /// it may not take): after 4000 one-step episodes (epsilon decayed over 3000) its greedy
    /// policy picks the best arm in at least 26 of the 28 (context, dimension) pairs; with
    /// these seeds (learner 0, the first of the sweep below), in 27. Random play: about 13 %.
    ///
    /// Why more episodes than BDQ's 2500 and not always 28/28: the mission sub-agent must find
    /// the best of 159 allowed joint arms per context (BDQ: 7 arms per branch), with a
    /// 256-transition memory. Over 8 seeds (learner 0..8, bandits from 21 + 100 * seed), with
    /// `super::adam`'s optimizer: 27, 28, 27, 27, 27, 26, 28, 26 of 28 after 4000 episodes.
    /// Outside that sweep, learner 5 on bandits from 21 reaches 24/28: the bound is not met
    /// by every seed.
    #[test]
    fn ma_t_learns_contextual_bandits() {
        let mut env = bandits_allowed_by_ma_t(4, 21);
        let mut ma = MultiAgent::for_env(small(MultiKind::MaT, 0, 3000), &env).unwrap();
        let before = env.accuracy(|s, a| ma.act_greedy(s, a));
        let stats = train(&mut ma, &mut env, 4000, |_| {});
        let after = env.accuracy(|s, a| ma.act_greedy(s, a));
        let late: f32 = stats[3900..].iter().map(|s| s.episode_return).sum::<f32>() / 100.0;
        println!("MA-T: accuracy {before} -> {after}, late return {late}");
        assert!(before < 0.5, "accuracy before training {before}");
        assert!(
            after >= 26.0 / 28.0 - 1e-6,
            "greedy accuracy after training {after}"
        );
        assert!(late > 0.8, "mean return of the last 100 episodes {late}");
        assert_eq!(ma.steps(), 4000);
        assert!(stats.last().unwrap().mean_loss.is_some());
    }

    /// MA-S on the same bandits after 2500 episodes: reported, and asserted only to beat
    /// random play (about 13 %). The bandits are independent per dimension, the case where
    /// seven independent learners have no coordination to learn, so MA-S does well here
    /// (28/28 over 6 seeds); the paper's MA-S trouble is on the mission, whose dimensions
    /// interact.
    #[test]
    fn ma_s_on_contextual_bandits() {
        let mut env = bandits_allowed_by_ma_t(4, 21);
        let mut ma = MultiAgent::for_env(small(MultiKind::MaS, 5, 1500), &env).unwrap();
        train(&mut ma, &mut env, 2500, |_| {});
        let after = env.accuracy(|s, a| ma.act_greedy(s, a));
        println!("MA-S: accuracy {after}");
        assert!(after > 0.3, "greedy accuracy after training {after}");
    }

    /// MA-S and MA-T resumed from a resumable checkpoint continue bit for bit.
    #[test]
    fn resumable_checkpoint_continues_bit_for_bit() {
        for kind in [MultiKind::MaS, MultiKind::MaT] {
            let mut env = bandits_allowed_by_ma_t(3, 0);
            let mut ma = MultiAgent::for_env(small(kind.clone(), 9, 100), &env).unwrap();
            train(&mut ma, &mut env, 45, |_| {});
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("ma");
            ma.save_resumable(&path).unwrap();
            let mut resumed = MultiAgent::load_resumable(&path, &Device::flex()).unwrap();
            let mut env2 = env.clone();
            let a = train(&mut ma, &mut env, 30, |_| {});
            let b = train(&mut resumed, &mut env2, 30, |_| {});
            assert_eq!(a, b, "{kind:?}");
            let mut rng = Rng::new(1);
            let states: Vec<f32> = (0..8 * 4).map(|_| rng.uniform(-2.0, 2.0) as f32).collect();
            assert_eq!(
                ma.policy().q_values(&states, 8),
                resumed.policy().q_values(&states, 8),
                "{kind:?}"
            );
        }
    }

    /// Save, load (learner and frozen policy): same greedy actions and Q-values, bit for bit,
    /// same counters and masks; no temporary file left.
    #[test]
    fn checkpoint_round_trip() {
        let mut env = bandits_allowed_by_ma_t(3, 0);
        let mut ma = MultiAgent::for_env(small(MultiKind::MaT, 9, 100), &env).unwrap();
        train(&mut ma, &mut env, 60, |_| {});
        assert!(ma.updates() > 0);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ma_t");
        ma.save(&path).unwrap();
        let mut names: Vec<String> = std::fs::read_dir(&path)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(
            names,
            [
                "agent0_mission.bpk",
                "agent0_mission.json",
                "agent1_regular.bpk",
                "agent1_regular.json",
                "agent2_energy.bpk",
                "agent2_energy.json",
                "multi.json"
            ]
        );
        assert_eq!(checkpoint_files(&path).unwrap().len(), 7);

        let mut rng = Rng::new(1);
        let states: Vec<f32> = (0..8 * 4).map(|_| rng.uniform(-2.0, 2.0) as f32).collect();
        let policy = ma.policy();
        let q0 = policy.q_values(&states, 8);
        let mut loaded = MultiAgent::load(&path, &Device::flex()).unwrap();
        let frozen = MultiPolicy::load(&path, &Device::flex()).unwrap();
        assert_eq!(loaded.policy().q_values(&states, 8), q0);
        assert_eq!(frozen.q_values(&states, 8), q0);
        assert_eq!(loaded.grouping(), ma.grouping());
        assert_eq!(frozen.grouping(), ma.grouping());
        assert_eq!(loaded.config(), ma.config());
        assert_eq!(
            (loaded.steps(), loaded.episodes(), loaded.updates()),
            (ma.steps(), ma.episodes(), ma.updates())
        );
        for (g, (a, b)) in loaded.agents().iter().zip(ma.agents()).enumerate() {
            assert!(a.action_mask().is_some() == (g != 1));
            assert_eq!(a.action_mask(), b.action_mask());
            assert_eq!(a.target().q_values(&states, 8), q0[g]);
        }
        let (mut a0, mut a1, mut a2) = ([0usize; 7], [0usize; 7], [0usize; 7]);
        for s in states.chunks(4) {
            ma.act_greedy(s, &mut a0);
            loaded.act_greedy(s, &mut a1);
            frozen.greedy(s, &mut a2);
            assert_eq!((a0, a0), (a1, a2));
        }
        // Training goes on from the loaded learner.
        train(&mut loaded, &mut env, 40, |_| {});
        assert_eq!(loaded.steps(), ma.steps() + 40);
    }

    /// Defaults are Table VII's multi-agent settings; a partial `agent` table keeps gamma
    /// 0.90; TOML and JSON round trips.
    #[test]
    fn config_defaults_and_serde() {
        let c = MultiConfig::default();
        assert_eq!(c.kind, MultiKind::MaT);
        let a = &c.agent;
        assert_eq!(
            (
                a.learning_rate,
                a.gamma,
                a.target_update_every,
                a.memory_capacity,
                a.batch_size
            ),
            (1e-3, 0.90, 40, 256, 32)
        );
        let partial: MultiConfig =
            toml::from_str("kind = \"ma_s\"\n[agent]\nseed = 3\nbatch_size = 16\n").unwrap();
        assert_eq!(partial.kind, MultiKind::MaS);
        assert_eq!(
            (
                partial.agent.gamma,
                partial.agent.seed,
                partial.agent.batch_size
            ),
            (0.90, 3, 16)
        );
        let partial: MultiConfig = serde_json::from_str(r#"{"agent": {"gamma": 0.5}}"#).unwrap();
        assert_eq!((partial.agent.gamma, partial.kind), (0.5, MultiKind::MaT));
        let empty: MultiConfig = toml::from_str("").unwrap();
        assert_eq!(empty, c);
        let custom = MultiConfig {
            kind: MultiKind::Custom {
                groups: vec![vec![0, 1], vec![2]],
            },
            ..small(MultiKind::MaS, 1, 10)
        };
        let text = toml::to_string(&custom).unwrap();
        assert_eq!(toml::from_str::<MultiConfig>(&text).unwrap(), custom);
        let json = serde_json::to_string(&custom).unwrap();
        assert_eq!(serde_json::from_str::<MultiConfig>(&json).unwrap(), custom);
    }

    /// Same seed, same run, bit for bit; sub-agents are seeded apart.
    #[test]
    fn training_is_deterministic_and_sub_agents_differ() {
        let run = || {
            let mut env = SyntheticBandits::new(vec![3, 4, 2, 3, 2, 2, 3], 3, 2, 8);
            let mut ma = MultiAgent::for_env(small(MultiKind::MaTUnmasked, 9, 50), &env).unwrap();
            let stats = train(&mut ma, &mut env, 40, |_| {});
            let layers: Vec<_> = ma
                .agents_mut()
                .iter_mut()
                .map(|a| a.policy().layers())
                .collect();
            (stats, layers)
        };
        let (s1, l1) = run();
        assert_eq!((s1.clone(), l1.clone()), run());
        assert_ne!(l1[1][0], l1[2][0], "own initialisation per sub-agent");
    }

    /// The sub-agents split over two threads give the same run, bit for bit, as on one:
    /// MA-T (3 sub-agents: 1 beside 2) and MA-S (7: 3 beside 4), each pre-trained on
    /// demonstrations first.
    #[test]
    fn second_thread_changes_no_bit() {
        for kind in [MultiKind::MaTUnmasked, MultiKind::MaS] {
            let run = |threads: Threads| {
                let mut env = SyntheticBandits::new(vec![3, 4, 2, 3, 2, 2, 3], 3, 2, 8);
                let mut config = small(kind.clone(), 9, 50);
                config.agent.demo.pretrain_steps = 20;
                config.agent.demo.margin_weight = 1.0;
                let mut ma = MultiAgent::for_env(config, &env).unwrap();
                ma.set_threads(threads);
                let mut demos = ReplayMemory::new(16, env.state_len(), 7);
                let mut rng = Rng::new(4);
                for i in 0..16 {
                    let s: Vec<f32> = (0..env.state_len())
                        .map(|_| rng.next_f64() as f32)
                        .collect();
                    let a: Vec<usize> = [3, 4, 2, 3, 2, 2, 3].iter().map(|&n| i % n).collect();
                    demos.push(Transition {
                        state: &s,
                        action: &a,
                        reward: rng.next_f64() as f32,
                        next_state: &s,
                        done: i % 4 == 3,
                    });
                }
                ma.set_demonstrations(&demos).unwrap();
                let pretrained = ma.pretrain();
                assert!(pretrained.is_some());
                let stats = train(&mut ma, &mut env, 40, |_| {});
                assert!(ma.updates() > 100, "{kind:?}: {} updates", ma.updates());
                let layers: Vec<_> = ma
                    .agents_mut()
                    .iter_mut()
                    .map(|a| (a.policy().layers(), a.target().layers()))
                    .collect();
                (pretrained, stats, layers)
            };
            assert_eq!(run(Threads::One), run(Threads::Two), "{kind:?}");
        }
    }

    /// [`Bdq::set_action_mask`] rejects a mask of the wrong shape or allowing nothing, and
    /// `None` lifts it.
    #[test]
    fn bdq_action_mask_is_checked() {
        let c = small(MultiKind::MaS, 1, 10).agent;
        let mut b = Bdq::new(c, 3, &[4], &Device::flex()).unwrap();
        assert!(b.set_action_mask(Some(vec![vec![true; 3]])).is_err());
        assert!(b.set_action_mask(Some(vec![vec![false; 4]])).is_err());
        assert!(b
            .set_action_mask(Some(vec![vec![true; 4], vec![true]]))
            .is_err());
        assert!(b.action_mask().is_none());
        b.set_action_mask(Some(vec![vec![false, false, true, false]]))
            .unwrap();
        let mut a = [0usize];
        for _ in 0..50 {
            b.act(&[0.1, 0.2, 0.3], &mut a);
            assert_eq!(a, [2]);
        }
        b.set_action_mask(None).unwrap();
        assert!(b.action_mask().is_none());
    }

    /// A learner can move to another thread.
    #[test]
    fn learner_is_send() {
        fn send<T: Send>() {}
        send::<MultiAgent>();
        send::<MultiPolicy>();
    }
}
