//! The integer forward pass gives the same bits on every target.
//!
//! Pseudo-random networks are built from fixed seeds, encoded, loaded and run on fixed
//! states; a digest of every Q-value, value, decision and dequantized value must equal a
//! literal computed once on x86-64. The same tests run on aarch64 under qemu
//! (`cargo test -p robocluster-firmware --target aarch64-unknown-linux-gnu`), where the
//! auto-vectorized NEON dot product must land on the same literal.

mod common;

use common::{load, random_int8_net, random_net, Digest, Rng};
use robocluster_firmware::format;
use robocluster_firmware::model::{MAX_WEIGHTS, MODEL_BYTES, TILED_BYTES};
use robocluster_firmware::quant::ActivationWidth;
use robocluster_firmware::{Model, Scratch};
use robocluster_shared::action::SUB_ACTIONS;

/// Runs `states` float states and as many raw int8 inputs through `model`.
fn run(model: &Model, seed: u64, states: usize) -> (u64, Vec<[usize; 7]>) {
    let n = model.topology().inputs();
    let mut g = Rng::new(seed);
    let mut s = Scratch::new();
    let mut dg = Digest::new();
    let mut decisions = Vec::new();
    for k in 0..states {
        // Mostly within the input range (scale 1/64 covers [-2, 2)), some beyond it.
        let spread = if k % 4 == 3 { 4.0 } else { 1.5 };
        let x: Vec<f32> = (0..n).map(|_| g.signed_unit_f32() * spread).collect();
        let d = model.forward(&x, &mut s).unwrap();
        dg.decision_and_reals(&d);
        decisions.push(d.action_indices().unwrap());
        let xq: Vec<i8> = (0..n).map(|_| g.int(-128, 127) as i8).collect();
        let d = model.forward_quantized(&xq, &mut s).unwrap();
        dg.decision_and_reals(&d);
    }
    (dg.value(), decisions)
}

#[test]
fn medium_network_digest_is_target_independent() {
    // 40 inputs (a tail of 8 after two 16-lane chunks), trunk 96-64, heads of 32.
    let net = random_int8_net(0x5eed_0001, 40, &[96, 64], 32, 32, &SUB_ACTIONS);
    let file = net.encode().unwrap();
    let model = load(&file);
    assert!(model.topology().fits_action_grid());
    // The file itself is the same bytes everywhere.
    let mut fd = Digest::new();
    fd.bytes(&file);
    let (digest, decisions) = run(&model, 42, 64);
    // Decisions are spread over the grid (the network is not degenerate).
    for b in 0..7 {
        let distinct: std::collections::BTreeSet<_> = decisions.iter().map(|d| d[b]).collect();
        assert!(distinct.len() >= 2, "branch {b} always picks {distinct:?}");
    }
    println!("file {:#018x} forward {:#018x}", fd.value(), digest);
    assert_eq!((fd.value(), digest), (FILE_DIGEST, FORWARD_DIGEST));
}

const FILE_DIGEST: u64 = 0x9a6c_be9b_7014_515d;
const FORWARD_DIGEST: u64 = 0x0886_c769_25f3_1124;

#[test]
fn reference_network_fits_and_is_target_independent() {
    // The paper's reference sizes: trunk 512-256, heads of 128, the 7 branches of the action
    // grid; 64 inputs.
    let net = random_int8_net(0x5eed_0002, 64, &[512, 256], 128, 128, &SUB_ACTIONS);
    let file = net.encode().unwrap();
    // 432 768 weights + 1 845 x (4 + 4 + 1) channel bytes + 260 bytes of header, topology,
    // quantization parameters, length prefixes, the head width and CRC.
    assert_eq!(file.len(), 449_633);
    let t = format::check(&file).unwrap();
    assert_eq!(t.weight_count(), 432_768);
    assert!(t.weight_count() <= MAX_WEIGHTS);
    // The VNNI build's tiled copy of the weights comes on top (0 bytes elsewhere).
    const { assert!(MODEL_BYTES - TILED_BYTES < 560 * 1024) };
    let model = load(&file);
    let (digest, decisions) = run(&model, 43, 4);
    for d in &decisions {
        robocluster_shared::action::Action::from_indices(d).unwrap();
    }
    println!("reference forward {digest:#018x}");
    assert_eq!(digest, REFERENCE_DIGEST);
}

const REFERENCE_DIGEST: u64 = 0x0aa9_459f_f83f_6142;

#[test]
fn network_with_16x8_heads_is_target_independent() {
    // The medium network's shape with i16 head activations: the i8 x i8 heads' hidden layers
    // write i16, the output layers multiply i16 x i8. Portable and build kernels agree.
    // Seed 0x5eed_0004: with shared's generator, 0x5eed_0003's network always picks the same
    // sub-action in branch 6 on these states (1 of the 12 seeds from it on does).
    let net = random_net(
        0x5eed_0004,
        (40, &[96, 64], 32, 32, &SUB_ACTIONS),
        ActivationWidth::I16,
    );
    let model = load(&net.encode().unwrap());
    assert_eq!(model.head_activations(), ActivationWidth::I16);
    let (digest, decisions) = run(&model, 44, 64);
    for b in 0..7 {
        let distinct: std::collections::BTreeSet<_> = decisions.iter().map(|d| d[b]).collect();
        assert!(distinct.len() >= 2, "branch {b} always picks {distinct:?}");
    }
    let mut g = Rng::new(45);
    let (mut s, mut t) = (Scratch::new(), Scratch::new());
    for _ in 0..32 {
        let xq: Vec<i8> = (0..40).map(|_| g.int(-128, 127) as i8).collect();
        assert_eq!(
            model.forward_quantized(&xq, &mut s),
            model.forward_quantized_portable(&xq, &mut t)
        );
    }
    println!("16x8 forward {digest:#018x}");
    assert_eq!(digest, DIGEST_16X8);
}

const DIGEST_16X8: u64 = 0x1a73_0ac5_9e8e_ca0f;
