//! `pepper sweep --slurm` on a real Slurm cluster (`scripts/slurm-local.sh start`: munge,
//! slurmctld and two emulated slurmd nodes on this machine): a 3-shard sweep through `sbatch`
//! merges to the bytes of the unsharded sweep (its records in `agents/` and its tables in
//! `report/*.csv`; the execution facts are only in `timings/`), also when a shard is killed
//! mid-run and requeued with `scontrol requeue`; and nothing is left running, queued or in
//! /dev/shm afterwards.
//!
//! Where no cluster answers (`sinfo` fails), each test prints why and passes without running;
//! with `PEPPER_REQUIRE_SLURM` set (as `.ci/run` does after starting the cluster), a missing
//! cluster fails the tests instead.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use pepper::hold::HOLD_RELEASE_FILE;
use pepper::testing::{
    compare_runs, leftovers, output_text, pepper_bin, printed_run_dir, testkit_bin, tiny_config,
};
use pepper_shared::runtime::RunManifest;

/// How long a test waits for the cluster to get through a sweep.
const CLUSTER_WAIT: Duration = Duration::from_secs(420);

/// The tests share one small cluster: one at a time.
static CLUSTER: Mutex<()> = Mutex::new(());

fn sh(program: &str, args: &[&str]) -> Output {
    match Command::new(program).args(args).output() {
        Ok(o) => o,
        Err(e) => panic!("running {program} {args:?}: {e}"),
    }
}

/// The partition to use, or `None` (after printing why) when no cluster answers.
fn cluster() -> Option<String> {
    let reason = match Command::new("sinfo").args(["-h", "-o", "%R %a"]).output() {
        Err(e) => format!("sinfo cannot run ({e})"),
        Ok(o) if !o.status.success() => {
            format!(
                "sinfo failed: {}",
                output_text(&o).lines().next().unwrap_or("")
            )
        }
        Ok(o) => {
            let out = String::from_utf8_lossy(&o.stdout).into_owned();
            match out
                .lines()
                .filter_map(|l| l.split_once(' '))
                .find(|(_, avail)| avail.trim() == "up")
            {
                Some((p, _)) => return Some(p.to_string()),
                None => format!("sinfo lists no partition that is up: {out:?}"),
            }
        }
    };
    if std::env::var_os("PEPPER_REQUIRE_SLURM").is_some() {
        panic!("PEPPER_REQUIRE_SLURM is set, but no Slurm cluster answers: {reason}");
    }
    eprintln!(
        "skipped: no Slurm cluster here: {reason}; start one with scripts/slurm-local.sh start"
    );
    None
}

/// Cancels the sweep's jobs if a test ends early, so nothing keeps running.
struct Jobs(Vec<String>);

impl Drop for Jobs {
    fn drop(&mut self) {
        if !self.0.is_empty() {
            let _ = Command::new("scancel").args(&self.0).output();
        }
    }
}

/// The tiny sweep's config in `root/tiny.toml` (runs under `root/runs`).
fn write_config(root: &Path) {
    let mut cfg = tiny_config();
    cfg.runtime.runs_dir = root.join("runs");
    std::fs::write(root.join("tiny.toml"), cfg.to_toml_string()).expect("config");
}

/// Runs `pepper` (`pepper-testkit` when `--hold-after` is among the arguments: the hold is a
/// test tool, and the scripts it submits then run the testkit too).
fn pepper(root: &Path, args: &[&str]) -> String {
    let bin = if args.contains(&"--hold-after") {
        testkit_bin()
    } else {
        pepper_bin()
    };
    let o = match Command::new(bin).current_dir(root).args(args).output() {
        Ok(o) => o,
        Err(e) => panic!("running pepper {args:?}: {e}"),
    };
    assert!(
        o.status.success(),
        "pepper {args:?} failed:\n{}",
        output_text(&o)
    );
    output_text(&o)
}

/// The unsharded sweep (the reference), without Slurm.
fn unsharded(root: &Path) -> PathBuf {
    printed_run_dir(&pepper(
        root,
        &[
            "sweep",
            "tiny.toml",
            "--model",
            "tabular",
            "--actors",
            "2",
            "--quiet",
        ],
    ))
}

/// Submits the 3-shard sweep; returns its run directory and the jobs.
fn submit(root: &Path, partition: &str, run_id: &str, extra: &[&str]) -> (PathBuf, Jobs) {
    let mut args = vec![
        "sweep",
        "tiny.toml",
        "--model",
        "tabular",
        "--slurm",
        "--shards",
        "3",
        "--partition",
        partition,
        "--run-id",
        run_id,
    ];
    args.extend_from_slice(extra);
    let out = pepper(root, &args);
    let dir = printed_run_dir(&out);
    let jobs: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("slurm/jobs.json")).expect("jobs.json"),
    )
    .expect("jobs.json is JSON");
    let ids: Vec<String> = ["prepare", "shards", "merge"]
        .iter()
        .map(|k| jobs[k].as_str().expect("a job id").to_string())
        .collect();
    assert!(
        out.contains(&format!("squeue -j {}", ids.join(","))),
        "{out}"
    );
    (dir, Jobs(ids))
}

/// The logs of a sweep's jobs, for failure messages.
fn logs(dir: &Path) -> String {
    let mut out = String::new();
    if let Ok(entries) = std::fs::read_dir(dir.join("slurm/logs")) {
        let mut paths: Vec<PathBuf> = entries.filter_map(Result::ok).map(|e| e.path()).collect();
        paths.sort();
        for p in paths {
            out.push_str(&format!(
                "--- {}\n{}\n",
                p.display(),
                std::fs::read_to_string(&p).unwrap_or_default()
            ));
        }
    }
    out
}

fn wait_until(what: &str, dir: &Path, mut cond: impl FnMut() -> bool) {
    let until = Instant::now() + CLUSTER_WAIT;
    while !cond() {
        if Instant::now() >= until {
            let q = output_text(&sh("squeue", &[]));
            panic!("timed out waiting for {what}\nsqueue:\n{q}\n{}", logs(dir));
        }
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// Whether none of `jobs` is pending or running any more.
fn all_ended(jobs: &Jobs) -> bool {
    let o = sh("squeue", &["-h", "-o", "%i %T", "-j", &jobs.0.join(",")]);
    o.status.success() && String::from_utf8_lossy(&o.stdout).trim().is_empty()
}

fn job_state(id: &str) -> String {
    let o = sh("scontrol", &["show", "job", id]);
    let t = String::from_utf8_lossy(&o.stdout).into_owned();
    t.split_whitespace()
        .find_map(|w| w.strip_prefix("JobState="))
        .unwrap_or("unknown")
        .to_string()
}

/// Episodes recorded in a run directory so far.
fn episodes(dir: &Path) -> usize {
    std::fs::read_dir(dir.join("agents"))
        .map(|d| {
            d.filter_map(Result::ok)
                .map(|e| {
                    std::fs::read_to_string(e.path())
                        .map(|t| t.lines().count())
                        .unwrap_or(0)
                })
                .sum()
        })
        .unwrap_or(0)
}

/// Waits for the sweep's jobs, then checks the merge, the bytes and what is left behind.
fn finish_and_check(dir: &Path, jobs: &Jobs, reference: &Path) {
    wait_until("the sweep's jobs to end", dir, || all_ended(jobs));
    for id in &jobs.0 {
        let state = job_state(id);
        assert_eq!(state, "COMPLETED", "job {id}: {state}\n{}", logs(dir));
    }
    if let Err(diff) = compare_runs(reference, dir) {
        panic!(
            "the merged Slurm sweep differs from the unsharded one: {diff}\n{}",
            logs(dir)
        );
    }
    assert!(dir.join("report/index.html").is_file());
    for i in 0..3 {
        let shard = dir.join("shards").join(i.to_string());
        let m = RunManifest::read(&shard).expect("shard manifest");
        let left = leftovers(&m.run_id, &shard, &[]);
        assert!(left.is_empty(), "shard {i} left: {left:#?}");
    }
    let left = leftovers("", dir, &[]);
    let procs: Vec<&String> = left.iter().filter(|l| l.starts_with("process")).collect();
    assert!(procs.is_empty(), "processes left: {procs:#?}");
}

#[test]
fn a_three_shard_sweep_through_sbatch_merges_to_the_bytes_of_the_unsharded_sweep() {
    let Some(partition) = cluster() else { return };
    let _one = CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path();
    write_config(root);
    let reference = unsharded(root);
    let run_id = format!("sl{}-plain", std::process::id());
    let (dir, jobs) = submit(root, &partition, &run_id, &[]);
    finish_and_check(&dir, &jobs, &reference);
    let merge: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("merge.json")).expect("merge.json"))
            .expect("merge.json is JSON");
    assert_eq!(merge["shards"].as_array().map(Vec::len), Some(3));
    drop(jobs);
}

#[test]
fn a_shard_killed_mid_run_and_requeued_still_merges_to_the_same_bytes() {
    let Some(partition) = cluster() else { return };
    let _one = CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path();
    write_config(root);
    let reference = unsharded(root);
    let run_id = format!("sl{}-requeue", std::process::id());
    // Every shard's learner holds after 2 of its 12 episodes until `hold.release` exists: a
    // well-defined mid-run point.
    let (dir, jobs) = submit(root, &partition, &run_id, &["--hold-after", "2"]);
    let shard1 = dir.join("shards/1");
    wait_until("shard 1 to hold after 2 episodes", &dir, || {
        episodes(&shard1) >= 2
    });
    let task = format!("{}_1", jobs.0[1]);
    let o = sh("scontrol", &["requeue", &task]);
    assert!(
        o.status.success(),
        "scontrol requeue {task}: {}",
        output_text(&o)
    );
    wait_until("the requeued task to be pending", &dir, || {
        let o = sh("squeue", &["-h", "-o", "%T", "-j", &task]);
        String::from_utf8_lossy(&o.stdout).trim() == "PENDING"
    });
    // Slurm delays a requeued job by about two minutes; start it in a few seconds instead. Not
    // at once: the kill revoked the task's job credential, and slurmd refuses ("Job credential
    // revoked", the task then ends as failed without running) a relaunch whose new credential
    // was made in the same second as the revocation (credential times are whole seconds).
    let o = sh(
        "scontrol",
        &["update", &format!("jobid={task}"), "StartTime=now+3"],
    );
    assert!(
        o.status.success(),
        "scontrol update {task}: {}",
        output_text(&o)
    );
    let log = dir.join("slurm/logs/shard-1.out");
    wait_until("shard 1 to resume", &dir, || {
        std::fs::read_to_string(&log)
            .is_ok_and(|t| t.contains("continuing from the learner's checkpoints"))
    });
    let log_text = std::fs::read_to_string(&log).expect("shard log");
    assert!(log_text.contains("start 1, on"), "{log_text}");
    assert!(log_text.contains("2 of 12 episodes done"), "{log_text}");
    for i in 0..3 {
        let shard = dir.join("shards").join(i.to_string());
        std::fs::create_dir_all(&shard).expect("shard dir");
        std::fs::write(shard.join(HOLD_RELEASE_FILE), b"").expect("release");
    }
    finish_and_check(&dir, &jobs, &reference);
    drop(jobs);
}

#[test]
fn an_unknown_partition_is_refused_with_one_line_naming_the_known_ones() {
    let Some(partition) = cluster() else { return };
    let _one = CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path();
    write_config(root);
    let run = |args: &[&str]| -> String {
        let o = Command::new(pepper_bin())
            .current_dir(root)
            .args(args)
            .output()
            .expect("pepper");
        assert!(
            !o.status.success(),
            "pepper {args:?} should fail:\n{}",
            output_text(&o)
        );
        let e = String::from_utf8_lossy(&o.stderr).trim().to_string();
        assert_eq!(e.lines().count(), 1, "one line: {e}");
        e
    };
    let base = ["sweep", "tiny.toml", "--model", "tabular", "--slurm"];
    let mut args = base.to_vec();
    args.extend(["--partition", "no-such-partition"]);
    let e = run(&args);
    assert!(
        e.starts_with("error: --partition no-such-partition: no such partition (sinfo lists: ")
            && e.contains(&partition),
        "{e}"
    );
}
