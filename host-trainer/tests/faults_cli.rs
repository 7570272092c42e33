//! `robocluster evaluate --faults`: bad specifications fail with an error naming the key and
//! the allowed range and write nothing; good ones give the usual schema plus fault fields.

use std::path::Path;
use std::process::{Command, Output};

fn robocluster(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_robocluster"))
        .args(args)
        .output()
        .expect("run robocluster")
}

fn evaluate(out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "evaluate",
        "--method",
        "market",
        "--set",
        "1",
        "--missions",
        "6",
        "--seed",
        "3",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    robocluster(&args)
}

#[test]
fn bad_fault_specs_name_the_problem_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r.json");
    let cases: [(&[&str], i32, &[&str]); 7] = [
        (&["--faults", "comms=1.5"], 2, &["`comms`", "[0, 1]", "1.5"]),
        (&["--faults", "comms=-0.2"], 2, &["`comms`", "[0, 1]"]),
        (
            &["--faults", "auctioneer,every=0"],
            2,
            &["`every`", "1..=1000000"],
        ),
        (
            &["--faults", "corrupt=0.1"],
            2,
            &["`corrupt`", "add `auctioneer`"],
        ),
        (
            &["--faults", "explode"],
            2,
            &["unknown fault `explode`", "allowed"],
        ),
        (&["--fault", "comms=0.1"], 2, &["--fault"]),
        (&["--faults"], 2, &["--faults"]),
    ];
    for (extra, code, needles) in cases {
        let o = evaluate(&out, extra);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "{extra:?}: {err}");
        for n in needles {
            assert!(err.contains(n), "{extra:?}: `{n}` not in {err}");
        }
        assert!(!out.exists(), "{extra:?} wrote {}", out.display());
    }
    // Faults that do not apply to the method: our error, exit 1, nothing written.
    let o = robocluster(&[
        "evaluate",
        "--method",
        "local",
        "--missions",
        "2",
        "--faults",
        "comms=0.1",
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("--method local"), "{err}");
    assert!(!out.exists());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn faults_add_their_fields_to_the_usual_schema() {
    let dir = tempfile::tempdir().unwrap();
    let plain = dir.path().join("plain.json");
    let zero = dir.path().join("zero.json");
    let lossy = dir.path().join("lossy.json");
    let csv = dir.path().join("lossy.csv");
    for (path, extra) in [
        (&plain, &[][..]),
        (&zero, &["--faults", "comms=0"][..]),
        (&lossy, &["--faults", "auctioneer,comms=0.1"][..]),
        (&csv, &["--faults", "auctioneer,comms=0.1"][..]),
    ] {
        let o = evaluate(path, extra);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let read = |p: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let (p, z, l) = (read(&plain), read(&zero), read(&lossy));
    // comms=0 is no fault: the very same file content.
    assert_eq!(p, z);
    assert!(p["summary"].get("faults").is_none());
    assert!(p["missions"][0].get("faults").is_none());
    // With faults: every usual key, plus the fault block.
    for key in p["summary"].as_object().unwrap().keys() {
        assert!(l["summary"].get(key).is_some(), "{key}");
    }
    let f = &l["summary"]["faults"];
    assert_eq!(
        f["spec"],
        "auctioneer,window=100,every=5,corrupt=0,comms=0.1"
    );
    assert!(f["mean_bids_lost"].as_f64().unwrap() > 0.0);
    assert!(l["missions"][0]["faults"]["transfers"].as_u64().unwrap() > 0);
    let text = std::fs::read_to_string(&csv).unwrap();
    let header = text.lines().next().unwrap();
    assert!(header.starts_with("mission,seed,success,"), "{header}");
    assert!(header.ends_with("transfers,transfers_rejected"), "{header}");
    assert_eq!(text.lines().count(), 7);
}
