//! The learner: world-model training, preference store, checkpoints.
//!
//! # Layout
//! - [`collect`]: random-policy episodes and sequence replay for world-model training.
//! - [`train`]: the ELBO training loop of the RSSM world model.
//! - [`quality`]: the world model's quality report on held-out episodes, with figures.

pub mod collect;
pub mod quality;
pub mod train;
