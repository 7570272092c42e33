//! The learned auctioneer: one auction's [`Book`] in, the [`Action`] and the [`Allocation`]
//! out.
//!
//! At each auction the auctioneer
//!
//! 1. checks the book with [`Book::validate`] (a book comes from the radio: it may be
//!    anything);
//! 2. builds the state vector with [`robocluster_shared::observation::encode`], the very
//!    function the host trainer learned on;
//! 3. decides the seven sub-actions with the int8 [`Model`] (argmax per branch);
//! 4. runs the double auction, [`robocluster_shared::auction::run_auction`], the same
//!    matching code as the host's simulator, under that action.
//!
//! It never panics, whatever the book or the model: every failure is an [`AuctionError`], a
//! small `Copy` value. What to do then (keep the previous action, fall back to the static
//! market) is the caller's choice.
//!
//! The [`Model`] (half a megabyte) is not part of the auctioneer: it lives in a `static` or a
//! `Box`, and the auctioneer borrows it. The auctioneer itself holds the activation
//! [`Scratch`] and the state vector, about 1.6 KiB, so it can live on the stack.
//!
//! ```no_run
//! use robocluster_firmware::{Auctioneer, Model};
//! # fn weights() -> &'static [u8] { &[] }
//! # fn book() -> robocluster_shared::auction::Book { unimplemented!() }
//! let mut model = Box::new(Model::new()); // firmware: a `static`
//! model.load_into(weights())?;
//! let mut auctioneer = Auctioneer::new(&model)?;
//! let outcome = auctioneer.run(&book())?;
//! // outcome.action: the thresholds and counts; outcome.allocation: who works on what.
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use core::fmt;

use robocluster_shared::action::{Action, ActionOutOfRange};
use robocluster_shared::auction::{run_auction, Allocation, Book, BookError};
use robocluster_shared::observation::{encode, STATE_LEN};

use crate::model::{Decision, ForwardError, Model, Scratch};

/// Why the auctioneer could not decide an auction.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AuctionError {
    /// The book is malformed ([`Book::validate`]).
    Book(BookError),
    /// The model has no network loaded.
    NotLoaded,
    /// The loaded network does not take the auction's state vector
    /// ([`STATE_LEN`] inputs) or its branches are not the action grid
    /// ([`robocluster_shared::action::SUB_ACTIONS`]).
    WrongTopology,
    /// The forward pass failed.
    Forward(ForwardError),
    /// The decision is not a point of the action grid (cannot happen once the topology is
    /// checked; reported instead of panicking).
    Action(ActionOutOfRange),
    /// The state vector could not be built (cannot happen: the buffer has [`STATE_LEN`]
    /// values).
    Observation,
}

impl fmt::Display for AuctionError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            AuctionError::Book(e) => write!(f, "malformed book: {e}"),
            AuctionError::NotLoaded => f.write_str("no network loaded"),
            AuctionError::WrongTopology => write!(
                f,
                "the network does not take the {STATE_LEN}-feature auction state or its \
                 branches are not the action grid"
            ),
            AuctionError::Forward(e) => write!(f, "forward pass: {e}"),
            AuctionError::Action(e) => write!(f, "decision outside the action grid: {e}"),
            AuctionError::Observation => f.write_str("state vector could not be built"),
        }
    }
}

impl core::error::Error for AuctionError {
    fn source(&self) -> Option<&(dyn core::error::Error + 'static)> {
        match self {
            AuctionError::Book(e) => Some(e),
            AuctionError::Forward(e) => Some(e),
            AuctionError::Action(e) => Some(e),
            AuctionError::NotLoaded | AuctionError::WrongTopology | AuctionError::Observation => {
                None
            }
        }
    }
}

impl From<BookError> for AuctionError {
    fn from(e: BookError) -> Self {
        AuctionError::Book(e)
    }
}

impl From<ForwardError> for AuctionError {
    fn from(e: ForwardError) -> Self {
        match e {
            ForwardError::NotLoaded => AuctionError::NotLoaded,
            e => AuctionError::Forward(e),
        }
    }
}

impl From<ActionOutOfRange> for AuctionError {
    fn from(e: ActionOutOfRange) -> Self {
        AuctionError::Action(e)
    }
}

/// What one auction decided.
#[derive(Clone, Debug, PartialEq)]
pub struct AuctionOutcome {
    /// The action: battery thresholds of the two listings, tasks kept per type.
    pub action: Action,
    /// The matching under that action: one outcome per task of the book, in book order.
    pub allocation: Allocation,
    /// The network's decision: argmax and integer Q-values of every branch.
    pub decision: Decision,
}

/// The learned auctioneer over a borrowed int8 [`Model`] (module docs).
#[derive(Debug)]
pub struct Auctioneer<'m> {
    model: &'m Model,
    scratch: Scratch,
    state: [f32; STATE_LEN],
}

impl<'m> Auctioneer<'m> {
    /// An auctioneer deciding with `model`, which must hold a network of [`STATE_LEN`]
    /// inputs whose branches are the action grid.
    pub fn new(model: &'m Model) -> Result<Self, AuctionError> {
        if !model.is_loaded() {
            return Err(AuctionError::NotLoaded);
        }
        let t = model.topology();
        if t.inputs() != STATE_LEN || !t.fits_action_grid() {
            return Err(AuctionError::WrongTopology);
        }
        Ok(Auctioneer {
            model,
            scratch: Scratch::new(),
            state: [0.0; STATE_LEN],
        })
    }

    /// The model it decides with.
    pub fn model(&self) -> &'m Model {
        self.model
    }

    /// The state vector of the last book given to [`decide`](Auctioneer::decide) or
    /// [`run`](Auctioneer::run) (zeros before the first; unspecified after a book that
    /// failed validation).
    pub fn state(&self) -> &[f32; STATE_LEN] {
        &self.state
    }

    /// Validates `book`, encodes it and runs the network: the action and the network's
    /// decision, without running the auction.
    pub fn decide(&mut self, book: &Book) -> Result<(Action, Decision), AuctionError> {
        book.validate()?;
        encode(book, &mut self.state).map_err(|_| AuctionError::Observation)?;
        let decision = self.model.forward(&self.state, &mut self.scratch)?;
        let action = decision.action()?;
        Ok((action, decision))
    }

    /// [`decide`](Auctioneer::decide), then the double auction on `book` under the action.
    pub fn run(&mut self, book: &Book) -> Result<AuctionOutcome, AuctionError> {
        let (action, decision) = self.decide(book)?;
        let allocation = run_auction(book, &action);
        Ok(AuctionOutcome {
            action,
            allocation,
            decision,
        })
    }
}
