//! What the processes of a run share when they start: the run manifest (`run.json`), the kind of
//! planning model, and cancellation on signals. The run directory's files are named in
//! [`crate::rundir`].
//!
//! # Cancellation
//! A role process stops cleanly on SIGINT, SIGTERM or SIGHUP, and when its parent process goes
//! away: [`Cancel::on_signals`] and [`Cancel::watch_parent`] set a flag that a
//! [`CancellableEndpoint`] turns into a local [`Stop`] message, so the role loop ends as if the
//! coordinator had stopped it and the iceoryx2 node is dropped (no stale shared memory).
//!
//! # Heartbeats
//! [`Pulse`] sends a role's [`Heartbeat`]s, at most one per period however often it is asked;
//! the coordinator kills and restarts a role that stays silent past `runtime.deadline_ms`.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::config::{ExperimentConfig, LoadError};
use crate::protocol::{
    Counters, Heartbeat, Message, ModelSnapshot, Role, RoleState, Stop, StopReason, validate_run_id,
};
use crate::transport::iceoryx2::{Iceoryx2Endpoint, Iceoryx2Transport};
use crate::transport::{Endpoint, EndpointStats, Incoming, MAX_ACTORS, TransportError};

/// Errors reading what a role process needs to start.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The manifest does not decode or is invalid.
    #[error("{path}: bad run manifest: {message}")]
    Manifest {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The run's config does not load.
    #[error(transparent)]
    Config(#[from] LoadError),
    /// Signal handlers could not be installed.
    #[error("cannot install signal handlers: {0}")]
    Signals(String),
    /// The run directory's config does not load.
    #[error(transparent)]
    RunDir(Box<crate::rundir::RunDirError>),
    /// The run's transport could not be set up.
    #[error("transport: {0}")]
    Transport(#[from] TransportError),
    /// More agents than agent ids.
    #[error("too many agents: {0}")]
    TooManyAgents(usize),
    /// An actor index the run does not have.
    #[error("actor index {index} out of range: the run has {actors} actors")]
    ActorIndex {
        /// The index asked for.
        index: u32,
        /// The run's actors.
        actors: u32,
    },
    /// The trace file could not be set up.
    #[error("tracing: {0}")]
    Telemetry(String),
}

/// Which planning model the actors build from the published snapshot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// The trained world model: the snapshot holds its weights.
    #[default]
    Snapshot,
    /// A perfect model of FrozenLake ([`crate::infer::tabular::TabularModel::from_env`]): latent
    /// state = the agent's cell, tiles read from each observation, no training needed; the
    /// snapshot bytes are only a marker. For tests, and for runs that separate preference
    /// learning from world-model learning.
    Tabular,
}

impl ModelKind {
    /// The name used in `run.json` and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Snapshot => "snapshot",
            ModelKind::Tabular => "tabular",
        }
    }
}

/// `run.json`: what the coordinator tells every role process about the run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunManifest {
    /// Run id (names the iceoryx2 services and prefixes their shared memory).
    pub run_id: String,
    /// Number of actor processes.
    pub actors: u32,
    /// The snapshot file the learner publishes; relative paths are relative to the run directory.
    pub snapshot: PathBuf,
    /// How actors turn the snapshot into a planning model.
    pub model: ModelKind,
    /// For one shard of a sweep (`pepper sweep --shard i/n`): which shard, of which sweep and
    /// model; `pepper merge` joins shards only when these agree.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<ShardOrigin>,
    /// What the run's decisions were computed with, beyond its config: the kernels' instruction
    /// set and the snapshot's bytes. A sweep records it when it starts; `pepper sweep --resume`
    /// and `pepper merge` refuse to mix runs that differ in it (absent in runs made before it
    /// was recorded, which are not checked).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planning: Option<PlanningOrigin>,
}

/// What an agent's records depend on beyond (config, run seed, agent, episode): the planner's
/// floating-point sums differ in their last bits between instruction sets (the matrix and
/// element-wise kernels pick AVX-512 or AVX2 at run time), which can turn a near-tie between
/// two candidates, so the same sweep gives other records on another instruction set or with
/// another snapshot.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanningOrigin {
    /// The instruction set of the planner's kernels: `"avx512"`, `"avx2"` or `"scalar"`
    /// ([`crate::infer::simd::instruction_set`]).
    pub kernels: String,
    /// SHA-256 (hex) of the snapshot file's bytes (the marker file for a tabular model).
    pub snapshot_sha256: String,
}

impl PlanningOrigin {
    /// This machine's kernels with the snapshot whose SHA-256 is `snapshot_sha256`.
    pub fn here(snapshot_sha256: String) -> Self {
        Self {
            kernels: crate::infer::simd::instruction_set().to_string(),
            snapshot_sha256,
        }
    }

    /// Why a run started with `self` must not go on (or be merged) with `other`, if it must not.
    pub fn mismatch(&self, other: &PlanningOrigin) -> Option<String> {
        if self.snapshot_sha256 != other.snapshot_sha256 {
            return Some(format!(
                "the snapshot's bytes differ (SHA-256 {} against {})",
                short_sha(&self.snapshot_sha256),
                short_sha(&other.snapshot_sha256)
            ));
        }
        if self.kernels != other.kernels {
            return Some(format!(
                "planned with {} kernels against {} (the planner's sums differ in their last \
                 bits between instruction sets, so the records would be neither's)",
                self.kernels, other.kernels
            ));
        }
        None
    }
}

fn short_sha(s: &str) -> &str {
    s.get(..16).unwrap_or(s)
}

/// What a shard's run directory records about where it comes from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardOrigin {
    /// Shard index, 0-based.
    pub index: u32,
    /// Number of shards of the sweep.
    pub count: u32,
    /// [`ExperimentConfig::hash8`] of the whole sweep's config (the shard's config without its
    /// shard).
    pub sweep_hash: String,
    /// SHA-256 (hex) of the snapshot file's bytes (the marker file for a tabular model).
    pub snapshot_sha256: String,
}

impl RunManifest {
    /// Path of the manifest in `run_dir`.
    pub fn path(run_dir: &Path) -> PathBuf {
        crate::rundir::manifest_file(run_dir)
    }

    /// Checks the run id and the number of actors.
    pub fn validate(&self) -> Result<(), String> {
        validate_run_id(&self.run_id).map_err(|e| e.to_string())?;
        if !(1..=MAX_ACTORS).contains(&self.actors) {
            return Err(format!(
                "actors = {} (allowed 1..={MAX_ACTORS})",
                self.actors
            ));
        }
        Ok(())
    }

    /// Reads and validates `run_dir/run.json`.
    pub fn read(run_dir: &Path) -> Result<Self, RuntimeError> {
        let path = Self::path(run_dir);
        let text = std::fs::read_to_string(&path).map_err(|source| RuntimeError::Io {
            path: path.clone(),
            source,
        })?;
        let m: RunManifest = serde_json::from_str(&text).map_err(|e| RuntimeError::Manifest {
            path: path.clone(),
            message: e.to_string(),
        })?;
        m.validate()
            .map_err(|message| RuntimeError::Manifest { path, message })?;
        Ok(m)
    }

    /// Writes `run_dir/run.json` (pretty JSON).
    pub fn write(&self, run_dir: &Path) -> Result<(), RuntimeError> {
        let path = Self::path(run_dir);
        let text = serde_json::to_string_pretty(self).map_err(|e| RuntimeError::Manifest {
            path: path.clone(),
            message: e.to_string(),
        })?;
        std::fs::write(&path, text + "\n").map_err(|source| RuntimeError::Io { path, source })
    }

    /// The snapshot file, resolved against `run_dir`.
    pub fn snapshot_path(&self, run_dir: &Path) -> PathBuf {
        if self.snapshot.is_absolute() {
            self.snapshot.clone()
        } else {
            run_dir.join(&self.snapshot)
        }
    }

    /// Reads the snapshot file as snapshot version 1.
    pub fn read_snapshot(&self, run_dir: &Path) -> Result<ModelSnapshot, RuntimeError> {
        let path = self.snapshot_path(run_dir);
        let bytes = std::fs::read(&path).map_err(|source| RuntimeError::Io { path, source })?;
        Ok(ModelSnapshot::new(1, bytes))
    }
}

/// What every role process of a run does first, in one place: read `config.toml` and `run.json`
/// of its run directory, send its trace to `traces/<role>.jsonl`, set iceoryx2's log level, stop
/// cleanly on SIGINT/SIGTERM/SIGHUP and when its parent goes away, and open its endpoint
/// ([`RoleStart::endpoint`]) on the run's transport.
pub struct RoleStart {
    /// The run's resolved config.
    pub cfg: ExperimentConfig,
    /// The run's manifest.
    pub manifest: RunManifest,
    /// The heartbeat period (`runtime.heartbeat_ms`).
    pub heartbeat: Duration,
    /// Set by a signal or the parent's death.
    pub cancel: Cancel,
    role: Role,
}

impl RoleStart {
    /// Starts `role` in run directory `dir`; an actor index beyond the run's actors is refused
    /// before anything is written.
    pub fn begin(dir: &Path, role: Role) -> Result<Self, RuntimeError> {
        let cfg = crate::rundir::read_config(dir).map_err(|e| RuntimeError::RunDir(Box::new(e)))?;
        let manifest = RunManifest::read(dir)?;
        if let Role::Actor(i) = role
            && i >= manifest.actors
        {
            return Err(RuntimeError::ActorIndex {
                index: i,
                actors: manifest.actors,
            });
        }
        crate::telemetry::init(Some(&crate::rundir::role_trace(dir, role)))
            .map_err(|e| RuntimeError::Telemetry(e.to_string()))?;
        init_iceoryx2_logging();
        let heartbeat = Duration::from_millis(cfg.runtime.heartbeat_ms.max(1));
        let cancel = Cancel::on_signals()?;
        cancel.watch_parent(heartbeat);
        Ok(Self {
            cfg,
            manifest,
            heartbeat,
            cancel,
            role,
        })
    }

    /// The transport of a planning run (every agent of the config, the manifest's actors).
    pub fn planning_transport(&self) -> Result<Iceoryx2Transport, RuntimeError> {
        let bound = self.cfg.agent_id_bound();
        let agents = u32::try_from(bound).map_err(|_| RuntimeError::TooManyAgents(bound))?;
        Ok(Iceoryx2Transport::new(
            crate::transport::TransportSettings::new(
                self.manifest.run_id.clone(),
                agents,
                self.manifest.actors,
            ),
        )?)
    }

    /// This role's endpoint on `transport`, turning a cancellation into a local Stop.
    pub fn endpoint(
        &self,
        transport: &Iceoryx2Transport,
    ) -> Result<CancellableEndpoint<Iceoryx2Endpoint>, TransportError> {
        Ok(CancellableEndpoint::new(
            transport.open(self.role)?,
            self.cancel.clone(),
            self.heartbeat.min(CANCEL_SLICE),
        ))
    }
}

/// Sets iceoryx2's own log level from the environment variable `IOX2_LOG_LEVEL` (`Trace`,
/// `Debug`, `Info`, `Warn`, `Error`, `Fatal`), `Warn` when unset. iceoryx2 logs to stderr, which
/// the coordinator routes to `traces/<role>.stderr`.
pub fn init_iceoryx2_logging() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Warn);
}

/// A cancellation flag shared by the threads of a process.
#[derive(Debug, Clone, Default)]
pub struct Cancel(Arc<AtomicBool>);

static SIGNALS: OnceLock<Result<Cancel, String>> = OnceLock::new();

impl Cancel {
    /// A fresh flag, not set.
    pub fn new() -> Self {
        Self::default()
    }

    /// The process-wide flag set by SIGINT, SIGTERM and SIGHUP. The handlers are installed on the
    /// first call; later calls return the same flag.
    pub fn on_signals() -> Result<Cancel, RuntimeError> {
        SIGNALS
            .get_or_init(|| {
                let flag = Cancel::new();
                let set = flag.clone();
                ctrlc::set_handler(move || set.cancel())
                    .map(|()| flag)
                    .map_err(|e| e.to_string())
            })
            .clone()
            .map_err(RuntimeError::Signals)
    }

    /// Sets the flag.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// Clears the flag (a new run in the same process).
    pub fn reset(&self) {
        self.0.store(false, Ordering::SeqCst);
    }

    /// Whether the flag is set.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }

    /// Sets the flag when this process's parent exits. A role process uses it so that it never
    /// outlives its coordinator: the kernel sends it SIGTERM when the parent dies
    /// (`PR_SET_PDEATHSIG`, Linux), which the signal handler of [`Cancel::on_signals`] turns into
    /// this flag, so call that first (without a handler, SIGTERM ends the process). The parent
    /// is checked once after the request, for a parent that died before it. Where the request
    /// fails (not Linux), the parent is checked every `period` from a background thread.
    pub fn watch_parent(&self, period: Duration) {
        let parent = std::os::unix::process::parent_id();
        match nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGTERM) {
            Ok(()) => {
                if std::os::unix::process::parent_id() != parent {
                    tracing::warn!(parent, "parent process is gone; stopping");
                    self.cancel();
                }
            }
            Err(e) => {
                tracing::warn!(error = %e, "no parent-death signal; polling the parent");
                self.poll_parent(parent, period);
            }
        }
    }

    /// Sets the flag once `parent` is no longer this process's parent, checking every `period`.
    fn poll_parent(&self, parent: u32, period: Duration) {
        let flag = self.clone();
        let spawned = std::thread::Builder::new()
            .name("parent-watch".into())
            .spawn(move || {
                loop {
                    std::thread::sleep(period);
                    if std::os::unix::process::parent_id() != parent {
                        tracing::warn!(parent, "parent process is gone; stopping");
                        flag.cancel();
                        return;
                    }
                }
            });
        if let Err(e) = spawned {
            tracing::warn!(error = %e, "cannot watch the parent process");
        }
    }
}

/// The heartbeats of one role process: [`Pulse::due`] sends one when the period has passed since
/// the last (and does nothing otherwise), so it can be called as often as convenient, e.g. after
/// every training update. Sending touches nothing but the endpoint.
#[derive(Debug, Clone)]
pub struct Pulse {
    role: Role,
    pid: u32,
    seq: u64,
    period: Duration,
    next: Instant,
    /// The cumulative counters every heartbeat carries.
    pub counters: Counters,
}

impl Pulse {
    /// Heartbeats of `role` (this process) every `period`; the first one is due at once.
    /// `restarts` is reported in the counters.
    pub fn new(role: Role, period: Duration, restarts: u32) -> Self {
        Self {
            role,
            pid: std::process::id(),
            seq: 0,
            period,
            next: Instant::now(),
            counters: Counters {
                restarts,
                ..Counters::default()
            },
        }
    }

    /// Heartbeats sent so far.
    pub fn sent(&self) -> u64 {
        self.seq
    }

    /// This process's id, as the heartbeats carry it.
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// When the next heartbeat is due (a loop's receive waits until then at most).
    pub fn next_due(&self) -> Instant {
        self.next
    }

    /// The last heartbeat (state `Stopping`, the final counters), a failure only logged.
    pub fn last(&mut self, endpoint: &mut dyn Endpoint) {
        if let Err(e) = self.now(endpoint, RoleState::Stopping) {
            tracing::warn!(error = %e, "cannot send the last heartbeat");
        }
    }

    /// Sends a heartbeat in `state` if one is due; returns whether it sent one.
    pub fn due(
        &mut self,
        endpoint: &mut dyn Endpoint,
        state: RoleState,
    ) -> Result<bool, TransportError> {
        if Instant::now() < self.next {
            return Ok(false);
        }
        self.now(endpoint, state)?;
        Ok(true)
    }

    /// Sends a heartbeat in `state` now (the last one, state `Stopping`, carries the final
    /// counters).
    pub fn now(
        &mut self,
        endpoint: &mut dyn Endpoint,
        state: RoleState,
    ) -> Result<(), TransportError> {
        self.seq += 1;
        endpoint.send(&Message::Heartbeat(Heartbeat {
            role: self.role,
            pid: self.pid,
            seq: self.seq,
            state,
            counters: self.counters,
        }))?;
        self.next = Instant::now() + self.period;
        Ok(())
    }
}

/// An [`Endpoint`] that receives a local `Stop(Interrupted)` once its [`Cancel`] flag is set.
///
/// Longest wait of a role's blocking receive before it looks at its cancellation flag again
/// (a signal, or the parent's death): a role stops within this of being told, whatever its
/// heartbeat period.
pub const CANCEL_SLICE: Duration = Duration::from_millis(100);

/// Blocking receives are cut into slices of at most `slice` so that the flag is seen promptly.
pub struct CancellableEndpoint<E> {
    inner: E,
    cancel: Cancel,
    slice: Duration,
}

impl<E: Endpoint> CancellableEndpoint<E> {
    /// Wraps `inner`; the flag is checked at least every `slice`.
    pub fn new(inner: E, cancel: Cancel, slice: Duration) -> Self {
        Self {
            inner,
            cancel,
            slice: slice.max(Duration::from_millis(1)),
        }
    }

    /// The wrapped endpoint.
    pub fn inner_mut(&mut self) -> &mut E {
        &mut self.inner
    }
}

impl<E: Endpoint> Endpoint for CancellableEndpoint<E> {
    fn role(&self) -> Role {
        self.inner.role()
    }

    fn send(&mut self, msg: &Message) -> Result<(), TransportError> {
        self.inner.send(msg)
    }

    fn publish_snapshot(&mut self, snapshot: &ModelSnapshot) -> Result<(), TransportError> {
        self.inner.publish_snapshot(snapshot)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Incoming>, TransportError> {
        let deadline = Instant::now().checked_add(timeout);
        loop {
            if self.cancel.is_cancelled() {
                return Ok(Some(Incoming::Stop(Stop {
                    reason: StopReason::Interrupted,
                })));
            }
            let remaining = match deadline {
                Some(d) => d.saturating_duration_since(Instant::now()),
                None => Duration::MAX,
            };
            let step = remaining.min(self.slice);
            if let Some(msg) = self.inner.recv(step)? {
                return Ok(Some(msg));
            }
            if remaining <= step {
                return Ok(None);
            }
        }
    }

    fn stats(&self) -> EndpointStats {
        self.inner.stats()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transport::TransportSettings;
    use crate::transport::in_process::InProcessTransport;

    fn manifest() -> RunManifest {
        RunManifest {
            run_id: "run-1".into(),
            actors: 2,
            snapshot: PathBuf::from("model.snapshot"),
            model: ModelKind::Tabular,
            shard: Some(ShardOrigin {
                index: 1,
                count: 3,
                sweep_hash: "0123abcd".into(),
                snapshot_sha256: "ff".repeat(32),
            }),
            planning: Some(PlanningOrigin {
                kernels: "avx2".into(),
                snapshot_sha256: "ff".repeat(32),
            }),
        }
    }

    #[test]
    fn manifest_round_trips_and_validates() {
        let dir = tempfile::tempdir().unwrap();
        let m = manifest();
        m.write(dir.path()).unwrap();
        let text = std::fs::read_to_string(RunManifest::path(dir.path())).unwrap();
        assert!(text.contains("\"model\": \"tabular\""), "{text}");
        assert_eq!(RunManifest::read(dir.path()).unwrap(), m);
        assert_eq!(
            m.snapshot_path(dir.path()),
            dir.path().join("model.snapshot")
        );
        let mut bad = m.clone();
        bad.actors = 0;
        assert!(bad.validate().is_err());
        bad = m;
        bad.run_id = "no spaces".into();
        bad.write(dir.path()).unwrap();
        assert!(matches!(
            RunManifest::read(dir.path()),
            Err(RuntimeError::Manifest { .. })
        ));
        std::fs::write(RunManifest::path(dir.path()), "{\"run_id\": 3}").unwrap();
        assert!(matches!(
            RunManifest::read(dir.path()),
            Err(RuntimeError::Manifest { .. })
        ));
    }

    #[test]
    fn a_run_made_before_planning_was_recorded_still_reads_and_a_mismatch_says_what_differs() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            RunManifest::path(dir.path()),
            r#"{"run_id": "old-1", "actors": 2, "snapshot": "m.snapshot", "model": "snapshot"}"#,
        )
        .unwrap();
        let old = RunManifest::read(dir.path()).unwrap();
        assert_eq!(old.planning, None);
        let a = PlanningOrigin {
            kernels: "avx2".into(),
            snapshot_sha256: "ab".repeat(32),
        };
        assert_eq!(a.mismatch(&a.clone()), None);
        let mut b = a.clone();
        b.kernels = "avx512".into();
        let why = a.mismatch(&b).unwrap();
        assert!(why.contains("avx2 kernels against avx512"), "{why}");
        b = a.clone();
        b.snapshot_sha256 = "cd".repeat(32);
        let why = a.mismatch(&b).unwrap();
        assert!(
            why.contains("snapshot") && why.contains("abababababababab"),
            "{why}"
        );
        let here = PlanningOrigin::here("ef".repeat(32));
        assert_eq!(here.kernels, crate::infer::simd::instruction_set());
    }

    #[test]
    fn manifest_without_a_shard_omits_it() {
        let mut m = manifest();
        m.shard = None;
        let text = serde_json::to_string(&m).unwrap();
        assert!(!text.contains("shard"), "{text}");
        let back: RunManifest = serde_json::from_str(&text).unwrap();
        assert_eq!(back, m);
    }

    #[test]
    fn a_pulse_beats_at_most_once_per_period() {
        let t = InProcessTransport::new(TransportSettings::new("pulse", 2, 1)).unwrap();
        let mut actor = t.open(Role::Actor(0)).unwrap();
        let mut coord = t.open(Role::Coordinator).unwrap();
        let mut pulse = Pulse::new(Role::Actor(0), Duration::from_secs(3600), 2);
        assert!(pulse.due(&mut actor, RoleState::Waiting).unwrap());
        assert!(!pulse.due(&mut actor, RoleState::Waiting).unwrap());
        pulse.counters.episodes_done = 3;
        pulse.now(&mut actor, RoleState::Stopping).unwrap();
        assert_eq!(pulse.sent(), 2);
        let mut got = Vec::new();
        while let Some(Incoming::Heartbeat(h)) = coord.recv(Duration::from_millis(20)).unwrap() {
            got.push((
                h.seq,
                h.state,
                h.counters.episodes_done,
                h.counters.restarts,
            ));
        }
        assert_eq!(
            got,
            vec![
                (1, RoleState::Waiting, 0, 2),
                (2, RoleState::Stopping, 3, 2)
            ]
        );
    }

    #[test]
    fn a_cancelled_endpoint_receives_a_local_stop() {
        let t = InProcessTransport::new(TransportSettings::new("cancel", 2, 1)).unwrap();
        let cancel = Cancel::new();
        let mut ep = CancellableEndpoint::new(
            t.open(Role::Actor(0)).unwrap(),
            cancel.clone(),
            Duration::from_millis(5),
        );
        assert_eq!(ep.recv(Duration::from_millis(20)).unwrap(), None);
        cancel.cancel();
        assert_eq!(
            ep.recv(Duration::from_secs(3600)).unwrap(),
            Some(Incoming::Stop(Stop {
                reason: StopReason::Interrupted
            }))
        );
        cancel.reset();
        assert!(!cancel.is_cancelled());
    }
}
