//! `pepper sweep`: a grid of conditions x seeds, new or resumed.
//!
//! ```text
//! pepper sweep <config> [--set k=v]... [--seeds N] [--actors N] [--in-process]
//!     resolve the grid -> runs/<run-id>/ (config.toml, run.json) -> learner + N actors
//!     -> progress bar (episodes done of total, agent-steps/s, ETA) -> summary table
//!     -> report/ (episodes.csv: one row per agent x episode; conditions.csv; figures)
//! pepper sweep --resume runs/<run-id> [--actors N] [--in-process]
//!     reads the run's own config.toml and run.json; the learner restores every agent from its
//!     checkpoint and the actors continue each agent at its next episode, so the records end up
//!     byte-identical to an uninterrupted sweep.
//! ```
//! A run directory is locked ([`RunLock`]) while a coordinator works in it, so a resume never
//! races a live run; two sweeps in different run directories never share resources (each run id
//! is the prefix of its shared memory).

pub mod shard;
pub mod slurm;

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use pepper_shared::config::{ExperimentConfig, Shard};
use pepper_shared::protocol::ModelSnapshot;
use pepper_shared::rundir::read_config;
use pepper_shared::runtime::{ModelKind, PlanningOrigin, RunManifest};

use crate::run::check_actors;
use crate::run::{
    InProcessOptions, RunStats, create_run_dir, default_actors, episode_bar, new_run_id,
    read_records, run_in_process, summary_table,
};
use crate::run::{RunLock, episodes_done};
use crate::supervise::run_processes;
use crate::training::{read_snapshot, resolve_snapshot};
use pepper_actor::model::{load_planning_model, planning_model};
use pepper_learner::process::pref_dims;
use pepper_shared::rundir::TABULAR_SNAPSHOT;
/// Arguments of `pepper sweep`.
#[derive(Debug, Clone, clap::Args)]
pub struct SweepArgs {
    /// The sweep's config (TOML: `[sweep]` names objectives, volatility levels, seeds and any
    /// other key's values); not given with `--resume`.
    #[arg(required_unless_present = "resume")]
    pub config: Option<PathBuf>,
    /// Overlay a config field, e.g. `--set 'sweep.volatility=[0, 10]'` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", conflicts_with = "resume")]
    pub set: Vec<String>,
    /// Seeds per condition (the same as `--set sweep.seeds=N`).
    #[arg(long, conflicts_with = "resume")]
    pub seeds: Option<u32>,
    /// Actors (default: the run's, else `runtime.actors`, else one per core).
    #[arg(long)]
    pub actors: Option<u32>,
    /// Run the learner and actors as threads of this process (in-process transport).
    #[arg(long)]
    pub in_process: bool,
    /// Continue the interrupted sweep in this run directory from the learner's checkpoints.
    #[arg(long, value_name = "RUN_DIR")]
    pub resume: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Planning model: `snapshot` (the config's trained world model) or `tabular` (a perfect
    /// FrozenLake model that reads the agent's cell and the map from each observation; no
    /// training, it separates preference learning from world-model learning).
    #[arg(long, default_value = "snapshot", value_parser = crate::cmd::parse_model_kind)]
    pub model: ModelKind,
    /// Run id (default: `<name>-<UTC time>-<pid>`); names the directory under `runtime.runs_dir`.
    #[arg(long, hide = true, conflicts_with = "resume")]
    pub run_id: Option<String>,
    /// Run only shard `i` of `n` (0-based) of the sweep's agents: agent `id` is in shard
    /// `id % n`, whatever the actor count. The shard's run directory records the sweep's config
    /// hash, the snapshot hash and the shard; running the same shard again resumes it.
    #[arg(long, value_name = "I/N", value_parser = parse_shard, conflicts_with = "resume")]
    pub shard: Option<Shard>,
    /// The run directory of a `--shard` run (default:
    /// `<runtime.runs_dir>/<name>-<config hash>-shard-<i>-of-<n>`).
    #[arg(long, value_name = "DIR", requires = "shard")]
    pub run_dir: Option<PathBuf>,
    /// Write Slurm batch scripts for this sweep into a new run directory and submit them: one job
    /// trains or checks the model, a job array runs the shards, a job merges and reports.
    #[arg(long, conflicts_with_all = ["resume", "shard", "in_process"])]
    pub slurm: bool,
    /// Slurm options (with `--slurm`).
    #[command(flatten)]
    pub slurm_opts: crate::cmd::sweep::slurm::SlurmOptions,
}

/// Parses `--shard i/n`.
fn parse_shard(s: &str) -> Result<Shard, String> {
    Shard::parse(s).map_err(|e| format!("{s:?} (allowed: {})", e.allowed))
}

/// `pepper sweep` (and `pepper run`): returns the run directory.
pub fn run(args: &SweepArgs) -> anyhow::Result<PathBuf> {
    if args.slurm {
        return crate::cmd::sweep::slurm::run(args);
    }
    if args.slurm_opts.given() {
        bail!(
            "--shards, --partition, --time, --constraint, --cpus-per-task, --throttle and \
             --dry-run need --slurm"
        );
    }
    let (cfg, dir, manifest, resumed) = match (&args.resume, args.shard) {
        (Some(dir), _) => {
            let (cfg, dir, manifest) = prepare_resume(dir, args)?;
            (cfg, dir, manifest, true)
        }
        (None, Some(shard)) => crate::cmd::sweep::shard::prepare(args, shard)?,
        (None, None) => {
            let (cfg, dir, manifest) = prepare_new(args)?;
            (cfg, dir, manifest, false)
        }
    };
    let _lock = RunLock::acquire(&dir)?;
    pepper_shared::telemetry::init(Some(&pepper_shared::rundir::role_trace(
        &dir,
        pepper_shared::protocol::Role::Coordinator,
    )))?;
    let agents = cfg.agents().len();
    let total = agents as u64 * u64::from(cfg.agent.episodes);
    let done = episodes_done(&dir, &cfg);
    let transport = if args.in_process {
        "in-process"
    } else {
        "iceoryx2"
    };
    println!(
        "{} {}: {agents} agents x {} episodes x {} steps on {} actor{} ({transport}), model {}",
        if resumed { "resuming run" } else { "run" },
        manifest.run_id,
        cfg.agent.episodes,
        cfg.agent.steps,
        manifest.actors,
        if manifest.actors == 1 { "" } else { "s" },
        manifest.snapshot_path(&dir).display()
    );
    tracing::info!(
        run_id = %manifest.run_id,
        agents,
        total,
        done,
        actors = manifest.actors,
        resumed,
        shard = ?cfg.sweep.shard.map(|s| s.to_string()),
        "sweep"
    );
    if done >= total {
        println!("all {total} episodes are done already");
    } else {
        if done > 0 {
            println!("{done} of {total} episodes done; continuing from the learner's checkpoints");
        }
        let stats = execute(&cfg, &dir, &manifest, args.in_process, args.quiet, done).inspect_err(
            |_| {
                // What is applied is checkpointed: say how to go on.
                eprintln!(
                    "{} of {total} episodes are saved; continue with: pepper sweep --resume {}",
                    episodes_done(&dir, &cfg),
                    dir.display()
                );
            },
        )?;
        println!(
            "{} episodes, {} agent-steps in {:.1} s ({:.1} agent-steps/s)",
            stats.episodes.saturating_sub(done),
            stats
                .agent_steps
                .saturating_sub(done * u64::from(cfg.agent.steps)),
            stats.wall.as_secs_f64(),
            stats.episodes.saturating_sub(done) as f64 * f64::from(cfg.agent.steps)
                / stats.wall.as_secs_f64().max(1e-9)
        );
    }
    let records = read_records(&dir, &cfg)?;
    print!("{}", summary_table(&records));
    println!("run directory: {}", dir.display());
    match crate::report::report(&dir) {
        Ok(summary) => println!("report: {}", summary.index.display()),
        Err(e) => println!("report not written: {e:#}"),
    }
    Ok(dir)
}

/// A new sweep: resolve the config, make sure its model exists, create the run directory.
fn prepare_new(args: &SweepArgs) -> anyhow::Result<(ExperimentConfig, PathBuf, RunManifest)> {
    let Some(config) = &args.config else {
        bail!("a config file is needed (or --resume RUN_DIR)");
    };
    let overlays = sweep_overlays(args);
    let cfg = ExperimentConfig::load(config, &overlays)?;
    let actors = check_actors(args.actors.unwrap_or_else(|| default_actors(&cfg)))?;
    let snapshot = resolve_snapshot(&cfg, args.model)?;
    let run_id = args.run_id.clone().unwrap_or_else(|| new_run_id(&cfg));
    let dir = create_run_dir(&cfg, &cfg.runtime.runs_dir, &run_id)?;
    let manifest = new_sweep_manifest(args, &dir, run_id, actors, snapshot)?;
    manifest.write(&dir)?;
    Ok((cfg, dir, manifest))
}

/// The validated (not yet written) manifest of a new sweep in `dir`: `snapshot` is the model
/// file, or `None` for the tabular model, whose marker file is written into `dir` here.
pub(crate) fn new_sweep_manifest(
    args: &SweepArgs,
    dir: &Path,
    run_id: String,
    actors: u32,
    snapshot: Option<PathBuf>,
) -> anyhow::Result<RunManifest> {
    let snapshot = match snapshot {
        Some(path) => path,
        None => {
            std::fs::write(dir.join(TABULAR_SNAPSHOT), b"tabular\n")
                .with_context(|| format!("writing {}", dir.join(TABULAR_SNAPSHOT).display()))?;
            PathBuf::from(TABULAR_SNAPSHOT)
        }
    };
    let mut manifest = RunManifest {
        run_id,
        actors,
        snapshot,
        model: args.model,
        shard: None,
        planning: None,
    };
    let sha = crate::cmd::sweep::shard::file_sha256(&manifest.snapshot_path(dir))?;
    manifest.planning = Some(PlanningOrigin::here(sha));
    manifest.validate().map_err(anyhow::Error::msg)?;
    Ok(manifest)
}

/// The overlays of a new sweep: `--set` then `--seeds`.
pub fn sweep_overlays(args: &SweepArgs) -> Vec<String> {
    let mut overlays = args.set.clone();
    if let Some(seeds) = args.seeds {
        overlays.push(format!("sweep.seeds={seeds}"));
    }
    overlays
}

/// A resumed sweep: the run directory's own config and manifest.
pub fn prepare_resume(
    dir: &Path,
    args: &SweepArgs,
) -> anyhow::Result<(ExperimentConfig, PathBuf, RunManifest)> {
    if !dir.is_dir() {
        bail!("--resume {}: no such run directory", dir.display());
    }
    let cfg = read_config(dir).with_context(|| format!("--resume {}", dir.display()))?;
    let mut manifest = RunManifest::read(dir).with_context(|| {
        format!(
            "--resume {}: not a run directory with a manifest",
            dir.display()
        )
    })?;
    if let Some(actors) = args.actors {
        manifest.actors = check_actors(actors)?;
    }
    let snapshot = manifest.snapshot_path(dir);
    if !snapshot.is_file() {
        bail!(
            "--resume {}: the run's model snapshot {} is missing",
            dir.display(),
            snapshot.display()
        );
    }
    if let Some(started) = &manifest.planning {
        let now = PlanningOrigin::here(crate::cmd::sweep::shard::file_sha256(&snapshot)?);
        if let Some(why) = started.mismatch(&now) {
            bail!(
                "--resume {}: the run cannot go on here: {why}; resume it where it \
                 started (or with the snapshot it started with), or start it again",
                dir.display()
            );
        }
    }
    if manifest.model == ModelKind::Snapshot {
        let bytes = read_snapshot(&snapshot)?;
        load_planning_model(&bytes, &cfg).map_err(|e| {
            anyhow::anyhow!(
                "--resume {}: snapshot {} does not fit the run's config: {e}",
                dir.display(),
                snapshot.display()
            )
        })?;
    }
    manifest.write(dir)?;
    Ok((cfg, dir.to_path_buf(), manifest))
}

/// Runs the learner and actors of `manifest` until every agent has its episodes.
fn execute(
    cfg: &ExperimentConfig,
    dir: &Path,
    manifest: &RunManifest,
    in_process: bool,
    quiet: bool,
    done: u64,
) -> anyhow::Result<RunStats> {
    if in_process {
        let snapshot = read_snapshot(&manifest.snapshot_path(dir))?;
        let dims = pref_dims(manifest.model, cfg).map_err(anyhow::Error::msg)?;
        let kind = manifest.model;
        let factory = |s: &ModelSnapshot| planning_model(kind, s, cfg);
        let opts = InProcessOptions {
            actors: manifest.actors,
            quiet,
            done,
        };
        return run_in_process(cfg, dir, &manifest.run_id, snapshot, dims, &factory, opts);
    }
    let total = cfg.agents().len() as u64 * u64::from(cfg.agent.episodes);
    let bar = episode_bar(total, done, quiet);
    let result = run_processes(cfg, dir, manifest, manifest.actors, &bar);
    bar.finish_and_clear();
    result
}
