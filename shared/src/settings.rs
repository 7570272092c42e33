//! Settings: the paper's fixed parameters (Table VI), the task sets (Table VIII), and every
//! value the paper leaves open (docs/model.md gives the reason for each default).

use crate::task::TaskType;

// `MAX_USVS`, `MAX_USVS_SOURCE` and `FleetIndex`, written by build.rs from the `fleet-*`
// features and `ROBOCLUSTER_MAX_USVS` (docs/model.md, "Fleet capacity").
include!(concat!(env!("OUT_DIR"), "/capacity.rs"));
/// Compile-time capacity: the most workers a task may ask for.
pub const MAX_WORKERS: usize = 8;

/// The three task sets of Table VIII. In settings files a set is its number: `task_set = 2`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(try_from = "u8", into = "u8"))]
pub enum TaskSet {
    /// Set 1: every job 0.3 CPU, 0.3 RAM (balanced).
    Set1 = 1,
    /// Set 2: mildly unbalanced.
    Set2 = 2,
    /// Set 3: strongly unbalanced.
    Set3 = 3,
}

/// Point 2 of issue 14: how Table III's printed effect `Min((X + mu1 w P) / K, cap)` is read
/// (docs/model.md, "Table III's effect formulas").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum EffectReading {
    /// The print, literally: `X_new = (X + mu1 w P) / K`, `K = H, D` or `H + D` (`K = 0` is
    /// read as no division). With `K < 1` it compounds: a few tasks complete a mission.
    Printed,
    /// VI-D's reading: `X_new = X + effect_scale * mu1 * w * P * slow(K)`, `slow` chosen by
    /// [`AreaSlowdown`]; 40 ideal tasks per mission type.
    Scaled,
}

/// Point 3 of issue 14: how the area's hazard and density slow the scaled gain.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum AreaSlowdown {
    /// The gain is divided by `1 + K`: the ideal count is `40 (1 + K)`, not VI-D's 40.
    Divide,
    /// The shortfall from the ideal task is raised to the power `1 + K`:
    /// gain = `g* (w P / (w_max 2))^(1 + K)`. The ideal task (five workers, no penalty) gains
    /// `g* = 1/40` in any area (VI-D's 40), and hazard and density make every
    /// imperfect task worse.
    Exponent,
}

/// Point 8 of issue 14: which area a USV draws its tasks from (III-B-2, "its local
/// understanding of mission progress").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum AreaView {
    /// Every USV reads the exact area at every auction.
    Exact,
    /// A USV knows the area as it last heard it: the auction's area, sent with the results to
    /// the USVs the auction gives a job (server of a staffed task or worker) (III-A-2:
    /// communication only at auctions and task distribution).
    LastHeard,
}

/// A job's needs, as fractions of one USV's distributed computing resources.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Needs {
    /// CPU (+GPU) share.
    pub cpu: f64,
    /// Memory share.
    pub mem: f64,
}

impl TryFrom<u8> for TaskSet {
    type Error = SettingsError;
    fn try_from(n: u8) -> Result<Self, SettingsError> {
        TaskSet::from_number(n)
    }
}

impl From<TaskSet> for u8 {
    fn from(s: TaskSet) -> u8 {
        s.number()
    }
}

impl TaskSet {
    /// The set from its number (1, 2 or 3).
    pub fn from_number(n: u8) -> Result<Self, SettingsError> {
        match n {
            1 => Ok(TaskSet::Set1),
            2 => Ok(TaskSet::Set2),
            3 => Ok(TaskSet::Set3),
            _ => Err(SettingsError {
                field: "task_set",
                problem: Problem::UnknownTaskSet,
            }),
        }
    }

    /// The set's number (1, 2 or 3).
    pub const fn number(self) -> u8 {
        self as u8
    }

    /// Table VIII: the CPU and RAM one worker job of type `t` needs in this set.
    pub const fn worker_needs(self, t: TaskType) -> Needs {
        let (cpu, mem) = match (self, t) {
            (TaskSet::Set1, _) => (0.3, 0.3),
            (TaskSet::Set2, TaskType::Exploration) => (0.2, 0.4),
            (TaskSet::Set2, TaskType::Search) => (0.4, 0.2),
            (TaskSet::Set2, TaskType::Rescue) => (0.3, 0.3),
            (TaskSet::Set2, TaskType::PathPlanning) => (0.35, 0.25),
            (TaskSet::Set2, TaskType::Merging) => (0.25, 0.35),
            (TaskSet::Set3, TaskType::Exploration) => (0.1, 0.5),
            (TaskSet::Set3, TaskType::Search) => (0.5, 0.1),
            (TaskSet::Set3, TaskType::Rescue) => (0.3, 0.3),
            (TaskSet::Set3, TaskType::PathPlanning) => (0.4, 0.2),
            (TaskSet::Set3, TaskType::Merging) => (0.2, 0.4),
        };
        Needs { cpu, mem }
    }

    /// The mean worker-job needs over the five types (0.3, 0.3 in every set): the decrement
    /// between a USV's successive capacity bids.
    pub fn mean_worker_needs(self) -> Needs {
        let mut cpu = 0.0;
        let mut mem = 0.0;
        for t in TaskType::ALL {
            let n = self.worker_needs(t);
            cpu += n.cpu;
            mem += n.mem;
        }
        Needs {
            cpu: cpu / 5.0,
            mem: mem / 5.0,
        }
    }
}

/// Why a setting was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Problem {
    /// Must be a finite number above zero.
    NotPositive,
    /// Must be finite and at least zero.
    Negative,
    /// Must lie in `[0, 1]`.
    NotAFraction,
    /// A USV's local load leaves no room for a server job.
    NoRoomForServer,
    /// Above the compile-time capacity or the allowed range.
    TooLarge,
    /// More USVs than this build's fleet capacity [`MAX_USVS`].
    AboveFleetCapacity,
    /// A range whose low end is above its high end.
    EmptyRange,
    /// Not 1, 2 or 3.
    UnknownTaskSet,
    /// More workers per task than USVs that could host them.
    MoreWorkersThanUsvs,
    /// The minimum number of workers exceeds the maximum.
    MinAboveMax,
}

/// A rejected setting: the field's name and what is wrong with it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SettingsError {
    /// The field, as named in the TOML settings file.
    pub field: &'static str,
    /// What is wrong.
    pub problem: Problem,
}

impl core::fmt::Display for SettingsError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let what = match self.problem {
            Problem::NotPositive => "must be a finite number greater than 0",
            Problem::Negative => "must be a finite number >= 0",
            Problem::NotAFraction => "must lie in [0, 1]",
            Problem::NoRoomForServer => "leaves no room for a server job (local + server CPU > 1)",
            Problem::TooLarge => "is above the allowed maximum",
            Problem::AboveFleetCapacity => {
                return write!(
                    f,
                    "setting `{}` is above this build's fleet capacity of {} USVs ({}); \
                     rebuild with ROBOCLUSTER_MAX_USVS=N or a cargo feature `fleet-64`, \
                     `fleet-128`, `fleet-256` or `fleet-1024` of robocluster-shared to raise it",
                    self.field, MAX_USVS, MAX_USVS_SOURCE
                )
            }
            Problem::EmptyRange => "is an empty range (low > high)",
            Problem::UnknownTaskSet => "must be 1, 2 or 3",
            Problem::MoreWorkersThanUsvs => "asks for more workers than the fleet has USVs",
            Problem::MinAboveMax => "is larger than max_workers",
        };
        write!(f, "setting `{}` {}", self.field, what)
    }
}

impl core::error::Error for SettingsError {}

/// Every parameter of a mission. [`Settings::paper`] gives the paper's values (Table VI) and
/// this project's documented choices where the paper is silent.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields, default))]
pub struct Settings {
    /// Table VI: MRS size (20).
    pub usvs: usize,
    /// Table VI: battery capacity per USV, Wh (325).
    pub battery_wh: f64,
    /// Table VI: duration of one iteration, minutes (3).
    pub iteration_minutes: f64,
    /// Table VI: maximum number of workers per task (5).
    pub max_workers: usize,
    /// Table VI: iterations a task lasts (4).
    pub task_iterations: u32,
    /// Table VI: iterations between auctions (2).
    pub auction_every: u32,
    /// Table VI: gain of mission tasks, mu_1 (0.01).
    pub mu1: f64,
    /// Table VI: gain of regular tasks, mu_2 (0.025).
    pub mu2: f64,
    /// Table VI: lambda_P of eq. 8 (1).
    pub lambda_p: f64,
    /// Table VI: lambda_M of eq. 9 (1).
    pub lambda_m: f64,
    /// Table VIII: which task set.
    pub task_set: TaskSet,
    /// Table VIII note: a server job's CPU share (0.10).
    pub server_cpu: f64,
    /// Table VIII note: a server job's memory share (0.10).
    pub server_mem: f64,
    /// III-B-2: probability of not starting a task (0.1).
    pub p_none: f64,
    /// Issue 14 point 1: `true` restores the old reading, `p_none` as a weight beside
    /// Table III's (the real no-task probability is then `p_none / (p_none + sum weights)`);
    /// `false` (default) is III-B-2's probability.
    pub p_none_as_weight: bool,
    /// Issue 14 point 2: how Table III's printed effect is read.
    pub effect_reading: EffectReading,
    /// Issue 14 point 3: how hazard and density slow the scaled gain.
    pub area_slowdown: AreaSlowdown,
    /// Issue 14 point 6 (III-A): CPU share of a USV's local tasks (navigation, obstacle
    /// avoidance) when it follows no specific path. It enters eq. 12's rho and is not offered.
    pub local_cpu: f64,
    /// Issue 14 point 6: the local CPU share on a specific path (navigation along it).
    pub local_cpu_path: f64,
    /// Issue 14 point 8: which area a USV draws its tasks from.
    pub area_view: AreaView,
    /// Choice: fewest workers a task needs to run; fewer and it is cancelled (IV-A).
    pub min_workers: usize,
    /// Choice: `j_i` of eq. 8, path-planning need added per new job that moves.
    pub path_need_per_job: f64,
    /// Choice: `T_i` of eq. 9, merging need added per completed mission task.
    pub merge_need_per_task: f64,
    /// Choice: the scale of Table III's mission-task gain, fixed by the paper's one figure
    /// (40 ideal tasks per mission type): gain = scale * mu1 * w * P / (1 + K).
    pub effect_scale: f64,
    /// Choice: hazard `H` is drawn uniformly in `[hazard_min, hazard_max]` per mission.
    pub hazard_min: f64,
    /// Upper end of the hazard draw.
    pub hazard_max: f64,
    /// Choice: ROI density `D` is drawn uniformly in `[density_min, density_max]`.
    pub density_min: f64,
    /// Upper end of the density draw.
    pub density_max: f64,
    /// Choice: speed (km/h) of a USV whose server job explores (a specific path).
    pub speed_exploration_kmh: f64,
    /// Choice: speed (km/h) of a USV whose server job rescues (circling the target).
    pub speed_rescue_kmh: f64,
    /// Choice: speed (km/h) of a USV on no specific path (holding station, drifting with
    /// the search pattern).
    pub speed_cruise_kmh: f64,
    /// Choice: a mission not complete after this many iterations fails (cause: timeout).
    pub max_iterations: u32,
    /// Issue 14 point 7 (Table IV: "specific path" is a characteristic of server and worker
    /// jobs): whether the worker jobs of a moving task (exploration, rescue) follow its
    /// specific path too (`true`, the paper's flag), or only its server job does (`false`,
    /// default: with moving workers every Market mission fails at every calibration measured,
    /// docs/model.md, section 4).
    pub workers_follow_path: bool,
    /// Issue 14 point 4 (IV-B: "which minimum energy level a USV must have"): the action's
    /// battery thresholds are fractions of the capacity (`false`, default), or of the fleet's
    /// mean battery at the auction (`true`, the old model).
    pub relative_thresholds: bool,
}

impl Default for Settings {
    fn default() -> Self {
        Settings::paper(TaskSet::Set1)
    }
}

/// `Err` naming `field` and `problem`.
fn err(field: &'static str, problem: Problem) -> Result<(), SettingsError> {
    Err(SettingsError { field, problem })
}
/// `field` must be finite and above 0.
fn positive(field: &'static str, x: f64) -> Result<(), SettingsError> {
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        err(field, Problem::NotPositive)
    }
}
/// `field` must be finite and at least 0.
fn non_negative(field: &'static str, x: f64) -> Result<(), SettingsError> {
    if x.is_finite() && x >= 0.0 {
        Ok(())
    } else {
        err(field, Problem::Negative)
    }
}
/// `field` must be in [0, 1].
fn fraction(field: &'static str, x: f64) -> Result<(), SettingsError> {
    if (0.0..=1.0).contains(&x) {
        Ok(())
    } else {
        err(field, Problem::NotAFraction)
    }
}

impl Settings {
    /// The paper's settings (Table VI) for `task_set`, with this project's documented choices.
    pub const fn paper(task_set: TaskSet) -> Self {
        Settings {
            usvs: 20,
            battery_wh: 325.0,
            iteration_minutes: 3.0,
            max_workers: 5,
            task_iterations: 4,
            auction_every: 2,
            mu1: 0.01,
            mu2: 0.025,
            lambda_p: 1.0,
            lambda_m: 1.0,
            task_set,
            server_cpu: 0.10,
            server_mem: 0.10,
            p_none: 0.1,
            p_none_as_weight: false,
            effect_reading: EffectReading::Scaled,
            area_slowdown: AreaSlowdown::Exponent,
            local_cpu: 0.05,
            local_cpu_path: 0.10,
            area_view: AreaView::LastHeard,
            min_workers: 3,
            path_need_per_job: 0.05,
            merge_need_per_task: 0.05,
            effect_scale: 0.25,
            hazard_min: 0.0,
            hazard_max: 0.25,
            density_min: 0.0,
            density_max: 0.25,
            speed_exploration_kmh: 7.5,
            speed_rescue_kmh: 7.5,
            speed_cruise_kmh: 5.0,
            max_iterations: 1000,
            workers_follow_path: false,
            relative_thresholds: false,
        }
    }

    /// Check every field, once: the settings come back as a [`ValidSettings`], the type every
    /// function that needs them valid ([`Mission::new`](crate::mission::Mission::new) and the
    /// rest of the mission loop) takes. The error names the first field out of range.
    pub fn validate(self) -> Result<ValidSettings, SettingsError> {
        self.validate_fleet()?;
        self.validate_loads()?;
        self.validate_environment()?;
        Ok(ValidSettings(self))
    }

    /// [`Settings::validate`]'s fleet, battery, worker, task and auction checks, in order.
    fn validate_fleet(&self) -> Result<(), SettingsError> {
        if self.usvs == 0 {
            return err("usvs", Problem::NotPositive);
        }
        if self.usvs > MAX_USVS {
            return err("usvs", Problem::AboveFleetCapacity);
        }
        positive("battery_wh", self.battery_wh)?;
        positive("iteration_minutes", self.iteration_minutes)?;
        if self.max_workers == 0 {
            return err("max_workers", Problem::NotPositive);
        }
        if self.max_workers > MAX_WORKERS {
            return err("max_workers", Problem::TooLarge);
        }
        if self.max_workers > self.usvs {
            return err("max_workers", Problem::MoreWorkersThanUsvs);
        }
        if self.min_workers > self.max_workers {
            return err("min_workers", Problem::MinAboveMax);
        }
        if self.task_iterations == 0 {
            return err("task_iterations", Problem::NotPositive);
        }
        if self.auction_every == 0 {
            return err("auction_every", Problem::NotPositive);
        }
        Ok(())
    }

    /// [`Settings::validate`]'s rates and CPU shares, in order.
    fn validate_loads(&self) -> Result<(), SettingsError> {
        non_negative("mu1", self.mu1)?;
        non_negative("mu2", self.mu2)?;
        non_negative("lambda_p", self.lambda_p)?;
        non_negative("lambda_m", self.lambda_m)?;
        fraction("server_cpu", self.server_cpu)?;
        fraction("server_mem", self.server_mem)?;
        fraction("p_none", self.p_none)?;
        fraction("local_cpu", self.local_cpu)?;
        fraction("local_cpu_path", self.local_cpu_path)?;
        for (field, local) in [
            ("local_cpu", self.local_cpu),
            ("local_cpu_path", self.local_cpu_path),
        ] {
            if local + self.server_cpu > 1.0 {
                return err(field, Problem::NoRoomForServer);
            }
        }
        Ok(())
    }

    /// [`Settings::validate`]'s needs, effects, hazard, density, speed and length checks, in order.
    fn validate_environment(&self) -> Result<(), SettingsError> {
        non_negative("path_need_per_job", self.path_need_per_job)?;
        non_negative("merge_need_per_task", self.merge_need_per_task)?;
        positive("effect_scale", self.effect_scale)?;
        fraction("hazard_min", self.hazard_min)?;
        fraction("hazard_max", self.hazard_max)?;
        if self.hazard_min > self.hazard_max {
            return err("hazard_max", Problem::EmptyRange);
        }
        fraction("density_min", self.density_min)?;
        fraction("density_max", self.density_max)?;
        if self.density_min > self.density_max {
            return err("density_max", Problem::EmptyRange);
        }
        for (field, v) in [
            ("speed_exploration_kmh", self.speed_exploration_kmh),
            ("speed_rescue_kmh", self.speed_rescue_kmh),
            ("speed_cruise_kmh", self.speed_cruise_kmh),
        ] {
            non_negative(field, v)?;
            if v > 20.0 {
                return err(field, Problem::TooLarge);
            }
        }
        if self.max_iterations == 0 {
            return err("max_iterations", Problem::NotPositive);
        }
        if self.max_iterations > 1_000_000 {
            return err("max_iterations", Problem::TooLarge);
        }
        Ok(())
    }
}

/// [`Settings`] that passed [`Settings::validate`], and the proof of it: the field is private
/// and [`Settings::validate`] (or [`TryFrom<Settings>`], the same check) is the only way to
/// make one, so a function taking `&ValidSettings` (as
/// [`Mission::new`](crate::mission::Mission::new)) never checks again and cannot fail on them.
///
/// Read the fields through [`Deref`](core::ops::Deref) (`valid.usvs`); to change one, take the
/// settings out with [`ValidSettings::into_inner`], change them and validate again. With the
/// `serde` feature it serializes as the inner [`Settings`] (the same bytes) and deserializes
/// through [`TryFrom<Settings>`]: a file with a value out of range is refused while it is
/// parsed, with [`SettingsError`]'s message.
///
/// There is no infallible `ValidSettings::paper`: the paper's 20 USVs are above the fleet
/// capacity of a build with `ROBOCLUSTER_MAX_USVS` below 20, so even they are checked by the
/// caller, `Settings::paper(set).validate()?` (a test proves them valid in the default build).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(try_from = "Settings", into = "Settings"))]
pub struct ValidSettings(Settings);

impl ValidSettings {
    /// The settings, to change (they must then be validated again).
    pub const fn into_inner(self) -> Settings {
        self.0
    }
}

impl core::ops::Deref for ValidSettings {
    type Target = Settings;
    fn deref(&self) -> &Settings {
        &self.0
    }
}

impl TryFrom<Settings> for ValidSettings {
    type Error = SettingsError;
    /// [`Settings::validate`].
    fn try_from(s: Settings) -> Result<Self, SettingsError> {
        s.validate()
    }
}

impl From<ValidSettings> for Settings {
    fn from(v: ValidSettings) -> Settings {
        v.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The error's message, without an allocator.
    fn alloc_free_text(e: &dyn core::fmt::Display) -> heapless::String<512> {
        use core::fmt::Write;
        let mut s = heapless::String::new();
        write!(s, "{e}").unwrap();
        s
    }

    #[test]
    fn table_vi_defaults() {
        let s = Settings::paper(TaskSet::Set1);
        assert_eq!(s.usvs, 20);
        assert_eq!(s.battery_wh, 325.0);
        assert_eq!(s.iteration_minutes, 3.0);
        assert_eq!(s.max_workers, 5);
        assert_eq!(s.task_iterations, 4);
        assert_eq!(s.auction_every, 2);
        assert_eq!(
            (s.mu1, s.mu2, s.lambda_p, s.lambda_m),
            (0.01, 0.025, 1.0, 1.0)
        );
        assert_eq!((s.server_cpu, s.server_mem, s.p_none), (0.1, 0.1, 0.1));
        assert_eq!(s.validate().map(ValidSettings::into_inner), Ok(s));
    }

    /// The paper's settings of every set are valid in this build (the default capacity, 32
    /// USVs, holds their 20).
    #[test]
    fn the_paper_settings_are_valid() {
        for set in [TaskSet::Set1, TaskSet::Set2, TaskSet::Set3] {
            let s = Settings::paper(set);
            let v = s.validate().unwrap();
            assert_eq!(*v, s);
            assert_eq!(ValidSettings::try_from(s), Ok(v));
            assert_eq!(Settings::from(v), s);
        }
    }

    /// No constructor makes a `ValidSettings` of bad settings: each refuses them with the
    /// error `Settings::validate` names.
    #[test]
    fn no_valid_settings_from_bad_ones() {
        let bad = Settings {
            p_none: 1.5,
            ..Settings::paper(TaskSet::Set2)
        };
        let e = SettingsError {
            field: "p_none",
            problem: Problem::NotAFraction,
        };
        assert_eq!(bad.validate(), Err(e));
        assert_eq!(ValidSettings::try_from(bad), Err(e));
        assert_eq!(
            alloc_free_text(&e).as_str(),
            "setting `p_none` must lie in [0, 1]"
        );
    }

    /// Through serde a `ValidSettings` is its inner `Settings`: the same JSON, read back
    /// equal; and bad settings are refused while they are parsed, with `SettingsError`'s
    /// message.
    #[cfg(feature = "serde")]
    #[test]
    fn valid_settings_through_serde() {
        let s = Settings {
            usvs: 12,
            ..Settings::paper(TaskSet::Set3)
        };
        let v = s.validate().unwrap();
        let json = serde_json::to_string(&v).unwrap();
        assert_eq!(json, serde_json::to_string(&s).unwrap());
        assert_eq!(serde_json::from_str::<ValidSettings>(&json).unwrap(), v);

        let bad = serde_json::to_string(&Settings {
            battery_wh: -1.0,
            ..s
        })
        .unwrap();
        assert!(serde_json::from_str::<Settings>(&bad).is_ok());
        let e = serde_json::from_str::<ValidSettings>(&bad).unwrap_err();
        assert_eq!(
            alloc_free_text(&e).as_str(),
            "setting `battery_wh` must be a finite number greater than 0"
        );
        let e = serde_json::from_str::<ValidSettings>(r#"{"usvs": 4}"#).unwrap_err();
        assert_eq!(
            alloc_free_text(&e).as_str(),
            "setting `max_workers` asks for more workers than the fleet has USVs"
        );
    }

    #[test]
    fn table_viii_rows() {
        use TaskType::*;
        let n = |set: TaskSet, t| {
            let x = set.worker_needs(t);
            (x.cpu, x.mem)
        };
        for t in TaskType::ALL {
            assert_eq!(n(TaskSet::Set1, t), (0.3, 0.3));
        }
        assert_eq!(n(TaskSet::Set2, Exploration), (0.2, 0.4));
        assert_eq!(n(TaskSet::Set2, Search), (0.4, 0.2));
        assert_eq!(n(TaskSet::Set2, Rescue), (0.3, 0.3));
        assert_eq!(n(TaskSet::Set2, PathPlanning), (0.35, 0.25));
        assert_eq!(n(TaskSet::Set2, Merging), (0.25, 0.35));
        assert_eq!(n(TaskSet::Set3, Exploration), (0.1, 0.5));
        assert_eq!(n(TaskSet::Set3, Search), (0.5, 0.1));
        assert_eq!(n(TaskSet::Set3, Rescue), (0.3, 0.3));
        assert_eq!(n(TaskSet::Set3, PathPlanning), (0.4, 0.2));
        assert_eq!(n(TaskSet::Set3, Merging), (0.2, 0.4));
        // Each set needs as much CPU as memory on average (V-C).
        for set in [TaskSet::Set1, TaskSet::Set2, TaskSet::Set3] {
            let m = set.mean_worker_needs();
            assert!((m.cpu - 0.3).abs() < 1e-12 && (m.mem - 0.3).abs() < 1e-12);
        }
    }

    #[test]
    fn bad_settings_name_the_field() {
        let base = Settings::paper(TaskSet::Set1);
        let bad = |f: fn(&mut Settings)| {
            let mut s = base;
            f(&mut s);
            s.validate().unwrap_err()
        };
        assert_eq!(bad(|s| s.battery_wh = -1.0).field, "battery_wh");
        assert_eq!(bad(|s| s.battery_wh = f64::NAN).field, "battery_wh");
        let e = bad(|s| {
            s.usvs = 4;
        });
        assert_eq!(
            e,
            SettingsError {
                field: "max_workers",
                problem: Problem::MoreWorkersThanUsvs
            }
        );
        assert_eq!(bad(|s| s.usvs = 0).field, "usvs");
        let e = bad(|s| s.usvs = MAX_USVS + 1);
        assert_eq!(e.problem, Problem::AboveFleetCapacity);
        let text = alloc_free_text(&e);
        assert!(text.contains("ROBOCLUSTER_MAX_USVS") && text.contains("fleet-256"));
        assert!(text.contains(MAX_USVS_SOURCE));
        assert_eq!(bad(|s| s.min_workers = 6).field, "min_workers");
        assert_eq!(bad(|s| s.hazard_min = 0.9).field, "hazard_max");
        assert_eq!(TaskSet::from_number(4).unwrap_err().field, "task_set");
        assert_eq!(TaskSet::from_number(2), Ok(TaskSet::Set2));
    }
}
