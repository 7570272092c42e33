//! What the NoisyNet examples (`noise_scales`, `noisy_actions`) share: loading a model given
//! on the command line.
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use burn::tensor::Device;
use robocluster_trainer::rl::net::BranchingQNet;

/// The BDQ network of `arg` (a checkpoint `model.bpk`, or a directory holding one) and its
/// file, refused unless it is a NoisyNet model (one with noise scales).
pub fn load_noisy(arg: &str) -> Result<(PathBuf, BranchingQNet)> {
    let (file, net) = load_any(arg)?;
    if !net.is_noisy() {
        bail!("{}: not a NoisyNet model (no noise scales)", file.display());
    }
    Ok((file, net))
}

/// The BDQ network of `arg` (a checkpoint `model.bpk`, or a directory holding one) and its
/// file, with or without noise scales.
pub fn load_any(arg: &str) -> Result<(PathBuf, BranchingQNet)> {
    let path = PathBuf::from(arg);
    let file = if path.is_dir() {
        path.join("model.bpk")
    } else {
        path
    };
    let net = BranchingQNet::load(&file, &Device::flex())
        .with_context(|| format!("cannot load {}", file.display()))?;
    Ok((file, net))
}
