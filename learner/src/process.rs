//! The learner as a process of its own: `pepper __learner --run-dir DIR [--restarts N]` (spawned
//! by the coordinator) or the standalone `pepper-learner` with the same arguments.
//!
//! The process reads `DIR/config.toml` and `DIR/run.json`, writes its trace to
//! `DIR/traces/learner.jsonl`, reads the snapshot file named by the manifest, opens the run's
//! iceoryx2 transport and runs [`run_learner`] until a Stop arrives (exit code 0). The store
//! restores every agent from its checkpoint in `DIR/checkpoints/`, so a restarted learner
//! continues where the previous one stopped. SIGINT, SIGTERM, SIGHUP or the death of its parent
//! stop it cleanly with exit code 1 ("interrupted"); any other failure exits 1 with one error line.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Parser;
use pepper_shared::config::ExperimentConfig;
use pepper_shared::env::env_spec;
use pepper_shared::infer::Imagination;
use pepper_shared::infer::tabular::TabularModel;
use pepper_shared::protocol::{EpisodeHistory, Message, ModelSnapshot, Role};
use pepper_shared::runtime::{
    Cancel, CancellableEndpoint, HOLD_RELEASE_FILE, Hold, ModelKind, RunManifest, load_config,
    trace_path,
};
use pepper_shared::telemetry;
use pepper_shared::transport::iceoryx2::Iceoryx2Transport;
use pepper_shared::transport::{
    Endpoint, EndpointStats, Incoming, TransportError, TransportSettings,
};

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

/// An [`Endpoint`] that implements a [`Hold`]: once the learner has reported `after_episodes`
/// applied episodes (in its status and heartbeat counters), received histories are kept back until
/// the release file exists, then handed out in arrival order. Everything else passes through.
pub struct HoldGate<E> {
    inner: E,
    after: u64,
    release: PathBuf,
    applied: u64,
    released: bool,
    announced: bool,
    deferred: VecDeque<EpisodeHistory>,
}

impl<E: Endpoint> HoldGate<E> {
    /// Wraps `inner`; `release` is the file whose existence ends the hold.
    pub fn new(inner: E, hold: Hold, release: PathBuf) -> Self {
        Self {
            inner,
            after: hold.after_episodes,
            release,
            applied: 0,
            released: false,
            announced: false,
            deferred: VecDeque::new(),
        }
    }

    /// Histories kept back so far.
    pub fn deferred(&self) -> usize {
        self.deferred.len()
    }

    fn holding(&mut self) -> bool {
        if self.released || self.applied < self.after {
            return false;
        }
        if self.release.exists() {
            self.released = true;
            tracing::info!(
                applied = self.applied,
                deferred = self.deferred.len(),
                "hold released"
            );
            return false;
        }
        if !self.announced {
            self.announced = true;
            tracing::info!(
                applied = self.applied,
                release = %self.release.display(),
                "holding: histories are kept back until the release file exists"
            );
        }
        true
    }
}

impl<E: Endpoint> Endpoint for HoldGate<E> {
    fn role(&self) -> Role {
        self.inner.role()
    }

    fn send(&mut self, msg: &Message) -> Result<(), TransportError> {
        match msg {
            Message::Status(s) => self.applied = s.counters.episodes_done,
            Message::Heartbeat(h) => self.applied = h.counters.episodes_done,
            _ => {}
        }
        self.inner.send(msg)
    }

    fn publish_snapshot(&mut self, snapshot: &ModelSnapshot) -> Result<(), TransportError> {
        self.inner.publish_snapshot(snapshot)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Incoming>, TransportError> {
        let deadline = Instant::now().checked_add(timeout);
        loop {
            if !self.holding()
                && let Some(h) = self.deferred.pop_front()
            {
                return Ok(Some(Incoming::History(h)));
            }
            let remaining = match deadline {
                Some(d) => d.saturating_duration_since(Instant::now()),
                None => Duration::MAX,
            };
            match self.inner.recv(remaining)? {
                Some(Incoming::History(h)) if self.holding() => {
                    tracing::info!(agent = h.agent, episode = h.episode, "history kept back");
                    self.deferred.push_back(h);
                    if remaining.is_zero() {
                        return Ok(None);
                    }
                }
                other => return Ok(other),
            }
        }
    }

    fn stats(&self) -> EndpointStats {
        self.inner.stats()
    }
}

/// Runs one learner process to completion. Errors carry the reason; an interruption is the error
/// `interrupted`.
pub fn run_process(args: &LearnerArgs) -> anyhow::Result<LearnerOutcome> {
    let dir: &Path = &args.run_dir;
    let cfg = load_config(dir)?;
    let manifest = RunManifest::read(dir)?;
    telemetry::init(Some(&trace_path(dir, Role::Learner)))?;
    pepper_shared::runtime::init_iceoryx2_logging();
    let heartbeat = Duration::from_millis(cfg.runtime.heartbeat_ms.max(1));
    let cancel = Cancel::on_signals()?;
    cancel.watch_parent(heartbeat);
    let dims = pref_dims(manifest.model, &cfg).map_err(anyhow::Error::msg)?;
    let snapshot = manifest.read_snapshot(dir)?;
    let agents = u32::try_from(cfg.agent_id_bound()).context("too many agents")?;
    let transport = Iceoryx2Transport::new(TransportSettings::new(
        manifest.run_id.clone(),
        agents,
        manifest.actors,
    ))?;
    let endpoint =
        CancellableEndpoint::new(transport.open(Role::Learner)?, cancel.clone(), heartbeat);
    tracing::info!(
        restarts = args.restarts,
        pid = std::process::id(),
        model = manifest.model.name(),
        snapshot_bytes = snapshot.bytes.len(),
        "learner process started"
    );
    let opts = LearnerOptions {
        heartbeat,
        restarts: args.restarts,
        republish_idle: crate::role::REPUBLISH_IDLE,
    };
    let outcome = match manifest.hold {
        Some(hold) => {
            let mut gated = HoldGate::new(endpoint, hold, dir.join(HOLD_RELEASE_FILE));
            run_learner(&cfg, dims, Some(dir), &snapshot, &mut gated, &opts)?
        }
        None => {
            let mut endpoint = endpoint;
            run_learner(&cfg, dims, Some(dir), &snapshot, &mut endpoint, &opts)?
        }
    };
    tracing::info!(
        applied = outcome.applied,
        rejected = outcome.rejected,
        duplicates = outcome.duplicates,
        all_done = outcome.all_done,
        "learner process done"
    );
    if cancel.is_cancelled() {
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
    use pepper_shared::protocol::{
        Counters, EpisodeSummary, Heartbeat, RoleState, Status, StatusEvent,
    };
    use pepper_shared::transport::in_process::InProcessTransport;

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

    fn history(agent: u32, episode: u32) -> EpisodeHistory {
        EpisodeHistory {
            agent,
            episode,
            actor: 0,
            steps: vec![],
            summary: EpisodeSummary {
                task_reward: 0.0,
                decisions: 0,
                planning_ms: 0.0,
            },
        }
    }

    fn applied(n: u64) -> Message {
        Message::Status(Status {
            role: Role::Learner,
            pid: 1,
            event: StatusEvent::Ready,
            counters: Counters {
                episodes_done: n,
                ..Counters::default()
            },
        })
    }

    #[test]
    fn the_gate_keeps_histories_back_until_released() {
        let t = InProcessTransport::new(TransportSettings::new("gate", 4, 1)).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let release = dir.path().join(HOLD_RELEASE_FILE);
        let mut actor = t.open(Role::Actor(0)).unwrap();
        let mut gate = HoldGate::new(
            t.open(Role::Learner).unwrap(),
            Hold { after_episodes: 2 },
            release.clone(),
        );
        let short = Duration::from_millis(20);
        // Below the threshold histories pass.
        gate.send(&applied(1)).unwrap();
        actor.send(&Message::History(history(0, 1))).unwrap();
        assert_eq!(
            gate.recv(short).unwrap(),
            Some(Incoming::History(history(0, 1)))
        );
        // At the threshold they are kept back; other messages still pass.
        gate.send(&Message::Heartbeat(Heartbeat {
            role: Role::Learner,
            pid: 1,
            seq: 1,
            state: RoleState::Running,
            counters: Counters {
                episodes_done: 2,
                ..Counters::default()
            },
        }))
        .unwrap();
        actor.send(&Message::History(history(1, 0))).unwrap();
        actor.send(&Message::History(history(2, 0))).unwrap();
        assert_eq!(gate.recv(short).unwrap(), None);
        assert_eq!(gate.deferred(), 2);
        // Released: in arrival order.
        std::fs::write(&release, b"").unwrap();
        assert_eq!(
            gate.recv(short).unwrap(),
            Some(Incoming::History(history(1, 0)))
        );
        assert_eq!(
            gate.recv(short).unwrap(),
            Some(Incoming::History(history(2, 0)))
        );
        assert_eq!(gate.recv(short).unwrap(), None);
    }
}
