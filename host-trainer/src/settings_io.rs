//! Settings files (TOML) over [`Settings`]: unknown keys are rejected, every range is checked,
//! and an error names the key.

use std::path::Path;

use anyhow::{Context, Result};
use robocluster_shared::settings::{Settings, TaskSet, ValidSettings};

/// Load settings from a TOML file. Keys left out keep the paper's value
/// ([`Settings::paper`] for the file's `task_set`, set 1 when absent). The settings are
/// validated here, once, as they are parsed.
pub fn load(path: &Path) -> Result<ValidSettings> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read settings file {}", path.display()))?;
    parse(&text).with_context(|| format!("in settings file {}", path.display()))
}

/// A settings table that does not deserialize, as its one-line message: toml's `Display` is
/// a multi-line report ending in a newline, made for parse errors that point into a text;
/// this table has no text to point into.
fn toml_message(e: toml::de::Error) -> anyhow::Error {
    anyhow::Error::msg(e.message().to_owned())
}

/// Parse settings from TOML text (see [`load`]).
pub fn parse(text: &str) -> Result<ValidSettings> {
    let table: toml::Table = text.parse().context("not valid TOML")?;
    let set = match table.get("task_set") {
        None => TaskSet::Set1,
        Some(v) => {
            let n = v
                .as_integer()
                .filter(|n| (1..=3).contains(n))
                .with_context(|| format!("setting `task_set` must be 1, 2 or 3 (got {v})"))?;
            TaskSet::from_number(n as u8)?
        }
    };
    // Start from the paper's values for that set and overlay the file.
    let mut merged =
        toml::Table::try_from(Settings::paper(set)).context("internal: settings to TOML")?;
    for (k, v) in table {
        if !merged.contains_key(&k) {
            anyhow::bail!(
                "unknown setting `{k}` (allowed: {})",
                merged.keys().cloned().collect::<Vec<_>>().join(", ")
            );
        }
        merged.insert(k, v);
    }
    // Deserialized into `ValidSettings`: a value out of range is refused here, with
    // `SettingsError`'s message.
    let settings: ValidSettings = toml::Value::Table(merged)
        .try_into()
        .map_err(toml_message)?;
    check_host_limits(&settings)?;
    Ok(settings)
}

/// Largest initial battery accepted, in Wh (Table VI: 325): sums of batteries over 20 USVs,
/// ten times for Local 3250 Wh, and millions of missions stay finite in every summary.
pub const MAX_BATTERY_WH: f64 = 1e9;

/// The trainer's limits beyond [`Settings::validate`]: a battery of at most
/// [`MAX_BATTERY_WH`], so every number of a summary is finite.
pub fn check_host_limits(settings: &Settings) -> Result<()> {
    anyhow::ensure!(
        settings.battery_wh <= MAX_BATTERY_WH,
        "setting `battery_wh` must be at most {MAX_BATTERY_WH:e} Wh (got {:e}): larger \
         batteries overflow the summaries' sums",
        settings.battery_wh
    );
    Ok(())
}

/// The settings as TOML text (what `robocluster config --default` prints).
pub fn to_toml(settings: &Settings) -> Result<String> {
    Ok(toml::to_string(settings)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_of_the_paper_settings() {
        let s = Settings::paper(TaskSet::Set2);
        let text = to_toml(&s).unwrap();
        assert!(text.contains("task_set = 2"), "{text}");
        assert_eq!(*parse(&text).unwrap(), s);
    }

    #[test]
    fn partial_file_overlays_the_paper() {
        let s = parse("task_set = 3\nbattery_wh = 300.0\n")
            .unwrap()
            .into_inner();
        assert_eq!(
            s,
            Settings {
                battery_wh: 300.0,
                ..Settings::paper(TaskSet::Set3)
            }
        );
    }

    #[test]
    fn errors_name_the_key() {
        let e = parse("batery_wh = 3.0").unwrap_err().to_string();
        assert!(e.contains("unknown setting `batery_wh`"), "{e}");
        // Refused while the table deserializes (into `ValidSettings`), in `SettingsError`'s
        // words.
        let e = format!("{:#}", parse("battery_wh = -3.0").unwrap_err());
        assert_eq!(
            e,
            "setting `battery_wh` must be a finite number greater than 0"
        );
        let e = format!("{:#}", parse("task_set = 4").unwrap_err());
        assert!(e.contains("`task_set` must be 1, 2 or 3"), "{e}");
        let e = format!("{:#}", parse("usvs = \"many\"").unwrap_err());
        assert!(e.contains("usvs") || e.contains("invalid type"), "{e}");
    }

    /// Issue 23: the trainer is built for 256 USVs (shared's `fleet-256`); one more is refused
    /// with a message naming the variable and the features that raise the capacity.
    #[test]
    fn fleets_up_to_the_built_capacity() {
        use robocluster_shared::mission::{run_mission, Market};
        use robocluster_shared::settings::MAX_USVS;
        const { assert!(MAX_USVS >= 256) };
        let s = parse("usvs = 256\n").unwrap();
        let m = run_mission(&s, 1, &mut Market::default());
        assert!(m.outcome.is_some() && m.iterations > 0);
        let e = format!(
            "{:#}",
            parse(&format!("usvs = {}", MAX_USVS + 1)).unwrap_err()
        );
        assert!(
            e.contains("`usvs`")
                && e.contains("fleet capacity of")
                && e.contains("ROBOCLUSTER_MAX_USVS")
                && e.contains("fleet-1024"),
            "{e}"
        );
    }
}
