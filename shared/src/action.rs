//! The auctioneer's action (IV-B): for one auction, a minimum battery level for each of the
//! two listings and how many tasks of each of the five types to keep.
//!
//! Seven dimensions with `9 x 9 x 7 x 7 x 7 x 7 x 6 = 1 166 886` joint actions, the count the
//! paper gives. The order of the dimensions is fixed here, once, for every learner and for the
//! firmware:
//!
//! | dim | meaning | levels | level `k` means |
//! |---|---|---|---|
//! | 0 | battery threshold, listing of moving jobs (exploration, rescue) | 9 | servers and bids need `battery >= k/10` of capacity (IV-B's "minimum energy level"; with `relative_thresholds`, of the fleet's mean battery: `Book::threshold`) |
//! | 1 | battery threshold, listing of static jobs (search, path planning, merging) | 9 | idem |
//! | 2 | exploration tasks kept | 7 | keep at most `k`; the top level keeps all |
//! | 3 | search tasks kept | 7 | idem |
//! | 4 | rescue tasks kept | 7 | idem |
//! | 5 | path-planning tasks kept | 7 | idem |
//! | 6 | merging tasks kept | 6 | idem |
//!
//! The top level of a count means "keep every task of that type", so that the static Market
//! auction (keep everything, no threshold) is a point of the same grid (docs/model.md).

use crate::task::TaskType;

/// Number of action dimensions (branches of the BDQ).
pub const DIMS: usize = 7;

/// Sub-actions per dimension, in dimension order.
pub const SUB_ACTIONS: [usize; DIMS] = [9, 9, 7, 7, 7, 7, 6];

/// The dimensions by name: each constant is the index of its dimension in an action's levels
/// (the table of the module documentation).
pub mod dim {
    /// Battery threshold of the listing of moving jobs.
    pub const MOVING_THRESHOLD: usize = 0;
    /// Battery threshold of the listing of static jobs.
    pub const STATIC_THRESHOLD: usize = 1;
    /// Exploration tasks kept.
    pub const EXPLORATION: usize = 2;
    /// Search tasks kept.
    pub const SEARCH: usize = 3;
    /// Rescue tasks kept.
    pub const RESCUE: usize = 4;
    /// Path-planning tasks kept.
    pub const PATH_PLANNING: usize = 5;
    /// Merging tasks kept.
    pub const MERGING: usize = 6;
}

/// Names of the dimensions, in dimension order (file names, logs).
pub const DIM_NAMES: [&str; DIMS] = [
    "moving_threshold",
    "static_threshold",
    "exploration",
    "search",
    "rescue",
    "path_planning",
    "merging",
];

/// MA-T's group of mission-task counts (IV-B-2-b, Fig. 8): exploration, search, rescue.
pub const MISSION_TASK_DIMS: [usize; 3] = [dim::EXPLORATION, dim::SEARCH, dim::RESCUE];

/// MA-T's group of regular-task counts: path planning, merging.
pub const REGULAR_TASK_DIMS: [usize; 2] = [dim::PATH_PLANNING, dim::MERGING];

/// MA-T's group of the two battery thresholds: moving, static.
pub const ENERGY_DIMS: [usize; 2] = [dim::MOVING_THRESHOLD, dim::STATIC_THRESHOLD];

/// Number of joint actions: the product of [`SUB_ACTIONS`] (1 166 886).
// Evaluated at compile time, with `i < DIMS`, the length of `SUB_ACTIONS`: an index out of
// range would fail the build, not panic.
#[allow(clippy::indexing_slicing)]
pub const JOINT_ACTIONS: usize = {
    let mut p = 1;
    let mut i = 0;
    while i < DIMS {
        p *= SUB_ACTIONS[i];
        i += 1;
    }
    p
};

/// Battery-threshold step per level, as a fraction of the battery capacity.
pub const THRESHOLD_STEP: f64 = 0.1;

/// The two listings of the auction: jobs that make their USV follow a specific path, and
/// jobs that do not.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum Listing {
    /// Exploration and rescue jobs (the USV moves on a specific path).
    Moving = 0,
    /// Search, path-planning and merging jobs.
    Static = 1,
}

/// Error for an action level outside its dimension's range.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ActionOutOfRange {
    /// The dimension.
    pub dim: u8,
    /// The offending level.
    pub level: u8,
}

impl core::fmt::Display for ActionOutOfRange {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "level {} is outside the range of action dimension {}",
            self.level, self.dim
        )
    }
}

impl core::error::Error for ActionOutOfRange {}

/// One point of the action grid: a level per dimension, each `< SUB_ACTIONS[d]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Action {
    levels: [u8; DIMS],
}

impl Action {
    /// The static Market auction: no battery threshold, keep every task.
    pub const KEEP_ALL: Action = Action {
        levels: [0, 0, 6, 6, 6, 6, 5],
    };

    /// An action from its levels, checked against [`SUB_ACTIONS`].
    pub fn new(levels: [u8; DIMS]) -> Result<Self, ActionOutOfRange> {
        for (d, (&l, &n)) in levels.iter().zip(SUB_ACTIONS.iter()).enumerate() {
            if l as usize >= n {
                return Err(ActionOutOfRange {
                    dim: d as u8,
                    level: l,
                });
            }
        }
        Ok(Action { levels })
    }

    /// An action from per-dimension indices (as produced by an argmax), checked.
    pub fn from_indices(indices: &[usize]) -> Result<Self, ActionOutOfRange> {
        let mut levels = [0u8; DIMS];
        if indices.len() != DIMS {
            return Err(ActionOutOfRange {
                dim: DIMS as u8,
                level: indices.len() as u8,
            });
        }
        let dims = indices
            .iter()
            .zip(SUB_ACTIONS.iter())
            .zip(levels.iter_mut());
        for (d, ((&i, &n), level)) in dims.enumerate() {
            if i >= n {
                return Err(ActionOutOfRange {
                    dim: d as u8,
                    level: i.min(255) as u8,
                });
            }
            *level = i as u8;
        }
        Ok(Action { levels })
    }

    /// The level of each dimension.
    pub const fn levels(&self) -> [u8; DIMS] {
        self.levels
    }

    /// The level of the threshold of `listing` as a fraction, `k / 10`: of the capacity by
    /// default (IV-B), of the fleet's mean battery with `relative_thresholds`
    /// ([`crate::auction::Book::threshold`] applies it).
    pub fn battery_threshold(&self, listing: Listing) -> f64 {
        let level = match listing {
            Listing::Moving => self.levels[dim::MOVING_THRESHOLD],
            Listing::Static => self.levels[dim::STATIC_THRESHOLD],
        };
        level as f64 * THRESHOLD_STEP
    }

    /// How many tasks of type `t` the auction keeps; `None` means all of them.
    pub fn keep(&self, t: TaskType) -> Option<usize> {
        // The counts' dimensions are the last five, in task-type order (`dim`).
        let [_, _, counts @ ..] = self.levels;
        let [_, _, sizes @ ..] = SUB_ACTIONS;
        let level = *t.entry(&counts) as usize;
        if level + 1 == *t.entry(&sizes) {
            None
        } else {
            Some(level)
        }
    }

    /// The joint index of this action in `0..JOINT_ACTIONS` (mixed radix, dim 0 slowest).
    pub fn joint_index(&self) -> usize {
        self.levels
            .iter()
            .zip(SUB_ACTIONS.iter())
            .fold(0, |idx, (&l, &n)| idx * n + l as usize)
    }

    /// The action at joint index `idx` (the inverse of [`Action::joint_index`]).
    pub fn from_joint_index(mut idx: usize) -> Option<Self> {
        if idx >= JOINT_ACTIONS {
            return None;
        }
        let mut levels = [0u8; DIMS];
        for (l, &n) in levels.iter_mut().zip(SUB_ACTIONS.iter()).rev() {
            *l = (idx % n) as u8;
            idx /= n;
        }
        Some(Action { levels })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_has_the_papers_count() {
        assert_eq!(JOINT_ACTIONS, 1_166_886);
        assert_eq!(9 * 9 * 7 * 7 * 7 * 7 * 6, JOINT_ACTIONS);
    }

    #[test]
    fn levels_are_checked() {
        assert!(Action::new([8, 8, 6, 6, 6, 6, 5]).is_ok());
        assert_eq!(
            Action::new([9, 0, 0, 0, 0, 0, 0]),
            Err(ActionOutOfRange { dim: 0, level: 9 })
        );
        assert_eq!(
            Action::new([0, 0, 0, 0, 0, 0, 6]),
            Err(ActionOutOfRange { dim: 6, level: 6 })
        );
        assert!(Action::from_indices(&[0, 0, 0]).is_err());
    }

    #[test]
    fn joint_index_round_trips() {
        for idx in [0, 1, 17, 123_456, JOINT_ACTIONS - 1] {
            let a = Action::from_joint_index(idx).unwrap();
            assert_eq!(a.joint_index(), idx);
        }
        assert!(Action::from_joint_index(JOINT_ACTIONS).is_none());
        // Last dimension fastest: index 1 is merging level 1.
        assert_eq!(
            Action::from_joint_index(1).unwrap().levels(),
            [0, 0, 0, 0, 0, 0, 1]
        );
    }

    #[test]
    fn meaning_of_levels() {
        let a = Action::new([3, 8, 0, 2, 6, 1, 5]).unwrap();
        assert!((a.battery_threshold(Listing::Moving) - 0.3).abs() < 1e-12);
        assert!((a.battery_threshold(Listing::Static) - 0.8).abs() < 1e-12);
        assert_eq!(a.keep(TaskType::Exploration), Some(0));
        assert_eq!(a.keep(TaskType::Search), Some(2));
        assert_eq!(a.keep(TaskType::Rescue), None);
        assert_eq!(a.keep(TaskType::PathPlanning), Some(1));
        assert_eq!(a.keep(TaskType::Merging), None);
        assert_eq!(Action::KEEP_ALL.keep(TaskType::Merging), None);
    }
}
