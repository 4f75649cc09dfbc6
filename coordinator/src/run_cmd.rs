//! `pepper run`: train (or reuse) the world model, run every agent of the config, summarise.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use pepper_learner::train::TrainInputs;
use pepper_shared::config::ExperimentConfig;
use pepper_shared::env::EnvKind;
use pepper_shared::protocol::ModelSnapshot;

use pepper_shared::runtime::{ModelKind, RunManifest};

use crate::model::{load_planning_model, pref_dims};
use crate::run::{
    InProcessOptions, create_run_dir, default_actors, episode_bar, new_run_id, read_records,
    run_in_process, summary_table,
};
use crate::supervise::run_processes;

/// Arguments of `pepper run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// The config and overlays.
    #[command(flatten)]
    pub source: crate::cli::ConfigSource,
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

/// The training inputs of an experiment config. The model is named after the environment, so
/// experiments that share environment, model and training settings share one snapshot.
pub fn train_inputs(cfg: &ExperimentConfig) -> TrainInputs {
    TrainInputs {
        name: match cfg.env.kind {
            EnvKind::FrozenLake => "frozen-lake".into(),
            EnvKind::TileWorld => "tile-world".into(),
        },
        seed: cfg.seed,
        env: cfg.env.clone(),
        model: cfg.model.clone(),
        train: cfg.train.clone(),
    }
}

/// The snapshot a run uses: `runtime.snapshot` if set, else the one `pepper train` makes for this
/// config (trained now if it does not exist yet).
pub fn ensure_snapshot(cfg: &ExperimentConfig) -> anyhow::Result<PathBuf> {
    match &cfg.runtime.snapshot {
        Some(p) => Ok(p.clone()),
        None => crate::train_cmd::run(&train_inputs(cfg), false),
    }
}

/// Reads a snapshot file into a message (version 1: the model is frozen for the whole run).
pub fn read_snapshot(path: &Path) -> anyhow::Result<ModelSnapshot> {
    let bytes =
        std::fs::read(path).with_context(|| format!("reading snapshot {}", path.display()))?;
    Ok(ModelSnapshot::new(1, Arc::<[u8]>::from(bytes)))
}

/// `pepper run`.
pub fn run(args: &RunArgs) -> anyhow::Result<PathBuf> {
    let cfg = args.source.load()?;
    let snapshot_path = ensure_snapshot(&cfg)?;
    let snapshot = read_snapshot(&snapshot_path)?;
    // Refuse a snapshot that does not fit before starting anything.
    load_planning_model(&snapshot, &cfg).map_err(|e| {
        anyhow::anyhow!(
            "snapshot {} does not fit this config: {e}",
            snapshot_path.display()
        )
    })?;
    let actors = args.actors.unwrap_or_else(|| default_actors(&cfg));
    if !(1..=64).contains(&actors) {
        anyhow::bail!("--actors {actors}: allowed 1 to 64");
    }
    let run_id = new_run_id(&cfg);
    let dir = create_run_dir(&cfg, &cfg.runtime.runs_dir, &run_id)?;
    pepper_shared::telemetry::init(Some(&dir.join("traces").join("coordinator.jsonl")))?;
    let dims = pref_dims(ModelKind::Snapshot, &cfg).map_err(anyhow::Error::msg)?;
    let agents = cfg.agents().len();
    println!(
        "run {run_id}: {agents} agents x {} episodes x {} steps on {actors} actor{} ({}), model {}",
        cfg.agent.episodes,
        cfg.agent.steps,
        if actors == 1 { "" } else { "s" },
        if args.in_process {
            "in-process"
        } else {
            "iceoryx2"
        },
        snapshot_path.display()
    );
    let factory = |s: &ModelSnapshot| load_planning_model(s, &cfg);
    let stats = if args.in_process {
        let opts = InProcessOptions {
            actors,
            quiet: args.quiet,
        };
        run_in_process(&cfg, &dir, &run_id, snapshot, dims, &factory, opts)?
    } else {
        let manifest = RunManifest {
            run_id: run_id.clone(),
            actors,
            snapshot: std::path::absolute(&snapshot_path)
                .with_context(|| format!("resolving {}", snapshot_path.display()))?,
            model: ModelKind::Snapshot,
            hold: None,
        };
        let total = agents as u64 * u64::from(cfg.agent.episodes);
        let bar = episode_bar(total, 0, args.quiet);
        let result = run_processes(&cfg, &dir, &manifest, actors, &bar);
        bar.finish_and_clear();
        result?
    };
    let records = read_records(&dir, &cfg)?;
    print!("{}", summary_table(&records));
    println!(
        "{} episodes, {} agent-steps in {:.1} s ({:.1} agent-steps/s)",
        stats.episodes,
        stats.agent_steps,
        stats.wall.as_secs_f64(),
        stats.agent_steps as f64 / stats.wall.as_secs_f64().max(1e-9)
    );
    println!("run directory: {}", dir.display());
    match crate::report::report(&dir) {
        Ok(summary) => println!("report: {}", summary.index.display()),
        Err(e) => println!("report not written: {e}"),
    }
    Ok(dir)
}
