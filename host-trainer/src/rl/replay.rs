//! Ring replay memory (Table VII: 256 transitions) with uniform sampling.
//!
//! Transitions `(s, a, r, s', done)` live in flat, preallocated arrays; once full, the oldest
//! transition is overwritten. [`ReplayMemory::sample_into`] draws a batch uniformly *with
//! replacement* (as the OpenAI-baselines buffer the BDQ reference builds on) from a caller's
//! seeded [`Rng`] and copies it into a preallocated [`Batch`], so a learning step allocates
//! nothing on the host side.

use std::ops::Range;

use super::StateMismatch;
use robocluster_shared::rng::Rng;
use serde::{Deserialize, Serialize};

/// One iteration's transition `(s, a, r, s', done)`, borrowed: what a learner observes
/// (`Learner::observe` in `rl::learner`) and a [`ReplayMemory`] stores.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition<'a> {
    /// The state the action was chosen in.
    pub state: &'a [f32],
    /// The action taken, one sub-action index per dimension.
    pub action: &'a [usize],
    /// The reward received.
    pub reward: f32,
    /// The state reached.
    pub next_state: &'a [f32],
    /// Whether the episode ended with this transition.
    pub done: bool,
}

/// A fixed-capacity ring of transitions. Serializable, for resumable checkpoints; a
/// deserialized memory is checked with [`ReplayMemory::validate`] before use.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplayMemory {
    capacity: usize,
    state_len: usize,
    dims: usize,
    states: Vec<f32>,
    next_states: Vec<f32>,
    actions: Vec<u32>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
    len: usize,
    next: usize,
}

impl ReplayMemory {
    /// An empty memory for `capacity` transitions of states of `state_len` values and actions
    /// of `dims` sub-actions. All storage is allocated here.
    pub fn new(capacity: usize, state_len: usize, dims: usize) -> Self {
        assert!(capacity > 0, "replay capacity must be >= 1");
        ReplayMemory {
            capacity,
            state_len,
            dims,
            states: vec![0.0; capacity * state_len],
            next_states: vec![0.0; capacity * state_len],
            actions: vec![0; capacity * dims],
            rewards: vec![0.0; capacity],
            dones: vec![false; capacity],
            len: 0,
            next: 0,
        }
    }

    /// Check that a memory read from a file is one of `capacity` transitions of states of
    /// `state_len` values and actions of `dims` sub-actions, each below its branch's count in
    /// `sub_actions`, with consistent lengths and counters.
    pub fn validate(
        &self,
        capacity: usize,
        state_len: usize,
        sub_actions: &[usize],
    ) -> Result<(), StateMismatch> {
        let dims = sub_actions.len();
        if (self.capacity, self.state_len, self.dims) != (capacity, state_len, dims) {
            return Err(StateMismatch(format!(
                "replay memory of {} transitions x {} state values x {} dimensions, expected {capacity} x {state_len} x {dims}",
                self.capacity, self.state_len, self.dims
            )));
        }
        let sizes_ok = self.states.len() == capacity * state_len
            && self.next_states.len() == capacity * state_len
            && self.actions.len() == capacity * dims
            && self.rewards.len() == capacity
            && self.dones.len() == capacity;
        if !sizes_ok || self.len > capacity || self.next >= capacity {
            return Err(StateMismatch(
                "replay memory: inconsistent lengths or counters".into(),
            ));
        }
        if self.len < capacity && self.next != self.len {
            return Err(StateMismatch(
                "replay memory: a partly filled ring must be filled in order".into(),
            ));
        }
        let in_range = self
            .actions
            .chunks_exact(dims.max(1))
            .all(|a| a.iter().zip(sub_actions).all(|(&x, &n)| (x as usize) < n));
        if !in_range {
            return Err(StateMismatch(
                "replay memory: a stored sub-action is out of its branch's range".into(),
            ));
        }
        Ok(())
    }

    /// Maximum number of transitions held.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Number of transitions held (at most the capacity).
    pub fn len(&self) -> usize {
        self.len
    }

    /// `true` before the first [`push`](Self::push).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Store a transition, overwriting the oldest one when full.
    pub fn push(&mut self, t: Transition<'_>) {
        assert_eq!(t.state.len(), self.state_len, "state length");
        assert_eq!(t.next_state.len(), self.state_len, "next state length");
        assert_eq!(t.action.len(), self.dims, "action dimensions");
        let i = self.next;
        let s = i * self.state_len..(i + 1) * self.state_len;
        self.states[s.clone()].copy_from_slice(t.state);
        self.next_states[s].copy_from_slice(t.next_state);
        for (dst, &a) in self.actions[i * self.dims..(i + 1) * self.dims]
            .iter_mut()
            .zip(t.action)
        {
            *dst = a as u32;
        }
        self.rewards[i] = t.reward;
        self.dones[i] = t.done;
        self.next = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// Transition `i` (`0 <= i < len`, in storage order): `(state, action, reward, next_state,
    /// done)`.
    pub fn get(&self, i: usize) -> (&[f32], &[u32], f32, &[f32], bool) {
        assert!(i < self.len, "index {i} out of {} transitions", self.len);
        let s = i * self.state_len..(i + 1) * self.state_len;
        (
            &self.states[s.clone()],
            &self.actions[i * self.dims..(i + 1) * self.dims],
            self.rewards[i],
            &self.next_states[s],
            self.dones[i],
        )
    }

    /// Fill `batch` with `batch.size()` transitions drawn uniformly with replacement.
    ///
    /// # Panics
    ///
    /// If the memory is empty or the batch was made for other sizes.
    pub fn sample_into(&self, rng: &mut Rng, batch: &mut Batch) {
        self.sample_rows_into(rng, batch, 0..batch.size);
    }

    /// Fill rows `rows` of `batch` with transitions drawn uniformly with replacement (the
    /// other rows are left as they are).
    ///
    /// # Panics
    ///
    /// If the memory is empty, the batch was made for other sizes or `rows` reaches past it.
    pub fn sample_rows_into(&self, rng: &mut Rng, batch: &mut Batch, rows: Range<usize>) {
        assert!(!self.is_empty(), "cannot sample an empty replay memory");
        assert_eq!(batch.state_len, self.state_len, "batch state length");
        assert_eq!(batch.dims, self.dims, "batch action dimensions");
        assert!(rows.end <= batch.size, "rows past the batch");
        for b in rows {
            let i = rng.below(self.len as u64) as usize;
            self.copy_row(i, batch, b);
        }
    }

    /// Fill rows `rows.start..rows.start + slots.len()` of `batch` with the stored transitions
    /// `slots` (storage order, each below [`len`](Self::len)): prioritized replay's draws.
    ///
    /// # Panics
    ///
    /// If a slot is not below `len`, the batch was made for other sizes or the rows reach
    /// past it.
    pub fn fill_rows(&self, batch: &mut Batch, rows: Range<usize>, slots: &[usize]) {
        assert_eq!(batch.state_len, self.state_len, "batch state length");
        assert_eq!(batch.dims, self.dims, "batch action dimensions");
        assert_eq!(rows.len(), slots.len(), "one slot per row");
        assert!(rows.end <= batch.size, "rows past the batch");
        for (b, &i) in rows.zip(slots) {
            assert!(i < self.len, "slot {i} of {} transitions", self.len);
            self.copy_row(i, batch, b);
        }
    }

    /// Copy stored transition `i` into row `b` of `batch`.
    fn copy_row(&self, i: usize, batch: &mut Batch, b: usize) {
        let (sl, dims) = (self.state_len, self.dims);
        batch.indices[b] = i;
        batch.states[b * sl..(b + 1) * sl].copy_from_slice(&self.states[i * sl..(i + 1) * sl]);
        batch.next_states[b * sl..(b + 1) * sl]
            .copy_from_slice(&self.next_states[i * sl..(i + 1) * sl]);
        for d in 0..dims {
            batch.actions[b * dims + d] = self.actions[i * dims + d] as i64;
        }
        batch.rewards[b] = self.rewards[i];
        batch.not_done[b] = if self.dones[i] { 0.0 } else { 1.0 };
    }

    /// The slot the next [`push`](Self::push) writes (storage order).
    pub fn next_slot(&self) -> usize {
        self.next
    }
}

/// n-step returns (issue 15's lever; Sutton and Barto 7.1): turns the stream of one
/// episode's 1-step transitions into `(s_t, a_t, R_t, s_{t+n}, done)` with
/// `R_t = r_t + gamma r_{t+1} + ... + gamma^(n-1) r_{t+n-1}`, which the learner bootstraps
/// with `gamma^n` ([`Bdq`](super::bdq::Bdq)'s target). Near a terminal transition the window
/// is shorter and ends in the terminal state (`done`, no bootstrap), so every transition of an
/// episode that ends in a terminal state is stored once. An episode *cut* without a terminal
/// state ([`NStep::clear`] at the cut) drops its last `n - 1` windows, which have no `n`-th
/// successor inside the episode: the mission never cuts (it ends in success, an empty battery
/// or the timeout, all terminal), so training on missions loses none. `n = 1` passes every
/// transition through unchanged.
///
/// Pending windows are not part of a resumable checkpoint: checkpoints are taken between
/// episodes, when none is pending.
#[derive(Clone, Debug)]
pub struct NStep {
    n: usize,
    gamma: f32,
    state_len: usize,
    dims: usize,
    /// The pending windows' first `(state, action, reward)`, oldest first.
    pending: std::collections::VecDeque<(Vec<f32>, Vec<usize>, f32)>,
}

impl NStep {
    /// An empty accumulator for `n`-step returns (`n >= 1`) discounted by `gamma`.
    pub fn new(n: usize, gamma: f32, state_len: usize, dims: usize) -> Self {
        assert!(n >= 1, "n-step returns need n >= 1");
        NStep {
            n,
            gamma,
            state_len,
            dims,
            pending: std::collections::VecDeque::with_capacity(n),
        }
    }

    /// Its `n`.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Windows waiting for their `n`-th successor.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Forget the pending windows (an episode cut without a terminal state).
    pub fn clear(&mut self) {
        self.pending.clear();
    }

    /// The discounted sum of the pending rewards, oldest first.
    fn window_return(&self) -> f32 {
        let mut ret = 0.0f32;
        let mut discount = 1.0f32;
        for &(_, _, r) in &self.pending {
            ret += discount * r;
            discount *= self.gamma;
        }
        ret
    }

    /// Take one 1-step transition; store into `memory` every window it completes: the oldest
    /// pending one once `n` are pending, and all of them (shorter, ending in the terminal
    /// state) when `t.done`. Returns how many it stored.
    pub fn push(&mut self, t: Transition<'_>, memory: &mut ReplayMemory) -> usize {
        assert_eq!(t.state.len(), self.state_len, "state length");
        assert_eq!(t.action.len(), self.dims, "action dimensions");
        self.pending
            .push_back((t.state.to_vec(), t.action.to_vec(), t.reward));
        let mut stored = 0;
        while self.pending() == self.n || (t.done && self.pending() > 0) {
            let reward = self.window_return();
            let Some((state, action, _)) = self.pending.pop_front() else {
                break;
            };
            memory.push(Transition {
                state: &state,
                action: &action,
                reward,
                next_state: t.next_state,
                done: t.done,
            });
            stored += 1;
        }
        stored
    }
}

/// A preallocated minibatch, row-major, ready to become tensors.
#[derive(Clone, Debug)]
pub struct Batch {
    size: usize,
    state_len: usize,
    dims: usize,
    /// Which stored transitions were drawn (`[size]`).
    pub indices: Vec<usize>,
    /// States, `[size][state_len]`.
    pub states: Vec<f32>,
    /// Next states, `[size][state_len]`.
    pub next_states: Vec<f32>,
    /// Sub-action indices, `[size][dims]` (i64, burn's index element).
    pub actions: Vec<i64>,
    /// Rewards, `[size]`.
    pub rewards: Vec<f32>,
    /// `1 - done`, `[size]`: the bootstrap mask.
    pub not_done: Vec<f32>,
}

impl Batch {
    /// A batch of `size` transitions for the given state length and action dimensions.
    pub fn new(size: usize, state_len: usize, dims: usize) -> Self {
        Batch {
            size,
            state_len,
            dims,
            indices: vec![0; size],
            states: vec![0.0; size * state_len],
            next_states: vec![0.0; size * state_len],
            actions: vec![0; size * dims],
            rewards: vec![0.0; size],
            not_done: vec![0.0; size],
        }
    }

    /// Number of transitions.
    pub fn size(&self) -> usize {
        self.size
    }

    /// State length.
    pub fn state_len(&self) -> usize {
        self.state_len
    }

    /// Action dimensions.
    pub fn dims(&self) -> usize {
        self.dims
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ring_overwrites_oldest_and_samples_uniformly() {
        let mut m = ReplayMemory::new(4, 2, 1);
        assert!(m.is_empty());
        for k in 0..6 {
            let s = [k as f32, 0.0];
            let s2 = [k as f32 + 0.5, 0.0];
            m.push(Transition {
                state: &s,
                action: &[k],
                reward: k as f32,
                next_state: &s2,
                done: k % 2 == 1,
            });
        }
        assert_eq!(m.len(), 4);
        // slots 0 and 1 were overwritten by transitions 4 and 5
        let rewards: Vec<f32> = (0..4).map(|i| m.get(i).2).collect();
        assert_eq!(rewards, vec![4.0, 5.0, 2.0, 3.0]);

        let mut rng = Rng::new(3);
        let mut batch = Batch::new(8, 2, 1);
        let mut counts = [0usize; 4];
        for _ in 0..2000 {
            m.sample_into(&mut rng, &mut batch);
            for b in 0..8 {
                let i = batch.indices[b];
                counts[i] += 1;
                let (s, a, r, s2, done) = m.get(i);
                assert_eq!(&batch.states[b * 2..b * 2 + 2], s);
                assert_eq!(&batch.next_states[b * 2..b * 2 + 2], s2);
                assert_eq!(batch.actions[b], a[0] as i64);
                assert_eq!(batch.rewards[b], r);
                assert_eq!(batch.not_done[b], if done { 0.0 } else { 1.0 });
            }
        }
        for c in counts {
            assert!((3600..4400).contains(&c), "{counts:?}");
        }
    }

    #[test]
    fn validate_accepts_real_memories_and_names_bad_ones() {
        let mut m = ReplayMemory::new(4, 2, 2);
        assert_eq!(m.validate(4, 2, &[3, 2]), Ok(()));
        m.push(Transition {
            state: &[0.0, 1.0],
            action: &[2, 1],
            reward: 1.0,
            next_state: &[1.0, 0.0],
            done: false,
        });
        assert_eq!(m.validate(4, 2, &[3, 2]), Ok(()));
        let bytes = postcard::to_allocvec(&m).unwrap();
        let back: ReplayMemory = postcard::from_bytes(&bytes).unwrap();
        assert_eq!(back, m);
        assert!(m
            .validate(8, 2, &[3, 2])
            .unwrap_err()
            .0
            .contains("expected 8"));
        assert!(m.validate(4, 2, &[2, 2]).unwrap_err().0.contains("out of"));
        let mut bad = m.clone();
        bad.rewards.pop();
        assert!(bad
            .validate(4, 2, &[3, 2])
            .unwrap_err()
            .0
            .contains("inconsistent"));
        let mut bad = m;
        bad.next = 3;
        assert!(bad
            .validate(4, 2, &[3, 2])
            .unwrap_err()
            .0
            .contains("in order"));
    }

    /// Push `rewards` as one episode on a 1-value state `k`, the last transition terminal
    /// if `terminal`, through an `n`-step accumulator; the stored `(state, reward, next, done)`.
    fn n_step_episode(n: usize, rewards: &[f32], terminal: bool) -> Vec<(f32, f32, f32, bool)> {
        let mut m = ReplayMemory::new(16, 1, 1);
        let mut acc = NStep::new(n, 0.5, 1, 1);
        for (k, &r) in rewards.iter().enumerate() {
            let done = terminal && k + 1 == rewards.len();
            acc.push(
                Transition {
                    state: &[k as f32],
                    action: &[k % 2],
                    reward: r,
                    next_state: &[k as f32 + 1.0],
                    done,
                },
                &mut m,
            );
        }
        (0..m.len())
            .map(|i| {
                let (s, _, r, s2, d) = m.get(i);
                (s[0], r, s2[0], d)
            })
            .collect()
    }

    #[test]
    fn n_step_returns_by_hand() {
        // gamma 0.5, rewards 1, 2, 4, 8, terminal after the fourth: n = 3 stores
        // s0: 1 + 0.5*2 + 0.25*4 = 3 -> s3, once three are pending; the terminal fourth then
        // completes s1: 2 + 0.5*4 + 0.25*8 = 6, and flushes s2: 4 + 0.5*8 = 8 and s3: 8, all
        // three ending in the terminal state s4.
        let got = n_step_episode(3, &[1.0, 2.0, 4.0, 8.0], true);
        assert_eq!(
            got,
            vec![
                (0.0, 3.0, 3.0, false),
                (1.0, 6.0, 4.0, true),
                (2.0, 8.0, 4.0, true),
                (3.0, 8.0, 4.0, true),
            ]
        );
        // n = 1 stores the transitions themselves.
        let one = n_step_episode(1, &[1.0, 2.0, 4.0], true);
        assert_eq!(
            one,
            vec![
                (0.0, 1.0, 1.0, false),
                (1.0, 2.0, 2.0, false),
                (2.0, 4.0, 3.0, true)
            ]
        );
        // Cut without a terminal state: the last n - 1 windows stay pending, then clear.
        let cut = n_step_episode(3, &[1.0, 2.0, 4.0, 8.0], false);
        assert_eq!(cut, vec![(0.0, 3.0, 3.0, false), (1.0, 6.0, 4.0, false)]);
        let mut acc = NStep::new(3, 0.5, 1, 1);
        let mut m = ReplayMemory::new(4, 1, 1);
        acc.push(
            Transition {
                state: &[0.0],
                action: &[0],
                reward: 1.0,
                next_state: &[1.0],
                done: false,
            },
            &mut m,
        );
        assert_eq!((acc.pending(), m.len()), (1, 0));
        acc.clear();
        assert_eq!(acc.pending(), 0);
    }
}
