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

pub use config::{AgentDecoder, EvalConfig, ModelConfig, TrainConfig};
pub use rssm::{EncoderKind, InputDims, Rssm, RssmShape};
pub use snapshot::{Snapshot, SnapshotError};

use crate::env::{EnvConfig, EnvError, EnvKind, make_env};
use crate::field_error::ConfigError;

/// The world model's input sizes for an environment: observation shape, actions, reward
/// categories, and the encoder kind (`model.encoder`, or by default MLP for FrozenLake's binary
/// planes and conv for TileWorld's RGB view).
pub fn input_dims(env: &EnvConfig, model: &ModelConfig) -> Result<InputDims, EnvError> {
    let e = make_env(env, 0, 0)?;
    Ok(InputDims {
        obs_shape: e.obs_shape(),
        num_actions: e.num_actions(),
        reward_cats: e.num_categories(),
        encoder: encoder_kind(env.kind, model),
    })
}

/// The encoder kind of `model` for an environment: `model.encoder`, or by default MLP for
/// FrozenLake's binary planes and conv for TileWorld's RGB view.
pub fn encoder_kind(env: EnvKind, model: &ModelConfig) -> EncoderKind {
    model.encoder.unwrap_or(match env {
        EnvKind::FrozenLake => EncoderKind::Mlp,
        EnvKind::TileWorld => EncoderKind::Conv,
    })
}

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ExperimentConfig;

    fn cfg(extra: &str) -> Result<ExperimentConfig, crate::config::LoadError> {
        let text = format!(
            "name = \"m\"\n[env]\nkind = \"frozen_lake\"\n[env.frozen_lake]\nsize = 16\n[model]\n{extra}\n"
        );
        ExperimentConfig::from_toml_str(&text, "test", &[])
    }

    #[test]
    fn the_encoder_follows_the_environment_unless_the_config_names_one() {
        let c = cfg("").unwrap();
        let d = input_dims(&c.env, &c.model).unwrap();
        assert_eq!((d.encoder, d.obs_shape), (EncoderKind::Mlp, [5, 16, 16]));
        let c = cfg("encoder = \"conv\"").unwrap();
        let d = input_dims(&c.env, &c.model).unwrap();
        assert_eq!(d.encoder, EncoderKind::Conv);
        d.validate().unwrap();
        let mut tw = c.env.clone();
        tw.kind = crate::env::EnvKind::TileWorld;
        let mlp = ModelConfig {
            encoder: Some(EncoderKind::Mlp),
            ..ModelConfig::default()
        };
        assert_eq!(input_dims(&tw, &mlp).unwrap().encoder, EncoderKind::Mlp);
        assert!(cfg("encoder = \"cnn\"").is_err());
    }

    #[test]
    fn an_absent_encoder_leaves_the_serialised_model_config_as_before() {
        // Snapshot names hash the serialised config: a config without `encoder` keeps its name.
        let text = serde_json::to_string(&ModelConfig::default()).unwrap();
        assert!(!text.contains("encoder"), "{text}");
        let conv = ModelConfig {
            encoder: Some(EncoderKind::Conv),
            ..ModelConfig::default()
        };
        assert!(
            serde_json::to_string(&conv)
                .unwrap()
                .contains("\"encoder\":\"conv\"")
        );
    }
}
