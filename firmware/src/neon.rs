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
//! Four rows share each load of the activations, with four accumulators; their sums come
//! out of three `ADDP`, and the four are requantized together ([`requantize4`]: `SQSHL`,
//! `SQRDMULH`, `SRSHL`, bit-exact with the scalar Q31 requantization). The ReLU store and
//! every shape check are the portable kernel's (`kernel::fully_connected_relu_with`).
//!
//! **Why `unsafe`.** The loads read a `Block` as an `int8x16_t` through a pointer cast, and the NEON functions are
//! `#[target_feature(enable = "neon")]`, which a caller without that attribute may only call
//! in an `unsafe` block even though every aarch64 target Rust supports has NEON
//! (`cfg(target_feature = "neon")` guards the module). The need was measured on the
//! bare-metal image: `docs/firmware.md`, "The NEON kernel".

use core::arch::aarch64::{
    int32x4_t, int8x16_t, vaddq_s32, vaddvq_s32, vandq_s32, vdupq_n_s32, vget_low_s8,
    vgetq_lane_s32, vld1q_s32, vmaxq_s32, vminq_s32, vmlal_high_s8, vmull_s8, vpadalq_s16,
    vpaddq_s32, vqaddq_s32, vqrdmulhq_s32, vqshlq_s32, vrshlq_s32, vshrq_n_s32,
};

use crate::kernel::{Block, Group};
use crate::quant::{multiply_by_quantized_multiplier, MAX_SHIFT, MIN_SHIFT};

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
fn mac(acc: int32x4_t, x: &Block, w: &Block) -> int32x4_t {
    let (x, w) = (load(x), load(w));
    let p = vmull_s8(vget_low_s8(x), vget_low_s8(w));
    vpadalq_s16(acc, vmlal_high_s8(p, x, w))
}

/// The dot products of four rows with `x`, over their common number of blocks, as the four
/// lanes of one register.
#[inline]
#[target_feature(enable = "neon")]
fn dots4(x: &[Block], r: [&[Block]; 4]) -> int32x4_t {
    let z = vdupq_n_s32(0);
    let (mut a0, mut a1, mut a2, mut a3) = (z, z, z, z);
    let [r0, r1, r2, r3] = r;
    for ((((xb, w0), w1), w2), w3) in x.iter().zip(r0).zip(r1).zip(r2).zip(r3) {
        a0 = mac(a0, xb, w0);
        a1 = mac(a1, xb, w1);
        a2 = mac(a2, xb, w2);
        a3 = mac(a3, xb, w3);
    }
    vpaddq_s32(vpaddq_s32(a0, a1), vpaddq_s32(a2, a3))
}

/// The dot product of one row with `x`.
#[inline]
#[target_feature(enable = "neon")]
fn dot1(x: &[Block], row: &[Block]) -> i32 {
    let mut a = vdupq_n_s32(0);
    for (xb, w) in x.iter().zip(row) {
        a = mac(a, xb, w);
    }
    vaddvq_s32(a)
}

/// Four `i32` as one register.
#[inline]
#[target_feature(enable = "neon")]
fn load4(v: [i32; 4]) -> int32x4_t {
    // SAFETY: `v` is four initialised `i32`, which `vld1q_s32` reads (element alignment).
    unsafe { vld1q_s32(v.as_ptr()) }
}

/// [`crate::quant::multiply_by_quantized_multiplier`] on four lanes, bit for bit (TFLite's
/// NEON form): the saturating left shift `SQSHL`; the rounding doubling high multiply
/// `SQRDMULH`, which is gemmlowp's `SaturatingRoundingDoublingHighMul` exactly (for
/// `ab < 0`, `floor((ab + 2^30) / 2^31) = trunc((ab + 1 - 2^30) / 2^31)`, and `MIN x MIN`
/// saturates to `MAX`); then the division by `2^e` with ties away from zero as `SRSHL` (ties
/// toward +inf) after subtracting 1 from negative values when `e > 0` (saturating).
#[inline]
#[target_feature(enable = "neon")]
fn requantize4(acc: int32x4_t, multiplier: int32x4_t, shift: int32x4_t) -> int32x4_t {
    let zero = vdupq_n_s32(0);
    let s = vmaxq_s32(
        vminq_s32(shift, vdupq_n_s32(MAX_SHIFT)),
        vdupq_n_s32(MIN_SHIFT),
    );
    let (left, neg_e) = (vmaxq_s32(s, zero), vminq_s32(s, zero));
    let hi = vqrdmulhq_s32(vqshlq_s32(acc, left), multiplier);
    let fix = vshrq_n_s32::<31>(vandq_s32(hi, neg_e));
    vrshlq_s32(vqaddq_s32(hi, fix), neg_e)
}

/// Four values of a chunk (zeros past its end).
fn four<T: Copy + Into<i32>>(c: &[T]) -> [i32; 4] {
    let mut v = [0i32; 4];
    for (o, &x) in v.iter_mut().zip(c) {
        *o = x.into();
    }
    v
}

#[target_feature(enable = "neon")]
fn group_neon(g: &Group<'_>, x: &[Block], out: &mut [i32]) {
    let done = out.len() - out.len() % 4;
    let mut rows = g.rows.chunks_exact(g.row_blocks.max(1));
    let mut outs = out.chunks_exact_mut(4);
    let mut params = g
        .bias
        .chunks_exact(4)
        .zip(g.multiplier.chunks_exact(4))
        .zip(g.shift.chunks_exact(4));
    for (o, ((b, m), s)) in (&mut outs).zip(&mut params) {
        if let (Some(r0), Some(r1), Some(r2), Some(r3)) =
            (rows.next(), rows.next(), rows.next(), rows.next())
        {
            let acc = vaddq_s32(load4(four(b)), dots4(x, [r0, r1, r2, r3]));
            let q = requantize4(acc, load4(four(m)), load4(four(s)));
            for (o, v) in o.iter_mut().zip([
                vgetq_lane_s32::<0>(q),
                vgetq_lane_s32::<1>(q),
                vgetq_lane_s32::<2>(q),
                vgetq_lane_s32::<3>(q),
            ]) {
                *o = v;
            }
        }
    }
    let (bias, mult, shifts) = (
        g.bias.get(done..).unwrap_or(&[]),
        g.multiplier.get(done..).unwrap_or(&[]),
        g.shift.get(done..).unwrap_or(&[]),
    );
    for ((o, row), ((&b, &m), &s)) in outs
        .into_remainder()
        .iter_mut()
        .zip(rows)
        .zip(bias.iter().zip(mult).zip(shifts))
    {
        *o = multiply_by_quantized_multiplier(b.wrapping_add(dot1(x, row)), m, i32::from(s));
    }
}

/// The NEON kernel's group (`kernel::portable_group`'s contract, bit for bit):
/// `out[k] = requant(bias[k] + row_k . x)` for the group's rows. Exact only if no weight is
/// -128 (module docs).
pub(crate) fn group(g: &Group<'_>, x: &[Block], out: &mut [i32]) {
    // SAFETY: the module is compiled only when the target has NEON
    // (`cfg(target_feature = "neon")` in lib.rs), so the target feature is present.
    unsafe { group_neon(g, x, out) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::portable_group;
    use robocluster_shared::rng::Rng;

    /// Groups of every size 1 to 16 (the quads and the remainder) over 1 to 33 blocks,
    /// weights in [-127, 127] with the extreme products forced, any activation, biases and
    /// multipliers over the whole `i32` range (`MIN`, `MAX` and 0 included) and every shift
    /// of [-31, 30] (and beyond, clamped): the NEON group equals the portable one.
    #[test]
    fn neon_groups_equal_the_portable_kernel() {
        let mut g = Rng::new(17);
        let mut int = |lo: i64, hi: i64| lo + g.below((hi - lo + 1) as u64) as i64;
        let mut checked = 0;
        for trial in 0..600 {
            let n = 1 + trial % 16;
            let rb = [1usize, 2, 3, 8, 16, 33][trial % 6];
            let mut rows = [Block::ZERO; 16 * 33];
            let mut x = [Block::ZERO; 33];
            for v in rows.iter_mut().take(n * rb).flat_map(|b| b.0.iter_mut()) {
                *v = int(-127, 127) as i8;
            }
            for v in x.iter_mut().take(rb).flat_map(|b| b.0.iter_mut()) {
                *v = int(-128, 127) as i8;
            }
            // -128 x -127 twice in one i16 pair, and 127 x 127.
            rows[0].0[0] = -127;
            rows[0].0[8] = -127;
            x[0].0[0] = -128;
            x[0].0[8] = -128;
            let extreme = [i32::MIN, i32::MAX, 0, 1 << 30, -1];
            let mut bias = [0i32; 16];
            let mut multiplier = [0i32; 16];
            let mut shift = [0i8; 16];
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
            let grp = Group {
                rows: &rows[..n * rb],
                row_blocks: rb,
                bias: &bias[..n],
                multiplier: &multiplier[..n],
                shift: &shift[..n],
            };
            let (mut got, mut want) = ([0i32; 16], [0i32; 16]);
            group(&grp, &x[..rb], &mut got[..n]);
            portable_group(&grp, &x[..rb], &mut want[..n]);
            assert_eq!(got, want, "trial {trial}: {n} rows of {rb} blocks");
            checked += n;
        }
        assert!(checked > 4_000);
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
        let q = requantize4(load4(a), load4(m), load4(s));
        [
            vgetq_lane_s32::<0>(q),
            vgetq_lane_s32::<1>(q),
            vgetq_lane_s32::<2>(q),
            vgetq_lane_s32::<3>(q),
        ]
    }
}
