//! Tasks and their types (III-B, Tables III, IV, VIII).

/// The five task types (III-B-1). Mission tasks come first, in dependency order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum TaskType {
    /// Maps the area (mission task; moves).
    Exploration = 0,
    /// Examines critical sections (mission task; capped by exploration).
    Search = 1,
    /// Circles the target and diagnoses (mission task; moves; capped by search).
    Rescue = 2,
    /// Re-plans the fleet's paths (regular task; lowers Np).
    PathPlanning = 3,
    /// Merges data (regular task; lowers Nm). Table VIII calls it data synchronization.
    Merging = 4,
}

impl TaskType {
    /// The number of task types (Table VIII).
    pub const COUNT: usize = 5;

    /// All five types, in index order.
    pub const ALL: [TaskType; Self::COUNT] = [
        TaskType::Exploration,
        TaskType::Search,
        TaskType::Rescue,
        TaskType::PathPlanning,
        TaskType::Merging,
    ];

    /// This type's entry of a table with one entry per type in index order (`table[self as
    /// usize]`, with no index to check).
    pub(crate) fn entry<T>(self, table: &[T; Self::COUNT]) -> &T {
        let [exploration, search, rescue, path_planning, merging] = table;
        match self {
            TaskType::Exploration => exploration,
            TaskType::Search => search,
            TaskType::Rescue => rescue,
            TaskType::PathPlanning => path_planning,
            TaskType::Merging => merging,
        }
    }

    /// This type's entry of a table with one entry per type in index order, to change.
    pub(crate) fn entry_mut<T>(self, table: &mut [T; Self::COUNT]) -> &mut T {
        let [exploration, search, rescue, path_planning, merging] = table;
        match self {
            TaskType::Exploration => exploration,
            TaskType::Search => search,
            TaskType::Rescue => rescue,
            TaskType::PathPlanning => path_planning,
            TaskType::Merging => merging,
        }
    }

    /// The snake_case name used in CSV and JSON output.
    pub const fn name(self) -> &'static str {
        match self {
            TaskType::Exploration => "exploration",
            TaskType::Search => "search",
            TaskType::Rescue => "rescue",
            TaskType::PathPlanning => "path_planning",
            TaskType::Merging => "merging",
        }
    }
}

use crate::area::{clamp01, Area};
use crate::rng::Rng;
use crate::settings::{AreaSlowdown, EffectReading, Settings};

impl TaskType {
    /// Mission tasks (exploration, search, rescue) drive the mission; regular tasks
    /// (path planning, merging) lower the needs behind the penalty.
    pub const fn is_mission(self) -> bool {
        matches!(
            self,
            TaskType::Exploration | TaskType::Search | TaskType::Rescue
        )
    }

    /// Whether the task's server job makes its USV follow a specific path (Table IV):
    /// exploration maps the area, rescue circles the target. These are the tasks Table III
    /// forbids to a USV already on a specific path.
    pub const fn moves(self) -> bool {
        matches!(self, TaskType::Exploration | TaskType::Rescue)
    }

    /// The type with index `i` (0..5).
    pub const fn from_index(i: usize) -> Option<TaskType> {
        match i {
            0 => Some(TaskType::Exploration),
            1 => Some(TaskType::Search),
            2 => Some(TaskType::Rescue),
            3 => Some(TaskType::PathPlanning),
            4 => Some(TaskType::Merging),
            _ => None,
        }
    }
}

/// Table III, column "Probability": the (unnormalised) weight of starting each task type
/// for a USV that sees `area`; `on_path` is whether it already follows a specific path.
///
/// `p(E) = 1 - E` (0 on a specific path), `p(S) = E - S`, `p(R) = S - R` (0 on a specific
/// path), `p(Np) = max(0, Np)`, `p(Nm) = max(0, Nm)`.
pub fn table_iii_weights(area: &Area, on_path: bool) -> [f64; 5] {
    let nonneg = |x: f64| if x > 0.0 { x } else { 0.0 };
    [
        if on_path {
            0.0
        } else {
            nonneg(1.0 - area.exploration)
        },
        nonneg(area.exploration - area.search),
        if on_path {
            0.0
        } else {
            nonneg(area.search - area.rescue)
        },
        nonneg(area.path_need),
        nonneg(area.merge_need),
    ]
}

/// Draw the task a USV starts (III-B-2). By default `p_none` is a probability: with
/// probability `p_none` the USV starts nothing ("the need to wait for a more convenient
/// time"), otherwise it draws a type in proportion to the Table III weights (nothing when they
/// are all 0). With `p_none_as_weight` (the old reading, issue 14 point 1) `None` has weight
/// `p_none` beside the Table III weights instead.
pub fn choose_task(
    rng: &mut Rng,
    area: &Area,
    on_path: bool,
    p_none: f64,
    p_none_as_weight: bool,
) -> Option<TaskType> {
    let w = table_iii_weights(area, on_path);
    let weights: f64 = w.iter().sum::<f64>();
    let total = if p_none_as_weight {
        weights + p_none
    } else {
        if rng.next_f64() < p_none {
            return None;
        }
        weights
    };
    if total <= 0.0 {
        return None;
    }
    let mut x = rng.next_f64() * total;
    for (i, &wi) in w.iter().enumerate() {
        if x < wi {
            return TaskType::from_index(i);
        }
        x -= wi;
    }
    None
}

/// The area values a task remembers from its start: Table III caps search by `E` and rescue
/// by `S` *at the task's start* (the dependency chain).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct StartSnapshot {
    /// `E` when the task started.
    pub exploration: f64,
    /// `S` when the task started.
    pub search: f64,
}

impl StartSnapshot {
    /// The snapshot of `area` now.
    pub const fn of(area: &Area) -> Self {
        StartSnapshot {
            exploration: area.exploration,
            search: area.search,
        }
    }
}

/// The area's slowing factor `K` of Table III: `H` for exploration, `D` for search, `H + D`
/// for rescue, 0 for the regular tasks.
pub fn area_factor(area: &Area, t: TaskType) -> f64 {
    match t {
        TaskType::Exploration => area.hazard,
        TaskType::Search => area.density,
        TaskType::Rescue => area.hazard + area.density,
        TaskType::PathPlanning | TaskType::Merging => 0.0,
    }
}

/// Table III, the mission-task gain of the scaled reading (VI-D, docs/model.md), with
/// `K` = [`area_factor`]:
/// - [`AreaSlowdown::Divide`]: `effect_scale * mu1 * w * P / (1 + K)`;
/// - [`AreaSlowdown::Exponent`]: `g* (w P / (w_max 2))^(1 + K)` with the ideal task's gain
///   `g* = effect_scale * mu1 * w_max * 2`.
///
/// With five workers, no penalty (P = 2) and the paper's mu1 = 0.01, `g*` is 1/40: VI-D's 40
/// ideal tasks per mission type (in any area for `Exponent`, at `K = 0` for `Divide`).
pub fn mission_gain(settings: &Settings, area: &Area, t: TaskType, workers: usize) -> f64 {
    let k = area_factor(area, t);
    let p = area.penalty();
    match settings.area_slowdown {
        AreaSlowdown::Divide => {
            settings.effect_scale * settings.mu1 * workers as f64 * p / (1.0 + k)
        }
        AreaSlowdown::Exponent => {
            let w_max = settings.max_workers as f64;
            let ideal = settings.effect_scale * settings.mu1 * w_max * 2.0;
            let ratio = clamp01(workers as f64 * p / (w_max * 2.0));
            ideal * libm::pow(ratio, 1.0 + k)
        }
    }
}

/// Table III's mission-task effect before its cap: the new value of `current` (E, S or R).
/// [`EffectReading::Printed`]: `(current + mu1 w P) / K` as printed (no division at `K = 0`);
/// [`EffectReading::Scaled`]: `current + `[`mission_gain`].
pub fn mission_effect(
    settings: &Settings,
    area: &Area,
    t: TaskType,
    workers: usize,
    current: f64,
) -> f64 {
    match settings.effect_reading {
        EffectReading::Printed => {
            let raised = current + settings.mu1 * workers as f64 * area.penalty();
            let k = area_factor(area, t);
            if k > 0.0 {
                raised / k
            } else {
                raised
            }
        }
        EffectReading::Scaled => current + mission_gain(settings, area, t, workers),
    }
}

/// Table III, column "Effect": apply the completion of a task of type `t` done by `workers`
/// worker jobs, started when the area was `start`, to `area`.
///
/// - exploration: `E = min(effect(E), 1)`
/// - search: `S = min(effect(S), E_start)`
/// - rescue: `R = min(effect(R), S_start)`, with `effect` = [`mission_effect`]
/// - path planning: `Np = min(max(Np - mu2 w, 0), 1)`; merging likewise on `Nm`.
///
/// A search or rescue task whose start-time cap lies below the current value pulls it down:
/// the paper's "counter productive" task that broke the chain. The chain `R <= S <= E` is
/// then restored by lowering the dependent values.
pub fn apply_effect(
    settings: &Settings,
    area: &mut Area,
    t: TaskType,
    workers: usize,
    start: &StartSnapshot,
) {
    let raised = |current: f64| mission_effect(settings, area, t, workers, current);
    match t {
        TaskType::Exploration => area.exploration = clamp01(min(raised(area.exploration), 1.0)),
        TaskType::Search => area.search = clamp01(min(raised(area.search), start.exploration)),
        TaskType::Rescue => area.rescue = clamp01(min(raised(area.rescue), start.search)),
        TaskType::PathPlanning => {
            area.path_need = clamp01(area.path_need - settings.mu2 * workers as f64)
        }
        TaskType::Merging => {
            area.merge_need = clamp01(area.merge_need - settings.mu2 * workers as f64)
        }
    }
    area.search = min(area.search, area.exploration);
    area.rescue = min(area.rescue, area.search);
}

fn min(a: f64, b: f64) -> f64 {
    if a < b {
        a
    } else {
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::settings::TaskSet;

    fn area(e: f64, s: f64, r: f64, np: f64, nm: f64) -> Area {
        Area {
            exploration: e,
            search: s,
            rescue: r,
            path_need: np,
            merge_need: nm,
            ..Area::new(0.0, 0.0)
        }
    }

    #[test]
    fn table_iii_probability_column() {
        let a = area(0.6, 0.4, 0.1, 0.3, 0.2);
        let w = table_iii_weights(&a, false);
        let want = [0.4, 0.2, 0.3, 0.3, 0.2];
        for (x, y) in w.iter().zip(want) {
            assert!((x - y).abs() < 1e-12);
        }
        // On a specific path neither exploration nor rescue can start.
        let w = table_iii_weights(&a, true);
        assert_eq!(w[0], 0.0);
        assert_eq!(w[2], 0.0);
        assert!((w[1] - 0.2).abs() < 1e-12);
    }

    #[test]
    fn choice_follows_weights() {
        // Fresh area: weights [1, 0, 0, 0, 0]. III-B-2's reading: no task with probability
        // p_none = 0.1, so P(exploration) = 0.9; the old weight reading: 1 / 1.1.
        let a = Area::new(0.0, 0.0);
        let mut rng = Rng::new(3);
        let n = 20_000;
        for (as_weight, want) in [(false, 0.9), (true, 1.0 / 1.1)] {
            let mut expl = 0;
            for _ in 0..n {
                match choose_task(&mut rng, &a, false, 0.1, as_weight) {
                    Some(TaskType::Exploration) => expl += 1,
                    None => {}
                    Some(other) => panic!("{other:?} has weight 0"),
                }
            }
            let f = expl as f64 / n as f64;
            assert!((f - want).abs() < 0.01, "{as_weight}: {f}");
        }
        // Half explored, Np = 0.5: weights [0.5, 0.5, 0, 0.5, 0]; with p_none a probability
        // the no-task share stays 0.1 whatever the weights (as a weight it would be 0.1/1.6).
        let a = Area {
            exploration: 0.5,
            path_need: 0.5,
            ..Area::new(0.0, 0.0)
        };
        let none = (0..n)
            .filter(|_| choose_task(&mut rng, &a, false, 0.1, false).is_none())
            .count() as f64
            / n as f64;
        assert!((none - 0.1).abs() < 0.01, "{none}");
        // On a path in a fresh area nothing can start.
        assert_eq!(
            choose_task(&mut rng, &Area::new(0.0, 0.0), true, 0.0, false),
            None
        );
    }

    #[test]
    fn exponent_slowdown_by_hand() {
        // Exponent (default): g* (w P / 10)^(1 + K), g* = 0.25 * 0.01 * 5 * 2 = 0.025.
        let s = Settings::paper(TaskSet::Set1);
        assert_eq!(s.area_slowdown, AreaSlowdown::Exponent);
        // Ideal task in a hazardous area: 0.025 whatever K.
        let a = Area::new(0.25, 0.2);
        assert!((mission_gain(&s, &a, TaskType::Rescue, 5) - 0.025).abs() < 1e-15);
        // 4 workers, P = 2, H = 0.25: 0.025 * 0.8^1.25 = 0.025 * 0.7565933 = 0.0189148.
        let g = mission_gain(&s, &a, TaskType::Exploration, 4);
        assert!((g - 0.025 * 0.756_593_287_202_540_7).abs() < 1e-12, "{g}");
        // Divide (the old model): 0.25 * 0.01 * 4 * 2 / 1.25 = 0.016.
        let old = Settings {
            area_slowdown: AreaSlowdown::Divide,
            ..s
        };
        assert!((mission_gain(&old, &a, TaskType::Exploration, 4) - 0.016).abs() < 1e-15);
    }

    #[test]
    fn printed_effect_by_hand() {
        // The print read literally: E = min((E + mu1 w P) / H, 1). E = 0.1, 5 workers, P = 2,
        // H = 0.5: (0.1 + 0.1) / 0.5 = 0.4; at K = 0 there is no division: 0.1 + 0.1 = 0.2.
        let s = Settings {
            effect_reading: EffectReading::Printed,
            ..Settings::paper(TaskSet::Set1)
        };
        let mut a = Area {
            exploration: 0.1,
            ..Area::new(0.5, 0.0)
        };
        let st = StartSnapshot::of(&a);
        apply_effect(&s, &mut a, TaskType::Exploration, 5, &st);
        assert!((a.exploration - 0.4).abs() < 1e-15);
        let mut a = Area {
            exploration: 0.1,
            ..Area::new(0.0, 0.0)
        };
        apply_effect(&s, &mut a, TaskType::Exploration, 5, &st);
        assert!((a.exploration - 0.2).abs() < 1e-15);
    }

    #[test]
    fn table_iii_effect_column_by_hand() {
        // The old slowdown (gain / (1 + K)); the default's is exponent_slowdown_by_hand.
        let s = Settings {
            area_slowdown: AreaSlowdown::Divide,
            ..Settings::paper(TaskSet::Set1)
        };
        // Exploration, 5 workers, no penalty, H = 0: gain 0.25 * 0.01 * 5 * 2 / 1 = 0.025.
        let mut a = Area::new(0.0, 0.0);
        let st = StartSnapshot::of(&a);
        apply_effect(&s, &mut a, TaskType::Exploration, 5, &st);
        assert!((a.exploration - 0.025).abs() < 1e-15);
        // H = 0.25, 4 workers, Np = 0.5 (P = 0.75 + 1 = 1.75):
        // 0.25 * 0.01 * 4 * 1.75 / 1.25 = 0.014.
        let mut a = Area {
            path_need: 0.5,
            ..Area::new(0.25, 0.0)
        };
        let st = StartSnapshot::of(&a);
        apply_effect(&s, &mut a, TaskType::Exploration, 4, &st);
        assert!((a.exploration - 0.014).abs() < 1e-15);
        // Rescue with H + D = 0.5, 5 workers: 0.025 / 1.5 = 0.016666..., capped by S at start.
        let mut a = Area {
            exploration: 1.0,
            search: 0.5,
            rescue: 0.49,
            ..Area::new(0.25, 0.25)
        };
        let start = StartSnapshot::of(&a);
        apply_effect(&s, &mut a, TaskType::Rescue, 5, &start);
        assert!((a.rescue - 0.5).abs() < 1e-15, "capped at S_start = 0.5");
        // Path planning: Np = 0.3 - 0.025 * 5 = 0.175; merging floors at 0.
        let mut a = area(0.0, 0.0, 0.0, 0.3, 0.1);
        let st = StartSnapshot::of(&a);
        apply_effect(&s, &mut a, TaskType::PathPlanning, 5, &st);
        assert!((a.path_need - 0.175).abs() < 1e-15);
        apply_effect(&s, &mut a, TaskType::Merging, 5, &st);
        assert_eq!(a.merge_need, 0.0);
    }

    #[test]
    fn broken_chain_is_counter_productive() {
        let s = Settings::paper(TaskSet::Set1);
        // A search task started when E was 0.2 completes after S has reached 0.3: S falls
        // back to 0.2, and R (0.25) follows it down to keep R <= S.
        let mut a = area(0.5, 0.3, 0.25, 0.0, 0.0);
        let start = StartSnapshot {
            exploration: 0.2,
            search: 0.1,
        };
        apply_effect(&s, &mut a, TaskType::Search, 5, &start);
        assert_eq!(a.search, 0.2);
        assert_eq!(a.rescue, 0.2);
    }

    /// Drive the chain with the ideal schedule (five workers, no penalty, each type after the
    /// one it depends on) and count the tasks of each mission type.
    fn ideal_counts(s: &Settings, mut a: Area) -> [u32; 3] {
        let mut counts = [0; 3];
        for (i, t) in [TaskType::Exploration, TaskType::Search, TaskType::Rescue]
            .into_iter()
            .enumerate()
        {
            let target = |a: &Area| match t {
                TaskType::Exploration => a.exploration,
                TaskType::Search => a.search,
                _ => a.rescue,
            };
            while target(&a) < 1.0 - crate::area::REACHED_EPS {
                let start = StartSnapshot::of(&a);
                apply_effect(s, &mut a, t, 5, &start);
                counts[i] += 1;
                assert!(counts[i] <= 200);
            }
        }
        assert!(a.is_complete());
        counts
    }

    #[test]
    fn forty_ideal_tasks_per_mission_type() {
        // VI-D: with five workers, no penalty and the chain respected, 40 tasks of each
        // mission type complete the mission: in any drawn area with the default slowdown.
        let s = Settings::paper(TaskSet::Set1);
        let mut rng = Rng::new(14);
        for _ in 0..50 {
            let a = Area::new(
                rng.uniform(s.hazard_min, s.hazard_max),
                rng.uniform(s.density_min, s.density_max),
            );
            assert_eq!(ideal_counts(&s, a), [40, 40, 40], "{a:?}");
        }
        assert_eq!(ideal_counts(&s, Area::new(1.0, 1.0)), [40, 40, 40]);
        // The old slowdown: 40 (1 + K) rounded up: H = D = 0.25 gives 50, 50, 60.
        let old = Settings {
            area_slowdown: AreaSlowdown::Divide,
            ..s
        };
        assert_eq!(ideal_counts(&old, Area::new(0.0, 0.0)), [40, 40, 40]);
        assert_eq!(ideal_counts(&old, Area::new(0.25, 0.25)), [50, 50, 60]);
    }
}
