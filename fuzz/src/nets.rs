//! Small valid int8 weight files, built from a seed with the recipe of the firmware's tests
//! (`firmware/tests/common/mod.rs`, `random_int8_net`): random int8 weights, biases of a few
//! thousand, Q31 multipliers aimed at outputs of some tens of units, one shared Q scale; put
//! together and encoded by the firmware's owned networks (`format::owned`).
//!
//! They seed the `weight_file` corpus ([`seed_files`]), are the network every `weight_file`
//! input is loaded over ([`base_file`]), and decide the `auction_book` target's auctions
//! ([`auction_file`], 43 inputs and the action grid's branches).

use robocluster_firmware::format;
use robocluster_firmware::format::owned::{Layer, Network, Role, Shape};
use robocluster_firmware::quant::{self, ActivationWidth, QuantParams};
use robocluster_shared::action::SUB_ACTIONS;
use robocluster_shared::observation::STATE_LEN;
use robocluster_shared::rng::Rng;

/// A random but well-scaled layer (`gain` widens the output's spread: 256 for a layer
/// writing i16, 1/256 for one reading them); about one channel in 16 gets a zero multiplier
/// (allowed by the format: the channel then outputs its zero point).
fn random_layer(g: &mut Rng, rows: usize, cols: usize, output: QuantParams, gain: f64) -> Layer {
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

/// The weight file of a random network of `shape` with heads of width `heads` (16x8 heads:
/// zero points 0), from `seed`.
pub fn random_file(seed: u64, shape: &Shape, heads: ActivationWidth) -> Vec<u8> {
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
    let wide = heads == ActivationWidth::I16;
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
    let net = Network::build(shape.clone(), input, heads, |l| {
        let layer = match l.role {
            Role::Trunk => {
                let out = act(&mut g);
                random_layer(&mut g, l.rows, l.cols, out, 1.0)
            }
            Role::HeadHidden => {
                let out = head_act(&mut g);
                random_layer(&mut g, l.rows, l.cols, out, up)
            }
            Role::HeadOut => random_layer(&mut g, l.rows, l.cols, q, down),
        };
        Ok::<_, format::FormatError>(layer)
    });
    net.and_then(|n| n.encode())
        .expect("a small network encodes")
}

/// The network every `weight_file` input is loaded over (so that a rejected file can be
/// checked to leave a loaded model unchanged): 5 inputs, trunk 7, heads of 3 and 2,
/// branches 3-2.
pub fn base_file() -> Vec<u8> {
    let shape = Shape::new(5, &[7], 3, 2, &[3, 2]);
    random_file(0xBA5E, &shape, ActivationWidth::I16)
}

/// The seed and shape of the network that decides the `auction_book` target's auctions:
/// the auction's [`STATE_LEN`] inputs, a trunk of 16, heads of 8, and the action grid's
/// branches ([`SUB_ACTIONS`]), so that [`robocluster_firmware::Auctioneer::new`] accepts
/// it; 16x8 heads.
fn auction_net() -> (u64, Shape) {
    (0xA0C7, Shape::new(STATE_LEN, &[16], 8, 8, &SUB_ACTIONS))
}

/// The weight file of [`auction_net`].
pub fn auction_file() -> Vec<u8> {
    let (seed, shape) = auction_net();
    random_file(seed, &shape, ActivationWidth::I16)
}

/// The seed corpus of the `weight_file` target: `(file name, bytes)`, each a few KB at most,
/// spanning the format's corners (no trunk, three trunk layers, widths that are not
/// multiples of 16, one and eight branches, 1 and 16 sub-actions).
pub fn seed_files() -> Vec<(&'static str, Vec<u8>)> {
    use ActivationWidth::{I16, I8};
    let (auction_seed, auction_shape) = auction_net();
    let nets = [
        (
            "tiny_3in_trunk4.rcq8",
            1,
            Shape::new(3, &[4], 2, 2, &[3, 2]),
            I8,
        ),
        ("no_trunk.rcq8", 2, Shape::new(5, &[], 3, 2, &[4]), I16),
        (
            "three_trunk_layers.rcq8",
            3,
            Shape::new(17, &[20, 9, 33], 5, 6, &[2, 16, 1]),
            I8,
        ),
        (
            "eight_branches.rcq8",
            4,
            Shape::new(8, &[12], 4, 3, &[1, 2, 3, 4, 5, 6, 7, 16]),
            I16,
        ),
        (
            "one_input_one_action.rcq8",
            5,
            Shape::new(1, &[1], 1, 1, &[1]),
            I8,
        ),
        ("auction_grid_43in.rcq8", auction_seed, auction_shape, I16),
    ];
    let mut files: Vec<(&'static str, Vec<u8>)> = nets
        .iter()
        .map(|(name, seed, shape, heads)| (*name, random_file(*seed, shape, *heads)))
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

    #[test]
    fn the_built_files_are_the_committed_seeds() {
        // `examples/make_seeds.rs` wrote `seeds/weight_file/` from `seed_files`: a change of
        // the recipe (or of the firmware's encoder) shows here; re-run it if it is meant.
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("seeds/weight_file");
        for (name, bytes) in seed_files() {
            let committed = std::fs::read(dir.join(name)).unwrap();
            assert!(committed == bytes, "{name} differs from seeds/weight_file");
        }
    }
}
