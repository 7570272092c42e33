//! A criterion measurement of the benchmark thread's CPU time (`CLOCK_THREAD_CPUTIME_ID`),
//! for single-threaded benchmarks on a machine shared with other work: time-sharing with
//! other processes does not count, only their effect on the caches does.
//!
//! `BENCH_CPU_TIME=1 cargo bench ...` selects it; the default is criterion's wall clock.
//! Figures print in the same units either way.

use std::time::Duration;

use criterion::measurement::{Measurement, ValueFormatter, WallTime};

/// Thread CPU time (see the module documentation).
#[derive(Clone, Copy, Debug)]
pub struct CpuTime;

static WALL: WallTime = WallTime;

/// This thread's CPU time so far.
pub fn thread_cpu_time() -> Duration {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::ThreadCPUTime);
    Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
}

/// Whether `BENCH_CPU_TIME` asks for CPU time.
pub fn enabled() -> bool {
    std::env::var_os("BENCH_CPU_TIME").is_some_and(|v| !v.is_empty() && v != "0")
}

impl Measurement for CpuTime {
    type Intermediate = Duration;
    type Value = Duration;

    fn start(&self) -> Duration {
        thread_cpu_time()
    }
    fn end(&self, start: Duration) -> Duration {
        thread_cpu_time().saturating_sub(start)
    }
    fn add(&self, a: &Duration, b: &Duration) -> Duration {
        *a + *b
    }
    fn zero(&self) -> Duration {
        Duration::ZERO
    }
    fn to_f64(&self, value: &Duration) -> f64 {
        value.as_nanos() as f64
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        WALL.formatter()
    }
}

/// Run the benchmark function `bench` under the selected measurement, as `criterion_main!`
/// would (command-line options, final summary).
macro_rules! bench_main {
    ($bench:ident) => {
        fn main() {
            if cpu_time::enabled() {
                println!("measurement: thread CPU time (BENCH_CPU_TIME)");
                let mut c = criterion::Criterion::default()
                    .with_measurement(cpu_time::CpuTime)
                    .configure_from_args();
                $bench(&mut c, &cpu_time::CpuTime);
                c.final_summary();
            } else {
                let mut c = criterion::Criterion::default().configure_from_args();
                $bench(&mut c, &criterion::measurement::WallTime);
                c.final_summary();
            }
        }
    };
}
