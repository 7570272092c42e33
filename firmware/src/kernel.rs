//! The int8 fully connected kernels: a dot product written for the auto-vectorizer, and the
//! two layer kinds of the network (int8 output with ReLU folded into the clamp, and int32
//! output on the shared Q scale).
//!
//! The weights are row-major `[out][in]` (`W x + b`), one contiguous row per output channel,
//! so that each output is one dot product of two contiguous `i8` slices. The dot product
//! keeps 16 independent `i32` lanes over `chunks_exact(16)`; each product of two `i8` is
//! formed in `i16` (it always fits: `|-128 * -128| = 16384`) and widened into its lane. LLVM
//! turns this into `SMULL`/`SADALP` on aarch64 NEON and `PMADDWD` on x86-64 SSE2, with no
//! bounds checks. Integer addition is associative, so the lane order cannot change a bit:
//! the result is the exact sum on every target (wrapping on overflow, which needs rows longer
//! than 131 072 and cannot happen within the firmware's capacities).
//!
//! Shapes are checked once per layer and reported as [`ShapeError`]; nothing here panics.

use crate::quant::multiply_by_quantized_multiplier;

/// Lanes of the dot product: 16 `i8` = one 128-bit NEON / SSE register.
pub const LANES: usize = 16;

/// The slices given to a kernel do not have the shapes it was told.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ShapeError;

/// `sum_j a[j] * b[j]` over the common length of `a` and `b`, exact (wrapping) in `i32`.
#[inline]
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
    /// Row-major `[rows][cols]` int8 weights.
    pub weights: &'a [i8],
    /// Per-channel `i32` bias with the input zero point folded in:
    /// `bias[c] - z_in * sum_j W[c][j]`.
    pub bias: &'a [i32],
    /// Per-channel Q31 multipliers.
    pub multiplier: &'a [i32],
    /// Per-channel shifts.
    pub shift: &'a [i8],
    /// Inputs per channel (columns of the weights).
    pub cols: usize,
}

impl<'a> LayerTensors<'a> {
    /// Checks the shapes against `input` and `out_len` and returns the number of rows.
    fn check(&self, input: &[i8], out_len: usize) -> Result<usize, ShapeError> {
        let rows = self.bias.len();
        let n = rows.checked_mul(self.cols).ok_or(ShapeError)?;
        if self.cols == 0
            || self.weights.len() != n
            || self.multiplier.len() != rows
            || self.shift.len() != rows
            || input.len() != self.cols
            || out_len != rows
        {
            return Err(ShapeError);
        }
        Ok(rows)
    }

    /// The rows with their requantization parameters, in channel order.
    fn channels(&self) -> impl Iterator<Item = (&'a [i8], i32, i32, i32)> + 'a {
        self.weights
            .chunks_exact(self.cols.max(1))
            .zip(self.bias)
            .zip(self.multiplier.iter().zip(self.shift))
            .map(|((row, &b), (&m, &s))| (row, b, m, i32::from(s)))
    }
}

/// A hidden layer: `out[c] = clamp(z_out + requant(bias[c] + W[c] . x), z_out, 127)`.
///
/// The lower bound `z_out` is the quantized real 0, so the clamp *is* the ReLU. `input` must
/// hold `cols` values and `out` one per channel.
pub fn fully_connected_relu_i8(
    layer: &LayerTensors<'_>,
    input: &[i8],
    out_zero_point: i8,
    out: &mut [i8],
) -> Result<(), ShapeError> {
    layer.check(input, out.len())?;
    let zp = i32::from(out_zero_point);
    for ((row, b, m, s), o) in layer.channels().zip(out.iter_mut()) {
        let acc = b.wrapping_add(dot_i8(row, input));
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
    input: &[i8],
    out: &mut [i32],
) -> Result<(), ShapeError> {
    layer.check(input, out.len())?;
    for ((row, b, m, s), o) in layer.channels().zip(out.iter_mut()) {
        let acc = b.wrapping_add(dot_i8(row, input));
        *o = multiply_by_quantized_multiplier(acc, m, s);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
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

    #[test]
    fn layers_by_hand() {
        // 2 channels of 3 inputs; multipliers 0.5 (2^30, 0) and 0.25 (2^30, -1).
        let w = [1i8, 2, 3, -1, -2, -3];
        let layer = LayerTensors {
            weights: &w,
            bias: &[10, -10],
            multiplier: &[1 << 30, 1 << 30],
            shift: &[0, -1],
            cols: 3,
        };
        let x = [4i8, 5, 6];
        // acc = 10 + 32 = 42 -> 21; -10 - 32 = -42 -> -10.5 -> -11 (away from zero)
        let mut o32 = [0i32; 2];
        fully_connected_i32(&layer, &x, &mut o32).unwrap();
        assert_eq!(o32, [21, -11]);
        // With z_out = -5: 21 - 5 = 16; -11 - 5 = -16 clamped to -5 (ReLU).
        let mut o8 = [0i8; 2];
        fully_connected_relu_i8(&layer, &x, -5, &mut o8).unwrap();
        assert_eq!(o8, [16, -5]);
        // Shapes are checked.
        assert_eq!(
            fully_connected_i32(&layer, &x[..2], &mut o32),
            Err(ShapeError)
        );
        assert_eq!(
            fully_connected_relu_i8(&layer, &x, 0, &mut o8[..1]),
            Err(ShapeError)
        );
        let bad = LayerTensors { cols: 0, ..layer };
        assert_eq!(fully_connected_i32(&bad, &[], &mut o32), Err(ShapeError));
    }
}
