//! The coordinator: the `pepper` command line, process supervision, sweeps, traces and reports.
//!
//! # Layout
//! - [`cli`]: the clap command tree and dispatch (`pepper <command>`).
//! - [`env_cmd`]: `pepper env` (render and replay environments).
//! - [`report`]: `pepper report <run>` (figures, summary tables and `index.html` of a run).

pub mod cli;
pub mod env_cmd;
pub mod report;
