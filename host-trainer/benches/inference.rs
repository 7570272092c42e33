//! Inference speed of the reference BDQ (43 inputs, trunk 512-256, value and branch hidden
//! layers of 128, outputs 9, 9, 7, 7, 7, 7, 6) at batch 1, side by side in one process, and
//! one whole auction step of the firmware's auctioneer:
//!
//! - `inference/int8_firmware_forward`: the firmware's int8 forward pass
//!   (`robocluster_firmware::Model::forward`, host build: input quantization, every layer,
//!   eq. 13, the argmax of every branch) of the network exported from the float one below by
//!   the exporter (`robocluster_trainer::export::quantize`), calibrated on the auction states
//!   of 8 real missions of task set 1 (the default scheme: 16x8 heads);
//! - `inference/int8_firmware_forward_int8_heads`: the same with the heads' activations int8
//!   too (`Scheme::INT8`), the cost of the 16x8 heads in the same run;
//! - `inference/f32_burn_q_values`: the same float network in burn (flex CPU backend),
//!   `BranchingQNet::q_values` on one state (state in, Q-values out);
//! - `inference/f32_burn_greedy`: `BranchingQNet::greedy`, the same plus the argmax;
//! - `auction/firmware_auctioneer_run`: `Auctioneer::run` on a real book of a set-1 mission:
//!   the book validated, the 43-feature state encoded, the int8 forward pass, and the double
//!   auction matched under the decided action (the books cycle through 4 missions).
//!
//! `cargo bench -p robocluster-trainer --bench inference` (wall clock; `BENCH_CPU_TIME=1` for
//! the thread's CPU time, see `common/cpu_time.rs`); `docs/PERFORMANCE.md` has the figures,
//! the flags and the physical bounds. Under `cargo test` each benchmark runs once.
#[macro_use]
#[path = "common/cpu_time.rs"]
mod cpu_time;

use std::hint::black_box;
use std::time::Duration;

use burn::tensor::Device;
use criterion::measurement::Measurement;
use criterion::Criterion;
use robocluster_firmware::{Auctioneer, Model, Scratch};
use robocluster_shared::action::{Action, SUB_ACTIONS};
use robocluster_shared::auction::{Book, TaskStatus};
use robocluster_shared::mission::{run_mission, Policy};
use robocluster_shared::observation::STATE_LEN;
use robocluster_shared::rng::derive_seed;
use robocluster_shared::settings::{Settings, TaskSet};
use robocluster_trainer::export::{calibration_states, quantize, quantize_net, Scheme};
use robocluster_trainer::rl::net::BranchingNetConfig;

/// The Market policy that keeps a copy of every book it sees.
struct Recorder(Vec<Book>);

impl Policy for Recorder {
    fn decide(&mut self, book: &Book) -> Action {
        self.0.push(book.clone());
        Action::KEEP_ALL
    }
}

fn inference<M: Measurement<Value = Duration>>(c: &mut Criterion<M>, _clock: &M) {
    let device = Device::flex();
    let settings = Settings::paper(TaskSet::Set1)
        .validate()
        .expect("the paper's settings");
    let config = BranchingNetConfig::new(STATE_LEN, SUB_ACTIONS.to_vec());
    let net = config.init(7, &device).expect("network");
    let states = calibration_states(&net, &settings, 8, 11).expect("calibration states");
    let file = quantize(&net, &states).expect("export");
    let mut model = Box::new(Model::new());
    model.load_into(&file).expect("weight file");
    let file8 = quantize_net(&net, &states, &Scheme::INT8)
        .and_then(|q| q.encode())
        .expect("int8 export");
    let mut model8 = Box::new(Model::new());
    model8.load_into(&file8).expect("int8 weight file");
    let topo = *model.topology();
    let mut scratch = Scratch::new();
    println!(
        "reference BDQ: {} inputs, trunk {:?}, hidden {}/{}, outputs {:?}; {} weights (MACs per \
         inference), {} stored weight bytes, {} channels, file {} bytes; {} calibration states",
        topo.inputs(),
        topo.trunk(),
        topo.value_hidden(),
        topo.branch_hidden(),
        topo.sub_actions(),
        topo.weight_count(),
        topo.stored_weight_count(),
        topo.channel_count(),
        file.len(),
        states.len(),
    );

    // How often the int8 argmax is the float one on these states: a sanity check that the
    // two benchmarks run the same network, not a benchmark.
    let (mut agree, mut total) = (0, 0);
    let mut greedy = [0usize; 7];
    for s in &states {
        let d = model.forward(s, &mut scratch).expect("forward");
        net.greedy(s, &mut greedy);
        agree += d
            .indices()
            .iter()
            .zip(&greedy)
            .filter(|(a, b)| a == b)
            .count();
        total += greedy.len();
    }
    println!("int8 vs f32 per-branch argmax agreement: {agree}/{total}");

    let mut g = c.benchmark_group("inference");
    let mut k = 0usize;
    g.bench_function("int8_firmware_forward", |b| {
        b.iter(|| {
            k = (k + 1) % states.len();
            black_box(
                model
                    .forward(black_box(&states[k]), &mut scratch)
                    .expect("forward"),
            )
            .value()
        })
    });
    g.bench_function("int8_firmware_forward_int8_heads", |b| {
        b.iter(|| {
            k = (k + 1) % states.len();
            black_box(
                model8
                    .forward(black_box(&states[k]), &mut scratch)
                    .expect("forward"),
            )
            .value()
        })
    });
    g.bench_function("f32_burn_q_values", |b| {
        b.iter(|| {
            k = (k + 1) % states.len();
            net.q_values(black_box(&states[k]), 1)
        })
    });
    g.bench_function("f32_burn_greedy", |b| {
        b.iter(|| {
            k = (k + 1) % states.len();
            net.greedy(black_box(&states[k]), &mut greedy);
            greedy[0]
        })
    });
    g.finish();

    let mut rec = Recorder(Vec::new());
    for i in 0..4 {
        run_mission(&settings, derive_seed(5, i), &mut rec);
    }
    let books = rec.0;
    let mut auctioneer = Auctioneer::new(&model).expect("auctioneer");
    let staffed: usize = books
        .iter()
        .map(|b| {
            let out = auctioneer.run(b).expect("auction");
            out.allocation.count(TaskStatus::Staffed)
        })
        .sum();
    println!(
        "{} books of 4 set-1 missions; {staffed} tasks staffed in all",
        books.len()
    );
    let mut g = c.benchmark_group("auction");
    let mut k = 0usize;
    g.bench_function("firmware_auctioneer_run", |b| {
        b.iter(|| {
            k = (k + 1) % books.len();
            black_box(auctioneer.run(black_box(&books[k])).expect("auction")).action
        })
    });
    g.finish();
}

bench_main!(inference);
