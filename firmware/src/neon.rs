//! aarch64 only: the `i8 x i8` dot products of the fully connected layers as
//! `SMULL` + `SMLAL2` + `SADALP`, three NEON instructions per 16 multiply-accumulates where
//! the portable kernel's auto-vectorized form takes six (`SMULL`/`SMULL2` +
//! `SADDW`/`SADDW2` x 2). Bit-exact with the portable kernel.
//!
//! For one block of 16 activations `x` and 16 weights `w`: `SMULL` forms the 8 products of
//! the low halves in `i16`, `SMLAL2` adds the 8 products of the high halves to them, in
//! `i16`, and `SADALP` adds adjacent pairs of those 8 `i16` into 4 `i32` accumulator lanes.
//! The `i16` sum of two products is exact when no weight is -128: `|x w| <= 128 * 127`, so
//! two of them are within `32 512 < 32 767`. The exporter's weights lie in `[-127, 127]`
//! (symmetric quantization), and `Model::load_into` marks each layer whose weights do; a
//! layer holding a -128 (possible in a hand-made file) keeps the portable kernel. The `i32`
//! lanes wrap like the portable kernel's, so the two give the same integer modulo 2^32, bit
//! for bit.
//!
//! `Model::load_into` lays every layer out once more (`Layout`): the weights in panels,
//! each group of 16 rows (one output block) with its rows interleaved block by block, so that
//! the 16 rows' blocks for one activation block are 256 adjacent bytes (a layer's last group
//! padded with zero rows to a multiple of four and split into panels of 8 and 4), and the
//! requantization parameters as aligned `QuadParams` (the shifts already clamped and
//! split). A layer then runs in one call (`relu_layer`, `i32_layer`), its shapes checked
//! once: per group, 16 accumulators, one activation load and 8 `LDP` of weights per block;
//! the sums of four rows come out of three `ADDP` and are requantized together
//! (`requantize4`: `SQSHL`, `SQRDMULH`, `SRSHL`, bit-exact with the scalar Q31
//! requantization), and a full group's ReLU activations are narrowed and stored as one block
//! from the registers.
//!
//! **Why `unsafe`.** The loads read a `Block` as an `int8x16_t` through a pointer cast and
//! four adjacent blocks with `vld1q_s8_x4`, an `[i32; 4]` is moved to and from an
//! `int32x4_t` and two `int16x8_t` to 16 `i16` by `transmute` (the intrinsics
//! `vld1q_s32`/`vst1q_s32` are unaligned accesses, which `+strict-align` splits into bytes),
//! and the NEON functions are `#[target_feature(enable = "neon")]`, which a caller without
//! that attribute may only call in an `unsafe` block even though every aarch64 target Rust
//! supports has NEON (`cfg(target_feature = "neon")` guards the module). The need was
//! measured on the bare-metal image: `docs/firmware.md`, "The aarch64 NEON kernel".

use core::arch::aarch64::{
    int16x8_t, int32x4_t, int8x16_t, int8x16x4_t, vaddq_s32, vandq_s32, vdupq_n_s32, vget_low_s8,
    vld1q_s8_x4, vmaxq_s32, vminq_s32, vmlal_high_s8, vmovn_high_s32, vmovn_s32, vmull_s8,
    vpadalq_s16, vpaddlq_s16, vpaddq_s32, vqaddq_s32, vqrdmulhq_s32, vqshlq_s32, vrshlq_s32,
    vshrq_n_s32,
};

use crate::config::{MAX_CHANNELS, MAX_HIDDEN, MAX_INPUTS, MAX_LAYERS, MAX_WEIGHTS, MAX_WIDTH};
use crate::kernel::{blocks_for, ActivationBlock, Block, ShapeError, LANES};
use crate::quant::{MAX_SHIFT, MIN_SHIFT};

/// The block as one NEON register, by an aligned 128-bit load. (`vld1q_s8` takes an `i8`
/// pointer, so under `aarch64-unknown-none`'s `+strict-align` LLVM made it 16 byte loads.)
#[inline]
#[target_feature(enable = "neon")]
fn load(b: &Block) -> int8x16_t {
    // SAFETY: `Block` is `repr(C, align(16))` over `[i8; 16]`: the size and alignment of
    // `int8x16_t`, whose every bit pattern is valid, and the reference points to an
    // initialised block.
    unsafe { core::ptr::read(core::ptr::from_ref(b).cast::<int8x16_t>()) }
}

/// `acc + pairwise(low(x) * low(w) + high(x) * high(w))` for one block (module docs).
#[inline]
#[target_feature(enable = "neon")]
fn mac(acc: int32x4_t, x: int8x16_t, w: int8x16_t) -> int32x4_t {
    let p = vmull_s8(vget_low_s8(x), vget_low_s8(w));
    vpadalq_s16(acc, vmlal_high_s8(p, x, w))
}

/// Four `i32` as one register.
#[inline]
#[target_feature(enable = "neon")]
fn load4(v: &[i32; 4]) -> int32x4_t {
    // SAFETY: `[i32; 4]` and `int32x4_t` have the same size and every bit pattern is valid
    // for both; the copy is a load of the array's alignment (`vld1q_s32` reads through an
    // unaligned pointer, which `+strict-align` turns into 16 byte loads).
    unsafe { core::mem::transmute::<[i32; 4], int32x4_t>(*v) }
}

/// Stores the four lanes of `q` into `out`.
#[inline]
#[target_feature(enable = "neon")]
fn store4(out: &mut [i32; 4], q: int32x4_t) {
    // SAFETY: as in `load4`, the other way.
    *out = unsafe { core::mem::transmute::<int32x4_t, [i32; 4]>(q) };
}

/// The two shifts of the four-lane requantization for a channel's `shift`, as laid out at
/// load time: the shift clamped to `[MIN_SHIFT, MAX_SHIFT]`, then its left part
/// (`max(s, 0)`, for `SQSHL`) and its right part (`min(s, 0)`, `-e` for `SRSHL`).
pub(crate) fn split_shift(shift: i8) -> (i32, i32) {
    let s = i32::from(shift).clamp(MIN_SHIFT, MAX_SHIFT);
    (s.max(0), s.min(0))
}

/// [`crate::quant::multiply_by_quantized_multiplier`] on four lanes, bit for bit (TFLite's
/// NEON form), with the shifts of [`split_shift`]: the saturating left shift `SQSHL`; the
/// rounding doubling high multiply `SQRDMULH`, which is gemmlowp's
/// `SaturatingRoundingDoublingHighMul` exactly (for `ab < 0`,
/// `floor((ab + 2^30) / 2^31) = trunc((ab + 1 - 2^30) / 2^31)`, and `MIN x MIN` saturates to
/// `MAX`); then the division by `2^e` with ties away from zero as `SRSHL` (ties toward
/// +inf) after subtracting 1 from negative values when `e > 0` (saturating).
#[inline]
#[target_feature(enable = "neon")]
fn requantize4(
    acc: int32x4_t,
    multiplier: int32x4_t,
    left: int32x4_t,
    neg_e: int32x4_t,
) -> int32x4_t {
    let hi = vqrdmulhq_s32(vqshlq_s32(acc, left), multiplier);
    let fix = vshrq_n_s32::<31>(vandq_s32(hi, neg_e));
    vrshlq_s32(vqaddq_s32(hi, fix), neg_e)
}

/// `requant(bias + sums)` of four channels with their load-time parameters.
#[inline]
#[target_feature(enable = "neon")]
fn requantize_quad(sums: int32x4_t, p: &QuadParams) -> int32x4_t {
    let acc = vaddq_s32(load4(&p.bias), sums);
    requantize4(acc, load4(&p.multiplier), load4(&p.left), load4(&p.right))
}

/// The requantization parameters of four consecutive channels, laid out at load time so
/// that each field is one aligned 128-bit load (`Model::load_into`; the `i8` shifts of the
/// file split by [`split_shift`]). Lanes past a layer's last channel are zero.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(C, align(16))]
pub(crate) struct QuadParams {
    /// The folded biases.
    pub bias: [i32; 4],
    /// The Q31 multipliers.
    pub multiplier: [i32; 4],
    /// The left shifts, `max(s, 0)`.
    pub left: [i32; 4],
    /// The right shifts, `min(s, 0)`.
    pub right: [i32; 4],
}

impl QuadParams {
    /// All zero.
    pub const ZERO: QuadParams = QuadParams {
        bias: [0; 4],
        multiplier: [0; 4],
        left: [0; 4],
        right: [0; 4],
    };
}

/// Quads of the pool: every layer starts on a new quad, so at most one partial quad each.
pub(crate) const MAX_QUADS: usize = MAX_CHANNELS.div_ceil(4) + MAX_LAYERS;

/// Rows of a group: the 16 channels of one output block, one panel of 16 rows (or, for a
/// layer's last rows, panels of 8 and 4).
const GROUP: usize = LANES;

/// Blocks of the longest row a layer can have (it reads the input, a trunk layer or a head's
/// hidden layer).
const MAX_ROW_BLOCKS: usize = blocks_for(max(max(MAX_INPUTS, MAX_WIDTH), MAX_HIDDEN));

/// The larger of `a` and `b`, in a constant.
const fn max(a: usize, b: usize) -> usize {
    if a > b {
        a
    } else {
        b
    }
}

/// Blocks of the panel pool. A layer of `rows` rows of `rb` blocks takes
/// `ceil(rows / 4) * 4 * rb` blocks (its rows padded with zero rows to a multiple of four),
/// at most `3 * rb` more than in the row-major pool, which [`MAX_WEIGHTS`] bounds: so every
/// file the loader accepts fits.
pub(crate) const MAX_PANEL_BLOCKS: usize = MAX_WEIGHTS / LANES + 3 * MAX_ROW_BLOCKS * MAX_LAYERS;

/// The rows of the panels of a group of `quads` quads of rows (1 to 4): 16 rows in one
/// panel, or 8 then 4, or 8, or 4. The layout ([`Layout::fill`]) and the kernel
/// ([`partial_sums`]; a full group is one panel of 16) both split a group by this.
fn panels(quads: usize) -> (usize, usize) {
    match quads {
        4.. => (16, 0),
        3 => (8, 4),
        2 => (8, 0),
        _ => (4, 0),
    }
}

/// Writes the rows of `src` (row-major, `rb` blocks each, at most `p`) into the panel `dst`
/// of `p` rows: block `j` of row `r` at `j * p + r`.
fn interleave(dst: &mut [Block], src: &[Block], p: usize, rb: usize) {
    for (r, row) in src.chunks_exact(rb.max(1)).take(p).enumerate() {
        for (j, b) in row.iter().enumerate() {
            if let Some(d) = j
                .checked_mul(p)
                .and_then(|k| dst.get_mut(k.checked_add(r)?))
            {
                *d = *b;
            }
        }
    }
}

/// Writes the channels `c` into `quads`, four by four (the shifts split by [`split_shift`],
/// the lanes past the last channel zero).
fn fill_quads(quads: &mut [QuadParams], c: (&[i32], &[i32], &[i8])) {
    let channels = c.0.chunks(4).zip(c.1.chunks(4)).zip(c.2.chunks(4));
    for (q, ((b, m), s)) in quads.iter_mut().zip(channels) {
        *q = QuadParams::ZERO;
        for (k, ((&b, &m), &s)) in b.iter().zip(m).zip(s).enumerate() {
            let (l, r) = split_shift(s);
            for (dst, v) in [
                (&mut q.bias, b),
                (&mut q.multiplier, m),
                (&mut q.left, l),
                (&mut q.right, r),
            ] {
                if let Some(d) = dst.get_mut(k) {
                    *d = v;
                }
            }
        }
    }
}

/// Where a layer lies in the [`Layout`].
#[derive(Clone, Copy, Debug, Default)]
struct LayerAt {
    /// First block in the panel pool.
    panels: usize,
    /// First quad in the quad pool.
    quads: usize,
    /// Rows (output channels).
    rows: usize,
    /// Blocks per row.
    row_blocks: usize,
}

impl LayerAt {
    const EMPTY: LayerAt = LayerAt {
        panels: 0,
        quads: 0,
        rows: 0,
        row_blocks: 0,
    };
}

/// The NEON kernel's load-time layout of every layer, layer after layer: the weights in
/// panels (each group of 16 rows of the row-major pool with its rows interleaved block by
/// block, so that one `LD1` of four registers reads the same block of four rows) and the
/// requantization parameters in [`QuadParams`].
#[derive(Clone, Debug)]
pub(crate) struct Layout {
    /// The weights, in panels.
    panels: [Block; MAX_PANEL_BLOCKS],
    /// The requantization parameters.
    quads: [QuadParams; MAX_QUADS],
    /// Where each layer lies.
    at: [LayerAt; MAX_LAYERS],
}

/// One layer in the NEON layout, as the kernel reads it.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PanelLayer<'a> {
    /// `ceil(rows / 4) * 4 * row_blocks` blocks of panels.
    pub panels: &'a [Block],
    /// `ceil(rows / 4)` quads of requantization parameters.
    pub quads: &'a [QuadParams],
    /// Rows (output channels).
    pub rows: usize,
    /// Blocks per row, and of the input.
    pub row_blocks: usize,
}

impl Layout {
    /// An empty layout.
    pub const fn new() -> Self {
        Layout {
            panels: [Block::ZERO; MAX_PANEL_BLOCKS],
            quads: [QuadParams::ZERO; MAX_QUADS],
            at: [LayerAt::EMPTY; MAX_LAYERS],
        }
    }

    /// Lays out layer `i` from `from` (first panel block, first quad) on: its row-major
    /// `weights` (`rb` blocks per row) and its channels (`bias`, `multiplier`, `shift`, one
    /// per row). Returns where the next layer starts; `None` if a pool or the layer table is
    /// too small (which the capacities rule out) or the lengths disagree.
    pub fn fill(
        &mut self,
        i: usize,
        from: (usize, usize),
        (weights, rb): (&[Block], usize),
        c: (&[i32], &[i32], &[i8]),
    ) -> Option<(usize, usize)> {
        let rows = c.0.len();
        if rb == 0 || weights.len() != rows.checked_mul(rb)? {
            return None;
        }
        let n = rows.div_ceil(4);
        let blocks = n.checked_mul(4)?.checked_mul(rb)?;
        let end = (from.0.checked_add(blocks)?, from.1.checked_add(n)?);
        *self.at.get_mut(i)? = LayerAt {
            panels: from.0,
            quads: from.1,
            rows,
            row_blocks: rb,
        };
        let dst = self.panels.get_mut(from.0..end.0)?;
        dst.fill(Block::ZERO);
        for (d, s) in dst.chunks_mut(GROUP * rb).zip(weights.chunks(GROUP * rb)) {
            let (p0, p1) = panels(d.len() / (4 * rb));
            let (d0, d1) = d.split_at_mut_checked(p0 * rb)?;
            let (s0, s1) = s.split_at(s.len().min(p0 * rb));
            interleave(d0, s0, p0, rb);
            interleave(d1, s1, p1, rb);
        }
        fill_quads(self.quads.get_mut(from.1..end.1)?, c);
        Some(end)
    }

    /// Layer `i` as the kernel reads it.
    pub fn layer(&self, i: usize) -> Option<PanelLayer<'_>> {
        let a = *self.at.get(i)?;
        let n = a.rows.div_ceil(4);
        let blocks = n.checked_mul(4 * a.row_blocks)?;
        Some(PanelLayer {
            panels: self.panels.get(a.panels..a.panels.checked_add(blocks)?)?,
            quads: self.quads.get(a.quads..a.quads.checked_add(n)?)?,
            rows: a.rows,
            row_blocks: a.row_blocks,
        })
    }
}

/// Four adjacent blocks as four registers (`vld1q_s8_x4`; LLVM emits it as two `LDP`).
#[inline]
#[target_feature(enable = "neon")]
fn load_x4(w: &[Block; 4]) -> int8x16x4_t {
    // SAFETY: `w` is 64 initialised, readable bytes (four `Block`s of 16 `i8`), which is what
    // the four-register load reads; it needs no alignment beyond the byte's.
    unsafe { vld1q_s8_x4(w.as_ptr().cast::<i8>()) }
}

/// `pairwise(low(x) * low(w) + high(x) * high(w))` for one block: [`mac`] into a new
/// accumulator (`SADDLP`), for a panel's first block.
#[inline]
#[target_feature(enable = "neon")]
fn mac0(x: int8x16_t, w: int8x16_t) -> int32x4_t {
    let p = vmull_s8(vget_low_s8(x), vget_low_s8(w));
    vpaddlq_s16(vmlal_high_s8(p, x, w))
}

/// The dot products of the `4 * Q` rows of one panel (`w`: block `j` of row `r` at
/// `j * 4Q + r`) with `x`, as `Q` registers of four rows each: one activation load per
/// panel block, one four-register load ([`load_x4`]) per four rows. The first block starts the
/// accumulators ([`mac0`]), so none is zeroed.
#[inline]
#[target_feature(enable = "neon")]
fn dots<const Q: usize>(x: &[Block], w: &[Block]) -> [int32x4_t; Q] {
    let z = vdupq_n_s32(0);
    let (Some((x0, x)), Some((w0, w))) = (x.split_first(), w.split_at_checked(4 * Q)) else {
        return [z; Q];
    };
    let x0 = load(x0);
    let mut a = [[z; 4]; Q];
    for (acc, wq) in a.iter_mut().zip(w0.chunks_exact(4)) {
        if let Some(wq) = wq.first_chunk::<4>() {
            let v = load_x4(wq);
            *acc = [v.0, v.1, v.2, v.3].map(|w| mac0(x0, w));
        }
    }
    for (xb, wp) in x.iter().zip(w.chunks_exact(4 * Q)) {
        let xv = load(xb);
        for (acc, wq) in a.iter_mut().zip(wp.chunks_exact(4)) {
            let Some(wq) = wq.first_chunk::<4>() else {
                continue;
            };
            let v = load_x4(wq);
            let [a0, a1, a2, a3] = acc;
            *a0 = mac(*a0, xv, v.0);
            *a1 = mac(*a1, xv, v.1);
            *a2 = mac(*a2, xv, v.2);
            *a3 = mac(*a3, xv, v.3);
        }
    }
    a.map(|[a0, a1, a2, a3]| vpaddq_s32(vpaddq_s32(a0, a1), vpaddq_s32(a2, a3)))
}

/// The sums of a layer's last group when it has fewer than 16 rows (`w`: its panels, `rb`
/// blocks per row; `quads`: its number of quads of rows, 1 to 3) as four registers, the
/// quads past the group's zero. Out of line: one call per layer at most.
#[inline(never)]
#[target_feature(enable = "neon")]
fn partial_sums(x: &[Block], w: &[Block], rb: usize, quads: usize) -> [int32x4_t; 4] {
    let z = vdupq_n_s32(0);
    match panels(quads) {
        (8, 0) => {
            let [s0, s1] = dots::<2>(x, w);
            [s0, s1, z, z]
        }
        (8, _) => {
            let (w0, w1) = w.split_at(w.len().min(8 * rb));
            let [s0, s1] = dots::<2>(x, w0);
            let [s2] = dots::<1>(x, w1);
            [s0, s1, s2, z]
        }
        (4, _) => {
            let [s0] = dots::<1>(x, w);
            [s0, z, z, z]
        }
        _ => dots::<4>(x, w),
    }
}

/// The requantized sums `requant(bias + W x)` of `layer`'s rows, one group of 16 at a time
/// as four registers of four rows, handed to `emit` with the number of the group's rows
/// (the lanes past them are padding).
#[inline]
#[target_feature(enable = "neon")]
fn for_each_group(
    layer: &PanelLayer<'_>,
    x: &[Block],
    mut emit: impl FnMut([int32x4_t; 4], usize),
) -> Result<(), ShapeError> {
    let rb = layer.row_blocks;
    let n = layer.rows.div_ceil(4);
    let blocks = n.checked_mul(4).and_then(|q| q.checked_mul(rb));
    if rb == 0 || x.len() != rb || layer.quads.len() != n || blocks != Some(layer.panels.len()) {
        return Err(ShapeError);
    }
    let mut left = layer.rows;
    for (w, q) in layer
        .panels
        .chunks(GROUP * rb)
        .zip(layer.quads.chunks(GROUP / 4))
    {
        let sums = match q {
            [p0, p1, p2, p3] => {
                let [s0, s1, s2, s3] = dots::<4>(x, w);
                [(s0, p0), (s1, p1), (s2, p2), (s3, p3)].map(|(s, p)| requantize_quad(s, p))
            }
            _ => {
                let mut s = partial_sums(x, w, rb, q.len());
                for (s, p) in s.iter_mut().zip(q) {
                    *s = requantize_quad(*s, p);
                }
                s
            }
        };
        let rows = left.min(GROUP);
        left -= rows;
        emit(sums, rows);
    }
    Ok(())
}

/// The four registers of a group's sums as 16 `i32`.
#[inline]
#[target_feature(enable = "neon")]
fn lanes16(q: [int32x4_t; 4]) -> [i32; GROUP] {
    let mut out = [0i32; GROUP];
    for (o, q) in out.chunks_exact_mut(4).zip(q) {
        if let Some(o) = o.first_chunk_mut::<4>() {
            store4(o, q);
        }
    }
    out
}

/// [`ActivationBlock::store_relu`] of 16 requantized lanes on four registers:
/// `zp + clamp(q, 0, MAX - zp)`, in `[zp, MAX]`, narrowed to `i16` (exact: `[-128, 32767]`).
#[inline]
#[target_feature(enable = "neon")]
fn relu16<B: ActivationBlock>(q: [int32x4_t; 4], zp: i32) -> B {
    let (lo, hi, z) = (vdupq_n_s32(0), vdupq_n_s32(B::MAX - zp), vdupq_n_s32(zp));
    let [r0, r1, r2, r3] = q.map(|v| vaddq_s32(vminq_s32(vmaxq_s32(v, lo), hi), z));
    let a = vmovn_high_s32(vmovn_s32(r0), r1);
    let b = vmovn_high_s32(vmovn_s32(r2), r3);
    // SAFETY: two `int16x8_t` are 16 `i16`, the same size, and every bit pattern is valid
    // for both.
    B::from_i16(unsafe { core::mem::transmute::<[int16x8_t; 2], [i16; GROUP]>([a, b]) })
}

#[target_feature(enable = "neon")]
fn relu_layer_neon<B: ActivationBlock>(
    layer: &PanelLayer<'_>,
    x: &[Block],
    out_zero_point: i8,
    out: &mut [B],
) -> Result<(), ShapeError> {
    if out.len() != blocks_for(layer.rows) {
        return Err(ShapeError);
    }
    let zp = i32::from(out_zero_point);
    let mut outs = out.iter_mut();
    for_each_group(layer, x, |q, rows| {
        let Some(o) = outs.next() else {
            return;
        };
        if rows == GROUP {
            *o = relu16(q, zp);
        } else if let Some(q) = lanes16(q).get(..rows) {
            o.store_relu(q, zp);
        }
    })
}

/// A hidden layer on the NEON layout, [`crate::kernel::fully_connected_relu`]'s contract bit
/// for bit: `out[c] = clamp(z_out + requant(bias[c] + W[c] . x), z_out, MAX)` into `i8`
/// or `i16` blocks. Exact only if no weight is -128 (module docs).
pub(crate) fn relu_layer<B: ActivationBlock>(
    layer: &PanelLayer<'_>,
    x: &[Block],
    out_zero_point: i8,
    out: &mut [B],
) -> Result<(), ShapeError> {
    // SAFETY: the module is compiled only when the target has NEON
    // (`cfg(target_feature = "neon")` in lib.rs), so the target feature is present.
    unsafe { relu_layer_neon(layer, x, out_zero_point, out) }
}

#[target_feature(enable = "neon")]
fn i32_layer_neon(layer: &PanelLayer<'_>, x: &[Block], out: &mut [i32]) -> Result<(), ShapeError> {
    if out.len() != layer.rows {
        return Err(ShapeError);
    }
    let mut outs = out.chunks_mut(GROUP);
    for_each_group(layer, x, |q, _| {
        if let Some(o) = outs.next() {
            for (o, v) in o.iter_mut().zip(lanes16(q)) {
                *o = v;
            }
        }
    })
}

/// An output layer on the NEON layout, [`crate::kernel::fully_connected_i32`]'s contract
/// bit for bit on `i8` activations: `out[c] = requant(bias[c] + W[c] . x)`. Exact only if
/// no weight is -128 (module docs).
pub(crate) fn i32_layer(
    layer: &PanelLayer<'_>,
    x: &[Block],
    out: &mut [i32],
) -> Result<(), ShapeError> {
    // SAFETY: as in `relu_layer`.
    unsafe { i32_layer_neon(layer, x, out) }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::kernel::{fully_connected_i32, fully_connected_relu, Block16, LayerTensors};
    use crate::quant::multiply_by_quantized_multiplier;
    use core::arch::aarch64::{vgetq_lane_s32, vld1q_s32};
    use robocluster_shared::rng::Rng;

    /// Random layers of 1 to 40 rows (every remainder of a group of 16, one to three
    /// groups) over 1 to 33 blocks, weights in [-127, 127] with the extreme products forced,
    /// any activation, biases and multipliers over the whole `i32` range (`MIN`, `MAX` and 0
    /// included) and every shift of [-31, 30] (and beyond, clamped), laid out by
    /// `Layout::fill` after another layer: the NEON layers (ReLU into `i8` and `i16`, and
    /// `i32` out) equal the portable ones.
    #[test]
    fn neon_layers_equal_the_portable_kernel() {
        let mut g = Rng::new(17);
        let mut int = |lo: i64, hi: i64| lo + g.below((hi - lo + 1) as u64) as i64;
        let mut layout = std::boxed::Box::new(Layout::new());
        let mut checked = 0;
        for trial in 0..480 {
            let n = 1 + trial % 40;
            let rb = [1usize, 2, 3, 8, 16, 33][trial % 6];
            let mut rows = std::vec![Block::ZERO; n * rb];
            let mut x = std::vec![Block::ZERO; rb];
            for v in rows.iter_mut().flat_map(|b| b.0.iter_mut()) {
                *v = int(-127, 127) as i8;
            }
            for v in x.iter_mut().flat_map(|b| b.0.iter_mut()) {
                *v = int(-128, 127) as i8;
            }
            // -128 x -127 twice in one i16 pair, and 127 x 127.
            rows[0].0[0] = -127;
            rows[0].0[8] = -127;
            x[0].0[0] = -128;
            x[0].0[8] = -128;
            let extreme = [i32::MIN, i32::MAX, 0, 1 << 30, -1];
            let (mut bias, mut multiplier) = (std::vec![0i32; n], std::vec![0i32; n]);
            let mut shift = std::vec![0i8; n];
            for k in 0..n {
                bias[k] = match int(0, 5) {
                    0 => extreme[int(0, 4) as usize],
                    1 => int(i64::from(i32::MIN), i64::from(i32::MAX)) as i32,
                    _ => int(-40_000, 40_000) as i32,
                };
                multiplier[k] = match int(0, 5) {
                    0 => extreme[int(0, 4) as usize],
                    _ => int(1 << 30, i64::from(i32::MAX)) as i32,
                };
                shift[k] = match int(0, 7) {
                    0 => int(-128, 127) as i8,
                    1 => int(0, 30) as i8,
                    _ => int(-31, 0) as i8,
                };
            }
            let t = LayerTensors {
                weights: &rows,
                bias: &bias,
                multiplier: &multiplier,
                shift: &shift,
                row_blocks: rb,
            };
            // The layer after one of `trial % 7` rows, so that it starts anywhere.
            let before = trial % 7;
            let first = (
                &std::vec![Block([1; 16]); before * rb][..],
                &std::vec![7; before][..],
                &std::vec![0; before][..],
            );
            let at = layout.fill(0, (0, 0), (first.0, rb), (first.1, first.1, first.2));
            let next = layout.fill(1, at.unwrap(), (&rows, rb), (&bias, &multiplier, &shift));
            assert!(next.is_some());
            let l = layout.layer(1).unwrap();
            let zp = int(-128, 127) as i8;
            let mut got = std::vec![Block([5; 16]); blocks_for(n)];
            let mut want = got.clone();
            relu_layer(&l, &x, zp, &mut got).unwrap();
            fully_connected_relu(&t, &x, zp, &mut want).unwrap();
            assert_eq!(got, want, "trial {trial}: {n} rows of {rb} blocks, i8");
            let mut got = std::vec![Block16([5; 16]); blocks_for(n)];
            let mut want = got.clone();
            relu_layer(&l, &x, 0, &mut got).unwrap();
            fully_connected_relu(&t, &x, 0, &mut want).unwrap();
            assert_eq!(got, want, "trial {trial}: {n} rows of {rb} blocks, i16");
            let (mut got, mut want) = (std::vec![0i32; n], std::vec![0i32; n]);
            i32_layer(&l, &x, &mut got).unwrap();
            fully_connected_i32(&t, &x, &mut want).unwrap();
            assert_eq!(got, want, "trial {trial}: {n} rows of {rb} blocks, i32");
            checked += n;
        }
        assert!(checked > 9_000);
    }

    /// Every shape disagreement is an error, and nothing is written.
    #[test]
    fn neon_layers_check_their_shapes() {
        let mut layout = std::boxed::Box::new(Layout::new());
        let rows = [Block([3; 16]); 5 * 2];
        let c = ([1i32; 5], [1 << 30; 5], [0i8; 5]);
        let c = (&c.0[..], &c.1[..], &c.2[..]);
        assert_eq!(layout.fill(0, (0, 0), (&rows, 2), c), Some((8 * 2, 2)));
        assert_eq!(layout.fill(1, (0, 0), (&rows[..9], 2), c), None);
        assert_eq!(layout.fill(1, (0, 0), (&rows, 0), c), None);
        assert_eq!(layout.fill(MAX_LAYERS, (0, 0), (&rows, 2), c), None);
        assert_eq!(
            layout.fill(1, (MAX_PANEL_BLOCKS - 15, 0), (&rows, 2), c),
            None
        );
        let l = layout.layer(0).unwrap();
        let x = [Block([1; 16]); 2];
        let mut out = [Block::ZERO; 1];
        assert_eq!(relu_layer(&l, &x[..1], 0, &mut out), Err(ShapeError));
        assert_eq!(
            relu_layer(&l, &x, 0, &mut [Block::ZERO; 2]),
            Err(ShapeError)
        );
        assert_eq!(i32_layer(&l, &x, &mut [0; 4]), Err(ShapeError));
        assert_eq!(out, [Block::ZERO]);
        // 1 + 32 * 3 * 1 = 97 at a factor of 0.5: 48.5, the tie toward +inf, 49; the lanes
        // past the five rows are left as they were.
        relu_layer(&l, &x, 0, &mut out).unwrap();
        let mut want = [0i8; 16];
        want[..5].fill(49);
        assert_eq!(out, [Block(want)]);
    }

    /// The requantization alone on the lanes that are hard for it: ties at every shift,
    /// `MIN x MIN`, saturating left shifts.
    #[test]
    fn requantize4_is_the_scalar_requantization() {
        let accs = [
            i32::MIN,
            i32::MIN + 1,
            -(3 << 20),
            -(1 << 20) - 1,
            -50,
            -1,
            0,
            1,
            50,
            (1 << 20) + 1,
            3 << 20,
            i32::MAX,
        ];
        let mults = [i32::MIN, 0, 1 << 30, (1 << 30) + 12_345, i32::MAX];
        for shift in -40..=40 {
            for &m in &mults {
                for quad in accs.chunks_exact(4) {
                    let a = [quad[0], quad[1], quad[2], quad[3]];
                    // SAFETY (test): NEON is present, as for the module.
                    let q = unsafe { requant_lanes(a, [m; 4], [shift; 4]) };
                    for (&acc, &got) in a.iter().zip(&q) {
                        let s = shift.clamp(i32::from(i8::MIN), i32::from(i8::MAX));
                        assert_eq!(
                            got,
                            multiply_by_quantized_multiplier(acc, m, s),
                            "acc {acc} m {m} shift {shift}"
                        );
                    }
                }
            }
        }
    }

    #[target_feature(enable = "neon")]
    fn requant_lanes(a: [i32; 4], m: [i32; 4], s: [i32; 4]) -> [i32; 4] {
        let s = s.map(|s| split_shift(s.clamp(-128, 127) as i8));
        let (l, r) = (s.map(|s| s.0), s.map(|s| s.1));
        // SAFETY (test): four initialised `i32` each.
        let ld = |v: [i32; 4]| unsafe { vld1q_s32(v.as_ptr()) };
        let q = requantize4(ld(a), ld(m), ld(l), ld(r));
        [
            vgetq_lane_s32::<0>(q),
            vgetq_lane_s32::<1>(q),
            vgetq_lane_s32::<2>(q),
            vgetq_lane_s32::<3>(q),
        ]
    }
}
