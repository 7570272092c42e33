//! The methods that decide a mission's auctions (section VI of the paper, and the project's
//! own): one enum, with each method's name, its label in the report, and how its policy is
//! built from a model. The CLI's `evaluate`, `reproduce` and the tests all go through it.

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use robocluster_shared::action::Action;
use robocluster_shared::mission::{Market, Policy};
use robocluster_shared::settings::Settings;
use serde::{Deserialize, Serialize};

use crate::eval::Runner;
use crate::failover::{restore_market, Failover, ReplicaPolicy, Restore};
use crate::policies::{BdqPolicy, FirmwarePolicy, MaPolicy};
use crate::train::LearnerKind;

/// A method deciding the auctions. The order of the variants is the report's.
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// No distribution: each USV runs its own tasks alone.
    Local,
    /// Local with ten times the battery (the paper's comparison of speeds). On the command
    /// line: `--method local --battery 3250`.
    #[serde(rename = "local-10x")]
    #[value(skip)]
    Local10x,
    /// The static double auction: keep every task, no battery threshold.
    Market,
    /// One fixed action at every auction (`--action L0,...,L6`).
    Static,
    /// A trained branching dueling Q-network (`--model DIR` from `train`).
    Bdq,
    /// A trained MA-T (`--model DIR` from `train --method ma-t`).
    MaT,
    /// A trained MA-S (`--model DIR` from `train --method ma-s`).
    MaS,
    /// The int8 firmware auctioneer (host build) from an exported file (`--model FILE`).
    Firmware,
}

/// How many times the settings' battery [`Method::Local10x`] has (section VI).
pub const LOCAL_10X_BATTERY_FACTOR: f64 = 10.0;

/// Makes one policy per worker thread.
pub type MakePolicy = Box<dyn Fn() -> Box<dyn Policy + Send> + Sync>;

/// Makes a fresh auctioneer with its backup for every mission.
pub type MakeFailover = Box<dyn Fn() -> Failover + Sync>;

/// What a method's policy is built from.
#[derive(Clone, Copy, Debug, Default)]
pub struct Source<'a> {
    /// The trained model: a training directory (learned methods) or a weight file
    /// (firmware).
    pub model: Option<&'a Path>,
    /// The fixed action of [`Method::Static`].
    pub action: Option<Action>,
}

/// A built method: what decides the missions.
pub enum Decider {
    /// No auction ([`Method::Local`], [`Method::Local10x`]).
    Local,
    /// A policy at every auction.
    Policy {
        /// One policy per worker thread.
        make: MakePolicy,
        /// The auctioneer with a backup holding its weight file (methods that have one).
        replicated: Option<MakeFailover>,
    },
}

impl Decider {
    /// The runner of the missions; `auctioneer_fails` asks for the replicated auctioneer
    /// (an error if the method has no weight file a backup can restore).
    pub fn runner(&self, auctioneer_fails: bool) -> Result<Runner<'_>> {
        Ok(match self {
            Decider::Local => Runner::Local,
            Decider::Policy {
                replicated: Some(r),
                ..
            } if auctioneer_fails => Runner::Replicated(r.as_ref()),
            Decider::Policy { .. } if auctioneer_fails => anyhow::bail!(
                "--faults auctioneer needs a weight file the backup can restore: available for market, static, bdq and firmware, not ma-s / ma-t"
            ),
            Decider::Policy { make, .. } => Runner::Policy(make.as_ref()),
        })
    }
}

/// One policy per worker thread, each a clone of `p`.
fn cloned<P: Policy + Clone + Send + Sync + 'static>(p: P) -> MakePolicy {
    Box::new(move || Box::new(p.clone()) as Box<dyn Policy + Send>)
}

/// `p` and a backup that rebuilds it with `restore`, fresh for every mission.
fn replicated<P: ReplicaPolicy + Clone + Sync + 'static>(p: P, restore: Restore) -> MakeFailover {
    Box::new(move || Failover::new(Box::new(p.clone()), restore.clone()))
}

/// A policy that has a weight file: its makers with and without a backup.
fn with_backup<P: ReplicaPolicy + Clone + Sync + 'static>(p: P, restore: Restore) -> Decider {
    Decider::Policy {
        make: cloned(p.clone()),
        replicated: Some(replicated(p, restore)),
    }
}

impl Method {
    /// Every method, in the report's order.
    pub const ALL: [Method; 8] = [
        Method::Local,
        Method::Local10x,
        Method::Market,
        Method::Static,
        Method::Bdq,
        Method::MaT,
        Method::MaS,
        Method::Firmware,
    ];

    /// Its name in files and on the command line (`ma-t`, `local-10x`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Method::Local => "local",
            Method::Local10x => "local-10x",
            Method::Market => "market",
            Method::Static => "static",
            Method::Bdq => "bdq",
            Method::MaT => "ma-t",
            Method::MaS => "ma-s",
            Method::Firmware => "firmware",
        }
    }

    /// Its label in the report's tables and figures.
    pub fn label(self) -> &'static str {
        match self {
            Method::Local => "Local 325 Wh",
            Method::Local10x => "Local 3250 Wh",
            Method::Market => "Market",
            Method::Static => "Tuned static",
            Method::Bdq => "BDQ",
            Method::MaT => "MA-T",
            Method::MaS => "MA-S",
            Method::Firmware => "BDQ int8 (firmware)",
        }
    }

    /// The initial battery of each USV the method is evaluated with: the settings' (Table
    /// VI), ten times it for [`Method::Local10x`] (section VI: Local with a battery ten times
    /// larger, to compare the speeds).
    pub fn battery_wh(self, settings: &Settings) -> f64 {
        match self {
            Method::Local10x => LOCAL_10X_BATTERY_FACTOR * settings.battery_wh,
            _ => settings.battery_wh,
        }
    }

    /// The learner that trains it (learned methods).
    pub fn learner(self) -> Option<LearnerKind> {
        match self {
            Method::Bdq => Some(LearnerKind::Bdq),
            Method::MaT => Some(LearnerKind::MaT),
            Method::MaS => Some(LearnerKind::MaS),
            _ => None,
        }
    }

    /// The method a learner's model is evaluated as.
    pub fn of_learner(kind: LearnerKind) -> Method {
        match kind {
            LearnerKind::Bdq => Method::Bdq,
            LearnerKind::MaT => Method::MaT,
            LearnerKind::MaS => Method::MaS,
        }
    }

    /// Builds what decides the missions, from `source`; a method whose model or action is
    /// missing is a clear error naming the option.
    pub fn build(self, source: Source<'_>) -> Result<Decider> {
        let model = || {
            source.model.with_context(|| match self {
                Method::Firmware => "--method firmware needs --model FILE (a weight file from `robocluster export-weights`)".to_string(),
                m => format!("--method {} needs --model DIR (the output of `robocluster train --method {}`)", m.name(), m.name()),
            })
        };
        let market: Restore = Arc::new(restore_market);
        Ok(match self {
            Method::Local | Method::Local10x => Decider::Local,
            Method::Market => with_backup(Market::default(), market),
            Method::Static => {
                let action = source
                    .action
                    .context("--method static needs --action L0,L1,L2,L3,L4,L5,L6")?;
                with_backup(Market { action }, market)
            }
            Method::Bdq => with_backup(BdqPolicy::load(model()?)?, Arc::new(BdqPolicy::restore)),
            Method::MaT | Method::MaS => Decider::Policy {
                make: cloned(MaPolicy::load_as(
                    model()?,
                    &[self.learner().unwrap_or(LearnerKind::MaT)],
                )?),
                replicated: None,
            },
            Method::Firmware => with_backup(
                FirmwarePolicy::load(model()?)?,
                Arc::new(FirmwarePolicy::restore),
            ),
        })
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_through_serde_and_clap() {
        use clap::ValueEnum;
        for m in Method::ALL {
            let json = serde_json::to_string(&m).unwrap();
            assert_eq!(json, format!("\"{}\"", m.name()));
            assert_eq!(serde_json::from_str::<Method>(&json).unwrap(), m);
            match m.to_possible_value() {
                Some(v) => assert_eq!(v.get_name(), m.name()),
                None => assert_eq!(m, Method::Local10x),
            }
        }
        // Every method is on the command line but Local10x (`--method local --battery`).
        let on_cli: Vec<String> = Method::value_variants()
            .iter()
            .filter_map(|m| m.to_possible_value())
            .map(|v| v.get_name().to_owned())
            .collect();
        let expected: Vec<String> = Method::ALL
            .iter()
            .filter(|m| **m != Method::Local10x)
            .map(|m| m.name().to_owned())
            .collect();
        assert_eq!(on_cli, expected);
    }

    #[test]
    fn learned_methods_name_their_missing_model() {
        for m in [Method::Bdq, Method::MaS, Method::MaT, Method::Firmware] {
            let e = m.build(Source::default()).err().unwrap().to_string();
            assert!(e.contains("--model"), "{m}: {e}");
        }
        let e = Method::Static.build(Source::default()).err().unwrap();
        assert!(e.to_string().contains("--action"), "{e}");
        for m in [Method::Local, Method::Market] {
            assert!(m.build(Source::default()).is_ok());
        }
    }
}
