//! The backup auctioneer's transfer frame (III-A-2 of Gautier et al.): every K auctions the
//! auctioneer sends its weight file to a backup USV, with a sequence number and a CRC-32, and
//! the backup keeps the last copy that checks.
//!
//! ```text
//! frame   = magic seq len payload crc
//! magic   = "RCBK"                                   (4 bytes)
//! seq     = u32 LE, 1 for the first transfer of a mission, then increasing   (4 bytes)
//! len     = u32 LE, bytes of payload                                          (4 bytes)
//! payload = the weight file (any policy's: an int8 `.rcq8` file, a float BDQ's parameters)
//! crc     = u32 LE: CRC-32/ISO-HDLC of every byte before it ([`crate::format::crc32`])
//! ```
//!
//! The CRC is the weight file's own ([`crate::format::crc32`]), so there is one CRC in the
//! project. [`accept`] is the backup's rule: a frame is taken only if it is well formed, its
//! CRC matches and its sequence number is newer than the copy held; otherwise the previous
//! copy stays. Nothing here allocates or panics on any input.

use core::fmt;

use crate::format::crc32;

/// The first four bytes of a frame.
pub const MAGIC: [u8; 4] = *b"RCBK";
/// Bytes before the payload: magic, sequence number, length.
pub const HEADER_LEN: usize = 12;
/// Bytes after the payload: the CRC-32.
pub const CRC_LEN: usize = 4;

/// Why a frame was rejected (or could not be written).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameError {
    /// Shorter than its header and CRC, or than the length it announces.
    Truncated,
    /// Longer than the length it announces.
    TrailingBytes,
    /// Does not start with [`MAGIC`].
    BadMagic,
    /// The CRC-32 does not match: the transfer was corrupted.
    CrcMismatch,
    /// Its sequence number is not newer than the copy held (`held`): a stale or replayed
    /// transfer.
    Stale {
        /// The frame's sequence number.
        seq: u32,
        /// The sequence number of the copy held.
        held: u32,
    },
    /// The output buffer of [`encode`] is too small, or the payload is longer than `u32`.
    BufferTooSmall,
}

impl fmt::Display for FrameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FrameError::Truncated => f.write_str("backup frame truncated"),
            FrameError::TrailingBytes => f.write_str("trailing bytes after the backup frame"),
            FrameError::BadMagic => f.write_str("not a backup frame (bad magic)"),
            FrameError::CrcMismatch => f.write_str("backup frame CRC mismatch"),
            FrameError::Stale { seq, held } => {
                write!(
                    f,
                    "backup frame {seq} is not newer than the copy held ({held})"
                )
            }
            FrameError::BufferTooSmall => f.write_str("backup frame buffer too small"),
        }
    }
}

impl core::error::Error for FrameError {}

/// Bytes of the frame carrying `payload_len` bytes (`None` if it overflows).
pub fn frame_len(payload_len: usize) -> Option<usize> {
    payload_len.checked_add(HEADER_LEN + CRC_LEN)
}

/// Write the frame of `payload` with sequence number `seq` into `out`; returns its length.
pub fn encode(seq: u32, payload: &[u8], out: &mut [u8]) -> Result<usize, FrameError> {
    let len = u32::try_from(payload.len()).map_err(|_| FrameError::BufferTooSmall)?;
    let total = frame_len(payload.len()).ok_or(FrameError::BufferTooSmall)?;
    let out = out.get_mut(..total).ok_or(FrameError::BufferTooSmall)?;
    let (covered, tail) = out.split_at_mut(HEADER_LEN + payload.len());
    let (head, body) = covered.split_at_mut(HEADER_LEN);
    let (seq, len) = (seq.to_le_bytes(), len.to_le_bytes());
    let fields = MAGIC.iter().chain(&seq).chain(&len);
    for (d, &b) in head.iter_mut().zip(fields) {
        *d = b;
    }
    body.copy_from_slice(payload);
    tail.copy_from_slice(&crc32(covered).to_le_bytes());
    Ok(total)
}

fn u32_at(bytes: &[u8], at: usize) -> Option<u32> {
    let b: [u8; 4] = bytes.get(at..at + 4)?.try_into().ok()?;
    Some(u32::from_le_bytes(b))
}

/// Check a frame (magic, length, CRC) and return its sequence number and payload.
pub fn decode(frame: &[u8]) -> Result<(u32, &[u8]), FrameError> {
    if frame.len() < HEADER_LEN + CRC_LEN {
        return Err(FrameError::Truncated);
    }
    if frame.get(..4) != Some(&MAGIC[..]) {
        return Err(FrameError::BadMagic);
    }
    let seq = u32_at(frame, 4).ok_or(FrameError::Truncated)?;
    let len = u32_at(frame, 8).ok_or(FrameError::Truncated)? as usize;
    let total = frame_len(len).ok_or(FrameError::Truncated)?;
    if frame.len() < total {
        return Err(FrameError::Truncated);
    }
    if frame.len() > total {
        return Err(FrameError::TrailingBytes);
    }
    let covered = frame.get(..HEADER_LEN + len).ok_or(FrameError::Truncated)?;
    let stored = u32_at(frame, HEADER_LEN + len).ok_or(FrameError::Truncated)?;
    if crc32(covered) != stored {
        return Err(FrameError::CrcMismatch);
    }
    let payload = frame
        .get(HEADER_LEN..HEADER_LEN + len)
        .ok_or(FrameError::Truncated)?;
    Ok((seq, payload))
}

/// The backup's rule: decode `frame` and take it only if its sequence number is newer than
/// `held` (the copy kept so far, `None` for none). On `Err` the caller keeps its copy.
pub fn accept(held: Option<u32>, frame: &[u8]) -> Result<(u32, &[u8]), FrameError> {
    let (seq, payload) = decode(frame)?;
    match held {
        Some(h) if seq <= h => Err(FrameError::Stale { seq, held: h }),
        _ => Ok((seq, payload)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(seq: u32, payload: &[u8]) -> ([u8; 64], usize) {
        let mut buf = [0u8; 64];
        let n = encode(seq, payload, &mut buf).unwrap();
        (buf, n)
    }

    #[test]
    fn layout_by_hand() {
        let (buf, n) = frame(0x0102_0304, b"abc");
        assert_eq!(n, 12 + 3 + 4);
        assert_eq!(&buf[..4], b"RCBK");
        assert_eq!(&buf[4..8], &[4, 3, 2, 1]);
        assert_eq!(&buf[8..12], &[3, 0, 0, 0]);
        assert_eq!(&buf[12..15], b"abc");
        let crc = crc32(&buf[..15]);
        assert_eq!(&buf[15..19], &crc.to_le_bytes());
        assert_eq!(decode(&buf[..n]), Ok((0x0102_0304, &b"abc"[..])));
    }

    #[test]
    fn every_single_bit_flip_is_detected() {
        let (buf, n) = frame(7, b"weights!");
        for bit in 0..8 * n {
            let mut f = buf;
            f[bit / 8] ^= 1 << (bit % 8);
            assert!(accept(None, &f[..n]).is_err(), "bit {bit}");
        }
    }

    #[test]
    fn stale_truncated_and_padded_frames_are_rejected() {
        let (buf, n) = frame(3, b"xyz");
        assert_eq!(accept(Some(2), &buf[..n]), Ok((3, &b"xyz"[..])));
        assert_eq!(
            accept(Some(3), &buf[..n]),
            Err(FrameError::Stale { seq: 3, held: 3 })
        );
        assert_eq!(decode(&buf[..n - 1]), Err(FrameError::Truncated));
        assert_eq!(decode(&buf[..n + 1]), Err(FrameError::TrailingBytes));
        assert_eq!(decode(&[]), Err(FrameError::Truncated));
        let mut bad = buf;
        bad[0] = b'X';
        assert_eq!(decode(&bad[..n]), Err(FrameError::BadMagic));
        let mut small = [0u8; 10];
        assert_eq!(
            encode(1, b"xyz", &mut small),
            Err(FrameError::BufferTooSmall)
        );
        // A length field announcing more than the frame holds (or overflowing) is truncated.
        let mut huge = buf;
        huge[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
        assert_eq!(decode(&huge[..n]), Err(FrameError::Truncated));
    }
}
