//! The branching dueling Q-network (paper IV-B-1, Fig. 6; Tavakoli et al., AAAI 2018).
//!
//! One network type serves every learner: BDQ uses it with 7 branches, and a dueling DQN (one
//! sub-agent of MA-S or MA-T) is the same network with a single branch.
//!
//! ```text
//! state ─► trunk (Linear+ReLU, default 512, 256) ─► h ─┬─► value hidden (128, ReLU) ─► V(s)      [B, 1]
//!                                                      ├─► branch 1 hidden (128, ReLU) ─► A_1(s, ·) [B, n_1]
//!                                                      ├─► ...
//!                                                      └─► branch N hidden (128, ReLU) ─► A_N(s, ·) [B, n_N]
//!
//! Q_d(s, a_d) = V(s) + (A_d(s, a_d) - mean_{a'} A_d(s, a'))         (eq. 13, "reduceLocalMean")
//! ```
//!
//! The heads are linear. The learner may scale the gradient that flows back into the trunk
//! (BDQ scales it by `1/(N+1)`, one share per stream) with [`scale_gradient`], which leaves the
//! forward value unchanged.
//!
//! Parameters are initialised from our own seeded generator ([`Rng`]), not from burn's device
//! RNG: the Flex backend keeps one process-wide seed, so two learners built on parallel threads
//! would otherwise race for it. Each weight and bias is drawn from `U(-k, k)` with
//! `k = 1/sqrt(fan_in)` (burn's and PyTorch's default for linear layers).
//!
//! # The padded form of the heads
//!
//! The forward pass runs each stream's layers on their own, then puts the N branches'
//! advantages side by side in one branch-major tensor `[N, B, W]`, `W = max_d n_d`, each
//! branch padded with zero columns (issue 15). Eq. 13 is then taken once on that tensor, the
//! mean over a branch's `n_d` sub-actions being the padded row's sum divided by `n_d`
//! ([`BranchingQNet::q_padded`]); the padding is masked before any argmax
//! ([`BranchingQNet::padding_mask`]) and never gathered, so the learner's target, argmax and
//! loss are a handful of tensor operations instead of a handful per branch. It is the same
//! function as eq. 13 branch by branch; only the order of float summation may differ (the
//! tests compare the values and gradients with the per-branch form).
//!
//! Fusing the layers themselves was measured and is not done (docs/PERFORMANCE.md, "The
//! replay step"): the value and branch hidden layers as one `[256, 1024]` matmul, their
//! weights concatenated along the output axis at forward time, made the replay step 1.3 ms
//! slower (the 1 MB concatenation, three times per step, and its page faults cost more than
//! the seven matmul calls it saves), and the branch output layers as one batched matmul of
//! padded, stacked weights were slower than seven small matmuls.
//!
//! # Noisy heads
//!
//! A network may carry NoisyNet's learnable noise scales on its head layers
//! ([`BranchingQNet::with_noise_scales`], [`NoisyScales`]; issue 15's noisy-layer lever). The
//! noisy forward pass ([`BranchingQNet::q_padded_noisy`]) adds, per head layer, factorised
//! Gaussian noise scaled by them ([`HeadNoise`]); every other pass, and [`layers`], is the
//! mean network, which is what evaluation, export and the firmware see. Only the learner
//! ([`super::bdq`], `exploration = { noisy = ... }`) draws noise.
//!
//! [`layers`]: BranchingQNet::layers
//!
//! [`BranchingQNet::layers`] exports every layer as `f32` vectors (weights row-major
//! `[out][in]`) in a fixed order, for the int8 exporter; [`BranchingQNet::from_layers`] is its
//! inverse.

use std::path::Path;

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::store::ModuleRecord;
use burn::tensor::activation::relu;
use burn::tensor::ops::PadMode;
use burn::tensor::{Bool, Device, Tensor, TensorData};
use robocluster_shared::rng::{derive_seed, Rng};
use serde::{Deserialize, Serialize};

/// Errors of network construction and of checkpoint reading and writing.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// The configuration or the supplied weights are inconsistent.
    #[error("invalid network: {0}")]
    Invalid(String),
    /// A file could not be read or written.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The JSON metadata next to a checkpoint could not be (de)serialised.
    #[error("checkpoint metadata: {0}")]
    Json(#[from] serde_json::Error),
    /// burn's record (burnpack) could not be written, read or applied.
    #[error("checkpoint record: {0}")]
    Record(String),
}

fn default_trunk() -> Vec<usize> {
    vec![512, 256]
}
fn default_hidden() -> usize {
    128
}

/// Sizes of a [`BranchingQNet`]. Serialisable, so it can live in a settings file and next to a
/// checkpoint.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct BranchingNetConfig {
    /// Length of the state vector.
    pub inputs: usize,
    /// Widths of the shared trunk's ReLU layers, input side first (default `[512, 256]`).
    #[serde(default = "default_trunk")]
    pub trunk: Vec<usize>,
    /// Width of the value stream's hidden ReLU layer (default 128).
    #[serde(default = "default_hidden")]
    pub value_hidden: usize,
    /// Width of each branch's hidden ReLU layer (default 128).
    #[serde(default = "default_hidden")]
    pub branch_hidden: usize,
    /// Sub-actions per branch (one entry per action dimension).
    pub sub_actions: Vec<usize>,
}

impl BranchingNetConfig {
    /// The reference sizes (trunk `[512, 256]`, value and branch hidden layers of 128) for
    /// `inputs` state features and the given sub-actions per branch.
    pub fn new(inputs: usize, sub_actions: Vec<usize>) -> Self {
        BranchingNetConfig {
            inputs,
            trunk: default_trunk(),
            value_hidden: default_hidden(),
            branch_hidden: default_hidden(),
            sub_actions,
        }
    }

    /// The indices, in [`layer_shapes`](Self::layer_shapes)' order, of the head layers
    /// (value hidden, value out, each branch's hidden and out): the layers that carry noise
    /// scales in a noisy network ([`BranchingQNet::with_noise_scales`]).
    pub fn head_layers(&self) -> std::ops::Range<usize> {
        self.trunk.len()..self.trunk.len() + 2 + 2 * self.branches()
    }

    /// The same configuration with other trunk widths.
    pub fn with_trunk(mut self, trunk: Vec<usize>) -> Self {
        self.trunk = trunk;
        self
    }

    /// The same configuration with another value-stream hidden width.
    pub fn with_value_hidden(mut self, width: usize) -> Self {
        self.value_hidden = width;
        self
    }

    /// The same configuration with another branch hidden width.
    pub fn with_branch_hidden(mut self, width: usize) -> Self {
        self.branch_hidden = width;
        self
    }

    /// Number of branches (action dimensions).
    pub fn branches(&self) -> usize {
        self.sub_actions.len()
    }

    /// Total number of outputs, `sum_d n_d`.
    pub fn total_sub_actions(&self) -> usize {
        self.sub_actions.iter().sum()
    }

    /// Width of the trunk's output (the input width if the trunk is empty).
    pub fn trunk_out(&self) -> usize {
        self.trunk.last().copied().unwrap_or(self.inputs)
    }

    /// Check that every size is positive and that there is at least one branch.
    pub fn validate(&self) -> Result<(), NetError> {
        let bad = |what: &str| Err(NetError::Invalid(what.to_string()));
        if self.inputs == 0 {
            return bad("inputs must be >= 1");
        }
        if self.trunk.contains(&0) {
            return bad("trunk widths must be >= 1");
        }
        if self.value_hidden == 0 || self.branch_hidden == 0 {
            return bad("hidden widths must be >= 1");
        }
        if self.sub_actions.is_empty() {
            return bad("at least one branch is needed");
        }
        if self.sub_actions.contains(&0) {
            return bad("every branch needs at least one sub-action");
        }
        Ok(())
    }

    /// `(inputs, outputs)` of every linear layer, in the canonical order of
    /// [`BranchingQNet::layers`]: trunk layers input side first, value hidden, value out, then
    /// for each branch its hidden layer and its output layer.
    pub fn layer_shapes(&self) -> Vec<(usize, usize)> {
        let mut shapes = Vec::new();
        let mut width = self.inputs;
        for &w in &self.trunk {
            shapes.push((width, w));
            width = w;
        }
        shapes.push((width, self.value_hidden));
        shapes.push((self.value_hidden, 1));
        for &n in &self.sub_actions {
            shapes.push((width, self.branch_hidden));
            shapes.push((self.branch_hidden, n));
        }
        shapes
    }

    /// Build the network on `device` with parameters drawn from `seed` by the default scheme
    /// ([`InitScheme::Uniform`], see the module doc). On an autodiff device the parameters
    /// are trainable.
    pub fn init(&self, seed: u64, device: &Device) -> Result<BranchingQNet, NetError> {
        self.init_with(seed, InitScheme::Uniform, device)
    }

    /// Build the network on `device` with parameters drawn from `seed` by `scheme`.
    pub fn init_with(
        &self,
        seed: u64,
        scheme: InitScheme,
        device: &Device,
    ) -> Result<BranchingQNet, NetError> {
        self.validate()?;
        let layers: Vec<LayerWeights> = self
            .layer_shapes()
            .into_iter()
            .enumerate()
            .map(|(i, (inputs, outputs))| {
                let mut rng = Rng::new(derive_seed(seed, i as u64));
                let k = scheme.weight_bound(inputs, outputs);
                let mut draw =
                    |n: usize| -> Vec<f32> { (0..n).map(|_| rng.uniform(-k, k) as f32).collect() };
                let weight = draw(inputs * outputs);
                let bias = match scheme {
                    InitScheme::Uniform => draw(outputs),
                    InitScheme::XavierZeroBias => vec![0.0; outputs],
                };
                LayerWeights {
                    inputs,
                    outputs,
                    weight,
                    bias,
                }
            })
            .collect();
        BranchingQNet::from_layers(self.clone(), &layers, device)
    }
}

/// How a network's parameters are drawn.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InitScheme {
    /// Weights and biases from `U(-k, k)`, `k = 1/sqrt(fan_in)` (burn's and PyTorch's default
    /// for linear layers): the default.
    #[default]
    Uniform,
    /// Weights from Xavier-uniform (Glorot and Bengio 2010), `U(-k, k)` with
    /// `k = sqrt(6 / (fan_in + fan_out))`, and zero biases: the BDQ reference's (TensorFlow's
    /// `glorot_uniform` and zero initializers).
    XavierZeroBias,
}

impl InitScheme {
    /// The bound `k` of the uniform draw of a layer's weights.
    pub fn weight_bound(self, fan_in: usize, fan_out: usize) -> f64 {
        match self {
            InitScheme::Uniform => 1.0 / (fan_in as f64).sqrt(),
            InitScheme::XavierZeroBias => (6.0 / (fan_in + fan_out) as f64).sqrt(),
        }
    }
}

/// The network's health on a set of states (issue 22): how many ReLU units never activate
/// and how far apart its Q-values are.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct NetHealth {
    /// Share of dead units (output `<= 0` on every state) per trunk layer, input side first.
    pub dead_trunk: Vec<f32>,
    /// Share of dead units of the value stream's hidden layer.
    pub dead_value: f32,
    /// Share of dead units over all branch hidden layers together.
    pub dead_branch: f32,
    /// Mean `|Q_d(s, a)|` over the states, branches and sub-actions.
    pub mean_abs_q: f32,
    /// Mean over the states and branches (those with two sub-actions or more) of the gap
    /// between the best and the second-best `Q_d(s, ·)`.
    pub mean_gap: f32,
}

impl NetHealth {
    /// The field-by-field mean of several networks' health (a multi-agent learner's
    /// sub-agents); trunk layers are averaged index by index. The default if `all` is empty.
    pub fn mean(all: &[NetHealth]) -> NetHealth {
        let n = all.len().max(1) as f32;
        let layers = all.iter().map(|h| h.dead_trunk.len()).min().unwrap_or(0);
        let avg = |f: &dyn Fn(&NetHealth) -> f32| all.iter().map(f).sum::<f32>() / n;
        NetHealth {
            dead_trunk: (0..layers).map(|i| avg(&|h| h.dead_trunk[i])).collect(),
            dead_value: avg(&|h| h.dead_value),
            dead_branch: avg(&|h| h.dead_branch),
            mean_abs_q: avg(&|h| h.mean_abs_q),
            mean_gap: avg(&|h| h.mean_gap),
        }
    }
}

/// Share of the columns of `acts` (row-major `[rows][width]`) that are `<= 0` in every row.
pub fn dead_share(acts: &[f32], width: usize) -> f32 {
    if width == 0 {
        return 0.0;
    }
    let mut alive = vec![false; width];
    for row in acts.chunks_exact(width) {
        for (a, &x) in alive.iter_mut().zip(row) {
            *a |= x > 0.0;
        }
    }
    alive.iter().filter(|a| !**a).count() as f32 / width as f32
}

/// Mean `|q|` and mean best-minus-second-best gap per branch of rows of Q-values
/// (row-major `[rows][sum_d n_d]`, branches side by side).
pub fn q_spread(q: &[f32], sub_actions: &[usize]) -> (f32, f32) {
    let width: usize = sub_actions.iter().sum();
    let abs = q.iter().map(|x| x.abs() as f64).sum::<f64>() / q.len().max(1) as f64;
    let (mut gaps, mut count) = (0.0f64, 0usize);
    for row in q.chunks_exact(width.max(1)) {
        let mut offset = 0;
        for &n in sub_actions {
            let branch = &row[offset..offset + n];
            offset += n;
            if n < 2 {
                continue;
            }
            let (mut best, mut second) = (f32::NEG_INFINITY, f32::NEG_INFINITY);
            for &v in branch {
                if v > best {
                    second = best;
                    best = v;
                } else if v > second {
                    second = v;
                }
            }
            gaps += (best - second) as f64;
            count += 1;
        }
    }
    (abs as f32, (gaps / count.max(1) as f64) as f32)
}

/// A forward pass with every hidden activation kept (what [`BranchingQNet::q_padded`] and
/// [`BranchingQNet::health`] read), the advantages in the padded form of the module
/// documentation.
struct Streams {
    /// The trunk layers' outputs, after ReLU.
    trunk: Vec<Tensor<2>>,
    /// The value stream's hidden layer, after ReLU.
    value_hidden: Tensor<2>,
    /// Each branch's hidden layer, after ReLU.
    branch_hidden: Vec<Tensor<2>>,
    /// `V(s)`, `[B, 1]`.
    value: Tensor<2>,
    /// `A_d(s, ·)` of every branch, branch-major and padded: `[N, B, W]` with
    /// `W = max_d n_d`; entries `a >= n_d` are exactly 0.
    advantages: Tensor<3>,
}

/// One linear layer as plain `f32` vectors: `y = W x + b` with `weight` row-major
/// `[outputs][inputs]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LayerWeights {
    /// Input width.
    pub inputs: usize,
    /// Output width.
    pub outputs: usize,
    /// `outputs * inputs` weights, row-major `[out][in]`: `weight[o * inputs + i]`.
    pub weight: Vec<f32>,
    /// `outputs` biases.
    pub bias: Vec<f32>,
}

/// The branching dueling Q-network. See the module documentation for its shape.
#[derive(Module, Debug)]
pub struct BranchingQNet {
    trunk: Vec<Linear>,
    value_hidden: Linear,
    value_out: Linear,
    branch_hidden: Vec<Linear>,
    branch_out: Vec<Linear>,
    /// NoisyNet's noise scales of the head layers, if any ([`BranchingQNet::with_noise_scales`]).
    noise: Option<NoisyScales>,
    #[module(skip)]
    config: BranchingNetConfig,
}

/// The learnable noise scales `sigma` of one factorised Gaussian noisy layer (Fortunato et
/// al., "Noisy Networks for Exploration", ICLR 2018, eq. 9 with factorised noise): the layer
/// computes `y = x (mu_W + sigma_W * eps_W) + mu_b + sigma_b * eps_b`, with `mu` the plain
/// layer's weight and bias.
#[derive(Module, Debug)]
pub struct NoisyScale {
    /// `sigma_W`, burn's layout `[in, out]`.
    weight: Param<Tensor<2>>,
    /// `sigma_b`, `[out]`.
    bias: Param<Tensor<1>>,
}

/// The noise scales of every head layer, in [`BranchingNetConfig::head_layers`]' order:
/// value hidden, value out, then each branch's hidden and out layer. The trunk carries no
/// noise (Rainbow's placement: the dueling streams' layers, not the shared torso).
#[derive(Module, Debug)]
pub struct NoisyScales {
    layers: Vec<NoisyScale>,
}

/// One draw of factorised noise for every head layer (the NoisyNet paper's eq. 10 and 11):
/// per layer of `p` inputs and `q` outputs, `f(eps_i)` for `p` and `f(eps_j)` for `q`
/// standard normal draws, `f(x) = sgn(x) sqrt(|x|)`, so that `eps_W[i][j] = f(eps_i)
/// f(eps_j)` and `eps_b[j] = f(eps_j)`. One draw serves a whole batch.
#[derive(Clone, Debug, PartialEq)]
pub struct HeadNoise {
    /// Per head layer, `(f(eps_in), f(eps_out))`.
    layers: Vec<(Vec<f32>, Vec<f32>)>,
}

/// `f(x) = sgn(x) sqrt(|x|)`, NoisyNet's eq. 11.
pub fn noise_transform(x: f32) -> f32 {
    x.signum() * x.abs().sqrt()
}

/// A standard normal draw by the Box-Muller transform of two uniform draws of `rng`
/// (`u1` in `(0, 1]`, so the logarithm is finite).
pub fn standard_normal(rng: &mut Rng) -> f64 {
    let u1 = 1.0 - rng.next_f64();
    let u2 = rng.next_f64();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

impl HeadNoise {
    /// Fresh noise for the head layers of `config`, from `rng`: each layer's input draws,
    /// then its output draws, layer by layer in [`BranchingNetConfig::head_layers`]' order.
    pub fn draw(config: &BranchingNetConfig, rng: &mut Rng) -> Self {
        let shapes = config.layer_shapes();
        let mut f = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| noise_transform(standard_normal(rng) as f32))
                .collect()
        };
        let layers = shapes[config.head_layers()]
            .iter()
            .map(|&(inputs, outputs)| {
                let f_in = f(inputs);
                (f_in, f(outputs))
            })
            .collect();
        HeadNoise { layers }
    }
}

/// `layer`'s output for `x` (`[B, in]`), with noise: `x mu_W + mu_b + ((x * f_in) sigma_W) *
/// f_out + sigma_b * f_out`, which is `x (mu_W + sigma_W * (f_in f_out^T)) + mu_b + sigma_b *
/// f_out` without forming the `[in, out]` noise matrix. Gradients reach `mu` and `sigma`;
/// the noise is a constant.
fn noisy_forward(
    layer: &Linear,
    scale: &NoisyScale,
    (f_in, f_out): &(Vec<f32>, Vec<f32>),
    x: Tensor<2>,
) -> Tensor<2> {
    let device = x.device();
    let row =
        |v: &Vec<f32>| Tensor::<2>::from_data(TensorData::new(v.clone(), [1, v.len()]), &device);
    let (f_in, f_out) = (row(f_in), row(f_out));
    let mean = layer.forward(x.clone());
    let weight_noise = (x * f_in).matmul(scale.weight.val()) * f_out.clone();
    let bias_noise = scale.bias.val().unsqueeze::<2>() * f_out;
    mean + weight_noise + bias_noise
}

/// Eq. 13: `Q_d(s, a) = V(s) + (A_d(s, a) - (1/n_d) sum_{a'} A_d(s, a'))`.
///
/// `value` is `[B, 1]`, `advantages` is `[B, n_d]`; the result is `[B, n_d]`.
pub fn dueling_aggregate(value: Tensor<2>, advantages: Tensor<2>) -> Tensor<2> {
    let mean = advantages.clone().mean_dim(1);
    advantages - mean + value
}

/// BDQ's share of the gradient that flows back into the shared trunk: `1/(N+1)` for `N`
/// branches, one share per stream (the value stream and each branch).
pub fn trunk_gradient_scale(branches: usize) -> f32 {
    1.0 / (branches as f32 + 1.0)
}

/// The gradient-scaling identity `x * s + detach(x) * (1 - s)`: the same value as `x` in the
/// forward pass, `s` times the gradient in the backward pass. A no-op (returns `x`) for
/// `s == 1` and for tensors without autodiff.
pub fn scale_gradient(x: Tensor<2>, scale: f32) -> Tensor<2> {
    if scale == 1.0 || !x.is_autodiff() {
        return x;
    }
    x.clone().mul_scalar(scale) + x.detach().mul_scalar(1.0 - scale)
}

fn linear_from(w: &LayerWeights, device: &Device) -> Linear {
    // burn stores a linear weight as [in, out] (y = x W + b): transpose our [out][in].
    let mut t = vec![0.0f32; w.inputs * w.outputs];
    for o in 0..w.outputs {
        for i in 0..w.inputs {
            t[i * w.outputs + o] = w.weight[o * w.inputs + i];
        }
    }
    let weight = Tensor::<2>::from_data(TensorData::new(t, [w.inputs, w.outputs]), device);
    let bias = Tensor::<1>::from_data(TensorData::new(w.bias.clone(), [w.outputs]), device);
    Linear {
        weight: Param::from_tensor(weight),
        bias: Some(Param::from_tensor(bias)),
    }
}

fn linear_to(layer: &Linear) -> LayerWeights {
    let w = layer.weight.val();
    let [inputs, outputs] = w.dims();
    let t = tensor_to_vec(w.into_data());
    let mut weight = vec![0.0f32; inputs * outputs];
    for i in 0..inputs {
        for o in 0..outputs {
            weight[o * inputs + i] = t[i * outputs + o];
        }
    }
    let bias = match &layer.bias {
        Some(b) => tensor_to_vec(b.val().into_data()),
        None => vec![0.0; outputs],
    };
    LayerWeights {
        inputs,
        outputs,
        weight,
        bias,
    }
}

/// Read float tensor data as `f32`, whatever its stored float type.
pub(crate) fn tensor_to_vec(data: TensorData) -> Vec<f32> {
    data.try_into_vec_as::<f32>()
        .expect("float tensor data converts to f32")
}

/// Metadata written next to a network checkpoint (`<file>.json`). Other fields (those a BDQ
/// checkpoint adds) are ignored when loading a bare network.
#[derive(Serialize, Deserialize)]
struct NetMeta {
    net: BranchingNetConfig,
    /// Whether the record holds noise scales (absent: false, as in every file before them).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    noisy: bool,
}

impl NoisyScales {
    /// Scales for every head layer of `config` at the factorised initial value
    /// `sigma_0 / sqrt(p)`, `p` the layer's inputs.
    fn initial(config: &BranchingNetConfig, sigma_0: f32, device: &Device) -> Self {
        let shapes = config.layer_shapes();
        let layers = shapes[config.head_layers()]
            .iter()
            .map(|&(inputs, outputs)| {
                let v = sigma_0 / (inputs as f32).sqrt();
                let w = Tensor::<2>::from_data(
                    TensorData::new(vec![v; inputs * outputs], [inputs, outputs]),
                    device,
                );
                let b =
                    Tensor::<1>::from_data(TensorData::new(vec![v; outputs], [outputs]), device);
                NoisyScale {
                    weight: Param::from_tensor(w),
                    bias: Param::from_tensor(b),
                }
            })
            .collect();
        NoisyScales { layers }
    }
}

impl BranchingQNet {
    /// Build a network from explicit layers in the order of
    /// [`BranchingNetConfig::layer_shapes`] (what [`layers`](Self::layers) returns).
    pub fn from_layers(
        config: BranchingNetConfig,
        layers: &[LayerWeights],
        device: &Device,
    ) -> Result<Self, NetError> {
        config.validate()?;
        let shapes = config.layer_shapes();
        if layers.len() != shapes.len() {
            return Err(NetError::Invalid(format!(
                "{} layers given, {} expected",
                layers.len(),
                shapes.len()
            )));
        }
        for (k, (l, &(i, o))) in layers.iter().zip(&shapes).enumerate() {
            if l.inputs != i || l.outputs != o || l.weight.len() != i * o || l.bias.len() != o {
                return Err(NetError::Invalid(format!(
                    "layer {k}: expected {i} -> {o}, got {} -> {} with {} weights and {} biases",
                    l.inputs,
                    l.outputs,
                    l.weight.len(),
                    l.bias.len()
                )));
            }
        }
        let mut it = layers.iter().map(|l| linear_from(l, device));
        let trunk = (0..config.trunk.len())
            .map(|_| it.next().unwrap())
            .collect();
        let value_hidden = it.next().unwrap();
        let value_out = it.next().unwrap();
        let mut branch_hidden = Vec::new();
        let mut branch_out = Vec::new();
        for _ in 0..config.branches() {
            branch_hidden.push(it.next().unwrap());
            branch_out.push(it.next().unwrap());
        }
        Ok(BranchingQNet {
            trunk,
            value_hidden,
            value_out,
            branch_hidden,
            branch_out,
            noise: None,
            config,
        })
    }

    /// The same network with NoisyNet's noise scales on its head layers, each at the
    /// factorised initial value `sigma_0 / sqrt(p)`, `p` the layer's inputs (the paper's 0.5
    /// for `sigma_0`), replacing any it had. The mean weights are unchanged.
    pub fn with_noise_scales(mut self, sigma_0: f32) -> Self {
        let device = self.device();
        self.noise = Some(NoisyScales::initial(&self.config, sigma_0, &device));
        self
    }

    /// Whether the head layers carry noise scales ([`with_noise_scales`]).
    ///
    /// [`with_noise_scales`]: Self::with_noise_scales
    pub fn is_noisy(&self) -> bool {
        self.noise.is_some()
    }

    /// The noise scales as `(sigma_W, sigma_b)` per head layer (`sigma_W` row-major
    /// `[out][in]`, as [`LayerWeights`]), `None` without noisy heads.
    pub fn noise_scales(&self) -> Option<Vec<LayerWeights>> {
        let scales = self.noise.as_ref()?;
        let layers = scales.layers.iter().map(|s| {
            linear_to(&Linear {
                weight: s.weight.clone(),
                bias: Some(s.bias.clone()),
            })
        });
        Some(layers.collect())
    }

    /// The network's sizes.
    pub fn config(&self) -> &BranchingNetConfig {
        &self.config
    }

    /// Sub-actions per branch.
    pub fn sub_actions(&self) -> &[usize] {
        &self.config.sub_actions
    }

    /// Every layer as `f32` vectors (weights row-major `[out][in]`), in the order input →
    /// trunk → value hidden → value out → for each branch: hidden, out (the order of
    /// [`BranchingNetConfig::layer_shapes`]).
    pub fn layers(&self) -> Vec<LayerWeights> {
        let mut out: Vec<LayerWeights> = self.trunk.iter().map(linear_to).collect();
        out.push(linear_to(&self.value_hidden));
        out.push(linear_to(&self.value_out));
        for (h, o) in self.branch_hidden.iter().zip(&self.branch_out) {
            out.push(linear_to(h));
            out.push(linear_to(o));
        }
        out
    }

    /// The trunk's output `h` for states `x` (`[B, inputs]`), after its last ReLU.
    pub fn trunk(&self, x: Tensor<2>) -> Tensor<2> {
        self.trunk.iter().fold(x, |h, layer| relu(layer.forward(h)))
    }

    /// The forward pass with its hidden activations, the trunk's gradient scaled by
    /// `trunk_grad_scale`, the advantages padded and stacked (module documentation, "The
    /// padded form of the heads").
    fn streams(&self, x: Tensor<2>, trunk_grad_scale: f32) -> Streams {
        self.streams_with(x, trunk_grad_scale, None)
    }

    /// [`streams`](Self::streams), the head layers with `noise` and the network's noise
    /// scales when both are there (the mean weights alone otherwise).
    fn streams_with(
        &self,
        x: Tensor<2>,
        trunk_grad_scale: f32,
        noise: Option<&HeadNoise>,
    ) -> Streams {
        let noisy = self.noise.as_ref().zip(noise);
        if let Some((scales, noise)) = noisy {
            assert_eq!(
                scales.layers.len(),
                noise.layers.len(),
                "noise drawn for another network's heads"
            );
        }
        // Head layer `k` (value hidden 0, value out 1, branch d's hidden 2 + 2d, out 3 + 2d).
        let head = |k: usize, layer: &Linear, x: Tensor<2>| match noisy {
            Some((scales, noise)) => noisy_forward(layer, &scales.layers[k], &noise.layers[k], x),
            None => layer.forward(x),
        };
        let mut trunk = Vec::with_capacity(self.trunk.len());
        let mut h = x;
        for layer in &self.trunk {
            h = relu(layer.forward(h));
            trunk.push(h.clone());
        }
        let h = scale_gradient(h, trunk_grad_scale);
        let width = self.padded_width();
        // Each stream's hidden and output layers on their own (fusing them cost more than it
        // saved on this backend: module documentation); the branch outputs padded with zero
        // columns to `W` and stacked into one `[N, B, W]` tensor.
        let value_hidden = relu(head(0, &self.value_hidden, h.clone()));
        let value = head(1, &self.value_out, value_hidden.clone());
        let branch_hidden: Vec<Tensor<2>> = self
            .branch_hidden
            .iter()
            .enumerate()
            .map(|(d, layer)| relu(head(2 + 2 * d, layer, h.clone())))
            .collect();
        let advantages = branch_hidden
            .iter()
            .zip(&self.branch_out)
            .enumerate()
            .map(|(d, (x, layer))| {
                let a = head(3 + 2 * d, layer, x.clone());
                match width - a.dims()[1] {
                    0 => a,
                    pad => a.pad([(0, 0), (0, pad)], PadMode::Constant(0.0)),
                }
            })
            .collect();
        Streams {
            trunk,
            value_hidden,
            branch_hidden,
            value,
            advantages: Tensor::stack(advantages, 0),
        }
    }

    /// `W = max_d n_d`, the width of the padded Q-values of [`q_padded`](Self::q_padded).
    pub fn padded_width(&self) -> usize {
        self.config.sub_actions.iter().copied().max().unwrap_or(0)
    }

    /// Eq. 13 for every branch at once, in the padded form: `Q_d(s, a)` as one
    /// branch-major tensor `[N, B, W]` (`W` = [`padded_width`](Self::padded_width)), entry
    /// `[d, b, a]` for `a < n_d`; the entries `a >= n_d` are padding (`V(s) - mean_a A_d`),
    /// to be masked before an argmax ([`padding_mask`](Self::padding_mask)) and never
    /// gathered. The trunk's gradient is scaled by `trunk_grad_scale` (1.0: unscaled).
    pub fn q_padded(&self, x: Tensor<2>, trunk_grad_scale: f32) -> Tensor<3> {
        self.q_padded_noisy(x, trunk_grad_scale, None)
    }

    /// [`q_padded`](Self::q_padded) with the head layers' noise (NoisyNet): `noise` times the
    /// network's noise scales added to the mean weights, one draw for the whole batch. With
    /// `None`, or a network without noise scales, the mean weights alone: `q_padded`.
    ///
    /// # Panics
    ///
    /// If `noise` was drawn ([`HeadNoise::draw`]) for a network of other sizes.
    pub fn q_padded_noisy(
        &self,
        x: Tensor<2>,
        trunk_grad_scale: f32,
        noise: Option<&HeadNoise>,
    ) -> Tensor<3> {
        let s = self.streams_with(x, trunk_grad_scale, noise);
        self.aggregate_padded(s.value, s.advantages)
    }

    /// Eq. 13 on the padded advantages `[N, B, W]` (zero beyond `n_d`) and `V(s)` `[B, 1]`:
    /// the mean over a branch's `n_d` sub-actions is the sum over the padded row divided by
    /// `n_d`.
    fn aggregate_padded(&self, value: Tensor<2>, advantages: Tensor<3>) -> Tensor<3> {
        let [n, b, _] = advantages.dims();
        let counts: Vec<f32> = self.config.sub_actions.iter().map(|&k| k as f32).collect();
        let counts = Tensor::<3>::from_data(TensorData::new(counts, [n, 1, 1]), &value.device());
        let mean = advantages.clone().sum_dim(2) / counts;
        advantages - mean + value.reshape([1, b, 1])
    }

    /// `true` where the padded Q-values of [`q_padded`](Self::q_padded) are padding, `[N, 1,
    /// W]` (to expand over the batch), so that a masked argmax only picks real sub-actions.
    /// With `allowed` (per branch, `allowed[d][a]`), disallowed sub-actions are masked too. On
    /// `device`.
    pub fn padding_mask(&self, allowed: Option<&[Vec<bool>]>, device: &Device) -> Tensor<3, Bool> {
        let width = self.padded_width();
        let n = self.config.sub_actions.len();
        let mut masked = vec![true; n * width];
        for (d, &k) in self.config.sub_actions.iter().enumerate() {
            let row = &mut masked[d * width..d * width + k];
            match allowed {
                Some(m) => row.iter_mut().zip(&m[d]).for_each(|(x, &ok)| *x = !ok),
                None => row.fill(false),
            }
        }
        Tensor::<3, Bool>::from_data(TensorData::new(masked, [n, 1, width]), device)
    }

    /// Per-branch Q-values (`[B, n_d]` each) cut out of padded ones (`[N, B, W]`).
    pub fn unpad(&self, q: Tensor<3>) -> Vec<Tensor<2>> {
        let [_, b, _] = q.dims();
        self.config
            .sub_actions
            .iter()
            .enumerate()
            .map(|(d, &k)| q.clone().narrow(0, d, 1).narrow(2, 0, k).reshape([b, k]))
            .collect()
    }

    /// Padded Q-values `[N, B, W]` read back to the host as rows `[B][sum_d n_d]`, the
    /// branches side by side in order.
    fn padded_to_rows(&self, q: Tensor<3>) -> Vec<f32> {
        let [n, b, width] = q.dims();
        let flat = tensor_to_vec(q.into_data());
        let total = self.config.total_sub_actions();
        let mut rows = vec![0.0f32; b * total];
        for r in 0..b {
            let mut offset = r * total;
            for (d, &k) in self.config.sub_actions.iter().enumerate().take(n) {
                let start = (d * b + r) * width;
                rows[offset..offset + k].copy_from_slice(&flat[start..start + k]);
                offset += k;
            }
        }
        rows
    }

    /// The streams before aggregation: `V(s)` (`[B, 1]`) and one `A_d(s, ·)` (`[B, n_d]`) per
    /// branch, with the trunk's gradient scaled by `trunk_grad_scale` (1.0: unscaled).
    pub fn heads(&self, x: Tensor<2>, trunk_grad_scale: f32) -> (Tensor<2>, Vec<Tensor<2>>) {
        let s = self.streams(x, trunk_grad_scale);
        let advantages = self.unpad(s.advantages);
        (s.value, advantages)
    }

    /// The network's health on `batch` states (`states` row-major `[batch][inputs]`): dead
    /// units per hidden layer, mean `|Q|`, mean gap between each branch's two best
    /// sub-actions ([`NetHealth`]).
    pub fn health(&self, states: &[f32], batch: usize) -> NetHealth {
        assert_eq!(
            states.len(),
            batch * self.config.inputs,
            "state buffer size"
        );
        let x = Tensor::<2>::from_data(
            TensorData::new(states.to_vec(), [batch, self.config.inputs]),
            &self.device(),
        );
        let s = self.streams(x, 1.0);
        let dead = |t: Tensor<2>| {
            let width = t.dims()[1];
            dead_share(&tensor_to_vec(t.into_data()), width)
        };
        let dead_trunk = s.trunk.into_iter().map(dead).collect();
        let dead_value = dead(s.value_hidden);
        let dead_branch = match s.branch_hidden.len() {
            0 => 0.0,
            _ => dead(Tensor::cat(s.branch_hidden, 1)),
        };
        let q = self.padded_to_rows(self.aggregate_padded(s.value, s.advantages));
        let (mean_abs_q, mean_gap) = q_spread(&q, &self.config.sub_actions);
        NetHealth {
            dead_trunk,
            dead_value,
            dead_branch,
            mean_abs_q,
            mean_gap,
        }
    }

    /// Per-branch Q-values `Q_d(s, ·)` (`[B, n_d]` each), aggregated by eq. 13, with the
    /// trunk's gradient scaled by `trunk_grad_scale` (1.0: unscaled).
    pub fn forward_scaled(&self, x: Tensor<2>, trunk_grad_scale: f32) -> Vec<Tensor<2>> {
        self.unpad(self.q_padded(x, trunk_grad_scale))
    }

    /// Per-branch Q-values `Q_d(s, ·)` (`[B, n_d]` each), aggregated by eq. 13.
    pub fn forward(&self, x: Tensor<2>) -> Vec<Tensor<2>> {
        self.forward_scaled(x, 1.0)
    }

    /// Id of the weight of trunk layer `i` (for inspecting gradients).
    #[cfg(test)]
    pub(crate) fn trunk_param_id(&self, i: usize) -> burn::module::ParamId {
        self.trunk[i].weight.id
    }

    /// Id of the value head's weight (for inspecting gradients).
    #[cfg(test)]
    pub(crate) fn value_out_param_id(&self) -> burn::module::ParamId {
        self.value_out.weight.id
    }

    /// The device of the parameters.
    pub fn device(&self) -> Device {
        self.value_out.weight.val().device()
    }

    /// Q-values of `batch` states (`states` row-major `[batch][inputs]`) read back to the host,
    /// row-major `[batch][sum_d n_d]` with the branches side by side in order.
    pub fn q_values(&self, states: &[f32], batch: usize) -> Vec<f32> {
        self.q_values_noisy(states, batch, None)
    }

    /// [`q_values`](Self::q_values) with the head layers' noise ([`q_padded_noisy`]).
    ///
    /// [`q_padded_noisy`]: Self::q_padded_noisy
    pub fn q_values_noisy(
        &self,
        states: &[f32],
        batch: usize,
        noise: Option<&HeadNoise>,
    ) -> Vec<f32> {
        assert_eq!(
            states.len(),
            batch * self.config.inputs,
            "state buffer size"
        );
        let device = self.device();
        let x = Tensor::<2>::from_data(
            TensorData::new(states.to_vec(), [batch, self.config.inputs]),
            &device,
        );
        self.padded_to_rows(self.q_padded_noisy(x, 1.0, noise))
    }

    /// The greedy sub-action of each branch for one state: `out[d] = argmax_a Q_d(state, a)`
    /// (the lowest index on ties). One forward pass at batch 1 and one read-back.
    pub fn greedy(&self, state: &[f32], out: &mut [usize]) {
        let q = self.q_values(state, 1);
        greedy_from_q(&q, &self.config.sub_actions, out);
    }

    /// Save the parameters with burn's recorder (burnpack, full precision) to `path`, and the
    /// sizes as JSON to `path` with extension `.json`, each atomically (written to a temporary
    /// file in the same directory, then renamed).
    pub fn save(&self, path: &Path) -> Result<(), NetError> {
        let meta = serde_json::to_vec_pretty(&NetMeta {
            net: self.config.clone(),
            noisy: self.is_noisy(),
        })?;
        write_atomic(&path.with_extension("json"), &meta)?;
        save_record(self.clone(), path)
    }

    /// Load a network saved by [`save`](Self::save) (or a BDQ checkpoint) onto `device`.
    pub fn load(path: &Path, device: &Device) -> Result<Self, NetError> {
        let meta: NetMeta = read_json(&path.with_extension("json"))?;
        let mut net = meta.net.init(0, device)?;
        if meta.noisy {
            net = net.with_noise_scales(0.0);
        }
        load_record(net, path)
    }
}

/// Per-branch argmax of a flat row of Q-values (`[sum_d n_d]`, branches in order), lowest
/// index on ties.
pub fn greedy_from_q(q: &[f32], sub_actions: &[usize], out: &mut [usize]) {
    assert_eq!(out.len(), sub_actions.len(), "one output per branch");
    let mut offset = 0;
    for (d, &n) in sub_actions.iter().enumerate() {
        let row = &q[offset..offset + n];
        let mut best = 0;
        for (a, &v) in row.iter().enumerate() {
            if v > row[best] {
                best = a;
            }
        }
        out[d] = best;
        offset += n;
    }
}

/// Read the whole of `path`, an error naming it.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>, NetError> {
    std::fs::read(path).map_err(|source| NetError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Read `path` as JSON.
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, NetError> {
    Ok(serde_json::from_slice(&read_file(path)?)?)
}

/// The format tag `found` in the file `path` must be `expected`; the error names the file and
/// both tags (every metadata and state file of the learners carries one).
pub(crate) fn check_format(path: &Path, found: &str, expected: &str) -> Result<(), NetError> {
    if found == expected {
        Ok(())
    } else {
        Err(NetError::Invalid(format!(
            "{}: format {found:?}, expected {expected:?}",
            path.display()
        )))
    }
}

/// Write `bytes` to `path` atomically: to a temporary file in the same directory, synced,
/// then renamed over `path`.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), NetError> {
    crate::fsutil::write_atomic(path, bytes).map_err(|e| NetError::Io {
        path: path.display().to_string(),
        source: std::io::Error::other(format!("{e:#}")),
    })
}

/// Save a module's record (burnpack, full precision: the parameters' own f32) atomically.
pub(crate) fn save_record<M: Module>(module: M, path: &Path) -> Result<(), NetError> {
    let bytes = module
        .into_record()
        .into_bytes()
        .map_err(|e| NetError::Record(e.to_string()))?;
    write_atomic(path, &bytes)
}

/// Load a record saved by [`save_record`] into `module` (same structure).
pub(crate) fn load_record<M: Module>(module: M, path: &Path) -> Result<M, NetError> {
    let record = ModuleRecord::load(path).map_err(|e| NetError::Record(e.to_string()))?;
    module
        .try_load_record(record)
        .map_err(|e| NetError::Record(e.to_string()))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn device() -> Device {
        Device::flex()
    }

    /// The reference network's Q-values of a state are the same bits whatever the batch it is
    /// in (sizes 1 to 70 and 97, where the matrix kernels' tiling changes): missions stepped
    /// in lockstep (`run_greedy_lockstep`, `eval::run_missions_lockstep`) decide exactly as
    /// missions alone.
    #[test]
    fn q_values_do_not_depend_on_the_batch() {
        use robocluster_shared::rng::Rng;
        let net = BranchingNetConfig::new(43, vec![9, 9, 7, 7, 7, 7, 6])
            .init(5, &device())
            .unwrap();
        let mut rng = Rng::new(8);
        let states: Vec<f32> = (0..97 * 43).map(|_| rng.uniform(0.0, 1.0) as f32).collect();
        let alone: Vec<Vec<f32>> = states
            .chunks_exact(43)
            .map(|s| net.q_values(s, 1))
            .collect();
        for batch in (1..=70).chain([97]) {
            let q = net.q_values(&states[..batch * 43], batch);
            for (r, row) in q.chunks_exact(52).enumerate() {
                let same = row
                    .iter()
                    .zip(&alone[r])
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "state {r} in a batch of {batch}");
            }
        }
    }

    /// NoisyNet's `f(x) = sgn(x) sqrt(|x|)` (eq. 11), by hand.
    #[test]
    fn noise_transform_is_the_signed_root() {
        assert_eq!(noise_transform(4.0), 2.0);
        assert_eq!(noise_transform(-0.25), -0.5);
        assert_eq!(noise_transform(0.0), 0.0);
    }

    /// Box-Muller draws have mean 0 and variance 1: over 20 000 draws the mean's standard
    /// deviation is `1/sqrt(20000)` = 0.0071 and the variance's `sqrt(2/20000)` = 0.010; the
    /// bounds are five of each.
    #[test]
    fn standard_normal_draws_are_standard() {
        let mut rng = Rng::new(3);
        let x: Vec<f64> = (0..20_000).map(|_| standard_normal(&mut rng)).collect();
        let mean = x.iter().sum::<f64>() / x.len() as f64;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / x.len() as f64;
        assert!(mean.abs() < 0.036, "{mean}");
        assert!((var - 1.0).abs() < 0.05, "{var}");
    }

    /// One noisy layer, by hand: `mu_W = [1, 2]`, `mu_b = 0.5`, `sigma_W = [0.1, 0.2]`,
    /// `sigma_b = 0.3`, `f(eps_in) = [1, -2]`, `f(eps_out) = [0.5]`, `x = [3, 4]`:
    /// `y = 3 + 8 + 0.5 + (3 * 1 * 0.1 + 4 * (-2) * 0.2) * 0.5 + 0.3 * 0.5 = 11.0`.
    #[test]
    fn a_noisy_layer_by_hand() {
        let d = device();
        let t2 =
            |v: Vec<f32>, shape: [usize; 2]| Tensor::<2>::from_data(TensorData::new(v, shape), &d);
        let t1 = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [1]), &d);
        let layer = Linear {
            weight: Param::from_tensor(t2(vec![1.0, 2.0], [2, 1])),
            bias: Some(Param::from_tensor(t1(vec![0.5]))),
        };
        let scale = NoisyScale {
            weight: Param::from_tensor(t2(vec![0.1, 0.2], [2, 1])),
            bias: Param::from_tensor(t1(vec![0.3])),
        };
        let y = noisy_forward(
            &layer,
            &scale,
            &(vec![1.0, -2.0], vec![0.5]),
            t2(vec![3.0, 4.0], [1, 2]),
        );
        let y = tensor_to_vec(y.into_data());
        assert!((y[0] - 11.0).abs() < 1e-5, "{y:?}");
    }

    /// The noisy network is the plain network with the noisy weights `mu + sigma * (f_in
    /// f_out^T)` and biases `mu_b + sigma_b * f_out` written out; without noise it is its mean
    /// network. The scales start at `sigma_0 / sqrt(p)`: 0.5 / sqrt(64) = 0.0625 for the
    /// layers fed by the 64-wide trunk, 0.5 / sqrt(16) = 0.125 for those fed by a 16-wide
    /// hidden layer.
    #[test]
    fn noisy_heads_are_the_written_out_noisy_weights() {
        let config = BranchingNetConfig::new(5, vec![3, 4])
            .with_trunk(vec![64])
            .with_value_hidden(16)
            .with_branch_hidden(16);
        let net = config.init(2, &device()).unwrap().with_noise_scales(0.5);
        let scales = net.noise_scales().unwrap();
        assert_eq!(scales.len(), 6);
        let firsts: Vec<f32> = scales.iter().map(|s| s.weight[0]).collect();
        assert_eq!(firsts, [0.0625, 0.125, 0.0625, 0.125, 0.0625, 0.125]);
        assert!(scales
            .iter()
            .all(|s| s.bias.iter().chain(&s.weight).all(|&v| v == s.weight[0])));

        let noise = HeadNoise::draw(&config, &mut Rng::new(9));
        let mut layers = net.layers();
        for (k, l) in config.head_layers().enumerate() {
            let (f_in, f_out) = &noise.layers[k];
            let (layer, sigma) = (&mut layers[l], &scales[k]);
            let inputs = layer.inputs;
            for (o, &eps_out) in f_out.iter().enumerate() {
                for (i, &eps_in) in f_in.iter().enumerate() {
                    let w = o * inputs + i;
                    layer.weight[w] += sigma.weight[w] * eps_in * eps_out;
                }
                layer.bias[o] += sigma.bias[o] * eps_out;
            }
        }
        let written = BranchingQNet::from_layers(config.clone(), &layers, &device()).unwrap();
        let mean = BranchingQNet::from_layers(config.clone(), &net.layers(), &device()).unwrap();
        let mut rng = Rng::new(4);
        let states: Vec<f32> = (0..3 * 5).map(|_| rng.uniform(0.0, 1.0) as f32).collect();
        let noisy = net.q_values_noisy(&states, 3, Some(&noise));
        let expected = written.q_values(&states, 3);
        assert!(
            noisy
                .iter()
                .zip(&expected)
                .all(|(a, b)| (a - b).abs() < 1e-5),
            "{noisy:?} {expected:?}"
        );
        assert_ne!(noisy, net.q_values(&states, 3));
        assert_eq!(net.q_values(&states, 3), mean.q_values(&states, 3));
    }

    /// The forward pass as it was before the padded form (issue 15): eq. 13 branch by branch.
    /// The reference of the padded form.
    pub(crate) fn per_branch_forward(
        net: &BranchingQNet,
        x: Tensor<2>,
        trunk_grad_scale: f32,
    ) -> Vec<Tensor<2>> {
        let h = scale_gradient(net.trunk(x), trunk_grad_scale);
        let value = net
            .value_out
            .forward(relu(net.value_hidden.forward(h.clone())));
        net.branch_hidden
            .iter()
            .zip(&net.branch_out)
            .map(|(hid, out)| {
                let a = out.forward(relu(hid.forward(h.clone())));
                dueling_aggregate(value.clone(), a)
            })
            .collect()
    }

    /// `rows x cols` values uniform in `[-1, 1)` from `seed`.
    pub(crate) fn random_states(rows: usize, cols: usize, seed: u64) -> Vec<f32> {
        let mut rng = Rng::new(seed);
        (0..rows * cols)
            .map(|_| rng.uniform(-1.0, 1.0) as f32)
            .collect()
    }

    /// Largest `|a - b|` of two equally long vectors.
    pub(crate) fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len(), "lengths");
        a.iter()
            .zip(b)
            .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
    }

    /// The padded forward pass (the advantages stacked into `[N, B, W]`, eq. 13 on the padded
    /// tensor) equals the per-branch one within 1e-5 on
    /// random states and random parameters: the reference BDQ, a single-branch network of
    /// MA-T's mission sub-agent (343 joint sub-actions), and unequal value and branch widths,
    /// through `q_values` and the per-branch `forward`. The padded entries of the advantages
    /// are exactly zero.
    #[test]
    fn padded_forward_equals_per_branch() {
        let d = device();
        let configs = [
            BranchingNetConfig::new(43, vec![9, 9, 7, 7, 7, 7, 6]),
            BranchingNetConfig::new(43, vec![343]),
            BranchingNetConfig::new(11, vec![3, 1, 5])
                .with_trunk(vec![16, 12])
                .with_value_hidden(6)
                .with_branch_hidden(9),
        ];
        for (k, config) in configs.into_iter().enumerate() {
            let net = config.init(11 + k as u64, &d).unwrap();
            for batch in [1, 32] {
                let states = random_states(batch, config.inputs, 100 + k as u64);
                let x = Tensor::<2>::from_data(
                    TensorData::new(states.clone(), [batch, config.inputs]),
                    &d,
                );
                let reference: Vec<Tensor<2>> = per_branch_forward(&net, x.clone(), 1.0);
                let reference = tensor_to_vec(Tensor::cat(reference, 1).into_data());
                let padded = net.q_values(&states, batch);
                let diff = max_abs_diff(&padded, &reference);
                assert!(diff <= 1e-5, "config {k}, batch {batch}: {diff}");
                assert!(
                    reference.iter().any(|&q| q.abs() > 1e-2),
                    "non-trivial values"
                );
                let per_branch = tensor_to_vec(Tensor::cat(net.forward(x.clone()), 1).into_data());
                assert_eq!(per_branch, padded);
                let s = net.streams(x, 1.0);
                let adv = tensor_to_vec(s.advantages.into_data());
                let width = net.padded_width();
                for (i, a) in adv.iter().enumerate() {
                    let branch = i / (batch * width);
                    if i % width >= config.sub_actions[branch] {
                        assert_eq!(*a, 0.0, "padding of branch {branch}");
                    }
                }
            }
        }
    }

    /// Every parameter's gradient, in the module's visiting order (empty for a parameter
    /// without one).
    pub(crate) fn gradients_of<M: Module>(
        module: &M,
        grads: &burn::optim::GradientsParams,
    ) -> Vec<Vec<f32>> {
        struct Collect<'a>(&'a burn::optim::GradientsParams, Vec<Vec<f32>>);
        impl burn::module::ModuleVisitor for Collect<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let g = self.0.get::<D>(param.id);
                self.1
                    .push(g.map(|g| tensor_to_vec(g.into_data())).unwrap_or_default());
            }
        }
        let mut c = Collect(grads, Vec::new());
        module.visit(&mut c);
        c.1
    }

    /// Two gradient lists agree: same shapes, every parameter's gradient non-empty, and
    /// within `tol` times the largest `|g|` of that parameter (at least `tol`).
    pub(crate) fn assert_gradients_close(a: &[Vec<f32>], b: &[Vec<f32>], tol: f32) {
        assert_eq!(a.len(), b.len(), "parameter count");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(!x.is_empty() && x.len() == y.len(), "parameter {i}");
            let scale = y.iter().fold(1.0f32, |m, g| m.max(g.abs()));
            let diff = max_abs_diff(x, y);
            assert!(diff <= tol * scale, "parameter {i}: {diff} (scale {scale})");
        }
    }

    /// The gradients through the padded form equal those through the per-branch form, for
    /// every parameter (trunk, hidden and output layers, the branch outputs behind the padding
    /// and the stack), with the trunk's gradient
    /// scaled as BDQ scales it; the loss is a random weighting of every Q-value.
    #[test]
    fn padded_gradients_equal_per_branch() {
        let d = device().autodiff();
        let config = BranchingNetConfig::new(43, vec![9, 9, 7, 7, 7, 7, 6]);
        let net = config.init(5, &d).unwrap();
        let batch = 32;
        let states = random_states(batch, 43, 6);
        let x = Tensor::<2>::from_data(TensorData::new(states, [batch, 43]), &d);
        let weights = random_states(batch, config.total_sub_actions(), 7);
        let weights = Tensor::<2>::from_data(
            TensorData::new(weights, [batch, config.total_sub_actions()]),
            &d,
        );
        let loss = |q: Vec<Tensor<2>>| (Tensor::cat(q, 1).square() * weights.clone()).sum();
        let scale = 1.0 / 8.0;
        let padded = loss(net.forward_scaled(x.clone(), scale));
        let reference = loss(per_branch_forward(&net, x, scale));
        let (lf, lr) = (
            padded.clone().into_scalar::<f32>(),
            reference.clone().into_scalar::<f32>(),
        );
        assert!((lf - lr).abs() <= 1e-5 * lr.abs().max(1.0), "{lf} vs {lr}");
        let gf = burn::optim::GradientsParams::from_grads(padded.backward(), &net);
        let gr = burn::optim::GradientsParams::from_grads(reference.backward(), &net);
        assert_gradients_close(&gradients_of(&net, &gf), &gradients_of(&net, &gr), 1e-5);
    }

    /// A tiny network with hand-set weights: 2 inputs, trunk [2], value hidden 1, branch
    /// hidden 1, branches with 2 and 3 sub-actions.
    pub(crate) fn tiny() -> (BranchingNetConfig, Vec<LayerWeights>) {
        let config = BranchingNetConfig::new(2, vec![2, 3])
            .with_trunk(vec![2])
            .with_value_hidden(1)
            .with_branch_hidden(1);
        let l = |inputs, outputs, weight: Vec<f32>, bias: Vec<f32>| LayerWeights {
            inputs,
            outputs,
            weight,
            bias,
        };
        let layers = vec![
            // trunk: h = relu([x0 + x1, x0 - x1] + [0, 0.5])
            l(2, 2, vec![1.0, 1.0, 1.0, -1.0], vec![0.0, 0.5]),
            // value hidden: relu(h0 + h1), value out: 2 * v + 1
            l(2, 1, vec![1.0, 1.0], vec![0.0]),
            l(1, 1, vec![2.0], vec![1.0]),
            // branch 1 hidden: relu(h0), out: [g, -g]
            l(2, 1, vec![1.0, 0.0], vec![0.0]),
            l(1, 2, vec![1.0, -1.0], vec![0.0, 0.0]),
            // branch 2 hidden: relu(h1), out: [g, 2g, 0] + [0, 0, 3]
            l(2, 1, vec![0.0, 1.0], vec![0.0]),
            l(1, 3, vec![1.0, 2.0, 0.0], vec![0.0, 0.0, 3.0]),
        ];
        (config, layers)
    }

    /// Health of the tiny network, by hand. On x = [1, 2] alone: h = [3, 0], so trunk unit 1
    /// is dead (1/2); the value hidden unit relu(3) lives (0); branch 1's hidden unit relu(3)
    /// lives and branch 2's relu(0) is dead (1/2 of the branch units); Q = [10, 4], [6, 6, 9]:
    /// mean |Q| = 35/5 = 7, gaps 6 and 3, mean 4.5. With x = [2, 1] added, h = [3, 1.5]: no
    /// unit is dead; Q adds [13, 7], [9, 10.5, 10.5]: mean |Q| = 85/10 = 8.5, gaps 6, 3, 6, 0,
    /// mean 3.75.
    #[test]
    fn health_of_hand_set_weights() {
        let (config, layers) = tiny();
        let net = BranchingQNet::from_layers(config, &layers, &device()).unwrap();
        let one = net.health(&[1.0, 2.0], 1);
        assert_eq!(one.dead_trunk, vec![0.5]);
        assert_eq!(one.dead_value, 0.0);
        assert_eq!(one.dead_branch, 0.5);
        assert!((one.mean_abs_q - 7.0).abs() < 1e-5, "{one:?}");
        assert!((one.mean_gap - 4.5).abs() < 1e-5, "{one:?}");
        let two = net.health(&[1.0, 2.0, 2.0, 1.0], 2);
        assert_eq!(two.dead_trunk, vec![0.0]);
        assert_eq!(two.dead_branch, 0.0);
        assert!((two.mean_abs_q - 8.5).abs() < 1e-5, "{two:?}");
        assert!((two.mean_gap - 3.75).abs() < 1e-5, "{two:?}");
        let avg = NetHealth::mean(&[one, two]);
        assert_eq!(avg.dead_trunk, vec![0.25]);
        assert!((avg.mean_gap - 4.125).abs() < 1e-5);
    }

    /// Xavier-uniform with zero biases: every weight within sqrt(6 / (fan_in + fan_out)),
    /// the bound nearly reached, every bias 0; the default scheme draws non-zero biases.
    #[test]
    fn xavier_init_bounds_and_zero_biases() {
        let config = BranchingNetConfig::new(40, vec![9, 6]);
        let net = config
            .init_with(3, InitScheme::XavierZeroBias, &device())
            .unwrap();
        for l in net.layers() {
            let k = (6.0 / (l.inputs + l.outputs) as f64).sqrt() as f32;
            let max = l.weight.iter().fold(0.0f32, |m, w| m.max(w.abs()));
            assert!(
                max <= k && max > 0.9 * k,
                "{} -> {}: {max} vs {k}",
                l.inputs,
                l.outputs
            );
            assert!(l.bias.iter().all(|&b| b == 0.0));
        }
        let default = config.init(3, &device()).unwrap();
        assert!(default.layers()[0].bias.iter().any(|&b| b != 0.0));
    }

    /// Eq. 13 on the tiny network, worked by hand for x = [1, 2]:
    /// h = relu([3, -1 + 0.5]) = [3, 0]; V = 2 * relu(3) + 1 = 7;
    /// A_1 = [3, -3], mean 0 -> Q_1 = [10, 4];
    /// A_2 = [0, 0, 3], mean 1 -> Q_2 = [6, 6, 9].
    /// For x = [2, 1]: h = [3, 1.5]; V = 2 * 4.5 + 1 = 10;
    /// A_1 = [3, -3] -> Q_1 = [13, 7]; A_2 = [1.5, 3, 3], mean 2.5 -> Q_2 = [9, 10.5, 10.5].
    #[test]
    fn eq13_aggregation_by_hand() {
        let (config, layers) = tiny();
        let net = BranchingQNet::from_layers(config, &layers, &device()).unwrap();
        let q = net.q_values(&[1.0, 2.0, 2.0, 1.0], 2);
        let expected = [
            10.0, 4.0, 6.0, 6.0, 9.0, //
            13.0, 7.0, 9.0, 10.5, 10.5,
        ];
        for (a, b) in q.iter().zip(expected) {
            assert!((a - b).abs() < 1e-5, "{q:?} vs {expected:?}");
        }
        let mut g = [0; 2];
        net.greedy(&[2.0, 1.0], &mut g);
        assert_eq!(g, [0, 1], "lowest index on ties");
    }

    #[test]
    fn dueling_aggregate_pure() {
        let d = device();
        let v = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, -2.0], [2, 1]), &d);
        let a = Tensor::<2>::from_data(
            TensorData::new(vec![1.0f32, 2.0, 6.0, 0.0, 0.0, 3.0], [2, 3]),
            &d,
        );
        let q = tensor_to_vec(dueling_aggregate(v, a).into_data());
        // row 0: mean 3 -> 1 + [-2, -1, 3]; row 1: mean 1 -> -2 + [-1, -1, 2]
        assert_eq!(q, vec![-1.0, 0.0, 4.0, -3.0, -3.0, 0.0]);
    }

    #[test]
    fn layers_round_trip_and_order() {
        let config = BranchingNetConfig::new(5, vec![3, 4])
            .with_trunk(vec![8, 6])
            .with_value_hidden(4)
            .with_branch_hidden(3);
        let net = config.init(7, &device()).unwrap();
        let layers = net.layers();
        let shapes: Vec<_> = layers.iter().map(|l| (l.inputs, l.outputs)).collect();
        assert_eq!(
            shapes,
            vec![
                (5, 8),
                (8, 6),
                (6, 4),
                (4, 1),
                (6, 3),
                (3, 3),
                (6, 3),
                (3, 4)
            ]
        );
        assert_eq!(shapes, config.layer_shapes());
        let again = BranchingQNet::from_layers(config.clone(), &layers, &device()).unwrap();
        assert_eq!(again.layers(), layers);
        // Same seed, same parameters; another seed, others.
        assert_eq!(config.init(7, &device()).unwrap().layers(), layers);
        assert_ne!(config.init(8, &device()).unwrap().layers(), layers);
        // Row-major [out][in]: check one output against a host computation.
        let x = [0.3f32, -0.2, 0.5, 1.0, -1.0];
        let t0 = &layers[0];
        let h0: f32 = (0..5).map(|i| t0.weight[i] * x[i]).sum::<f32>() + t0.bias[0];
        let first = net.trunk[0].forward(Tensor::<2>::from_data(
            TensorData::new(x.to_vec(), [1, 5]),
            &device(),
        ));
        let first = tensor_to_vec(first.into_data());
        assert!((first[0] - h0).abs() < 1e-5);
    }

    #[test]
    fn trunk_gradient_scale_is_one_share_per_stream() {
        // 7 branches and the value stream: 8 streams, 1/8 each.
        assert_eq!(trunk_gradient_scale(7), 0.125);
        assert_eq!(trunk_gradient_scale(1), 0.5);
    }

    #[test]
    fn scale_gradient_keeps_value_and_scales_gradient() {
        let d = device().autodiff();
        let x =
            Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 2.0], [1, 2]), &d).require_grad();
        let y = scale_gradient(x.clone(), 0.25);
        assert_eq!(tensor_to_vec(y.clone().into_data()), vec![1.0, 2.0]);
        let grads = y.mul_scalar(3.0).sum().backward();
        let g = tensor_to_vec(x.grad(&grads).unwrap().into_data());
        assert_eq!(g, vec![0.75, 0.75]);
    }
}
