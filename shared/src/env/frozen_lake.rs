//! FrozenLake: gymnasium's grid world with sub-goal tiles, no reward, no termination, optional
//! slippery dynamics and volatile maps.
//!
//! Observation: 5 binary planes `[5, rows, cols]` in order frozen (S counts as frozen), hole,
//! sub-goal, goal, agent. Actions LEFT=0 DOWN=1 RIGHT=2 UP=3 (rows increase downward); a move
//! into the border leaves the agent in place.

use std::path::PathBuf;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::maps::{LakeMap, MAX_MAP_SIDE, Tile};
use super::{BASE_MAP_EPISODE, EnvConfig, EnvError, Environment, Step};
use crate::field_error::ConfigError;
use crate::rng::{Purpose, stream};

/// Action LEFT (column - 1).
pub const LEFT: usize = 0;
/// Action DOWN (row + 1).
pub const DOWN: usize = 1;
/// Action RIGHT (column + 1).
pub const RIGHT: usize = 2;
/// Action UP (row - 1).
pub const UP: usize = 3;
/// Number of actions.
pub const NUM_ACTIONS: usize = 4;
/// Number of observation planes.
pub const NUM_PLANES: usize = 5;
/// Number of tile categories.
pub const NUM_CATEGORIES: usize = 4;
/// Category names, indexed by category.
pub const CATEGORY_NAMES: [&str; NUM_CATEGORIES] = ["frozen", "hole", "sub_goal", "goal"];

/// The `[env.frozen_lake]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FrozenLakeConfig {
    /// Side of generated square maps (2..=64).
    pub size: usize,
    /// Probability that a generated tile is frozen, in (0, 1].
    pub frozen_prob: f64,
    /// Number of sub-goal tiles placed on generated maps.
    pub subgoals: usize,
    /// Gymnasium's slippery dynamics: the intended move with probability 1/3, each perpendicular
    /// move with probability 1/3.
    pub slippery: bool,
    /// Base map as gymnasium-style rows (`S F H G U`); overrides generation.
    pub map: Option<Vec<String>>,
    /// Base map file, one row per line; overrides generation.
    pub map_file: Option<PathBuf>,
    /// Seed of a generated base map shared by every agent; without it each agent generates its
    /// own base map from its stream.
    pub map_seed: Option<u64>,
}

impl Default for FrozenLakeConfig {
    fn default() -> Self {
        Self {
            size: 16,
            frozen_prob: 0.8,
            subgoals: 2,
            slippery: false,
            map: None,
            map_file: None,
            map_seed: None,
        }
    }
}

impl FrozenLakeConfig {
    /// Checks ranges; fields are named `env.frozen_lake.*`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(2..=MAX_MAP_SIDE).contains(&self.size) {
            return Err(ConfigError::new(
                "env.frozen_lake.size",
                self.size,
                format!("2..={MAX_MAP_SIDE}"),
            ));
        }
        if !(self.frozen_prob > 0.0 && self.frozen_prob <= 1.0) {
            return Err(ConfigError::new(
                "env.frozen_lake.frozen_prob",
                self.frozen_prob,
                "(0, 1]",
            ));
        }
        let room = self.size * self.size - 2;
        if self.subgoals > room {
            return Err(ConfigError::new(
                "env.frozen_lake.subgoals",
                self.subgoals,
                format!(
                    "0..={room} (tiles of a {0}x{0} map other than S and G)",
                    self.size
                ),
            ));
        }
        if self.map.is_some() && self.map_file.is_some() {
            return Err(ConfigError::new(
                "env.frozen_lake.map_file",
                self.map_file
                    .as_ref()
                    .map_or(String::new(), |p| p.display().to_string()),
                "unset when env.frozen_lake.map is given (one base map source)",
            ));
        }
        Ok(())
    }
}

/// The FrozenLake environment of one agent.
#[derive(Debug, Clone)]
pub struct FrozenLake {
    run_seed: u64,
    agent: u64,
    base: LakeMap,
    map: LakeMap,
    frozen_prob: f64,
    subgoals: usize,
    slippery: bool,
    volatility_every: u32,
    random_start: bool,
    row: usize,
    col: usize,
    t: u64,
    map_rng: ChaCha8Rng,
    dyn_rng: ChaCha8Rng,
}

impl FrozenLake {
    /// Builds agent `agent`'s FrozenLake from `cfg` (validated here). Base map: `map` rows, else
    /// `map_file`, else generated from `map_seed` (stream `(map_seed, 0, BASE_MAP_EPISODE, Map)`,
    /// the same for all agents), else from the agent's stream
    /// `(run_seed, agent, BASE_MAP_EPISODE, Map)`. Volatile replacement maps have the base map's
    /// dimensions. Starts in the state of `reset(0)`.
    pub fn new(cfg: &EnvConfig, run_seed: u64, agent: u64) -> Result<Self, EnvError> {
        let fl = &cfg.frozen_lake;
        fl.validate()?;
        let base = if let Some(rows) = &fl.map {
            LakeMap::parse(rows)?
        } else if let Some(path) = &fl.map_file {
            LakeMap::from_file(path)?
        } else {
            let mut rng = match fl.map_seed {
                Some(seed) => stream(seed, 0, BASE_MAP_EPISODE, Purpose::Map),
                None => stream(run_seed, agent, BASE_MAP_EPISODE, Purpose::Map),
            };
            LakeMap::generate(fl.size, fl.size, fl.frozen_prob, fl.subgoals, &mut rng)?
        };
        if cfg.volatility_every > 0 {
            // Fail now, not mid-episode, if replacement maps cannot be generated.
            let mut probe = stream(run_seed, agent, BASE_MAP_EPISODE, Purpose::Misc);
            LakeMap::generate(
                base.rows(),
                base.cols(),
                fl.frozen_prob,
                fl.subgoals,
                &mut probe,
            )?;
        }
        let mut env = Self {
            run_seed,
            agent,
            map: base.clone(),
            base,
            frozen_prob: fl.frozen_prob,
            subgoals: fl.subgoals,
            slippery: fl.slippery,
            volatility_every: cfg.volatility_every,
            random_start: cfg.random_start(),
            row: 0,
            col: 0,
            t: 0,
            map_rng: stream(run_seed, agent, 0, Purpose::Map),
            dyn_rng: stream(run_seed, agent, 0, Purpose::Dynamics),
        };
        env.reset(0);
        Ok(env)
    }

    /// The agent's base map (every episode starts from it).
    pub fn base_map(&self) -> &LakeMap {
        &self.base
    }

    /// The map in force now.
    pub fn map(&self) -> &LakeMap {
        &self.map
    }

    /// The agent's grid position `(row, col)`.
    pub fn cell(&self) -> (usize, usize) {
        (self.row, self.col)
    }

    /// Steps taken since the episode started.
    pub fn steps(&self) -> u64 {
        self.t
    }

    /// The deterministic move of `action` from (`row`, `col`) on a `rows x cols` map (gymnasium's
    /// `inc`): LEFT col-1, DOWN row+1, RIGHT col+1, UP row-1, clamped at the border; any other
    /// action stays.
    pub fn moved(
        rows: usize,
        cols: usize,
        row: usize,
        col: usize,
        action: usize,
    ) -> (usize, usize) {
        match action {
            LEFT => (row, col.saturating_sub(1)),
            DOWN => ((row + 1).min(rows.saturating_sub(1)), col),
            RIGHT => (row, (col + 1).min(cols.saturating_sub(1))),
            UP => (row.saturating_sub(1), col),
            _ => (row, col),
        }
    }

    /// The direction actually taken for `action`: itself, or when slippery one of
    /// `(a - 1) mod 4, a, (a + 1) mod 4` with probability 1/3 each (gymnasium).
    fn direction(&mut self, action: usize) -> usize {
        if self.slippery {
            let k = self.dyn_rng.random_range(0..3usize);
            (action + NUM_ACTIONS - 1 + k) % NUM_ACTIONS
        } else {
            action
        }
    }

    /// Observation planes `[5, rows, cols]`: frozen(+S), hole, sub-goal, goal, agent.
    fn observation(&self) -> Vec<f32> {
        let (rows, cols) = (self.map.rows(), self.map.cols());
        let plane = rows * cols;
        let mut obs = vec![0.0f32; NUM_PLANES * plane];
        for (i, t) in self.map.tiles().iter().enumerate() {
            obs[t.category() * plane + i] = 1.0;
        }
        obs[4 * plane + self.row * cols + self.col] = 1.0;
        obs
    }

    fn current_step(&self, map_changed: bool) -> Step {
        let tile = self.map.get(self.row, self.col).unwrap_or(Tile::Frozen);
        Step {
            obs: self.observation(),
            category: tile.category(),
            position: [self.col as f32, self.row as f32],
            map_changed,
            task_reward: if tile == Tile::Goal { 1.0 } else { 0.0 },
        }
    }
}

impl Environment for FrozenLake {
    fn num_actions(&self) -> usize {
        NUM_ACTIONS
    }

    fn obs_shape(&self) -> [usize; 3] {
        [NUM_PLANES, self.base.rows(), self.base.cols()]
    }

    fn num_categories(&self) -> usize {
        NUM_CATEGORIES
    }

    /// Restores the base map; the agent starts at S, or with `random_start` at a uniformly random
    /// frozen tile (S or F) of the base map drawn from the episode's Dynamics stream.
    fn reset(&mut self, episode: u64) -> Step {
        self.map_rng = stream(self.run_seed, self.agent, episode, Purpose::Map);
        self.dyn_rng = stream(self.run_seed, self.agent, episode, Purpose::Dynamics);
        self.map.clone_from(&self.base);
        self.t = 0;
        (self.row, self.col) = self.base.start();
        if self.random_start {
            let frozen = self.base.frozen_indices();
            if !frozen.is_empty() {
                let i = frozen[self.dyn_rng.random_range(0..frozen.len())];
                (self.row, self.col) = (i / self.base.cols(), i % self.base.cols());
            }
        }
        self.current_step(false)
    }

    /// Moves (slipping if configured), counts the step, and with `volatility_every = K > 0`
    /// replaces the map by a fresh random map when the step count reaches a multiple of K; the
    /// agent keeps its cell, even if it is now a hole.
    fn step(&mut self, action: usize) -> Step {
        if action < NUM_ACTIONS {
            let dir = self.direction(action);
            (self.row, self.col) =
                Self::moved(self.map.rows(), self.map.cols(), self.row, self.col, dir);
        } else {
            tracing::warn!(action, "FrozenLake: action out of range, agent stays");
        }
        self.t += 1;
        let k = u64::from(self.volatility_every);
        let mut changed = false;
        if k > 0 && self.t.is_multiple_of(k) {
            match LakeMap::generate(
                self.base.rows(),
                self.base.cols(),
                self.frozen_prob,
                self.subgoals,
                &mut self.map_rng,
            ) {
                Ok(m) => {
                    self.map = m;
                    changed = true;
                }
                Err(e) => tracing::error!(error = %e, "FrozenLake: keeping the current map"),
            }
        }
        self.current_step(changed)
    }
}

/// Shorthand used by tests and tools: a static FrozenLake on the given rows.
pub fn on_map(rows: &[&str]) -> Result<FrozenLake, EnvError> {
    let cfg = EnvConfig {
        frozen_lake: FrozenLakeConfig {
            map: Some(rows.iter().map(|r| r.to_string()).collect()),
            ..FrozenLakeConfig::default()
        },
        ..EnvConfig::default()
    };
    FrozenLake::new(&cfg, 0, 0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::maps::MapError;

    const MAP: [&str; 4] = ["SFFF", "FHUH", "FFFH", "HFFG"];

    fn volatile(k: u32) -> EnvConfig {
        EnvConfig {
            volatility_every: k,
            ..EnvConfig::default()
        }
    }

    fn at(env: &mut FrozenLake, row: usize, col: usize) {
        env.row = row;
        env.col = col;
    }

    #[test]
    fn every_action_at_every_border_stays_or_moves() {
        let mut env = on_map(&MAP).unwrap();
        let (n, m) = (4, 4);
        for row in 0..n {
            for col in 0..m {
                for a in 0..NUM_ACTIONS {
                    at(&mut env, row, col);
                    let s = env.step(a);
                    let (er, ec) = match a {
                        LEFT => (row, if col == 0 { 0 } else { col - 1 }),
                        DOWN => (if row == n - 1 { row } else { row + 1 }, col),
                        RIGHT => (row, if col == m - 1 { col } else { col + 1 }),
                        _ => (if row == 0 { 0 } else { row - 1 }, col),
                    };
                    assert_eq!(env.cell(), (er, ec), "from ({row},{col}) action {a}");
                    assert_eq!(s.position, [ec as f32, er as f32]);
                }
            }
        }
    }

    #[test]
    fn categories_of_holes_goal_and_subgoals() {
        let mut env = on_map(&MAP).unwrap();
        let s = env.reset(0);
        assert_eq!((s.category, s.position), (0, [0.0, 0.0]));
        assert!(!s.map_changed);
        // Down onto F (1,0), right onto the hole (1,1): no termination, category 1.
        assert_eq!(env.step(DOWN).category, 0);
        let s = env.step(RIGHT);
        assert_eq!((s.category, s.position), (1, [1.0, 1.0]));
        // Right again onto the sub-goal (1,2).
        let s = env.step(RIGHT);
        assert_eq!(
            (s.category, s.position, s.task_reward),
            (2, [2.0, 1.0], 0.0)
        );
        // Down, down, right: (2,2), (3,2), (3,3) = G.
        env.step(DOWN);
        env.step(DOWN);
        let s = env.step(RIGHT);
        assert_eq!(
            (s.category, s.position, s.task_reward),
            (3, [3.0, 3.0], 1.0)
        );
        // Pushing into the corner keeps the agent on G, still rewarded, never terminated.
        let s = env.step(RIGHT);
        assert_eq!((s.category, s.task_reward), (3, 1.0));
        let s = env.step(UP);
        assert_eq!((s.category, s.task_reward), (1, 0.0));
    }

    #[test]
    fn observation_planes_are_one_hot_tiles_plus_agent() {
        let mut env = on_map(&MAP).unwrap();
        env.reset(0);
        let s = env.step(RIGHT);
        assert_eq!(env.obs_shape(), [5, 4, 4]);
        assert_eq!(s.obs.len(), 80);
        let plane = |p: usize| &s.obs[p * 16..(p + 1) * 16];
        for (i, tile) in env.map().tiles().iter().enumerate() {
            for p in 0..4 {
                let want = if tile.category() == p { 1.0 } else { 0.0 };
                assert_eq!(plane(p)[i], want, "plane {p} tile {i}");
            }
        }
        assert_eq!(plane(0)[0], 1.0, "S counts as frozen");
        assert_eq!(plane(1)[5], 1.0);
        assert_eq!(plane(2)[6], 1.0);
        assert_eq!(plane(3)[15], 1.0);
        let agent: Vec<usize> = (0..16).filter(|&i| plane(4)[i] == 1.0).collect();
        assert_eq!(agent, vec![1]);
        assert!(s.obs.iter().all(|&v| v == 0.0 || v == 1.0));
    }

    #[test]
    fn invalid_actions_leave_the_agent_in_place() {
        let mut env = on_map(&MAP).unwrap();
        env.reset(0);
        env.step(RIGHT);
        let s = env.step(7);
        assert_eq!(s.position, [1.0, 0.0]);
        assert_eq!(env.steps(), 2);
    }

    #[test]
    fn slippery_moves_are_a_third_each() {
        let mut cfg = EnvConfig::default();
        let rows = ["SFFFF", "FFFFF", "FFFFF", "FFFFF", "FFFFG"];
        cfg.frozen_lake.map = Some(rows.iter().map(|r| r.to_string()).collect());
        cfg.frozen_lake.slippery = true;
        let mut env = FrozenLake::new(&cfg, 11, 3).unwrap();
        for action in 0..NUM_ACTIONS {
            let mut counts = [0usize; 4];
            let draws = 30_000;
            for _ in 0..draws {
                at(&mut env, 2, 2);
                env.step(action);
                let dir = match env.cell() {
                    (2, 1) => LEFT,
                    (3, 2) => DOWN,
                    (2, 3) => RIGHT,
                    (1, 2) => UP,
                    other => panic!("unexpected cell {other:?}"),
                };
                counts[dir] += 1;
            }
            let back = (action + 2) % 4;
            assert_eq!(counts[back], 0, "never the opposite direction");
            for d in [(action + 3) % 4, action, (action + 1) % 4] {
                let share = counts[d] as f64 / draws as f64;
                assert!(
                    (share - 1.0 / 3.0).abs() < 0.02,
                    "action {action} dir {d}: {share}"
                );
            }
        }
    }

    #[test]
    fn volatility_replaces_the_map_exactly_every_k_steps() {
        for k in [1u32, 3, 10] {
            let cfg = volatile(k);
            let mut env = FrozenLake::new(&cfg, 5, 1).unwrap();
            let start = env.reset(2);
            assert!(!start.map_changed);
            assert_eq!(env.map(), env.base_map());
            let mut prev = env.map().clone();
            for t in 1..=35u64 {
                let s = env.step((t % 4) as usize);
                let due = t.is_multiple_of(u64::from(k));
                assert_eq!(s.map_changed, due, "k {k} step {t}");
                if due {
                    assert_ne!(env.map(), &prev, "k {k} step {t}: a fresh map");
                    assert!(env.map().has_path_to_goal());
                } else {
                    assert_eq!(env.map(), &prev, "k {k} step {t}: unchanged");
                }
                // The observation shows the map in force.
                let plane = 256;
                for (i, tile) in env.map().tiles().iter().enumerate() {
                    assert_eq!(s.obs[tile.category() * plane + i], 1.0);
                }
                prev = env.map().clone();
            }
            // The next episode starts from the base map again.
            env.reset(3);
            assert_eq!(env.map(), env.base_map());
        }
        let mut env = FrozenLake::new(&EnvConfig::default(), 5, 1).unwrap();
        env.reset(0);
        for _ in 0..100 {
            assert!(!env.step(1).map_changed);
        }
        assert_eq!(env.map(), env.base_map());
    }

    #[test]
    fn agent_keeps_its_cell_across_map_changes() {
        let mut cfg = volatile(1);
        cfg.random_start = Some(false);
        let mut env = FrozenLake::new(&cfg, 0, 0).unwrap();
        env.reset(0);
        let s = env.step(RIGHT);
        assert!(s.map_changed);
        assert_eq!(s.position, [1.0, 0.0]);
        assert_eq!(s.category, env.map().get(0, 1).unwrap().category());
    }

    #[test]
    fn same_seed_same_trajectory() {
        let mut cfg = volatile(4);
        cfg.frozen_lake.slippery = true;
        let run = |run_seed, agent, episode| {
            let mut env = FrozenLake::new(&cfg, run_seed, agent).unwrap();
            let mut steps = vec![env.reset(episode)];
            for t in 0..40 {
                steps.push(env.step(t % 4));
            }
            steps
        };
        assert_eq!(run(1, 2, 3), run(1, 2, 3));
        assert_ne!(run(1, 2, 3), run(1, 2, 4));
        assert_ne!(run(1, 2, 3), run(1, 3, 3));
        // Resetting to an episode again replays it, whatever happened before.
        let mut env = FrozenLake::new(&cfg, 1, 2).unwrap();
        env.reset(9);
        for _ in 0..13 {
            env.step(2);
        }
        let mut steps = vec![env.reset(3)];
        for t in 0..40 {
            steps.push(env.step(t % 4));
        }
        assert_eq!(steps, run(1, 2, 3));
    }

    #[test]
    fn base_maps_come_from_map_seed_or_the_agent_stream() {
        let mut cfg = EnvConfig::default();
        let a = FrozenLake::new(&cfg, 1, 0).unwrap();
        let b = FrozenLake::new(&cfg, 1, 1).unwrap();
        assert_ne!(a.base_map(), b.base_map());
        cfg.frozen_lake.map_seed = Some(42);
        let a = FrozenLake::new(&cfg, 1, 0).unwrap();
        let b = FrozenLake::new(&cfg, 7, 1).unwrap();
        assert_eq!(a.base_map(), b.base_map());
        assert_eq!(a.base_map().rows(), 16);
    }

    #[test]
    fn random_start_lands_on_frozen_tiles() {
        let mut cfg = volatile(10);
        let mut env = FrozenLake::new(&cfg, 3, 0).unwrap();
        let mut starts = std::collections::HashSet::new();
        for episode in 0..300 {
            let s = env.reset(episode);
            let (row, col) = env.cell();
            assert!(env.base_map().get(row, col).unwrap().is_frozen());
            assert_eq!(s.category, 0);
            starts.insert((row, col));
        }
        assert!(starts.len() > 50, "only {} distinct starts", starts.len());
        cfg.random_start = Some(false);
        let mut env = FrozenLake::new(&cfg, 3, 0).unwrap();
        for episode in 0..10 {
            env.reset(episode);
            assert_eq!(env.cell(), (0, 0));
        }
    }

    #[test]
    fn bad_configs_and_maps_are_errors() {
        let bad = |f: fn(&mut FrozenLakeConfig)| {
            let mut cfg = EnvConfig::default();
            f(&mut cfg.frozen_lake);
            FrozenLake::new(&cfg, 0, 0).unwrap_err()
        };
        let field = |e: EnvError| match e {
            EnvError::Config(c) => c.field,
            other => panic!("expected config error, got {other:?}"),
        };
        assert_eq!(field(bad(|c| c.size = 1)), "env.frozen_lake.size");
        assert_eq!(field(bad(|c| c.size = 65)), "env.frozen_lake.size");
        assert_eq!(
            field(bad(|c| c.frozen_prob = 0.0)),
            "env.frozen_lake.frozen_prob"
        );
        assert_eq!(
            field(bad(|c| c.frozen_prob = f64::NAN)),
            "env.frozen_lake.frozen_prob"
        );
        assert_eq!(field(bad(|c| c.subgoals = 255)), "env.frozen_lake.subgoals");
        assert_eq!(
            field(bad(|c| {
                c.map = Some(vec!["SG".into()]);
                c.map_file = Some("x".into());
            })),
            "env.frozen_lake.map_file"
        );
        assert!(matches!(
            bad(|c| c.map = Some(vec!["SF".into(), "F".into()])),
            EnvError::Map(MapError::Ragged { row: 1, .. })
        ));
        assert!(matches!(
            bad(|c| c.map = Some(vec!["SQ".into()])),
            EnvError::Map(MapError::UnknownTile { letter: 'Q', .. })
        ));
        assert!(matches!(
            bad(|c| c.map = Some(vec!["FG".into()])),
            EnvError::Map(MapError::NoStart)
        ));
        assert!(matches!(
            bad(|c| c.map = Some(vec!["SS".into()])),
            EnvError::Map(MapError::MultipleStarts { .. })
        ));
        assert!(matches!(
            bad(|c| c.map = Some(vec![])),
            EnvError::Map(MapError::Empty)
        ));
        assert!(matches!(
            bad(|c| c.map_file = Some("/nonexistent/pepper/map.txt".into())),
            EnvError::Map(MapError::Io { .. })
        ));
        // A volatile 2x2 map cannot hold 3 sub-goals: refused at construction.
        let mut cfg = volatile(2);
        cfg.frozen_lake.map = Some(vec!["SF".into(), "FG".into()]);
        cfg.frozen_lake.subgoals = 3;
        assert!(matches!(
            FrozenLake::new(&cfg, 0, 0),
            Err(EnvError::Map(MapError::Infeasible { .. }))
        ));
    }
}
