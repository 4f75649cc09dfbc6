//! `pepper`: the Pepper command line.

use clap::{Parser, Subcommand};
use pepper_coordinator::{env_cmd, train_cmd};

/// The Pepper command line.
#[derive(Parser)]
#[command(name = "pepper", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render environment states to PNG or replay action sequences.
    Env(env_cmd::EnvArgs),
    /// Train the world model of a config (or reuse its snapshot) and write its quality report.
    Train(train_cmd::TrainArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Env(args) => env_cmd::run(&args),
        Command::Train(args) => {
            tracing_subscriber::fmt()
                .with_env_filter(
                    tracing_subscriber::EnvFilter::try_from_default_env()
                        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
                )
                .with_writer(std::io::stderr)
                .init();
            train_cmd::run_args(&args).map(|_| ())
        }
    }
}
