//! `pepper train --actors N` end to end: actor processes collect the random-policy episodes, a
//! learner process trains on them and publishes snapshot versions over iceoryx2; the saved
//! snapshot is byte-identical to a single-process `pepper train` of the same config, and the run
//! leaves no process and no shared memory behind. The run is supervised like a planning run: a
//! collector killed mid-collection is restarted and the snapshot does not change.
//!
//! The binaries must have been built (`cargo build --bins`).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use pepper::hold::HOLD_RELEASE_FILE;
use pepper::testing::{leftovers, pepper_bin, send_signal, testkit_bin, wait_for};
use pepper_coordinator::supervise::{RunState, RuntimeReport};

/// A world model small enough to train in a second.
const CONFIG: &str = r#"
name = "train-e2e"
seed = 5

[env]
kind = "frozen_lake"

[env.frozen_lake]
size = 4
subgoals = 1

[model]
latent_vars = 4
latent_classes = 4
deter = 16
hidden = 16
embed = 16
ensemble = 2
ensemble_hidden = 16

[train]
batch = 4
seq_len = 8
steps = 30
collect_episodes = 40
episode_len = 12
heldout_episodes = 2
log_every = 10

[train.eval]
episodes = 2
episode_len = 12
open_loop = 3
context = 3
figures = false
"#;

/// Writes the e2e config into `dir/<out>.toml`, its models in `dir/<out>`, its run directories
/// in `dir/runs`.
fn write_config(dir: &Path, out: &str) -> PathBuf {
    let config = dir.join(format!("{out}.toml"));
    let text = format!(
        "{CONFIG}\n[runtime]\nruns_dir = \"{}\"\n",
        dir.join("runs").display()
    )
    .replace(
        "log_every = 10",
        &format!("log_every = 10\nout_dir = \"{}\"", dir.join(out).display()),
    );
    std::fs::write(&config, text).expect("config");
    config
}

fn train(dir: &Path, out: &str, extra: &[&str]) -> String {
    let config = write_config(dir, out);
    let output = Command::new(pepper_bin())
        .arg("train")
        .arg(&config)
        .args(extra)
        .output()
        .expect("pepper train");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(output.status.success(), "pepper train failed:\n{text}");
    text
}

fn snapshot(dir: &Path) -> Vec<u8> {
    let file = std::fs::read_dir(dir)
        .expect("out dir")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "snapshot"))
        .expect("a snapshot file");
    std::fs::read(file).expect("snapshot bytes")
}

#[test]
fn distributed_training_saves_the_single_process_snapshot_and_broadcasts_every_version() {
    let tmp = tempfile::tempdir().expect("tempdir");
    train(tmp.path(), "single", &[]);
    let out = train(tmp.path(), "dist", &["--actors", "3"]);
    assert!(out.contains("collected by 3 actor processes"), "{out}");
    assert_eq!(
        snapshot(&tmp.path().join("single")),
        snapshot(&tmp.path().join("dist")),
        "the distributed run trained a different model:\n{out}"
    );

    let runs: Vec<_> = std::fs::read_dir(tmp.path().join("runs"))
        .expect("runs")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .collect();
    assert_eq!(runs.len(), 1, "{runs:?}");
    let run = &runs[0];
    let run_id = run.file_name().expect("name").to_string_lossy().to_string();
    // 30 updates, a checkpoint every 10: versions 1-3, then the final snapshot as version 4.
    let learner = std::fs::read_to_string(run.join("traces/learner.jsonl")).expect("trace");
    assert_eq!(
        learner.matches("snapshot published").count(),
        4,
        "{learner}"
    );
    assert!(learner.contains("every episode collected"), "{learner}");
    let mut collected = 0;
    for i in 0..3 {
        let t = std::fs::read_to_string(run.join(format!("traces/actor-{i}.jsonl")))
            .expect("actor trace");
        assert!(
            t.contains("\"message\":\"model snapshot received\",\"version\":4"),
            "actor {i} did not receive the final snapshot:\n{t}"
        );
        collected += t.matches("\"name\":\"episode\"},\"spans\":[]").count();
    }
    // Each at least once; a round that stalls (a heavily loaded machine) is collected again,
    // and the learner keeps the first copy of each episode.
    assert!(collected >= 40, "{collected} episodes collected");
    let left = leftovers(&run_id, run, &[]);
    assert!(left.is_empty(), "{left:#?}");

    // The same config again reuses the snapshot instead of training.
    let again = train(tmp.path(), "dist", &["--actors", "3"]);
    assert!(again.contains("reusing world model"), "{again}");
}

#[test]
fn distributed_training_refuses_a_collection_it_cannot_address() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let config = tmp.path().join("big.toml");
    let text = CONFIG.replace("collect_episodes = 40", "collect_episodes = 5000")
        + &format!(
            "\n[runtime]\nruns_dir = \"{}\"\n",
            tmp.path().join("runs").display()
        );
    let text = text.replace(
        "log_every = 10",
        &format!(
            "log_every = 10\nout_dir = \"{}\"",
            tmp.path().join("m").display()
        ),
    );
    std::fs::write(&config, text).expect("config");
    let output = Command::new(pepper_bin())
        .arg("train")
        .arg(&config)
        .args(["--actors", "2"])
        .output()
        .expect("pepper train");
    assert!(!output.status.success());
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(err.contains("train.collect_episodes = 5000"), "{err}");
    assert_eq!(err.lines().count(), 1, "one line: {err}");
}

/// Writes the e2e config with `steps` updates into `dir/<out>.toml`, its models in `dir/<out>`.
fn config_with_steps(dir: &Path, out: &str, steps: u64) -> std::path::PathBuf {
    let config = dir.join(format!("{out}.toml"));
    let text = CONFIG
        .replace("steps = 30", &format!("steps = {steps}"))
        .replace(
            "log_every = 10",
            &format!("log_every = 10\nout_dir = \"{}\"", dir.join(out).display()),
        );
    std::fs::write(&config, text).expect("config");
    config
}

#[test]
fn a_training_killed_mid_run_resumes_to_the_uninterrupted_snapshot() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let steps = 1500;
    let whole = config_with_steps(tmp.path(), "whole", steps);
    let status = Command::new(pepper_bin())
        .arg("train")
        .arg(&whole)
        .output()
        .expect("pepper train");
    assert!(status.status.success(), "{status:?}");

    // The same config in another directory, killed (SIGKILL) once a few checkpoints exist.
    let cut = config_with_steps(tmp.path(), "cut", steps);
    let out = tmp.path().join("cut");
    let mut child = Command::new(pepper_bin())
        .arg("train")
        .arg(&cut)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("pepper train");
    let partial = |step: u64| {
        std::fs::read_dir(&out).ok().is_some_and(|d| {
            d.filter_map(Result::ok).any(|e| {
                e.path().to_string_lossy().ends_with(".partial.json")
                    && std::fs::read_to_string(e.path())
                        .is_ok_and(|t| t.contains(&format!("\"step\":{step}")))
            })
        })
    };
    let deadline = std::time::Instant::now() + pepper::testing::PROCESS_WAIT;
    while !partial(30) && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().expect("kill -9");
    child.wait().expect("reaped");
    assert!(partial(30) || partial(40), "no checkpoint was written");
    let finished = std::fs::read_dir(&out)
        .expect("out dir")
        .filter_map(Result::ok)
        .any(|e| {
            e.path().extension().is_some_and(|x| x == "snapshot")
                && !e.path().to_string_lossy().contains(".partial.")
        });
    assert!(!finished, "the training finished before it was killed");

    let resumed = Command::new(pepper_bin())
        .arg("train")
        .arg(&cut)
        .arg("--resume")
        .output()
        .expect("pepper train --resume");
    let text = String::from_utf8_lossy(&resumed.stdout);
    assert!(resumed.status.success(), "{resumed:?}");
    assert!(text.contains("resuming from update"), "{text}");
    assert_eq!(
        snapshot(&tmp.path().join("whole")),
        snapshot(&out),
        "the resumed training saved another model:\n{text}"
    );
}

/// Kills the coordinator if a test ends before it does (its children then stop by themselves).
struct Reap(Child);

impl Drop for Reap {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

#[test]
fn a_collector_killed_mid_collection_is_restarted_and_the_snapshot_is_unchanged() {
    let tmp = tempfile::tempdir().expect("tempdir");
    train(tmp.path(), "single", &[]);

    // Held: the learner keeps the collectors' episodes back once it holds 6 of the 40, so the
    // kill lands mid-collection whatever the timing.
    let config = write_config(tmp.path(), "killed");
    let log = tmp.path().join("killed.log");
    let out = std::fs::File::create(&log).expect("log");
    let child = Command::new(testkit_bin())
        .arg("train")
        .arg(&config)
        .args(["--actors", "2", "--hold-after", "6"])
        .stdin(Stdio::null())
        .stdout(out.try_clone().expect("log"))
        .stderr(out)
        .spawn()
        .expect("pepper-testkit train");
    let mut child = Reap(child);
    let context = || std::fs::read_to_string(&log).unwrap_or_default();
    let runs = tmp.path().join("runs");
    let run_dir = || -> Option<PathBuf> {
        std::fs::read_dir(&runs)
            .ok()?
            .filter_map(Result::ok)
            .map(|e| e.path())
            .next()
    };
    assert!(
        wait_for(|| run_dir().is_some()),
        "no run directory\n{}",
        context()
    );
    let run = run_dir().expect("run directory");
    let trace = run.join("traces/learner.jsonl");
    assert!(
        wait_for(|| std::fs::read_to_string(&trace).is_ok_and(|t| t.contains("holding"))),
        "the learner never held\n{}",
        context()
    );
    let report = || RuntimeReport::read(&run).ok();
    let pids = |r: &RuntimeReport| r.roles["actor-0"].pids.clone();
    assert!(
        wait_for(|| report().is_some_and(|r| r.roles["actor-0"].reported)),
        "actor-0 never reported\n{}",
        context()
    );
    let before = pids(&report().expect("runtime.json"));
    assert_eq!(before.len(), 1, "{before:?}");
    send_signal(before[0], "KILL");
    assert!(
        wait_for(|| report().is_some_and(|r| {
            r.roles["actor-0"].pids.len() == 2 && r.roles["actor-0"].reported
        })),
        "actor-0 was not restarted\n{}",
        context()
    );
    std::fs::write(run.join(HOLD_RELEASE_FILE), b"").expect("release");
    let status = child.0.wait().expect("pepper-testkit train");
    assert!(status.success(), "the training failed\n{}", context());

    assert_eq!(
        snapshot(&tmp.path().join("single")),
        snapshot(&tmp.path().join("killed")),
        "the run with a killed collector trained a different model:\n{}",
        context()
    );
    let r = report().expect("runtime.json");
    assert_eq!(r.state, RunState::Finished, "{r:?}");
    assert_eq!(r.error, None);
    let a0 = &r.roles["actor-0"];
    assert!(a0.restarts >= 1, "{a0:?}");
    assert_eq!(
        a0.exits.first().map(String::as_str),
        Some("signal 9"),
        "{a0:?}"
    );
    assert_eq!(r.roles["learner"].restarts, 0, "{r:?}");
    assert_eq!(r.roles["actor-1"].restarts, 0, "{r:?}");
    // The restarted collector was handed its missing episodes at once.
    let coordinator = std::fs::read_to_string(run.join("traces/coordinator.jsonl")).expect("trace");
    assert!(
        coordinator.contains("collector restarted; reassigned"),
        "{coordinator}"
    );
    let run_id = run.file_name().expect("name").to_string_lossy().to_string();
    let left = leftovers(&run_id, &run, &[]);
    assert!(left.is_empty(), "{left:#?}");
}
