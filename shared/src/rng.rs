//! A small, seeded pseudo-random generator: xoshiro256** seeded through SplitMix64.
//!
//! Integer-only, so every target produces the same stream for the same seed. Floats are
//! built from the top 53 bits, which is exact in IEEE-754 binary64 on every target.

/// xoshiro256** (Blackman and Vigna, 2018), seeded by SplitMix64.
#[derive(Clone, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Rng {
    s: [u64; 4],
}

/// One step of SplitMix64: used to expand a 64-bit seed and to derive sub-seeds.
pub const fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Derive an independent seed for stream `index` of a run seeded with `seed`
/// (mission `i` of an evaluation, sub-agent `k` of a learner, ...).
pub const fn derive_seed(seed: u64, index: u64) -> u64 {
    let mut s = seed ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03);
    splitmix64(&mut s)
}

impl Rng {
    /// A generator seeded from `seed`.
    pub const fn new(seed: u64) -> Self {
        let mut sm = seed;
        let a = splitmix64(&mut sm);
        let b = splitmix64(&mut sm);
        let c = splitmix64(&mut sm);
        let d = splitmix64(&mut sm);
        Rng { s: [a, b, c, d] }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let result = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    /// The next 32 random bits: the high half of [`Rng::next_u64`].
    pub fn next_u32(&mut self) -> u32 {
        (self.next_u64() >> 32) as u32
    }

    /// A uniform integer in `lo..=hi` ([`Rng::below`] on the span; `lo` if `hi <= lo`; the
    /// whole `i64` range is one draw).
    pub fn int(&mut self, lo: i64, hi: i64) -> i64 {
        if hi <= lo {
            return lo;
        }
        // hi - lo as an unsigned span, exact since hi > lo.
        let span = hi.wrapping_sub(lo) as u64;
        match span.checked_add(1) {
            Some(n) => lo.wrapping_add(self.below(n) as i64),
            None => self.next_u64() as i64,
        }
    }

    /// A uniform `f32` in `[-1, 1)`, a multiple of 2^-23 (24 random bits, so the value and
    /// its arithmetic are exact and the same on every target).
    pub fn signed_unit_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / 8_388_608.0 - 1.0
    }

    /// A uniform float in `[0, 1)` with 53 random bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// A uniform float in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    /// A uniform integer in `0..n` (Lemire's multiply-shift; `n == 0` gives 0).
    pub fn below(&mut self, n: u64) -> u64 {
        if n == 0 {
            return 0;
        }
        ((self.next_u64() as u128 * n as u128) >> 64) as u64
    }

    /// `true` with probability `p` (clamped to `[0, 1]`).
    pub fn chance(&mut self, p: f64) -> bool {
        self.next_f64() < p
    }

    /// Shuffle a slice in place (Fisher-Yates).
    pub fn shuffle<T>(&mut self, items: &mut [T]) {
        let mut i = items.len();
        while i > 1 {
            let j = self.below(i as u64) as usize;
            i -= 1;
            items.swap(i, j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The stream is fixed by the algorithm: these values are the same on x86-64 and on
    /// aarch64 (this test runs on both in the test command). SplitMix64's first output for
    /// seed 0 is the published reference value 0xE220A8397B1DCDAF.
    #[test]
    fn stream_is_the_same_on_every_target() {
        let mut s = 0u64;
        assert_eq!(splitmix64(&mut s), 0xE220_A839_7B1D_CDAF);
        let mut r = Rng::new(42);
        let first: [u64; 3] = [r.next_u64(), r.next_u64(), r.next_u64()];
        // Worked independently from the algorithm's definition (a Python model of it).
        assert_eq!(
            first,
            [
                0x1578_0B2E_0C2E_C716,
                0x6104_D986_6D11_3A7E,
                0xAE17_5332_39E4_99A1
            ]
        );
    }

    #[test]
    fn floats_and_ranges() {
        let mut r = Rng::new(7);
        for _ in 0..10_000 {
            let x = r.next_f64();
            assert!((0.0..1.0).contains(&x));
            assert!(r.below(6) < 6);
        }
        assert_eq!(r.below(0), 0);
        let mut v = [1, 2, 3, 4, 5, 6, 7, 8];
        r.shuffle(&mut v);
        let mut sorted = v;
        sorted.sort();
        assert_eq!(sorted, [1, 2, 3, 4, 5, 6, 7, 8]);
    }

    /// `next_u32` is the high half of the stream (seed 42's first two draws above);
    /// `int` covers `lo..=hi` (both ends reached), an empty span gives `lo` and the whole
    /// range is one draw; `signed_unit_f32` stays in `[-1, 1)` on multiples of 2^-23, and
    /// seed 42's first draw, top 24 bits 0x15780B = 1 406 987, gives
    /// 1 406 987 / 2^23 - 1 = -6 981 621 / 2^23 (worked by hand, exact in `f32`).
    #[test]
    fn u32_integers_in_a_range_and_signed_units() {
        let mut a = Rng::new(42);
        assert_eq!(a.next_u32(), 0x1578_0B2E);
        assert_eq!(a.next_u32(), 0x6104_D986);
        assert_eq!(Rng::new(42).signed_unit_f32(), -6_981_621.0 / 8_388_608.0);
        let mut r = Rng::new(3);
        let mut seen = [false; 255];
        for _ in 0..20_000 {
            let v = r.int(-127, 127);
            assert!((-127..=127).contains(&v));
            seen[(v + 127) as usize] = true;
        }
        assert!(seen.iter().all(|&s| s));
        assert_eq!(r.int(5, 5), 5);
        assert_eq!(r.int(5, -5), 5);
        let _ = r.int(i64::MIN, i64::MAX);
        for _ in 0..10_000 {
            let x = r.signed_unit_f32();
            assert!((-1.0..1.0).contains(&x));
            assert_eq!((x * 8_388_608.0).fract(), 0.0);
        }
    }

    #[test]
    fn mean_of_uniform_is_one_half() {
        let mut r = Rng::new(1);
        let n = 100_000;
        let mean: f64 = (0..n).map(|_| r.next_f64()).sum::<f64>() / n as f64;
        assert!((mean - 0.5).abs() < 0.005, "mean {mean}");
    }
}
