//! The byte encoding the fuzz targets read their structured inputs with.
//!
//! A [`Reader`] never fails: past the end of the input every read gives zeros, so a short
//! input is a small (often empty) book and every input means something. The [`Writer`] is
//! its inverse, used to write seeds from real books and settings.
//!
//! | read | bytes | meaning |
//! |---|---|---|
//! | [`Reader::value`] | `u16` LE `v` | `v <= 65000`: `v * scale / 65000` (a number in `[0, scale]`); above: one of [`SPECIALS`] (NaN, infinities, -0, just past 1, huge, subnormal, ...), or 8 more bytes of raw `f64` bits |
//! | [`Reader::index`] | `u8` `b` | `b < 0xE0`: `b % len` (in range); `0xE0..0xFF`: `len + (b - 0xE0)` (just past the end); `0xFF`: 255 |
//! | [`Reader::count`] | `u8` (or `u16` LE when `max > 254`) `c` | all ones: `max` (a vector filled to its capacity); else `c % (max + 1)` |

/// The largest fraction code: `v <= FRACTION_MAX` reads as `v * scale / FRACTION_MAX`. Tenths,
/// hundredths and most of the table values of the paper are exact (`65000 = 2^3 5^4 13`).
pub const FRACTION_MAX: u16 = 65_000;

/// The special values a code above [`FRACTION_MAX`] reads as (`(v - 65001) % (len + 1)`; the
/// last slot, `len`, reads 8 more bytes of raw `f64` bits).
pub const SPECIALS: [f64; 20] = [
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    -0.0,
    -1e-300,
    -1.0,
    1.0 + f64::EPSILON,
    1.000_000_001,
    0.999_999_999_9,
    2.0,
    2.000_000_001,
    1e300,
    f64::MAX,
    f64::MIN,
    f64::MIN_POSITIVE,
    5e-324,
    1e-9,
    0.3,
    0.1,
    -f64::NAN,
];

/// A cursor over the fuzz input; reads past the end give zeros.
#[derive(Clone, Debug)]
pub struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// A reader at the start of `data`.
    pub fn new(data: &'a [u8]) -> Self {
        Reader { data, pos: 0 }
    }

    /// One byte (0 past the end).
    pub fn u8(&mut self) -> u8 {
        let b = self.data.get(self.pos).copied().unwrap_or(0);
        self.pos = self.pos.saturating_add(1);
        b
    }

    /// `N` bytes (zeros past the end).
    pub fn array<const N: usize>(&mut self) -> [u8; N] {
        let mut a = [0u8; N];
        for x in a.iter_mut() {
            *x = self.u8();
        }
        a
    }

    /// A little-endian `u16`.
    pub fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.array())
    }

    /// A little-endian `u32`.
    pub fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.array())
    }

    /// A little-endian `u64`.
    pub fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.array())
    }

    /// A number: mostly in `[0, scale]`, sometimes a special or raw `f64` (module docs).
    pub fn value(&mut self, scale: f64) -> f64 {
        let v = self.u16();
        if v <= FRACTION_MAX {
            return f64::from(v) * scale / f64::from(FRACTION_MAX);
        }
        let slot = usize::from(v - FRACTION_MAX - 1) % (SPECIALS.len() + 1);
        match SPECIALS.get(slot) {
            Some(&x) => x,
            None => f64::from_bits(self.u64()),
        }
    }

    /// An index into a vector of `len` items: mostly in range, sometimes just past the end
    /// or 255 (module docs).
    pub fn index(&mut self, len: usize) -> u8 {
        let b = self.u8();
        if b < 0xE0 {
            if len == 0 {
                0
            } else {
                (usize::from(b) % len) as u8
            }
        } else if b == 0xFF {
            255
        } else {
            (len + usize::from(b - 0xE0)).min(255) as u8
        }
    }

    /// A length in `0..=max`: `max` for an all-ones code (module docs).
    pub fn count(&mut self, max: usize) -> usize {
        if max <= 254 {
            let b = self.u8();
            if b == 0xFF {
                max
            } else {
                usize::from(b) % (max + 1)
            }
        } else {
            let v = self.u16();
            if v == 0xFFFF {
                max
            } else {
                usize::from(v) % (max + 1)
            }
        }
    }

    /// The bytes not read yet.
    pub fn rest(&self) -> &'a [u8] {
        self.data.get(self.pos..).unwrap_or(&[])
    }
}

/// Writes what a [`Reader`] reads back (up to the rounding of [`Reader::value`]'s
/// fractions): for seeds.
#[derive(Clone, Debug, Default)]
pub struct Writer {
    /// The bytes written so far.
    pub bytes: Vec<u8>,
}

impl Writer {
    /// An empty writer.
    pub fn new() -> Self {
        Writer::default()
    }

    /// One byte.
    pub fn u8(&mut self, b: u8) {
        self.bytes.push(b);
    }

    /// Raw bytes.
    pub fn raw(&mut self, b: &[u8]) {
        self.bytes.extend_from_slice(b);
    }

    /// A little-endian `u16`.
    pub fn u16(&mut self, v: u16) {
        self.raw(&v.to_le_bytes());
    }

    /// A little-endian `u32`.
    pub fn u32(&mut self, v: u32) {
        self.raw(&v.to_le_bytes());
    }

    /// A little-endian `u64`.
    pub fn u64(&mut self, v: u64) {
        self.raw(&v.to_le_bytes());
    }

    /// A number on `scale`: the nearest fraction code if `x` is in `[0, scale]`, else the
    /// special slot with the same bits, else raw bits.
    pub fn value(&mut self, x: f64, scale: f64) {
        if x.is_finite() && x.is_sign_positive() && x <= scale && scale > 0.0 {
            let v = (x / scale * f64::from(FRACTION_MAX)).round();
            self.u16(v.clamp(0.0, f64::from(FRACTION_MAX)) as u16);
        } else if let Some(i) = SPECIALS.iter().position(|s| s.to_bits() == x.to_bits()) {
            self.u16(FRACTION_MAX + 1 + i as u16);
        } else {
            self.u16(FRACTION_MAX + 1 + SPECIALS.len() as u16);
            self.u64(x.to_bits());
        }
    }

    /// An index into a vector of `len` items (inverse of [`Reader::index`]).
    pub fn index(&mut self, i: u8, len: usize) {
        let i = usize::from(i);
        if i < len {
            self.u8(i as u8);
        } else if i == 255 || i - len >= 0x1F {
            self.u8(0xFF);
        } else {
            self.u8(0xE0 + (i - len) as u8);
        }
    }

    /// A length in `0..=max` (inverse of [`Reader::count`]).
    pub fn count(&mut self, n: usize, max: usize) {
        let n = n.min(max);
        if max <= 254 {
            self.u8(if n == max { 0xFF } else { n as u8 });
        } else {
            self.u16(if n == max { 0xFFFF } else { n as u16 });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_past_the_end_are_zero() {
        let mut r = Reader::new(&[1]);
        assert_eq!(r.u8(), 1);
        assert_eq!(r.u32(), 0);
        assert_eq!(r.value(1.0), 0.0);
        assert_eq!(r.count(10), 0);
        assert!(r.rest().is_empty());
    }

    #[test]
    fn writer_round_trips() {
        let mut w = Writer::new();
        for x in [0.0, 0.3, 0.1, 1.0, 0.25] {
            w.value(x, 1.0);
        }
        w.value(325.0, 1000.0);
        w.value(f64::NAN, 1.0);
        w.value(-0.0, 1.0);
        w.value(1234.5678, 1.0);
        w.index(3, 10);
        w.index(12, 10);
        w.index(255, 10);
        w.count(256, 256);
        w.count(7, 256);
        w.count(32, 32);
        let mut r = Reader::new(&w.bytes);
        for x in [0.0, 0.3, 0.1, 1.0, 0.25] {
            assert_eq!(r.value(1.0), x);
        }
        assert_eq!(r.value(1000.0), 325.0);
        assert!(r.value(1.0).is_nan());
        assert_eq!(r.value(1.0).to_bits(), (-0.0f64).to_bits());
        assert_eq!(r.value(1.0), 1234.5678);
        assert_eq!(r.index(10), 3);
        assert_eq!(r.index(10), 12);
        assert_eq!(r.index(10), 255);
        assert_eq!(r.count(256), 256);
        assert_eq!(r.count(256), 7);
        assert_eq!(r.count(32), 32);
        assert!(r.rest().is_empty());
    }
}
