//! # robocluster-firmware
//!
//! The learned auctioneer of robocluster as `no_std`, allocation-free firmware for a Jetson TX2
//! class aarch64 CPU: the branching dueling Q-network (BDQ, eq. 13 of Gautier et al.) trained
//! on the host, quantized (int8 weights; int8 activations in the trunk, int16 in the heads:
//! TensorFlow Lite Micro's 16x8 where int8 was measured to be too coarse) and run on fixed
//! buffers.
//!
//! The layers, bottom up:
//!
//! | module | what |
//! |---|---|
//! | [`quant`] | the scheme: per-channel symmetric int8 weights, int32 bias, asymmetric int8 activations, symmetric int16 head activations ([`quant::ActivationWidth`]), Q31 requantization (shared with the host exporter) |
//! | [`kernel`] | the `i8 x i8` and `i16 x i8` dot products (auto-vectorized) and the fully connected layer kinds |
//! | `simd` | x86-64 with AVX-VNNI only (`-C target-cpu=native`): the same layers on a tiled layout with `VPDPBUSD` (the `i16` inputs split into two bytes), bit-exact; `unsafe`, as `neon` |
//! | `neon` | aarch64 only: the `i8 x i8` layers as `SMULL` + `SMLAL2` + `SADALP` on weights laid out at load time in panels of 16 rows, bit-exact; `unsafe`, as `simd` |
//! | [`format`] | the weight file: header, postcard payload, CRC-32; the host's encoder and the checks of the loader; with the cargo feature `alloc` (off by default), `format::owned`: the owned network, its builder, encoder and decoder (the host, the tests, the fuzz targets and the harness) |
//! | [`config`] | the capacities: the largest network a [`Model`] holds |
//! | [`model`] | the capacities (re-exported), the [`Model`] in fixed buffers, its [`Scratch`] and the [`Decision`] of a forward pass |
//! | [`auctioneer`] | the learned [`Auctioneer`]: a book in, validated, encoded, decided by the int8 model, matched; the action and the allocation out |
//! | [`ptq`] | post-training quantization, the exporter's recipe: calibration ranges to quantized layers (used by the host trainer) |
//! | [`replica`] | the backup auctioneer's transfer frame: a weight file with a sequence number and CRC-32, and the backup's rule for keeping a copy (III-A-2) |
//! | [`report`] | the printed report of the harness and the bare-metal image: decision lines, FNV-1a digest |
//! | [`statefile`] | files of state vectors (text or `.f32`), written by the host and read by the harness |
//!
//! A typical use (a host test with a `Box`; firmware keeps the model in a `static`):
//!
//! ```no_run
//! use robocluster_firmware::{Auctioneer, Model};
//! # fn weights() -> &'static [u8] { &[] }
//! # fn book() -> robocluster_shared::auction::Book { unimplemented!() }
//! let mut model = Box::new(Model::new()); // or a `static`, never the stack
//! model.load_into(weights())?;            // validated first: a bad file changes nothing
//! let mut auctioneer = Auctioneer::new(&model)?;
//! let outcome = auctioneer.run(&book())?; // validate, encode, decide, match
//! let (action, allocation) = (outcome.action, outcome.allocation);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! [`Model::forward`] runs the network alone on a state vector.
//!
//! Nothing here allocates (but `format::owned`, behind the feature `alloc` that the firmware's
//! own builds leave off), nothing panics on any input (files, states, buffers), and there is
//! no `unsafe` outside the x86-64 `simd` module (compiled only when the build enables
//! AVX-VNNI) and the aarch64 `neon` module; `docs/firmware.md` gives the measured need of
//! each. The integer forward pass gives the same bits on x86-64 and aarch64; the tests
//! check it with a digest that must be equal on both (`cargo test --target
//! aarch64-unknown-linux-gnu` runs them under qemu). `docs/firmware.md` gives the file format,
//! the RAM and the stack the firmware needs.
#![no_std]
#![deny(unsafe_code)]
#![deny(missing_docs)]
// Nothing outside the tests may panic on an input: each exception below carries a comment
// proving it cannot fire.
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing
    )
)]

#[cfg(feature = "alloc")]
extern crate alloc;

pub mod auctioneer;
pub mod config;
pub mod format;
pub mod kernel;
pub mod model;
#[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
#[allow(unsafe_code)]
pub mod neon;
pub mod ptq;
pub mod quant;
pub mod replica;
pub mod report;
#[cfg(all(target_arch = "x86_64", target_feature = "avxvnni"))]
#[allow(unsafe_code)]
#[clippy::msrv = "1.89"] // the AVX-VNNI intrinsics; only this build needs them
pub mod simd;
pub mod statefile;

pub use auctioneer::{AuctionError, AuctionOutcome, Auctioneer};
pub use format::{FormatError, Topology};
pub use model::{Decision, ForwardError, Model, Scratch};
pub use quant::{QuantError, QuantParams};

#[cfg(test)]
mod tests {
    /// Integer arithmetic the int8 kernels rely on: wrapping i32 accumulation of i8 products
    /// and an arithmetic right shift with rounding give the same bits on every target.
    #[test]
    fn int8_accumulation_is_target_independent() {
        let a: [i8; 8] = [127, -128, 5, -7, 100, -100, 1, 0];
        let b: [i8; 8] = [-128, 127, 3, 9, 50, 50, -1, 77];
        let acc: i32 = a
            .iter()
            .zip(b.iter())
            .map(|(&x, &y)| x as i32 * y as i32)
            .sum();
        assert_eq!(acc, -16256 - 16256 + 15 - 63 + 5000 - 5000 - 1);
        let rounded = (acc + (1 << 3)) >> 4;
        assert_eq!(rounded, -2035);
        assert_eq!(crate::kernel::dot_i8(&a, &b), acc);
    }
}
