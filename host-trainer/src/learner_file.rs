//! Learner settings files (`train --learner FILE`, TOML), as strict as `--config`: tables
//! `[bdq]`, `[multi]` (with `[multi.agent]`) and `[reward]` overlay a plan's values, every
//! unknown key is refused by its full name in every table, a value of the wrong type names
//! its key, and [`check`] range-checks every value of a plan (NaN and infinities refused)
//! with the key in the message, so nothing non-finite reaches `train.json`. A table
//! `[demonstrator]` (`policy`, `missions`; [`crate::demos`]) sets the demonstrations
//! (`missions = 0`: none).
//!
//! One top-level key is allowed besides the tables: `protocol = "paper" | "robocluster"`, the
//! protocol the plan is built from ([`crate::protocol`]; `train` reads the file once as a
//! [`LearnerFile`], takes its [`protocol`](LearnerFile::protocol) to build the plan, then
//! [`applies`](LearnerFile::apply_to) it); [`apply`] refuses a file whose protocol is not the
//! plan's.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use robocluster_shared::action::{MISSION_TASK_DIMS, SUB_ACTIONS};
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::demos::{DemoPolicy, Demonstrator};
use crate::protocol::Protocol;
use crate::rl::bdq::{BdqConfig, DemoConfig, TdLoss};
use crate::train::TrainPlan;

/// The tables a learner file may hold.
pub const TABLES: [&str; 4] = ["bdq", "multi", "reward", "demonstrator"];

/// Widest hidden layer accepted (the paper-sized network is 512 wide).
pub const MAX_WIDTH: usize = 4096;

/// Most trunk layers accepted.
pub const MAX_TRUNK_LAYERS: usize = 8;

/// Largest replay memory accepted (Table VII: 256).
pub const MAX_MEMORY: usize = 10_000_000;

/// Largest magnitude of a reward weight.
pub const MAX_REWARD_WEIGHT: f32 = 1e6;

/// Keys a learner file cannot set: the plan derives them (the run's `--seed`, the
/// settings' auction period).
const DERIVED: [&str; 2] = ["seed", "iterations_per_step"];

/// The largest `learning_starts` accepted: transitions before the first learning step.
pub const MAX_LEARNING_STARTS: u64 = 100_000_000;

/// A learner file's text, read once: its protocol ([`protocol`](Self::protocol)) chooses the
/// plan, which it is then applied to ([`apply_to`](Self::apply_to)).
#[derive(Clone, Debug)]
pub struct LearnerFile {
    path: PathBuf,
    text: String,
}

impl LearnerFile {
    /// Reads the file at `path`.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read learner settings {}", path.display()))?;
        Ok(LearnerFile {
            path: path.to_path_buf(),
            text,
        })
    }

    /// The path it was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Its `protocol` key, if any (the rest of the file is not checked here).
    pub fn protocol(&self) -> Result<Option<Protocol>> {
        let at = self.path.display();
        let table: toml::Table = self
            .text
            .parse()
            .with_context(|| format!("in learner settings {at}: not valid TOML"))?;
        table
            .get(PROTOCOL_KEY)
            .map(protocol_value)
            .transpose()
            .with_context(|| format!("in learner settings {at}"))
    }

    /// Applies it to `plan` ([`apply`]); the error names the file and the key.
    pub fn apply_to(&self, plan: &mut TrainPlan) -> Result<()> {
        apply(plan, &self.text)
            .with_context(|| format!("in learner settings {}", self.path.display()))
    }
}

/// Reads a learner file and applies it to `plan` (see the module documentation); the error
/// names the file and the key.
pub fn load(plan: &mut TrainPlan, path: &Path) -> Result<()> {
    LearnerFile::read(path)?.apply_to(plan)
}

/// Applies learner-file text to `plan`: keys given replace the plan's, keys left out keep
/// them; then [`check`]s the result. `plan` is unchanged on error.
pub fn apply(plan: &mut TrainPlan, text: &str) -> Result<()> {
    let table: toml::Table = text.parse().context("not valid TOML")?;
    let mut next = plan.clone();
    for (name, value) in &table {
        if name == PROTOCOL_KEY {
            let p = protocol_value(value)?;
            anyhow::ensure!(
                p == plan.protocol,
                "`protocol = \"{}\"`, but the plan was built from the `{}` protocol",
                p.name(),
                plan.protocol.name()
            );
            continue;
        }
        anyhow::ensure!(
            TABLES.contains(&name.as_str()),
            "unknown table `[{name}]` (allowed: {}, and the key `{PROTOCOL_KEY}`)",
            TABLES.map(|t| format!("[{t}]")).join(", ")
        );
        let t = value
            .as_table()
            .with_context(|| format!("`{name}` must be a table `[{name}]`"))?;
        match name.as_str() {
            "bdq" => {
                refuse_derived(t, "bdq")?;
                next.bdq = overlay_agent(&next.bdq, t, "bdq")?;
            }
            "multi" => {
                if let Some(a) = t.get("agent").and_then(|a| a.as_table()) {
                    refuse_derived(a, "multi.agent")?;
                }
                let seed = next.multi.agent.seed;
                next.multi.agent.seed = 0;
                next.multi = overlay(&next.multi, t, "multi")?;
                next.multi.agent.seed = seed;
            }
            "demonstrator" => {
                let base = next.demonstrator.unwrap_or(Demonstrator {
                    policy: DemoPolicy::TunedStatic,
                    missions: 0,
                });
                let d: Demonstrator = overlay(&base, t, "demonstrator")?;
                // `missions = 0` switches demonstrations off.
                next.demonstrator = (d.missions > 0).then_some(d);
            }
            _ => next.reward = overlay(&next.reward, t, "reward")?,
        }
    }
    check(&next)?;
    *plan = next;
    Ok(())
}

/// The top-level key naming a protocol.
pub const PROTOCOL_KEY: &str = "protocol";

/// The protocol a learner file names (`protocol = "..."`), if it names one; the error names
/// the file and the value.
pub fn protocol_of(path: &Path) -> Result<Option<Protocol>> {
    LearnerFile::read(path)?.protocol()
}

fn protocol_value(v: &toml::Value) -> Result<Protocol> {
    let s = v
        .as_str()
        .context("`protocol` must be a string: \"paper\" or \"robocluster\"")?;
    s.parse::<Protocol>().context("`protocol`")
}

/// Refuses the [`DERIVED`] keys in table `t` (named `prefix`).
fn refuse_derived(t: &toml::Table, prefix: &str) -> Result<()> {
    for k in DERIVED {
        anyhow::ensure!(
            !t.contains_key(k),
            "`{prefix}.{k}` cannot be set in a learner file: the plan derives it (the run's \
             --seed, the settings' auction period)"
        );
    }
    Ok(())
}

/// [`overlay`] of a BDQ's settings, its seed kept out of TOML (a `u64` TOML cannot hold).
fn overlay_agent(base: &BdqConfig, patch: &toml::Table, prefix: &str) -> Result<BdqConfig> {
    let plain = BdqConfig {
        seed: 0,
        ..base.clone()
    };
    Ok(BdqConfig {
        seed: base.seed,
        ..overlay(&plain, patch, prefix)?
    })
}

/// `base` with the keys of `patch` replaced (recursively in sub-tables); an unknown key or
/// a value of the wrong type is an error naming `prefix.key`.
pub fn overlay<T: Serialize + DeserializeOwned>(
    base: &T,
    patch: &toml::Table,
    prefix: &str,
) -> Result<T> {
    let mut base = toml::Table::try_from(base).context("internal: settings to TOML")?;
    fill_implicit(&mut base, prefix)?;
    let mut merged = base.clone();
    let mut leaves = Vec::new();
    merge(&mut merged, patch, prefix, &mut leaves)?;
    match T::deserialize(merged) {
        Ok(v) => Ok(v),
        Err(e) => {
            // Name the key: the first one that fails alone.
            for (path, value) in leaves {
                let mut one = base.clone();
                set(&mut one, &path[1..], value);
                if let Err(e) = T::deserialize(one) {
                    anyhow::bail!("`{}`: {}", path.join("."), e.message().trim());
                }
            }
            anyhow::bail!("`{prefix}`: {}", e.message().trim())
        }
    }
}

/// Puts back into a BDQ's settings table (`[bdq]`, or `[multi]`'s `agent`) the keys its
/// serialization leaves out while they hold their defaults (`BdqConfig`'s issue-15 levers,
/// absent from older files and kept out of `train.json` unless set), so a learner file may
/// set them.
fn fill_implicit(table: &mut toml::Table, prefix: &str) -> Result<()> {
    let agent = match prefix {
        "bdq" => Some(&mut *table),
        "multi" => table.get_mut("agent").and_then(toml::Value::as_table_mut),
        _ => None,
    };
    let Some(agent) = agent else {
        return Ok(());
    };
    let d = BdqConfig::default();
    let implicit = [
        ("n_step", toml::Value::try_from(d.n_step)),
        ("gradient_steps", toml::Value::try_from(d.gradient_steps)),
        ("exploration", toml::Value::try_from(d.exploration)),
        ("lr_decay", toml::Value::try_from(d.lr_decay)),
        ("priority", toml::Value::try_from(d.priority)),
        ("branch_epsilon", toml::Value::try_from(d.branch_epsilon)),
    ];
    for (k, v) in implicit {
        let v = v.with_context(|| format!("internal: `{k}` to TOML"))?;
        agent.entry(k).or_insert(v);
    }
    Ok(())
}

/// Merges `patch` into `base`, refusing keys `base` lacks; records every replaced leaf
/// with its path (starting with `prefix`).
fn merge(
    base: &mut toml::Table,
    patch: &toml::Table,
    prefix: &str,
    leaves: &mut Vec<(Vec<String>, toml::Value)>,
) -> Result<()> {
    let parts: Vec<String> = prefix.split('.').map(String::from).collect();
    merge_at(base, patch, &parts, leaves)
}

fn merge_at(
    base: &mut toml::Table,
    patch: &toml::Table,
    path: &[String],
    leaves: &mut Vec<(Vec<String>, toml::Value)>,
) -> Result<()> {
    for (k, v) in patch {
        let mut p = path.to_vec();
        p.push(k.clone());
        let Some(slot) = base.get_mut(k) else {
            let mut allowed: Vec<&String> = base.keys().collect();
            allowed.sort();
            anyhow::bail!(
                "unknown key `{}` (allowed in `[{}]`: {})",
                p.join("."),
                path.join("."),
                allowed
                    .iter()
                    .map(|s| s.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        };
        match (slot.as_table_mut(), v.as_table()) {
            (Some(b), Some(t)) => merge_at(b, t, &p, leaves)?,
            _ => {
                *slot = v.clone();
                leaves.push((p, v.clone()));
            }
        }
    }
    Ok(())
}

/// Sets the value at `path` (relative to `table`), creating nothing that is missing.
fn set(table: &mut toml::Table, path: &[String], value: toml::Value) {
    match path {
        [] => {}
        [k] => {
            table.insert(k.clone(), value);
        }
        [k, rest @ ..] => {
            if let Some(t) = table.get_mut(k).and_then(|t| t.as_table_mut()) {
                set(t, rest, value);
            }
        }
    }
}

/// A finite `x` in `lo..=hi`, else an error naming `key`.
fn range(key: &str, x: f64, lo: f64, hi: f64) -> Result<()> {
    anyhow::ensure!(
        x.is_finite() && (lo..=hi).contains(&x),
        "`{key}` must be a finite number in [{lo}, {hi}] (got {x})"
    );
    Ok(())
}

/// A finite `x > 0` at most `hi`, else an error naming `key`.
fn positive(key: &str, x: f64, hi: f64) -> Result<()> {
    anyhow::ensure!(
        x.is_finite() && x > 0.0 && x <= hi,
        "`{key}` must be a finite number in (0, {hi}] (got {x})"
    );
    Ok(())
}

/// An integer in `lo..=hi`, else an error naming `key`.
fn count(key: &str, n: u64, lo: u64, hi: u64) -> Result<()> {
    anyhow::ensure!(
        (lo..=hi).contains(&n),
        "`{key}` must be an integer in [{lo}, {hi}] (got {n})"
    );
    Ok(())
}

/// Most pre-training steps accepted.
pub const MAX_PRETRAIN_STEPS: u64 = 10_000_000;

/// Range-checks the demonstration settings of a BDQ (or a sub-agent), keys named under
/// `prefix`.
fn check_demo(c: &DemoConfig, prefix: &str) -> Result<()> {
    let k = |name: &str| format!("{prefix}.demo.{name}");
    range(&k("margin_weight"), f64::from(c.margin_weight), 0.0, 1e6)?;
    range(&k("margin"), f64::from(c.margin), 0.0, 1e6)?;
    count(
        &k("pretrain_steps"),
        c.pretrain_steps,
        0,
        MAX_PRETRAIN_STEPS,
    )?;
    range(&k("batch_share"), f64::from(c.batch_share), 0.0, 1.0)
}

/// Range-checks a BDQ's (or a sub-agent's) settings, keys named under `prefix`, and runs
/// the levers' own checks ([`BdqConfig::problem`]) for a learner of `branches` branches.
pub fn check_agent(c: &BdqConfig, prefix: &str, branches: usize) -> Result<()> {
    check_demo(&c.demo, prefix)?;
    let k = |name: &str| format!("{prefix}.{name}");
    positive(&k("learning_rate"), c.learning_rate, 1.0)?;
    positive(&k("adam_epsilon"), f64::from(c.adam_epsilon), 1.0)?;
    range(&k("gamma"), f64::from(c.gamma), 0.0, 1.0)?;
    count(
        &k("target_update_every"),
        c.target_update_every,
        1,
        u64::MAX,
    )?;
    count(
        &k("iterations_per_step"),
        c.iterations_per_step,
        1,
        u64::MAX,
    )?;
    let cap = c.memory_capacity as u64;
    count(&k("memory_capacity"), cap, 1, MAX_MEMORY as u64)?;
    count(&k("batch_size"), c.batch_size as u64, 1, cap)?;
    // Counted in transitions seen, not held (issue 22): it may exceed the memory.
    count(
        &k("learning_starts"),
        c.learning_starts as u64,
        0,
        MAX_LEARNING_STARTS,
    )?;
    count(&k("train_every"), c.train_every, 1, u64::MAX)?;
    range(&k("grad_clip_norm"), f64::from(c.grad_clip_norm), 0.0, 1e30)?;
    if let TdLoss::Huber(d) = c.loss {
        positive(&k("loss.Huber"), f64::from(d), 1e30)?;
    }
    range(&k("epsilon.start"), f64::from(c.epsilon.start), 0.0, 1.0)?;
    range(&k("epsilon.end"), f64::from(c.epsilon.end), 0.0, 1.0)?;
    count(
        &k("trunk"),
        c.trunk.len() as u64,
        1,
        MAX_TRUNK_LAYERS as u64,
    )
    .context("the number of trunk layers")?;
    for (i, &w) in c.trunk.iter().enumerate() {
        count(
            &format!("{prefix}.trunk[{i}]"),
            w as u64,
            1,
            MAX_WIDTH as u64,
        )?;
    }
    count(
        &k("value_hidden"),
        c.value_hidden as u64,
        1,
        MAX_WIDTH as u64,
    )?;
    count(
        &k("branch_hidden"),
        c.branch_hidden as u64,
        1,
        MAX_WIDTH as u64,
    )?;
    // The levers' checks last, so that a key the ranges above name is named by its key.
    match c.problem(branches) {
        Some(why) => anyhow::bail!("`{prefix}`: {why}"),
        None => Ok(()),
    }
}

/// Range-checks every learner value of `plan` (both learners' settings and the reward
/// weights), naming the key: what `train` and `train --resume` accept.
pub fn check(plan: &TrainPlan) -> Result<()> {
    if let Some(d) = &plan.demonstrator {
        d.check()?;
    }
    // BDQ has one branch per action dimension; every multi-agent sub-agent has one branch.
    check_agent(&plan.bdq, "bdq", robocluster_shared::action::DIMS)?;
    check_agent(&plan.multi.agent, "multi.agent", 1)?;
    count(
        "multi.mission_budget",
        plan.multi.mission_budget as u64,
        0,
        MISSION_TASK_DIMS
            .iter()
            .map(|&d| SUB_ACTIONS[d] as u64 - 1)
            .sum(),
    )?;
    plan.multi.grouping(&SUB_ACTIONS).context("`multi.kind`")?;
    let m = f64::from(MAX_REWARD_WEIGHT);
    for (name, w) in toml::Table::try_from(plan.reward)? {
        let w = w.as_float().unwrap_or(f64::NAN);
        range(&format!("reward.{name}"), w, -m, m)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use robocluster_shared::settings::{Settings, TaskSet};

    use crate::train::LearnerKind;

    fn plan() -> TrainPlan {
        TrainPlan::new(
            LearnerKind::MaT,
            Settings::paper(TaskSet::Set1).validate().unwrap(),
            40,
            7,
        )
    }

    fn err(text: &str) -> String {
        let mut p = plan();
        let before = serde_json::to_string(&p).unwrap();
        let e = format!("{:#}", apply(&mut p, text).unwrap_err());
        assert_eq!(serde_json::to_string(&p).unwrap(), before, "plan unchanged");
        e
    }

    #[test]
    fn unknown_keys_are_refused_by_full_name_in_every_table() {
        for (text, key) in [
            ("[bdq]\nlearnin_rate = 0.1", "`bdq.learnin_rate`"),
            ("[bdq.epsilon]\nstrat = 0.5", "`bdq.epsilon.strat`"),
            ("[multi]\nkinds = \"ma_s\"", "`multi.kinds`"),
            ("[multi.agent]\ngama = 0.5", "`multi.agent.gama`"),
            (
                "[multi.agent.epsilon]\nend_ = 0.5",
                "`multi.agent.epsilon.end_`",
            ),
            ("[reward]\nprogres = 1.0", "`reward.progres`"),
        ] {
            let e = err(text);
            assert!(e.contains(&format!("unknown key {key}")), "{text}: {e}");
        }
        assert!(err("[bdqq]\ngamma = 0.5").contains("unknown table `[bdqq]`"));
        assert!(err("gamma = 0.5").contains("unknown table `[gamma]`"));
    }

    /// Issue 15's levers, which `train.json` leaves out while they hold their defaults, can be
    /// set in `[bdq]` and `[multi.agent]`; a wrong value names the key.
    #[test]
    fn levers_can_be_set_though_train_json_omits_them() {
        let mut p = plan();
        apply(
            &mut p,
            "[bdq]\nn_step = 3\ngradient_steps = 2\nexploration = \"joint\"\n\
             lr_decay = { final_fraction = 0.1, episodes_to_final = 200 }\n\
             priority = { alpha = 0.6, beta_episodes = 200 }\n\
             [multi.agent]\nn_step = 2\n[multi.agent.lr_decay]\nfinal_fraction = 0.5",
        )
        .unwrap();
        assert_eq!((p.bdq.n_step, p.bdq.gradient_steps), (3, 2));
        assert_eq!(p.bdq.exploration, crate::rl::bdq::Exploration::Joint);
        assert_eq!(
            (p.bdq.lr_decay.final_fraction, p.bdq.lr_decay.episodes_to_final),
            (0.1, 200)
        );
        assert_eq!(
            (p.bdq.priority.alpha, p.bdq.priority.beta_episodes, p.bdq.priority.beta_start),
            (0.6, 200, 0.4)
        );
        assert_eq!(p.multi.agent.n_step, 2);
        assert_eq!(p.multi.agent.lr_decay.final_fraction, 0.5);
        assert_eq!(p.multi.agent.gradient_steps, 1);
        assert!(err("[bdq]\nexploration = \"boltzman\"").contains("`bdq.exploration`"));
        apply(
            &mut p,
            "[bdq]\nexploration = { boltzmann = { start = 1.0, end = 0.01 } }",
        )
        .unwrap();
        assert_eq!(
            p.bdq.exploration,
            crate::rl::bdq::Exploration::Boltzmann {
                start: 1.0,
                end: 0.01
            }
        );
        assert!(err("[bdq.lr_decay]\nfinal = 0.1").contains("`bdq.lr_decay.final`"));
        let rest = ", { start = 0.1, end = 0.1 }".repeat(5);
        apply(
            &mut p,
            &format!(
                "[bdq]\nexploration = \"per-branch\"\nbranch_epsilon = [\n\
                 {{ start = 1.0, end = 0.05, decay_episodes = 200 }},\n\
                 {{ start = 0.5, end = 0.01, decay_steps = 900 }}{rest}]"
            ),
        )
        .unwrap();
        apply(&mut p, "[multi.agent]\nexploration = { noisy = { sigma_0 = 0.5 } }").unwrap();
        assert_eq!(
            p.multi.agent.exploration,
            crate::rl::bdq::Exploration::Noisy { sigma_0: 0.5 }
        );
        let b = &p.bdq.branch_epsilon;
        assert_eq!(b.len(), 7);
        assert_eq!((b[0].start, b[0].end, b[0].decay_episodes, b[0].decay_steps), (1.0, 0.05, 200, 0));
        assert_eq!((b[1].start, b[1].end, b[1].decay_episodes, b[1].decay_steps), (0.5, 0.01, 0, 900));
        // The levers' own checks run here, before `train` makes a run directory.
        for (text, needle) in [
            (
                "[bdq]\nbranch_epsilon = [{ start = 1.0, end = 0.1 }]",
                "`bdq`: branch_epsilon has 1 schedules for 7 branches",
            ),
            (
                "[multi.agent]\nexploration = { noisy = { sigma_0 = 0.0 } }",
                "`multi.agent`: exploration.noisy.sigma_0",
            ),
            (
                "[bdq]\nexploration = { boltzmann = { start = 0.0, end = 1.0 } }",
                "temperatures must be finite and > 0",
            ),
            (
                "[bdq]\nbranch_epsilon = [{ start = 1.0, ends = 0.1 }]",
                "`bdq.branch_epsilon`: unknown field `ends`",
            ),
        ] {
            let e = err(text);
            assert!(e.contains(needle), "{text}: {e}");
        }
    }

    #[test]
    fn the_protocol_key_must_name_the_plans_protocol() {
        let mut p = plan();
        apply(&mut p, "protocol = \"paper\"\n[bdq]\ngamma = 0.5").unwrap();
        assert_eq!(p.bdq.gamma, 0.5);
        let e = err("protocol = \"robocluster\"\n[bdq]\ngamma = 0.5");
        assert!(e.contains("`paper` protocol"), "{e}");
        assert!(err("protocol = \"table-vii\"").contains("unknown protocol `table-vii`"));
        assert!(err("protocol = 7").contains("`protocol` must be a string"));
        let mut r = plan();
        crate::protocol::Protocol::Robocluster.apply(&mut r);
        apply(&mut r, "protocol = \"robocluster\"").unwrap();
    }

    #[test]
    fn a_learner_file_overrides_the_protocols_learning_period() {
        // scripts/protocol_runs.sh's R, M and A kinds: the protocol at every auction.
        let mut r = plan();
        crate::protocol::Protocol::Robocluster.apply(&mut r);
        assert_eq!((r.bdq.train_every, r.multi.agent.train_every), (4, 4));
        apply(
            &mut r,
            "protocol = \"robocluster\"\n[bdq]\ntrain_every = 1\n[multi.agent]\ntrain_every = 1",
        )
        .unwrap();
        assert_eq!((r.bdq.train_every, r.multi.agent.train_every), (1, 1));
        assert_eq!(r.bdq.memory_capacity, crate::protocol::ROBOCLUSTER_MEMORY);
    }

    #[test]
    fn the_demonstrator_table_sets_checks_and_clears_demonstrations() {
        let mut p = plan();
        apply(
            &mut p,
            "[demonstrator]\npolicy = { static = [2, 1, 2, 1, 2, 1, 2] }\nmissions = 5",
        )
        .unwrap();
        assert_eq!(
            p.demonstrator,
            Some(Demonstrator {
                policy: DemoPolicy::Static([2, 1, 2, 1, 2, 1, 2]),
                missions: 5
            })
        );
        apply(&mut p, "[demonstrator]\nmissions = 0").unwrap();
        assert_eq!(p.demonstrator, None);
        apply(&mut p, "[demonstrator]\npolicy = \"market\"\nmissions = 3").unwrap();
        assert_eq!(p.demonstrator.map(|d| d.policy), Some(DemoPolicy::Market));
        let e = err("[demonstrator]\npolicy = { static = [9, 1, 2, 1, 2, 1, 2] }\nmissions = 5");
        assert!(e.contains("`demonstrator.policy`"), "{e}");
        let e = err("[demonstrator]\nmissions = 1000000");
        assert!(e.contains("`demonstrator.missions`"), "{e}");
        assert!(err("[demonstrator]\nmisions = 3").contains("unknown key `demonstrator.misions`"));
        for (text, key) in [
            ("[bdq.demo]\nbatch_share = 1.5", "`bdq.demo.batch_share`"),
            ("[bdq.demo]\nmargin = nan", "`bdq.demo.margin`"),
            (
                "[multi.agent.demo]\nmargin_weight = -1.0",
                "`multi.agent.demo.margin_weight`",
            ),
        ] {
            assert!(err(text).contains(key), "{text}");
        }
    }

    #[test]
    fn protocol_of_reads_the_key_or_none() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("l.toml");
        std::fs::write(&f, "protocol = \"robocluster\"\n").unwrap();
        assert_eq!(protocol_of(&f).unwrap(), Some(Protocol::Robocluster));
        std::fs::write(&f, "[bdq]\ngamma = 0.5\n").unwrap();
        assert_eq!(protocol_of(&f).unwrap(), None);
        std::fs::write(&f, "protocol = \"x\"\n").unwrap();
        let e = format!("{:#}", protocol_of(&f).unwrap_err());
        assert!(
            e.contains("l.toml") && e.contains("unknown protocol `x`"),
            "{e}"
        );
    }

    #[test]
    fn non_finite_and_out_of_range_values_are_refused_by_name() {
        for (text, key) in [
            ("[bdq]\nlearning_rate = nan", "`bdq.learning_rate`"),
            ("[bdq]\nlearning_rate = -1.0", "`bdq.learning_rate`"),
            ("[bdq]\ngamma = 2.0", "`bdq.gamma`"),
            ("[bdq]\ngamma = inf", "`bdq.gamma`"),
            ("[bdq]\nbatch_size = 0", "`bdq.batch_size`"),
            ("[bdq]\nbatch_size = 300", "`bdq.batch_size`"),
            ("[bdq]\ntrunk = []", "`bdq.trunk`"),
            ("[bdq]\ntrunk = [32, 0]", "`bdq.trunk[1]`"),
            ("[bdq]\nloss = { Huber = -1.0 }", "`bdq.loss.Huber`"),
            ("[bdq.epsilon]\nstart = 1.5", "`bdq.epsilon.start`"),
            (
                "[multi.agent]\nlearning_rate = nan",
                "`multi.agent.learning_rate`",
            ),
            ("[multi]\nmission_budget = 99", "`multi.mission_budget`"),
            ("[reward]\nprogress = nan", "`reward.progress`"),
            ("[reward]\nfailure = -inf", "`reward.failure`"),
        ] {
            let e = err(text);
            assert!(e.contains(key), "{text}: {e}");
        }
    }

    #[test]
    fn wrong_types_and_derived_keys_name_the_key() {
        let e = err("[bdq]\nbatch_size = \"many\"");
        assert!(e.contains("`bdq.batch_size`"), "{e}");
        let e = err("[bdq]\nvalue_hidden = -3");
        assert!(e.contains("`bdq.value_hidden`"), "{e}");
        let e = err("[multi]\nkind = \"ma_x\"");
        assert!(e.contains("`multi.kind`"), "{e}");
        let e = err("[bdq]\nseed = 3");
        assert!(e.contains("`bdq.seed` cannot be set"), "{e}");
        let e = err("[multi.agent]\niterations_per_step = 3");
        assert!(
            e.contains("`multi.agent.iterations_per_step` cannot be set"),
            "{e}"
        );
        assert!(err("[bdq]\n= 1").contains("not valid TOML"));
    }

    #[test]
    fn keys_left_out_keep_the_plan_and_the_seed_stays_the_runs() {
        let mut p = plan();
        p.seed = u64::MAX;
        p.multi.agent.seed = u64::MAX;
        p.bdq.seed = u64::MAX;
        let before = p.clone();
        apply(
            &mut p,
            "[bdq]\ngamma = 0.5\n[bdq.epsilon]\nend = 0.1\n\
             [multi]\nkind = \"ma_s\"\n[multi.agent]\ntrunk = [32]\n[reward]\ntime = 0.5\n",
        )
        .unwrap();
        assert_eq!(p.bdq.gamma, 0.5);
        assert_eq!(p.bdq.epsilon.end, 0.1);
        assert_eq!(p.bdq.epsilon.start, before.bdq.epsilon.start);
        assert_eq!(p.bdq.epsilon.decay_steps, before.bdq.epsilon.decay_steps);
        assert_eq!(p.bdq.seed, u64::MAX);
        assert_eq!(p.multi.agent.seed, u64::MAX);
        assert_eq!(p.multi.kind, crate::rl::multi::MultiKind::MaS);
        assert_eq!(p.multi.agent.trunk, [32]);
        assert_eq!(p.multi.agent.gamma, before.multi.agent.gamma);
        assert_eq!(p.reward.time, 0.5);
        assert_eq!(p.reward.progress, before.reward.progress);
        apply(&mut p, "[bdq]\nloss = { Huber = 1.0 }").unwrap();
        assert_eq!(p.bdq.loss, TdLoss::Huber(1.0));
    }

    #[test]
    fn the_default_plans_pass_the_checks() {
        for k in [LearnerKind::Bdq, LearnerKind::MaS, LearnerKind::MaT] {
            check(&TrainPlan::new(
                k,
                Settings::paper(TaskSet::Set3).validate().unwrap(),
                1,
                0,
            ))
            .unwrap();
        }
    }
}
