//! States of real missions: the calibration data of an export, and the harness's
//! states files.

use std::path::Path;

use anyhow::{Context, Result};
use rayon::prelude::*;
use robocluster_firmware::statefile;
use robocluster_shared::mission::{Mission, Mode, Policy};
use robocluster_shared::observation::{encode, STATE_LEN};
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::ValidSettings;

use super::State;
use crate::fsutil::write_atomic;
use crate::policies::BdqPolicy;
use crate::rl::net::BranchingQNet;

/// The state of every auction of `missions` missions (mission `i` seeded
/// `derive_seed(seed, i)`) decided by the float BDQ `net`, in mission order then auction
/// order. Missions run in parallel; the result does not depend on the thread count.
pub fn calibration_states(
    net: &BranchingQNet,
    settings: &ValidSettings,
    missions: usize,
    seed: u64,
) -> Result<Vec<State>> {
    let policy = BdqPolicy::new(net.clone())?;
    let per_mission: Result<Vec<Vec<State>>> = (0..missions)
        .into_par_iter()
        .map_init(
            || policy.clone(),
            |policy, i| mission_states(settings, derive_seed(seed, i as u64), policy),
        )
        .collect();
    Ok(per_mission?.into_iter().flatten().collect())
}

/// The states of one mission's auctions, `policy` deciding.
pub fn mission_states<P: Policy + ?Sized>(
    settings: &ValidSettings,
    seed: u64,
    policy: &mut P,
) -> Result<Vec<State>> {
    let mut m = Mission::new(settings, seed, Mode::Distributed);
    let mut states = Vec::new();
    while !m.is_done() {
        let book = m.open_auction();
        let mut s = [0f32; STATE_LEN];
        encode(book, &mut s)?;
        states.push(s);
        let action = policy.decide(book);
        m.close_auction(&action);
    }
    Ok(states)
}

/// Writes `states` in the harness's states-file format ([`robocluster_firmware::statefile`]):
/// little-endian `f32` if `path` ends in `.f32`, text otherwise (one state per line, exact
/// round trip). Atomic.
pub fn write_calibration_states(path: &Path, states: &[State]) -> Result<()> {
    let binary = path
        .file_name()
        .and_then(|n| n.to_str())
        .is_some_and(statefile::is_binary_name);
    let bytes = if binary {
        let mut out = vec![0u8; states.len() * STATE_LEN * 4];
        for (row, s) in out.chunks_exact_mut(STATE_LEN * 4).zip(states) {
            statefile::write_binary_state(s, row)?;
        }
        out
    } else {
        let mut text = format!(
            "# {} states of {STATE_LEN} features (robocluster_shared::observation)\n",
            states.len()
        );
        for s in states {
            statefile::write_text_state(&mut text, s)?;
        }
        text.into_bytes()
    };
    write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
}

/// Reads a states file written by [`write_calibration_states`] (or any file the harness
/// reads).
pub fn read_states(path: &Path) -> Result<Vec<State>> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let to_state = |s: &statefile::State| -> Result<State> {
        s.as_slice()
            .try_into()
            .with_context(|| format!("a state of {} values", s.as_slice().len()))
    };
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    let at = || path.display().to_string();
    if statefile::is_binary_name(name) {
        statefile::BinaryStates::new(&bytes, STATE_LEN)
            .with_context(at)?
            .map(|s| to_state(&s))
            .collect()
    } else {
        let text = std::str::from_utf8(&bytes)
            .with_context(|| format!("{}: not UTF-8 text", path.display()))?;
        statefile::TextStates::new(text, STATE_LEN)
            .with_context(at)?
            .map(|s| to_state(&s.with_context(at)?))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_files_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = [0f32; STATE_LEN];
        let mut b = [0f32; STATE_LEN];
        for (i, (x, y)) in a.iter_mut().zip(b.iter_mut()).enumerate() {
            *x = i as f32 / 43.0;
            *y = 1.0 / (i as f32 + 3.0);
        }
        for name in ["s.txt", "s.f32"] {
            let p = dir.path().join(name);
            write_calibration_states(&p, &[a, b]).unwrap();
            let back = read_states(&p).unwrap();
            assert_eq!(back.len(), 2);
            assert!(back[0]
                .iter()
                .zip(&a)
                .all(|(x, y)| x.to_bits() == y.to_bits()));
            assert!(back[1]
                .iter()
                .zip(&b)
                .all(|(x, y)| x.to_bits() == y.to_bits()));
        }
    }
}
