//! The coordinator: the `pepper` command line, process supervision, sweeps, traces and reports.
//!
//! # Layout
//! - [`cli`]: the clap command tree; it only parses and dispatches.
//! - [`cmd`]: one file per command (`bench`, `config`, `env`, `merge`, `report`, `run`,
//!   `sweep`, `trace`, `train`): its arguments and its `run`.
//! - [`bench`](mod@bench): the benchmark workloads W1 to W5 (planner, environments, IPC, end to
//!   end, training).
//! - [`train_dist`]: `pepper train --actors N` (actor processes collect, a learner process
//!   trains and publishes snapshot versions, over iceoryx2).
//! - [`run`]: a new run directory (its layout is [`pepper_shared::rundir`]), reading records, the
//!   coordinator's lock, assignments, the in-process runtime, the run summary.
//! - [`supervise`]: the process runtime (learner and actors as supervised child processes).
//! - [`shard`]: `pepper sweep --shard i/n` (one fixed part of a sweep's agents, resumable).
//! - [`slurm`]: `pepper sweep --slurm` (batch scripts for a model job, a shard array and a merge
//!   job; submitted with sbatch).
//! - [`report`]: figures, CSV tables, index.html of a run.
//! - [`trace`]: the per-process table from the traces, Chrome trace-event export.

pub mod bench;
pub mod cli;
pub mod cmd;
pub mod report;
pub mod run;
pub mod shard;
pub mod slurm;
pub mod supervise;
pub mod trace;
pub mod train_dist;
