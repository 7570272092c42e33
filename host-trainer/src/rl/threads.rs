//! Whether a learner may use a second core. No number depends on it: what runs on the
//! second thread is work the learner's thread would otherwise do in the same order, on data
//! nothing else writes meanwhile (the tests of [`super::bdq`] and [`super::multi`] compare
//! both ways bit for bit).
//!
//! - [`Bdq`](super::bdq::Bdq): the target network's forward pass of a learning step
//!   ([`Bdq::set_threads`](super::bdq::Bdq::set_threads)).
//! - [`MultiAgent`](super::multi::MultiAgent): the sub-agents' iterations, split over two
//!   threads ([`MultiAgent::set_threads`](super::multi::MultiAgent::set_threads)).
//!
//! docs/PERFORMANCE.md, "The target network's pass on the second core, and the sub-agents
//! split", has what each gives.

/// How many threads a learner's iteration may use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Threads {
    /// Two when a second core is likely free: rayon's global pool has more than one thread
    /// (it has one per core unless `RAYON_NUM_THREADS` or `train --threads` says otherwise)
    /// and the learner does not run on a worker of a rayon pool, whose other workers
    /// (`reproduce`'s other trainings, say) then hold the other cores. `train` runs this way.
    #[default]
    Auto,
    /// The learner's thread only: one core.
    One,
    /// A second thread too (a scoped thread where the work is split).
    Two,
}

impl Threads {
    /// Whether a second thread is to be used now.
    pub fn two(self) -> bool {
        match self {
            Threads::One => false,
            Threads::Two => true,
            Threads::Auto => {
                rayon::current_thread_index().is_none() && rayon::current_num_threads() > 1
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `Auto` stays on one thread inside a rayon pool's worker (whose pool holds the other
    /// cores) and takes two outside one when the global pool has a second thread.
    #[test]
    fn automatic_threads_stay_home_in_a_pool() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        assert!(!pool.install(|| Threads::Auto.two()));
        assert_eq!(Threads::Auto.two(), rayon::current_num_threads() > 1);
        assert!(Threads::Two.two() && !Threads::One.two());
    }
}
