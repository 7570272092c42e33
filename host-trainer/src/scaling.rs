//! Issue 23: failure rate and iterations against the fleet's size. For each task set and
//! fleet size, the static rule is tuned on training seeds ([`crate::static_search`], its own seeds),
//! then Market, the tuned static rule and optionally a BDQ trained on another fleet size (the
//! state vector is pooled, so the same network runs on any fleet) are evaluated on the same
//! evaluation seeds. `robocluster scaling` writes the points as JSON and CSV and draws two
//! figures (failure rate, mean iterations) with [`crate::plots`].

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use robocluster_shared::action::{Action, DIMS};
use robocluster_shared::mission::Market;
use robocluster_shared::settings::{Settings, TaskSet, ValidSettings};
use serde::{Deserialize, Serialize};

use crate::eval::{run_missions, summarize, MinMeanMax};
use crate::method::{Method, Source};
use crate::plots::{line_chart, Bar, LineChart};
use crate::static_search::{search_with_budget, Budget};

/// The fleet sizes of issue 23.
pub const DEFAULT_SIZES: [usize; 7] = [5, 10, 20, 40, 80, 160, 256];

/// What a scaling run measures.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScalingPlan {
    /// Fleet sizes (USVs).
    pub sizes: Vec<usize>,
    /// Task sets (1, 2, 3).
    pub sets: Vec<u8>,
    /// Battery of every USV, Wh.
    pub battery_wh: f64,
    /// Evaluation missions per point (seeds derived from `seed`, as `evaluate`).
    pub missions: usize,
    /// Seed of the evaluation; the search of the static rule uses its own seeds from it.
    pub seed: u64,
    /// The static rule's search budget, per set and size.
    pub tune: Budget,
    /// A trained BDQ (a `train` output directory) also evaluated at every size.
    pub bdq: Option<PathBuf>,
}

/// One method at one set and fleet size.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScalingPoint {
    /// Task set.
    pub set: u8,
    /// Fleet size.
    pub usvs: usize,
    /// The method's name (`market`, `static`, `bdq`).
    pub method: String,
    /// The action of a static method (Market's is keep-all, no threshold); zeros for BDQ.
    pub action: [u8; DIMS],
    /// Failure rate over the evaluation missions.
    pub failure_rate: f64,
    /// Its 95 % Wilson interval.
    pub failure_rate_ci95: [f64; 2],
    /// Mean iterations over the successful missions (all when none succeeded).
    pub mean_iterations: f64,
    /// Iterations, min / mean / max, over the same missions.
    pub iterations: MinMeanMax,
    /// Missions evaluated.
    pub missions: usize,
}

fn settings_for(plan: &ScalingPlan, set: u8, usvs: usize) -> Result<ValidSettings> {
    let task_set = TaskSet::from_number(set)?;
    let s = Settings {
        usvs,
        battery_wh: plan.battery_wh,
        ..Settings::paper(task_set)
    };
    Ok(s.validate()?)
}

/// Checks every setting of `plan` (sizes against the built capacity, sets, battery, the BDQ
/// model) before anything runs.
pub fn check(plan: &ScalingPlan) -> Result<()> {
    anyhow::ensure!(
        !plan.sizes.is_empty() && !plan.sets.is_empty(),
        "scaling: give at least one fleet size and one task set"
    );
    anyhow::ensure!(plan.missions > 0, "scaling: --missions must be at least 1");
    for &set in &plan.sets {
        for &usvs in &plan.sizes {
            settings_for(plan, set, usvs).with_context(|| format!("set {set}, {usvs} USVs"))?;
        }
    }
    if let Some(dir) = &plan.bdq {
        Method::Bdq.build(Source {
            model: Some(dir),
            action: None,
        })?;
    }
    Ok(())
}

fn point(
    settings: &ValidSettings,
    plan: &ScalingPlan,
    method: Method,
    source: Source<'_>,
) -> Result<ScalingPoint> {
    let decider = method.build(source)?;
    let rows = run_missions(
        settings,
        &decider.runner(false)?,
        plan.missions,
        plan.seed,
        None,
    )?;
    let s = summarize(&rows);
    Ok(ScalingPoint {
        set: settings.task_set.number(),
        usvs: settings.usvs,
        method: method.name().to_string(),
        action: source.action.map_or([0; DIMS], |a| a.levels()),
        failure_rate: s.failure_rate,
        failure_rate_ci95: s.failure_rate_ci95,
        mean_iterations: s.mean_iterations,
        iterations: s.iterations,
        missions: s.missions,
    })
}

/// Runs `plan`: per set and size, tunes the static rule, then evaluates Market, the tuned
/// rule and the BDQ (if any). `on_point` sees every point as it is made (progress).
pub fn run(
    plan: &ScalingPlan,
    mut on_point: impl FnMut(&ScalingPoint),
) -> Result<Vec<ScalingPoint>> {
    check(plan)?;
    let mut points = Vec::new();
    for &set in &plan.sets {
        for &usvs in &plan.sizes {
            let settings = settings_for(plan, set, usvs)?;
            let tuned = search_with_budget(&settings, plan.seed, &plan.tune, |_| {})?;
            let action = Action::from_indices(&tuned.best.levels.map(usize::from))
                .context("internal: tuned action")?;
            let mut sources = vec![
                (Method::Market, Source::default()),
                (
                    Method::Static,
                    Source {
                        model: None,
                        action: Some(action),
                    },
                ),
            ];
            if let Some(dir) = &plan.bdq {
                sources.push((
                    Method::Bdq,
                    Source {
                        model: Some(dir),
                        action: None,
                    },
                ));
            }
            for (method, source) in sources {
                let mut p = point(&settings, plan, method, source)?;
                if method == Method::Market {
                    p.action = Market::default().action.levels();
                }
                on_point(&p);
                points.push(p);
            }
        }
    }
    Ok(points)
}

/// The points as CSV: one row per set, size and method.
pub fn to_csv(points: &[ScalingPoint]) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "set",
        "usvs",
        "method",
        "action",
        "missions",
        "failure_rate",
        "failure_ci95_low",
        "failure_ci95_high",
        "mean_iterations",
        "iterations_min",
        "iterations_max",
    ])?;
    for p in points {
        let action: Vec<String> = p.action.iter().map(u8::to_string).collect();
        w.write_record([
            p.set.to_string(),
            p.usvs.to_string(),
            p.method.clone(),
            action.join(","),
            p.missions.to_string(),
            format!("{:.4}", p.failure_rate),
            format!("{:.4}", p.failure_rate_ci95[0]),
            format!("{:.4}", p.failure_rate_ci95[1]),
            format!("{:.2}", p.mean_iterations),
            format!("{}", p.iterations.min),
            format!("{}", p.iterations.max),
        ])?;
    }
    Ok(w.into_inner()?)
}

/// One line per (method, set), x the fleet size: failure rate in percent with its 95 %
/// interval (`rate`) or mean iterations.
pub fn chart(points: &[ScalingPoint], rate: bool) -> LineChart {
    let mut xs: Vec<usize> = points.iter().map(|p| p.usvs).collect();
    xs.sort_unstable();
    xs.dedup();
    let mut keys: Vec<(String, u8)> = Vec::new();
    for p in points {
        if !keys.iter().any(|(m, s)| *m == p.method && *s == p.set) {
            keys.push((p.method.clone(), p.set));
        }
    }
    let mut series = Vec::new();
    let mut ys = Vec::new();
    for (method, set) in &keys {
        let line: Vec<&ScalingPoint> = xs
            .iter()
            .filter_map(|&x| {
                points
                    .iter()
                    .find(|p| p.usvs == x && p.method == *method && p.set == *set)
            })
            .collect();
        if line.len() != xs.len() {
            continue; // every line spans every size (a run gives all of them)
        }
        let label = match method.as_str() {
            "market" => "Market",
            "static" => "Tuned static",
            "bdq" => "BDQ (20 USVs)",
            m => m,
        };
        series.push(format!("{label}, set {set}"));
        ys.push(
            line.iter()
                .map(|p| match rate {
                    true => Bar {
                        value: 100.0 * p.failure_rate,
                        whisker: Some((
                            100.0 * p.failure_rate_ci95[0],
                            100.0 * p.failure_rate_ci95[1],
                        )),
                    },
                    false => Bar {
                        value: p.mean_iterations,
                        whisker: None,
                    },
                })
                .collect(),
        );
    }
    LineChart {
        title: match rate {
            true => "Failure rate against fleet size".into(),
            false => "Iterations to complete against fleet size".into(),
        },
        x_label: "USVs in the fleet".into(),
        y_label: match rate {
            true => "missions failed (%)".into(),
            false => "mean iterations (successful missions)".into(),
        },
        xs: xs.iter().map(|&x| x as f64).collect(),
        series,
        ys,
        rate,
    }
}

/// Writes `scaling.json` (plan and points), `scaling.csv` and the figures
/// `scaling_failure.{svg,png}` and `scaling_iterations.{svg,png}` into `dir`, each file
/// atomically. Returns the files written.
pub fn write(dir: &Path, plan: &ScalingPlan, points: &[ScalingPoint]) -> Result<Vec<PathBuf>> {
    let json = serde_json::to_vec_pretty(&serde_json::json!({ "plan": plan, "points": points }))?;
    let mut files = vec![dir.join("scaling.json"), dir.join("scaling.csv")];
    crate::fsutil::write_atomic(&files[0], &json)?;
    crate::fsutil::write_atomic(&files[1], &to_csv(points)?)?;
    files.extend(line_chart(
        &dir.join("scaling_failure"),
        &chart(points, true),
    )?);
    files.extend(line_chart(
        &dir.join("scaling_iterations"),
        &chart(points, false),
    )?);
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(sizes: Vec<usize>) -> ScalingPlan {
        ScalingPlan {
            sizes,
            sets: vec![1],
            battery_wh: 325.0,
            missions: 4,
            seed: 3,
            tune: Budget {
                missions: 2,
                passes: 1,
                restarts: 0,
                max_trials: 3,
            },
            bdq: None,
        }
    }

    #[test]
    fn a_size_above_the_capacity_is_refused_before_anything_runs() {
        let cap = robocluster_shared::settings::MAX_USVS;
        let e = format!("{:#}", run(&plan(vec![20, cap + 1]), |_| {}).unwrap_err());
        assert!(e.contains(&format!("{} USVs", cap + 1)), "{e}");
        assert!(e.contains("ROBOCLUSTER_MAX_USVS"), "{e}");
        let mut bad = plan(vec![20]);
        bad.bdq = Some(PathBuf::from("/nonexistent/run"));
        assert!(check(&bad).is_err());
    }

    /// Every set, size and method gets a point; the points are those of `evaluate` (same
    /// seeds); the files are written and the figures have one line per method and set.
    #[test]
    fn points_files_and_figures() {
        let p = plan(vec![10, 40]);
        let points = run(&p, |_| {}).unwrap();
        assert_eq!(points.len(), 4);
        let market = points.iter().find(|q| q.method == "market" && q.usvs == 40);
        let s = Settings {
            usvs: 40,
            ..Settings::paper(TaskSet::Set1)
        }
        .validate()
        .unwrap();
        let decider = Method::Market.build(Source::default()).unwrap();
        let rows = run_missions(&s, &decider.runner(false).unwrap(), 4, 3, None).unwrap();
        assert_eq!(market.unwrap().failure_rate, summarize(&rows).failure_rate);
        let dir = tempfile::tempdir().unwrap();
        let files = write(dir.path(), &p, &points).unwrap();
        assert!(files.iter().all(|f| f.exists()), "{files:?}");
        let csv = std::fs::read_to_string(dir.path().join("scaling.csv")).unwrap();
        assert_eq!(csv.lines().count(), 5, "{csv}");
        let c = chart(&points, true);
        assert_eq!(c.series.len(), 2);
        assert_eq!(c.xs, vec![10.0, 40.0]);
    }
}
