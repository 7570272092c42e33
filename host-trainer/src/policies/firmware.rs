//! The firmware's int8 auctioneer as a [`Policy`] of the simulator.

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use robocluster_firmware::{AuctionError, Auctioneer, Model};
use robocluster_shared::action::Action;
use robocluster_shared::auction::Book;
use robocluster_shared::mission::Policy;

/// The firmware's [`Auctioneer`] (the `no_std` crate built for the host) deciding every
/// auction from an int8 weight file. Cheap to clone: the model is shared.
///
/// [`Policy::decide`] cannot fail, so a book the auctioneer rejects gets
/// [`Action::KEEP_ALL`] (the static market) and is counted in [`errors`](Self::errors).
#[derive(Clone, Debug)]
pub struct FirmwarePolicy {
    model: Arc<Model>,
    /// The weight file it was loaded from (what a backup receives).
    file: Arc<[u8]>,
    errors: u64,
    last_error: Option<AuctionError>,
}

impl FirmwarePolicy {
    /// Loads a weight file; the firmware's error is named if it rejects it.
    pub fn load(file: &Path) -> Result<Self> {
        let bytes =
            std::fs::read(file).with_context(|| format!("cannot read {}", file.display()))?;
        Self::from_bytes(&bytes).with_context(|| format!("{}", file.display()))
    }

    /// A policy over the weight file `bytes`.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let mut model = Arc::new(Model::new());
        let m = Arc::get_mut(&mut model).context("a new Arc is unique")?;
        // The errors are `Copy`: their variant names the context too.
        if let Err(e) = m.load_into(bytes) {
            return Err(e).context(format!("the firmware rejects the weight file ({e:?})"));
        }
        if let Err(e) = Auctioneer::new(m) {
            return Err(e).context(format!("the firmware cannot auction with it ({e:?})"));
        }
        Ok(FirmwarePolicy {
            model,
            file: Arc::from(bytes),
            errors: 0,
            last_error: None,
        })
    }

    /// The loaded int8 model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Books the auctioneer rejected so far (each got [`Action::KEEP_ALL`]).
    pub fn errors(&self) -> u64 {
        self.errors
    }

    /// The last rejection, if any.
    pub fn last_error(&self) -> Option<AuctionError> {
        self.last_error
    }

    /// The auctioneer's action for `book`, or its error.
    pub fn try_decide(&self, book: &Book) -> std::result::Result<Action, AuctionError> {
        Auctioneer::new(&self.model)?.decide(book).map(|(a, _)| a)
    }
}

impl crate::failover::WeightFile for FirmwarePolicy {
    fn weight_file(&self) -> Arc<[u8]> {
        Arc::clone(&self.file)
    }
}

impl FirmwarePolicy {
    /// [`from_bytes`](Self::from_bytes) as a [`crate::failover::Restore`].
    pub fn restore(bytes: &[u8]) -> Result<Box<dyn crate::failover::ReplicaPolicy>> {
        Ok(Box::new(Self::from_bytes(bytes)?))
    }
}

impl Policy for FirmwarePolicy {
    fn decide(&mut self, book: &Book) -> Action {
        match self.try_decide(book) {
            Ok(a) => a,
            Err(e) => {
                self.errors += 1;
                self.last_error = Some(e);
                Action::KEEP_ALL
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn firmware_policy_names_the_firmware_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.rcq8");
        std::fs::write(&p, b"RCQ9\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00").unwrap();
        let e = format!("{:#}", FirmwarePolicy::load(&p).unwrap_err());
        assert!(e.contains("BadMagic"), "{e}");
        let e = format!(
            "{:#}",
            FirmwarePolicy::load(&dir.path().join("none")).unwrap_err()
        );
        assert!(e.contains("cannot read"), "{e}");
    }
}
