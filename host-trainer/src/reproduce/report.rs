//! The report of a reproduction: `REPORT.md`, its figures (PNG and SVG), `summary.json` and
//! every mission's row in `all_missions.csv`, all from the [`Reproduction`].

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};

use super::{paper, Evaluated, Reproduction, TrainJob};
use crate::train::LearnerKind;
use crate::eval::Summary;
use crate::fsutil::write_atomic;
use crate::method::Method;
use crate::plots::{bar_chart, line_chart, Bar, BarChart, LineChart};
use crate::protocol::Protocol;
use robocluster_shared::task::TaskType;

/// The evaluations of the main comparison (325 Wh and Local's 3250 Wh, no sweep, learners of
/// the paper protocol), grouped by (method, set): learned methods have one entry per
/// training seed.
fn main_table(rep: &Reproduction) -> Table<'_> {
    protocol_table(rep, Protocol::Paper)
}

/// The evaluations at 325 Wh (and Local's 3250 Wh) of every method that is not learned, and
/// of the learners trained under `protocol`, grouped as [`main_table`] groups them.
fn protocol_table(rep: &Reproduction, protocol: Protocol) -> Table<'_> {
    let mut t: Table<'_> = BTreeMap::new();
    for e in &rep.evaluations {
        if e.csv.contains("sweep-") || e.protocol != protocol && e.train_seed.is_some() {
            continue;
        }
        t.entry((e.method, e.set)).or_default().push(e);
    }
    t
}

fn mean_sd(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let m = xs.iter().sum::<f64>() / n;
    let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0).max(1.0);
    (m, if xs.len() > 1 { v.sqrt() } else { 0.0 })
}

/// Format a percentage as the report does (one decimal).
pub fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

/// The evaluations of the report, by (method, task set), methods in the report's order.
type Table<'a> = BTreeMap<(Method, u8), Vec<&'a Evaluated>>;

/// A per-method figure of the report: a Markdown table with a row per method (in
/// [`Method::ALL`], skipping methods without any evaluation) whose cells `cell` writes, one
/// per set, each returning its bar; and the bar chart of those bars. `header` gives a set's
/// header cells, `rule` their separator cells.
fn method_figure(
    r: &mut String,
    (table, sets): (&Table<'_>, &[u8]),
    (title, y_label): (&str, &str),
    (header, rule): (fn(u8) -> String, &str),
    mut cell: impl FnMut(&mut String, Option<&Vec<&Evaluated>>) -> Result<Option<Bar>>,
) -> Result<BarChart> {
    write!(r, "| method |")?;
    for &s in sets {
        r.push_str(&header(s));
    }
    writeln!(r)?;
    writeln!(r, "|---|{}", rule.repeat(sets.len()))?;
    let mut chart = BarChart {
        title: title.into(),
        y_label: y_label.into(),
        groups: sets.iter().map(|s| format!("set {s}")).collect(),
        series: vec![],
        bars: vec![],
        rate: false,
    };
    for m in Method::ALL {
        let cells: Vec<Option<&Vec<&Evaluated>>> =
            sets.iter().map(|&s| table.get(&(m, s))).collect();
        if cells.iter().all(Option::is_none) {
            continue;
        }
        write!(r, "| {} |", m.label())?;
        let mut bars = vec![];
        for c in cells {
            bars.push(cell(r, c)?);
        }
        writeln!(r)?;
        chart.series.push(m.label().into());
        chart.bars.push(bars);
    }
    Ok(chart)
}

/// What the report's sections read: the run, its main comparison, the sets, the directory
/// the figures go to.
struct Ctx<'a> {
    rep: &'a Reproduction,
    table: Table<'a>,
    sets: &'a [u8],
    out: &'a Path,
}

/// Writes the report of `rep` into `out`: `REPORT.md` section by section (one function per
/// figure or table), its figures, `summary.json` and `all_missions.csv`.
pub(super) fn write_report(out: &Path, rep: &Reproduction) -> Result<()> {
    let cx = Ctx {
        rep,
        table: main_table(rep),
        sets: &rep.plan.sets,
        out,
    };
    let mut r = String::new();
    header(&mut r, rep)?;
    fig10(&mut r, &cx)?;
    min_mean_max(&mut r, &cx, &FIG9)?;
    min_mean_max(&mut r, &cx, &FIG13)?;
    fig12(&mut r, &cx)?;
    table_ix(&mut r, &cx)?;
    fig11(&mut r, &cx)?;
    beyond_the_paper(&mut r, &cx)?;
    writeln!(r, "## Where we differ from the paper\n")?;
    for line in differences(rep, &cx.table) {
        writeln!(r, "- {line}")?;
    }
    writeln!(r, "\nEvery number above comes from `summary.json` and the per-mission CSVs in `missions/` of this directory; `all_missions.csv` holds every row with its phase.")?;
    write_atomic(&out.join("REPORT.md"), r.as_bytes())?;
    write_atomic(&out.join("summary.json"), &serde_json::to_vec_pretty(rep)?)?;
    write_all_missions(out, rep)?;
    Ok(())
}

/// The run: version, seeds, sizes.
fn header(r: &mut String, rep: &Reproduction) -> Result<()> {
    let p = &rep.plan;
    writeln!(
        r,
        "# robocluster: reproduction of Gautier et al. (T-ASE 2022), section VI\n"
    )?;
    writeln!(r, "- robocluster {} ; seed {} ; training: {} missions (paper protocol) x {} seeds per learner, set and protocol ; protocols: {} ; evaluation: {} missions per method and set ; sweep: {} missions per point", p.version, p.seed, p.train_missions, p.train_seeds, p.protocols.iter().map(|x| x.name()).collect::<Vec<_>>().join(", "), p.eval_missions, p.sweep_missions)?;
    writeln!(r, "- evaluation missions of set s at battery b are seeded `derive_seed(derive_seed({}, s), bits(b))`, mission i with `derive_seed(that, i)`: every method meets the same missions", p.seed)?;
    writeln!(r, "- training seed k of a learner: `derive_seed({}, 1000 + k)`; static search on seeds tagged `SEARCH_SEED_TAG` (never evaluation seeds)", p.seed)?;
    writeln!(r, "- wall times: `timing.json` (each phase's recorded time; kept out of this report and `summary.json`, which depend on the results only, so a run shared by several workers renders the same bytes)")?;
    writeln!(r, "- settings: the paper's (Table VI, VIII) and docs/model.md's choices; `robocluster config --default --set N` prints them")?;
    if let Some(f) = &p.learner_file {
        writeln!(r, "- learner file: `{}`, applied to every training on top of its protocol, as `train --learner` applies it (a value it sets holds over the protocol's)", f.display())?;
    }
    writeln!(r)?;
    writeln!(r, "Learned methods are shown as the mean over training seeds, with the standard deviation across seeds after `±`; each seed's own evaluation is in `summary.json` and `missions/`.\n")?;
    Ok(())
}

/// The failure rates of a cell's evaluations, one per training seed, with their mean,
/// standard deviation, minimum and maximum.
struct SeedRates {
    rates: Vec<f64>,
    mean: f64,
    sd: f64,
    lo: f64,
    hi: f64,
}

impl SeedRates {
    fn of(es: &[&Evaluated]) -> Self {
        let rates: Vec<f64> = es.iter().map(|e| e.summary.failure_rate).collect();
        let (mean, sd) = mean_sd(&rates);
        let lo = rates.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = rates.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        SeedRates {
            rates,
            mean,
            sd,
            lo,
            hi,
        }
    }
}

/// A failure-rate cell of Fig. 10: one evaluation with its 95 % interval, or the mean and
/// deviation over training seeds (whiskers: min-max over the seeds).
fn failure_cell(r: &mut String, c: Option<&Vec<&Evaluated>>) -> Result<Option<Bar>> {
    Ok(match c {
        None => {
            write!(r, " — |")?;
            None
        }
        Some(es) if es.len() == 1 => {
            let s = &es[0].summary;
            let [lo, hi] = s.failure_rate_ci95;
            write!(r, " {} ({}-{}) |", pct(s.failure_rate), pct(lo), pct(hi))?;
            Some(Bar {
                value: 100.0 * s.failure_rate,
                whisker: Some((100.0 * lo, 100.0 * hi)),
            })
        }
        Some(es) => {
            let SeedRates {
                rates,
                mean,
                sd,
                lo,
                hi,
            } = SeedRates::of(es);
            let each: Vec<String> = rates.iter().map(|x| pct(*x)).collect();
            write!(
                r,
                " {} ± {} (seeds {}) |",
                pct(mean),
                pct(sd),
                each.join(", ")
            )?;
            Some(Bar {
                value: 100.0 * mean,
                whisker: Some((100.0 * lo, 100.0 * hi)),
            })
        }
    })
}

/// Fig. 10: failure rate per method and set.
fn fig10(r: &mut String, cx: &Ctx<'_>) -> Result<()> {
    writeln!(
        r,
        "## Fig. 10: failure rate (%) per method and set, 95 % Wilson interval\n"
    )?;
    let mut chart = method_figure(
        r,
        (&cx.table, cx.sets),
        ("Fig. 10: failure rate", "failure rate (%)"),
        (|s| format!(" set {s} |"), "---|"),
        failure_cell,
    )?;
    chart.rate = true;
    writeln!(r, "\nThe paper: {}.\n", paper::FAILURE_TEXT)?;
    writeln!(
        r,
        "Learned methods' whiskers in the figure span the training seeds (min-max).\n"
    )?;
    writeln!(r, "![Fig. 10](fig10_failure_rate.png)\n")?;
    bar_chart(&cx.out.join("fig10_failure_rate"), &chart)?;
    Ok(())
}

/// A figure of the min / mean / max of a quantity over successful missions.
struct MinMeanMax {
    title: &'static str,
    fig: &'static str,
    stem: &'static str,
    unit: &'static str,
    pick: fn(&Summary) -> (f64, f64, f64),
}

/// Fig. 9: iterations to complete a mission.
const FIG9: MinMeanMax = MinMeanMax {
    title: "Fig. 9: iterations to complete a mission (successful missions)",
    fig: "Fig. 9: completion iterations",
    stem: "fig9_iterations",
    unit: "iterations",
    pick: |s| (s.iterations.min, s.iterations.mean, s.iterations.max),
};

/// Fig. 13: final battery per USV.
const FIG13: MinMeanMax = MinMeanMax {
    title: "Fig. 13: final battery per USV after successful missions, Wh",
    fig: "Fig. 13: final battery",
    stem: "fig13_final_battery",
    unit: "Wh",
    pick: |s| {
        let b = &s.final_battery_wh;
        (b.min, b.mean, b.max)
    },
};

/// The evaluations of a cell with at least one successful mission.
fn succeeded<'a>(c: Option<&'a Vec<&'a Evaluated>>) -> Vec<&'a Evaluated> {
    c.map(|es| {
        es.iter()
            .copied()
            .filter(|e| e.summary.failures < e.summary.missions)
            .collect()
    })
    .unwrap_or_default()
}

/// Figs. 9 and 13: min / mean / max per method and set, over successful missions.
fn min_mean_max(r: &mut String, cx: &Ctx<'_>, f: &MinMeanMax) -> Result<()> {
    writeln!(r, "## {}\n", f.title)?;
    let chart = method_figure(
        r,
        (&cx.table, cx.sets),
        (f.fig, f.unit),
        (|s| format!(" set {s} (min / mean / max) |"), "---|"),
        |r, c| {
            let ok = succeeded(c);
            if ok.is_empty() {
                write!(r, " — |")?;
                return Ok(None);
            }
            let v: Vec<(f64, f64, f64)> = ok.iter().map(|e| (f.pick)(&e.summary)).collect();
            let lo = v.iter().map(|x| x.0).fold(f64::INFINITY, f64::min);
            let mean = v.iter().map(|x| x.1).sum::<f64>() / v.len() as f64;
            let hi = v.iter().map(|x| x.2).fold(f64::NEG_INFINITY, f64::max);
            write!(r, " {lo:.1} / {mean:.1} / {hi:.1} |")?;
            Ok(Some(Bar {
                value: mean,
                whisker: Some((lo, hi)),
            }))
        },
    )?;
    writeln!(r, "\n![{}]({}.png)\n", f.fig, f.stem)?;
    bar_chart(&cx.out.join(f.stem), &chart)?;
    Ok(())
}

/// Fig. 12: mean CPU and memory load of the fleet.
fn fig12(r: &mut String, cx: &Ctx<'_>) -> Result<()> {
    writeln!(r, "## Fig. 12: mean CPU and memory load of the fleet (%)\n")?;
    let mut chart = method_figure(
        r,
        (&cx.table, cx.sets),
        ("Fig. 12: mean CPU load", "CPU load (%)"),
        (|s| format!(" set {s} CPU | set {s} memory |"), "---|---|"),
        |r, c| {
            let Some(es) = c else {
                write!(r, " — | — |")?;
                return Ok(None);
            };
            let n = es.len() as f64;
            let cpu = es.iter().map(|e| e.summary.mean_cpu_load).sum::<f64>() / n;
            let mem = es.iter().map(|e| e.summary.mean_memory_load).sum::<f64>() / n;
            write!(r, " {} | {} |", pct(cpu), pct(mem))?;
            Ok(Some(Bar {
                value: 100.0 * cpu,
                whisker: None,
            }))
        },
    )?;
    chart.rate = true;
    writeln!(r, "\n![Fig. 12](fig12_load.png)\n")?;
    bar_chart(&cx.out.join("fig12_load"), &chart)?;
    Ok(())
}

/// The paper's Table IX rows of task set `s`.
fn paper_table_ix(s: u8) -> &'static [(Method, [f64; 5])] {
    match s {
        1 => &paper::TABLE_IX_SET1,
        2 => &paper::TABLE_IX_SET2,
        _ => &paper::TABLE_IX_SET3,
    }
}

/// Table IX: tasks executed per mission, ours beside the paper's.
fn table_ix(r: &mut String, cx: &Ctx<'_>) -> Result<()> {
    writeln!(
        r,
        "## Table IX: tasks executed per mission (successful missions; paper in brackets)\n"
    )?;
    let names = TaskType::ALL.map(|t| t.name().replace('_', " "));
    for &s in cx.sets {
        writeln!(r, "Set {s}:\n")?;
        writeln!(r, "| method | {} |", names.join(" | "))?;
        writeln!(r, "|---|{}", "---|".repeat(TaskType::COUNT))?;
        for m in Method::ALL {
            let Some(es) = cx.table.get(&(m, s)) else {
                continue;
            };
            let ok = succeeded(Some(es));
            write!(r, "| {} |", m.label())?;
            let paper_row = paper_table_ix(s).iter().find(|(n, _)| *n == m);
            for k in 0..TaskType::COUNT {
                let ours = if ok.is_empty() {
                    "—".to_string()
                } else {
                    let total: f64 = ok
                        .iter()
                        .map(|e| e.summary.tasks_per_type.as_array()[k])
                        .sum();
                    format!("{:.1}", total / ok.len() as f64)
                };
                match paper_row {
                    Some((_, v)) => write!(r, " {ours} ({:.1}) |", v[k])?,
                    None => write!(r, " {ours} |")?,
                }
            }
            writeln!(r)?;
        }
        writeln!(r)?;
    }
    Ok(())
}

/// Fig. 11: failure rate against the initial battery, set 1.
fn fig11(r: &mut String, cx: &Ctx<'_>) -> Result<()> {
    let p = &cx.rep.plan;
    let sweep: Vec<&Evaluated> = (cx.rep.evaluations.iter())
        .filter(|e| e.csv.contains("sweep-"))
        .collect();
    if sweep.is_empty() {
        return Ok(());
    }
    writeln!(
        r,
        "## Fig. 11: failure rate (%) against initial battery, set 1\n"
    )?;
    let whs: Vec<String> = p.sweep_wh.iter().map(|w| format!("{w:.0}")).collect();
    writeln!(r, "| battery (Wh) | {} |", whs.join(" | "))?;
    writeln!(r, "|---|{}", "---|".repeat(p.sweep_wh.len()))?;
    let mut lines = LineChart {
        title: "Fig. 11: failure rate against initial battery (set 1)".into(),
        x_label: "initial battery (Wh)".into(),
        y_label: "failure rate (%)".into(),
        xs: p.sweep_wh.clone(),
        series: vec![],
        ys: vec![],
        rate: true,
    };
    for m in [Method::Market, Method::Bdq] {
        let pts: Vec<&Evaluated> = (p.sweep_wh.iter())
            .filter_map(|w| {
                let at = |e: &&&Evaluated| e.method == m && e.battery_wh == *w;
                sweep.iter().find(at).copied()
            })
            .collect();
        if pts.len() != p.sweep_wh.len() {
            continue;
        }
        let rates: Vec<String> = pts.iter().map(|e| pct(e.summary.failure_rate)).collect();
        writeln!(r, "| {} | {} |", m.label(), rates.join(" | "))?;
        lines.series.push(m.label().into());
        lines
            .ys
            .push(pts.iter().map(|e| rate_bar(&e.summary)).collect());
    }
    writeln!(
        r,
        "\nBDQ is training seed 0 of set 1. ![Fig. 11](fig11_battery_sweep.png)\n"
    )?;
    line_chart(&cx.out.join("fig11_battery_sweep"), &lines)?;
    Ok(())
}

/// A failure rate in percent with its 95 % interval as whiskers.
fn rate_bar(s: &Summary) -> Bar {
    let [lo, hi] = s.failure_rate_ci95;
    Bar {
        value: 100.0 * s.failure_rate,
        whisker: Some((100.0 * lo, 100.0 * hi)),
    }
}

/// Beyond the paper: the tuned static rule, the int8 firmware, the training time.
fn beyond_the_paper(r: &mut String, cx: &Ctx<'_>) -> Result<()> {
    let rep = cx.rep;
    writeln!(r, "## Beyond the paper\n")?;
    writeln!(r, "### The best static rule\n")?;
    writeln!(r, "Coordinate descent over the 1 166 886-point action grid, on training seeds only ({} missions per trial), then evaluated on the evaluation seeds (row \"Tuned static\" above):\n", rep.plan.static_missions)?;
    for (set, levels) in &rep.static_actions {
        writeln!(r, "- set {set}: levels {:?} (moving threshold {:.0} %, static threshold {:.0} %, keep exploration {}, search {}, rescue {}, path planning {}, merging {})", levels, 10.0 * levels[0] as f64, 10.0 * levels[1] as f64, keep(levels[2], 6), keep(levels[3], 6), keep(levels[4], 6), keep(levels[5], 6), keep(levels[6], 5))?;
    }
    writeln!(r)?;
    robocluster_protocol(r, cx)?;
    firmware_table(r, rep)?;
    Ok(())
}

/// Issue 15's goal: every training seed fails at most this share of missions more than the
/// tuned static rule (1 point) ...
const GOAL_ABOVE_RULE: f64 = 0.01;

/// ... and the seeds' failure rates span at most this (5 points).
const GOAL_SPREAD: f64 = 0.05;

/// The learners of the `robocluster` protocol beside the tuned static rule and Market, and
/// issue 15's goal per learner and set.
fn robocluster_protocol(r: &mut String, cx: &Ctx<'_>) -> Result<()> {
    let p = &cx.rep.plan;
    if !p.protocols.contains(&Protocol::Robocluster) {
        return Ok(());
    }
    writeln!(r, "### The learners under the `robocluster` protocol (issue 15)\n")?;
    writeln!(r, "{} Issue 15's goal: each learner fails at most the tuned static rule plus 1 point on every set, with a spread over the training seeds (max - min) of at most 5 points. Failure rate (%):\n", robocluster_recipe(p, cx.sets.first().copied().unwrap_or(1))?)?;
    let mut table = protocol_table(cx.rep, Protocol::Robocluster);
    table.retain(|(m, _), _| {
        matches!(m, Method::Market | Method::Static | Method::Bdq | Method::MaT | Method::MaS)
    });
    let mut chart = method_figure(
        r,
        (&table, cx.sets),
        ("Failure rate, robocluster protocol", "failure rate (%)"),
        (|s| format!(" set {s} |"), "---|"),
        failure_cell,
    )?;
    chart.rate = true;
    writeln!(r, "\n![robocluster protocol](fig10_robocluster.png)\n")?;
    bar_chart(&cx.out.join("fig10_robocluster"), &chart)?;
    writeln!(r, "| set | learner | seeds | failure: mean (min-max) | spread | tuned static | goal |")?;
    writeln!(r, "|---|---|---|---|---|---|---|")?;
    for &set in cx.sets {
        let rule = table.get(&(Method::Static, set)).and_then(|es| es.first());
        for m in [Method::Bdq, Method::MaT, Method::MaS] {
            let Some(es) = table.get(&(m, set)) else {
                continue;
            };
            let SeedRates {
                rates,
                mean,
                lo,
                hi,
                ..
            } = SeedRates::of(es);
            let goal = rule.map_or("-", |e| {
                let met = hi <= e.summary.failure_rate + GOAL_ABOVE_RULE + 1e-12
                    && hi - lo <= GOAL_SPREAD + 1e-12;
                if met {
                    "met"
                } else {
                    "missed"
                }
            });
            let rule = rule.map_or("-".into(), |e| pct(e.summary.failure_rate));
            writeln!(r, "| {set} | {} | {} | {} ({}-{}) | {} | {rule} | {goal} |", m.label(), rates.len(), pct(mean), pct(lo), pct(hi), pct(hi - lo))?;
        }
    }
    writeln!(r)?;
    Ok(())
}

/// How the `robocluster` trainings of `p` were made, read off a training's own plan (BDQ's
/// first seed on `set`; MA-T's and MA-S's sub-agents get the same settings), so that a
/// learner file's values are the ones stated.
fn robocluster_recipe(p: &super::ReproducePlan, set: u8) -> Result<String> {
    let tp = p.train_plan(TrainJob {
        set,
        learner: LearnerKind::Bdq,
        seed: 0,
        protocol: Protocol::Robocluster,
    })?;
    Ok(format!("Each learner trained as `train --protocol robocluster` does ({} training missions; its demonstrator, the best fixed action of a coordinate descent on the training seed's own missions at {} missions per trial; {} pre-training steps; one learning step per {} auctions; model selection on {} training-side missions), with the training seeds above, then evaluated on the evaluation missions.", tp.missions, p.robocluster.search_missions, tp.bdq.demo.pretrain_steps, tp.bdq.train_every, tp.selection.missions))
}

/// The int8 exports beside their float networks.
fn firmware_table(r: &mut String, rep: &Reproduction) -> Result<()> {
    if rep.exports.is_empty() {
        return Ok(());
    }
    writeln!(r, "### The int8 firmware auctioneer\n")?;
    writeln!(r, "Each BDQ exported by `export-weights` (int8 weights per output channel, int32 biases, int16 activations in the heads, fixed-point requantization; calibrated on its own missions, seed {:#x}), then run by the `no_std` firmware crate (host build) on the evaluation seeds: row \"BDQ int8 (firmware)\" in Fig. 10.\n", crate::export::DEFAULT_CALIBRATION_SEED)?;
    writeln!(r, "| set | training seed | file (bytes) | float (bytes) | calibration states | branch agreement (%) | all 7 branches (%) | failure float (%) | failure int8 (%) |")?;
    writeln!(r, "|---|---|---|---|---|---|---|---|---|")?;
    let failure = |method: Method, set: u8, k: usize| {
        (rep.evaluations.iter())
            .find(|e| {
                e.method == method
                    && e.set == set
                    && e.train_seed == Some(k)
                    && e.protocol == Protocol::Paper
                    && !e.csv.contains("sweep-")
            })
            .map_or("-".to_string(), |e| pct(e.summary.failure_rate))
    };
    for x in &rep.exports {
        writeln!(
            r,
            "| {} | {} | {} | {} | {} | {:.2} | {:.2} | {} | {} |",
            x.set,
            x.train_seed,
            x.file_bytes,
            x.float_bytes,
            x.calibration_states,
            100.0 * x.branch_agreement,
            100.0 * x.all_branch_agreement,
            failure(Method::Bdq, x.set, x.train_seed),
            failure(Method::Firmware, x.set, x.train_seed)
        )?;
    }
    writeln!(r)?;
    Ok(())
}

fn keep(level: u8, top: u8) -> String {
    if level == top {
        "all".into()
    } else {
        format!("<= {level}")
    }
}

fn mean_rate(table: &Table<'_>, method: Method, set: u8) -> Option<f64> {
    let es = table.get(&(method, set))?;
    Some(es.iter().map(|e| e.summary.failure_rate).sum::<f64>() / es.len() as f64)
}

/// Statements comparing our numbers with the paper's, generated from the numbers.
fn differences(rep: &Reproduction, table: &Table<'_>) -> Vec<String> {
    let mut d = Vec::new();
    for &s in &rep.plan.sets {
        if let Some(m) = mean_rate(table, Method::Market, s) {
            let verdict = if (0.69..=0.78).contains(&m) {
                "inside"
            } else if m < 0.69 {
                "below"
            } else {
                "above"
            };
            d.push(format!(
                "Market fails {} % of missions on set {s}, {verdict} the paper's 69-78 %.",
                pct(m)
            ));
        }
        if let (Some(b), Some(m)) = (
            mean_rate(table, Method::Bdq, s),
            mean_rate(table, Method::Market, s),
        ) {
            if b < m {
                d.push(format!("BDQ ({} %) fails fewer missions than Market ({} %) on set {s}, as in the paper{}.", pct(b), pct(m), if b > 0.0 { format!(" (ratio {:.1}x)", m / b) } else { String::new() }));
            } else {
                d.push(format!("BDQ ({} %) does NOT fail fewer missions than Market ({} %) on set {s}: the paper's central result does not hold here with {} training missions.", pct(b), pct(m), rep.plan.train_missions));
            }
        }
        if let (Some(st), Some(b)) = (
            mean_rate(table, Method::Static, s),
            mean_rate(table, Method::Bdq, s),
        ) {
            let who = if st <= b {
                "beats or matches"
            } else {
                "is beaten by"
            };
            d.push(format!(
                "The tuned static rule ({} %) {who} BDQ ({} %) on set {s}.",
                pct(st),
                pct(b)
            ));
        }
        if let (Some(a), Some(t)) = (
            mean_rate(table, Method::MaS, s),
            mean_rate(table, Method::MaT, s),
        ) {
            d.push(format!(
                "MA-S fails {} % and MA-T {} % on set {s} (the paper: MA-S the worst learner).",
                pct(a),
                pct(t)
            ));
        }
        if let (Some(q), Some(b)) = (
            mean_rate(table, Method::Firmware, s),
            mean_rate(table, Method::Bdq, s),
        ) {
            d.push(format!(
                "Beyond the paper: the int8 firmware auctioneer fails {} % on set {s}, its float BDQ {} % ({:+.1} percentage points).",
                pct(q),
                pct(b),
                100.0 * (q - b)
            ));
        }
        if let Some(l) = mean_rate(table, Method::Local, s) {
            d.push(format!(
                "Local at 325 Wh fails {} % on set {s} (the paper: every mission).",
                pct(l)
            ));
        }
    }
    d
}

fn write_all_missions(out: &Path, rep: &Reproduction) -> Result<()> {
    crate::fsutil::write_atomic_with(&out.join("all_missions.csv"), |f| {
        let mut w = csv::Writer::from_writer(f);
        let mut header_done = false;
        for e in &rep.evaluations {
            let mut rd = csv::Reader::from_path(out.join(&e.csv))
                .with_context(|| format!("reading {}", e.csv))?;
            if !header_done {
                let mut h = csv::StringRecord::from(vec![
                    "phase",
                    "method",
                    "set",
                    "battery_wh",
                    "train_seed",
                ]);
                h.extend(rd.headers()?.iter());
                w.write_record(&h)?;
                header_done = true;
            }
            let phase = e
                .csv
                .trim_start_matches("missions/")
                .trim_end_matches(".csv");
            let seed = e.train_seed.map(|k| k.to_string()).unwrap_or_default();
            for rec in rd.records() {
                let rec = rec?;
                let mut out_rec = csv::StringRecord::from(vec![
                    phase.to_string(),
                    e.method.name().to_string(),
                    e.set.to_string(),
                    e.battery_wh.to_string(),
                    seed.clone(),
                ]);
                out_rec.extend(rec.iter());
                w.write_record(&out_rec)?;
            }
        }
        w.flush()?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reproduce::ReproducePlan;

    /// The report states the `robocluster` trainings' settings as they were run: the
    /// protocol's, or a learner file's where it sets them (`--learner`, named in the header).
    #[test]
    fn the_report_states_a_learner_files_learning_period() {
        let mut plan = ReproducePlan::full(0);
        let own = robocluster_recipe(&plan, 1).unwrap();
        assert!(own.contains("one learning step per 4 auctions"), "{own}");
        assert!(own.contains("(200 training missions;"), "{own}");

        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("every-auction.toml");
        std::fs::write(&file, "[bdq]\ntrain_every = 1\n[multi.agent]\ntrain_every = 1\n").unwrap();
        plan.learner_file = Some(file.clone());
        let filed = robocluster_recipe(&plan, 1).unwrap();
        assert!(filed.contains("one learning step per 1 auctions"), "{filed}");
        let rep = Reproduction {
            plan,
            evaluations: Vec::new(),
            exports: Vec::new(),
            static_actions: BTreeMap::new(),
        };
        let mut head = String::new();
        header(&mut head, &rep).unwrap();
        assert!(head.contains(&format!("- learner file: `{}`", file.display())), "{head}");
    }
}
