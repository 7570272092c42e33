//! What the manifests cost (docs/files.md): times sealing (`Manifest::of_dir` and its atomic
//! write) and verifying (`Manifest::read` and `verify_files`) a checkpoint directory and a
//! run directory's model, and prints the figures.
//!
//! ```text
//! robocluster train --method bdq --missions 2 --checkpoint-every 1 --out /tmp/paper
//! cargo run --release -p robocluster-trainer --example integrity_timing -- /tmp/paper
//! ```
use std::path::PathBuf;
use std::time::Instant;

use robocluster_trainer::manifest::Manifest;
use robocluster_trainer::train::{checkpoints_dir, TrainPlan};

const ROUNDS: u32 = 20;

fn main() -> anyhow::Result<()> {
    let dir: PathBuf = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .ok_or_else(|| anyhow::anyhow!("usage: integrity_timing RUN_DIR"))?;
    let plan: TrainPlan = serde_json::from_slice(&std::fs::read(dir.join("train.json"))?)?;
    let newest = std::fs::read_dir(checkpoints_dir(&dir))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            !p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with('.'))
        })
        .max()
        .ok_or_else(|| anyhow::anyhow!("no checkpoint in {}", dir.display()))?;
    // Seal a copy: the run's own manifests stay as they are.
    let tmp = std::env::temp_dir().join(format!("integrity-timing-{}", std::process::id()));
    std::fs::create_dir_all(&tmp)?;
    for e in std::fs::read_dir(&newest)?.flatten() {
        if e.path().is_file() {
            std::fs::copy(e.path(), tmp.join(e.file_name()))?;
        }
    }
    std::fs::copy(dir.join("train.json"), tmp.join("train.json"))?;
    for (what, target) in [("checkpoint", tmp.clone()), ("model", dir.clone())] {
        let m = Manifest::read(if what == "model" { &dir } else { &newest })?;
        let bytes: u64 = m.files.values().map(|f| f.bytes).sum();
        let t = Instant::now();
        for _ in 0..ROUNDS {
            if what == "checkpoint" {
                robocluster_trainer::run_dir::seal(&target, &tmp, &plan)?;
            }
        }
        let seal = t.elapsed().as_secs_f64() / f64::from(ROUNDS);
        let t = Instant::now();
        for _ in 0..ROUNDS {
            Manifest::read(&target)?.verify_files(&target)?;
        }
        let verify = t.elapsed().as_secs_f64() / f64::from(ROUNDS);
        let mb = bytes as f64 / 1e6;
        if what == "checkpoint" {
            println!(
                "{what}: {} files, {mb:.2} MB: seal {:.2} ms ({:.0} MB/s), verify {:.2} ms ({:.0} MB/s)",
                m.files.len(),
                seal * 1e3,
                mb / seal,
                verify * 1e3,
                mb / verify
            );
        } else {
            println!(
                "{what}: {} files, {mb:.2} MB: verify {:.2} ms ({:.0} MB/s)",
                m.files.len(),
                verify * 1e3,
                mb / verify
            );
        }
    }
    std::fs::remove_dir_all(&tmp)?;
    Ok(())
}
