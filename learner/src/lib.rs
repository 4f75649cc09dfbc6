//! The learner: world-model training, the preference store, checkpoints.
//!
//! # Layout
//! - [`store`]: every agent's Dirichlet preferences, applied exactly once per episode, with
//!   per-agent records and atomic checkpoints in the run directory.
//! - [`role`]: the learner's message loop (publish snapshot and preferences, apply histories).
//! - [`process`]: the learner as a process of its own (arguments, tracing, transport, signals).

pub mod process;
pub mod role;
pub mod store;
