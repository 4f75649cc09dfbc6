//! The coordinator: the `pepper` command line, process supervision, sweeps, traces and reports.
//!
//! # Layout
//! - [`bench_cmd`]: `pepper bench` (benchmark workloads W1 to W5).
//! - [`cli`]: the clap command tree and dispatch (`pepper <command>`).
//! - [`env_cmd`]: `pepper env` (render and replay environments).
//! - [`train_cmd`]: `pepper train` (train or reuse a world-model snapshot, quality report).
//! - [`train_dist`]: `pepper train --actors N` (actor processes collect, a learner process
//!   trains and publishes snapshot versions, over iceoryx2).
//! - [`model`]: the planning models of a run (trained snapshot or tabular stand-in).
//! - [`run`]: run directories, assignments, the in-process runtime, the run summary.
//! - [`run_cmd`]: `pepper run` (train or reuse the model, run every agent, summarise).
//! - [`supervise`]: the process runtime (learner and actors as supervised child processes).
//! - [`shard`]: `pepper sweep --shard i/n` (one fixed part of a sweep's agents, resumable).
//! - [`merge`]: `pepper merge` (join a sweep's shards into one run with its records and report).
//! - [`slurm`]: `pepper sweep --slurm` (batch scripts for a model job, a shard array and a merge
//!   job; submitted with sbatch).
//! - [`report`]: `pepper report` (figures, CSV tables, index.html of a run).
//! - [`trace`]: `pepper trace` (per-process table from the traces, Chrome trace-event export).
//! - [`rogue`]: a hostile process for the end-to-end tests (forged and corrupt messages).

pub mod bench_cmd;
pub mod cli;
pub mod env_cmd;
pub mod merge;
pub mod model;
pub mod report;
pub mod rogue;
pub mod run;
pub mod run_cmd;
pub mod shard;
pub mod slurm;
pub mod supervise;
pub mod trace;
pub mod train_cmd;
pub mod train_dist;
