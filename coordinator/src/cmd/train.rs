//! `pepper train`: train the config's world model (or reuse its snapshot) and write its quality
//! report; the training itself is [`crate::training`].

use clap::Args;

use pepper_learner::train::TrainInputs;

use super::ConfigSource;
use crate::training::{TrainHooks, run_on, run_with, snapshot_path};

/// Arguments of `pepper train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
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
    /// Rewrite the quality report of the existing snapshot of this config with the current
    /// evaluation (`[train.eval]`, for example more held-out episodes), keeping the training
    /// summary of the report it replaces; nothing is trained.
    #[arg(long, conflicts_with_all = ["force", "resume", "actors"])]
    pub report: bool,
    /// Collect the training episodes on N actor processes and train in a learner process, over
    /// iceoryx2 (the snapshot is the same as without).
    #[arg(long, value_name = "N")]
    pub actors: Option<u32>,
}

/// `pepper train`: trains the config's world model (in this process, or with `--actors` over
/// collector processes and a training learner) unless its snapshot exists, and writes the
/// quality report.
pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    let cfg = args.source.load()?;
    let inputs = TrainInputs::of(&cfg);
    let dev = pepper_actor::model::device(cfg.runtime.backend).map_err(anyhow::Error::msg)?;
    let backend = cfg.runtime.backend.name();
    if args.report {
        return crate::training::rereport(&inputs, &dev).map(|_| ());
    }
    match args.actors {
        Some(actors) => {
            if snapshot_path(&inputs).exists() && !args.force {
                // Reuse (and report on) the existing snapshot exactly as without --actors.
                run_on(&inputs, false, &dev, backend).map(|_| ())
            } else {
                let path = crate::training::dist::run_distributed(&cfg, &inputs, actors, backend)?;
                println!("snapshot {}", path.display());
                Ok(())
            }
        }
        None => run_with(
            &inputs,
            args.force,
            &dev,
            backend,
            TrainHooks {
                resume: args.resume,
                ..Default::default()
            },
        )
        .map(|_| ()),
    }
}
