//! MA-T's groups of action dimensions (Fig. 8) and the masks of the mission's action grid,
//! stated beside the mission environment ([`crate::mission_env`]) with the dimension names of
//! [`robocluster_shared::action`]; the multi-agent learner ([`crate::rl::multi`]) builds its
//! sub-agents from them.
//!
//! | group | dims | joint sub-actions | allowed |
//! |---|---|---|---|
//! | `mission` | [`MISSION_TASK_DIMS`] (exploration, search, rescue) | 7 * 7 * 7 = 343 | 159 |
//! | `regular` | [`REGULAR_TASK_DIMS`] (path planning, merging) | 7 * 6 = 42 | 42 |
//! | `energy` | [`ENERGY_DIMS`] (moving, static thresholds) | 9 * 9 = 81 | 45 |
//!
//! # The mission mask ("irrelevant sub-combinations", IV-B-2-b)
//!
//! The paper disqualifies combinations such as "simultaneously trying to maximize the
//! exploration, search and rescue tasks [...] since the MRS does not have sufficient
//! resources", without giving the rule. Ours ([`mission_allowed`]) bounds what one auction
//! may keep by what the whole fleet could staff:
//!
//! * **Budget** ([`mission_budget`]): a task runs `task_iterations` (4) iterations and
//!   auctions come every `auction_every` (2), so the tasks of `ceil(4 / 2) = 2` auctions run
//!   side by side and one auction's new tasks can count on `usvs / 2 = 10` USVs' worth of
//!   computing resources. A fully staffed task needs a server job (0.1) and `max_workers`
//!   (5) worker jobs of the mean Table VIII needs (0.3 CPU and 0.3 RAM in every set), 1.6
//!   USVs' worth of the binding resource. The budget is `floor(10 / 1.6) = 6` fully staffed
//!   tasks per auction, for the paper's settings and each of the three task sets; that is
//!   the whole fleet, before any regular task takes a share.
//! * **Rule**: a mission triple `(e, s, r)` of levels (level `k < 6` keeps at most `k` tasks,
//!   level 6 keeps all) is allowed iff *at most one* of the three types is at "keep all" and
//!   the finite counts sum to *at most the budget*. "Keep all" is unbounded: leaving one type
//!   unfiltered is how the auctioneer promotes the type the mission needs now (the dependency
//!   chain of Table III makes one type dominate the offer at a time: exploration first, then
//!   search, then rescue), but leaving two or three unfiltered at once is the paper's example
//!   of maximizing them simultaneously, and keeping more finite tasks than the fleet can
//!   staff only leads to cancellations (IV-A).
//! * **Count**: no type at "keep all" and `e + s + r <= 6` with each `<= 5`: 81 triples;
//!   exactly one at "keep all" and the other two summing to at most 6: `3 * 26 = 78`;
//!   159 of 343 allowed, 184 disqualified. Every single-type promotion `(6, 0, 0)`,
//!   `(0, 6, 0)`, `(0, 0, 6)` and "keep nothing" `(0, 0, 0)` are allowed.
//!
//! # The energy mask
//!
//! [`energy_allowed`]: the static listing's threshold may not exceed the moving listing's
//! (`level(dim 1) <= level(dim 0)`). The moving listing (exploration, rescue) holds the jobs
//! whose server follows a specific path, whose engine draws 20 W to 61 W against at most
//! 12.5 W of computing (eqs. 11-12): every job of the moving listing costs at least as much
//! energy as one of the static listing. A threshold is the least battery a USV needs to take
//! a job of the listing; demanding more battery for the cheaper listing than for the dearer
//! one keeps weak USVs out of cheap jobs while letting them take expensive ones, the opposite
//! of energy balancing. 45 of 81 pairs allowed (the diagonal and below), including `(0, 0)`,
//! the Market's "no threshold".
//!
//! # The regular group
//!
//! Unmasked (42 of 42): path planning and merging lower two independent needs (eqs. 8-10),
//! both are cheap static jobs, and the budget argument does not bind on two types whose
//! numbers follow `Np` and `Nm`.

use robocluster_shared::action::{ENERGY_DIMS, MISSION_TASK_DIMS, REGULAR_TASK_DIMS, SUB_ACTIONS};
use robocluster_shared::settings::Settings;

/// MA-T's groups (Fig. 8), in order: mission tasks, regular tasks, energy (their dimensions
/// are stated with the action, in [`robocluster_shared::action`]); [`ma_t`] names their
/// indices.
pub const MA_T_GROUPS: [(&str, &[usize]); 3] = [
    ("mission", &MISSION_TASK_DIMS),
    ("regular", &REGULAR_TASK_DIMS),
    ("energy", &ENERGY_DIMS),
];

/// The mission budget of the paper's settings: 6 fully staffed tasks per auction (see the
/// module documentation and [`mission_budget`]).
pub const PAPER_MISSION_BUDGET: usize = 6;

/// How many fully staffed tasks one auction can count on, the whole fleet considered (module
/// documentation, "The mission mask"): `floor((usvs / ceil(task_iterations / auction_every))
/// / (server + max_workers * mean worker job))`, where a job's size is its larger share (CPU
/// or RAM) and the worker job is the mean of Table VIII over the five types. 6 for the paper's
/// settings with each task set.
pub fn mission_budget(settings: &Settings) -> usize {
    let every = settings.auction_every.max(1);
    let concurrent = settings.task_iterations.div_ceil(every).max(1);
    let per_auction = settings.usvs as f64 / concurrent as f64;
    let mean = settings.task_set.mean_worker_needs();
    let per_task = settings.server_cpu.max(settings.server_mem)
        + settings.max_workers as f64 * mean.cpu.max(mean.mem);
    if per_task <= 0.0 {
        return usize::MAX;
    }
    (per_auction / per_task + 1e-9).floor() as usize
}

/// The mission rule: levels `(e, s, r)` of [`MISSION_TASK_DIMS`] (exploration, search,
/// rescue), each in `0..7` (6 = keep all), are allowed iff at most one of them is 6 and the
/// others sum to at most `budget`.
pub fn mission_allowed(levels: [usize; 3], budget: usize) -> bool {
    let tops = MISSION_TASK_DIMS.map(|d| SUB_ACTIONS[d] - 1);
    let unbounded = levels.iter().zip(&tops).filter(|(l, t)| l == t).count();
    let finite: usize = levels
        .iter()
        .zip(&tops)
        .filter(|(l, t)| l != t)
        .map(|(l, _)| *l)
        .sum();
    unbounded <= 1 && finite <= budget
}

/// The energy rule: levels `(moving, static)` of [`ENERGY_DIMS`] (the moving and static
/// thresholds) are allowed iff `static <= moving`.
pub fn energy_allowed(moving: usize, static_: usize) -> bool {
    static_ <= moving
}

/// The mission group's mask (343 flags, mixed radix over [`MISSION_TASK_DIMS`], exploration
/// slowest):
/// [`mission_allowed`] with `budget`.
pub fn mission_mask(budget: usize) -> Vec<bool> {
    let [ne, ns, nr] = MISSION_TASK_DIMS.map(|d| SUB_ACTIONS[d]);
    let mut mask = Vec::with_capacity(ne * ns * nr);
    for e in 0..ne {
        for s in 0..ns {
            for r in 0..nr {
                mask.push(mission_allowed([e, s, r], budget));
            }
        }
    }
    mask
}

/// The energy group's mask (81 flags, mixed radix over [`ENERGY_DIMS`], moving slowest):
/// [`energy_allowed`].
pub fn energy_mask() -> Vec<bool> {
    let [nm, ns] = ENERGY_DIMS.map(|d| SUB_ACTIONS[d]);
    (0..nm * ns)
        .map(|j| energy_allowed(j / ns, j % ns))
        .collect()
}

/// The indices of MA-T's groups in [`MA_T_GROUPS`].
pub mod ma_t {
    /// The mission tasks' group.
    pub const MISSION: usize = 0;
    /// The regular tasks' group.
    pub const REGULAR: usize = 1;
    /// The energy group (the two battery thresholds).
    pub const ENERGY: usize = 2;
}

/// The mask of MA-T's group `g` ([`ma_t`]) on the mission's action grid with mission budget
/// `budget`: [`mission_mask`] for the mission group, [`energy_mask`] for the energy group,
/// `None` (unmasked) for the regular group and any other index.
pub fn ma_t_mask(g: usize, budget: usize) -> Option<Vec<bool>> {
    match g {
        ma_t::MISSION => Some(mission_mask(budget)),
        ma_t::ENERGY => Some(energy_mask()),
        _ => None,
    }
}
