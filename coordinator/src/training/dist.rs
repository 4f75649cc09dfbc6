//! `pepper train <config> --actors N`: world-model training as an actor-learner run over
//! iceoryx2. Actor processes collect the random-policy episodes, a learner process trains on them
//! and publishes a snapshot version at every checkpoint; the final snapshot is frozen and saved
//! where `pepper train` saves it, so runs reuse it.
//!
//! ```text
//! coordinator: <runtime.runs_dir>/<name>-train-<time>-<pid>/ (config.toml, run.json, traces/)
//!   spawn  pepper __train-learner --run-dir DIR          output: the terminal (progress bar)
//!   spawn  pepper __collector --run-dir DIR --index i    output: traces/actor-i.stderr
//!   once the learner reports Ready (its subscriber exists), rounds:
//!           Assignment { actor i, agents = the next <= 16/N missing episode indices, epoch }
//!           until the learner's status reports every index 0..train.collect_episodes
//!           (a round that stalls for ROUND_TIMEOUT is assigned again: lost or rejected
//!           episodes are collected again, duplicates are acknowledged and dropped)
//! actor i:  for each assigned index e: episode e of the training environment (uniform random
//!           actions, rng stream (seed, agent 0, e, Collect)) -> Collected; then follows the
//!           learner's snapshot versions until Stop
//! learner:  episodes in index order -> the same training as `pepper train` -> snapshot
//!           versions 1, 2, ... (every train.log_every updates), the last one = the saved file
//!           -> Status Finished
//! coordinator: Stop; reaps every child; removes the run's shared memory
//! ```
//!
//! Rounds bound the episodes in flight by the history channel's buffer (16 frames), so a slow
//! learner never loses one to the buffer's overflow. The episodes, and so the snapshot, are those
//! of a single-process `pepper train` of the same config, byte for byte, for any N.

use std::collections::BTreeSet;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use pepper_learner::collect::Episode;
use pepper_learner::train::{self, TrainInputs};
use pepper_shared::config::{Backend, ExperimentConfig};
use pepper_shared::protocol::{
    Assignment, CollectedEpisode, Counters, Message, ModelSnapshot, Role, Status, StatusEvent,
    Stop, StopReason,
};
use pepper_shared::rundir::{role_stderr, role_trace};
use pepper_shared::runtime::{Cancel, CancellableEndpoint, ModelKind, RunManifest};
use pepper_shared::transport::iceoryx2::Iceoryx2Transport;
use pepper_shared::transport::{Endpoint, Incoming, MAX_AGENTS, TransportSettings};

use crate::run::new_run_id;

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

/// The message of episode `e` of a collection.
pub fn to_message(e: &Episode, index: u32, actor: u32) -> CollectedEpisode {
    CollectedEpisode {
        index,
        actor,
        obs_len: e.obs_len as u32,
        obs: e.obs.clone(),
        actions: e.actions.clone(),
        categories: e.categories.clone(),
        positions: e.positions.clone(),
        map_changed: e.map_changed.clone(),
    }
}

/// The episode of a (validated) message.
pub fn from_message(c: CollectedEpisode) -> Episode {
    Episode {
        obs_len: c.obs_len as usize,
        obs: c.obs,
        actions: c.actions,
        categories: c.categories,
        positions: c.positions,
        map_changed: c.map_changed,
    }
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
    let transport = Iceoryx2Transport::new(settings)?;
    transport.cleanup_stale()?;
    let cancel = match Cancel::on_signals() {
        Ok(c) => {
            c.reset();
            c
        }
        Err(e) => {
            tracing::warn!(error = %e, "no signal handling");
            Cancel::new()
        }
    };
    let mut endpoint = transport.open(Role::Coordinator)?;
    let opts = crate::supervise::SuperviseOptions::current_exe()?;
    let program = opts.program;
    let mut children: Vec<(Role, Child)> = Vec::new();
    let result = (|| -> anyhow::Result<()> {
        children.push((
            Role::Learner,
            spawn(&program, &dir, Role::Learner, backend)?,
        ));
        for i in 0..actors {
            children.push((
                Role::Actor(i),
                spawn(&program, &dir, Role::Actor(i), backend)?,
            ));
        }
        drive(&mut endpoint, inputs, actors, &mut children, &cancel)
    })();
    let reason = match &result {
        Ok(()) => StopReason::Finished,
        Err(_) if cancel.is_cancelled() => StopReason::Interrupted,
        Err(e) => StopReason::Failed(format!("{e:#}").chars().take(512).collect()),
    };
    if let Err(e) = endpoint.send(&Message::Stop(Stop { reason })) {
        tracing::warn!(error = %e, "cannot send stop");
    }
    let reaped = reap(&mut children, opts.stop_timeout);
    drop(endpoint);
    transport.cleanup_stale()?;
    if !transport.remove_run_residue()? {
        tracing::warn!("the run's iceoryx2 nodes could not all be removed");
    }
    result?;
    reaped?;
    if !snapshot.is_file() {
        bail!(
            "the learner finished without writing {}",
            snapshot.display()
        );
    }
    Ok(snapshot)
}

/// Starts one child process of the training run.
fn spawn(program: &Path, dir: &Path, role: Role, backend: &str) -> anyhow::Result<Child> {
    let mut cmd = Command::new(program);
    match role {
        Role::Learner => {
            // The learner's progress bar and quality report go to the terminal.
            cmd.arg("__train-learner")
                .args(["--backend", backend])
                .stdout(Stdio::inherit())
                .stderr(Stdio::inherit());
        }
        Role::Actor(i) => {
            let path = role_stderr(dir, role);
            let log = std::fs::File::create(&path)
                .with_context(|| format!("creating {}", path.display()))?;
            let log2 = log.try_clone().context("duplicating a log file")?;
            cmd.args(["__collector", "--index", &i.to_string()])
                .stdout(Stdio::from(log))
                .stderr(Stdio::from(log2));
        }
        Role::Coordinator => bail!("the coordinator is not a child"),
    }
    let child = cmd
        .arg("--run-dir")
        .arg(dir)
        .stdin(Stdio::null())
        // Own process group: a terminal's Ctrl-C reaches only the coordinator.
        .process_group(0)
        .spawn()
        .with_context(|| format!("starting {role} ({})", program.display()))?;
    tracing::info!(%role, pid = child.id(), "spawned");
    Ok(child)
}

/// The coordinator's loop: collection rounds until the learner has every episode, then wait for
/// the learner to finish training.
fn drive(
    endpoint: &mut dyn Endpoint,
    inputs: &TrainInputs,
    actors: u32,
    children: &mut [(Role, Child)],
    cancel: &Cancel,
) -> anyhow::Result<()> {
    let total = inputs.train.collect_episodes as u32;
    let per_actor = (IN_FLIGHT / actors as usize).max(1);
    let mut have: BTreeSet<u32> = BTreeSet::new();
    let mut epoch = 0u32;
    let mut round: Vec<u32> = Vec::new();
    let mut last_progress = Instant::now();
    let started = Instant::now();
    let mut collected_reported = false;
    // Episodes sent before the learner subscribes would be lost: no round before it is ready.
    let mut learner_ready = false;
    loop {
        if cancel.is_cancelled() {
            bail!("interrupted");
        }
        for (role, child) in children.iter_mut() {
            if let Some(status) = child.try_wait().context("waiting for a child")? {
                if *role == Role::Learner && status.success() {
                    continue;
                }
                bail!("{role} exited early ({status})");
            }
        }
        // A new round once the last one is in (or has stalled).
        let round_done = round.iter().all(|e| have.contains(e));
        let stalled = last_progress.elapsed() >= ROUND_TIMEOUT;
        if learner_ready && (round_done || stalled) && (have.len() as u32) < total {
            if stalled && !round_done {
                tracing::warn!(
                    epoch,
                    missing = round.len(),
                    "collection round stalled; reassigned"
                );
            }
            let missing: Vec<u32> = (0..total).filter(|e| !have.contains(e)).collect();
            round = missing
                .into_iter()
                .take(per_actor * actors as usize)
                .collect();
            epoch += 1;
            for actor in 0..actors {
                let agents: Vec<u32> = round
                    .iter()
                    .copied()
                    .filter(|e| e % actors == actor)
                    .collect();
                endpoint.send(&Message::Assignment(Assignment {
                    actor,
                    agents,
                    epoch,
                }))?;
            }
            last_progress = Instant::now();
        }
        let msg = endpoint.recv(Duration::from_millis(200))?;
        let Some(msg) = msg else { continue };
        match msg {
            Incoming::Status(s) if s.role == Role::Learner => match s.event {
                StatusEvent::Ready => {
                    if !learner_ready {
                        tracing::info!("learner ready; collection starts");
                    }
                    learner_ready = true;
                    last_progress = Instant::now();
                }
                StatusEvent::EpisodeDone { agent, .. } => {
                    if have.insert(agent) {
                        last_progress = Instant::now();
                    }
                    if have.len() as u32 == total && !collected_reported {
                        collected_reported = true;
                        tracing::info!(
                            episodes = total,
                            seconds = started.elapsed().as_secs_f64(),
                            "collection complete"
                        );
                    }
                }
                StatusEvent::Finished => return Ok(()),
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
    }
}

/// Waits up to `timeout` for every child, then kills what is left; reaps them all.
fn reap(children: &mut Vec<(Role, Child)>, timeout: Duration) -> anyhow::Result<()> {
    let until = Instant::now() + timeout;
    let mut failed = Vec::new();
    for (role, child) in children.iter_mut() {
        loop {
            match child.try_wait() {
                Ok(Some(status)) => {
                    if !status.success() {
                        failed.push(format!("{role} exited with {status}"));
                    }
                    break;
                }
                Ok(None) if Instant::now() < until => std::thread::sleep(Duration::from_millis(10)),
                _ => {
                    let _ = child.kill();
                    let _ = child.wait();
                    failed.push(format!("{role} did not stop and was killed"));
                    break;
                }
            }
        }
    }
    children.clear();
    if failed.is_empty() {
        Ok(())
    } else {
        bail!("{}", failed.join("; "))
    }
}

/// Opens a role's endpoint of a training run.
fn open_role(
    dir: &Path,
    role: Role,
) -> anyhow::Result<(
    ExperimentConfig,
    TrainInputs,
    CancellableEndpoint<impl Endpoint>,
    Cancel,
)> {
    let start = pepper_shared::runtime::RoleStart::begin(dir, role)?;
    let inputs = crate::training::train_inputs(&start.cfg);
    let transport = Iceoryx2Transport::new(transport_settings(
        &start.manifest.run_id,
        &inputs,
        start.manifest.actors,
    )?)?;
    let endpoint = start.endpoint(&transport)?;
    Ok((start.cfg, inputs, endpoint, start.cancel))
}

fn status(role: Role, event: StatusEvent, counters: Counters) -> Message {
    Message::Status(Status {
        role,
        pid: std::process::id(),
        event,
        counters,
    })
}

/// `pepper __collector`: an actor of a training run.
pub fn collector_main(args: &TrainRoleArgs) -> anyhow::Result<()> {
    let dir = &args.run_dir;
    let role = Role::Actor(args.index);
    let (_cfg, inputs, mut endpoint, cancel) = open_role(dir, role)?;
    tracing::info!(
        actor = args.index,
        pid = std::process::id(),
        "collector started"
    );
    let mut counters = Counters::default();
    let mut epoch = 0u32;
    let mut snapshots = 0u64;
    loop {
        let Some(msg) = endpoint.recv(Duration::from_millis(500))? else {
            continue;
        };
        counters.messages_received += 1;
        match msg {
            Incoming::Assignment(a) if a.actor == args.index && a.epoch > epoch => {
                epoch = a.epoch;
                for &index in &a.agents {
                    let _span = tracing::info_span!("episode", index).entered();
                    let ep = train::training_episode(&inputs, u64::from(index))?;
                    let _send = tracing::info_span!("send", kind = "collected").entered();
                    endpoint.send(&Message::Collected(to_message(&ep, index, args.index)))?;
                    counters.episodes_done += 1;
                }
                tracing::info!(epoch, episodes = a.agents.len(), "round collected");
            }
            Incoming::Snapshot(s) => {
                snapshots += 1;
                tracing::info!(
                    version = s.version,
                    bytes = s.bytes.len(),
                    "model snapshot received"
                );
            }
            Incoming::Stop(stop) => {
                tracing::info!(
                    reason = ?stop.reason,
                    episodes = counters.episodes_done,
                    snapshots,
                    "collector stopping"
                );
                if cancel.is_cancelled() {
                    bail!("interrupted");
                }
                return Ok(());
            }
            Incoming::Rejected(r) => {
                counters.messages_rejected += 1;
                tracing::error!(channel = ?r.channel, reason = %r.reason, "message rejected");
            }
            _ => {}
        }
    }
}

/// `pepper __train-learner`: the learner of a training run.
pub fn learner_main(args: &TrainRoleArgs) -> anyhow::Result<()> {
    let dir = &args.run_dir;
    let role = Role::Learner;
    let (_cfg, inputs, mut endpoint, cancel) = open_role(dir, role)?;
    let device = pepper_actor::model::device(args.backend).map_err(anyhow::Error::msg)?;
    tracing::info!(pid = std::process::id(), "training learner started");
    // Its subscriber exists now: the coordinator starts the collection rounds.
    endpoint.send(&status(role, StatusEvent::Ready, Counters::default()))?;
    let total = inputs.train.collect_episodes;
    let obs_len = pepper_shared::model::input_dims(&inputs.env, &inputs.model)?.obs_len();
    let mut slots: Vec<Option<Episode>> = vec![None; total];
    let mut have = 0usize;
    let mut counters = Counters::default();
    let started = Instant::now();
    while have < total {
        let Some(msg) = endpoint.recv(Duration::from_millis(500))? else {
            continue;
        };
        match msg {
            Incoming::Collected(c) => {
                let index = c.index as usize;
                let expected = inputs.train.episode_len;
                if c.actions.len() != expected || c.obs_len as usize != obs_len {
                    counters.messages_rejected += 1;
                    tracing::error!(
                        index,
                        actions = c.actions.len(),
                        expected,
                        obs_len = c.obs_len,
                        expected_obs_len = obs_len,
                        "collected episode rejected: wrong shape"
                    );
                    continue;
                }
                counters.messages_received += 1;
                if slots[index].is_none() {
                    slots[index] = Some(from_message(c));
                    have += 1;
                    counters.episodes_done += 1;
                } else {
                    tracing::info!(index, "duplicate collected episode, acknowledged again");
                }
                endpoint.send(&status(
                    role,
                    StatusEvent::EpisodeDone {
                        agent: index as u32,
                        episode: 0,
                    },
                    counters,
                ))?;
            }
            Incoming::Stop(stop) => {
                if cancel.is_cancelled() {
                    bail!("interrupted");
                }
                bail!("stopped before training: {:?}", stop.reason);
            }
            Incoming::Rejected(r) => {
                counters.messages_rejected += 1;
                tracing::error!(channel = ?r.channel, reason = %r.reason, "message rejected");
            }
            _ => {}
        }
    }
    let collect_s = started.elapsed().as_secs_f64();
    tracing::info!(
        episodes = total,
        seconds = collect_s,
        "every episode collected"
    );
    let episodes: Vec<Episode> = slots.into_iter().flatten().collect();
    let mut version = 0u64;
    let mut publish = |step: u64, bytes: &[u8], last: bool| -> anyhow::Result<()> {
        version += 1;
        let _span = tracing::info_span!("send", kind = "snapshot").entered();
        endpoint.publish_snapshot(&ModelSnapshot::new(version, Arc::<[u8]>::from(bytes)))?;
        tracing::info!(
            version,
            step,
            last,
            bytes = bytes.len(),
            "snapshot published"
        );
        Ok(())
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
        },
    )?;
    tracing::info!(snapshot = %path.display(), "training finished");
    endpoint.send(&status(role, StatusEvent::Finished, counters))?;
    // Wait for the coordinator's Stop so the actors can still read the last snapshot.
    loop {
        if let Some(Incoming::Stop(_)) = endpoint.recv(Duration::from_millis(500))? {
            if cancel.is_cancelled() {
                bail!("interrupted");
            }
            return Ok(());
        }
    }
}
