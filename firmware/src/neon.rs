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
//! Eight rows share each load of the activations, with eight accumulators (then one quad
//! of four rows, then single rows, for what is left of a group); the sums of four rows come
//! out of three `ADDP` and are requantized together ([`requantize4`]: `SQSHL`, `SQRDMULH`,
//! `SRSHL`, bit-exact with the scalar Q31 requantization) with the parameters that
//! `Model::load_into` laid out as aligned [`QuadParams`] (the shifts already clamped and
//! split). The ReLU store and every shape check are the portable kernel's
//! (`kernel::fully_connected_relu_with`).
//!
//! **Why `unsafe`.** The loads read a `Block` as an `int8x16_t` through a pointer cast, an
//! `[i32; 4]` is moved to and from an `int32x4_t` by `transmute` (the intrinsics
//! `vld1q_s32`/`vst1q_s32` are unaligned accesses, which `+strict-align` splits into bytes),
//! a quad of outputs is stored through a pointer whose alignment is checked first, and the
//! NEON functions are `#[target_feature(enable = "neon")]`, which a caller without that
//! attribute may only call
//! in an `unsafe` block even though every aarch64 target Rust supports has NEON
//! (`cfg(target_feature = "neon")` guards the module). The need was measured on the
//! bare-metal image: `docs/firmware.md`, "The NEON kernel".

use core::arch::aarch64::{
    int32x4_t, int8x16_t, vaddq_s32, vaddvq_s32, vandq_s32, vdupq_n_s32, vget_low_s8,
    vmlal_high_s8, vmull_s8, vpadalq_s16, vpaddq_s32, vqaddq_s32, vqrdmulhq_s32, vqshlq_s32,
    vrshlq_s32, vshrq_n_s32,
};

use crate::config::{MAX_CHANNELS, MAX_LAYERS};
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
fn mac(acc: int32x4_t, x: int8x16_t, w: &Block) -> int32x4_t {
    let w = load(w);
    let p = vmull_s8(vget_low_s8(x), vget_low_s8(w));
    vpadalq_s16(acc, vmlal_high_s8(p, x, w))
}

/// The dot products of eight rows with `x`, over their common number of blocks, as the four
/// lanes of two registers (rows 0 to 3, then 4 to 7): one activation load per eight rows.
#[inline]
#[target_feature(enable = "neon")]
fn dots8(x: &[Block], r: [&[Block]; 8]) -> (int32x4_t, int32x4_t) {
    let z = vdupq_n_s32(0);
    let mut a = [z; 8];
    let [r0, r1, r2, r3, r4, r5, r6, r7] = r;
    let rows = x.iter().zip(r0.iter().zip(r1).zip(r2.iter().zip(r3)));
    let rows = rows.zip(r4.iter().zip(r5).zip(r6.iter().zip(r7)));
    for ((xb, ((w0, w1), (w2, w3))), ((w4, w5), (w6, w7))) in rows {
        let xv = load(xb);
        let [a0, a1, a2, a3, a4, a5, a6, a7] = &mut a;
        *a0 = mac(*a0, xv, w0);
        *a1 = mac(*a1, xv, w1);
        *a2 = mac(*a2, xv, w2);
        *a3 = mac(*a3, xv, w3);
        *a4 = mac(*a4, xv, w4);
        *a5 = mac(*a5, xv, w5);
        *a6 = mac(*a6, xv, w6);
        *a7 = mac(*a7, xv, w7);
    }
    let [a0, a1, a2, a3, a4, a5, a6, a7] = a;
    (
        vpaddq_s32(vpaddq_s32(a0, a1), vpaddq_s32(a2, a3)),
        vpaddq_s32(vpaddq_s32(a4, a5), vpaddq_s32(a6, a7)),
    )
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
        let xv = load(xb);
        a0 = mac(a0, xv, w0);
        a1 = mac(a1, xv, w1);
        a2 = mac(a2, xv, w2);
        a3 = mac(a3, xv, w3);
    }
    vpaddq_s32(vpaddq_s32(a0, a1), vpaddq_s32(a2, a3))
}

/// The dot product of one row with `x`.
#[inline]
#[target_feature(enable = "neon")]
fn dot1(x: &[Block], row: &[Block]) -> i32 {
    let mut a = vdupq_n_s32(0);
    for (xb, w) in x.iter().zip(row) {
        a = mac(a, load(xb), w);
    }
    vaddvq_s32(a)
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

/// Every layer's [`QuadParams`], layer after layer, and where each layer's start.
#[derive(Clone, Debug)]
pub(crate) struct Params {
    /// The pool.
    quads: [QuadParams; MAX_QUADS],
    /// First quad and number of quads of each layer.
    at: [(usize, usize); MAX_LAYERS],
}

impl Params {
    /// An empty pool.
    pub const fn new() -> Self {
        Params {
            quads: [QuadParams::ZERO; MAX_QUADS],
            at: [(0, 0); MAX_LAYERS],
        }
    }

    /// Lays out layer `i`'s channels (`bias`, `multiplier`, `shift`, one per channel) from
    /// quad `from` on and returns the next free quad; `None` if the pool or the layer table
    /// is too small (which the capacities rule out).
    pub fn fill(&mut self, i: usize, from: usize, c: (&[i32], &[i32], &[i8])) -> Option<usize> {
        let n = c.0.len().div_ceil(4);
        let end = from.checked_add(n)?;
        *self.at.get_mut(i)? = (from, n);
        let quads = self.quads.get_mut(from..end)?;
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
        Some(end)
    }

    /// Layer `i`'s quads.
    pub fn layer(&self, i: usize) -> Option<&[QuadParams]> {
        let (from, n) = *self.at.get(i)?;
        self.quads.get(from..from.checked_add(n)?)
    }
}

/// The first `N` rows of `rb` blocks of `rows`, if it has them.
#[inline]
fn split<const N: usize>(rows: &[Block], rb: usize) -> Option<[&[Block]; N]> {
    let mut rest = rows;
    let mut r: [&[Block]; N] = [&[]; N];
    for slot in &mut r {
        let (row, tail) = rest.split_at_checked(rb)?;
        *slot = row;
        rest = tail;
    }
    Some(r)
}

/// The first two quads of `v` for writing, if it has eight values.
fn halves_mut<T>(v: &mut [T]) -> Option<(&mut [T; 4], &mut [T; 4])> {
    let (lo, rest) = v.split_first_chunk_mut::<4>()?;
    Some((lo, rest.first_chunk_mut::<4>()?))
}

/// Stores `q` into `out`: one aligned 128-bit store when `out` is 16-byte aligned (the
/// kernel's buffers are), else lane by lane.
#[inline]
#[target_feature(enable = "neon")]
fn store_quad(out: &mut [i32; 4], q: int32x4_t) {
    let p = core::ptr::from_mut(out);
    if p.cast::<int32x4_t>().is_aligned() {
        // SAFETY: `out` is four writable `i32` at an address aligned for `int32x4_t`, whose
        // size they have.
        unsafe { core::ptr::write(p.cast::<int32x4_t>(), q) }
    } else {
        store4(out, q);
    }
}

/// `requant(bias + sums)` of eight rows (`p`: their two quads of parameters).
#[inline]
#[target_feature(enable = "neon")]
fn eight(x: &[Block], rows: &[Block], rb: usize, p: &[QuadParams], out: &mut [i32]) {
    let pair = p.first_chunk::<2>().map(|[p0, p1]| (p0, p1));
    let (Some((p0, p1)), Some((o0, o1))) = (pair, halves_mut(out)) else {
        return;
    };
    let Some(r) = split::<8>(rows, rb) else {
        return;
    };
    let (lo, hi) = dots8(x, r);
    store_quad(o0, requantize_quad(lo, p0));
    store_quad(o1, requantize_quad(hi, p1));
}

/// `requant(bias + sums)` of four rows (`p`: their quad of parameters).
#[inline]
#[target_feature(enable = "neon")]
fn four(x: &[Block], rows: &[Block], rb: usize, p: &QuadParams, out: &mut [i32]) {
    let Some(o) = out.first_chunk_mut::<4>() else {
        return;
    };
    let Some(r) = split::<4>(rows, rb) else {
        return;
    };
    store_quad(o, requantize_quad(dots4(x, r), p));
}

#[target_feature(enable = "neon")]
fn group_neon(g: &Group<'_>, params: &[QuadParams], x: &[Block], out: &mut [i32]) {
    let rb = g.row_blocks.max(1);
    let mut at = 0;
    while let (Some(o), Some(rows), Some(p)) = (
        out.get_mut(at..at + 8),
        g.rows.get(at * rb..(at + 8) * rb),
        params.get(at / 4..at / 4 + 2),
    ) {
        eight(x, rows, rb, p, o);
        at += 8;
    }
    if let (Some(o), Some(rows), Some(p)) = (
        out.get_mut(at..at + 4),
        g.rows.get(at * rb..(at + 4) * rb),
        params.get(at / 4),
    ) {
        four(x, rows, rb, p, o);
        at += 4;
    }
    let rest = (g.bias.get(at..), g.multiplier.get(at..), g.shift.get(at..));
    let (Some(o), (Some(bias), Some(mult), Some(shifts))) = (out.get_mut(at..), rest) else {
        return;
    };
    let rows = g.rows.get(at * rb..).unwrap_or(&[]).chunks_exact(rb);
    for ((o, row), ((&b, &m), &s)) in o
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
///
/// `params` are the group's [`QuadParams`] (the layer's from quad `4k` on for its `k`-th
/// group of 16 rows); rows without a quad there take the scalar requantization of `g`.
pub(crate) fn group(g: &Group<'_>, params: &[QuadParams], x: &[Block], out: &mut [i32]) {
    // SAFETY: the module is compiled only when the target has NEON
    // (`cfg(target_feature = "neon")` in lib.rs), so the target feature is present.
    unsafe { group_neon(g, params, x, out) }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::kernel::portable_group;
    use core::arch::aarch64::{vgetq_lane_s32, vld1q_s32};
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
            let mut params = std::boxed::Box::new(Params::new());
            let c = (&bias[..n], &multiplier[..n], &shift[..n]);
            assert_eq!(params.fill(0, 0, c), Some(n.div_ceil(4)));
            let quads = params.layer(0).unwrap();
            let (mut got, mut want) = ([0i32; 16], [0i32; 16]);
            group(&grp, quads, &x[..rb], &mut got[..n]);
            // Without (some of) the quads, the rows take the scalar requantization.
            let mut got_scalar = [0i32; 16];
            group(
                &grp,
                &quads[..quads.len() / 2],
                &x[..rb],
                &mut got_scalar[..n],
            );
            assert_eq!(got_scalar, got, "trial {trial}: scalar rows");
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
