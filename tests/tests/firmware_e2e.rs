//! End to end: a BDQ trained by the trainer library, exported to int8 by the real exporter
//! (`robocluster_trainer::export`), run by the firmware (the `no_std` crate built for the
//! host).
//!
//! The ignored tests are measurements and the fixture generator:
//!
//! ```text
//! ROBOCLUSTER_MODEL=DIR cargo test --release -p robocluster-tests --test firmware_e2e \
//!     -- --ignored --nocapture export_figures       # agreement, file size, closed loop
//! ROBOCLUSTER_MODEL=DIR ... scheme_ablation         # the exporter's choices one by one
//! cargo test -p robocluster-tests --test firmware_e2e -- --ignored regenerate_firmware_fixture
//! ```

use std::path::{Path, PathBuf};

use robocluster_firmware::quant::ActivationWidth;
use robocluster_firmware::{Auctioneer, Scratch};
use robocluster_shared::mission::{Mission, Mode};
use robocluster_shared::observation::{encode, STATE_LEN};
use robocluster_shared::settings::{Settings, TaskSet};
use robocluster_trainer::eval::closed_loop::compare_closed_loop;
use robocluster_trainer::export;
use robocluster_trainer::policies::FirmwarePolicy;
use robocluster_trainer::train::{train_bdq, TrainPlan};

/// Seed of the held-out missions (never a calibration seed).
const HELD_OUT_SEED: u64 = 0x0004_E1D0;

/// Trains a BDQ of the given sizes for `missions` missions of task set 1 into `dir`.
fn train_small(dir: &Path, trunk: &[usize], hidden: usize, missions: usize, seed: u64) {
    let mut plan = TrainPlan::bdq(
        Settings::paper(TaskSet::Set1).validate().unwrap(),
        missions,
        seed,
    );
    plan.bdq.trunk = trunk.to_vec();
    plan.bdq.value_hidden = hidden;
    plan.bdq.branch_hidden = hidden;
    plan.checkpoint_every = missions.max(1);
    train_bdq(&plan, dir, false).unwrap();
}

/// The tiny network: trained for two missions, exported from four calibration missions.
#[test]
fn a_tiny_trained_bdq_exports_and_the_firmware_decides_as_the_exporter() {
    let t0 = std::time::Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("run");
    train_small(&model, &[32], 16, 2, 7);
    let settings = export::training_settings(&model).unwrap();
    assert_eq!(*settings, Settings::paper(TaskSet::Set1));
    let file = dir.path().join("tiny.rcq8");
    let r = export::export_weights(&model, &file, 4, 11, &settings).unwrap();
    println!("{}", r.text());
    assert_eq!(r.file_bytes as u64, std::fs::metadata(&file).unwrap().len());
    assert!(r.file_bytes * 3 < r.float_bytes, "{r:?}");
    assert!(r.calibration_states > 4 * 20, "{}", r.calibration_states);
    assert_eq!(r.agreement.int8_errors, 0);
    assert!(r.branch_agreement > 0.95, "{}", r.branch_agreement);

    // The file on disk, loaded by the firmware, decides the exporter's states exactly as
    // the exporter's own int8 reference did (same digest of every decision).
    let net = robocluster_trainer::policies::BdqPolicy::load_net(&model).unwrap();
    let states = export::calibration_states(&net, &settings, 4, 11).unwrap();
    assert_eq!(states.len(), r.calibration_states);
    let policy = FirmwarePolicy::load(&file).unwrap();
    let again = export::agreement(&net, policy.model(), &states);
    assert_eq!(again, r.agreement);

    // The states file the harness reads, written from those real states, round-trips.
    for name in ["states.txt", "states.f32"] {
        let p = dir.path().join(name);
        export::write_calibration_states(&p, &states).unwrap();
        assert_eq!(export::read_states(&p).unwrap(), states);
    }

    // On the books of a mission, the auctioneer (validate, encode, forward, match) gives
    // what the model gives on the encoded state, and the policy what the auctioneer gives.
    let mut auctioneer = Auctioneer::new(policy.model()).unwrap();
    let mut scratch = Scratch::new();
    let mut m = Mission::new(&settings, 5, Mode::Distributed);
    let mut p = policy.clone();
    let mut auctions = 0;
    while !m.is_done() {
        let book = m.open_auction().clone();
        let out = auctioneer.run(&book).unwrap();
        let mut s = [0f32; STATE_LEN];
        encode(&book, &mut s).unwrap();
        let d = policy.model().forward(&s, &mut scratch).unwrap();
        assert_eq!(out.decision, d);
        assert_eq!(out.action, d.action().unwrap());
        assert_eq!(
            out.allocation,
            robocluster_shared::auction::run_auction(&book, &out.action)
        );
        assert_eq!(
            robocluster_shared::mission::Policy::decide(&mut p, &book),
            out.action
        );
        m.close_auction(&out.action);
        auctions += 1;
    }
    assert!(auctions > 10);
    assert_eq!(p.errors(), 0);
    println!("{:.1} s", t0.elapsed().as_secs_f64());
}

/// Closed loop: the same missions with the float BDQ and with the int8 firmware.
#[test]
fn closed_loop_float_and_int8_on_the_same_missions() {
    let t0 = std::time::Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("run");
    train_small(&model, &[64], 32, 6, 3);
    let settings = Settings::paper(TaskSet::Set1).validate().unwrap();
    let file = dir.path().join("w.rcq8");
    export::export_weights(&model, &file, 20, 1, &settings).unwrap();
    let c = compare_closed_loop(&model, &file, &settings, 8, 0).unwrap();
    println!("{}({:.1} s)", c.text(), t0.elapsed().as_secs_f64());
    assert_eq!(c.firmware_errors, 0);
    assert_eq!(c.float_rows.len(), 8);
    assert_eq!(c.int8_rows.len(), 8);
    assert!(c.auctions > 8 * 20);
    assert!(
        c.shadow_branch_agreement > 0.97,
        "{}",
        c.shadow_branch_agreement
    );
    assert!(c.same_outcome >= 6, "{}", c.same_outcome);

    // The same counts one mission at a time, every book decided alone (the run above steps
    // its missions in lockstep, the float shadow batched).
    use robocluster_shared::mission::Policy;
    let mut int8 = FirmwarePolicy::load(&file).unwrap();
    let mut float = robocluster_trainer::policies::BdqPolicy::load(&model).unwrap();
    let (mut auctions, mut agree) = (0u64, 0u64);
    for i in 0..8 {
        let seed = robocluster_shared::rng::derive_seed(0, i);
        let mut m = Mission::new(&settings, seed, Mode::Distributed);
        while !m.is_done() {
            let book = m.open_auction();
            let (a, f) = (int8.decide(book), float.decide(book));
            auctions += 1;
            agree += a
                .levels()
                .iter()
                .zip(f.levels())
                .filter(|(x, y)| **x == *y)
                .count() as u64;
            m.close_auction(&a);
        }
    }
    assert_eq!(c.auctions, auctions);
    let branch_decisions = (auctions * robocluster_shared::action::DIMS as u64) as f64;
    assert_eq!(c.shadow_branch_agreement, agree as f64 / branch_decisions);
}

/// Faithfulness on a real trained network, over more than 10 000 states of real missions
/// that were not used for calibration.
#[test]
fn int8_agrees_with_the_float_bdq_on_99_percent_of_real_branch_decisions() {
    let t0 = std::time::Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("run");
    train_small(&model, &[64], 32, 20, 3);
    let settings = Settings::paper(TaskSet::Set1).validate().unwrap();
    let file = dir.path().join("w.rcq8");
    let r = export::export_weights(
        &model,
        &file,
        export::DEFAULT_CALIBRATION_MISSIONS,
        export::DEFAULT_CALIBRATION_SEED,
        &settings,
    )
    .unwrap();
    let net = robocluster_trainer::policies::BdqPolicy::load_net(&model).unwrap();
    let held_out = export::calibration_states(&net, &settings, 200, HELD_OUT_SEED).unwrap();
    let policy = FirmwarePolicy::load(&file).unwrap();
    let a = export::agreement(&net, policy.model(), &held_out);
    println!(
        "calibration: {} states, {:.4} of branch decisions, {:.4} of states; held out: {} \
         states, {:.4} of branch decisions ({} / {}), {:.4} of states, per branch {:?}, \
         relative regret {:.2e}; file {} bytes ({:.1} s)",
        r.calibration_states,
        r.branch_agreement,
        r.all_branch_agreement,
        a.states,
        a.branch_agreement,
        a.branch_agree,
        a.branch_decisions,
        a.all_branch_agreement,
        a.per_branch,
        a.relative_regret,
        r.file_bytes,
        t0.elapsed().as_secs_f64()
    );
    assert!(a.states >= 10_000, "{}", a.states);
    assert_eq!(a.int8_errors, 0);
    assert!(a.branch_agreement >= 0.99, "{}", a.branch_agreement);
    assert!(r.branch_agreement >= 0.99, "{}", r.branch_agreement);
}

/// Writes the firmware's fixture: a tiny BDQ trained by the trainer, exported by the real
/// exporter (`tiny16.rcq8`), and 48 states of real missions (`firmware/tests/data/`). The firmware's
/// `tests/auctioneer.rs` asserts digests of both: regenerate them after running this.
#[test]
#[ignore = "writes firmware/tests/data; run by hand"]
fn regenerate_firmware_fixture() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../firmware/tests/data");
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("run");
    train_small(&model, &[32], 16, 3, 2022);
    let settings = Settings::paper(TaskSet::Set1).validate().unwrap();
    // `tiny.rcq8` was written by this test with format version 1 (int8 heads) and is kept as
    // the firmware's compatibility fixture; the current exporter writes `tiny16.rcq8`.
    let r = export::export_weights(&model, &data.join("tiny16.rcq8"), 8, 2022, &settings).unwrap();
    println!("{}", r.text());
    let net = robocluster_trainer::policies::BdqPolicy::load_net(&model).unwrap();
    let states = export::calibration_states(&net, &settings, 1, 99).unwrap();
    let states: Vec<export::State> = states
        .iter()
        .step_by(states.len() / 48)
        .take(48)
        .copied()
        .collect();
    export::write_calibration_states(&data.join("tiny_states.txt"), &states).unwrap();
}

/// Export figures of a trained model: `ROBOCLUSTER_MODEL=DIR` (a training directory),
/// optional `ROBOCLUSTER_CALIBRATION_MISSIONS` (default 200) and
/// `ROBOCLUSTER_CLOSED_LOOP_MISSIONS` (default 0: skip).
#[test]
#[ignore = "a measurement on a trained model: ROBOCLUSTER_MODEL=DIR, run in release"]
fn export_figures() {
    let Some(dir) = std::env::var_os("ROBOCLUSTER_MODEL").map(PathBuf::from) else {
        eprintln!("ROBOCLUSTER_MODEL is not set");
        return;
    };
    let env = |k: &str, d: usize| {
        std::env::var(k)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(d)
    };
    let missions = env("ROBOCLUSTER_CALIBRATION_MISSIONS", 200);
    let settings = export::training_settings(&dir).unwrap();
    let out = std::env::temp_dir().join(format!("export-figures-{}.rcq8", std::process::id()));
    let t = std::time::Instant::now();
    let r = export::export_weights(
        &dir,
        &out,
        missions,
        export::DEFAULT_CALIBRATION_SEED,
        &settings,
    )
    .unwrap();
    println!("{}({:.1} s)", r.text(), t.elapsed().as_secs_f64());
    println!("per branch {:?}", r.agreement.per_branch);
    let net = robocluster_trainer::policies::BdqPolicy::load_net(&dir).unwrap();
    let held = export::calibration_states(&net, &settings, missions, HELD_OUT_SEED).unwrap();
    let policy = FirmwarePolicy::load(&out).unwrap();
    let a = export::agreement(&net, policy.model(), &held);
    println!(
        "held out: {} states, {:.4} of branch decisions, {:.4} of states, per branch {:?}",
        a.states, a.branch_agreement, a.all_branch_agreement, a.per_branch
    );
    let closed = env("ROBOCLUSTER_CLOSED_LOOP_MISSIONS", 0);
    if closed > 0 {
        let t = std::time::Instant::now();
        let c = compare_closed_loop(&dir, &out, &settings, closed, 0).unwrap();
        println!("{}({:.1} s)", c.text(), t.elapsed().as_secs_f64());
    }
    let _ = std::fs::remove_file(out);
}

/// The exporter's choices one by one, on a trained model (`ROBOCLUSTER_MODEL=DIR`).
#[test]
#[ignore = "a measurement on a trained model: ROBOCLUSTER_MODEL=DIR, run in release"]
fn scheme_ablation() {
    let Some(dir) = std::env::var_os("ROBOCLUSTER_MODEL").map(PathBuf::from) else {
        eprintln!("ROBOCLUSTER_MODEL is not set");
        return;
    };
    let settings = export::training_settings(&dir).unwrap();
    let net = robocluster_trainer::policies::BdqPolicy::load_net(&dir).unwrap();
    let states =
        export::calibration_states(&net, &settings, 200, export::DEFAULT_CALIBRATION_SEED).unwrap();
    let held = export::calibration_states(&net, &settings, 200, HELD_OUT_SEED).unwrap();
    let plain = export::Scheme::PLAIN;
    let int8 = export::Scheme::INT8;
    let gptq = export::Scheme {
        gptq: true,
        act_order: true,
        ..plain
    };
    let corrected = export::Scheme {
        bias_correction: true,
        ..gptq
    };
    let equalized = export::Scheme {
        center_advantages: false,
        ..int8
    };
    let wide = export::Scheme {
        head_activations: ActivationWidth::I16,
        ..int8
    };
    for (name, scheme) in [
        ("plain (round to nearest, max ranges)", plain),
        ("+ GPTQ rounding", gptq),
        ("+ bias correction", corrected),
        ("+ cross-layer equalization", equalized),
        ("+ centred advantages (the best int8)", int8),
        ("+ 16x8 heads", wide),
        (
            "+ no equalization of the heads (default)",
            export::Scheme::default(),
        ),
    ] {
        let q = export::quantize_net(&net, &states, &scheme)
            .unwrap()
            .encode()
            .unwrap();
        let m = export::load_firmware_model(&q).unwrap();
        let a = export::agreement(&net, &m, &states);
        let h = export::agreement(&net, &m, &held);
        println!(
            "{name}: calibration {:.4} / {:.4}, held out {:.4} / {:.4} ({} states)",
            a.branch_agreement,
            a.all_branch_agreement,
            h.branch_agreement,
            h.all_branch_agreement,
            h.states
        );
    }
}
