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
    /// All five types, in index order.
    pub const ALL: [TaskType; 5] = [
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
