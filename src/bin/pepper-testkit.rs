//! `pepper-testkit`: the `pepper` command line plus the tools of the end-to-end tests, so that
//! none of them is in the `pepper` binary users run.
//!
//! ```text
//! pepper-testkit processes <config> --run-dir DIR [--actors N] [--model M] [--snapshot F]
//!     run a config over supervised learner and actor processes in a given directory
//! pepper-testkit rogue --run-dir DIR --case C     send hostile messages to a running run
//! pepper-testkit <any pepper command> ...          the same as `pepper <command> ...`
//! ... --hold-after K                               (any of the above) hold the learner once K
//!                                                  episodes are applied, until DIR/hold.release
//! ```
//! The role processes a run starts are this executable's `__learner` and `__actor`, or
//! `__train-learner` and `__collector` for `train --actors N` (the supervisor starts its own
//! executable); either learner wraps its endpoint in a [`HoldGate`](pepper::hold::HoldGate) when
//! a hold is in its environment.

use std::ffi::OsString;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Command, ExitCode};
use std::time::Duration;

use anyhow::{Context, bail};
use clap::{Args, Parser};
use pepper::hold::{HOLD_ENV, HOLD_RELEASE_FILE, Hold, HoldGate};
use pepper::rogue::{RogueCase, run_rogue};
use pepper_coordinator::cmd::{ConfigSource, parse_model_kind};
use pepper_coordinator::run::{default_actors, episode_bar, new_run_id};
use pepper_coordinator::supervise::run_processes;
use pepper_coordinator::training::dist::{TrainRoleArgs, learner_main, learner_main_with};
use pepper_learner::process::{LearnerArgs, run_process, run_process_with};
use pepper_shared::protocol::Role;
use pepper_shared::rundir::{CONFIG_FILE, role_trace};
use pepper_shared::runtime::{ModelKind, RunManifest};

/// The testkit's own commands; anything else goes to the `pepper` command line.
#[derive(Debug, Parser)]
#[command(name = "pepper-testkit")]
enum Tool {
    /// Run a config over supervised processes in a given directory.
    Processes(ProcessesArgs),
    /// Send hostile messages to a running run.
    Rogue(RogueArgs),
    /// The learner process of a run, with the hold of the environment (spawned by the
    /// supervisor).
    #[command(name = "__learner", hide = true)]
    Learner(LearnerArgs),
    /// The learner of a distributed training run, with the hold of the environment (spawned by
    /// the supervisor).
    #[command(name = "__train-learner", hide = true)]
    TrainLearner(TrainRoleArgs),
}

/// Arguments of `pepper-testkit processes`.
#[derive(Debug, Args)]
struct ProcessesArgs {
    /// The config and overlays.
    #[command(flatten)]
    source: ConfigSource,
    /// The run directory (created if missing; must not hold a run yet).
    #[arg(long, value_name = "DIR")]
    run_dir: PathBuf,
    /// Run id (names the shared memory); default: a fresh one from the config's name.
    #[arg(long)]
    run_id: Option<String>,
    /// Actor processes; default: the config's, else one per core.
    #[arg(long)]
    actors: Option<u32>,
    /// Planning model: `tabular` (perfect FrozenLake model, no training) or `snapshot`.
    #[arg(long, default_value = "tabular", value_parser = parse_model_kind)]
    model: ModelKind,
    /// World-model snapshot file (model `snapshot`); `tabular` writes a marker file.
    #[arg(long, value_name = "FILE")]
    snapshot: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// Arguments of `pepper-testkit rogue`.
#[derive(Debug, Args)]
struct RogueArgs {
    /// The run directory of a running run.
    #[arg(long, value_name = "DIR")]
    run_dir: PathBuf,
    /// What to send.
    #[arg(long, value_enum)]
    case: RogueCase,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 60)]
    timeout_s: u64,
}

fn main() -> ExitCode {
    let args: Vec<OsString> = std::env::args_os().collect();
    if let Some(i) = args.iter().position(|a| a == "--hold-after") {
        return exec_with_hold(&args, i);
    }
    let own = [
        "processes",
        "rogue",
        "__learner",
        "__train-learner",
        "help",
        "--help",
        "-h",
    ];
    if !args
        .get(1)
        .and_then(|a| a.to_str())
        .is_some_and(|a| own.contains(&a))
    {
        return pepper_coordinator::cli::main();
    }
    let result = match Tool::parse() {
        Tool::Learner(args) => return learner(&args),
        Tool::TrainLearner(args) => train_learner(&args),
        Tool::Processes(args) => processes(&args),
        Tool::Rogue(args) => rogue(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// `... --hold-after K ...`: becomes the same command without the flag, with the hold in the
/// environment (the same process: signals sent to it reach the command).
fn exec_with_hold(args: &[OsString], i: usize) -> ExitCode {
    let Some(k) = args.get(i + 1).and_then(|k| k.to_str()) else {
        eprintln!("error: --hold-after needs a number of episodes");
        return ExitCode::FAILURE;
    };
    if k.parse::<u64>().is_err() {
        eprintln!("error: --hold-after {k}: allowed a number of episodes");
        return ExitCode::FAILURE;
    }
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => {
            eprintln!("error: locating pepper-testkit: {e}");
            return ExitCode::FAILURE;
        }
    };
    let rest = args[1..i].iter().chain(&args[i + 2..]);
    let err = Command::new(exe).args(rest).env(HOLD_ENV, k).exec();
    eprintln!("error: starting the held command: {err}");
    ExitCode::FAILURE
}

/// The learner role, behind a [`HoldGate`] when the environment holds a hold.
fn learner(args: &LearnerArgs) -> ExitCode {
    let result = match Hold::from_env() {
        Err(e) => Err(anyhow::anyhow!(e)),
        Ok(None) => run_process(args),
        Ok(Some(hold)) => run_process_with(args, |endpoint, dir| {
            HoldGate::new(endpoint, hold, dir.join(HOLD_RELEASE_FILE))
        }),
    };
    match result {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = %format!("{e:#}"), "learner process failed");
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The training learner role, behind a [`HoldGate`] when the environment holds a hold.
fn train_learner(args: &TrainRoleArgs) -> anyhow::Result<()> {
    match Hold::from_env().map_err(anyhow::Error::msg)? {
        None => learner_main(args),
        Some(hold) => learner_main_with(args, |endpoint, dir| {
            HoldGate::new(endpoint, hold, dir.join(HOLD_RELEASE_FILE))
        }),
    }
}

/// `pepper-testkit rogue`: prints the report as one JSON line.
fn rogue(args: &RogueArgs) -> anyhow::Result<()> {
    let report = run_rogue(
        &args.run_dir,
        args.case,
        Duration::from_secs(args.timeout_s),
    )?;
    println!(
        "{}",
        serde_json::to_string(&report).context("encoding the report")?
    );
    Ok(())
}

/// `pepper-testkit processes`: prepares the run directory and runs the process runtime in it.
fn processes(args: &ProcessesArgs) -> anyhow::Result<()> {
    let cfg = args.source.load()?;
    let dir = &args.run_dir;
    if dir.join(CONFIG_FILE).exists() {
        bail!("{} already holds a run", dir.display());
    }
    pepper_shared::rundir::create_folders(dir)?;
    pepper_shared::rundir::write_config(dir, &cfg)?;
    pepper_shared::telemetry::init(Some(&role_trace(dir, Role::Coordinator)))?;
    let snapshot = match (&args.snapshot, args.model) {
        (Some(path), _) => path.clone(),
        (None, ModelKind::Tabular) => {
            let path = PathBuf::from(pepper_shared::rundir::TABULAR_SNAPSHOT);
            std::fs::write(dir.join(&path), b"tabular\n")
                .with_context(|| format!("writing {}", dir.join(&path).display()))?;
            path
        }
        (None, ModelKind::Snapshot) => bail!("--model snapshot needs --snapshot FILE"),
    };
    let actors = args.actors.unwrap_or_else(|| default_actors(&cfg));
    let manifest = RunManifest {
        run_id: args.run_id.clone().unwrap_or_else(|| new_run_id(&cfg)),
        actors,
        snapshot,
        model: args.model,
        shard: None,
        planning: None,
    };
    let total = cfg.agents().len() as u64 * u64::from(cfg.agent.episodes);
    let bar = episode_bar(total, 0, args.quiet);
    let result = run_processes(&cfg, dir, &manifest, actors, &bar);
    bar.finish_and_clear();
    let stats = result?;
    println!(
        "{} episodes, {} agent-steps in {:.2} s on {actors} actor processes",
        stats.episodes,
        stats.agent_steps,
        stats.wall.as_secs_f64()
    );
    Ok(())
}
