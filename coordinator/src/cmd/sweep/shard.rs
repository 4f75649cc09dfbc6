//! `pepper sweep <config> --shard i/n`: one fixed part of a sweep's agents in a run directory of
//! its own.
//!
//! ```text
//! pepper sweep <config> [--set k=v]... [--seeds N] --shard i/n [--run-dir DIR] [--actors N]
//!     config + overlays + sweep.shard = {index = i, count = n}
//!     -> DIR (default <runs_dir>/<name>-<sweep hash>-shard-<i>-of-<n>):
//!        config.toml (with the shard), run.json (shard, sweep hash, snapshot sha256)
//!     -> learner + actors over the shard's agents only (agent ids and random streams unchanged)
//!     running the same command again, after a crash, a kill or a Slurm requeue, resumes the
//!     shard from the learner's checkpoints; a directory of another sweep, shard or snapshot is
//!     refused.
//! ```
//!
//! Agent `id` belongs to shard `id % n` ([`Shard::contains`]): the split depends only on the
//! grid, never on the actor count, and spreads every condition over the shards. Every agent's
//! records depend only on (run seed, agent, episode), so the shards' records joined by
//! [`crate::cmd::merge`] are those of one unsharded run.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use pepper_shared::config::{ExperimentConfig, Shard};
use pepper_shared::rundir::{CONFIG_FILE, read_config};
use pepper_shared::runtime::{RunManifest, ShardOrigin};

use crate::cmd::sweep::{SweepArgs, new_sweep_manifest, prepare_resume, sweep_overlays};
use crate::run::check_actors;
use crate::run::{default_actors, new_run_id};
use crate::training::resolve_snapshot;

/// The default run directory of a shard: `<runs_dir>/<name>-<sweep hash>-shard-<i>-of-<n>`.
pub fn default_dir(sweep: &ExperimentConfig, shard: Shard) -> PathBuf {
    sweep.runtime.runs_dir.join(format!(
        "{}-{}-shard-{}-of-{}",
        sweep.name,
        sweep.unsharded().hash8(),
        shard.index,
        shard.count
    ))
}

/// SHA-256 (hex) of a file's bytes.
pub fn file_sha256(path: &Path) -> anyhow::Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(pepper_shared::digest::sha256_hex(&bytes))
}

/// The config of shard `shard` of the sweep `args` describes (config file, `--set`, `--seeds`).
pub fn shard_config(args: &SweepArgs, shard: Shard) -> anyhow::Result<ExperimentConfig> {
    let Some(config) = &args.config else {
        bail!("--shard needs the sweep's config file");
    };
    let overlays = sweep_overlays(args);
    let sweep = ExperimentConfig::load(config, &overlays)?;
    if let Some(own) = sweep.sweep.shard {
        bail!(
            "{} already names sweep.shard = {own}; give the whole sweep's config with --shard {shard}",
            config.display()
        );
    }
    let agents = sweep.agents().len();
    if shard.count as usize > agents {
        bail!(
            "--shard {shard}: the sweep has {agents} agent{}, so at most {agents} shard{}",
            if agents == 1 { "" } else { "s" },
            if agents == 1 { "" } else { "s" }
        );
    }
    let mut overlays = overlays;
    overlays.push(format!(
        "sweep.shard={{index = {}, count = {}}}",
        shard.index, shard.count
    ));
    Ok(ExperimentConfig::load(config, &overlays)?)
}

/// Prepares the run directory of one shard: a new one, or the existing one to resume. Returns the
/// shard's config, its directory, its manifest and whether it resumes.
pub fn prepare(
    args: &SweepArgs,
    shard: Shard,
) -> anyhow::Result<(ExperimentConfig, PathBuf, RunManifest, bool)> {
    let cfg = shard_config(args, shard)?;
    let sweep_hash = cfg.unsharded().hash8();
    let dir = args
        .run_dir
        .clone()
        .unwrap_or_else(|| default_dir(&cfg, shard));
    if RunManifest::path(&dir).is_file() {
        let found = RunManifest::read(&dir)
            .with_context(|| format!("shard directory {}", dir.display()))?;
        let Some(origin) = &found.shard else {
            bail!(
                "{} holds a run that is not a shard; give another --run-dir",
                dir.display()
            );
        };
        if (origin.index, origin.count) != (shard.index, shard.count) {
            bail!(
                "{} holds shard {}/{}, not {shard}; give another --run-dir",
                dir.display(),
                origin.index,
                origin.count
            );
        }
        if origin.sweep_hash != sweep_hash {
            bail!(
                "{} holds a shard of sweep {}, this config is sweep {sweep_hash}; give another --run-dir",
                dir.display(),
                origin.sweep_hash
            );
        }
        let own =
            read_config(&dir).with_context(|| format!("shard directory {}", dir.display()))?;
        if own != cfg {
            bail!(
                "{}/{CONFIG_FILE} differs from this shard's config; give another --run-dir",
                dir.display()
            );
        }
        if found.model != args.model {
            bail!(
                "{} was started with --model {}, not {}",
                dir.display(),
                found.model.name(),
                args.model.name()
            );
        }
        let snapshot = found.snapshot_path(&dir);
        if snapshot.is_file() {
            let now = file_sha256(&snapshot)?;
            if now != origin.snapshot_sha256 {
                bail!(
                    "snapshot {} changed since shard {shard} started (sha256 {}, now {}); the \
                     shard cannot continue with another model",
                    snapshot.display(),
                    short(&origin.snapshot_sha256),
                    short(&now)
                );
            }
        }
        let (cfg, dir, manifest) = prepare_resume(&dir, args)?;
        return Ok((cfg, dir, manifest, true));
    }
    if dir.join("agents").is_dir()
        && std::fs::read_dir(dir.join("agents"))
            .map(|mut d| d.next().is_some())
            .unwrap_or(false)
    {
        bail!(
            "{} holds records but no run.json; give another --run-dir",
            dir.display()
        );
    }
    let actors = check_actors(args.actors.unwrap_or_else(|| default_actors(&cfg)))?;
    let snapshot = resolve_snapshot(&cfg, args.model)?;
    pepper_shared::rundir::create_folders(&dir)?;
    pepper_shared::rundir::write_config(&dir, &cfg)?;
    let run_id = args.run_id.clone().unwrap_or_else(|| new_run_id(&cfg));
    let mut manifest = new_sweep_manifest(args, &dir, run_id, actors, snapshot)?;
    // The snapshot was hashed once for the manifest's planning origin.
    let snapshot_sha256 = match &manifest.planning {
        Some(p) => p.snapshot_sha256.clone(),
        None => file_sha256(&manifest.snapshot_path(&dir))?,
    };
    manifest.shard = Some(ShardOrigin {
        index: shard.index,
        count: shard.count,
        sweep_hash,
        snapshot_sha256,
    });
    // The manifest last: a directory with run.json is a complete shard.
    manifest.write(&dir)?;
    Ok((cfg, dir, manifest, false))
}

/// The first 12 hex digits of a hash, for messages.
pub fn short(hash: &str) -> &str {
    hash.get(..12).unwrap_or(hash)
}
