//! The process runtime end to end: `pepper-testkit processes` starts a coordinator that supervises a
//! learner and actor processes over iceoryx2; the tests kill, freeze and attack those processes
//! and check that the records (`agents/`) stay byte-identical to an in-process run's, that the
//! timing side files (`timings/`) hold every episode exactly once, and that nothing is left
//! behind.
//!
//! The binary must have been built (`cargo build --bins`). Every test uses its own run id (so its
//! own iceoryx2 prefix) and directory, so the tests run in parallel. Mid-run interventions happen
//! while the learner holds (`--hold-after`): it stops applying histories at a fixed episode count
//! until the test releases it, so "mid-run" never depends on timing.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::OnceLock;

use pepper::rogue::RogueCase;
use pepper::testing::{
    ProcessRun, compare_runs, in_process_run, leftovers, run_files, same_files, send_signal,
    tiny_config, tiny_config_with, wait_for,
};
use pepper_coordinator::supervise::{RunState, RuntimeReport};
use pepper_shared::config::ExperimentConfig;

/// Episodes of the tiny config: 12 agents x 3 episodes.
const TOTAL: u64 = 36;
/// Where the learner holds in the tests that intervene mid-run: a third of the run.
const HOLD: u64 = 12;

/// The tiny config with fast heartbeats (the records do not depend on the runtime settings).
fn config() -> ExperimentConfig {
    tiny_config_with(&["runtime.heartbeat_ms=100"])
}

/// The bytes of the in-process run's `agents/` files (2 threads), computed once.
fn reference() -> &'static BTreeMap<String, Vec<u8>> {
    static REF: OnceLock<BTreeMap<String, Vec<u8>>> = OnceLock::new();
    REF.get_or_init(|| {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = in_process_run(&tiny_config(), tmp.path(), 2);
        let files = run_files(&dir, "agents", "jsonl").expect("reference records");
        let lines: usize = files
            .values()
            .map(|b| b.iter().filter(|&&c| c == b'\n').count())
            .sum();
        assert_eq!(lines as u64, TOTAL);
        files
    })
}

/// Checks that the records of the run in `dir` are the reference's, byte for byte.
fn same_as_reference(dir: &Path, what: &str) {
    let got = run_files(dir, "agents", "jsonl").expect("records");
    if let Err(diff) = same_files("agents", &got, reference()) {
        panic!("{what}: the records differ from the in-process run: {diff}");
    }
}

/// Checks a finished run: byte-identical records, every episode's timing once, a finished report
/// with every episode, no leftovers. Returns the report.
fn check_finished(run: &mut ProcessRun) -> RuntimeReport {
    let report = run.finish();
    assert_eq!(report.state, RunState::Finished, "{report:?}");
    assert_eq!(report.error, None);
    assert_eq!(report.cleanup, None, "everything was cleaned up");
    assert_eq!(report.roles["learner"].episodes, TOTAL, "{report:?}");
    same_as_reference(&run.dir, &run.run_id);
    let timings = run.timings();
    assert!(
        timings
            .values()
            .flatten()
            .all(|t| t.actor < run.actors && t.planning_ms.is_finite() && t.planning_ms >= 0.0),
        "{timings:?}"
    );
    let left = run.leftovers();
    assert!(left.is_empty(), "the run left: {left:#?}");
    report
}

fn every_process_exited_cleanly(report: &RuntimeReport) {
    for (role, r) in &report.roles {
        assert_eq!(
            r.exits.last().map(String::as_str),
            Some("exit code 0"),
            "{role}: {r:?}"
        );
    }
}

#[test]
fn records_are_byte_identical_on_1_2_and_4_actor_processes_and_in_process() {
    let tmp = tempfile::tempdir().expect("tempdir");
    for actors in [1, 2, 4] {
        let mut run =
            ProcessRun::start(tmp.path(), &format!("det{actors}"), &config(), actors, None);
        let report = check_finished(&mut run);
        assert_eq!(report.roles.len() as u32, actors + 1);
        let run_by_actors: u64 = (0..actors)
            .map(|i| report.roles[&format!("actor-{i}")].episodes)
            .sum();
        assert_eq!(run_by_actors, TOTAL, "no restart, no episode run twice");
        for (role, r) in &report.roles {
            assert_eq!(r.restarts, 0, "{role}");
            assert_eq!(r.pids.len(), 1, "{role}");
        }
        every_process_exited_cleanly(&report);
        // Every episode was run by the actor its agent was dealt to (the side file says which).
        for t in run.timings().values().flatten() {
            assert_eq!(t.actor, t.agent % actors, "{t:?}");
        }
    }
}

/// Starts a held run, waits for the hold, applies `act`, releases and checks the outcome.
fn mid_run(
    root: &Path,
    name: &str,
    cfg: &ExperimentConfig,
    act: impl FnOnce(&mut ProcessRun),
) -> RuntimeReport {
    let mut run = ProcessRun::start(root, name, cfg, 2, Some(HOLD));
    run.wait_applied(HOLD as usize);
    act(&mut run);
    run.release();
    check_finished(&mut run)
}

#[test]
fn an_actor_killed_mid_run_is_restarted_and_the_results_are_identical() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let report = mid_run(tmp.path(), "killactor", &config(), |run| {
        let pid = run.pid("actor-1");
        send_signal(pid, "KILL");
        run.wait_report("actor-1 to be restarted", |r| {
            r.roles["actor-1"].pids.len() == 2
        });
        assert_eq!(run.applied() as u64, HOLD, "still holding");
    });
    let a1 = &report.roles["actor-1"];
    assert_eq!(a1.restarts, 1, "{a1:?}");
    assert_eq!(a1.exits.first().map(String::as_str), Some("signal 9"));
    assert_eq!(report.roles["learner"].restarts, 0);
    assert_eq!(report.roles["actor-0"].restarts, 0);
    every_process_exited_cleanly(&report);
}

#[test]
fn the_learner_killed_mid_run_restarts_from_its_checkpoints_with_identical_results() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let report = mid_run(tmp.path(), "killlearner", &config(), |run| {
        let pid = run.pid("learner");
        send_signal(pid, "KILL");
        run.wait_report("the learner to be restarted", |r| {
            r.roles["learner"].pids.len() == 2
        });
    });
    let l = &report.roles["learner"];
    assert_eq!(l.restarts, 1, "{l:?}");
    assert_eq!(l.exits.first().map(String::as_str), Some("signal 9"));
    assert_eq!(report.roles["actor-0"].restarts, 0);
    assert_eq!(report.roles["actor-1"].restarts, 0);
    every_process_exited_cleanly(&report);
}

#[test]
fn a_silent_actor_is_killed_after_the_deadline_and_restarted() {
    let cfg = tiny_config_with(&["runtime.heartbeat_ms=100", "runtime.deadline_ms=2000"]);
    let tmp = tempfile::tempdir().expect("tempdir");
    let report = mid_run(tmp.path(), "silent", &cfg, |run| {
        let pid = run.pid("actor-0");
        // Frozen, not dead: only the missing heartbeats tell.
        send_signal(pid, "STOP");
        run.wait_report("the frozen actor to be replaced", |r| {
            r.roles["actor-0"].pids.len() >= 2
        });
    });
    let a0 = &report.roles["actor-0"];
    assert!(a0.restarts >= 1, "{a0:?}");
    assert!(
        a0.exits[0].starts_with("killed after") && a0.exits[0].contains("without a heartbeat"),
        "{a0:?}"
    );
}

#[test]
fn sigterm_stops_the_run_cleanly_and_reports_the_interruption() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let mut run = ProcessRun::start(tmp.path(), "sigterm", &config(), 2, Some(HOLD));
    run.wait_applied(HOLD as usize);
    let children: Vec<u32> = ["learner", "actor-0", "actor-1"]
        .iter()
        .map(|r| run.pid(r))
        .collect();
    send_signal(run.coordinator_pid(), "TERM");
    let status = run.wait();
    assert!(!status.success(), "an interrupted run fails: {status}");
    let out = std::fs::read_to_string(&run.output).expect("output");
    assert!(out.contains("error: interrupted"), "{out}");
    let report = run.report().expect("runtime.json");
    assert_eq!(report.state, RunState::Interrupted);
    // The children stopped through the protocol, not by being killed.
    for (role, r) in &report.roles {
        assert_eq!(r.restarts, 0, "{role}");
        assert_eq!(r.exits.len(), 1, "{role}: {r:?}");
    }
    assert_eq!(
        report
            .roles
            .values()
            .flat_map(|r| r.pids.clone())
            .collect::<Vec<_>>()
            .len(),
        children.len()
    );
    let left = run.leftovers();
    assert!(left.is_empty(), "the run left: {left:#?}");
    // What was applied before the interruption is intact.
    assert_eq!(run.applied() as u64, HOLD);
}

#[test]
fn the_children_of_a_killed_coordinator_stop_at_once_not_after_a_heartbeat_period() {
    // Heartbeats every 10 minutes: a child that only polled its parent once a period would
    // outlive the test's wait (2 minutes); the parent-death signal stops it at once.
    let cfg = tiny_config_with(&["runtime.heartbeat_ms=600000", "runtime.deadline_ms=1200000"]);
    let tmp = tempfile::tempdir().expect("tempdir");
    let mut run = ProcessRun::start(tmp.path(), "orphans", &cfg, 2, Some(HOLD));
    run.wait_applied(HOLD as usize);
    let children: Vec<u32> = ["learner", "actor-0", "actor-1"]
        .iter()
        .map(|r| run.pid(r))
        .collect();
    send_signal(run.coordinator_pid(), "KILL");
    let alive = |pid: &u32| {
        std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .is_ok_and(|s| s.split_whitespace().nth(2) != Some("Z"))
    };
    assert!(
        wait_for(|| !children.iter().any(alive)),
        "children still running after the coordinator's death: {:?}\n{}",
        children.iter().filter(|p| alive(p)).collect::<Vec<_>>(),
        run.context()
    );
    // They stopped by themselves (their traces say why), not by a kill.
    for role in ["learner", "actor-0", "actor-1"] {
        let t = trace(&run.dir, role);
        assert!(
            t.contains("interrupted") || t.contains("stopping") || t.contains("cancel"),
            "{role}: {t}"
        );
    }
    let left: Vec<String> = leftovers(&run.run_id, &run.dir, &children)
        .into_iter()
        .filter(|l| l.starts_with("process"))
        .collect();
    assert!(left.is_empty(), "{left:#?}");
}

fn rogue(dir: &Path, case: RogueCase) -> String {
    let name = match serde_json::to_value(case) {
        Ok(serde_json::Value::String(s)) => s,
        other => panic!("case name: {other:?}"),
    };
    let out = std::process::Command::new(pepper::testing::testkit_bin())
        .args(["rogue", "--run-dir"])
        .arg(dir)
        .args(["--case", &name, "--timeout-s", "100"])
        .output()
        .expect("running pepper-testkit rogue");
    assert!(
        out.status.success(),
        "rogue {name} failed: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn trace(dir: &Path, role: &str) -> String {
    std::fs::read_to_string(dir.join("traces").join(format!("{role}.jsonl"))).unwrap_or_default()
}

#[test]
fn hostile_input_from_a_rogue_process_is_rejected_counted_and_never_applied() {
    let mut dir = None;
    let tmp = tempfile::tempdir().expect("tempdir");
    let report = mid_run(tmp.path(), "rogue", &config(), |run| {
        dir = Some(run.dir.clone());
        for case in RogueCase::ALL {
            let out = rogue(&run.dir, case);
            assert!(out.contains("\"after\""), "{out}");
        }
        assert_eq!(run.applied() as u64, HOLD, "nothing forged was applied");
    });
    let dir = dir.expect("run dir");
    let expected = RogueCase::ALL.iter().fold(BTreeMap::new(), |mut acc, c| {
        let e = c.expected();
        *acc.entry("learner").or_insert(0) += e.learner;
        *acc.entry("actor-0").or_insert(0) += e.actor;
        *acc.entry("actor-1").or_insert(0) += e.actor;
        acc
    });
    for (role, n) in &expected {
        let r = &report.roles[*role];
        assert!(
            r.rejected >= *n,
            "{role} rejected {} < {n}: {r:?}",
            r.rejected
        );
        assert_eq!(r.restarts, 0, "{role}");
    }
    // The coordinator rejected the status-channel garbage and the unknown actor's heartbeat.
    assert!(report.coordinator.rejected >= 2, "{report:?}");
    // Logged with their reasons.
    let learner = trace(&dir, "learner");
    for needle in [
        "unknown agent",
        "protocol version 0",
        "bad magic",
        "truncated frame",
        "non-finite",
        "duplicate history",
    ] {
        assert!(learner.contains(needle), "learner trace lacks {needle:?}");
    }
    for actor in ["actor-0", "actor-1"] {
        let t = trace(&dir, actor);
        for needle in [
            "checksum",
            "unknown agent",
            "protocol version 0",
            "non-finite",
            "bad magic",
        ] {
            assert!(t.contains(needle), "{actor} trace lacks {needle:?}");
        }
    }
    let coordinator = trace(&dir, "coordinator");
    assert!(coordinator.contains("unknown actor"), "coordinator trace");
    every_process_exited_cleanly(&report);
}

#[test]
fn a_role_that_keeps_failing_ends_the_run_after_its_restarts_with_a_clear_message() {
    let tmp = tempfile::tempdir().expect("tempdir");
    // Not a world-model snapshot: every actor fails to build its planning model.
    let garbage = tmp.path().join("garbage.snapshot");
    std::fs::write(&garbage, b"not a world model").expect("write");
    let args = [
        "--model".to_string(),
        "snapshot".to_string(),
        "--snapshot".to_string(),
        garbage.to_string_lossy().into_owned(),
    ];
    let mut run = ProcessRun::start_with(tmp.path(), "failing", &config(), 2, &args);
    let status = run.wait();
    assert!(!status.success(), "{status}");
    let out = std::fs::read_to_string(&run.output).expect("output");
    assert!(out.contains("giving up after 5 restarts"), "{out}");
    assert!(
        out.contains("model snapshot"),
        "the role's own error is quoted: {out}"
    );
    let report = run.report().expect("runtime.json");
    assert_eq!(report.state, RunState::Failed);
    assert!(
        report
            .error
            .as_deref()
            .is_some_and(|e| e.contains("giving up")),
        "{report:?}"
    );
    assert!(
        report
            .roles
            .values()
            .any(|r| r.restarts == 5 && r.exits.len() == 6),
        "{report:?}"
    );
    assert_eq!(run.applied(), 0);
    let left = run.leftovers();
    assert!(left.is_empty(), "the run left: {left:#?}");
}

#[test]
fn an_interrupted_sweep_resumes_from_the_checkpoints_with_identical_results_beside_another_sweep() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let hold = vec!["--model".to_string(), "tabular".to_string()];
    let mut held = hold.clone();
    held.extend(["--hold-after".to_string(), HOLD.to_string()]);
    // Two sweeps of the same config at once: one is interrupted mid-run, the other runs through.
    let mut other = ProcessRun::start_sweep(tmp.path(), "sweep-b", &config(), 2, &hold);
    let mut run = ProcessRun::start_sweep(tmp.path(), "sweep-a", &config(), 2, &held);
    run.wait_applied(HOLD as usize);
    // The run directory is locked while its coordinator lives.
    let second = std::process::Command::new(pepper::testing::pepper_bin())
        .args(["sweep", "--resume"])
        .arg(&run.dir)
        .arg("--quiet")
        .output()
        .expect("second coordinator");
    assert!(!second.status.success());
    let msg = String::from_utf8_lossy(&second.stderr);
    assert!(msg.contains("in use by another coordinator"), "{msg}");
    run.pid("learner");
    send_signal(run.coordinator_pid(), "INT");
    let status = run.wait();
    assert!(!status.success(), "an interrupted sweep fails: {status}");
    assert!(
        run.output_text().contains("error: interrupted"),
        "{}",
        run.context()
    );
    assert!(
        run.output_text().contains(&format!(
            "{HOLD} of {TOTAL} episodes are saved; continue with: pepper sweep --resume"
        )),
        "{}",
        run.context()
    );
    assert_eq!(run.applied() as u64, HOLD);
    assert!(run.leftovers().is_empty(), "{:#?}", run.leftovers());

    run.resume(&[]);
    let report = run.finish();
    let out = run.output_text();
    assert!(
        out.contains(&format!("{HOLD} of {TOTAL} episodes done")),
        "{out}"
    );
    assert!(out.contains("report: "), "{out}");
    assert_eq!(report.state, RunState::Finished);
    same_as_reference(&run.dir, "the resumed sweep");
    // The resume appended no timing line twice.
    run.timings();
    assert!(run.leftovers().is_empty(), "{:#?}", run.leftovers());
    // Resuming a finished sweep runs nothing and reports again.
    run.resume(&[]);
    run.finish();
    assert!(
        run.output_text().contains("already"),
        "{}",
        run.output_text()
    );

    other.finish();
    same_as_reference(&other.dir, "the concurrent sweep");
    other.timings();
    assert!(other.dir.join("report").join("index.html").is_file());
    // The interrupted and resumed sweep and the uninterrupted one: the same record and table
    // bytes.
    if let Err(diff) = compare_runs(&other.dir, &run.dir) {
        panic!("the resumed sweep differs from the uninterrupted one: {diff}");
    }
}
