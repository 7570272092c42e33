//! The VNNI kernel (`robocluster_firmware::simd`, x86-64 builds with AVX-VNNI enabled, e.g.
//! `RUSTFLAGS="-C target-cpu=native"`) against the portable kernel, bit for bit: whole
//! networks, the reference size and random shapes, on many random quantized states.
#![cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]

mod common;

use common::{load, random_int8_net, random_net, Rng};
use robocluster_firmware::model::VNNI_KERNEL;
use robocluster_firmware::quant::ActivationWidth;
use robocluster_firmware::Scratch;
use robocluster_shared::action::SUB_ACTIONS;

fn same_decisions(file: &[u8], inputs: usize, states: usize, g: &mut Rng) {
    let model = load(file);
    let (mut s1, mut s2) = (Scratch::new(), Scratch::new());
    for _ in 0..states {
        let x: Vec<i8> = (0..inputs).map(|_| g.int(-128, 127) as i8).collect();
        let fast = model.forward_quantized(&x, &mut s1).unwrap();
        let slow = model.forward_quantized_portable(&x, &mut s2).unwrap();
        assert_eq!(fast, slow);
        assert_eq!(fast.indices(), slow.indices());
    }
}

#[test]
fn the_reference_network_gives_the_portable_bits() {
    const { assert!(VNNI_KERNEL) };
    let mut g = Rng::new(8);
    for seed in 0..3 {
        let net = random_int8_net(seed, 43, &[512, 256], 128, 128, &SUB_ACTIONS);
        same_decisions(&net.encode().unwrap(), 43, 300, &mut g);
        // With 16x8 heads: the VNNI heads' hidden layers write i16.
        let shape = (43, &[512, 256][..], 128, 128, &SUB_ACTIONS[..]);
        let net = random_net(seed, shape, ActivationWidth::I16);
        same_decisions(&net.encode().unwrap(), 43, 300, &mut g);
    }
}

#[test]
fn random_shapes_give_the_portable_bits() {
    let mut g = Rng::new(88);
    for seed in 0..24 {
        let inputs = g.int(1, 128) as usize;
        let depth = g.int(0, 3) as usize;
        let trunk: Vec<usize> = (0..depth).map(|_| g.int(1, 200) as usize).collect();
        let (vh, bh) = (g.int(1, 128) as usize, g.int(1, 128) as usize);
        let subs: Vec<usize> = (0..g.int(1, 8)).map(|_| g.int(1, 16) as usize).collect();
        let heads = if seed % 2 == 0 {
            ActivationWidth::I8
        } else {
            ActivationWidth::I16
        };
        let net = random_net(100 + seed, (inputs, &trunk, vh, bh, &subs), heads);
        same_decisions(&net.encode().unwrap(), inputs, 40, &mut g);
    }
}
