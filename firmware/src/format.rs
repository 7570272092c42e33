//! The weight file: an int8 BDQ network as bytes, written by the host trainer and read by the
//! firmware.
//!
//! # Layout (version 2)
//!
//! ```text
//! file    = header payload crc
//! header  = magic:[u8; 4] = "RCQ8" | version: u16 LE = 2 | payload_len: u32 LE     (10 bytes)
//! payload = postcard(Payload)                                          (payload_len bytes)
//! crc     = u32 LE: CRC-32/ISO-HDLC of header and payload (every byte before it)  (4 bytes)
//! ```
//!
//! The header is postcard too, with fixed-width integers (`postcard::fixint::le`) so that its
//! ten bytes are the same in every version: a reader can always tell the magic and the version
//! before it interprets anything else. The payload is plain postcard (varint integers, `f32`
//! as 4 bytes LE, a sequence as a varint length then its elements, a struct as its fields in
//! order):
//!
//! ```text
//! Payload  = topology:Topology input:QuantParams trunk:seq<Layer> value:Head branches:seq<Head>
//!            head_activations:u8                          (8 or 16; absent in version 1)
//! Topology = inputs:varint trunk:seq<varint> value_hidden:varint branch_hidden:varint
//!            sub_actions:seq<varint>
//! Head     = hidden:Layer out:Layer
//! Layer    = weights:bytes   rows*cols i8, row-major [out][in]
//!            bias:bytes      4*rows: i32 LE per channel, at scale s_in * s_w[c]
//!            multiplier:bytes 4*rows: i32 LE per channel, Q31, 0 or in [2^30, 2^31)
//!            shift:bytes     rows i8 per channel, in [-31, 30]
//!            output:QuantParams  scale f32 LE, zero_point i8
//! QuantParams = scale:f32 zero_point:i8
//! ```
//!
//! (`bytes` = varint length then raw bytes.) The shapes come from the topology: trunk layer
//! `k` is `trunk[k] x trunk[k-1]` (`trunk[-1] = inputs`), the value head is
//! `value_hidden x trunk_out` then `1 x value_hidden`, branch `d` is
//! `branch_hidden x trunk_out` then `sub_actions[d] x branch_hidden`. Every hidden layer
//! (trunk, head hidden) is followed by a ReLU, and its `output` is its int8 activation scale
//! and zero point, the input quantization of the layer after it. The final layers of the
//! value head and of every branch requantize into `i32` on one shared scale `q_scale`: their
//! `output` must all be `{ scale: q_scale, zero_point: 0 }` (bit-identical scales), so that
//! eq. 13, `Q_d = V + A_d - mean A_d`, is integer arithmetic.
//!
//! `head_activations` is the width of the heads' hidden activations
//! ([`ActivationWidth`]): 8, the `i8` scheme of the trunk; or 16, TensorFlow Lite Micro's
//! 16x8 scheme on the heads only: each head's hidden layer writes `i16` in `[0, 32767]`
//! (its `output` must have zero point 0), and the head's output layer multiplies those
//! `i16` by its `i8` weights into `i32`. For such a layer the loader checks that
//! `|bias[c]| + 32767 * sum_j |W[c][j]|` fits an `i32` (`AccumulatorOverflow` if not), so
//! the accumulation is exact. The trunk and the network input are `i8` in both.
//!
//! # Versions
//!
//! Version 2 added `head_activations`. The loader reads versions 1 and 2 (a version 1 file
//! is a version 2 file with `i8` heads, byte for byte the same tensors) and rejects every
//! other as `UnsupportedVersion`; [`encode`] writes version 2.
//!
//! # Writing and checking
//!
//! The host describes its network with borrowed views ([`NetworkRef`], [`LayerRef`], ...)
//! over its own `Vec`s and calls [`encode`] into a buffer of [`encoded_len`] bytes; nothing
//! allocates. [`check`] runs every validation of the loader on a file without a model. The
//! loader ([`crate::model::Model::load_into`]) checks, in this order: length of the header,
//! magic, version, length against `payload_len`, CRC, postcard decoding and trailing bytes
//! in the payload, the topology against the capacities of [`crate::config`], then every
//! tensor length, scale, multiplier and shift, and that folding the input zero point into the
//! bias cannot overflow. Each failure is its own [`FormatError`].

use core::fmt;
use core::marker::PhantomData;

use serde::de::{SeqAccess, Visitor};
use serde::ser::SerializeSeq;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::config::{
    MAX_BRANCHES, MAX_CHANNELS, MAX_HIDDEN, MAX_INPUTS, MAX_LAYERS, MAX_SUB_ACTIONS,
    MAX_TRUNK_LAYERS, MAX_WEIGHTS, MAX_WIDTH,
};
use crate::kernel::{blocks_for, LANES};
use crate::quant::{
    is_valid_scale, ActivationWidth, QuantParams, MAX_SHIFT, MIN_MULTIPLIER, MIN_SHIFT,
};

/// The four bytes a weight file starts with.
pub const MAGIC: [u8; 4] = *b"RCQ8";

/// The format version this firmware writes (and the newest it reads).
pub const VERSION: u16 = 2;

/// The oldest format version this firmware reads.
pub const MIN_VERSION: u16 = 1;

/// Bytes of the header: magic, version, payload length.
pub const HEADER_LEN: usize = 10;

/// Bytes of the trailing CRC-32.
pub const CRC_LEN: usize = 4;

/// Slice-by-16 tables (16 KiB of read-only data): the same checksum as the bytewise table,
/// several times faster on the backup auctioneer's megabyte-sized float weight files.
const CRC32: crc::Crc<u32, crc::Table<16>> =
    crc::Crc::<u32, crc::Table<16>>::new(&crc::CRC_32_ISO_HDLC);

/// CRC-32/ISO-HDLC (the zlib / Ethernet CRC) of `bytes`, the checksum of the file.
pub fn crc32(bytes: &[u8]) -> u32 {
    CRC32.checksum(bytes)
}

/// Why a weight file was rejected (or could not be written).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FormatError {
    /// The file ends before its header, or before the payload and CRC the header announces.
    Truncated,
    /// The file does not start with [`MAGIC`].
    BadMagic,
    /// The file's version is not in [`MIN_VERSION`]`..=`[`VERSION`] (a newer writer, or
    /// garbage).
    UnsupportedVersion(u16),
    /// The CRC-32 does not match the header and payload.
    CrcMismatch,
    /// Bytes after the CRC, or after the decoded payload within `payload_len`.
    TrailingBytes,
    /// The payload is not a valid postcard encoding of the network.
    Decode,
    /// The network exceeds the firmware's capacities ([`crate::config`]'s `MAX_*`).
    TooLarge,
    /// A dimension of the topology is zero (no inputs, a zero-width layer, no branch...).
    InvalidTopology,
    /// A tensor's length or a layer count disagrees with the topology.
    Inconsistent,
    /// A scale is not finite, positive and normal; or a head's output is not on the shared
    /// Q scale with zero point 0.
    InvalidScale,
    /// A requantization multiplier outside `{0} U [2^30, 2^31)` or a shift outside
    /// `[MIN_SHIFT, MAX_SHIFT]`.
    InvalidMultiplier,
    /// Folding the input zero point into a bias overflows `i32`.
    BiasOverflow,
    /// The width of the heads' activations is neither 8 nor 16 bits.
    UnsupportedActivation(u8),
    /// A layer reading `i16` activations could overflow its `i32` accumulator:
    /// `|bias| + 32767 * sum |W|` of a row exceeds `i32::MAX`.
    AccumulatorOverflow,
    /// The output buffer of [`encode`] is too small.
    BufferTooSmall,
    /// The encoder failed for another reason (a sequence longer than the format allows).
    Encode,
}

impl fmt::Display for FormatError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FormatError::Truncated => f.write_str("weight file truncated"),
            FormatError::BadMagic => f.write_str("not a weight file (bad magic)"),
            FormatError::UnsupportedVersion(v) => write!(f, "unsupported weight file version {v}"),
            FormatError::CrcMismatch => f.write_str("weight file CRC mismatch"),
            FormatError::TrailingBytes => f.write_str("trailing bytes in weight file"),
            FormatError::Decode => f.write_str("weight file payload does not decode"),
            FormatError::TooLarge => f.write_str("network exceeds the firmware's capacities"),
            FormatError::InvalidTopology => f.write_str("network topology has a zero dimension"),
            FormatError::Inconsistent => f.write_str("tensor length disagrees with the topology"),
            FormatError::InvalidScale => f.write_str("invalid quantization scale"),
            FormatError::InvalidMultiplier => f.write_str("invalid requantization multiplier"),
            FormatError::BiasOverflow => f.write_str("bias overflows when folding zero point"),
            FormatError::UnsupportedActivation(b) => {
                write!(f, "unsupported {b}-bit head activations (8 or 16)")
            }
            FormatError::AccumulatorOverflow => {
                f.write_str("an int16-input layer could overflow its int32 accumulator")
            }
            FormatError::BufferTooSmall => f.write_str("output buffer too small"),
            FormatError::Encode => f.write_str("network could not be encoded"),
        }
    }
}

impl core::error::Error for FormatError {}

// ---------------------------------------------------------------------------------------------
// Topology
// ---------------------------------------------------------------------------------------------

/// The shape of a network, checked against the capacities: input length, trunk widths,
/// hidden width of the value head and of every branch, sub-actions per branch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Topology {
    inputs: usize,
    trunk: [usize; MAX_TRUNK_LAYERS],
    trunk_layers: usize,
    value_hidden: usize,
    branch_hidden: usize,
    sub_actions: [usize; MAX_BRANCHES],
    branches: usize,
}

/// Whether a layer is hidden (int8 output, ReLU) or a head's final layer (int32 on the Q
/// scale).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum LayerKind {
    Hidden,
    Output,
}

/// Rows, columns and kind of one layer, in file order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct LayerShape {
    pub rows: usize,
    pub cols: usize,
    pub kind: LayerKind,
}

impl Topology {
    /// No network: every dimension zero (the topology of an unloaded model).
    pub const EMPTY: Topology = Topology {
        inputs: 0,
        trunk: [0; MAX_TRUNK_LAYERS],
        trunk_layers: 0,
        value_hidden: 0,
        branch_hidden: 0,
        sub_actions: [0; MAX_BRANCHES],
        branches: 0,
    };

    /// A topology, checked: at most `MAX_TRUNK_LAYERS` trunk layers (zero is allowed: the
    /// heads then read the input), between 1 and `MAX_BRANCHES` branches, every dimension
    /// non-zero and within its capacity, and the weights, rows padded to 16 bytes, within
    /// `MAX_WEIGHTS`.
    pub fn new(
        inputs: usize,
        trunk: &[usize],
        value_hidden: usize,
        branch_hidden: usize,
        sub_actions: &[usize],
    ) -> Result<Self, FormatError> {
        if trunk.len() > MAX_TRUNK_LAYERS || sub_actions.len() > MAX_BRANCHES {
            return Err(FormatError::TooLarge);
        }
        if sub_actions.is_empty() {
            return Err(FormatError::InvalidTopology);
        }
        let dim = |n: usize, cap: usize| -> Result<usize, FormatError> {
            if n == 0 {
                Err(FormatError::InvalidTopology)
            } else if n > cap {
                Err(FormatError::TooLarge)
            } else {
                Ok(n)
            }
        };
        let mut t = Topology::EMPTY;
        t.inputs = dim(inputs, MAX_INPUTS)?;
        for (slot, &w) in t.trunk.iter_mut().zip(trunk) {
            *slot = dim(w, MAX_WIDTH)?;
        }
        t.trunk_layers = trunk.len();
        t.value_hidden = dim(value_hidden, MAX_HIDDEN)?;
        t.branch_hidden = dim(branch_hidden, MAX_HIDDEN)?;
        for (slot, &n) in t.sub_actions.iter_mut().zip(sub_actions) {
            *slot = dim(n, MAX_SUB_ACTIONS)?;
        }
        t.branches = sub_actions.len();
        // Within the per-dimension capacities these products cannot overflow.
        if t.stored_weight_count() > MAX_WEIGHTS || t.channel_count() > MAX_CHANNELS {
            return Err(FormatError::TooLarge);
        }
        Ok(t)
    }

    /// Length of the input (state) vector.
    pub fn inputs(&self) -> usize {
        self.inputs
    }

    /// Widths of the trunk layers.
    pub fn trunk(&self) -> &[usize] {
        self.trunk.get(..self.trunk_layers).unwrap_or(&[])
    }

    /// Width of the trunk's output (the input length if there is no trunk layer).
    pub fn trunk_out(&self) -> usize {
        self.trunk().last().copied().unwrap_or(self.inputs)
    }

    /// Hidden width of the value head.
    pub fn value_hidden(&self) -> usize {
        self.value_hidden
    }

    /// Hidden width of every advantage branch.
    pub fn branch_hidden(&self) -> usize {
        self.branch_hidden
    }

    /// Sub-actions of each branch.
    pub fn sub_actions(&self) -> &[usize] {
        self.sub_actions.get(..self.branches).unwrap_or(&[])
    }

    /// Number of branches (action dimensions).
    pub fn branches(&self) -> usize {
        self.branches
    }

    /// `true` if the branches are exactly the auction's action grid,
    /// [`robocluster_shared::action::SUB_ACTIONS`], so that decisions map to an
    /// [`robocluster_shared::action::Action`].
    pub fn fits_action_grid(&self) -> bool {
        self.sub_actions() == robocluster_shared::action::SUB_ACTIONS.as_slice()
    }

    /// Number of layers: trunk, then two per head (value, then each branch).
    pub fn layer_count(&self) -> usize {
        self.trunk_layers + 2 + 2 * self.branches
    }

    /// Number of int8 weights of the whole network.
    pub fn weight_count(&self) -> usize {
        self.shapes().map(|s| s.rows * s.cols).sum()
    }

    /// Bytes the weights take in the model's pool: every row padded to whole 16-byte
    /// [`Block`](crate::kernel::Block)s (equal to [`weight_count`](Topology::weight_count)
    /// when every layer's input width is a multiple of 16, as in the reference network).
    pub fn stored_weight_count(&self) -> usize {
        self.shapes()
            .map(|s| s.rows * blocks_for(s.cols) * LANES)
            .sum()
    }

    /// Number of output channels of the whole network (each has a bias, a multiplier, a
    /// shift).
    pub fn channel_count(&self) -> usize {
        self.shapes().map(|s| s.rows).sum()
    }

    /// The layers' shapes in file order: trunk, value hidden, value out, then hidden and out
    /// of each branch.
    pub(crate) fn shapes(&self) -> impl Iterator<Item = LayerShape> + '_ {
        layer_shapes(
            self.inputs,
            self.trunk(),
            self.value_hidden,
            self.branch_hidden,
            self.sub_actions(),
        )
    }
}

/// The layers' shapes in file order of a network of these dimensions (trunk, value hidden,
/// value out, then hidden and out of each branch), whether checked ([`Topology::shapes`]) or
/// not (the owned networks' `Shape`).
pub(crate) fn layer_shapes<'a>(
    inputs: usize,
    trunk: &'a [usize],
    value_hidden: usize,
    branch_hidden: usize,
    sub_actions: &'a [usize],
) -> impl Iterator<Item = LayerShape> + 'a {
    let mut cols = inputs;
    let trunk_layers = trunk.iter().map(move |&rows| {
        let s = LayerShape {
            rows,
            cols,
            kind: LayerKind::Hidden,
        };
        cols = rows;
        s
    });
    let f = trunk.last().copied().unwrap_or(inputs);
    let value = [
        LayerShape {
            rows: value_hidden,
            cols: f,
            kind: LayerKind::Hidden,
        },
        LayerShape {
            rows: 1,
            cols: value_hidden,
            kind: LayerKind::Output,
        },
    ];
    let branches = sub_actions.iter().flat_map(move |&n| {
        [
            LayerShape {
                rows: branch_hidden,
                cols: f,
                kind: LayerKind::Hidden,
            },
            LayerShape {
                rows: n,
                cols: branch_hidden,
                kind: LayerKind::Output,
            },
        ]
    });
    trunk_layers.chain(value).chain(branches)
}

// ---------------------------------------------------------------------------------------------
// Encoder side: borrowed views over the host's buffers
// ---------------------------------------------------------------------------------------------

/// The whole network as the host holds it, borrowed: serialized into the payload by
/// [`encode`].
///
/// The host quantizes with [`crate::quant`] into its own `Vec`s and builds this view over
/// them (`LayerRef { weights: &w, .. }`); `trunk` and `branches` are slices of views, e.g.
/// from a `Vec<LayerRef>`. Nothing is checked when encoding (so that tests can write broken
/// files); run [`check`] on the result.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct NetworkRef<'a> {
    /// The shape; the tensors must agree with it.
    pub topology: TopologyRef<'a>,
    /// Quantization of the `f32` input vector.
    pub input: QuantParams,
    /// The trunk layers, input side first.
    pub trunk: &'a [LayerRef<'a>],
    /// The value stream.
    pub value: HeadRef<'a>,
    /// One advantage stream per action dimension.
    pub branches: &'a [HeadRef<'a>],
    /// Width of the heads' hidden activations (written as its number of bits).
    #[serde(serialize_with = "width_bits")]
    pub head_activations: ActivationWidth,
}

/// Writes an [`ActivationWidth`] as its one byte, the number of bits.
fn width_bits<S: Serializer>(w: &ActivationWidth, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_u8(w.bits())
}

/// The topology as written in the file (see the module docs).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct TopologyRef<'a> {
    /// Length of the input vector.
    pub inputs: usize,
    /// Widths of the trunk layers.
    pub trunk: &'a [usize],
    /// Hidden width of the value head.
    pub value_hidden: usize,
    /// Hidden width of every branch.
    pub branch_hidden: usize,
    /// Sub-actions of each branch.
    pub sub_actions: &'a [usize],
}

/// A dueling head: a hidden layer with ReLU, then the linear output layer.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct HeadRef<'a> {
    /// `hidden x trunk_out`, ReLU, `i8` or `i16` output (the network's
    /// `head_activations`).
    pub hidden: LayerRef<'a>,
    /// `n x hidden` (n = 1 for the value), int32 output on the Q scale.
    pub out: LayerRef<'a>,
}

/// One fully connected layer, quantized.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct LayerRef<'a> {
    /// `rows * cols` int8 weights, row-major `[out][in]`, symmetric per output channel.
    pub weights: &'a [i8],
    /// `rows` biases at scale `s_in * s_w[c]` (written as 4 bytes LE each).
    #[serde(serialize_with = "i32s_le")]
    pub bias: &'a [i32],
    /// `rows` Q31 multipliers of `s_in * s_w[c] / s_out` (written as 4 bytes LE each).
    #[serde(serialize_with = "i32s_le")]
    pub multiplier: &'a [i32],
    /// `rows` shifts.
    pub shift: &'a [i8],
    /// Scale and zero point of this layer's output: `i8` for a trunk layer; `i8`, or `i16`
    /// with zero point 0, for a head's hidden layer; `{ q_scale, 0 }` for a head's output
    /// layer.
    pub output: QuantParams,
}

/// Writes `&[i32]` as postcard `bytes` of 4 LE bytes each: a sequence of `u8` has exactly the
/// encoding of a byte string, which the loader borrows without copying.
fn i32s_le<S: Serializer>(v: &&[i32], s: S) -> Result<S::Ok, S::Error> {
    let n = v
        .len()
        .checked_mul(4)
        .ok_or_else(|| serde::ser::Error::custom("too long"))?;
    let mut seq = s.serialize_seq(Some(n))?;
    for x in v.iter() {
        for b in x.to_le_bytes() {
            seq.serialize_element(&b)?;
        }
    }
    seq.end()
}

#[derive(Serialize, Deserialize)]
struct Header {
    magic: [u8; 4],
    #[serde(with = "postcard::fixint::le")]
    version: u16,
    #[serde(with = "postcard::fixint::le")]
    payload_len: u32,
}

fn map_ser(e: postcard::Error) -> FormatError {
    match e {
        postcard::Error::SerializeBufferFull => FormatError::BufferTooSmall,
        _ => FormatError::Encode,
    }
}

/// Size in bytes of the file [`encode`] writes for `net`.
pub fn encoded_len(net: &NetworkRef<'_>) -> Result<usize, FormatError> {
    let payload = postcard::serialize_with_flavor(net, postcard::ser_flavors::Size::default())
        .map_err(map_ser)?;
    payload
        .checked_add(HEADER_LEN + CRC_LEN)
        .ok_or(FormatError::TooLarge)
}

/// Writes the weight file of `net` into `out` and returns its length; no allocation.
///
/// `out` needs [`encoded_len`] bytes, otherwise [`FormatError::BufferTooSmall`].
pub fn encode(net: &NetworkRef<'_>, out: &mut [u8]) -> Result<usize, FormatError> {
    let body = out
        .get_mut(HEADER_LEN..)
        .ok_or(FormatError::BufferTooSmall)?;
    let payload_len = postcard::to_slice(net, body).map_err(map_ser)?.len();
    let header = Header {
        magic: MAGIC,
        version: VERSION,
        payload_len: u32::try_from(payload_len).map_err(|_| FormatError::TooLarge)?,
    };
    let head = out
        .get_mut(..HEADER_LEN)
        .ok_or(FormatError::BufferTooSmall)?;
    postcard::to_slice(&header, head).map_err(map_ser)?;
    let end = HEADER_LEN + payload_len;
    let crc = crc32(out.get(..end).ok_or(FormatError::BufferTooSmall)?);
    out.get_mut(end..end + CRC_LEN)
        .ok_or(FormatError::BufferTooSmall)?
        .copy_from_slice(&crc.to_le_bytes());
    Ok(end + CRC_LEN)
}

// ---------------------------------------------------------------------------------------------
// Decoder side: the container, then borrowed wire structs, then validation
// ---------------------------------------------------------------------------------------------

/// Checks header, length and CRC and returns the version and the payload.
pub(crate) fn open(bytes: &[u8]) -> Result<(u16, &[u8]), FormatError> {
    let (header, rest) =
        postcard::take_from_bytes::<Header>(bytes).map_err(|_| FormatError::Truncated)?;
    if header.magic != MAGIC {
        return Err(FormatError::BadMagic);
    }
    if !(MIN_VERSION..=VERSION).contains(&header.version) {
        return Err(FormatError::UnsupportedVersion(header.version));
    }
    let len = usize::try_from(header.payload_len).map_err(|_| FormatError::Truncated)?;
    let needed = len.checked_add(CRC_LEN).ok_or(FormatError::Truncated)?;
    if rest.len() < needed {
        return Err(FormatError::Truncated);
    }
    if rest.len() > needed {
        return Err(FormatError::TrailingBytes);
    }
    let (payload, stored) = rest.split_at_checked(len).ok_or(FormatError::Truncated)?;
    let stored: [u8; CRC_LEN] = stored.try_into().map_err(|_| FormatError::Truncated)?;
    let covered = bytes
        .get(..HEADER_LEN + len)
        .ok_or(FormatError::Truncated)?;
    if crc32(covered) != u32::from_le_bytes(stored) {
        return Err(FormatError::CrcMismatch);
    }
    Ok((header.version, payload))
}

/// A sequence decoded into at most `N` items, with the true element count kept, so that a
/// list longer than the capacity is reported as [`FormatError::TooLarge`] or
/// [`FormatError::Inconsistent`] rather than as a decoding error. Elements past `N` are
/// decoded (to keep the stream in step) and dropped.
pub(crate) struct Capped<T, const N: usize> {
    pub items: heapless::Vec<T, N>,
    pub len: usize,
}

impl<'de, T: Deserialize<'de>, const N: usize> Deserialize<'de> for Capped<T, N> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V<T, const N: usize>(PhantomData<T>);
        impl<'de, T: Deserialize<'de>, const N: usize> Visitor<'de> for V<T, N> {
            type Value = Capped<T, N>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a sequence")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
                let mut out = Capped {
                    items: heapless::Vec::new(),
                    len: 0,
                };
                while let Some(x) = seq.next_element::<T>()? {
                    // Past the capacity the element is dropped; `len` still counts it.
                    let _ = out.items.push(x);
                    out.len = out.len.saturating_add(1);
                }
                Ok(out)
            }
        }
        d.deserialize_seq(V::<T, N>(PhantomData))
    }
}

#[derive(Deserialize)]
pub(crate) struct TopologyWire {
    inputs: u64,
    trunk: Capped<u64, MAX_TRUNK_LAYERS>,
    value_hidden: u64,
    branch_hidden: u64,
    sub_actions: Capped<u64, MAX_BRANCHES>,
}

#[derive(Deserialize)]
pub(crate) struct LayerWire<'a> {
    pub weights: &'a [u8],
    pub bias: &'a [u8],
    pub multiplier: &'a [u8],
    pub shift: &'a [u8],
    pub output: QuantParams,
}

#[derive(Deserialize)]
pub(crate) struct HeadWire<'a> {
    #[serde(borrow)]
    hidden: LayerWire<'a>,
    #[serde(borrow)]
    out: LayerWire<'a>,
}

/// The payload as decoded: tensors still borrowed from the file's bytes.
#[derive(Deserialize)]
pub(crate) struct PayloadWire<'a> {
    topology: TopologyWire,
    pub input: QuantParams,
    #[serde(borrow)]
    trunk: Capped<LayerWire<'a>, MAX_TRUNK_LAYERS>,
    #[serde(borrow)]
    value: HeadWire<'a>,
    #[serde(borrow)]
    branches: Capped<HeadWire<'a>, MAX_BRANCHES>,
    /// Not part of the version 1 structure: read after it in version 2 ([`decode`]).
    #[serde(skip)]
    pub head_activations: ActivationWidth,
}

impl<'a> PayloadWire<'a> {
    /// The layers in file order (the order of [`Topology::shapes`]).
    pub(crate) fn layers(&self) -> impl Iterator<Item = &LayerWire<'a>> + '_ {
        self.trunk
            .items
            .iter()
            .chain([&self.value.hidden, &self.value.out])
            .chain(self.branches.items.iter().flat_map(|h| [&h.hidden, &h.out]))
    }
}

/// Decodes the payload of a file whose container is valid.
pub(crate) fn decode(bytes: &[u8]) -> Result<PayloadWire<'_>, FormatError> {
    let (version, payload) = open(bytes)?;
    let (mut wire, mut rest) =
        postcard::take_from_bytes::<PayloadWire<'_>>(payload).map_err(|_| FormatError::Decode)?;
    if version >= 2 {
        let (bits, r) = postcard::take_from_bytes::<u8>(rest).map_err(|_| FormatError::Decode)?;
        wire.head_activations =
            ActivationWidth::from_bits(bits).ok_or(FormatError::UnsupportedActivation(bits))?;
        rest = r;
    }
    if !rest.is_empty() {
        return Err(FormatError::TrailingBytes);
    }
    Ok(wire)
}

/// Where one validated layer goes in the model's pools, and its quantization.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct LayerPlan {
    pub rows: usize,
    pub cols: usize,
    /// Blocks per row, `ceil(cols / 16)`.
    pub row_blocks: usize,
    /// Offset of the weights in the weight pool, in blocks.
    pub weights_at: usize,
    /// Offset of the channels in the bias / multiplier / shift pools.
    pub channels_at: usize,
    /// Zero point of the layer's input, folded into the bias.
    pub in_zero_point: i8,
    /// Zero point of the output (0 for output layers).
    pub out_zero_point: i8,
    /// Width of the layer's input: `I16` for the output layer of a 16x8 head.
    pub input: ActivationWidth,
}

impl LayerPlan {
    /// The layer's blocks in the weight pool (checked arithmetic: `None` on overflow).
    pub fn weight_range(&self) -> Option<core::ops::Range<usize>> {
        let n = self.rows.checked_mul(self.row_blocks)?;
        Some(self.weights_at..self.weights_at.checked_add(n)?)
    }

    /// The layer's entries in the channel pools (`None` on overflow).
    pub fn channel_range(&self) -> Option<core::ops::Range<usize>> {
        Some(self.channels_at..self.channels_at.checked_add(self.rows)?)
    }

    /// An empty slot.
    pub const EMPTY: LayerPlan = LayerPlan {
        rows: 0,
        cols: 0,
        row_blocks: 0,
        weights_at: 0,
        channels_at: 0,
        in_zero_point: 0,
        out_zero_point: 0,
        input: ActivationWidth::I8,
    };
}

/// A fully validated file: the topology, quantization and the layout of every layer.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Plan {
    pub topology: Topology,
    pub input: QuantParams,
    pub q_scale: f32,
    pub head_activations: ActivationWidth,
    pub layers: [LayerPlan; MAX_LAYERS],
}

fn usize_of(v: u64) -> usize {
    usize::try_from(v).unwrap_or(usize::MAX)
}

fn i32_le(b: &[u8]) -> i32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(b.get(..4).unwrap_or(&[0; 4]));
    i32::from_le_bytes(a)
}

/// The per-channel `(bias, multiplier, shift)` of a wire layer whose lengths were checked.
pub(crate) fn wire_channels<'w>(l: &'w LayerWire<'_>) -> impl Iterator<Item = (i32, i32, i8)> + 'w {
    l.bias
        .chunks_exact(4)
        .zip(l.multiplier.chunks_exact(4))
        .zip(l.shift)
        .map(|((b, m), &s)| (i32_le(b), i32_le(m), i8::from_le_bytes([s])))
}

/// `bias - z_in * sum(row)`, the bias with the input zero point folded in, if it fits.
pub(crate) fn fold_bias(bias: i32, in_zero_point: i8, row: &[u8]) -> Option<i32> {
    let sum: i64 = row.iter().map(|&w| i64::from(i8::from_le_bytes([w]))).sum();
    i32::try_from(i64::from(bias) - i64::from(in_zero_point) * sum).ok()
}

/// `|bias| + 32767 * sum |W|` of every row fits an `i32`: the row's sum of `i16 x i8`
/// products, plus its bias, cannot overflow.
fn i16_accumulator_fits(bias: i32, row: &[u8]) -> bool {
    let sum: i64 = row
        .iter()
        .map(|&w| i64::from(i8::from_le_bytes([w])).abs())
        .sum();
    i64::from(bias).abs() + i64::from(i16::MAX) * sum <= i64::from(i32::MAX)
}

/// Where a layer sits in a head, and the width of its input and output activations.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Widths {
    /// What the layer reads: `I16` for the output layer of a 16x8 head.
    input: ActivationWidth,
    /// What a hidden layer writes: `I16` for the hidden layer of a 16x8 head.
    output: ActivationWidth,
}

fn check_layer(
    shape: LayerShape,
    l: &LayerWire<'_>,
    in_zero_point: i8,
    q_scale: f32,
    widths: Widths,
) -> Result<(), FormatError> {
    let n = shape
        .rows
        .checked_mul(shape.cols)
        .ok_or(FormatError::TooLarge)?;
    let n4 = shape.rows.checked_mul(4).ok_or(FormatError::TooLarge)?;
    if l.weights.len() != n
        || l.bias.len() != n4
        || l.multiplier.len() != n4
        || l.shift.len() != shape.rows
    {
        return Err(FormatError::Inconsistent);
    }
    let scale_ok = is_valid_scale(l.output.scale);
    let ok = match shape.kind {
        LayerKind::Hidden if widths.output == ActivationWidth::I16 => {
            scale_ok && l.output.zero_point == 0
        }
        LayerKind::Hidden => scale_ok,
        LayerKind::Output => {
            scale_ok && l.output.zero_point == 0 && l.output.scale.to_bits() == q_scale.to_bits()
        }
    };
    if !ok {
        return Err(FormatError::InvalidScale);
    }
    for (_, m, s) in wire_channels(l) {
        let m_ok = m == 0 || m >= MIN_MULTIPLIER;
        let s_ok = (MIN_SHIFT..=MAX_SHIFT).contains(&i32::from(s));
        if !m_ok || !s_ok {
            return Err(FormatError::InvalidMultiplier);
        }
    }
    for ((b, _, _), row) in wire_channels(l).zip(l.weights.chunks_exact(shape.cols.max(1))) {
        fold_bias(b, in_zero_point, row).ok_or(FormatError::BiasOverflow)?;
        if widths.input == ActivationWidth::I16 && !i16_accumulator_fits(b, row) {
            return Err(FormatError::AccumulatorOverflow);
        }
    }
    Ok(())
}

/// Validates a decoded payload against the capacities and itself.
pub(crate) fn validate(w: &PayloadWire<'_>) -> Result<Plan, FormatError> {
    let topology = wire_topology(&w.topology)?;
    if w.trunk.len != topology.trunk().len() || w.branches.len != topology.branches() {
        return Err(FormatError::Inconsistent);
    }
    if !is_valid_scale(w.input.scale) {
        return Err(FormatError::InvalidScale);
    }
    let q_scale = w.value.out.output.scale;
    let mut plan = Plan {
        topology,
        input: w.input,
        q_scale,
        head_activations: w.head_activations,
        layers: [LayerPlan::EMPTY; MAX_LAYERS],
    };
    let count = plan_layers(w, &topology, q_scale, &mut plan.layers)?;
    if count != topology.layer_count() {
        return Err(FormatError::Inconsistent);
    }
    Ok(plan)
}

/// The topology a payload declares, checked against the capacities ([`Topology::new`]).
fn wire_topology(t: &TopologyWire) -> Result<Topology, FormatError> {
    if t.trunk.len > MAX_TRUNK_LAYERS || t.sub_actions.len > MAX_BRANCHES {
        return Err(FormatError::TooLarge);
    }
    let mut trunk = [0usize; MAX_TRUNK_LAYERS];
    for (d, &s) in trunk.iter_mut().zip(t.trunk.items.iter()) {
        *d = usize_of(s);
    }
    let mut subs = [0usize; MAX_BRANCHES];
    for (d, &s) in subs.iter_mut().zip(t.sub_actions.items.iter()) {
        *d = usize_of(s);
    }
    Topology::new(
        usize_of(t.inputs),
        trunk.get(..t.trunk.len).unwrap_or(&[]),
        usize_of(t.value_hidden),
        usize_of(t.branch_hidden),
        subs.get(..t.sub_actions.len).unwrap_or(&[]),
    )
}

/// Checks each layer of `w` against its shape in `topology` ([`check_layer`]) and lays it
/// out in `layers`, in file order: where its weights and channels start, its zero points
/// and activation widths. Returns how many layers it laid out.
fn plan_layers(
    w: &PayloadWire<'_>,
    topology: &Topology,
    q_scale: f32,
    layers: &mut [LayerPlan; MAX_LAYERS],
) -> Result<usize, FormatError> {
    let heads = w.head_activations;
    let trunk_layers = topology.trunk().len();
    let mut weights_at = 0usize;
    let mut channels_at = 0usize;
    let mut features_zp = w.input.zero_point;
    let mut prev_zp = w.input.zero_point;
    let mut count = 0usize;
    for (i, ((shape, l), slot)) in topology
        .shapes()
        .zip(w.layers())
        .zip(layers.iter_mut())
        .enumerate()
    {
        // A head's hidden layer reads the trunk's output; every other layer the one before.
        let head_hidden = i >= trunk_layers && (i - trunk_layers) % 2 == 0;
        let in_zp = if head_hidden { features_zp } else { prev_zp };
        let head_out = i >= trunk_layers && !head_hidden;
        let widths = Widths {
            input: if head_out { heads } else { ActivationWidth::I8 },
            output: if head_hidden {
                heads
            } else {
                ActivationWidth::I8
            },
        };
        check_layer(shape, l, in_zp, q_scale, widths)?;
        let out_zp = match shape.kind {
            LayerKind::Hidden => l.output.zero_point,
            LayerKind::Output => 0,
        };
        let row_blocks = blocks_for(shape.cols);
        *slot = LayerPlan {
            rows: shape.rows,
            cols: shape.cols,
            row_blocks,
            weights_at,
            channels_at,
            in_zero_point: in_zp,
            out_zero_point: out_zp,
            input: widths.input,
        };
        weights_at += shape.rows * row_blocks;
        channels_at += shape.rows;
        prev_zp = out_zp;
        if i + 1 == trunk_layers {
            features_zp = out_zp;
        }
        count += 1;
    }
    Ok(count)
}

/// Runs every check of the loader on a weight file, without a model; returns its topology.
pub fn check(bytes: &[u8]) -> Result<Topology, FormatError> {
    let wire = decode(bytes)?;
    validate(&wire).map(|p| p.topology)
}

#[cfg(feature = "alloc")]
pub mod owned;

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::vec;

    #[test]
    fn header_is_ten_fixed_bytes() {
        let h = Header {
            magic: MAGIC,
            version: 1,
            payload_len: 0x0102_0304,
        };
        let mut buf = [0u8; 16];
        let used = postcard::to_slice(&h, &mut buf).unwrap();
        assert_eq!(used, b"RCQ8\x01\x00\x04\x03\x02\x01");
        assert_eq!(used.len(), HEADER_LEN);
    }

    #[test]
    fn i8_and_i32_tensors_are_byte_strings_on_the_wire() {
        let l = LayerRef {
            weights: &[-1, 2],
            bias: &[-2],
            multiplier: &[1 << 30],
            shift: &[-3],
            output: QuantParams {
                scale: 1.0,
                zero_point: -128,
            },
        };
        let bytes = postcard::to_allocvec(&l).unwrap();
        let expect: &[u8] = &[
            2, 0xff, 2, // weights
            4, 0xfe, 0xff, 0xff, 0xff, // bias -2 LE
            4, 0, 0, 0, 0x40, // 2^30 LE
            1, 0xfd, // shift -3
            0, 0, 0x80, 0x3f, 0x80, // 1.0f32 LE, -128
        ];
        assert_eq!(bytes, expect);
        let w: LayerWire<'_> = postcard::from_bytes(&bytes).unwrap();
        assert_eq!(w.weights, &[0xff, 2]);
        assert_eq!(
            wire_channels(&w).collect::<vec::Vec<_>>(),
            [(-2, 1 << 30, -3)]
        );
    }

    #[test]
    fn capped_counts_past_its_capacity() {
        let bytes = postcard::to_allocvec(&[1u64, 2, 3, 4, 5][..]).unwrap();
        let c: Capped<u64, 3> = postcard::from_bytes(&bytes).unwrap();
        assert_eq!(c.len, 5);
        assert_eq!(c.items.as_slice(), &[1, 2, 3]);
    }

    #[test]
    fn topology_checks_capacities() {
        let t = Topology::new(64, &[512, 256], 128, 128, &[9, 9, 7, 7, 7, 7, 6]).unwrap();
        assert!(t.fits_action_grid());
        assert_eq!(t.trunk_out(), 256);
        assert_eq!(t.layer_count(), 2 + 2 + 14);
        assert_eq!(
            t.weight_count(),
            64 * 512 + 512 * 256 + 256 * 128 + 128 + 7 * 256 * 128 + 128 * 52
        );
        assert_eq!(t.channel_count(), 512 + 256 + 128 + 1 + 7 * 128 + 52);
        let e = Err(FormatError::TooLarge);
        assert_eq!(Topology::new(MAX_INPUTS + 1, &[4], 2, 2, &[3]), e);
        assert_eq!(Topology::new(3, &[MAX_WIDTH + 1], 2, 2, &[3]), e);
        assert_eq!(Topology::new(3, &[4, 4, 4, 4], 2, 2, &[3]), e);
        assert_eq!(Topology::new(3, &[4], MAX_HIDDEN + 1, 2, &[3]), e);
        assert_eq!(Topology::new(3, &[4], 2, 2, &[MAX_SUB_ACTIONS + 1]), e);
        assert_eq!(Topology::new(3, &[4], 2, 2, &[2; MAX_BRANCHES + 1]), e);
        assert_eq!(Topology::new(128, &[512, 512, 512], 2, 2, &[3]), e);
        let z = Err(FormatError::InvalidTopology);
        assert_eq!(Topology::new(0, &[4], 2, 2, &[3]), z);
        assert_eq!(Topology::new(3, &[4, 0], 2, 2, &[3]), z);
        assert_eq!(Topology::new(3, &[4], 2, 2, &[]), z);
        assert_eq!(Topology::new(3, &[4], 2, 2, &[3, 0]), z);
        // No trunk at all is a valid (if small) network.
        assert_eq!(
            Topology::new(3, &[], 2, 2, &[3]).map(|t| t.trunk_out()),
            Ok(3)
        );
    }
}
