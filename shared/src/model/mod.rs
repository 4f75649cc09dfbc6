//! The RSSM world model in burn: architecture ([`rssm`]), configuration ([`config`]), losses
//! ([`loss`]) and snapshot bytes ([`snapshot`]).
//!
//! Dims used throughout: B batch, T sequence length, V latent variables, K classes, S = V*K,
//! Hd deterministic (GRU) size, Hh hidden, E embedding, A actions, C reward categories,
//! O observation length, M ensemble members.

pub mod config;
pub mod loss;
pub mod rssm;
pub mod snapshot;

pub use config::{EvalConfig, ModelConfig, TrainConfig};
pub use rssm::{EncoderKind, InputDims, Rssm, RssmShape};
pub use snapshot::{Snapshot, SnapshotError};

use crate::config::ConfigError;

/// Errors of building, running or loading a world model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The model configuration is invalid.
    #[error(transparent)]
    Config(ConfigError),
    /// The input sizes cannot be modelled.
    #[error("bad model input sizes: {0}")]
    Dims(String),
}
