//! Planning models an actor builds from the learner's snapshot, chosen by the run's
//! [`ModelKind`].
//!
//! - [`ModelKind::Snapshot`]: [`load_planning_model`] turns the trained world model's snapshot
//!   into the fast batched inference.
//! - [`ModelKind::Tabular`]: [`TabularModel::from_env`], a perfect model of FrozenLake that reads
//!   the agent's cell and the current map from each observation; needs no training (tests, and
//!   runs that separate preference learning from world-model learning).

use burn::tensor::Device;
use pepper_shared::config::{Backend, ExperimentConfig};
use pepper_shared::infer::fast::FastModel;
use pepper_shared::infer::tabular::TabularModel;
use pepper_shared::infer::{Dims, Imagination};
use pepper_shared::model::{InputDims, ModelConfig, Snapshot, input_dims};
use pepper_shared::protocol::ModelSnapshot;
use pepper_shared::runtime::ModelKind;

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

/// Builds the planning model from a trained world model's snapshot bytes and the run's config
/// (which fixes the architecture and the environment's dimensions): the snapshot's checksum,
/// format and config hash are checked, then the weights go into the fast batched inference (MLP
/// encoder/decoder for FrozenLake, convolutional for TileWorld).
pub fn load_planning_model(
    snapshot: &ModelSnapshot,
    cfg: &ExperimentConfig,
) -> Result<Box<dyn Imagination>, String> {
    let input = input_dims(&cfg.env, &cfg.model).map_err(|e| e.to_string())?;
    let dev = device(cfg.runtime.backend)?;
    let rssm =
        Snapshot::decode(&snapshot.bytes, &cfg.model, input, &dev).map_err(|e| e.to_string())?;
    let dims = planning_dims(&cfg.model, &input);
    Ok(Box::new(
        FastModel::from_rssm(&rssm, &cfg.model, dims).map_err(|e| e.to_string())?,
    ))
}

/// The planning model of a run of kind `kind` for `snapshot`.
pub fn planning_model(
    kind: ModelKind,
    snapshot: &ModelSnapshot,
    cfg: &ExperimentConfig,
) -> Result<Box<dyn Imagination>, String> {
    match kind {
        ModelKind::Snapshot => load_planning_model(snapshot, cfg),
        ModelKind::Tabular => Ok(Box::new(TabularModel::from_env(&cfg.env)?)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pepper_shared::infer::Belief;

    fn cfg(map: Option<&str>) -> ExperimentConfig {
        let map = map.map_or(String::new(), |m| format!("map = [{m}]"));
        let text = format!(
            "name = \"m\"\n[env]\nkind = \"frozen_lake\"\n[env.frozen_lake]\nsize = 4\n{map}\n"
        );
        ExperimentConfig::from_toml_str(&text, "test", &[]).unwrap()
    }

    #[test]
    fn the_tabular_model_is_sized_by_the_lake_with_or_without_a_fixed_map() {
        for c in [
            cfg(Some("\"SFFF\", \"FHFH\", \"FFFH\", \"HFFG\"")),
            cfg(None),
        ] {
            let m =
                planning_model(ModelKind::Tabular, &ModelSnapshot::new(1, vec![1u8]), &c).unwrap();
            let d = m.dims();
            assert_eq!((d.latent_vars, d.latent_classes, d.reward_cats), (1, 16, 4));
            assert_eq!((d.deter, d.obs_len), (16, 80));
        }
    }

    #[test]
    fn the_tabular_model_reads_the_agent_and_the_tiles_of_real_observations() {
        // A volatile random 4x4 lake: after every step the belief holds the agent's cell and
        // the category of every tile of the map on display, also across map changes.
        let mut c = cfg(None);
        c.env.volatility_every = 2;
        let m = planning_model(ModelKind::Tabular, &ModelSnapshot::new(1, vec![1u8]), &c).unwrap();
        let mut env = pepper_shared::env::make_env(&c.env, 3, 0).unwrap();
        let mut belief = Belief::initial(&m.dims());
        let mut rng = pepper_shared::rng::stream(1, 0, 0, pepper_shared::rng::Purpose::Latent);
        let mut step = env.reset(0);
        let mut prev = None;
        let mut changes = 0;
        for t in 0..12 {
            m.observe(&mut belief, prev, &step.obs, &mut rng);
            let cell = step.position[1] as usize * 4 + step.position[0] as usize;
            assert_eq!(belief.s, vec![cell as u16], "step {t}");
            assert_eq!(belief.h[cell] as usize, step.category, "step {t}");
            for (i, &cat) in belief.h.iter().enumerate() {
                assert_eq!(step.obs[cat as usize * 16 + i], 1.0, "step {t} cell {i}");
            }
            let a = t % 4;
            prev = Some(a);
            step = env.step(a);
            changes += usize::from(step.map_changed);
        }
        assert!(changes >= 4, "the lake changed {changes} times");
    }

    #[test]
    fn snapshot_models_are_not_wired_yet() {
        let c = cfg(Some("\"SF\", \"FG\""));
        assert!(
            planning_model(
                ModelKind::Snapshot,
                &ModelSnapshot::new(1, vec![0u8; 3]),
                &c
            )
            .is_err()
        );
    }
}
