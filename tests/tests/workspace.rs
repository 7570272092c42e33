//! The crates link together: the trainer, the firmware and the shared model agree on the
//! action grid.
use robocluster_shared::action::{JOINT_ACTIONS, SUB_ACTIONS};

#[test]
fn action_grid_is_shared() {
    assert_eq!(SUB_ACTIONS.iter().product::<usize>(), JOINT_ACTIONS);
}
