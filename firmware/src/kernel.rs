//! The fully connected kernels: dot products written for the auto-vectorizer, and the layer
//! kinds of the network: a ReLU layer with `i8` or `i16` output (the ReLU folded into the
//! clamp), and an output layer into `i32` on the shared Q scale, reading `i8` or `i16`
//! activations (the 16x8 heads: `i16` activations, `i8` weights).
//!
//! # Layout
//!
//! The weights are row-major `[out][in]` (`W x + b`), one row per output channel, and both
//! the rows and the activation buffers are sequences of [`Block`]s: 16 `i8` aligned to 16
//! bytes. A row of `cols` inputs takes `ceil(cols / 16)` blocks; the padding weights are zero,
//! so whatever sits in the padding lanes of an activation buffer contributes nothing and the
//! result is the exact dot product of the `cols` real values. Because the compiler knows every
//! block is one aligned 128-bit vector, it emits full vector loads even on targets that forbid
//! unaligned accesses (`aarch64-unknown-none` defaults to `+strict-align`), and there is no
//! scalar tail loop.
//!
//! # Vectorization and exactness
//!
//! The dot product keeps 16 independent `i32` lanes; each product of two `i8` is formed in
//! `i16` (it always fits: `-128 * -128 = 16384`) and widened into its lane. LLVM turns this
//! into `SMULL`/`SMULL2` + `SADDW`/`SADDW2` on aarch64 NEON and `PMADDWD` + `PADDD` on x86-64
//! SSE2, without bounds checks. Integer addition is associative, so the lane order cannot
//! change a bit: the result is the exact sum on every target (wrapping on overflow, which
//! needs rows of more than 131 072 inputs and cannot happen within the capacities).
//!
//! The `i16 x i8` dot product of the 16x8 heads keeps the same 16 `i32` lanes (an `i16` times
//! an `i8` always fits an `i32`): `SMLAL`/`SMLAL2` on NEON after widening the weights,
//! `PMADDWD` on x86-64. A row of `n` such products is within `n * 32767 * 127`, so it cannot
//! overflow for rows up to 516 inputs; the loader also checks that every bias plus its
//! row's extreme sum fits an `i32` (`FormatError::AccumulatorOverflow`), so the `i32` result
//! is the exact integer.
//!
//! Shapes are checked once per layer and reported as [`ShapeError`]; nothing here panics.

use crate::quant::{multiply_by_quantized_multiplier, ActivationWidth};

/// Lanes of a [`Block`]: 16 `i8` = one 128-bit NEON / SSE register.
pub const LANES: usize = 16;

/// 16 `i8` values aligned to 16 bytes: the unit of weight rows and activation buffers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(C, align(16))]
pub struct Block(pub [i8; LANES]);

impl Block {
    /// All lanes zero.
    pub const ZERO: Block = Block([0; LANES]);
}

/// 16 `i16` activations aligned to 32 bytes: the unit of the 16x8 heads' hidden buffers
/// (two NEON registers, one AVX2 register).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(C, align(32))]
pub struct Block16(pub [i16; LANES]);

impl Block16 {
    /// All lanes zero.
    pub const ZERO: Block16 = Block16([0; LANES]);
}

/// A block of activations: [`Block`] (`i8`) or [`Block16`] (`i16`), as a ReLU layer writes
/// them and an output layer reads them.
pub trait ActivationBlock: Copy {
    /// The largest code: 127 or 32 767.
    const MAX: i32;
    /// Stores the first `q.len()` lanes (at most 16) as ReLU activations with zero point
    /// `zp`: `zp + clamp(q, 0, MAX - zp)`, the same as `clamp(q.saturating_add(zp), zp, MAX)`
    /// without the overflow, in `[zp, MAX]`, which always fits the lane type. The other lanes
    /// are left as they were.
    fn store_relu(&mut self, q: &[i32], zp: i32);
    /// The block of 16 activations given as `i16` lanes, each already within the lane type
    /// (an `i8` block keeps each lane's low byte): how the aarch64 NEON kernel stores a
    /// whole block of ReLU activations it narrowed itself.
    fn from_i16(v: [i16; LANES]) -> Self;
    /// `sum_j x[j] * w[j]` of these activations and a row of `i8` weights over their common
    /// number of blocks, exact (wrapping) in `i32`.
    fn dot(x: &[Self], w: &[Block]) -> i32;
}

impl ActivationBlock for Block {
    const MAX: i32 = ActivationWidth::I8.max_code();
    #[inline]
    fn from_i16(v: [i16; LANES]) -> Self {
        Block(v.map(|x| x as i8))
    }
    #[inline]
    fn dot(x: &[Self], w: &[Block]) -> i32 {
        dot_blocks(w, x)
    }
    #[inline]
    fn store_relu(&mut self, q: &[i32], zp: i32) {
        // zp >= -128, so the value is in [-128, 127].
        let relu = |v: i32| (zp + v.clamp(0, Self::MAX - zp)) as i8;
        if let Some(full) = q.first_chunk::<LANES>() {
            // A whole block at once: one aligned store (lane by lane, LLVM stores bytes
            // under `+strict-align`).
            self.0 = full.map(relu);
            return;
        }
        for (o, &v) in self.0.iter_mut().zip(q) {
            *o = relu(v);
        }
    }
}

impl ActivationBlock for Block16 {
    const MAX: i32 = ActivationWidth::I16.max_code();
    #[inline]
    fn from_i16(v: [i16; LANES]) -> Self {
        Block16(v)
    }
    #[inline]
    fn dot(x: &[Self], w: &[Block]) -> i32 {
        dot_blocks_i16(x, w)
    }
    #[inline]
    fn store_relu(&mut self, q: &[i32], zp: i32) {
        // zp >= -128, so the value is in [-128, 32767].
        let relu = |v: i32| (zp + v.clamp(0, Self::MAX - zp)) as i16;
        if let Some(full) = q.first_chunk::<LANES>() {
            // A whole block at once (as for `Block`).
            self.0 = full.map(relu);
            return;
        }
        for (o, &v) in self.0.iter_mut().zip(q) {
            *o = relu(v);
        }
    }
}

/// Blocks needed for `n` values: `ceil(n / 16)`.
pub const fn blocks_for(n: usize) -> usize {
    n.div_ceil(LANES)
}

/// The lanes of a block sequence as one `i8` iterator (for writing activations).
pub fn lanes_mut(blocks: &mut [Block]) -> impl Iterator<Item = &mut i8> {
    blocks.iter_mut().flat_map(|b| b.0.iter_mut())
}

/// The lanes of a block sequence as one `i8` iterator.
pub fn lanes(blocks: &[Block]) -> impl Iterator<Item = i8> + '_ {
    blocks.iter().flat_map(|b| b.0.iter().copied())
}

/// `sum_j a[j] * b[j]` over the common number of blocks, exact (wrapping) in `i32`.
#[inline]
pub fn dot_blocks(a: &[Block], b: &[Block]) -> i32 {
    let mut acc = [0i32; LANES];
    for (x, y) in a.iter().zip(b) {
        for ((l, &p), &q) in acc.iter_mut().zip(&x.0).zip(&y.0) {
            *l = l.wrapping_add(i32::from(i16::from(p) * i16::from(q)));
        }
    }
    acc.iter().fold(0i32, |s, &l| s.wrapping_add(l))
}

/// `sum_j x[j] * w[j]` of `i16` activations and `i8` weights over the common number of
/// blocks, exact (wrapping) in `i32`.
#[inline]
pub fn dot_blocks_i16(x: &[Block16], w: &[Block]) -> i32 {
    let mut acc = [0i32; LANES];
    for (a, b) in x.iter().zip(w) {
        for ((l, &p), &q) in acc.iter_mut().zip(&a.0).zip(&b.0) {
            *l = l.wrapping_add(i32::from(p) * i32::from(q));
        }
    }
    acc.iter().fold(0i32, |s, &l| s.wrapping_add(l))
}

/// `sum_j a[j] * b[j]` over the common length of two unaligned `i8` slices, exact (wrapping)
/// in `i32`: the same lanes over `chunks_exact(16)`, then a scalar tail. (The model uses
/// [`dot_blocks`]; this is the general-purpose form, equal bit for bit.)
pub fn dot_i8(a: &[i8], b: &[i8]) -> i32 {
    let n = a.len().min(b.len());
    let (a, b) = (a.get(..n).unwrap_or(&[]), b.get(..n).unwrap_or(&[]));
    let ca = a.chunks_exact(LANES);
    let cb = b.chunks_exact(LANES);
    let (ta, tb) = (ca.remainder(), cb.remainder());
    let mut lanes = [0i32; LANES];
    for (x, y) in ca.zip(cb) {
        for ((l, &p), &q) in lanes.iter_mut().zip(x).zip(y) {
            *l = l.wrapping_add(i32::from(i16::from(p) * i16::from(q)));
        }
    }
    let mut acc = lanes.iter().fold(0i32, |s, &l| s.wrapping_add(l));
    for (&p, &q) in ta.iter().zip(tb) {
        acc = acc.wrapping_add(i32::from(p) * i32::from(q));
    }
    acc
}

/// One fully connected layer's tensors, as stored in a loaded model.
#[derive(Clone, Copy, Debug)]
pub struct LayerTensors<'a> {
    /// `rows * row_blocks` blocks: row-major int8 weights, each row zero-padded to whole
    /// blocks.
    pub weights: &'a [Block],
    /// Per-channel `i32` bias with the input zero point folded in:
    /// `bias[c] - z_in * sum_j W[c][j]`.
    pub bias: &'a [i32],
    /// Per-channel Q31 multipliers.
    pub multiplier: &'a [i32],
    /// Per-channel shifts.
    pub shift: &'a [i8],
    /// Blocks per row: `ceil(cols / 16)`.
    pub row_blocks: usize,
}

impl<'a> LayerTensors<'a> {
    /// Checks the shapes against the input's blocks and the output's length.
    fn check(&self, input: usize, out_len: usize, expected: usize) -> Result<(), ShapeError> {
        let rows = self.bias.len();
        let n = rows.checked_mul(self.row_blocks).ok_or(ShapeError)?;
        if self.row_blocks == 0
            || self.weights.len() != n
            || self.multiplier.len() != rows
            || self.shift.len() != rows
            || input != self.row_blocks
            || out_len != expected
        {
            return Err(ShapeError);
        }
        Ok(())
    }
}

/// The slices given to a kernel do not have the shapes it was told.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ShapeError;

impl core::fmt::Display for ShapeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("the kernel's slices do not have the layer's shapes")
    }
}

impl core::error::Error for ShapeError {}

/// A hidden layer: `out[c] = clamp(z_out + requant(bias[c] + W[c] . x), z_out, MAX)`, with
/// `MAX` 127 for `i8` output ([`Block`]) and 32 767 for `i16` ([`Block16`], zero point 0).
///
/// The lower bound `z_out` is the quantized real 0, so the clamp *is* the ReLU. `input` must
/// hold `row_blocks` blocks and `out` `ceil(rows / 16)` blocks; the padding lanes of `out` are
/// left as they were.
pub fn fully_connected_relu<B: ActivationBlock>(
    layer: &LayerTensors<'_>,
    input: &[Block],
    out_zero_point: i8,
    out: &mut [B],
) -> Result<(), ShapeError> {
    fully_connected_relu_with(layer, input, out_zero_point, out, |g, q| {
        portable_group(g, input, q)
    })
}

/// [`fully_connected_relu`] with each group of (at most) 16 rows computed by
/// `group(g, out)`: the requantized `bias[c] + W[c] . x` of the group's rows
/// ([`portable_group`]).
fn fully_connected_relu_with<B: ActivationBlock>(
    layer: &LayerTensors<'_>,
    input: &[Block],
    out_zero_point: i8,
    out: &mut [B],
    group: impl FnMut(&Group<'_>, &mut [i32]),
) -> Result<(), ShapeError> {
    layer.check(input.len(), out.len(), blocks_for(layer.bias.len()))?;
    let zp = i32::from(out_zero_point);
    // Sixteen channels at a time, then one store of the block.
    let mut outs = out.iter_mut();
    groups(layer, group, |q| {
        if let Some(o) = outs.next() {
            o.store_relu(q, zp);
        }
    });
    Ok(())
}

/// Up to 16 consecutive rows of a layer with their requantization parameters.
#[derive(Clone, Copy, Debug)]
struct Group<'a> {
    /// The rows, `row_blocks` blocks each.
    pub rows: &'a [Block],
    /// Blocks per row.
    pub row_blocks: usize,
    /// Bias of each row.
    pub bias: &'a [i32],
    /// Q31 multiplier of each row.
    pub multiplier: &'a [i32],
    /// Shift of each row.
    pub shift: &'a [i8],
}

/// The rows of `layer` sixteen at a time (the last group may be shorter): `group` writes
/// the requantized sums of a group's rows, which are then handed to `emit`.
fn groups(
    layer: &LayerTensors<'_>,
    mut group: impl FnMut(&Group<'_>, &mut [i32]),
    mut emit: impl FnMut(&[i32]),
) {
    let rb = layer.row_blocks.max(1);
    for (((rows, bias), multiplier), shift) in layer
        .weights
        .chunks(LANES * rb)
        .zip(layer.bias.chunks(LANES))
        .zip(layer.multiplier.chunks(LANES))
        .zip(layer.shift.chunks(LANES))
    {
        let g = Group {
            rows,
            row_blocks: rb,
            bias,
            multiplier,
            shift,
        };
        let mut sums = [0i32; LANES];
        let q = sums.get_mut(..bias.len()).unwrap_or(&mut []);
        group(&g, q);
        emit(q);
    }
}

/// The portable kernel's group: `out[k] = requant(bias[k] + row_k . input)`.
fn portable_group<B: ActivationBlock>(g: &Group<'_>, input: &[B], out: &mut [i32]) {
    for (((v, row), &b), (&m, &s)) in out
        .iter_mut()
        .zip(g.rows.chunks_exact(g.row_blocks.max(1)))
        .zip(g.bias)
        .zip(g.multiplier.iter().zip(g.shift))
    {
        *v = multiply_by_quantized_multiplier(b.wrapping_add(B::dot(input, row)), m, i32::from(s));
    }
}

/// An output layer: `out[c] = requant(bias[c] + W[c] . x)` as `i32` on the shared Q scale
/// (zero point 0, no clamp), reading `i8` activations ([`Block`]) or the `i16` activations
/// of a 16x8 head ([`Block16`]: `i16 x i8` products into `i32`; their zero point is 0, so
/// the bias is the file's).
pub fn fully_connected_i32<B: ActivationBlock>(
    layer: &LayerTensors<'_>,
    input: &[B],
    out: &mut [i32],
) -> Result<(), ShapeError> {
    fully_connected_i32_with(layer, input.len(), out, |g, q| portable_group(g, input, q))
}

/// [`fully_connected_i32`] on `input_blocks` blocks of input with each group of (at most)
/// 16 rows computed by `group(g, out)` (as in [`fully_connected_relu_with`]).
fn fully_connected_i32_with(
    layer: &LayerTensors<'_>,
    input_blocks: usize,
    out: &mut [i32],
    group: impl FnMut(&Group<'_>, &mut [i32]),
) -> Result<(), ShapeError> {
    layer.check(input_blocks, out.len(), layer.bias.len())?;
    let mut outs = out.chunks_mut(LANES);
    groups(layer, group, |q| {
        if let Some(o) = outs.next() {
            for (o, &v) in o.iter_mut().zip(q) {
                *o = v;
            }
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use robocluster_shared::rng::Rng;

    fn naive(a: &[i8], b: &[i8]) -> i32 {
        a.iter()
            .zip(b)
            .map(|(&x, &y)| i32::from(x) * i32::from(y))
            .sum()
    }

    #[test]
    fn dot_matches_naive_sum_for_every_tail_length() {
        let mut a = [0i8; 70];
        let mut b = [0i8; 70];
        let mut g = Rng::new(12345);
        for (x, y) in a.iter_mut().zip(b.iter_mut()) {
            *x = g.int(-128, 127) as i8;
            *y = g.int(-128, 127) as i8;
        }
        for n in 0..=70 {
            assert_eq!(dot_i8(&a[..n], &b[..n]), naive(&a[..n], &b[..n]), "n = {n}");
        }
        // Different lengths: the common prefix.
        assert_eq!(dot_i8(&a[..40], &b[..17]), naive(&a[..17], &b[..17]));
        assert_eq!(dot_i8(&a[..5], &b[..33]), naive(&a[..5], &b[..5]));
    }

    #[test]
    fn dot_extremes_are_exact() {
        let a = [-128i8; 512];
        let b = [-128i8; 512];
        assert_eq!(dot_i8(&a, &b), 512 * 16384);
        let c = [127i8; 512];
        assert_eq!(dot_i8(&a, &c), -512 * 16256);
    }

    fn blocks(v: &[i8], per_row: usize, row_blocks: usize) -> std::vec::Vec<Block> {
        let mut out = std::vec::Vec::new();
        for row in v.chunks(per_row) {
            let mut r = std::vec![Block::ZERO; row_blocks];
            for (d, &x) in lanes_mut(&mut r).zip(row) {
                *d = x;
            }
            out.extend(r);
        }
        out
    }

    #[test]
    fn blocks_match_the_slice_dot_product() {
        let mut g = Rng::new(777);
        let mut v = [0i8; 96];
        for x in v.iter_mut() {
            *x = g.int(-128, 127) as i8;
        }
        for n in [1, 15, 16, 17, 40, 48] {
            let a = blocks(&v[..n], n, blocks_for(n));
            let b = blocks(&v[48..48 + n], n, blocks_for(n));
            assert_eq!(
                dot_blocks(&a, &b),
                naive(&v[..n], &v[48..48 + n]),
                "n = {n}"
            );
        }
        assert_eq!(core::mem::align_of::<Block>(), 16);
        assert_eq!(core::mem::size_of::<Block>(), 16);
        assert_eq!(
            (blocks_for(0), blocks_for(1), blocks_for(16), blocks_for(17)),
            (0, 1, 1, 2)
        );
    }

    #[test]
    fn layers_by_hand() {
        // 2 channels of 3 inputs; multipliers 0.5 (2^30, 0) and 0.25 (2^30, -1).
        let w = blocks(&[1i8, 2, 3, -1, -2, -3], 3, 1);
        let layer = LayerTensors {
            weights: &w,
            bias: &[10, -10],
            multiplier: &[1 << 30, 1 << 30],
            shift: &[0, -1],
            row_blocks: 1,
        };
        // Padding lanes hold garbage: they meet zero weights.
        let mut x = [Block([99; LANES])];
        x[0].0[..3].copy_from_slice(&[4, 5, 6]);
        // acc = 10 + 32 = 42 -> 21; -10 - 32 = -42 -> -10.5 -> -11 (away from zero)
        let mut o32 = [0i32; 2];
        fully_connected_i32(&layer, &x, &mut o32).unwrap();
        assert_eq!(o32, [21, -11]);
        // With z_out = -5: 21 - 5 = 16; -11 - 5 = -16 clamped to -5 (ReLU).
        let mut o8 = [Block([7; LANES])];
        fully_connected_relu(&layer, &x, -5, &mut o8).unwrap();
        assert_eq!(o8[0].0[..3], [16, -5, 7]);
        // The same layer into i16 (zero point 0): 21 and -11 -> 0; a large sum saturates
        // at 32767, not at 127.
        let mut o16 = [Block16([7; LANES])];
        fully_connected_relu(&layer, &x, 0, &mut o16).unwrap();
        assert_eq!(o16[0].0[..3], [21, 0, 7]);
        let big = LayerTensors {
            bias: &[40_000, 100_000],
            ..layer
        };
        fully_connected_relu(&big, &x, 0, &mut o16).unwrap();
        // (40 000 + 32) / 2 = 20 016; (100 000 - 32) / 4 = 24 992.
        assert_eq!(o16[0].0[..2], [20_016, 24_992]);
        let huge = LayerTensors {
            bias: &[70_000, 0],
            ..layer
        };
        fully_connected_relu(&huge, &x, 0, &mut o16).unwrap();
        assert_eq!(o16[0].0[0], 32_767);
        // i16 activations into i32: x = (1000, -2, 300) meets rows (1, 2, 3) and (-1, -2, -3):
        // 10 + 1000 - 4 + 900 = 1906 -> 953; -10 - 1896 = -1906 -> -476.5 -> -477.
        let mut x16 = [Block16([-9; LANES])];
        x16[0].0[..3].copy_from_slice(&[1000, -2, 300]);
        fully_connected_i32(&layer, &x16, &mut o32).unwrap();
        assert_eq!(o32, [953, -477]);
        assert_eq!(
            dot_blocks_i16(&[Block16([i16::MAX; LANES])], &[Block([-127; LANES])]),
            16 * 32767 * -127
        );
        assert_eq!(
            fully_connected_i32(&layer, &[Block16::ZERO; 0], &mut o32),
            Err(ShapeError)
        );
        // Shapes are checked.
        assert_eq!(
            fully_connected_i32(&layer, &[Block::ZERO; 0], &mut o32),
            Err(ShapeError)
        );
        assert_eq!(
            fully_connected_relu(&layer, &x, 0, &mut [Block::ZERO; 0]),
            Err(ShapeError)
        );
        let bad = LayerTensors {
            row_blocks: 0,
            ..layer
        };
        assert_eq!(
            fully_connected_i32(&bad, &[Block::ZERO; 0], &mut o32),
            Err(ShapeError)
        );
    }
}
