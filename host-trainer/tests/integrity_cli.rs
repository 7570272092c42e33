//! Integrity of everything the trainer reads back (issue 19), through the real binary:
//! manifests of model and checkpoint directories (a flipped bit in any file is refused by
//! name, or skipped for an older checkpoint), non-finite weights, strict learner files, owned
//! and locked run directories, and the method and model kinds of `evaluate`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use robocluster_trainer::manifest::{Manifest, MANIFEST};

const BIN: &str = env!("CARGO_BIN_EXE_robocluster");

/// Small networks so the runs take seconds in a debug build.
const TINY: &str = "[bdq]\ntrunk = [32]\nvalue_hidden = 16\nbranch_hidden = 16\n\n\
                    [multi.agent]\ntrunk = [32]\nvalue_hidden = 16\nbranch_hidden = 16\n";

fn run(args: &[&str], paths: &[&Path]) -> Output {
    let mut c = Command::new(BIN);
    c.args(args).env("RUST_LOG", "warn");
    for p in paths {
        c.arg(p);
    }
    c.output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn train_args<'a>(method: &'a str, missions: &'a str, seed: &'a str) -> Vec<&'a str> {
    vec![
        "train",
        "--method",
        method,
        "--set",
        "1",
        "--missions",
        missions,
        "--seed",
        seed,
        "--checkpoint-every",
        "1",
    ]
}

/// Trains a tiny run of `method` into `tmp/name`, returning the directory.
fn train(tmp: &Path, name: &str, method: &str, missions: &str) -> PathBuf {
    let learner = tmp.join("tiny.toml");
    std::fs::write(&learner, TINY).unwrap();
    let out = tmp.join(name);
    let mut args = train_args(method, missions, "5");
    args.extend(["--learner", learner.to_str().unwrap(), "--out"]);
    let o = run(&args, &[&out]);
    assert!(o.status.success(), "{}", stderr(&o));
    out
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

fn flip_bit(file: &Path, salt: usize) {
    let mut b = std::fs::read(file).unwrap();
    let i = (b.len() / 2 + salt * 7) % b.len();
    b[i] ^= 1 << (salt % 8);
    std::fs::write(file, b).unwrap();
}

fn evaluate(method: &str, model: &Path) -> Output {
    run(
        &["evaluate", "--method", method, "--missions", "2", "--model"],
        &[model],
    )
}

/// Every file a manifest lists, and the manifest itself.
fn files_of(dir: &Path) -> Vec<String> {
    let m = Manifest::read(dir).unwrap();
    let mut files: Vec<String> = m.files.keys().cloned().collect();
    files.push(MANIFEST.into());
    files
}

#[test]
fn a_flipped_bit_in_any_file_of_a_model_is_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    for (method, dims) in [("bdq", 4), ("ma-t", 9)] {
        let good = train(tmp.path(), &format!("good-{method}"), method, "2");
        assert!(evaluate(method, &good).status.success());
        let files = files_of(&good);
        assert!(files.len() >= dims, "{method}: {files:?}");
        for (salt, f) in files.iter().enumerate() {
            let bad = tmp.path().join(format!("bad-{method}-{salt}"));
            copy_dir(&good, &bad);
            flip_bit(&bad.join(f), salt);
            let o = evaluate(method, &bad);
            let e = stderr(&o);
            assert_eq!(o.status.code(), Some(1), "{method} {f}: {e}");
            let name = Path::new(f).file_name().unwrap().to_str().unwrap();
            assert!(e.contains(name), "{method} {f}: {e}");
        }
        // export-weights verifies the same way.
        if method == "bdq" {
            let bad = tmp.path().join("bad-export");
            copy_dir(&good, &bad);
            flip_bit(&bad.join("model.bpk"), 3);
            let w = tmp.path().join("w.bin");
            let mut c = Command::new(BIN);
            let o = c
                .args(["export-weights", "--model"])
                .arg(&bad)
                .arg("--out")
                .arg(&w)
                .output()
                .unwrap();
            assert_eq!(o.status.code(), Some(1));
            assert!(stderr(&o).contains("model.bpk"), "{}", stderr(&o));
            assert!(!w.exists());
        }
    }
}

#[test]
fn a_flipped_bit_in_any_file_of_a_checkpoint_falls_back_to_the_one_before() {
    let tmp = tempfile::tempdir().unwrap();
    let reference = train(tmp.path(), "reference", "bdq", "3");
    let log = std::fs::read_to_string(reference.join("train_log.csv")).unwrap();
    let newest = reference.join("checkpoints/000003");
    for (salt, f) in files_of(&newest).iter().enumerate() {
        let run_dir = tmp.path().join(format!("damaged-{salt}"));
        copy_dir(&reference, &run_dir);
        std::fs::remove_file(run_dir.join(MANIFEST)).unwrap();
        flip_bit(&run_dir.join("checkpoints/000003").join(f), salt);
        let o = run(&["train", "--resume"], &[&run_dir]);
        let e = stderr(&o);
        assert!(o.status.success(), "{f}: {e}");
        assert!(
            e.contains("skipping checkpoint") && e.contains("000003"),
            "{f}: {e}"
        );
        assert!(
            e.contains(f.as_str()),
            "{f}: the warning names the file: {e}"
        );
        // Resumed from 000002: mission 3 again, the same log.
        assert_eq!(
            std::fs::read_to_string(run_dir.join("train_log.csv")).unwrap(),
            log,
            "{f}"
        );
        assert!(evaluate("bdq", &run_dir).status.success(), "{f}");
    }
}

#[test]
fn non_finite_weights_are_refused_by_name_even_with_a_matching_manifest() {
    use burn::tensor::Device;
    use robocluster_trainer::rl::net::BranchingQNet;
    let tmp = tempfile::tempdir().unwrap();
    let dir = train(tmp.path(), "nan", "bdq", "1");
    let net = BranchingQNet::load(&dir.join("model.bpk"), &Device::flex()).unwrap();
    let mut layers = net.layers();
    layers[1].weight[3] = f32::NAN;
    let bad = BranchingQNet::from_layers(net.config().clone(), &layers, &Device::flex()).unwrap();
    bad.save(&dir.join("model.bpk")).unwrap();
    // Sealed again as a (buggy) trainer would have: the CRCs match the NaN.
    let plan: robocluster_trainer::train::TrainPlan =
        serde_json::from_slice(&std::fs::read(dir.join("train.json")).unwrap()).unwrap();
    robocluster_trainer::run_dir::seal(&dir, &dir, &plan).unwrap();
    let o = evaluate("bdq", &dir);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("model.bpk") && e.contains("layer 1") && e.contains("NaN"),
        "{e}"
    );
    let w = tmp.path().join("w.bin");
    let o = run(
        &["export-weights", "--out"],
        &[&w, Path::new("--model"), &dir],
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("not finite"), "{}", stderr(&o));
}

#[test]
fn learner_file_typos_and_non_finite_values_are_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    for (text, key) in [
        (
            "[bdq]\nlearnin_rate = 0.1\n",
            "unknown key `bdq.learnin_rate`",
        ),
        ("[bdq]\nlearning_rate = nan\n", "`bdq.learning_rate`"),
        ("[bdq]\ngamma = 2.0\n", "`bdq.gamma`"),
        (
            "[multi.agent]\nlearnin_rate = 0.1\n",
            "`multi.agent.learnin_rate`",
        ),
        ("[multi]\nmision_budget = 3\n", "`multi.mision_budget`"),
        ("[reward]\nprogress = nan\n", "`reward.progress`"),
        ("[bdq]\nbatch_size = -1\n", "`bdq.batch_size`"),
        // The levers' own checks, which ran only when the learner was built (after the run
        // directory and its lock were made) until they joined these.
        (
            "[bdq]\nbranch_epsilon = [{ start = 1.0, end = 0.1 }]\n",
            "branch_epsilon has 1 schedules for 7 branches",
        ),
        (
            "[bdq]\nexploration = { boltzmann = { start = 0.0, end = 1.0 } }\n",
            "temperatures must be finite and > 0",
        ),
        (
            "[multi.agent]\nexploration = { noisy = { sigma_0 = -1.0 } }\n",
            "`multi.agent`: exploration.noisy.sigma_0",
        ),
        (
            "[bdq]\nn_step = 0\n",
            "n_step and gradient_steps must be >= 1",
        ),
    ] {
        let file = tmp.path().join("learner.toml");
        std::fs::write(&file, text).unwrap();
        let out = tmp.path().join("never");
        let mut args = train_args("bdq", "1", "0");
        args.extend(["--learner", file.to_str().unwrap(), "--out"]);
        let o = run(&args, &[&out]);
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{text}: {e}");
        assert!(e.contains(key), "{text}: {e}");
        assert!(!out.exists(), "{text}: nothing written");
    }
    // A protocol named twice must be one; an unknown one is refused by clap with the choices.
    let file = tmp.path().join("learner.toml");
    std::fs::write(&file, "protocol = \"robocluster\"\n").unwrap();
    let out = tmp.path().join("never");
    let mut args = train_args("bdq", "1", "0");
    args.extend([
        "--protocol",
        "paper",
        "--learner",
        file.to_str().unwrap(),
        "--out",
    ]);
    let o = run(&args, &[&out]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("disagrees"), "{}", stderr(&o));
    let mut args = train_args("bdq", "1", "0");
    args.extend(["--protocol", "table-vii", "--out"]);
    let o = run(&args, &[&out]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("robocluster"), "{}", stderr(&o));
    assert!(!out.exists(), "nothing written");
    // The JSON summary holds only finite numbers: a battery it cannot sum is refused.
    let o = run(
        &[
            "evaluate",
            "--method",
            "market",
            "--missions",
            "1",
            "--battery",
            "1e308",
        ],
        &[],
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("battery_wh"), "{}", stderr(&o));
}

#[test]
fn a_run_directory_is_owned_and_a_killed_retrain_never_loads_as_the_new_run() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = train(tmp.path(), "run", "bdq", "2");
    let learner = tmp.path().join("tiny.toml");
    let retrain = |seed: &str, force: bool| {
        let mut args = train_args("bdq", "6", seed);
        args.extend(["--learner", learner.to_str().unwrap()]);
        if force {
            args.push("--force");
        }
        args.push("--out");
        let mut c = Command::new(BIN);
        c.args(&args)
            .arg(&dir)
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        c
    };
    // Without --force: refused, naming the run there; nothing changed.
    let before = std::fs::read(dir.join(MANIFEST)).unwrap();
    let o = retrain("9", false).output().unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("holds another training run (bdq, seed 5") && e.contains("--force"),
        "{e}"
    );
    assert_eq!(std::fs::read(dir.join(MANIFEST)).unwrap(), before);
    // With --force, killed early: the old model never loads as the new run's.
    for wait in [Duration::from_millis(300), Duration::from_millis(1500)] {
        let mut child = retrain("9", true).spawn().unwrap();
        std::thread::sleep(wait);
        let _ = child.kill();
        child.wait().unwrap();
        let o = evaluate("bdq", &dir);
        if o.status.success() {
            // Killed before it claimed the directory (the old run intact), or finished: the
            // model that loads is the one of the plan in train.json.
            let m = Manifest::read(&dir).unwrap();
            let plan: serde_json::Value =
                serde_json::from_slice(&std::fs::read(dir.join("train.json")).unwrap()).unwrap();
            assert_eq!(
                m.plan["seed"], plan["seed"],
                "the model is train.json's run's"
            );
        } else {
            assert!(stderr(&o).contains("no MANIFEST"), "{}", stderr(&o));
        }
    }
    // A directory that holds no run is never cleared, not even with --force.
    let foreign = tmp.path().join("foreign");
    std::fs::create_dir(&foreign).unwrap();
    std::fs::write(foreign.join("thesis.tex"), b"precious").unwrap();
    let mut args = train_args("bdq", "1", "0");
    args.extend(["--force", "--out"]);
    let o = run(&args, &[&foreign]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("holds no training run"),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read_dir(&foreign).unwrap().count(), 1);
}

#[test]
fn an_edited_plan_is_refused_on_resume_naming_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = train(tmp.path(), "run", "bdq", "2");
    let plan = std::fs::read_to_string(dir.join("train.json")).unwrap();
    for (from, to, key) in [
        ("\"seed\": 5", "\"seed\": 6", "`seed`"),
        (
            "\"battery_wh\": 325.0",
            "\"battery_wh\": 300.0",
            "`settings.battery_wh`",
        ),
    ] {
        assert!(plan.contains(from), "{plan}");
        std::fs::write(dir.join("train.json"), plan.replacen(from, to, 1)).unwrap();
        let o = run(&["train", "--resume"], &[&dir]);
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{e}");
        assert!(e.contains(key) && e.contains("edited by hand"), "{e}");
        // Nor does the model load with the edited plan.
        let o = evaluate("bdq", &dir);
        assert!(stderr(&o).contains("train.json"), "{}", stderr(&o));
    }
    std::fs::write(dir.join("train.json"), &plan).unwrap();
    assert!(run(&["train", "--resume"], &[&dir]).status.success());
}

#[test]
fn two_trainings_of_one_directory_cannot_run_at_once_and_stale_temporaries_go() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = train(tmp.path(), "run", "bdq", "2");
    // Leftovers of a killed process (PIDs stay below 2^22 on Linux) and of a checkpoint.
    let stale = dir.join(".model.bpk.tmp-4194999");
    std::fs::write(&stale, b"partial").unwrap();
    let stale_ckpt = dir.join("checkpoints/.000001.tmp");
    std::fs::create_dir_all(&stale_ckpt).unwrap();
    // A longer run, and a resume of it while it trains.
    let long = tmp.path().join("long");
    let learner = tmp.path().join("tiny.toml");
    let mut args = train_args("bdq", "40", "1");
    args.extend(["--learner", learner.to_str().unwrap(), "--out"]);
    let mut first = Command::new(BIN)
        .args(&args)
        .arg(&long)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !long.join("checkpoints/000001").exists() && t0.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let o = run(&["train", "--resume"], &[&long]);
    let e = stderr(&o);
    let _ = first.kill();
    first.wait().unwrap();
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("in use by another robocluster process"), "{e}");
    // Once the first is gone, a resume runs and cleans the leftovers of the other run.
    let o = run(&["train", "--resume"], &[&dir]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stale.exists() && !stale_ckpt.exists());
}

#[test]
fn method_and_model_kinds_and_unused_options_are_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let mat = train(tmp.path(), "mat", "ma-t", "1");
    for (method, want) in [
        ("ma-s", "holds a ma-t model"),
        ("bdq", "holds a ma-t model"),
    ] {
        let o = evaluate(method, &mat);
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{e}");
        assert!(
            e.contains(want) && e.contains(&format!("not {method}")),
            "{e}"
        );
    }
    assert!(evaluate("ma-t", &mat).status.success());
    let o = run(
        &[
            "evaluate",
            "--method",
            "market",
            "--missions",
            "1",
            "--action",
            "0,0,6,6,6,6,5",
        ],
        &[],
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--action is for --method static"),
        "{}",
        stderr(&o)
    );
    let o = evaluate("market", &mat);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--method market does not use it"),
        "{}",
        stderr(&o)
    );
}
