//! Sharded sweeps without a cluster: three `pepper sweep --shard i/3` runs (on different actor
//! counts) joined by `pepper merge` give the records and tables of one unsharded `pepper sweep`,
//! byte for byte up to the execution fields (`actor`, `planning_ms`); a shard run again resumes;
//! `pepper merge` refuses gaps, overlaps and shards of other sweeps or snapshots with one line.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use pepper::testing::{compare_runs, pepper_bin, tiny_config};
use pepper_shared::runtime::RunManifest;

fn pepper(dir: &Path, args: &[&str]) -> Output {
    match Command::new(pepper_bin()).current_dir(dir).args(args).output() {
        Ok(o) => o,
        Err(e) => panic!("running pepper {args:?}: {e}"),
    }
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn ok(dir: &Path, args: &[&str]) -> String {
    let o = pepper(dir, args);
    assert!(o.status.success(), "pepper {args:?} failed:\n{}", text(&o));
    text(&o)
}

/// The one-line error of a failing command.
fn refused(dir: &Path, args: &[&str]) -> String {
    let o = pepper(dir, args);
    assert!(!o.status.success(), "pepper {args:?} should fail:\n{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr).trim().to_string();
    assert_eq!(err.lines().count(), 1, "one line: {err}");
    err
}

fn run_dir(output: &str) -> PathBuf {
    match output
        .lines()
        .find_map(|l| l.strip_prefix("run directory: "))
    {
        Some(d) => PathBuf::from(d.trim()),
        None => panic!("no run directory in:\n{output}"),
    }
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
    let args = |v: &Vec<String>| v.iter().map(String::as_str).collect::<Vec<_>>().clone();

    let whole = run_dir(&ok(root, &args(&with(&["--actors", "2"]))));
    let mut shards = Vec::new();
    for (i, actors) in [(0, "1"), (1, "2"), (2, "3")] {
        let out = ok(
            root,
            &args(&with(&["--shard", &format!("{i}/3"), "--actors", actors])),
        );
        assert!(out.contains("4 agents x 3 episodes"), "{out}");
        shards.push(run_dir(&out));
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
    assert!(again.contains("all 12 episodes are done already"), "{again}");

    let merged = root.join("merged");
    let s: Vec<&str> = shards.iter().map(|p| p.to_str().expect("utf-8")).collect();
    let out = ok(
        root,
        &["merge", s[2], s[0], s[1], "--out", merged.to_str().expect("utf-8")],
    );
    assert!(out.contains("merged 3 shards"), "{out}");
    if let Err(diff) = compare_runs(&whole, &merged) {
        panic!("the merged run differs from the unsharded one: {diff}");
    }
    assert!(merged.join("report/index.html").is_file());
    // `pepper trace` reads every shard's processes from the merged run.
    let trace = ok(root, &["trace", merged.to_str().expect("utf-8")]);
    assert!(trace.contains("shard-0-learner"), "{trace}");

    let out_dir = root.join("refused");
    let o = out_dir.to_str().expect("utf-8");
    let e = refused(root, &["merge", s[0], s[1], "--out", o]);
    assert!(
        e.starts_with("error: shard 2/3 of sweep") && e.contains("missing (given: 0/3, 1/3)"),
        "{e}"
    );
    let e = refused(root, &["merge", s[0], s[1], s[1], s[2], "--out", o]);
    assert!(e.starts_with("error: shard 1/3 given twice"), "{e}");
    let other = run_dir(&ok(
        root,
        &args(&with(&["--set", "agent.episodes=1", "--shard", "0/3"])),
    ));
    let e = refused(root, &["merge", other.to_str().expect("utf-8"), s[1], s[2], "--out", o]);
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
        &["merge", s[0], s[1], forged.to_str().expect("utf-8"), "--out", o],
    );
    assert!(e.starts_with("error: shards of different snapshots"), "{e}");
    let e = refused(root, &["merge", whole.to_str().expect("utf-8"), "--out", o]);
    assert!(e.contains("not a shard"), "{e}");
    assert!(!out_dir.exists(), "a refused merge writes nothing");

    let e = refused(root, &args(&with(&["--shard", "0/13"])));
    assert!(e.contains("the sweep has 12 agents, so at most 12 shards"), "{e}");
    let o = pepper(root, &args(&with(&["--shard", "3/3"])));
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("--shard") && e.contains("0 <= i < n"), "{e}");
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for e in std::fs::read_dir(from).expect("read_dir").filter_map(Result::ok) {
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).expect("copy");
        }
    }
}
