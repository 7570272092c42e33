//! Run directories (docs/files.md): who owns one, its lock, its manifests.
//!
//! - A run directory holds one training run. `train` into a directory holding another run is
//!   refused unless asked to replace it ([`claim_fresh`] with `force`), which clears it first:
//!   the manifest goes first (the old model stops loading), `train.json` last (a clearing
//!   cut short still holds a run, so `--force` can finish it). A non-empty directory holding
//!   no run is never cleared.
//! - An advisory lock (`DIR/.lock`, [`RunLock`]) is held for the life of a train or resume, so
//!   two processes cannot write one directory; under it, the temporary files of dead
//!   processes (`.NAME.tmp-PID`) and unfinished checkpoints (`checkpoints/.NNNNNN.tmp`) are
//!   removed.
//! - The model's manifest (`DIR/MANIFEST`, [`crate::manifest`]) is removed when a run starts
//!   and written after the final model, covering every file of the directory but the
//!   checkpoints; each checkpoint has its own. Both carry `train.json`'s CRC-32 and content,
//!   binding model and checkpoints to the plan: a plan edited by hand is refused by the name
//!   of the key that changed ([`check_plan_binding`]).

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use robocluster_shared::action::SUB_ACTIONS;
use robocluster_shared::observation::STATE_LEN;

use crate::manifest::{crc_hex, first_difference, Manifest, MANIFEST};
use crate::rl::net::BranchingQNet;
use crate::train::{checkpoints_dir, LearnerKind, Pick, TrainPlan};

/// The lock file of a run directory.
pub const LOCK: &str = ".lock";

/// The plan file of a run directory.
pub const PLAN: &str = "train.json";

/// Top-level names of a run directory the model's manifest leaves out.
const MODEL_SKIP: &[&str] = &["checkpoints"];

/// The advisory lock of a run directory, held until dropped.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
}

/// Takes the lock of the existing directory `dir` (an error naming the holder's PID if
/// another process has it), then removes stale temporary files under it.
pub fn lock(dir: &Path) -> Result<RunLock> {
    let path = dir.join(LOCK);
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("cannot open the lock {}", path.display()))?;
    use rustix::fs::{flock, FlockOperation};
    match flock(&file, FlockOperation::NonBlockingLockExclusive) {
        Ok(()) => {}
        Err(rustix::io::Errno::WOULDBLOCK) => {
            let mut pid = String::new();
            let _ = file.read_to_string(&mut pid);
            anyhow::bail!(
                "{} is in use by another robocluster process (pid {}): one directory takes one \
                 train or resume at a time",
                dir.display(),
                pid.trim()
            );
        }
        Err(e) => {
            return Err(std::io::Error::from(e))
                .with_context(|| format!("cannot lock {}", path.display()))
        }
    }
    file.set_len(0)?;
    file.rewind()?;
    write!(file, "{}", std::process::id())?;
    remove_stale_temps(dir)?;
    Ok(RunLock { _file: file })
}

/// Whether process `pid` may be alive (true when it cannot be told: no `/proc`).
fn alive(pid: u32) -> bool {
    pid == std::process::id()
        || !Path::new("/proc/self").exists()
        || Path::new(&format!("/proc/{pid}")).exists()
}

/// Whether a hidden name is a leftover: `.NAME.tmp-PID` of a dead process, or an unfinished
/// checkpoint `.NNNNNN.tmp` (only the lock's holder writes those).
fn stale(name: &str) -> bool {
    let Some(rest) = name.strip_prefix('.') else {
        return false;
    };
    if let Some((_, pid)) = rest.rsplit_once(".tmp-") {
        return pid.parse::<u32>().is_ok_and(|p| !alive(p));
    }
    rest.strip_suffix(".tmp")
        .is_some_and(|n| n.len() == 6 && n.bytes().all(|b| b.is_ascii_digit()))
}

/// Removes the stale temporary files and directories under `dir` (see `stale`); the
/// number removed.
pub fn remove_stale_temps(dir: &Path) -> Result<usize> {
    let mut removed = 0;
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let is_dir = e.file_type().is_ok_and(|t| t.is_dir());
            if stale(&name) {
                let p = e.path();
                log::warn!("removing the stale temporary {}", p.display());
                if is_dir {
                    std::fs::remove_dir_all(&p)
                } else {
                    std::fs::remove_file(&p)
                }
                .with_context(|| format!("cannot remove {}", p.display()))?;
                removed += 1;
            } else if is_dir && !name.starts_with('.') {
                stack.push(e.path());
            }
        }
    }
    Ok(removed)
}

/// Whether `dir` holds (part of) a training run.
fn holds_run(dir: &Path) -> bool {
    [PLAN, MANIFEST, "checkpoints", "train_log.csv"]
        .iter()
        .any(|n| dir.join(n).exists())
}

/// The visible entries of `dir` (none if it does not exist).
fn visible_entries(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
        .map(|e| e.path())
        .collect()
}

/// What the run in `dir` is, for messages: its learner, seed and missions.
fn describe_run(dir: &Path) -> String {
    let plan: Option<serde_json::Value> = std::fs::read(dir.join(PLAN))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    match plan {
        Some(p) => format!(
            "{}, seed {}, {} missions",
            p["method"].as_str().unwrap_or("?"),
            p["seed"],
            p["missions"]
        ),
        None => "no readable train.json".into(),
    }
}

/// Takes `dir` for a new run: created if needed, locked, and cleared if it holds an earlier
/// run and `force` is given. Refused, writing nothing: a directory holding another run
/// without `force`, and a non-empty directory holding no run.
pub fn claim_fresh(dir: &Path, force: bool) -> Result<RunLock> {
    anyhow::ensure!(
        !dir.exists() || dir.is_dir(),
        "--out {}: not a directory",
        dir.display()
    );
    let refuse = |dir: &Path| -> Result<()> {
        let run = holds_run(dir);
        anyhow::ensure!(
            run || visible_entries(dir).is_empty(),
            "--out {}: the directory is not empty and holds no training run; choose a new or \
             empty directory (nothing was written)",
            dir.display()
        );
        anyhow::ensure!(
            !run || force,
            "--out {} holds another training run ({}): give --force to replace it, or \
             `robocluster train --resume {}` to continue it (nothing was written)",
            dir.display(),
            describe_run(dir),
            dir.display()
        );
        Ok(())
    };
    refuse(dir)?;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let lock = lock(dir)?;
    refuse(dir)?;
    if holds_run(dir) {
        log::warn!(
            "--force: replacing the run in {} ({})",
            dir.display(),
            describe_run(dir)
        );
        clear(dir)?;
    }
    Ok(lock)
}

/// Removes every entry of `dir` but its lock: the manifest first, `train.json` last.
fn clear(dir: &Path) -> Result<()> {
    remove_manifest(dir)?;
    for p in visible_entries(dir) {
        if p.file_name().is_some_and(|n| n == PLAN) {
            continue;
        }
        if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        }
        .with_context(|| format!("cannot remove {}", p.display()))?;
    }
    remove_file_synced(&dir.join(PLAN))
}

/// Removes `path` if present and syncs its directory.
fn remove_file_synced(path: &Path) -> Result<()> {
    match std::fs::remove_file(path) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e).with_context(|| format!("cannot remove {}", path.display())),
    }
    if let Some(d) = path.parent() {
        File::open(d)
            .and_then(|d| d.sync_all())
            .with_context(|| format!("cannot sync {}", d.display()))?;
    }
    Ok(())
}

/// Removes the model's manifest of `dir` (a run starts: its model is no longer final).
pub fn remove_manifest(dir: &Path) -> Result<()> {
    remove_file_synced(&dir.join(MANIFEST))
}

/// The networks' shapes of `plan`'s learner, as recorded in manifests.
pub fn network_shape(plan: &TrainPlan) -> Result<serde_json::Value> {
    Ok(match plan.method {
        LearnerKind::Bdq => serde_json::to_value(plan.bdq.net_config(STATE_LEN, &SUB_ACTIONS))?,
        LearnerKind::MaS | LearnerKind::MaT => {
            let g = plan.multi.grouping(&SUB_ACTIONS)?;
            let groups: Vec<serde_json::Value> = g
                .groups()
                .iter()
                .enumerate()
                .map(|(i, grp)| {
                    serde_json::json!({"name": grp.name, "dims": grp.dims, "outputs": g.joint_size(i)})
                })
                .collect();
            let a = &plan.multi.agent;
            serde_json::json!({
                "inputs": STATE_LEN,
                "groups": groups,
                "trunk": a.trunk,
                "value_hidden": a.value_hidden,
                "branch_hidden": a.branch_hidden,
            })
        }
    })
}

/// The bytes of `dir`'s `train.json`, its plan only ([`plan_only`]).
fn plan_bytes(dir: &Path) -> Result<Vec<u8>> {
    let p = dir.join(PLAN);
    let bytes = std::fs::read(&p).with_context(|| format!("cannot read {}", p.display()))?;
    plan_only(&bytes).with_context(|| format!("{}: not a training plan", p.display()))
}

/// The plan part of a `train.json`: all of it but the `result` a run adds as it goes (the
/// model selections of issue 22), which a manifest must not bind.
fn plan_only(bytes: &[u8]) -> Result<Vec<u8>> {
    let mut v: serde_json::Value = serde_json::from_slice(bytes)?;
    if let Some(o) = v.as_object_mut() {
        o.remove("result");
    }
    Ok(serde_json::to_vec_pretty(&v)?)
}

/// Writes the manifest of `target` (a checkpoint directory, or the run directory `dir`
/// itself for the final model), bound to `dir`'s plan.
pub fn seal(target: &Path, dir: &Path, plan: &TrainPlan) -> Result<()> {
    let skip = if target == dir { MODEL_SKIP } else { &[] };
    Manifest::of_dir(
        target,
        skip,
        plan.method,
        network_shape(plan)?,
        &plan_bytes(dir)?,
    )?
    .write(target)
}

/// Verifies the manifest of checkpoint directory `ckpt` of a run of `plan`: every file
/// intact, of the plan's learner and network, `progress.json` and `learner` files listed.
pub fn verify_checkpoint(ckpt: &Path, plan: &TrainPlan) -> Result<Manifest> {
    let m = Manifest::read(ckpt)?;
    m.require_kind(ckpt, &[plan.method])?;
    m.verify_files(ckpt)?;
    anyhow::ensure!(
        m.network == network_shape(plan)?,
        "{}: its network is not the plan's",
        ckpt.join(MANIFEST).display()
    );
    m.require(ckpt, "progress.json")?;
    for e in std::fs::read_dir(ckpt)?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with("learner") {
            m.require(ckpt, &name)?;
        }
    }
    Ok(m)
}

/// Verifies the final model of run directory `dir` before it is loaded: its manifest, every
/// file it lists, its kind among `kinds`, and `train.json` and `model` (the files or
/// directory named `model*` at the top) listed. Returns the manifest. For a run's `best/` or
/// `last/` (`evaluate --pick`), which have no manifest of their own, the run's manifest is
/// read, its kind checked, and the files under that subdirectory verified; it is returned as
/// seen from there ([`Manifest::under`]), so a damaged `last/` does not refuse `best/`.
pub fn verify_model(dir: &Path, kinds: &[LearnerKind]) -> Result<Manifest> {
    if let Some((run, pick)) = picked_model(dir) {
        let m = Manifest::read(run)?;
        m.require_kind(run, kinds)?;
        let sub = m.under(pick.name());
        sub.verify_files(dir)?;
        return Ok(sub);
    }
    anyhow::ensure!(
        dir.is_dir(),
        "{} is not a training directory (train one with `robocluster train --out {}`)",
        dir.display(),
        dir.display()
    );
    anyhow::ensure!(
        dir.join(MANIFEST).is_file(),
        "{}: no {MANIFEST}, so no finished model: the run was interrupted (finish it with \
         `robocluster train --resume {}`) or predates manifests (train it again)",
        dir.display(),
        dir.display()
    );
    let m = Manifest::read(dir)?;
    m.require_kind(dir, kinds)?;
    m.verify_files(dir)?;
    m.require(dir, PLAN)?;
    Ok(m)
}

/// `DIR/best` or `DIR/last` of a finished run: `DIR` and which, when `dir` has no manifest of
/// its own and `DIR` has one.
fn picked_model(dir: &Path) -> Option<(&Path, Pick)> {
    if dir.join(MANIFEST).is_file() {
        return None;
    }
    let name = dir.file_name()?.to_str()?;
    let pick = [Pick::Best, Pick::Last]
        .into_iter()
        .find(|p| p.name() == name)?;
    let run = dir.parent()?;
    run.join(MANIFEST).is_file().then_some((run, pick))
}

/// Refuses a `train.json` edited since the run's newest verified manifest (a checkpoint's,
/// else the model's) was written, naming the key that changed.
pub fn check_plan_binding(dir: &Path, plan: &TrainPlan, bytes: &[u8]) -> Result<()> {
    let root = checkpoints_dir(dir);
    let newest = crate::train::list_checkpoints(&root)
        .into_iter()
        .find_map(|(_, p)| verify_checkpoint_files(&p).map(|m| (m, p.join(MANIFEST))));
    let reference = newest.or_else(|| Manifest::read(dir).ok().map(|m| (m, dir.join(MANIFEST))));
    let Some((m, from)) = reference else {
        return Ok(());
    };
    let bytes = plan_only(bytes)?;
    if m.plan_crc32 == crc_hex(&bytes) {
        return Ok(());
    }
    let now: serde_json::Value = serde_json::from_slice(&bytes)?;
    let path = dir.join(PLAN);
    match first_difference(&m.plan, &now) {
        Some((key, was, is)) => anyhow::bail!(
            "{}: `{key}` is {is}, but the run was started with {was} ({}): a plan edited by \
             hand is refused; put it back, or start a new run ({} with --force)",
            path.display(),
            from.display(),
            plan.method.name()
        ),
        None => anyhow::bail!(
            "{}: edited since {} was written (its CRC-32 differs): put it back, or start a \
             new run with --force",
            path.display(),
            from.display()
        ),
    }
}

/// A checkpoint's manifest if it reads and its files verify.
fn verify_checkpoint_files(ckpt: &Path) -> Option<Manifest> {
    let m = Manifest::read(ckpt).ok()?;
    m.verify_files(ckpt).ok()?;
    Some(m)
}

/// Refuses a network with a weight or bias that is not finite, naming `file`, the layer and
/// the entry.
pub fn check_finite(net: &BranchingQNet, file: &Path) -> Result<()> {
    for (l, layer) in net.layers().iter().enumerate() {
        for (what, values) in [("weight", &layer.weight), ("bias", &layer.bias)] {
            if let Some((i, v)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                anyhow::bail!(
                    "{}: layer {l} ({}x{}) {what} {i} is {v}: the weights are not finite",
                    file.display(),
                    layer.inputs,
                    layer.outputs
                );
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stale_names_are_dead_processes_and_unfinished_checkpoints() {
        assert!(!stale("train.json"));
        assert!(!stale(&format!(".x.tmp-{}", std::process::id())));
        assert!(!stale(".lock"));
        assert!(stale(".000010.tmp"));
        assert!(!stale(".00001.tmp"));
        if Path::new("/proc/self").exists() {
            // PIDs are below 2^22 on Linux.
            assert!(stale(".model.bpk.tmp-4294967295"));
        }
    }

    #[test]
    fn a_second_lock_of_one_directory_is_refused_until_the_first_is_dropped() {
        let tmp = tempfile::tempdir().unwrap();
        let first = lock(tmp.path()).unwrap();
        let e = lock(tmp.path()).unwrap_err().to_string();
        assert!(e.contains("in use by another robocluster process"), "{e}");
        assert!(e.contains(&std::process::id().to_string()), "{e}");
        drop(first);
        lock(tmp.path()).unwrap();
    }

    #[test]
    fn claiming_refuses_foreign_and_owned_directories_and_force_clears_runs() {
        let tmp = tempfile::tempdir().unwrap();
        let foreign = tmp.path().join("foreign");
        std::fs::create_dir(&foreign).unwrap();
        std::fs::write(foreign.join("notes.txt"), b"mine").unwrap();
        for force in [false, true] {
            let e = claim_fresh(&foreign, force).unwrap_err().to_string();
            assert!(e.contains("holds no training run"), "{e}");
        }
        assert_eq!(std::fs::read_dir(&foreign).unwrap().count(), 1);
        let run = tmp.path().join("run");
        std::fs::create_dir_all(run.join("checkpoints/000001")).unwrap();
        std::fs::write(
            run.join(PLAN),
            br#"{"method": "bdq", "seed": 4, "missions": 2}"#,
        )
        .unwrap();
        std::fs::write(run.join("model.bpk"), b"old").unwrap();
        let e = claim_fresh(&run, false).unwrap_err().to_string();
        assert!(e.contains("holds another training run (bdq, seed 4"), "{e}");
        let _lock = claim_fresh(&run, true).unwrap();
        let left: Vec<_> = std::fs::read_dir(&run)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left, [LOCK], "only the lock is left");
    }
}
