//! Quantization of a float BDQ with a [`Scheme`] (the firmware's recipe plus the
//! exporter's choices) into a [`QuantNet`] (the firmware's owned network, `format::owned`),
//! and its RCQ8 encoding.

use anyhow::{Context, Result};
use robocluster_firmware::format;
use robocluster_firmware::format::owned::{Layer, Network, Shape};
use robocluster_firmware::ptq;
use robocluster_firmware::quant::{self, ActivationWidth};
use robocluster_firmware::Topology;
use serde::{Deserialize, Serialize};

use super::calibration::{calibrate, input_stats};
use super::gptq::{gptq_factor, gptq_round, GptqFactor};
use super::{FloatNet, State};
use crate::rl::net::{BranchingNetConfig, BranchingQNet, LayerWeights};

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

/// A quantized BDQ in owned buffers (the firmware's [`Network`]): what [`quantize`] encodes.
#[derive(Clone, Debug, PartialEq)]
pub struct QuantNet {
    /// The int8 network, as the weight file holds it.
    pub network: Network,
    /// Every layer's per-channel weight scales, in file order (not stored in the file).
    pub weight_scales: Vec<Vec<f32>>,
}

impl QuantNet {
    /// The RCQ8 weight file, checked by the firmware's loader.
    pub fn encode(&self) -> Result<Vec<u8>> {
        let out = self.network.encode().context("weight file")?;
        format::check(&out).context("weight file")?;
        Ok(out)
    }
}

/// The firmware's shape of a network of sizes `c`.
fn shape_of(c: &BranchingNetConfig) -> Shape {
    Shape::new(
        c.inputs,
        &c.trunk,
        c.value_hidden,
        c.branch_hidden,
        &c.sub_actions,
    )
}

pub(super) fn firmware_topology(c: &BranchingNetConfig) -> Result<Topology> {
    shape_of(c).topology().with_context(|| {
        format!(
            "the firmware cannot hold this network (inputs {}, trunk {:?}, heads {}/{}, \
             branches {:?})",
            c.inputs, c.trunk, c.value_hidden, c.branch_hidden, c.sub_actions
        )
    })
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
        .context("calibration")?;
    anyhow::ensure!(
        plan.layers().len() == f.layers.len(),
        "{} layers, the topology has {}",
        f.layers.len(),
        plan.layers().len()
    );
    let mut factors: Vec<(Option<usize>, Option<GptqFactor>)> = Vec::new();
    let mut layers = Vec::with_capacity(f.layers.len());
    let mut weight_scales = Vec::with_capacity(f.layers.len());
    for (k, (l, lq)) in f.layers.iter().zip(plan.layers()).enumerate() {
        let src = f.input_of(k);
        let at = || format!("layer {k}");
        let (mut q, mut scales) = round_layer(k, l, lq)?;
        if let (true, Some(st)) = (scheme.gptq, &stats) {
            if !factors.iter().any(|(s, _)| *s == src) {
                let u = st
                    .of(src)
                    .and_then(|(h, _)| gptq_factor(h, l.inputs, scheme.act_order, scheme.damp));
                factors.push((src, u));
            }
            if let Some((_, Some(u))) = factors.iter().find(|(s, _)| *s == src) {
                q.weights = gptq_round(&l.weight, l.inputs, &scales, u);
            }
        }
        let mut bias = l.bias.clone();
        if let (true, Some(st)) = (scheme.bias_correction, &stats) {
            if let Some((_, sum)) = st.of(src) {
                correct_bias(&mut bias, l, (&q.weights, &scales), sum, st.n);
            }
        }
        ptq::finish_layer(lq, &bias, q.buffers(&mut scales)).with_context(at)?;
        layers.push(q);
        weight_scales.push(scales);
    }
    let shape = shape_of(&f.config);
    let network = Network::from_layers(shape, plan.input(), plan.head_activations(), layers)
        .context("quantized layers")?;
    Ok(QuantNet {
        network,
        weight_scales,
    })
}

/// Layer `k`'s weights rounded to nearest on their per-channel scales (returned beside the
/// layer), in buffers of the shape the plan's layer `lq` says (an error if the float layer's
/// is another).
fn round_layer(k: usize, l: &LayerWeights, lq: &ptq::LayerQuant) -> Result<(Layer, Vec<f32>)> {
    anyhow::ensure!(
        l.outputs == lq.rows && l.inputs == lq.cols && l.weight.len() == l.inputs * l.outputs,
        "layer {k}: {} -> {} where the topology says {} -> {}",
        l.inputs,
        l.outputs,
        lq.cols,
        lq.rows
    );
    let mut q = Layer::zeroed(l.outputs, l.inputs, lq.output);
    let mut scales = vec![0.0; l.outputs];
    quant::quantize_weights_per_channel(
        &l.weight,
        l.outputs,
        l.inputs,
        &mut q.weights,
        &mut scales,
    )
    .with_context(|| format!("layer {k}"))?;
    Ok((q, scales))
}

/// Bias correction: removes from `bias` the mean error the int8 weights `codes` (on their
/// per-channel `scales`) make on the inputs of layer `l`, whose sum over `n` states is `sum`.
fn correct_bias(
    bias: &mut [f32],
    l: &LayerWeights,
    (codes, scales): (&[i8], &[f32]),
    sum: &[f64],
    n: usize,
) {
    let n = n.max(1) as f64;
    for ((b, (wq, w)), &s) in bias
        .iter_mut()
        .zip(
            codes
                .chunks_exact(l.inputs)
                .zip(l.weight.chunks_exact(l.inputs)),
        )
        .zip(scales)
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

/// Quantizes `net` calibrated on `states` with the default [`Scheme`] and returns the weight
/// file.
pub fn quantize(net: &BranchingQNet, states: &[State]) -> Result<Vec<u8>> {
    quantize_net(net, states, &Scheme::default())?.encode()
}
