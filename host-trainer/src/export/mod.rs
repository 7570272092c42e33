//! int8 export of a trained BDQ for the firmware.
//!
//! Post-training quantization, TensorFlow Lite Micro style: int8 symmetric weights per output
//! channel, int32 biases, int8 activations with a scale and a zero point (int16 symmetric in
//! the heads' hidden layers by default: TFLM's 16x8 scheme where the int8 activations were
//! measured to be the floor), integer requantization by a Q31 multiplier and a shift. The recipe itself (from calibrated ranges
//! to quantized tensors) is defined once, in the firmware crate
//! ([`robocluster_firmware::ptq`] over [`robocluster_firmware::quant`]); this module feeds it
//! with real data and owns the buffers:
//!
//! 1. **States of real missions** ([`calibration_states`]): missions of the shared simulator
//!    with the float BDQ deciding every auction; each auction's book is encoded with the
//!    observation function the firmware uses.
//! 2. **Function-preserving transformations** of the float network ([`FloatNet`]): the
//!    advantage layers are centred and the ReLU channels equalized across layers, so that
//!    the per-tensor int8 activation scales resolve every channel.
//! 3. **Calibration** ([`calibrate`]): the float network is run layer by layer on the states
//!    and every layer's activation range is recorded.
//! 4. **Quantization and encoding** ([`quantize_net`], [`QuantNet::encode`]): the scales of
//!    the firmware's recipe, the weights rounded by GPTQ (error compensation on the states'
//!    second moments), the biases corrected for the mean error of the rounding; the RCQ8
//!    weight file, checked by the firmware's own loader. [`Scheme`] holds these choices.
//! 5. **Agreement** ([`agreement`]): the int8 decisions (the firmware's code, built for the
//!    host) against the float network's, branch by branch.
//!
//! [`export_weights`] does all five and writes the file atomically. One module per step:
//! `states`, `float`, `calibration`, `gptq` and `quantize`, `agreement`. The exported file
//! runs in the simulator as [`crate::policies::FirmwarePolicy`], and
//! [`crate::eval::closed_loop`] runs the same missions with the float and the int8
//! auctioneer.

mod agreement;
mod calibration;
mod float;
mod gptq;
mod quantize;
mod states;

pub use agreement::{agreement, int8_decisions, Agreement};
pub use calibration::calibrate;
pub use float::{Activations, FloatNet};
use quantize::firmware_topology;
pub use quantize::{quantize, quantize_net, QuantNet, Scheme};
pub use states::{calibration_states, mission_states, read_states, write_calibration_states};

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use robocluster_firmware::format::{self};
use robocluster_firmware::Model;
use robocluster_shared::observation::STATE_LEN;
use robocluster_shared::settings::{Settings, ValidSettings};
use serde::{Deserialize, Serialize};

use crate::fsutil::write_atomic;
use crate::policies::BdqPolicy;

/// One state vector of the auction.
pub type State = [f32; STATE_LEN];

/// Default number of calibration missions: about 12 000 auction states on task set 1.
pub const DEFAULT_CALIBRATION_MISSIONS: usize = 200;

/// Default seed of the calibration missions (mission `i` is seeded `derive_seed(seed, i)`),
/// away from the evaluation runs' default seed 0.
pub const DEFAULT_CALIBRATION_SEED: u64 = 0xCA11_B8A7;

/// The mission settings a training directory was trained with (`DIR/train.json`).
pub fn training_settings(model_dir: &Path) -> Result<ValidSettings> {
    let path = model_dir.join("train.json");
    let text = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_slice(&text).with_context(|| format!("{}", path.display()))?;
    let s = v
        .get("settings")
        .cloned()
        .with_context(|| format!("{}: no `settings`", path.display()))?;
    let settings: Settings =
        serde_json::from_value(s).with_context(|| format!("{}: settings", path.display()))?;
    settings
        .validate()
        .with_context(|| path.display().to_string())
}

/// A loaded model on the heap (half a megabyte: never on the stack).
pub fn load_firmware_model(bytes: &[u8]) -> std::result::Result<Box<Model>, format::FormatError> {
    let mut m = Box::new(Model::new());
    m.load_into(bytes)?;
    Ok(m)
}

/// What [`export_weights`] did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExportReport {
    /// The training directory.
    pub model_dir: PathBuf,
    /// The weight file written.
    pub out: PathBuf,
    /// Bytes of the weight file.
    pub file_bytes: usize,
    /// Bytes of the float parameters (4 per weight and bias).
    pub float_bytes: usize,
    /// Weights of the network.
    pub weights: usize,
    /// Calibration missions run.
    pub calibration_missions: usize,
    /// Their seed.
    pub calibration_seed: u64,
    /// Calibration states (one per auction of those missions).
    pub calibration_states: usize,
    /// The quantization scheme.
    pub scheme: Scheme,
    /// Input quantization: scale.
    pub input_scale: f32,
    /// Input quantization: zero point.
    pub input_zero_point: i8,
    /// The heads' Q scale.
    pub q_scale: f32,
    /// Per-branch argmax agreement with the float network on the calibration states.
    pub branch_agreement: f64,
    /// Share of calibration states where all seven branches agree.
    pub all_branch_agreement: f64,
    /// The full comparison.
    pub agreement: Agreement,
}

/// Exports the BDQ of `model_dir` as an int8 weight file at `out`: calibration on the states
/// of `calibration_missions` missions under `settings` (seeded from `seed`) decided by the
/// float network, quantization with the default [`Scheme`], the firmware loader's checks,
/// and the agreement of the decisions on those states. The file is written atomically, and
/// only once everything succeeded: a bad or missing model writes nothing.
pub fn export_weights(
    model_dir: &Path,
    out: &Path,
    calibration_missions: usize,
    seed: u64,
    settings: &ValidSettings,
) -> Result<ExportReport> {
    export_weights_with(
        model_dir,
        out,
        calibration_missions,
        seed,
        settings,
        &Scheme::default(),
    )
}

/// [`export_weights`] with another quantization [`Scheme`].
pub fn export_weights_with(
    model_dir: &Path,
    out: &Path,
    calibration_missions: usize,
    seed: u64,
    settings: &ValidSettings,
    scheme: &Scheme,
) -> Result<ExportReport> {
    anyhow::ensure!(
        calibration_missions >= 1,
        "--calibration-missions must be at least 1"
    );
    let net = BdqPolicy::load_net(model_dir)?;
    firmware_topology(net.config())?;
    let states = calibration_states(&net, settings, calibration_missions, seed)?;
    let bytes = quantize_net(&net, &states, scheme)?.encode()?;
    let model = load_firmware_model(&bytes).context("the firmware rejects the exported file")?;
    let agreement = agreement(&net, &model, &states);
    let layers = net.layers();
    let weights: usize = layers.iter().map(|l| l.weight.len()).sum();
    let biases: usize = layers.iter().map(|l| l.bias.len()).sum();
    write_atomic(out, &bytes).with_context(|| format!("writing {}", out.display()))?;
    Ok(ExportReport {
        model_dir: model_dir.to_path_buf(),
        out: out.to_path_buf(),
        file_bytes: bytes.len(),
        float_bytes: 4 * (weights + biases),
        weights,
        calibration_missions,
        calibration_seed: seed,
        calibration_states: states.len(),
        scheme: *scheme,
        input_scale: model.input_params().scale,
        input_zero_point: model.input_params().zero_point,
        q_scale: model.q_scale(),
        branch_agreement: agreement.branch_agreement,
        all_branch_agreement: agreement.all_branch_agreement,
        agreement,
    })
}

impl ExportReport {
    /// A human-readable summary.
    pub fn text(&self) -> String {
        let a = &self.agreement;
        format!(
            "exported {} -> {}: {} bytes (float {} bytes, {:.1}x smaller), {} weights\n  \
             calibration: {} missions (seed {}), {} states; input scale {:e} zero point {}, \
             Q scale {:e}, {} head activations\n  agreement with the float network: {:.2} % of branch decisions \
             ({} / {}), all seven branches on {:.2} % of states, relative regret {:.2e}\n",
            self.model_dir.display(),
            self.out.display(),
            self.file_bytes,
            self.float_bytes,
            self.float_bytes as f64 / self.file_bytes.max(1) as f64,
            self.weights,
            self.calibration_missions,
            self.calibration_seed,
            self.calibration_states,
            self.input_scale,
            self.input_zero_point,
            self.q_scale,
            self.scheme.head_activations,
            100.0 * a.branch_agreement,
            a.branch_agree,
            a.branch_decisions,
            100.0 * a.all_branch_agreement,
            a.relative_regret,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_model_dirs_are_clear_errors_and_write_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("w.rcq8");
        let s = Settings::paper(robocluster_shared::settings::TaskSet::Set1)
            .validate()
            .unwrap();
        let e = export_weights(&dir.path().join("nope"), &out, 1, 0, &s).unwrap_err();
        assert!(e.to_string().contains("not a training directory"), "{e}");
        let e = export_weights(dir.path(), &out, 1, 0, &s).unwrap_err();
        assert!(e.to_string().contains("no MANIFEST"), "{e}");
        // Model files without the manifest of a finished run are not loaded.
        std::fs::write(dir.path().join("model.bpk"), b"junk").unwrap();
        std::fs::write(dir.path().join("model.json"), b"{}").unwrap();
        let e = export_weights(dir.path(), &out, 1, 0, &s).unwrap_err();
        assert!(e.to_string().contains("no MANIFEST"), "{e}");
        assert!(!out.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
    }
}
