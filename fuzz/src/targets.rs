//! The bodies of the three fuzz targets. Each takes any bytes and must never panic: every
//! check below is an `assert!`, so a violated invariant is a crash too.

use std::sync::{Mutex, OnceLock};

use robocluster_firmware::format::{self, CRC_LEN, HEADER_LEN, MIN_VERSION, VERSION};
use robocluster_firmware::Topology;
use robocluster_firmware::{AuctionError, Auctioneer, Decision, ForwardError, Model, Scratch};
use robocluster_shared::action::DIMS;
use robocluster_shared::auction::run_auction;
use robocluster_shared::mission::{Mission, Mode};
use robocluster_shared::rng::Rng;
use robocluster_shared::settings::ValidSettings;

use crate::book::{action_from, check_allocation, check_observation, read_book};
use crate::bytes::Reader;
use crate::nets;
use crate::settings::read_settings;

// ---------------------------------------------------------------------------------------------
// weight_file
// ---------------------------------------------------------------------------------------------

/// The one [`Model`] of the `weight_file` target (550 KB: created once, on the heap).
fn weight_model() -> &'static Mutex<Box<Model>> {
    static MODEL: OnceLock<Mutex<Box<Model>>> = OnceLock::new();
    MODEL.get_or_init(|| Mutex::new(Box::new(Model::new())))
}

fn base_file() -> &'static [u8] {
    static BASE: OnceLock<Vec<u8>> = OnceLock::new();
    BASE.get_or_init(nets::base_file)
}

/// `data` as a file with a valid container: magic forced, the version kept if the firmware
/// reads it (1 or 2: both payload layouts get explored) and forced to [`VERSION`] otherwise,
/// `payload_len` set to what lies between the header and the last four bytes, the CRC
/// recomputed. libFuzzer's mutations of a seed almost always break the CRC; through this the
/// postcard decoder and the validator behind it see the mutated payloads. `None` if `data` is
/// shorter than a header and a CRC.
pub fn reseal(data: &[u8]) -> Option<Vec<u8>> {
    let payload = data.get(HEADER_LEN..data.len().checked_sub(CRC_LEN)?)?;
    let version = match data.get(4..6) {
        Some(&[a, b]) if (MIN_VERSION..=VERSION).contains(&u16::from_le_bytes([a, b])) => {
            u16::from_le_bytes([a, b])
        }
        _ => VERSION,
    };
    nets::seal(payload, version)
}

/// FNV-1a 64 of `data`: the seed of the states derived from an input.
fn fnv(data: &[u8]) -> u64 {
    let mut h = robocluster_firmware::report::Fnv::new();
    h.eat(data);
    h.value()
}

/// The invariants of a decision of a network of topology `t`.
fn check_decision(t: &Topology, d: &Decision) {
    assert_eq!(d.branches(), t.branches());
    assert_eq!(d.indices().len(), t.branches());
    for (k, &n) in t.sub_actions().iter().enumerate() {
        let q = d.q_values(k).expect("a Q-vector per branch");
        assert_eq!(q.len(), n, "branch {k}");
        assert_eq!(d.q_values_f32(k).count(), n, "branch {k}");
        let i = d.indices()[k];
        assert!(i < n, "branch {k}: argmax {i} of {n}");
        let max = q.iter().copied().max().expect("n > 0");
        assert_eq!(
            q[i], max,
            "branch {k}: the decision is not a maximum of Q: {q:?}"
        );
    }
    assert!(d.q_values(t.branches()).is_none());
    assert_eq!(d.action_indices().is_some(), t.branches() == DIMS);
    if t.fits_action_grid() {
        assert!(d.action().is_ok(), "{:?}", d.indices());
    }
    if t.branches() != DIMS {
        assert!(d.action().is_err());
    }
}

/// A state of `n` inputs from the generator: mostly in `[-2, 2]`, some zeros, extremes and
/// subnormals.
fn state(g: &mut Rng, n: usize) -> Vec<f32> {
    (0..n)
        .map(|_| match g.next_u32() % 24 {
            0 => 0.0,
            1 => -0.0,
            2 => f32::MAX,
            3 => f32::MIN,
            4 => 1e30,
            5 => -1e30,
            6 => f32::MIN_POSITIVE,
            7 => f32::from_bits(1),
            8 => g.signed_unit_f32() * 300.0,
            _ => g.signed_unit_f32() * 2.0,
        })
        .collect()
}

/// Forward passes on whatever `model` holds, with states derived from `data`.
fn exercise_forward(model: &Model, data: &[u8]) {
    let t = *model.topology();
    let n = t.inputs();
    let mut scratch = Scratch::new();
    let mut g = Rng::new(fnv(data));
    for _ in 0..3 {
        let s = state(&mut g, n);
        let d = model
            .forward(&s, &mut scratch)
            .expect("a finite state of the right length");
        check_decision(&t, &d);
        // forward = quantize, then forward_quantized; and the scratch keeps no state.
        let q: Vec<i8> = s
            .iter()
            .map(|&x| model.input_params().quantize(x))
            .collect();
        assert_eq!(model.forward_quantized(&q, &mut scratch), Ok(d));
        assert_eq!(model.forward(&s, &mut scratch), Ok(d));
    }
    // Raw int8 inputs: the file's own bytes.
    let q: Vec<i8> = (0..n)
        .map(|i| data.get(i % data.len().max(1)).map_or(0, |&b| b as i8))
        .collect();
    let d = model
        .forward_quantized(&q, &mut scratch)
        .expect("right length");
    check_decision(&t, &d);
    // Rejected inputs.
    let long = vec![0.0f32; n + 1];
    assert_eq!(
        model.forward(&long, &mut scratch),
        Err(ForwardError::InputLength {
            expected: n,
            got: n + 1
        })
    );
    let short = vec![0i8; n - 1];
    assert_eq!(
        model.forward_quantized(&short, &mut scratch),
        Err(ForwardError::InputLength {
            expected: n,
            got: n - 1
        })
    );
    let mut s = state(&mut g, n);
    let at = (g.next_u32() as usize) % n;
    s[at] = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][at % 3];
    assert_eq!(
        model.forward(&s, &mut scratch),
        Err(ForwardError::NonFiniteInput { index: at })
    );
}

/// One file through the checker and the loader, over a loaded base network.
fn check_file(model: &mut Model, data: &[u8]) {
    model
        .load_into(base_file())
        .expect("the base network loads");
    let base = *model.topology();
    let checked = format::check(data);
    let loaded = model.load_into(data);
    match (&checked, &loaded) {
        (Ok(t), Ok(())) => {
            assert!(model.is_loaded());
            assert_eq!(model.topology(), t);
        }
        (Err(a), Err(b)) => {
            assert_eq!(a, b, "check and load_into reject for different reasons");
            // A rejected file leaves a running model unchanged.
            assert!(
                model.is_loaded(),
                "a rejected file unloaded the model ({b:?})"
            );
            assert_eq!(model.topology(), &base);
        }
        _ => panic!("format::check says {checked:?} but load_into says {loaded:?}"),
    }
    exercise_forward(model, data);
}

/// Target `weight_file`: any bytes as a weight file.
///
/// The bytes go through [`format::check`] and [`Model::load_into`] as they are, then once
/// more [`reseal`]ed (valid header and CRC) so that mutations reach the payload's decoder
/// and validator. Each time the model first holds a small valid base network, and:
///
/// * `check` and `load_into` agree (same topology, or the same error);
/// * a rejected file leaves the base network loaded and unchanged;
/// * forward passes run on the loaded network (the new one or the base one) with states
///   derived from the input (ordinary values, zeros, extremes, subnormals): every branch's
///   decision is a maximum of its Q-values and in range, `forward` equals
///   `forward_quantized` of the quantized state, a second run gives the same decision;
///   raw int8 inputs run too; wrong lengths and non-finite inputs are the documented errors.
pub fn weight_file(data: &[u8]) {
    let mut guard = weight_model().lock().unwrap_or_else(|e| e.into_inner());
    let model: &mut Model = &mut guard;
    check_file(model, data);
    if let Some(sealed) = reseal(data) {
        if sealed != data {
            check_file(model, &sealed);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// auction_book
// ---------------------------------------------------------------------------------------------

/// The model of the `auction_book` target's auctioneer ([`nets::auction_file`]), loaded once.
pub fn auction_model() -> &'static Model {
    static MODEL: OnceLock<Box<Model>> = OnceLock::new();
    MODEL.get_or_init(|| {
        let mut m = Box::new(Model::new());
        m.load_into(&nets::auction_file())
            .expect("the auction network loads");
        m
    })
}

/// Target `auction_book`: any bytes as an action and an auction book
/// ([`crate::book`] gives the layout: arbitrary `f64`s including NaN and infinities, indices
/// out of range, vectors filled to `MAX_USVS`, `MAX_TASKS`, `MAX_OFFERS`, `MAX_BIDS`).
///
/// * [`Book::validate`](robocluster_shared::auction::Book::validate) runs;
/// * [`observation::encode`](robocluster_shared::observation::encode) gives finite values
///   in `[0, 1]`, unchanged by reversing the fleet ([`check_observation`]);
/// * [`run_auction`] under the input's action keeps the invariants of [`check_allocation`]
///   (the capacity ones for validated books), and runs the same twice;
/// * the firmware's [`Auctioneer`], over a small network of the action grid loaded once,
///   rejects exactly the books `validate` rejects, with the same error; on a valid book its
///   state is `encode`'s, its action the decision's, its allocation `run_auction`'s under
///   that action (and keeps the same invariants).
pub fn auction_book(data: &[u8]) {
    let (book, action) = read_book(&mut Reader::new(data));
    let valid = book.validate();
    let state = check_observation(&book);
    let alloc = run_auction(&book, &action);
    check_allocation(&book, &action, &alloc, valid.is_ok());
    assert_eq!(
        run_auction(&book, &action),
        alloc,
        "the auction is not deterministic"
    );

    let mut auctioneer = Auctioneer::new(auction_model()).expect("the auction network fits");
    match auctioneer.run(&book) {
        Ok(out) => {
            assert!(valid.is_ok());
            assert_eq!(auctioneer.state(), &state);
            assert_eq!(out.decision.action(), Ok(out.action));
            check_decision(auction_model().topology(), &out.decision);
            let expected = run_auction(&book, &out.action);
            assert_eq!(out.allocation, expected);
            check_allocation(&book, &out.action, &out.allocation, true);
        }
        Err(AuctionError::Book(e)) => assert_eq!(valid, Err(e)),
        Err(e) => panic!("the auctioneer failed on a book that validates ({valid:?}): {e:?}"),
    }
}

// ---------------------------------------------------------------------------------------------
// mission_settings
// ---------------------------------------------------------------------------------------------

/// Iterations a `mission_settings` run is capped at (so one input stays well under a
/// millisecond).
pub const MISSION_ITERATIONS: u32 = 32;

/// How a `mission_settings` input drives its mission (the byte after the settings, % 3).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Driver {
    /// The static Market: keep everything at every auction.
    Market,
    /// Seven bytes of the input per auction (zeros once it is used up).
    Actions,
    /// The Local method (no auction).
    Local,
}

/// Runs the mission, checking every round if `check`; returns (iterations, outcome, trace
/// digest).
fn run_mission(
    settings: &ValidSettings,
    seed: u64,
    driver: Driver,
    actions: &[u8],
    check: bool,
) -> (u32, Option<robocluster_shared::mission::Outcome>, u64) {
    let mode = if driver == Driver::Local {
        Mode::Local
    } else {
        Mode::Distributed
    };
    let mut m = Mission::new(settings, seed, mode);
    let mut r = Reader::new(actions);
    // Each round runs at least one iteration: the cap bounds the rounds.
    let mut rounds = 0u32;
    while !m.is_done() {
        rounds += 1;
        assert!(rounds <= MISSION_ITERATIONS, "more rounds than iterations");
        let report = if driver == Driver::Local {
            m.local_round()
        } else {
            let book = m.open_auction();
            let action = match driver {
                Driver::Market => robocluster_shared::action::Action::KEEP_ALL,
                _ => action_from(r.array()),
            };
            if check {
                assert_eq!(
                    book.validate(),
                    Ok(()),
                    "the mission built a malformed book"
                );
                check_observation(book);
                check_allocation(book, &action, &run_auction(book, &action), true);
            }
            m.close_auction(&action)
        };
        assert!(report.iterations >= 1 && report.iterations <= settings.auction_every);
        for x in [report.progress.0, report.progress.1] {
            assert!((0.0..=1.0).contains(&x), "progress {x}");
        }
    }
    let metrics = *m.metrics();
    assert!(metrics.outcome.is_some());
    assert!(metrics.iterations <= settings.max_iterations);
    for load in [metrics.mean_cpu_load(), metrics.mean_mem_load()] {
        assert!((0.0..=1.0 + 1e-9).contains(&load), "mean load {load}");
    }
    let a = m.area();
    assert!(a.rescue <= a.search && a.search <= a.exploration, "{a:?}");
    (metrics.iterations, metrics.outcome, metrics.trace_digest)
}

/// Target `mission_settings`: any bytes as mission [`Settings`](robocluster_shared::settings::Settings)
/// ([`crate::settings`] gives the layout), a seed and a driver.
///
/// [`Settings::validate`](robocluster_shared::settings::Settings::validate) runs, and
/// `ValidSettings::try_from` gives the same verdict; valid settings come back unchanged. Valid
/// settings, with `max_iterations` capped at [`MISSION_ITERATIONS`] (still valid), make a
/// [`Mission::new`] and run a whole mission driven by the Market, by actions
/// from the input, or by the Local method; every book the mission opens validates and keeps
/// the auction invariants, progress stays in `[0, 1]` and `R <= S <= E`, mean loads in
/// `[0, 1]`, and the same seed and actions give the same trace twice.
pub fn mission_settings(data: &[u8]) {
    let mut r = Reader::new(data);
    let mut settings = read_settings(&mut r);
    let seed = r.u64();
    let driver = match r.u8() % 3 {
        0 => Driver::Market,
        1 => Driver::Actions,
        _ => Driver::Local,
    };
    let actions = r.rest();
    let valid = settings.validate();
    assert_eq!(ValidSettings::try_from(settings), valid);
    match valid {
        Ok(v) => assert_eq!(*v, settings, "validation changed the settings"),
        Err(_) => return,
    }
    settings.max_iterations = settings.max_iterations.min(MISSION_ITERATIONS);
    let settings = settings
        .validate()
        .expect("a smaller max_iterations keeps valid settings valid");
    let first = run_mission(&settings, seed, driver, actions, true);
    let again = run_mission(&settings, seed, driver, actions, false);
    assert_eq!(first, again, "the same mission twice gave two traces");
}

/// Target `learner_file`: the bytes (as text, lossily) as a learner settings file applied to
/// a paper plan of each learner. Must not panic; a file that is accepted leaves a plan that
/// passes `learner_file::check`, whose `train.json` has no `null` (nothing non-finite) and
/// parses back to the same plan, as `train --resume` reads it. A refused file leaves the plan
/// unchanged.
#[cfg(feature = "trainer")]
pub fn learner_file(data: &[u8]) {
    use robocluster_shared::settings::{Settings, TaskSet};
    use robocluster_trainer::learner_file::{apply, check};
    use robocluster_trainer::train::{LearnerKind, TrainPlan};
    let text = String::from_utf8_lossy(data);
    for kind in [LearnerKind::Bdq, LearnerKind::MaT] {
        let mut plan = TrainPlan::new(
            kind,
            Settings::paper(TaskSet::Set1)
                .validate()
                .expect("the paper's settings"),
            40,
            u64::MAX,
        );
        let before = serde_json::to_string(&plan).expect("a plan serializes");
        match apply(&mut plan, &text) {
            Ok(()) => {
                assert!(check(&plan).is_ok(), "an accepted plan passes the checks");
                let json = serde_json::to_string(&plan).expect("a plan serializes");
                assert!(
                    !json.contains("null"),
                    "non-finite value in train.json: {json}"
                );
                let back: TrainPlan = serde_json::from_str(&json).expect("train.json parses back");
                assert_eq!(back.bdq, plan.bdq);
                assert_eq!(back.multi, plan.multi);
                assert_eq!(back.reward, plan.reward);
                assert_eq!(plan.seed, u64::MAX, "the seed stays the run's");
            }
            Err(e) => {
                assert!(!e.to_string().is_empty());
                let after = serde_json::to_string(&plan).expect("a plan serializes");
                assert_eq!(after, before, "a refused file changes nothing");
            }
        }
    }
}

/// Target `manifest`: the bytes as a `MANIFEST` file. Must not panic; a manifest that parses
/// has only plain relative paths and 8-hex-digit CRCs, and writes back to bytes that parse
/// to the same manifest.
#[cfg(feature = "trainer")]
pub fn manifest(data: &[u8]) {
    use robocluster_trainer::manifest::Manifest;
    if let Ok(m) = Manifest::parse(data) {
        for (path, e) in &m.files {
            assert!(!path.is_empty() && !path.starts_with('/') && !path.contains(".."));
            assert_eq!(e.crc32.len(), 8);
        }
        let bytes = m.to_bytes().expect("a parsed manifest serializes");
        let back = Manifest::parse(&bytes).expect("a written manifest parses");
        assert_eq!(back, m);
    }
}
