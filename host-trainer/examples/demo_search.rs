//! The demonstrator search of the `robocluster` protocol under other budgets (issue 15's
//! lever "a stronger demonstrator search"). For each training seed, the action that
//! `train --protocol robocluster --method M --set S --seed SEED` would demonstrate
//! ([`train::resolve_demonstrator`]: the tuned static search on the run's training side,
//! inside MA-T's mask for `ma-t`), under the budget given, printed as one CSV row. The search
//! sees training seeds only; score each action on the evaluation missions afterwards with
//! `robocluster evaluate --method static --action L0,...,L6 --set S --missions 1000 --seed 0`
//! (`scripts/demo_search.sh` does both).
//!
//! ```text
//! cargo run --release -p robocluster-trainer --example demo_search -- \
//!     --set 3 --method ma-t --seeds 0,1,2,3,4 --missions 1000 --passes 3 --restarts 0
//! ```
//!
//! Options: `--set K` (default 1), `--method bdq|ma-t|ma-s` (default bdq), `--seeds A,B,..`
//! (default 0,1,2,3,4), `--missions N` per trial, `--passes P`, `--restarts R` (defaults:
//! [`demos::TUNED_BUDGET`], the protocol's). Columns: method, set, seed, missions per trial,
//! passes, restarts, the action's levels (`L0 L1 ... L6`), and the search's wall seconds.
use std::time::Instant;

use anyhow::{bail, Context, Result};
use robocluster_shared::settings::{Settings, TaskSet};
use robocluster_trainer::demos::{self, DemoPolicy};
use robocluster_trainer::protocol::Protocol;
use robocluster_trainer::train::{self, LearnerKind, TrainPlan};

fn main() -> Result<()> {
    let (mut set, mut method, mut seeds) = (1u8, LearnerKind::Bdq, vec![0u64, 1, 2, 3, 4]);
    let mut budget = demos::TUNED_BUDGET;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().with_context(|| format!("{a} needs a value"));
        match a.as_str() {
            "--set" => set = value()?.parse()?,
            "--method" => {
                method = match value()?.as_str() {
                    "bdq" => LearnerKind::Bdq,
                    "ma-t" => LearnerKind::MaT,
                    "ma-s" => LearnerKind::MaS,
                    other => bail!("--method {other}: bdq, ma-t or ma-s"),
                }
            }
            "--seeds" => {
                seeds = value()?
                    .split(',')
                    .map(|s| s.parse().with_context(|| format!("--seeds: {s}")))
                    .collect::<Result<_>>()?
            }
            "--missions" => budget.missions = value()?.parse()?,
            "--passes" => budget.passes = value()?.parse()?,
            "--restarts" => budget.restarts = value()?.parse()?,
            other => bail!("unknown option {other}"),
        }
    }
    let task_set = TaskSet::try_from(set).with_context(|| format!("--set {set}"))?;
    println!("method,set,seed,missions,passes,restarts,action,seconds");
    for seed in seeds {
        let plan = TrainPlan::with_protocol(
            method,
            Settings::paper(task_set).validate()?,
            Protocol::Robocluster,
            seed,
        );
        let t = Instant::now();
        let resolved = train::resolve_demonstrator(&plan, &budget)?;
        let Some(DemoPolicy::Static(levels)) = resolved.demonstrator.map(|d| d.policy) else {
            bail!("the robocluster protocol's demonstrator did not resolve to one action");
        };
        let action: Vec<String> = levels.iter().map(u8::to_string).collect();
        println!(
            "{},{set},{seed},{},{},{},{},{:.1}",
            method.name(),
            budget.missions,
            budget.passes,
            budget.restarts,
            action.join(" "),
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
