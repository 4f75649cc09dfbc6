//! The `pepper` command tree.
//!
//! It only parses and dispatches: each command's arguments and work are in [`crate::cmd`].
//! Errors reach [`main`], which prints them as one line (`error: ...`) and exits non-zero.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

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
    Env(crate::cmd::env::EnvArgs),
    /// Train the world model of a config (or reuse its snapshot) and write its quality report.
    Train(crate::cmd::train::TrainArgs),
    /// Run every agent of a config: learner and actors over iceoryx2 (or threads), then a summary
    /// and a report.
    Run(crate::cmd::run::RunArgs),
    /// Run a grid of conditions (objective x volatility x any config key) x seeds with a
    /// progress bar and results tables; `--resume RUN_DIR` continues an interrupted sweep.
    Sweep(crate::cmd::sweep::SweepArgs),
    /// Join the shards of one sweep (`pepper sweep --shard i/n`) into one run directory with
    /// the sweep's records and report.
    Merge(crate::cmd::merge::MergeArgs),
    /// Write the figures, tables and index.html of a run directory.
    Report(crate::cmd::report::ReportArgs),
    /// Summarise a run's per-process traces; optionally export Chrome trace-event JSON.
    Trace(crate::cmd::trace::TraceArgs),
    /// Print the resolved config (after `--set` overlays and validation).
    Config(crate::cmd::config::ConfigArgs),
    /// Run the benchmark workloads W1 to W5; print medians, spreads and targets.
    Bench(crate::cmd::bench::BenchArgs),
    /// The learner process of a run (spawned by the coordinator).
    #[command(name = "__learner", hide = true)]
    Learner(pepper_learner::process::LearnerArgs),
    /// An actor process of a run (spawned by the coordinator).
    #[command(name = "__actor", hide = true)]
    Actor(pepper_actor::process::ActorArgs),
    /// The learner of a distributed training run (spawned by `pepper train --actors N`).
    #[command(name = "__train-learner", hide = true)]
    TrainLearner(crate::training::dist::TrainRoleArgs),
    /// An actor of a distributed training run (spawned by `pepper train --actors N`).
    #[command(name = "__collector", hide = true)]
    Collector(crate::training::dist::TrainRoleArgs),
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
        Command::Env(args) => crate::cmd::env::run(&args),
        Command::Train(args) => crate::cmd::train::run(&args),
        Command::TrainLearner(args) => crate::training::dist::learner_main(&args),
        Command::Collector(args) => crate::training::dist::collector_main(&args),
        Command::Run(args) => crate::cmd::run::run(&args).map(|_| ()),
        Command::Sweep(args) => crate::cmd::sweep::run(&args).map(|_| ()),
        Command::Merge(args) => crate::cmd::merge::run(&args).map(|_| ()),
        Command::Report(args) => crate::cmd::report::run(&args),
        Command::Trace(args) => crate::cmd::trace::run(&args),
        Command::Bench(args) => crate::cmd::bench::run(&args),
        Command::Config(args) => crate::cmd::config::run(&args),
        Command::Learner(args) => pepper_learner::process::run_process(&args).map(|_| ()),
        Command::Actor(args) => pepper_actor::process::run_process(&args).map(|_| ()),
    }
}
