//! The coordinator: the `pepper` command line, process supervision, sweeps, traces and reports.
//!
//! # Layout
//! - [`cli`]: the clap command tree and dispatch (`pepper <command>`).
//! - [`env_cmd`]: `pepper env` (render and replay environments).
//! - [`train_cmd`]: `pepper train` (train or reuse a world-model snapshot, quality report).
//! - [`model`]: input sizes, devices, and the planning model decoded from a snapshot.
//! - [`run`]: run directories, assignments, the in-process runtime, the run summary.
//! - [`report`]: `pepper report` (figures, CSV tables, index.html of a run).
//! - [`trace`]: `pepper trace` (per-process table from the traces, Chrome trace-event export).
pub mod cli;
pub mod env_cmd;
pub mod model;
pub mod report;
pub mod trace;
pub mod run;
pub mod train_cmd;
