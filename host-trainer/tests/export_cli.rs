//! `robocluster export-weights` through the real binary: the head width it writes, and bad
//! flags or model directories refused with an error that names them, writing nothing.

use std::path::Path;
use std::process::{Command, Output};

use robocluster_firmware::format;
use robocluster_firmware::quant::ActivationWidth;
use robocluster_firmware::Model;

const BIN: &str = env!("CARGO_BIN_EXE_robocluster");

/// A small BDQ, so that training takes a second in a debug build.
const TINY: &str = "[bdq]\ntrunk = [32]\nvalue_hidden = 16\nbranch_hidden = 16\n";

fn robocluster(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .output()
        .expect("run robocluster")
}

fn export(model: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "export-weights",
        "--model",
        model.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--calibration-missions",
        "2",
    ];
    args.extend_from_slice(extra);
    robocluster(&args)
}

/// The head width a weight file declares, read by the firmware's own loader.
fn head_width(file: &Path) -> ActivationWidth {
    let bytes = std::fs::read(file).unwrap();
    assert_eq!(u16::from_le_bytes([bytes[4], bytes[5]]), format::VERSION);
    let mut m = Box::new(Model::new());
    m.load_into(&bytes).unwrap();
    m.head_activations()
}

#[test]
fn export_writes_the_head_width_asked_and_refuses_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let learner = dir.path().join("tiny.toml");
    std::fs::write(&learner, TINY).unwrap();
    let model = dir.path().join("run");
    let o = robocluster(&[
        "train",
        "--method",
        "bdq",
        "--set",
        "1",
        "--missions",
        "2",
        "--seed",
        "5",
        "--learner",
        learner.to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // The default: 16x8 heads.
    let f16 = dir.path().join("w16.rcq8");
    let o = export(&model, &f16, &[]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(text.contains("int16 head activations"), "{text}");
    assert_eq!(head_width(&f16), ActivationWidth::I16);

    // `--heads int8`: the best all-int8 scheme, one byte of the same file layout apart.
    let f8 = dir.path().join("w8.rcq8");
    let o = export(&model, &f8, &["--heads", "int8"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(text.contains("int8 head activations"), "{text}");
    assert_eq!(head_width(&f8), ActivationWidth::I8);
    let (a, b) = (std::fs::read(&f8).unwrap(), std::fs::read(&f16).unwrap());
    assert_eq!(a.len(), b.len());

    // A width clap does not know, a missing model: clear errors, nothing written.
    let bad = dir.path().join("bad.rcq8");
    let o = export(&model, &bad, &["--heads", "int12"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--heads") && err.contains("int12"), "{err}");
    let o = export(&dir.path().join("nothing"), &bad, &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("nothing"), "{err}");
    assert!(!bad.exists());
    // `--help` names the flag and its values.
    let o = robocluster(&["export-weights", "--help"]);
    let help = String::from_utf8_lossy(&o.stdout);
    assert!(help.contains("--heads") && help.contains("int16") && help.contains("int8"));
}
