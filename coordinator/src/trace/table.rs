//! The per-process table of `pepper trace`.
//!
//! One row per role, computed from the closed spans and events of that role:
//!
//! | column      | computed as                                                                  |
//! |-------------|------------------------------------------------------------------------------|
//! | episodes    | closed `episode` spans (actors; a re-run after a restart counts again)        |
//! | updates     | closed `update` spans (learner: histories handled, duplicates included)       |
//! | decisions   | closed `decision` spans                                                       |
//! | dec/s busy  | decisions / sum of `decision` busy time (planner throughput while planning)  |
//! | dec/s wall  | decisions / wall time of the role                                             |
//! | p50, p99 ms | nearest-rank percentiles of `decision` busy times                             |
//! | blocked s   | sum of `receive` busy time (waiting for messages)                             |
//! | blocked %   | blocked / wall time                                                           |
//! | rejected    | ERROR events "message rejected" or "history rejected"                         |
//! | restarts    | from `runtime.json` (`-` when it is absent or unreadable)                     |
//!
//! Wall time of a role = latest record (span close or event) - earliest record (span start =
//! close - (busy + idle), or event), so for a restarted process it includes the time it was down.
//! The transport also logs each rejected frame as a WARN "message rejected"; only the role loops'
//! ERROR events are counted, so each rejection counts once.

use std::collections::BTreeMap;
use std::fmt;
use std::path::PathBuf;

use super::parse::{Restarts, Trace, role_order};
use pepper_shared::metrics::quantiles::nearest_rank;

/// The statistics of one process role.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ProcessStats {
    /// The role (`coordinator`, `learner`, `actor-0`, ...).
    pub role: String,
    /// Closed `episode` spans.
    pub episodes: u64,
    /// Closed `update` spans.
    pub updates: u64,
    /// Closed `decision` spans.
    pub decisions: u64,
    /// Sum of the `decision` spans' busy time, seconds.
    pub decision_busy_s: f64,
    /// Median `decision` busy time, milliseconds (nearest rank).
    pub decision_p50_ms: Option<f64>,
    /// 99th percentile `decision` busy time, milliseconds (nearest rank).
    pub decision_p99_ms: Option<f64>,
    /// Sum of the `receive` spans' busy time, seconds.
    pub blocked_s: f64,
    /// Latest minus earliest record of the role, seconds.
    pub wall_s: f64,
    /// ERROR events "message rejected" / "history rejected".
    pub rejected: u64,
    /// Restarts from `runtime.json`, `None` when unknown.
    pub restarts: Option<u64>,
}

impl ProcessStats {
    /// `decisions / decision_busy_s`; `None` without decisions.
    pub fn decisions_per_busy_s(&self) -> Option<f64> {
        (self.decisions > 0 && self.decision_busy_s > 0.0)
            .then(|| self.decisions as f64 / self.decision_busy_s)
    }

    /// `decisions / wall_s`; `None` without decisions.
    pub fn decisions_per_wall_s(&self) -> Option<f64> {
        (self.decisions > 0 && self.wall_s > 0.0).then(|| self.decisions as f64 / self.wall_s)
    }

    /// `100 * blocked_s / wall_s`; `None` when the wall time is zero.
    pub fn blocked_pct(&self) -> Option<f64> {
        (self.wall_s > 0.0).then(|| 100.0 * self.blocked_s / self.wall_s)
    }
}

/// Whether an event is a rejection the role loops logged.
fn is_rejection(level: &str, message: &str) -> bool {
    level == "ERROR" && matches!(message, "message rejected" | "history rejected")
}

/// Per-role statistics, in role order; roles listed only in `runtime.json` get an empty row.
pub fn summarize(trace: &Trace, restarts: &Restarts) -> Vec<ProcessStats> {
    #[derive(Default)]
    struct Acc {
        stats: ProcessStats,
        decision_ms: Vec<f64>,
        first_us: f64,
        last_us: f64,
        seen: bool,
    }
    impl Acc {
        fn time(&mut self, start: f64, end: f64) {
            if self.seen {
                self.first_us = self.first_us.min(start);
                self.last_us = self.last_us.max(end);
            } else {
                (self.first_us, self.last_us, self.seen) = (start, end, true);
            }
        }
    }
    let mut acc: BTreeMap<String, Acc> = BTreeMap::new();
    for span in &trace.spans {
        let a = acc.entry(span.role.clone()).or_default();
        a.time(span.start_us(), span.end_us as f64);
        match span.name.as_str() {
            "episode" => a.stats.episodes += 1,
            "update" => a.stats.updates += 1,
            "decision" => {
                a.stats.decisions += 1;
                a.stats.decision_busy_s += span.busy_ns as f64 / 1e9;
                a.decision_ms.push(span.busy_ms());
            }
            "receive" => a.stats.blocked_s += span.busy_ns as f64 / 1e9,
            _ => {}
        }
    }
    for event in &trace.events {
        let a = acc.entry(event.role.clone()).or_default();
        a.time(event.ts_us as f64, event.ts_us as f64);
        if is_rejection(&event.level, &event.message) {
            a.stats.rejected += 1;
        }
    }
    if let Restarts::Known(map) = restarts {
        for role in map.keys() {
            acc.entry(role.clone()).or_default();
        }
    }
    let mut rows: Vec<ProcessStats> = acc
        .into_iter()
        .map(|(role, mut a)| {
            a.decision_ms.sort_by(f64::total_cmp);
            ProcessStats {
                restarts: restarts.of(&role),
                role,
                decision_p50_ms: nearest_rank(&a.decision_ms, 0.5),
                decision_p99_ms: nearest_rank(&a.decision_ms, 0.99),
                wall_s: (a.last_us - a.first_us).max(0.0) / 1e6,
                ..a.stats
            }
        })
        .collect();
    rows.sort_by_key(|r| role_order(&r.role));
    rows
}

/// What `pepper trace` prints: the table plus what went wrong reading the files.
#[derive(Debug, Clone)]
pub struct Report {
    /// The run directory.
    pub run_dir: PathBuf,
    /// Lines read, spans and events found.
    pub lines: u64,
    /// Closed spans.
    pub spans: usize,
    /// Events.
    pub events: usize,
    /// One row per role.
    pub rows: Vec<ProcessStats>,
    /// Warnings (malformed lines, unnamed span closes, unreadable `runtime.json`).
    pub warnings: Vec<String>,
}

impl Report {
    /// Summarizes `trace` (read from `run_dir`) with `restarts`.
    pub fn new(run_dir: PathBuf, trace: &Trace, restarts: &Restarts) -> Report {
        let mut warnings = Vec::new();
        for f in &trace.files {
            if f.malformed > 0 {
                let first = f
                    .first_malformed
                    .as_ref()
                    .map(|(line, why)| format!(" (first at line {line}: {why})"))
                    .unwrap_or_default();
                warnings.push(format!(
                    "{}: skipped {} malformed line(s){first}",
                    f.path.display(),
                    f.malformed
                ));
            }
            if f.unnamed_closes > 0 {
                warnings.push(format!(
                    "{}: skipped {} span-close line(s) that do not name their span \
                     (written without the current span)",
                    f.path.display(),
                    f.unnamed_closes
                ));
            }
        }
        if let Restarts::Unreadable(why) = restarts {
            warnings.push(format!("runtime.json: {why}; restarts unknown"));
        }
        Report {
            run_dir,
            lines: trace.files.iter().map(|f| f.lines).sum(),
            spans: trace.spans.len(),
            events: trace.events.len(),
            rows: summarize(trace, restarts),
            warnings,
        }
    }

    /// The table as text rows (header first), each cell already formatted.
    pub fn cells(&self) -> Vec<Vec<String>> {
        let opt = |v: Option<f64>, digits: usize| match v {
            Some(v) => format!("{v:.digits$}"),
            None => "-".to_string(),
        };
        let mut out = vec![
            [
                "role",
                "episodes",
                "updates",
                "decisions",
                "dec/s busy",
                "dec/s wall",
                "p50 ms",
                "p99 ms",
                "blocked s",
                "blocked %",
                "rejected",
                "restarts",
            ]
            .map(String::from)
            .to_vec(),
        ];
        for r in &self.rows {
            out.push(vec![
                r.role.clone(),
                r.episodes.to_string(),
                r.updates.to_string(),
                r.decisions.to_string(),
                opt(r.decisions_per_busy_s(), 1),
                opt(r.decisions_per_wall_s(), 1),
                opt(r.decision_p50_ms, 3),
                opt(r.decision_p99_ms, 3),
                format!("{:.3}", r.blocked_s),
                opt(r.blocked_pct(), 1),
                r.rejected.to_string(),
                r.restarts.map_or_else(|| "-".into(), |n| n.to_string()),
            ]);
        }
        out
    }
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "trace of {}: {} lines, {} spans, {} events",
            self.run_dir.display(),
            self.lines,
            self.spans,
            self.events
        )?;
        let cells = self.cells();
        let columns = cells.first().map_or(0, Vec::len);
        let widths: Vec<usize> = (0..columns)
            .map(|c| {
                cells
                    .iter()
                    .map(|row| row[c].chars().count())
                    .max()
                    .unwrap_or(0)
            })
            .collect();
        for row in &cells {
            let mut line = String::new();
            for (c, cell) in row.iter().enumerate() {
                let w = widths[c];
                if c == 0 {
                    line.push_str(&format!("{cell:<w$}"));
                } else {
                    line.push_str(&format!("  {cell:>w$}"));
                }
            }
            writeln!(f, "{}", line.trim_end())?;
        }
        writeln!(
            f,
            "dec/s busy = decisions / summed decision busy time; dec/s wall = decisions / the \
             role's wall time (first to last trace record);\np50/p99 = nearest-rank decision busy \
             time; blocked = summed receive-span busy time (% of wall); rejected = logged \
             message/history rejections;\nrestarts from runtime.json (- when absent)."
        )?;
        for w in &self.warnings {
            writeln!(f, "warning: {w}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    /// A span-close line of `role`'s thread `thread`, closed at `end_s` seconds.
    fn close(thread: &str, name: &str, end_s: f64, busy: &str, idle: &str) -> String {
        let micros = (end_s * 1e6).round() as i64;
        format!(
            r#"{{"timestamp":"1970-01-01T00:{:02}:{:02}.{:06}Z","level":"INFO","fields":{{"message":"close","time.busy":"{busy}","time.idle":"{idle}"}},"target":"t","span":{{"name":"{name}"}},"spans":[],"threadName":"{thread}"}}"#,
            micros / 60_000_000,
            (micros / 1_000_000) % 60,
            micros % 1_000_000
        )
    }

    fn event(thread: &str, level: &str, message: &str, at_s: u32) -> String {
        format!(
            r#"{{"timestamp":"1970-01-01T00:00:{at_s:02}.000000Z","level":"{level}","fields":{{"message":"{message}"}},"target":"t","threadName":"{thread}"}}"#
        )
    }

    #[test]
    fn table_from_known_durations() {
        // actor-0: 100 decisions of 1..=100 ms, one after another from t = 10 s, inside one
        // episode; 4 s blocked in receive; one rejection (plus the transport's WARN twin).
        let mut lines = Vec::new();
        let mut t = 10.0;
        for ms in 1..=100 {
            t += f64::from(ms) / 1e3;
            lines.push(close("actor-0", "decision", t, &format!("{ms}.0ms"), "0ns"));
        }
        // 5.05 s of decisions; the episode spans them all.
        lines.push(close("actor-0", "episode", t, "5.05s", "0ns"));
        lines.push(close("actor-0", "receive", t + 4.0, "4.00s", "0ns"));
        lines.push(event("actor-0", "WARN", "message rejected", 20));
        lines.push(event("actor-0", "ERROR", "message rejected", 20));
        // learner: 3 updates, one rejected history, from t = 10 s to 30 s.
        lines.push(event("learner", "INFO", "learner ready", 10));
        for k in 0..3 {
            lines.push(close(
                "learner",
                "update",
                11.0 + f64::from(k),
                "1.00ms",
                "0ns",
            ));
        }
        lines.push(event("learner", "ERROR", "history rejected", 30));
        let text = lines.join("\n");
        let mut trace = Trace::default();
        trace
            .add_reader(
                Path::new("coordinator.jsonl"),
                "coordinator",
                text.as_bytes(),
            )
            .unwrap();
        let restarts = Restarts::from_json_text(r#"{"actor-0":{"restarts":2}}"#);
        let report = Report::new(PathBuf::from("runs/x"), &trace, &restarts);
        assert!(report.warnings.is_empty(), "{:?}", report.warnings);
        assert_eq!(report.rows.len(), 2);
        let learner = &report.rows[0];
        assert_eq!(learner.role, "learner");
        assert_eq!(
            (learner.updates, learner.decisions, learner.rejected),
            (3, 0, 1)
        );
        assert_eq!(learner.restarts, Some(0));
        assert!((learner.wall_s - 20.0).abs() < 1e-6, "{}", learner.wall_s);
        assert_eq!(learner.decisions_per_busy_s(), None);
        let actor = &report.rows[1];
        assert_eq!(actor.role, "actor-0");
        assert_eq!(
            (actor.episodes, actor.decisions, actor.rejected),
            (1, 100, 1)
        );
        assert_eq!(actor.restarts, Some(2));
        assert_eq!(actor.decision_p50_ms, Some(50.0));
        assert_eq!(actor.decision_p99_ms, Some(99.0));
        assert!((actor.decision_busy_s - 5.05).abs() < 1e-9);
        assert!((actor.decisions_per_busy_s().unwrap() - 100.0 / 5.05).abs() < 1e-9);
        // Wall: episode start (10 s) to the rejection event (20 s).
        assert!((actor.wall_s - 10.0).abs() < 1e-5, "{}", actor.wall_s);
        assert!((actor.decisions_per_wall_s().unwrap() - 10.0).abs() < 1e-4);
        assert!((actor.blocked_s - 4.0).abs() < 1e-9);
        assert!((actor.blocked_pct().unwrap() - 40.0).abs() < 1e-4);
        let text = report.to_string();
        assert!(text.contains("dec/s busy"), "{text}");
        let actor_line = text.lines().find(|l| l.starts_with("actor-0")).unwrap();
        let cells: Vec<&str> = actor_line.split_whitespace().collect();
        assert_eq!(
            cells,
            [
                "actor-0", "1", "0", "100", "19.8", "10.0", "50.000", "99.000", "4.000", "40.0",
                "1", "2"
            ]
        );
    }

    #[test]
    fn report_warns_about_bad_lines_and_runtime_json() {
        let text = format!(
            "{}\ngarbage\n{}\n",
            close("main", "decision", 1.0, "1.00ms", "0ns"),
            r#"{"timestamp":"1970-01-01T00:00:01Z","level":"INFO","fields":{"message":"close","time.busy":"1ms","time.idle":"1ms"},"threadName":"main"}"#
        );
        let mut trace = Trace::default();
        trace
            .add_reader(
                Path::new("traces/actor-1.jsonl"),
                "actor-1",
                text.as_bytes(),
            )
            .unwrap();
        let report = Report::new(
            PathBuf::from("r"),
            &trace,
            &Restarts::Unreadable("not JSON".into()),
        );
        assert_eq!(report.rows.len(), 1);
        assert_eq!(report.rows[0].decisions, 1);
        assert_eq!(report.rows[0].restarts, None);
        let out = report.to_string();
        assert!(
            out.contains(
                "warning: traces/actor-1.jsonl: skipped 1 malformed line(s) (first at line 2"
            ),
            "{out}"
        );
        assert!(out.contains("skipped 1 span-close line(s)"), "{out}");
        assert!(out.contains("warning: runtime.json: not JSON"), "{out}");
    }
}
