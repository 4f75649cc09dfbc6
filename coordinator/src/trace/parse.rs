//! Reading the JSON-lines trace files back into spans and events.
//!
//! [`pepper_shared::telemetry::init`] writes one JSON object per line with tracing-subscriber's
//! JSON format. A span-close line looks like
//!
//! ```text
//! {"timestamp":"2026-01-02T03:04:05.123456Z","level":"INFO",
//!  "fields":{"message":"close","time.busy":"2.09ms","time.idle":"2.86µs"},
//!  "target":"pepper_actor::episode","span":{"agent":3,"episode":1,"name":"decision"},
//!  "spans":[{"agent":3,"episode":1,"name":"episode"}],"threadName":"actor-0"}
//! ```
//!
//! `timestamp` is the close time (microseconds, UTC), `span` the closed span (its fields and
//! name), `spans` its parents from root to leaf (the thread's span stack at close, which no longer
//! holds the closed span), and `time.busy` / `time.idle` the time spent inside the span and the
//! rest of its lifetime, printed with three significant digits (`"456µs"`, `"1.23ms"`, `"2.10s"`).
//! Any other line is an event (`fields.message` is its message). A line that is not such an
//! object is malformed: it is counted and skipped, never fatal.
//!
//! Roles: a file `traces/<role>.jsonl` belongs to `<role>`, except lines written by a thread named
//! like a role (`learner`, `actor-3`, `coordinator`), which belong to that role: in-process runs
//! write every role into `coordinator.jsonl` from threads named after the roles.

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};

use serde_json::{Map, Value};

use super::TraceError;

/// One closed span.
#[derive(Debug, Clone, PartialEq)]
pub struct SpanRecord {
    /// The process role it belongs to (`learner`, `actor-0`, ...).
    pub role: String,
    /// The thread that closed it.
    pub thread: String,
    /// The span's name (`episode`, `decision`, `receive`, ...).
    pub name: String,
    /// The span's fields (`agent`, `episode`, `kind`, ...), without `name`.
    pub fields: Map<String, Value>,
    /// Names of the enclosing spans, root first; `parents.len()` is the nesting depth.
    pub parents: Vec<String>,
    /// Close time, microseconds since the Unix epoch.
    pub end_us: i64,
    /// Time spent inside the span (entered), nanoseconds.
    pub busy_ns: u64,
    /// Rest of the span's lifetime (created or re-entered but not entered), nanoseconds.
    pub idle_ns: u64,
    /// Index of the file it was read from in [`Trace::files`].
    pub file: usize,
}

impl SpanRecord {
    /// Lifetime in microseconds: `(busy + idle) / 1000`.
    pub fn lifetime_us(&self) -> f64 {
        (self.busy_ns + self.idle_ns) as f64 / 1e3
    }

    /// Creation time in microseconds since the Unix epoch: `end - (busy + idle)`.
    pub fn start_us(&self) -> f64 {
        self.end_us as f64 - self.lifetime_us()
    }

    /// Busy time in milliseconds.
    pub fn busy_ms(&self) -> f64 {
        self.busy_ns as f64 / 1e6
    }
}

/// One event (a log line that is not a span close).
#[derive(Debug, Clone, PartialEq)]
pub struct EventRecord {
    /// The process role it belongs to.
    pub role: String,
    /// The thread that logged it.
    pub thread: String,
    /// `ERROR`, `WARN`, `INFO`, `DEBUG` or `TRACE`.
    pub level: String,
    /// The message (`fields.message`; empty when there is none).
    pub message: String,
    /// The other fields.
    pub fields: Map<String, Value>,
    /// The module that logged it.
    pub target: String,
    /// Time, microseconds since the Unix epoch.
    pub ts_us: i64,
    /// Index of the file it was read from in [`Trace::files`].
    pub file: usize,
}

/// What reading one trace file found.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FileReport {
    /// The file.
    pub path: PathBuf,
    /// The role named by the file (its stem).
    pub role: String,
    /// Non-empty lines read.
    pub lines: u64,
    /// Lines skipped as malformed.
    pub malformed: u64,
    /// The first malformed line: (1-based line number, why).
    pub first_malformed: Option<(u64, String)>,
    /// Span-close lines that do not name their span (written without the `span` key); skipped.
    pub unnamed_closes: u64,
}

/// Why one line could not be used.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LineError {
    /// Not UTF-8.
    #[error("not UTF-8")]
    NotUtf8,
    /// Not JSON.
    #[error("not JSON: {0}")]
    Json(String),
    /// JSON, but not an object.
    #[error("not a JSON object")]
    NotObject,
    /// A required key is missing or has the wrong type.
    #[error("missing or invalid `{0}`")]
    Missing(&'static str),
    /// The timestamp is not RFC 3339.
    #[error("bad timestamp {0:?}")]
    Timestamp(String),
    /// A `time.busy` / `time.idle` value is not a duration.
    #[error("bad duration {0:?}")]
    Duration(String),
}

/// One parsed line.
#[derive(Debug, Clone, PartialEq)]
pub enum Line {
    /// A span close.
    Span(SpanRecord),
    /// An event.
    Event(EventRecord),
    /// A span close that does not say which span closed.
    UnnamedClose,
}

/// Everything read from a run's trace files.
#[derive(Debug, Clone, Default)]
pub struct Trace {
    /// Closed spans, file by file, in file order.
    pub spans: Vec<SpanRecord>,
    /// Events, file by file, in file order.
    pub events: Vec<EventRecord>,
    /// One report per file read, in the order read.
    pub files: Vec<FileReport>,
}

impl Trace {
    /// Reads every `*.jsonl` file of `traces_dir` (sorted by name).
    ///
    /// Errors: the folder is missing or unreadable, holds no `*.jsonl` file, or a file cannot be
    /// read. Malformed lines are not errors: they are counted in [`FileReport::malformed`].
    pub fn read_dir(traces_dir: &Path) -> Result<Trace, TraceError> {
        if !traces_dir.is_dir() {
            return Err(TraceError::NoTraces {
                dir: traces_dir.to_path_buf(),
            });
        }
        let io = |source| TraceError::Io {
            path: traces_dir.to_path_buf(),
            source,
        };
        let mut paths = Vec::new();
        for entry in std::fs::read_dir(traces_dir).map_err(io)? {
            let path = entry.map_err(io)?.path();
            if path.is_file() && path.extension().is_some_and(|e| e == "jsonl") {
                paths.push(path);
            }
        }
        if paths.is_empty() {
            return Err(TraceError::NoTraceFiles {
                dir: traces_dir.to_path_buf(),
            });
        }
        paths.sort();
        let mut trace = Trace::default();
        for path in paths {
            let file = std::fs::File::open(&path).map_err(|source| TraceError::Io {
                path: path.clone(),
                source,
            })?;
            let role = path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            trace
                .add_reader(&path, &role, std::io::BufReader::new(file))
                .map_err(|source| TraceError::Io { path, source })?;
        }
        Ok(trace)
    }

    /// Reads one trace file's lines from `reader`; `role` is the role the file names.
    ///
    /// Only I/O errors fail; malformed lines are counted and skipped.
    pub fn add_reader(
        &mut self,
        path: &Path,
        role: &str,
        mut reader: impl BufRead,
    ) -> std::io::Result<&FileReport> {
        let file = self.files.len();
        let mut report = FileReport {
            path: path.to_path_buf(),
            role: role.to_string(),
            ..FileReport::default()
        };
        let mut buf = Vec::new();
        let mut number = 0u64;
        loop {
            buf.clear();
            if reader.read_until(b'\n', &mut buf)? == 0 {
                break;
            }
            number += 1;
            let parsed = match std::str::from_utf8(&buf) {
                Ok(text) => {
                    let text = text.trim();
                    if text.is_empty() {
                        continue;
                    }
                    parse_line(role, text)
                }
                Err(_) => Err(LineError::NotUtf8),
            };
            report.lines += 1;
            match parsed {
                Ok(Line::Span(mut s)) => {
                    s.file = file;
                    self.spans.push(s);
                }
                Ok(Line::Event(mut e)) => {
                    e.file = file;
                    self.events.push(e);
                }
                Ok(Line::UnnamedClose) => report.unnamed_closes += 1,
                Err(e) => {
                    report.malformed += 1;
                    if report.first_malformed.is_none() {
                        report.first_malformed = Some((number, e.to_string()));
                    }
                }
            }
        }
        self.files.push(report);
        Ok(&self.files[file])
    }

    /// Every role seen, in [`role_order`].
    pub fn roles(&self) -> Vec<String> {
        let mut roles: Vec<String> = self
            .spans
            .iter()
            .map(|s| s.role.clone())
            .chain(self.events.iter().map(|e| e.role.clone()))
            .collect();
        roles.sort_by_key(|r| role_order(r));
        roles.dedup();
        roles
    }
}

/// Sort key of a role: coordinator, learner, actors by index, then anything else by name.
pub fn role_order(role: &str) -> (u8, u64, String) {
    match role {
        "coordinator" => (0, 0, String::new()),
        "learner" => (1, 0, String::new()),
        _ => match actor_index(role) {
            Some(i) => (2, i, String::new()),
            None => (3, 0, role.to_string()),
        },
    }
}

/// `Some(i)` for `actor-<i>`.
fn actor_index(role: &str) -> Option<u64> {
    let digits = role.strip_prefix("actor-")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// Whether a thread name is a role name (`coordinator`, `learner`, `actor-<i>`).
fn is_role_name(name: &str) -> bool {
    name == "coordinator" || name == "learner" || actor_index(name).is_some()
}

/// The role of a line written by `thread` into the file of `file_role`.
pub fn line_role(file_role: &str, thread: &str) -> String {
    if is_role_name(thread) {
        thread.to_string()
    } else {
        file_role.to_string()
    }
}

/// Parses one trace line written into the file of `file_role`.
pub fn parse_line(file_role: &str, text: &str) -> Result<Line, LineError> {
    let value: Value = serde_json::from_str(text).map_err(|e| LineError::Json(e.to_string()))?;
    let Value::Object(mut obj) = value else {
        return Err(LineError::NotObject);
    };
    let ts = obj
        .get("timestamp")
        .and_then(Value::as_str)
        .ok_or(LineError::Missing("timestamp"))?;
    let ts_us = parse_timestamp_us(ts).ok_or_else(|| LineError::Timestamp(ts.to_string()))?;
    let thread = obj
        .get("threadName")
        .and_then(Value::as_str)
        .unwrap_or("")
        .to_string();
    let role = line_role(file_role, &thread);
    let Some(Value::Object(mut fields)) = obj.remove("fields") else {
        return Err(LineError::Missing("fields"));
    };
    let message = match fields.remove("message") {
        Some(Value::String(s)) => s,
        Some(other) => other.to_string(),
        None => String::new(),
    };
    if message == "close" && fields.contains_key("time.busy") {
        let busy_ns = duration_field(&fields, "time.busy")?;
        let idle_ns = duration_field(&fields, "time.idle")?;
        let Some(Value::Object(mut span)) = obj.remove("span") else {
            return Ok(Line::UnnamedClose);
        };
        let Some(Value::String(name)) = span.remove("name") else {
            return Err(LineError::Missing("span.name"));
        };
        let parents = match obj.get("spans") {
            Some(Value::Array(list)) => list
                .iter()
                .map(|s| {
                    s.get("name")
                        .and_then(Value::as_str)
                        .unwrap_or("")
                        .to_string()
                })
                .collect(),
            _ => Vec::new(),
        };
        return Ok(Line::Span(SpanRecord {
            role,
            thread,
            name,
            fields: span,
            parents,
            end_us: ts_us,
            busy_ns,
            idle_ns,
            file: 0,
        }));
    }
    let level = obj
        .get("level")
        .and_then(Value::as_str)
        .ok_or(LineError::Missing("level"))?
        .to_string();
    let target = obj
        .get("target")
        .and_then(Value::as_str)
        .unwrap_or("")
        .to_string();
    Ok(Line::Event(EventRecord {
        role,
        thread,
        level,
        message,
        fields,
        target,
        ts_us,
        file: 0,
    }))
}

fn duration_field(fields: &Map<String, Value>, key: &'static str) -> Result<u64, LineError> {
    let text = fields
        .get(key)
        .and_then(Value::as_str)
        .ok_or(LineError::Missing(key))?;
    parse_duration_ns(text).ok_or_else(|| LineError::Duration(text.to_string()))
}

/// Parses tracing-subscriber's span timing (`"12.3ns"`, `"456µs"`, `"1.23ms"`, `"2.10s"`) into
/// nanoseconds. `us` and the Greek `μs` are accepted for microseconds.
pub fn parse_duration_ns(text: &str) -> Option<u64> {
    let text = text.trim();
    let split = text.find(|c: char| !(c.is_ascii_digit() || c == '.'))?;
    let (number, unit) = text.split_at(split);
    let value: f64 = number.parse().ok()?;
    let scale = match unit {
        "ns" => 1.0,
        "µs" | "μs" | "us" => 1e3,
        "ms" => 1e6,
        "s" => 1e9,
        _ => return None,
    };
    let ns = value * scale;
    (ns.is_finite() && ns >= 0.0 && ns < u64::MAX as f64).then(|| ns.round() as u64)
}

/// Parses an RFC 3339 timestamp (`2026-01-02T03:04:05.123456Z`) into microseconds since the Unix
/// epoch.
pub fn parse_timestamp_us(text: &str) -> Option<i64> {
    chrono::DateTime::parse_from_rfc3339(text)
        .ok()
        .map(|t| t.timestamp_micros())
}

/// Restart counts per role, from `runs/<id>/runtime.json`.
#[derive(Debug, Clone, PartialEq)]
pub enum Restarts {
    /// There is no `runtime.json` (in-process runs, or a run that did not finish).
    Absent,
    /// `runtime.json` exists but says nothing usable; the reason.
    Unreadable(String),
    /// Restarts per role; a role not listed had none.
    Known(BTreeMap<String, u64>),
}

impl Restarts {
    /// Reads `run_dir/runtime.json`, tolerating its absence and formats it does not know.
    pub fn read(run_dir: &Path) -> Restarts {
        let path = pepper_shared::rundir::runtime_file(run_dir);
        match std::fs::read_to_string(&path) {
            Ok(text) => Restarts::from_json_text(&text),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Restarts::Absent,
            Err(e) => Restarts::Unreadable(e.to_string()),
        }
    }

    /// Restarts from the text of `runtime.json`.
    ///
    /// Accepted shapes: the roles as keys (`{"learner": {"restarts": 1}, ...}`), optionally
    /// under `"roles"`, or a list of objects with a `"role"` (`[{"role": "actor-0",
    /// "restarts": 2}]`); a role written as `"actor-0"`, `"Actor(0)"`, `"actor 0"` or serde's
    /// `{"Actor": 0}`; `restarts` a number or a list (its length).
    pub fn from_json_text(text: &str) -> Restarts {
        let value: Value = match serde_json::from_str(text) {
            Ok(v) => v,
            Err(e) => return Restarts::Unreadable(format!("not JSON: {e}")),
        };
        let roles = value.get("roles").unwrap_or(&value);
        let mut out = BTreeMap::new();
        match roles {
            Value::Object(map) => {
                for (key, entry) in map {
                    if let Some(n) = restarts_of(entry) {
                        out.insert(normalize_role(key), n);
                    }
                }
            }
            Value::Array(items) => {
                for item in items {
                    if let (Some(role), Some(n)) =
                        (item.get("role").and_then(role_name), restarts_of(item))
                    {
                        out.insert(role, n);
                    }
                }
            }
            _ => {}
        }
        if out.is_empty() {
            Restarts::Unreadable("no per-role restart counts found".into())
        } else {
            Restarts::Known(out)
        }
    }

    /// Restarts of `role`: `None` when unknown.
    pub fn of(&self, role: &str) -> Option<u64> {
        match self {
            Restarts::Known(map) => Some(map.get(role).copied().unwrap_or(0)),
            _ => None,
        }
    }
}

fn restarts_of(entry: &Value) -> Option<u64> {
    match entry.get("restarts")? {
        Value::Number(n) => n.as_u64(),
        Value::Array(list) => Some(list.len() as u64),
        _ => None,
    }
}

fn role_name(v: &Value) -> Option<String> {
    match v {
        Value::String(s) => Some(normalize_role(s)),
        Value::Object(map) if map.len() == 1 => {
            let (k, v) = map.iter().next()?;
            let index = v.as_u64()?;
            (k.eq_ignore_ascii_case("actor")).then(|| format!("actor-{index}"))
        }
        _ => None,
    }
}

/// `Actor(3)`, `actor 3`, `actor_3`, `actor3` -> `actor-3`; `Learner` -> `learner`.
fn normalize_role(s: &str) -> String {
    let lower = s.trim().to_ascii_lowercase();
    if let Some(rest) = lower.strip_prefix("actor") {
        let digits: String = rest.chars().filter(|c| c.is_ascii_digit()).collect();
        let others_ok = rest
            .chars()
            .all(|c| c.is_ascii_digit() || matches!(c, '-' | '_' | ' ' | '(' | ')'));
        if let (Ok(index), true) = (digits.parse::<u64>(), others_ok) {
            return format!("actor-{index}");
        }
    }
    lower
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_in_every_unit() {
        assert_eq!(parse_duration_ns("12.3ns"), Some(12));
        assert_eq!(parse_duration_ns("456µs"), Some(456_000));
        assert_eq!(parse_duration_ns("2.86μs"), Some(2_860));
        assert_eq!(parse_duration_ns("7us"), Some(7_000));
        assert_eq!(parse_duration_ns("1.23ms"), Some(1_230_000));
        assert_eq!(parse_duration_ns("2.1s"), Some(2_100_000_000));
        assert_eq!(parse_duration_ns("1500s"), Some(1_500_000_000_000));
        for bad in ["", "ms", "1.2", "1.2h", "-1ms", "1..2ms", "abc"] {
            assert_eq!(parse_duration_ns(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn timestamps_to_unix_micros() {
        assert_eq!(
            parse_timestamp_us("1970-01-01T00:00:01.000002Z"),
            Some(1_000_002)
        );
        assert_eq!(
            parse_timestamp_us("2026-01-02T03:04:05.123456Z"),
            Some(1_767_323_045_123_456)
        );
        assert_eq!(parse_timestamp_us("1970-01-01T01:00:00+01:00"), Some(0));
        assert_eq!(parse_timestamp_us("yesterday"), None);
    }

    #[test]
    fn close_line_names_span_fields_and_parents() {
        let line = r#"{"timestamp":"1970-01-01T00:00:01.000000Z","level":"INFO","fields":{"message":"close","time.busy":"2.00ms","time.idle":"1.00ms"},"target":"t","span":{"agent":3,"episode":1,"name":"decision"},"spans":[{"agent":3,"episode":1,"name":"episode"}],"threadName":"actor-2"}"#;
        let Line::Span(s) = parse_line("coordinator", line).unwrap() else {
            panic!("not a span")
        };
        assert_eq!(s.role, "actor-2");
        assert_eq!(s.name, "decision");
        assert_eq!(s.parents, vec!["episode".to_string()]);
        assert_eq!(s.fields.get("agent"), Some(&Value::from(3)));
        assert!(!s.fields.contains_key("name"));
        assert_eq!((s.busy_ns, s.idle_ns), (2_000_000, 1_000_000));
        assert_eq!(s.end_us, 1_000_000);
        assert_eq!(s.start_us(), 997_000.0);
    }

    #[test]
    fn close_line_without_span_is_unnamed() {
        let line = r#"{"timestamp":"1970-01-01T00:00:01Z","level":"INFO","fields":{"message":"close","time.busy":"2.00ms","time.idle":"1.00ms"},"target":"t","spans":[],"threadName":"main"}"#;
        assert_eq!(parse_line("learner", line), Ok(Line::UnnamedClose));
    }

    #[test]
    fn events_keep_message_level_and_fields() {
        let line = r#"{"timestamp":"1970-01-01T00:00:01Z","level":"ERROR","fields":{"message":"message rejected","reason":"bad"},"target":"pepper_actor::role","span":{"name":"x"},"spans":[{"name":"x"}],"threadName":"main"}"#;
        let Line::Event(e) = parse_line("actor-1", line).unwrap() else {
            panic!("not an event")
        };
        assert_eq!(e.role, "actor-1");
        assert_eq!(e.thread, "main");
        assert_eq!(e.level, "ERROR");
        assert_eq!(e.message, "message rejected");
        assert_eq!(e.fields.get("reason"), Some(&Value::from("bad")));
        assert_eq!(e.target, "pepper_actor::role");
    }

    #[test]
    fn bad_lines_say_why() {
        let cases = [
            ("{", "not JSON"),
            ("[1,2]", "not a JSON object"),
            (r#"{"level":"INFO","fields":{}}"#, "timestamp"),
            (
                r#"{"timestamp":"noon","level":"INFO","fields":{}}"#,
                "bad timestamp",
            ),
            (
                r#"{"timestamp":"1970-01-01T00:00:01Z","level":"INFO"}"#,
                "fields",
            ),
            (
                r#"{"timestamp":"1970-01-01T00:00:01Z","level":"INFO","fields":{"message":"close","time.busy":"soon","time.idle":"1ms"},"span":{"name":"a"}}"#,
                "bad duration",
            ),
            (
                r#"{"timestamp":"1970-01-01T00:00:01Z","level":"INFO","fields":{"message":"close","time.busy":"1ms"},"span":{"name":"a"}}"#,
                "time.idle",
            ),
            (
                r#"{"timestamp":"1970-01-01T00:00:01Z","fields":{}}"#,
                "level",
            ),
        ];
        for (line, why) in cases {
            let err = parse_line("x", line).unwrap_err().to_string();
            assert!(err.contains(why), "{line}: {err}");
        }
    }

    #[test]
    fn roles_from_threads_and_files() {
        assert_eq!(line_role("coordinator", "learner"), "learner");
        assert_eq!(line_role("coordinator", "actor-12"), "actor-12");
        assert_eq!(line_role("coordinator", "main"), "coordinator");
        assert_eq!(line_role("actor-3", "main"), "actor-3");
        assert_eq!(line_role("actor-3", "actor-x"), "actor-3");
        let mut roles = vec!["actor-10", "zeta", "actor-2", "learner", "coordinator"];
        roles.sort_by_key(|r| role_order(r));
        assert_eq!(
            roles,
            ["coordinator", "learner", "actor-2", "actor-10", "zeta"]
        );
    }

    #[test]
    fn runtime_json_shapes() {
        let want: BTreeMap<String, u64> = [("actor-0".to_string(), 2), ("learner".to_string(), 1)]
            .into_iter()
            .collect();
        for text in [
            r#"{"learner":{"restarts":1},"actor-0":{"restarts":2}}"#,
            r#"{"run":"x","roles":{"Learner":{"restarts":1,"pids":[1,2]},"Actor(0)":{"restarts":[{},{}]}}}"#,
            r#"{"roles":[{"role":"learner","restarts":1},{"role":{"Actor":0},"restarts":2}]}"#,
            r#"[{"role":"Learner","restarts":1},{"role":"actor 0","restarts":2},{"role":"coordinator"}]"#,
        ] {
            assert_eq!(
                Restarts::from_json_text(text),
                Restarts::Known(want.clone()),
                "{text}"
            );
        }
        let r = Restarts::Known(want);
        assert_eq!(r.of("actor-0"), Some(2));
        assert_eq!(r.of("actor-1"), Some(0));
        assert!(matches!(
            Restarts::from_json_text("{"),
            Restarts::Unreadable(_)
        ));
        assert!(matches!(
            Restarts::from_json_text(r#"{"a":1}"#),
            Restarts::Unreadable(_)
        ));
        assert_eq!(Restarts::Absent.of("learner"), None);
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(Restarts::read(dir.path()), Restarts::Absent);
    }

    #[test]
    fn malformed_lines_are_counted_and_skipped() {
        let good = r#"{"timestamp":"1970-01-01T00:00:01Z","level":"INFO","fields":{"message":"hi"},"target":"t","threadName":"main"}"#;
        let mut bytes = Vec::new();
        bytes.extend_from_slice(good.as_bytes());
        bytes.extend_from_slice(b"\n\nnot json\n\xff\xfe\n");
        bytes.extend_from_slice(good.as_bytes());
        bytes.extend_from_slice(b"\n{\"timestamp\":\"1970-01-01T00:00:01Z\",\"lev");
        let mut trace = Trace::default();
        let report = trace
            .add_reader(Path::new("a.jsonl"), "learner", &bytes[..])
            .unwrap()
            .clone();
        assert_eq!(report.lines, 5);
        assert_eq!(report.malformed, 3);
        assert_eq!(report.first_malformed.as_ref().map(|m| m.0), Some(3));
        assert_eq!(trace.events.len(), 2);
        assert!(trace.events.iter().all(|e| e.role == "learner"));
    }

    #[test]
    fn missing_or_empty_traces_folder_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let err = Trace::read_dir(&dir.path().join("traces")).unwrap_err();
        assert!(matches!(err, TraceError::NoTraces { .. }), "{err}");
        std::fs::create_dir(dir.path().join("traces")).unwrap();
        std::fs::write(dir.path().join("traces/notes.txt"), "x").unwrap();
        let err = Trace::read_dir(&dir.path().join("traces")).unwrap_err();
        assert!(matches!(err, TraceError::NoTraceFiles { .. }), "{err}");
    }
}
