//! The tuned static baseline: the best single fixed action over the whole action grid, found
//! by coordinate descent on *training* seeds only, so that its evaluation on the evaluation
//! seeds is honest. It answers whether learning beats the best static rule (the paper only
//! argues it does).
//!
//! Coordinate descent: start from Market's action (keep all, no threshold); for each of the
//! 7 dimensions in turn, try every level with the others fixed and keep the best; repeat
//! passes until a pass changes nothing (or `max_passes`). "Best" is the lowest failure rate
//! over the search missions, ties broken by fewer mean iterations, then by the lower level.

use anyhow::Result;
use robocluster_shared::action::{Action, DIMS, SUB_ACTIONS};
use robocluster_shared::mission::{Market, Policy};
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::Settings;
use serde::{Deserialize, Serialize};

use crate::eval::{run_missions, summarize, Runner};

/// Seeds of the search are derived from the run's seed with this tag, so they never
/// coincide with evaluation seeds (which use the run's seed directly).
pub const SEARCH_SEED_TAG: u64 = 0x005E_A7C4;

/// One evaluated point of the search.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trial {
    /// The action's levels.
    pub levels: [u8; DIMS],
    /// Failure rate over the search missions.
    pub failure_rate: f64,
    /// Mean iterations over successful search missions.
    pub mean_iterations: f64,
}

/// The search's result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SearchResult {
    /// The best action found.
    pub best: Trial,
    /// Every trial, in the order evaluated.
    pub trials: Vec<Trial>,
    /// Passes run.
    pub passes: usize,
}

fn score(settings: &Settings, action: Action, missions: usize, seed: u64) -> Result<Trial> {
    let make = move || Box::new(Market { action }) as Box<dyn Policy + Send>;
    let rows = run_missions(settings, &Runner::Policy(&make), missions, seed, None)?;
    let s = summarize(&rows);
    Ok(Trial {
        levels: action.levels(),
        failure_rate: s.failure_rate,
        mean_iterations: s.mean_iterations,
    })
}

fn better(a: &Trial, b: &Trial) -> bool {
    (a.failure_rate, a.mean_iterations) < (b.failure_rate, b.mean_iterations)
}

/// Search the best static action with `missions` missions per trial, on seeds derived from
/// `seed` and [`SEARCH_SEED_TAG`]. `on_trial` is called after each trial (progress).
pub fn search(
    settings: &Settings,
    missions: usize,
    seed: u64,
    max_passes: usize,
    mut on_trial: impl FnMut(&Trial),
) -> Result<SearchResult> {
    let search_seed = derive_seed(seed, SEARCH_SEED_TAG);
    let mut current = score(settings, Action::KEEP_ALL, missions, search_seed)?;
    let mut trials = vec![current.clone()];
    on_trial(&current);
    let mut passes = 0;
    while passes < max_passes {
        passes += 1;
        let mut changed = false;
        for d in 0..DIMS {
            let mut best = current.clone();
            for level in 0..SUB_ACTIONS[d] as u8 {
                if level == current.levels[d] {
                    continue;
                }
                let mut levels = current.levels;
                levels[d] = level;
                let action = Action::new(levels).map_err(|e| anyhow::anyhow!("{e:?}"))?;
                let t = score(settings, action, missions, search_seed)?;
                on_trial(&t);
                if better(&t, &best) {
                    best = t.clone();
                }
                trials.push(t);
            }
            if best.levels != current.levels {
                current = best;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    Ok(SearchResult {
        best: current,
        trials,
        passes,
    })
}

/// Parse an action written as seven comma-separated levels, e.g. `2,0,6,6,6,6,5`.
pub fn parse_action(text: &str) -> Result<Action> {
    let levels: Vec<usize> = text
        .split(',')
        .map(|x| x.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            anyhow::anyhow!(
                "action {text:?}: expected {DIMS} comma-separated levels like 2,0,6,6,6,6,5"
            )
        })?;
    Action::from_indices(&levels).map_err(|e| {
        anyhow::anyhow!("action {text:?}: level {} of dimension {} is out of range (levels per dimension: {SUB_ACTIONS:?})", e.level, e.dim)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use robocluster_shared::settings::TaskSet;

    #[test]
    fn parse_actions() {
        assert_eq!(parse_action("0,0,6,6,6,6,5").unwrap(), Action::KEEP_ALL);
        assert!(parse_action("9,0,6,6,6,6,5")
            .unwrap_err()
            .to_string()
            .contains("out of range"));
        assert!(parse_action("1,2")
            .unwrap_err()
            .to_string()
            .contains("out of range"));
        assert!(parse_action("a,b")
            .unwrap_err()
            .to_string()
            .contains("comma-separated"));
    }

    #[test]
    fn search_never_ends_worse_than_where_it_started() {
        let s = Settings {
            max_iterations: 200,
            ..Settings::paper(TaskSet::Set1)
        };
        let r = search(&s, 12, 3, 1, |_| {}).unwrap();
        let start = &r.trials[0];
        assert_eq!(start.levels, Action::KEEP_ALL.levels());
        assert!(!better(start, &r.best));
        // One pass tries every other level of every dimension once.
        let others: usize = SUB_ACTIONS.iter().map(|n| n - 1).sum();
        assert_eq!(r.trials.len(), 1 + others);
        assert!(r.trials.iter().all(|t| !better(t, &r.best)));
    }
}
