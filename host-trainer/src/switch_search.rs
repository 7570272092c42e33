//! The value of state dependence (issue 14): the best policy that switches between two
//! static actions when one state feature crosses a level, against the best single static
//! action, both searched under the same budget on *training* seeds and then evaluated on
//! evaluation seeds (a different range) with 95 % intervals.
//!
//! A switching policy is a point of a grid: the feature (one of [`Feature::ALL`]), its level
//! (`k / 10`, k = 1..9), the seven levels of the action used below the level and the seven
//! used at or above it. The search is [`static_search::coordinate_descent`] with restarts,
//! from Market's action on both sides, under the same [`Budget`] as the static search.
//! When the best switching policy fails no less than the best static one, state dependence
//! is worth nothing in the model: that is a finding, reported as measured.

use anyhow::{Context, Result};
use robocluster_shared::action::{Action, SUB_ACTIONS};
use robocluster_shared::auction::Book;
use robocluster_shared::mission::{Market, Policy};
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::ValidSettings;
use serde::{Deserialize, Serialize};

use crate::eval::{percent_with_ci, run_missions, summarize, Runner, Summary};
use crate::static_search::{self, coordinate_descent, Budget, SEARCH_SEED_TAG};

/// The state feature a switching policy watches, read from the auction's book alone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Feature {
    /// The fleet's mean battery fraction.
    MeanBattery,
    /// The lowest battery fraction in the fleet.
    MinBattery,
    /// Exploration level E.
    Exploration,
    /// Search level S.
    Search,
    /// Mission time: iterations elapsed / 200 (clamped to 1).
    MissionTime,
}

impl Feature {
    /// Every feature, in grid order.
    pub const ALL: [Feature; 5] = [
        Feature::MeanBattery,
        Feature::MinBattery,
        Feature::Exploration,
        Feature::Search,
        Feature::MissionTime,
    ];

    /// The feature's value in `[0, 1]` for `book`.
    pub fn value(self, book: &Book) -> f64 {
        match self {
            Feature::MeanBattery => book.mean_battery(),
            Feature::MinBattery => book
                .usvs
                .iter()
                .map(|u| u.battery)
                .fold(f64::INFINITY, f64::min)
                .clamp(0.0, 1.0),
            Feature::Exploration => book.area.exploration,
            Feature::Search => book.area.search,
            Feature::MissionTime => (book.iteration as f64 / MISSION_TIME_SCALE).min(1.0),
        }
    }
}

/// Iterations that [`Feature::MissionTime`] maps to 1 (about twice a Market mission).
pub const MISSION_TIME_SCALE: f64 = 200.0;

/// Levels of the switch: `k / 10` for `k` in `1..=LEVELS`.
pub const LEVELS: usize = 9;

/// Two static actions switched on a feature crossing a level.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SwitchPolicy {
    /// The feature watched.
    pub feature: Feature,
    /// The switching level, in tenths (1..=9).
    pub level_tenths: u8,
    /// The action while the feature is below the level.
    pub below: Action,
    /// The action once the feature is at or above the level.
    pub above: Action,
}

impl Policy for SwitchPolicy {
    fn decide(&mut self, book: &Book) -> Action {
        if self.feature.value(book) < self.level_tenths as f64 / 10.0 {
            self.below
        } else {
            self.above
        }
    }
}

impl SwitchPolicy {
    /// The policy at a grid point: feature, level index, 7 levels below, 7 above.
    fn from_point(p: &[u8]) -> Result<Self> {
        let action = |levels: &[u8]| {
            Action::from_indices(&levels.iter().map(|&l| l as usize).collect::<Vec<_>>())
        };
        anyhow::ensure!(p.len() == 2 + 2 * SUB_ACTIONS.len(), "internal: bad point");
        Ok(SwitchPolicy {
            feature: *Feature::ALL
                .get(p[0] as usize)
                .with_context(|| format!("internal: feature {}", p[0]))?,
            level_tenths: p[1] + 1,
            below: action(&p[2..9])?,
            above: action(&p[9..16])?,
        })
    }
}

/// One searched policy and its evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Found {
    /// The switch's feature (`None` for the static policy).
    pub feature: Option<Feature>,
    /// The switch's level in `[0, 1]` (`None` for the static policy).
    pub level: Option<f64>,
    /// The action's levels below the switch (the static action).
    pub below: [u8; 7],
    /// The action's levels at or above the switch (the static action).
    pub above: [u8; 7],
    /// Failure rate over the search (training) missions.
    pub search_failure_rate: f64,
    /// Trials the search ran.
    pub trials: usize,
    /// Missions the search ran (trials x missions per trial).
    pub search_missions: usize,
    /// The evaluation on the evaluation seeds.
    pub evaluation: Summary,
}

/// Static against switching, on one set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StateValue {
    /// The task set.
    pub task_set: u8,
    /// The budget both searches had.
    pub budget: Budget,
    /// The seed: search seeds derive from it, evaluation seeds are `seed + i`.
    pub seed: u64,
    /// Evaluation missions.
    pub eval_missions: usize,
    /// The best static action.
    pub static_best: Found,
    /// The best switching policy.
    pub switching_best: Found,
}

fn summary_of(
    settings: &ValidSettings,
    make: &(dyn Fn() -> Box<dyn Policy + Send> + Sync),
    missions: usize,
    seed: u64,
) -> Result<Summary> {
    Ok(summarize(&run_missions(
        settings,
        &Runner::Policy(make),
        missions,
        seed,
        None,
    )?))
}

/// Search the best static action and the best switching policy under `budget` on training
/// seeds, then evaluate both on `eval_missions` evaluation missions from `seed`. `progress`
/// is called after each trial of either search.
pub fn state_value(
    settings: &ValidSettings,
    budget: &Budget,
    seed: u64,
    eval_missions: usize,
    mut progress: impl FnMut(&str, f64),
) -> Result<StateValue> {
    let st = static_search::search_with_budget(settings, seed, budget, |t| {
        progress("static", t.failure_rate)
    })?;
    let action = Action::new(st.best.levels)?;
    let make = move || Box::new(Market { action }) as Box<dyn Policy + Send>;
    let static_best = Found {
        feature: None,
        level: None,
        below: st.best.levels,
        above: st.best.levels,
        search_failure_rate: st.best.failure_rate,
        trials: st.trials.len(),
        search_missions: st.trials.len() * budget.missions,
        evaluation: summary_of(settings, &make, eval_missions, seed)?,
    };

    let search_seed = derive_seed(seed, SEARCH_SEED_TAG);
    let mut sizes = vec![Feature::ALL.len(), LEVELS];
    sizes.extend_from_slice(&SUB_ACTIONS);
    sizes.extend_from_slice(&SUB_ACTIONS);
    let market = Action::KEEP_ALL.levels();
    let mut start = vec![0u8, 4];
    start.extend_from_slice(&market);
    start.extend_from_slice(&market);
    let d = coordinate_descent(&sizes, &start, budget, derive_seed(search_seed, 2), |p| {
        let policy = SwitchPolicy::from_point(p)?;
        let make = move || Box::new(policy) as Box<dyn Policy + Send>;
        let s = summary_of(settings, &make, budget.missions, search_seed)?;
        progress("switching", s.failure_rate);
        Ok((s.failure_rate, s.mean_iterations))
    })?;
    let best = SwitchPolicy::from_point(&d.best.0)?;
    let make = move || Box::new(best) as Box<dyn Policy + Send>;
    let switching_best = Found {
        feature: Some(best.feature),
        level: Some(best.level_tenths as f64 / 10.0),
        below: best.below.levels(),
        above: best.above.levels(),
        search_failure_rate: d.best.1 .0,
        trials: d.scored.len(),
        search_missions: d.scored.len() * budget.missions,
        evaluation: summary_of(settings, &make, eval_missions, seed)?,
    };
    Ok(StateValue {
        task_set: settings.task_set.number(),
        budget: *budget,
        seed,
        eval_missions,
        static_best,
        switching_best,
    })
}

/// The result as text: the budget, then each best policy with its search and evaluation
/// failure rates and 95 % intervals.
pub fn render(r: &StateValue) -> String {
    let levels = |l: &[u8; 7]| {
        l.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join(",")
    };
    let line = |name: &str, f: &Found| {
        let e = &f.evaluation;
        let rule = match (f.feature, f.level) {
            (Some(feat), Some(level)) => format!(
                "{} below {feat:?} = {level:.1}, {} above",
                levels(&f.below),
                levels(&f.above)
            ),
            _ => levels(&f.below),
        };
        let [rate, lo, hi] = percent_with_ci(e.failure_rate, e.failure_rate_ci95);
        format!(
            "{name}: {rule}\n  search: {:.1} % failures ({} trials, {} missions); evaluation: {rate:.1} % [{lo:.1}, {hi:.1}] over {} missions, {:.1} iterations\n",
            100.0 * f.search_failure_rate,
            f.trials,
            f.search_missions,
            e.missions,
            e.mean_iterations
        )
    };
    let b = &r.budget;
    format!(
        "set {}, seed {}: budget per search {} missions per trial, at most {} trials ({} missions), {} passes, {} restarts\n{}{}",
        r.task_set,
        r.seed,
        b.missions,
        b.max_trials,
        b.missions_at_most().map_or("unlimited".into(), |m| m.to_string()),
        b.passes,
        b.restarts,
        line("static", &r.static_best),
        line("switching", &r.switching_best)
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use robocluster_shared::area::Area;
    use robocluster_shared::auction::UsvStatus;
    use robocluster_shared::settings::{Settings, TaskSet};

    fn book(batteries: &[f64], e: f64, iteration: u32) -> Book {
        let mut b = Book::new(
            Area {
                exploration: e,
                ..Area::new(0.0, 0.0)
            },
            iteration,
            1000,
            3,
        );
        for &battery in batteries {
            let _ = b.usvs.push(UsvStatus {
                battery,
                cpu_used: 0.0,
                mem_used: 0.0,
                on_path: false,
            });
        }
        b
    }

    #[test]
    fn features_by_hand() {
        let b = book(&[0.2, 0.6, 1.0], 0.35, 50);
        assert!((Feature::MeanBattery.value(&b) - 0.6).abs() < 1e-12);
        assert_eq!(Feature::MinBattery.value(&b), 0.2);
        assert_eq!(Feature::Exploration.value(&b), 0.35);
        assert_eq!(Feature::MissionTime.value(&b), 0.25);
        assert_eq!(Feature::MissionTime.value(&book(&[1.0], 0.0, 900)), 1.0);
    }

    #[test]
    fn the_policy_switches_at_its_level() {
        let low = Action::new([3, 3, 6, 6, 6, 6, 5]).unwrap();
        let mut p = SwitchPolicy {
            feature: Feature::MeanBattery,
            level_tenths: 5,
            below: low,
            above: Action::KEEP_ALL,
        };
        assert_eq!(p.decide(&book(&[0.4, 0.5], 0.0, 0)), low);
        assert_eq!(p.decide(&book(&[0.5, 0.5], 0.0, 0)), Action::KEEP_ALL);
        let point: Vec<u8> = [0, 4]
            .into_iter()
            .chain(low.levels())
            .chain(Action::KEEP_ALL.levels())
            .collect();
        assert_eq!(SwitchPolicy::from_point(&point).unwrap(), p);
    }

    #[test]
    fn both_searches_keep_to_the_budget() {
        let s = Settings {
            max_iterations: 150,
            ..Settings::paper(TaskSet::Set1)
        }
        .validate()
        .unwrap();
        let budget = Budget {
            missions: 6,
            passes: 1,
            restarts: 1,
            max_trials: 30,
        };
        let mut calls = 0;
        let r = state_value(&s, &budget, 5, 10, |_, _| calls += 1).unwrap();
        assert!(r.static_best.trials <= 30 && r.switching_best.trials <= 30);
        assert_eq!(calls, r.static_best.trials + r.switching_best.trials);
        assert_eq!(r.static_best.search_missions, 6 * r.static_best.trials);
        assert_eq!(r.static_best.evaluation.missions, 10);
        // Both searches start at Market (on both sides): neither ends worse than Market on
        // the search seeds.
        let make = || Box::new(Market::default()) as Box<dyn Policy + Send>;
        let market = summary_of(&s, &make, 6, derive_seed(5, SEARCH_SEED_TAG)).unwrap();
        assert!(r.switching_best.search_failure_rate <= market.failure_rate);
        assert!(r.static_best.search_failure_rate <= market.failure_rate);
    }
}
