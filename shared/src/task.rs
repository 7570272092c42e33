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
use crate::settings::Settings;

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

/// Draw the task a USV starts: `None` has weight `p_none` beside the Table III weights, and
/// the draw is proportional to the weights (docs/model.md).
pub fn choose_task(rng: &mut Rng, area: &Area, on_path: bool, p_none: f64) -> Option<TaskType> {
    let w = table_iii_weights(area, on_path);
    let total: f64 = w.iter().sum::<f64>() + p_none;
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

/// Table III, the mission-task gain: `effect_scale * mu1 * w * P / (1 + K)` with `K = H` for
/// exploration, `D` for search and `H + D` for rescue (our reading of the mangled effect
/// formulas, docs/model.md). With `w = 5`, `P = 2`, `K = 0` and the paper's mu1 = 0.01 it is
/// 1/40: the paper's 40 ideal tasks per mission type.
pub fn mission_gain(settings: &Settings, area: &Area, t: TaskType, workers: usize) -> f64 {
    let k = match t {
        TaskType::Exploration => area.hazard,
        TaskType::Search => area.density,
        TaskType::Rescue => area.hazard + area.density,
        TaskType::PathPlanning | TaskType::Merging => 0.0,
    };
    settings.effect_scale * settings.mu1 * workers as f64 * area.penalty() / (1.0 + k)
}

/// Table III, column "Effect": apply the completion of a task of type `t` done by `workers`
/// worker jobs, started when the area was `start`, to `area`.
///
/// - exploration: `E = min(E + gain, 1)`
/// - search: `S = min(S + gain, E_start)`
/// - rescue: `R = min(R + gain, S_start)`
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
    let gain = mission_gain(settings, area, t, workers);
    match t {
        TaskType::Exploration => area.exploration = clamp01(min(area.exploration + gain, 1.0)),
        TaskType::Search => area.search = clamp01(min(area.search + gain, start.exploration)),
        TaskType::Rescue => area.rescue = clamp01(min(area.rescue + gain, start.search)),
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
        // Fresh area: weights [1, 0, 0, 0, 0] and none 0.1: P(exploration) = 1/1.1.
        let a = Area::new(0.0, 0.0);
        let mut rng = Rng::new(3);
        let n = 20_000;
        let mut expl = 0;
        for _ in 0..n {
            match choose_task(&mut rng, &a, false, 0.1) {
                Some(TaskType::Exploration) => expl += 1,
                None => {}
                Some(other) => panic!("{other:?} has weight 0"),
            }
        }
        let f = expl as f64 / n as f64;
        assert!((f - 1.0 / 1.1).abs() < 0.01, "{f}");
        // On a path in a fresh area nothing can start.
        assert_eq!(choose_task(&mut rng, &a, true, 0.0), None);
    }

    #[test]
    fn table_iii_effect_column_by_hand() {
        let s = Settings::paper(TaskSet::Set1);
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

    #[test]
    fn forty_ideal_tasks_per_mission_type() {
        // VI-D: with five workers, no penalty and the chain respected, 40 tasks of each
        // mission type complete the mission.
        let s = Settings::paper(TaskSet::Set1);
        let mut a = Area::new(0.0, 0.0);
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
                apply_effect(&s, &mut a, t, 5, &start);
                counts[i] += 1;
                assert!(counts[i] <= 100);
            }
        }
        assert_eq!(counts, [40, 40, 40]);
        assert!(a.is_complete());
    }
}
