//! The actor's message loop: wait for the snapshot and an assignment, then run its agents'
//! episodes as their preferences arrive.
//!
//! ```text
//! wait for Snapshot -> build the planning model; wait for Assignment(actor, agents)
//! loop:
//!     drain incoming: Preferences(a, v) keep the highest version per agent; a version above an
//!                     unacknowledged history's episode acknowledges it
//!     pick the next agent (round-robin) holding preferences of version e with e not yet sent
//!         and e < episodes: run episode e, send its history (kept until acknowledged)
//!     nothing to run: block on recv; on timeout resend unacknowledged histories
//!     Stop: last heartbeat (final counters), return
//! ```
//!
//! Episode `e` of an agent starts only when the actor holds preferences version `e` for it, so
//! every agent sees exactly the preferences the learner computed, whatever the timing. While the
//! learner updates one agent, the actor plans for another.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use pepper_shared::config::{AgentSpec, ExperimentConfig};
use pepper_shared::infer::Imagination;
use pepper_shared::protocol::{
    Counters, EpisodeHistory, Heartbeat, Message, ModelSnapshot, Preferences, Role, RoleState,
    Status, StatusEvent,
};
use pepper_shared::transport::{Endpoint, Incoming, TransportError};

use crate::episode::{AgentPlan, EpisodeError, run_episode};

/// Builds the planning model from snapshot bytes.
pub type ModelFactory<'a> =
    dyn Fn(&ModelSnapshot) -> Result<Box<dyn Imagination>, String> + Sync + 'a;

/// Why the actor stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] TransportError),
    /// An episode could not run.
    #[error("episode: {0}")]
    Episode(#[from] EpisodeError),
    /// The snapshot could not be turned into a model.
    #[error("model snapshot: {0}")]
    Model(String),
}

/// Settings of the actor loop.
#[derive(Debug, Clone)]
pub struct ActorOptions {
    /// This actor's index.
    pub actor: u32,
    /// Heartbeat period.
    pub heartbeat: Duration,
    /// An unacknowledged history is sent again after this long.
    pub resend_after: Duration,
    /// Restarts of this actor so far (reported in counters).
    pub restarts: u32,
}

/// How the actor loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ActorOutcome {
    /// Episodes run by this process.
    pub episodes: u64,
    /// Histories sent again because no acknowledgement came.
    pub resends: u64,
    /// Messages rejected.
    pub rejected: u64,
}

struct AgentSlot {
    plan: AgentPlan,
    prefs: Option<Preferences>,
    unacked: Option<(EpisodeHistory, Instant)>,
}

impl AgentSlot {
    /// The episode this agent can run now, if any.
    fn runnable(&self, episodes: u32) -> Option<u32> {
        let v = self.prefs.as_ref()?.version;
        if v >= episodes {
            return None;
        }
        match &self.unacked {
            Some((h, _)) if h.episode >= v => None,
            _ => Some(v),
        }
    }
}

struct Beat {
    pid: u32,
    seq: u64,
    next: Instant,
    period: Duration,
    counters: Counters,
    actor: u32,
}

impl Beat {
    fn due(&mut self, endpoint: &mut dyn Endpoint, state: RoleState) -> Result<(), TransportError> {
        if Instant::now() < self.next {
            return Ok(());
        }
        self.seq += 1;
        endpoint.send(&Message::Heartbeat(Heartbeat {
            role: Role::Actor(self.actor),
            pid: self.pid,
            seq: self.seq,
            state,
            counters: self.counters,
        }))?;
        self.next = Instant::now() + self.period;
        Ok(())
    }

    /// The last heartbeat (state `Stopping`): carries the final counters to the coordinator.
    fn last(&mut self, endpoint: &mut dyn Endpoint) {
        self.next = Instant::now();
        if let Err(e) = self.due(endpoint, RoleState::Stopping) {
            tracing::warn!(error = %e, "cannot send the last heartbeat");
        }
    }
}

/// Runs the actor until a Stop arrives.
pub fn run_actor(
    cfg: &ExperimentConfig,
    endpoint: &mut dyn Endpoint,
    make_model: &ModelFactory<'_>,
    opts: &ActorOptions,
) -> Result<ActorOutcome, ActorError> {
    let specs: BTreeMap<u32, AgentSpec> = cfg.agents().into_iter().map(|s| (s.id, s)).collect();
    let mut outcome = ActorOutcome::default();
    let mut beat = Beat {
        pid: std::process::id(),
        seq: 0,
        next: Instant::now(),
        period: opts.heartbeat,
        counters: Counters {
            restarts: opts.restarts,
            ..Counters::default()
        },
        actor: opts.actor,
    };
    let mut model: Option<Box<dyn Imagination>> = None;
    let mut model_version = 0u64;
    let mut epoch: Option<u32> = None;
    let mut slots: BTreeMap<u32, AgentSlot> = BTreeMap::new();
    // Preferences that arrived before the assignment that names their agent.
    let mut early: BTreeMap<u32, Preferences> = BTreeMap::new();
    let mut cursor = 0usize;
    let mut ready_sent = false;
    loop {
        beat.due(endpoint, RoleState::Running)?;
        // Find work.
        let work = if model.is_some() {
            let ids: Vec<u32> = slots.keys().copied().collect();
            (0..ids.len()).find_map(|k| {
                let id = ids[(cursor + k) % ids.len()];
                slots[&id]
                    .runnable(cfg.agent.episodes)
                    .map(|e| ((cursor + k) % ids.len(), id, e))
            })
        } else {
            None
        };
        let timeout = if work.is_some() {
            Duration::ZERO
        } else {
            opts.heartbeat.min(opts.resend_after)
        };
        let incoming = {
            let _span = tracing::info_span!("receive").entered();
            endpoint.recv(timeout)?
        };
        if let Some(msg) = incoming {
            beat.counters.messages_received += 1;
            match msg {
                Incoming::Snapshot(snap) => {
                    if model.is_none() || snap.version > model_version {
                        let m = make_model(&snap).map_err(ActorError::Model)?;
                        tracing::info!(
                            version = snap.version,
                            bytes = snap.bytes.len(),
                            "model snapshot loaded"
                        );
                        model = Some(m);
                        model_version = snap.version;
                    }
                }
                Incoming::Assignment(a) if a.actor == opts.actor => {
                    if epoch.is_none_or(|e| a.epoch > e) {
                        epoch = Some(a.epoch);
                        let mut next = BTreeMap::new();
                        for id in a.agents {
                            let Some(spec) = specs.get(&id) else { continue };
                            let slot = match slots.remove(&id) {
                                Some(slot) => slot,
                                // Resolved once per assignment, not per episode.
                                None => AgentSlot {
                                    plan: AgentPlan::new(cfg, spec)?,
                                    prefs: early.remove(&id),
                                    unacked: None,
                                },
                            };
                            next.insert(id, slot);
                        }
                        slots = next;
                        tracing::info!(epoch = a.epoch, agents = slots.len(), "assignment");
                    }
                }
                Incoming::Assignment(_) => {}
                Incoming::Preferences(p) => {
                    let agent = p.agent;
                    match slots.get_mut(&agent) {
                        Some(slot) => {
                            if slot
                                .prefs
                                .as_ref()
                                .is_none_or(|old| p.version > old.version)
                            {
                                if let Some((h, _)) = &slot.unacked
                                    && p.version > h.episode
                                {
                                    slot.unacked = None;
                                }
                                slot.prefs = Some(p);
                            } else if slot
                                .prefs
                                .as_ref()
                                .is_some_and(|old| p.version < old.version)
                            {
                                // Older than what this actor already acted on: never applied.
                                tracing::info!(
                                    agent,
                                    version = p.version,
                                    "stale preferences ignored"
                                );
                            }
                        }
                        None => {
                            let keep = early.get(&agent).is_none_or(|old| p.version > old.version);
                            if keep {
                                early.insert(agent, p);
                            }
                        }
                    }
                }
                Incoming::Stop(stop) => {
                    tracing::info!(reason = ?stop.reason, "actor stopping");
                    beat.last(endpoint);
                    return Ok(outcome);
                }
                Incoming::Rejected(r) => {
                    outcome.rejected += 1;
                    beat.counters.messages_rejected += 1;
                    tracing::error!(channel = ?r.channel, reason = %r.reason, "message rejected");
                }
                Incoming::History(_)
                | Incoming::Collected(_)
                | Incoming::Heartbeat(_)
                | Incoming::Status(_) => {}
            }
            if model.is_some() && epoch.is_some() && !ready_sent {
                endpoint.send(&Message::Status(Status {
                    role: Role::Actor(opts.actor),
                    pid: beat.pid,
                    event: StatusEvent::Ready,
                    counters: beat.counters,
                }))?;
                ready_sent = true;
            }
            // Drain everything pending before running an episode.
            continue;
        }
        match (work, model.as_deref()) {
            (Some((pos, id, episode)), Some(m)) => {
                cursor = pos + 1;
                let Some(slot) = slots.get_mut(&id) else {
                    continue;
                };
                let Some(prefs) = slot.prefs.clone() else {
                    continue;
                };
                let history = {
                    let _span = tracing::info_span!("episode", agent = id, episode).entered();
                    let mut tick = || {
                        // Heartbeats keep flowing during long episodes.
                        let _ = beat.due(endpoint, RoleState::Running);
                    };
                    run_episode(&slot.plan, &prefs, m, opts.actor, &mut tick)?
                };
                {
                    let _span = tracing::info_span!("send", kind = "history", agent = id, episode)
                        .entered();
                    endpoint.send(&Message::History(history.clone()))?;
                }
                slot.unacked = Some((history, Instant::now()));
                outcome.episodes += 1;
                beat.counters.episodes_done += 1;
            }
            _ => {
                // Nothing to run: resend histories whose acknowledgement is overdue.
                let now = Instant::now();
                for slot in slots.values_mut() {
                    if let Some((h, sent)) = &mut slot.unacked
                        && now.duration_since(*sent) >= opts.resend_after
                    {
                        tracing::info!(agent = h.agent, episode = h.episode, "resending history");
                        endpoint.send(&Message::History(h.clone()))?;
                        *sent = now;
                        outcome.resends += 1;
                    }
                }
            }
        }
    }
}
