//! The experiment configuration: TOML files in `configs/`, `--set key=value` overlays, validation.
//!
//! A config file is one [`ExperimentConfig`]. Every section rejects unknown fields; a type error or
//! an unknown field is reported with its dotted path (`env.frozen_lake.size`). After parsing,
//! [`ExperimentConfig::validate`] checks ranges and reports the field, the value found and what is
//! allowed as one [`ConfigError`].
//!
//! Overlays (`--set env.volatility_every=10`) are applied to the TOML tree before it is
//! deserialised, so they obey exactly the same rules as the file. A value is read as a TOML literal
//! (`10`, `true`, `[0, 1]`, `"text"`); anything that is not a literal is taken as a string.
//!
//! A sweep grid ([`SweepConfig`]) expands into one [`AgentSpec`] per cell: objectives x volatility
//! levels x any extra config key x seeds, each with its own fully resolved config.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::efe::{Objective, PlannerConfig};
use crate::env::EnvConfig;
use crate::model::{ModelConfig, TrainConfig};
use crate::prefs::PrefConfig;

pub use crate::field_error::ConfigError;

/// Anything that can go wrong while loading a configuration.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file could not be read.
    #[error("cannot read config file {path}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The text is not valid TOML.
    #[error("config {origin} is not valid TOML: {message}")]
    Syntax {
        /// Where the text came from.
        origin: String,
        /// The parser's message.
        message: String,
    },
    /// A `--set` overlay is malformed.
    #[error("bad --set `{overlay}`: {reason}")]
    Overlay {
        /// The overlay as given.
        overlay: String,
        /// Why it was refused.
        reason: String,
    },
    /// A field has the wrong type or is unknown.
    #[error("bad config field `{field}`: {message}")]
    Field {
        /// Dotted path of the field.
        field: String,
        /// What serde said.
        message: String,
    },
    /// A field is out of range.
    #[error(transparent)]
    Invalid(#[from] ConfigError),
}

/// One experiment: environment, world model, training, agent, planner, sweep grid and runtime.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Short name, used in run ids and file names (letters, digits, `-`, `_`).
    pub name: String,
    /// Run seed: every random stream derives from it.
    #[serde(default)]
    pub seed: u64,
    /// The environment.
    #[serde(default)]
    pub env: EnvConfig,
    /// The world model's sizes.
    #[serde(default)]
    pub model: ModelConfig,
    /// World-model training.
    #[serde(default)]
    pub train: TrainConfig,
    /// The preference-learning agent.
    #[serde(default)]
    pub agent: AgentConfig,
    /// The random-shooting planner.
    #[serde(default)]
    pub planner: PlannerConfig,
    /// The grid of conditions and seeds.
    #[serde(default)]
    pub sweep: SweepConfig,
    /// Processes, directories and backend.
    #[serde(default)]
    pub runtime: RuntimeConfig,
}

/// The agent: objective, episode counts and preference learning.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AgentConfig {
    /// The objective used when the sweep does not list objectives.
    pub objective: Objective,
    /// Episodes per agent.
    pub episodes: u32,
    /// Steps per episode.
    pub steps: u32,
    /// Dirichlet preference learning.
    pub prefs: PrefConfig,
}

impl Default for AgentConfig {
    fn default() -> Self {
        Self {
            objective: Objective::State,
            episodes: 50,
            steps: 50,
            prefs: PrefConfig::default(),
        }
    }
}

/// The sweep grid: objectives x volatility levels x extra keys x seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SweepConfig {
    /// Objectives to compare; empty means `[agent.objective]`.
    pub objectives: Vec<Objective>,
    /// Volatility levels (`env.volatility_every`, 0 = static); empty means `[env.volatility_every]`.
    pub volatility: Vec<u32>,
    /// Seeds per condition.
    pub seeds: u32,
    /// Any other config key and the values to sweep it over, e.g. `"agent.prefs.alpha" = [0.5, 1.0]`.
    pub grid: BTreeMap<String, Vec<toml::Value>>,
    /// Run only one shard of the grid's agents (`pepper sweep --shard i/n`); absent for a whole
    /// sweep.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    /// The agents of several shards of the grid: the config of a partial merge
    /// (`pepper merge --partial`) of the shards that have finished; absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub merged_shards: Option<ShardSet>,
}

impl Default for SweepConfig {
    fn default() -> Self {
        Self {
            objectives: Vec::new(),
            volatility: Vec::new(),
            seeds: 1,
            grid: BTreeMap::new(),
            shard: None,
            merged_shards: None,
        }
    }
}

/// One of `count` fixed, disjoint parts of a sweep's agents: agent `id` belongs to shard
/// `id % count`. The split depends only on the grid (never on how many actors run a shard), and
/// agents keep their ids (and so their random streams) inside a shard.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shard {
    /// Which part, 0-based (`index < count`).
    pub index: u32,
    /// How many parts the sweep is split into.
    pub count: u32,
}

impl Shard {
    /// Whether agent `id` belongs to this shard.
    pub fn contains(&self, id: u32) -> bool {
        self.count > 0 && id % self.count == self.index
    }

    /// Parses `i/n` (0-based `i`, `i < n`, `1 <= n <= 4096`), as given to `--shard`.
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        let allowed = "i/n with 0 <= i < n <= 4096, e.g. 0/3 (shards are numbered from 0)";
        let (i, n) = text
            .split_once('/')
            .ok_or_else(|| ConfigError::new("--shard", text, allowed))?;
        let parse = |v: &str| v.trim().parse::<u32>().ok();
        match (parse(i), parse(n)) {
            (Some(index), Some(count)) if (1..=4096).contains(&count) && index < count => {
                Ok(Self { index, count })
            }
            _ => Err(ConfigError::new("--shard", text, allowed)),
        }
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// Several shards of one split, `indices` of `count` (agent `id` belongs when `id % count` is
/// one of them): what a partial merge of the finished shards of a sweep holds.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardSet {
    /// The shard indices, ascending, each `< count`.
    pub indices: Vec<u32>,
    /// How many parts the sweep is split into.
    pub count: u32,
}

impl ShardSet {
    /// Whether agent `id` belongs to one of the shards.
    pub fn contains(&self, id: u32) -> bool {
        self.count > 0 && self.indices.contains(&(id % self.count))
    }
}

impl fmt::Display for ShardSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let parts: Vec<String> = self
            .indices
            .iter()
            .map(|i| format!("{i}/{}", self.count))
            .collect();
        write!(f, "{}", parts.join(", "))
    }
}

/// Compute backend for burn (training and reference inference).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// burn's Flex CPU backend (default, fastest here).
    #[default]
    Flex,
    /// burn's NdArray CPU backend (needs the `ndarray` cargo feature).
    Ndarray,
}

impl Backend {
    /// Every backend, in the order of their names in messages.
    pub const ALL: [Backend; 2] = [Backend::Flex, Backend::Ndarray];

    /// The name in configs and on the command line (`runtime.backend`, `--backend`).
    pub fn name(self) -> &'static str {
        match self {
            Backend::Flex => "flex",
            Backend::Ndarray => "ndarray",
        }
    }
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Backend {
    type Err = String;

    /// A backend by its [`name`](Backend::name).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Backend::ALL
            .into_iter()
            .find(|b| b.name() == s)
            .ok_or_else(|| format!("unknown backend `{s}` (allowed: flex, ndarray)"))
    }
}

/// Processes, directories and backend.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Actor processes; `None` means one per core.
    pub actors: Option<u32>,
    /// Where run directories are created.
    pub runs_dir: PathBuf,
    /// Heartbeat period of every process, milliseconds.
    pub heartbeat_ms: u64,
    /// A process silent for this long is considered dead, milliseconds.
    pub deadline_ms: u64,
    /// burn backend.
    pub backend: Backend,
    /// Use this world-model snapshot instead of the one `pepper train` made for this config.
    pub snapshot: Option<PathBuf>,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            actors: None,
            runs_dir: PathBuf::from("runs"),
            heartbeat_ms: 500,
            deadline_ms: 10_000,
            backend: Backend::Flex,
            snapshot: None,
        }
    }
}

/// One cell of a sweep: a (condition, seed) pair with its own resolved config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentSpec {
    /// Agent id, dense from 0 in grid order.
    pub id: u32,
    /// Condition label, e.g. `state/K=20` (objective, volatility, extra keys).
    pub condition: String,
    /// Seed index within the condition (0-based). Environments are keyed by it, so every
    /// condition with the same seed index sees the same base map and starts.
    pub seed_index: u32,
    /// The objective of this agent.
    pub objective: Objective,
    /// Map change period of this agent (0 = static).
    pub volatility_every: u32,
    /// The extra grid keys and values of this cell.
    pub extra: BTreeMap<String, toml::Value>,
}

impl ExperimentConfig {
    /// Reads `path`, applies `overlays` (`key=value`) and validates.
    pub fn load(path: &Path, overlays: &[String]) -> Result<Self, LoadError> {
        let mut tree = read_tree(path)?;
        for overlay in overlays {
            apply_overlay(&mut tree, overlay)?;
        }
        let cfg = Self::from_tree(tree)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses `text` (from `origin`, for messages), applies `overlays` and validates.
    pub fn from_toml_str(text: &str, origin: &str, overlays: &[String]) -> Result<Self, LoadError> {
        let mut tree: toml::Value = toml::from_str(text).map_err(|e| LoadError::Syntax {
            origin: origin.to_string(),
            message: e.message().to_string(),
        })?;
        for overlay in overlays {
            apply_overlay(&mut tree, overlay)?;
        }
        let cfg = Self::from_tree(tree)?;
        cfg.validate()?;
        Ok(cfg)
    }

    fn from_tree(tree: toml::Value) -> Result<Self, LoadError> {
        serde_path_to_error::deserialize::<_, Self>(tree).map_err(|e| {
            let field = e.path().to_string();
            LoadError::Field {
                field: if field == "." {
                    "(top level)".into()
                } else {
                    field
                },
                // The TOML deserialiser appends "in `path`" on a second line; the path is
                // already in `field`.
                message: e
                    .into_inner()
                    .to_string()
                    .lines()
                    .next()
                    .unwrap_or_default()
                    .to_string(),
            }
        })
    }

    /// The config as TOML text (what is written into each run directory).
    pub fn to_toml_string(&self) -> String {
        // Serialising plain data structs to TOML cannot fail except for non-table roots.
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# unserialisable config: {e}\n"))
    }

    /// Checks every range; the first problem found is returned with its field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.name.is_empty()
            || !self
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(ConfigError::new(
                "name",
                format!("{:?}", self.name),
                "a non-empty name of letters, digits, `-` and `_`",
            ));
        }
        self.env.validate()?;
        self.model.validate()?;
        self.model
            .validate_for(crate::model::encoder_kind(self.env.kind, &self.model))?;
        self.train.validate()?;
        self.planner.validate()?;
        self.agent.prefs.validate()?;
        if !(1..=100_000).contains(&self.agent.episodes) {
            return Err(ConfigError::new(
                "agent.episodes",
                self.agent.episodes,
                "1 to 100000",
            ));
        }
        if !(1..=1_000_000).contains(&self.agent.steps) {
            return Err(ConfigError::new(
                "agent.steps",
                self.agent.steps,
                "1 to 1000000",
            ));
        }
        if !(1..=10_000).contains(&self.sweep.seeds) {
            return Err(ConfigError::new(
                "sweep.seeds",
                self.sweep.seeds,
                "1 to 10000",
            ));
        }
        for (key, values) in &self.sweep.grid {
            if values.is_empty() {
                return Err(ConfigError::new(
                    format!("sweep.grid.\"{key}\""),
                    "[]",
                    "a non-empty list of values",
                ));
            }
        }
        if let Some(actors) = self.runtime.actors
            && !(1..=64).contains(&actors)
        {
            return Err(ConfigError::new("runtime.actors", actors, "1 to 64"));
        }
        if self.runtime.heartbeat_ms == 0 || self.runtime.deadline_ms <= self.runtime.heartbeat_ms {
            return Err(ConfigError::new(
                "runtime.deadline_ms",
                self.runtime.deadline_ms,
                format!(
                    "more than runtime.heartbeat_ms ({}), which must be > 0",
                    self.runtime.heartbeat_ms
                ),
            ));
        }
        if let Some(shard) = self.sweep.shard {
            let agents = self.agents_unchecked().len();
            if shard.count == 0 || shard.index >= shard.count {
                return Err(ConfigError::new(
                    "sweep.shard",
                    shard,
                    "index/count with index < count",
                ));
            }
            if shard.count as usize > agents {
                return Err(ConfigError::new(
                    "sweep.shard",
                    shard,
                    format!("at most {agents} shards: the sweep has {agents} agents"),
                ));
            }
        }
        if let Some(set) = &self.sweep.merged_shards {
            let agents = self.agents_unchecked().len();
            let ascending = set.indices.windows(2).all(|w| w[0] < w[1]);
            let in_range = set.indices.iter().all(|&i| i < set.count);
            if self.sweep.shard.is_some()
                || set.count == 0
                || set.count as usize > agents
                || set.indices.is_empty()
                || !ascending
                || !in_range
            {
                return Err(ConfigError::new(
                    "sweep.merged_shards",
                    set,
                    format!(
                        "ascending, distinct shard indices below count (1 <= count <= {agents}), \
                         at least one, and no sweep.shard beside it"
                    ),
                ));
            }
        }
        // Every grid cell must itself be a valid config.
        for spec in self.agents_unchecked() {
            self.for_agent_inner(&spec).map_err(|e| match e {
                LoadError::Invalid(c) => c,
                other => ConfigError::new(
                    "sweep.grid",
                    format!("cell {}", spec.condition),
                    other.to_string(),
                ),
            })?;
        }
        Ok(())
    }

    /// The objectives the sweep compares.
    pub fn objectives(&self) -> Vec<Objective> {
        if self.sweep.objectives.is_empty() {
            vec![self.agent.objective]
        } else {
            self.sweep.objectives.clone()
        }
    }

    /// The volatility levels the sweep compares.
    pub fn volatility_levels(&self) -> Vec<u32> {
        if self.sweep.volatility.is_empty() {
            vec![self.env.volatility_every]
        } else {
            self.sweep.volatility.clone()
        }
    }

    fn agents_unchecked(&self) -> Vec<AgentSpec> {
        // Cartesian product of the extra grid keys, in key order.
        let mut cells: Vec<BTreeMap<String, toml::Value>> = vec![BTreeMap::new()];
        for (key, values) in &self.sweep.grid {
            let mut next = Vec::with_capacity(cells.len() * values.len());
            for cell in &cells {
                for v in values {
                    let mut c = cell.clone();
                    c.insert(key.clone(), v.clone());
                    next.push(c);
                }
            }
            cells = next;
        }
        let mut out = Vec::new();
        for objective in self.objectives() {
            for &k in &self.volatility_levels() {
                for extra in &cells {
                    let mut condition = format!("{}/K={k}", objective.name());
                    for (key, v) in extra {
                        condition.push_str(&format!("/{key}={v}"));
                    }
                    for seed_index in 0..self.sweep.seeds {
                        out.push(AgentSpec {
                            id: out.len() as u32,
                            condition: condition.clone(),
                            seed_index,
                            objective,
                            volatility_every: k,
                            extra: extra.clone(),
                        });
                    }
                }
            }
        }
        out
    }

    /// Every agent (cell x seed) of the sweep, ids dense from 0; with `sweep.shard` (or
    /// `sweep.merged_shards`), only the shard's (shards') agents, keeping their ids.
    pub fn agents(&self) -> Vec<AgentSpec> {
        let all = self.agents_unchecked();
        match (self.sweep.shard, &self.sweep.merged_shards) {
            (Some(shard), _) => all.into_iter().filter(|s| shard.contains(s.id)).collect(),
            (None, Some(set)) => all.into_iter().filter(|s| set.contains(s.id)).collect(),
            (None, None) => all,
        }
    }

    /// One more than the largest agent id of the whole sweep (shard or not): what the processes
    /// of a run accept as agent ids.
    pub fn agent_id_bound(&self) -> usize {
        self.agents_unchecked().len()
    }

    /// The config of the whole sweep this config is a shard of (itself when it is no shard).
    pub fn unsharded(&self) -> ExperimentConfig {
        let mut cfg = self.clone();
        cfg.sweep.shard = None;
        cfg.sweep.merged_shards = None;
        cfg
    }

    /// The config one agent runs with: objective, volatility and extra grid keys applied.
    pub fn for_agent(&self, spec: &AgentSpec) -> Result<ExperimentConfig, LoadError> {
        let cfg = self.for_agent_inner(spec)?;
        Ok(cfg)
    }

    fn for_agent_inner(&self, spec: &AgentSpec) -> Result<ExperimentConfig, LoadError> {
        let mut cfg = self.clone();
        cfg.agent.objective = spec.objective;
        cfg.env.volatility_every = spec.volatility_every;
        if !spec.extra.is_empty() {
            let mut tree = toml::Value::try_from(&cfg).map_err(|e| LoadError::Overlay {
                overlay: spec.condition.clone(),
                reason: e.to_string(),
            })?;
            for (key, value) in &spec.extra {
                set_path(&mut tree, key, value.clone()).map_err(|reason| LoadError::Overlay {
                    overlay: format!("sweep.grid.\"{key}\""),
                    reason,
                })?;
            }
            cfg = Self::from_tree(tree)?;
        }
        // Validate the cell without recursing into the grid again.
        cfg.sweep = SweepConfig::default();
        cfg.env.validate()?;
        cfg.model.validate()?;
        cfg.train.validate()?;
        cfg.planner.validate()?;
        cfg.agent.prefs.validate()?;
        cfg.sweep = self.sweep.clone();
        Ok(cfg)
    }

    /// A short stable hash of the whole config (hex), for run ids and cache keys.
    pub fn hash8(&self) -> String {
        crate::digest::hash8(self.to_toml_string().as_bytes())
    }
}

/// How deep `extends` chains may go (a longer one is taken for a cycle).
const MAX_EXTENDS: usize = 8;

/// The TOML tree of config file `path`, with its `extends = "base.toml"` chain resolved: the
/// base file (a path relative to the file that names it) is read first and this file's values
/// are laid over it, tables merged key by key and every other value replaced, so a config
/// states only what differs from its base. `extends` itself is not part of the result.
pub fn read_tree(path: &Path) -> Result<toml::Value, LoadError> {
    read_tree_at(path, 0)
}

fn read_tree_at(path: &Path, depth: usize) -> Result<toml::Value, LoadError> {
    let text = std::fs::read_to_string(path).map_err(|source| LoadError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let mut tree: toml::Value = toml::from_str(&text).map_err(|e| LoadError::Syntax {
        origin: path.display().to_string(),
        message: e.message().to_string(),
    })?;
    let Some(table) = tree.as_table_mut() else {
        return Ok(tree);
    };
    let Some(base) = table.remove("extends") else {
        return Ok(tree);
    };
    let field = |message: String| LoadError::Field {
        field: "extends".into(),
        message,
    };
    let Some(base) = base.as_str() else {
        return Err(field(format!(
            "{}: expected a file name, e.g. extends = \"frozenlake-long-term.toml\"",
            path.display()
        )));
    };
    if depth >= MAX_EXTENDS {
        return Err(field(format!(
            "{}: more than {MAX_EXTENDS} files deep (a cycle?)",
            path.display()
        )));
    }
    let base_path = path.parent().unwrap_or(Path::new(".")).join(base);
    let mut merged = read_tree_at(&base_path, depth + 1)?;
    merge_tree(&mut merged, tree);
    Ok(merged)
}

/// Lays `over` onto `base`: tables are merged key by key, every other value replaces.
fn merge_tree(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) => {
            for (key, value) in o {
                match b.get_mut(&key) {
                    Some(slot) => merge_tree(slot, value),
                    None => {
                        b.insert(key, value);
                    }
                }
            }
        }
        (slot, value) => *slot = value,
    }
}

/// Applies one `key.path=value` overlay to a TOML tree.
pub fn apply_overlay(tree: &mut toml::Value, overlay: &str) -> Result<(), LoadError> {
    let Some((key, raw)) = overlay.split_once('=') else {
        return Err(LoadError::Overlay {
            overlay: overlay.to_string(),
            reason: "expected key=value, e.g. env.volatility_every=10".into(),
        });
    };
    let key = key.trim();
    let value = parse_literal(raw.trim());
    set_path(tree, key, value).map_err(|reason| LoadError::Overlay {
        overlay: overlay.to_string(),
        reason,
    })
}

/// Reads `raw` as a TOML literal; falls back to a plain string.
fn parse_literal(raw: &str) -> toml::Value {
    #[derive(Deserialize)]
    struct Wrap {
        v: toml::Value,
    }
    match toml::from_str::<Wrap>(&format!("v = {raw}")) {
        Ok(w) => w.v,
        Err(_) => toml::Value::String(raw.to_string()),
    }
}

/// Sets `key` (dotted; `"quoted.segments"` kept whole) in `tree`, creating tables on the way.
fn set_path(tree: &mut toml::Value, key: &str, value: toml::Value) -> Result<(), String> {
    let parts = split_key(key)?;
    let mut node = tree;
    for (i, part) in parts.iter().enumerate() {
        let toml::Value::Table(table) = node else {
            return Err(format!("`{}` is not a table", parts[..i].join(".")));
        };
        if i + 1 == parts.len() {
            table.insert(part.clone(), value);
            return Ok(());
        }
        node = table
            .entry(part.clone())
            .or_insert_with(|| toml::Value::Table(toml::map::Map::new()));
    }
    Err("empty key".into())
}

fn split_key(key: &str) -> Result<Vec<String>, String> {
    let mut parts = Vec::new();
    let mut current = String::new();
    let mut quoted = false;
    for c in key.chars() {
        match c {
            '"' => quoted = !quoted,
            '.' if !quoted => parts.push(std::mem::take(&mut current)),
            c => current.push(c),
        }
    }
    parts.push(current);
    if quoted || parts.iter().any(|p| p.is_empty()) {
        return Err(format!("malformed key `{key}`"));
    }
    Ok(parts)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_config_extends_its_base_and_states_only_what_differs() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, text: &str| std::fs::write(dir.path().join(name), text).unwrap();
        write(
            "base.toml",
            "name = \"base\"\nseed = 4\n[agent]\nepisodes = 7\nsteps = 9\n\
             [sweep]\nobjectives = [\"efe\", \"state\"]\nseeds = 3\n",
        );
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        // A relative base path is relative to the file that names it.
        write(
            "sub/child.toml",
            "extends = \"../base.toml\"\nname = \"child\"\n[agent]\nsteps = 5\n\
             [sweep]\nobjectives = [\"state\"]\n",
        );
        let child = ExperimentConfig::load(&dir.path().join("sub/child.toml"), &[]).unwrap();
        assert_eq!((child.name.as_str(), child.seed), ("child", 4));
        // Tables merge key by key; arrays and other values are replaced.
        assert_eq!((child.agent.episodes, child.agent.steps), (7, 5));
        assert_eq!(child.sweep.objectives, vec![Objective::State]);
        assert_eq!(child.sweep.seeds, 3);
        // Overlays apply after the chain.
        let set = ExperimentConfig::load(&dir.path().join("sub/child.toml"), &["seed=8".into()]);
        assert_eq!(set.unwrap().seed, 8);
        // A cycle, a missing base and a base that is not a file name are refused by name.
        write("a.toml", "extends = \"b.toml\"\n");
        write("b.toml", "extends = \"a.toml\"\n");
        let e = ExperimentConfig::load(&dir.path().join("a.toml"), &[]).unwrap_err();
        assert!(
            e.to_string().contains("`extends`") && e.to_string().contains("cycle"),
            "{e}"
        );
        write("c.toml", "extends = \"missing.toml\"\n");
        let e = ExperimentConfig::load(&dir.path().join("c.toml"), &[]).unwrap_err();
        assert!(e.to_string().contains("missing.toml"), "{e}");
        write("d.toml", "extends = 3\n");
        let e = ExperimentConfig::load(&dir.path().join("d.toml"), &[]).unwrap_err();
        assert!(e.to_string().contains("`extends`"), "{e}");
    }

    #[test]
    fn the_short_term_config_extends_the_long_term_one_and_paper_dims_runs_its_experiment() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let long = ExperimentConfig::load(&dir.join("frozenlake-long-term.toml"), &[]).unwrap();
        let short = ExperimentConfig::load(&dir.join("frozenlake-short-term.toml"), &[]).unwrap();
        let dims = ExperimentConfig::load(&dir.join("frozenlake-paper-dims.toml"), &[]).unwrap();
        assert_eq!(
            (short.env.clone(), short.model.clone()),
            (long.env.clone(), long.model.clone())
        );
        assert_eq!(
            (short.train.clone(), short.planner.clone()),
            (long.train.clone(), long.planner.clone())
        );
        assert_eq!(short.sweep.objectives, vec![Objective::State]);
        // The control condition (static maps, random starts) shares the long-term world model
        // (the same seed, environment, model and training) and plans the same way.
        let control =
            ExperimentConfig::load(&dir.join("frozenlake-long-term-control.toml"), &[]).unwrap();
        assert_eq!(
            (control.seed, &control.env, &control.model, &control.train),
            (long.seed, &long.env, &long.model, &long.train)
        );
        assert_eq!(
            (&control.agent, &control.planner),
            (&long.agent, &long.planner)
        );
        assert_eq!(control.sweep.volatility, vec![0]);
        assert_eq!(
            control.sweep.grid.get("env.random_start"),
            Some(&vec![toml::Value::Boolean(true)])
        );
        assert_eq!(control.sweep.objectives, long.sweep.objectives);
        let short_control =
            ExperimentConfig::load(&dir.join("frozenlake-short-term-control.toml"), &[]).unwrap();
        assert_eq!(
            (
                &short_control.env,
                &short_control.model,
                &short_control.train
            ),
            (&short.env, &short.model, &short.train)
        );
        assert_eq!(
            (&short_control.agent, &short_control.planner),
            (&short.agent, &short.planner)
        );
        assert_eq!(
            (&short_control.sweep.objectives, short_control.sweep.seeds),
            (&short.sweep.objectives, short.sweep.seeds)
        );
        assert_eq!(short_control.sweep.volatility, vec![0]);
        assert_eq!(short_control.sweep.grid, control.sweep.grid);
        // The paper-dims config stands alone (its recipe is the earlier one, without map
        // variables) but runs the same experiment: environment, agent, planner and sweep.
        assert_eq!(
            (dims.env.clone(), dims.planner.clone()),
            (long.env.clone(), long.planner.clone())
        );
        assert_eq!(dims.agent, long.agent);
        assert_ne!(dims.train, long.train);
        assert_eq!(
            (
                dims.model.latent_vars,
                dims.model.latent_classes,
                dims.model.deter
            ),
            (50, 64, 200)
        );
        assert_eq!(dims.sweep, long.sweep);
    }

    #[test]
    fn backend_names_are_those_of_the_config_files_and_parse_back() {
        for b in Backend::ALL {
            assert_eq!(b.name().parse::<Backend>(), Ok(b));
            let toml_name = serde_json::to_string(&b).unwrap();
            assert_eq!(toml_name, format!("\"{}\"", b.name()));
        }
        let e = "cuda".parse::<Backend>().unwrap_err();
        assert!(e.contains("cuda") && e.contains("flex, ndarray"), "{e}");
    }

    use super::*;

    const MINIMAL: &str = "name = \"t\"\n";

    fn load(text: &str, overlays: &[&str]) -> Result<ExperimentConfig, LoadError> {
        let overlays: Vec<String> = overlays.iter().map(|s| s.to_string()).collect();
        ExperimentConfig::from_toml_str(text, "test", &overlays)
    }

    #[test]
    fn minimal_config_gets_defaults_and_round_trips() {
        let cfg = load(MINIMAL, &[]).expect("minimal config");
        assert_eq!(cfg.agent.episodes, 50);
        let again = load(&cfg.to_toml_string(), &[]).expect("round trip");
        assert_eq!(cfg, again);
    }

    #[test]
    fn overlay_sets_nested_field() {
        let cfg = load(MINIMAL, &["env.volatility_every=10", "agent.steps=7"]).unwrap();
        assert_eq!(cfg.env.volatility_every, 10);
        assert_eq!(cfg.agent.steps, 7);
    }

    #[test]
    fn unknown_field_is_reported_with_its_path() {
        let err = load("name = \"t\"\n[agent]\nepisodez = 3\n", &[]).unwrap_err();
        match err {
            LoadError::Field { field, message } => {
                assert_eq!(field, "agent.episodez");
                assert!(message.contains("episodez"), "{message}");
            }
            other => panic!("unexpected {other}"),
        }
    }

    #[test]
    fn wrong_type_is_reported_with_its_path() {
        let err = load(MINIMAL, &["agent.episodes=\"many\""]).unwrap_err();
        match err {
            LoadError::Field { field, .. } => assert_eq!(field, "agent.episodes"),
            other => panic!("unexpected {other}"),
        }
    }

    #[test]
    fn out_of_range_value_names_field_value_and_allowed() {
        let err = load(MINIMAL, &["agent.episodes=0"]).unwrap_err();
        let LoadError::Invalid(e) = err else {
            panic!("expected a range error")
        };
        assert_eq!(e.field, "agent.episodes");
        assert_eq!(e.value, "0");
        assert!(e.to_string().contains("allowed"));
    }

    #[test]
    fn bad_name_and_bad_overlay_are_refused() {
        assert!(matches!(
            load("name = \"a b\"\n", &[]),
            Err(LoadError::Invalid(ConfigError { field, .. })) if field == "name"
        ));
        assert!(matches!(
            load(MINIMAL, &["no_equals_sign"]),
            Err(LoadError::Overlay { .. })
        ));
        assert!(matches!(
            load("name = ", &[]),
            Err(LoadError::Syntax { .. })
        ));
    }

    #[test]
    fn sweep_expands_objectives_volatility_grid_and_seeds() {
        let text = r#"
name = "s"
[sweep]
objectives = ["efe", "state"]
volatility = [0, 20]
seeds = 3
[sweep.grid]
"agent.prefs.alpha" = [0.5, 2.0]
"#;
        let cfg = load(text, &[]).unwrap();
        let agents = cfg.agents();
        assert_eq!(agents.len(), 2 * 2 * 2 * 3);
        assert!(agents.iter().enumerate().all(|(i, a)| a.id as usize == i));
        let last = agents.last().unwrap();
        let resolved = cfg.for_agent(last).unwrap();
        assert_eq!(resolved.env.volatility_every, 20);
        assert_eq!(resolved.agent.objective, Objective::State);
        assert!((resolved.agent.prefs.alpha - 2.0).abs() < 1e-12);
        assert_eq!(last.seed_index, 2);
    }

    #[test]
    fn invalid_grid_value_is_refused() {
        let text = "name = \"s\"\n[sweep.grid]\n\"agent.prefs.alpha\" = [-1.0]\n";
        let err = load(text, &[]).unwrap_err();
        assert!(
            matches!(err, LoadError::Invalid(ref e) if e.field.contains("alpha")),
            "{err}"
        );
    }

    #[test]
    fn hash_changes_with_content() {
        let a = load(MINIMAL, &[]).unwrap();
        let b = load(MINIMAL, &["seed=3"]).unwrap();
        assert_ne!(a.hash8(), b.hash8());
        assert_eq!(a.hash8(), a.clone().hash8());
    }

    #[test]
    fn shards_split_the_agents_into_disjoint_parts_that_keep_their_ids() {
        let text = "name = \"s\"\n[sweep]\nobjectives = [\"efe\", \"state\"]\nvolatility = [0, 1]\nseeds = 2\n";
        let whole = load(text, &[]).unwrap();
        let all: Vec<u32> = whole.agents().iter().map(|a| a.id).collect();
        assert_eq!(all, (0..8).collect::<Vec<_>>());
        let mut seen = Vec::new();
        for i in 0..3 {
            let shard = load(text, &[&format!("sweep.shard={{index = {i}, count = 3}}")]).unwrap();
            assert_eq!(shard.agent_id_bound(), 8);
            assert_eq!(shard.unsharded(), whole);
            assert_ne!(shard.hash8(), whole.hash8());
            assert_eq!(shard.unsharded().hash8(), whole.hash8());
            let specs = shard.agents();
            assert!(specs.iter().all(|s| s.id % 3 == i));
            for s in &specs {
                assert_eq!(s, &whole.agents()[s.id as usize]);
            }
            seen.extend(specs.iter().map(|s| s.id));
            let again = load(&shard.to_toml_string(), &[]).unwrap();
            assert_eq!(again, shard, "a shard's config round-trips");
        }
        seen.sort_unstable();
        assert_eq!(seen, all);
        assert!(!whole.to_toml_string().contains("shard"));
        let err = load(text, &["sweep.shard={index = 0, count = 9}"]).unwrap_err();
        assert!(err.to_string().contains("at most 8 shards"), "{err}");
        let err = load(text, &["sweep.shard={index = 3, count = 3}"]).unwrap_err();
        assert!(err.to_string().contains("sweep.shard"), "{err}");
    }

    #[test]
    fn merged_shards_hold_the_union_of_their_shards_and_refuse_bad_sets() {
        let text = "name = \"s\"\n[sweep]\nobjectives = [\"efe\", \"state\"]\nvolatility = [0, 1]\nseeds = 2\n";
        let whole = load(text, &[]).unwrap();
        let set = load(text, &["sweep.merged_shards={indices = [0, 2], count = 4}"]).unwrap();
        let ids: Vec<u32> = set.agents().iter().map(|a| a.id).collect();
        assert_eq!(ids, vec![0, 2, 4, 6]);
        assert_eq!(set.unsharded(), whole);
        assert_eq!(load(&set.to_toml_string(), &[]).unwrap(), set);
        for bad in [
            "sweep.merged_shards={indices = [], count = 4}",
            "sweep.merged_shards={indices = [2, 0], count = 4}",
            "sweep.merged_shards={indices = [1, 1], count = 4}",
            "sweep.merged_shards={indices = [4], count = 4}",
            "sweep.merged_shards={indices = [0], count = 9}",
            "sweep.merged_shards={indices = [0], count = 0}",
        ] {
            let err = load(text, &[bad]).unwrap_err();
            assert!(
                err.to_string().contains("sweep.merged_shards"),
                "{bad}: {err}"
            );
        }
        let both = load(
            text,
            &[
                "sweep.shard={index = 0, count = 2}",
                "sweep.merged_shards={indices = [0], count = 2}",
            ],
        )
        .unwrap_err();
        assert!(
            both.to_string().contains("no sweep.shard beside it"),
            "{both}"
        );
    }

    #[test]
    fn shard_flags_parse_and_refuse_bad_values() {
        assert_eq!(Shard::parse("1/3").unwrap(), Shard { index: 1, count: 3 });
        assert_eq!(Shard::parse("0/1").unwrap().to_string(), "0/1");
        for bad in ["3/3", "1", "a/3", "1/0", "-1/3", "0/5000", ""] {
            let err = Shard::parse(bad).unwrap_err();
            assert_eq!(err.field, "--shard", "{bad}");
            assert!(err.allowed.contains("0 <= i < n"), "{bad}");
        }
    }
}
