//! Post-training quantization: from a float BDQ and its calibrated activation ranges to the
//! tensors of a weight file. This is the exporter's recipe, defined here once; the host
//! trainer (`robocluster_trainer::export`) and the firmware's own tests both call it.
//!
//! Host-facing but `no_std` and allocation-free like the rest of the crate: every function
//! works on borrowed `f32` slices and writes into buffers the caller owns.
//!
//! # The recipe
//!
//! 1. **Calibrate.** Run the float network on representative states (states of real
//!    missions) and record, in a [`Calibration`]: the range of every input feature; the
//!    largest output of every ReLU layer (trunk layers, the value head's hidden layer, each
//!    branch's hidden layer); the largest `|V|` and `|A_d(a)|` of the heads.
//! 2. **Plan** ([`Calibration::plan`]). The input gets asymmetric int8 parameters over the
//!    range of all features ([`QuantParams::from_min_max`]). A ReLU layer gets `[0, max]`
//!    (zero point -128), except the heads' hidden layers of a 16x8 plan
//!    ([`ActivationWidth::I16`]), which get `i16` codes `[0, 32767]` over `[0, max]`
//!    ([`QuantParams::from_max_i16`], zero point 0). The heads share one `q_scale = max |V|, |A_d| / 2^20`
//!    ([`Q_RESOLUTION_BITS`]): 20 bits of resolution and `2^11` of headroom before the `i32`
//!    heads saturate. Each layer's input scale is the output scale of the layer it reads.
//! 3. **Quantize** every layer in file order ([`quantize_layer`]): symmetric per-channel
//!    weights, `i32` biases at `s_in s_w[c]`, and the Q31 multipliers of
//!    `s_in s_w[c] / s_out` ([`crate::quant`]).
//! 4. **Encode** borrowed [`crate::format::NetworkRef`] views of the buffers with
//!    [`crate::format::encode`] (or, with the feature `alloc`, the owned network of
//!    `format::owned` and its `encode`) and [`crate::format::check`] the result.
//!
//! The input of the firmware is quantized with one scale for the whole vector, so the
//! features should share a range: the auction's observation
//! (`robocluster_shared::observation`) puts every feature in `[0, 1]`.

use crate::config::{MAX_LAYERS, MAX_TRUNK_LAYERS};
use crate::format::{LayerKind, Topology};
use crate::quant::{self, ActivationWidth, QuantError, QuantParams};

/// The heads' `q_scale` is their calibrated `max |V|, |A_d(a)|` over `2^Q_RESOLUTION_BITS`.
pub const Q_RESOLUTION_BITS: u32 = 20;

/// Calibrated activation ranges of a float BDQ, filled while running it on representative
/// states.
///
/// Layers are numbered in file order (the order of [`Topology`]'s layers and of the
/// trainer's `BranchingQNet::layers`): the trunk layers, the value head's hidden and output
/// layers, then each branch's hidden and output layers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Calibration {
    input_min: f32,
    input_max: f32,
    /// Largest `|y|` of each layer (a ReLU layer's outputs are non-negative).
    layer_max: [f32; MAX_LAYERS],
    states: u64,
}

impl Default for Calibration {
    fn default() -> Self {
        Self::new()
    }
}

impl Calibration {
    /// No observation yet: every range is `[0, 0]`.
    pub const fn new() -> Self {
        Calibration {
            input_min: 0.0,
            input_max: 0.0,
            layer_max: [0.0; MAX_LAYERS],
            states: 0,
        }
    }

    /// Widens the input range to cover `state` (non-finite values are ignored) and counts
    /// one state.
    pub fn observe_input(&mut self, state: &[f32]) {
        for &x in state.iter().filter(|x| x.is_finite()) {
            self.input_min = self.input_min.min(x);
            self.input_max = self.input_max.max(x);
        }
        self.states = self.states.saturating_add(1);
    }

    /// Widens the range of layer `layer` (file order) to cover the outputs `y`: a ReLU
    /// layer's activations after the ReLU, an output layer's `V` or `A_d(.)`. Non-finite
    /// values and layers past [`MAX_LAYERS`] are ignored.
    pub fn observe_layer(&mut self, layer: usize, y: &[f32]) {
        if let Some(m) = self.layer_max.get_mut(layer) {
            for &v in y.iter().filter(|v| v.is_finite()) {
                *m = m.max(v.abs());
            }
        }
    }

    /// Widens every range to cover `other`'s too (to combine calibrations of parts of the
    /// states, e.g. on several threads).
    pub fn merge(&mut self, other: &Calibration) {
        self.input_min = self.input_min.min(other.input_min);
        self.input_max = self.input_max.max(other.input_max);
        for (m, o) in self.layer_max.iter_mut().zip(other.layer_max.iter()) {
            *m = m.max(*o);
        }
        self.states = self.states.saturating_add(other.states);
    }

    /// Sets the input range directly (for a calibrator of its own, e.g. percentiles).
    pub fn set_input_range(&mut self, min: f32, max: f32) {
        self.input_min = min;
        self.input_max = max;
    }

    /// Sets the largest output of layer `layer` directly; ignored past [`MAX_LAYERS`].
    pub fn set_layer_max(&mut self, layer: usize, max: f32) {
        if let Some(m) = self.layer_max.get_mut(layer) {
            *m = max;
        }
    }

    /// The input range `(min, max)` observed.
    pub fn input_range(&self) -> (f32, f32) {
        (self.input_min, self.input_max)
    }

    /// The largest output of layer `layer` observed (0 past [`MAX_LAYERS`]).
    pub fn layer_max(&self, layer: usize) -> f32 {
        self.layer_max.get(layer).copied().unwrap_or(0.0)
    }

    /// States observed by [`observe_input`](Calibration::observe_input).
    pub fn states(&self) -> u64 {
        self.states
    }

    /// The quantization parameters of every tensor of `topology` (the recipe's step 2), with
    /// the heads' hidden activations of width `heads`.
    ///
    /// Errors: a non-finite range ([`QuantError::NotFinite`]); heads that never produced a
    /// non-zero value ([`QuantError::NotPositive`]: there is no scale for all-zero heads).
    pub fn plan(&self, topology: &Topology, heads: ActivationWidth) -> Result<Plan, QuantError> {
        let input = QuantParams::from_min_max(self.input_min, self.input_max)?;
        let mut head_max = 0f32;
        for (shape, &m) in topology.shapes().zip(self.layer_max.iter()) {
            if shape.kind == LayerKind::Output {
                if !m.is_finite() {
                    return Err(QuantError::NotFinite);
                }
                head_max = head_max.max(m);
            }
        }
        let q_scale = head_max / (1u32 << Q_RESOLUTION_BITS) as f32;
        if !quant::is_valid_scale(q_scale) {
            return Err(QuantError::NotPositive);
        }
        let q = QuantParams {
            scale: q_scale,
            zero_point: 0,
        };
        let mut plan = Plan {
            input,
            q,
            head_activations: heads,
            layers: [LayerQuant::EMPTY; MAX_LAYERS],
            count: 0,
        };
        let trunk = topology.trunk().len();
        let mut trunk_scale = [input.scale; MAX_TRUNK_LAYERS + 1];
        let mut head_hidden_scale = input.scale;
        let mut count = 0usize;
        for (i, ((shape, &m), slot)) in topology
            .shapes()
            .zip(self.layer_max.iter())
            .zip(plan.layers.iter_mut())
            .enumerate()
        {
            let input_scale = if i < trunk {
                trunk_scale
                    .get(i)
                    .copied()
                    .ok_or(QuantError::LengthMismatch)?
            } else if shape.kind == LayerKind::Hidden {
                // Every head's hidden layer reads the trunk's output.
                trunk_scale
                    .get(trunk)
                    .copied()
                    .ok_or(QuantError::LengthMismatch)?
            } else {
                head_hidden_scale
            };
            let output = match shape.kind {
                LayerKind::Hidden if i >= trunk && heads == ActivationWidth::I16 => {
                    QuantParams::from_max_i16(m)?
                }
                LayerKind::Hidden => QuantParams::from_min_max(0.0, m)?,
                LayerKind::Output => q,
            };
            if i < trunk {
                if let Some(s) = trunk_scale.get_mut(i + 1) {
                    *s = output.scale;
                }
            } else if shape.kind == LayerKind::Hidden {
                head_hidden_scale = output.scale;
            }
            *slot = LayerQuant {
                rows: shape.rows,
                cols: shape.cols,
                hidden: shape.kind == LayerKind::Hidden,
                input_scale,
                output,
            };
            count += 1;
        }
        if count != topology.layer_count() {
            return Err(QuantError::LengthMismatch);
        }
        plan.count = count;
        Ok(plan)
    }
}

/// The quantization of one layer: its shape, the scale of its input and the parameters of
/// its output.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LayerQuant {
    /// Output channels.
    pub rows: usize,
    /// Inputs.
    pub cols: usize,
    /// `true` for a hidden (ReLU, `i8` or `i16` output) layer, `false` for a head's output
    /// layer.
    pub hidden: bool,
    /// Scale of the layer's input (the network input's, or the ReLU layer it reads).
    pub input_scale: f32,
    /// Its output: a ReLU layer's `i8` (or 16x8 heads' `i16`) parameters, or
    /// `{ q_scale, 0 }` for a head.
    pub output: QuantParams,
}

impl LayerQuant {
    const EMPTY: LayerQuant = LayerQuant {
        rows: 0,
        cols: 0,
        hidden: false,
        input_scale: 1.0,
        output: QuantParams {
            scale: 1.0,
            zero_point: 0,
        },
    };
}

/// The quantization parameters of a whole network, from [`Calibration::plan`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plan {
    input: QuantParams,
    q: QuantParams,
    head_activations: ActivationWidth,
    layers: [LayerQuant; MAX_LAYERS],
    count: usize,
}

impl Plan {
    /// Quantization of the `f32` input vector.
    pub fn input(&self) -> QuantParams {
        self.input
    }

    /// The heads' shared output parameters `{ q_scale, 0 }`.
    pub fn q(&self) -> QuantParams {
        self.q
    }

    /// The width of the heads' hidden activations.
    pub fn head_activations(&self) -> ActivationWidth {
        self.head_activations
    }

    /// Every layer, in file order.
    pub fn layers(&self) -> &[LayerQuant] {
        self.layers.get(..self.count).unwrap_or(&[])
    }
}

/// Where [`quantize_layer`] writes one layer: `rows * cols` weights, and `rows` of every
/// per-channel quantity. `weight_scales` receives the per-channel weight scales `s_w[c]`
/// (not stored in the file; useful for reports and simulations).
#[derive(Debug)]
pub struct LayerBuffers<'a> {
    /// `rows * cols` int8 weights, row-major `[out][in]`.
    pub weights: &'a mut [i8],
    /// `rows` biases at scale `s_in s_w[c]`.
    pub bias: &'a mut [i32],
    /// `rows` Q31 multipliers.
    pub multiplier: &'a mut [i32],
    /// `rows` shifts.
    pub shift: &'a mut [i8],
    /// `rows` weight scales.
    pub weight_scales: &'a mut [f32],
}

/// Quantizes one float layer `y = W x + b` (`weights` row-major `[rows][cols]`, `bias` of
/// `rows`) as `lq` says (the recipe's step 3): the weights are rounded to nearest
/// ([`quant::quantize_weights_per_channel`]), then [`finish_layer`].
///
/// Errors: shapes that disagree with `lq` ([`QuantError::LengthMismatch`]), non-finite
/// parameters, a bias beyond `i32`, or a requantization factor of `2^30` or more.
pub fn quantize_layer(
    lq: &LayerQuant,
    weights: &[f32],
    bias: &[f32],
    out: LayerBuffers<'_>,
) -> Result<(), QuantError> {
    quant::quantize_weights_per_channel(weights, lq.rows, lq.cols, out.weights, out.weight_scales)?;
    finish_layer(lq, bias, out)
}

/// The rest of a layer once its int8 weights and their per-channel scales are in `out`
/// (from [`quantize_layer`], or from a rounding of the host's own that keeps the scales of
/// [`quant::weight_scale`]): the `i32` biases at `s_in s_w[c]` and the Q31 multipliers of
/// `s_in s_w[c] / s_out`.
pub fn finish_layer(
    lq: &LayerQuant,
    bias: &[f32],
    out: LayerBuffers<'_>,
) -> Result<(), QuantError> {
    let n = lq
        .rows
        .checked_mul(lq.cols)
        .ok_or(QuantError::LengthMismatch)?;
    if bias.len() != lq.rows || out.weights.len() != n || out.weight_scales.len() != lq.rows {
        return Err(QuantError::LengthMismatch);
    }
    quant::quantize_bias(bias, lq.input_scale, out.weight_scales, out.bias)?;
    quant::requantize_multipliers(
        lq.input_scale,
        out.weight_scales,
        lq.output.scale,
        out.multiplier,
        out.shift,
    )
}

/// The float layer `y = W x + b` on `x`, then ReLU if `relu` (`weights` row-major
/// `[rows][cols]`, `bias` of `rows`): the float reference the recipe calibrates on, each
/// output summed in `f32` in input order, then the bias added. One output per row of `cols`
/// weights (`cols` 0 is taken as 1); a row longer than `x` stops at the end of `x`.
pub fn dense_f32<'a>(
    weights: &'a [f32],
    bias: &'a [f32],
    cols: usize,
    x: &'a [f32],
    relu: bool,
) -> impl Iterator<Item = f32> + 'a {
    weights
        .chunks_exact(cols.max(1))
        .zip(bias)
        .map(move |(row, &b)| {
            let y = row.iter().zip(x).map(|(w, x)| w * x).sum::<f32>() + b;
            if relu {
                y.max(0.0)
            } else {
                y
            }
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dense_f32_is_w_x_plus_b_then_relu() {
        // W = [[1, 2], [-3, 0.5]], b = [0.5, -1], x = [2, -1]:
        // y = [2 - 2 + 0.5, -6 - 0.5 - 1] = [0.5, -7.5].
        let (w, b, x) = ([1.0, 2.0, -3.0, 0.5], [0.5, -1.0], [2.0, -1.0]);
        let y: heapless::Vec<f32, 2> = dense_f32(&w, &b, 2, &x, false).collect();
        assert_eq!(y.as_slice(), &[0.5, -7.5]);
        let y: heapless::Vec<f32, 2> = dense_f32(&w, &b, 2, &x, true).collect();
        assert_eq!(y.as_slice(), &[0.5, 0.0]);
    }

    #[test]
    fn plan_chains_scales_through_the_network() {
        // 2 inputs -> trunk 4 -> value (3, 1) and two branches (3 -> 2, 3 -> 3).
        let t = Topology::new(2, &[4], 3, 3, &[2, 3]).unwrap();
        let mut c = Calibration::new();
        c.observe_input(&[0.0, 1.0]);
        c.observe_input(&[0.5, f32::NAN]);
        assert_eq!(c.states(), 2);
        c.observe_layer(0, &[2.55, 0.0]); // trunk: scale 0.01
        c.observe_layer(1, &[5.1]); // value hidden: 0.02
        c.observe_layer(2, &[-4.0]); // V
        c.observe_layer(3, &[0.255]); // branch 0 hidden: 0.001
        c.observe_layer(4, &[1.0, -8.0]); // A_0: the head max is 8
        c.observe_layer(5, &[1.0]); // branch 1 hidden: 1/255
        c.observe_layer(6, &[0.5]);
        c.observe_layer(99, &[1e9]); // ignored
        let p = c.plan(&t, ActivationWidth::I8).unwrap();
        assert_eq!(p.input().zero_point, -128);
        assert_eq!(p.input().scale, 1.0 / 255.0);
        assert_eq!(p.q().scale, 8.0 / 1_048_576.0);
        let l = p.layers();
        assert_eq!(l.len(), 7);
        let s: [(usize, usize, bool); 7] =
            core::array::from_fn(|i| (l[i].rows, l[i].cols, l[i].hidden));
        assert_eq!(
            s,
            [
                (4, 2, true),
                (3, 4, true),
                (1, 3, false),
                (3, 4, true),
                (2, 3, false),
                (3, 4, true),
                (3, 3, false)
            ]
        );
        let trunk_scale = l[0].output.scale;
        assert_eq!(l[0].input_scale, p.input().scale);
        assert_eq!(
            (l[1].input_scale, l[3].input_scale, l[5].input_scale),
            (trunk_scale, trunk_scale, trunk_scale)
        );
        assert_eq!(l[2].input_scale, l[1].output.scale);
        assert_eq!(l[4].input_scale, l[3].output.scale);
        assert_eq!(l[6].input_scale, l[5].output.scale);
        for k in [2, 4, 6] {
            assert_eq!(l[k].output, p.q());
        }
        assert_eq!(l[3].output.zero_point, -128);
        assert_eq!(p.head_activations(), ActivationWidth::I8);

        // 16x8 heads: the heads' hidden layers get i16 codes over [0, max], zero point 0,
        // and their output layers read that scale; the trunk keeps its int8 parameters.
        let p16 = c.plan(&t, ActivationWidth::I16).unwrap();
        let h = p16.layers();
        assert_eq!(p16.head_activations(), ActivationWidth::I16);
        assert_eq!(h[0].output, l[0].output);
        assert_eq!(
            h[1].output,
            QuantParams {
                scale: 5.1 / 32767.0,
                zero_point: 0
            }
        );
        assert_eq!(h[3].output.scale, 0.255 / 32767.0);
        assert_eq!(h[5].output.scale, 1.0 / 32767.0);
        assert_eq!(h[2].input_scale, h[1].output.scale);
        assert_eq!(h[6].input_scale, h[5].output.scale);
        assert_eq!(h[1].input_scale, trunk_scale);
        assert_eq!(p16.q(), p.q());
    }

    #[test]
    fn plan_refuses_silent_heads() {
        let t = Topology::new(2, &[], 1, 1, &[2]).unwrap();
        let c = Calibration::new();
        assert_eq!(
            c.plan(&t, ActivationWidth::I8),
            Err(QuantError::NotPositive)
        );
        let mut c = Calibration::new();
        c.set_layer_max(1, f32::INFINITY);
        assert_eq!(c.plan(&t, ActivationWidth::I8), Err(QuantError::NotFinite));
        c.set_layer_max(1, 1.0);
        c.set_input_range(f32::NAN, 1.0);
        assert_eq!(c.plan(&t, ActivationWidth::I8), Err(QuantError::NotFinite));
    }

    #[test]
    fn a_layer_by_hand() {
        let lq = LayerQuant {
            rows: 2,
            cols: 2,
            hidden: true,
            input_scale: 0.5,
            output: QuantParams {
                scale: 0.25,
                zero_point: -128,
            },
        };
        let (mut w, mut b, mut m, mut s, mut sw) =
            ([0i8; 4], [0i32; 2], [0i32; 2], [0i8; 2], [0f32; 2]);
        quantize_layer(
            &lq,
            &[0.9921875, -0.49609375, 0.0, 0.0],
            &[0.25, 1.0],
            LayerBuffers {
                weights: &mut w,
                bias: &mut b,
                multiplier: &mut m,
                shift: &mut s,
                weight_scales: &mut sw,
            },
        )
        .unwrap();
        assert_eq!(sw, [0.0078125, 1.0]);
        assert_eq!(w, [127, -64, 0, 0]);
        // 0.25 / (0.5 / 128) = 64; 1.0 / 0.5 = 2.
        assert_eq!(b, [64, 2]);
        // 0.5 / 128 / 0.25 = 1/64 = 0.5 * 2^-5; 0.5 / 0.25 = 2 = 0.5 * 2^2.
        assert_eq!((m, s), ([1 << 30, 1 << 30], [-5, 2]));
        let bad = quantize_layer(
            &lq,
            &[0.0; 4],
            &[0.0; 3],
            LayerBuffers {
                weights: &mut w,
                bias: &mut b,
                multiplier: &mut m,
                shift: &mut s,
                weight_scales: &mut sw,
            },
        );
        assert_eq!(bad, Err(QuantError::LengthMismatch));
    }
}
