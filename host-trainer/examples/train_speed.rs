//! Training throughput (issue 15): missions of training per second for BDQ and MA-T, each a
//! fresh learner of the paper's plan ([`TrainPlan::new`]: Table VII, the exploration schedule
//! of `--missions`) trained on the mission of one task set by the one episode loop the
//! trainer runs ([`learner::train`]), on the calling thread, without checkpoints or model
//! selection (those are separate costs: docs/files.md, docs/model.md).
//!
//! ```text
//! RUSTFLAGS="-C target-cpu=native" cargo run --release -p robocluster-trainer --example train_speed -- --missions 40
//! ```
//!
//! Options: `--missions N` (default 40), `--set K` (1 to 3, default 1), `--seed S` (default
//! 1), `--methods bdq,ma-t` (default both; `ma-s` also accepted), `--threads auto|1|2`
//! ([`Threads`]: with two, BDQ runs the target network's pass of each learning step on a
//! second thread, MA-T and MA-S split their sub-agents over two; default `auto`, as `train`
//! runs: two when the machine has a second core), `--train-every N` (one learning step every
//! `N` auctions, the learner file's `train_every`; default 1, the paper's). Prints one line
//! per learner: wall time, the calling thread's CPU time and the process's, missions per
//! second by each, auctions (learner iterations) and learning steps, and the CPU time per
//! learning step (everything included: acting, the simulator). On a machine shared with
//! other work the CPU-time figures are what free cores would give; with two threads the
//! process's CPU time includes the second.
use std::time::Instant;

use anyhow::{bail, Context, Result};
use robocluster_shared::settings::{Settings, TaskSet};
use robocluster_trainer::mission_env::MissionEnv;
use robocluster_trainer::rl::bdq::Bdq;
use robocluster_trainer::rl::learner::{self, Learner};
use robocluster_trainer::rl::multi::MultiAgent;
use robocluster_trainer::rl::threads::Threads;
use robocluster_trainer::train::{LearnerKind, TrainPlan};

fn main() -> Result<()> {
    let (mut missions, mut set, mut seed) = (40usize, 1u8, 1u64);
    let mut methods = vec![LearnerKind::Bdq, LearnerKind::MaT];
    let mut threads = Threads::Auto;
    let mut train_every = 1u64;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().with_context(|| format!("{a} needs a value"));
        match a.as_str() {
            "--missions" => missions = number(&a, value()?)?,
            "--set" => set = number(&a, value()?)?,
            "--seed" => seed = number(&a, value()?)?,
            "--methods" => {
                methods = value()?
                    .split(',')
                    .map(|m| match m {
                        "bdq" => Ok(LearnerKind::Bdq),
                        "ma-t" => Ok(LearnerKind::MaT),
                        "ma-s" => Ok(LearnerKind::MaS),
                        other => bail!("unknown method {other}"),
                    })
                    .collect::<Result<_>>()?
            }
            "--threads" => {
                threads = match value()?.as_str() {
                    "auto" => Threads::Auto,
                    "1" => Threads::One,
                    "2" => Threads::Two,
                    other => bail!("--threads {other}: auto, 1 or 2"),
                }
            }
            "--train-every" => {
                train_every = number(&a, value()?)?;
                if train_every == 0 {
                    bail!("--train-every 0: at least 1");
                }
            }
            other => bail!("unknown option {other}"),
        }
    }
    let task_set = TaskSet::try_from(set).map_err(|e| anyhow::anyhow!("--set {set}: {e:?}"))?;
    println!(
        "training throughput: set {set}, seed {seed}, {missions} missions per learner, threads \
         {threads:?}, a learning step every {train_every} auction(s)"
    );
    for method in methods {
        let mut plan = TrainPlan::new(
            method,
            Settings::paper(task_set).validate()?,
            missions,
            seed,
        );
        plan.bdq.train_every = train_every;
        plan.multi.agent.train_every = train_every;
        let mut env = MissionEnv::new(plan.settings, plan.reward);
        let (t, cpu, all) = (Instant::now(), thread_cpu_seconds(), process_cpu_seconds());
        let (auctions, updates) = match method {
            LearnerKind::Bdq => {
                let mut l = Bdq::for_env(plan.bdq.clone(), &env)?;
                l.set_threads(threads);
                learner::train(&mut l, &mut env, missions, |_| ());
                (l.steps(), l.updates())
            }
            LearnerKind::MaT | LearnerKind::MaS => {
                let mut l = MultiAgent::for_env(plan.multi.clone(), &env)?;
                l.set_threads(threads);
                learner::train(&mut l, &mut env, missions, |_| ());
                (l.steps(), l.updates())
            }
        };
        let secs = t.elapsed().as_secs_f64();
        let (cpu, all) = (thread_cpu_seconds() - cpu, process_cpu_seconds() - all);
        println!(
            "{:<4} {missions} missions: wall {secs:.2} s ({:.2} missions/s), CPU {cpu:.2} s \
             ({:.2} missions/s), process CPU {all:.2} s; {auctions} auctions, {updates} \
             learning steps ({:.3} ms of the thread's CPU per learning step, all included)",
            method.name(),
            missions as f64 / secs,
            missions as f64 / cpu,
            cpu * 1e3 / updates.max(1) as f64
        );
    }
    Ok(())
}

/// `v`, the value of option `a`, as a whole number.
fn number<T: std::str::FromStr>(a: &str, v: String) -> Result<T> {
    v.parse()
        .map_err(|_| anyhow::anyhow!("{a} {v}: not a whole number in range"))
}

/// The calling thread's CPU time, in seconds.
fn thread_cpu_seconds() -> f64 {
    seconds(rustix::time::clock_gettime(
        rustix::time::ClockId::ThreadCPUTime,
    ))
}

/// The process's CPU time (all its threads), in seconds.
fn process_cpu_seconds() -> f64 {
    seconds(rustix::time::clock_gettime(
        rustix::time::ClockId::ProcessCPUTime,
    ))
}

fn seconds(t: rustix::time::Timespec) -> f64 {
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}
