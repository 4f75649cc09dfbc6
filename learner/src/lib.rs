//! The learner: world-model training, the preference store, checkpoints.
//!
//! # Layout
//! - [`collect`]: random-policy episodes and sequence replay for world-model training.
//! - [`train`]: the ELBO training loop of the RSSM world model.
//! - [`quality`]: the world model's quality report on held-out episodes, with figures.
//! - [`store`]: every agent's Dirichlet preferences, applied exactly once per episode, with
//!   per-agent records and atomic checkpoints in the run directory.
//! - [`gather`]: the collection phase of a distributed training run's learner (collected
//!   episodes in, acknowledgements and heartbeats out); the training itself is the coordinator's.
//! - [`role`]: the learner's message loop (publish snapshot and preferences, apply histories).
//! - [`process`]: the learner as a process of its own (arguments, tracing, transport, signals).

pub mod collect;
pub mod gather;
pub mod process;
pub mod quality;
pub mod role;
pub mod store;
pub mod train;
