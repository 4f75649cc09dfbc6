//! Planning models an actor builds from the learner's snapshot, chosen by the run's
//! [`ModelKind`].
//!
//! - [`ModelKind::Snapshot`]: [`load_planning_model`] turns the trained world model's snapshot
//!   into the fast batched inference.
//! - [`ModelKind::Tabular`]: [`LakeTabular`], the tabular grid model of the run's fixed FrozenLake
//!   map, wired to FrozenLake observations; needs no training (tests, debugging).

use burn::tensor::Device;
use pepper_shared::config::{Backend, ExperimentConfig};
use pepper_shared::env::{EnvConfig, EnvKind, make_env};
use pepper_shared::infer::fast::FastModel;
use pepper_shared::infer::tabular::{TabularError, TabularModel};
use pepper_shared::infer::{Belief, Dims, Imagination, ImaginedStep, Observed, Rollouts};
use pepper_shared::model::{EncoderKind, InputDims, ModelConfig, Snapshot};
use pepper_shared::protocol::ModelSnapshot;
use pepper_shared::runtime::ModelKind;
use rand_chacha::ChaCha8Rng;

/// FrozenLake observation plane holding the agent (planes: frozen, hole, sub-goal, goal, agent).
const AGENT_PLANE: usize = 4;

/// [`TabularModel`] of a FrozenLake map that reads the agent plane of FrozenLake observations.
///
/// Latent state = the agent's cell (`V = 1`, `K = W*H`), reward categories = tile categories.
#[derive(Debug, Clone)]
pub struct LakeTabular {
    inner: TabularModel,
}

impl LakeTabular {
    /// The tabular model of `rows` (`S F H U G` letters).
    pub fn from_map(rows: &[&str]) -> Result<Self, TabularError> {
        Ok(Self {
            inner: TabularModel::from_map(rows)?,
        })
    }

    /// The tabular model of the config's fixed FrozenLake map (`env.frozen_lake.map`).
    pub fn from_config(cfg: &ExperimentConfig) -> Result<Self, String> {
        Ok(Self {
            inner: TabularModel::from_env(&cfg.env)?,
        })
    }

    /// The wrapped tabular model.
    pub fn inner(&self) -> &TabularModel {
        &self.inner
    }
}

impl Imagination for LakeTabular {
    fn dims(&self) -> Dims {
        self.inner.dims()
    }

    /// `obs`: `[5 * W*H]` FrozenLake planes; the agent plane (plane 4) is passed on.
    fn observe(
        &self,
        belief: &mut Belief,
        prev_action: Option<usize>,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
    ) -> Observed {
        let cells = self.inner.cells();
        let plane = obs
            .get(AGENT_PLANE * cells..(AGENT_PLANE + 1) * cells)
            .unwrap_or(obs);
        self.inner.observe(belief, prev_action, plane, rng)
    }

    fn begin(&self, belief: &Belief, n: usize) -> Rollouts {
        self.inner.begin(belief, n)
    }

    fn step(
        &self,
        r: &mut Rollouts,
        actions: &[usize],
        rng: &mut ChaCha8Rng,
        out: &mut ImaginedStep,
    ) {
        self.inner.step(r, actions, rng, out)
    }
}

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
    let input = input_dims(&cfg.env)?;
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
        ModelKind::Tabular => Ok(Box::new(LakeTabular::from_config(cfg)?)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(map: Option<&str>) -> ExperimentConfig {
        let map = map.map_or(String::new(), |m| format!("map = [{m}]"));
        let text = format!(
            "name = \"m\"\n[env]\nkind = \"frozen_lake\"\n[env.frozen_lake]\nsize = 4\n{map}\n"
        );
        ExperimentConfig::from_toml_str(&text, "test", &[]).unwrap()
    }

    #[test]
    fn tabular_model_follows_the_config_map() {
        let c = cfg(Some("\"SFFF\", \"FHFH\", \"FFFH\", \"HFFG\""));
        let m = planning_model(ModelKind::Tabular, &ModelSnapshot::new(1, vec![1u8]), &c).unwrap();
        let d = m.dims();
        assert_eq!((d.latent_vars, d.latent_classes, d.reward_cats), (1, 16, 4));
        assert!(LakeTabular::from_config(&cfg(None)).is_err());
    }

    #[test]
    fn observe_reads_the_agent_plane() {
        let m = LakeTabular::from_map(&["SF", "FG"]).unwrap();
        // Planes of 4 cells each; the agent stands on cell 3.
        let mut obs = vec![0f32; 5 * 4];
        obs[4 * 4 + 3] = 1.0;
        obs[0] = 1.0; // the frozen plane must be ignored
        let mut belief = Belief {
            h: vec![],
            s: vec![0],
        };
        let mut rng = pepper_shared::rng::stream(1, 0, 0, pepper_shared::rng::Purpose::Latent);
        let o = m.observe(&mut belief, None, &obs, &mut rng);
        assert_eq!(o.post_sample, vec![3]);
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
