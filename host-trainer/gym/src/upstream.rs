//! Every item this crate takes from `robocluster-shared` and `robocluster-trainer`, in one
//! place: the rest of the crate uses only this module, so a move in those crates is a change
//! here alone. Nothing here computes the model: it names, wraps and converts.

use std::path::Path;

pub use robocluster_shared::action::{Action, DIMS, SUB_ACTIONS};
pub use robocluster_shared::mission::{Market, Metrics, Outcome};
pub use robocluster_shared::observation::STATE_LEN;
pub use robocluster_shared::rng::derive_seed;
pub use robocluster_shared::settings::{Settings, TaskSet, ValidSettings};
pub use robocluster_trainer::eval::{summarize, wilson95, MissionRow, Summary};
pub use robocluster_trainer::mission_env::{MissionEnv, RewardWeights};
pub use robocluster_trainer::rl::env::Env;
pub use robocluster_trainer::static_search::{SearchResult, Trial};

use crate::GymError;

/// Where the mission settings come from, before `set` and `battery_wh` are applied.
#[derive(Clone, Debug, PartialEq)]
pub enum ConfigSource {
    /// The paper's settings ([`Settings::paper`]).
    Paper,
    /// A TOML settings file, as `robocluster --config FILE` reads it.
    File(std::path::PathBuf),
    /// Settings keys and values, read as the lines of such a file.
    Table(toml::Table),
}

/// The settings of `config`, then `set` (1, 2 or 3) and `battery_wh` when given: the rules of
/// the CLI's `--config`, `--set` and `--battery` (`robocluster_trainer::settings_io`),
/// validated once they are all applied.
pub fn settings(
    set: Option<i64>,
    battery_wh: Option<f64>,
    config: &ConfigSource,
) -> Result<ValidSettings, GymError> {
    let mut s = match config {
        ConfigSource::Paper => Settings::paper(TaskSet::Set1),
        ConfigSource::File(p) => robocluster_trainer::settings_io::load(p)
            .map_err(|e| GymError::Config(format!("{e:#}")))?
            .into_inner(),
        ConfigSource::Table(t) => {
            let text = toml::to_string(t)
                .map_err(|e| GymError::Config(format!("config is not a settings table: {e}")))?;
            robocluster_trainer::settings_io::parse(&text)
                .map_err(|e| GymError::Config(format!("config: {e:#}")))?
                .into_inner()
        }
    };
    if let Some(n) = set {
        let n = u8::try_from(n)
            .map_err(|_| GymError::Config(format!("set must be 1, 2 or 3 (got {n})")))?;
        s.task_set = TaskSet::from_number(n)
            .map_err(|_| GymError::Config(format!("set must be 1, 2 or 3 (got {n})")))?;
    }
    if let Some(b) = battery_wh {
        s.battery_wh = b;
    }
    s.validate().map_err(|e| GymError::Config(format!("{e}")))
}

/// Reward weights: the trainer's defaults overlaid with `table` (the keys of a learner file's
/// `[reward]` table); unknown keys and non-finite weights are rejected.
pub fn reward_weights(table: Option<&toml::Table>) -> Result<RewardWeights, GymError> {
    let Some(t) = table else {
        return Ok(RewardWeights::default());
    };
    let w: RewardWeights = toml::Value::Table(t.clone())
        .try_into()
        .map_err(|e: toml::de::Error| GymError::Config(format!("reward: {}", e.message())))?;
    let back = toml::Table::try_from(w).map_err(|e| GymError::Config(format!("reward: {e}")))?;
    for (k, v) in &back {
        if v.as_float().is_some_and(|x| !x.is_finite()) {
            return Err(GymError::Config(format!(
                "reward: weight `{k}` must be a finite number"
            )));
        }
    }
    Ok(w)
}

/// The learners' environment over `settings`.
pub fn mission_env(settings: ValidSettings, weights: RewardWeights) -> MissionEnv {
    MissionEnv::new(settings, weights)
}

/// The metrics of the mission in progress in `env` (`None` before the first reset).
pub fn metrics(env: &MissionEnv) -> Option<&Metrics> {
    env.mission().map(|m| m.metrics())
}

/// The lowest battery fraction of the fleet in `env`'s mission.
pub fn min_battery(env: &MissionEnv) -> f64 {
    env.mission().map_or(1.0, |m| m.min_battery_fraction())
}

/// The Market auction's fixed action: keep every task, no battery threshold.
pub fn market_action() -> [u8; DIMS] {
    Market::default().action.levels()
}

/// A row as a JSON value, the object `robocluster evaluate --out FILE.json` writes per mission.
pub fn row_json(row: &MissionRow) -> Result<serde_json::Value, GymError> {
    serde_json::to_value(row).map_err(|e| GymError::Internal(format!("mission row: {e}")))
}

/// Rows read back from JSON objects of [`row_json`]'s schema.
pub fn rows_from_json(rows: serde_json::Value) -> Result<Vec<MissionRow>, GymError> {
    serde_json::from_value(rows)
        .map_err(|e| GymError::Value(format!("not mission rows (info[\"metrics\"] dicts): {e}")))
}

/// The tuned static search of `robocluster tune-static` (coordinate descent on training seeds).
pub fn tune_static(
    settings: &ValidSettings,
    missions: usize,
    seed: u64,
    passes: usize,
) -> Result<SearchResult, GymError> {
    robocluster_trainer::static_search::search(settings, missions, seed, passes, |_| {})
        .map_err(|e| GymError::Config(format!("{e:#}")))
}

/// Write `rows` and their summary to `path` (`.json` or `.csv`), atomically, in the schema of
/// `robocluster evaluate --out`.
pub fn write_results(path: &Path, rows: &[MissionRow]) -> Result<Summary, GymError> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    if !(ext.eq_ignore_ascii_case("json") || ext.eq_ignore_ascii_case("csv")) {
        return Err(GymError::Value(format!(
            "{}: the file name must end in .json or .csv",
            path.display()
        )));
    }
    let summary = summarize(rows);
    robocluster_trainer::eval::write_results(path, &summary, rows)
        .map_err(|e| GymError::Io(format!("{e:#}")))?;
    Ok(summary)
}

/// The rows of `robocluster evaluate --method market --missions N --seed S` (tests).
#[cfg(test)]
pub fn market_rows(settings: &ValidSettings, missions: usize, seed: u64) -> Vec<MissionRow> {
    use robocluster_trainer::eval::{run_missions, Runner};
    let make =
        || Box::new(Market::default()) as Box<dyn robocluster_shared::mission::Policy + Send>;
    run_missions(settings, &Runner::Policy(&make), missions, seed, None).unwrap_or_default()
}
