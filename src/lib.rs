//! Root package: owns the end-to-end tests in `tests/`, the helpers they share and the
//! `pepper-testkit` binary (the `pepper` command line plus the test tools).
//!
//! # Layout
//! - [`testing`]: small configs, a tabular planning model wired to FrozenLake observations, and
//!   handles on runs of real processes.
//! - [`hold`]: a hold of the learner (`--hold-after`; a planning or a training learner) for a
//!   well-defined mid-point of a run.
//! - [`rogue`]: a hostile process (forged and corrupt messages on a running run's services).
//! - `src/bin/pepper-testkit.rs`: `processes`, `rogue`, the held learner role, and every
//!   `pepper` command.

pub mod hold;
pub mod rogue;
pub mod testing;
