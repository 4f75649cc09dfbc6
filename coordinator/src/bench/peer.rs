//! The optional PyTorch eager peer of W1 and W5 (`scripts/torch_peer.py`).
//!
//! `pepper bench` looks for Python with torch once per run: `PEPPER_TORCH_PYTHON` (default
//! `python3`) must run `import torch`. If it does, W1 and W5 run the peer in every repetition,
//! right after the Rust side and on the same cores (the child inherits the process's
//! affinity), and report Rust over peer; if not, the bench prints one line saying why the peer
//! was skipped. The script is compiled into the binary and written into the bench's work
//! directory, so the bench does not depend on where it is started. Nothing else needs Python.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde::{Deserialize, Serialize};

/// The peer script's source (`scripts/torch_peer.py`).
pub const SCRIPT: &str = include_str!("../../../scripts/torch_peer.py");

/// The environment variable naming the Python interpreter.
pub const PYTHON_VAR: &str = "PEPPER_TORCH_PYTHON";

/// Why the peer could not run.
#[derive(Debug, thiserror::Error)]
pub enum PeerError {
    /// The interpreter could not be started.
    #[error("cannot run {python}: {source}")]
    Spawn {
        /// The interpreter.
        python: String,
        /// The system's error.
        source: std::io::Error,
    },
    /// The interpreter ran but `import torch` failed.
    #[error("{python} cannot import torch: {stderr}")]
    NoTorch {
        /// The interpreter.
        python: String,
        /// The last line of its error output.
        stderr: String,
    },
    /// The script exited with an error.
    #[error("the peer script failed ({status}): {stderr}")]
    Failed {
        /// Its exit status.
        status: String,
        /// The last line of its error output.
        stderr: String,
    },
    /// The script's output is not the expected JSON object.
    #[error("the peer's output is not its JSON report: {0}")]
    Parse(#[from] serde_json::Error),
    /// The script could not be written to the work directory.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The system's error.
        source: std::io::Error,
    },
}

/// One W1 objective at one thread count, as the peer timed it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PeerDecision {
    /// Mean wall time of a decision, milliseconds.
    pub ms_per_decision: f64,
    /// Every timed decision, milliseconds.
    pub samples_ms: Vec<f64>,
}

/// One W5 setting (dims, thread count), as the peer timed it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PeerUpdate {
    /// ELBO updates per second (`1000 / ms_per_update`).
    pub updates_per_s: f64,
    /// Mean wall time of an update, milliseconds.
    pub ms_per_update: f64,
    /// Every timed update, milliseconds.
    pub samples_ms: Vec<f64>,
    /// `[B, T]` of the minibatch.
    pub batch: [usize; 2],
}

/// The peer's JSON report. Thread counts are keys as strings (`"1"`, `"2"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PeerReport {
    /// `torch.__version__`.
    pub torch: String,
    /// Thread counts run (`torch.set_num_threads`).
    pub threads: Vec<usize>,
    /// W1: thread count -> objective -> timing.
    #[serde(default)]
    pub w1: Option<BTreeMap<String, BTreeMap<String, PeerDecision>>>,
    /// W5: dims (`paper`, `quickstart`) -> thread count -> timing.
    #[serde(default)]
    pub w5: Option<BTreeMap<String, BTreeMap<String, PeerUpdate>>>,
}

impl PeerReport {
    /// The W1 timing of `objective` (`efe`, `reward`, `state`) on `threads` threads.
    pub fn decision(&self, threads: usize, objective: &str) -> Option<&PeerDecision> {
        self.w1.as_ref()?.get(&threads.to_string())?.get(objective)
    }

    /// The W5 timing at `dims` on `threads` threads.
    pub fn update(&self, dims: &str, threads: usize) -> Option<&PeerUpdate> {
        self.w5.as_ref()?.get(dims)?.get(&threads.to_string())
    }
}

/// The peer's report from its standard output: the last non-empty line is the JSON object.
pub fn parse(stdout: &str) -> Result<PeerReport, PeerError> {
    let line = stdout
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("");
    Ok(serde_json::from_str(line)?)
}

/// The interpreter to use: `PEPPER_TORCH_PYTHON` if set and not empty, else `python3`.
pub fn python_from(var: Option<String>) -> String {
    var.filter(|v| !v.trim().is_empty())
        .unwrap_or_else(|| "python3".into())
}

/// The last non-empty line of `text` (an error's summary), at most 300 characters.
fn last_line(text: &[u8]) -> String {
    let text = String::from_utf8_lossy(text);
    let line = text
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("(no output)")
        .trim();
    line.chars().take(300).collect()
}

/// A Python interpreter that imports torch.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Peer {
    /// The interpreter.
    pub python: String,
    /// Its torch version.
    pub torch: String,
}

impl Peer {
    /// Checks that `python` runs and imports torch.
    pub fn probe(python: &str) -> Result<Self, PeerError> {
        let out = Command::new(python)
            .args(["-c", "import torch; print(torch.__version__)"])
            .output()
            .map_err(|source| PeerError::Spawn {
                python: python.into(),
                source,
            })?;
        if !out.status.success() {
            return Err(PeerError::NoTorch {
                python: python.into(),
                stderr: last_line(&out.stderr),
            });
        }
        Ok(Self {
            python: python.into(),
            torch: last_line(&out.stdout),
        })
    }

    /// The interpreter of the environment (see [`python_from`]), if it imports torch.
    pub fn from_env() -> Result<Self, PeerError> {
        Self::probe(&python_from(std::env::var(PYTHON_VAR).ok()))
    }

    /// Runs the script with `args` (written into `work` first) and returns its report.
    pub fn run(&self, work: &Path, args: &[String]) -> Result<PeerReport, PeerError> {
        let path = work.join("torch_peer.py");
        if !path.exists() {
            std::fs::write(&path, SCRIPT).map_err(|source| PeerError::Write {
                path: path.clone(),
                source,
            })?;
        }
        let out = Command::new(&self.python)
            .arg(&path)
            .args(args)
            .output()
            .map_err(|source| PeerError::Spawn {
                python: self.python.clone(),
                source,
            })?;
        if !out.status.success() {
            return Err(PeerError::Failed {
                status: out.status.to_string(),
                stderr: last_line(&out.stderr),
            });
        }
        parse(&String::from_utf8_lossy(&out.stdout))
    }
}

/// The thread counts a workload runs at on `cores` cores: 1, and 2 where there are two.
pub fn thread_counts(cores: usize) -> Vec<usize> {
    if cores >= 2 { vec![1, 2] } else { vec![1] }
}

/// `1,2` for the script's `--threads`.
pub fn threads_arg(threads: &[usize]) -> String {
    threads
        .iter()
        .map(|t| t.to_string())
        .collect::<Vec<_>>()
        .join(",")
}

#[cfg(test)]
mod tests {
    use super::*;

    const REPORT: &str = r#"{"torch": "2.15.0+cpu", "threads": [1, 2], "candidates": 256,
"horizon": 15, "w1": {"1": {"efe": {"ms_per_decision": 2435.5, "samples_ms": [2400.0, 2471.0]},
"state": {"ms_per_decision": 1800.0, "samples_ms": [1800.0]}}, "2": {"efe":
{"ms_per_decision": 1400.0, "samples_ms": [1400.0]}}}, "w5": {"paper": {"1": {"updates_per_s":
0.9, "ms_per_update": 1111.1, "samples_ms": [1111.1], "batch": [16, 50]}}}}"#;

    #[test]
    fn the_peers_report_parses_from_its_last_line() {
        let one_line = REPORT.replace('\n', " ");
        let stdout = format!("a warning first\n\n{one_line}\n\n");
        let r = parse(&stdout).unwrap();
        assert_eq!(r.torch, "2.15.0+cpu");
        assert_eq!(r.threads, vec![1, 2]);
        assert_eq!(r.decision(1, "efe").unwrap().ms_per_decision, 2435.5);
        assert_eq!(r.decision(1, "efe").unwrap().samples_ms.len(), 2);
        assert_eq!(r.decision(2, "efe").unwrap().ms_per_decision, 1400.0);
        assert!(r.decision(2, "state").is_none());
        assert!(r.decision(1, "reward").is_none());
        let u = r.update("paper", 1).unwrap();
        assert_eq!((u.updates_per_s, u.batch), (0.9, [16, 50]));
        assert!(r.update("quickstart", 1).is_none());
        // A report of W1 alone has no W5 part.
        let w1_only = r#"{"torch": "2.15.0", "threads": [1], "w1": {}}"#;
        assert!(parse(w1_only).unwrap().update("paper", 1).is_none());
    }

    #[test]
    fn output_that_is_not_the_report_is_an_error() {
        assert!(matches!(parse(""), Err(PeerError::Parse(_))));
        assert!(matches!(parse("Traceback ..."), Err(PeerError::Parse(_))));
        assert!(matches!(
            parse(r#"{"threads": [1]}"#),
            Err(PeerError::Parse(_))
        ));
    }

    #[test]
    fn a_missing_interpreter_is_a_reason_to_skip() {
        let e = Peer::probe("/nonexistent/pepper-no-python").unwrap_err();
        assert!(matches!(e, PeerError::Spawn { .. }), "{e}");
        assert!(e.to_string().contains("/nonexistent/pepper-no-python"));
        // An interpreter that fails (`false` ignores its arguments and exits 1) has no torch.
        if Path::new("/bin/false").exists() {
            let e = Peer::probe("/bin/false").unwrap_err();
            assert!(matches!(e, PeerError::NoTorch { .. }), "{e}");
            assert!(e.to_string().contains("cannot import torch"));
        }
    }

    #[test]
    fn the_interpreter_defaults_to_python3() {
        assert_eq!(python_from(None), "python3");
        assert_eq!(python_from(Some("  ".into())), "python3");
        assert_eq!(
            python_from(Some("/opt/venv/bin/python".into())),
            "/opt/venv/bin/python"
        );
    }

    #[test]
    fn thread_counts_follow_the_cores() {
        assert_eq!(thread_counts(1), vec![1]);
        assert_eq!(thread_counts(2), vec![1, 2]);
        assert_eq!(thread_counts(16), vec![1, 2]);
        assert_eq!(threads_arg(&[1, 2]), "1,2");
    }

    #[test]
    fn the_script_is_embedded() {
        assert!(SCRIPT.contains("def bench_w1") && SCRIPT.contains("def bench_w5"));
    }
}
