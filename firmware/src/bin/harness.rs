//! `robocluster-harness`: runs the firmware's int8 network on a file of states and prints
//! every decision and Q-value, so that the same inputs can be compared bit for bit between
//! x86-64 and aarch64 (under qemu-user, or on the board). This binary uses `std`; the library
//! it drives does not.
//!
//! ```text
//! robocluster-harness WEIGHTS STATES          run the network of WEIGHTS on every state
//! robocluster-harness --demo WEIGHTS STATES   write a seeded reference-size network and
//!                                             16 states to those two paths, then exit
//! robocluster-harness --mission WEIGHTS SEED  run a whole mission (task set 1, paper
//!                                             settings) with the firmware's auctioneer
//!                                             deciding every auction
//! ```
//!
//! The states and weight files of real missions come from the host: `robocluster
//! export-weights` (the trainer's `export::export_weights`) and
//! `export::write_calibration_states`.
//!
//! `cargo run -p robocluster-firmware --features harness --target aarch64-unknown-linux-gnu
//! -- WEIGHTS STATES` runs it under qemu.
//!
//! # States
//!
//! [`robocluster_firmware::statefile`]:
//!
//! * text (any other name): one state per line, `inputs` decimal numbers separated by
//!   spaces, tabs or commas; blank lines and lines starting with `#` are skipped. Decimal
//!   text is parsed to the nearest `f32`, the same on every target.
//! * binary (a name ending in `.f32`): little-endian `f32`, `inputs` values per state, back
//!   to back, no header.
//!
//! # Output
//!
//! A `#` line with the topology, then one line per state:
//!
//! ```text
//! <index> action <d0> .. <dN> | v <V> | q <Q_0(0)> .. ; <Q_1(0)> .. | vf <V real> | qf <reals> ; ..
//! ```
//!
//! (integer Q-values on the file's Q scale, then the dequantized values printed with Rust's
//! shortest round-trip formatting), and a final line `digest <FNV-1a 64 of every integer and
//! decision>`. Two runs agree iff their outputs are byte-identical. `--mission` prints the
//! same line for every auction, followed by `| staffed <k>/<tasks>`, then the outcome and a
//! digest that also covers the allocations and the mission's trace.

use std::error::Error;
use std::process::ExitCode;

use robocluster_firmware::format::{
    self,
    owned::{Layer, Network, Role, Shape},
};
use robocluster_firmware::quant::{self, ActivationWidth, QuantParams};
use robocluster_firmware::report;
use robocluster_firmware::statefile::{self, BinaryStates, StateFileError, TextStates};
use robocluster_firmware::{Auctioneer, Model};
use robocluster_shared::mission::{Mission, Mode};
use robocluster_shared::rng::Rng;
use robocluster_shared::settings::{Settings, TaskSet};

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args.as_slice() {
        [flag, w, s] if flag == "--demo" => demo(w, s),
        [flag, w, seed] if flag == "--mission" => mission(w, seed),
        [w, s] => run(w, s),
        _ => Err(
            "usage: robocluster-harness [--demo] WEIGHTS STATES | --mission WEIGHTS SEED".into(),
        ),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("robocluster-harness: {e}");
            ExitCode::FAILURE
        }
    }
}

/// What a harness command returns: its error is printed after the program's name.
type Outcome<T = ()> = Result<T, Box<dyn Error>>;

fn read_states(path: &str, inputs: usize) -> Outcome<Vec<Vec<f32>>> {
    let bytes = std::fs::read(path).map_err(|e| format!("{path}: {e}"))?;
    let err = |e: StateFileError| format!("{path}: {e}");
    if statefile::is_binary_name(path) {
        return Ok(BinaryStates::new(&bytes, inputs)
            .map_err(err)?
            .map(|s| s.as_slice().to_vec())
            .collect());
    }
    let text = std::str::from_utf8(&bytes).map_err(|_| format!("{path}: not UTF-8 text"))?;
    Ok(TextStates::new(text, inputs)
        .map_err(err)?
        .map(|s| s.map(|s| s.as_slice().to_vec()).map_err(err))
        .collect::<Result<_, _>>()?)
}

fn load(weights: &str) -> Outcome<Box<Model>> {
    let bytes = std::fs::read(weights).map_err(|e| format!("{weights}: {e}"))?;
    let mut model = Box::new(Model::new());
    model
        .load_into(&bytes)
        .map_err(|e| format!("{weights}: {e}"))?;
    Ok(model)
}

fn run(weights: &str, states: &str) -> Outcome {
    let model = load(weights)?;
    let states = read_states(states, model.topology().inputs())?;
    let mut out = String::new();
    let result = report::write_states(
        &mut out,
        &model,
        states.iter().map(Ok::<_, StateFileError>),
        |x, scratch| model.forward(x, scratch),
    );
    print!("{out}");
    result?;
    Ok(())
}

/// A whole mission of task set 1 (paper settings) seeded `seed`, every auction decided by the
/// firmware's auctioneer: one line per auction, then the outcome and a digest.
fn mission(weights: &str, seed: &str) -> Outcome {
    let seed: u64 = seed
        .parse()
        .map_err(|_| format!("bad seed {seed:?} (an unsigned integer)"))?;
    let model = load(weights)?;
    let mut auctioneer = Auctioneer::new(&model).map_err(|e| format!("{weights}: {e}"))?;
    let settings = Settings::paper(TaskSet::Set1).validate()?;
    let mut m = Mission::new(&settings, seed, Mode::Distributed);
    let mut out = String::new();
    let result = report::write_mission(&mut out, &mut m, &mut auctioneer, seed, |a, book| {
        a.run(book)
    });
    print!("{out}");
    result?;
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// --demo: a seeded network of the reference size and a few states
// ---------------------------------------------------------------------------------------------

/// A random layer of the demo network: int8 weights, biases of a few thousand, one
/// multiplier aimed at outputs of some tens of units.
fn random_layer(g: &mut Rng, rows: usize, cols: usize, output: QuantParams) -> Outcome<Layer> {
    let real = 48.0 / ((cols as f64).sqrt() * 5476.0);
    let (m, s) = quant::quantize_multiplier(real).map_err(|e| format!("{e:?}"))?;
    let weights = (0..rows * cols).map(|_| g.int(-127, 127) as i8).collect();
    let bias = (0..rows).map(|_| g.int(-1500, 1500) as i32).collect();
    Ok(Layer::uniform(weights, bias, (m, s as i8), output))
}

fn demo(weights: &str, states: &str) -> Outcome {
    let (inputs, trunk, hidden) = (64usize, [512usize, 256], 128usize);
    let subs = robocluster_shared::action::SUB_ACTIONS;
    let mut g = Rng::new(2022);
    let relu = QuantParams {
        scale: 0.02,
        zero_point: -128,
    };
    let q = QuantParams {
        scale: 1.0 / 512.0,
        zero_point: 0,
    };
    let input = QuantParams {
        scale: 1.0 / 64.0,
        zero_point: 0,
    };
    let shape = Shape::new(inputs, &trunk, hidden, hidden, &subs);
    let net = Network::build(shape, input, ActivationWidth::I8, |l| {
        let output = if l.role == Role::HeadOut { q } else { relu };
        random_layer(&mut g, l.rows, l.cols, output)
    })?;
    let out = net.encode()?;
    format::check(&out)?;
    std::fs::write(weights, &out).map_err(|e| format!("{weights}: {e}"))?;
    let mut text = String::from("# 16 demo states of 64 inputs\n");
    for _ in 0..16 {
        let row: Vec<String> = (0..inputs)
            .map(|_| format!("{:?}", (g.int(-200_000, 200_000) as f32) * 1e-5))
            .collect();
        text.push_str(&row.join(" "));
        text.push('\n');
    }
    std::fs::write(states, text).map_err(|e| format!("{states}: {e}"))?;
    eprintln!("wrote {weights} ({} bytes) and {states}", out.len());
    Ok(())
}
