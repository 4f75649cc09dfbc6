//! `pepper trace` reads what `pepper_shared::telemetry::init` writes: spans of the runtime's
//! names on role-named threads, through the real global subscriber (its own test binary).

use pepper_coordinator::trace::{Report, chrome_trace, load, summarize};

#[test]
fn telemetry_traces_read_back() {
    let dir = tempfile::tempdir().unwrap();
    let traces = dir.path().join("traces");
    pepper_shared::telemetry::init(Some(&traces.join("coordinator.jsonl"))).unwrap();
    let learner = std::thread::Builder::new()
        .name("learner".into())
        .spawn(|| {
            for episode in 0..4u64 {
                {
                    let _span = tracing::info_span!("receive").entered();
                }
                let _span = tracing::info_span!("update", agent = 0u32, episode).entered();
            }
            tracing::error!(reason = "wrong version", "message rejected");
        })
        .unwrap();
    learner.join().unwrap();
    let actor = std::thread::Builder::new()
        .name("actor-0".into())
        .spawn(|| {
            for episode in 0..2u64 {
                let _span = tracing::info_span!("episode", agent = 0u32, episode).entered();
                for _ in 0..5 {
                    let _span = tracing::info_span!("decision", agent = 0u32, episode).entered();
                }
            }
        })
        .unwrap();
    actor.join().unwrap();

    let (trace, restarts) = load(dir.path()).unwrap();
    let report = Report::new(dir.path().to_path_buf(), &trace, &restarts);
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    let rows = summarize(&trace, &restarts);
    let roles: Vec<&str> = rows.iter().map(|r| r.role.as_str()).collect();
    assert_eq!(roles, ["learner", "actor-0"]);
    assert_eq!((rows[0].updates, rows[0].rejected), (4, 1));
    assert_eq!((rows[1].episodes, rows[1].decisions), (2, 10));
    assert!(rows[1].decision_p99_ms.is_some());
    let chrome = chrome_trace(&trace);
    let complete = chrome.trace_events.iter().filter(|e| e.ph == "X").count();
    assert_eq!(complete, 4 + 4 + 2 + 10);
}
