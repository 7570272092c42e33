//! `robocluster-image`: the learned auctioneer on bare metal. An `aarch64-unknown-none` image
//! for QEMU's `virt` board with a Cortex-A57 (`scripts/image.sh` builds and boots it), no
//! operating system, no allocator. It carries three fixtures the host made (`include_bytes!`):
//!
//! 1. `tiny16.rcq8`, a BDQ the trainer trained and exported (16x8 heads), run by
//!    `Model::forward` on the 48 states of `tiny_states.txt` (a real mission's);
//! 2. the same network as the [`Auctioneer`] of a whole mission (task set 1, paper settings,
//!    seed 1): the mission simulator of `robocluster-shared` opens each auction's book, the
//!    auctioneer validates, encodes, decides and matches it;
//! 3. `demo.rcq8`, a seeded network of the reference size (64 inputs, trunk 512-256, heads of
//!    128, int8 heads; the harness's `--demo`), on its 16 states: the cost of a full-size
//!    forward pass.
//!
//! It prints each part's report exactly as the std harness does (`robocluster_firmware::report`:
//! decisions, Q-values, digest), so that the test compares the two outputs byte for byte, then
//! `# measured` lines: retired instructions and cycles from the PMU per forward pass and per
//! auction step (min, mean, max), the stack's high-water mark by painting, the static RAM.
//! Output and the exit status go through semihosting: 0 when every part ran, 1 on an error
//! (named on stderr), 101 on a panic or an unexpected exception.

#![no_std]
#![no_main]
#![deny(unsafe_code)]
#![deny(missing_docs)]

#[allow(unsafe_code)]
mod boot;
mod out;

use core::fmt::Write as _;
use core::panic::PanicInfo;

use robocluster_firmware::model::MAX_INPUTS;
use robocluster_firmware::report::{self, ReportError};
use robocluster_firmware::statefile::TextStates;
use robocluster_firmware::{Auctioneer, Model, Scratch};
use robocluster_shared::mission::{Mission, Mode};
use robocluster_shared::settings::{Settings, TaskSet};

use boot::Counts;
use out::Out;

static TINY16: &[u8] = include_bytes!("../../tests/data/tiny16.rcq8");
static TINY_STATES: &str = include_str!("../../tests/data/tiny_states.txt");
static DEMO: &[u8] = include_bytes!("../../tests/data/demo.rcq8");
static DEMO_STATES: &str = include_str!("../../tests/data/demo_states.txt");

/// The mission's seed (the harness's `--mission WEIGHTS 1`).
const MISSION_SEED: u64 = 1;

/// Min, sum and max of the PMU's counts over the measured calls of one kind.
#[derive(Clone, Copy)]
struct Stats {
    n: u64,
    min: Counts,
    max: Counts,
    sum: Counts,
}

impl Stats {
    const fn new() -> Self {
        let zero = Counts {
            cycles: 0,
            instructions: 0,
        };
        let huge = Counts {
            cycles: u64::MAX,
            instructions: u64::MAX,
        };
        Stats {
            n: 0,
            min: huge,
            max: zero,
            sum: zero,
        }
    }

    /// Runs `f`, adding its counts.
    fn measure<T>(&mut self, f: impl FnOnce() -> T) -> T {
        let a = boot::pmu_read();
        let r = f();
        let b = boot::pmu_read();
        let c = Counts {
            cycles: b.cycles.wrapping_sub(a.cycles),
            instructions: b.instructions.wrapping_sub(a.instructions) & 0xffff_ffff,
        };
        self.n += 1;
        self.min.cycles = self.min.cycles.min(c.cycles);
        self.min.instructions = self.min.instructions.min(c.instructions);
        self.max.cycles = self.max.cycles.max(c.cycles);
        self.max.instructions = self.max.instructions.max(c.instructions);
        self.sum.cycles = self.sum.cycles.wrapping_add(c.cycles);
        self.sum.instructions = self.sum.instructions.wrapping_add(c.instructions);
        r
    }

    fn write(&self, o: &mut Out, what: &str) -> core::fmt::Result {
        let n = self.n.max(1);
        writeln!(
            o,
            "# measured {what}: {} calls, instructions min {} mean {} max {}, cycles min {} mean {} max {}",
            self.n,
            self.min.instructions,
            self.sum.instructions / n,
            self.max.instructions,
            self.min.cycles,
            self.sum.cycles / n,
            self.max.cycles
        )
    }
}

/// Why the image stopped early.
enum Failure {
    Model,
    Load(&'static str, robocluster_firmware::FormatError),
    Report(&'static str, ReportError),
    Auctioneer(robocluster_firmware::AuctionError),
    Settings(robocluster_shared::settings::SettingsError),
    KernelsDiffer(usize),
}

impl core::fmt::Display for Failure {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Failure::Model => f.write_str("the model was already taken"),
            Failure::Load(what, e) => write!(f, "{what}: {e}"),
            Failure::Report(what, e) => write!(f, "{what}: {e}"),
            Failure::Auctioneer(e) => write!(f, "auctioneer: {e}"),
            Failure::Settings(e) => write!(f, "settings: {e}"),
            Failure::KernelsDiffer(i) => write!(
                f,
                "demo state {i}: the NEON and the portable kernels decide differently"
            ),
        }
    }
}

/// The network of `model` on the text states `text`, measured per forward pass.
fn states_part(
    o: &mut Out,
    model: &Model,
    what: &'static str,
    text: &str,
    stats: &mut Stats,
) -> Result<(), Failure> {
    let states = TextStates::new(text, model.topology().inputs())
        .map_err(|e| Failure::Report(what, ReportError::States(e)))?;
    report::write_states(o, model, states, |x, scratch| {
        stats.measure(|| model.forward(x, scratch))
    })
    .map_err(|e| Failure::Report(what, e))?;
    Ok(())
}

/// A whole mission (task set 1, paper settings, [`MISSION_SEED`]) decided by the
/// [`Auctioneer`] over `model`, measured per auction step.
fn mission_part(o: &mut Out, model: &Model, step: &mut Stats) -> Result<(), Failure> {
    let settings = Settings::paper(TaskSet::Set1)
        .validate()
        .map_err(Failure::Settings)?;
    let mut mission = Mission::new(&settings, MISSION_SEED, Mode::Distributed);
    let mut auctioneer = Auctioneer::new(model).map_err(Failure::Auctioneer)?;
    report::write_mission(o, &mut mission, &mut auctioneer, MISSION_SEED, |a, book| {
        step.measure(|| a.run(book))
    })
    .map_err(|e| Failure::Report("mission", e))?;
    Ok(())
}

/// The build's kernel (NEON) against the portable one on the quantized states of `text`:
/// every decision equal (or the image fails), each measured per forward pass.
fn kernels_part(
    model: &Model,
    text: &str,
    (build, portable): (&mut Stats, &mut Stats),
) -> Result<(), Failure> {
    let what = "demo_states.txt";
    let n = model.topology().inputs();
    let mut scratch = Scratch::new();
    let states =
        TextStates::new(text, n).map_err(|e| Failure::Report(what, ReportError::States(e)))?;
    for (index, state) in states.enumerate() {
        let state = state.map_err(|e| Failure::Report(what, ReportError::States(e)))?;
        let mut q = [0i8; MAX_INPUTS];
        for (q, &x) in q.iter_mut().zip(state.as_slice()) {
            *q = model.input_params().quantize(x);
        }
        let q = q.get(..n).unwrap_or(&[]);
        let forward = |error| Failure::Report(what, ReportError::Forward { index, error });
        let a = build
            .measure(|| model.forward_quantized(q, &mut scratch))
            .map_err(forward)?;
        let b = portable
            .measure(|| model.forward_quantized_portable(q, &mut scratch))
            .map_err(forward)?;
        if a != b {
            return Err(Failure::KernelsDiffer(index));
        }
    }
    Ok(())
}

/// The three parts (crate docs), then the measurements.
fn run(o: &mut Out) -> Result<(), Failure> {
    boot::pmu_start();
    let model = boot::take_model().ok_or(Failure::Model)?;
    let (mut tiny, mut step, mut full) = (Stats::new(), Stats::new(), Stats::new());

    model
        .load_into(TINY16)
        .map_err(|e| Failure::Load("tiny16.rcq8", e))?;
    boot::paint_stack();
    states_part(o, model, "tiny_states.txt", TINY_STATES, &mut tiny)?;

    mission_part(o, model, &mut step)?;
    let stack_small = boot::stack_high_water();

    model
        .load_into(DEMO)
        .map_err(|e| Failure::Load("demo.rcq8", e))?;
    boot::paint_stack();
    states_part(o, model, "demo_states.txt", DEMO_STATES, &mut full)?;
    let stack_full = boot::stack_high_water();
    let (mut build, mut portable) = (Stats::new(), Stats::new());
    kernels_part(model, DEMO_STATES, (&mut build, &mut portable))?;

    let w = |e: core::fmt::Error| Failure::Report("output", ReportError::from(e));
    tiny.write(o, "forward pass, tiny16.rcq8").map_err(w)?;
    step.write(
        o,
        "auction step (validate, encode, forward, match), tiny16.rcq8",
    )
    .map_err(w)?;
    full.write(o, "forward pass, demo.rcq8 (reference size)")
        .map_err(w)?;
    build
        .write(o, "forward_quantized, demo.rcq8, build's kernel (NEON)")
        .map_err(w)?;
    portable
        .write(
            o,
            "forward_quantized_portable, demo.rcq8, portable kernel (equal decisions)",
        )
        .map_err(w)?;
    writeln!(
        o,
        "# measured stack high-water: {stack_small} B (tiny16 states and mission), \
         {stack_full} B (reference size), of {} B",
        boot::stack_size()
    )
    .map_err(w)?;
    writeln!(o, "# measured Model {} B", core::mem::size_of::<Model>()).map_err(w)?;
    Ok(())
}

/// The entry point (aarch64-rt's, through `boot`): the four registers the loader passed are
/// unused.
fn main(_x0: u64, _x1: u64, _x2: u64, _x3: u64) -> ! {
    let mut o = Out::new();
    let code = match run(&mut o) {
        Ok(()) => 0,
        Err(e) => {
            o.flush();
            semihosting::eprintln!("robocluster-image: {e}");
            1
        }
    };
    o.flush();
    semihosting::process::exit(code)
}

#[panic_handler]
fn panic(info: &PanicInfo<'_>) -> ! {
    semihosting::eprintln!("robocluster-image: panic: {info}");
    semihosting::process::exit(101)
}
