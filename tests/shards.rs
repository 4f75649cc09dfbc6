//! Sharded sweeps without a cluster: three `pepper sweep --shard i/3` runs (on different actor
//! counts) joined by `pepper merge` give the records (`agents/`) and tables (`report/*.csv`) of
//! one unsharded `pepper sweep`, byte for byte (how episodes were executed is only in
//! `timings/`, which the merge copies from each shard); a shard run again resumes; `pepper merge`
//! refuses gaps (unless `--partial`, which merges the given shards' agents only), overlaps and
//! shards of other sweeps or snapshots with one line.

use std::path::Path;
use std::process::{Command, Output};

use pepper::testing::{
    compare_runs, output_text, pepper_bin, printed_run_dir, timings, tiny_config,
};
use pepper_shared::runtime::RunManifest;

fn pepper(dir: &Path, args: &[&str]) -> Output {
    match Command::new(pepper_bin())
        .current_dir(dir)
        .args(args)
        .output()
    {
        Ok(o) => o,
        Err(e) => panic!("running pepper {args:?}: {e}"),
    }
}

fn ok(dir: &Path, args: &[&str]) -> String {
    let o = pepper(dir, args);
    assert!(
        o.status.success(),
        "pepper {args:?} failed:\n{}",
        output_text(&o)
    );
    output_text(&o)
}

/// The one-line error of a failing command.
fn refused(dir: &Path, args: &[&str]) -> String {
    let o = pepper(dir, args);
    assert!(
        !o.status.success(),
        "pepper {args:?} should fail:\n{}",
        output_text(&o)
    );
    let err = String::from_utf8_lossy(&o.stderr).trim().to_string();
    assert_eq!(err.lines().count(), 1, "one line: {err}");
    err
}

#[test]
fn three_shards_merge_to_the_bytes_of_the_unsharded_sweep_and_bad_merges_are_refused() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path();
    let mut cfg = tiny_config();
    cfg.runtime.runs_dir = root.join("runs");
    std::fs::write(root.join("tiny.toml"), cfg.to_toml_string()).expect("config");
    let sweep = ["sweep", "tiny.toml", "--model", "tabular", "--quiet"];
    let with = |extra: &[&str]| -> Vec<String> {
        sweep
            .iter()
            .chain(extra)
            .map(|s| s.to_string())
            .collect::<Vec<_>>()
    };

    let whole = printed_run_dir(&ok(root, &args(&with(&["--actors", "2"]))));
    let mut shards = Vec::new();
    for (i, actors) in [(0, "1"), (1, "2"), (2, "3")] {
        let out = ok(
            root,
            &args(&with(&["--shard", &format!("{i}/3"), "--actors", actors])),
        );
        assert!(out.contains("4 agents x 3 episodes"), "{out}");
        shards.push(printed_run_dir(&out));
    }
    let hash = cfg.hash8();
    for (i, dir) in shards.iter().enumerate() {
        assert_eq!(
            dir.file_name().map(|n| n.to_string_lossy().into_owned()),
            Some(format!("tiny-{hash}-shard-{i}-of-3"))
        );
        let m = RunManifest::read(dir).expect("shard manifest");
        let origin = m.shard.expect("the manifest names the shard");
        assert_eq!((origin.index, origin.count), (i as u32, 3));
        assert_eq!(origin.sweep_hash, hash);
        assert_eq!(origin.snapshot_sha256.len(), 64);
    }
    // The same shard again resumes it (here: nothing left to do).
    let again = ok(root, &args(&with(&["--shard", "1/3"])));
    assert!(again.contains("resuming run"), "{again}");
    assert!(
        again.contains("all 12 episodes are done already"),
        "{again}"
    );

    let merged = root.join("merged");
    let s: Vec<&str> = shards.iter().map(|p| p.to_str().expect("utf-8")).collect();
    let out = ok(
        root,
        &[
            "merge",
            s[2],
            s[0],
            s[1],
            "--out",
            merged.to_str().expect("utf-8"),
        ],
    );
    assert!(out.contains("merged 3 shards"), "{out}");
    if let Err(diff) = compare_runs(&whole, &merged) {
        panic!("the merged run differs from the unsharded one: {diff}");
    }
    // The execution facts: every episode once, in the unsharded run and copied from the shards
    // (agent a ran in shard a % 3, on 1, 2 and 3 actors for shards 0, 1 and 2).
    timings(&whole, &cfg).expect("the unsharded run's timings");
    let merged_timings = timings(&merged, &cfg).expect("the merged timings");
    for (agent, ts) in &merged_timings {
        let actors = [1, 2, 3][*agent as usize % 3];
        assert!(ts.iter().all(|t| t.actor < actors), "agent {agent}: {ts:?}");
    }
    assert!(merged.join("report/index.html").is_file());
    // `pepper trace` reads every shard's processes from the merged run.
    let trace = ok(root, &["trace", merged.to_str().expect("utf-8")]);
    assert!(trace.contains("shard-0-learner"), "{trace}");

    let out_dir = root.join("refused");
    let o = out_dir.to_str().expect("utf-8");
    let e = refused(root, &["merge", s[0], s[1], "--out", o]);
    assert!(
        e.starts_with("error: shard 2/3 of sweep") && e.contains("missing (given: 0/3, 1/3;"),
        "{e}"
    );
    // `--partial`: the finished shards given, their agents only, rows as in the whole sweep;
    // a merge of every shard into the same directory then replaces it.
    let part = root.join("partial");
    let p = part.to_str().expect("utf-8");
    let out = ok(root, &["merge", s[2], s[0], "--out", p, "--partial"]);
    assert!(
        out.contains("merged 2 shards") && out.contains("partial: shard 1/3 missing"),
        "{out}"
    );
    let rows = |dir: &Path| -> Vec<String> {
        std::fs::read_to_string(dir.join("report/episodes.csv"))
            .expect("episodes.csv")
            .lines()
            .map(str::to_string)
            .collect()
    };
    let agent_of = |row: &str| row.split(',').next().and_then(|a| a.parse::<u32>().ok());
    let expected: Vec<String> = rows(&whole)
        .into_iter()
        .filter(|r| agent_of(r).is_none_or(|a| a % 3 != 1))
        .collect();
    assert_eq!(rows(&part), expected, "the partial merge's rows");
    assert!(!part.join("agents/agent-00001.jsonl").exists());
    let merge_json = std::fs::read_to_string(part.join("merge.json")).expect("merge.json");
    assert!(
        merge_json.contains("\"missing\"") && merge_json.contains("1/3"),
        "{merge_json}"
    );
    ok(root, &["merge", s[0], s[1], s[2], "--out", p]);
    if let Err(diff) = compare_runs(&whole, &part) {
        panic!("the full merge over a partial one differs from the unsharded run: {diff}");
    }
    let e = refused(root, &["merge", s[0], s[1], s[1], s[2], "--out", o]);
    assert!(e.starts_with("error: shard 1/3 given twice"), "{e}");
    let other = printed_run_dir(&ok(
        root,
        &args(&with(&["--set", "agent.episodes=1", "--shard", "0/3"])),
    ));
    let e = refused(
        root,
        &[
            "merge",
            other.to_str().expect("utf-8"),
            s[1],
            s[2],
            "--out",
            o,
        ],
    );
    assert!(e.starts_with("error: shards of different sweeps"), "{e}");
    // A shard whose model bytes were different.
    let forged = root.join("forged");
    copy_dir(&shards[2], &forged);
    let mut m = RunManifest::read(&forged).expect("manifest");
    if let Some(origin) = m.shard.as_mut() {
        origin.snapshot_sha256 = "0".repeat(64);
    }
    m.write(&forged).expect("write");
    let e = refused(
        root,
        &[
            "merge",
            s[0],
            s[1],
            forged.to_str().expect("utf-8"),
            "--out",
            o,
        ],
    );
    assert!(e.starts_with("error: shards of different snapshots"), "{e}");
    // Every shard records the kernels it planned with and the snapshot's bytes.
    let here = RunManifest::read(&shards[0])
        .expect("manifest")
        .planning
        .expect("a new shard records what it planned with");
    assert_eq!(
        here.kernels,
        pepper_shared::infer::simd::instruction_set(),
        "{here:?}"
    );
    assert_eq!(
        Some(&here.snapshot_sha256),
        RunManifest::read(&shards[0])
            .expect("manifest")
            .shard
            .as_ref()
            .map(|o| &o.snapshot_sha256)
    );
    // A shard planned on another instruction set is neither merged nor resumed here.
    let elsewhere = root.join("elsewhere");
    copy_dir(&shards[2], &elsewhere);
    let mut m = RunManifest::read(&elsewhere).expect("manifest");
    let other_kernels = if here.kernels == "avx512" {
        "avx2"
    } else {
        "avx512"
    };
    if let Some(p) = m.planning.as_mut() {
        p.kernels = other_kernels.into();
    }
    m.write(&elsewhere).expect("write");
    let el = elsewhere.to_str().expect("utf-8");
    let e = refused(root, &["merge", s[0], s[1], el, "--out", o]);
    assert!(
        e.starts_with("error: shards planned on different instruction sets")
            && e.contains(other_kernels),
        "{e}"
    );
    let e = refused(root, &["sweep", "--resume", el, "--quiet"]);
    assert!(
        e.contains("the run cannot go on here") && e.contains(other_kernels),
        "{e}"
    );
    // Nor is a run whose snapshot file has changed since it started.
    let mut m = RunManifest::read(&elsewhere).expect("manifest");
    m.planning = Some(pepper_shared::runtime::PlanningOrigin {
        kernels: here.kernels.clone(),
        snapshot_sha256: "0".repeat(64),
    });
    m.write(&elsewhere).expect("write");
    let e = refused(root, &["sweep", "--resume", el, "--quiet"]);
    assert!(e.contains("the snapshot's bytes differ"), "{e}");
    let e = refused(root, &["merge", whole.to_str().expect("utf-8"), "--out", o]);
    assert!(e.contains("not a shard"), "{e}");
    assert!(!out_dir.exists(), "a refused merge writes nothing");

    let e = refused(root, &args(&with(&["--shard", "0/13"])));
    assert!(
        e.contains("the sweep has 12 agents, so at most 12 shards"),
        "{e}"
    );
    let o = pepper(root, &args(&with(&["--shard", "3/3"])));
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("--shard") && e.contains("0 <= i < n"), "{e}");
}

fn args(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for e in std::fs::read_dir(from)
        .expect("read_dir")
        .filter_map(Result::ok)
    {
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).expect("copy");
        }
    }
}

#[test]
fn slurm_dry_run_prints_the_scripts_and_a_missing_sbatch_is_one_line() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path();
    let mut cfg = tiny_config();
    cfg.runtime.runs_dir = root.join("runs");
    std::fs::write(root.join("tiny.toml"), cfg.to_toml_string()).expect("config");
    let base = [
        "sweep",
        "tiny.toml",
        "--model",
        "tabular",
        "--slurm",
        "--shards",
        "4",
        "--throttle",
        "2",
        "--time",
        "30",
        "--run-id",
        "dry",
    ];
    let mut dry = base.to_vec();
    dry.push("--dry-run");
    let out = ok(root, &dry);
    for s in ["prepare.sbatch", "shards.sbatch", "merge.sbatch"] {
        assert!(out.contains(&format!("/runs/dry/slurm/{s} <==")), "{out}");
    }
    for line in [
        "#SBATCH --array=0-3%2",
        "#SBATCH --requeue",
        "#SBATCH --signal=B:USR1@60",
        "#SBATCH --time=30",
        "--shard \"$shard/4\"",
        "sbatch --parsable --dependency=afterok:<shards>",
    ] {
        assert!(out.contains(line), "{line} in\n{out}");
    }
    assert!(!root.join("runs").exists(), "a dry run writes nothing");

    // No Slurm client on PATH: one line, nothing written.
    let empty = root.join("empty-path");
    std::fs::create_dir_all(&empty).expect("mkdir");
    let o = Command::new(pepper_bin())
        .current_dir(root)
        .env("PATH", &empty)
        .args(base)
        .output()
        .expect("pepper");
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr).trim().to_string();
    assert_eq!(
        e,
        "error: sbatch not found on PATH: --slurm needs the Slurm client commands (--dry-run \
         prints the scripts without them)"
    );
    assert!(!root.join("runs").exists());
    let e = refused(
        root,
        &[
            "sweep",
            "tiny.toml",
            "--slurm",
            "--shards",
            "13",
            "--dry-run",
        ],
    );
    assert!(
        e.contains("--shards 13: the sweep has 12 agents; allowed 1 to 12"),
        "{e}"
    );
    let e = refused(
        root,
        &["sweep", "tiny.toml", "--slurm", "--time", "1h", "--dry-run"],
    );
    assert!(e.starts_with("error: --time \"1h\": allowed"), "{e}");
    let e = refused(root, &["sweep", "tiny.toml", "--shards", "3"]);
    assert!(e.contains("need --slurm"), "{e}");
}

#[test]
fn a_failed_submission_is_one_line_and_cancels_what_was_submitted() {
    use std::os::unix::fs::PermissionsExt;
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path();
    let mut cfg = tiny_config();
    cfg.runtime.runs_dir = root.join("runs");
    std::fs::write(root.join("tiny.toml"), cfg.to_toml_string()).expect("config");
    // Stand-ins for the Slurm client: the first sbatch succeeds, the second is refused; scancel
    // writes down what it was asked to cancel.
    let bin = root.join("bin");
    std::fs::create_dir_all(&bin).expect("mkdir");
    let log = root.join("calls.log");
    let stub = |name: &str, body: &str| {
        let path = bin.join(name);
        std::fs::write(
            &path,
            format!(
                "#!/bin/sh\necho \"{name} $*\" >> '{}'\n{body}\n",
                log.display()
            ),
        )
        .expect("stub");
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    };
    stub(
        "sbatch",
        &format!(
            "if [ -e '{0}' ]; then echo 'sbatch: error: Batch job submission failed: Invalid account' >&2; exit 1; fi\ntouch '{0}'; echo '101;cluster'",
            root.join("once").display()
        ),
    );
    stub("sinfo", "echo debug");
    stub("scontrol", "exit 0");
    stub("scancel", "exit 0");
    let path = format!("{}:/usr/bin:/bin", bin.display());
    let o = Command::new(pepper_bin())
        .current_dir(root)
        .env("PATH", &path)
        .args([
            "sweep",
            "tiny.toml",
            "--model",
            "tabular",
            "--slurm",
            "--shards",
            "2",
        ])
        .args(["--partition", "debug", "--run-id", "fails"])
        .output()
        .expect("pepper");
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr).trim().to_string();
    assert_eq!(e.lines().count(), 1, "one line: {e}");
    assert!(
        e.starts_with("error: sbatch --parsable --dependency=afterok:101 ")
            && e.ends_with(
                "failed (exit status: 1): sbatch: error: Batch job submission failed: Invalid \
                 account; cancelled job 101 submitted before it"
            ),
        "{e}"
    );
    let calls = std::fs::read_to_string(&log).expect("calls");
    assert!(calls.lines().any(|l| l == "scancel 101"), "{calls}");
    assert!(root.join("runs/fails/slurm/shards.sbatch").is_file());
}
