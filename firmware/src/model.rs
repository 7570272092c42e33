//! The int8 branching dueling Q-network on fixed buffers: capacities, the [`Model`], its
//! [`Scratch`] activations and the [`Decision`] a forward pass returns.
//!
//! # Capacities
//!
//! The largest network the firmware accepts is fixed at compile time, smoltcp style. A file
//! whose topology exceeds any of these is rejected with
//! [`FormatError::TooLarge`]:
//!
//! | constant | value | bounds |
//! |---|---|---|
//! | [`MAX_INPUTS`] | 128 | length of the state vector |
//! | [`MAX_WIDTH`] | 512 | width of a trunk layer |
//! | [`MAX_TRUNK_LAYERS`] | 3 | trunk depth (0 to 3) |
//! | [`MAX_HIDDEN`] | 128 | hidden width of the value head and of each branch |
//! | [`MAX_BRANCHES`] | 8 | action dimensions |
//! | [`MAX_SUB_ACTIONS`] | 16 | sub-actions of one branch |
//! | [`MAX_WEIGHTS`] | 524 288 | int8 weights of the whole network (512 KiB) |
//! | [`MAX_CHANNELS`] | 2 817 | output channels of the whole network (derived) |
//!
//! Weights live in one pool of [`MAX_WEIGHTS`] bytes, laid out layer after layer with every
//! row padded to whole 16-byte [`Block`]s ([`crate::kernel`]; the per-dimension limits alone
//! would allow 1.2 M weights, the pool bounds the total), and the per-channel bias,
//! multiplier and shift in pools of [`MAX_CHANNELS`]. A [`Model`] is [`MODEL_BYTES`] =
//! 550 816 bytes (538 KiB): keep it in a `static` (`Model::new` is `const`; its scales are
//! 1.0, so the static goes to `.data`) or a `Box`, never on the stack. The reference network (inputs 64, trunk 512-256,
//! heads of 128, branches 9-9-7-7-7-7-6) uses 432 768 bytes of the weight pool and 1 845
//! channels; [`Scratch`] is 1 408 bytes and a [`Decision`] 656.
//!
//! An x86-64 build with AVX-VNNI enabled ([`VNNI_KERNEL`]) also keeps the weights in the
//! tiled layout of its kernel (`crate::simd`): [`TILED_BYTES`] = 647 648 more bytes in the
//! `Model`, 1 198 464 in all. An aarch64 build keeps them in the panels of its NEON kernel
//! (`crate::neon`) and the requantization parameters in aligned quads: 603 680 more bytes,
//! 1 154 496 in all.
//!
//! # The forward pass
//!
//! Integer only after the input quantization: every layer is `i8 x i8` products summed in
//! `i32` with an `i32` bias (the input zero point folded into it at load time), requantized
//! per output channel by a Q31 multiplier and shift ([`crate::quant`]). Hidden layers clamp
//! to `[z_out, 127]`, which is the ReLU. In a file with 16x8 heads
//! ([`ActivationWidth::I16`]), the heads' hidden layers clamp to `[0, 32767]` into `i16`
//! buffers instead, and the heads' output layers multiply those `i16` by their `i8` weights
//! into `i32` ([`kernel::fully_connected_i32`] on [`Block16`]s). The value head and every branch end on `i32` values
//! on the one Q scale of the file, so eq. 13 of the paper is integer arithmetic:
//!
//! `Q_d(a) = V + A_d(a) - round(sum_a' A_d(a') / n_d)` (the mean rounded half away from
//! zero, computed in `i64`, the result saturated to `i32`).
//!
//! The decision of branch `d` is the argmax of `Q_d`, lowest index on ties. It is taken on
//! `A_d`, which has the same argmax as the exact (unrounded) `Q_d`: `V` and the mean are
//! constant within a branch, so neither their rounding nor a saturation can change it.

use core::fmt;

use robocluster_shared::action::{Action, ActionOutOfRange, DIMS};

use crate::format::{self, FormatError, LayerPlan, Topology};
use crate::kernel::{
    self, blocks_for, lanes_mut, ActivationBlock, Block, Block16, LayerTensors, LANES,
};
#[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
use crate::neon;
use crate::quant::{ActivationWidth, QuantParams};
#[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
use crate::simd::{self, BlockParams, Tile, MAX_OUT_BLOCKS, MAX_TILES};

pub use crate::config::{
    MAX_BRANCHES, MAX_CHANNELS, MAX_HIDDEN, MAX_INPUTS, MAX_LAYERS, MAX_SUB_ACTIONS,
    MAX_TRUNK_LAYERS, MAX_WEIGHTS, MAX_WIDTH,
};

/// Bytes of a [`Model`] (weights, channel pools, layer table).
pub const MODEL_BYTES: usize = core::mem::size_of::<Model>();
/// Bytes the VNNI kernel's tiled weights add to a [`Model`] (included in [`MODEL_BYTES`]):
/// 0 unless the build enables AVX-VNNI on x86-64 ([`VNNI_KERNEL`]).
#[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
pub const TILED_BYTES: usize = core::mem::size_of::<Tiled>();
/// Bytes the build kernel's load-time layout adds to a [`Model`] (included in
/// [`MODEL_BYTES`]): on aarch64, the NEON kernel's copy of the weights in panels (each
/// layer's rows padded to a multiple of four) and its aligned requantization parameters (16
/// bytes per channel, each layer from a new quad of channels).
#[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
pub const TILED_BYTES: usize = core::mem::size_of::<neon::Layout>();
/// Bytes the VNNI kernel's tiled weights add to a [`Model`] (included in [`MODEL_BYTES`]):
/// 0 unless the build enables AVX-VNNI on x86-64 ([`VNNI_KERNEL`]).
#[cfg(not(any(
    all(target_arch = "x86_64", target_feature = "avxvnni"),
    all(target_arch = "aarch64", target_feature = "neon")
)))]
pub const TILED_BYTES: usize = 0;
/// `true` if this build's forward pass runs the x86-64 VNNI kernel (`crate::simd`, when
/// AVX-VNNI is enabled at compile time), `false` for the portable kernel.
pub const VNNI_KERNEL: bool = cfg!(all(target_arch = "x86_64", target_feature = "avxvnni"));
/// Bytes of a [`Scratch`].
pub const SCRATCH_BYTES: usize = core::mem::size_of::<Scratch>();

// The input is quantized into a trunk activation buffer.
const _: () = assert!(MAX_INPUTS <= MAX_WIDTH);
// Buffers and the pool are whole blocks.
const _: () = assert!(MAX_WIDTH % LANES == 0 && MAX_HIDDEN % LANES == 0);
const _: () = assert!(MAX_WEIGHTS % LANES == 0);
// The shared crate's action grid fits the capacities.
const _: () = assert!(DIMS <= MAX_BRANCHES);

/// Why a forward pass did not run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ForwardError {
    /// No network has been loaded (or the last load failed after validation).
    NotLoaded,
    /// The input vector's length is not the topology's `inputs`.
    InputLength {
        /// What the network expects.
        expected: usize,
        /// What was given.
        got: usize,
    },
    /// An input is NaN or infinite.
    NonFiniteInput {
        /// Index of the first such input.
        index: usize,
    },
    /// The model's internal tables are inconsistent. Cannot happen for a model filled by
    /// [`Model::load_into`]; reported instead of panicking.
    Corrupt,
}

impl fmt::Display for ForwardError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ForwardError::NotLoaded => f.write_str("no network loaded"),
            ForwardError::InputLength { expected, got } => {
                write!(f, "input has {got} values, the network expects {expected}")
            }
            ForwardError::NonFiniteInput { index } => write!(f, "input {index} is not finite"),
            ForwardError::Corrupt => f.write_str("model tables are inconsistent"),
        }
    }
}

impl core::error::Error for ForwardError {}

impl From<kernel::ShapeError> for ForwardError {
    fn from(_: kernel::ShapeError) -> Self {
        ForwardError::Corrupt
    }
}

/// The activation buffers of a forward pass ([`SCRATCH_BYTES`] = 1 408 bytes): two trunk
/// buffers used in turn, as 16-byte [`Block`]s, and one for a head's hidden layer in each
/// activation width (`i8` [`Block`]s, `i16` [`Block16`]s). Reuse one across calls; it holds
/// no state between them.
#[derive(Clone)]
pub struct Scratch {
    a: [Block; MAX_WIDTH / LANES],
    b: [Block; MAX_WIDTH / LANES],
    hidden: [Block; MAX_HIDDEN / LANES],
    hidden16: [Block16; MAX_HIDDEN / LANES],
}

impl Scratch {
    /// Zeroed buffers.
    pub const fn new() -> Self {
        Scratch {
            a: [Block::ZERO; MAX_WIDTH / LANES],
            b: [Block::ZERO; MAX_WIDTH / LANES],
            hidden: [Block::ZERO; MAX_HIDDEN / LANES],
            hidden16: [Block16::ZERO; MAX_HIDDEN / LANES],
        }
    }
}

impl Default for Scratch {
    fn default() -> Self {
        Self::new()
    }
}

impl fmt::Debug for Scratch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Scratch")
    }
}

/// The result of a forward pass: the argmax of every branch and the integer Q-values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decision {
    branches: usize,
    sub_actions: [usize; MAX_BRANCHES],
    argmax: [usize; MAX_BRANCHES],
    q: [[i32; MAX_SUB_ACTIONS]; MAX_BRANCHES],
    value: i32,
    q_scale: f32,
}

impl Decision {
    const EMPTY: Decision = Decision {
        branches: 0,
        sub_actions: [0; MAX_BRANCHES],
        argmax: [0; MAX_BRANCHES],
        q: [[0; MAX_SUB_ACTIONS]; MAX_BRANCHES],
        value: 0,
        q_scale: 0.0,
    };

    /// Number of branches.
    pub fn branches(&self) -> usize {
        self.branches
    }

    /// The chosen sub-action of each branch (`argmax_a Q_d(a)`, lowest index on ties).
    pub fn indices(&self) -> &[usize] {
        self.argmax.get(..self.branches).unwrap_or(&[])
    }

    /// The chosen sub-actions as the auction's seven dimensions, if the network has
    /// exactly [`DIMS`] branches.
    pub fn action_indices(&self) -> Option<[usize; DIMS]> {
        self.indices().try_into().ok()
    }

    /// The chosen sub-actions as an auction [`Action`]; an error if the network's branches
    /// are not the action grid.
    pub fn action(&self) -> Result<Action, ActionOutOfRange> {
        Action::from_indices(self.indices())
    }

    /// Integer Q-values `Q_d(a)` of branch `d` on the Q scale, or `None` past the last
    /// branch.
    pub fn q_values(&self, d: usize) -> Option<&[i32]> {
        let n = *self.sub_actions.get(..self.branches)?.get(d)?;
        self.q.get(d)?.get(..n)
    }

    /// The integer state value `V` on the Q scale.
    pub fn value(&self) -> i32 {
        self.value
    }

    /// The real value of one unit of the integer Q-values.
    pub fn q_scale(&self) -> f32 {
        self.q_scale
    }

    /// The dequantized Q-values of branch `d`: `q_scale * Q_d(a)` (empty past the last
    /// branch).
    pub fn q_values_f32(&self, d: usize) -> impl Iterator<Item = f32> + '_ {
        let s = self.q_scale;
        self.q_values(d)
            .unwrap_or(&[])
            .iter()
            .map(move |&q| q as f32 * s)
    }

    /// The dequantized state value `q_scale * V`.
    pub fn value_f32(&self) -> f32 {
        self.value as f32 * self.q_scale
    }
}

/// `round(sum / n)`, ties away from zero (`n > 0`).
fn div_round_half_away(sum: i64, n: i64) -> i64 {
    if n <= 0 {
        return 0;
    }
    let q = sum / n;
    let r = sum % n;
    if 2 * r.abs() >= n {
        q + sum.signum()
    } else {
        q
    }
}

/// The weights again in the VNNI kernel's tiled layout, built at load time.
#[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
struct Tiled {
    /// Every layer's tiles, layer after layer ([`simd::fill_tiles`]).
    tiles: [Tile; MAX_TILES],
    /// Every layer's requantization blocks, layer after layer ([`simd::fill_params`]).
    params: [BlockParams; MAX_OUT_BLOCKS],
    /// Offsets of each layer's tiles and blocks.
    at: [(usize, usize); MAX_LAYERS],
}

#[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
impl Tiled {
    const fn new() -> Self {
        Tiled {
            tiles: [Tile::ZERO; MAX_TILES],
            params: [BlockParams::ZERO; MAX_OUT_BLOCKS],
            at: [(0, 0); MAX_LAYERS],
        }
    }

    /// Lays out one validated layer `index` from offsets `at` on: its tiles from the
    /// file's weights, its blocks from the portable pools' channels. Returns the offsets
    /// past it.
    fn fill(
        &mut self,
        index: usize,
        at: (usize, usize),
        p: &LayerPlan,
        weights: &[u8],
        (folded, multiplier, shift): (&[i32], &[i32], &[i8]),
    ) -> Result<(usize, usize), FormatError> {
        let n = simd::tile_count(p.rows, p.cols).ok_or(FormatError::TooLarge)?;
        let end = (
            at.0.checked_add(n).ok_or(FormatError::TooLarge)?,
            at.1.checked_add(simd::out_blocks(p.rows))
                .ok_or(FormatError::TooLarge)?,
        );
        let tiles = self
            .tiles
            .get_mut(at.0..end.0)
            .ok_or(FormatError::TooLarge)?;
        simd::fill_tiles(tiles, p.rows, p.cols, weights).map_err(|_| FormatError::TooLarge)?;
        let params = self
            .params
            .get_mut(at.1..end.1)
            .ok_or(FormatError::TooLarge)?;
        simd::fill_params(
            params,
            (folded, multiplier, shift),
            weights,
            p.cols,
            p.input,
        )
        .map_err(|_| FormatError::TooLarge)?;
        *self.at.get_mut(index).ok_or(FormatError::TooLarge)? = at;
        Ok(end)
    }
}

/// The int8 BDQ network in fixed buffers, loaded from a weight file.
///
/// [`MODEL_BYTES`] large: create it in place, `static MODEL: ... = Model::new()` (it goes to
/// `.bss`) or `Box::new(Model::new())`, then [`load_into`](Model::load_into).
pub struct Model {
    /// Rows padded to whole blocks, layer after layer.
    weights: [Block; MAX_WEIGHTS / LANES],
    bias: [i32; MAX_CHANNELS],
    multiplier: [i32; MAX_CHANNELS],
    shift: [i8; MAX_CHANNELS],
    layers: [LayerPlan; MAX_LAYERS],
    topology: Topology,
    input: QuantParams,
    q_scale: f32,
    head_activations: ActivationWidth,
    /// Per layer: `true` if no weight is -128, so the aarch64 NEON kernel is exact on it
    /// (`crate::neon`).
    narrow: [bool; MAX_LAYERS],
    loaded: bool,
    #[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
    tiled: Tiled,
    /// The NEON kernel's weights and requantization parameters, laid out at load time.
    #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
    neon: neon::Layout,
}

impl Default for Model {
    fn default() -> Self {
        Self::new()
    }
}

impl fmt::Debug for Model {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Model")
            .field("loaded", &self.loaded)
            .field("topology", &self.topology)
            .field("input", &self.input)
            .field("q_scale", &self.q_scale)
            .field("head_activations", &self.head_activations)
            .finish_non_exhaustive()
    }
}

/// One layer's output-channel requantization parameters: bias, multiplier, shift.
#[cfg(any(
    all(target_arch = "x86_64", target_feature = "avxvnni"),
    all(target_arch = "aarch64", target_feature = "neon")
))]
type ChannelParams<'a> = (&'a [i32], &'a [i32], &'a [i8]);

/// The requantization parameters of layer `p`'s output channels (bias, multiplier, shift), as
/// the SIMD kernels' load-time layouts take them.
#[cfg(any(
    all(target_arch = "x86_64", target_feature = "avxvnni"),
    all(target_arch = "aarch64", target_feature = "neon")
))]
fn layer_channels<'a>(
    bias: &'a [i32],
    multiplier: &'a [i32],
    shift: &'a [i8],
    p: &format::LayerPlan,
) -> Result<ChannelParams<'a>, FormatError> {
    let c = p.channel_range().ok_or(FormatError::TooLarge)?;
    Ok((
        bias.get(c.clone()).ok_or(FormatError::TooLarge)?,
        multiplier.get(c.clone()).ok_or(FormatError::TooLarge)?,
        shift.get(c).ok_or(FormatError::TooLarge)?,
    ))
}

impl Model {
    /// An empty model (nothing loaded); `const`, so it can initialise a `static`.
    pub const fn new() -> Self {
        Model {
            weights: [Block::ZERO; MAX_WEIGHTS / LANES],
            bias: [0; MAX_CHANNELS],
            multiplier: [0; MAX_CHANNELS],
            shift: [0; MAX_CHANNELS],
            layers: [LayerPlan::EMPTY; MAX_LAYERS],
            topology: Topology::EMPTY,
            input: QuantParams {
                scale: 1.0,
                zero_point: 0,
            },
            q_scale: 1.0,
            head_activations: ActivationWidth::I8,
            narrow: [false; MAX_LAYERS],
            loaded: false,
            #[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
            tiled: Tiled::new(),
            #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
            neon: neon::Layout::new(),
        }
    }

    /// Loads a weight file into this model's buffers, in place.
    ///
    /// The file is fully validated first ([`crate::format`] lists the checks); if it is
    /// rejected, the model is unchanged (a running model survives a bad update). Nothing is
    /// allocated; the stack holds the decoded table of borrowed tensor slices and the layer
    /// plan (about 18 KiB in all on aarch64, `docs/firmware.md`).
    pub fn load_into(&mut self, bytes: &[u8]) -> Result<(), FormatError> {
        let wire = format::decode(bytes)?;
        let plan = format::validate(&wire)?;
        // Past this point nothing can fail for a validated plan; should it, the model is left
        // unloaded rather than half-loaded.
        self.loaded = false;
        #[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
        let mut tile_at = (0usize, 0usize);
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        let mut neon_at = (0usize, 0usize);
        for (i, (p, l)) in plan.layers.iter().zip(wire.layers()).enumerate() {
            if let Some(n) = self.narrow.get_mut(i) {
                *n = !l.weights.contains(&i8::MIN.to_le_bytes()[0]);
            }
            let dst = p
                .weight_range()
                .and_then(|r| self.weights.get_mut(r))
                .ok_or(FormatError::TooLarge)?;
            for (row, src) in dst
                .chunks_exact_mut(p.row_blocks.max(1))
                .zip(l.weights.chunks_exact(p.cols.max(1)))
            {
                row.fill(Block::ZERO);
                for (d, &s) in lanes_mut(row).zip(src) {
                    *d = i8::from_le_bytes([s]);
                }
            }
            let at = p.channel_range().ok_or(FormatError::TooLarge)?;
            let bias = self.bias.get_mut(at.clone()).ok_or(FormatError::TooLarge)?;
            let mult = self
                .multiplier
                .get_mut(at.clone())
                .ok_or(FormatError::TooLarge)?;
            let shift = self.shift.get_mut(at).ok_or(FormatError::TooLarge)?;
            for ((((b, m), s), (wb, wm, ws)), row) in bias
                .iter_mut()
                .zip(mult.iter_mut())
                .zip(shift.iter_mut())
                .zip(format::wire_channels(l))
                .zip(l.weights.chunks_exact(p.cols.max(1)))
            {
                *b =
                    format::fold_bias(wb, p.in_zero_point, row).ok_or(FormatError::BiasOverflow)?;
                *m = wm;
                *s = ws;
            }
            #[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
            {
                let channels = layer_channels(&self.bias, &self.multiplier, &self.shift, p)?;
                tile_at = self.tiled.fill(i, tile_at, p, l.weights, channels)?;
            }
            #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
            {
                let channels = layer_channels(&self.bias, &self.multiplier, &self.shift, p)?;
                let rows = p
                    .weight_range()
                    .and_then(|r| self.weights.get(r))
                    .ok_or(FormatError::TooLarge)?;
                neon_at = self
                    .neon
                    .fill(i, neon_at, (rows, p.row_blocks), channels)
                    .ok_or(FormatError::TooLarge)?;
            }
        }
        self.layers = plan.layers;
        self.topology = plan.topology;
        self.input = plan.input;
        self.q_scale = plan.q_scale;
        self.head_activations = plan.head_activations;
        self.loaded = true;
        Ok(())
    }

    /// Forgets the loaded network.
    pub fn unload(&mut self) {
        self.loaded = false;
        self.topology = Topology::EMPTY;
    }

    /// `true` once a file has been loaded.
    pub fn is_loaded(&self) -> bool {
        self.loaded
    }

    /// The loaded network's topology ([`Topology::EMPTY`] if none).
    pub fn topology(&self) -> &Topology {
        &self.topology
    }

    /// The quantization of the `f32` input vector.
    pub fn input_params(&self) -> QuantParams {
        self.input
    }

    /// The real value of one unit of the integer Q-values.
    pub fn q_scale(&self) -> f32 {
        self.q_scale
    }

    /// The width of the heads' hidden activations: `i8`, or `i16` for a 16x8 file.
    pub fn head_activations(&self) -> ActivationWidth {
        self.head_activations
    }

    /// Quantizes `state` with the file's input scale and zero point, then runs
    /// [`forward_quantized`](Model::forward_quantized).
    ///
    /// Each input is `clamp(round(x / scale) + zero_point, -128, 127)`, one IEEE division and
    /// a hand-written round half away from zero: the same bits on every target.
    pub fn forward(&self, state: &[f32], scratch: &mut Scratch) -> Result<Decision, ForwardError> {
        let n = self.check_input(state.len())?;
        let buf = scratch
            .a
            .get_mut(..blocks_for(n))
            .ok_or(ForwardError::Corrupt)?;
        for (i, (q, &x)) in lanes_mut(buf).zip(state).enumerate() {
            if !x.is_finite() {
                return Err(ForwardError::NonFiniteInput { index: i });
            }
            *q = self.input.quantize(x);
        }
        self.run(scratch, false)
    }

    /// Runs the network on an already quantized input (`inputs` values on the input scale).
    pub fn forward_quantized(
        &self,
        input: &[i8],
        scratch: &mut Scratch,
    ) -> Result<Decision, ForwardError> {
        self.forward_quantized_with(input, scratch, false)
    }

    /// [`forward_quantized`](Model::forward_quantized) with the portable kernel whatever the
    /// build's target features: the reference the VNNI kernel is tested against (the two
    /// give the same bits).
    pub fn forward_quantized_portable(
        &self,
        input: &[i8],
        scratch: &mut Scratch,
    ) -> Result<Decision, ForwardError> {
        self.forward_quantized_with(input, scratch, true)
    }

    /// Copies the quantized input into the scratch and runs the network (`portable`: the
    /// portable kernel whatever the build).
    fn forward_quantized_with(
        &self,
        input: &[i8],
        scratch: &mut Scratch,
        portable: bool,
    ) -> Result<Decision, ForwardError> {
        let n = self.check_input(input.len())?;
        let buf = scratch
            .a
            .get_mut(..blocks_for(n))
            .ok_or(ForwardError::Corrupt)?;
        for (q, &x) in lanes_mut(buf).zip(input) {
            *q = x;
        }
        self.run(scratch, portable)
    }

    fn check_input(&self, got: usize) -> Result<usize, ForwardError> {
        if !self.loaded {
            return Err(ForwardError::NotLoaded);
        }
        let expected = self.topology.inputs();
        if got != expected {
            return Err(ForwardError::InputLength { expected, got });
        }
        Ok(expected)
    }

    fn tensors(&self, i: usize) -> Result<(LayerTensors<'_>, &LayerPlan), ForwardError> {
        let p = self.layers.get(i).ok_or(ForwardError::Corrupt)?;
        let w = p.weight_range().ok_or(ForwardError::Corrupt)?;
        let c = p.channel_range().ok_or(ForwardError::Corrupt)?;
        let t = LayerTensors {
            weights: self.weights.get(w).ok_or(ForwardError::Corrupt)?,
            bias: self.bias.get(c.clone()).ok_or(ForwardError::Corrupt)?,
            multiplier: self
                .multiplier
                .get(c.clone())
                .ok_or(ForwardError::Corrupt)?,
            shift: self.shift.get(c).ok_or(ForwardError::Corrupt)?,
            row_blocks: p.row_blocks,
        };
        Ok((t, p))
    }

    /// `true` if layer `i` has no weight of -128 (the NEON kernel is exact on it).
    #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
    fn is_narrow(&self, i: usize) -> bool {
        self.narrow.get(i).copied().unwrap_or(false)
    }

    /// Layer `i` in the NEON kernel's layout.
    #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
    fn neon_layer(&self, i: usize) -> Result<neon::PanelLayer<'_>, ForwardError> {
        self.neon.layer(i).ok_or(ForwardError::Corrupt)
    }

    /// The VNNI kernel's view of layer `i`.
    #[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
    fn tile_tensors(&self, i: usize) -> Result<simd::TileLayer<'_>, ForwardError> {
        let p = self.layers.get(i).ok_or(ForwardError::Corrupt)?;
        let (t, b) = *self.tiled.at.get(i).ok_or(ForwardError::Corrupt)?;
        let n = simd::tile_count(p.rows, p.cols).ok_or(ForwardError::Corrupt)?;
        let t_end = t.checked_add(n).ok_or(ForwardError::Corrupt)?;
        let b_end = b
            .checked_add(simd::out_blocks(p.rows))
            .ok_or(ForwardError::Corrupt)?;
        Ok(simd::TileLayer {
            tiles: self
                .tiled
                .tiles
                .get(t..t_end)
                .ok_or(ForwardError::Corrupt)?,
            params: self
                .tiled
                .params
                .get(b..b_end)
                .ok_or(ForwardError::Corrupt)?,
            rows: p.rows,
            quads: simd::quads(p.cols),
        })
    }

    /// A hidden layer (`i`, tensors `t`, plan `p`) into `i8` or `i16` blocks with the
    /// build's kernel, or the portable one if `portable`.
    fn hidden<B: ActivationBlock>(
        &self,
        i: usize,
        (t, p): (&LayerTensors<'_>, &LayerPlan),
        portable: bool,
        input: &[Block],
        out: &mut [B],
    ) -> Result<(), ForwardError> {
        #[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
        if !portable {
            let s = self.tile_tensors(i)?;
            return Ok(simd::fully_connected_relu(
                &s,
                input,
                p.out_zero_point,
                out,
            )?);
        }
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        if !portable && self.is_narrow(i) {
            let l = self.neon_layer(i)?;
            return Ok(neon::relu_layer(&l, input, p.out_zero_point, out)?);
        }
        let _ = (i, portable);
        Ok(kernel::fully_connected_relu(
            t,
            input,
            p.out_zero_point,
            out,
        )?)
    }

    /// An output layer (`i`, tensors `t`) with the build's kernel, or the portable one if
    /// `portable`.
    fn output(
        &self,
        i: usize,
        t: &LayerTensors<'_>,
        portable: bool,
        input: &[Block],
        out: &mut [i32],
    ) -> Result<(), ForwardError> {
        #[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
        if !portable {
            let s = self.tile_tensors(i)?;
            return Ok(simd::fully_connected_i32(&s, input, out)?);
        }
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        if !portable && self.is_narrow(i) {
            let l = self.neon_layer(i)?;
            return Ok(neon::i32_layer(&l, input, out)?);
        }
        let _ = (i, portable);
        Ok(kernel::fully_connected_i32(t, input, out)?)
    }

    /// Head `h` (0: the value, `1 + d`: branch `d`) on the trunk's `features`: its hidden
    /// layer into the scratch buffer of the file's head width, then its output layer into
    /// `out` (`i32` on the Q scale).
    fn head(
        &self,
        h: usize,
        features: &[Block],
        (hidden, hidden16): (&mut [Block], &mut [Block16]),
        portable: bool,
        out: &mut [i32],
    ) -> Result<(), ForwardError> {
        let i = self.topology.trunk().len() + 2 * h;
        let (t, p) = self.tensors(i)?;
        let (t_out, _) = self.tensors(i + 1)?;
        let n = blocks_for(p.rows);
        match self.head_activations {
            ActivationWidth::I8 => {
                let hb = hidden.get_mut(..n).ok_or(ForwardError::Corrupt)?;
                self.hidden(i, (&t, p), portable, features, hb)?;
                self.output(i + 1, &t_out, portable, hb, out)
            }
            ActivationWidth::I16 => {
                let hb = hidden16.get_mut(..n).ok_or(ForwardError::Corrupt)?;
                self.hidden(i, (&t, p), portable, features, hb)?;
                #[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
                if !portable {
                    let s = self.tile_tensors(i + 1)?;
                    return Ok(simd::fully_connected_i32_from_i16(&s, hb, out)?);
                }
                Ok(kernel::fully_connected_i32(&t_out, hb, out)?)
            }
        }
    }

    /// The network on the quantized input in `scratch.a`.
    fn run(&self, scratch: &mut Scratch, portable: bool) -> Result<Decision, ForwardError> {
        let Scratch {
            a,
            b,
            hidden,
            hidden16,
        } = scratch;
        let mut cur: &mut [Block; MAX_WIDTH / LANES] = a;
        let mut next: &mut [Block; MAX_WIDTH / LANES] = b;
        let mut width = self.topology.inputs();
        let trunk = self.topology.trunk().len();
        for i in 0..trunk {
            let (t, p) = self.tensors(i)?;
            let input = cur.get(..blocks_for(width)).ok_or(ForwardError::Corrupt)?;
            let out = next
                .get_mut(..blocks_for(p.rows))
                .ok_or(ForwardError::Corrupt)?;
            self.hidden(i, (&t, p), portable, input, out)?;
            core::mem::swap(&mut cur, &mut next);
            width = p.rows;
        }
        let features = cur.get(..blocks_for(width)).ok_or(ForwardError::Corrupt)?;

        let mut d = Decision::EMPTY;
        d.q_scale = self.q_scale;
        d.branches = self.topology.branches();

        // Value stream.
        let mut v = [0i32; 1];
        self.head(
            0,
            features,
            (&mut hidden[..], &mut hidden16[..]),
            portable,
            &mut v,
        )?;
        let [v] = v;
        d.value = v;
        let value = i64::from(d.value);

        // Advantage branches and eq. 13.
        for (k, (((q, argmax), subs), &n)) in
            d.q.iter_mut()
                .zip(d.argmax.iter_mut())
                .zip(d.sub_actions.iter_mut())
                .zip(self.topology.sub_actions())
                .enumerate()
        {
            let adv = q.get_mut(..n).ok_or(ForwardError::Corrupt)?;
            self.head(
                1 + k,
                features,
                (&mut hidden[..], &mut hidden16[..]),
                portable,
                adv,
            )?;
            // argmax of A_d = argmax of the exact Q_d; lowest index on ties.
            let mut best = 0usize;
            let mut best_a = i32::MIN;
            for (j, &x) in adv.iter().enumerate() {
                if x > best_a {
                    best_a = x;
                    best = j;
                }
            }
            let sum: i64 = adv.iter().map(|&x| i64::from(x)).sum();
            let mean = div_round_half_away(sum, n as i64);
            for x in adv.iter_mut() {
                let qv = value + i64::from(*x) - mean;
                *x = qv.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
            }
            *argmax = best;
            *subs = n;
        }
        Ok(d)
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;

    #[test]
    fn mean_rounds_half_away_from_zero() {
        assert_eq!(div_round_half_away(7, 2), 4);
        assert_eq!(div_round_half_away(-7, 2), -4);
        assert_eq!(div_round_half_away(5, 3), 2);
        assert_eq!(div_round_half_away(-5, 3), -2);
        assert_eq!(div_round_half_away(4, 3), 1);
        assert_eq!(div_round_half_away(-4, 3), -1);
        assert_eq!(div_round_half_away(0, 3), 0);
        assert_eq!(div_round_half_away(9, 0), 0);
    }

    #[test]
    fn sizes_are_what_the_docs_say() {
        assert_eq!(MAX_CHANNELS, 2817);
        assert_eq!(MAX_LAYERS, 21);
        // weights + 9 bytes per channel + the layer table and a few scalars.
        let pools = MAX_WEIGHTS + 9 * MAX_CHANNELS + TILED_BYTES;
        assert!(
            MODEL_BYTES >= pools && MODEL_BYTES < pools + 2048,
            "{MODEL_BYTES}"
        );
        assert_eq!(SCRATCH_BYTES, 2 * MAX_WIDTH + 3 * MAX_HIDDEN);
        // The VNNI build's tiles, requantization blocks and offsets (docs/firmware.md).
        #[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
        assert_eq!(TILED_BYTES, 647_648);
        // The NEON build's panels, (524 288 / 16 + 3 x 32 x 21) x 16 = 556 544, its
        // requantization quads, (ceil(2 817 / 4) + 21) x 64 = 46 464, and the layer table,
        // 21 x 32 = 672.
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        assert_eq!(TILED_BYTES, 603_680);
        assert!(core::mem::size_of::<Decision>() <= 768);
    }

    #[test]
    fn an_empty_model_refuses_to_run() {
        let m = std::boxed::Box::new(Model::new());
        let mut s = Scratch::new();
        assert_eq!(m.forward(&[0.0], &mut s), Err(ForwardError::NotLoaded));
        assert_eq!(
            m.forward_quantized(&[0], &mut s),
            Err(ForwardError::NotLoaded)
        );
        assert!(!m.is_loaded());
        assert_eq!(m.topology(), &Topology::EMPTY);
    }
}
