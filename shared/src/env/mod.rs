//! Environments: FrozenLake (gymnasium semantics plus sub-goals and volatility) and TileWorld (a
//! first-person room of coloured floor tiles rendered by a software ray caster), behind one
//! [`Environment`] trait, plus their PNG renderers in [`render`].
//!
//! Neither environment gives a reward or terminates: the agent observes an image and the category
//! of the tile it stands on, and the caller decides the episode length. Every random draw comes
//! from [`crate::rng::stream`] with purpose [`Purpose::Map`](crate::rng::Purpose::Map) (maps) or
//! [`Purpose::Dynamics`](crate::rng::Purpose::Dynamics) (start poses, slippery moves), so the
//! same `(config, run_seed, agent, episode, actions)` always gives the same trajectory.

pub mod frozen_lake;
pub mod maps;
pub mod render;
pub mod tile_world;

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::field_error::ConfigError;

pub use frozen_lake::{FrozenLake, FrozenLakeConfig};
pub use maps::{LakeMap, MapError, Tile};
pub use tile_world::{Floor, FloorMap, Pose, TileWorld, TileWorldConfig, colour_shares};

/// The episode index used for an agent's base (original) map stream.
pub const BASE_MAP_EPISODE: u64 = u64::MAX;

/// An environment as the actor sees it.
pub trait Environment: Send {
    /// Number of discrete actions.
    fn num_actions(&self) -> usize;
    /// Observation shape `[C, H, W]`.
    fn obs_shape(&self) -> [usize; 3];
    /// Number of tile categories (FrozenLake 4, TileWorld 3).
    fn num_categories(&self) -> usize;
    /// Starts episode `episode`; deterministic from `(run_seed, agent, episode)`.
    fn reset(&mut self, episode: u64) -> Step;
    /// Applies `action`. An action outside `0..num_actions()` leaves the state unchanged except
    /// that the step is counted (volatility still runs).
    fn step(&mut self, action: usize) -> Step;
}

/// What the agent gets back from [`Environment::reset`] and [`Environment::step`]; everything
/// describes the state after the step (after any map replacement).
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Observation, `C*H*W` values in CHW layout, each in `[0, 1]`.
    pub obs: Vec<f32>,
    /// Category of the tile under the agent.
    pub category: usize,
    /// FrozenLake `(col, row)` grid position; TileWorld `(x, z)` in tile units.
    pub position: [f32; 2],
    /// The map was replaced at this step (never at reset).
    pub map_changed: bool,
    /// Gymnasium's task reward (FrozenLake: 1.0 when standing on G, else 0), for metrics only.
    pub task_reward: f32,
}

/// Which environment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvKind {
    /// The FrozenLake grid world.
    #[default]
    FrozenLake,
    /// The first-person TileWorld room.
    TileWorld,
}

impl EnvKind {
    /// The config spelling: `"frozen_lake"` or `"tile_world"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::FrozenLake => "frozen_lake",
            Self::TileWorld => "tile_world",
        }
    }

    /// Names of the tile categories, indexed by category.
    pub fn category_names(self) -> &'static [&'static str] {
        match self {
            Self::FrozenLake => &frozen_lake::CATEGORY_NAMES,
            Self::TileWorld => &tile_world::CATEGORY_NAMES,
        }
    }

    /// Name of `category`, or `"unknown"` when out of range.
    pub fn category_name(self, category: usize) -> &'static str {
        self.category_names()
            .get(category)
            .copied()
            .unwrap_or("unknown")
    }
}

impl fmt::Display for EnvKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for EnvKind {
    type Err = ConfigError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "frozen_lake" => Ok(Self::FrozenLake),
            "tile_world" => Ok(Self::TileWorld),
            other => Err(ConfigError::new(
                "env.kind",
                format!("{other:?}"),
                "\"frozen_lake\" or \"tile_world\"",
            )),
        }
    }
}

/// The `[env]` section of an experiment config.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Which environment.
    pub kind: EnvKind,
    /// Volatility period K in steps: FrozenLake replaces its map, TileWorld toggles its floor,
    /// at steps K, 2K, ... of each episode; 0 = static.
    pub volatility_every: u32,
    /// Start each episode at a random frozen tile / random pose; default: true iff volatile.
    pub random_start: Option<bool>,
    /// FrozenLake parameters.
    pub frozen_lake: FrozenLakeConfig,
    /// TileWorld parameters.
    pub tile_world: TileWorldConfig,
}

impl EnvConfig {
    /// Whether episodes start at a random position: `random_start`, else `volatility_every > 0`.
    pub fn random_start(&self) -> bool {
        self.random_start.unwrap_or(self.volatility_every > 0)
    }

    /// Checks both sub-tables; fields are named `env.frozen_lake.size` etc.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.frozen_lake.validate()?;
        self.tile_world.validate()
    }
}

/// Why an environment could not be built.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// A config field is out of range.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A map could not be read, parsed or generated.
    #[error(transparent)]
    Map(#[from] MapError),
}

/// Static facts about an environment, as [`Environment`] reports them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EnvSpec {
    /// Which environment.
    pub kind: EnvKind,
    /// Number of discrete actions.
    pub num_actions: usize,
    /// Observation shape `[C, H, W]`.
    pub obs_shape: [usize; 3],
    /// Number of tile categories.
    pub num_categories: usize,
}

impl EnvSpec {
    /// Observation length `C*H*W`.
    pub fn obs_len(&self) -> usize {
        self.obs_shape.iter().product()
    }
}

/// Builds the environment of `cfg` for `agent` of the run seeded `run_seed`. The config is
/// validated first; the environment starts in the state of `reset(0)`.
pub fn make_env(
    cfg: &EnvConfig,
    run_seed: u64,
    agent: u64,
) -> Result<Box<dyn Environment>, EnvError> {
    Ok(match cfg.kind {
        EnvKind::FrozenLake => Box::new(FrozenLake::new(cfg, run_seed, agent)?),
        EnvKind::TileWorld => Box::new(TileWorld::new(cfg, run_seed, agent)?),
    })
}

/// The [`EnvSpec`] of `cfg` (builds the environment once, for agent 0 of run seed 0; map files
/// are read).
pub fn env_spec(cfg: &EnvConfig) -> Result<EnvSpec, EnvError> {
    let env = make_env(cfg, 0, 0)?;
    Ok(EnvSpec {
        kind: cfg.kind,
        num_actions: env.num_actions(),
        obs_shape: env.obs_shape(),
        num_categories: env.num_categories(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_parses_from_toml_and_rejects_unknown_fields() {
        let cfg: EnvConfig = toml::from_str(
            r#"
            kind = "tile_world"
            volatility_every = 10
            [tile_world]
            room = 6
            "#,
        )
        .unwrap();
        assert_eq!(cfg.kind, EnvKind::TileWorld);
        assert_eq!(cfg.tile_world.room, 6);
        assert!(cfg.random_start());
        assert_eq!(cfg.frozen_lake, FrozenLakeConfig::default());
        assert!(toml::from_str::<EnvConfig>("kind = \"maze\"").is_err());
        assert!(toml::from_str::<EnvConfig>("volatility = 3").is_err());
        assert!(toml::from_str::<EnvConfig>("[frozen_lake]\nsizes = 3").is_err());
        let fixed: EnvConfig =
            toml::from_str("volatility_every = 5\nrandom_start = false").unwrap();
        assert!(!fixed.random_start());
        assert!(!EnvConfig::default().random_start());
    }

    #[test]
    fn kinds_spell_and_name_categories() {
        assert_eq!("tile_world".parse::<EnvKind>().unwrap(), EnvKind::TileWorld);
        assert_eq!(
            "maze".parse::<EnvKind>().unwrap_err().field,
            "env.kind".to_string()
        );
        assert_eq!(EnvKind::FrozenLake.category_name(0), "frozen");
        assert_eq!(EnvKind::FrozenLake.category_name(2), "sub_goal");
        assert_eq!(EnvKind::TileWorld.category_name(2), "green");
        assert_eq!(EnvKind::TileWorld.category_name(9), "unknown");
    }

    #[test]
    fn make_env_reports_specs() {
        let mut cfg = EnvConfig::default();
        let spec = env_spec(&cfg).unwrap();
        assert_eq!(spec.obs_shape, [5, 16, 16]);
        assert_eq!((spec.num_actions, spec.num_categories), (4, 4));
        cfg.kind = EnvKind::TileWorld;
        let spec = env_spec(&cfg).unwrap();
        assert_eq!(spec.obs_shape, [3, 32, 32]);
        assert_eq!(spec.obs_len(), 3072);
        assert_eq!((spec.num_actions, spec.num_categories), (3, 3));
        cfg.frozen_lake.size = 1;
        cfg.kind = EnvKind::FrozenLake;
        assert!(matches!(make_env(&cfg, 0, 0), Err(EnvError::Config(_))));
    }
}
