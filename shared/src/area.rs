//! The area (III-A-1, Table I) and the needs and penalty it carries (eqs. 8, 9, 10).

/// Values are "reached" within this tolerance: 40 increments of 1/40 in binary64 sum to
/// 0.9999999999999999, and the paper's ideal mission takes exactly 40 tasks.
pub const REACHED_EPS: f64 = 1e-9;

/// The state of the area (Table I). Every value lies in `[0, 1]`; `S <= E` and `R <= S`.
/// The default is a fresh area with no hazard and no density.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Area {
    /// Hazard `H` (fixed for the mission): slows exploration and rescue.
    pub hazard: f64,
    /// ROI density `D` (fixed for the mission): slows search and rescue.
    pub density: f64,
    /// Exploration level `E`.
    pub exploration: f64,
    /// Search level `S`, never above `E`.
    pub search: f64,
    /// Rescue progress `R`, never above `S`; the mission ends when it reaches 1.
    pub rescue: f64,
    /// Need for path planning `Np` (eq. 8).
    pub path_need: f64,
    /// Need for merging `Nm` (eq. 9).
    pub merge_need: f64,
}

impl Area {
    /// A fresh area with the given fixed features and nothing done yet.
    pub const fn new(hazard: f64, density: f64) -> Self {
        Area {
            hazard,
            density,
            exploration: 0.0,
            search: 0.0,
            rescue: 0.0,
            path_need: 0.0,
            merge_need: 0.0,
        }
    }

    /// Eq. 10: the penalty factor `P = (1 - Np^2) + (1 - Nm^2)`, in `[0, 2]`; 2 when both
    /// needs are met. It multiplies the gain of every mission task (Table III).
    pub fn penalty(&self) -> f64 {
        penalty(self.path_need, self.merge_need)
    }

    /// Eq. 8: `Np_t = Np_{t-1} + lambda_P * sum_{i in omega_t} j_i` over the new jobs of this
    /// cycle that require movement, each adding `j_i = path_need_per_job`. Clamped to 1.
    pub fn add_path_need(&mut self, lambda_p: f64, moving_jobs: usize, path_need_per_job: f64) {
        self.path_need =
            clamp01(self.path_need + lambda_p * moving_jobs as f64 * path_need_per_job);
    }

    /// Eq. 9: `Nm_t = Nm_{t-1} + lambda_M * sum_{i in Gamma_t} T_i` over the mission tasks
    /// completed this cycle, each adding `T_i = merge_need_per_task`. Clamped to 1.
    pub fn add_merge_need(&mut self, lambda_m: f64, completed: usize, merge_need_per_task: f64) {
        self.merge_need =
            clamp01(self.merge_need + lambda_m * completed as f64 * merge_need_per_task);
    }

    /// Mission progress in `[0, 1]`: the mean of `E`, `S` and `R`.
    pub fn progress(&self) -> f64 {
        (self.exploration + self.search + self.rescue) / 3.0
    }

    /// Whether the mission is complete: `R` reached 1 (Table I).
    pub fn is_complete(&self) -> bool {
        self.rescue >= 1.0 - REACHED_EPS
    }
}

/// Eq. 10 as a free function: `P = (1 - Np^2) + (1 - Nm^2)`.
pub fn penalty(path_need: f64, merge_need: f64) -> f64 {
    (1.0 - path_need * path_need) + (1.0 - merge_need * merge_need)
}

/// Clamp to `[0, 1]` (NaN becomes 0).
pub fn clamp01(x: f64) -> f64 {
    if x >= 1.0 {
        1.0
    } else if x > 0.0 {
        x
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq10_by_hand() {
        assert_eq!(penalty(0.0, 0.0), 2.0);
        assert_eq!(penalty(1.0, 1.0), 0.0);
        // (1 - 0.25) + (1 - 0.09) = 0.75 + 0.91 = 1.66
        assert!((penalty(0.5, 0.3) - 1.66).abs() < 1e-12);
    }

    #[test]
    fn eq8_by_hand() {
        let mut a = Area::new(0.1, 0.2);
        // 3 moving jobs of j = 0.05 with lambda_P = 1: Np = 0.15.
        a.add_path_need(1.0, 3, 0.05);
        assert!((a.path_need - 0.15).abs() < 1e-12);
        // capped at 1
        a.add_path_need(1.0, 100, 0.05);
        assert_eq!(a.path_need, 1.0);
    }

    #[test]
    fn eq9_by_hand() {
        let mut a = Area::new(0.0, 0.0);
        // 2 completed mission tasks of T = 0.04, lambda_M = 1: Nm = 0.08; then with
        // lambda_M = 0.5 one more: 0.08 + 0.02 = 0.10.
        a.add_merge_need(1.0, 2, 0.04);
        assert!((a.merge_need - 0.08).abs() < 1e-12);
        a.add_merge_need(0.5, 1, 0.04);
        assert!((a.merge_need - 0.10).abs() < 1e-12);
    }

    #[test]
    fn clamp_handles_nan() {
        assert_eq!(clamp01(f64::NAN), 0.0);
        assert_eq!(clamp01(-1.0), 0.0);
        assert_eq!(clamp01(0.25), 0.25);
    }
}
