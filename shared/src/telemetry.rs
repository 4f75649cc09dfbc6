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
