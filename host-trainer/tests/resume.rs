//! Crash-safe training, through the real binary: a run killed with SIGKILL at a random moment
//! and resumed with `train --resume` finishes with the very log and model of an uninterrupted
//! run; damaged checkpoints are skipped; bad directories are refused without writing.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use robocluster_trainer::rl::multi::MultiPolicy;
use robocluster_trainer::rl::net::BranchingQNet;

const BIN: &str = env!("CARGO_BIN_EXE_robocluster");

/// Small networks so the runs take seconds in a debug build.
const TINY: &str = "[bdq]\ntrunk = [32]\nvalue_hidden = 16\nbranch_hidden = 16\n\n\
                    [multi.agent]\ntrunk = [32]\nvalue_hidden = 16\nbranch_hidden = 16\n";

fn train_cmd(method: &str, out: &Path, learner: &Path) -> Command {
    let mut c = Command::new(BIN);
    c.args(["train", "--method", method, "--set", "1", "--missions", "8"])
        .args(["--seed", "11", "--checkpoint-every", "1"])
        .args(["--select-every", "3", "--select-missions", "2", "--out"])
        .arg(out)
        .arg("--learner")
        .arg(learner)
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    c
}

fn resume(dir: &Path) -> std::process::Output {
    Command::new(BIN)
        .args(["train", "--resume"])
        .arg(dir)
        .output()
        .unwrap()
}

/// A moment in `0..max`, different on every run (printed, so a failure can be replayed by
/// hand): the clock's nanoseconds through SplitMix64.
fn random_moment(max: Duration, salt: u64) -> Duration {
    let mut s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
        ^ salt;
    let r = robocluster_shared::rng::splitmix64(&mut s);
    max.mul_f64((r >> 11) as f64 / (1u64 << 53) as f64)
}

/// The final model's Q-values on a few fixed states.
fn model_q(method: &str, dir: &Path) -> Vec<f32> {
    let states: Vec<f32> = (0..3 * 43).map(|i| (i % 7) as f32 / 7.0).collect();
    if method == "bdq" {
        let net = BranchingQNet::load(&dir.join("model.bpk"), &Device::flex()).unwrap();
        net.q_values(&states, 3)
    } else {
        let p = MultiPolicy::load(&dir.join("model"), &Device::flex()).unwrap();
        p.q_values(&states, 3).concat()
    }
}

#[test]
fn a_run_killed_at_random_moments_resumes_to_the_uninterrupted_result() {
    for method in ["bdq", "ma-t"] {
        let tmp = tempfile::tempdir().unwrap();
        let learner = tmp.path().join("tiny.toml");
        std::fs::write(&learner, TINY).unwrap();
        let reference = tmp.path().join("reference");
        let t0 = Instant::now();
        let status = train_cmd(method, &reference, &learner).status().unwrap();
        assert!(status.success());
        let full = t0.elapsed();

        // Killed twice, resumed after each kill.
        let run = tmp.path().join("killed");
        let mut child = train_cmd(method, &run, &learner).spawn().unwrap();
        for attempt in 0..2u64 {
            let at = random_moment(full, attempt);
            println!("{method}: SIGKILL after {at:?} of a {full:?} run (attempt {attempt})");
            std::thread::sleep(at);
            child.kill().unwrap(); // SIGKILL on Unix (a no-op error if it already ended)
            child.wait().unwrap();
            if attempt == 0 {
                // The next kill hits the resumed run.
                let mut c = Command::new(BIN);
                c.args(["train", "--resume"])
                    .arg(&run)
                    .stdout(Stdio::null())
                    .stderr(Stdio::null());
                // The first kill may land before train.json exists: then start afresh.
                child = if run.join("train.json").exists() {
                    c.spawn().unwrap()
                } else {
                    train_cmd(method, &run, &learner).spawn().unwrap()
                };
            }
        }
        let out = if run.join("train.json").exists() {
            resume(&run)
        } else {
            train_cmd(method, &run, &learner).output().unwrap()
        };
        assert!(
            out.status.success(),
            "{method}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert_eq!(
            std::fs::read_to_string(run.join("train_log.csv")).unwrap(),
            std::fs::read_to_string(reference.join("train_log.csv")).unwrap(),
            "{method}: the resumed run's log is the uninterrupted run's"
        );
        assert_eq!(
            model_q(method, &run),
            model_q(method, &reference),
            "{method}: the resumed run's model is the uninterrupted run's"
        );
        // Model selection: the same evaluations, the same best and last models.
        assert_eq!(
            std::fs::read_to_string(run.join("selection.csv")).unwrap(),
            std::fs::read_to_string(reference.join("selection.csv")).unwrap(),
            "{method}: the resumed run's selections are the uninterrupted run's"
        );
        assert_eq!(
            std::fs::read_to_string(reference.join("selection.csv"))
                .unwrap()
                .lines()
                .count(),
            1 + 3,
            "{method}: selections after 3, 6 and 8 missions"
        );
        for pick in ["best", "last"] {
            assert_eq!(
                model_q(method, &run.join(pick)),
                model_q(method, &reference.join(pick)),
                "{method}: the resumed run's {pick} model is the uninterrupted run's"
            );
        }
        // Only finished checkpoints remain, at most two.
        let left: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(left.len() <= 2, "{left:?}");
        assert!(left.iter().all(|n| !n.starts_with('.')), "{left:?}");
    }
}

#[test]
fn a_damaged_checkpoint_is_skipped_for_the_one_before() {
    let tmp = tempfile::tempdir().unwrap();
    let learner = tmp.path().join("tiny.toml");
    std::fs::write(&learner, TINY).unwrap();
    let reference = tmp.path().join("reference");
    assert!(train_cmd("bdq", &reference, &learner)
        .status()
        .unwrap()
        .success());
    // The same run, its newest checkpoint's resume state damaged, its model gone.
    let run = tmp.path().join("damaged");
    assert!(train_cmd("bdq", &run, &learner).status().unwrap().success());
    let resume_file = run.join("checkpoints/000008/learner.resume");
    let mut bytes = std::fs::read(&resume_file).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 1;
    std::fs::write(&resume_file, bytes).unwrap();
    std::fs::remove_file(run.join("model.bpk")).unwrap();
    let out = Command::new(BIN)
        .args(["train", "--resume"])
        .arg(&run)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("000008") && err.contains("CRC mismatch"),
        "{err}"
    );
    // Resumed from 000007: mission 8 again, the same result.
    assert_eq!(model_q("bdq", &run), model_q("bdq", &reference));
}

#[test]
fn resume_refuses_what_is_not_a_training_directory_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let out = resume(tmp.path());
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("is not a training directory"), "{err}");
    std::fs::write(tmp.path().join("train.json"), b"{\"method\": \"bdq\"}").unwrap();
    let out = resume(tmp.path());
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("is not a training plan"), "{err}");
    let names: Vec<_> = std::fs::read_dir(tmp.path()).unwrap().collect();
    assert_eq!(names.len(), 1, "nothing written beside train.json");
    // --resume takes no other option.
    let out = Command::new(BIN)
        .args(["train", "--resume"])
        .arg(tmp.path())
        .args(["--missions", "3"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot be used with"));
}
