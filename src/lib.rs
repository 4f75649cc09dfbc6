//! Root package: owns the end-to-end tests in `tests/` and the helpers they share.
//!
//! # Layout
//! - [`testing`]: small configs and a tabular planning model wired to FrozenLake observations.

pub mod testing;
