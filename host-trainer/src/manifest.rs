//! Manifests: the integrity record of a model directory or a checkpoint directory
//! (docs/files.md).
//!
//! A manifest lists every file of its directory (recursively, whatever their names: a
//! learner may write any set of files) with its length and CRC-32, together with the learner
//! kind, the network shape and the training plan the files belong to (`train.json`'s
//! CRC-32 and its content). It is written last and atomically, so a directory whose manifest
//! verifies holds exactly the files of one finished save; it is verified before anything in
//! the directory is loaded. The file is JSON followed by one trailer line,
//! `crc32 XXXXXXXX`, the CRC-32 of every byte before that line, so a damaged manifest is
//! itself refused by name.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use robocluster_firmware::format::crc32;
use serde::{Deserialize, Serialize};

use crate::fsutil::write_atomic;
use crate::train::LearnerKind;

/// The manifest's file name in its directory.
pub const MANIFEST: &str = "MANIFEST";

/// The format tag of [`Manifest::format`].
pub const MANIFEST_FORMAT: &str = "robocluster-manifest/1";

/// Largest manifest read (a model directory lists a few dozen files).
const MAX_MANIFEST_BYTES: usize = 16 << 20;

/// One file of a manifest.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileEntry {
    /// Length in bytes.
    pub bytes: u64,
    /// CRC-32 (IEEE, the firmware format's) of the content, 8 lowercase hex digits.
    pub crc32: String,
}

/// A directory's integrity record (see the module documentation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`MANIFEST_FORMAT`].
    pub format: String,
    /// The learner whose files these are.
    pub learner: LearnerKind,
    /// The networks' shapes, as the learner's settings describe them.
    pub network: serde_json::Value,
    /// CRC-32 of the bytes of the run's `train.json`, 8 lowercase hex digits.
    pub plan_crc32: String,
    /// The content of `train.json` (to name the key an edit changed).
    pub plan: serde_json::Value,
    /// Every file of the directory, by path relative to it (`/`-separated).
    pub files: BTreeMap<String, FileEntry>,
}

/// The hex form of a CRC-32 in manifests.
pub fn crc_hex(bytes: &[u8]) -> String {
    format!("{:08x}", crc32(bytes))
}

/// Whether a name is left out of manifests: the manifest itself, hidden files (the run
/// lock, temporary files), and the names in `skip`.
fn excluded(name: &str, skip: &[&str]) -> bool {
    name == MANIFEST || name.starts_with('.') || skip.contains(&name)
}

/// The files under `dir`, recursively, as paths relative to it; top-level names in `skip`
/// and hidden names at any depth left out. Sorted.
pub fn list_files(dir: &Path, skip: &[&str]) -> Result<Vec<String>> {
    let mut out = Vec::new();
    let mut stack = vec![(dir.to_path_buf(), String::new())];
    while let Some((path, prefix)) = stack.pop() {
        let entries =
            std::fs::read_dir(&path).with_context(|| format!("cannot list {}", path.display()))?;
        for e in entries {
            let e = e.with_context(|| format!("cannot list {}", path.display()))?;
            let Ok(name) = e.file_name().into_string() else {
                anyhow::bail!("{}: a file name that is not UTF-8", path.display());
            };
            let top_skip: &[&str] = if prefix.is_empty() { skip } else { &[] };
            if excluded(&name, top_skip) {
                continue;
            }
            let rel = format!("{prefix}{name}");
            let kind = e.file_type()?;
            if kind.is_dir() {
                stack.push((e.path(), format!("{rel}/")));
            } else if kind.is_file() {
                out.push(rel);
            }
        }
    }
    out.sort();
    Ok(out)
}

impl Manifest {
    /// The manifest as seen from its subdirectory `sub`: the files under `sub/`, by path
    /// relative to it (the other fields as they are). A run's `best/` and `last/` models are
    /// listed in the run's manifest, not in one of their own.
    pub fn under(&self, sub: &str) -> Manifest {
        let prefix = format!("{sub}/");
        Manifest {
            files: (self.files.iter())
                .filter_map(|(k, v)| Some((k.strip_prefix(&prefix)?.to_string(), v.clone())))
                .collect(),
            ..self.clone()
        }
    }

    /// A manifest of the files now under `dir` (top-level names in `skip` left out), for
    /// `learner` with `network`, bound to the plan whose `train.json` bytes are `plan`.
    pub fn of_dir(
        dir: &Path,
        skip: &[&str],
        learner: LearnerKind,
        network: serde_json::Value,
        plan: &[u8],
    ) -> Result<Self> {
        let mut files = BTreeMap::new();
        for rel in list_files(dir, skip)? {
            let bytes = std::fs::read(dir.join(&rel))
                .with_context(|| format!("cannot read {}", dir.join(&rel).display()))?;
            let entry = FileEntry {
                bytes: bytes.len() as u64,
                crc32: crc_hex(&bytes),
            };
            files.insert(rel, entry);
        }
        Ok(Manifest {
            format: MANIFEST_FORMAT.into(),
            learner,
            network,
            plan_crc32: crc_hex(plan),
            plan: serde_json::from_slice(plan).context("train.json is not JSON")?,
            files,
        })
    }

    /// The file's bytes: pretty JSON, then the line `crc32 XXXXXXXX`.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut bytes = serde_json::to_vec_pretty(self)?;
        bytes.push(b'\n');
        let trailer = format!("crc32 {}\n", crc_hex(&bytes));
        bytes.extend_from_slice(trailer.as_bytes());
        Ok(bytes)
    }

    /// Parses a manifest file's bytes, checking its own CRC, format and entries.
    pub fn parse(bytes: &[u8]) -> Result<Self> {
        anyhow::ensure!(
            bytes.len() <= MAX_MANIFEST_BYTES,
            "longer than {MAX_MANIFEST_BYTES} bytes"
        );
        let body_end = bytes
            .strip_suffix(b"\n")
            .and_then(|b| b.iter().rposition(|&c| c == b'\n'))
            .map(|i| i + 1)
            .context("no `crc32` trailer line")?;
        let (body, trailer) = bytes.split_at(body_end);
        let trailer = std::str::from_utf8(trailer).context("a trailer that is not text")?;
        let want = trailer
            .trim_end_matches('\n')
            .strip_prefix("crc32 ")
            .context("no `crc32` trailer line")?;
        let got = crc_hex(body);
        anyhow::ensure!(
            want == got,
            "CRC-32 mismatch (trailer {want}, content {got}): the manifest is damaged"
        );
        let m: Manifest = serde_json::from_slice(body).context("not a manifest")?;
        anyhow::ensure!(
            m.format == MANIFEST_FORMAT,
            "format {:?}, expected {MANIFEST_FORMAT:?}",
            m.format
        );
        for (rel, e) in &m.files {
            check_rel(rel)?;
            anyhow::ensure!(
                e.crc32.len() == 8 && e.crc32.bytes().all(|b| b.is_ascii_hexdigit()),
                "{rel}: the CRC-32 {:?} is not 8 hex digits",
                e.crc32
            );
        }
        Ok(m)
    }

    /// Writes the manifest into `dir` atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        write_atomic(&dir.join(MANIFEST), &self.to_bytes()?)
    }

    /// Reads and parses the manifest of `dir`; the error names the file.
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST);
        let bytes =
            std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
        Self::parse(&bytes).with_context(|| format!("{}", path.display()))
    }

    /// Checks every listed file under `dir`: present, same length, same CRC-32. The first
    /// that fails is the error, naming it and the reason.
    pub fn verify_files(&self, dir: &Path) -> Result<()> {
        for (rel, e) in &self.files {
            let path = dir.join(rel);
            let bytes = std::fs::read(&path).with_context(|| {
                format!(
                    "{}: listed in its manifest but cannot be read",
                    path.display()
                )
            })?;
            anyhow::ensure!(
                bytes.len() as u64 == e.bytes,
                "{}: {} bytes, its manifest says {}: the file is damaged",
                path.display(),
                bytes.len(),
                e.bytes
            );
            let got = crc_hex(&bytes);
            anyhow::ensure!(
                got == e.crc32,
                "{}: CRC mismatch (CRC-32 in the manifest {}, of the file {got}): the file is damaged",
                path.display(),
                e.crc32
            );
        }
        Ok(())
    }

    /// Checks that `rel` (a file, or every file of a directory, under `dir`) is listed: a
    /// loader calls it for what it is about to read, so nothing unlisted is loaded.
    pub fn require(&self, dir: &Path, rel: &str) -> Result<()> {
        let path = dir.join(rel);
        let wanted: Vec<String> = if path.is_dir() {
            list_files(&path, &[])?
                .into_iter()
                .map(|f| format!("{rel}/{f}"))
                .collect()
        } else {
            vec![rel.to_string()]
        };
        anyhow::ensure!(!wanted.is_empty(), "{}: an empty directory", path.display());
        for f in wanted {
            anyhow::ensure!(
                self.files.contains_key(&f),
                "{}: not listed in {} (a file added after the save)",
                dir.join(&f).display(),
                dir.join(MANIFEST).display()
            );
        }
        Ok(())
    }

    /// Checks that the manifest is of one of `kinds`; the error names both.
    pub fn require_kind(&self, dir: &Path, kinds: &[LearnerKind]) -> Result<()> {
        anyhow::ensure!(
            kinds.contains(&self.learner),
            "{} holds a {} model (its {MANIFEST}), not {}: evaluate it with --method {}",
            dir.display(),
            self.learner.name(),
            kinds
                .iter()
                .map(|k| k.name())
                .collect::<Vec<_>>()
                .join(" or "),
            self.learner.name()
        );
        Ok(())
    }
}

/// A manifest path must stay inside its directory: relative, `/`-separated, no `..`, no
/// empty or hidden component.
fn check_rel(rel: &str) -> Result<()> {
    let ok = !rel.is_empty()
        && rel
            .split('/')
            .all(|c| !c.is_empty() && !c.starts_with('.') && !c.contains('\\'));
    anyhow::ensure!(ok, "the path {rel:?} is not a plain relative path");
    Ok(())
}

/// The first key path where two JSON values differ, with the value on each side (`None`
/// when they are equal).
pub fn first_difference(
    a: &serde_json::Value,
    b: &serde_json::Value,
) -> Option<(String, String, String)> {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            keys.into_iter().find_map(|k| {
                let (va, vb) = (x.get(k), y.get(k));
                match (va, vb) {
                    (Some(va), Some(vb)) => {
                        first_difference(va, vb).map(|(p, l, r)| (join_key(k, &p), l, r))
                    }
                    _ => Some((k.clone(), show(va), show(vb))),
                }
            })
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => {
            x.iter().zip(y).enumerate().find_map(|(i, (va, vb))| {
                first_difference(va, vb).map(|(p, l, r)| (join_key(&format!("[{i}]"), &p), l, r))
            })
        }
        _ if a == b => None,
        _ => Some((String::new(), a.to_string(), b.to_string())),
    }
}

fn join_key(head: &str, tail: &str) -> String {
    match tail {
        "" => head.to_string(),
        t if t.starts_with('[') => format!("{head}{t}"),
        t => format!("{head}.{t}"),
    }
}

fn show(v: Option<&serde_json::Value>) -> String {
    v.map_or_else(|| "(absent)".to_string(), ToString::to_string)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(dir: &Path) -> Manifest {
        std::fs::write(dir.join("a.bin"), b"hello").unwrap();
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        std::fs::write(dir.join("sub/b.json"), b"{}").unwrap();
        std::fs::write(dir.join(".lock"), b"1").unwrap();
        std::fs::write(dir.join("log.csv"), b"x").unwrap();
        Manifest::of_dir(
            dir,
            &["log.csv"],
            LearnerKind::Bdq,
            serde_json::json!({"inputs": 3}),
            br#"{"seed": 1}"#,
        )
        .unwrap()
    }

    #[test]
    fn lists_every_file_but_hidden_and_skipped_ones_and_round_trips() {
        let tmp = tempfile::tempdir().unwrap();
        let m = sample(tmp.path());
        let names: Vec<&str> = m.files.keys().map(String::as_str).collect();
        assert_eq!(names, ["a.bin", "sub/b.json"]);
        // CRC-32 of "hello" (IEEE), worked with any CRC tool: 3610a686.
        assert_eq!(m.files["a.bin"].crc32, "3610a686");
        assert_eq!(m.files["a.bin"].bytes, 5);
        m.write(tmp.path()).unwrap();
        let back = Manifest::read(tmp.path()).unwrap();
        assert_eq!(back, m);
        back.verify_files(tmp.path()).unwrap();
        back.require(tmp.path(), "sub").unwrap();
        back.require(tmp.path(), "a.bin").unwrap();
        assert!(back.require(tmp.path(), "log.csv").is_err());
    }

    #[test]
    fn every_bit_flip_of_the_manifest_or_a_file_is_refused_by_name() {
        let tmp = tempfile::tempdir().unwrap();
        let m = sample(tmp.path());
        m.write(tmp.path()).unwrap();
        let bytes = m.to_bytes().unwrap();
        for i in 0..bytes.len() {
            for bit in [0, 3, 7] {
                let mut b = bytes.clone();
                b[i] ^= 1 << bit;
                assert!(Manifest::parse(&b).is_err(), "byte {i} bit {bit}");
            }
        }
        let mut data = std::fs::read(tmp.path().join("sub/b.json")).unwrap();
        data[1] ^= 0x10;
        std::fs::write(tmp.path().join("sub/b.json"), data).unwrap();
        let e = m.verify_files(tmp.path()).unwrap_err().to_string();
        assert!(
            e.contains("sub/b.json") && e.contains("CRC mismatch"),
            "{e}"
        );
        std::fs::write(tmp.path().join("sub/b.json"), b"{} ").unwrap();
        let e = m.verify_files(tmp.path()).unwrap_err().to_string();
        assert!(e.contains("3 bytes"), "{e}");
    }

    #[test]
    fn paths_leaving_the_directory_are_refused() {
        for bad in ["", "../x", "a//b", "/abs", ".hidden", "a/../../b"] {
            assert!(check_rel(bad).is_err(), "{bad:?}");
        }
        check_rel("model/agent0_mission.bpk").unwrap();
    }

    #[test]
    fn kinds_are_named_both_ways() {
        let tmp = tempfile::tempdir().unwrap();
        let mut m = sample(tmp.path());
        m.learner = LearnerKind::MaT;
        let e = m
            .require_kind(Path::new("run"), &[LearnerKind::MaS])
            .unwrap_err()
            .to_string();
        assert!(e.contains("ma-t model") && e.contains("not ma-s"), "{e}");
    }

    #[test]
    fn first_difference_names_the_key() {
        let a = serde_json::json!({"seed": 1, "settings": {"battery_wh": 325.0, "x": [1, 2]}});
        let b = serde_json::json!({"seed": 1, "settings": {"battery_wh": 300.0, "x": [1, 2]}});
        let (k, l, r) = first_difference(&a, &b).unwrap();
        assert_eq!(
            (k.as_str(), l.as_str(), r.as_str()),
            ("settings.battery_wh", "325.0", "300.0")
        );
        let c = serde_json::json!({"seed": 1, "settings": {"battery_wh": 325.0, "x": [1, 3]}});
        assert_eq!(first_difference(&a, &c).unwrap().0, "settings.x[1]");
        assert!(first_difference(&a, &a).is_none());
        let d = serde_json::json!({"seed": 1});
        assert_eq!(first_difference(&a, &d).unwrap().0, "settings");
    }
}
