//! `pepper run`: train (or reuse) the world model, run every agent of the config's grid
//! (conditions x seeds) on the learner and N actors, summarise, report.
//!
//! `pepper run` is `pepper sweep` (see [`super::sweep`]) without `--resume` and `--seeds`.

use std::path::PathBuf;

use pepper_shared::runtime::ModelKind;

use super::sweep::SweepArgs;

/// Arguments of `pepper run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// The config and overlays.
    #[command(flatten)]
    pub source: crate::cmd::ConfigSource,
    /// Actors (default: `runtime.actors`, else one per core).
    #[arg(long)]
    pub actors: Option<u32>,
    /// Run the learner and actors as threads of this process (in-process transport).
    #[arg(long)]
    pub in_process: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// `pepper run`.
pub fn run(args: &RunArgs) -> anyhow::Result<PathBuf> {
    super::sweep::run(&SweepArgs {
        config: Some(args.source.config.clone()),
        set: args.source.set.clone(),
        seeds: None,
        actors: args.actors,
        in_process: args.in_process,
        resume: None,
        quiet: args.quiet,
        model: ModelKind::Snapshot,
        run_id: None,
        shard: None,
        run_dir: None,
        slurm: false,
        slurm_opts: crate::cmd::sweep::slurm::SlurmOptions::default(),
    })
}
