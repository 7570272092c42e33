//! Demonstrations for a training run (issue 15): which policy demonstrates, and its missions
//! recorded as transitions for the learner ([`crate::rl::bdq::DemoConfig`] says how they are
//! learned from).
//!
//! An auctioneer deployed on a fleet has the missions of the rule it replaces from its first
//! deployment; here the demonstrator plays [`Demonstrator::missions`] missions of the
//! training-side seeds `derive_seed(derive_seed(seed, DEMO_SEED_LABEL), i)` on the learner's
//! own environment (same state encoding, same team reward), and every auction becomes one
//! transition `(s, a_E, r, s', done)`.
//!
//! The demonstrator is Market's action, one fixed action, or the best fixed action that
//! `tune-static`'s search finds on the run's training side
//! ([`DemoPolicy::TunedStatic`], searched with [`TUNED_BUDGET`] on seeds derived from the
//! run's seed and [`DEMO_SEARCH_LABEL`], never the evaluation seeds). [`resolve`] replaces
//! `tuned-static` by the action found before the plan is written, so `train.json` names the
//! action the demonstrations came from and a resumed run never searches again.

use anyhow::{Context, Result};
use robocluster_shared::action::{Action, DIMS, SUB_ACTIONS};
use robocluster_shared::rng::derive_seed;
use serde::{Deserialize, Serialize};

use crate::mission_env::MissionEnv;
use crate::rl::env::Env;
use crate::rl::replay::{ReplayMemory, Transition};
use crate::static_search::{self, Budget, Cut, SearchResult};
use robocluster_shared::settings::ValidSettings;
use std::sync::{Arc, Mutex, OnceLock, PoisonError};

/// Label of the demonstration missions' seeds under the run's seed.
pub const DEMO_SEED_LABEL: u64 = 0xDE30_5EED;

/// Label of the tuned demonstrator's search seed under the run's seed.
pub const DEMO_SEARCH_LABEL: u64 = 0xDE30_7E5E;

/// Most demonstration missions accepted.
pub const MAX_DEMO_MISSIONS: usize = 100_000;

/// The search behind [`DemoPolicy::TunedStatic`]: 1000 missions per trial, at most 3
/// coordinate-descent passes from Market's action, no restart. `tune-static`'s default trial
/// is 200 missions, at which many candidates fail none and the search cannot tell a rule
/// failing 0.1 % from one failing 2 %: on set 3 (MA-T's mask, training seeds 1-5) the
/// demonstrators found at 200 missions fail 0.4 / 0.1 / 2.1 / 0.3 / 0.1 % of the evaluation
/// missions, those at 1000 fail 0.0-0.2 % (docs/results.md, "The demonstrator search").
pub const TUNED_BUDGET: Budget = Budget {
    missions: 1000,
    passes: 3,
    restarts: 0,
    max_trials: usize::MAX,
};

/// Who demonstrates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DemoPolicy {
    /// Market's action (every task kept, every battery admitted).
    Market,
    /// One fixed action, by its levels (as `evaluate --action`).
    Static([u8; DIMS]),
    /// The best fixed action of `tune-static`'s search on the run's training side (see the
    /// module documentation); [`resolve`] turns it into [`DemoPolicy::Static`].
    TunedStatic,
}

/// The demonstrations of a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Demonstrator {
    /// Who demonstrates.
    pub policy: DemoPolicy,
    /// Missions it plays.
    pub missions: usize,
}

impl Demonstrator {
    /// Checks the demonstrations a plan may hold: missions in `1..=MAX_DEMO_MISSIONS`, a
    /// fixed action a real action; the error names the learner file's key.
    pub fn check(&self) -> Result<()> {
        anyhow::ensure!(
            (1..=MAX_DEMO_MISSIONS).contains(&self.missions),
            "`demonstrator.missions` must be in 1..={MAX_DEMO_MISSIONS} (got {})",
            self.missions
        );
        if let DemoPolicy::Static(levels) = self.policy {
            Action::new(levels)
                .with_context(|| format!("`demonstrator.policy`: {levels:?} is not an action"))?;
        }
        Ok(())
    }
}

/// `demo` with [`DemoPolicy::TunedStatic`] replaced by the action the search finds on the
/// training side of `seed` (the search's missions and the action are logged); anything else
/// as it is.
///
/// `allowed` is the learner's action mask (its argument: an action's levels), `None` for a
/// learner that may take any action. A learner can only learn from demonstrations it could
/// have made, so when the search's best action is outside the mask, the search goes on
/// inside it: from the allowed action nearest to that best one
/// ([`static_search::nearest_allowed`]), coordinate descent over the allowed actions with the
/// same budget and seeds ([`static_search::search_within`]). `budget` is the search's:
/// [`TUNED_BUDGET`] for `train`, others for its ablation (`examples/demo_search.rs`).
pub fn resolve(
    demo: Demonstrator,
    settings: &robocluster_shared::settings::ValidSettings,
    seed: u64,
    allowed: Option<static_search::Allowed<'_>>,
    budget: &Budget,
) -> Result<Demonstrator> {
    if demo.policy != DemoPolicy::TunedStatic {
        return Ok(demo);
    }
    let search_seed = derive_seed(seed, DEMO_SEARCH_LABEL);
    let r = search_once(settings, search_seed, budget).context("the demonstrator's static search")?;
    log::info!(
        "demonstrator: tuned static action {:?} ({} trials of {} missions; {:.1} % failed)",
        r.best.levels,
        r.trials.len(),
        budget.missions,
        100.0 * r.best.failure_rate
    );
    let mut levels = r.best.levels;
    if let Some(allowed) = allowed.filter(|a| !a(&levels)) {
        let start = static_search::nearest_allowed(&SUB_ACTIONS, &levels, allowed)
            .and_then(|p| <[u8; DIMS]>::try_from(p).ok())
            .context("the learner's mask allows no action")?;
        let start = Action::new(start).context("internal: the nearest allowed action")?;
        let inside =
            static_search::search_within_cut(settings, search_seed, budget, start, allowed, Cut::Early, |_| {})
                .context("the demonstrator's static search inside the learner's mask")?;
        log::info!(
            "demonstrator: {levels:?} is outside the learner's mask; from the nearest allowed \
             action {:?}, the best inside it is {:?} ({} trials; {:.1} % failed)",
            start.levels(),
            inside.best.levels,
            inside.trials.len(),
            100.0 * inside.best.failure_rate
        );
        levels = inside.best.levels;
    }
    Ok(Demonstrator {
        policy: DemoPolicy::Static(levels),
        ..demo
    })
}

/// A search this process has run or is running, by everything its result depends on.
type SearchCell = (
    ValidSettings,
    u64,
    Budget,
    Arc<OnceLock<Result<SearchResult, String>>>,
);

/// The searches of this process ([`search_once`]).
static SEARCHES: Mutex<Vec<SearchCell>> = Mutex::new(Vec::new());

/// [`static_search::search_with_budget`] of `settings`, `seed` and `budget`, run once per
/// process: the search depends on nothing else, so the learners that share a set and a
/// training seed (BDQ, MA-T and MA-S in `reproduce`) share its result instead of each
/// playing its 130 000 missions again. A thread asking for a search another thread is
/// running waits for it. An error is kept too, as its message (the same inputs fail the same
/// way). Processes do not share searches (`reproduce --worker` runs one per worker).
fn search_once(settings: &ValidSettings, seed: u64, budget: &Budget) -> Result<SearchResult> {
    let cell = {
        let mut searches = SEARCHES.lock().unwrap_or_else(PoisonError::into_inner);
        let found = searches
            .iter()
            .find(|(s, k, b, _)| s == settings && *k == seed && b == budget)
            .map(|(.., cell)| Arc::clone(cell));
        found.unwrap_or_else(|| {
            let cell = Arc::new(OnceLock::new());
            searches.push((*settings, seed, *budget, Arc::clone(&cell)));
            cell
        })
    };
    cell.get_or_init(|| {
        static_search::search_within_cut(
            settings,
            seed,
            budget,
            Action::KEEP_ALL,
            |_| true,
            Cut::Early,
            |_| {},
        )
        .map_err(|e| format!("{e:#}"))
    })
    .clone()
    .map_err(anyhow::Error::msg)
}

/// The action a resolved demonstrator takes at every auction.
fn action_of(policy: DemoPolicy) -> Result<Action> {
    match policy {
        DemoPolicy::Market => Ok(Action::KEEP_ALL),
        DemoPolicy::Static(levels) => {
            Action::new(levels).with_context(|| format!("demonstrator action {levels:?}"))
        }
        DemoPolicy::TunedStatic => {
            anyhow::bail!("internal: the tuned demonstrator was not resolved before recording")
        }
    }
}

/// The demonstrator's missions on `env`, seeded from `seed` (module documentation), as a
/// memory of transitions; also how many of them succeeded.
pub fn record(
    demo: &Demonstrator,
    env: &mut MissionEnv,
    seed: u64,
) -> Result<(ReplayMemory, usize)> {
    demo.check()?;
    let levels: Vec<usize> = action_of(demo.policy)?
        .levels()
        .iter()
        .map(|&l| usize::from(l))
        .collect();
    let mut transitions = Vec::new();
    let mut succeeded = 0;
    let (mut state, mut next) = (Vec::new(), Vec::new());
    for i in 0..demo.missions {
        env.reset(
            derive_seed(derive_seed(seed, DEMO_SEED_LABEL), i as u64),
            &mut state,
        );
        loop {
            let step = env.step(&levels, &mut next);
            transitions.push((state.clone(), step.reward, next.clone(), step.done));
            std::mem::swap(&mut state, &mut next);
            if step.done {
                break;
            }
        }
        succeeded += usize::from(env.mission().is_some_and(|m| m.metrics().success()));
    }
    let mut memory = ReplayMemory::new(transitions.len().max(1), env.state_len(), DIMS);
    for (s, r, s2, done) in &transitions {
        memory.push(Transition {
            state: s,
            action: &levels,
            reward: *r,
            next_state: s2,
            done: *done,
        });
    }
    Ok((memory, succeeded))
}

#[cfg(test)]
mod tests {
    use super::*;
    use robocluster_shared::settings::Settings;

    /// The entries of this process's searches for these inputs.
    fn entries(settings: &ValidSettings, seed: u64, budget: &Budget) -> usize {
        let searches = SEARCHES.lock().unwrap_or_else(PoisonError::into_inner);
        searches
            .iter()
            .filter(|(s, k, b, cell)| s == settings && *k == seed && b == budget && cell.get().is_some())
            .count()
    }

    /// A second search of the same inputs is the first one's result, held once; other
    /// inputs are searches of their own, and equal to a search run directly.
    #[test]
    fn a_search_runs_once_per_process() {
        let settings = Settings::default().validate().unwrap();
        let budget = Budget {
            missions: 4,
            passes: 1,
            restarts: 0,
            max_trials: 3,
        };
        let seed = 0x5EA_4C40;
        let first = search_once(&settings, seed, &budget).unwrap();
        assert_eq!(entries(&settings, seed, &budget), 1);
        let again = search_once(&settings, seed, &budget).unwrap();
        assert_eq!(first, again);
        assert_eq!(entries(&settings, seed, &budget), 1);
        let direct = static_search::search_with_budget(&settings, seed, &budget, |_| {}).unwrap();
        assert_eq!(first, direct);
        let other = search_once(&settings, seed + 1, &budget).unwrap();
        assert_eq!(entries(&settings, seed + 1, &budget), 1);
        let direct = static_search::search_with_budget(&settings, seed + 1, &budget, |_| {}).unwrap();
        assert_eq!(other, direct);
    }
}
