//! The tuned static baseline: the best single fixed action over the whole action grid, found
//! by coordinate descent on *training* seeds only, so that its evaluation on the evaluation
//! seeds is honest. It answers whether learning beats the best static rule (the paper only
//! argues it does).
//!
//! Coordinate descent ([`coordinate_descent`]): start from Market's action (keep all, no
//! threshold); for each of the 7 dimensions in turn, try every level with the others fixed
//! and keep the best; repeat passes until a pass changes nothing (or `max_passes`); then, with
//! a [`Budget`], restart from random actions, within a cap on trials. "Best" is the lowest
//! failure rate over the search missions, ties broken by fewer mean iterations, then by the
//! incumbent.

use anyhow::{Context, Result};
use robocluster_shared::action::{Action, DIMS, SUB_ACTIONS};
use robocluster_shared::mission::{Market, Policy};
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::ValidSettings;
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

fn score(settings: &ValidSettings, action: Action, missions: usize, seed: u64) -> Result<Trial> {
    let make = move || Box::new(Market { action }) as Box<dyn Policy + Send>;
    let rows = run_missions(settings, &Runner::Policy(&make), missions, seed, None)?;
    let s = summarize(&rows);
    Ok(Trial {
        levels: action.levels(),
        failure_rate: s.failure_rate,
        mean_iterations: s.mean_iterations,
    })
}

/// How much a search may spend.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Budget {
    /// Missions per trial.
    pub missions: usize,
    /// Coordinate-descent passes at most, per start.
    pub passes: usize,
    /// Random restarts after the first start (0: the first start only).
    pub restarts: usize,
    /// Trials at most over the whole search (`usize::MAX`: no limit).
    pub max_trials: usize,
}

impl Budget {
    /// The budget in missions: trials at most times missions per trial (`None` when the trial
    /// count is unlimited).
    pub fn missions_at_most(&self) -> Option<usize> {
        (self.max_trials != usize::MAX).then(|| self.max_trials * self.missions)
    }
}

/// What a coordinate descent found over a grid of discrete dimensions.
#[derive(Clone, Debug, PartialEq)]
pub struct Descent {
    /// The best point and its score (failure rate, mean iterations).
    pub best: (Vec<u8>, (f64, f64)),
    /// Every distinct point scored, in order.
    pub scored: Vec<(Vec<u8>, (f64, f64))>,
    /// Passes run over all starts.
    pub passes: usize,
}

/// Coordinate descent with restarts over a grid with `sizes[d]` levels in dimension `d`:
/// from `start`, then from `budget.restarts` random points (drawn from `restart_seed`), try
/// every level of each dimension in turn with the others fixed and keep the best; a start
/// ends after a pass that changes nothing or `budget.passes` passes. A point is scored once
/// (cached), and the search stops at `budget.max_trials` scored points. Lower scores are
/// better, ties keep the incumbent.
pub fn coordinate_descent(
    sizes: &[usize],
    start: &[u8],
    budget: &Budget,
    restart_seed: u64,
    score: impl FnMut(&[u8]) -> Result<(f64, f64)>,
) -> Result<Descent> {
    coordinate_descent_within(sizes, start, budget, restart_seed, |_| true, score)
}

/// Random draws a restart may spend looking for an allowed point before the search gives up
/// on that restart.
pub const RESTART_DRAWS: usize = 100_000;

/// [`coordinate_descent`] over the points `allowed` admits (a learner's action mask): a move
/// to a point it refuses is not tried (nor scored, nor counted in the budget), a restart
/// draws random points until one is allowed (at most [`RESTART_DRAWS`], then that restart is
/// skipped), and `start` must be allowed.
pub fn coordinate_descent_within(
    sizes: &[usize],
    start: &[u8],
    budget: &Budget,
    restart_seed: u64,
    allowed: impl Fn(&[u8]) -> bool,
    mut score: impl FnMut(&[u8]) -> Result<(f64, f64)>,
) -> Result<Descent> {
    anyhow::ensure!(
        allowed(start),
        "the search's start {start:?} is outside the points it may use"
    );
    let mut cache: std::collections::HashMap<Vec<u8>, (f64, f64)> = Default::default();
    let mut scored = Vec::new();
    let mut eval =
        |p: &[u8], scored: &mut Vec<(Vec<u8>, (f64, f64))>| -> Result<Option<(f64, f64)>> {
            if let Some(&v) = cache.get(p) {
                return Ok(Some(v));
            }
            if scored.len() >= budget.max_trials {
                return Ok(None);
            }
            let v = score(p)?;
            cache.insert(p.to_vec(), v);
            scored.push((p.to_vec(), v));
            Ok(Some(v))
        };
    let mut rng = robocluster_shared::rng::Rng::new(restart_seed);
    let mut best: Option<(Vec<u8>, (f64, f64))> = None;
    let mut passes = 0;
    for r in 0..=budget.restarts {
        // The first start is `start`, each restart a random allowed point.
        let point = (r == 0).then(|| start.to_vec());
        let Some(mut point) = point.or_else(|| draw_allowed(&mut rng, sizes, &allowed)) else {
            log::warn!("restart {r}: no allowed point in {RESTART_DRAWS} random draws");
            continue;
        };
        let Some(mut current) = eval(&point, &mut scored)? else {
            break;
        };
        'passes: for _ in 0..budget.passes {
            passes += 1;
            let mut changed = false;
            for (d, &n) in sizes.iter().enumerate() {
                let mut best_here = (point.clone(), current);
                for level in 0..n as u8 {
                    let mut p = point.clone();
                    p[d] = level;
                    if !allowed(&p) {
                        continue;
                    }
                    let Some(v) = eval(&p, &mut scored)? else {
                        break 'passes;
                    };
                    if v < best_here.1 {
                        best_here = (p, v);
                    }
                }
                if best_here.0 != point {
                    (point, current) = best_here;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
        if best.as_ref().is_none_or(|b| current < b.1) {
            best = Some((point, current));
        }
    }
    let best = best.context("the search budget allows no trial")?;
    Ok(Descent {
        best,
        scored,
        passes,
    })
}

/// A random point of the grid that `allowed` admits, drawn level by level from `rng`, at
/// most [`RESTART_DRAWS`] draws (`None` then).
fn draw_allowed(
    rng: &mut robocluster_shared::rng::Rng,
    sizes: &[usize],
    allowed: &impl Fn(&[u8]) -> bool,
) -> Option<Vec<u8>> {
    (0..RESTART_DRAWS)
        .map(|_| -> Vec<u8> { sizes.iter().map(|&n| rng.below(n as u64) as u8).collect() })
        .find(|p| allowed(p))
}

/// The point of the grid (`sizes[d]` levels in dimension `d`) nearest to `point` in L1
/// distance that `allowed` admits, ties to the first in mixed-radix order (the first
/// dimension slowest); `None` if it admits none. Every point of the grid is visited once.
pub fn nearest_allowed(
    sizes: &[usize],
    point: &[u8],
    allowed: impl Fn(&[u8]) -> bool,
) -> Option<Vec<u8>> {
    if sizes.len() != point.len() || sizes.iter().any(|&n| n == 0 || n > 256) {
        return None;
    }
    let mut p = vec![0u8; sizes.len()];
    let mut best: Option<(u32, Vec<u8>)> = None;
    loop {
        let dist: u32 = p
            .iter()
            .zip(point)
            .map(|(a, b)| u32::from(a.abs_diff(*b)))
            .sum();
        if best.as_ref().is_none_or(|(d, _)| dist < *d) && allowed(&p) {
            best = Some((dist, p.clone()));
        }
        // Next point in mixed radix, the last dimension fastest.
        let mut d = sizes.len();
        loop {
            if d == 0 {
                return best.map(|(_, p)| p);
            }
            d -= 1;
            if usize::from(p[d]) + 1 < sizes[d] {
                p[d] += 1;
                break;
            }
            p[d] = 0;
        }
    }
}

/// Which actions a search may use, by their levels (a learner's action mask).
pub type Allowed<'a> = &'a dyn Fn(&[u8]) -> bool;

/// Search the best static action with `missions` missions per trial, on seeds derived from
/// `seed` and [`SEARCH_SEED_TAG`], by coordinate descent from Market's action (no restart,
/// at most `max_passes` passes). `on_trial` is called after each trial (progress).
pub fn search(
    settings: &ValidSettings,
    missions: usize,
    seed: u64,
    max_passes: usize,
    on_trial: impl FnMut(&Trial),
) -> Result<SearchResult> {
    let budget = Budget {
        missions,
        passes: max_passes,
        restarts: 0,
        max_trials: usize::MAX,
    };
    search_with_budget(settings, seed, &budget, on_trial)
}

/// [`search`] under `budget`: coordinate descent from Market's action, then from
/// `budget.restarts` random actions, at most `budget.max_trials` trials.
pub fn search_with_budget(
    settings: &ValidSettings,
    seed: u64,
    budget: &Budget,
    on_trial: impl FnMut(&Trial),
) -> Result<SearchResult> {
    search_within(settings, seed, budget, Action::KEEP_ALL, |_| true, on_trial)
}

/// [`search_with_budget`] from `start`, over the actions `allowed` admits (its argument: the
/// action's levels), as [`coordinate_descent_within`] does.
pub fn search_within(
    settings: &ValidSettings,
    seed: u64,
    budget: &Budget,
    start: Action,
    allowed: impl Fn(&[u8]) -> bool,
    mut on_trial: impl FnMut(&Trial),
) -> Result<SearchResult> {
    let search_seed = derive_seed(seed, SEARCH_SEED_TAG);
    let d = coordinate_descent_within(
        &SUB_ACTIONS,
        &start.levels(),
        budget,
        derive_seed(search_seed, 1),
        allowed,
        |p| {
            let action = Action::from_indices(&p.iter().map(|&l| l as usize).collect::<Vec<_>>())?;
            let t = score(settings, action, budget.missions, search_seed)?;
            on_trial(&t);
            Ok((t.failure_rate, t.mean_iterations))
        },
    )?;
    let trial = |(p, (f, m)): &(Vec<u8>, (f64, f64))| -> Result<Trial> {
        Ok(Trial {
            levels: p
                .as_slice()
                .try_into()
                .with_context(|| format!("internal: a point of {} levels", p.len()))?,
            failure_rate: *f,
            mean_iterations: *m,
        })
    };
    Ok(SearchResult {
        best: trial(&d.best)?,
        trials: d.scored.iter().map(trial).collect::<Result<_>>()?,
        passes: d.passes,
    })
}

/// Parse an action written as seven comma-separated levels, e.g. `2,0,6,6,6,6,5`.
pub fn parse_action(text: &str) -> Result<Action> {
    let levels: Vec<usize> = text
        .split(',')
        .map(|x| x.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .with_context(|| {
            format!("action {text:?}: expected {DIMS} comma-separated levels like 2,0,6,6,6,6,5")
        })?;
    Action::from_indices(&levels).with_context(|| {
        format!("action {text:?}: a level is out of range (levels per dimension: {SUB_ACTIONS:?})")
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use robocluster_shared::settings::{Settings, TaskSet};

    fn better(a: &Trial, b: &Trial) -> bool {
        (a.failure_rate, a.mean_iterations) < (b.failure_rate, b.mean_iterations)
    }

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

    /// Worked by hand: on a 3 x 3 grid, the points with levels summing to at most 2 nearest
    /// to (2, 2) are (0, 2), (1, 1) and (2, 0), at distance 2; the first in mixed-radix order
    /// is (0, 2). An allowed point is its own nearest; a predicate admitting nothing gives
    /// `None`, as does a point of the wrong length.
    #[test]
    fn nearest_allowed_is_the_first_of_the_closest() {
        let sum_at_most_2 = |p: &[u8]| p.iter().map(|&l| u32::from(l)).sum::<u32>() <= 2;
        assert_eq!(
            nearest_allowed(&[3, 3], &[2, 2], sum_at_most_2),
            Some(vec![0, 2])
        );
        assert_eq!(
            nearest_allowed(&[3, 3], &[1, 0], sum_at_most_2),
            Some(vec![1, 0])
        );
        assert_eq!(nearest_allowed(&[3, 3], &[2, 2], |_| false), None);
        assert_eq!(nearest_allowed(&[3, 3], &[2], |_| true), None);
    }

    /// Worked by hand: the score (x - 4)^2 + (y - 4)^2 on a 5 x 5 grid under x + y <= 4, from
    /// (0, 0) without restarts. Pass 1 moves x to 4 (score 16; (4, y) for y > 0 is refused,
    /// so y stays 0); pass 2 changes nothing: the descent ends at (4, 0), score 16, having
    /// scored only allowed points (the unconstrained descent ends at (4, 4), score 0). With
    /// `|_| true`, `coordinate_descent_within` scores exactly what `coordinate_descent` does,
    /// restarts included.
    #[test]
    fn descent_within_never_scores_a_refused_point() {
        let score = |p: &[u8]| -> Result<(f64, f64)> {
            let d = |v: u8| (f64::from(v) - 4.0).powi(2);
            Ok((d(p[0]) + d(p[1]), 0.0))
        };
        let allowed = |p: &[u8]| p[0] + p[1] <= 4;
        let mut budget = Budget {
            missions: 1,
            passes: 10,
            restarts: 0,
            max_trials: usize::MAX,
        };
        let d = coordinate_descent_within(&[5, 5], &[0, 0], &budget, 7, allowed, score).unwrap();
        assert!(d.scored.iter().all(|(p, _)| allowed(p)));
        assert_eq!(d.best, (vec![4, 0], (16.0, 0.0)));
        assert_eq!(d.passes, 2);
        let free = coordinate_descent(&[5, 5], &[0, 0], &budget, 7, score).unwrap();
        assert_eq!(free.best, (vec![4, 4], (0.0, 0.0)));
        // A start outside is refused.
        assert!(coordinate_descent_within(&[5, 5], &[4, 4], &budget, 7, allowed, score).is_err());
        // Restarts draw allowed points only.
        budget.restarts = 5;
        let d = coordinate_descent_within(&[5, 5], &[0, 0], &budget, 7, allowed, score).unwrap();
        assert!(d.scored.iter().all(|(p, _)| allowed(p)));
        // No constraint: the same trials as coordinate_descent.
        let a = coordinate_descent(&[5, 5], &[0, 0], &budget, 7, score).unwrap();
        let b = coordinate_descent_within(&[5, 5], &[0, 0], &budget, 7, |_| true, score).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn search_never_ends_worse_than_where_it_started() {
        let s = Settings {
            max_iterations: 200,
            ..Settings::paper(TaskSet::Set1)
        }
        .validate()
        .unwrap();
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
