//! The phases of a reproduction and their one cache. A phase is a value: its name (the
//! record's file, `phases/NAME.json`), its key (every setting its result depends on), the
//! files it writes, and its run. A phase whose record holds the same key, and whose files
//! exist, is not run again: its recorded result is reused. Trainings are phases like the
//! others; the cache may be used from several threads at once.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::fsutil::write_atomic;

/// One phase of a reproduction.
pub(super) struct Phase<'a, T> {
    name: String,
    key: serde_json::Value,
    outputs: Vec<PathBuf>,
    run: Box<dyn FnOnce() -> Result<T> + 'a>,
}

impl<'a, T> Phase<'a, T> {
    /// The phase `name` of key `key`, computed by `run`.
    pub(super) fn new<K: Serialize + ?Sized>(
        name: String,
        key: &K,
        run: impl FnOnce() -> Result<T> + 'a,
    ) -> Result<Self> {
        Ok(Phase {
            key: serde_json::to_value(key).with_context(|| format!("key of phase {name}"))?,
            name,
            outputs: Vec::new(),
            run: Box::new(run),
        })
    }

    /// A file the phase writes: its record is reused only while the file exists.
    pub(super) fn output(mut self, path: PathBuf) -> Self {
        self.outputs.push(path);
        self
    }
}

/// What a phase's record holds.
#[derive(Serialize, Deserialize, PartialEq)]
struct PhaseRecord<T> {
    key: serde_json::Value,
    result: T,
    /// Wall time the phase took when it was computed (0 in records of older versions).
    #[serde(default)]
    seconds: f64,
}

/// How many phases were reused and run, and their recorded wall time.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Tally {
    /// Phases reused from an earlier run.
    pub(super) reused: usize,
    /// Phases computed now.
    pub(super) run: usize,
    /// The recorded wall time of every phase, computed now or reused.
    pub(super) seconds: f64,
}

/// The cache of an output directory's phases.
pub(super) struct Phases {
    dir: PathBuf,
    tally: Mutex<Tally>,
    /// The recorded wall time of each phase run or reused, by name.
    seconds: Mutex<BTreeMap<String, f64>>,
}

impl Phases {
    /// The phases of the output directory `dir`.
    pub(super) fn new(dir: &Path) -> Self {
        Phases {
            dir: dir.to_path_buf(),
            tally: Mutex::new(Tally::default()),
            seconds: Mutex::new(BTreeMap::new()),
        }
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.join("phases").join(format!("{name}.json"))
    }

    fn count(&self, f: impl FnOnce(&mut Tally)) {
        f(&mut self.tally.lock().unwrap_or_else(|e| e.into_inner()));
    }

    /// What was reused and run so far.
    pub(super) fn tally(&self) -> Tally {
        *self.tally.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The recorded wall time of every phase run or reused so far, by name.
    pub(super) fn seconds(&self) -> BTreeMap<String, f64> {
        self.seconds
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// Notes the recorded time of `name`; `false` if it was noted before.
    fn note_seconds(&self, name: &str, seconds: f64) -> bool {
        self.seconds
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(name.to_string(), seconds)
            .is_none()
    }

    /// Waits until the record of phase `name` exists and parses (another worker computes
    /// it), polling every `poll`, for at most `timeout`. Whether its key is the one wanted
    /// is for [`Phases::run`] to check: a record of other settings is recomputed.
    pub(super) fn wait_for(&self, name: &str, poll: Duration, timeout: Duration) -> Result<()> {
        let path = self.path(name);
        let t = Instant::now();
        let mut said = false;
        loop {
            let ok = std::fs::read(&path).ok().is_some_and(|b| {
                serde_json::from_slice::<PhaseRecord<serde_json::Value>>(&b).is_ok()
            });
            if ok {
                return Ok(());
            }
            anyhow::ensure!(
                t.elapsed() < timeout,
                "phase {name}: its record {} did not appear within {:.0} s (is the worker that computes it running?)",
                path.display(),
                timeout.as_secs_f64()
            );
            if !said {
                log::info!("waiting for phase {name} ({})", path.display());
                said = true;
            }
            std::thread::sleep(poll);
        }
    }

    /// The recorded result of `phase`, if its record holds its key and its files exist.
    fn recorded<T: DeserializeOwned>(&self, phase: &Phase<'_, T>) -> Option<PhaseRecord<T>> {
        let bytes = std::fs::read(self.path(&phase.name)).ok()?;
        let rec = serde_json::from_slice::<PhaseRecord<T>>(&bytes).ok()?;
        (rec.key == phase.key && phase.outputs.iter().all(|p| p.exists())).then_some(rec)
    }

    /// Runs `phase`, or reuses its record.
    pub(super) fn run<T: Serialize + DeserializeOwned>(&self, phase: Phase<'_, T>) -> Result<T> {
        if let Some(rec) = self.recorded(&phase) {
            // A phase read again in one invocation (an upstream's result, the report's
            // collection) counts once.
            if self.note_seconds(&phase.name, rec.seconds) {
                self.count(|t| {
                    t.reused += 1;
                    t.seconds += rec.seconds;
                });
            }
            log::info!("phase {}: done before, skipped", phase.name);
            return Ok(rec.result);
        }
        let Phase { name, key, run, .. } = phase;
        let t = Instant::now();
        let result = run().with_context(|| format!("phase {name}"))?;
        let seconds = t.elapsed().as_secs_f64();
        let record = PhaseRecord {
            key,
            result: &result,
            seconds,
        };
        let bytes = serde_json::to_vec_pretty(&record)?;
        write_atomic(&self.path(&name), &bytes)?;
        self.count(|t| {
            t.run += 1;
            t.seconds += seconds;
        });
        self.note_seconds(&name, seconds);
        // The value handed on is the record as read back, as a later invocation would read
        // it: serde_json's default float parser can land one ulp away from the printed
        // digits, so without this a resumed run's report would differ in the last digit
        // from an uninterrupted one.
        let value = serde_json::from_slice::<PhaseRecord<T>>(&bytes)
            .with_context(|| format!("phase {name}: its record does not read back"))?
            .result;
        Ok(value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_phase_is_reused_only_with_its_key_and_its_outputs() {
        let dir = tempfile::tempdir().unwrap();
        let phases = Phases::new(dir.path());
        let out = dir.path().join("out.txt");
        let phase = |key: u32, value: u32| {
            Phase::new("p".into(), &key, move || Ok(value))
                .unwrap()
                .output(out.clone())
        };
        std::fs::write(&out, b"x").unwrap();
        assert_eq!(phases.run(phase(1, 10)).unwrap(), 10);
        assert_eq!(phases.run(phase(1, 11)).unwrap(), 10, "reused");
        assert_eq!(phases.run(phase(2, 12)).unwrap(), 12, "another key");
        std::fs::remove_file(&out).unwrap();
        assert_eq!(phases.run(phase(2, 13)).unwrap(), 13, "its output is gone");
        // A phase this invocation computed and read again is not counted as reused; a later
        // invocation reuses it.
        let t = phases.tally();
        assert_eq!((t.reused, t.run), (0, 3));
        std::fs::write(&out, b"x").unwrap();
        let later = Phases::new(dir.path());
        assert_eq!(later.run(phase(2, 15)).unwrap(), 13);
        assert_eq!(later.run(phase(2, 16)).unwrap(), 13);
        assert_eq!((later.tally().reused, later.tally().run), (1, 0));
        // A record that does not parse is recomputed, never trusted.
        std::fs::write(dir.path().join("phases/p.json"), b"{\"key\": 2, \"resu").unwrap();
        assert_eq!(phases.run(phase(2, 14)).unwrap(), 14);
    }

    /// A fresh phase hands on the same bits a resumed run reads from its record (the Wilson
    /// bound of 100 failures in 100 missions prints as ...143 and parses as ...144).
    #[test]
    fn fresh_and_reused_values_are_the_same_bits() {
        let dir = tempfile::tempdir().unwrap();
        let phases = Phases::new(dir.path());
        let x = crate::eval::wilson95(100, 100)[0];
        let phase = || Phase::new("f".into(), &0u8, move || Ok(vec![x, 0.1 + 0.2])).unwrap();
        let fresh = phases.run(phase()).unwrap();
        let later = Phases::new(dir.path());
        let reused = later.run(phase()).unwrap();
        assert_eq!((phases.tally().run, later.tally().reused), (1, 1));
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&fresh), bits(&reused));
    }
}
