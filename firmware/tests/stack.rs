//! The model never lives on the stack, and what does fits a small one: loading the reference
//! network and running it both work on a thread with a 32 KiB stack (debug and release, host
//! and aarch64). `docs/firmware.md` breaks the figure down from the release frame sizes
//! (forward about 2 KiB, load about 18 KiB).

mod common;

use robocluster_firmware::{Model, Scratch};
use robocluster_shared::action::SUB_ACTIONS;

#[test]
fn load_and_forward_fit_in_a_32_kib_stack() {
    let file = common::random_int8_net(5, 64, &[512, 256], 128, 128, &SUB_ACTIONS)
        .encode()
        .unwrap();
    let mut model = Box::new(Model::new());
    let mut scratch = Box::new(Scratch::new());
    let state = vec![0.5f32; 64];
    let action = std::thread::Builder::new()
        .stack_size(32 * 1024)
        .spawn(move || {
            model.load_into(&file).unwrap();
            let d = model.forward(&state, &mut scratch).unwrap();
            d.action().unwrap()
        })
        .unwrap()
        .join()
        .unwrap();
    assert_eq!(action.levels().len(), 7);
}
