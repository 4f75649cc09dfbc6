//! From a config and a snapshot to the model the planner uses.
//!
//! The world model's input sizes come from the environment ([`input_dims`]); the planner's model
//! is the fast batched inference over the snapshot's weights ([`FastModel`]) for MLP models
//! (FrozenLake) and burn's own forward ([`BurnModel`]) for convolutional ones (TileWorld).

use burn::tensor::Device;
use pepper_learner::store::PrefDims;
use pepper_shared::config::{Backend, ExperimentConfig};
use pepper_shared::env::{EnvConfig, EnvKind, make_env};
use pepper_shared::infer::burn_ref::BurnModel;
use pepper_shared::infer::fast::FastModel;
use pepper_shared::infer::{Dims, Imagination};
use pepper_shared::model::{EncoderKind, InputDims, ModelConfig, Snapshot};
use pepper_shared::protocol::ModelSnapshot;

/// The world model's input sizes for an environment: observation shape, actions, categories and
/// the encoder kind (MLP for FrozenLake's binary map, convolutional for TileWorld's RGB view).
pub fn input_dims(env: &EnvConfig) -> Result<InputDims, String> {
    let e = make_env(env, 0, 0).map_err(|e| e.to_string())?;
    Ok(InputDims {
        obs_shape: e.obs_shape(),
        num_actions: e.num_actions(),
        reward_cats: e.num_categories(),
        encoder: match env.kind {
            EnvKind::FrozenLake => EncoderKind::Mlp,
            EnvKind::TileWorld => EncoderKind::Conv,
        },
    })
}

/// The planner's view of a model's sizes.
pub fn planning_dims(model: &ModelConfig, input: &InputDims) -> Dims {
    Dims {
        latent_vars: model.latent_vars,
        latent_classes: model.latent_classes,
        deter: model.deter,
        obs_len: input.obs_len(),
        num_actions: input.num_actions,
        reward_cats: input.reward_cats,
        ensemble: model.ensemble,
        embed: model.embed,
    }
}

/// Sizes of the preferences the learner keeps for `cfg`.
pub fn pref_dims(cfg: &ExperimentConfig) -> Result<PrefDims, String> {
    let input = input_dims(&cfg.env)?;
    Ok(PrefDims {
        reward_cats: input.reward_cats,
        latent_vars: cfg.model.latent_vars,
        latent_classes: cfg.model.latent_classes,
    })
}

/// The burn device of the configured backend.
pub fn device(backend: Backend) -> Result<Device, String> {
    match backend {
        Backend::Flex => Ok(Device::flex()),
        #[cfg(feature = "ndarray")]
        Backend::Ndarray => Ok(Device::ndarray()),
        #[cfg(not(feature = "ndarray"))]
        Backend::Ndarray => Err(
            "runtime.backend = \"ndarray\" needs a build with `--features ndarray`; allowed here: \"flex\""
                .into(),
        ),
    }
}

/// Decodes a snapshot (checksum, format and config hash checked) into the planning model.
pub fn load_planning_model(
    snap: &ModelSnapshot,
    cfg: &ExperimentConfig,
) -> Result<Box<dyn Imagination>, String> {
    let input = input_dims(&cfg.env)?;
    let dev = device(cfg.runtime.backend)?;
    let rssm = Snapshot::decode(&snap.bytes, &cfg.model, input, &dev).map_err(|e| e.to_string())?;
    let dims = planning_dims(&cfg.model, &input);
    match input.encoder {
        EncoderKind::Mlp => Ok(Box::new(
            FastModel::from_rssm(&rssm, &cfg.model, dims).map_err(|e| e.to_string())?,
        )),
        EncoderKind::Conv => Ok(Box::new(BurnModel::new(rssm, dev))),
    }
}
