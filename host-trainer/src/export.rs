//! int8 export of a trained BDQ for the firmware, and the firmware as a [`Policy`] of the
//! simulator.
//!
//! Post-training quantization, TensorFlow Lite Micro style: int8 symmetric weights per output
//! channel, int32 biases, int8 activations with a scale and a zero point (int16 symmetric in
//! the heads' hidden layers by default: TFLM's 16x8 scheme where the int8 activations were
//! measured to be the floor), integer requantization by a Q31 multiplier and a shift. The recipe itself (from calibrated ranges
//! to quantized tensors) is defined once, in the firmware crate
//! ([`robocluster_firmware::ptq`] over [`robocluster_firmware::quant`]); this module feeds it
//! with real data and owns the buffers:
//!
//! 1. **States of real missions** ([`calibration_states`]): missions of the shared simulator
//!    with the float BDQ deciding every auction; each auction's book is encoded with the
//!    observation function the firmware uses.
//! 2. **Function-preserving transformations** of the float network ([`FloatNet`]): the
//!    advantage layers are centred and the ReLU channels equalized across layers, so that
//!    the per-tensor int8 activation scales resolve every channel.
//! 3. **Calibration** ([`calibrate`]): the float network is run layer by layer on the states
//!    and every layer's activation range is recorded.
//! 4. **Quantization and encoding** ([`quantize_net`], [`QuantNet::encode`]): the scales of
//!    the firmware's recipe, the weights rounded by GPTQ (error compensation on the states'
//!    second moments), the biases corrected for the mean error of the rounding; the RCQ8
//!    weight file, checked by the firmware's own loader. [`Scheme`] holds these choices.
//! 5. **Agreement** ([`agreement`]): the int8 decisions (the firmware's code, built for the
//!    host) against the float network's, branch by branch.
//!
//! [`export_weights`] does all five and writes the file atomically. [`FirmwarePolicy`] runs
//! the firmware's [`Auctioneer`] from a weight file, and [`compare_closed_loop`] runs the same
//! missions with the float and the int8 auctioneer.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use anyhow::{Context, Result};
use burn::tensor::Device;
use rayon::prelude::*;
use robocluster_firmware::format::{self, HeadRef, LayerRef, NetworkRef, TopologyRef};
use robocluster_firmware::ptq::{self, Calibration, LayerBuffers};
use robocluster_firmware::quant::{self, ActivationWidth, QuantParams};
use robocluster_firmware::statefile;
use robocluster_firmware::{AuctionError, Auctioneer, Model, Scratch, Topology};
use robocluster_shared::action::{Action, DIMS, SUB_ACTIONS};
use robocluster_shared::auction::Book;
use robocluster_shared::mission::{Mission, Mode, Policy};
use robocluster_shared::observation::{encode, STATE_LEN};
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::Settings;
use serde::{Deserialize, Serialize};

use crate::eval::{run_missions, summarize, MissionRow, Runner, Summary};
use crate::fsutil::write_atomic;
use crate::policies::BdqPolicy;
use crate::rl::net::{BranchingNetConfig, BranchingQNet, LayerWeights};
use crate::train::model_path;

/// One state vector of the auction.
pub type State = [f32; STATE_LEN];

/// Default number of calibration missions: about 12 000 auction states on task set 1.
pub const DEFAULT_CALIBRATION_MISSIONS: usize = 200;

/// Default seed of the calibration missions (mission `i` is seeded `derive_seed(seed, i)`),
/// away from the evaluation runs' default seed 0.
pub const DEFAULT_CALIBRATION_SEED: u64 = 0xCA11_B8A7;

// ---------------------------------------------------------------------------------------------
// Loading
// ---------------------------------------------------------------------------------------------

/// Loads the final BDQ of a training directory (`DIR/model.bpk` and its `.json`), with a
/// clear error when there is none, and checks that it is an auctioneer's network.
pub fn load_model(model_dir: &Path) -> Result<BranchingQNet> {
    anyhow::ensure!(
        model_dir.is_dir(),
        "{} is not a training directory (train one with `robocluster train --method bdq --out {}`)",
        model_dir.display(),
        model_dir.display()
    );
    let path = model_path(model_dir);
    anyhow::ensure!(
        path.is_file(),
        "no BDQ model at {} (train one with `robocluster train --method bdq --out {}`)",
        path.display(),
        model_dir.display()
    );
    let net = BranchingQNet::load(&path, &Device::flex())
        .map_err(|e| anyhow::anyhow!("loading {}: {e}", path.display()))?;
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

/// The mission settings a training directory was trained with (`DIR/train.json`).
pub fn training_settings(model_dir: &Path) -> Result<Settings> {
    let path = model_dir.join("train.json");
    let text = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_slice(&text).with_context(|| format!("{}", path.display()))?;
    let s = v
        .get("settings")
        .cloned()
        .with_context(|| format!("{}: no `settings`", path.display()))?;
    let settings: Settings =
        serde_json::from_value(s).with_context(|| format!("{}: settings", path.display()))?;
    settings
        .validate()
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(settings)
}

// ---------------------------------------------------------------------------------------------
// States of real missions
// ---------------------------------------------------------------------------------------------

/// The state of every auction of `missions` missions (mission `i` seeded
/// `derive_seed(seed, i)`) decided by the float BDQ `net`, in mission order then auction
/// order. Missions run in parallel; the result does not depend on the thread count.
pub fn calibration_states(
    net: &BranchingQNet,
    settings: &Settings,
    missions: usize,
    seed: u64,
) -> Result<Vec<State>> {
    settings.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    let policy = BdqPolicy::new(net.clone())?;
    let per_mission: Result<Vec<Vec<State>>> = (0..missions)
        .into_par_iter()
        .map_init(
            || policy.clone(),
            |policy, i| mission_states(settings, derive_seed(seed, i as u64), policy),
        )
        .collect();
    Ok(per_mission?.into_iter().flatten().collect())
}

/// The states of one mission's auctions, `policy` deciding.
pub fn mission_states<P: Policy + ?Sized>(
    settings: &Settings,
    seed: u64,
    policy: &mut P,
) -> Result<Vec<State>> {
    let mut m =
        Mission::new(settings, seed, Mode::Distributed).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut states = Vec::new();
    while !m.is_done() {
        let book = m.open_auction();
        let mut s = [0f32; STATE_LEN];
        encode(book, &mut s).map_err(|e| anyhow::anyhow!("state of {} values", e.got))?;
        states.push(s);
        let action = policy.decide(book);
        m.close_auction(&action);
    }
    Ok(states)
}

/// Writes `states` in the harness's states-file format ([`robocluster_firmware::statefile`]):
/// little-endian `f32` if `path` ends in `.f32`, text otherwise (one state per line, exact
/// round trip). Atomic.
pub fn write_calibration_states(path: &Path, states: &[State]) -> Result<()> {
    let binary = path
        .file_name()
        .and_then(|n| n.to_str())
        .is_some_and(statefile::is_binary_name);
    let bytes = if binary {
        let mut out = vec![0u8; states.len() * STATE_LEN * 4];
        for (row, s) in out.chunks_exact_mut(STATE_LEN * 4).zip(states) {
            statefile::write_binary_state(s, row).map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        out
    } else {
        let mut text = format!(
            "# {} states of {STATE_LEN} features (robocluster_shared::observation)\n",
            states.len()
        );
        for s in states {
            statefile::write_text_state(&mut text, s)?;
        }
        text.into_bytes()
    };
    write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
}

/// Reads a states file written by [`write_calibration_states`] (or any file the harness
/// reads).
pub fn read_states(path: &Path) -> Result<Vec<State>> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let to_state = |s: &statefile::State| -> Result<State> {
        s.as_slice()
            .try_into()
            .map_err(|_| anyhow::anyhow!("a state of {} values", s.as_slice().len()))
    };
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    let err = |e: statefile::StateFileError| anyhow::anyhow!("{}: {e}", path.display());
    if statefile::is_binary_name(name) {
        statefile::BinaryStates::new(&bytes, STATE_LEN)
            .map_err(err)?
            .map(|s| to_state(&s))
            .collect()
    } else {
        let text = std::str::from_utf8(&bytes)
            .with_context(|| format!("{}: not UTF-8 text", path.display()))?;
        statefile::TextStates::new(text, STATE_LEN)
            .map_err(err)?
            .map(|s| to_state(&s.map_err(err)?))
            .collect()
    }
}

// ---------------------------------------------------------------------------------------------
// The float network, layer by layer
// ---------------------------------------------------------------------------------------------

/// The float BDQ as plain `f32` loops over its layers (the order of
/// [`BranchingQNet::layers`]), to record every layer's activations for calibration and to
/// apply the exporter's function-preserving transformations.
#[derive(Clone, Debug)]
pub struct FloatNet {
    config: BranchingNetConfig,
    layers: Vec<LayerWeights>,
}

/// Every layer's output for one state, in file order (hidden layers after their ReLU).
pub type Activations = Vec<Vec<f32>>;

impl FloatNet {
    /// The layers of `net`.
    pub fn new(net: &BranchingQNet) -> Self {
        FloatNet {
            config: net.config().clone(),
            layers: net.layers(),
        }
    }

    /// The network's sizes.
    pub fn config(&self) -> &BranchingNetConfig {
        &self.config
    }

    /// The layers, in file order.
    pub fn layers(&self) -> &[LayerWeights] {
        &self.layers
    }

    fn trunk_len(&self) -> usize {
        self.config.trunk.len()
    }

    /// `true` if layer `k` is a hidden (ReLU) layer: a trunk layer or a head's hidden layer.
    fn is_hidden(&self, k: usize) -> bool {
        let t = self.trunk_len();
        k < t || (k - t) % 2 == 0
    }

    /// The layer whose output layer `k` reads (`None`: the state).
    fn input_of(&self, k: usize) -> Option<usize> {
        let t = self.trunk_len();
        if k < t {
            k.checked_sub(1)
        } else if (k - t) % 2 == 0 {
            t.checked_sub(1)
        } else {
            Some(k - 1)
        }
    }

    /// The layers that read the output of hidden layer `k`.
    fn consumers(&self, k: usize) -> Vec<usize> {
        (0..self.layers.len())
            .filter(|&j| self.input_of(j) == Some(k))
            .collect()
    }

    fn apply(l: &LayerWeights, x: &[f32], relu: bool) -> Vec<f32> {
        l.weight
            .chunks_exact(l.inputs.max(1))
            .zip(&l.bias)
            .map(|(row, &b)| {
                let y = row.iter().zip(x).map(|(w, x)| w * x).sum::<f32>() + b;
                if relu {
                    y.max(0.0)
                } else {
                    y
                }
            })
            .collect()
    }

    /// Every layer's output for `state`, in file order: trunk layers, value hidden, `[V]`,
    /// then each branch's hidden layer and its advantages `A_d(.)`.
    pub fn activations(&self, state: &[f32]) -> Activations {
        let mut out: Activations = Vec::with_capacity(self.layers.len());
        for (k, l) in self.layers.iter().enumerate() {
            let y = {
                let x = match self.input_of(k) {
                    None => state,
                    Some(i) => out.get(i).map_or(&[][..], |v| v.as_slice()),
                };
                Self::apply(l, x, self.is_hidden(k))
            };
            out.push(y);
        }
        out
    }

    /// Cross-layer equalization (Nagel et al., ICCV 2019), which leaves the network's function
    /// unchanged: ReLU commutes with positive scaling, so output channel `c` of a hidden layer
    /// can be multiplied by `r_c` (its weights and bias) if the column `c` of every layer
    /// reading it is divided by `r_c`. With `r_c = (M / m_c)^strength` (`m_c` the channel's
    /// calibrated maximum, `M` the layer's, capped at 256), the channels' ranges are brought
    /// toward the layer's, so that the layer's one int8 scale resolves them all.
    /// `trunk` is the strength for the trunk layers, `heads` for the heads' hidden layers.
    pub fn equalize(&mut self, states: &[State], trunk: f32, heads: f32) {
        if (trunk <= 0.0 && heads <= 0.0) || states.is_empty() {
            return;
        }
        let maxes = self.channel_max(states);
        for (k, m) in maxes.iter().enumerate() {
            if !self.is_hidden(k) {
                continue;
            }
            let strength = if k < self.trunk_len() { trunk } else { heads };
            if strength <= 0.0 {
                continue;
            }
            let top = m.iter().copied().fold(0f32, f32::max);
            if top <= 0.0 {
                continue;
            }
            let r: Vec<f32> = m
                .iter()
                .map(|&mc| {
                    if mc > 0.0 {
                        (top / mc).powf(strength).clamp(1.0, 256.0)
                    } else {
                        1.0
                    }
                })
                .collect();
            let l = &mut self.layers[k];
            let cols = l.inputs;
            for ((row, b), &rc) in l.weight.chunks_exact_mut(cols).zip(&mut l.bias).zip(&r) {
                row.iter_mut().for_each(|w| *w *= rc);
                *b *= rc;
            }
            for j in self.consumers(k) {
                let l = &mut self.layers[j];
                for row in l.weight.chunks_exact_mut(l.inputs) {
                    for (w, &rc) in row.iter_mut().zip(&r) {
                        *w /= rc;
                    }
                }
            }
        }
    }

    /// Centres every branch's advantage layer: subtracts from each output row (and bias) the
    /// mean over the branch's sub-actions. `A_d(a)` then moves by the same amount for every
    /// `a`, so `Q_d = V + A_d - mean A_d` and the argmax are unchanged (eq. 13 is invariant),
    /// while a component common to the rows no longer takes up the int8 range.
    pub fn center_advantages(&mut self) {
        let t = self.trunk_len();
        for k in (t + 3..self.layers.len()).step_by(2) {
            let l = &mut self.layers[k];
            let (rows, cols) = (l.outputs, l.inputs);
            if rows == 0 || cols == 0 {
                continue;
            }
            let mut mean = vec![0f64; cols];
            for row in l.weight.chunks_exact(cols) {
                for (m, &w) in mean.iter_mut().zip(row) {
                    *m += f64::from(w) / rows as f64;
                }
            }
            let mb = l.bias.iter().map(|&b| f64::from(b)).sum::<f64>() / rows as f64;
            for row in l.weight.chunks_exact_mut(cols) {
                for (w, &m) in row.iter_mut().zip(&mean) {
                    *w = (f64::from(*w) - m) as f32;
                }
            }
            for b in l.bias.iter_mut() {
                *b = (f64::from(*b) - mb) as f32;
            }
        }
    }

    /// The largest output of every channel of every layer over `states`.
    fn channel_max(&self, states: &[State]) -> Vec<Vec<f32>> {
        let zero: Vec<Vec<f32>> = self.layers.iter().map(|l| vec![0f32; l.outputs]).collect();
        states
            .par_iter()
            .fold(
                || zero.clone(),
                |mut m, s| {
                    for (mk, y) in m.iter_mut().zip(self.activations(s)) {
                        for (a, b) in mk.iter_mut().zip(y) {
                            *a = a.max(b.abs());
                        }
                    }
                    m
                },
            )
            .reduce(
                || zero.clone(),
                |mut a, b| {
                    for (x, y) in a.iter_mut().zip(b) {
                        for (p, q) in x.iter_mut().zip(y) {
                            *p = p.max(q);
                        }
                    }
                    a
                },
            )
    }
}

// ---------------------------------------------------------------------------------------------
// Quantization
// ---------------------------------------------------------------------------------------------

/// The exporter's choices. The firmware sees only the width of the heads' activations (a
/// field of the file); every scheme writes the same format, with the per-channel weight
/// scales and per-tensor activation scales of [`robocluster_firmware::ptq`]. They change how
/// well the quantized network follows the float one (docs/firmware.md gives the measured
/// effect of each).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scheme {
    /// Cross-layer equalization strength of the trunk layers in `[0, 1]`
    /// ([`FloatNet::equalize`]); 0: off.
    pub equalize: f32,
    /// Cross-layer equalization strength of the heads' hidden layers.
    pub equalize_heads: f32,
    /// Centre the advantage layers first ([`FloatNet::center_advantages`]).
    pub center_advantages: bool,
    /// Error-compensating rounding of the weights (GPTQ, Frantar et al., ICLR 2023) instead
    /// of round-to-nearest: the weights of a row are rounded one input after the other, and
    /// each rounding error is spread over the inputs not yet rounded, weighted by the inverse
    /// of the inputs' second moments on calibration states. The scales are unchanged.
    pub gptq: bool,
    /// GPTQ rounds the inputs of largest second moment first.
    pub act_order: bool,
    /// GPTQ's damping of the second moments, a fraction of their mean diagonal.
    pub damp: f64,
    /// Remove from every layer's biases the mean error its int8 weights make on calibration
    /// states.
    pub bias_correction: bool,
    /// States (evenly spaced among the calibration states) for the statistics of GPTQ and
    /// of the bias correction.
    pub stats_states: usize,
    /// Width of the heads' hidden activations: `I16` (16x8 heads) or `I8`.
    #[serde(default)]
    pub head_activations: ActivationWidth,
}

impl Scheme {
    /// Round-to-nearest weights and max-calibrated ranges: the plain recipe.
    pub const PLAIN: Scheme = Scheme {
        equalize: 0.0,
        equalize_heads: 0.0,
        center_advantages: false,
        gptq: false,
        act_order: false,
        damp: 0.01,
        bias_correction: false,
        stats_states: 4096,
        head_activations: ActivationWidth::I8,
    };

    /// The best all-int8 scheme (the default of format version 1): GPTQ, bias correction,
    /// equalization 0.5 in the trunk and 0.75 in the heads, centred advantages.
    pub const INT8: Scheme = Scheme {
        equalize: 0.5,
        equalize_heads: 0.75,
        center_advantages: true,
        gptq: true,
        act_order: true,
        damp: 0.01,
        bias_correction: true,
        stats_states: 4096,
        head_activations: ActivationWidth::I8,
    };
}

impl Default for Scheme {
    /// [`Scheme::INT8`] with 16x8 heads and no equalization of the heads' hidden layers:
    /// their `i16` activations resolve every channel, and equalizing would only make the
    /// output layers' int8 weights coarser (docs/firmware.md).
    fn default() -> Self {
        Scheme {
            equalize_heads: 0.0,
            head_activations: ActivationWidth::I16,
            ..Scheme::INT8
        }
    }
}

/// One quantized layer in owned buffers.
#[derive(Clone, Debug, PartialEq)]
pub struct QuantLayer {
    /// `rows * cols` int8 weights, row-major.
    pub weights: Vec<i8>,
    /// Per-channel int32 biases.
    pub bias: Vec<i32>,
    /// Per-channel Q31 multipliers.
    pub multiplier: Vec<i32>,
    /// Per-channel shifts.
    pub shift: Vec<i8>,
    /// Per-channel weight scales (not stored in the file).
    pub weight_scales: Vec<f32>,
    /// The layer's output parameters.
    pub output: QuantParams,
}

impl QuantLayer {
    fn view(&self) -> LayerRef<'_> {
        LayerRef {
            weights: &self.weights,
            bias: &self.bias,
            multiplier: &self.multiplier,
            shift: &self.shift,
            output: self.output,
        }
    }

    fn buffers(&mut self) -> LayerBuffers<'_> {
        LayerBuffers {
            weights: &mut self.weights,
            bias: &mut self.bias,
            multiplier: &mut self.multiplier,
            shift: &mut self.shift,
            weight_scales: &mut self.weight_scales,
        }
    }
}

/// A quantized BDQ in owned buffers: what [`quantize`] encodes.
#[derive(Clone, Debug, PartialEq)]
pub struct QuantNet {
    /// The network's sizes.
    pub config: BranchingNetConfig,
    /// Quantization of the input vector.
    pub input: QuantParams,
    /// Every layer, in file order.
    pub layers: Vec<QuantLayer>,
    /// Width of the heads' hidden activations.
    pub head_activations: ActivationWidth,
}

impl QuantNet {
    /// The RCQ8 weight file, checked by the firmware's loader.
    pub fn encode(&self) -> Result<Vec<u8>> {
        let c = &self.config;
        let trunk = c.trunk.len();
        let views: Vec<LayerRef<'_>> = self.layers.iter().map(QuantLayer::view).collect();
        let heads: Vec<HeadRef<'_>> = views
            .get(trunk..)
            .unwrap_or(&[])
            .chunks_exact(2)
            .map(|p| HeadRef {
                hidden: p[0],
                out: p[1],
            })
            .collect();
        let (value, branches) = heads
            .split_first()
            .context("the network has no value head")?;
        let net = NetworkRef {
            topology: TopologyRef {
                inputs: c.inputs,
                trunk: &c.trunk,
                value_hidden: c.value_hidden,
                branch_hidden: c.branch_hidden,
                sub_actions: &c.sub_actions,
            },
            input: self.input,
            trunk: views.get(..trunk).unwrap_or(&[]),
            value: *value,
            branches,
            head_activations: self.head_activations,
        };
        let fe = |e: format::FormatError| anyhow::anyhow!("weight file: {e}");
        let n = format::encoded_len(&net).map_err(fe)?;
        let mut out = vec![0u8; n];
        let written = format::encode(&net, &mut out).map_err(fe)?;
        out.truncate(written);
        format::check(&out).map_err(fe)?;
        Ok(out)
    }
}

fn firmware_topology(c: &BranchingNetConfig) -> Result<Topology> {
    Topology::new(
        c.inputs,
        &c.trunk,
        c.value_hidden,
        c.branch_hidden,
        &c.sub_actions,
    )
    .map_err(|e| {
        anyhow::anyhow!(
            "the firmware cannot hold this network (inputs {}, trunk {:?}, heads {}/{}, \
             branches {:?}): {e}",
            c.inputs,
            c.trunk,
            c.value_hidden,
            c.branch_hidden,
            c.sub_actions
        )
    })
}

/// The activation ranges of `net` over `states` (the recipe's calibration step: the range of
/// the inputs, the largest output of every layer).
pub fn calibrate(net: &FloatNet, states: &[State]) -> Calibration {
    let chunk = states
        .len()
        .div_ceil(rayon::current_num_threads().max(1))
        .max(1);
    let parts: Vec<Calibration> = states
        .par_chunks(chunk)
        .map(|part| {
            let mut c = Calibration::new();
            for s in part {
                c.observe_input(s);
                for (k, y) in net.activations(s).iter().enumerate() {
                    c.observe_layer(k, y);
                }
            }
            c
        })
        .collect();
    let mut all = Calibration::new();
    for p in &parts {
        all.merge(p);
    }
    all
}

/// Second-order statistics of every layer's input over the statistics states.
struct InputStats {
    /// Per input source (`None`: the state; `Some(k)`: layer `k`'s output): `sum x x^T`
    /// (full, row-major) and `sum x`.
    moments: Vec<(Option<usize>, Vec<f64>, Vec<f64>)>,
    /// States summed.
    n: usize,
}

impl InputStats {
    fn of(&self, source: Option<usize>) -> Option<(&[f64], &[f64])> {
        self.moments
            .iter()
            .find(|(s, _, _)| *s == source)
            .map(|(_, h, m)| (h.as_slice(), m.as_slice()))
    }
}

/// States per partial sum of [`input_stats`].
const STATS_CHUNK: usize = 512;

fn input_stats(net: &FloatNet, states: &[State], second: bool) -> InputStats {
    let mut sources: Vec<Option<usize>> = (0..net.layers.len()).map(|k| net.input_of(k)).collect();
    sources.sort();
    sources.dedup();
    let width = |s: Option<usize>| s.map_or(net.config.inputs, |k| net.layers[k].outputs);
    let zero = || InputStats {
        moments: sources
            .iter()
            .map(|&s| {
                let n = width(s);
                (
                    s,
                    if second {
                        vec![0f64; n * n]
                    } else {
                        Vec::new()
                    },
                    vec![0f64; n],
                )
            })
            .collect(),
        n: 0,
    };
    let add = |mut acc: InputStats, s: &State| {
        let acts = net.activations(s);
        for (src, h, m) in acc.moments.iter_mut() {
            let x: &[f32] = match src {
                None => s,
                Some(k) => &acts[*k],
            };
            let n = x.len();
            for (i, &xi) in x.iter().enumerate() {
                if xi == 0.0 {
                    continue;
                }
                m[i] += f64::from(xi);
                if second {
                    let xi = f64::from(xi);
                    let row = &mut h[i * n..(i + 1) * n];
                    for (hij, &xj) in row.iter_mut().zip(x).skip(i) {
                        *hij += xi * f64::from(xj);
                    }
                }
            }
        }
        acc.n += 1;
        acc
    };
    // Fixed chunks summed in order: the same sums, bit for bit, whatever the thread count.
    let parts: Vec<InputStats> = states
        .par_chunks(STATS_CHUNK)
        .map(|part| part.iter().fold(zero(), add))
        .collect();
    let mut stats = zero();
    for b in parts {
        for ((_, h, m), (_, h2, m2)) in stats.moments.iter_mut().zip(b.moments) {
            h.iter_mut().zip(h2).for_each(|(x, y)| *x += y);
            m.iter_mut().zip(m2).for_each(|(x, y)| *x += y);
        }
        stats.n += b.n;
    }
    // Mirror the upper triangle.
    for (src, h, _) in stats.moments.iter_mut() {
        if h.is_empty() {
            continue;
        }
        let n = width(*src);
        for i in 0..n {
            for j in 0..i {
                h[i * n + j] = h[j * n + i];
            }
        }
    }
    stats
}

/// In-place Cholesky factorisation `A = L L^T` of a symmetric positive definite `n x n`
/// matrix (row-major; the lower triangle receives `L`, the upper is zeroed). `false` if `A`
/// is not positive definite.
fn cholesky(a: &mut [f64], n: usize) -> bool {
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        if d <= 0.0 || !d.is_finite() {
            return false;
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / d;
        }
        for k in j + 1..n {
            a[j * n + k] = 0.0;
        }
    }
    true
}

/// The order in which GPTQ rounds a layer's inputs, and the upper Cholesky factor of the
/// inverse of their (permuted, damped) second moments.
type GptqFactor = (Vec<usize>, Vec<f64>);

/// The GPTQ factor of the second moments `h` (`n x n`): the columns in the order they are
/// rounded (`perm`, by decreasing `h_jj`: the most active inputs first, "act order") and the
/// upper Cholesky factor `U` of the permuted, damped `H^-1 = U^T U` (damping: `damp` times
/// the mean diagonal).
fn gptq_factor(h: &[f64], n: usize, act_order: bool, damp: f64) -> Option<GptqFactor> {
    let mut perm: Vec<usize> = (0..n).collect();
    if act_order {
        perm.sort_by(|&a, &b| h[b * n + b].total_cmp(&h[a * n + a]).then(a.cmp(&b)));
    }
    let mut a = vec![0f64; n * n];
    for (i, &pi) in perm.iter().enumerate() {
        for (j, &pj) in perm.iter().enumerate() {
            a[i * n + j] = h[pi * n + pj];
        }
    }
    let mean_diag = (0..n).map(|i| a[i * n + i]).sum::<f64>() / n.max(1) as f64;
    let damp = damp * mean_diag.max(1e-12);
    for i in 0..n {
        a[i * n + i] += damp;
    }
    if !cholesky(&mut a, n) {
        return None;
    }
    // L^-1 (lower), column by column.
    let mut li = vec![0f64; n * n];
    for j in 0..n {
        li[j * n + j] = 1.0 / a[j * n + j];
        for i in j + 1..n {
            let mut s = 0.0;
            for k in j..i {
                s += a[i * n + k] * li[k * n + j];
            }
            li[i * n + j] = -s / a[i * n + i];
        }
    }
    // H^-1 = L^-T L^-1.
    let mut hi = vec![0f64; n * n];
    for i in 0..n {
        for j in 0..=i {
            let mut s = 0.0;
            for k in i..n {
                s += li[k * n + i] * li[k * n + j];
            }
            hi[i * n + j] = s;
            hi[j * n + i] = s;
        }
    }
    if !cholesky(&mut hi, n) {
        return None;
    }
    // U = L_h^T.
    let mut u = vec![0f64; n * n];
    for i in 0..n {
        for j in 0..=i {
            u[j * n + i] = hi[i * n + j];
        }
    }
    Some((perm, u))
}

/// GPTQ rounding of `weights` (`rows x cols`) on the per-channel `scales`, with the factor of
/// [`gptq_factor`].
fn gptq_round(weights: &[f32], cols: usize, scales: &[f32], factor: &GptqFactor) -> Vec<i8> {
    let (perm, u) = factor;
    let mut out = vec![0i8; weights.len()];
    out.par_chunks_mut(cols)
        .zip(weights.par_chunks(cols))
        .zip(scales.par_iter())
        .for_each(|((q, w), &s)| {
            // The row in rounding order.
            let mut w: Vec<f64> = perm.iter().map(|&p| f64::from(w[p])).collect();
            for j in 0..cols {
                let code = quant::quantize_weight(w[j] as f32, s);
                q[perm[j]] = code;
                let err = (w[j] - f64::from(code) * f64::from(s)) / u[j * cols + j];
                let urow = &u[j * cols..(j + 1) * cols];
                for (wk, &ujk) in w.iter_mut().zip(urow).skip(j + 1) {
                    *wk -= err * ujk;
                }
            }
        });
    out
}

/// Quantizes `net` calibrated on `states` with `scheme` (the firmware's recipe,
/// [`robocluster_firmware::ptq`], plus the scheme's choices).
pub fn quantize_net(net: &BranchingQNet, states: &[State], scheme: &Scheme) -> Result<QuantNet> {
    anyhow::ensure!(!states.is_empty(), "no calibration state");
    let mut f = FloatNet::new(net);
    let topology = firmware_topology(&f.config)?;
    if scheme.center_advantages {
        f.center_advantages();
    }
    f.equalize(
        states,
        scheme.equalize.clamp(0.0, 1.0),
        scheme.equalize_heads.clamp(0.0, 1.0),
    );
    let cal = calibrate(&f, states);
    let step = states.len().div_ceil(scheme.stats_states.max(1)).max(1);
    let sample: Vec<State> = states.iter().step_by(step).copied().collect();
    let needs_stats = scheme.gptq || scheme.bias_correction;
    let stats = needs_stats.then(|| input_stats(&f, &sample, scheme.gptq));
    let plan = cal
        .plan(&topology, scheme.head_activations)
        .map_err(|e| anyhow::anyhow!("calibration: {e:?}"))?;
    anyhow::ensure!(
        plan.layers().len() == f.layers.len(),
        "{} layers, the topology has {}",
        f.layers.len(),
        plan.layers().len()
    );
    let mut factors: Vec<(Option<usize>, Option<GptqFactor>)> = Vec::new();
    let mut layers = Vec::with_capacity(f.layers.len());
    for (k, (l, lq)) in f.layers.iter().zip(plan.layers()).enumerate() {
        anyhow::ensure!(
            l.outputs == lq.rows && l.inputs == lq.cols && l.weight.len() == l.inputs * l.outputs,
            "layer {k}: {} -> {} where the topology says {} -> {}",
            l.inputs,
            l.outputs,
            lq.cols,
            lq.rows
        );
        let mut q = QuantLayer {
            weights: vec![0; l.weight.len()],
            bias: vec![0; l.outputs],
            multiplier: vec![0; l.outputs],
            shift: vec![0; l.outputs],
            weight_scales: vec![0.0; l.outputs],
            output: lq.output,
        };
        let qe = |e: robocluster_firmware::QuantError| anyhow::anyhow!("layer {k}: {e:?}");
        quant::quantize_weights_per_channel(
            &l.weight,
            l.outputs,
            l.inputs,
            &mut q.weights,
            &mut q.weight_scales,
        )
        .map_err(qe)?;
        let src = f.input_of(k);
        if let (true, Some(st)) = (scheme.gptq, &stats) {
            if !factors.iter().any(|(s, _)| *s == src) {
                let u = st
                    .of(src)
                    .and_then(|(h, _)| gptq_factor(h, l.inputs, scheme.act_order, scheme.damp));
                factors.push((src, u));
            }
            if let Some((_, Some(u))) = factors.iter().find(|(s, _)| *s == src) {
                q.weights = gptq_round(&l.weight, l.inputs, &q.weight_scales, u);
            }
        }
        let mut bias = l.bias.clone();
        if let (true, Some(st)) = (scheme.bias_correction, &stats) {
            if let Some((_, sum)) = st.of(src) {
                let n = st.n.max(1) as f64;
                for ((b, (wq, w)), &s) in bias
                    .iter_mut()
                    .zip(
                        q.weights
                            .chunks_exact(l.inputs)
                            .zip(l.weight.chunks_exact(l.inputs)),
                    )
                    .zip(&q.weight_scales)
                {
                    let err: f64 = wq
                        .iter()
                        .zip(w)
                        .zip(sum)
                        .map(|((&c, &x), &m)| (f64::from(c) * f64::from(s) - f64::from(x)) * m / n)
                        .sum();
                    *b -= err as f32;
                }
            }
        }
        ptq::finish_layer(lq, &bias, q.buffers()).map_err(qe)?;
        layers.push(q);
    }
    Ok(QuantNet {
        config: f.config.clone(),
        input: plan.input(),
        layers,
        head_activations: plan.head_activations(),
    })
}

/// Quantizes `net` calibrated on `states` with the default [`Scheme`] and returns the weight
/// file.
pub fn quantize(net: &BranchingQNet, states: &[State]) -> Result<Vec<u8>> {
    quantize_net(net, states, &Scheme::default())?.encode()
}

// ---------------------------------------------------------------------------------------------
// Agreement of the int8 and float decisions
// ---------------------------------------------------------------------------------------------

/// How often the int8 network decides as the float one, over a set of states.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Agreement {
    /// States compared.
    pub states: usize,
    /// Branch decisions compared (`states x 7`).
    pub branch_decisions: usize,
    /// Of which the int8 argmax equals the float argmax.
    pub branch_agree: usize,
    /// `branch_agree / branch_decisions`.
    pub branch_agreement: f64,
    /// Share of states where all seven branches agree.
    pub all_branch_agreement: f64,
    /// Agreement of each branch.
    pub per_branch: Vec<f64>,
    /// Float Q lost by the int8 choices, over the float Q spread (best minus worst), summed
    /// over all branch decisions: 0 when every choice is the float argmax.
    pub relative_regret: f64,
    /// Largest `|Q_float - Q_int8|` (dequantized) over all Q-values.
    pub max_q_error: f32,
    /// States the int8 network could not decide (0 for states of real missions).
    pub int8_errors: usize,
    /// FNV-1a digest of the int8 decisions, in order: the same file and states give the same
    /// digest on every target.
    pub int8_digest: u64,
}

/// Argmax, lowest index on ties (the firmware's and `greedy_from_q`'s rule).
fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

/// FNV-1a, 64 bits.
#[derive(Clone, Copy, Debug)]
struct Fnv(u64);

impl Fnv {
    const NEW: Fnv = Fnv(0xcbf2_9ce4_8422_2325);
    fn eat(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
}

/// The int8 decisions of `model` on `states` (`None` where the forward pass failed).
pub fn int8_decisions(model: &Model, states: &[State]) -> Vec<Option<[usize; DIMS]>> {
    let chunk = states
        .len()
        .div_ceil(rayon::current_num_threads().max(1))
        .max(1);
    states
        .par_chunks(chunk)
        .flat_map_iter(|part| {
            let mut scratch = Scratch::new();
            part.iter()
                .map(|s| {
                    model
                        .forward(s, &mut scratch)
                        .ok()
                        .and_then(|d| d.action_indices())
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Compares the int8 `model` with the float `net` on `states`, branch by branch.
pub fn agreement(net: &BranchingQNet, model: &Model, states: &[State]) -> Agreement {
    let subs = &net.config().sub_actions;
    let total: usize = subs.iter().sum();
    let branches = subs.len();
    let mut a = Agreement {
        states: states.len(),
        branch_decisions: 0,
        branch_agree: 0,
        branch_agreement: 0.0,
        all_branch_agreement: 0.0,
        per_branch: vec![0.0; branches],
        relative_regret: 0.0,
        max_q_error: 0.0,
        int8_errors: 0,
        int8_digest: Fnv::NEW.0,
    };
    let mut digest = Fnv::NEW;
    let mut per_branch = vec![0usize; branches];
    let (mut all, mut regret, mut spread) = (0usize, 0f64, 0f64);
    let mut scratch = Scratch::new();
    for batch in states.chunks(1024) {
        let flat: Vec<f32> = batch.iter().flatten().copied().collect();
        let q = net.q_values(&flat, batch.len());
        for (s, row) in batch.iter().zip(q.chunks_exact(total.max(1))) {
            let d = match model.forward(s, &mut scratch) {
                Ok(d) => d,
                Err(_) => {
                    a.int8_errors += 1;
                    continue;
                }
            };
            let mut every = true;
            let mut offset = 0;
            for (b, &n) in subs.iter().enumerate() {
                let fq = &row[offset..offset + n];
                offset += n;
                let best = argmax(fq);
                let chosen = d.indices().get(b).copied().unwrap_or(usize::MAX);
                digest.eat(&(chosen as u32).to_le_bytes());
                a.branch_decisions += 1;
                if chosen == best {
                    a.branch_agree += 1;
                    per_branch[b] += 1;
                } else {
                    every = false;
                }
                let lo = fq.iter().copied().fold(f32::INFINITY, f32::min);
                regret += f64::from(fq[best] - fq.get(chosen).copied().unwrap_or(lo));
                spread += f64::from(fq[best] - lo);
                for (qf, qi) in fq.iter().zip(d.q_values_f32(b)) {
                    a.max_q_error = a.max_q_error.max((qf - qi).abs());
                }
            }
            all += usize::from(every);
        }
    }
    let decided = (a.states - a.int8_errors).max(1) as f64;
    a.branch_agreement = a.branch_agree as f64 / a.branch_decisions.max(1) as f64;
    a.all_branch_agreement = all as f64 / decided;
    a.per_branch = per_branch.iter().map(|&k| k as f64 / decided).collect();
    a.relative_regret = if spread > 0.0 { regret / spread } else { 0.0 };
    a.int8_digest = digest.0;
    a
}

/// A loaded model on the heap (half a megabyte: never on the stack).
pub fn load_firmware_model(bytes: &[u8]) -> std::result::Result<Box<Model>, format::FormatError> {
    let mut m = Box::new(Model::new());
    m.load_into(bytes)?;
    Ok(m)
}

// ---------------------------------------------------------------------------------------------
// export-weights
// ---------------------------------------------------------------------------------------------

/// What [`export_weights`] did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExportReport {
    /// The training directory.
    pub model_dir: PathBuf,
    /// The weight file written.
    pub out: PathBuf,
    /// Bytes of the weight file.
    pub file_bytes: usize,
    /// Bytes of the float parameters (4 per weight and bias).
    pub float_bytes: usize,
    /// Weights of the network.
    pub weights: usize,
    /// Calibration missions run.
    pub calibration_missions: usize,
    /// Their seed.
    pub calibration_seed: u64,
    /// Calibration states (one per auction of those missions).
    pub calibration_states: usize,
    /// The quantization scheme.
    pub scheme: Scheme,
    /// Input quantization: scale.
    pub input_scale: f32,
    /// Input quantization: zero point.
    pub input_zero_point: i8,
    /// The heads' Q scale.
    pub q_scale: f32,
    /// Per-branch argmax agreement with the float network on the calibration states.
    pub branch_agreement: f64,
    /// Share of calibration states where all seven branches agree.
    pub all_branch_agreement: f64,
    /// The full comparison.
    pub agreement: Agreement,
}

/// Exports the BDQ of `model_dir` as an int8 weight file at `out`: calibration on the states
/// of `calibration_missions` missions under `settings` (seeded from `seed`) decided by the
/// float network, quantization with the default [`Scheme`], the firmware loader's checks,
/// and the agreement of the decisions on those states. The file is written atomically, and
/// only once everything succeeded: a bad or missing model writes nothing.
pub fn export_weights(
    model_dir: &Path,
    out: &Path,
    calibration_missions: usize,
    seed: u64,
    settings: &Settings,
) -> Result<ExportReport> {
    export_weights_with(
        model_dir,
        out,
        calibration_missions,
        seed,
        settings,
        &Scheme::default(),
    )
}

/// [`export_weights`] with another quantization [`Scheme`].
pub fn export_weights_with(
    model_dir: &Path,
    out: &Path,
    calibration_missions: usize,
    seed: u64,
    settings: &Settings,
    scheme: &Scheme,
) -> Result<ExportReport> {
    anyhow::ensure!(
        calibration_missions >= 1,
        "--calibration-missions must be at least 1"
    );
    let net = load_model(model_dir)?;
    firmware_topology(net.config())?;
    let states = calibration_states(&net, settings, calibration_missions, seed)?;
    let bytes = quantize_net(&net, &states, scheme)?.encode()?;
    let model = load_firmware_model(&bytes)
        .map_err(|e| anyhow::anyhow!("the firmware rejects the exported file: {e}"))?;
    let agreement = agreement(&net, &model, &states);
    let layers = net.layers();
    let weights: usize = layers.iter().map(|l| l.weight.len()).sum();
    let biases: usize = layers.iter().map(|l| l.bias.len()).sum();
    write_atomic(out, &bytes).with_context(|| format!("writing {}", out.display()))?;
    Ok(ExportReport {
        model_dir: model_dir.to_path_buf(),
        out: out.to_path_buf(),
        file_bytes: bytes.len(),
        float_bytes: 4 * (weights + biases),
        weights,
        calibration_missions,
        calibration_seed: seed,
        calibration_states: states.len(),
        scheme: *scheme,
        input_scale: model.input_params().scale,
        input_zero_point: model.input_params().zero_point,
        q_scale: model.q_scale(),
        branch_agreement: agreement.branch_agreement,
        all_branch_agreement: agreement.all_branch_agreement,
        agreement,
    })
}

impl ExportReport {
    /// A human-readable summary.
    pub fn text(&self) -> String {
        let a = &self.agreement;
        format!(
            "exported {} -> {}: {} bytes (float {} bytes, {:.1}x smaller), {} weights\n  \
             calibration: {} missions (seed {}), {} states; input scale {:e} zero point {}, \
             Q scale {:e}, {} head activations\n  agreement with the float network: {:.2} % of branch decisions \
             ({} / {}), all seven branches on {:.2} % of states, relative regret {:.2e}\n",
            self.model_dir.display(),
            self.out.display(),
            self.file_bytes,
            self.float_bytes,
            self.float_bytes as f64 / self.file_bytes.max(1) as f64,
            self.weights,
            self.calibration_missions,
            self.calibration_seed,
            self.calibration_states,
            self.input_scale,
            self.input_zero_point,
            self.q_scale,
            self.scheme.head_activations,
            100.0 * a.branch_agreement,
            a.branch_agree,
            a.branch_decisions,
            100.0 * a.all_branch_agreement,
            a.relative_regret,
        )
    }
}

// ---------------------------------------------------------------------------------------------
// The firmware as a policy
// ---------------------------------------------------------------------------------------------

/// The firmware's [`Auctioneer`] (the `no_std` crate built for the host) deciding every
/// auction from an int8 weight file. Cheap to clone: the model is shared.
///
/// [`Policy::decide`] cannot fail, so a book the auctioneer rejects gets
/// [`Action::KEEP_ALL`] (the static market) and is counted in [`errors`](Self::errors).
#[derive(Clone, Debug)]
pub struct FirmwarePolicy {
    model: Arc<Model>,
    /// The weight file it was loaded from (what a backup receives).
    file: Arc<[u8]>,
    errors: u64,
    last_error: Option<AuctionError>,
}

impl FirmwarePolicy {
    /// Loads a weight file; the firmware's error is named if it rejects it.
    pub fn load(file: &Path) -> Result<Self> {
        let bytes =
            std::fs::read(file).with_context(|| format!("cannot read {}", file.display()))?;
        Self::from_bytes(&bytes).with_context(|| format!("{}", file.display()))
    }

    /// A policy over the weight file `bytes`.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let mut model = Arc::new(Model::new());
        let m = Arc::get_mut(&mut model).context("a new Arc is unique")?;
        m.load_into(bytes)
            .map_err(|e| anyhow::anyhow!("the firmware rejects the weight file: {e} ({e:?})"))?;
        Auctioneer::new(m)
            .map_err(|e| anyhow::anyhow!("the firmware cannot auction with it: {e} ({e:?})"))?;
        Ok(FirmwarePolicy {
            model,
            file: Arc::from(bytes),
            errors: 0,
            last_error: None,
        })
    }

    /// The loaded int8 model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Books the auctioneer rejected so far (each got [`Action::KEEP_ALL`]).
    pub fn errors(&self) -> u64 {
        self.errors
    }

    /// The last rejection, if any.
    pub fn last_error(&self) -> Option<AuctionError> {
        self.last_error
    }

    /// The auctioneer's action for `book`, or its error.
    pub fn try_decide(&self, book: &Book) -> std::result::Result<Action, AuctionError> {
        Auctioneer::new(&self.model)?.decide(book).map(|(a, _)| a)
    }
}

impl crate::failover::WeightFile for FirmwarePolicy {
    fn weight_file(&self) -> Arc<[u8]> {
        Arc::clone(&self.file)
    }
}

impl FirmwarePolicy {
    /// [`from_bytes`](Self::from_bytes) as a [`crate::failover::Restore`].
    pub fn restore(bytes: &[u8]) -> Result<Box<dyn crate::failover::ReplicaPolicy>> {
        Ok(Box::new(Self::from_bytes(bytes)?))
    }
}

impl Policy for FirmwarePolicy {
    fn decide(&mut self, book: &Book) -> Action {
        match self.try_decide(book) {
            Ok(a) => a,
            Err(e) => {
                self.errors += 1;
                self.last_error = Some(e);
                Action::KEEP_ALL
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Closed loop: the same missions with the float and the int8 auctioneer
// ---------------------------------------------------------------------------------------------

/// Counts shared by the shadowing policies of a closed-loop run.
#[derive(Debug, Default)]
struct ShadowCounts {
    auctions: AtomicU64,
    branch_agree: AtomicU64,
    all_agree: AtomicU64,
    errors: AtomicU64,
}

/// The int8 auctioneer deciding, with the float network deciding the same books in its
/// shadow (to count agreement along the int8 trajectories).
struct Shadowed {
    int8: FirmwarePolicy,
    float: BdqPolicy,
    counts: Arc<ShadowCounts>,
}

impl Policy for Shadowed {
    fn decide(&mut self, book: &Book) -> Action {
        let before = self.int8.errors();
        let a = self.int8.decide(book);
        let f = self.float.decide(book);
        let c = &self.counts;
        c.auctions.fetch_add(1, Ordering::Relaxed);
        c.errors
            .fetch_add(self.int8.errors() - before, Ordering::Relaxed);
        let same = a
            .levels()
            .iter()
            .zip(f.levels())
            .filter(|(x, y)| **x == *y)
            .count();
        c.branch_agree.fetch_add(same as u64, Ordering::Relaxed);
        c.all_agree
            .fetch_add(u64::from(same == DIMS), Ordering::Relaxed);
        a
    }
}

/// The same missions decided by the float BDQ and by the int8 firmware.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoop {
    /// Missions run with each.
    pub missions: usize,
    /// Their seed (mission `i` is seeded `derive_seed(seed, i)`, as in `evaluate`).
    pub seed: u64,
    /// The float BDQ's missions.
    pub float: Summary,
    /// The int8 firmware's missions.
    pub int8: Summary,
    /// `int8.failure_rate - float.failure_rate`, in percentage points.
    pub failure_rate_gap_pp: f64,
    /// Missions whose outcome is the same with both.
    pub same_outcome: usize,
    /// Missions identical with both: same outcome, iterations and tasks per type (in
    /// practice: every decision was the same).
    pub identical: usize,
    /// Auctions of the int8 missions.
    pub auctions: u64,
    /// Along the int8 missions, share of branch decisions where the float network (in the
    /// shadow, on the same book) decides the same.
    pub shadow_branch_agreement: f64,
    /// Along the int8 missions, share of auctions where all seven branches agree.
    pub shadow_all_branch_agreement: f64,
    /// Books the firmware rejected (each decided as the static market).
    pub firmware_errors: u64,
    /// The float missions, in order.
    pub float_rows: Vec<MissionRow>,
    /// The int8 missions, in order.
    pub int8_rows: Vec<MissionRow>,
}

fn same_tasks(a: &MissionRow, b: &MissionRow) -> bool {
    (
        a.exploration,
        a.search,
        a.rescue,
        a.path_planning,
        a.merging,
    ) == (
        b.exploration,
        b.search,
        b.rescue,
        b.path_planning,
        b.merging,
    )
}

/// Runs `missions` missions under `settings` (seeded from `seed`) with the float BDQ of
/// `model_dir`, then the same missions with the int8 weight file `file` (the firmware's
/// auctioneer), and compares them.
pub fn compare_closed_loop(
    model_dir: &Path,
    file: &Path,
    settings: &Settings,
    missions: usize,
    seed: u64,
) -> Result<ClosedLoop> {
    let net = load_model(model_dir)?;
    let firmware = FirmwarePolicy::load(file)?;
    compare_closed_loop_with(&net, &firmware, settings, missions, seed)
}

/// [`compare_closed_loop`] on a loaded network and policy.
pub fn compare_closed_loop_with(
    net: &BranchingQNet,
    firmware: &FirmwarePolicy,
    settings: &Settings,
    missions: usize,
    seed: u64,
) -> Result<ClosedLoop> {
    let float_policy = BdqPolicy::new(net.clone())?;
    let make_float = || Box::new(float_policy.clone()) as Box<dyn Policy + Send>;
    let float_rows = run_missions(settings, &Runner::Policy(&make_float), missions, seed, None)?;
    let counts = Arc::new(ShadowCounts::default());
    let make_int8 = || {
        Box::new(Shadowed {
            int8: firmware.clone(),
            float: float_policy.clone(),
            counts: Arc::clone(&counts),
        }) as Box<dyn Policy + Send>
    };
    let int8_rows = run_missions(settings, &Runner::Policy(&make_int8), missions, seed, None)?;
    let float = summarize(&float_rows);
    let int8 = summarize(&int8_rows);
    let pairs = || float_rows.iter().zip(&int8_rows);
    let auctions = counts.auctions.load(Ordering::Relaxed);
    Ok(ClosedLoop {
        missions,
        seed,
        failure_rate_gap_pp: 100.0 * (int8.failure_rate - float.failure_rate),
        float,
        int8,
        same_outcome: pairs().filter(|(a, b)| a.outcome == b.outcome).count(),
        identical: pairs()
            .filter(|(a, b)| {
                a.outcome == b.outcome && a.iterations == b.iterations && same_tasks(a, b)
            })
            .count(),
        auctions,
        shadow_branch_agreement: counts.branch_agree.load(Ordering::Relaxed) as f64
            / (auctions.max(1) * DIMS as u64) as f64,
        shadow_all_branch_agreement: counts.all_agree.load(Ordering::Relaxed) as f64
            / auctions.max(1) as f64,
        firmware_errors: counts.errors.load(Ordering::Relaxed),
        float_rows,
        int8_rows,
    })
}

impl ClosedLoop {
    /// A human-readable summary.
    pub fn text(&self) -> String {
        format!(
            "closed loop, {} missions (seed {}): failure rate float {:.1} % (95 % CI {:.1}-{:.1}), \
             int8 {:.1} % (95 % CI {:.1}-{:.1}), gap {:+.1} pp\n  mean iterations float {:.1}, \
             int8 {:.1}; same outcome {} / {}, identical missions {} / {}\n  along the int8 \
             missions ({} auctions): {:.2} % of branch decisions and {:.2} % of auctions as the \
             float network; firmware errors {}\n",
            self.missions,
            self.seed,
            100.0 * self.float.failure_rate,
            100.0 * self.float.failure_rate_ci95[0],
            100.0 * self.float.failure_rate_ci95[1],
            100.0 * self.int8.failure_rate,
            100.0 * self.int8.failure_rate_ci95[0],
            100.0 * self.int8.failure_rate_ci95[1],
            self.failure_rate_gap_pp,
            self.float.mean_iterations,
            self.int8.mean_iterations,
            self.same_outcome,
            self.missions,
            self.identical,
            self.missions,
            self.auctions,
            100.0 * self.shadow_branch_agreement,
            100.0 * self.shadow_all_branch_agreement,
            self.firmware_errors,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_model_dirs_are_clear_errors_and_write_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("w.rcq8");
        let s = Settings::paper(robocluster_shared::settings::TaskSet::Set1);
        let e = export_weights(&dir.path().join("nope"), &out, 1, 0, &s).unwrap_err();
        assert!(e.to_string().contains("not a training directory"), "{e}");
        let e = export_weights(dir.path(), &out, 1, 0, &s).unwrap_err();
        assert!(e.to_string().contains("no BDQ model"), "{e}");
        std::fs::write(dir.path().join("model.bpk"), b"junk").unwrap();
        std::fs::write(dir.path().join("model.json"), b"{}").unwrap();
        let e = export_weights(dir.path(), &out, 1, 0, &s).unwrap_err();
        assert!(e.to_string().contains("loading"), "{e}");
        assert!(!out.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
    }

    #[test]
    fn firmware_policy_names_the_firmware_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.rcq8");
        std::fs::write(&p, b"RCQ9\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00").unwrap();
        let e = format!("{:#}", FirmwarePolicy::load(&p).unwrap_err());
        assert!(e.contains("BadMagic"), "{e}");
        let e = format!(
            "{:#}",
            FirmwarePolicy::load(&dir.path().join("none")).unwrap_err()
        );
        assert!(e.contains("cannot read"), "{e}");
    }

    #[test]
    fn states_files_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = [0f32; STATE_LEN];
        let mut b = [0f32; STATE_LEN];
        for (i, (x, y)) in a.iter_mut().zip(b.iter_mut()).enumerate() {
            *x = i as f32 / 43.0;
            *y = 1.0 / (i as f32 + 3.0);
        }
        for name in ["s.txt", "s.f32"] {
            let p = dir.path().join(name);
            write_calibration_states(&p, &[a, b]).unwrap();
            let back = read_states(&p).unwrap();
            assert_eq!(back.len(), 2);
            assert!(back[0]
                .iter()
                .zip(&a)
                .all(|(x, y)| x.to_bits() == y.to_bits()));
            assert!(back[1]
                .iter()
                .zip(&b)
                .all(|(x, y)| x.to_bits() == y.to_bits()));
        }
    }
}
