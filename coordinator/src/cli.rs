//! The `pepper` command tree.
//!
//! Each subcommand parses its arguments here and calls into the library module that does the work.
//! Errors reach [`main`], which prints them as one line (`error: ...`) and exits non-zero.

use std::path::PathBuf;
use std::process::ExitCode;

use std::time::Duration;

use anyhow::{Context, bail};
use clap::{Args, Parser, Subcommand};
use pepper_shared::config::ExperimentConfig;
use pepper_shared::protocol::Role;
use pepper_shared::runtime::{CONFIG_FILE, trace_path};

use crate::rogue::RogueCase;
use crate::run::{default_actors, episode_bar, new_run_id};
use crate::supervise::{Hold, ModelKind, RunManifest, run_processes};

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
    /// Train the world model of a config (or reuse its snapshot) and write its quality report.
    Train(TrainCmdArgs),
    /// Run every agent of a config: learner and actors over iceoryx2 (or threads), then a summary
    /// and a report.
    Run(crate::run_cmd::RunArgs),
    /// Run a grid of conditions (objective x volatility x any config key) x seeds with a
    /// progress bar and results tables; `--resume RUN_DIR` continues an interrupted sweep.
    Sweep(crate::run_cmd::SweepArgs),
    /// Join the shards of one sweep (`pepper sweep --shard i/n`) into one run directory with
    /// the sweep's records and report.
    Merge(crate::merge::MergeArgs),
    /// Write the figures, tables and index.html of a run directory.
    Report(crate::report::ReportArgs),
    /// Summarise a run's per-process traces; optionally export Chrome trace-event JSON.
    Trace(crate::trace::TraceArgs),
    /// Print the resolved config (after `--set` overlays and validation).
    Config(ConfigArgs),
    /// Run the benchmark workloads W1 to W5; print medians, spreads and targets.
    Bench(crate::bench_cmd::BenchArgs),
    /// The learner process of a run (spawned by the coordinator).
    #[command(name = "__learner", hide = true)]
    Learner(pepper_learner::process::LearnerArgs),
    /// An actor process of a run (spawned by the coordinator).
    #[command(name = "__actor", hide = true)]
    Actor(pepper_actor::process::ActorArgs),
    /// Run a config over supervised processes in a given directory (tests, debugging).
    #[command(name = "__processes", hide = true)]
    Processes(ProcessesArgs),
    /// The learner of a distributed training run (spawned by `pepper train --actors N`).
    #[command(name = "__train-learner", hide = true)]
    TrainLearner(crate::train_dist::TrainRoleArgs),
    /// An actor of a distributed training run (spawned by `pepper train --actors N`).
    #[command(name = "__collector", hide = true)]
    Collector(crate::train_dist::TrainRoleArgs),
    /// Send hostile messages to a running run (tests).
    #[command(name = "__rogue", hide = true)]
    Rogue(RogueArgs),
}

/// Arguments of `pepper __processes`.
#[derive(Debug, Args)]
pub struct ProcessesArgs {
    /// The config and overlays.
    #[command(flatten)]
    pub source: ConfigSource,
    /// The run directory (created if missing; must not hold a run yet).
    #[arg(long, value_name = "DIR")]
    pub run_dir: PathBuf,
    /// Run id (names the shared memory); default: a fresh one from the config's name.
    #[arg(long)]
    pub run_id: Option<String>,
    /// Actor processes; default: the config's, else one per core.
    #[arg(long)]
    pub actors: Option<u32>,
    /// Planning model: `tabular` (perfect FrozenLake model, no training) or `snapshot`.
    #[arg(long, default_value = "tabular", value_parser = parse_model_kind)]
    pub model: ModelKind,
    /// World-model snapshot file (model `snapshot`); `tabular` writes a marker file.
    #[arg(long, value_name = "FILE")]
    pub snapshot: Option<PathBuf>,
    /// Hold the learner once this many episodes are applied, until `DIR/hold.release` exists.
    #[arg(long, value_name = "EPISODES")]
    pub hold_after: Option<u64>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// Arguments of `pepper __rogue`.
#[derive(Debug, Args)]
pub struct RogueArgs {
    /// The run directory of a running run.
    #[arg(long, value_name = "DIR")]
    pub run_dir: PathBuf,
    /// What to send.
    #[arg(long, value_enum)]
    pub case: RogueCase,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 60)]
    pub timeout_s: u64,
}

/// Parses `--model` (`tabular` or `snapshot`).
pub fn parse_model_kind(s: &str) -> Result<ModelKind, String> {
    match s {
        "tabular" => Ok(ModelKind::Tabular),
        "snapshot" => Ok(ModelKind::Snapshot),
        other => Err(format!("{other:?} (allowed: tabular, snapshot)")),
    }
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

/// Arguments of `pepper train`.
#[derive(Debug, Args)]
pub struct TrainCmdArgs {
    /// The config and overlays (its `name`, `seed`, `[env]`, `[model]` and `[train]` matter).
    #[command(flatten)]
    pub source: ConfigSource,
    /// Retrain even when the snapshot of this config exists.
    #[arg(long)]
    pub force: bool,
    /// Continue a stopped training of this config from its last checkpoint (the `.partial.*`
    /// files written every `train.log_every` updates); the final snapshot is the same as an
    /// uninterrupted run's. Without a checkpoint, training starts from the beginning.
    #[arg(long, conflicts_with = "actors")]
    pub resume: bool,
    /// Collect the training episodes on N actor processes and train in a learner process, over
    /// iceoryx2 (the snapshot is the same as without).
    #[arg(long, value_name = "N")]
    pub actors: Option<u32>,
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
    // The role processes report their own errors (and trace them).
    match &cli.command {
        Command::Learner(args) => return pepper_learner::process::exit_code(args),
        Command::Actor(args) => return pepper_actor::process::exit_code(args),
        _ => {}
    }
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
        Command::Train(args) => {
            let cfg = args.source.load()?;
            let inputs = crate::run_cmd::train_inputs(&cfg);
            let dev = crate::model::device(cfg.runtime.backend).map_err(anyhow::Error::msg)?;
            let backend = cfg.runtime.backend.name();
            match args.actors {
                Some(actors) => {
                    let snapshot = crate::train_cmd::snapshot_path(&inputs);
                    if snapshot.exists() && !args.force {
                        // Reuse (and report on) the existing snapshot exactly as without --actors.
                        crate::train_cmd::run_on(&inputs, false, &dev, backend).map(|_| ())
                    } else {
                        let path =
                            crate::train_dist::run_distributed(&cfg, &inputs, actors, backend)?;
                        println!("snapshot {}", path.display());
                        Ok(())
                    }
                }
                None => crate::train_cmd::run_with(
                    &inputs,
                    args.force,
                    &dev,
                    backend,
                    crate::train_cmd::TrainHooks {
                        resume: args.resume,
                        ..Default::default()
                    },
                )
                .map(|_| ()),
            }
        }
        Command::TrainLearner(args) => crate::train_dist::learner_main(&args),
        Command::Collector(args) => crate::train_dist::collector_main(&args),
        Command::Run(args) => crate::run_cmd::run(&args).map(|_| ()),
        Command::Sweep(args) => crate::run_cmd::sweep(&args).map(|_| ()),
        Command::Merge(args) => crate::merge::run(&args).map(|_| ()),
        Command::Report(args) => crate::report::run(&args),
        Command::Trace(args) => crate::trace::run(&args),
        Command::Bench(args) => crate::bench_cmd::run(&args),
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
        Command::Learner(args) => pepper_learner::process::run_process(&args).map(|_| ()),
        Command::Actor(args) => pepper_actor::process::run_process(&args).map(|_| ()),
        Command::Processes(args) => run_processes_cmd(&args),
        Command::Rogue(args) => {
            let report = crate::rogue::run_rogue(
                &args.run_dir,
                args.case,
                Duration::from_secs(args.timeout_s),
            )?;
            println!(
                "{}",
                serde_json::to_string(&report).context("encoding the report")?
            );
            Ok(())
        }
    }
}

/// `pepper __processes`: prepares the run directory and runs the process runtime in it.
fn run_processes_cmd(args: &ProcessesArgs) -> anyhow::Result<()> {
    let cfg = args.source.load()?;
    let dir = &args.run_dir;
    if dir.join(CONFIG_FILE).exists() {
        bail!("{} already holds a run", dir.display());
    }
    for sub in ["traces", "agents", "checkpoints"] {
        std::fs::create_dir_all(dir.join(sub))
            .with_context(|| format!("creating {}", dir.join(sub).display()))?;
    }
    std::fs::write(dir.join(CONFIG_FILE), cfg.to_toml_string())
        .with_context(|| format!("writing {}", dir.join(CONFIG_FILE).display()))?;
    pepper_shared::telemetry::init(Some(&trace_path(dir, Role::Coordinator)))?;
    let snapshot = match (&args.snapshot, args.model) {
        (Some(path), _) => path.clone(),
        (None, ModelKind::Tabular) => {
            let path = PathBuf::from("model.snapshot");
            std::fs::write(dir.join(&path), b"tabular\n")
                .with_context(|| format!("writing {}", dir.join(&path).display()))?;
            path
        }
        (None, ModelKind::Snapshot) => bail!("--model snapshot needs --snapshot FILE"),
    };
    let actors = args.actors.unwrap_or_else(|| default_actors(&cfg));
    let manifest = RunManifest {
        run_id: args.run_id.clone().unwrap_or_else(|| new_run_id(&cfg)),
        actors,
        snapshot,
        model: args.model,
        hold: args
            .hold_after
            .map(|after_episodes| Hold { after_episodes }),
        shard: None,
    };
    let total = cfg.agents().len() as u64 * u64::from(cfg.agent.episodes);
    let bar = episode_bar(total, 0, args.quiet);
    let result = run_processes(&cfg, dir, &manifest, actors, &bar);
    bar.finish_and_clear();
    let stats = result?;
    println!(
        "{} episodes, {} agent-steps in {:.2} s on {actors} actor processes",
        stats.episodes,
        stats.agent_steps,
        stats.wall.as_secs_f64()
    );
    Ok(())
}
