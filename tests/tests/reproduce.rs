//! `robocluster reproduce` end to end on tiny sizes: every phase runs through the real code
//! paths, the report and every figure exist, and the numbers in the report are those of the
//! per-mission CSVs.
use std::path::Path;
use std::time::Duration;

use robocluster_trainer::eval::MissionRow;
use robocluster_trainer::method::Method;
use robocluster_trainer::protocol::Protocol;
use robocluster_trainer::reproduce::{
    pct, phase_list, reproduce, run, Invocation, ReproducePlan, RoboclusterSizes, Timing, Worker,
};

fn failure_rate_from_csv(path: &Path) -> (usize, usize) {
    let mut rd = csv::Reader::from_path(path).unwrap();
    let rows: Vec<MissionRow> = rd.deserialize().map(|r| r.unwrap()).collect();
    (rows.iter().filter(|r| !r.success).count(), rows.len())
}

#[test]
fn quick_reproduction_on_tiny_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let learner = dir.path().join("tiny.toml");
    std::fs::write(
        &learner,
        "[bdq]\ntrunk = [16]\nvalue_hidden = 8\nbranch_hidden = 8\n\n[multi.agent]\ntrunk = [16]\nvalue_hidden = 8\nbranch_hidden = 8\n",
    )
    .unwrap();
    let mut plan = ReproducePlan::quick(7);
    plan.train_missions = 1;
    plan.train_seeds = 1;
    plan.eval_missions = 4;
    plan.static_missions = 2;
    plan.static_passes = 1;
    plan.sweep_wh = vec![300.0, 325.0];
    plan.sweep_missions = 3;
    plan.sets = vec![1, 3];
    plan.learner_file = Some(learner);
    plan.calibration_missions = 2;
    plan.robocluster = RoboclusterSizes {
        missions: 1,
        select_missions: 2,
        search_missions: 2,
        pretrain_steps: 5,
    };
    let out = dir.path().join("results");
    let rep = reproduce(&plan, &out, false).unwrap();

    // Both protocols: every learner and set evaluated under each; a robocluster training
    // records the demonstrator its search found, and the report has its section and figure.
    for protocol in Protocol::ALL {
        for m in [Method::Bdq, Method::MaT, Method::MaS] {
            for &set in &plan.sets {
                let n = (rep.evaluations.iter())
                    .filter(|e| e.method == m && e.set == set && e.protocol == protocol)
                    .filter(|e| !e.csv.contains("sweep-"))
                    .count();
                assert_eq!(n, plan.train_seeds, "{m} set {set} {}", protocol.name());
            }
        }
    }
    let record: serde_json::Value = serde_json::from_slice(
        &std::fs::read(out.join("models/robocluster-bdq-set1-seed0/train.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(record["protocol"], "robocluster");
    assert_eq!(record["missions"], 1);
    assert_eq!(
        record["demonstrator"]["policy"]["static"]
            .as_array()
            .map(Vec::len),
        Some(7),
        "the searched action, not `tuned-static`: {}",
        record["demonstrator"]
    );

    let report = std::fs::read_to_string(out.join("REPORT.md")).unwrap();
    for stem in [
        "fig9_iterations",
        "fig10_failure_rate",
        "fig11_battery_sweep",
        "fig12_load",
        "fig13_final_battery",
        "fig10_robocluster",
    ] {
        assert!(out.join(format!("{stem}.svg")).exists(), "{stem}.svg");
        assert!(
            report.contains(&format!("{stem}.png")),
            "the report shows {stem}"
        );
        if robocluster_trainer::plots::FONT_PATHS
            .iter()
            .any(|p| Path::new(p).exists())
        {
            assert!(out.join(format!("{stem}.png")).exists(), "{stem}.png");
        }
    }
    assert!(out.join("summary.json").exists() && out.join("all_missions.csv").exists());
    // Every trained BDQ was exported and its file loads in the firmware.
    assert_eq!(rep.exports.len(), plan.sets.len() * plan.train_seeds);
    for x in &rep.exports {
        robocluster_trainer::policies::FirmwarePolicy::load(&out.join(&x.file)).unwrap();
        assert!(report.contains(&format!("{:.2}", 100.0 * x.branch_agreement)));
    }

    // Every evaluation: its CSV holds the rows, and the report shows the CSV's failure rate.
    for m in Method::ALL {
        assert!(
            rep.evaluations.iter().any(|e| e.method == m),
            "no evaluation of {m}"
        );
    }
    let mut all_rows = 0;
    for e in &rep.evaluations {
        let (failures, n) = failure_rate_from_csv(&out.join(&e.csv));
        all_rows += n;
        let expected = if e.csv.contains("sweep-") {
            plan.sweep_missions
        } else {
            plan.eval_missions
        };
        assert_eq!(n, expected, "{}", e.csv);
        assert_eq!(failures, e.summary.failures, "{}", e.csv);
        let shown = pct(failures as f64 / n as f64);
        assert!(
            report.contains(&shown),
            "{}: {shown} % not in the report",
            e.csv
        );
    }
    let combined = csv::Reader::from_path(out.join("all_missions.csv"))
        .unwrap()
        .records()
        .count();
    assert_eq!(combined, all_rows);

    // Resumable: a second run reuses every phase and renders the same bytes.
    let report_bytes = std::fs::read(out.join("REPORT.md")).unwrap();
    let summary_bytes = std::fs::read(out.join("summary.json")).unwrap();
    let again = run(&plan, &out, Invocation::single(false)).unwrap();
    assert_eq!(again.timing.phases_run, 0);
    assert_eq!(again.timing.phases_reused, phase_list(&plan).len());
    let again_rep = again.reproduction.unwrap();
    let rates = |r: &robocluster_trainer::reproduce::Reproduction| -> Vec<f64> {
        r.evaluations
            .iter()
            .map(|e| e.summary.failure_rate)
            .collect()
    };
    assert_eq!(rates(&rep), rates(&again_rep));
    assert_eq!(std::fs::read(out.join("REPORT.md")).unwrap(), report_bytes);
    assert_eq!(
        std::fs::read(out.join("summary.json")).unwrap(),
        summary_bytes
    );
    // The reused phases bring their recorded times into timing.json.
    let timing: Timing =
        serde_json::from_slice(&std::fs::read(out.join("timing.json")).unwrap()).unwrap();
    assert_eq!(timing.phase_seconds.len(), phase_list(&plan).len());
    assert!(timing.total_phase_seconds() > 0.0);
    assert!(timing.training_seconds(&plan) > 0.0);

    // Two workers, each its share stage by stage, at once: every phase computed once, and a
    // plain `reproduce` on their directory computes nothing and renders the same bytes.
    let shared = dir.path().join("workers");
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..2)
            .map(|index| {
                let (plan, shared) = (&plan, &shared);
                s.spawn(move || {
                    let inv = Invocation {
                        worker: Worker { index, count: 2 },
                        stage: None,
                        wait: Duration::from_secs(600),
                        show: false,
                    };
                    run(plan, shared, inv).unwrap()
                })
            })
            .collect();
        let done: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
        assert!(done.iter().all(|d| d.reproduction.is_none()));
        let computed: usize = done.iter().map(|d| d.timing.phases_run).sum();
        assert_eq!(
            computed,
            phase_list(&plan).len(),
            "each phase computed once"
        );
    });
    let rendered = run(&plan, &shared, Invocation::single(false)).unwrap();
    assert_eq!(rendered.timing.phases_run, 0);
    assert_eq!(
        std::fs::read(shared.join("REPORT.md")).unwrap(),
        report_bytes
    );
    assert_eq!(
        std::fs::read(shared.join("summary.json")).unwrap(),
        summary_bytes
    );
}
