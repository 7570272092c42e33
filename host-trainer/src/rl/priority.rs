//! Proportional prioritized replay (Schaul et al. 2016, "Prioritized Experience Replay",
//! section 3.3), issue 15's lever: transition `i` of the replay memory is drawn with
//! probability `P(i) = p_i^alpha / sum_k p_k^alpha`, where `p_i = |delta_i| + epsilon` is its
//! last TD error's magnitude (a new transition gets the largest priority seen so far, so it is
//! drawn at least once soon), and its loss is weighted by the importance-sampling weight
//! `w_i = (n P(i))^-beta / max_j w_j`, `beta` annealed linearly from `beta_start` to 1.
//!
//! Choices where the paper leaves room (docs/model.md, "Prioritized replay"):
//! * the batch is drawn stratified: one draw in each of `B` equal slices of the total
//!   priority (the paper's rank-free proportional variant does the same);
//! * weights are normalised by the largest weight *of the batch* (the paper normalises by
//!   `max_j w_j` over the memory; the batch's is the common implementation, e.g. the OpenAI
//!   baselines' buffer normalises by the memory's minimum priority, which needs a second tree);
//! * a BDQ transition has one TD error per branch: its priority is the mean of their
//!   magnitudes, the same aggregate its loss averages;
//! * demonstrations (DQfD rows) stay in their own memory, drawn uniformly with weight 1.
//!
//! [`SumTree`] holds `p_i^alpha` for every slot of the ring memory in a binary tree of partial
//! sums (`f64`), so drawing and updating are `O(log n)`.

use robocluster_shared::rng::Rng;
use serde::{Deserialize, Serialize};

use super::StateMismatch;

/// Settings of prioritized replay. `alpha = 0` (the default) is uniform replay: the learner
/// then draws batches as it always did.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PriorityConfig {
    /// How strongly priorities skew sampling (Schaul et al.: 0.6 proportional; 0: uniform).
    pub alpha: f64,
    /// The importance-sampling exponent at the first episode (Schaul et al.: 0.4).
    pub beta_start: f64,
    /// Episodes over which beta rises linearly to 1 (0: 1 from the start).
    pub beta_episodes: u64,
    /// Added to `|delta|` so that no transition's priority is zero (1e-6).
    pub epsilon: f64,
}

impl Default for PriorityConfig {
    fn default() -> Self {
        PriorityConfig {
            alpha: 0.0,
            beta_start: 0.4,
            beta_episodes: 0,
            epsilon: 1e-6,
        }
    }
}

impl PriorityConfig {
    /// Whether replay is uniform (`alpha == 0`).
    pub fn is_uniform(&self) -> bool {
        self.alpha == 0.0
    }

    /// Beta after `episodes` finished episodes.
    pub fn beta(&self, episodes: u64) -> f64 {
        if self.beta_episodes == 0 || episodes >= self.beta_episodes {
            return 1.0;
        }
        let f = episodes as f64 / self.beta_episodes as f64;
        self.beta_start + (1.0 - self.beta_start) * f
    }

    /// `None` if the settings are usable, else what is wrong.
    pub fn problem(&self) -> Option<String> {
        let finite = [self.alpha, self.beta_start, self.epsilon]
            .iter()
            .all(|x| x.is_finite());
        if !finite || self.alpha < 0.0 {
            return Some(format!("priority.alpha {} must be >= 0", self.alpha));
        }
        if !(0.0..=1.0).contains(&self.beta_start) {
            return Some(format!(
                "priority.beta_start {} is not in [0, 1]",
                self.beta_start
            ));
        }
        if self.epsilon <= 0.0 {
            return Some(format!("priority.epsilon {} must be > 0", self.epsilon));
        }
        None
    }
}

/// A binary tree of partial sums over `capacity` leaves (the memory's slots), plus the
/// largest priority ever set. Serializable with the learner's resumable checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SumTree {
    capacity: usize,
    /// `2 * leaves` nodes, node 1 the root, leaves from `leaves` on (heap order); `leaves` is
    /// the capacity rounded up to a power of two, the extra leaves 0.
    nodes: Vec<f64>,
    /// The largest priority (`p`, before `alpha`) set so far: what a new transition gets.
    max_priority: f64,
}

impl SumTree {
    /// All leaves 0, the largest priority 1.
    pub fn new(capacity: usize) -> Self {
        let leaves = capacity.max(1).next_power_of_two();
        SumTree {
            capacity,
            nodes: vec![0.0; 2 * leaves],
            max_priority: 1.0,
        }
    }

    fn leaves(&self) -> usize {
        self.nodes.len() / 2
    }

    /// Check a tree read from a file against the memory's capacity.
    pub fn validate(&self, capacity: usize) -> Result<(), StateMismatch> {
        let leaves = capacity.max(1).next_power_of_two();
        if self.capacity != capacity || self.nodes.len() != 2 * leaves {
            return Err(StateMismatch(format!(
                "priorities for {} slots, expected {capacity}",
                self.capacity
            )));
        }
        let sane = self.nodes.iter().all(|x| x.is_finite() && *x >= 0.0)
            && self.max_priority.is_finite()
            && self.max_priority > 0.0;
        if !sane {
            return Err(StateMismatch(
                "priorities: a negative or non-finite value".into(),
            ));
        }
        Ok(())
    }

    /// The sum of all leaves.
    pub fn total(&self) -> f64 {
        self.nodes[1]
    }

    /// Leaf `i`'s value (`p_i^alpha`).
    pub fn get(&self, i: usize) -> f64 {
        self.nodes[self.leaves() + i]
    }

    /// The largest priority set so far.
    pub fn max_priority(&self) -> f64 {
        self.max_priority
    }

    /// Set slot `i` to priority `p` (stored as `p^alpha`).
    pub fn set(&mut self, i: usize, p: f64, alpha: f64) {
        assert!(i < self.capacity, "slot {i} of {}", self.capacity);
        self.max_priority = self.max_priority.max(p);
        let mut node = self.leaves() + i;
        self.nodes[node] = p.powf(alpha);
        while node > 1 {
            node /= 2;
            self.nodes[node] = self.nodes[2 * node] + self.nodes[2 * node + 1];
        }
    }

    /// The slot whose cumulative range holds `mass` (`0 <= mass < total`), among the first
    /// `len` slots.
    pub fn find(&self, mass: f64, len: usize) -> usize {
        let mut node = 1;
        let mut mass = mass;
        while node < self.leaves() {
            let left = self.nodes[2 * node];
            if mass < left {
                node *= 2;
            } else {
                mass -= left;
                node = 2 * node + 1;
            }
        }
        // Rounding can walk past the last filled slot (or onto an empty leaf): clamp.
        (node - self.leaves()).min(len.saturating_sub(1))
    }

    /// Draw `n` slots among the first `len`, stratified (one uniform draw in each of `n` equal
    /// slices of the total), into `out`; returns each draw's probability `P(i)` in `probs`.
    ///
    /// # Panics
    ///
    /// If the tree is empty (total 0).
    pub fn sample(&self, rng: &mut Rng, len: usize, out: &mut [usize], probs: &mut [f64]) {
        let total = self.total();
        assert!(total > 0.0, "cannot sample an empty priority tree");
        let n = out.len();
        let slice = total / n as f64;
        for (k, (slot, prob)) in out.iter_mut().zip(probs.iter_mut()).enumerate() {
            let mass = (k as f64 + rng.next_f64()) * slice;
            let i = self.find(mass.min(total * (1.0 - f64::EPSILON)), len);
            *slot = i;
            *prob = self.get(i) / total;
        }
    }
}

/// Importance-sampling weights `(n P(i))^-beta`, normalised by their largest (module
/// documentation), for draws of probabilities `probs` from a memory of `n` transitions.
pub fn importance_weights(probs: &[f64], n: usize, beta: f64) -> Vec<f32> {
    let raw: Vec<f64> = probs
        .iter()
        .map(|&p| (n as f64 * p.max(f64::MIN_POSITIVE)).powf(-beta))
        .collect();
    let max = raw.iter().cloned().fold(f64::MIN_POSITIVE, f64::max);
    raw.iter().map(|w| (w / max) as f32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sum_tree_by_hand() {
        let mut t = SumTree::new(5);
        for (i, p) in [1.0, 2.0, 3.0, 4.0, 0.0].into_iter().enumerate() {
            t.set(i, p, 1.0);
        }
        assert_eq!(t.total(), 10.0);
        assert_eq!(t.max_priority(), 4.0);
        // Cumulative ranges: [0,1) -> 0, [1,3) -> 1, [3,6) -> 2, [6,10) -> 3.
        for (mass, slot) in [
            (0.0, 0),
            (0.99, 0),
            (1.0, 1),
            (2.5, 1),
            (3.0, 2),
            (5.9, 2),
            (6.0, 3),
            (9.99, 3),
        ] {
            assert_eq!(t.find(mass, 5), slot, "mass {mass}");
        }
        // alpha 0.5 stores square roots.
        t.set(3, 16.0, 0.5);
        assert_eq!(t.get(3), 4.0);
        assert_eq!(t.total(), 10.0);
        assert_eq!(t.max_priority(), 16.0);
    }

    #[test]
    fn stratified_draws_follow_the_priorities() {
        let mut t = SumTree::new(4);
        for (i, p) in [1.0, 1.0, 2.0, 4.0].into_iter().enumerate() {
            t.set(i, p, 1.0);
        }
        let mut rng = Rng::new(7);
        let (mut out, mut probs) = ([0usize; 8], [0.0f64; 8]);
        let mut counts = [0usize; 4];
        for _ in 0..1000 {
            t.sample(&mut rng, 4, &mut out, &mut probs);
            for (&i, &p) in out.iter().zip(&probs) {
                counts[i] += 1;
                assert_eq!(p, [1.0, 1.0, 2.0, 4.0][i] / 8.0);
            }
        }
        // 8000 draws in proportion 1:1:2:4 -- stratified, so within a few per cent.
        for (c, want) in counts.iter().zip([1000.0, 1000.0, 2000.0, 4000.0]) {
            assert!((*c as f64 - want).abs() < 0.05 * want, "{counts:?}");
        }
    }

    #[test]
    fn importance_weights_by_hand() {
        // n = 4, P = 1/8, 1/4, 1/2: n P = 0.5, 1, 2; beta 1: 2, 1, 0.5; normalised by 2.
        let w = importance_weights(&[0.125, 0.25, 0.5], 4, 1.0);
        assert_eq!(w, vec![1.0, 0.5, 0.25]);
        // beta 0: all 1.
        assert_eq!(importance_weights(&[0.125, 0.5], 4, 0.0), vec![1.0, 1.0]);
        let c = PriorityConfig {
            alpha: 0.6,
            beta_start: 0.4,
            beta_episodes: 100,
            epsilon: 1e-6,
        };
        assert!((c.beta(50) - 0.7).abs() < 1e-12);
        assert_eq!(c.beta(100), 1.0);
        assert!(c.problem().is_none());
        let bad = PriorityConfig { alpha: -1.0, ..c };
        assert!(bad.problem().unwrap().contains("alpha"));
    }

    #[test]
    fn validate_names_bad_trees() {
        let t = SumTree::new(6);
        assert!(t.validate(6).is_ok());
        assert!(t.validate(8).unwrap_err().0.contains("expected 8"));
        let mut bad = t.clone();
        bad.nodes[3] = f64::NAN;
        assert!(bad.validate(6).unwrap_err().0.contains("non-finite"));
    }
}
