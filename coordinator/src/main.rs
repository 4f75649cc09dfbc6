//! `pepper`: the Pepper command line.

use clap::{Parser, Subcommand};
use pepper_coordinator::env_cmd;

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
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Env(args) => env_cmd::run(&args),
    }
}
