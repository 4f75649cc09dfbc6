//! `pepper run` and `pepper sweep`: train (or reuse) the world model, run every agent of the
//! config's grid (conditions x seeds) on the learner and N actors, summarise, report.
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
//! `pepper run` is `pepper sweep` without `--resume` and `--seeds`. A run directory is locked
//! (`coordinator.lock` holds the coordinator's pid) while a coordinator works in it, so a resume
//! never races a live run; two sweeps in different run directories never share resources (each
//! run id is the prefix of its shared memory).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::train_cmd::QualityFile;
use anyhow::{Context, bail};
use pepper_learner::quality;
use pepper_learner::train::TrainInputs;
use pepper_shared::config::{ExperimentConfig, Shard};
use pepper_shared::env::EnvKind;
use pepper_shared::protocol::ModelSnapshot;
use pepper_shared::runtime::{Hold, ModelKind, RunManifest, load_config};

use crate::model::{load_planning_model, planning_model, pref_dims};
use crate::run::{
    InProcessOptions, RunStats, create_run_dir, default_actors, episode_bar, new_run_id,
    read_records, run_in_process, summary_table,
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
    #[arg(long, default_value = "snapshot", value_parser = crate::cli::parse_model_kind)]
    pub model: ModelKind,
    /// Run id (default: `<name>-<UTC time>-<pid>`); names the directory under `runtime.runs_dir`.
    #[arg(long, hide = true, conflicts_with = "resume")]
    pub run_id: Option<String>,
    /// Hold the learner once this many episodes are applied, until `DIR/hold.release` exists
    /// (process runtime; tests).
    #[arg(long, hide = true, value_name = "EPISODES")]
    pub hold_after: Option<u64>,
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
    pub slurm_opts: crate::slurm::SlurmOptions,
}

/// Parses `--shard i/n`.
fn parse_shard(s: &str) -> Result<Shard, String> {
    Shard::parse(s).map_err(|e| format!("{s:?} (allowed: {})", e.allowed))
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

/// What to tell a user whose world model misses the quality targets of its report
/// (`<name>.quality.json` next to `<name>.snapshot`, a [`QualityFile`] written by `pepper
/// train`); `None` when it meets them or there is no readable report (a snapshot from
/// elsewhere).
pub fn quality_warning(snapshot: &Path) -> Option<String> {
    let stem = snapshot.to_str()?.strip_suffix(".snapshot")?;
    let path = quality::with_suffix(Path::new(stem), ".quality.json");
    let file: QualityFile = serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()?;
    let q = &file.quality;
    if q.targets.all {
        return None;
    }
    let s = &q.static_map;
    let mut parts = vec![
        format!(
            "posterior reward accuracy {:.2} (target {})",
            s.posterior_reward_acc,
            quality::TARGET_POSTERIOR_REWARD
        ),
        format!(
            "1-step prior {:.2} (target {})",
            s.prior_1step_reward_acc,
            quality::TARGET_PRIOR_REWARD
        ),
    ];
    if let Some(p) = s.position_acc {
        parts.push(format!(
            "agent position {p:.2} (target {})",
            quality::TARGET_POSITION
        ));
    }
    let hint = if file.inputs.env.kind == EnvKind::FrozenLake {
        " (--model tabular plans with a perfect model)"
    } else {
        ""
    };
    // What the missed targets mean for planning: the posterior (filtering) or the prior
    // (the imagined roll-outs the planner scores).
    let meaning = if !q.targets.position || !q.targets.posterior_reward {
        "the agents' preferences over its latent states may say little about where they are"
    } else {
        "it filters observations well but its imagined roll-outs, which the planner scores, \
         are unreliable"
    };
    Some(format!(
        "world model {}-{} misses its quality targets on held-out static maps: {}; \
         {meaning}{hint}",
        file.name,
        file.hash8,
        parts.join(", ")
    ))
}

/// Reads a snapshot file into a message (version 1: the model is frozen for the whole run).
pub fn read_snapshot(path: &Path) -> anyhow::Result<ModelSnapshot> {
    let bytes =
        std::fs::read(path).with_context(|| format!("reading snapshot {}", path.display()))?;
    Ok(ModelSnapshot::new(1, Arc::<[u8]>::from(bytes)))
}

/// The marker file that stands for the snapshot of a tabular run.
pub const TABULAR_SNAPSHOT: &str = "model.snapshot";

/// `pepper run`.
pub fn run(args: &RunArgs) -> anyhow::Result<PathBuf> {
    sweep(&SweepArgs {
        config: Some(args.source.config.clone()),
        set: args.source.set.clone(),
        seeds: None,
        actors: args.actors,
        in_process: args.in_process,
        resume: None,
        quiet: args.quiet,
        model: ModelKind::Snapshot,
        run_id: None,
        hold_after: None,
        shard: None,
        run_dir: None,
        slurm: false,
        slurm_opts: crate::slurm::SlurmOptions::default(),
    })
}

/// `pepper sweep` (and `pepper run`): returns the run directory.
pub fn sweep(args: &SweepArgs) -> anyhow::Result<PathBuf> {
    if args.slurm {
        return crate::slurm::run(args);
    }
    if args.slurm_opts.given() {
        bail!(
            "--shards, --partition, --time, --cpus-per-task, --throttle and --dry-run need --slurm"
        );
    }
    let (cfg, dir, manifest, resumed) = match (&args.resume, args.shard) {
        (Some(dir), _) => {
            let (cfg, dir, manifest) = prepare_resume(dir, args)?;
            (cfg, dir, manifest, true)
        }
        (None, Some(shard)) => crate::shard::prepare(args, shard)?,
        (None, None) => {
            let (cfg, dir, manifest) = prepare_new(args)?;
            (cfg, dir, manifest, false)
        }
    };
    let _lock = RunLock::acquire(&dir)?;
    pepper_shared::telemetry::init(Some(&dir.join("traces").join("coordinator.jsonl")))?;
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
    let manifest = RunManifest {
        run_id,
        actors,
        snapshot,
        model: args.model,
        hold: args
            .hold_after
            .map(|after_episodes| Hold { after_episodes }),
        shard: None,
    };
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

/// The model of a new run: for `snapshot`, the config's snapshot (trained now if missing),
/// checked against the config, as an absolute path; `None` for the tabular model.
pub fn resolve_snapshot(
    cfg: &ExperimentConfig,
    model: ModelKind,
) -> anyhow::Result<Option<PathBuf>> {
    match model {
        ModelKind::Snapshot => {
            let path = ensure_snapshot(cfg)?;
            let snapshot = read_snapshot(&path)?;
            // Refuse a snapshot that does not fit before starting anything.
            load_planning_model(&snapshot, cfg).map_err(|e| {
                anyhow::anyhow!("snapshot {} does not fit this config: {e}", path.display())
            })?;
            if let Some(warning) = quality_warning(&path) {
                tracing::warn!(snapshot = %path.display(), "{warning}");
                eprintln!("warning: {warning}");
            }
            Ok(Some(std::path::absolute(&path).with_context(|| {
                format!("resolving {}", path.display())
            })?))
        }
        ModelKind::Tabular => Ok(None),
    }
}

/// A resumed sweep: the run directory's own config and manifest.
pub fn prepare_resume(
    dir: &Path,
    args: &SweepArgs,
) -> anyhow::Result<(ExperimentConfig, PathBuf, RunManifest)> {
    if !dir.is_dir() {
        bail!("--resume {}: no such run directory", dir.display());
    }
    let cfg = load_config(dir).with_context(|| format!("--resume {}", dir.display()))?;
    let mut manifest = RunManifest::read(dir).with_context(|| {
        format!(
            "--resume {}: not a run directory with a manifest",
            dir.display()
        )
    })?;
    if let Some(actors) = args.actors {
        manifest.actors = check_actors(actors)?;
    }
    manifest.hold = args
        .hold_after
        .map(|after_episodes| Hold { after_episodes });
    let snapshot = manifest.snapshot_path(dir);
    if !snapshot.is_file() {
        bail!(
            "--resume {}: the run's model snapshot {} is missing",
            dir.display(),
            snapshot.display()
        );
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

/// Checks `--actors`.
pub fn check_actors(actors: u32) -> anyhow::Result<u32> {
    if !(1..=64).contains(&actors) {
        bail!("--actors {actors}: allowed 1 to 64");
    }
    Ok(actors)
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
        if manifest.hold.is_some() {
            bail!("--hold-after needs the process runtime");
        }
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

/// Episodes recorded so far in `dir` (0 for an agent without records).
pub fn episodes_done(dir: &Path, cfg: &ExperimentConfig) -> u64 {
    cfg.agents()
        .iter()
        .map(|spec| {
            let path = pepper_learner::store::PreferenceStore::records_path(dir, spec.id);
            std::fs::read_to_string(path)
                .map(|t| t.lines().filter(|l| !l.trim().is_empty()).count() as u64)
                .unwrap_or(0)
                .min(u64::from(cfg.agent.episodes))
        })
        .sum()
}

/// The coordinator's claim on a run directory: an exclusive lock (`flock`, std's
/// [`File::try_lock`](std::fs::File::try_lock)) on `DIR/coordinator.lock`, which also holds the
/// holder's pid and host name for the error message. The operating system releases the lock
/// when the process ends, however it ends (a killed coordinator leaves nothing to take over);
/// the file is removed when the lock is dropped.
#[derive(Debug)]
pub struct RunLock {
    path: PathBuf,
    file: std::fs::File,
}

/// File name of [`RunLock`].
pub const LOCK_FILE: &str = "coordinator.lock";

impl RunLock {
    /// Takes the lock of `dir`, or fails naming the process that holds it.
    pub fn acquire(dir: &Path) -> anyhow::Result<Self> {
        use std::os::unix::fs::MetadataExt;
        let path = dir.join(LOCK_FILE);
        let open = || {
            std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .with_context(|| format!("opening {}", path.display()))
        };
        // A holder that is just ending removes the file after we opened it: lock the file
        // that is at the path, so try again when the locked one is no longer there.
        for _ in 0..3 {
            let mut file = open()?;
            match file.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => {
                    let text = std::fs::read_to_string(&path).unwrap_or_default();
                    let mut lines = text.lines().map(str::trim);
                    let pid = lines.next().filter(|l| !l.is_empty()).unwrap_or("unknown");
                    let host = lines.next().filter(|h| !h.is_empty()).unwrap_or("unknown");
                    bail!(
                        "run directory {} is in use by another coordinator (pid {pid} on host \
                         {host})",
                        dir.display()
                    );
                }
                Err(std::fs::TryLockError::Error(e)) => {
                    return Err(e).with_context(|| format!("locking {}", path.display()));
                }
            }
            let same = std::fs::metadata(&path)
                .ok()
                .zip(file.metadata().ok())
                .is_some_and(|(at_path, locked)| at_path.ino() == locked.ino());
            if !same {
                continue;
            }
            file.set_len(0)
                .and_then(|()| writeln!(file, "{}\n{}", std::process::id(), this_host()))
                .and_then(|()| file.flush())
                .with_context(|| format!("writing {}", path.display()))?;
            return Ok(Self { path, file });
        }
        bail!("cannot take the lock {}", path.display())
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Removed while still locked, so nobody locks a file that is about to go.
        let _ = std::fs::remove_file(&self.path);
        let _ = self.file.unlock();
    }
}

/// This machine's host name (empty if unknown).
fn this_host() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_model_below_its_quality_targets_is_named_in_a_warning() {
        use pepper_learner::quality::{QualityReport, SettingQuality, Targets};
        let dir = tempfile::tempdir().unwrap();
        let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/train-tiny.toml");
        let mut inputs = crate::train_cmd::load_inputs(&tiny).unwrap();
        let prefix = dir
            .path()
            .join(format!("{}-{}", inputs.name, inputs.hash8()));
        let snap = quality::with_suffix(&prefix, ".snapshot");
        let quality_path = quality::with_suffix(&prefix, ".quality.json");
        let setting = |position: Option<f64>| SettingQuality {
            setting: "static".into(),
            volatility_every: 0,
            episodes: 4,
            steps_per_episode: 10,
            posterior_reward_acc: 0.803,
            prior_1step_reward_acc: 0.799,
            prior_1step_mode_reward_acc: 0.799,
            open_loop_reward_acc: vec![0.8],
            open_loop_final_reward_acc: 0.8,
            image_log_lik: -280.0,
            pixel_acc: 0.9,
            position_acc: position,
            open_loop_position_acc: None,
            kl: 1.0,
            rollouts: 4,
            ..SettingQuality::default()
        };
        let write = |inputs: &TrainInputs, all: bool, position: Option<f64>| {
            let targets = Targets {
                posterior_reward: all,
                prior_1step_reward: all,
                position: all,
                all,
            };
            let report = QualityReport {
                static_map: setting(position),
                volatile: setting(position),
                targets,
                figures: vec![],
            };
            crate::train_cmd::write_quality(&quality_path, inputs, &snap, None, report).unwrap();
        };
        assert_eq!(quality_warning(&snap), None, "no report, no warning");
        write(&inputs, false, Some(0.004));
        let w = quality_warning(&snap).unwrap();
        let name = format!("{}-{}", inputs.name, inputs.hash8());
        assert!(w.contains(&format!("world model {name} misses")), "{w}");
        assert!(
            w.contains("posterior reward accuracy 0.80 (target 0.98)"),
            "{w}"
        );
        assert!(w.contains("1-step prior 0.80 (target 0.95)"), "{w}");
        assert!(w.contains("agent position 0.00 (target 0.95)"), "{w}");
        assert!(w.contains("--model tabular"), "{w}");
        // TileWorld reports have no position, and TileWorld has no perfect model.
        inputs.env.kind = EnvKind::TileWorld;
        write(&inputs, false, None);
        let w = quality_warning(&snap).unwrap();
        assert!(!w.contains("position") && !w.contains("tabular"), "{w}");
        inputs.env.kind = EnvKind::FrozenLake;
        write(&inputs, true, Some(0.99));
        assert_eq!(quality_warning(&snap), None);
        std::fs::write(&quality_path, "{ not json").unwrap();
        assert_eq!(
            quality_warning(&snap),
            None,
            "an unreadable report is no warning"
        );
    }

    #[test]
    fn a_lock_is_exclusive_while_held_and_free_once_its_holder_is_gone() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let lock = RunLock::acquire(tmp.path()).expect("first");
        let err = RunLock::acquire(tmp.path()).expect_err("second");
        let want = format!("pid {} on host {}", std::process::id(), this_host());
        assert!(err.to_string().contains(&want), "{err}");
        drop(lock);
        assert!(!tmp.path().join(LOCK_FILE).exists());
        // A file left behind with nobody holding its lock (a killed coordinator's) is no claim.
        std::fs::write(tmp.path().join(LOCK_FILE), "4294967\nsome-host\n").expect("write");
        let again = RunLock::acquire(tmp.path()).expect("a file without a holder");
        let text = std::fs::read_to_string(tmp.path().join(LOCK_FILE)).expect("read");
        assert_eq!(text, format!("{}\n{}\n", std::process::id(), this_host()));
        drop(again);
    }

    #[test]
    fn episodes_done_counts_record_lines_per_agent() {
        let cfg = ExperimentConfig::from_toml_str(
            "name = \"t\"\n[sweep]\nseeds = 2\n[agent]\nepisodes = 3\n",
            "test",
            &[],
        )
        .expect("config");
        let tmp = tempfile::tempdir().expect("tempdir");
        assert_eq!(episodes_done(tmp.path(), &cfg), 0);
        let specs = cfg.agents();
        let p0 = pepper_learner::store::PreferenceStore::records_path(tmp.path(), specs[0].id);
        std::fs::create_dir_all(p0.parent().expect("parent")).expect("mkdir");
        std::fs::write(&p0, "{}\n{}\n").expect("write");
        assert_eq!(episodes_done(tmp.path(), &cfg), 2);
    }
}
