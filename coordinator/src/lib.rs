//! The coordinator: the `pepper` command line, process supervision, sweeps, traces and reports.
//!
//! # Layout
//! - [`cli`]: the clap command tree; it only parses and dispatches.
//! - [`cmd`]: one file per command (`bench`, `config`, `env`, `merge`, `report`, `run`,
//!   `sweep`, `trace`, `train`): its arguments and its `run`.
//! - [`bench`](mod@bench): the benchmark workloads W1 to W5 (planner, environments, IPC, end to
//!   end, training).
//! - [`run`]: a new run directory (its layout is [`pepper_shared::rundir`]), reading records, the
//!   coordinator's lock, assignments, the in-process runtime, the run summary.
//! - [`supervise`]: the process runtime (learner and actors as supervised child processes), one
//!   [`supervise::Supervisor`] for planning runs and distributed training alike; what differs is
//!   the run's [`supervise::RunKind`] (role command lines, output, restarts).
//! - [`training`]: the world model a run uses: training it (in this process, or
//!   [`training::dist`] over supervised collector processes and a training learner, whose loops
//!   are `pepper_actor::collect` and `pepper_learner::gather` plus the training), reusing it,
//!   checking
//!   it against a config and its quality report.
//! - [`report`]: figures, CSV tables, index.html of a run.
//! - [`trace`]: the per-process table from the traces, Chrome trace-event export.

pub mod bench;
pub mod cli;
pub mod cmd;
pub mod report;
pub mod run;
pub mod supervise;
pub mod trace;
pub mod training;
