//! Integer and fixed-point arithmetic of the int8 network: the one place where the quantization
//! scheme is defined, used by the firmware to run the network and by the host trainer to export
//! it.
//!
//! # The scheme
//!
//! A real value `r` is represented by an integer `q` with a *scale* `s > 0` and a *zero point*
//! `z`: `r = s * (q - z)`.
//!
//! | tensor | type | scale | zero point |
//! |---|---|---|---|
//! | weights of output channel `c` | `i8` in `[-127, 127]` | `s_w[c] = max_j abs(W[c][j]) / 127` (per channel, symmetric) | 0 |
//! | bias of channel `c` | `i32` | `s_in * s_w[c]` | 0 |
//! | activations (network input, ReLU outputs) | `i8` | calibrated, [`QuantParams::from_min_max`] | calibrated; `-128` for ReLU outputs |
//! | the heads' ReLU outputs in a file with [`ActivationWidth::I16`] heads | `i16` in `[0, 32767]` | calibrated `max / 32767`, [`QuantParams::from_max_i16`] | 0 (symmetric) |
//! | head outputs (V and every A_d) | `i32` | the shared `q_scale` | 0 |
//!
//! A fully connected layer accumulates `acc[c] = bias[c] + sum_j W[c][j] * (x[j] - z_in)` in
//! `i32` (the firmware folds `- z_in * sum_j W[c][j]` into the bias when it loads a file), then
//! *requantizes* it to the output scale: `q_out = z_out + acc * (s_in * s_w[c] / s_out)`. The
//! real factor `s_in * s_w[c] / s_out` is stored as a Q31 multiplier `m` and a power-of-two
//! `shift` ([`quantize_multiplier`]), and applied with integer operations only
//! ([`multiply_by_quantized_multiplier`]), the scheme of gemmlowp and TensorFlow Lite Micro
//! (the reference "double rounding" variant). Every function here gives the same bits on every
//! target: integer arithmetic is exact, and the few float operations are single IEEE 754
//! operations (no fused multiply-add, no library functions) with rounding done by hand.
//!
//! Nothing here panics, whatever the input: shapes are checked and reported as [`QuantError`].

use serde::{Deserialize, Serialize};

/// Smallest requantization shift the firmware accepts: with a multiplier in `[2^30, 2^31)`,
/// real factors down to `2^-32`.
pub const MIN_SHIFT: i32 = -31;

/// Largest requantization shift the firmware accepts (a left shift of 30 bits).
pub const MAX_SHIFT: i32 = 30;

/// Smallest non-zero Q31 multiplier: `2^30`, that is 0.5. Multipliers are normalised into
/// `[2^30, 2^31)`; zero is the only other valid multiplier (a real factor below `2^-32`).
pub const MIN_MULTIPLIER: i32 = 1 << 30;

/// Largest magnitude of a quantized weight: weights are symmetric in `[-127, 127]` so that
/// `-W` is representable and products fit an `i16`.
pub const WEIGHT_MAX: i8 = 127;

/// Why a quantization helper refused its input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QuantError {
    /// A value was NaN or infinite.
    NotFinite,
    /// A scale or real multiplier was negative or zero where a positive one is needed.
    NotPositive,
    /// A value does not fit its integer type (a real multiplier `>= 2^30`, a bias beyond
    /// `i32`).
    OutOfRange,
    /// Slice lengths do not match the stated shape (or a dimension is zero).
    LengthMismatch,
}

impl core::fmt::Display for QuantError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            QuantError::NotFinite => "a value is NaN or infinite",
            QuantError::NotPositive => "a scale or multiplier is not positive",
            QuantError::OutOfRange => "a value does not fit its integer type",
            QuantError::LengthMismatch => "slice lengths do not match the shape",
        })
    }
}

impl core::error::Error for QuantError {}

/// Splits a positive real factor into a Q31 multiplier and a shift:
/// `real ~= m * 2^shift / 2^31` with `m` in `[2^30, 2^31)`.
///
/// This is TensorFlow Lite's `QuantizeMultiplier`: `real = q * 2^shift` with `q` in
/// `[0.5, 1)` (`frexp`), `m = round(q * 2^31)` (half away from zero), and if rounding reaches
/// `2^31` it becomes `2^30` with `shift + 1`. The computation is done on the bits of the
/// `f64`, in integers, so it is exact and identical everywhere.
///
/// * `real == 0` (or a factor below `2^-32`, i.e. `shift < MIN_SHIFT`) gives `(0, 0)`: the
///   output is then always 0, as in TFLM.
/// * `real >= 2^30` (`shift > MAX_SHIFT`) is [`QuantError::OutOfRange`] (TFLM saturates it
///   silently).
/// * negative, NaN or infinite inputs are errors.
///
/// ```
/// use robocluster_firmware::quant::quantize_multiplier;
/// assert_eq!(quantize_multiplier(0.5), Ok((1 << 30, 0)));
/// assert_eq!(quantize_multiplier(0.25), Ok((1 << 30, -1)));
/// assert_eq!(quantize_multiplier(1.0), Ok((1 << 30, 1)));
/// ```
pub fn quantize_multiplier(real: f64) -> Result<(i32, i32), QuantError> {
    if !real.is_finite() {
        return Err(QuantError::NotFinite);
    }
    if real < 0.0 {
        return Err(QuantError::NotPositive);
    }
    let bits = real.to_bits();
    let biased = ((bits >> 52) & 0x7ff) as i32;
    if biased == 0 {
        // Zero or subnormal (below 2^-1022): far below 2^-32.
        return Ok((0, 0));
    }
    // real = mant * 2^(biased - 1075) with mant in [2^52, 2^53), so
    // real = (mant / 2^53) * 2^(biased - 1022) and q = mant / 2^53 is in [0.5, 1).
    let mant = (bits & ((1u64 << 52) - 1)) | (1u64 << 52);
    let mut shift = biased - 1022;
    // round(q * 2^31) = round(mant / 2^22), half away from zero (mant is positive).
    let mut m = (mant + (1u64 << 21)) >> 22;
    if m == 1u64 << 31 {
        m >>= 1;
        shift += 1;
    }
    if shift < MIN_SHIFT {
        return Ok((0, 0));
    }
    if shift > MAX_SHIFT {
        return Err(QuantError::OutOfRange);
    }
    // m is in [2^30, 2^31) here.
    i32::try_from(m)
        .map(|m| (m, shift))
        .map_err(|_| QuantError::OutOfRange)
}

/// The real factor a `(multiplier, shift)` pair stands for: `m * 2^shift / 2^31` (for tests,
/// reports and the dequantized view; never used by the integer path).
pub fn multiplier_to_real(multiplier: i32, shift: i32) -> f64 {
    let mut r = f64::from(multiplier) / 2_147_483_648.0;
    let mut s = shift.clamp(-1000, 1000);
    while s > 0 {
        r *= 2.0;
        s -= 1;
    }
    while s < 0 {
        r *= 0.5;
        s += 1;
    }
    r
}

/// `round(a * b / 2^31)` with ties toward `+inf`, saturating the one overflowing case
/// (`a == b == i32::MIN`) to `i32::MAX`.
///
/// Bit-exact with gemmlowp's `SaturatingRoundingDoublingHighMul` (and so with TFLM and with
/// the aarch64 `SQRDMULH` instruction): the 64-bit product gets a nudge of `2^30` (or
/// `1 - 2^30` if negative) and is divided by `2^31` truncating toward zero, which is
/// `floor(a * b / 2^31 + 1/2)`. For example `(-101) * 0.5 = -50.5` gives `-50`, and
/// `101 * 0.5 = 50.5` gives `51`.
pub fn saturating_rounding_doubling_high_mul(a: i32, b: i32) -> i32 {
    if a == i32::MIN && b == i32::MIN {
        return i32::MAX;
    }
    let ab = i64::from(a) * i64::from(b);
    let nudge: i64 = if ab >= 0 { 1 << 30 } else { 1 - (1 << 30) };
    // |ab| < 2^62, so the sum does not overflow and the quotient fits an i32.
    let q = (ab + nudge) / (1i64 << 31);
    q.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32
}

/// `round(x / 2^exponent)`, ties away from zero (gemmlowp's `RoundingDivideByPOT`).
///
/// `exponent` is clamped into `[0, 31]`. For example `-50 / 4 = -12.5` gives `-13`,
/// `50 / 4 = 12.5` gives `13`, and `-51 / 4 = -12.75` gives `-13`.
pub fn rounding_divide_by_pot(x: i32, exponent: i32) -> i32 {
    let e = exponent.clamp(0, 31) as u32;
    let x = i64::from(x);
    let mask = (1i64 << e) - 1;
    let remainder = x & mask;
    let threshold = (mask >> 1) + i64::from(x < 0);
    let q = (x >> e) + i64::from(remainder > threshold);
    // |q| <= 2^31 / 2^e rounded: fits an i32 for every e in [0, 31].
    q.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32
}

/// Applies a quantized multiplier to an accumulator: `round(acc * m * 2^shift / 2^31)`.
///
/// TFLM's reference `MultiplyByQuantizedMultiplier` (double rounding): a left shift by
/// `max(shift, 0)`, then [`saturating_rounding_doubling_high_mul`] by `m` (ties toward
/// `+inf`), then [`rounding_divide_by_pot`] by `max(-shift, 0)` (ties away from zero).
///
/// Defined for every input, so that it can never panic: `shift` is clamped into
/// `[MIN_SHIFT, MAX_SHIFT]` (the loader rejects files outside it, so a loaded model never
/// relies on the clamp), and the left shift saturates to the `i32` range (where TFLM would
/// overflow).
///
/// ```
/// use robocluster_firmware::quant::multiply_by_quantized_multiplier as mbqm;
/// // 0.5 = (2^30, 0); 0.125 = (2^30, -2)
/// assert_eq!(mbqm(101, 1 << 30, 0), 51);
/// assert_eq!(mbqm(-102, 1 << 30, -2), -13);
/// ```
pub fn multiply_by_quantized_multiplier(acc: i32, multiplier: i32, shift: i32) -> i32 {
    let shift = shift.clamp(MIN_SHIFT, MAX_SHIFT);
    let left = shift.max(0) as u32;
    let right = (-shift).max(0);
    let shifted = (i64::from(acc) << left).clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
    rounding_divide_by_pot(
        saturating_rounding_doubling_high_mul(shifted, multiplier),
        right,
    )
}

/// Rounds to the nearest integer, ties away from zero, saturating to the `i64` range; NaN
/// gives 0.
///
/// Plain IEEE operations only (a truncating cast and one exact subtraction), so the same bits
/// on every target without `libm`: for `|x| < 2^23` the fraction `x - trunc(x)` is exact
/// (Sterbenz), above that every `f32` is an integer.
pub fn round_f32(x: f32) -> i64 {
    let t = x as i64; // truncates toward zero, saturates, NaN -> 0
    let frac = x - t as f32;
    if frac >= 0.5 {
        t.saturating_add(1)
    } else if frac <= -0.5 {
        t.saturating_sub(1)
    } else {
        t
    }
}

/// [`round_f32`] for `f64` (ties away from zero, saturating, NaN gives 0).
pub fn round_f64(x: f64) -> i64 {
    let t = x as i64;
    let frac = x - t as f64;
    if frac >= 0.5 {
        t.saturating_add(1)
    } else if frac <= -0.5 {
        t.saturating_sub(1)
    } else {
        t
    }
}

/// `true` if `s` can be a scale: finite, positive and normal (no subnormal, whose reciprocal
/// overflows).
pub fn is_valid_scale(s: f32) -> bool {
    s.is_finite() && s >= f32::MIN_POSITIVE
}

/// The integer type of an activation tensor: `i8` (asymmetric, any zero point) or `i16`
/// (symmetric, zero point 0: TensorFlow Lite Micro's "16x8" activations, where the weights
/// stay `i8`).
///
/// A weight file says which one its heads' hidden layers use (format version 2); the trunk
/// and the network input are always `i8`. On the wire it is one byte, the number of bits.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum ActivationWidth {
    /// `i8` activations: 256 codes over the calibrated range.
    #[default]
    I8,
    /// `i16` activations: 32 768 codes over `[0, max]` of a ReLU output, 128 times finer
    /// than `i8`; the layers reading them multiply `i16 x i8` into `i32`.
    I16,
}

impl ActivationWidth {
    /// Bits of one activation: 8 or 16 (the byte written in the file).
    pub const fn bits(self) -> u8 {
        match self {
            ActivationWidth::I8 => 8,
            ActivationWidth::I16 => 16,
        }
    }

    /// The width of `bits` (8 or 16), `None` for any other value.
    pub const fn from_bits(bits: u8) -> Option<Self> {
        match bits {
            8 => Some(ActivationWidth::I8),
            16 => Some(ActivationWidth::I16),
            _ => None,
        }
    }

    /// Largest code of a ReLU output of this width: 127 or 32 767.
    pub const fn max_code(self) -> i32 {
        match self {
            ActivationWidth::I8 => i8::MAX as i32,
            ActivationWidth::I16 => i16::MAX as i32,
        }
    }
}

impl core::fmt::Display for ActivationWidth {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "int{}", self.bits())
    }
}

/// The scale and zero point of an activation tensor: `real = scale * (q - zero_point)`.
///
/// On the wire it is an `f32` (4 bytes, little-endian) then an `i8` (1 byte).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct QuantParams {
    /// Real value of one quantization step; finite, positive, normal.
    pub scale: f32,
    /// The integer that represents the real value 0.
    pub zero_point: i8,
}

impl QuantParams {
    /// Asymmetric int8 parameters covering a calibrated range `[min, max]`, TFLite's choice.
    ///
    /// The range is first widened to contain 0 (so that 0, the ReLU floor and the padding
    /// value, is exact), then `scale = (max - min) / 255` and
    /// `zero_point = round(-128 - min / scale)`. A ReLU output (`min = 0`) gets
    /// `zero_point = -128` and uses all 256 codes for `[0, max]`. A degenerate range (all
    /// zeros) gets `scale = 1`, `zero_point = -128`.
    pub fn from_min_max(min: f32, max: f32) -> Result<Self, QuantError> {
        if !min.is_finite() || !max.is_finite() {
            return Err(QuantError::NotFinite);
        }
        let lo = min.min(0.0);
        let hi = max.max(0.0);
        let scale = (hi - lo) / 255.0;
        if !is_valid_scale(scale) {
            return Ok(QuantParams {
                scale: 1.0,
                zero_point: -128,
            });
        }
        let zp = round_f32(-128.0 - lo / scale).clamp(-128, 127) as i8;
        Ok(QuantParams {
            scale,
            zero_point: zp,
        })
    }

    /// Symmetric `i16` parameters of a ReLU output calibrated to `[0, max]`:
    /// `scale = max / 32767`, zero point 0 ([`ActivationWidth::I16`]). A degenerate range
    /// (all zeros) gets `scale = 1`.
    pub fn from_max_i16(max: f32) -> Result<Self, QuantError> {
        if !max.is_finite() {
            return Err(QuantError::NotFinite);
        }
        let scale = max.max(0.0) / 32767.0;
        Ok(QuantParams {
            scale: if is_valid_scale(scale) { scale } else { 1.0 },
            zero_point: 0,
        })
    }

    /// `clamp(round(x / scale) + zero_point, -128, 127)`, ties away from zero (NaN maps to
    /// the zero point). One IEEE division: the same bits on every target.
    pub fn quantize(&self, x: f32) -> i8 {
        let q = round_f32(x / self.scale).saturating_add(i64::from(self.zero_point));
        q.clamp(-128, 127) as i8
    }

    /// `scale * (q - zero_point)`.
    pub fn dequantize(&self, q: i8) -> f32 {
        self.scale * (i32::from(q) - i32::from(self.zero_point)) as f32
    }
}

/// The symmetric scale of one output channel's weights: `max_j |w[j]| / 127`, or 1 for an
/// all-zero row (or one whose scale would be subnormal). Non-finite weights are ignored.
pub fn weight_scale(row: &[f32]) -> f32 {
    let max_abs = row
        .iter()
        .filter(|w| w.is_finite())
        .fold(0.0f32, |m, w| m.max(w.abs()));
    let s = max_abs / f32::from(WEIGHT_MAX);
    if is_valid_scale(s) {
        s
    } else {
        1.0
    }
}

/// One weight on its channel's scale: `clamp(round(w / scale), -127, 127)`, ties away from
/// zero (NaN gives 0).
pub fn quantize_weight(w: f32, scale: f32) -> i8 {
    round_f32(w / scale).clamp(-i64::from(WEIGHT_MAX), i64::from(WEIGHT_MAX)) as i8
}

/// Symmetric per-output-channel quantization of a row-major `[rows][cols]` weight matrix.
///
/// For each row `c`: `scales[c] = max_j |w[c][j]| / 127` ([`weight_scale`]) and
/// `out[c][j] = clamp(round(w[c][j] / scales[c]), -127, 127)` ([`quantize_weight`]). An
/// all-zero row (or one whose scale would be subnormal) gets scale 1 and zero weights.
///
/// `weights` and `out` must hold `rows * cols` values, `scales` `rows`; `cols > 0`.
pub fn quantize_weights_per_channel(
    weights: &[f32],
    rows: usize,
    cols: usize,
    out: &mut [i8],
    scales: &mut [f32],
) -> Result<(), QuantError> {
    let n = rows.checked_mul(cols).ok_or(QuantError::LengthMismatch)?;
    if cols == 0 || weights.len() != n || out.len() != n || scales.len() != rows {
        return Err(QuantError::LengthMismatch);
    }
    if weights.iter().any(|w| !w.is_finite()) {
        return Err(QuantError::NotFinite);
    }
    for ((row, qrow), scale) in weights
        .chunks_exact(cols)
        .zip(out.chunks_exact_mut(cols))
        .zip(scales.iter_mut())
    {
        let s = weight_scale(row);
        *scale = s;
        for (q, &w) in qrow.iter_mut().zip(row) {
            *q = quantize_weight(w, s);
        }
    }
    Ok(())
}

/// Quantizes biases to `i32` at the accumulator scale `input_scale * weight_scales[c]`:
/// `out[c] = round(bias[c] / (input_scale * weight_scales[c]))` (in `f64`, ties away from
/// zero). A bias beyond the `i32` range is [`QuantError::OutOfRange`].
pub fn quantize_bias(
    bias: &[f32],
    input_scale: f32,
    weight_scales: &[f32],
    out: &mut [i32],
) -> Result<(), QuantError> {
    if bias.len() != weight_scales.len() || bias.len() != out.len() {
        return Err(QuantError::LengthMismatch);
    }
    if !is_valid_scale(input_scale) {
        return Err(QuantError::NotPositive);
    }
    for ((&b, &sw), q) in bias.iter().zip(weight_scales).zip(out.iter_mut()) {
        if !b.is_finite() {
            return Err(QuantError::NotFinite);
        }
        if !is_valid_scale(sw) {
            return Err(QuantError::NotPositive);
        }
        let r = round_f64(f64::from(b) / (f64::from(input_scale) * f64::from(sw)));
        *q = i32::try_from(r).map_err(|_| QuantError::OutOfRange)?;
    }
    Ok(())
}

/// Per-channel requantization parameters of a layer: for each channel `c`,
/// [`quantize_multiplier`] of `input_scale * weight_scales[c] / output_scale` (in `f64`).
///
/// `multipliers` and `shifts` must have the length of `weight_scales`.
pub fn requantize_multipliers(
    input_scale: f32,
    weight_scales: &[f32],
    output_scale: f32,
    multipliers: &mut [i32],
    shifts: &mut [i8],
) -> Result<(), QuantError> {
    if weight_scales.len() != multipliers.len() || weight_scales.len() != shifts.len() {
        return Err(QuantError::LengthMismatch);
    }
    if !is_valid_scale(input_scale) || !is_valid_scale(output_scale) {
        return Err(QuantError::NotPositive);
    }
    for ((&sw, m), s) in weight_scales
        .iter()
        .zip(multipliers.iter_mut())
        .zip(shifts.iter_mut())
    {
        if !is_valid_scale(sw) {
            return Err(QuantError::NotPositive);
        }
        let real = f64::from(input_scale) * f64::from(sw) / f64::from(output_scale);
        let (mm, ss) = quantize_multiplier(real)?;
        *m = mm;
        // ss is in [MIN_SHIFT, MAX_SHIFT], which fits an i8.
        *s = i8::try_from(ss).map_err(|_| QuantError::OutOfRange)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multiplier_of_simple_fractions() {
        assert_eq!(quantize_multiplier(0.5), Ok((1 << 30, 0)));
        assert_eq!(quantize_multiplier(0.25), Ok((1 << 30, -1)));
        assert_eq!(quantize_multiplier(1.0), Ok((1 << 30, 1)));
        assert_eq!(quantize_multiplier(0.75), Ok((3 << 29, 0)));
        // 1/3 = (2/3) * 2^-1; round(2/3 * 2^31) = round(1431655765.33) = 1431655765.
        assert_eq!(quantize_multiplier(1.0 / 3.0), Ok((1_431_655_765, -1)));
        // 0.1 = 0.8 * 2^-3; round(0.8 * 2^31) = round(1717986918.4) = 1717986918.
        assert_eq!(quantize_multiplier(0.1), Ok((1_717_986_918, -3)));
    }

    #[test]
    fn multiplier_rounding_up_to_two_pow_31_renormalises() {
        // Just below 1.0: q * 2^31 rounds to 2^31, so it becomes 2^30 with shift + 1.
        let real = 1.0 - 1e-12;
        assert_eq!(quantize_multiplier(real), Ok((1 << 30, 1)));
    }

    #[test]
    fn multiplier_edge_cases() {
        assert_eq!(quantize_multiplier(0.0), Ok((0, 0)));
        // 2^-33 -> shift -32 < MIN_SHIFT -> zero, as TFLM.
        assert_eq!(quantize_multiplier(1.0 / 8_589_934_592.0), Ok((0, 0)));
        // 2^-32 -> (2^30, -31): the smallest representable factor.
        assert_eq!(
            quantize_multiplier(1.0 / 4_294_967_296.0),
            Ok((1 << 30, -31))
        );
        // 2^29 -> (2^30, 30): the largest shift.
        assert_eq!(quantize_multiplier(536_870_912.0), Ok((1 << 30, 30)));
        assert_eq!(
            quantize_multiplier(1_073_741_824.0),
            Err(QuantError::OutOfRange)
        );
        assert_eq!(quantize_multiplier(-0.5), Err(QuantError::NotPositive));
        assert_eq!(quantize_multiplier(f64::NAN), Err(QuantError::NotFinite));
        assert_eq!(
            quantize_multiplier(f64::INFINITY),
            Err(QuantError::NotFinite)
        );
        assert_eq!(quantize_multiplier(f64::MIN_POSITIVE / 4.0), Ok((0, 0)));
    }

    #[test]
    fn multiplier_round_trips_within_half_an_ulp_of_q31() {
        for &r in &[0.3, 0.001234, 0.9999, 1.5, 123.456, 7.0e-8] {
            let (m, s) = quantize_multiplier(r).unwrap();
            assert!((MIN_MULTIPLIER..=i32::MAX).contains(&m));
            let back = multiplier_to_real(m, s);
            assert!(
                ((back - r) / r).abs() <= 1.0 / (1u64 << 30) as f64,
                "{r} -> {back}"
            );
        }
    }

    #[test]
    fn doubling_high_mul_rounds_half_up_and_saturates() {
        let half = 1 << 30; // 0.5 in Q31
        assert_eq!(saturating_rounding_doubling_high_mul(100, half), 50);
        assert_eq!(saturating_rounding_doubling_high_mul(101, half), 51); // 50.5 -> 51
        assert_eq!(saturating_rounding_doubling_high_mul(-101, half), -50); // -50.5 -> -50
        assert_eq!(saturating_rounding_doubling_high_mul(-103, half), -51); // -51.5 -> -51
        assert_eq!(saturating_rounding_doubling_high_mul(-1, half), 0); // -0.5 -> 0
        assert_eq!(saturating_rounding_doubling_high_mul(1, half), 1); // 0.5 -> 1
        assert_eq!(
            saturating_rounding_doubling_high_mul(i32::MIN, i32::MIN),
            i32::MAX
        );
        // i32::MIN * (2^31 - 1) / 2^31 = -(2^31 - 1).
        assert_eq!(
            saturating_rounding_doubling_high_mul(i32::MIN, i32::MAX),
            -i32::MAX
        );
        assert_eq!(
            saturating_rounding_doubling_high_mul(i32::MAX, i32::MAX),
            i32::MAX - 1
        );
    }

    #[test]
    fn divide_by_pot_rounds_half_away_from_zero() {
        assert_eq!(rounding_divide_by_pot(50, 2), 13); // 12.5
        assert_eq!(rounding_divide_by_pot(-50, 2), -13); // -12.5
        assert_eq!(rounding_divide_by_pot(-51, 2), -13); // -12.75
        assert_eq!(rounding_divide_by_pot(-49, 2), -12); // -12.25
        assert_eq!(rounding_divide_by_pot(7, 0), 7);
        assert_eq!(rounding_divide_by_pot(-1, 1), -1); // -0.5 -> -1
        assert_eq!(rounding_divide_by_pot(1, 1), 1); // 0.5 -> 1
        assert_eq!(rounding_divide_by_pot(i32::MIN, 31), -1);
        assert_eq!(rounding_divide_by_pot(i32::MAX, 31), 1);
        assert_eq!(rounding_divide_by_pot(i32::MAX, 99), 1); // clamped to 31
        assert_eq!(rounding_divide_by_pot(5, -3), 5); // clamped to 0
    }

    #[test]
    fn multiply_by_quantized_multiplier_by_hand() {
        let half = 1 << 30;
        // 0.5
        assert_eq!(multiply_by_quantized_multiplier(101, half, 0), 51);
        assert_eq!(multiply_by_quantized_multiplier(-101, half, 0), -50);
        // 0.25: high mul gives -50, then -50 / 2 = -25 (no tie); real -25.25.
        assert_eq!(multiply_by_quantized_multiplier(-101, half, -1), -25);
        // 0.125: high mul -51, then -51 / 4 = -12.75 -> -13.
        assert_eq!(multiply_by_quantized_multiplier(-102, half, -2), -13);
        // 0.125 of -100: high mul -50, -50 / 4 = -12.5 -> -13 (away from zero).
        assert_eq!(multiply_by_quantized_multiplier(-100, half, -2), -13);
        // 1.0 = (2^30, 1): identity.
        assert_eq!(multiply_by_quantized_multiplier(-12345, half, 1), -12345);
        // 3.0 = (3 * 2^29, 2): 7 * 3 = 21.
        assert_eq!(multiply_by_quantized_multiplier(7, 3 << 29, 2), 21);
        // 1/3 of 300 = 100.
        let (m, s) = quantize_multiplier(1.0 / 3.0).unwrap();
        assert_eq!(multiply_by_quantized_multiplier(300, m, s), 100);
        assert_eq!(multiply_by_quantized_multiplier(-300, m, s), -100);
        assert_eq!(multiply_by_quantized_multiplier(0, m, s), 0);
    }

    #[test]
    fn multiply_by_quantized_multiplier_saturates_instead_of_overflowing() {
        // 2^29 << 3 saturates to 2^31 - 1 before the (0.5) multiply.
        assert_eq!(
            multiply_by_quantized_multiplier(1 << 29, 1 << 30, 3),
            1 << 30
        );
        assert_eq!(
            multiply_by_quantized_multiplier(i32::MIN, i32::MAX, 30),
            -i32::MAX
        );
        assert_eq!(
            multiply_by_quantized_multiplier(i32::MAX, i32::MAX, 30),
            i32::MAX - 1
        );
        // Out-of-range shifts are clamped, never a panic.
        assert_eq!(
            multiply_by_quantized_multiplier(1000, 1 << 30, -500),
            multiply_by_quantized_multiplier(1000, 1 << 30, MIN_SHIFT)
        );
        assert_eq!(
            multiply_by_quantized_multiplier(1000, 1 << 30, 500),
            i32::MAX / 2 + 1
        );
    }

    #[test]
    fn rounding_of_floats_is_half_away_from_zero() {
        assert_eq!(round_f32(0.5), 1);
        assert_eq!(round_f32(-0.5), -1);
        assert_eq!(round_f32(1.5), 2);
        assert_eq!(round_f32(-2.5), -3);
        assert_eq!(round_f32(0.49999997), 0);
        assert_eq!(round_f32(-0.49999997), 0);
        assert_eq!(round_f32(8_388_609.0), 8_388_609);
        assert_eq!(round_f32(f32::NAN), 0);
        assert_eq!(round_f32(f32::INFINITY), i64::MAX);
        assert_eq!(round_f32(f32::NEG_INFINITY), i64::MIN);
        assert_eq!(round_f64(-2.5), -3);
        assert_eq!(round_f64(2.4999999), 2);
    }

    #[test]
    fn activation_params_from_min_max() {
        // ReLU output in [0, 255/64]: scale 1/64, zero point -128 (binary-exact values).
        let p = QuantParams::from_min_max(0.0, 3.984375).unwrap();
        assert_eq!(
            p,
            QuantParams {
                scale: 0.015625,
                zero_point: -128
            }
        );
        assert_eq!(p.quantize(0.0), -128);
        assert_eq!(p.quantize(3.984375), 127);
        assert_eq!(p.quantize(1.0), -64); // 64 - 128
        assert_eq!(p.quantize(0.0078125), -127); // 0.5 step -> 1 (away from zero)
        assert_eq!(p.quantize(-5.0), -128);
        assert_eq!(p.quantize(1e9), 127);
        assert_eq!(p.quantize(f32::NAN), -128);
        // [-8, 7.9375]: scale 1/16, zero point round(-128 + 128) = 0.
        let p = QuantParams::from_min_max(-8.0, 7.9375).unwrap();
        assert_eq!(
            p,
            QuantParams {
                scale: 0.0625,
                zero_point: 0
            }
        );
        // [-1/16, 15.875]: scale 1/16, zero point -127.
        let p = QuantParams::from_min_max(-0.0625, 15.875).unwrap();
        assert_eq!(
            p,
            QuantParams {
                scale: 0.0625,
                zero_point: -127
            }
        );
        assert_eq!(p.quantize(-0.0625), -128);
        assert_eq!(p.quantize(-0.03125), -128); // -0.5 step -> -1
                                                // A range not containing 0 is widened to contain it.
        let p = QuantParams::from_min_max(1.0, 3.984375).unwrap();
        assert_eq!(
            p,
            QuantParams {
                scale: 0.015625,
                zero_point: -128
            }
        );
        // Degenerate.
        assert_eq!(
            QuantParams::from_min_max(0.0, 0.0),
            Ok(QuantParams {
                scale: 1.0,
                zero_point: -128
            })
        );
        assert_eq!(
            QuantParams::from_min_max(f32::NAN, 1.0),
            Err(QuantError::NotFinite)
        );
        let p = QuantParams {
            scale: 0.5,
            zero_point: 3,
        };
        assert_eq!(p.dequantize(7), 2.0);
        assert_eq!(p.quantize(-0.25), 2); // -0.5 -> -1, + 3
    }

    #[test]
    fn int16_parameters_by_hand() {
        // [0, 32767 / 64]: scale exactly 1/64, zero point 0.
        let p = QuantParams::from_max_i16(32767.0 / 64.0).unwrap();
        assert_eq!(
            p,
            QuantParams {
                scale: 0.015625,
                zero_point: 0
            }
        );
        // A negative maximum (no positive ReLU output) is the degenerate range.
        assert_eq!(QuantParams::from_max_i16(-1.0).map(|p| p.scale), Ok(1.0));
        assert_eq!(QuantParams::from_max_i16(0.0).map(|p| p.scale), Ok(1.0));
        assert_eq!(
            QuantParams::from_max_i16(f32::INFINITY),
            Err(QuantError::NotFinite)
        );
        for w in [ActivationWidth::I8, ActivationWidth::I16] {
            assert_eq!(ActivationWidth::from_bits(w.bits()), Some(w));
        }
        assert_eq!(ActivationWidth::from_bits(12), None);
        assert_eq!(ActivationWidth::I16.max_code(), 32767);
        assert_eq!(ActivationWidth::I8.max_code(), 127);
        assert_eq!(ActivationWidth::default(), ActivationWidth::I8);
    }

    #[test]
    fn per_channel_weights_by_hand() {
        let w = [
            0.9921875,
            -0.49609375,
            0.0, // row 0: max 127/128 -> scale 1/128
            0.0,
            0.0,
            0.0, // row 1: all zero -> scale 1
            -1.984375,
            0.015625,
            0.78125, // row 2: max 127/64 -> scale 1/64
        ];
        let mut q = [0i8; 9];
        let mut s = [0f32; 3];
        quantize_weights_per_channel(&w, 3, 3, &mut q, &mut s).unwrap();
        assert_eq!(s, [0.0078125, 1.0, 0.015625]);
        // -0.49609375 * 128 = -63.5 -> -64 (away from zero); 0.015625 * 64 = 1; 0.78125 * 64 = 50.
        assert_eq!(q, [127, -64, 0, 0, 0, 0, -127, 1, 50]);
        assert_eq!(
            quantize_weights_per_channel(&w, 3, 2, &mut q, &mut s),
            Err(QuantError::LengthMismatch)
        );
        assert_eq!(
            quantize_weights_per_channel(&[], 0, 0, &mut [], &mut []),
            Err(QuantError::LengthMismatch)
        );
        assert_eq!(
            quantize_weights_per_channel(&[f32::NAN], 1, 1, &mut [0], &mut [0.0]),
            Err(QuantError::NotFinite)
        );
    }

    #[test]
    fn bias_and_multipliers_by_hand() {
        let mut b = [0i32; 3];
        // s_in = 0.5, s_w = [1/128, 0.25, 2]: bias scales 1/256, 0.125, 1.
        quantize_bias(
            &[0.78125, -0.1875, 2.5],
            0.5,
            &[0.0078125, 0.25, 2.0],
            &mut b,
        )
        .unwrap();
        // 0.78125 * 256 = 200; -0.1875 / 0.125 = -1.5 -> -2; 2.5 -> 3.
        assert_eq!(b, [200, -2, 3]);
        assert_eq!(
            quantize_bias(&[1e30], 1.0, &[1.0], &mut b[..1]),
            Err(QuantError::OutOfRange)
        );
        let mut m = [0i32; 2];
        let mut s = [0i8; 2];
        // real = 0.5 * [0.25, 3] / 0.25 = [0.5, 6].
        requantize_multipliers(0.5, &[0.25, 3.0], 0.25, &mut m, &mut s).unwrap();
        assert_eq!((m, s), ([1 << 30, 3 << 29], [0, 3]));
        assert_eq!(
            requantize_multipliers(0.0, &[1.0, 1.0], 1.0, &mut m, &mut s),
            Err(QuantError::NotPositive)
        );
    }
}
