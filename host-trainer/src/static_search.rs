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

use crate::eval::{run_policy_missions_range, summarize};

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
    /// Missions played when the trial was cut short ([`Cut::Early`]): the two figures above
    /// are then of those missions only, whose failures already outnumber the incumbent's
    /// over the whole budget. `None` (and left out of JSON) for a trial played in full.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cut_after: Option<usize>,
}

/// Whether a search may stop a trial once it has lost ([`search_within_cut`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cut {
    /// Every trial plays all its missions (`tune-static`, whose JSON lists every trial's
    /// figures).
    Never,
    /// A trial stops after any block of [`CUT_BLOCK`] missions in which its failures so far
    /// exceed the failures of the point it must beat over the whole budget: it can no
    /// longer beat it, so the search takes the same path and finds the same action.
    Early,
}

/// Missions per block of a trial that may be cut ([`Cut::Early`]): two lockstep chunks,
/// so that two threads share a block.
pub const CUT_BLOCK: usize = 2 * crate::eval::LOCKSTEP_MISSIONS;

/// A point's score, as a descent's scoring function returns it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Scored {
    /// The full score (failure rate, mean iterations).
    Exact((f64, f64)),
    /// Stopped early: worse than the bound it was given; the score of what was played.
    Worse((f64, f64)),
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

/// `action`'s trial: `missions` missions of the search seed `seed`, all of them when `beat`
/// is `None`, else by blocks of [`CUT_BLOCK`] until its failures exceed `beat`'s (a failure
/// rate over the same `missions`). A trial played in full has the same figures either way:
/// its rows are the same missions in the same order.
fn score(
    settings: &ValidSettings,
    action: Action,
    missions: usize,
    seed: u64,
    beat: Option<f64>,
) -> Result<Trial> {
    let make = move || Box::new(Market { action }) as Box<dyn Policy + Send>;
    let trial = |rows: &[crate::eval::MissionRow], cut_after| {
        let s = summarize(rows);
        Trial {
            levels: action.levels(),
            failure_rate: s.failure_rate,
            mean_iterations: s.mean_iterations,
            cut_after,
        }
    };
    // Uncut, the trial is one block; cut, it stops after the first block whose failures so
    // far outnumber the incumbent's over the whole budget (its rate is a count over `missions`).
    let (block, to_beat) = match beat {
        None => (missions.max(1), usize::MAX),
        Some(beat) => (CUT_BLOCK, (beat * missions as f64).round() as usize),
    };
    let mut rows = Vec::with_capacity(missions);
    let mut failures = 0;
    while rows.len() < missions {
        let next = rows.len()..missions.min(rows.len() + block);
        let played = run_policy_missions_range(settings, &make, next, seed)?;
        failures += played.iter().filter(|r| !r.success).count();
        rows.extend(played);
        if failures > to_beat && rows.len() < missions {
            return Ok(trial(&rows, Some(rows.len())));
        }
    }
    Ok(trial(&rows, None))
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
    coordinate_descent_cut(sizes, start, budget, restart_seed, allowed, |p, _| {
        score(p).map(Scored::Exact)
    })
}

/// A scored point of [`coordinate_descent_cut`]'s cache.
#[derive(Clone, Copy)]
enum Known {
    /// Its full score.
    Exact((f64, f64)),
    /// Worse than this bound (it was cut).
    WorseThan((f64, f64)),
}

/// What a descent knows of the points it scored: each point's [`Known`] and its index in
/// `scored` (every distinct point, in the order first scored, with its last score).
#[derive(Default)]
struct Scores {
    known: std::collections::HashMap<Vec<u8>, (Known, usize)>,
    scored: Vec<(Vec<u8>, (f64, f64))>,
}

impl Scores {
    /// `p`'s score against `bound`, scoring it when nothing known settles it: `Ok(None)` when
    /// it is a new point and `max_trials` points are scored already, `Ok(Some(None))` when
    /// it is worse than `bound`.
    fn get(
        &mut self,
        p: &[u8],
        bound: Option<(f64, f64)>,
        max_trials: usize,
        score: &mut impl FnMut(&[u8], Option<(f64, f64)>) -> Result<Scored>,
    ) -> Result<Option<Option<(f64, f64)>>> {
        let slot = match self.known.get(p) {
            Some(&(Known::Exact(v), _)) => return Ok(Some(Some(v))),
            Some(&(Known::WorseThan(b), _)) if bound.is_some_and(|x| x <= b) => {
                return Ok(Some(None))
            }
            Some(&(_, i)) => Some(i),
            None if self.scored.len() >= max_trials => return Ok(None),
            None => None,
        };
        let (known, seen, out) = match score(p, bound)? {
            Scored::Exact(v) => (Known::Exact(v), v, Some(v)),
            Scored::Worse(v) => {
                let b = bound.context("internal: a point without a bound was cut")?;
                (Known::WorseThan(b), v, None)
            }
        };
        let i = match slot {
            Some(i) => {
                self.scored[i].1 = seen;
                i
            }
            None => {
                self.scored.push((p.to_vec(), seen));
                self.scored.len() - 1
            }
        };
        self.known.insert(p.to_vec(), (known, i));
        Ok(Some(out))
    }
}

/// [`coordinate_descent_within`] with a scoring function that is told what a point must
/// beat (`None` for a start, which needs its full score) and may stop early with
/// [`Scored::Worse`] once the point cannot beat it. A stopped point never changes the
/// descent's path: the full descent would not have moved to it either. A point cut
/// against one bound and met again against a worse one (after a restart) is scored again;
/// it stays one trial of the budget, and `Descent::scored` keeps its last score.
pub fn coordinate_descent_cut(
    sizes: &[usize],
    start: &[u8],
    budget: &Budget,
    restart_seed: u64,
    allowed: impl Fn(&[u8]) -> bool,
    mut score: impl FnMut(&[u8], Option<(f64, f64)>) -> Result<Scored>,
) -> Result<Descent> {
    anyhow::ensure!(
        allowed(start),
        "the search's start {start:?} is outside the points it may use"
    );
    let mut scores = Scores::default();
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
        let Some(current) = scores.get(&point, None, budget.max_trials, &mut score)? else {
            break;
        };
        let mut current = current.context("internal: a start was cut")?;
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
                    let Some(v) =
                        scores.get(&p, Some(best_here.1), budget.max_trials, &mut score)?
                    else {
                        break 'passes;
                    };
                    if let Some(v) = v.filter(|v| *v < best_here.1) {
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
        scored: scores.scored,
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
    on_trial: impl FnMut(&Trial),
) -> Result<SearchResult> {
    search_within_cut(settings, seed, budget, start, allowed, Cut::Never, on_trial)
}

/// [`search_within`], whose trials may stop once lost (`cut`, [`Cut::Early`]: the same
/// best action, passes and trial count, for fewer missions; the demonstrator search,
/// [`crate::demos`]). A cut trial is listed with the figures of the missions it played
/// ([`Trial::cut_after`]).
pub fn search_within_cut(
    settings: &ValidSettings,
    seed: u64,
    budget: &Budget,
    start: Action,
    allowed: impl Fn(&[u8]) -> bool,
    cut: Cut,
    mut on_trial: impl FnMut(&Trial),
) -> Result<SearchResult> {
    let search_seed = derive_seed(seed, SEARCH_SEED_TAG);
    let mut played: std::collections::HashMap<Vec<u8>, Trial> = Default::default();
    let d = coordinate_descent_cut(
        &SUB_ACTIONS,
        &start.levels(),
        budget,
        derive_seed(search_seed, 1),
        allowed,
        |p, bound| {
            let action = Action::from_indices(&p.iter().map(|&l| l as usize).collect::<Vec<_>>())?;
            let beat = bound.filter(|_| cut == Cut::Early).map(|(f, _)| f);
            let t = score(settings, action, budget.missions, search_seed, beat)?;
            on_trial(&t);
            let v = (t.failure_rate, t.mean_iterations);
            let cut_short = t.cut_after.is_some();
            played.insert(p.to_vec(), t);
            Ok(if cut_short {
                Scored::Worse(v)
            } else {
                Scored::Exact(v)
            })
        },
    )?;
    let trial = |p: &Vec<u8>| -> Result<Trial> {
        played
            .get(p)
            .cloned()
            .with_context(|| format!("internal: no trial of {p:?}"))
    };
    Ok(SearchResult {
        best: trial(&d.best.0)?,
        trials: d
            .scored
            .iter()
            .map(|(p, _)| trial(p))
            .collect::<Result<_>>()?,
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

    /// Cutting changes no path: on a 4 x 4 x 4 grid of scores drawn at random, with
    /// restarts (so that a point cut against one start's bound is met again against a
    /// worse one), a descent whose scoring stops every point worse than its bound finds
    /// the same best point, passes and points, in the same order, as the full descent; the
    /// points it stopped are those it did not move to.
    #[test]
    fn a_cut_descent_takes_the_full_descents_path() {
        let mut rng = robocluster_shared::rng::Rng::new(11);
        for _ in 0..20 {
            let table: Vec<(f64, f64)> = (0..64)
                .map(|_| (rng.below(5) as f64 / 4.0, rng.below(3) as f64))
                .collect();
            let at = |p: &[u8]| {
                table[usize::from(p[0]) * 16 + usize::from(p[1]) * 4 + usize::from(p[2])]
            };
            let budget = Budget {
                missions: 1,
                passes: 4,
                restarts: 3,
                max_trials: 40,
            };
            let full =
                coordinate_descent(&[4, 4, 4], &[0, 0, 0], &budget, 5, |p| Ok(at(p))).unwrap();
            let mut cuts = 0;
            let cut = coordinate_descent_cut(
                &[4, 4, 4],
                &[0, 0, 0],
                &budget,
                5,
                |_| true,
                |p, bound| {
                    let v = at(p);
                    Ok(match bound {
                        Some(b) if v.0 > b.0 => {
                            cuts += 1;
                            Scored::Worse((b.0 + 0.01, 0.0))
                        }
                        _ => Scored::Exact(v),
                    })
                },
            )
            .unwrap();
            assert_eq!(cut.best, full.best);
            assert_eq!(cut.passes, full.passes);
            let points = |d: &Descent| d.scored.iter().map(|(p, _)| p.clone()).collect::<Vec<_>>();
            assert_eq!(points(&cut), points(&full));
            assert!(cuts > 0);
        }
    }

    /// On real missions, 256 per trial (two blocks of [`CUT_BLOCK`]): the search that cuts
    /// finds the action the full search finds, with the same passes and trials; its full
    /// trials have the full search's figures, and each cut trial played one block and
    /// had already failed more missions than a trial before it did in all 256.
    #[test]
    fn a_search_that_cuts_finds_the_full_searchs_action() {
        let s = Settings {
            max_iterations: 200,
            ..Settings::paper(TaskSet::Set1)
        }
        .validate()
        .unwrap();
        let budget = Budget {
            missions: 2 * CUT_BLOCK,
            passes: 1,
            restarts: 0,
            max_trials: 8,
        };
        let full = search_with_budget(&s, 3, &budget, |_| {}).unwrap();
        let cut = search_within_cut(
            &s,
            3,
            &budget,
            Action::KEEP_ALL,
            |_| true,
            Cut::Early,
            |_| {},
        )
        .unwrap();
        assert_eq!(cut.best, full.best);
        assert_eq!(
            (cut.passes, cut.trials.len()),
            (full.passes, full.trials.len())
        );
        let mut cuts = 0;
        let failures = |t: &Trial, n: usize| (t.failure_rate * n as f64).round() as usize;
        for (k, (c, f)) in cut.trials.iter().zip(&full.trials).enumerate() {
            assert_eq!(c.levels, f.levels);
            match c.cut_after {
                None => assert_eq!(c, f),
                Some(n) => {
                    cuts += 1;
                    assert_eq!(n, CUT_BLOCK);
                    // Cut against a trial before it, which it had already lost to.
                    let lost_to = full.trials[..k]
                        .iter()
                        .any(|t| failures(c, n) > failures(t, budget.missions));
                    assert!(lost_to, "{c:?} beat every trial before it");
                    assert!(failures(f, budget.missions) >= failures(c, n));
                }
            }
        }
        assert!(cuts > 0, "no trial was cut: {:?}", cut.trials);
        assert!(full.trials.iter().all(|t| t.cut_after.is_none()));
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
