//! `pepper trace <run>`: what each process of a run spent its time on, read back from the
//! JSON-lines traces in `runs/<id>/traces/`, and an export to the Chrome trace-event format.
//!
//! ```text
//! pepper trace runs/quickstart-20260102-030405-123             # the per-process table
//! pepper trace runs/quickstart-20260102-030405-123 --chrome trace.json   # also for Perfetto
//! ```
//!
//! # Layout
//! - [`parse`]: trace lines into spans and events; roles; `runtime.json` restarts.
//! - [`table`]: per-role statistics and the printed table (its columns are documented there).
//! - [`chrome`]: Chrome trace-event JSON (complete events per span, instant events per event).

pub mod chrome;
pub mod parse;
pub mod table;

use std::path::{Path, PathBuf};

pub use chrome::{ChromeEvent, ChromeTrace, chrome_trace, write_chrome};
pub use parse::{EventRecord, FileReport, Restarts, SpanRecord, Trace};
pub use table::{ProcessStats, Report, summarize};

/// Why a run's traces could not be read or exported.
#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    /// The run has no `traces/` folder.
    #[error("no traces folder {} (expected a run directory runs/<id>/ with traces/<role>.jsonl)", dir.display())]
    NoTraces {
        /// The missing folder.
        dir: PathBuf,
    },
    /// The `traces/` folder holds no `*.jsonl` file.
    #[error("no *.jsonl trace files in {}", dir.display())]
    NoTraceFiles {
        /// The folder.
        dir: PathBuf,
    },
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// The run directory `run` names: the path itself, else `runs/<run>` when that exists.
pub fn resolve_run_dir(run: &Path) -> PathBuf {
    if run.is_dir() {
        return run.to_path_buf();
    }
    let under_runs = Path::new("runs").join(run);
    if under_runs.is_dir() {
        under_runs
    } else {
        run.to_path_buf()
    }
}

/// Reads the traces and `runtime.json` of `run_dir`.
pub fn load(run_dir: &Path) -> Result<(Trace, Restarts), TraceError> {
    let trace = Trace::read_dir(&pepper_shared::rundir::traces_dir(run_dir))?;
    Ok((trace, Restarts::read(run_dir)))
}

#[cfg(test)]
mod tests {
    //! Traces produced by real `tracing` spans through a subscriber configured like
    //! `pepper_shared::telemetry::init`.

    use std::collections::BTreeMap;
    use std::fs::File;
    use std::sync::Mutex;

    use serde_json::Value;
    use tracing::Dispatch;
    use tracing_subscriber::fmt::format::FmtSpan;
    use tracing_subscriber::prelude::*;
    use tracing_subscriber::{EnvFilter, fmt};

    use super::*;

    /// A dispatcher writing JSON lines to `path` with the same layer as `telemetry::init`.
    fn dispatch(path: &Path) -> Dispatch {
        let file = File::options()
            .create(true)
            .append(true)
            .open(path)
            .unwrap();
        let layer = fmt::layer()
            .json()
            .with_writer(Mutex::new(file))
            .with_span_events(FmtSpan::CLOSE)
            .with_current_span(true)
            .with_span_list(true)
            .with_thread_names(true)
            .with_filter(EnvFilter::new("info,iceoryx2=warn"));
        Dispatch::new(tracing_subscriber::registry().with(layer))
    }

    /// What an actor does: `episodes` episodes of `steps` decisions, receives in between.
    fn actor_work(agent: u32, episodes: u64, steps: usize) {
        for episode in 0..episodes {
            {
                let _span = tracing::info_span!("receive").entered();
            }
            {
                let _span = tracing::info_span!("episode", agent, episode).entered();
                for _ in 0..steps {
                    let _span = tracing::info_span!("decision", agent, episode).entered();
                    std::hint::black_box((0..1000).sum::<u64>());
                }
            }
            let _span = tracing::info_span!("send", kind = "history", agent, episode).entered();
        }
    }

    /// What the learner does: receive, update, send preferences; one rejected message.
    fn learner_work(histories: u64) {
        for episode in 0..histories {
            {
                let _span = tracing::info_span!("receive").entered();
            }
            {
                let _span = tracing::info_span!("update", agent = 0u32, episode).entered();
            }
            let _span = tracing::info_span!("send", kind = "preferences").entered();
        }
        // The transport's WARN twin must not count twice.
        tracing::warn!(role = "learner", reason = "bad", "message rejected");
        tracing::error!(channel = "History", reason = "bad", "message rejected");
        tracing::error!(error = "unknown agent", "history rejected");
        tracing::debug!("filtered out");
    }

    fn on_thread(name: &str, d: &Dispatch, work: impl FnOnce() + Send + 'static) {
        let d = d.clone();
        std::thread::Builder::new()
            .name(name.into())
            .spawn(move || tracing::dispatcher::with_default(&d, work))
            .unwrap()
            .join()
            .unwrap();
    }

    /// An in-process run (every role in coordinator.jsonl, by thread) plus a separate actor file.
    fn synthetic_run() -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        let traces = dir.path().join("traces");
        std::fs::create_dir_all(&traces).unwrap();
        let coord = dispatch(&traces.join("coordinator.jsonl"));
        on_thread("main", &coord, || {
            tracing::info!(run = "x", "coordinator ready");
        });
        on_thread("learner", &coord, || learner_work(5));
        on_thread("actor-0", &coord, || actor_work(0, 2, 3));
        // A process of its own: its main thread writes traces/actor-1.jsonl.
        let actor = dispatch(&traces.join("actor-1.jsonl"));
        on_thread("main", &actor, || actor_work(1, 3, 4));
        dir
    }

    #[test]
    fn real_spans_are_counted_per_role() {
        let dir = synthetic_run();
        let (trace, restarts) = load(dir.path()).unwrap();
        assert_eq!(restarts, Restarts::Absent);
        for f in &trace.files {
            assert_eq!((f.malformed, f.unnamed_closes), (0, 0), "{f:?}");
        }
        assert_eq!(
            trace.roles(),
            ["coordinator", "learner", "actor-0", "actor-1"]
        );
        let rows = summarize(&trace, &restarts);
        let by_role = |r: &str| rows.iter().find(|s| s.role == r).unwrap().clone();
        let learner = by_role("learner");
        assert_eq!(
            (learner.updates, learner.episodes, learner.decisions),
            (5, 0, 0)
        );
        assert_eq!(learner.rejected, 2);
        assert_eq!(learner.restarts, None);
        let a0 = by_role("actor-0");
        assert_eq!((a0.episodes, a0.decisions, a0.rejected), (2, 6, 0));
        let a1 = by_role("actor-1");
        assert_eq!((a1.episodes, a1.decisions), (3, 12));
        for a in [&a0, &a1] {
            let (p50, p99) = (a.decision_p50_ms.unwrap(), a.decision_p99_ms.unwrap());
            assert!(0.0 < p50 && p50 <= p99, "{p50} {p99}");
            assert!(a.decision_busy_s > 0.0);
            assert!(a.decisions_per_busy_s().unwrap() > 0.0);
            assert!(a.blocked_s >= 0.0 && a.blocked_pct().unwrap() <= 100.0 + 1e-9);
        }
        let coordinator = by_role("coordinator");
        assert_eq!(coordinator.decisions, 0);
        // Span fields survive; decisions nest in their episode.
        let d = trace
            .spans
            .iter()
            .find(|s| s.name == "decision" && s.role == "actor-1")
            .unwrap();
        assert_eq!(d.fields.get("agent"), Some(&Value::from(1)));
        assert_eq!(d.parents, ["episode"]);
        assert_eq!(d.thread, "main");
        let send = trace
            .spans
            .iter()
            .find(|s| s.name == "send" && s.role == "learner")
            .unwrap();
        assert_eq!(send.fields.get("kind"), Some(&Value::from("preferences")));
        // The filtered DEBUG event is not in the file.
        assert!(trace.events.iter().all(|e| e.message != "filtered out"));
    }

    #[test]
    fn chrome_export_of_real_spans() {
        let dir = synthetic_run();
        let (trace, _) = load(dir.path()).unwrap();
        let out = dir.path().join("out/trace.json");
        let n = write_chrome(&trace, &out).unwrap();
        let json: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        let events = json["traceEvents"].as_array().unwrap();
        assert_eq!(events.len(), n);
        let complete: Vec<&Value> = events.iter().filter(|e| e["ph"] == "X").collect();
        assert_eq!(complete.len(), trace.spans.len());
        let count = |name: &str| complete.iter().filter(|e| e["name"] == name).count();
        assert_eq!(count("decision"), 6 + 12);
        assert_eq!(count("episode"), 2 + 3);
        assert_eq!(count("update"), 5);
        // pids: coordinator 1, learner 2, actor-0 3, actor-1 4; names in metadata.
        let process_names: BTreeMap<u64, String> = events
            .iter()
            .filter(|e| e["ph"] == "M" && e["name"] == "process_name")
            .map(|e| {
                (
                    e["pid"].as_u64().unwrap(),
                    e["args"]["name"].as_str().unwrap().to_string(),
                )
            })
            .collect();
        let want: BTreeMap<u64, String> = [
            (1, "coordinator"),
            (2, "learner"),
            (3, "actor-0"),
            (4, "actor-1"),
        ]
        .into_iter()
        .map(|(p, r)| (p, r.to_string()))
        .collect();
        assert_eq!(process_names, want);
        for e in &complete {
            assert!(e["ts"].as_f64().unwrap() >= 0.0);
            assert!(e["dur"].as_f64().unwrap() >= 0.0);
            assert!(e["tid"].as_u64().unwrap() >= 1);
        }
        let decision = complete
            .iter()
            .find(|e| e["name"] == "decision" && e["pid"] == 4)
            .unwrap();
        assert_eq!(decision["args"]["agent"], 1);
        assert!(decision["args"]["episode"].is_u64());
        // Every decision lies inside an episode of its thread.
        for d in complete.iter().filter(|e| e["name"] == "decision") {
            let (ts, end) = (
                d["ts"].as_f64().unwrap(),
                d["ts"].as_f64().unwrap() + d["dur"].as_f64().unwrap(),
            );
            let inside = complete.iter().any(|e| {
                e["name"] == "episode"
                    && e["pid"] == d["pid"]
                    && e["tid"] == d["tid"]
                    && e["ts"].as_f64().unwrap() <= ts + 1e-6
                    && end <= e["ts"].as_f64().unwrap() + e["dur"].as_f64().unwrap() + 1e-6
            });
            assert!(inside, "{d}");
        }
        let rejections = events
            .iter()
            .filter(|e| e["ph"] == "i" && e["cat"] == "error")
            .count();
        assert_eq!(rejections, 2);
    }

    #[test]
    fn restarts_and_appended_garbage() {
        let dir = synthetic_run();
        std::fs::write(
            dir.path().join("runtime.json"),
            r#"{"roles":{"actor-1":{"restarts":1}}}"#,
        )
        .unwrap();
        // A process killed mid-line, then restarted: the file goes on after a torn line.
        let path = dir.path().join("traces/actor-1.jsonl");
        let mut bytes = std::fs::read(&path).unwrap();
        bytes.extend_from_slice(b"{\"timestamp\":\"2026-");
        std::fs::write(&path, &bytes).unwrap();
        let d = dispatch(&path);
        on_thread("main", &d, || actor_work(1, 1, 2));
        let (trace, restarts) = load(dir.path()).unwrap();
        let report = Report::new(dir.path().to_path_buf(), &trace, &restarts);
        let a1 = report.rows.iter().find(|r| r.role == "actor-1").unwrap();
        assert_eq!((a1.episodes, a1.decisions, a1.restarts), (4, 14, Some(1)));
        assert_eq!(
            report
                .rows
                .iter()
                .find(|r| r.role == "learner")
                .unwrap()
                .restarts,
            Some(0)
        );
        assert_eq!(report.warnings.len(), 1, "{:?}", report.warnings);
        assert!(report.warnings[0].contains("skipped 1 malformed line"));
    }

    #[test]
    fn run_directory_errors_are_clear() {
        let dir = tempfile::tempdir().unwrap();
        let err = crate::cmd::trace::run(&crate::cmd::trace::TraceArgs {
            run: dir.path().join("nope"),
            chrome: None,
        })
        .unwrap_err();
        assert!(err.to_string().contains("no traces folder"), "{err}");
        assert_eq!(resolve_run_dir(dir.path()), dir.path());
    }
}
