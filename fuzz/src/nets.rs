//! Small valid int8 weight files, built from a seed with the recipe of the firmware's tests
//! (`firmware/tests/common/mod.rs`, `random_int8_net`): random int8 weights, biases of a few
//! thousand, Q31 multipliers aimed at outputs of some tens of units, one shared Q scale.
//!
//! They seed the `weight_file` corpus ([`seed_files`]), are the network every `weight_file`
//! input is loaded over ([`base_file`]), and decide the `auction_book` target's auctions
//! ([`auction_file`], 43 inputs and the action grid's branches).

use robocluster_firmware::format::{self, HeadRef, LayerRef, NetworkRef, TopologyRef};
use robocluster_firmware::quant::{self, ActivationWidth, QuantParams};
use robocluster_shared::action::SUB_ACTIONS;
use robocluster_shared::observation::STATE_LEN;
use robocluster_shared::rng::Rng;

/// One quantized layer in owned buffers.
#[derive(Clone, Debug)]
struct Layer {
    weights: Vec<i8>,
    bias: Vec<i32>,
    multiplier: Vec<i32>,
    shift: Vec<i8>,
    output: QuantParams,
}

impl Layer {
    fn view(&self) -> LayerRef<'_> {
        LayerRef {
            weights: &self.weights,
            bias: &self.bias,
            multiplier: &self.multiplier,
            shift: &self.shift,
            output: self.output,
        }
    }

    /// Random but well-scaled (`gain` widens the output's spread: 256 for a layer writing
    /// i16, 1/256 for one reading them); about one channel in 16 gets a zero multiplier
    /// (allowed by the format: the channel then outputs its zero point).
    fn random(g: &mut Rng, rows: usize, cols: usize, output: QuantParams, gain: f64) -> Layer {
        let weights = (0..rows * cols).map(|_| g.int(-127, 127) as i8).collect();
        let bias = (0..rows).map(|_| g.int(-1500, 1500) as i32).collect();
        let target = gain * 48.0 / ((cols.max(1) as f64).sqrt() * 5476.0);
        let mut multiplier = Vec::with_capacity(rows);
        let mut shift = Vec::with_capacity(rows);
        for _ in 0..rows {
            let real = target * (0.5 + f64::from(g.next_u32() % 1000) / 1000.0);
            let (m, s) = quant::quantize_multiplier(real).expect("a small positive multiplier");
            // Now and then a zero multiplier, which the format allows.
            let m = if g.next_u32().is_multiple_of(16) {
                0
            } else {
                m
            };
            multiplier.push(m);
            shift.push(s as i8);
        }
        Layer {
            weights,
            bias,
            multiplier,
            shift,
            output,
        }
    }
}

/// The shape of a network: inputs, trunk widths, value and branch hidden widths, branches.
#[derive(Clone, Copy, Debug)]
pub struct Shape<'a> {
    /// Length of the state vector.
    pub inputs: usize,
    /// Trunk widths (0 to 3 layers).
    pub trunk: &'a [usize],
    /// Hidden width of the value head.
    pub value_hidden: usize,
    /// Hidden width of every branch.
    pub branch_hidden: usize,
    /// Sub-actions of each branch.
    pub sub_actions: &'a [usize],
    /// Width of the heads' hidden activations (16x8 heads: zero points 0).
    pub heads: ActivationWidth,
}

/// The weight file of a random network of `shape`, from `seed`.
pub fn random_file(seed: u64, shape: Shape<'_>) -> Vec<u8> {
    let mut g = Rng::new(seed);
    let q = QuantParams {
        scale: 0.001_953_125, // 2^-9, bit-identical on every head
        zero_point: 0,
    };
    let act = |g: &mut Rng| QuantParams {
        scale: 0.01 + (g.next_u32() % 100) as f32 * 1e-4,
        // Mostly the ReLU's -128, sometimes anything.
        zero_point: if g.next_u32().is_multiple_of(4) {
            g.int(-128, 127) as i8
        } else {
            -128
        },
    };
    let input = QuantParams {
        scale: 1.0 / 64.0,
        zero_point: g.int(-5, 5) as i8,
    };
    let mut cols = shape.inputs;
    let mut trunk = Vec::new();
    for &w in shape.trunk {
        let out = act(&mut g);
        trunk.push(Layer::random(&mut g, w, cols, out, 1.0));
        cols = w;
    }
    let wide = shape.heads == ActivationWidth::I16;
    let (up, down) = if wide {
        (256.0, 1.0 / 256.0)
    } else {
        (1.0, 1.0)
    };
    let head_act = |g: &mut Rng| {
        let p = act(g);
        if wide {
            QuantParams {
                scale: p.scale / 128.0,
                zero_point: 0,
            }
        } else {
            p
        }
    };
    let vh = head_act(&mut g);
    let value = (
        Layer::random(&mut g, shape.value_hidden, cols, vh, up),
        Layer::random(&mut g, 1, shape.value_hidden, q, down),
    );
    let branches: Vec<(Layer, Layer)> = shape
        .sub_actions
        .iter()
        .map(|&n| {
            let bh = head_act(&mut g);
            (
                Layer::random(&mut g, shape.branch_hidden, cols, bh, up),
                Layer::random(&mut g, n, shape.branch_hidden, q, down),
            )
        })
        .collect();
    let trunk_refs: Vec<LayerRef<'_>> = trunk.iter().map(Layer::view).collect();
    let branch_refs: Vec<HeadRef<'_>> = branches
        .iter()
        .map(|(h, o)| HeadRef {
            hidden: h.view(),
            out: o.view(),
        })
        .collect();
    let net = NetworkRef {
        topology: TopologyRef {
            inputs: shape.inputs,
            trunk: shape.trunk,
            value_hidden: shape.value_hidden,
            branch_hidden: shape.branch_hidden,
            sub_actions: shape.sub_actions,
        },
        input,
        trunk: &trunk_refs,
        value: HeadRef {
            hidden: value.0.view(),
            out: value.1.view(),
        },
        branches: &branch_refs,
        head_activations: shape.heads,
    };
    let n = format::encoded_len(&net).expect("a small network encodes");
    let mut out = vec![0u8; n];
    let written = format::encode(&net, &mut out).expect("buffer of encoded_len bytes");
    assert_eq!(written, n);
    out
}

/// The network every `weight_file` input is loaded over (so that a rejected file can be
/// checked to leave a loaded model unchanged): 5 inputs, trunk 7, heads of 3 and 2,
/// branches 3-2.
pub fn base_file() -> Vec<u8> {
    random_file(
        0xBA5E,
        Shape {
            inputs: 5,
            trunk: &[7],
            value_hidden: 3,
            branch_hidden: 2,
            sub_actions: &[3, 2],
            heads: ActivationWidth::I16,
        },
    )
}

/// The network that decides the `auction_book` target's auctions: the auction's
/// [`STATE_LEN`] inputs, a trunk of 16, heads of 8, and the action grid's branches
/// ([`SUB_ACTIONS`]), so that [`robocluster_firmware::Auctioneer::new`] accepts it.
pub fn auction_file() -> Vec<u8> {
    random_file(
        0xA0C7,
        Shape {
            inputs: STATE_LEN,
            trunk: &[16],
            value_hidden: 8,
            branch_hidden: 8,
            sub_actions: &SUB_ACTIONS,
            heads: ActivationWidth::I16,
        },
    )
}

/// The seed corpus of the `weight_file` target: `(file name, bytes)`, each a few KB at most,
/// spanning the format's corners (no trunk, three trunk layers, widths that are not
/// multiples of 16, one and eight branches, 1 and 16 sub-actions).
pub fn seed_files() -> Vec<(&'static str, Vec<u8>)> {
    let shapes: [(&'static str, u64, Shape<'static>); 6] = [
        (
            "tiny_3in_trunk4.rcq8",
            1,
            Shape {
                inputs: 3,
                trunk: &[4],
                value_hidden: 2,
                branch_hidden: 2,
                sub_actions: &[3, 2],
                heads: ActivationWidth::I8,
            },
        ),
        (
            "no_trunk.rcq8",
            2,
            Shape {
                inputs: 5,
                trunk: &[],
                value_hidden: 3,
                branch_hidden: 2,
                sub_actions: &[4],
                heads: ActivationWidth::I16,
            },
        ),
        (
            "three_trunk_layers.rcq8",
            3,
            Shape {
                inputs: 17,
                trunk: &[20, 9, 33],
                value_hidden: 5,
                branch_hidden: 6,
                sub_actions: &[2, 16, 1],
                heads: ActivationWidth::I8,
            },
        ),
        (
            "eight_branches.rcq8",
            4,
            Shape {
                inputs: 8,
                trunk: &[12],
                value_hidden: 4,
                branch_hidden: 3,
                sub_actions: &[1, 2, 3, 4, 5, 6, 7, 16],
                heads: ActivationWidth::I16,
            },
        ),
        (
            "one_input_one_action.rcq8",
            5,
            Shape {
                inputs: 1,
                trunk: &[1],
                value_hidden: 1,
                branch_hidden: 1,
                sub_actions: &[1],
                heads: ActivationWidth::I8,
            },
        ),
        (
            "auction_grid_43in.rcq8",
            0xA0C7,
            Shape {
                inputs: STATE_LEN,
                trunk: &[16],
                value_hidden: 8,
                branch_hidden: 8,
                sub_actions: &SUB_ACTIONS,
                heads: ActivationWidth::I16,
            },
        ),
    ];
    let mut files: Vec<(&'static str, Vec<u8>)> = shapes
        .iter()
        .map(|&(name, seed, shape)| (name, random_file(seed, shape)))
        .collect();
    // A version 1 file (int8 heads, no width byte), which the firmware still reads.
    if let Some(v1) = files.first().and_then(|(_, f)| as_version_1(f)) {
        files.push(("tiny_3in_trunk4_v1.rcq8", v1));
    }
    files
}

/// A version 2 file of int8 heads as the version 1 file of the same network: the payload
/// without its last byte (the width, 8), resealed with version 1. `None` for 16x8 heads.
pub fn as_version_1(file: &[u8]) -> Option<Vec<u8>> {
    let payload = file.get(format::HEADER_LEN..file.len().checked_sub(format::CRC_LEN)?)?;
    let (&width, body) = payload.split_last()?;
    if width != 8 {
        return None;
    }
    seal(body, 1)
}

/// `payload` in a weight file's container: the magic, `version`, the payload's length, the
/// payload and the CRC-32 of all of it. `None` if the payload is longer than `u32::MAX`.
pub fn seal(payload: &[u8], version: u16) -> Option<Vec<u8>> {
    let mut f = Vec::with_capacity(format::HEADER_LEN + payload.len() + format::CRC_LEN);
    f.extend_from_slice(&format::MAGIC);
    f.extend_from_slice(&version.to_le_bytes());
    f.extend_from_slice(&u32::try_from(payload.len()).ok()?.to_le_bytes());
    f.extend_from_slice(payload);
    let crc = format::crc32(&f);
    f.extend_from_slice(&crc.to_le_bytes());
    Some(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_built_file_is_valid_and_small() {
        for (name, bytes) in seed_files() {
            assert!(format::check(&bytes).is_ok(), "{name}");
            assert!(bytes.len() < 8 * 1024, "{name}: {} bytes", bytes.len());
        }
        let files = seed_files();
        let (v2, v1) = (&files[0].1, &files.last().unwrap().1);
        assert_eq!(format::check(v2), format::check(v1));
        assert_eq!(u16::from_le_bytes([v1[4], v1[5]]), 1);
        let t = format::check(&auction_file()).unwrap();
        assert!(t.fits_action_grid() && t.inputs() == STATE_LEN);
        assert!(format::check(&base_file()).is_ok());
    }
}
