//! The learner: world-model training, the preference store, checkpoints.
//!
//! # Layout
//! - [`store`]: every agent's Dirichlet preferences, applied exactly once per episode, with
//!   per-agent records and atomic checkpoints in the run directory.

// `store` is wired in once the protocol module lands.
