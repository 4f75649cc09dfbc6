//! Chrome trace-event export (`pepper trace <run> --chrome FILE`), for Perfetto
//! (<https://ui.perfetto.dev>) and `chrome://tracing`.
//!
//! The file is the JSON object format `{"traceEvents": [...], "displayTimeUnit": "ms"}`:
//! - each closed span is a complete event `"ph": "X"` with `ts` = span start and `dur` = its
//!   lifetime, in microseconds from the earliest record of the run, where
//!   start = close timestamp - (busy + idle); its fields (`agent`, `episode`, `kind`) are `args`,
//!   plus `busy_us` and `idle_us`;
//! - each event is an instant event `"ph": "i"` (thread scope) named by its message, with its
//!   level as category and its fields as `args`;
//! - `pid` numbers the roles (coordinator, learner, actors in order, from 1) and `tid` the
//!   threads within a role (from 1, in order of appearance); metadata events `process_name` and
//!   `thread_name` name them.
//!
//! The busy / idle times are printed with three significant digits, so a computed start can be
//! off by up to 0.5 % of the span's lifetime (close timestamps are exact to the microsecond).
//! Viewers require the complete events of one thread to nest, so the export repairs that
//! rounding: on each thread, a span starts no earlier than the close of any span that closed
//! before it at the same or a shallower depth, and a parent starts no later than its children
//! (children within the rounding tolerance of the parent's start; others are left alone).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::TraceError;
use super::parse::{Trace, role_order};

/// One trace event.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChromeEvent {
    /// Span name, event message, or `process_name` / `thread_name` for metadata.
    pub name: String,
    /// Category: `span`, or the event's level in lower case; empty for metadata.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub cat: String,
    /// Phase: `X` complete, `i` instant, `M` metadata.
    pub ph: String,
    /// Start, microseconds from the trace origin.
    pub ts: f64,
    /// Duration in microseconds (complete events).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dur: Option<f64>,
    /// The process role's number.
    pub pid: u32,
    /// The thread's number within the role.
    pub tid: u32,
    /// Scope of an instant event (`t`: thread).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub s: Option<String>,
    /// Fields.
    #[serde(default, skip_serializing_if = "Map::is_empty")]
    pub args: Map<String, Value>,
}

/// A whole trace file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChromeTrace {
    /// The events: metadata first, then spans and events by start time.
    #[serde(rename = "traceEvents")]
    pub trace_events: Vec<ChromeEvent>,
    /// How viewers display times.
    #[serde(rename = "displayTimeUnit")]
    pub display_time_unit: String,
    /// `origin_unix_us`: the Unix time (microseconds) of `ts = 0`.
    #[serde(rename = "otherData")]
    pub other_data: Map<String, Value>,
}

/// Rounds microseconds to nanoseconds, so the file shows no float noise.
fn round_us(us: f64) -> f64 {
    (us * 1e3).round() / 1e3
}

/// Span starts (µs since the Unix epoch) repaired so that each thread's spans nest.
///
/// Per thread, in close order: `start = min(start, child starts)` over the children (spans one
/// level deeper closed since, whose start is within `tolerance` of the parent's); then
/// `start = max(start, floor[depth])` where `floor[d]` is the latest close of a span of depth
/// `<= d`; finally `start <= end`.
pub fn nested_starts(trace: &Trace) -> Vec<f64> {
    let mut starts: Vec<f64> = trace.spans.iter().map(|s| s.start_us()).collect();
    // Per (file, role, thread): floor by depth, and the unclaimed spans by depth.
    #[derive(Default)]
    struct Thread {
        floor: Vec<f64>,
        unclaimed: Vec<Vec<usize>>,
    }
    let mut threads: BTreeMap<(usize, &str, &str), Thread> = BTreeMap::new();
    for (i, span) in trace.spans.iter().enumerate() {
        let t = threads
            .entry((span.file, span.role.as_str(), span.thread.as_str()))
            .or_default();
        let depth = span.parents.len();
        let end = span.end_us as f64;
        let lifetime = span.lifetime_us();
        // Rounding of both this lifetime and a child's (each <= 0.5 %), and of the timestamps.
        let tolerance = 0.011 * lifetime + 2.0;
        let mut start = starts[i];
        if let Some(children) = t.unclaimed.get_mut(depth + 1) {
            for c in children.drain(..) {
                if starts[c] >= start - tolerance {
                    start = start.min(starts[c]);
                }
            }
        }
        if let Some(&floor) = t.floor.get(depth).or(t.floor.last()) {
            start = start.max(floor);
        }
        start = start.min(end);
        starts[i] = start;
        let last = t.floor.last().copied().unwrap_or(f64::NEG_INFINITY);
        while t.floor.len() <= depth {
            t.floor.push(last);
        }
        for f in &mut t.floor[depth..] {
            *f = f.max(end);
        }
        if t.unclaimed.len() <= depth {
            t.unclaimed.resize_with(depth + 1, Vec::new);
        }
        t.unclaimed[depth].push(i);
    }
    starts
}

/// The time origin of the export: the earliest span start or event, floored to the microsecond
/// (0 for an empty trace).
fn trace_origin(trace: &Trace, starts: &[f64]) -> f64 {
    let origin = starts
        .iter()
        .copied()
        .chain(trace.events.iter().map(|e| e.ts_us as f64))
        .fold(f64::INFINITY, f64::min);
    if origin.is_finite() {
        origin.floor()
    } else {
        0.0
    }
}

/// The `pid` of every role and the `tid` of every (role, thread).
struct Ids<'t> {
    pids: BTreeMap<&'t str, u32>,
    tids: BTreeMap<(&'t str, &'t str), u32>,
    /// Every (role, thread) in order of appearance.
    thread_order: Vec<(&'t str, &'t str)>,
}

impl<'t> Ids<'t> {
    /// pid per role (in the order of `roles`, from 1), tid per (role, thread) in order of
    /// appearance (spans first, then events; from 1 within each role).
    fn of(trace: &'t Trace, roles: &'t [String]) -> Self {
        let pids: BTreeMap<&str, u32> = roles
            .iter()
            .enumerate()
            .map(|(i, r)| (r.as_str(), i as u32 + 1))
            .collect();
        let mut tids: BTreeMap<(&str, &str), u32> = BTreeMap::new();
        let mut threads_per_role: BTreeMap<&str, u32> = BTreeMap::new();
        let mut thread_order: Vec<(&str, &str)> = Vec::new();
        let records = trace
            .spans
            .iter()
            .map(|s| (s.role.as_str(), s.thread.as_str()))
            .chain(
                trace
                    .events
                    .iter()
                    .map(|e| (e.role.as_str(), e.thread.as_str())),
            );
        for key in records {
            if let std::collections::btree_map::Entry::Vacant(slot) = tids.entry(key) {
                let n = threads_per_role.entry(key.0).or_default();
                *n += 1;
                slot.insert(*n);
                thread_order.push(key);
            }
        }
        Self {
            pids,
            tids,
            thread_order,
        }
    }

    fn pid(&self, role: &str) -> u32 {
        self.pids.get(role).copied().unwrap_or(0)
    }

    fn tid(&self, role: &str, thread: &str) -> u32 {
        self.tids.get(&(role, thread)).copied().unwrap_or(0)
    }
}

/// The metadata events: each role's `process_name` and `process_sort_index`, then each
/// thread's `thread_name`.
fn metadata_events(roles: &[String], ids: &Ids<'_>) -> Vec<ChromeEvent> {
    let mut meta = Vec::new();
    for role in roles {
        let pid = ids.pid(role);
        let mut name = Map::new();
        name.insert("name".into(), Value::from(role.as_str()));
        meta.push(metadata("process_name", pid, 0, name));
        let mut sort = Map::new();
        let (group, index, _) = role_order(role);
        sort.insert("sort_index".into(), Value::from(pid));
        sort.insert("group".into(), Value::from(group));
        sort.insert("index".into(), Value::from(index));
        meta.push(metadata("process_sort_index", pid, 0, sort));
    }
    for (role, thread) in &ids.thread_order {
        let mut name = Map::new();
        let label = if thread.is_empty() { "unnamed" } else { thread };
        name.insert("name".into(), Value::from(label));
        meta.push(metadata(
            "thread_name",
            ids.pid(role),
            ids.tid(role, thread),
            name,
        ));
    }
    meta
}

/// The complete events of the spans (starting at `starts`) and the instant events of the
/// events, timed from `origin`: by start, at equal starts the longer (enclosing) span first.
fn timed_events(trace: &Trace, starts: &[f64], origin: f64, ids: &Ids<'_>) -> Vec<ChromeEvent> {
    let mut timed = Vec::with_capacity(trace.spans.len() + trace.events.len());
    for (span, &start) in trace.spans.iter().zip(starts) {
        let mut args = span.fields.clone();
        args.insert(
            "busy_us".into(),
            Value::from(round_us(span.busy_ns as f64 / 1e3)),
        );
        args.insert(
            "idle_us".into(),
            Value::from(round_us(span.idle_ns as f64 / 1e3)),
        );
        timed.push(ChromeEvent {
            name: span.name.clone(),
            cat: "span".into(),
            ph: "X".into(),
            ts: round_us(start - origin),
            dur: Some(round_us(span.end_us as f64 - start)),
            pid: ids.pid(&span.role),
            tid: ids.tid(&span.role, &span.thread),
            s: None,
            args,
        });
    }
    for event in &trace.events {
        let mut args = event.fields.clone();
        if !event.target.is_empty() {
            args.insert("target".into(), Value::from(event.target.as_str()));
        }
        timed.push(ChromeEvent {
            name: if event.message.is_empty() {
                "event".into()
            } else {
                event.message.clone()
            },
            cat: event.level.to_ascii_lowercase(),
            ph: "i".into(),
            ts: round_us(event.ts_us as f64 - origin),
            dur: None,
            pid: ids.pid(&event.role),
            tid: ids.tid(&event.role, &event.thread),
            s: Some("t".into()),
            args,
        });
    }
    // By start; at equal starts the longer (enclosing) span first.
    timed.sort_by(|a, b| {
        a.ts.total_cmp(&b.ts)
            .then_with(|| b.dur.unwrap_or(0.0).total_cmp(&a.dur.unwrap_or(0.0)))
    });
    timed
}

/// Builds the Chrome trace of `trace`.
pub fn chrome_trace(trace: &Trace) -> ChromeTrace {
    let starts = nested_starts(trace);
    let origin = trace_origin(trace, &starts);
    // pid per role, tid per (role, thread) in order of appearance.
    let roles = trace.roles();
    let ids = Ids::of(trace, &roles);
    let mut meta = metadata_events(&roles, &ids);
    meta.extend(timed_events(trace, &starts, origin, &ids));

    let mut other = Map::new();
    other.insert("origin_unix_us".into(), Value::from(origin as i64));
    ChromeTrace {
        trace_events: meta,
        display_time_unit: "ms".into(),
        other_data: other,
    }
}

fn metadata(name: &str, pid: u32, tid: u32, args: Map<String, Value>) -> ChromeEvent {
    ChromeEvent {
        name: name.into(),
        cat: String::new(),
        ph: "M".into(),
        ts: 0.0,
        dur: None,
        pid,
        tid,
        s: None,
        args,
    }
}

/// Writes the Chrome trace of `trace` to `path`; returns the number of events written.
pub fn write_chrome(trace: &Trace, path: &Path) -> Result<usize, TraceError> {
    let chrome = chrome_trace(trace);
    let io = |source| TraceError::Io {
        path: path.to_path_buf(),
        source,
    };
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io)?;
    }
    let file = std::fs::File::create(path).map_err(io)?;
    let mut out = std::io::BufWriter::new(file);
    serde_json::to_writer(&mut out, &chrome).map_err(|e| io(e.into()))?;
    out.write_all(b"\n").map_err(io)?;
    out.flush().map_err(io)?;
    Ok(chrome.trace_events.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trace::parse::SpanRecord;

    fn span(thread: &str, name: &str, parents: &[&str], end_us: i64, life_us: u64) -> SpanRecord {
        SpanRecord {
            role: "actor-0".into(),
            thread: thread.into(),
            name: name.into(),
            fields: Map::new(),
            parents: parents.iter().map(|p| p.to_string()).collect(),
            end_us,
            busy_ns: life_us * 1000,
            idle_ns: 0,
            file: 0,
        }
    }

    #[test]
    fn rounding_is_repaired_into_nesting() {
        // True layout: episode [1000, 3000] with decisions [1000, 2000] and [2000, 3000].
        // Rounded lifetimes: the episode's too short by 10 µs, the second decision's too long.
        let trace = Trace {
            spans: vec![
                span("main", "decision", &["episode"], 2000, 1000),
                span("main", "decision", &["episode"], 3000, 1004),
                span("main", "episode", &[], 3000, 1990),
                // A later sibling episode with a rounded-long lifetime reaching into the first.
                span("main", "episode", &[], 5000, 2003),
                // Another thread is independent.
                span("other", "receive", &[], 2500, 2000),
            ],
            ..Trace::default()
        };
        let starts = nested_starts(&trace);
        assert_eq!(starts[0], 1000.0);
        assert_eq!(starts[1], 2000.0); // not before its sibling's close
        assert_eq!(starts[2], 1000.0); // extended back to its first child
        assert_eq!(starts[3], 3000.0); // not before the previous episode's close
        assert_eq!(starts[4], 500.0);
    }

    #[test]
    fn orphans_far_outside_the_parent_are_not_claimed() {
        // A child left over from a killed process (its parent never closed), then a new process
        // on the same thread name.
        let trace = Trace {
            spans: vec![
                span("main", "decision", &["episode"], 1_000, 500),
                span("main", "decision", &["episode"], 100_000, 1_000),
                span("main", "episode", &[], 100_000, 2_000),
            ],
            ..Trace::default()
        };
        let starts = nested_starts(&trace);
        assert_eq!(starts[2], 98_000.0);
    }

    #[test]
    fn events_roles_and_threads() {
        let mut a = span("actor-0", "decision", &[], 2_000_000, 1_000);
        a.fields.insert("agent".into(), Value::from(4));
        let mut l = span("learner", "update", &[], 1_500_000, 500);
        l.role = "learner".into();
        let trace = Trace {
            spans: vec![a, l],
            ..Trace::default()
        };
        let chrome = chrome_trace(&trace);
        let json = serde_json::to_value(&chrome).unwrap();
        assert_eq!(json["displayTimeUnit"], "ms");
        let events = json["traceEvents"].as_array().unwrap();
        let x: Vec<&Value> = events.iter().filter(|e| e["ph"] == "X").collect();
        assert_eq!(x.len(), 2);
        // Origin = the update's start (1_499_500 µs).
        assert_eq!(json["otherData"]["origin_unix_us"], 1_499_500);
        assert_eq!(x[0]["name"], "update");
        assert_eq!(x[0]["ts"], 0.0);
        assert_eq!(x[0]["dur"], 500.0);
        assert_eq!(x[0]["pid"], 1); // learner before actor-0
        assert_eq!(x[1]["name"], "decision");
        assert_eq!(x[1]["ts"], 499_500.0);
        assert_eq!(x[1]["dur"], 1_000.0);
        assert_eq!(x[1]["pid"], 2);
        assert_eq!(x[1]["tid"], 1);
        assert_eq!(x[1]["args"]["agent"], 4);
        assert_eq!(x[1]["args"]["busy_us"], 1_000.0);
        let names: Vec<(&Value, &Value)> = events
            .iter()
            .filter(|e| e["ph"] == "M" && e["name"] == "process_name")
            .map(|e| (&e["pid"], &e["args"]["name"]))
            .collect();
        assert_eq!(
            names,
            [
                (&Value::from(1), &Value::from("learner")),
                (&Value::from(2), &Value::from("actor-0"))
            ]
        );
    }

    #[test]
    fn empty_trace_exports_only_the_frame() {
        let chrome = chrome_trace(&Trace::default());
        assert!(chrome.trace_events.is_empty());
        let text = serde_json::to_string(&chrome).unwrap();
        let back: ChromeTrace = serde_json::from_str(&text).unwrap();
        assert_eq!(back, chrome);
    }
}
