//! The `pepper` command tree.
//!
//! Each subcommand parses its arguments here and calls into the library module that does the work.
//! Errors reach [`main`], which prints them as one line (`error: ...`) and exits non-zero.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use pepper_shared::config::ExperimentConfig;

/// Pepper: reward-free preference learning for active-inference agents.
#[derive(Debug, Parser)]
#[command(name = "pepper", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Render environment states to PNG or replay action sequences.
    Env(crate::env_cmd::EnvArgs),
    /// Print the resolved config (after `--set` overlays and validation).
    Config(ConfigArgs),
}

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

/// Arguments of `pepper config`.
#[derive(Debug, Args)]
pub struct ConfigArgs {
    /// The config and overlays.
    #[command(flatten)]
    pub source: ConfigSource,
    /// Also list the agents (cells x seeds) of the sweep.
    #[arg(long)]
    pub agents: bool,
}

/// Parses the command line, runs the command and turns an error into one line and exit code 1.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Runs one parsed command.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Env(args) => crate::env_cmd::run(&args),
        Command::Config(args) => {
            let cfg = args.source.load()?;
            print!("{}", cfg.to_toml_string());
            if args.agents {
                for spec in cfg.agents() {
                    let line = serde_json::to_string(&spec).context("encoding agent")?;
                    println!("# {line}");
                }
            }
            Ok(())
        }
    }
}
