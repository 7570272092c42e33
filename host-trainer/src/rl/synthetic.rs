//! A synthetic factored environment for testing learners: independent contextual bandits.
//!
//! There are `contexts` contexts; the state is the one-hot code of the current context,
//! followed by the fraction of the episode already played (always 0 for one-step episodes).
//! Every action dimension `d` has one best sub-action per context, `best[c][d]`, fixed when the
//! environment is built from its seed; where a dimension has at least as many sub-actions as
//! there are contexts, the contexts' best sub-actions in it are all different, so a learner
//! must read the state to score well. The reward of a step is the mean over dimensions of
//! `1` if the chosen sub-action is that dimension's best for the current context, else `0`.
//!
//! An episode lasts `episode_len` steps; the context of each step is drawn uniformly from the
//! episode's seed, independently of the actions, so the best policy is the myopic one and the
//! best return is `episode_len`. Random play scores `mean_d 1/n_d` per step.

use robocluster_shared::rng::{derive_seed, Rng};

use super::env::{Env, Step};

/// Independent contextual bandits over a factored action (see the module documentation).
#[derive(Clone, Debug)]
pub struct SyntheticBandits {
    sub_actions: Vec<usize>,
    contexts: usize,
    episode_len: usize,
    best: Vec<Vec<usize>>,
    rng: Rng,
    context: usize,
    t: usize,
}

impl SyntheticBandits {
    /// Bandits with the given sub-actions per dimension, `contexts` contexts (`>= 1`) and
    /// episodes of `episode_len` steps (`>= 1`); the best sub-actions are drawn from `seed`.
    pub fn new(sub_actions: Vec<usize>, contexts: usize, episode_len: usize, seed: u64) -> Self {
        assert!(
            contexts >= 1 && episode_len >= 1,
            "contexts and episode_len must be >= 1"
        );
        assert!(
            !sub_actions.is_empty() && !sub_actions.contains(&0),
            "every dimension needs a sub-action"
        );
        let mut rng = Rng::new(seed);
        let mut best = vec![vec![0; sub_actions.len()]; contexts];
        for (d, &n) in sub_actions.iter().enumerate() {
            let mut arms: Vec<usize> = (0..n).collect();
            rng.shuffle(&mut arms);
            for (c, row) in best.iter_mut().enumerate() {
                row[d] = if n >= contexts {
                    arms[c]
                } else {
                    rng.below(n as u64) as usize
                };
            }
        }
        SyntheticBandits {
            sub_actions,
            contexts,
            episode_len,
            best,
            rng: Rng::new(0),
            context: 0,
            t: 0,
        }
    }

    /// Number of contexts.
    pub fn contexts(&self) -> usize {
        self.contexts
    }

    /// The best sub-action of every dimension in context `c`.
    pub fn best(&self, c: usize) -> &[usize] {
        &self.best[c]
    }

    /// Write the state of context `c` at step `t` of an episode into `out`.
    pub fn state_of(&self, c: usize, t: usize, out: &mut Vec<f32>) {
        out.clear();
        out.extend((0..self.contexts).map(|k| if k == c { 1.0 } else { 0.0 }));
        out.push(t as f32 / self.episode_len as f32);
    }

    /// Reward of `action` in context `c`: the fraction of dimensions at their best sub-action.
    pub fn reward(&self, c: usize, action: &[usize]) -> f32 {
        let hits = action
            .iter()
            .zip(&self.best[c])
            .filter(|(a, b)| a == b)
            .count();
        hits as f32 / self.sub_actions.len() as f32
    }

    /// Fraction of `(context, step, dimension)` triples where `policy` picks the best
    /// sub-action. `policy(state, action)` writes one sub-action per dimension.
    pub fn accuracy(&self, mut policy: impl FnMut(&[f32], &mut [usize])) -> f32 {
        let mut state = Vec::new();
        let mut action = vec![0; self.sub_actions.len()];
        let mut hits = 0usize;
        let mut total = 0usize;
        for c in 0..self.contexts {
            for t in 0..self.episode_len {
                self.state_of(c, t, &mut state);
                policy(&state, &mut action);
                hits += action
                    .iter()
                    .zip(&self.best[c])
                    .filter(|(a, b)| a == b)
                    .count();
                total += self.sub_actions.len();
            }
        }
        hits as f32 / total as f32
    }
}

impl Env for SyntheticBandits {
    fn state_len(&self) -> usize {
        self.contexts + 1
    }

    fn sub_actions(&self) -> &[usize] {
        &self.sub_actions
    }

    fn reset(&mut self, seed: u64, state: &mut Vec<f32>) {
        self.rng = Rng::new(derive_seed(seed, 0x5EED));
        self.t = 0;
        self.context = self.rng.below(self.contexts as u64) as usize;
        self.state_of(self.context, 0, state);
    }

    fn step(&mut self, action: &[usize], next_state: &mut Vec<f32>) -> Step {
        assert_eq!(action.len(), self.sub_actions.len(), "action dimensions");
        let reward = self.reward(self.context, action);
        self.t += 1;
        let done = self.t >= self.episode_len;
        self.context = self.rng.below(self.contexts as u64) as usize;
        self.state_of(self.context, self.t.min(self.episode_len), next_state);
        Step { reward, done }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn best_arms_differ_across_contexts_and_rewards_are_means() {
        let env = SyntheticBandits::new(vec![9, 9, 7, 7, 7, 7, 6], 4, 1, 11);
        for d in 0..7 {
            let mut arms: Vec<usize> = (0..4).map(|c| env.best(c)[d]).collect();
            arms.sort();
            arms.dedup();
            assert_eq!(arms.len(), 4, "dimension {d}");
        }
        let best = env.best(2).to_vec();
        assert_eq!(env.reward(2, &best), 1.0);
        let mut half = best.clone();
        half[0] = (half[0] + 1) % 9;
        assert!((env.reward(2, &half) - 6.0 / 7.0).abs() < 1e-6);
        assert_eq!(
            env.accuracy(|s, a| {
                let c = s.iter().position(|&x| x == 1.0).unwrap();
                a.copy_from_slice(env.best(c));
            }),
            1.0
        );
    }

    #[test]
    fn episodes_end_after_episode_len_steps() {
        let mut env = SyntheticBandits::new(vec![3, 2], 2, 3, 1);
        let (mut s, mut s2) = (Vec::new(), Vec::new());
        env.reset(5, &mut s);
        assert_eq!(s.len(), env.state_len());
        let dones: Vec<bool> = (0..3).map(|_| env.step(&[0, 0], &mut s2).done).collect();
        assert_eq!(dones, vec![false, false, true]);
        assert_eq!(s2.len(), 3);
    }
}
