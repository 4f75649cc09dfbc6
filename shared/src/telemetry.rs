//! Structured traces: one JSON-lines file per process, plus human-readable warnings on stderr.
//!
//! Every process calls [`init`] once. The trace file records spans (with their durations on close)
//! and events as JSON objects, one per line, which `pepper trace` reads back. The console shows
//! warnings and errors only (or what `RUST_LOG` asks for), so progress bars stay readable.

use std::fs::{File, OpenOptions};
use std::path::Path;
use std::sync::Mutex;

use tracing_subscriber::fmt::format::FmtSpan;
use tracing_subscriber::prelude::*;
use tracing_subscriber::{EnvFilter, fmt};

/// Why tracing could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// The trace file could not be created.
    #[error("cannot create trace file {path}: {source}")]
    File {
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// Ends a last line left unterminated by a killed process (appending `\n`), so the first line
/// this process writes is not glued to it and lost to readers of the JSON lines.
fn end_partial_line(path: &Path, append: &File) -> std::io::Result<()> {
    use std::io::{Read, Seek, SeekFrom, Write};
    let mut read = File::open(path)?;
    if read.metadata()?.len() == 0 {
        return Ok(());
    }
    read.seek(SeekFrom::End(-1))?;
    let mut last = [0u8; 1];
    read.read_exact(&mut last)?;
    if last[0] != b'\n' {
        let mut w = append;
        w.write_all(b"\n")?;
    }
    Ok(())
}

/// Installs the global subscriber: JSON lines to `trace_file` (if given) and warnings to stderr.
///
/// Calling it twice in one process keeps the first subscriber (in-process runs start several roles
/// as threads; they share the coordinator's subscriber).
pub fn init(trace_file: Option<&Path>) -> Result<(), TelemetryError> {
    let console = fmt::layer()
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("warn")));
    let file_layer = match trace_file {
        Some(path) => {
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(|source| TelemetryError::File {
                    path: path.display().to_string(),
                    source,
                })?;
            }
            let file: File = OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)
                .map_err(|source| TelemetryError::File {
                    path: path.display().to_string(),
                    source,
                })?;
            end_partial_line(path, &file).map_err(|source| TelemetryError::File {
                path: path.display().to_string(),
                source,
            })?;
            Some(
                fmt::layer()
                    .json()
                    .with_writer(Mutex::new(file))
                    .with_span_events(FmtSpan::CLOSE)
                    // `span` names the span a close line reports (`spans` lists only its parents).
                    .with_current_span(true)
                    .with_span_list(true)
                    .with_thread_names(true)
                    .with_filter(EnvFilter::new("info,iceoryx2=warn")),
            )
        }
        None => None,
    };
    // A second call finds a subscriber already set; that is fine.
    let _ = tracing_subscriber::registry()
        .with(console)
        .with(file_layer)
        .try_init();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_half_written_last_line_is_terminated_and_whole_lines_are_left_alone() {
        let tmp = tempfile::tempdir().expect("tempdir");
        for (before, after) in [
            ("", ""),
            ("{\"a\":1}\n", "{\"a\":1}\n"),
            ("{\"a\":1}\n{\"b\":", "{\"a\":1}\n{\"b\":\n"),
        ] {
            let path = tmp.path().join("t.jsonl");
            std::fs::write(&path, before).expect("write");
            let f = OpenOptions::new().append(true).open(&path).expect("open");
            end_partial_line(&path, &f).expect("end");
            assert_eq!(std::fs::read_to_string(&path).expect("read"), after);
        }
    }
}
