//! Closed loop: the same missions decided by the float BDQ and by the int8 firmware.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use anyhow::Result;
use robocluster_shared::action::{Action, DIMS};
use robocluster_shared::auction::Book;
use robocluster_shared::mission::Policy;
use robocluster_shared::settings::ValidSettings;
use serde::{Deserialize, Serialize};

use crate::eval::{percent_with_ci, run_missions, summarize, MissionRow, Runner, Summary};
use crate::policies::BdqPolicy;
use crate::policies::FirmwarePolicy;
use crate::rl::net::BranchingQNet;

/// Counts shared by the shadowing policies of a closed-loop run.
#[derive(Debug, Default)]
struct ShadowCounts {
    auctions: AtomicU64,
    branch_agree: AtomicU64,
    all_agree: AtomicU64,
    errors: AtomicU64,
}

/// The int8 auctioneer deciding, with the float network deciding the same books in its
/// shadow (to count agreement along the int8 trajectories).
struct Shadowed {
    int8: FirmwarePolicy,
    float: BdqPolicy,
    counts: Arc<ShadowCounts>,
}

impl Shadowed {
    /// Counts one auction: the int8 decision `a` against the float network's `f`.
    fn count(&self, a: Action, f: Action) {
        let c = &self.counts;
        c.auctions.fetch_add(1, Ordering::Relaxed);
        let same = a
            .levels()
            .iter()
            .zip(f.levels())
            .filter(|(x, y)| **x == *y)
            .count();
        c.branch_agree.fetch_add(same as u64, Ordering::Relaxed);
        c.all_agree
            .fetch_add(u64::from(same == DIMS), Ordering::Relaxed);
    }

    /// The int8 decision of `book`, the firmware's rejections counted.
    fn int8_decide(&mut self, book: &Book) -> Action {
        let before = self.int8.errors();
        let a = self.int8.decide(book);
        self.counts
            .errors
            .fetch_add(self.int8.errors() - before, Ordering::Relaxed);
        a
    }
}

impl Policy for Shadowed {
    fn decide(&mut self, book: &Book) -> Action {
        let a = self.int8_decide(book);
        let f = self.float.decide(book);
        self.count(a, f);
        a
    }

    /// The int8 auctioneer book by book; its float shadow in one batched forward pass.
    fn decide_batch(&mut self, books: &[&Book], out: &mut [Action]) {
        let rows = books.len().min(out.len());
        let mut shadow = vec![Action::KEEP_ALL; rows];
        self.float.decide_batch(&books[..rows], &mut shadow);
        for ((book, a), f) in books.iter().zip(out.iter_mut()).zip(shadow) {
            *a = self.int8_decide(book);
            self.count(*a, f);
        }
    }

    /// Yes: the float shadow's forward pass is most of an auction's cost.
    fn batches(&self) -> bool {
        true
    }
}

/// The same missions decided by the float BDQ and by the int8 firmware.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoop {
    /// Missions run with each.
    pub missions: usize,
    /// Their seed (mission `i` is seeded `derive_seed(seed, i)`, as in `evaluate`).
    pub seed: u64,
    /// The float BDQ's missions.
    pub float: Summary,
    /// The int8 firmware's missions.
    pub int8: Summary,
    /// `int8.failure_rate - float.failure_rate`, in percentage points.
    pub failure_rate_gap_pp: f64,
    /// Missions whose outcome is the same with both.
    pub same_outcome: usize,
    /// Missions identical with both: same outcome, iterations and tasks per type (in
    /// practice: every decision was the same).
    pub identical: usize,
    /// Auctions of the int8 missions.
    pub auctions: u64,
    /// Along the int8 missions, share of branch decisions where the float network (in the
    /// shadow, on the same book) decides the same.
    pub shadow_branch_agreement: f64,
    /// Along the int8 missions, share of auctions where all seven branches agree.
    pub shadow_all_branch_agreement: f64,
    /// Books the firmware rejected (each decided as the static market).
    pub firmware_errors: u64,
    /// The float missions, in order.
    pub float_rows: Vec<MissionRow>,
    /// The int8 missions, in order.
    pub int8_rows: Vec<MissionRow>,
}

fn same_tasks(a: &MissionRow, b: &MissionRow) -> bool {
    (
        a.exploration,
        a.search,
        a.rescue,
        a.path_planning,
        a.merging,
    ) == (
        b.exploration,
        b.search,
        b.rescue,
        b.path_planning,
        b.merging,
    )
}

/// Runs `missions` missions under `settings` (seeded from `seed`) with the float BDQ of
/// `model_dir`, then the same missions with the int8 weight file `file` (the firmware's
/// auctioneer), and compares them.
pub fn compare_closed_loop(
    model_dir: &Path,
    file: &Path,
    settings: &ValidSettings,
    missions: usize,
    seed: u64,
) -> Result<ClosedLoop> {
    let net = BdqPolicy::load_net(model_dir)?;
    let firmware = FirmwarePolicy::load(file)?;
    compare_closed_loop_with(&net, &firmware, settings, missions, seed)
}

/// [`compare_closed_loop`] on a loaded network and policy.
pub fn compare_closed_loop_with(
    net: &BranchingQNet,
    firmware: &FirmwarePolicy,
    settings: &ValidSettings,
    missions: usize,
    seed: u64,
) -> Result<ClosedLoop> {
    let float_policy = BdqPolicy::new(net.clone())?;
    let make_float = || Box::new(float_policy.clone()) as Box<dyn Policy + Send>;
    let float_rows = run_missions(settings, &Runner::Policy(&make_float), missions, seed, None)?;
    let counts = Arc::new(ShadowCounts::default());
    let make_int8 = || {
        Box::new(Shadowed {
            int8: firmware.clone(),
            float: float_policy.clone(),
            counts: Arc::clone(&counts),
        }) as Box<dyn Policy + Send>
    };
    let int8_rows = run_missions(settings, &Runner::Policy(&make_int8), missions, seed, None)?;
    let float = summarize(&float_rows);
    let int8 = summarize(&int8_rows);
    let pairs = || float_rows.iter().zip(&int8_rows);
    let auctions = counts.auctions.load(Ordering::Relaxed);
    Ok(ClosedLoop {
        missions,
        seed,
        failure_rate_gap_pp: 100.0 * (int8.failure_rate - float.failure_rate),
        float,
        int8,
        same_outcome: pairs().filter(|(a, b)| a.outcome == b.outcome).count(),
        identical: pairs()
            .filter(|(a, b)| {
                a.outcome == b.outcome && a.iterations == b.iterations && same_tasks(a, b)
            })
            .count(),
        auctions,
        shadow_branch_agreement: counts.branch_agree.load(Ordering::Relaxed) as f64
            / (auctions.max(1) * DIMS as u64) as f64,
        shadow_all_branch_agreement: counts.all_agree.load(Ordering::Relaxed) as f64
            / auctions.max(1) as f64,
        firmware_errors: counts.errors.load(Ordering::Relaxed),
        float_rows,
        int8_rows,
    })
}

impl ClosedLoop {
    /// A human-readable summary.
    pub fn text(&self) -> String {
        let [f, f_lo, f_hi] =
            percent_with_ci(self.float.failure_rate, self.float.failure_rate_ci95);
        let [q, q_lo, q_hi] = percent_with_ci(self.int8.failure_rate, self.int8.failure_rate_ci95);
        format!(
            "closed loop, {} missions (seed {}): failure rate float {f:.1} % (95 % CI {f_lo:.1}-{f_hi:.1}), \
             int8 {q:.1} % (95 % CI {q_lo:.1}-{q_hi:.1}), gap {:+.1} pp\n  mean iterations float {:.1}, \
             int8 {:.1}; same outcome {} / {}, identical missions {} / {}\n  along the int8 \
             missions ({} auctions): {:.2} % of branch decisions and {:.2} % of auctions as the \
             float network; firmware errors {}\n",
            self.missions,
            self.seed,
            self.failure_rate_gap_pp,
            self.float.mean_iterations,
            self.int8.mean_iterations,
            self.same_outcome,
            self.missions,
            self.identical,
            self.missions,
            self.auctions,
            100.0 * self.shadow_branch_agreement,
            100.0 * self.shadow_all_branch_agreement,
            self.firmware_errors,
        )
    }
}
