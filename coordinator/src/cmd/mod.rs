//! One file per `pepper` command: its arguments and its `run`; [`crate::cli`] only parses and
//! dispatches.
//!
//! - [`bench`](mod@bench): `pepper bench` (the workloads are in [`crate::bench`]).
//! - [`config`]: `pepper config` (the resolved config, optionally its agents).
//! - [`env`](mod@env): `pepper env` (render and replay environments).
//! - [`merge`]: `pepper merge` (join a sweep's shards into one run with its records and report).
//! - [`report`]: `pepper report` (the figures and tables are in [`crate::report`]).
//! - [`run`]: `pepper run`, and the model of a new run (snapshot, quality warning).
//! - [`sweep`]: `pepper sweep` (new or resumed; [`sweep::shard`]: `--shard i/n`, one fixed part
//!   of a sweep's agents, resumable; [`sweep::slurm`]: `--slurm`, batch scripts for a model job, a
//!   shard array and a merge job, submitted with sbatch).
//! - [`trace`]: `pepper trace` (the parsing and tables are in [`crate::trace`]).
//! - [`train`]: `pepper train` (train or reuse a world-model snapshot, quality report).

use std::path::PathBuf;

use clap::Args;
use pepper_shared::config::ExperimentConfig;
use pepper_shared::runtime::ModelKind;

pub mod bench;
pub mod config;
pub mod env;
pub mod merge;
pub mod report;
pub mod run;
pub mod sweep;
pub mod trace;
pub mod train;

/// A config file plus `--set` overlays; shared by every command that reads a config.
#[derive(Debug, Clone, Args)]
pub struct ConfigSource {
    /// The experiment config (TOML), e.g. configs/quickstart.toml.
    pub config: PathBuf,
    /// Overlay a config field, e.g. `--set env.volatility_every=10` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

impl ConfigSource {
    /// Loads and validates the config.
    pub fn load(&self) -> anyhow::Result<ExperimentConfig> {
        ExperimentConfig::load(&self.config, &self.set).map_err(anyhow::Error::from)
    }
}

/// Parses `--model` (`tabular` or `snapshot`).
pub fn parse_model_kind(s: &str) -> Result<ModelKind, String> {
    match s {
        "tabular" => Ok(ModelKind::Tabular),
        "snapshot" => Ok(ModelKind::Snapshot),
        other => Err(format!("{other:?} (allowed: tabular, snapshot)")),
    }
}
