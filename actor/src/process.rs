//! The actor as a process of its own: `pepper __actor --run-dir DIR --index I [--restarts N]`
//! (spawned by the coordinator) or the standalone `pepper-actor` with the same arguments.
//!
//! The process reads `DIR/config.toml` and `DIR/run.json`, writes its trace to
//! `DIR/traces/actor-<I>.jsonl`, opens the run's iceoryx2 transport and runs [`run_actor`] until a
//! Stop arrives (exit code 0). SIGINT, SIGTERM, SIGHUP or the death of its parent stop it cleanly
//! with exit code 1 ("interrupted"); any other failure exits 1 with one error line.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::bail;
use clap::Parser;
use pepper_shared::protocol::{ModelSnapshot, Role};
use pepper_shared::runtime::RoleStart;

use crate::model::planning_model;
use crate::role::{ActorOptions, ActorOutcome, run_actor};
use pepper_shared::efe::planner::{available_cores, threads_per_actor};

/// Arguments of an actor process.
#[derive(Debug, Clone, clap::Args)]
pub struct ActorArgs {
    /// The run directory (holds config.toml and run.json).
    #[arg(long, value_name = "DIR")]
    pub run_dir: PathBuf,
    /// This actor's index, `0..actors`.
    #[arg(long, value_name = "I")]
    pub index: u32,
    /// How many times this actor was restarted before.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub restarts: u32,
}

/// Command line of the standalone `pepper-actor` binary.
#[derive(Debug, Parser)]
#[command(name = "pepper-actor", version, about = "A Pepper actor process")]
pub struct ActorCli {
    /// The actor's arguments.
    #[command(flatten)]
    pub args: ActorArgs,
}

/// How long an actor waits for the acknowledgement of a history before sending it again:
/// `max(4 heartbeats, 1 s)`. Lost histories (a restarted learner) cost at most this long.
pub fn resend_interval(heartbeat: Duration) -> Duration {
    (heartbeat * 4).max(Duration::from_secs(1))
}

/// Runs one actor process to completion. Errors carry the reason; an interruption is the error
/// `interrupted`.
pub fn run_process(args: &ActorArgs) -> anyhow::Result<ActorOutcome> {
    let start = RoleStart::begin(&args.run_dir, Role::Actor(args.index))?;
    let transport = start.planning_transport()?;
    let mut endpoint = start.endpoint(&transport)?;
    tracing::info!(
        actor = args.index,
        restarts = args.restarts,
        pid = std::process::id(),
        model = start.manifest.model.name(),
        "actor process started"
    );
    let kind = start.manifest.model;
    let factory = |snap: &ModelSnapshot| planning_model(kind, snap, &start.cfg);
    let outcome = run_actor(
        &start.cfg,
        &mut endpoint,
        &factory,
        &ActorOptions {
            actor: args.index,
            heartbeat: start.heartbeat,
            resend_after: resend_interval(start.heartbeat),
            restarts: args.restarts,
            planner_threads: threads_per_actor(
                available_cores(),
                start.manifest.actors as usize,
                start.cfg.agents().len(),
            ),
        },
    )?;
    tracing::info!(
        episodes = outcome.episodes,
        resends = outcome.resends,
        rejected = outcome.rejected,
        "actor process done"
    );
    if start.cancel.is_cancelled() {
        bail!("interrupted");
    }
    Ok(outcome)
}

/// Runs an actor process and turns the result into an exit code, printing an error as one line.
pub fn exit_code(args: &ActorArgs) -> ExitCode {
    match run_process(args) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = %format!("{e:#}"), "actor process failed");
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Entry point of the standalone `pepper-actor` binary.
pub fn main() -> ExitCode {
    exit_code(&ActorCli::parse().args)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resend_interval_is_at_least_a_second() {
        assert_eq!(
            resend_interval(Duration::from_millis(100)),
            Duration::from_secs(1)
        );
        assert_eq!(
            resend_interval(Duration::from_millis(500)),
            Duration::from_secs(2)
        );
    }

    #[test]
    fn arguments_parse() {
        let cli = ActorCli::try_parse_from([
            "pepper-actor",
            "--run-dir",
            "/r",
            "--index",
            "2",
            "--restarts",
            "1",
        ])
        .unwrap();
        assert_eq!(cli.args.index, 2);
        assert_eq!(cli.args.restarts, 1);
        assert!(ActorCli::try_parse_from(["pepper-actor", "--run-dir", "/r"]).is_err());
    }

    #[test]
    fn a_missing_run_dir_fails_with_a_reason() {
        let dir = tempfile::tempdir().unwrap();
        let err = run_process(&ActorArgs {
            run_dir: dir.path().join("nope"),
            index: 0,
            restarts: 0,
        })
        .unwrap_err();
        assert!(format!("{err:#}").contains("config.toml"), "{err:#}");
    }
}
