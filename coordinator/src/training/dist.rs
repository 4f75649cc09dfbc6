//! `pepper train <config> --actors N`: world-model training as an actor-learner run over
//! iceoryx2. Actor processes collect the random-policy episodes, a learner process trains on them
//! and publishes a snapshot version at every checkpoint; the final snapshot is frozen and saved
//! where `pepper train` saves it, so runs reuse it. The children are supervised by the same
//! [`Supervisor`] as a planning run's ([`crate::supervise`], run kind
//! [`RunKind::training`]): own process groups, heartbeat deadline `runtime.deadline_ms`,
//! restarts with back-off, reaping, kill on drop, `runtime.json` in the run directory.
//!
//! ```text
//! coordinator: <runtime.runs_dir>/<name>-train-<time>-<pid>/ (config.toml, run.json, traces/,
//!              runtime.json)
//!   supervise(RunKind::training):
//!     pepper __train-learner --run-dir DIR --restarts 0 --backend B  output: the terminal
//!     pepper __collector --index i --run-dir DIR --restarts n        output: traces/actor-i.stderr
//!   drive: once the learner reports Ready (its subscriber exists), rounds:
//!           Assignment { actor i, agents = the next <= 16/N missing episode indices, epoch }
//!           until the learner's status reports every index 0..train.collect_episodes
//!           (a round that stalls for ROUND_TIMEOUT is assigned again: lost or rejected
//!           episodes are collected again, duplicates are acknowledged and dropped)
//!     every receive: Supervisor::observe, Supervisor::check
//!       a collector that died or stayed silent past the deadline is killed, reaped and
//!       restarted after the back-off; at once it is assigned its missing episodes of the
//!       current round again (higher epoch)
//!       the training learner is never restarted: it holds the collected episodes only in
//!       memory, so its end fails the run, naming it and its last stderr line
//! collector i (pepper_actor::collect): for each assigned index e: episode e of the training
//!           environment (uniform random actions, rng stream (seed, agent 0, e, Collect)) ->
//!           Collected; heartbeats while idle and between episodes; snapshots until Stop
//! learner:  pepper_learner::gather (episodes in index order, heartbeats while waiting) -> the
//!           same training as `pepper train` (run_with; a heartbeat after every update, rate-
//!           limited to the period, and between its phases) -> snapshot versions 1, 2, ...
//!           (every train.log_every updates), the last one = the saved file -> Status Finished
//! coordinator: Stop; reaps every child; removes the run's shared memory; runtime.json
//! ```
//!
//! Rounds bound the episodes in flight by the history channel's buffer (16 frames), so a slow
//! learner never loses one to the buffer's overflow. The episodes, and so the snapshot, are those
//! of a single-process `pepper train` of the same config, byte for byte, for any N and whatever
//! collector was restarted: episode `e` is a pure function of the seed and `e`, and heartbeats
//! touch neither data nor random streams.
//!
//! The collector loop is [`pepper_actor::collect`], the learner's collection phase
//! [`pepper_learner::gather`]; the learner's training phase stays here, since it is
//! [`crate::training::run_with`] (the training library behind `pepper train`), which the learner
//! crate cannot call without depending on the coordinator.

use std::cell::RefCell;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use pepper_actor::collect::{CollectorOptions, run_collector};
use pepper_learner::gather::gather_episodes;
use pepper_learner::train::TrainInputs;
use pepper_shared::config::{Backend, ExperimentConfig};
use pepper_shared::protocol::{
    Assignment, Counters, Message, ModelSnapshot, Role, RoleState, Status, StatusEvent, Stop,
    StopReason,
};
use pepper_shared::rundir::{role_stderr, role_trace};
use pepper_shared::runtime::{CancellableEndpoint, ModelKind, Pulse, RoleStart, RunManifest};
use pepper_shared::transport::iceoryx2::{Iceoryx2Endpoint, Iceoryx2Transport};
use pepper_shared::transport::{Endpoint, Incoming, MAX_AGENTS, TransportSettings};

use crate::run::new_run_id;
use crate::supervise::{RunKind, SuperviseOptions, Supervisor, supervise};

/// A collection round that makes no progress for this long is assigned again.
pub const ROUND_TIMEOUT: Duration = Duration::from_secs(10);
/// Episodes in flight at once, over all actors (the history channel buffers 16 frames).
pub const IN_FLIGHT: usize = 16;

/// Arguments of `pepper __train-learner` and `pepper __collector`.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainRoleArgs {
    /// The training run's directory (config.toml, run.json).
    #[arg(long, value_name = "DIR")]
    pub run_dir: PathBuf,
    /// The actor's index (`__collector` only).
    #[arg(long, value_name = "I", default_value_t = 0)]
    pub index: u32,
    /// How many times this role was restarted before (reported in its heartbeats).
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub restarts: u32,
    /// burn backend of the learner: `flex` or `ndarray`.
    #[arg(long, default_value_t = Backend::Flex)]
    pub backend: Backend,
}

/// The transport settings of a training run: its "agents" are the episodes to collect.
pub fn transport_settings(
    run_id: &str,
    inputs: &TrainInputs,
    actors: u32,
) -> anyhow::Result<TransportSettings> {
    let episodes = inputs.train.collect_episodes;
    if episodes == 0 || episodes > MAX_AGENTS as usize {
        bail!(
            "train.collect_episodes = {episodes}: a distributed training run collects 1 to \
             {MAX_AGENTS} episodes"
        );
    }
    Ok(TransportSettings::new(run_id, episodes as u32, actors))
}

/// `pepper train --actors N` (the snapshot does not exist yet, or `force`): returns the
/// snapshot path.
pub fn run_distributed(
    cfg: &ExperimentConfig,
    inputs: &TrainInputs,
    actors: u32,
    backend: &str,
) -> anyhow::Result<PathBuf> {
    if !(1..=64).contains(&actors) {
        bail!("--actors {actors}: allowed 1 to 64");
    }
    let snapshot = crate::training::snapshot_path(inputs);
    let snapshot = std::path::absolute(&snapshot)
        .with_context(|| format!("resolving {}", snapshot.display()))?;
    let run_id = format!("{}-train", new_run_id(cfg))
        .chars()
        .take(64)
        .collect::<String>();
    let settings = transport_settings(&run_id, inputs, actors)?;
    let dir = cfg.runtime.runs_dir.join(&run_id);
    pepper_shared::rundir::create(&dir, cfg)?;
    let manifest = RunManifest {
        run_id: run_id.clone(),
        actors,
        snapshot: snapshot.clone(),
        model: ModelKind::Snapshot,
        shard: None,
        planning: None,
    };
    manifest.validate().map_err(anyhow::Error::msg)?;
    manifest.write(&dir)?;
    let dir = dir
        .canonicalize()
        .with_context(|| format!("run directory {}", dir.display()))?;
    pepper_shared::telemetry::init(Some(&role_trace(&dir, Role::Coordinator)))?;
    pepper_shared::runtime::init_iceoryx2_logging();
    println!(
        "distributed training {run_id}: {} episodes collected by {actors} actor process{}, \
         learner process trains; run directory {}",
        inputs.train.collect_episodes,
        if actors == 1 { "" } else { "es" },
        dir.display()
    );
    let kind = RunKind::training(backend);
    let opts = SuperviseOptions::current_exe()?;
    supervise(
        cfg,
        &dir,
        &manifest,
        settings,
        &kind,
        &opts,
        |sup, endpoint| drive(sup, endpoint, inputs, actors),
    )?;
    if !snapshot.is_file() {
        bail!(
            "the learner finished without writing {}",
            snapshot.display()
        );
    }
    Ok(snapshot)
}

/// The coordinator's loop: collection rounds until the learner has every episode, then wait for
/// the learner to finish training; Stop. A restarted collector is assigned its missing episodes
/// of the current round at once.
fn drive(
    sup: &mut Supervisor<'_>,
    endpoint: &mut dyn Endpoint,
    inputs: &TrainInputs,
    actors: u32,
) -> anyhow::Result<()> {
    let mut c = Collection::new(inputs.train.collect_episodes as u32, actors);
    loop {
        for role in sup.check()? {
            if let Role::Actor(actor) = role
                && c.learner_ready
            {
                c.reassign(endpoint, actor)?;
            }
        }
        c.maybe_next_round(endpoint)?;
        let msg = endpoint.recv(Duration::from_millis(200))?;
        let Some(msg) = msg else { continue };
        sup.observe(&msg);
        if c.on_message(msg)? {
            endpoint.send(&Message::Stop(Stop {
                reason: StopReason::Finished,
            }))?;
            return Ok(());
        }
    }
}

/// The coordinator's view of a collection: which episodes the learner has, the current round
/// and its epoch.
struct Collection {
    total: u32,
    actors: u32,
    per_actor: usize,
    have: BTreeSet<u32>,
    epoch: u32,
    round: Vec<u32>,
    last_progress: Instant,
    started: Instant,
    collected_reported: bool,
    /// Episodes sent before the learner subscribes would be lost: no round before it is ready.
    learner_ready: bool,
}

impl Collection {
    fn new(total: u32, actors: u32) -> Self {
        Self {
            total,
            actors,
            per_actor: (IN_FLIGHT / actors as usize).max(1),
            have: BTreeSet::new(),
            epoch: 0,
            round: Vec::new(),
            last_progress: Instant::now(),
            started: Instant::now(),
            collected_reported: false,
            learner_ready: false,
        }
    }

    /// The episodes of the current round that `actor` collects and the learner does not have.
    fn share(&self, actor: u32) -> Vec<u32> {
        (self.round.iter().copied())
            .filter(|e| e % self.actors == actor && !self.have.contains(e))
            .collect()
    }

    /// A restarted collector gets its missing episodes of the round at once.
    fn reassign(&mut self, endpoint: &mut dyn Endpoint, actor: u32) -> anyhow::Result<()> {
        self.epoch += 1;
        let agents = self.share(actor);
        tracing::info!(
            actor,
            epoch = self.epoch,
            missing = agents.len(),
            "collector restarted; reassigned"
        );
        endpoint.send(&Message::Assignment(Assignment {
            actor,
            agents,
            epoch: self.epoch,
        }))?;
        Ok(())
    }

    /// A new round once the last one is in (or has stalled for [`ROUND_TIMEOUT`]).
    fn maybe_next_round(&mut self, endpoint: &mut dyn Endpoint) -> anyhow::Result<()> {
        let round_done = self.round.iter().all(|e| self.have.contains(e));
        let stalled = self.last_progress.elapsed() >= ROUND_TIMEOUT;
        if !self.learner_ready || !(round_done || stalled) || self.have.len() as u32 >= self.total {
            return Ok(());
        }
        if stalled && !round_done {
            tracing::warn!(
                epoch = self.epoch,
                missing = self.round.len(),
                "collection round stalled; reassigned"
            );
        }
        self.round = (0..self.total)
            .filter(|e| !self.have.contains(e))
            .take(self.per_actor * self.actors as usize)
            .collect();
        self.epoch += 1;
        for actor in 0..self.actors {
            endpoint.send(&Message::Assignment(Assignment {
                actor,
                agents: self.share(actor),
                epoch: self.epoch,
            }))?;
        }
        self.last_progress = Instant::now();
        Ok(())
    }

    /// One received message; `true` once the learner has finished training.
    fn on_message(&mut self, msg: Incoming) -> anyhow::Result<bool> {
        match msg {
            Incoming::Status(s) if s.role == Role::Learner => match s.event {
                StatusEvent::Ready => {
                    if !self.learner_ready {
                        tracing::info!("learner ready; collection starts");
                    }
                    self.learner_ready = true;
                    self.last_progress = Instant::now();
                }
                StatusEvent::EpisodeDone { agent, .. } => self.on_episode(agent),
                StatusEvent::Finished => return Ok(true),
                StatusEvent::Failed(reason) => bail!("learner failed: {reason}"),
                _ => {}
            },
            Incoming::Status(s) => {
                if let StatusEvent::Failed(reason) = s.event {
                    bail!("{} failed: {reason}", s.role);
                }
            }
            Incoming::Rejected(r) => {
                tracing::error!(channel = ?r.channel, reason = %r.reason, "message rejected");
            }
            _ => {}
        }
        Ok(false)
    }

    /// The learner has episode `agent`.
    fn on_episode(&mut self, agent: u32) {
        if self.have.insert(agent) {
            self.last_progress = Instant::now();
        }
        if self.have.len() as u32 == self.total && !self.collected_reported {
            self.collected_reported = true;
            tracing::info!(
                episodes = self.total,
                seconds = self.started.elapsed().as_secs_f64(),
                "collection complete"
            );
        }
    }
}

/// Opens a role's endpoint of a training run.
fn open_role(dir: &Path, role: Role) -> anyhow::Result<(RoleStart, TrainInputs, TrainEndpoint)> {
    let start = RoleStart::begin(dir, role)?;
    let inputs = TrainInputs::of(&start.cfg);
    let transport = Iceoryx2Transport::new(transport_settings(
        &start.manifest.run_id,
        &inputs,
        start.manifest.actors,
    )?)?;
    let endpoint = start.endpoint(&transport)?;
    Ok((start, inputs, endpoint))
}

/// A training role's endpoint on the run's iceoryx2 transport, as [`learner_main_with`] hands it
/// to its `wrap`.
pub type TrainEndpoint = CancellableEndpoint<Iceoryx2Endpoint>;

fn status(role: Role, event: StatusEvent, counters: Counters) -> Message {
    Message::Status(Status {
        role,
        pid: std::process::id(),
        event,
        counters,
    })
}

/// `pepper __collector`: an actor of a training run ([`pepper_actor::collect::run_collector`]
/// on the run's transport).
pub fn collector_main(args: &TrainRoleArgs) -> anyhow::Result<()> {
    let role = Role::Actor(args.index);
    let (start, inputs, mut endpoint) = open_role(&args.run_dir, role)?;
    tracing::info!(
        actor = args.index,
        restarts = args.restarts,
        pid = std::process::id(),
        "collector started"
    );
    let opts = CollectorOptions {
        actor: args.index,
        heartbeat: start.heartbeat,
        restarts: args.restarts,
    };
    run_collector(&mut endpoint, &inputs, &opts)?;
    if start.cancel.is_cancelled() {
        bail!("interrupted");
    }
    Ok(())
}

/// `pepper __train-learner`: the learner of a training run. Its output goes to the terminal; an
/// error line also goes to `traces/learner.stderr`, where the coordinator reads it.
pub fn learner_main(args: &TrainRoleArgs) -> anyhow::Result<()> {
    learner_main_with(args, |endpoint, _dir| endpoint)
}

/// [`learner_main`] with the learner's endpoint wrapped by `wrap` (given the run directory): a
/// test harness can put a gate in front of the transport.
pub fn learner_main_with<W: Endpoint>(
    args: &TrainRoleArgs,
    wrap: impl FnOnce(TrainEndpoint, &Path) -> W,
) -> anyhow::Result<()> {
    let result = train_learner(args, wrap);
    if let Err(e) = &result {
        let path = role_stderr(&args.run_dir, Role::Learner);
        let line = format!("error: {e:#}\n");
        let written = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .and_then(|mut f| std::io::Write::write_all(&mut f, line.as_bytes()));
        if let Err(w) = written {
            tracing::warn!(error = %w, path = %path.display(), "cannot record the error line");
        }
    }
    result
}

fn train_learner<W: Endpoint>(
    args: &TrainRoleArgs,
    wrap: impl FnOnce(TrainEndpoint, &Path) -> W,
) -> anyhow::Result<()> {
    let dir = &args.run_dir;
    let role = Role::Learner;
    let (start, inputs, endpoint) = open_role(dir, role)?;
    let mut endpoint = wrap(endpoint, dir);
    let device = pepper_actor::model::device(args.backend).map_err(anyhow::Error::msg)?;
    tracing::info!(pid = std::process::id(), "training learner started");
    let mut pulse = Pulse::new(role, start.heartbeat, args.restarts);
    let started = Instant::now();
    let episodes = match gather_episodes(&mut endpoint, &inputs, &mut pulse) {
        Err(pepper_learner::gather::GatherError::Stopped(_)) if start.cancel.is_cancelled() => {
            bail!("interrupted")
        }
        other => other?,
    };
    let collect_s = started.elapsed().as_secs_f64();
    tracing::info!(
        episodes = episodes.len(),
        seconds = collect_s,
        "every episode collected"
    );
    // Both hooks of the training talk to the coordinator through the one endpoint.
    let link = RefCell::new((&mut endpoint, &mut pulse));
    let mut version = 0u64;
    let mut publish = |step: u64, bytes: &[u8], last: bool| -> anyhow::Result<()> {
        version += 1;
        let _span = tracing::info_span!("send", kind = "snapshot").entered();
        let mut link = link.borrow_mut();
        link.0
            .publish_snapshot(&ModelSnapshot::new(version, Arc::<[u8]>::from(bytes)))?;
        tracing::info!(
            version,
            step,
            last,
            bytes = bytes.len(),
            "snapshot published"
        );
        Ok(())
    };
    let mut beat = || {
        let mut link = link.borrow_mut();
        let (endpoint, pulse) = &mut *link;
        if let Err(e) = pulse.due(*endpoint, RoleState::Running) {
            tracing::warn!(error = %e, "cannot send a heartbeat");
        }
    };
    let path = crate::training::run_with(
        &inputs,
        true,
        &device,
        args.backend.name(),
        crate::training::TrainHooks {
            data: Some((episodes, collect_s)),
            on_snapshot: Some(&mut publish),
            resume: false,
            on_beat: Some(&mut beat),
        },
    )?;
    tracing::info!(snapshot = %path.display(), "training finished");
    endpoint.send(&status(role, StatusEvent::Finished, pulse.counters))?;
    // Wait for the coordinator's Stop so the actors can still read the last snapshot.
    loop {
        pulse.due(&mut endpoint, RoleState::Waiting)?;
        if let Some(Incoming::Stop(_)) = endpoint.recv(Duration::from_millis(100))? {
            if start.cancel.is_cancelled() {
                bail!("interrupted");
            }
            pulse.last(&mut endpoint);
            return Ok(());
        }
    }
}
