//! The run directory `runs/<run-id>/`: the one place that names its files and folders and
//! writes the shared ones. Every crate goes through here for a path inside a run directory.
//!
//! | path | written by | read by |
//! |---|---|---|
//! | `config.toml` ([`CONFIG_FILE`]) | coordinator ([`create`], [`write_config`]) | every role, `pepper report`, `pepper merge` |
//! | `run.json` ([`MANIFEST_FILE`], [`crate::runtime::RunManifest`]) | coordinator | every role |
//! | `runtime.json` ([`RUNTIME_FILE`]) | coordinator (restarts, rejections, pids) | `pepper trace`, tests |
//! | `coordinator.lock` ([`LOCK_FILE`]) | the coordinator working in the directory | other coordinators |
//! | `model.snapshot` ([`TABULAR_SNAPSHOT`]) | coordinator (marker of the tabular model) | learner |
//! | `traces/<name>.jsonl` ([`trace_file`], [`role_trace`]) | each process (tracing) | `pepper trace` |
//! | `traces/<role>.stderr` ([`role_stderr`]) | each role's stdout and stderr | people |
//! | `agents/agent-<id:05>.jsonl` ([`records_file`]) | learner: one science record per episode | `pepper report`, `pepper merge` |
//! | `timings/agent-<id:05>.jsonl` ([`timings_file`]) | learner: how each episode was executed | `pepper report` |
//! | `checkpoints/agent-<id:05>.json` ([`checkpoint_file`]) | learner: per-agent state | learner after a restart or resume |
//! | `report/` ([`REPORT_DIR`]) | `pepper report` | people |
//!
//! Files that a reader must never see half-written go through [`write_atomic`].

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::config::{ExperimentConfig, LoadError};
use crate::protocol::Role;

/// The resolved config of the run.
pub const CONFIG_FILE: &str = "config.toml";
/// The run manifest.
pub const MANIFEST_FILE: &str = "run.json";
/// The coordinator's runtime report.
pub const RUNTIME_FILE: &str = "runtime.json";
/// The coordinator's lock.
pub const LOCK_FILE: &str = "coordinator.lock";
/// The marker file that stands for the snapshot of a tabular run.
pub const TABULAR_SNAPSHOT: &str = "model.snapshot";
/// Per-process traces.
pub const TRACES_DIR: &str = "traces";
/// Per-agent episode records (the science: the same bytes however the run was executed).
pub const AGENTS_DIR: &str = "agents";
/// Per-agent timing side files (how each episode was executed).
pub const TIMINGS_DIR: &str = "timings";
/// Per-agent learner checkpoints.
pub const CHECKPOINTS_DIR: &str = "checkpoints";
/// The report of `pepper report`.
pub const REPORT_DIR: &str = "report";

/// The folders every run directory has from its start.
pub const FOLDERS: [&str; 4] = [TRACES_DIR, AGENTS_DIR, TIMINGS_DIR, CHECKPOINTS_DIR];

/// Why a run directory could not be created, written or read.
#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    /// A new run directory's path is taken.
    #[error("run directory {} already exists", path.display())]
    Exists {
        /// The directory.
        path: PathBuf,
    },
    /// Reading or writing a file or folder failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// `config.toml` does not load.
    #[error("{}: {source}", path.display())]
    Config {
        /// The config file.
        path: PathBuf,
        /// Why it does not load.
        source: LoadError,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RunDirError + '_ {
    move |source| RunDirError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// `dir/config.toml`.
pub fn config_file(dir: &Path) -> PathBuf {
    dir.join(CONFIG_FILE)
}

/// `dir/run.json`.
pub fn manifest_file(dir: &Path) -> PathBuf {
    dir.join(MANIFEST_FILE)
}

/// `dir/runtime.json`.
pub fn runtime_file(dir: &Path) -> PathBuf {
    dir.join(RUNTIME_FILE)
}

/// `dir/traces/`.
pub fn traces_dir(dir: &Path) -> PathBuf {
    dir.join(TRACES_DIR)
}

/// `dir/traces/<name>.jsonl` (`coordinator`, `submit`, `merge`, or a role's name).
pub fn trace_file(dir: &Path, name: &str) -> PathBuf {
    traces_dir(dir).join(format!("{name}.jsonl"))
}

/// The trace file of `role`: `dir/traces/<role>.jsonl`.
pub fn role_trace(dir: &Path, role: Role) -> PathBuf {
    trace_file(dir, &role.to_string())
}

/// Where `role`'s stdout and stderr go: `dir/traces/<role>.stderr`.
pub fn role_stderr(dir: &Path, role: Role) -> PathBuf {
    traces_dir(dir).join(format!("{role}.stderr"))
}

/// The records file of one agent: `dir/agents/agent-<id:05>.jsonl`.
pub fn records_file(dir: &Path, agent: u32) -> PathBuf {
    dir.join(AGENTS_DIR).join(agent_file(agent, "jsonl"))
}

/// The timings file of one agent: `dir/timings/agent-<id:05>.jsonl`.
pub fn timings_file(dir: &Path, agent: u32) -> PathBuf {
    dir.join(TIMINGS_DIR).join(agent_file(agent, "jsonl"))
}

/// The learner's checkpoint of one agent: `dir/checkpoints/agent-<id:05>.json`.
pub fn checkpoint_file(dir: &Path, agent: u32) -> PathBuf {
    dir.join(CHECKPOINTS_DIR).join(agent_file(agent, "json"))
}

/// `agent-<id:05>.<ext>`.
fn agent_file(agent: u32, ext: &str) -> String {
    format!("agent-{agent:05}.{ext}")
}

/// Creates the folders of a run directory in `dir` (those missing).
pub fn create_folders(dir: &Path) -> Result<(), RunDirError> {
    for sub in FOLDERS {
        let p = dir.join(sub);
        fs::create_dir_all(&p).map_err(io(&p))?;
    }
    Ok(())
}

/// A new run directory `dir` for `cfg`: refuses an existing path, creates the folders and
/// writes `config.toml`.
pub fn create(dir: &Path, cfg: &ExperimentConfig) -> Result<(), RunDirError> {
    if dir.exists() {
        return Err(RunDirError::Exists {
            path: dir.to_path_buf(),
        });
    }
    create_folders(dir)?;
    write_config(dir, cfg)
}

/// Writes `cfg` as `dir/config.toml` (atomically).
pub fn write_config(dir: &Path, cfg: &ExperimentConfig) -> Result<(), RunDirError> {
    let path = config_file(dir);
    write_atomic(&path, cfg.to_toml_string().as_bytes()).map_err(io(&path))
}

/// Reads and validates `dir/config.toml`.
pub fn read_config(dir: &Path) -> Result<ExperimentConfig, RunDirError> {
    let path = config_file(dir);
    ExperimentConfig::load(&path, &[]).map_err(|source| RunDirError::Config { path, source })
}

/// Writes a file atomically: a temporary sibling, fsync, rename, then a best-effort fsync of the
/// directory, so a reader (or a run after a crash) sees the old bytes or the new ones, never
/// half. Creates the parent folder if missing.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_via_sibling(path, bytes, true).map(|_| ())
}

/// Writes a file atomically as [`write_atomic`] does, but only if `path` does not exist yet:
/// the temporary sibling is hard-linked to `path`, which fails when another process has written
/// it meanwhile, and then nothing is replaced. Returns whether the file was written.
pub fn write_new_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<bool> {
    write_via_sibling(path, bytes, false)
}

/// The temporary sibling, fsync, then `rename` (`replace`) or `hard_link` (fails on an existing
/// file: `Ok(false)`), and a best-effort fsync of the directory.
fn write_via_sibling(path: &Path, bytes: &[u8], replace: bool) -> std::io::Result<bool> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    fs::create_dir_all(&dir)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut f = fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        let written = if replace {
            fs::rename(&tmp, path)?;
            true
        } else {
            match fs::hard_link(&tmp, path) {
                Ok(()) => true,
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => false,
                Err(e) => return Err(e),
            }
        };
        // Make the new name durable; not every platform can open a directory, so best effort.
        if let Ok(d) = fs::File::open(&dir) {
            let _ = d.sync_all();
        }
        Ok(written)
    })();
    // After a rename there is no sibling left; after a link (or a failure) it goes now.
    if !replace || result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_new_run_directory_has_its_folders_and_config_and_is_never_created_twice() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("r1");
        let cfg = ExperimentConfig::from_toml_str("name = \"r\"\n", "test", &[]).unwrap();
        create(&dir, &cfg).unwrap();
        for sub in FOLDERS {
            assert!(dir.join(sub).is_dir(), "{sub}");
        }
        assert_eq!(read_config(&dir).unwrap(), cfg);
        assert!(matches!(
            create(&dir, &cfg),
            Err(RunDirError::Exists { .. })
        ));
        // Nothing but the final files is left behind by the atomic writes.
        let names: Vec<String> = fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(names.is_empty(), "{names:?}");
    }

    #[test]
    fn a_new_file_write_never_replaces_a_file_written_meanwhile() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("q.json");
        assert!(write_new_atomic(&path, b"first").unwrap());
        assert!(!write_new_atomic(&path, b"second").unwrap());
        assert_eq!(fs::read(&path).unwrap(), b"first");
        write_atomic(&path, b"third").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"third");
        let left: Vec<String> = fs::read_dir(tmp.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }

    #[test]
    fn paths_follow_the_documented_layout() {
        let d = Path::new("runs/x");
        assert_eq!(records_file(d, 7), d.join("agents/agent-00007.jsonl"));
        assert_eq!(timings_file(d, 7), d.join("timings/agent-00007.jsonl"));
        assert_eq!(
            checkpoint_file(d, 7),
            d.join("checkpoints/agent-00007.json")
        );
        assert_eq!(
            role_trace(d, Role::Actor(2)),
            d.join("traces/actor-2.jsonl")
        );
        assert_eq!(
            role_stderr(d, Role::Learner),
            d.join("traces/learner.stderr")
        );
        assert_eq!(trace_file(d, "merge"), d.join("traces/merge.jsonl"));
    }

    #[test]
    fn an_unreadable_config_is_an_error_naming_the_file() {
        let tmp = tempfile::tempdir().unwrap();
        fs::write(config_file(tmp.path()), "name = 3\n").unwrap();
        let e = read_config(tmp.path()).unwrap_err().to_string();
        assert!(e.contains("config.toml"), "{e}");
    }
}
