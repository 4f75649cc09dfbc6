//! The coordinator: the `pepper` command line, process supervision, sweeps, traces and reports.
//!
//! # Layout
//! - [`cli`]: the clap command tree and dispatch (`pepper <command>`).
//! - [`env_cmd`]: `pepper env` (render and replay environments).
//! - [`run`]: run directories, assignments, the in-process runtime, the run summary.
//! - [`supervise`]: the process runtime (learner and actors as supervised child processes).
//! - [`model`]: the planning models of a run (trained snapshot or tabular stand-in).
//! - [`rogue`]: a hostile process for the end-to-end tests (forged and corrupt messages).

pub mod cli;
pub mod env_cmd;
pub mod model;
pub mod rogue;
pub mod run;
pub mod supervise;
