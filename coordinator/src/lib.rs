//! The coordinator: the `pepper` command line, process supervision, sweeps, traces and reports.
//!
//! # Layout
//! - [`cli`]: the clap command tree and dispatch (`pepper <command>`).
//! - [`env_cmd`]: `pepper env` (render and replay environments).
//! - [`train_cmd`]: `pepper train` (train or reuse a world-model snapshot, quality report).
//! - [`model`]: the planning models of a run (trained snapshot or tabular stand-in).
//! - [`run`]: run directories, assignments, the in-process runtime, the run summary.
//! - [`run_cmd`]: `pepper run` (train or reuse the model, run every agent, summarise).
//! - [`supervise`]: the process runtime (learner and actors as supervised child processes).
//! - [`report`]: `pepper report` (figures, CSV tables, index.html of a run).
//! - [`trace`]: `pepper trace` (per-process table from the traces, Chrome trace-event export).
//! - [`rogue`]: a hostile process for the end-to-end tests (forged and corrupt messages).

pub mod cli;
pub mod env_cmd;
pub mod model;
pub mod report;
pub mod rogue;
pub mod run;
pub mod run_cmd;
pub mod supervise;
pub mod trace;
pub mod train_cmd;
