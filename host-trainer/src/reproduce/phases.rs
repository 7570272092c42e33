//! The phases of a reproduction and their one cache. A phase is a value: its name (the
//! record's file, `phases/NAME.json`), its key (every setting its result depends on), the
//! files it writes, and its run. A phase whose record holds the same key, and whose files
//! exist, is not run again: its recorded result is reused. Trainings are phases like the
//! others; the cache may be used from several threads at once.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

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

/// A phase's result, computed now or reused.
pub(super) struct Done<T> {
    /// The result.
    pub(super) value: T,
    /// `true` if it was computed by this invocation.
    pub(super) fresh: bool,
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
}

impl Phases {
    /// The phases of the output directory `dir`.
    pub(super) fn new(dir: &Path) -> Self {
        Phases {
            dir: dir.to_path_buf(),
            tally: Mutex::new(Tally::default()),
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

    /// The recorded result of `phase`, if its record holds its key and its files exist.
    fn recorded<T: DeserializeOwned>(&self, phase: &Phase<'_, T>) -> Option<PhaseRecord<T>> {
        let bytes = std::fs::read(self.path(&phase.name)).ok()?;
        let rec = serde_json::from_slice::<PhaseRecord<T>>(&bytes).ok()?;
        (rec.key == phase.key && phase.outputs.iter().all(|p| p.exists())).then_some(rec)
    }

    /// Runs `phase`, or reuses its record.
    pub(super) fn run<T: Serialize + DeserializeOwned>(
        &self,
        phase: Phase<'_, T>,
    ) -> Result<Done<T>> {
        if let Some(rec) = self.recorded(&phase) {
            self.count(|t| {
                t.reused += 1;
                t.seconds += rec.seconds;
            });
            log::info!("phase {}: done before, skipped", phase.name);
            return Ok(Done {
                value: rec.result,
                fresh: false,
            });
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
        // The value handed on is the record as read back, as a later invocation would read
        // it: serde_json's default float parser can land one ulp away from the printed
        // digits, so without this a resumed run's report would differ in the last digit
        // from an uninterrupted one.
        let value = serde_json::from_slice::<PhaseRecord<T>>(&bytes)
            .with_context(|| format!("phase {name}: its record does not read back"))?
            .result;
        Ok(Done { value, fresh: true })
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
        assert!(phases.run(phase(1, 10)).unwrap().fresh);
        let again = phases.run(phase(1, 11)).unwrap();
        assert!(!again.fresh);
        assert_eq!(again.value, 10);
        assert_eq!(phases.run(phase(2, 12)).unwrap().value, 12);
        std::fs::remove_file(&out).unwrap();
        let redone = phases.run(phase(2, 13)).unwrap();
        assert!(redone.fresh);
        assert_eq!(redone.value, 13);
        let t = phases.tally();
        assert_eq!((t.reused, t.run), (1, 3));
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
        let reused = phases.run(phase()).unwrap();
        assert!(fresh.fresh && !reused.fresh);
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&fresh.value), bits(&reused.value));
    }
}
