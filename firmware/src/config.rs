//! The firmware's capacities, in one place (smoltcp's `config`): the largest network a
//! [`crate::Model`] holds, fixed at compile time. `format` checks a file against them, `model`
//! sizes its buffers by them, the x86-64 `simd` module its tiles; none of them imports
//! another for these numbers. `model` re-exports them (`model::MAX_INPUTS`, ...), where
//! `docs/firmware.md` ("Capacities and RAM") lists them with what they bound.

/// Largest input (state) vector.
pub const MAX_INPUTS: usize = 128;
/// Largest width of a trunk layer.
pub const MAX_WIDTH: usize = 512;
/// Most trunk layers.
pub const MAX_TRUNK_LAYERS: usize = 3;
/// Largest hidden width of the value head and of a branch.
pub const MAX_HIDDEN: usize = 128;
/// Most branches (action dimensions).
pub const MAX_BRANCHES: usize = 8;
/// Most sub-actions of a branch.
pub const MAX_SUB_ACTIONS: usize = 16;
/// Size of the weight pool: int8 weights of the whole network (512 KiB).
pub const MAX_WEIGHTS: usize = 512 * 1024;
/// Output channels of the largest network the per-dimension limits allow: the size of the
/// bias, multiplier and shift pools.
pub const MAX_CHANNELS: usize =
    MAX_TRUNK_LAYERS * MAX_WIDTH + MAX_HIDDEN + 1 + MAX_BRANCHES * (MAX_HIDDEN + MAX_SUB_ACTIONS);
/// Layers of the largest network: the trunk, then two per head.
pub const MAX_LAYERS: usize = MAX_TRUNK_LAYERS + 2 + 2 * MAX_BRANCHES;
