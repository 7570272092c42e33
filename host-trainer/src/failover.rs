//! The backup auctioneer of III-A-2 on the host: the policy's weight file, its transfer to a
//! backup USV in a [`replica`] frame (sequence number, CRC-32), the backup's copy, and the
//! takeover after the auctioneer's USV fails.
//!
//! The simulator ([`robocluster_shared::mission::run_mission_with_faults`]) decides *when*
//! transfers and failures happen and whether the link corrupts a transfer; this module is what
//! the USVs do: the acting auctioneer frames its [`WeightFile`], the link flips the drawn bit
//! ([`flip_bit`]), the backup checks the frame with [`replica::accept`] and keeps its previous
//! copy when the check fails, and at a failover the backup rebuilds the policy from its copy
//! with the method's [`Restore`] function and decides from then on. A backup with no good copy
//! runs the static Market auction, which needs none.
//!
//! What the weight file is, per method: the int8 firmware's `.rcq8` file as exported; a float
//! BDQ's layers (postcard, [`crate::policies::BdqPolicy::weight_file_bytes`]); a static action's
//! seven levels (Market: `0,0,6,6,6,6,5`).

use std::sync::Arc;

use anyhow::{Context, Result};
use robocluster_firmware::replica::{self, FrameError};
use robocluster_shared::action::{Action, DIMS};
use robocluster_shared::auction::Book;
use robocluster_shared::faults::{flip_bit, Replicated, Takeover, Transfer};
use robocluster_shared::mission::{Market, Policy};

/// A policy's weight file: the bytes a backup needs to rebuild it.
pub trait WeightFile {
    /// The weight file of the policy as it is now.
    fn weight_file(&self) -> Arc<[u8]>;
}

/// A policy that can be replicated to a backup.
pub trait ReplicaPolicy: Policy + WeightFile + Send {}
impl<T: Policy + WeightFile + Send> ReplicaPolicy for T {}

/// Rebuild a policy from a weight file (the backup's side of [`WeightFile`]).
pub type Restore = Arc<dyn Fn(&[u8]) -> Result<Box<dyn ReplicaPolicy>> + Send + Sync>;

/// The backup USV's store: the last frame that checked, as its sequence number and weight file.
#[derive(Clone, Debug, Default)]
pub struct Backup {
    copy: Option<(u32, Arc<[u8]>)>,
}

impl Backup {
    /// Receive a frame: keep its weight file if [`replica::accept`] takes it (well formed, CRC
    /// matches, newer sequence number); otherwise keep the previous copy and say why.
    pub fn receive(&mut self, frame: &[u8]) -> std::result::Result<u32, FrameError> {
        let (seq, payload) = replica::accept(self.seq(), frame)?;
        self.copy = Some((seq, Arc::from(payload)));
        Ok(seq)
    }
    /// Sequence number of the copy held.
    pub fn seq(&self) -> Option<u32> {
        self.copy.as_ref().map(|(s, _)| *s)
    }
    /// The weight file held.
    pub fn copy(&self) -> Option<&[u8]> {
        self.copy.as_ref().map(|(_, b)| &b[..])
    }
}

/// The auctioneer and its backup: one per mission (it changes when the backup takes over).
pub struct Failover {
    acting: Box<dyn ReplicaPolicy>,
    backup: Backup,
    restore: Restore,
    frame: Vec<u8>,
    backup_acting: bool,
    last_rejection: Option<FrameError>,
}

impl Failover {
    /// `primary` is the auctioneer at the start of the mission; `restore` rebuilds a policy of
    /// its kind from a weight file.
    pub fn new(primary: Box<dyn ReplicaPolicy>, restore: Restore) -> Self {
        Failover {
            acting: primary,
            backup: Backup::default(),
            restore,
            frame: Vec::new(),
            backup_acting: false,
            last_rejection: None,
        }
    }
    /// The backup's store.
    pub fn backup(&self) -> &Backup {
        &self.backup
    }
    /// Whether the backup has taken over and decides.
    pub fn backup_acting(&self) -> bool {
        self.backup_acting
    }
    /// Why the backup rejected the last frame it rejected.
    pub fn last_rejection(&self) -> Option<FrameError> {
        self.last_rejection
    }
}

impl Replicated for Failover {
    fn decide(&mut self, book: &Book) -> Action {
        self.acting.decide(book)
    }

    fn replicate(&mut self, transfer: Transfer) -> bool {
        let file = self.acting.weight_file();
        let Some(len) = replica::frame_len(file.len()) else {
            return false;
        };
        self.frame.resize(len, 0);
        if replica::encode(transfer.seq, &file, &mut self.frame).is_err() {
            return false;
        }
        if let Some(draw) = transfer.corrupt {
            flip_bit(&mut self.frame, draw);
        }
        match self.backup.receive(&self.frame) {
            Ok(_) => true,
            Err(e) => {
                log::debug!("backup rejected transfer {}: {e}", transfer.seq);
                self.last_rejection = Some(e);
                false
            }
        }
    }

    fn fail_over(&mut self) -> Takeover {
        self.backup_acting = true;
        let held = std::mem::take(&mut self.backup);
        let takeover = match held.copy {
            Some((seq, file)) => match (self.restore)(&file) {
                Ok(policy) => {
                    self.acting = policy;
                    Takeover::Copy(seq)
                }
                Err(e) => {
                    log::warn!("the backup's copy {seq} checked but does not load: {e:#}");
                    self.acting = Box::new(Market::default());
                    Takeover::Market
                }
            },
            None => {
                self.acting = Box::new(Market::default());
                Takeover::Market
            }
        };
        // The new backup holds nothing until the next transfer.
        self.backup = Backup::default();
        takeover
    }
}

/// A static action's weight file: its seven levels.
impl WeightFile for Market {
    fn weight_file(&self) -> Arc<[u8]> {
        Arc::from(&self.action.levels()[..])
    }
}

/// Rebuild a static action from its weight file ([`WeightFile`] for [`Market`]).
pub fn restore_market(bytes: &[u8]) -> Result<Box<dyn ReplicaPolicy>> {
    let levels: [u8; DIMS] = bytes.try_into().with_context(|| {
        format!(
            "a static action has {DIMS} levels, got {} bytes",
            bytes.len()
        )
    })?;
    let action = Action::new(levels)?;
    Ok(Box::new(Market { action }))
}

#[cfg(test)]
mod tests {
    use std::sync::Mutex;

    use burn::tensor::Device;
    use robocluster_shared::action::SUB_ACTIONS;
    use robocluster_shared::faults::{FailureTime, Faults};
    use robocluster_shared::mission::{run_mission_with_faults, Outcome};
    use robocluster_shared::observation::STATE_LEN;
    use robocluster_shared::settings::{Settings, TaskSet};

    use super::*;
    use crate::policies::BdqPolicy;
    use crate::rl::net::BranchingNetConfig;

    fn small_bdq(seed: u64) -> BdqPolicy {
        let c = BranchingNetConfig::new(STATE_LEN, SUB_ACTIONS.to_vec())
            .with_trunk(vec![32])
            .with_value_hidden(16)
            .with_branch_hidden(16);
        BdqPolicy::new(c.init(seed, &Device::flex()).unwrap()).unwrap()
    }

    /// An auctioneer that keeps learning: it switches to its next network after every
    /// decision (as a continually trained auctioneer would change its parameters), so that
    /// the backup's copy is older than the network in use when the auctioneer fails. It logs
    /// which version each weight file it hands out is.
    struct Drifting {
        versions: Vec<BdqPolicy>,
        now: usize,
        sent: Arc<Mutex<Vec<usize>>>,
    }

    impl Policy for Drifting {
        fn decide(&mut self, book: &Book) -> Action {
            let a = self.versions[self.now].decide(book);
            self.now = (self.now + 1) % self.versions.len();
            a
        }
    }

    impl WeightFile for Drifting {
        fn weight_file(&self) -> Arc<[u8]> {
            self.sent.lock().unwrap().push(self.now);
            self.versions[self.now].weight_file()
        }
    }

    /// Every decision with the book it was made on and who made it; every transfer's result.
    struct Recorder {
        inner: Failover,
        decisions: Vec<(Book, Action, bool)>,
        accepted: Vec<(u32, bool)>,
    }

    impl Replicated for Recorder {
        fn decide(&mut self, book: &Book) -> Action {
            let a = self.inner.decide(book);
            self.decisions
                .push((book.clone(), a, self.inner.backup_acting()));
            a
        }
        fn replicate(&mut self, t: Transfer) -> bool {
            let ok = self.inner.replicate(t);
            self.accepted.push((t.seq, ok));
            ok
        }
        fn fail_over(&mut self) -> Takeover {
            self.inner.fail_over()
        }
    }

    fn drifting(n: usize) -> (Drifting, Vec<BdqPolicy>, Arc<Mutex<Vec<usize>>>) {
        let versions: Vec<BdqPolicy> = (0..n as u64).map(small_bdq).collect();
        let sent = Arc::new(Mutex::new(Vec::new()));
        let d = Drifting {
            versions: versions.clone(),
            now: 0,
            sent: Arc::clone(&sent),
        };
        (d, versions, sent)
    }

    fn record(primary: Drifting) -> Recorder {
        Recorder {
            inner: Failover::new(Box::new(primary), Arc::new(BdqPolicy::restore)),
            decisions: Vec::new(),
            accepted: Vec::new(),
        }
    }

    /// The failover test of issue 9: the auctioneer's USV fails at iteration 21; the mission
    /// runs to its end with the backup deciding, and every backup decision equals the one the
    /// *original* network of the copy's version (not a reload of it) makes on the same book;
    /// the network the auctioneer was using when it failed would have decided otherwise.
    #[test]
    fn backup_decides_as_the_old_auctioneer_with_that_copy() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let (primary, versions, sent) = drifting(5);
        let mut rec = record(primary);
        let faults = Faults {
            auctioneer: Some(FailureTime::At(21)),
            replicate_every: 3,
            ..Faults::NONE
        };
        let m = run_mission_with_faults(&s, 11, &faults, &mut rec).unwrap();
        assert!(m.outcome.is_some());
        assert_eq!(m.auctioneer_failed_at, Some(21));
        let Some(Takeover::Copy(seq)) = m.takeover else {
            panic!("no takeover from a copy: {:?}", m.takeover)
        };
        // Auctions 0, 3, 6, 9 precede the failure (iteration 21 ends auction 10's round).
        assert_eq!(seq, 4);
        let version = sent.lock().unwrap()[seq as usize - 1];
        let before = rec.decisions.iter().filter(|d| !d.2).count();
        // The network in use when the auctioneer failed: the one after its last decision.
        let current = before % versions.len();
        assert_ne!(version, current);
        let backup: Vec<&(Book, Action, bool)> = rec.decisions.iter().filter(|d| d.2).collect();
        assert_eq!(backup.len() as u32, m.faults.backup_auctions);
        assert!(backup.len() > 5, "{} backup decisions", backup.len());
        let mut differs = 0;
        for (book, action, _) in &backup {
            assert_eq!(*action, versions[version].clone().decide(book));
            if *action != versions[current].clone().decide(book) {
                differs += 1;
            }
        }
        assert!(
            differs > 0,
            "the copy's version decides like the current one"
        );
        // Before the failure the auctioneer's drifting networks decided, in turn.
        for (k, (book, action, _)) in rec.decisions.iter().take(before).enumerate() {
            assert_eq!(*action, versions[k % versions.len()].clone().decide(book));
        }
    }

    /// A static action completes its mission with the backup deciding after the failure.
    #[test]
    fn a_mission_completes_with_the_backup_deciding() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        // The best static action of set 1 on the defaults of issue 14 (absolute thresholds;
        // docs/results.md, "State dependence").
        let action = Action::new([2, 0, 1, 2, 2, 1, 2]).unwrap();
        let mut f = Failover::new(Box::new(Market { action }), Arc::new(restore_market));
        let faults = Faults {
            auctioneer: Some(FailureTime::At(30)),
            ..Faults::NONE
        };
        let m = run_mission_with_faults(&s, 1, &faults, &mut f).unwrap();
        assert_eq!(m.outcome, Some(Outcome::Success), "{m:?}");
        assert!(matches!(m.takeover, Some(Takeover::Copy(_))));
        assert!(m.faults.backup_auctions > 10 && f.backup_acting());
    }

    /// A corrupted transfer is rejected by its CRC and the backup keeps its previous copy,
    /// which is the one it takes over with.
    #[test]
    fn a_corrupted_transfer_keeps_the_previous_copy() {
        let (primary, versions, sent) = drifting(3);
        let mut f = Failover::new(Box::new(primary), Arc::new(BdqPolicy::restore));
        assert!(f.replicate(Transfer {
            seq: 1,
            corrupt: None
        }));
        // The policy moves on (one decision), then a corrupted copy of its new version.
        let book = {
            let s = Settings::paper(TaskSet::Set1).validate().unwrap();
            let mut m = robocluster_shared::mission::Mission::new(
                &s,
                2,
                robocluster_shared::mission::Mode::Distributed,
            );
            m.open_auction().clone()
        };
        f.decide(&book);
        // A bit of the magic, of the payload, anywhere: each is caught, the copy stays.
        for (draw, why) in [
            (0u64, Some(FrameError::BadMagic)),
            (12 * 8 + 77, Some(FrameError::CrcMismatch)),
            (u64::MAX, None),
        ] {
            assert!(!f.replicate(Transfer {
                seq: 2,
                corrupt: Some(draw)
            }));
            assert!(f.last_rejection().is_some());
            if why.is_some() {
                assert_eq!(f.last_rejection(), why);
            }
            assert_eq!(f.backup().seq(), Some(1));
        }
        let v1 = sent.lock().unwrap()[0];
        assert_eq!(
            f.backup().copy().unwrap(),
            &versions[v1].weight_file()[..],
            "the backup holds the first copy"
        );
        assert_eq!(f.fail_over(), Takeover::Copy(1));
        assert_eq!(f.decide(&book), versions[v1].clone().decide(&book));
        // The new backup starts empty.
        assert_eq!(f.backup().seq(), None);
    }

    /// In a mission with corrupted transfers the backup takes over with the last transfer that
    /// checked before the failure.
    #[test]
    fn takeover_uses_the_last_good_transfer() {
        let s = Settings::paper(TaskSet::Set1).validate().unwrap();
        let (primary, _, _) = drifting(2);
        let mut rec = record(primary);
        let faults = Faults {
            auctioneer: Some(FailureTime::At(40)),
            replicate_every: 2,
            transfer_corruption: 0.5,
            ..Faults::NONE
        };
        let m = run_mission_with_faults(&s, 4, &faults, &mut rec).unwrap();
        let before = rec.decisions.iter().filter(|d| !d.2).count() as u32;
        let pre: Vec<(u32, bool)> = rec
            .accepted
            .iter()
            .copied()
            .filter(|(seq, _)| *seq <= before.div_ceil(2))
            .collect();
        assert!(
            pre.iter().any(|p| !p.1) && pre.iter().any(|p| p.1),
            "{pre:?}"
        );
        let last_good = pre.iter().rev().find(|p| p.1).unwrap().0;
        assert_eq!(m.takeover, Some(Takeover::Copy(last_good)));
        assert!(m.faults.transfers_rejected > 0);
    }

    #[test]
    fn a_backup_without_a_good_copy_runs_market() {
        let mut f = Failover::new(Box::new(Market::default()), Arc::new(restore_market));
        assert!(!f.replicate(Transfer {
            seq: 1,
            corrupt: Some(3)
        }));
        assert_eq!(f.fail_over(), Takeover::Market);
        assert!(restore_market(&[1, 2]).is_err());
        assert!(restore_market(&[0, 0, 9, 0, 0, 0, 0]).is_err());
    }

    #[test]
    fn weight_files_round_trip() {
        let p = small_bdq(3);
        let back = BdqPolicy::from_weight_file(&p.weight_file()).unwrap();
        assert_eq!(back.weight_file(), p.weight_file());
        let mut bad = p.weight_file().to_vec();
        bad[0] ^= 1;
        assert!(BdqPolicy::from_weight_file(&bad).is_err());
        let a = Action::new([3, 1, 2, 3, 4, 5, 1]).unwrap();
        let m = restore_market(&Market { action: a }.weight_file()).unwrap();
        assert_eq!(m.weight_file()[..], a.levels()[..]);
    }
}
