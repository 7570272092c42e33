//! Broken weight files: each is rejected with its own error, none panics, and a rejected
//! file leaves a loaded model as it was.

mod common;

use common::{load, payload, random_int8_net, seal, tiny, with_i16_heads, Net, Rng};
use robocluster_firmware::format::{self, FormatError, HEADER_LEN, MIN_VERSION, VERSION};
use robocluster_firmware::model::{
    MAX_BRANCHES, MAX_HIDDEN, MAX_INPUTS, MAX_SUB_ACTIONS, MAX_TRUNK_LAYERS, MAX_WIDTH,
};
use robocluster_firmware::quant::{ActivationWidth, QuantParams};
use robocluster_firmware::{Model, Scratch};

fn load_err(bytes: &[u8]) -> FormatError {
    let mut m = Box::new(Model::new());
    let e = m.load_into(bytes).unwrap_err();
    assert!(!m.is_loaded());
    // The loader and the host-side checker agree.
    assert_eq!(format::check(bytes), Err(e));
    e
}

fn rejected(net: &Net) -> FormatError {
    load_err(&net.encode().unwrap())
}

#[test]
fn every_truncation_is_truncated() {
    let file = tiny().encode().unwrap();
    assert!(
        file.len() < 400,
        "keep the exhaustive tests small: {}",
        file.len()
    );
    for n in 0..file.len() {
        assert_eq!(
            load_err(&file[..n]),
            FormatError::Truncated,
            "prefix of {n} bytes"
        );
    }
    let mut longer = file.clone();
    longer.push(0);
    assert_eq!(load_err(&longer), FormatError::TrailingBytes);
}

#[test]
fn every_single_bit_flip_is_rejected_with_its_error() {
    let file = tiny().encode().unwrap();
    let len = u32::from_le_bytes(file[6..10].try_into().unwrap());
    let mut m = Box::new(Model::new());
    m.load_into(&file).unwrap();
    for byte in 0..file.len() {
        for bit in 0..8 {
            let mut f = file.clone();
            f[byte] ^= 1 << bit;
            let expected = match byte {
                0..=3 => FormatError::BadMagic,
                4..=5 => {
                    let v = u16::from_le_bytes([f[4], f[5]]);
                    FormatError::UnsupportedVersion(v)
                }
                6..=9 => {
                    let l = u32::from_le_bytes(f[6..10].try_into().unwrap());
                    if l > len {
                        FormatError::Truncated
                    } else {
                        FormatError::TrailingBytes
                    }
                }
                // CRC-32 detects every single-bit error of the payload and of itself.
                _ => FormatError::CrcMismatch,
            };
            assert_eq!(m.load_into(&f), Err(expected), "byte {byte} bit {bit}");
            // The model still holds the good file.
            assert!(m.is_loaded());
        }
    }
}

#[test]
fn wrong_magic_and_newer_version() {
    let file = tiny().encode().unwrap();
    let mut f = file.clone();
    f[..4].copy_from_slice(b"RCQ4");
    assert_eq!(load_err(&f), FormatError::BadMagic);
    assert_eq!(load_err(b"GIF89a\0\0\0\0\0\0\0\0\0"), FormatError::BadMagic);
    // A newer writer, with a correct CRC: the version is checked before anything else.
    assert_eq!(
        load_err(&seal(payload(&file), VERSION + 1)),
        FormatError::UnsupportedVersion(3)
    );
    assert_eq!(
        load_err(&seal(payload(&file), 0)),
        FormatError::UnsupportedVersion(0)
    );
    // Resealing with the current version reproduces the writer's file exactly.
    assert_eq!(seal(payload(&file), VERSION), file);
    assert!(load(&file).is_loaded());
}

#[test]
fn networks_beyond_the_capacities_are_too_large() {
    let e = FormatError::TooLarge;
    let net = |inputs: usize, trunk: &[usize], vh: usize, bh: usize, subs: &[usize]| {
        random_int8_net(7, inputs, trunk, vh, bh, subs)
    };
    assert_eq!(rejected(&net(MAX_INPUTS + 1, &[4], 2, 2, &[3, 2])), e);
    assert_eq!(rejected(&net(3, &[MAX_WIDTH + 1], 2, 2, &[3, 2])), e);
    assert_eq!(
        rejected(&net(3, &[4; MAX_TRUNK_LAYERS + 1], 2, 2, &[3, 2])),
        e
    );
    assert_eq!(rejected(&net(3, &[4], MAX_HIDDEN + 1, 2, &[3, 2])), e);
    assert_eq!(rejected(&net(3, &[4], 2, MAX_HIDDEN + 1, &[3, 2])), e);
    assert_eq!(rejected(&net(3, &[4], 2, 2, &[MAX_SUB_ACTIONS + 1])), e);
    assert_eq!(rejected(&net(3, &[4], 2, 2, &[2; MAX_BRANCHES + 1])), e);
    // Every dimension within its bound, but 589 824 weights > the 524 288 of the pool.
    assert_eq!(rejected(&net(MAX_INPUTS, &[MAX_WIDTH; 3], 2, 2, &[3])), e);
    // Zero dimensions.
    let z = FormatError::InvalidTopology;
    assert_eq!(rejected(&net(0, &[4], 2, 2, &[3, 2])), z);
    assert_eq!(rejected(&net(3, &[4, 0], 2, 2, &[3, 2])), z);
    assert_eq!(rejected(&net(3, &[4], 0, 2, &[3, 2])), z);
    assert_eq!(rejected(&net(3, &[4], 2, 2, &[3, 0])), z);
    assert_eq!(rejected(&net(3, &[4], 2, 2, &[])), z);
}

#[test]
fn lengths_that_disagree_with_the_topology_are_inconsistent() {
    let e = FormatError::Inconsistent;
    let edit = |f: &dyn Fn(&mut Net)| {
        let mut n = tiny();
        f(&mut n);
        rejected(&n)
    };
    assert_eq!(
        edit(&|n| {
            n.trunk[0].weights.pop();
        }),
        e
    );
    assert_eq!(edit(&|n| n.trunk[0].weights.push(0)), e);
    assert_eq!(edit(&|n| n.value.out.bias.push(0)), e);
    assert_eq!(
        edit(&|n| {
            n.branches[1].out.multiplier.pop();
        }),
        e
    );
    assert_eq!(edit(&|n| n.branches[0].hidden.shift.push(0)), e);
    // The topology says a trunk of one layer, the file carries none / two.
    assert_eq!(edit(&|n| n.trunk.clear()), e);
    assert_eq!(edit(&|n| n.trunk.push(n.trunk[0].clone())), e);
    // Two branches announced, one / three written.
    assert_eq!(edit(&|n| drop(n.branches.pop())), e);
    assert_eq!(edit(&|n| n.branches.push(n.branches[0].clone())), e);
    // A layer of the wrong shape for its place (branch 1's output is 2 x 2, not 3 x 2).
    assert_eq!(edit(&|n| n.branches[1].out = n.branches[0].out.clone()), e);
}

#[test]
fn bad_scales_multipliers_and_biases() {
    let edit = |f: &dyn Fn(&mut Net)| {
        let mut n = tiny();
        f(&mut n);
        rejected(&n)
    };
    let s = FormatError::InvalidScale;
    for bad in [0.0, -0.5, f32::NAN, f32::INFINITY, 1e-40] {
        assert_eq!(edit(&|n| n.input.scale = bad), s, "input scale {bad}");
        assert_eq!(
            edit(&|n| n.trunk[0].output.scale = bad),
            s,
            "hidden scale {bad}"
        );
        assert_eq!(
            edit(&|n| n.value.out.output.scale = bad),
            s,
            "q scale {bad}"
        );
    }
    // Heads on different Q scales, or with a zero point.
    assert_eq!(edit(&|n| n.branches[1].out.output.scale = 0.5), s);
    assert_eq!(
        edit(&|n| n.value.out.output = QuantParams {
            scale: 0.5,
            zero_point: 0
        }),
        s
    );
    assert_eq!(edit(&|n| n.branches[0].out.output.zero_point = 1), s);

    let m = FormatError::InvalidMultiplier;
    assert_eq!(edit(&|n| n.trunk[0].multiplier[2] = 5), m);
    assert_eq!(edit(&|n| n.trunk[0].multiplier[2] = (1 << 30) - 1), m);
    assert_eq!(edit(&|n| n.value.hidden.multiplier[0] = -(1 << 30)), m);
    assert_eq!(edit(&|n| n.branches[1].hidden.shift[1] = 31), m);
    assert_eq!(edit(&|n| n.branches[1].out.shift[0] = -32), m);
    // Zero multipliers and the extreme shifts are valid.
    for f in [
        &(|n: &mut Net| n.trunk[0].multiplier[2] = 0) as &dyn Fn(&mut Net),
        &|n| n.trunk[0].shift[0] = 30,
        &|n| n.trunk[0].shift[0] = -31,
    ] {
        let mut n = tiny();
        f(&mut n);
        assert!(format::check(&n.encode().unwrap()).is_ok());
    }

    // Input zero point 1 and a row sum of 6: i32::MIN - 6 overflows when folded.
    assert_eq!(
        edit(&|n| n.trunk[0].bias[0] = i32::MIN),
        FormatError::BiasOverflow
    );
    assert!(format::check(&{
        let mut n = tiny();
        n.trunk[0].bias[0] = i32::MIN + 6;
        n.encode().unwrap()
    })
    .is_ok());
}

#[test]
fn payload_framing_errors() {
    let file = tiny().encode().unwrap();
    let p = payload(&file);
    // Valid CRC, but a byte after the network inside the payload.
    let mut longer = p.to_vec();
    longer.push(0);
    assert_eq!(
        load_err(&seal(&longer, VERSION)),
        FormatError::TrailingBytes
    );
    // Valid CRC, payload cut short: does not decode.
    assert_eq!(
        load_err(&seal(&p[..p.len() - 1], VERSION)),
        FormatError::Decode
    );
    assert_eq!(load_err(&seal(&[], VERSION)), FormatError::Decode);
    // A sequence length beyond the input.
    assert_eq!(
        load_err(&seal(&[3, 0xff, 0xff, 0xff, 0x0f], VERSION)),
        FormatError::Decode
    );
    // The encoder refuses every buffer that is too small.
    let net = tiny();
    let full = net.encode().unwrap();
    assert_eq!(full.len(), HEADER_LEN + p.len() + 4);
    let mut buf = vec![0u8; full.len()];
    net.with_view(|view| {
        for n in 0..full.len() {
            assert_eq!(
                format::encode(view, &mut buf[..n]),
                Err(FormatError::BufferTooSmall)
            );
        }
        assert_eq!(format::encode(view, &mut buf), Ok(full.len()));
    });
    assert_eq!(buf, full);
}

#[test]
fn a_rejected_file_leaves_the_loaded_model_unchanged() {
    let good = tiny().encode().unwrap();
    let mut m = Box::new(Model::new());
    m.load_into(&good).unwrap();
    let mut s = Scratch::new();
    let before = m.forward(&[1.0, -2.0, 3.0], &mut s).unwrap();
    let mut other = tiny();
    other.branches[0].out.bias[0] = 1000;
    let mut bad = other.encode().unwrap();
    let last = bad.len() - 1;
    bad[last] ^= 1;
    assert_eq!(m.load_into(&bad), Err(FormatError::CrcMismatch));
    other.trunk[0].multiplier[0] = 3;
    assert_eq!(
        m.load_into(&other.encode().unwrap()),
        Err(FormatError::InvalidMultiplier)
    );
    assert_eq!(m.forward(&[1.0, -2.0, 3.0], &mut s), Ok(before));
    m.unload();
    assert!(!m.is_loaded());
}

/// Random corruptions behind a valid CRC (what a buggy writer could produce): every one is
/// either rejected or loads into a model whose forward pass runs; none panics.
#[test]
fn corrupted_payloads_with_valid_crc_never_panic() {
    let file = tiny().encode().unwrap();
    let p = payload(&file).to_vec();
    let mut g = Rng::new(99);
    let mut m = Box::new(Model::new());
    let mut s = Scratch::new();
    let (mut ok, mut err) = (0, 0);
    for _ in 0..3000 {
        let mut q = p.clone();
        for _ in 0..g.int(1, 3) {
            let i = g.int(0, q.len() as i64 - 1) as usize;
            q[i] = g.next_u32() as u8;
        }
        if g.int(0, 9) == 0 {
            q.truncate(g.int(0, q.len() as i64) as usize);
        }
        match m.load_into(&seal(&q, VERSION)) {
            Ok(()) => {
                ok += 1;
                let n = m.topology().inputs();
                let x: Vec<i8> = (0..n).map(|_| g.int(-128, 127) as i8).collect();
                m.forward_quantized(&x, &mut s).unwrap();
            }
            Err(_) => err += 1,
        }
    }
    assert!(ok > 0 && err > 0, "ok {ok} err {err}");
}

/// `tiny()` with 16x8 heads.
fn tiny_16x8() -> Net {
    with_i16_heads(tiny())
}

#[test]
fn version_1_files_still_load_as_int8_heads() {
    // A version 1 payload is the version 2 payload of int8 heads without its last byte.
    let file = tiny().encode().unwrap();
    let p = payload(&file);
    assert_eq!(p.last(), Some(&8));
    let v1 = seal(&p[..p.len() - 1], MIN_VERSION);
    assert_eq!(MIN_VERSION, 1);
    let (a, b) = (load(&v1), load(&file));
    assert_eq!(a.head_activations(), ActivationWidth::I8);
    let mut s = Scratch::new();
    let x = [1.0, -2.0, 3.0];
    assert_eq!(a.forward(&x, &mut s), b.forward(&x, &mut s));
    // Version 1 has no width byte: the version 2 payload read as version 1 has a byte left.
    assert_eq!(load_err(&seal(p, 1)), FormatError::TrailingBytes);
}

#[test]
fn head_activations_are_checked() {
    let file = tiny_16x8().encode().unwrap();
    assert_eq!(payload(&file).last(), Some(&16));
    assert!(load(&file).is_loaded());
    // A width that is neither 8 nor 16, behind a valid CRC.
    for bits in [0u8, 4, 12, 32, 255] {
        let mut p = payload(&file).to_vec();
        *p.last_mut().unwrap() = bits;
        assert_eq!(
            load_err(&seal(&p, VERSION)),
            FormatError::UnsupportedActivation(bits)
        );
    }
    // i16 activations are symmetric: a head's hidden zero point must be 0.
    let mut n = tiny_16x8();
    n.branches[1].hidden.output.zero_point = -128;
    assert_eq!(rejected(&n), FormatError::InvalidScale);
    // The trunk stays int8 with its own zero point: valid.
    let mut n = tiny_16x8();
    n.trunk[0].output.zero_point = -100;
    assert!(format::check(&n.encode().unwrap()).is_ok());
    // The i32 accumulator of an i16-input row: |bias| + 32767 * sum |W| <= i32::MAX.
    // Branch 0's output row 0 is [1, 1]: the bound is i32::MAX - 65 534.
    let limit = i32::MAX - 2 * 32767;
    for (bias, ok) in [
        (limit, true),
        (limit + 1, false),
        (-limit, true),
        (-limit - 1, false),
    ] {
        let mut n = tiny_16x8();
        n.branches[0].out.bias[0] = bias;
        let r = format::check(&n.encode().unwrap()).map(|_| ());
        let want = if ok {
            Ok(())
        } else {
            Err(FormatError::AccumulatorOverflow)
        };
        assert_eq!(r, want, "bias {bias}");
    }
    // The same bias with int8 heads has no such bound (its accumulator reads i8).
    let mut n = tiny();
    n.branches[0].out.bias[0] = limit + 1;
    assert!(format::check(&n.encode().unwrap()).is_ok());
}
