//! Property tests of the mission model over random seeds, settings and actions.
use proptest::prelude::*;
use robocluster_shared::action::{Action, Listing, SUB_ACTIONS};
use robocluster_shared::auction::{run_auction, TaskStatus};
use robocluster_shared::mission::{Mission, Mode};
use robocluster_shared::settings::{Settings, TaskSet, ValidSettings};

fn action_strategy() -> impl Strategy<Value = Action> {
    (
        0..SUB_ACTIONS[0] as u8,
        0..SUB_ACTIONS[1] as u8,
        0..7u8,
        0..7u8,
        0..7u8,
        0..7u8,
        0..6u8,
    )
        .prop_map(|(a, b, c, d, e, f, g)| Action::new([a, b, c, d, e, f, g]).unwrap())
}

fn settings_strategy() -> impl Strategy<Value = ValidSettings> {
    (
        1u8..=3,
        200.0..400.0f64,
        5usize..=24,
        1usize..=5,
        any::<bool>(),
    )
        .prop_map(|(set, wh, usvs, min_w, follow)| {
            let mut s = Settings::paper(TaskSet::from_number(set).unwrap());
            s.battery_wh = wh;
            s.usvs = usvs;
            s.max_workers = 5.min(usvs);
            s.min_workers = min_w.min(s.max_workers);
            s.workers_follow_path = follow;
            s.relative_thresholds = !follow || usvs % 2 == 0;
            s.max_iterations = 120;
            s.validate().unwrap()
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    /// Over whole missions with a random action at every auction: the chain S <= E, R <= S
    /// holds, every value stays in range, no USV is loaded above its capacity, batteries only
    /// go down, every match respects the action's thresholds, and no USV works a task twice.
    #[test]
    fn invariants_hold_over_random_missions(
        settings in settings_strategy(),
        seed in any::<u64>(),
        actions in prop::collection::vec(action_strategy(), 1..8),
    ) {
        let mut m = Mission::new(&settings, seed, Mode::Distributed);
        let mut last: Vec<f64> = m.batteries_wh().collect();
        let mut k = 0;
        while !m.is_done() {
            let action = actions[k % actions.len()];
            k += 1;
            let book = m.open_auction().clone();
            prop_assert!(book.validate().is_ok());
            let alloc = run_auction(&book, &action);
            // Thresholds, uniqueness and capacity of this auction's matches.
            let mut extra = vec![(0.0f64, 0.0f64); book.usvs.len()];
            for (req, out) in book.tasks.iter().zip(alloc.tasks.iter()) {
                let thr = book.threshold(&action, req.listing());
                if out.status == TaskStatus::Staffed {
                    prop_assert!(book.usvs[req.server as usize].battery + 1e-9 >= thr);
                    prop_assert!(out.workers.len() >= book.min_workers as usize);
                    for (i, &w) in out.workers.iter().enumerate() {
                        prop_assert!(book.usvs[w as usize].battery + 1e-9 >= thr);
                        prop_assert!(w != req.server);
                        prop_assert!(!out.workers[..i].contains(&w), "USV {} twice in one task", w);
                        extra[w as usize].0 += req.needs.cpu;
                        extra[w as usize].1 += req.needs.mem;
                    }
                    if req.listing() == Listing::Moving && book.workers_follow_path {
                        for &w in out.workers.iter() {
                            prop_assert!(!book.usvs[w as usize].on_path);
                        }
                    }
                } else {
                    prop_assert!(out.workers.is_empty());
                }
            }
            for (u, e) in book.usvs.iter().zip(extra.iter()) {
                prop_assert!(u.cpu_used + e.0 <= 1.0 + 1e-9 && u.mem_used + e.1 <= 1.0 + 1e-9);
            }
            m.close_auction(&action);
            let a = m.area();
            for x in [a.exploration, a.search, a.rescue, a.path_need, a.merge_need, a.hazard, a.density] {
                prop_assert!((0.0..=1.0).contains(&x));
            }
            prop_assert!(a.search <= a.exploration && a.rescue <= a.search);
            for (cpu, mem) in m.loads() {
                prop_assert!(cpu <= 1.0 + 1e-9 && mem <= 1.0 + 1e-9);
            }
            let now: Vec<f64> = m.batteries_wh().collect();
            for (b, l) in now.iter().zip(last.iter()) {
                prop_assert!(b <= l && *b >= 0.0);
            }
            last = now;
        }
        prop_assert!(m.metrics().iterations <= settings.max_iterations);
    }

    /// Local missions keep the same invariants.
    #[test]
    fn local_missions_stay_in_range(settings in settings_strategy(), seed in any::<u64>()) {
        let mut m = Mission::new(&settings, seed, Mode::Local);
        while !m.is_done() {
            m.local_round();
            let a = m.area();
            prop_assert!(a.search <= a.exploration && a.rescue <= a.search);
            for (cpu, mem) in m.loads() {
                prop_assert!(cpu <= 1.0 + 1e-9 && mem <= 1.0 + 1e-9);
            }
        }
    }
}
