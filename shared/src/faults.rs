//! Fault injection (III-A-2 and beyond): the auctioneer's USV failing during a mission, the
//! backup that takes over with its last good copy of the auctioneer's weight file, corrupted
//! transfers of that copy, and bids and offers lost on the radio.
//!
//! This module is the *simulator's* side: who fails when, which messages are lost, whether a
//! transfer is corrupted and which bit. Every draw comes from the mission's fault stream
//! ([`fault_rng`]), a generator of its own derived from the mission's seed, so a mission with
//! faults off draws exactly what it drew before faults existed (same digests), and a mission
//! with faults draws the same faults for the same seed.
//!
//! What a weight file is, how it is framed (sequence number, CRC-32), checked and kept, is the
//! policy's side: the simulator reaches it through [`Replicated`]. On the host,
//! `robocluster_trainer::failover` implements it for every policy; the frame is
//! `robocluster_firmware::replica`.
//!
//! The choices the paper leaves open (which USV is the backup, when the failure happens, what
//! losing its jobs means, how lost messages behave) are in docs/model.md, "Faults".

use crate::action::Action;
use crate::auction::Book;
use crate::rng::{derive_seed, Rng};
use crate::settings::Settings;

/// Index of the mission's fault stream: `derive_seed(mission_seed, FAULT_STREAM)`.
pub const FAULT_STREAM: u64 = 0xFA17_0000_0000_0001;

/// The mission's fault generator, independent of its main stream.
pub fn fault_rng(mission_seed: u64) -> Rng {
    Rng::new(derive_seed(mission_seed, FAULT_STREAM))
}

/// When the auctioneer's USV fails.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum FailureTime {
    /// At the end of an iteration drawn uniformly in `1..=last` from the fault stream.
    Uniform {
        /// The latest iteration the failure can happen at.
        last: u32,
    },
    /// At the end of this iteration (tests, targeted experiments).
    At(u32),
}

/// Default latest iteration of a random failure: about the length of a Market mission on set 1
/// (109 iterations), so most missions see the failure while they run (docs/model.md).
pub const DEFAULT_FAILURE_WINDOW: u32 = 100;
/// Default replication period K, in auctions.
pub const DEFAULT_REPLICATE_EVERY: u32 = 5;

/// Which faults a mission suffers. [`Faults::NONE`] is the fault-free mission.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Faults {
    /// Whether (and when) the auctioneer's USV fails.
    pub auctioneer: Option<FailureTime>,
    /// Probability that each bid and each offer is lost, in `[0, 1]`.
    pub message_loss: f64,
    /// Probability that a transfer of the weight file to the backup is corrupted (one bit
    /// flipped), in `[0, 1]`.
    pub transfer_corruption: f64,
    /// The auctioneer sends its weight file to the backup every this many auctions (K),
    /// starting with the first auction.
    pub replicate_every: u32,
}

impl Default for Faults {
    fn default() -> Self {
        Faults::NONE
    }
}

/// Why a fault specification is not valid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FaultError {
    /// The key of `--faults` the problem is about.
    pub key: &'static str,
    /// What is wrong.
    pub problem: &'static str,
}

impl core::fmt::Display for FaultError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "fault `{}` {}", self.key, self.problem)
    }
}

impl core::error::Error for FaultError {}

fn probability_ok(p: f64) -> bool {
    (0.0..=1.0).contains(&p)
}

impl Faults {
    /// No fault at all.
    pub const NONE: Faults = Faults {
        auctioneer: None,
        message_loss: 0.0,
        transfer_corruption: 0.0,
        replicate_every: DEFAULT_REPLICATE_EVERY,
    };

    /// Whether any fault is injected.
    pub fn any(&self) -> bool {
        self.auctioneer.is_some() || self.message_loss > 0.0 || self.transfer_corruption > 0.0
    }

    /// Check the ranges, and that the fleet of `settings` can have a backup.
    pub fn validate(&self, settings: &Settings) -> Result<(), FaultError> {
        let err = |key, problem| Err(FaultError { key, problem });
        if !probability_ok(self.message_loss) {
            return err("comms", "must be a probability in [0, 1]");
        }
        if !probability_ok(self.transfer_corruption) {
            return err("corrupt", "must be a probability in [0, 1]");
        }
        if !(1..=1_000_000).contains(&self.replicate_every) {
            return err("every", "must be a number of auctions in 1..=1000000");
        }
        match self.auctioneer {
            Some(FailureTime::Uniform { last }) if !(1..=1_000_000).contains(&last) => {
                return err("window", "must be a number of iterations in 1..=1000000")
            }
            Some(FailureTime::At(i)) if !(1..=1_000_000).contains(&i) => {
                return err("auctioneer", "must be an iteration in 1..=1000000")
            }
            Some(_) if settings.usvs < 2 => {
                return err("auctioneer", "needs a fleet of at least 2 USVs (a backup)")
            }
            _ => {}
        }
        Ok(())
    }
}

/// One transfer of the weight file, as the link delivers it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Transfer {
    /// Its sequence number (1 for the first transfer of the mission, then 2, 3, ...).
    pub seq: u32,
    /// `Some(d)`: the link flips bit `d mod (8 * frame length)` of the frame ([`flip_bit`]).
    pub corrupt: Option<u64>,
}

/// Flip bit `draw mod (8 * frame.len())` of `frame` (nothing for an empty frame): what a
/// corrupted transfer does to the bytes.
pub fn flip_bit(frame: &mut [u8], draw: u64) {
    let bits = (frame.len() as u64).saturating_mul(8);
    if bits == 0 {
        return;
    }
    let bit = draw % bits;
    if let Some(b) = frame.get_mut((bit / 8) as usize) {
        *b ^= 1 << (bit % 8);
    }
}

/// What the faults cost one mission, counted as it runs ([`crate::mission::Metrics::faults`];
/// all zero without faults). The trainer's rows carry them as they are.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct FaultCounts {
    /// Auctions decided by the backup after a failover.
    pub backup_auctions: u32,
    /// Running tasks lost with the failed USV (it was their server, or their last worker).
    pub tasks_lost: u32,
    /// Worker jobs of other USVs' tasks lost with the failed USV.
    pub worker_jobs_lost: u32,
    /// Capacity bids lost on the radio.
    pub bids_lost: u32,
    /// Worker-job offers lost on the radio.
    pub offers_lost: u32,
    /// Transfers of the weight file to the backup.
    pub transfers: u32,
    /// Transfers the backup rejected (CRC or sequence number), keeping its copy.
    pub transfers_rejected: u32,
}

/// What the backup did at a failover.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum Takeover {
    /// It decides from now on with its copy of this sequence number.
    Copy(u32),
    /// It held no good copy and runs the static Market auction, which needs none (III-A-2:
    /// "any USV can handle this function").
    Market,
}

/// The auctioneer and its backup, as the simulator drives them (III-A-2).
///
/// The simulator says when to decide, when a transfer happens (and whether the link corrupts
/// it) and when the auctioneer's USV fails; the implementation owns the weight file, its frame
/// (sequence number, CRC-32), the backup's check and the copy it keeps.
pub trait Replicated {
    /// The acting auctioneer's decision for `book`.
    fn decide(&mut self, book: &Book) -> Action;
    /// The acting auctioneer sends its weight file to the backup as `transfer` says. Returns
    /// whether the backup accepted it (a frame whose CRC or sequence number does not check is
    /// rejected and the previous copy kept).
    fn replicate(&mut self, transfer: Transfer) -> bool;
    /// The acting auctioneer's USV failed: the backup becomes the auctioneer with its last
    /// good copy, and a new backup (which holds no copy yet) is appointed.
    fn fail_over(&mut self) -> Takeover;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::settings::TaskSet;

    #[test]
    fn flip_bit_flips_exactly_one_bit() {
        let mut f = [0u8; 3];
        flip_bit(&mut f, 9);
        assert_eq!(f, [0, 2, 0]);
        flip_bit(&mut f, 9 + 24); // wraps around the frame
        assert_eq!(f, [0, 0, 0]);
        flip_bit(&mut [], 5); // nothing to flip, no panic
    }

    #[test]
    fn fault_stream_is_not_the_mission_stream() {
        let mut a = fault_rng(7);
        let mut b = Rng::new(7);
        assert_ne!(a.next_u64(), b.next_u64());
    }

    #[test]
    fn ranges_are_checked_with_the_key() {
        let s = Settings::paper(TaskSet::Set1);
        let bad = |f: Faults| f.validate(&s).unwrap_err().key;
        assert_eq!(
            bad(Faults {
                message_loss: 1.5,
                ..Faults::NONE
            }),
            "comms"
        );
        assert_eq!(
            bad(Faults {
                transfer_corruption: -0.1,
                ..Faults::NONE
            }),
            "corrupt"
        );
        assert_eq!(
            bad(Faults {
                replicate_every: 0,
                ..Faults::NONE
            }),
            "every"
        );
        assert_eq!(
            bad(Faults {
                auctioneer: Some(FailureTime::Uniform { last: 0 }),
                ..Faults::NONE
            }),
            "window"
        );
        let one = Settings { usvs: 1, ..s };
        let f = Faults {
            auctioneer: Some(FailureTime::At(3)),
            ..Faults::NONE
        };
        assert_eq!(f.validate(&one).unwrap_err().key, "auctioneer");
        assert!(f.validate(&s).is_ok() && Faults::NONE.validate(&s).is_ok());
        assert!(!Faults::NONE.any() && f.any());
    }
}
