//! Learning curves (issue 15): the greedy failure rate on a run's training-side selection
//! missions ([`crate::train`]'s `selection.csv`) against the training missions done, mean and
//! band (min to max) over the runs of one learner, task set and protocol.
//!
//! `robocluster curves --out STEM RUN...` reads each run directory's `train.json` (learner,
//! set, protocol) and `selection.csv`, groups the runs (by those, or by a label given as
//! `LABEL=DIR`), and writes `STEM.csv` (one row
//! per group and point: mean, min, max, runs) and the figure `STEM.{svg,png}`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::plots::{line_chart, Bar, LineChart};
use crate::train::{SelectionRow, TrainPlan};

/// One point of a group's curve.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct CurvePoint {
    /// `learner set N, protocol`, e.g. `bdq set 1, robocluster`.
    pub group: String,
    /// Training missions done.
    pub mission: usize,
    /// Mean failure rate over the runs, in percent.
    pub mean_pct: f64,
    /// Lowest run's failure rate, in percent.
    pub min_pct: f64,
    /// Highest run's failure rate, in percent.
    pub max_pct: f64,
    /// Runs with a point at this mission.
    pub runs: usize,
}

/// A run's group name and its selection rows, read from its directory.
pub fn read_run(dir: &Path) -> Result<(String, Vec<SelectionRow>)> {
    let plan_path = dir.join("train.json");
    let bytes = std::fs::read(&plan_path)
        .with_context(|| format!("cannot read {} (not a training run)", plan_path.display()))?;
    let plan: TrainPlan = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a training plan", plan_path.display()))?;
    let csv_path = dir.join("selection.csv");
    let mut reader = csv::Reader::from_path(&csv_path).with_context(|| {
        format!(
            "cannot read {} (a run without model selection has no curve)",
            csv_path.display()
        )
    })?;
    let rows = reader
        .deserialize()
        .collect::<Result<Vec<SelectionRow>, _>>()
        .with_context(|| format!("{}: not a selection log", csv_path.display()))?;
    let group = format!(
        "{} set {}, {}",
        plan.method.name(),
        plan.settings.task_set.number(),
        plan.protocol.name()
    );
    Ok((group, rows))
}

/// The curves of `runs` (group name, selection rows): per group and mission, mean, min and max
/// over the runs with a point there; groups in name order, missions ascending.
pub fn curves(runs: &[(String, Vec<SelectionRow>)]) -> Vec<CurvePoint> {
    let mut by: BTreeMap<(&str, usize), Vec<f64>> = BTreeMap::new();
    for (group, rows) in runs {
        for r in rows {
            by.entry((group.as_str(), r.mission))
                .or_default()
                .push(100.0 * r.failure_rate);
        }
    }
    by.into_iter()
        .map(|((group, mission), v)| CurvePoint {
            group: group.to_string(),
            mission,
            mean_pct: v.iter().sum::<f64>() / v.len() as f64,
            min_pct: v.iter().copied().fold(f64::INFINITY, f64::min),
            max_pct: v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            runs: v.len(),
        })
        .collect()
}

/// A run argument: `DIR`, or `LABEL=DIR` to put the run in the group `LABEL` instead of the
/// one its plan names (to tell recipes of one protocol apart).
pub fn parse_run_arg(arg: &str) -> (Option<String>, PathBuf) {
    match arg.split_once('=') {
        Some((label, dir)) if !Path::new(arg).exists() => (Some(label.to_string()), dir.into()),
        _ => (None, arg.into()),
    }
}

/// Writes `STEM.csv` and `STEM.{svg,png}` for the runs (`DIR` or `LABEL=DIR`,
/// [`parse_run_arg`]); returns the files written. Every run is read before anything is
/// written.
pub fn write(stem: &Path, args: &[String]) -> Result<Vec<PathBuf>> {
    anyhow::ensure!(!args.is_empty(), "no training run given");
    let runs = args
        .iter()
        .map(|a| {
            let (label, dir) = parse_run_arg(a);
            let (group, rows) = read_run(&dir)?;
            Ok((label.unwrap_or(group), rows))
        })
        .collect::<Result<Vec<_>>>()?;
    let points = curves(&runs);
    let csv_path = stem.with_extension("csv");
    crate::fsutil::write_atomic_with(&csv_path, |f| {
        let mut w = csv::Writer::from_writer(f);
        for p in &points {
            w.serialize(p)?;
        }
        w.flush()?;
        Ok(())
    })?;
    let mut files = vec![csv_path];
    files.extend(line_chart(stem, &chart(&points))?);
    Ok(files)
}

/// The figure: one line per group (mean), whiskers from the lowest to the highest run. A
/// group without a point at some mission has none drawn there (a NaN, which
/// [`line_chart`] leaves out).
fn chart(points: &[CurvePoint]) -> LineChart {
    let mut xs: Vec<usize> = points.iter().map(|p| p.mission).collect();
    xs.sort_unstable();
    xs.dedup();
    let mut series: Vec<String> = points.iter().map(|p| p.group.clone()).collect();
    series.dedup();
    let ys = series
        .iter()
        .map(|g| {
            xs.iter()
                .map(
                    |&x| match points.iter().find(|p| &p.group == g && p.mission == x) {
                        Some(p) => Bar {
                            value: p.mean_pct,
                            whisker: Some((p.min_pct, p.max_pct)),
                        },
                        None => Bar {
                            value: f64::NAN,
                            whisker: None,
                        },
                    },
                )
                .collect()
        })
        .collect();
    LineChart {
        title: "Learning curves: greedy failures on training-side missions".into(),
        x_label: "training missions".into(),
        y_label: "failed missions (%), mean and min-max over seeds".into(),
        xs: xs.iter().map(|&x| x as f64).collect(),
        series,
        ys,
        rate: true,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(mission: usize, failure_rate: f64) -> SelectionRow {
        SelectionRow {
            mission,
            failure_rate,
            mean_iterations: 100.0,
            best: false,
        }
    }

    /// Two runs of one group and one of another: mean, min, max and counts by hand.
    #[test]
    fn curves_by_hand() {
        let runs = vec![
            (
                "bdq set 1, paper".to_string(),
                vec![row(5, 0.5), row(10, 0.25)],
            ),
            (
                "bdq set 1, paper".to_string(),
                vec![row(5, 0.1), row(10, 0.75)],
            ),
            ("ma-t set 1, paper".to_string(), vec![row(5, 1.0)]),
        ];
        let c = curves(&runs);
        assert_eq!(c.len(), 3);
        assert_eq!(c[0].group, "bdq set 1, paper");
        assert_eq!((c[0].mission, c[0].runs), (5, 2));
        assert!((c[0].mean_pct - 30.0).abs() < 1e-9);
        assert!((c[0].min_pct - 10.0).abs() < 1e-9 && (c[0].max_pct - 50.0).abs() < 1e-9);
        assert!((c[1].mean_pct - 50.0).abs() < 1e-9);
        assert_eq!(
            (c[2].group.as_str(), c[2].mean_pct),
            ("ma-t set 1, paper", 100.0)
        );
        let fig = chart(&c);
        assert_eq!(fig.xs, vec![5.0, 10.0]);
        assert_eq!(fig.series.len(), 2);
        // MA-T has no point at 10: none is drawn there.
        assert!(fig.ys[1][1].value.is_nan() && fig.ys[1][1].whisker.is_none());
    }

    #[test]
    fn a_directory_without_a_run_is_named_and_nothing_is_written() {
        let tmp = tempfile::tempdir().unwrap();
        let stem = tmp.path().join("curves");
        let nope = tmp.path().join("nope").display().to_string();
        let e = format!("{:#}", write(&stem, &[format!("B={nope}")]).unwrap_err());
        assert!(e.contains("nope") && e.contains("train.json"), "{e}");
        assert_eq!(
            parse_run_arg(&format!("B={nope}")),
            (Some("B".into()), nope.into())
        );
        let here = tmp.path().display().to_string();
        assert_eq!(parse_run_arg(&here), (None, here.clone().into()));
        assert!(!stem.with_extension("csv").exists());
    }
}
