//! The coordinator: the `pepper` command line, process supervision, sweeps, traces and reports.
//!
//! # Layout
//! - [`cli`]: the clap command tree and dispatch (`pepper <command>`).
//! - [`env_cmd`]: `pepper env` (render and replay environments).

pub mod cli;
pub mod env_cmd;
