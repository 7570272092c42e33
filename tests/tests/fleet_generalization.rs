//! Issue 23: the state vector is pooled over the fleet (docs/model.md, "State"), so a BDQ
//! trained on the paper's 20 USVs decides, unchanged, the auctions of fleets of 40 and 80
//! (the trainer is built for 256 USVs, shared's `fleet-256`). How well it does there is
//! measured by `robocluster scaling --bdq DIR` (docs/results.md, "Fleet size").

use robocluster_shared::mission::{Mission, Mode, Policy};
use robocluster_shared::observation::{encode, STATE_LEN};
use robocluster_shared::settings::{Settings, TaskSet};
use robocluster_trainer::eval::{run_missions, summarize};
use robocluster_trainer::method::{Method, Source};
use robocluster_trainer::policies::BdqPolicy;
use robocluster_trainer::train::{train_bdq, TrainPlan};

#[test]
fn a_bdq_trained_on_20_usvs_decides_fleets_of_40_and_80() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("run");
    let mut plan = TrainPlan::bdq(Settings::paper(TaskSet::Set1).validate().unwrap(), 2, 5);
    assert_eq!(plan.settings.usvs, 20);
    plan.bdq.trunk = vec![32];
    plan.bdq.value_hidden = 16;
    plan.bdq.branch_hidden = 16;
    plan.checkpoint_every = 2;
    train_bdq(&plan, &model, false).unwrap();
    let net = BdqPolicy::load_net(&model).unwrap();

    for usvs in [40, 80] {
        let settings = Settings {
            usvs,
            ..Settings::paper(TaskSet::Set1)
        }
        .validate()
        .unwrap();
        // Step by step: every book of the larger fleet encodes into the same 43 features
        // the network was trained on, and the policy's action is the network's greedy one
        // on them.
        let mut policy = BdqPolicy::load(&model).unwrap();
        let mut m = Mission::new(&settings, 9, Mode::Distributed);
        let mut state = vec![0.0f32; STATE_LEN];
        let mut greedy = vec![0usize; 7];
        let mut auctions = 0;
        while !m.is_done() {
            let book = m.open_auction().clone();
            assert_eq!(book.usvs.len(), usvs);
            encode(&book, &mut state).unwrap();
            assert!(state.iter().all(|x| (0.0..=1.0).contains(x)));
            net.greedy(&state, &mut greedy);
            let action = policy.decide(&book);
            let levels: Vec<usize> = action.levels().iter().map(|&l| l as usize).collect();
            assert_eq!(levels, greedy, "{usvs} USVs, auction {auctions}");
            m.close_auction(&action);
            auctions += 1;
        }
        assert!(auctions > 1);

        // Through the trainer's evaluation, as `robocluster evaluate --method bdq` runs it.
        let decider = Method::Bdq
            .build(Source {
                model: Some(&model),
                action: None,
            })
            .unwrap();
        let rows = run_missions(&settings, &decider.runner(false).unwrap(), 3, 1, None).unwrap();
        let s = summarize(&rows);
        assert_eq!(s.missions, 3);
        assert!(rows.iter().all(|r| r.iterations > 0));
    }
}
