//! The learner as a process of its own: `pepper __learner --run-dir DIR [--restarts N]` (spawned
//! by the coordinator) or the standalone `pepper-learner` with the same arguments.
//!
//! The process reads `DIR/config.toml` and `DIR/run.json`, writes its trace to
//! `DIR/traces/learner.jsonl`, reads the snapshot file named by the manifest, opens the run's
//! iceoryx2 transport and runs [`run_learner`] until a Stop arrives (exit code 0). The store
//! restores every agent from its checkpoint in `DIR/checkpoints/`, so a restarted learner
//! continues where the previous one stopped. SIGINT, SIGTERM, SIGHUP or the death of its parent
//! stop it cleanly with exit code 1 ("interrupted"); any other failure exits 1 with one error line.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::bail;
use clap::Parser;
use pepper_shared::config::ExperimentConfig;
use pepper_shared::env::env_spec;
use pepper_shared::infer::Imagination;
use pepper_shared::infer::tabular::TabularModel;
use pepper_shared::protocol::Role;
use pepper_shared::runtime::{CancellableEndpoint, ModelKind, RoleStart};
use pepper_shared::transport::Endpoint;
use pepper_shared::transport::iceoryx2::Iceoryx2Endpoint;

use crate::role::{LearnerOptions, LearnerOutcome, run_learner};
use crate::store::PrefDims;

/// Arguments of a learner process.
#[derive(Debug, Clone, clap::Args)]
pub struct LearnerArgs {
    /// The run directory (holds config.toml, run.json and the checkpoints).
    #[arg(long, value_name = "DIR")]
    pub run_dir: PathBuf,
    /// How many times the learner was restarted before.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub restarts: u32,
}

/// Command line of the standalone `pepper-learner` binary.
#[derive(Debug, Parser)]
#[command(name = "pepper-learner", version, about = "The Pepper learner process")]
pub struct LearnerCli {
    /// The learner's arguments.
    #[command(flatten)]
    pub args: LearnerArgs,
}

/// The preference sizes of a run: reward categories from the environment (or the tabular model),
/// latent variables and classes from the model config (tabular: one variable, one class per cell).
pub fn pref_dims(kind: ModelKind, cfg: &ExperimentConfig) -> Result<PrefDims, String> {
    match kind {
        ModelKind::Snapshot => {
            let spec = env_spec(&cfg.env).map_err(|e| e.to_string())?;
            Ok(PrefDims {
                reward_cats: spec.num_categories,
                latent_vars: cfg.model.latent_vars,
                latent_classes: cfg.model.latent_classes,
            })
        }
        ModelKind::Tabular => {
            let d = TabularModel::from_env(&cfg.env)?.dims();
            Ok(PrefDims {
                reward_cats: d.reward_cats,
                latent_vars: d.latent_vars,
                latent_classes: d.latent_classes,
            })
        }
    }
}

/// The learner's endpoint on the run's iceoryx2 transport, as [`run_process_with`] hands it to
/// its `wrap`.
pub type LearnerEndpoint = CancellableEndpoint<Iceoryx2Endpoint>;

/// Runs one learner process to completion. Errors carry the reason; an interruption is the error
/// `interrupted`.
pub fn run_process(args: &LearnerArgs) -> anyhow::Result<LearnerOutcome> {
    run_process_with(args, |endpoint, _dir| endpoint)
}

/// [`run_process`] with the learner's endpoint wrapped by `wrap` (given the run directory)
/// before the learner loop runs on it: a test harness can put a gate in front of the transport.
pub fn run_process_with<W: Endpoint>(
    args: &LearnerArgs,
    wrap: impl FnOnce(LearnerEndpoint, &Path) -> W,
) -> anyhow::Result<LearnerOutcome> {
    let dir: &Path = &args.run_dir;
    let start = RoleStart::begin(dir, Role::Learner)?;
    let dims = pref_dims(start.manifest.model, &start.cfg).map_err(anyhow::Error::msg)?;
    let snapshot = start.manifest.read_snapshot(dir)?;
    let transport = start.planning_transport()?;
    let endpoint = start.endpoint(&transport)?;
    tracing::info!(
        restarts = args.restarts,
        pid = std::process::id(),
        model = start.manifest.model.name(),
        snapshot_bytes = snapshot.bytes.len(),
        "learner process started"
    );
    let opts = LearnerOptions {
        heartbeat: start.heartbeat,
        restarts: args.restarts,
        republish_idle: crate::role::REPUBLISH_IDLE,
    };
    let mut endpoint = wrap(endpoint, dir);
    let outcome = run_learner(&start.cfg, dims, Some(dir), &snapshot, &mut endpoint, &opts)?;
    tracing::info!(
        applied = outcome.applied,
        rejected = outcome.rejected,
        duplicates = outcome.duplicates,
        all_done = outcome.all_done,
        "learner process done"
    );
    if start.cancel.is_cancelled() {
        bail!("interrupted");
    }
    Ok(outcome)
}

/// Runs a learner process and turns the result into an exit code, printing an error as one line.
pub fn exit_code(args: &LearnerArgs) -> ExitCode {
    match run_process(args) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = %format!("{e:#}"), "learner process failed");
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Entry point of the standalone `pepper-learner` binary.
pub fn main() -> ExitCode {
    exit_code(&LearnerCli::parse().args)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(map: bool) -> ExperimentConfig {
        let map = if map {
            "map = [\"SFFF\", \"FHFH\", \"FFFU\", \"HFFG\"]"
        } else {
            ""
        };
        let text = format!(
            "name = \"l\"\n[env]\nkind = \"frozen_lake\"\n[env.frozen_lake]\nsize = 4\n{map}\n"
        );
        ExperimentConfig::from_toml_str(&text, "test", &[]).unwrap()
    }

    #[test]
    fn dims_follow_the_model_kind() {
        let c = cfg(true);
        assert_eq!(
            pref_dims(ModelKind::Tabular, &c).unwrap(),
            PrefDims {
                reward_cats: 4,
                latent_vars: 1,
                latent_classes: 16
            }
        );
        assert_eq!(
            pref_dims(ModelKind::Snapshot, &c).unwrap(),
            PrefDims {
                reward_cats: 4,
                latent_vars: c.model.latent_vars,
                latent_classes: c.model.latent_classes
            }
        );
        // Without a fixed map the lake's size decides; TileWorld has no tabular model.
        assert_eq!(
            pref_dims(ModelKind::Tabular, &cfg(false)).unwrap(),
            pref_dims(ModelKind::Tabular, &c).unwrap()
        );
        let mut tw = cfg(false);
        tw.env.kind = pepper_shared::env::EnvKind::TileWorld;
        assert!(pref_dims(ModelKind::Tabular, &tw).is_err());
    }
}
