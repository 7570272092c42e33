//! The qemu-user harness (std): filled in by the firmware work.
fn main() {}
