//! The x86-64 VNNI kernel: the two fully connected layer kinds of [`crate::kernel`] on a
//! tiled weight layout with `VPDPBUSD` (AVX-VNNI), bit-exact with the portable kernel.
//!
//! Compiled only when `cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))`, i.e.
//! for a build with `-C target-cpu=native` (or `-C target-feature=+avxvnni`) on a CPU that
//! has it (Sapphire Rapids, Alder Lake and later); everywhere else the model runs the
//! portable kernel. This is the only module of the crate with `unsafe`.
//!
//! # The measured need
//!
//! Issue 8 asks the int8 forward pass to be 10x faster than burn f32 at batch 1 (70 µs in
//! the same bench run). The portable kernel computes one dot product per output row and
//! needs a horizontal reduction per row: 1 845 rows for the reference network. Its best
//! safe, auto-vectorized forms measured ~20 µs (52.9 µs as merged; `docs/PERFORMANCE.md`):
//! LLVM emits 128/256-bit `VPMADDWD` and the per-row reductions dominate. The intrinsics
//! that remove them are not callable without `unsafe`.
//!
//! # Layout
//!
//! At load time every layer's weights are copied once more into [`Tile`]s: 8 output
//! channels x 4 consecutive inputs, channel `c` in bytes `4c..4c + 4` (one `i32` lane of a
//! `ymm` register), rows padded to a multiple of 8 and inputs to a multiple of 4 with zero
//! weights. Out-blocks of 8 channels are grouped by [`GROUP`]: within a full group the tiles
//! run input quad after input quad, the group's tiles of one quad adjacent, so the kernel
//! streams the layer's tiles in order; the remaining out-blocks follow, one after another.
//!
//! # The kernel
//!
//! For each group: [`GROUP`] accumulators of 8 `i32` lanes; for each input quad, its 4 bytes
//! are broadcast as one `i32` and `VPDPBUSD` adds, in every lane `c`, the 4 products of the
//! quad with channel `c`'s 4 weights. There is no horizontal reduction: the 8 lanes are the
//! 8 outputs. `VPDPBUSD` multiplies unsigned by signed bytes, so the input is offset to
//! `u = x + 128 = x ^ 0x80` in `[0, 255]` (any `i8`, whatever the zero point), and the
//! layer's bias is `bias_folded - 128 * sum_j W[c][j]`:
//!
//! `bias_folded + sum_j W x = (bias_folded - 128 sum_j W) + sum_j W (x + 128)`.
//!
//! Each product `W * u` fits an `i32` exactly and `VPDPBUSD` accumulates without saturation,
//! wrapping like the portable kernel's `wrapping_add`; both results are the same integer
//! modulo 2^32, so they are equal bit for bit (also under an overflow, which the capacities
//! rule out). The requantization and clamp after the loop are the portable kernel's.
//!
//! # Safety
//!
//! The `unsafe` is: calling the `#[target_feature]` functions (the `cfg` of this module
//! guarantees the features are enabled for the whole build), and the aligned 32-byte loads
//! and stores through references to [`Tile`]s and to `chunks_exact(8)` of `i32`. Every
//! length is checked once per layer, before the kernel runs; nothing here panics.
//!
//! # Toolchain
//!
//! The AVX-VNNI intrinsics are stable since Rust 1.89: a build that enables the feature
//! needs that rustc; every other build keeps the workspace's MSRV.

use core::arch::x86_64::{
    __m128i, __m256i, _mm256_add_epi32, _mm256_add_epi64, _mm256_and_si256, _mm256_blend_epi32,
    _mm256_blendv_epi8, _mm256_cmpeq_epi32, _mm256_cmpgt_epi32, _mm256_dpbusd_avx_epi32,
    _mm256_load_si256, _mm256_mul_epi32, _mm256_set1_epi32, _mm256_set1_epi64x,
    _mm256_setzero_si256, _mm256_slli_epi32, _mm256_slli_epi64, _mm256_sllv_epi32,
    _mm256_srai_epi32, _mm256_srav_epi32, _mm256_srli_epi64, _mm256_storeu_si256, _mm256_sub_epi32,
    _mm_load_si128, _mm_set1_epi8, _mm_storeu_si128, _mm_xor_si128,
};

use crate::config::{
    MAX_CHANNELS, MAX_HIDDEN, MAX_LAYERS, MAX_SUB_ACTIONS, MAX_WEIGHTS, MAX_WIDTH,
};
use crate::kernel::{ActivationBlock, Block, Block16, ShapeError, LANES};
use crate::quant::{ActivationWidth, MAX_SHIFT, MIN_SHIFT};

/// Output channels of a tile: the 8 `i32` lanes of a `ymm` register.
pub const OUT_BLOCK: usize = 8;
/// Inputs of a tile: the 4 bytes `VPDPBUSD` sums into each lane.
pub const QUAD: usize = 4;
/// Out-blocks computed together (accumulators in flight per input broadcast).
pub const GROUP: usize = 8;
/// Input quads of the widest layer input.
pub const MAX_QUADS: usize = MAX_WIDTH / QUAD;

/// Tiles of the tile pool. Every layer needs `ceil(rows / 8) * ceil(cols / 4)` tiles of 32
/// bytes, at most `rows * ceil16(cols) + 7 * ceil16(cols)` bytes: the row-major pool's
/// bytes plus 7 padding rows of at most [`MAX_WIDTH`] inputs per layer.
pub const MAX_TILES: usize = (MAX_WEIGHTS + (OUT_BLOCK - 1) * MAX_LAYERS * MAX_WIDTH) / 32;
/// Out-blocks of the whole network: every layer's channels rounded up to 8.
pub const MAX_OUT_BLOCKS: usize = MAX_CHANNELS / OUT_BLOCK + MAX_LAYERS;

const _: () = assert!(MAX_WIDTH.is_multiple_of(QUAD * OUT_BLOCK) && LANES.is_multiple_of(QUAD));
// The layers reading i16 (the heads' output layers) have fewer out-blocks than a group, so
// their tiles are one out-block after another.
const _: () = assert!(MAX_SUB_ACTIONS.div_ceil(OUT_BLOCK) < GROUP);

/// Input quads of the widest `i16` input (a head's hidden layer).
const MAX_QUADS16: usize = MAX_HIDDEN / QUAD;

/// 8 output channels x 4 inputs of `i8` weights, aligned to 32 bytes: one `ymm` register.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(C, align(32))]
pub struct Tile(pub [i8; OUT_BLOCK * QUAD]);

impl Tile {
    /// All weights zero.
    pub const ZERO: Tile = Tile([0; OUT_BLOCK * QUAD]);
}

/// The requantization of one out-block, lane `c` for channel `c` (zero in padding lanes).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(C, align(32))]
pub struct BlockParams {
    /// Bias of the offset input ([`tile_bias`]).
    pub bias: [i32; OUT_BLOCK],
    /// Q31 multipliers.
    pub multiplier: [i32; OUT_BLOCK],
    /// Left shifts, `max(shift, 0)` of the shift clamped to `[MIN_SHIFT, MAX_SHIFT]`.
    pub left: [i32; OUT_BLOCK],
    /// Right shifts, `max(-shift, 0)` of the clamped shift.
    pub right: [i32; OUT_BLOCK],
}

impl BlockParams {
    /// All zero (a padding block).
    pub const ZERO: BlockParams = BlockParams {
        bias: [0; OUT_BLOCK],
        multiplier: [0; OUT_BLOCK],
        left: [0; OUT_BLOCK],
        right: [0; OUT_BLOCK],
    };
}

/// Out-blocks of a layer of `rows` channels: `ceil(rows / 8)`.
pub const fn out_blocks(rows: usize) -> usize {
    rows.div_ceil(OUT_BLOCK)
}

/// Input quads of a layer of `cols` inputs: `ceil(cols / 4)`.
pub const fn quads(cols: usize) -> usize {
    cols.div_ceil(QUAD)
}

/// Tiles of a layer: `out_blocks(rows) * quads(cols)` (`None` on overflow).
pub fn tile_count(rows: usize, cols: usize) -> Option<usize> {
    out_blocks(rows).checked_mul(quads(cols))
}

/// Where out-block `ob`, input quad `q` lives among a layer's tiles.
fn tile_index(ob: usize, q: usize, blocks: usize, quads: usize) -> usize {
    let full = blocks / GROUP * GROUP;
    if ob < full {
        (ob / GROUP) * GROUP * quads + q * GROUP + ob % GROUP
    } else {
        ob * quads + q
    }
}

/// Lays out one layer's row-major `rows x cols` weights (bytes of `i8`, as in the file)
/// into `tiles` (exactly [`tile_count`] tiles), zero padded.
pub fn fill_tiles(
    tiles: &mut [Tile],
    rows: usize,
    cols: usize,
    weights: &[u8],
) -> Result<(), ShapeError> {
    let (blocks, nq) = (out_blocks(rows), quads(cols));
    if cols == 0 || Some(tiles.len()) != tile_count(rows, cols) || weights.len() / cols != rows {
        return Err(ShapeError);
    }
    tiles.fill(Tile::ZERO);
    for (r, row) in weights.chunks_exact(cols).enumerate() {
        for (j, &w) in row.iter().enumerate() {
            let t = tiles
                .get_mut(tile_index(r / OUT_BLOCK, j / QUAD, blocks, nq))
                .ok_or(ShapeError)?;
            let b =
                t.0.get_mut((r % OUT_BLOCK) * QUAD + j % QUAD)
                    .ok_or(ShapeError)?;
            *b = i8::from_le_bytes([w]);
        }
    }
    Ok(())
}

/// The offset the tiled kernel adds to a layer's inputs, so that `VPDPBUSD` multiplies
/// unsigned bytes: 128 for `i8` inputs (`u = x + 128`), 32 768 for the `i16` inputs of a 16x8
/// head's output layer (`x + 32768 = 256 (hi + 128) + lo`, below).
pub const fn input_offset(input: ActivationWidth) -> i32 {
    match input {
        ActivationWidth::I8 => 128,
        ActivationWidth::I16 => 32_768,
    }
}

/// The bias of the tiled kernel from the portable one's: `folded - offset * sum_j W[c][j]`
/// ([`input_offset`] of the layer's input), wrapping (exact modulo 2^32, which is all the
/// kernels' wrapping sums need).
pub fn tile_bias(folded: i32, row: &[u8], input: ActivationWidth) -> i32 {
    let sum = row.iter().fold(0i32, |s, &w| {
        s.wrapping_add(i32::from(i8::from_le_bytes([w])))
    });
    folded.wrapping_sub(sum.wrapping_mul(input_offset(input)))
}

/// Fills the requantization blocks of one layer (`params`: exactly `out_blocks(rows)`)
/// from the portable kernel's per-channel folded bias, multiplier and shift, and the
/// row-major weights (`cols` per row) for the bias offset of inputs of width `input`.
pub fn fill_params(
    params: &mut [BlockParams],
    (folded, multiplier, shift): (&[i32], &[i32], &[i8]),
    weights: &[u8],
    cols: usize,
    input: ActivationWidth,
) -> Result<(), ShapeError> {
    let rows = folded.len();
    if cols == 0
        || params.len() != out_blocks(rows)
        || multiplier.len() != rows
        || shift.len() != rows
        || weights.len() / cols != rows
    {
        return Err(ShapeError);
    }
    params.fill(BlockParams::ZERO);
    for (r, (((&b, &m), &s), row)) in folded
        .iter()
        .zip(multiplier)
        .zip(shift)
        .zip(weights.chunks_exact(cols))
        .enumerate()
    {
        let p = params.get_mut(r / OUT_BLOCK).ok_or(ShapeError)?;
        let c = r % OUT_BLOCK;
        let s = i32::from(s).clamp(MIN_SHIFT, MAX_SHIFT);
        let lanes = [&mut p.bias, &mut p.multiplier, &mut p.left, &mut p.right];
        for (lane, v) in lanes
            .into_iter()
            .zip([tile_bias(b, row, input), m, s.max(0), (-s).max(0)])
        {
            *lane.get_mut(c).ok_or(ShapeError)? = v;
        }
    }
    Ok(())
}

/// One layer's tensors for the tiled kernel.
#[derive(Clone, Copy, Debug)]
pub struct TileLayer<'a> {
    /// `out_blocks(rows) * quads` tiles ([`fill_tiles`]).
    pub tiles: &'a [Tile],
    /// `out_blocks(rows)` requantization blocks ([`fill_params`]).
    pub params: &'a [BlockParams],
    /// Output channels.
    pub rows: usize,
    /// Input quads: `ceil(cols / 4)`.
    pub quads: usize,
}

impl TileLayer<'_> {
    /// Checks the shapes, offsets the input into quads and runs the kernel: the
    /// requantized `i32` of every (padded) channel in `raw`, as the portable kernel's
    /// `multiply_by_quantized_multiplier(bias + W . x, m, shift)`.
    fn requantized<'r>(
        &self,
        input: &[Block],
        out_len: usize,
        expected: usize,
        raw: &'r mut [i32; MAX_WIDTH],
    ) -> Result<&'r [i32], ShapeError> {
        let nq = self.quads;
        let blocks = out_blocks(self.rows);
        let channels = blocks * OUT_BLOCK;
        if nq == 0
            || nq > MAX_QUADS
            || nq.div_ceil(LANES / QUAD) != input.len()
            || blocks.checked_mul(nq) != Some(self.tiles.len())
            || self.params.len() != blocks
            || channels > MAX_WIDTH
            || out_len != expected
        {
            return Err(ShapeError);
        }
        let mut u = [0i32; MAX_QUADS];
        // SAFETY: as below, the features are enabled for the whole build.
        unsafe { offset_input(input, &mut u) };
        let (u, out) = (
            u.get(..nq).ok_or(ShapeError)?,
            raw.get_mut(..channels).ok_or(ShapeError)?,
        );
        // SAFETY: this module is compiled only with `target_feature = "avxvnni"` enabled for
        // the whole build (which implies AVX2), so the CPU running it has the features.
        // The lengths `layer` relies on (`tiles`: blocks x quads, `params`: blocks, `out`:
        // 8 x blocks) are checked above; it is memory safe for any lengths anyway.
        unsafe { layer(self.tiles, self.params, u, out) };
        Ok(out)
    }
}

/// `u = x ^ 0x80 = x + 128` byte for byte, one block (4 quads) at a time; blocks past the
/// end of `u` are ignored.
#[target_feature(enable = "avx2")]
fn offset_input(input: &[Block], u: &mut [i32; MAX_QUADS]) {
    let bias = _mm_set1_epi8(-128);
    for (d, b) in u.chunks_exact_mut(LANES / QUAD).zip(input) {
        // SAFETY: `b` is a reference to a `Block`: 16 readable bytes aligned to 16; `d` is a
        // chunk of exactly 4 `i32`, 16 writable bytes (unaligned store).
        unsafe {
            let x = _mm_load_si128((&raw const b.0).cast::<__m128i>());
            _mm_storeu_si128(d.as_mut_ptr().cast::<__m128i>(), _mm_xor_si128(x, bias));
        }
    }
}

/// A layer: `out` holds 8 channels per out-block, `tiles` its tiles in the order of
/// [`tile_index`], `params` one block per out-block, `u` the offset input quads. Lengths are
/// the caller's to check; a mismatch leaves outputs unwritten, it cannot read or write out
/// of bounds.
#[target_feature(enable = "avx2,avxvnni")]
fn layer(tiles: &[Tile], params: &[BlockParams], u: &[i32], out: &mut [i32]) {
    let nq = u.len();
    let blocks = out.len() / OUT_BLOCK;
    let full = blocks / GROUP * GROUP;
    let (Some((head, tail)), Some((out_head, out_tail)), Some((p_head, p_tail))) = (
        tiles.split_at_checked(full * nq),
        out.split_at_mut_checked(full * OUT_BLOCK),
        params.split_at_checked(full),
    ) else {
        return;
    };
    for ((t, o), p) in head
        .chunks_exact(GROUP * nq)
        .zip(out_head.chunks_exact_mut(GROUP * OUT_BLOCK))
        .zip(p_head.chunks_exact(GROUP))
    {
        group::<GROUP>(t, p, u, o);
    }
    for ((t, o), p) in tail
        .chunks_exact(nq)
        .zip(out_tail.chunks_exact_mut(OUT_BLOCK))
        .zip(p_tail.chunks_exact(1))
    {
        single(t, p, u, o);
    }
}

/// One out-block (a layer's last `rows % 64` channels, the output layers): the quads split
/// over 4 accumulators, so that the `VPDPBUSD` latency does not serialize them (the sum of
/// wrapping `i32` partial sums is the same integer modulo 2^32).
#[target_feature(enable = "avx2,avxvnni")]
#[inline]
fn single(tiles: &[Tile], params: &[BlockParams], u: &[i32], out: &mut [i32]) {
    let mut acc = [_mm256_setzero_si256(); 4];
    let (t4, u4) = (tiles.chunks_exact(4), u.chunks_exact(4));
    let (t_rest, u_rest) = (t4.remainder(), u4.remainder());
    for (ts, xs) in t4.zip(u4) {
        for ((a, t), &x) in acc.iter_mut().zip(ts).zip(xs) {
            // SAFETY: `t` is a reference to a `Tile`: 32 readable bytes aligned to 32.
            let w = unsafe { _mm256_load_si256((&raw const t.0).cast::<__m256i>()) };
            *a = _mm256_dpbusd_avx_epi32(*a, _mm256_set1_epi32(x), w);
        }
    }
    for ((a, t), &x) in acc.iter_mut().zip(t_rest).zip(u_rest) {
        // SAFETY: as above.
        let w = unsafe { _mm256_load_si256((&raw const t.0).cast::<__m256i>()) };
        *a = _mm256_dpbusd_avx_epi32(*a, _mm256_set1_epi32(x), w);
    }
    let [a0, a1, a2, a3] = acc;
    let sum = _mm256_add_epi32(_mm256_add_epi32(a0, a1), _mm256_add_epi32(a2, a3));
    for (p, o) in params.iter().zip(out.chunks_exact_mut(OUT_BLOCK)) {
        // SAFETY: `o` is a chunk of exactly 8 `i32`: 32 writable bytes (unaligned store).
        unsafe { _mm256_storeu_si256(o.as_mut_ptr().cast::<__m256i>(), requantize(sum, p)) };
    }
}

/// `N` out-blocks: `tiles` holds `N` tiles per input quad, `params` `N` blocks, `out`
/// `8 * N` requantized sums.
#[target_feature(enable = "avx2,avxvnni")]
#[inline]
fn group<const N: usize>(tiles: &[Tile], params: &[BlockParams], u: &[i32], out: &mut [i32]) {
    let mut acc: [__m256i; N] = [_mm256_setzero_si256(); N];
    for (ts, &x) in tiles.chunks_exact(N).zip(u) {
        let b = _mm256_set1_epi32(x);
        for (a, t) in acc.iter_mut().zip(ts) {
            // SAFETY: `t` is a reference to a `Tile`: 32 readable bytes aligned to 32.
            let w = unsafe { _mm256_load_si256((&raw const t.0).cast::<__m256i>()) };
            *a = _mm256_dpbusd_avx_epi32(*a, b, w);
        }
    }
    for ((a, p), o) in acc.iter().zip(params).zip(out.chunks_exact_mut(OUT_BLOCK)) {
        let r = requantize(*a, p);
        // SAFETY: `o` is a chunk of exactly 8 `i32`: 32 writable bytes (unaligned store).
        unsafe { _mm256_storeu_si256(o.as_mut_ptr().cast::<__m256i>(), r) };
    }
}

/// 8 lanes of 32 aligned bytes.
#[target_feature(enable = "avx2")]
#[inline]
fn load(lanes: &[i32; OUT_BLOCK]) -> __m256i {
    // SAFETY: `lanes` is a reference to 32 readable bytes, aligned to 32 as every field of
    // the `#[repr(C, align(32))]` `BlockParams` (each field is 32 bytes).
    unsafe { _mm256_load_si256((&raw const *lanes).cast::<__m256i>()) }
}

/// `multiply_by_quantized_multiplier(sum + bias, m, shift)` on 8 lanes, step for step:
/// the saturating left shift, `saturating_rounding_doubling_high_mul` (the 64-bit product
/// plus `2^30`, bits 31 to 62; `i32::MIN * i32::MIN` saturated), `rounding_divide_by_pot`.
#[target_feature(enable = "avx2")]
#[inline]
fn requantize(sum: __m256i, p: &BlockParams) -> __m256i {
    let (max, min) = (_mm256_set1_epi32(i32::MAX), _mm256_set1_epi32(i32::MIN));
    let (zero, one) = (_mm256_setzero_si256(), _mm256_set1_epi32(1));
    let (m, left, right) = (load(&p.multiplier), load(&p.left), load(&p.right));
    let x = _mm256_add_epi32(sum, load(&p.bias));
    // (x << left) saturated: x > MAX >> left overflows up, x < MIN >> left down.
    let mut s = _mm256_sllv_epi32(x, left);
    s = _mm256_blendv_epi8(s, max, _mm256_cmpgt_epi32(x, _mm256_srav_epi32(max, left)));
    s = _mm256_blendv_epi8(s, min, _mm256_cmpgt_epi32(_mm256_srav_epi32(min, left), x));
    // floor((s * m + 2^30) / 2^31): even lanes from the low halves, odd from the high ones.
    let nudge = _mm256_set1_epi64x(1 << 30);
    let even = _mm256_add_epi64(_mm256_mul_epi32(s, m), nudge);
    let odd = _mm256_add_epi64(
        _mm256_mul_epi32(_mm256_srli_epi64::<32>(s), _mm256_srli_epi64::<32>(m)),
        nudge,
    );
    let h = _mm256_blend_epi32::<0b1010_1010>(
        _mm256_srli_epi64::<31>(even),
        _mm256_slli_epi64::<1>(odd),
    );
    let both_min = _mm256_and_si256(_mm256_cmpeq_epi32(s, min), _mm256_cmpeq_epi32(m, min));
    let h = _mm256_blendv_epi8(h, max, both_min);
    // Rounding division by 2^right, ties away from zero.
    let mask = _mm256_sub_epi32(_mm256_sllv_epi32(one, right), one);
    let rem = _mm256_and_si256(h, mask);
    let threshold = _mm256_sub_epi32(_mm256_srai_epi32::<1>(mask), _mm256_cmpgt_epi32(zero, h));
    _mm256_sub_epi32(
        _mm256_srav_epi32(h, right),
        _mm256_cmpgt_epi32(rem, threshold),
    )
}

/// [`crate::kernel::fully_connected_relu`] on the tiled layout, bit for bit: `i8` or `i16`
/// output blocks.
pub fn fully_connected_relu<B: ActivationBlock>(
    layer: &TileLayer<'_>,
    input: &[Block],
    out_zero_point: i8,
    out: &mut [B],
) -> Result<(), ShapeError> {
    let mut raw = [0i32; MAX_WIDTH];
    let expected = crate::kernel::blocks_for(layer.rows);
    let q = layer.requantized(input, out.len(), expected, &mut raw)?;
    let q = q.get(..layer.rows).ok_or(ShapeError)?;
    let zp = i32::from(out_zero_point);
    for (o, qs) in out.iter_mut().zip(q.chunks(LANES)) {
        o.store_relu(qs, zp);
    }
    Ok(())
}

/// [`crate::kernel::fully_connected_i32`] on the tiled layout, bit for bit.
pub fn fully_connected_i32(
    layer: &TileLayer<'_>,
    input: &[Block],
    out: &mut [i32],
) -> Result<(), ShapeError> {
    let mut raw = [0i32; MAX_WIDTH];
    let q = layer.requantized(input, out.len(), layer.rows, &mut raw)?;
    for (o, &q) in out.iter_mut().zip(q) {
        *o = q;
    }
    Ok(())
}

/// [`crate::kernel::fully_connected_i32`] on `i16` activations (a 16x8 head's output layer)
/// on the tiled layout, bit for bit, with the `i8` tiles and `VPDPBUSD`: every input is split
/// as `x + 32768 = 256 (hi + 128) + lo`, `lo = x & 0xff` and `hi = x >> 8`, both bytes then
/// unsigned, so `W x = 256 W (hi + 128) + W lo - 32768 sum W`, the last term in the bias
/// ([`fill_params`] with [`ActivationWidth::I16`]). The layer must have fewer than 64
/// channels (the heads' output layers have at most 16).
pub fn fully_connected_i32_from_i16(
    layer: &TileLayer<'_>,
    input: &[Block16],
    out: &mut [i32],
) -> Result<(), ShapeError> {
    let nq = layer.quads;
    let blocks = out_blocks(layer.rows);
    if nq == 0
        || nq > MAX_QUADS16
        || nq.div_ceil(LANES / QUAD) != input.len()
        || blocks >= GROUP
        || blocks.checked_mul(nq) != Some(layer.tiles.len())
        || layer.params.len() != blocks
        || out.len() != layer.rows
    {
        return Err(ShapeError);
    }
    let (mut lo, mut hi) = ([0i32; MAX_QUADS16], [0i32; MAX_QUADS16]);
    // A block's 16 lanes are 4 whole quads.
    let quads = input.iter().flat_map(|b| b.0.chunks_exact(QUAD));
    for ((l, h), quad) in lo.iter_mut().zip(hi.iter_mut()).zip(quads) {
        if let [a, b, c, d] = quad {
            let [a, b, c, d] = [a, b, c, d].map(|x| x.to_le_bytes());
            *l = i32::from_le_bytes([a[0], b[0], c[0], d[0]]);
            *h = i32::from_le_bytes([a[1], b[1], c[1], d[1]]) ^ 0x8080_8080_u32 as i32;
        }
    }
    let mut raw = [0i32; GROUP * OUT_BLOCK];
    let (lo, hi) = (
        lo.get(..nq).ok_or(ShapeError)?,
        hi.get(..nq).ok_or(ShapeError)?,
    );
    let channels = raw.get_mut(..blocks * OUT_BLOCK).ok_or(ShapeError)?;
    for ((t, p), o) in layer
        .tiles
        .chunks_exact(nq)
        .zip(layer.params.chunks_exact(1))
        .zip(channels.chunks_exact_mut(OUT_BLOCK))
    {
        // SAFETY: this module is compiled only with `target_feature = "avxvnni"` enabled for
        // the whole build (which implies AVX2); `single16` is memory safe for any lengths.
        unsafe { single16(t, p, (lo, hi), o) };
    }
    for (o, &q) in out.iter_mut().zip(channels.iter()) {
        *o = q;
    }
    Ok(())
}

/// One out-block of an `i16`-input layer: the low-byte and the offset high-byte quads,
/// each over 2 accumulators, then `lo + 256 hi`, requantized.
#[target_feature(enable = "avx2,avxvnni")]
#[inline]
fn single16(tiles: &[Tile], params: &[BlockParams], (lo, hi): (&[i32], &[i32]), out: &mut [i32]) {
    // Low bytes of even and odd quads, high bytes of even and odd quads: four independent
    // chains against the instruction's latency.
    let mut acc = [_mm256_setzero_si256(); 4];
    let pairs = tiles
        .chunks_exact(2)
        .zip(lo.chunks_exact(2))
        .zip(hi.chunks_exact(2));
    for ((t, l), h) in pairs {
        if let ([t0, t1], [l0, l1], [h0, h1], [a0, a1, a2, a3]) = (t, l, h, &mut acc) {
            // SAFETY: `t0`, `t1` are references to `Tile`s: 32 readable bytes aligned to 32.
            let (w0, w1) = unsafe {
                (
                    _mm256_load_si256((&raw const t0.0).cast::<__m256i>()),
                    _mm256_load_si256((&raw const t1.0).cast::<__m256i>()),
                )
            };
            *a0 = _mm256_dpbusd_avx_epi32(*a0, _mm256_set1_epi32(*l0), w0);
            *a1 = _mm256_dpbusd_avx_epi32(*a1, _mm256_set1_epi32(*l1), w1);
            *a2 = _mm256_dpbusd_avx_epi32(*a2, _mm256_set1_epi32(*h0), w0);
            *a3 = _mm256_dpbusd_avx_epi32(*a3, _mm256_set1_epi32(*h1), w1);
        }
    }
    let odd = tiles.len() / 2 * 2;
    if let (Some(t), Some(&l), Some(&h), [a0, _, a2, _]) =
        (tiles.get(odd), lo.get(odd), hi.get(odd), &mut acc)
    {
        // SAFETY: as above.
        let w = unsafe { _mm256_load_si256((&raw const t.0).cast::<__m256i>()) };
        *a0 = _mm256_dpbusd_avx_epi32(*a0, _mm256_set1_epi32(l), w);
        *a2 = _mm256_dpbusd_avx_epi32(*a2, _mm256_set1_epi32(h), w);
    }
    let [a0, a1, a2, a3] = acc;
    let (low, high) = (_mm256_add_epi32(a0, a1), _mm256_add_epi32(a2, a3));
    let sum = _mm256_add_epi32(low, _mm256_slli_epi32::<8>(high));
    for (p, o) in params.iter().zip(out.chunks_exact_mut(OUT_BLOCK)) {
        // SAFETY: `o` is a chunk of exactly 8 `i32`: 32 writable bytes (unaligned store).
        unsafe { _mm256_storeu_si256(o.as_mut_ptr().cast::<__m256i>(), requantize(sum, p)) };
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use std::vec;
    use std::vec::Vec;

    use super::*;
    use crate::kernel::{blocks_for, lanes_mut, LayerTensors};
    use crate::quant::multiply_by_quantized_multiplier;

    /// The project's generator with the draws these tests need.
    struct Draws(robocluster_shared::rng::Rng);

    impl Draws {
        fn new(seed: u64) -> Self {
            Draws(robocluster_shared::rng::Rng::new(seed))
        }
        fn next(&mut self) -> u32 {
            (self.0.next_u64() >> 32) as u32
        }
        fn below(&mut self, n: usize) -> usize {
            self.0.below(n as u64) as usize
        }
        fn i8(&mut self) -> i8 {
            (self.next() >> 24) as u8 as i8
        }
        /// Any `i32`, the extremes and small values often.
        fn i32(&mut self) -> i32 {
            match self.below(8) {
                0 => i32::MIN,
                1 => i32::MAX,
                2 => self.i8().into(),
                3 => (self.next() as i32) >> 16,
                _ => self.next() as i32,
            }
        }
    }

    /// A tiled layer: tiles and requantization blocks for inputs of width `input`.
    fn tiled(
        w: &[u8],
        (rows, cols): (usize, usize),
        channels: (&[i32], &[i32], &[i8]),
        input: ActivationWidth,
    ) -> (Vec<Tile>, Vec<BlockParams>) {
        let mut tiles = vec![Tile::ZERO; tile_count(rows, cols).unwrap()];
        fill_tiles(&mut tiles, rows, cols, w).unwrap();
        let mut params = vec![BlockParams::ZERO; out_blocks(rows)];
        fill_params(&mut params, channels, w, cols, input).unwrap();
        (tiles, params)
    }

    /// A random layer in both layouts, checked against each other on random inputs.
    fn check_layer(g: &mut Draws, rows: usize, cols: usize) -> usize {
        let mut checked_i16 = 0;
        // Extremes included: every weight value, -128 among them.
        let w: Vec<u8> = (0..rows * cols)
            .map(|_| match g.below(8) {
                0 => 0x80,
                1 => 0x7f,
                _ => g.i8().to_le_bytes()[0],
            })
            .collect();
        let z_in = g.i8();
        let rb = blocks_for(cols);
        let mut blocks = vec![Block::ZERO; rows * rb];
        for (row, src) in blocks.chunks_exact_mut(rb).zip(w.chunks_exact(cols)) {
            for (d, &s) in lanes_mut(row).zip(src) {
                *d = i8::from_le_bytes([s]);
            }
        }
        let bias: Vec<i32> = w
            .chunks_exact(cols)
            .map(|row| {
                let b = (g.next() as i32) >> g.below(20);
                crate::format::fold_bias(b, z_in, row).unwrap_or(b)
            })
            .collect();
        // Realistic multipliers mostly, any value sometimes; any shift in range.
        let multiplier: Vec<i32> = (0..rows)
            .map(|_| match g.below(6) {
                0 => g.i32(),
                1 => 0,
                _ => (1 << 30) + (g.next() >> 2) as i32,
            })
            .collect();
        let shift: Vec<i8> = (0..rows)
            .map(|_| match g.below(4) {
                0 => (g.below(62) as i8) - 31,
                _ => -(g.below(16) as i8),
            })
            .collect();
        let channels = (&bias[..], &multiplier[..], &shift[..]);
        let (tiles, params) = tiled(&w, (rows, cols), channels, ActivationWidth::I8);
        let safe = LayerTensors {
            weights: &blocks,
            bias: &bias,
            multiplier: &multiplier,
            shift: &shift,
            row_blocks: rb,
        };
        let fast = TileLayer {
            tiles: &tiles,
            params: &params,
            rows,
            quads: quads(cols),
        };
        for _ in 0..4 {
            // Any input byte, padding lanes included (they meet zero weights).
            let mut x = vec![Block::ZERO; rb];
            for v in lanes_mut(&mut x) {
                *v = g.i8();
            }
            let zp = g.i8();
            let mut a = vec![Block([3; LANES]); blocks_for(rows)];
            let mut b = a.clone();
            crate::kernel::fully_connected_relu(&safe, &x, zp, &mut a).unwrap();
            fully_connected_relu(&fast, &x, zp, &mut b).unwrap();
            assert_eq!(a, b, "relu, {rows} x {cols}");
            let mut a = vec![0i32; rows];
            let mut b = vec![1i32; rows];
            crate::kernel::fully_connected_i32(&safe, &x, &mut a).unwrap();
            fully_connected_i32(&fast, &x, &mut b).unwrap();
            assert_eq!(a, b, "i32, {rows} x {cols}");
        }
        // The same weights as the output layer of a 16x8 head, on any i16 input.
        if out_blocks(rows) < GROUP && cols <= MAX_HIDDEN {
            let (tiles, params) = tiled(&w, (rows, cols), channels, ActivationWidth::I16);
            let fast = TileLayer {
                tiles: &tiles,
                params: &params,
                ..fast
            };
            for _ in 0..4 {
                let mut x = vec![Block16::ZERO; rb];
                for v in x.iter_mut().flat_map(|b| b.0.iter_mut()) {
                    *v = match g.below(6) {
                        0 => i16::MIN,
                        1 => i16::MAX,
                        2 => g.below(32_768) as i16,
                        _ => (g.next() >> 16) as u16 as i16,
                    };
                }
                let mut a = vec![0i32; rows];
                let mut b = vec![1i32; rows];
                crate::kernel::fully_connected_i32(&safe, &x, &mut a).unwrap();
                fully_connected_i32_from_i16(&fast, &x, &mut b).unwrap();
                assert_eq!(a, b, "i16 input, {rows} x {cols}");
            }
            checked_i16 += 1;
        }
        checked_i16
    }

    #[test]
    fn tiled_layers_equal_the_portable_kernel_bit_for_bit() {
        let mut g = Draws::new(2026);
        let mut i16_layers = 0;
        for (rows, cols) in [
            (1, 1),
            (1, 3),
            (7, 5),
            (8, 4),
            (9, 17),
            (63, 43),
            (64, 64),
            (65, 127),
            (128, 512),
            (512, 128),
            (512, 43),
            (9, 128),
            (16, 128),
        ] {
            i16_layers += check_layer(&mut g, rows, cols);
        }
        for _ in 0..200 {
            let rows = 1 + g.below(MAX_WIDTH);
            let cols = 1 + g.below(MAX_WIDTH);
            i16_layers += check_layer(&mut g, rows, cols);
        }
        // The heads' output layers' shapes, for the i16 kernel.
        for _ in 0..40 {
            let rows = 1 + g.below(MAX_SUB_ACTIONS);
            let cols = 1 + g.below(MAX_HIDDEN);
            i16_layers += check_layer(&mut g, rows, cols);
        }
        assert!(i16_layers >= 50, "{i16_layers}");
    }

    #[test]
    fn vector_requantization_is_the_scalar_one() {
        let mut g = Draws::new(31);
        for _ in 0..20_000 {
            let mut p = BlockParams::ZERO;
            let mut sums = [0i32; OUT_BLOCK];
            let mut want = [0i32; OUT_BLOCK];
            for c in 0..OUT_BLOCK {
                let (sum, bias, m) = (g.i32(), g.i32(), g.i32());
                let shift = (g.below(80) as i32) - 40;
                let s = shift.clamp(MIN_SHIFT, MAX_SHIFT);
                p.bias[c] = bias;
                p.multiplier[c] = m;
                p.left[c] = s.max(0);
                p.right[c] = (-s).max(0);
                sums[c] = sum;
                want[c] = multiply_by_quantized_multiplier(sum.wrapping_add(bias), m, shift);
            }
            let mut got = [0i32; OUT_BLOCK];
            // SAFETY: the module's cfg enables AVX2; both arrays are 32 bytes.
            unsafe {
                let x = core::arch::x86_64::_mm256_loadu_si256(sums.as_ptr().cast());
                _mm256_storeu_si256(got.as_mut_ptr().cast(), requantize(x, &p));
            }
            assert_eq!(got, want, "{p:?} {sums:?}");
        }
    }

    #[test]
    fn extreme_sums_are_exact() {
        // -128 weights against u = 255 (x = 127) on the widest row: no saturation.
        let (rows, cols) = (8, MAX_WIDTH);
        let w = vec![0x80u8; rows * cols];
        let channels = (&[0; 8][..], &[1 << 30; 8][..], &[1; 8][..]);
        let (tiles, params) = tiled(&w, (rows, cols), channels, ActivationWidth::I8);
        let layer = TileLayer {
            tiles: &tiles,
            params: &params,
            rows,
            quads: quads(cols),
        };
        let x = vec![Block([127; LANES]); blocks_for(cols)];
        let mut out = [0i32; 8];
        fully_connected_i32(&layer, &x, &mut out).unwrap();
        // -128 * 127 * 512 times 2^30 / 2^31 * 2^1.
        assert_eq!(out, [-128 * 127 * MAX_WIDTH as i32; 8]);
    }

    #[test]
    fn shapes_are_checked() {
        let tiles = [Tile::ZERO; 2];
        let params = [BlockParams::ZERO; 1];
        let layer = TileLayer {
            tiles: &tiles,
            params: &params,
            rows: 3,
            quads: 2,
        };
        let x = [Block::ZERO];
        let mut o = [0i32; 3];
        assert_eq!(fully_connected_i32(&layer, &x, &mut o), Ok(()));
        assert_eq!(fully_connected_i32(&layer, &[], &mut o), Err(ShapeError));
        assert_eq!(
            fully_connected_i32(&layer, &x, &mut o[..2]),
            Err(ShapeError)
        );
        let bad = TileLayer {
            tiles: &tiles[..1],
            ..layer
        };
        assert_eq!(fully_connected_i32(&bad, &x, &mut o), Err(ShapeError));
        let bad = TileLayer { quads: 0, ..layer };
        assert_eq!(fully_connected_i32(&bad, &x, &mut o), Err(ShapeError));
        let x16 = [Block16::ZERO];
        assert_eq!(fully_connected_i32_from_i16(&layer, &x16, &mut o), Ok(()));
        assert_eq!(
            fully_connected_i32_from_i16(&layer, &[], &mut o),
            Err(ShapeError)
        );
        assert_eq!(
            fully_connected_i32_from_i16(&layer, &x16, &mut o[..2]),
            Err(ShapeError)
        );
        assert_eq!(
            fully_connected_i32_from_i16(&bad, &x16, &mut o),
            Err(ShapeError)
        );
        // 64 channels or more (a group) is not a head's output layer.
        let many = [Tile::ZERO; GROUP * 2];
        let p8 = [BlockParams::ZERO; GROUP];
        let wide = TileLayer {
            tiles: &many,
            params: &p8,
            rows: GROUP * OUT_BLOCK,
            quads: 2,
        };
        let mut o64 = [0i32; GROUP * OUT_BLOCK];
        assert_eq!(
            fully_connected_i32_from_i16(&wide, &x16, &mut o64),
            Err(ShapeError)
        );
        let bad = TileLayer {
            params: &[],
            ..layer
        };
        assert_eq!(fully_connected_i32(&bad, &x, &mut o), Err(ShapeError));
        assert_eq!(
            fill_tiles(&mut [Tile::ZERO; 1], 3, 8, &[0; 24]),
            Err(ShapeError)
        );
        assert_eq!(
            fill_params(&mut [], (&[0], &[0], &[0]), &[0], 1, ActivationWidth::I8),
            Err(ShapeError)
        );
    }
}
