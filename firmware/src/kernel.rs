//! The int8 fully connected kernels: a dot product written for the auto-vectorizer, and the
//! two layer kinds of the network (int8 output with ReLU folded into the clamp, and int32
//! output on the shared Q scale).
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
//! Shapes are checked once per layer and reported as [`ShapeError`]; nothing here panics.

use crate::quant::multiply_by_quantized_multiplier;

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
    /// Checks the shapes against `input` (blocks) and the output's length.
    fn check(&self, input: &[Block], out_len: usize, expected: usize) -> Result<(), ShapeError> {
        let rows = self.bias.len();
        let n = rows.checked_mul(self.row_blocks).ok_or(ShapeError)?;
        if self.row_blocks == 0
            || self.weights.len() != n
            || self.multiplier.len() != rows
            || self.shift.len() != rows
            || input.len() != self.row_blocks
            || out_len != expected
        {
            return Err(ShapeError);
        }
        Ok(())
    }

    /// The rows with their requantization parameters, in channel order.
    fn channels(&self) -> impl Iterator<Item = (&'a [Block], i32, i32, i32)> + 'a {
        self.weights
            .chunks_exact(self.row_blocks.max(1))
            .zip(self.bias)
            .zip(self.multiplier.iter().zip(self.shift))
            .map(|((row, &b), (&m, &s))| (row, b, m, i32::from(s)))
    }
}

/// The slices given to a kernel do not have the shapes it was told.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ShapeError;

/// A hidden layer: `out[c] = clamp(z_out + requant(bias[c] + W[c] . x), z_out, 127)`.
///
/// The lower bound `z_out` is the quantized real 0, so the clamp *is* the ReLU. `input` must
/// hold `row_blocks` blocks and `out` `ceil(rows / 16)` blocks; the padding lanes of `out` are
/// left as they were.
pub fn fully_connected_relu_i8(
    layer: &LayerTensors<'_>,
    input: &[Block],
    out_zero_point: i8,
    out: &mut [Block],
) -> Result<(), ShapeError> {
    layer.check(input, out.len(), blocks_for(layer.bias.len()))?;
    let zp = i32::from(out_zero_point);
    for ((row, b, m, s), o) in layer.channels().zip(lanes_mut(out)) {
        let acc = b.wrapping_add(dot_blocks(row, input));
        let q = multiply_by_quantized_multiplier(acc, m, s).saturating_add(zp);
        // zp >= -128 and the clamp keeps the value in [zp, 127]: it fits an i8.
        *o = q.clamp(zp, 127) as i8;
    }
    Ok(())
}

/// An output layer: `out[c] = requant(bias[c] + W[c] . x)` as `i32` on the shared Q scale
/// (zero point 0, no clamp).
pub fn fully_connected_i32(
    layer: &LayerTensors<'_>,
    input: &[Block],
    out: &mut [i32],
) -> Result<(), ShapeError> {
    layer.check(input, out.len(), layer.bias.len())?;
    for ((row, b, m, s), o) in layer.channels().zip(out.iter_mut()) {
        let acc = b.wrapping_add(dot_blocks(row, input));
        *o = multiply_by_quantized_multiplier(acc, m, s);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;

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
        let mut s: u32 = 12345;
        for (x, y) in a.iter_mut().zip(b.iter_mut()) {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            *x = (s >> 24) as i8;
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            *y = (s >> 24) as i8;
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
        let mut g: u32 = 777;
        let mut v = [0i8; 96];
        for x in v.iter_mut() {
            g = g.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            *x = (g >> 24) as i8;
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
        fully_connected_relu_i8(&layer, &x, -5, &mut o8).unwrap();
        assert_eq!(o8[0].0[..3], [16, -5, 7]);
        // Shapes are checked.
        assert_eq!(fully_connected_i32(&layer, &[], &mut o32), Err(ShapeError));
        assert_eq!(
            fully_connected_relu_i8(&layer, &x, 0, &mut []),
            Err(ShapeError)
        );
        let bad = LayerTensors {
            row_blocks: 0,
            ..layer
        };
        assert_eq!(fully_connected_i32(&bad, &[], &mut o32), Err(ShapeError));
    }
}
