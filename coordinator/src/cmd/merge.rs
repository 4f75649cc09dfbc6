//! `pepper merge <shard dirs...> --out <dir>`: joins the shards of one sweep into one run
//! directory with the records, the summary and the report of the whole sweep.
//!
//! ```text
//! pepper merge runs/s-0 runs/s-1 runs/s-2 --out runs/s
//!     every dir: run.json with a shard (i/n, sweep hash, snapshot sha256), config.toml, records
//!     refused (one line, nothing written): shards of different sweeps, splits, models or
//!     snapshots; a shard given twice; a missing shard (unless --partial); an unfinished shard
//!     -> out/config.toml (the whole sweep's config; with --partial and shards missing, the
//!        sweep with sweep.merged_shards naming the given ones), out/run.json,
//!        out/merge.json (the shards, and the missing ones)
//!     -> out/agents/, out/checkpoints/: each agent's files copied byte for byte from its shard
//!     -> out/timings/: each agent's timing side file copied from its shard (where it has one)
//!     -> out/traces/shard-<i>-<role>.jsonl (so `pepper trace out` shows every shard's processes)
//!     -> summary table, out/report/ (episodes.csv, conditions.csv, figures, index.html)
//! ```
//!
//! An agent's records depend only on (run seed, agent, episode), so the merged `agents/` and
//! the merged report's tables are byte for byte those of an unsharded run of the same sweep. How
//! each episode was executed (which actor process ran it, the planner's wall time) is not in the
//! records: it is in each shard's `timings/agent-<id>.jsonl`
//! ([`EpisodeTiming`](pepper_learner::store::EpisodeTiming)), copied as it is, so the merged
//! `timings/` holds each shard's own actor indices and times and differs from any other run's.
//! A shard without a timings file for an agent (written before the side file existed) leaves
//! that agent without one.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use pepper_shared::config::{ExperimentConfig, ShardSet};
use pepper_shared::rundir::{CONFIG_FILE, MANIFEST_FILE, read_config};
use pepper_shared::runtime::{RunManifest, ShardOrigin};
use serde::{Deserialize, Serialize};

use crate::cmd::sweep::shard::short;
use crate::run::episodes_done;
use crate::run::{read_records, summary_table};

/// Name of the merge record in a merged run directory.
pub const MERGE_FILE: &str = "merge.json";

/// Arguments of `pepper merge`.
#[derive(Debug, Clone, clap::Args)]
pub struct MergeArgs {
    /// The run directories of every shard of one sweep (`pepper sweep --shard i/n`), each once.
    #[arg(required = true, value_name = "SHARD_DIR")]
    pub shards: Vec<PathBuf>,
    /// The merged run directory (created if missing; an earlier merge of the same sweep there is
    /// replaced).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// No report (records, config and summary only).
    #[arg(long)]
    pub no_report: bool,
    /// Merge the finished shards given even if others are missing or unfinished (those are left
    /// out): the merged run holds the finished shards' agents only (every condition with the
    /// seeds of those shards), and `merge.json` lists the left-out shards. A later merge into
    /// the same `--out` replaces it.
    #[arg(long)]
    pub partial: bool,
}

/// `merge.json`: which shards a merged run came from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MergeRecord {
    /// The whole sweep's config hash.
    pub sweep_hash: String,
    /// SHA-256 of the snapshot every shard used.
    pub snapshot_sha256: String,
    /// The shards, by index.
    pub shards: Vec<MergedShard>,
    /// The sweep's shards that a partial merge (`--partial`) left out, `i/n`; empty for a
    /// merge of the whole sweep.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub missing: Vec<String>,
}

/// One shard of a merged run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MergedShard {
    /// `i/n`.
    pub shard: String,
    /// Its run directory, as given.
    pub dir: PathBuf,
    /// Its run id.
    pub run_id: String,
    /// Its agents.
    pub agents: Vec<u32>,
}

/// A shard directory, read and checked on its own.
#[derive(Debug)]
struct ShardDir {
    dir: PathBuf,
    cfg: ExperimentConfig,
    manifest: RunManifest,
    origin: ShardOrigin,
}

fn read_shard(dir: &Path) -> anyhow::Result<ShardDir> {
    if !dir.is_dir() {
        bail!("{}: no such shard directory", dir.display());
    }
    let manifest = RunManifest::read(dir).map_err(|e| {
        anyhow::anyhow!(
            "{}: not a shard run directory (pepper sweep --shard i/n makes one): {e}",
            dir.display()
        )
    })?;
    let Some(origin) = manifest.shard.clone() else {
        bail!(
            "{}: a run of a whole sweep, not a shard (its {MANIFEST_FILE} names no shard)",
            dir.display()
        );
    };
    let cfg = read_config(dir).with_context(|| format!("{}", dir.display()))?;
    let consistent = cfg
        .sweep
        .shard
        .is_some_and(|s| (s.index, s.count) == (origin.index, origin.count))
        && cfg.unsharded().hash8() == origin.sweep_hash;
    if !consistent {
        bail!(
            "{}: {CONFIG_FILE} does not match its {MANIFEST_FILE} (shard {}/{} of sweep {})",
            dir.display(),
            origin.index,
            origin.count,
            origin.sweep_hash
        );
    }
    Ok(ShardDir {
        dir: dir.to_path_buf(),
        cfg,
        manifest,
        origin,
    })
}

/// Checks that `shards` are every shard of one sweep, each once, all finished (with `partial`,
/// some of them: missing and unfinished shards are left out, at least one must have finished);
/// returns the merged ones by index and the left-out ones (`i/n`, ascending).
fn check(shards: Vec<ShardDir>, partial: bool) -> anyhow::Result<(Vec<ShardDir>, Vec<String>)> {
    let Some(first) = shards.first() else {
        bail!("no shard directories given");
    };
    let (d0, o0) = (first.dir.display().to_string(), first.origin.clone());
    let m0 = first.manifest.model;
    for s in &shards[1..] {
        let (d, o) = (s.dir.display(), &s.origin);
        if o.sweep_hash != o0.sweep_hash {
            bail!(
                "shards of different sweeps: {d0} is of config {}, {d} of config {}",
                o0.sweep_hash,
                o.sweep_hash
            );
        }
        if o.count != o0.count {
            bail!(
                "shards of different splits: {d0} is shard {}/{}, {d} is shard {}/{}",
                o0.index,
                o0.count,
                o.index,
                o.count
            );
        }
        if s.manifest.model != m0 {
            bail!(
                "shards of different models: {d0} ran --model {}, {d} --model {}",
                m0.name(),
                s.manifest.model.name()
            );
        }
        if o.snapshot_sha256 != o0.snapshot_sha256 {
            bail!(
                "shards of different snapshots: {d0} used sha256 {}, {d} sha256 {}",
                short(&o0.snapshot_sha256),
                short(&o.snapshot_sha256)
            );
        }
        // Shards made before the kernels were recorded are not checked.
        if let (Some(p0), Some(p)) = (&first.manifest.planning, &s.manifest.planning)
            && p0.kernels != p.kernels
        {
            bail!(
                "shards planned on different instruction sets: {d0} with {} kernels, {d} with \
                 {} (the planner's sums differ in their last bits between them, so the merge \
                 would not be one sweep's records); run every shard on machines of one kind",
                p0.kernels,
                p.kernels
            );
        }
    }
    let mut by_index: BTreeMap<u32, ShardDir> = BTreeMap::new();
    for s in shards {
        if let Some(prev) = by_index.get(&s.origin.index) {
            bail!(
                "shard {}/{} given twice: {} and {}",
                s.origin.index,
                s.origin.count,
                prev.dir.display(),
                s.dir.display()
            );
        }
        by_index.insert(s.origin.index, s);
    }
    let name = |i: u32| format!("{i}/{}", o0.count);
    let mut missing: Vec<u32> = (0..o0.count)
        .filter(|i| !by_index.contains_key(i))
        .collect();
    if !missing.is_empty() && !partial {
        bail!(
            "shard{} {} of sweep {} missing (given: {}; --partial merges the given ones only)",
            if missing.len() == 1 { "" } else { "s" },
            missing
                .iter()
                .map(|&i| name(i))
                .collect::<Vec<_>>()
                .join(", "),
            o0.sweep_hash,
            by_index
                .keys()
                .map(|i| format!("{i}/{}", o0.count))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let mut finished = Vec::new();
    for s in by_index.into_values() {
        let total = s.cfg.agents().len() as u64 * u64::from(s.cfg.agent.episodes);
        let done = episodes_done(&s.dir, &s.cfg);
        if done >= total {
            finished.push(s);
        } else if partial {
            // A partial merge leaves an unfinished shard out, as if it had not been given.
            println!(
                "left out: shard {}/{} in {} is not finished ({done} of {total} episodes)",
                s.origin.index,
                s.origin.count,
                s.dir.display()
            );
            missing.push(s.origin.index);
        } else {
            bail!(
                "shard {}/{} in {} is not finished: {done} of {total} episodes; continue it with \
                 pepper sweep --resume {} (or merge the finished ones with --partial)",
                s.origin.index,
                s.origin.count,
                s.dir.display(),
                s.dir.display()
            );
        }
    }
    if finished.is_empty() {
        bail!(
            "none of the shards given has finished (sweep {}); nothing to merge",
            o0.sweep_hash
        );
    }
    missing.sort_unstable();
    Ok((finished, missing.into_iter().map(name).collect()))
}

/// Refuses an output directory that holds something else than an earlier merge of this sweep.
fn check_out(out: &Path, sweep: &ExperimentConfig, sweep_hash: &str) -> anyhow::Result<()> {
    if out.exists() && !out.is_dir() {
        bail!("--out {}: not a directory", out.display());
    }
    let merge = out.join(MERGE_FILE);
    if merge.is_file() {
        let text = std::fs::read_to_string(&merge)
            .with_context(|| format!("reading {}", merge.display()))?;
        let earlier: MergeRecord = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a merge record", merge.display()))?;
        if earlier.sweep_hash != sweep_hash {
            bail!(
                "--out {} holds a merge of sweep {}, not {sweep_hash}",
                out.display(),
                earlier.sweep_hash
            );
        }
        return Ok(());
    }
    if RunManifest::path(out).exists() {
        bail!(
            "--out {} already holds a run ({MANIFEST_FILE}); give a new directory",
            out.display()
        );
    }
    let cfg_path = out.join(CONFIG_FILE);
    if cfg_path.is_file() {
        let own = read_config(out).with_context(|| format!("--out {}", out.display()))?;
        if own != *sweep {
            bail!(
                "--out {}: its {CONFIG_FILE} is not this sweep's config",
                out.display()
            );
        }
    }
    Ok(())
}

/// Removes the records, timings and checkpoints that an earlier merge into `out` copied for
/// agents outside `merged` (an earlier partial merge of other shards).
fn remove_others(out: &Path, merged: &ExperimentConfig) -> anyhow::Result<()> {
    let keep: std::collections::BTreeSet<u32> = merged.agents().iter().map(|a| a.id).collect();
    for id in 0..merged.agent_id_bound() as u32 {
        if keep.contains(&id) {
            continue;
        }
        for f in [
            pepper_shared::rundir::records_file(out, id),
            pepper_shared::rundir::timings_file(out, id),
            pepper_shared::rundir::checkpoint_file(out, id),
        ] {
            if f.is_file() {
                std::fs::remove_file(&f).with_context(|| format!("removing {}", f.display()))?;
            }
        }
    }
    Ok(())
}

fn copy(from: &Path, to: &Path) -> anyhow::Result<()> {
    std::fs::copy(from, to)
        .map(|_| ())
        .with_context(|| format!("copying {} to {}", from.display(), to.display()))
}

/// `pepper merge`: returns the merged run directory.
pub fn run(args: &MergeArgs) -> anyhow::Result<PathBuf> {
    let shards = args
        .shards
        .iter()
        .map(|d| read_shard(d))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let (shards, missing) = check(shards, args.partial)?;
    let first = &shards[0];
    let sweep = first.cfg.unsharded();
    let sweep_hash = first.origin.sweep_hash.clone();
    let out = &args.out;
    check_out(out, &sweep, &sweep_hash)?;
    // The merged run's config: the whole sweep, or (a partial merge) its given shards' agents.
    let mut merged = sweep.clone();
    if !missing.is_empty() {
        merged.sweep.merged_shards = Some(ShardSet {
            indices: shards.iter().map(|s| s.origin.index).collect(),
            count: first.origin.count,
        });
    }
    pepper_shared::rundir::create_folders(out)?;
    remove_others(out, &merged)?;
    pepper_shared::telemetry::init(Some(&pepper_shared::rundir::trace_file(out, "merge")))?;
    tracing::info!(
        shards = shards.len(),
        sweep = %sweep_hash,
        out = %out.display(),
        "merge"
    );
    let mut record = MergeRecord {
        sweep_hash: sweep_hash.clone(),
        snapshot_sha256: first.origin.snapshot_sha256.clone(),
        shards: Vec::new(),
        missing: missing.clone(),
    };
    for s in &shards {
        let agents: Vec<u32> = s.cfg.agents().iter().map(|a| a.id).collect();
        for &id in &agents {
            copy(
                &pepper_shared::rundir::records_file(&s.dir, id),
                &pepper_shared::rundir::records_file(out, id),
            )?;
            let (timings, to) = (
                pepper_shared::rundir::timings_file(&s.dir, id),
                pepper_shared::rundir::timings_file(out, id),
            );
            if timings.is_file() {
                copy(&timings, &to)?;
            } else if to.is_file() {
                // Not the timings of this merge's shard (an earlier merge's).
                std::fs::remove_file(&to).with_context(|| format!("removing {}", to.display()))?;
            }
            let from = pepper_shared::rundir::checkpoint_file(&s.dir, id);
            if from.is_file() {
                copy(&from, &pepper_shared::rundir::checkpoint_file(out, id))?;
            }
        }
        if let Ok(entries) = std::fs::read_dir(pepper_shared::rundir::traces_dir(&s.dir)) {
            for e in entries.filter_map(Result::ok) {
                let name = e.file_name().to_string_lossy().into_owned();
                if e.path().is_file() {
                    let to = pepper_shared::rundir::traces_dir(out)
                        .join(format!("shard-{}-{name}", s.origin.index));
                    copy(&e.path(), &to)?;
                }
            }
        }
        tracing::info!(
            shard = s.origin.index,
            agents = agents.len(),
            "shard copied"
        );
        record.shards.push(MergedShard {
            shard: format!("{}/{}", s.origin.index, s.origin.count),
            dir: s.dir.clone(),
            run_id: s.manifest.run_id.clone(),
            agents,
        });
    }
    pepper_shared::rundir::write_config(out, &merged)?;
    let mut manifest = first.manifest.clone();
    let kind = if missing.is_empty() {
        "merged"
    } else {
        "partial"
    };
    manifest.run_id = format!("{}-{sweep_hash}-{kind}", sweep.name);
    manifest.shard = None;
    if !manifest.snapshot.is_absolute() {
        copy(
            &first.manifest.snapshot_path(&first.dir),
            &out.join(&manifest.snapshot),
        )?;
    }
    manifest.write(out)?;
    let text = serde_json::to_string_pretty(&record).context("encoding merge.json")? + "\n";
    std::fs::write(out.join(MERGE_FILE), text)
        .with_context(|| format!("writing {}", out.join(MERGE_FILE).display()))?;
    let records = read_records(out, &merged)?;
    let episodes: usize = records.values().map(Vec::len).sum();
    println!(
        "merged {} shards of sweep {sweep_hash}: {} agents, {episodes} episodes",
        shards.len(),
        records.len()
    );
    if !missing.is_empty() {
        println!(
            "partial: shard{} {} missing; the records and the report hold the given shards' agents only",
            if missing.len() == 1 { "" } else { "s" },
            missing.join(", ")
        );
    }
    print!("{}", summary_table(&records));
    println!("run directory: {}", out.display());
    if !args.no_report {
        let summary = crate::report::report(out).context("writing the report")?;
        println!("report: {}", summary.index.display());
    }
    Ok(out.clone())
}

#[cfg(test)]
mod tests {
    use super::*;
    use pepper_shared::config::Shard;
    use pepper_shared::runtime::ModelKind;

    const SWEEP: &str = "name = \"m\"\n[agent]\nepisodes = 2\n[sweep]\nobjectives = [\"efe\", \"state\"]\nseeds = 2\n";

    /// A fake finished shard: config, manifest and one record line per episode.
    fn fake_shard(root: &Path, shard: Shard, sweep_text: &str, snapshot_sha: &str) -> PathBuf {
        let overlay = format!(
            "sweep.shard={{index = {}, count = {}}}",
            shard.index, shard.count
        );
        let cfg = ExperimentConfig::from_toml_str(sweep_text, "t", &[overlay]).unwrap();
        let dir = root.join(format!("s{}-{}-{}", shard.index, shard.count, cfg.hash8()));
        std::fs::create_dir_all(dir.join("agents")).unwrap();
        std::fs::write(dir.join(CONFIG_FILE), cfg.to_toml_string()).unwrap();
        for a in cfg.agents() {
            std::fs::write(
                pepper_shared::rundir::records_file(&dir, a.id),
                "{}\n".repeat(cfg.agent.episodes as usize),
            )
            .unwrap();
        }
        RunManifest {
            run_id: "r".into(),
            actors: 1,
            snapshot: "model.snapshot".into(),
            model: ModelKind::Tabular,
            shard: Some(ShardOrigin {
                index: shard.index,
                count: shard.count,
                sweep_hash: cfg.unsharded().hash8(),
                snapshot_sha256: snapshot_sha.into(),
            }),
            planning: None,
        }
        .write(&dir)
        .unwrap();
        dir
    }

    fn checked(dirs: &[PathBuf]) -> anyhow::Result<Vec<ShardDir>> {
        check(dirs.iter().map(|d| read_shard(d).unwrap()).collect(), false).map(|(s, _)| s)
    }

    #[test]
    fn a_partial_check_accepts_missing_shards_and_names_them() {
        let tmp = tempfile::tempdir().unwrap();
        let s = |i, n| Shard { index: i, count: n };
        let a0 = fake_shard(tmp.path(), s(0, 4), SWEEP, "aa");
        let a2 = fake_shard(tmp.path(), s(2, 4), SWEEP, "aa");
        let dirs = [a2, a0];
        let (ok, missing) =
            check(dirs.iter().map(|d| read_shard(d).unwrap()).collect(), true).unwrap();
        let given: Vec<u32> = ok.iter().map(|s| s.origin.index).collect();
        assert_eq!(given, vec![0, 2]);
        assert_eq!(missing, vec!["1/4".to_string(), "3/4".to_string()]);
        let e = format!("{:#}", checked(&dirs).unwrap_err());
        assert!(e.contains("missing") && e.contains("--partial"), "{e}");
        // An unfinished shard is left out of a partial merge (and refused by a full one).
        let a1 = fake_shard(tmp.path(), s(1, 4), SWEEP, "aa");
        let rec = std::fs::read_dir(a1.join("agents"))
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .path();
        std::fs::write(&rec, "{}\n").unwrap();
        let all = [dirs[0].clone(), dirs[1].clone(), a1.clone()];
        let (ok, missing) =
            check(all.iter().map(|d| read_shard(d).unwrap()).collect(), true).unwrap();
        assert_eq!(ok.len(), 2);
        assert_eq!(missing, vec!["1/4".to_string(), "3/4".to_string()]);
        let e = format!(
            "{:#}",
            check(vec![read_shard(&a1).unwrap()], true).unwrap_err()
        );
        assert!(e.contains("none of the shards given has finished"), "{e}");
    }

    #[test]
    fn shards_of_one_sweep_pass_and_every_mismatch_is_refused_with_one_line() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path();
        let s = |i, n| Shard { index: i, count: n };
        let a0 = fake_shard(root, s(0, 2), SWEEP, "aa");
        let a1 = fake_shard(root, s(1, 2), SWEEP, "aa");
        let ok = checked(&[a1.clone(), a0.clone()]).unwrap();
        assert_eq!(ok[0].origin.index, 0, "sorted by index");

        let err = |dirs: &[PathBuf]| format!("{:#}", checked(dirs).unwrap_err());
        let e = err(&[a0.clone(), a0.clone()]);
        assert!(e.starts_with("shard 0/2 given twice"), "{e}");
        let e = err(std::slice::from_ref(&a0));
        assert!(
            e.starts_with("shard 1/2 of sweep") && e.contains("missing"),
            "{e}"
        );
        let other = SWEEP.replace("seeds = 2", "seeds = 3");
        let b1 = fake_shard(root, s(1, 2), &other, "aa");
        let e = err(&[a0.clone(), b1]);
        assert!(e.starts_with("shards of different sweeps"), "{e}");
        let c1 = fake_shard(root, s(1, 3), SWEEP, "aa");
        let e = err(&[a0.clone(), c1]);
        assert!(e.starts_with("shards of different splits"), "{e}");
        let tmp2 = tempfile::tempdir().unwrap();
        let d1 = fake_shard(tmp2.path(), s(1, 2), SWEEP, "bb");
        let e = err(&[a0.clone(), d1]);
        assert!(e.starts_with("shards of different snapshots"), "{e}");
        // An unfinished shard: one record line missing.
        let rec = std::fs::read_dir(a1.join("agents"))
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .path();
        std::fs::write(&rec, "{}\n").unwrap();
        let e = err(&[a0.clone(), a1.clone()]);
        assert!(
            e.starts_with("shard 1/2 in") && e.contains("not finished: 3 of 4"),
            "{e}"
        );
        for e in [
            err(&[a0.clone(), a0.clone()]),
            err(std::slice::from_ref(&a0)),
        ] {
            assert!(!e.contains('\n'), "one line: {e}");
        }
    }

    #[test]
    fn a_whole_run_or_a_tampered_shard_is_not_merged() {
        let tmp = tempfile::tempdir().unwrap();
        let a0 = fake_shard(tmp.path(), Shard { index: 0, count: 2 }, SWEEP, "aa");
        let mut m = RunManifest::read(&a0).unwrap();
        let origin = m.shard.take();
        m.write(&a0).unwrap();
        let e = format!("{:#}", read_shard(&a0).unwrap_err());
        assert!(e.contains("not a shard"), "{e}");
        m.shard = origin.map(|mut o| {
            o.sweep_hash = "00000000".into();
            o
        });
        m.write(&a0).unwrap();
        let e = format!("{:#}", read_shard(&a0).unwrap_err());
        assert!(e.contains("does not match"), "{e}");
        let e = format!("{:#}", read_shard(&tmp.path().join("nope")).unwrap_err());
        assert!(e.contains("no such shard directory"), "{e}");
    }

    #[test]
    fn the_output_must_be_new_or_an_earlier_merge_of_the_same_sweep() {
        let tmp = tempfile::tempdir().unwrap();
        let sweep = ExperimentConfig::from_toml_str(SWEEP, "t", &[]).unwrap();
        let out = tmp.path().join("out");
        check_out(&out, &sweep, "h1").unwrap();
        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(out.join(CONFIG_FILE), sweep.to_toml_string()).unwrap();
        check_out(&out, &sweep, "h1").unwrap();
        let other = ExperimentConfig::from_toml_str(SWEEP, "t", &["seed=9".into()]).unwrap();
        assert!(check_out(&out, &other, "h2").is_err());
        std::fs::write(out.join(MANIFEST_FILE), "{}").unwrap();
        let e = check_out(&out, &sweep, "h1").unwrap_err().to_string();
        assert!(e.contains("already holds a run"), "{e}");
        let record = MergeRecord {
            sweep_hash: "h1".into(),
            snapshot_sha256: "aa".into(),
            shards: vec![],
            missing: vec![],
        };
        std::fs::write(
            out.join(MERGE_FILE),
            serde_json::to_string(&record).unwrap(),
        )
        .unwrap();
        check_out(&out, &sweep, "h1").unwrap();
        let e = check_out(&out, &sweep, "h2").unwrap_err().to_string();
        assert!(e.contains("holds a merge of sweep h1"), "{e}");
    }
}
