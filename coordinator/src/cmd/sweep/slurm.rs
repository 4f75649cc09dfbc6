//! `pepper sweep <config> --slurm`: a sweep as Slurm jobs. Pepper writes and submits the batch
//! scripts; Slurm schedules them (no scheduling of our own).
//!
//! ```text
//! pepper sweep <config> --slurm [--shards N] [--throttle K] [--partition P] [--time T]
//!              [--constraint F] [--cpus-per-task C] [--actors A] [--model M] [--dry-run]
//!   runs/<run-id>/config.toml             the resolved sweep (every --set and --seeds applied)
//!   runs/<run-id>/slurm/prepare.sbatch    trains the world model once (or checks the config)
//!   runs/<run-id>/slurm/shards.sbatch     job array 0..N-1 %K, --requeue, --signal=B:USR1@60:
//!                                         task i runs `pepper sweep --shard i/N` into shards/i
//!   runs/<run-id>/slurm/merge.sbatch      afterok on the array: `pepper merge` into runs/<run-id>
//!   runs/<run-id>/slurm/jobs.json         the job ids;  slurm/logs/: the jobs' output
//!   sbatch --parsable prepare.sbatch; then the array (afterok:prepare); then the merge (afterok:array)
//! ```
//!
//! A shard task that gets `USR1` (its time limit is 60 s away) stops its shard cleanly (every
//! applied episode is checkpointed) and requeues itself; a task that Slurm requeues (preemption,
//! node failure, `scontrol requeue`) starts the same shard again, which resumes it. Everything
//! lives in the run directory, so it must be on storage that every node sees at the same path.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, bail};
use pepper_shared::config::ExperimentConfig;
use pepper_shared::rundir::CONFIG_FILE;
use pepper_shared::runtime::ModelKind;
use serde::{Deserialize, Serialize};

use crate::cmd::sweep::{SweepArgs, sweep_overlays};
use crate::run::new_run_id;

/// Seconds before the time limit at which a shard task is told to stop and requeue itself.
pub const SIGNAL_GRACE_S: u32 = 60;

/// Largest default number of shards.
pub const DEFAULT_MAX_SHARDS: u32 = 16;

/// The Slurm options of `pepper sweep --slurm`.
#[derive(Debug, Clone, Default, PartialEq, Eq, clap::Args)]
pub struct SlurmOptions {
    /// Shards, one job-array task each (with `--slurm`; default: one per agent, at most 16).
    #[arg(long, value_name = "N")]
    pub shards: Option<u32>,
    /// At most this many shard tasks at once (the array's `%K`; default: all).
    #[arg(long, value_name = "K")]
    pub throttle: Option<u32>,
    /// Slurm partition of every job (default: the cluster's default partition).
    #[arg(long, value_name = "P")]
    pub partition: Option<String>,
    /// Time limit of each job, in Slurm's format (`30`, `1:30:00`, `2-00:00:00`).
    #[arg(long, value_name = "T")]
    pub time: Option<String>,
    /// Node features every job needs (Slurm's `--constraint`, e.g. `avx512`): the planner's
    /// records depend on the kernels' instruction set, and `pepper merge` refuses shards planned
    /// on different ones, so a cluster with nodes of both kinds needs one kind picked.
    #[arg(long, value_name = "FEATURES")]
    pub constraint: Option<String>,
    /// CPUs of each job (default 1); a shard runs this many actor processes unless `--actors`.
    #[arg(long, value_name = "C")]
    pub cpus_per_task: Option<u32>,
    /// Print the batch scripts and the sbatch commands; write and submit nothing.
    #[arg(long)]
    pub dry_run: bool,
}

impl SlurmOptions {
    /// Whether any Slurm option was given.
    pub fn given(&self) -> bool {
        *self != Self::default()
    }
}

/// `slurm/jobs.json`: what was submitted.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Jobs {
    /// Job id of the model job.
    pub prepare: String,
    /// Job id of the shard array.
    pub shards: String,
    /// Job id of the merge job.
    pub merge: String,
    /// Number of shards.
    pub shard_count: u32,
}

/// One batch script: its file name and text.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Script {
    /// File name in `slurm/`.
    pub name: &'static str,
    /// The script.
    pub text: String,
}

/// Everything the scripts are made from.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The `pepper` binary the jobs run (absolute).
    pub pepper: PathBuf,
    /// The working directory of every job (absolute; relative paths of the config are resolved
    /// against it).
    pub workdir: PathBuf,
    /// The run directory (absolute).
    pub dir: PathBuf,
    /// The run id (job names).
    pub run_id: String,
    /// Shards.
    pub shards: u32,
    /// At most this many at once.
    pub throttle: u32,
    /// Actor processes per shard.
    pub actors: u32,
    /// CPUs per job.
    pub cpus: u32,
    /// Partition.
    pub partition: Option<String>,
    /// Time limit.
    pub time: Option<String>,
    /// Node features (`--constraint`).
    pub constraint: Option<String>,
    /// Planning model.
    pub model: ModelKind,
    /// The model job's command (after `pepper`).
    pub prepare: Vec<String>,
}

/// Quotes `s` for bash (single quotes unless it is plainly safe).
pub fn sh_quote(s: &str) -> String {
    let safe = !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@%".contains(c));
    if safe {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', "'\\''"))
    }
}

/// Checks a Slurm time limit: `M`, `M:S`, `H:M:S`, `D-H`, `D-H:M`, `D-H:M:S`, or `UNLIMITED`.
pub fn check_time(t: &str) -> Result<(), String> {
    let allowed = "minutes, M:S, H:M:S, D-H, D-H:M, D-H:M:S or UNLIMITED, e.g. 90 or 1:30:00";
    let bad = || format!("--time {t:?}: allowed {allowed}");
    if t.eq_ignore_ascii_case("unlimited") || t.eq_ignore_ascii_case("infinite") {
        return Ok(());
    }
    let num = |s: &str| !s.is_empty() && s.len() <= 6 && s.chars().all(|c| c.is_ascii_digit());
    let (days, rest) = match t.split_once('-') {
        Some((d, r)) => (Some(d), r),
        None => (None, t),
    };
    let parts: Vec<&str> = rest.split(':').collect();
    let ok = match days {
        Some(d) => num(d) && (1..=3).contains(&parts.len()) && parts.iter().all(|p| num(p)),
        None => (1..=3).contains(&parts.len()) && parts.iter().all(|p| num(p)),
    };
    let nonzero = t.chars().any(|c| c.is_ascii_digit() && c != '0');
    if ok && nonzero { Ok(()) } else { Err(bad()) }
}

/// Checks a node-feature expression for `--constraint`: feature names (letters, digits, `_ - .
/// :`) joined by `&`, `|` or `,`, optionally with Slurm's `[...]`, `(...)` and `*N`.
pub fn check_constraint(c: &str) -> Result<(), String> {
    let ok = !c.is_empty()
        && c.len() <= 256
        && c.chars()
            .all(|ch| ch.is_ascii_alphanumeric() || "_-.:&|,[]()*".contains(ch))
        && c.chars().any(|ch| ch.is_ascii_alphanumeric());
    if ok {
        Ok(())
    } else {
        Err(format!(
            "--constraint {c:?}: allowed Slurm node features (letters, digits, _ - . :) joined \
             by & | or , (e.g. avx512 or \"avx512&highmem\")"
        ))
    }
}

/// Checks a partition name (what may safely go into a script).
pub fn check_partition_name(p: &str) -> Result<(), String> {
    if !p.is_empty()
        && p.len() <= 64
        && p.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
    {
        Ok(())
    } else {
        Err(format!(
            "--partition {p:?}: allowed a Slurm partition name (letters, digits, - _ .)"
        ))
    }
}

fn header(plan: &Plan, job: &str, log: &str) -> String {
    let mut h = String::from("#!/bin/bash\n");
    h.push_str(&format!(
        "#SBATCH --job-name=pepper-{}-{job}\n",
        plan.run_id
    ));
    h.push_str(&format!(
        "#SBATCH --output={}\n",
        sh_quote(&plan.dir.join("slurm/logs").join(log).to_string_lossy())
    ));
    h.push_str(&format!(
        "#SBATCH --chdir={}\n",
        sh_quote(&plan.workdir.to_string_lossy())
    ));
    h.push_str("#SBATCH --nodes=1\n#SBATCH --ntasks=1\n");
    h.push_str(&format!("#SBATCH --cpus-per-task={}\n", plan.cpus));
    if let Some(p) = &plan.partition {
        h.push_str(&format!("#SBATCH --partition={p}\n"));
    }
    if let Some(t) = &plan.time {
        h.push_str(&format!("#SBATCH --time={t}\n"));
    }
    if let Some(c) = &plan.constraint {
        // check_constraint keeps it to characters that need no quoting.
        h.push_str(&format!("#SBATCH --constraint={c}\n"));
    }
    h
}

/// The three batch scripts of a plan: the model job, the shard array and the merge job.
pub fn scripts(plan: &Plan) -> Vec<Script> {
    let q = |p: &Path| sh_quote(&p.to_string_lossy());
    let pepper = q(&plan.pepper);
    let config = q(&plan.dir.join(CONFIG_FILE));
    let n = plan.shards;

    let mut prepare = header(plan, "prepare", "prepare-%j.out");
    prepare.push_str("set -euo pipefail\n");
    prepare.push_str(&format!(
        "exec {pepper} {}\n",
        plan.prepare
            .iter()
            .map(|a| sh_quote(a))
            .collect::<Vec<_>>()
            .join(" ")
    ));

    let mut shards = header(plan, "shards", "shard-%a.out");
    let last = n - 1;
    shards.push_str(&format!(
        "#SBATCH --array=0-{last}%{}\n#SBATCH --requeue\n#SBATCH --open-mode=append\n\
         #SBATCH --signal=B:USR1@{SIGNAL_GRACE_S}\n",
        plan.throttle
    ));
    shards.push_str(&format!(
        r#"# Shard i of {n} = job-array task i. USR1 ({SIGNAL_GRACE_S} s before the time limit): stop the
# shard cleanly and requeue this task; TERM (scancel, preemption, requeue): stop it cleanly.
# A task that runs again resumes its shard from the learner's checkpoints.
set -u
shard="${{SLURM_ARRAY_TASK_ID:?not a Slurm job-array task}}"
echo "shard $shard/{n}: job ${{SLURM_ARRAY_JOB_ID:-}}_$shard, start ${{SLURM_RESTART_COUNT:-0}}, on $(hostname)"
{pepper} sweep {config} --model {model} --shard "$shard/{n}" \
  --run-dir {shard_dir}"/$shard" --actors {actors} --quiet &
pid=$!
requeue=0
trap 'requeue=1; kill -TERM "$pid" 2>/dev/null' USR1
trap 'kill -TERM "$pid" 2>/dev/null' TERM
while :; do
  wait "$pid"
  rc=$?
  # A trapped signal ends `wait` early: wait again until pepper has stopped.
  if [ "$rc" -le 128 ] || ! kill -0 "$pid" 2>/dev/null; then break; fi
done
if [ "$requeue" = 1 ]; then
  echo "shard $shard: time limit near, shard stopped (exit $rc); requeueing the task"
  exec scontrol requeue "${{SLURM_ARRAY_JOB_ID}}_$shard"
fi
exit "$rc"
"#,
        model = plan.model.name(),
        shard_dir = q(&plan.dir.join("shards")),
        actors = plan.actors,
    ));

    let mut merge = header(plan, "merge", "merge-%j.out");
    merge.push_str("set -euo pipefail\n");
    let dirs: Vec<String> = (0..n)
        .map(|i| q(&plan.dir.join("shards").join(i.to_string())))
        .collect();
    merge.push_str(&format!(
        "exec {pepper} merge {} --out {}\n",
        dirs.join(" "),
        q(&plan.dir)
    ));
    vec![
        Script {
            name: "prepare.sbatch",
            text: prepare,
        },
        Script {
            name: "shards.sbatch",
            text: shards,
        },
        Script {
            name: "merge.sbatch",
            text: merge,
        },
    ]
}

/// Runs a Slurm client command; returns its stdout, or one line saying what failed.
fn slurm_cmd(program: &str, args: &[String]) -> anyhow::Result<String> {
    let out = Command::new(program).args(args).output().map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            anyhow::anyhow!(
                "{program} not found on PATH: --slurm needs the Slurm client commands \
                 (--dry-run prints the scripts without them)"
            )
        } else {
            anyhow::anyhow!("cannot run {program}: {e}")
        }
    })?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let line = err
            .lines()
            .map(str::trim)
            .find(|l| !l.is_empty())
            .unwrap_or("no message");
        bail!(
            "{program} {} failed ({}): {line}",
            args.join(" "),
            out.status
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Whether a program is on `PATH`.
fn on_path(program: &str) -> bool {
    std::env::var_os("PATH")
        .is_some_and(|paths| std::env::split_paths(&paths).any(|d| d.join(program).is_file()))
}

/// The cluster's partitions (`sinfo -h -o %R`).
fn partitions() -> anyhow::Result<Vec<String>> {
    let text = slurm_cmd("sinfo", &["-h".into(), "-o".into(), "%R".into()])?;
    let mut out: Vec<String> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(String::from)
        .collect();
    out.sort();
    out.dedup();
    Ok(out)
}

/// Submits one script; returns its job id (`sbatch --parsable` prints `id[;cluster]`).
fn submit(script: &Path, dependency: Option<&str>) -> anyhow::Result<String> {
    let mut args = vec!["--parsable".to_string()];
    if let Some(dep) = dependency {
        args.push(format!("--dependency=afterok:{dep}"));
        args.push("--kill-on-invalid-dep=yes".into());
    }
    args.push(script.to_string_lossy().into_owned());
    let out = slurm_cmd("sbatch", &args)?;
    let id = out
        .trim()
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_string();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        bail!(
            "sbatch {} printed no job id (got {:?})",
            script.display(),
            out.trim()
        );
    }
    Ok(id)
}

/// `pepper sweep <config> --slurm`: returns the run directory.
pub fn run(args: &SweepArgs) -> anyhow::Result<PathBuf> {
    let opts = &args.slurm_opts;
    let Some(config) = &args.config else {
        bail!("--slurm needs the sweep's config file");
    };
    let cfg = ExperimentConfig::load(config, &sweep_overlays(args))?;
    if let Some(own) = cfg.sweep.shard {
        bail!(
            "{} names sweep.shard = {own}; --slurm splits the whole sweep itself",
            config.display()
        );
    }
    let agents = cfg.agents().len() as u32;
    let (shards, throttle, cpus, actors) = sizes(args, agents)?;
    check_cluster(opts)?;
    let run_id = args.run_id.clone().unwrap_or_else(|| new_run_id(&cfg));
    pepper_shared::protocol::validate_run_id(&run_id).map_err(anyhow::Error::msg)?;
    let workdir = std::env::current_dir().context("the current directory")?;
    let dir = workdir.join(&cfg.runtime.runs_dir).join(&run_id);
    let pepper = std::env::current_exe().context("locating the pepper binary")?;
    let config_path = dir.join(CONFIG_FILE).to_string_lossy().into_owned();
    let prepare = match (args.model, &cfg.runtime.snapshot) {
        (ModelKind::Snapshot, None) => vec!["train".into(), config_path],
        _ => vec!["config".into(), config_path],
    };
    let plan = Plan {
        pepper,
        workdir,
        dir: dir.clone(),
        run_id: run_id.clone(),
        shards,
        throttle,
        actors,
        cpus,
        partition: opts.partition.clone(),
        time: opts.time.clone(),
        constraint: opts.constraint.clone(),
        model: args.model,
        prepare,
    };
    let scripts = scripts(&plan);
    let slurm_dir = dir.join("slurm");
    if opts.dry_run {
        print_dry_run(&scripts, &dir);
        return Ok(dir);
    }
    if dir.exists() {
        bail!("run directory {} already exists", dir.display());
    }
    std::fs::create_dir_all(slurm_dir.join("logs"))
        .with_context(|| format!("creating {}", slurm_dir.join("logs").display()))?;
    std::fs::create_dir_all(dir.join("shards"))
        .with_context(|| format!("creating {}", dir.join("shards").display()))?;
    pepper_shared::rundir::create_folders(&dir)?;
    pepper_shared::rundir::write_config(&dir, &cfg)?;
    for s in &scripts {
        let path = slurm_dir.join(s.name);
        std::fs::write(&path, &s.text).with_context(|| format!("writing {}", path.display()))?;
    }
    pepper_shared::telemetry::init(Some(&pepper_shared::rundir::trace_file(&dir, "submit")))?;
    let jobs = submit_all(&slurm_dir, shards)?;
    let text = serde_json::to_string_pretty(&jobs).context("encoding jobs.json")? + "\n";
    std::fs::write(slurm_dir.join("jobs.json"), text)
        .with_context(|| format!("writing {}", slurm_dir.join("jobs.json").display()))?;
    tracing::info!(?jobs, dir = %dir.display(), "submitted");
    print_submitted(&plan, &jobs, agents, cfg.agent.episodes);
    println!("run directory: {}", dir.display());
    Ok(dir)
}

/// `--shards`, `--throttle`, `--cpus-per-task` and the actors per shard, checked against the
/// sweep's `agents`.
fn sizes(args: &SweepArgs, agents: u32) -> anyhow::Result<(u32, u32, u32, u32)> {
    let opts = &args.slurm_opts;
    let shards = opts.shards.unwrap_or(agents.min(DEFAULT_MAX_SHARDS));
    if !(1..=agents).contains(&shards) {
        bail!("--shards {shards}: the sweep has {agents} agents; allowed 1 to {agents}");
    }
    let throttle = opts.throttle.unwrap_or(shards);
    if !(1..=shards).contains(&throttle) {
        bail!("--throttle {throttle}: allowed 1 to {shards} (the number of shards)");
    }
    let cpus = opts.cpus_per_task.unwrap_or(1);
    if !(1..=1024).contains(&cpus) {
        bail!("--cpus-per-task {cpus}: allowed 1 to 1024");
    }
    let actors = crate::run::check_actors(args.actors.unwrap_or(cpus.min(64)))?;
    Ok((shards, throttle, cpus, actors))
}

/// `--time` and `--partition` checked, and (unless `--dry-run`) the Slurm commands on PATH and
/// the partition known to `sinfo`.
fn check_cluster(opts: &SlurmOptions) -> anyhow::Result<()> {
    if let Some(t) = &opts.time {
        check_time(t).map_err(anyhow::Error::msg)?;
    }
    if let Some(p) = &opts.partition {
        check_partition_name(p).map_err(anyhow::Error::msg)?;
    }
    if let Some(c) = &opts.constraint {
        check_constraint(c).map_err(anyhow::Error::msg)?;
    }
    if !opts.dry_run {
        for program in ["sbatch", "sinfo", "scontrol"] {
            if !on_path(program) {
                bail!(
                    "{program} not found on PATH: --slurm needs the Slurm client commands \
                     (--dry-run prints the scripts without them)"
                );
            }
        }
    }
    if let Some(p) = &opts.partition
        && (!opts.dry_run || on_path("sinfo"))
    {
        let known = partitions()?;
        if !known.iter().any(|k| k == p) {
            bail!(
                "--partition {p}: no such partition (sinfo lists: {})",
                if known.is_empty() {
                    "none".to_string()
                } else {
                    known.join(", ")
                }
            );
        }
    }
    Ok(())
}

/// `--dry-run`: the scripts and the commands that would run.
fn print_dry_run(scripts: &[Script], dir: &Path) {
    let slurm_dir = dir.join("slurm");
    for s in scripts {
        println!("# ==> {} <==", slurm_dir.join(s.name).display());
        print!("{}", s.text);
        println!();
    }
    println!(
        "# would write {} (the resolved sweep) and run:",
        dir.join(CONFIG_FILE).display()
    );
    println!(
        "#   sbatch --parsable {}",
        slurm_dir.join("prepare.sbatch").display()
    );
    println!(
        "#   sbatch --parsable --dependency=afterok:<prepare> {}",
        slurm_dir.join("shards.sbatch").display()
    );
    println!(
        "#   sbatch --parsable --dependency=afterok:<shards> {}",
        slurm_dir.join("merge.sbatch").display()
    );
}

/// Submits the model job, the shard array after it and the merge job after that; a failure
/// cancels what was submitted before it.
fn submit_all(slurm_dir: &Path, shards: u32) -> anyhow::Result<Jobs> {
    let mut submitted: Vec<String> = Vec::new();
    let result = (|| -> anyhow::Result<Jobs> {
        let prepare = submit(&slurm_dir.join("prepare.sbatch"), None)?;
        submitted.push(prepare.clone());
        let array = submit(&slurm_dir.join("shards.sbatch"), Some(&prepare))?;
        submitted.push(array.clone());
        let merge = submit(&slurm_dir.join("merge.sbatch"), Some(&array))?;
        submitted.push(merge.clone());
        Ok(Jobs {
            prepare,
            shards: array,
            merge,
            shard_count: shards,
        })
    })();
    match result {
        Ok(jobs) => Ok(jobs),
        Err(e) => {
            if submitted.is_empty() {
                return Err(e);
            }
            // Leave nothing half-submitted behind.
            let cancelled = slurm_cmd("scancel", &submitted).is_ok();
            tracing::info!(jobs = ?submitted, cancelled, "after a failed submission");
            bail!(
                "{e:#}; {} job {} submitted before it",
                if cancelled {
                    "cancelled"
                } else {
                    "could not cancel"
                },
                submitted.join(", ")
            );
        }
    }
}

/// What was submitted and how to follow it.
fn print_submitted(plan: &Plan, jobs: &Jobs, agents: u32, episodes: u32) {
    let (run_id, shards, throttle, dir) = (&plan.run_id, plan.shards, plan.throttle, &plan.dir);
    let slurm_dir = dir.join("slurm");
    println!(
        "submitted sweep {run_id}: {agents} agents x {} episodes in {shards} shards (at most {throttle} at once)",
        episodes
    );
    println!(
        "  job {:<10} model ({})",
        jobs.prepare,
        plan.prepare.first().map(String::as_str).unwrap_or("")
    );
    println!(
        "  job {:<10} shards, array 0-{}%{throttle}, after {}",
        jobs.shards,
        shards - 1,
        jobs.prepare
    );
    println!(
        "  job {:<10} merge and report, after {}",
        jobs.merge, jobs.shards
    );
    println!("follow:");
    println!(
        "  squeue -j {},{},{}",
        jobs.prepare, jobs.shards, jobs.merge
    );
    println!(
        "  tail -f {}",
        slurm_dir.join("logs").join("shard-*.out").display()
    );
    println!(
        "  pepper trace {}",
        dir.join("shards").join("<i>").display()
    );
    println!(
        "results: {} once job {} ends",
        dir.join(pepper_shared::rundir::REPORT_DIR)
            .join("index.html")
            .display(),
        jobs.merge
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> Plan {
        Plan {
            pepper: "/opt/pepper/bin/pepper".into(),
            workdir: "/shared/work".into(),
            dir: "/shared/work/runs/q-1".into(),
            run_id: "q-1".into(),
            shards: 3,
            throttle: 2,
            actors: 4,
            cpus: 4,
            partition: Some("short".into()),
            time: Some("1:00:00".into()),
            constraint: Some("avx512".into()),
            model: ModelKind::Tabular,
            prepare: vec!["config".into(), "/shared/work/runs/q-1/config.toml".into()],
        }
    }

    #[test]
    fn the_scripts_hold_the_array_requeue_signal_and_dependencies_inputs() {
        let s = scripts(&plan());
        assert_eq!(
            s.iter().map(|s| s.name).collect::<Vec<_>>(),
            ["prepare.sbatch", "shards.sbatch", "merge.sbatch"]
        );
        for script in &s {
            assert!(script.text.starts_with("#!/bin/bash\n"));
            assert!(script.text.contains("#SBATCH --partition=short\n"));
            assert!(script.text.contains("#SBATCH --time=1:00:00\n"));
            assert!(script.text.contains("#SBATCH --cpus-per-task=4\n"));
            assert!(script.text.contains("#SBATCH --chdir=/shared/work\n"));
            assert!(script.text.contains("#SBATCH --constraint=avx512\n"));
        }
        assert!(
            s[0].text
                .contains("exec /opt/pepper/bin/pepper config /shared/work/runs/q-1/config.toml\n")
        );
        let array = &s[1].text;
        for line in [
            "#SBATCH --array=0-2%2\n",
            "#SBATCH --requeue\n",
            "#SBATCH --signal=B:USR1@60\n",
            "#SBATCH --output=/shared/work/runs/q-1/slurm/logs/shard-%a.out\n",
            "--shard \"$shard/3\"",
            "--run-dir /shared/work/runs/q-1/shards\"/$shard\" --actors 4 --quiet &\n",
            "--model tabular",
            "exec scontrol requeue \"${SLURM_ARRAY_JOB_ID}_$shard\"",
        ] {
            assert!(array.contains(line), "{line} in\n{array}");
        }
        assert!(s[2].text.contains(
            "merge /shared/work/runs/q-1/shards/0 /shared/work/runs/q-1/shards/1 \
             /shared/work/runs/q-1/shards/2 --out /shared/work/runs/q-1\n"
        ));
        let mut p = plan();
        p.partition = None;
        p.time = None;
        p.constraint = None;
        p.dir = "/shared/my runs/q-1".into();
        let s = scripts(&p);
        assert!(
            !s[1].text.contains("--partition")
                && !s[1].text.contains("--time")
                && !s[1].text.contains("--constraint")
        );
        assert!(
            s[2].text.contains("'/shared/my runs/q-1/shards/0'"),
            "{}",
            s[2].text
        );
    }

    #[test]
    fn quoting_keeps_plain_words_and_quotes_the_rest() {
        assert_eq!(sh_quote("/a/b-c_d.toml"), "/a/b-c_d.toml");
        assert_eq!(sh_quote("a b"), "'a b'");
        assert_eq!(sh_quote("it's"), "'it'\\''s'");
        assert_eq!(sh_quote(""), "''");
        assert_eq!(sh_quote("$HOME"), "'$HOME'");
    }

    #[test]
    fn time_limits_in_slurm_formats_pass_and_others_are_refused() {
        for ok in [
            "30",
            "0:30",
            "1:30:00",
            "2-00",
            "2-12:00",
            "1-00:00:00",
            "UNLIMITED",
        ] {
            assert_eq!(check_time(ok), Ok(()), "{ok}");
        }
        for bad in ["", "0", "1h", "1:2:3:4", "-1", "a-1", "1-", "00:00"] {
            let e = check_time(bad).unwrap_err();
            assert!(
                e.starts_with("--time") && e.contains("allowed"),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn constraints_that_could_break_a_script_are_refused() {
        for good in ["avx512", "avx512&highmem", "[rack1|rack2]", "intel*2,fast"] {
            assert!(check_constraint(good).is_ok(), "{good:?}");
        }
        for bad in ["", "a b", "x;rm", "$(id)", "a\nb", "'q'", "&|"] {
            let e = check_constraint(bad).unwrap_err();
            assert!(e.starts_with("--constraint"), "{e}");
        }
    }

    #[test]
    fn partition_names_that_could_break_a_script_are_refused() {
        assert!(check_partition_name("gpu-a100_long.x").is_ok());
        for bad in ["", "a b", "a;rm", "a\nb", "$(x)"] {
            assert!(check_partition_name(bad).is_err(), "{bad:?}");
        }
    }
}
