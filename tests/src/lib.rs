//! End-to-end tests across robocluster's crates live in `tests/tests/`.
