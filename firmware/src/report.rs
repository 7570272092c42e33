//! The printed report of a run: one line per decision (argmax, integer and dequantized
//! Q-values), the mission's outcome, and an FNV-1a 64 digest of every integer. Written once
//! for the two programs that print it, the `std` harness (`src/bin/harness.rs`, Linux on
//! x86-64 or aarch64) and the bare-metal image (`firmware/image`, no operating system), so
//! that their outputs can be compared byte for byte.
//!
//! ```text
//! # inputs <n> trunk [..] value_hidden <n> branch_hidden <n> sub_actions [..] q_scale <s> heads <int8|int16>
//! <i> action <d0> .. <dN> | v <V> | q <Q_0(0)> .. ; <Q_1(0)> .. | vf <V real> | qf <reals> ; ..
//! digest 0x<16 hex digits>
//! ```
//!
//! A mission's lines end with `| staffed <k>/<tasks>`, and a `# outcome` line precedes its
//! digest, which also covers the allocations and the mission's trace digest.
//!
//! `no_std`, allocation-free: everything is written to a [`core::fmt::Write`].

use core::fmt::{self, Write};

use robocluster_shared::auction::{Book, TaskStatus};
use robocluster_shared::mission::Mission;
use robocluster_shared::settings::FleetIndex;

use crate::auctioneer::{AuctionError, AuctionOutcome, Auctioneer};
use crate::model::{Decision, ForwardError, Model, Scratch};
use crate::statefile::StateFileError;

/// FNV-1a, 64 bits: the digest of every report (and of the firmware's tests).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fnv(u64);

impl Fnv {
    /// The FNV-1a 64 offset basis.
    pub const fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }

    /// Feeds `bytes`.
    pub fn eat(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }

    /// Feeds a USV index of the book: one byte below 255 (every index of the default 32-USV
    /// build, so its digests are those of the `u8` indices before issue 23), else 255 and
    /// its two little-endian bytes (fleets of a `fleet-*` build past 255 USVs).
    pub fn eat_index(&mut self, i: FleetIndex) {
        let i = usize::from(i);
        match u8::try_from(i) {
            Ok(b) if b < u8::MAX => self.eat(&[b]),
            _ => {
                self.eat(&[u8::MAX]);
                self.eat(&u16::try_from(i).unwrap_or(u16::MAX).to_le_bytes());
            }
        }
    }

    /// The digest so far.
    pub const fn value(&self) -> u64 {
        self.0
    }
}

impl Default for Fnv {
    fn default() -> Self {
        Fnv::new()
    }
}

/// Why a report stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReportError {
    /// The writer failed.
    Write,
    /// A state of the states file could not be read.
    States(StateFileError),
    /// The forward pass of state `index` failed.
    Forward {
        /// The state, from 0.
        index: usize,
        /// Why.
        error: ForwardError,
    },
    /// Auction `index` of the mission could not be decided.
    Auction {
        /// The auction, from 0.
        index: usize,
        /// Why.
        error: AuctionError,
    },
}

impl fmt::Display for ReportError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ReportError::Write => f.write_str("the output could not be written"),
            ReportError::States(e) => write!(f, "states: {e}"),
            ReportError::Forward { index, error } => write!(f, "state {index}: {error}"),
            ReportError::Auction { index, error } => write!(f, "auction {index}: {error}"),
        }
    }
}

impl core::error::Error for ReportError {}

impl From<fmt::Error> for ReportError {
    fn from(_: fmt::Error) -> Self {
        ReportError::Write
    }
}

/// The `#` line naming the loaded network's topology and head width.
pub fn write_topology<W: Write>(w: &mut W, model: &Model) -> fmt::Result {
    let t = model.topology();
    writeln!(
        w,
        "# inputs {} trunk {:?} value_hidden {} branch_hidden {} sub_actions {:?} q_scale {:?} \
         heads {}",
        t.inputs(),
        t.trunk(),
        t.value_hidden(),
        t.branch_hidden(),
        t.sub_actions(),
        model.q_scale(),
        model.head_activations()
    )
}

/// One decision's line (without its newline); its integers go into `digest`.
pub fn write_decision<W: Write>(
    w: &mut W,
    i: usize,
    d: &Decision,
    digest: &mut Fnv,
) -> fmt::Result {
    write!(w, "{i} action")?;
    for &a in d.indices() {
        write!(w, " {a}")?;
        digest.eat(&(a as u32).to_le_bytes());
    }
    write!(w, " | v {} | q", d.value())?;
    digest.eat(&d.value().to_le_bytes());
    for b in 0..d.branches() {
        if b > 0 {
            w.write_str(" ;")?;
        }
        for &q in d.q_values(b).unwrap_or(&[]) {
            write!(w, " {q}")?;
            digest.eat(&q.to_le_bytes());
        }
    }
    write!(w, " | vf {:?} | qf", d.value_f32())?;
    for b in 0..d.branches() {
        if b > 0 {
            w.write_str(" ;")?;
        }
        for q in d.q_values_f32(b) {
            write!(w, " {q:?}")?;
        }
    }
    Ok(())
}

/// The report of the network on every state: the topology line, one line per state, the
/// digest line. `forward` runs one forward pass (the model's own, or one that also measures
/// it). Returns the digest.
pub fn write_states<W, S, I, F>(
    w: &mut W,
    model: &Model,
    states: I,
    mut forward: F,
) -> Result<u64, ReportError>
where
    W: Write,
    S: AsRef<[f32]>,
    I: IntoIterator<Item = Result<S, StateFileError>>,
    F: FnMut(&[f32], &mut Scratch) -> Result<Decision, ForwardError>,
{
    write_topology(w, model)?;
    let mut scratch = Scratch::new();
    let mut digest = Fnv::new();
    for (index, state) in states.into_iter().enumerate() {
        let state = state.map_err(ReportError::States)?;
        let d = forward(state.as_ref(), &mut scratch)
            .map_err(|error| ReportError::Forward { index, error })?;
        write_decision(w, index, &d, &mut digest)?;
        w.write_char('\n')?;
    }
    writeln!(w, "digest {:#018x}", digest.value())?;
    Ok(digest.value())
}

/// The report of a whole `mission` whose every auction `auctioneer` decides: a header naming
/// `seed`, one line per auction, the outcome, the digest. `run` runs one auction step (the
/// auctioneer's own [`Auctioneer::run`], or one that also measures it). Returns the digest.
pub fn write_mission<W, F>(
    w: &mut W,
    mission: &mut Mission,
    auctioneer: &mut Auctioneer<'_>,
    seed: u64,
    mut run: F,
) -> Result<u64, ReportError>
where
    W: Write,
    F: FnMut(&mut Auctioneer<'_>, &Book) -> Result<AuctionOutcome, AuctionError>,
{
    let mut digest = Fnv::new();
    let mut k = 0usize;
    writeln!(w, "# mission seed {seed}, task set 1, paper settings")?;
    while !mission.is_done() {
        let out = run(auctioneer, mission.open_auction())
            .map_err(|error| ReportError::Auction { index: k, error })?;
        let staffed = out.allocation.count(TaskStatus::Staffed);
        write_decision(w, k, &out.decision, &mut digest)?;
        writeln!(w, " | staffed {staffed}/{}", out.allocation.tasks.len())?;
        digest.eat(&(staffed as u32).to_le_bytes());
        for w in out.allocation.tasks.iter().flat_map(|t| t.workers.iter()) {
            digest.eat_index(*w);
        }
        mission.close_auction(&out.action);
        k = k.saturating_add(1);
    }
    let metrics = mission.metrics();
    writeln!(
        w,
        "# outcome {} after {} iterations, {} auctions, trace {:#018x}",
        metrics.outcome.map_or("running", |o| o.name()),
        metrics.iterations,
        k,
        metrics.trace_digest
    )?;
    digest.eat(&metrics.trace_digest.to_le_bytes());
    writeln!(w, "digest {:#018x}", digest.value())?;
    Ok(digest.value())
}

#[cfg(test)]
mod tests {
    use super::Fnv;

    /// FNV-1a 64 of "" is the offset basis and of "a" is 0xaf63dc4c8601ec8c (the reference
    /// test vectors of the FNV specification).
    #[test]
    fn fnv_test_vectors() {
        assert_eq!(Fnv::new().value(), 0xcbf2_9ce4_8422_2325);
        let mut h = Fnv::new();
        h.eat(b"a");
        assert_eq!(h.value(), 0xaf63_dc4c_8601_ec8c);
        let mut h = Fnv::new();
        h.eat(b"foobar");
        assert_eq!(h.value(), 0x8594_4171_f739_67e8);
    }
}
