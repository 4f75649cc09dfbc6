//! Message types shared by every Pepper process, their validation, and the service names.
//!
//! # Messages and who sends them
//! ```text
//! learner     --ModelSnapshot (bytes + SnapshotHeader; latest value)-->  actors
//! learner     --Preferences (per agent; latest value per agent)------->  actors
//! actor       --EpisodeHistory---------------------------------------->  learner
//! learner/actor --Heartbeat, Status---------------------------------->  coordinator
//! coordinator --Assignment, Stop------------------------------------->  learner, actors
//! ```
//! Every message carries [`PROTOCOL_VERSION`]: the snapshot in its [`SnapshotHeader`], every other
//! message in the envelope written by [`crate::wire`], which is checked before the body is decoded.
//! The learner's broadcast of preferences version `e + 1` for agent `a` is the acknowledgement of
//! the history of `(a, e)`; there is no separate acknowledgement message.
//!
//! A received message is applied only after [`Message::validate`] (or, for a snapshot,
//! [`crate::wire::open_snapshot`]) accepted it: known agent and actor ids, finite numbers,
//! consistent lengths.

use std::collections::HashSet;
use std::fmt;
use std::sync::Arc;

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

/// Version of the message protocol; bumped on any change of a message's layout or meaning.
pub const PROTOCOL_VERSION: u32 = 1;

/// `Preferences::kind` of reward-category preferences (`C`, one row of categories).
pub const PREF_KIND_REWARD: u8 = 0;
/// `Preferences::kind` of latent-state preferences (`D`, variables x classes).
pub const PREF_KIND_STATE: u8 = 1;

/// Why a message was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtocolError {
    /// The message was written by another protocol version.
    #[error("protocol version {found}, expected {expected}")]
    Version {
        /// Version found in the message.
        found: u32,
        /// [`PROTOCOL_VERSION`].
        expected: u32,
    },
    /// The agent id is not one of the run's agents.
    #[error("unknown agent {agent} (the run has {agents} agents)")]
    UnknownAgent {
        /// Offending id.
        agent: u32,
        /// Number of agents in the run (valid ids are `0..agents`).
        agents: u32,
    },
    /// The actor id is not one of the run's actors.
    #[error("unknown actor {actor} (the run has {actors} actors)")]
    UnknownActor {
        /// Offending id.
        actor: u32,
        /// Number of actors in the run (valid ids are `0..actors`).
        actors: u32,
    },
    /// A float field holds NaN or an infinity.
    #[error("non-finite number in `{field}`")]
    NonFinite {
        /// Path of the field, e.g. `steps[3].efe`.
        field: String,
    },
    /// Two lengths that must agree do not.
    #[error("length mismatch in `{field}`: expected {expected}, found {found}")]
    LengthMismatch {
        /// Path of the field.
        field: String,
        /// Length implied by the rest of the message.
        expected: u64,
        /// Length found.
        found: u64,
    },
    /// A value outside its allowed range (kind byte, non-positive concentration, duplicate id...).
    #[error("invalid `{field}`: {reason}")]
    Invalid {
        /// Path of the field.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// A snapshot's checksum does not match its bytes.
    #[error("snapshot checksum mismatch: header {expected:#010x}, bytes {found:#010x}")]
    Checksum {
        /// Checksum in the header.
        expected: u32,
        /// Checksum of the received bytes.
        found: u32,
    },
}

fn non_finite(field: impl Into<String>) -> ProtocolError {
    ProtocolError::NonFinite {
        field: field.into(),
    }
}

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> ProtocolError {
    ProtocolError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

/// Fails with [`ProtocolError::NonFinite`] naming `field` if any value is NaN or infinite.
fn check_finite(field: &str, values: &[f32]) -> Result<(), ProtocolError> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(non_finite(format!("{field}[{i}]"))),
    }
}

/// The ids a process accepts: agents `0..agents` and actors `0..actors` of the run.
///
/// "Unknown" means "not part of this run", not "not assigned to me": filtering broadcasts to
/// one's own agents is the receiving role's business.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct KnownIds {
    /// Number of agents in the run.
    pub agents: u32,
    /// Number of actor processes in the run.
    pub actors: u32,
}

impl KnownIds {
    /// Ids for a run of `agents` agents on `actors` actors.
    pub fn new(agents: u32, actors: u32) -> Self {
        Self { agents, actors }
    }

    /// Accepts `agent` if it is one of the run's agents.
    pub fn check_agent(&self, agent: u32) -> Result<(), ProtocolError> {
        if agent < self.agents {
            Ok(())
        } else {
            Err(ProtocolError::UnknownAgent {
                agent,
                agents: self.agents,
            })
        }
    }

    /// Accepts `actor` if it is one of the run's actors.
    pub fn check_actor(&self, actor: u32) -> Result<(), ProtocolError> {
        if actor < self.actors {
            Ok(())
        } else {
            Err(ProtocolError::UnknownActor {
                actor,
                actors: self.actors,
            })
        }
    }

    /// Accepts `role` if it names a known actor (the learner and coordinator are always known).
    pub fn check_role(&self, role: Role) -> Result<(), ProtocolError> {
        match role {
            Role::Actor(id) => self.check_actor(id),
            Role::Coordinator | Role::Learner => Ok(()),
        }
    }
}

/// A process's role in the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Role {
    /// Launches and supervises the other processes.
    Coordinator,
    /// Owns the world model and every agent's preferences.
    Learner,
    /// Runs environments and plans; the id is the actor's index.
    Actor(u32),
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Role::Coordinator => f.write_str("coordinator"),
            Role::Learner => f.write_str("learner"),
            Role::Actor(id) => write!(f, "actor-{id}"),
        }
    }
}

/// Fixed-size header sent with every model snapshot (the iceoryx2 user header of the `model`
/// service). The snapshot bytes themselves are the payload slice.
///
/// `checksum` is the CRC-32 (IEEE) of the bytes; see [`crate::wire::snapshot_header`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("PepperSnapshotHeader")]
#[repr(C)]
pub struct SnapshotHeader {
    /// [`PROTOCOL_VERSION`] of the sender.
    pub protocol: u32,
    /// CRC-32 of the snapshot bytes.
    pub checksum: u32,
    /// Snapshot version (monotonic per learner run).
    pub version: u64,
    /// Number of snapshot bytes.
    pub len: u64,
}

/// A model snapshot: the serialized world-model weights and their version.
///
/// The bytes are shared (`Arc`) so that the in-process transport hands the same buffer to every
/// actor; the iceoryx2 transport copies them out of shared memory once per receiver.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelSnapshot {
    /// Snapshot version.
    pub version: u64,
    /// Serialized weights (format owned by `crate::model`).
    pub bytes: Arc<[u8]>,
}

impl ModelSnapshot {
    /// A snapshot of `bytes` with `version`.
    pub fn new(version: u64, bytes: impl Into<Arc<[u8]>>) -> Self {
        Self {
            version,
            bytes: bytes.into(),
        }
    }
}

/// One agent's preference concentrations, broadcast by the learner.
///
/// `version` is the episode these concentrations are for: the actor starts episode `e` of an
/// agent only when it holds version `e`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Preferences {
    /// Agent id.
    pub agent: u32,
    /// Episode these preferences are for.
    pub version: u32,
    /// [`PREF_KIND_REWARD`] or [`PREF_KIND_STATE`].
    pub kind: u8,
    /// Rows of the concentration matrix (1 for reward preferences, V for state preferences).
    pub rows: u32,
    /// Columns (C reward categories, or K classes).
    pub cols: u32,
    /// Dirichlet concentrations, row-major `[rows * cols]`, each finite and > 0.
    pub concentrations: Vec<f32>,
}

impl Preferences {
    /// Checks ids, kind, `rows * cols == concentrations.len()` and that every concentration is
    /// finite and positive.
    pub fn validate(&self, ids: &KnownIds) -> Result<(), ProtocolError> {
        ids.check_agent(self.agent)?;
        match self.kind {
            PREF_KIND_REWARD => {
                if self.rows != 1 {
                    return Err(invalid(
                        "rows",
                        format!("reward preferences have 1 row, got {}", self.rows),
                    ));
                }
            }
            PREF_KIND_STATE => {}
            k => return Err(invalid("kind", format!("{k} (allowed 0 reward, 1 state)"))),
        }
        if self.rows == 0 || self.cols == 0 {
            return Err(invalid("rows/cols", "empty concentration matrix"));
        }
        let expected = u64::from(self.rows) * u64::from(self.cols);
        if expected != self.concentrations.len() as u64 {
            return Err(ProtocolError::LengthMismatch {
                field: "concentrations".into(),
                expected,
                found: self.concentrations.len() as u64,
            });
        }
        check_finite("concentrations", &self.concentrations)?;
        if let Some(i) = self.concentrations.iter().position(|&c| c <= 0.0) {
            return Err(invalid(
                format!("concentrations[{i}]"),
                "Dirichlet concentrations must be > 0",
            ));
        }
        Ok(())
    }
}

/// What an actor recorded at one step of an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// Action taken.
    pub action: u8,
    /// Position after the step (FrozenLake (col, row); TileWorld (x, z) in tile units).
    pub position: [f32; 2],
    /// Category of the tile under the agent (the "reward" observation).
    pub category: u8,
    /// The map was replaced at this step.
    pub map_changed: bool,
    /// Prior sample s ~ p(s|h), class index per latent variable `[V]`.
    pub prior_sample: Vec<u16>,
    /// Posterior sample s ~ q(s|h,o) `[V]`.
    pub post_sample: Vec<u16>,
    /// Prior probabilities `[V * K]`, when state preferences learn from probabilities.
    pub prior_probs: Option<Vec<f32>>,
    /// TileWorld share of pixels per colour (red, green, grey wall).
    pub colour_shares: Option<[f32; 3]>,
    /// Means of the four EFE terms of the chosen plan (state info gain, parameter info gain,
    /// reward preferences, state preferences).
    pub efe: [f32; 4],
}

/// Per-episode totals reported with a history.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Sum of the environment's task reward (metrics only).
    pub task_reward: f32,
    /// Number of planner decisions.
    pub decisions: u32,
    /// Wall time spent planning, milliseconds.
    pub planning_ms: f64,
}

/// One finished episode of one agent, sent by an actor to the learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeHistory {
    /// Agent id.
    pub agent: u32,
    /// Episode index (the preferences version it was run with).
    pub episode: u32,
    /// Actor that ran it.
    pub actor: u32,
    /// Steps in order.
    pub steps: Vec<StepRecord>,
    /// Totals.
    pub summary: EpisodeSummary,
}

impl EpisodeHistory {
    /// Checks ids, that all numbers are finite, that every step has the same number of latent
    /// variables V (prior and posterior samples), and that `prior_probs`, where present, has the
    /// same length `V * K` on every step with K >= 1.
    pub fn validate(&self, ids: &KnownIds) -> Result<(), ProtocolError> {
        ids.check_agent(self.agent)?;
        ids.check_actor(self.actor)?;
        let mut vars: Option<usize> = None;
        let mut probs_len: Option<usize> = None;
        for (t, step) in self.steps.iter().enumerate() {
            check_finite(&format!("steps[{t}].position"), &step.position)?;
            check_finite(&format!("steps[{t}].efe"), &step.efe)?;
            if let Some(shares) = &step.colour_shares {
                check_finite(&format!("steps[{t}].colour_shares"), shares)?;
            }
            let v = *vars.get_or_insert(step.prior_sample.len());
            for (name, len) in [
                ("prior_sample", step.prior_sample.len()),
                ("post_sample", step.post_sample.len()),
            ] {
                if len != v {
                    return Err(ProtocolError::LengthMismatch {
                        field: format!("steps[{t}].{name}"),
                        expected: v as u64,
                        found: len as u64,
                    });
                }
            }
            if let Some(probs) = &step.prior_probs {
                let field = format!("steps[{t}].prior_probs");
                check_finite(&field, probs)?;
                let expected = *probs_len.get_or_insert(probs.len());
                if probs.len() != expected {
                    return Err(ProtocolError::LengthMismatch {
                        field,
                        expected: expected as u64,
                        found: probs.len() as u64,
                    });
                }
                if v == 0 || probs.is_empty() || probs.len() % v != 0 {
                    return Err(invalid(
                        field,
                        format!("length {} is not V * K with V = {v}", probs.len()),
                    ));
                }
            }
        }
        if !self.summary.task_reward.is_finite() {
            return Err(non_finite("summary.task_reward"));
        }
        if !self.summary.planning_ms.is_finite() {
            return Err(non_finite("summary.planning_ms"));
        }
        Ok(())
    }
}

/// The coordinator's assignment of agents to an actor. A higher `epoch` supersedes a lower one.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Assignment {
    /// Actor id.
    pub actor: u32,
    /// Agents this actor runs, interleaved.
    pub agents: Vec<u32>,
    /// Assignment epoch (incremented on every reassignment, e.g. after a restart).
    pub epoch: u32,
}

impl Assignment {
    /// Checks the actor and agent ids and that no agent is listed twice.
    pub fn validate(&self, ids: &KnownIds) -> Result<(), ProtocolError> {
        ids.check_actor(self.actor)?;
        let mut seen = HashSet::with_capacity(self.agents.len());
        for &a in &self.agents {
            ids.check_agent(a)?;
            if !seen.insert(a) {
                return Err(invalid("agents", format!("agent {a} listed twice")));
            }
        }
        Ok(())
    }
}

/// Why the coordinator stops the run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum StopReason {
    /// All agents finished.
    Finished,
    /// The user interrupted the run.
    Interrupted,
    /// A failure the run cannot recover from.
    Failed(String),
}

/// The coordinator asks every process to stop.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Stop {
    /// Why.
    pub reason: StopReason,
}

/// What a process is doing, as reported in its heartbeat.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RoleState {
    /// Setting up (loading the model, opening services).
    Starting,
    /// Waiting for input (snapshot, preferences, assignment, histories).
    Waiting,
    /// Doing work.
    Running,
    /// Shutting down.
    Stopping,
}

/// Cumulative counters a process reports; the latest value supersedes older ones, so losing a
/// report loses nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Counters {
    /// Episodes finished (actor) or applied (learner).
    pub episodes_done: u64,
    /// Messages received and accepted.
    pub messages_received: u64,
    /// Messages refused (undecodable, wrong version, invalid).
    pub messages_rejected: u64,
    /// Times this role was restarted (as known to the process).
    pub restarts: u32,
}

/// Periodic liveness report to the coordinator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Heartbeat {
    /// Sender.
    pub role: Role,
    /// Sender's process id.
    pub pid: u32,
    /// Sequence number, incremented per heartbeat.
    pub seq: u64,
    /// What the sender is doing.
    pub state: RoleState,
    /// Cumulative counters.
    pub counters: Counters,
}

/// A noteworthy event reported to the coordinator.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum StatusEvent {
    /// The process is up and has opened its services.
    Ready,
    /// An episode was finished (actor) or its history applied (learner).
    EpisodeDone {
        /// Agent id.
        agent: u32,
        /// Episode index.
        episode: u32,
    },
    /// An agent ran all its episodes.
    AgentFinished {
        /// Agent id.
        agent: u32,
    },
    /// The process finished all its work.
    Finished,
    /// The process hit an error it cannot recover from.
    Failed(String),
}

/// Progress report to the coordinator.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Status {
    /// Sender.
    pub role: Role,
    /// Sender's process id.
    pub pid: u32,
    /// What happened.
    pub event: StatusEvent,
    /// Cumulative counters.
    pub counters: Counters,
}

impl Status {
    /// Checks the sender role and the agent id of an episode/agent event.
    pub fn validate(&self, ids: &KnownIds) -> Result<(), ProtocolError> {
        ids.check_role(self.role)?;
        match &self.event {
            StatusEvent::EpisodeDone { agent, .. } | StatusEvent::AgentFinished { agent } => {
                ids.check_agent(*agent)
            }
            StatusEvent::Ready | StatusEvent::Finished | StatusEvent::Failed(_) => Ok(()),
        }
    }
}

/// Every message except the model snapshot (which travels as raw bytes with a [`SnapshotHeader`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Message {
    /// learner -> actors.
    Preferences(Preferences),
    /// actor -> learner.
    History(EpisodeHistory),
    /// coordinator -> actors (and the learner, which may ignore it).
    Assignment(Assignment),
    /// coordinator -> all.
    Stop(Stop),
    /// learner/actor -> coordinator.
    Heartbeat(Heartbeat),
    /// learner/actor -> coordinator.
    Status(Status),
}

impl Message {
    /// Checks the message against the run's ids; see each type's `validate`.
    pub fn validate(&self, ids: &KnownIds) -> Result<(), ProtocolError> {
        match self {
            Message::Preferences(p) => p.validate(ids),
            Message::History(h) => h.validate(ids),
            Message::Assignment(a) => a.validate(ids),
            Message::Stop(_) => Ok(()),
            Message::Heartbeat(h) => ids.check_role(h.role),
            Message::Status(s) => s.validate(ids),
        }
    }

    /// The channel this message travels on.
    pub fn channel(&self) -> Channel {
        match self {
            Message::Preferences(_) => Channel::Prefs,
            Message::History(_) => Channel::History,
            Message::Assignment(_) | Message::Stop(_) => Channel::Control,
            Message::Heartbeat(_) | Message::Status(_) => Channel::Status,
        }
    }

    /// Short name of the message kind, for logs.
    pub fn kind(&self) -> &'static str {
        match self {
            Message::Preferences(_) => "preferences",
            Message::History(_) => "history",
            Message::Assignment(_) => "assignment",
            Message::Stop(_) => "stop",
            Message::Heartbeat(_) => "heartbeat",
            Message::Status(_) => "status",
        }
    }
}

/// A publish-subscribe channel of the run (one iceoryx2 pub/sub service plus its event service).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Channel {
    /// Model snapshots, learner -> actors, latest value.
    Model,
    /// Preferences, learner -> actors.
    Prefs,
    /// Episode histories, actors -> learner.
    History,
    /// Assignments and stop, coordinator -> all.
    Control,
    /// Heartbeats and status, all -> coordinator.
    Status,
}

impl Channel {
    /// All channels.
    pub const ALL: [Channel; 5] = [
        Channel::Model,
        Channel::Prefs,
        Channel::History,
        Channel::Control,
        Channel::Status,
    ];

    /// The last path component of the channel's service name.
    pub fn as_str(self) -> &'static str {
        match self {
            Channel::Model => "model",
            Channel::Prefs => "prefs",
            Channel::History => "history",
            Channel::Control => "control",
            Channel::Status => "status",
        }
    }

    /// Whether `role` publishes on this channel.
    pub fn published_by(self, role: Role) -> bool {
        matches!(
            (self, role),
            (Channel::Model | Channel::Prefs, Role::Learner)
                | (Channel::History, Role::Actor(_))
                | (Channel::Control, Role::Coordinator)
                | (Channel::Status, Role::Learner | Role::Actor(_))
        )
    }

    /// Whether `role` subscribes to this channel.
    pub fn subscribed_by(self, role: Role) -> bool {
        matches!(
            (self, role),
            (Channel::Model | Channel::Prefs, Role::Actor(_))
                | (Channel::History, Role::Learner)
                | (Channel::Control, Role::Learner | Role::Actor(_))
                | (Channel::Status, Role::Coordinator)
        )
    }
}

impl fmt::Display for Channel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Checks that a run id can name services and shared-memory files: 1 to 64 characters of
/// `[A-Za-z0-9_-]`.
pub fn validate_run_id(run_id: &str) -> Result<(), ProtocolError> {
    let ok_len = (1..=64).contains(&run_id.len());
    let ok_chars = run_id
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok_len && ok_chars {
        Ok(())
    } else {
        Err(invalid(
            "run_id",
            format!("{run_id:?}: 1 to 64 characters of [A-Za-z0-9_-]"),
        ))
    }
}

/// Name of a channel's publish-subscribe service: `pepper/<run_id>/<channel>`.
pub fn service_name(run_id: &str, channel: Channel) -> String {
    format!("pepper/{run_id}/{channel}")
}

/// Name of the event service paired with a channel: `pepper/<run_id>/<channel>/event`.
pub fn event_service_name(run_id: &str, channel: Channel) -> String {
    format!("pepper/{run_id}/{channel}/event")
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn ids() -> KnownIds {
        KnownIds::new(4, 2)
    }

    fn prefs() -> Preferences {
        Preferences {
            agent: 1,
            version: 3,
            kind: PREF_KIND_STATE,
            rows: 2,
            cols: 3,
            concentrations: vec![1.0; 6],
        }
    }

    fn step(v: usize, k: usize) -> StepRecord {
        StepRecord {
            action: 2,
            position: [1.0, 2.0],
            category: 1,
            map_changed: false,
            prior_sample: vec![0; v],
            post_sample: vec![1; v],
            prior_probs: Some(vec![1.0 / k as f32; v * k]),
            colour_shares: Some([0.2, 0.3, 0.5]),
            efe: [0.1, 0.2, 0.3, 0.4],
        }
    }

    fn history() -> EpisodeHistory {
        EpisodeHistory {
            agent: 0,
            episode: 5,
            actor: 1,
            steps: vec![step(3, 4), step(3, 4)],
            summary: EpisodeSummary {
                task_reward: 1.0,
                decisions: 2,
                planning_ms: 3.5,
            },
        }
    }

    #[test]
    fn valid_messages_pass() {
        prefs().validate(&ids()).unwrap();
        history().validate(&ids()).unwrap();
        Assignment {
            actor: 1,
            agents: vec![0, 3],
            epoch: 0,
        }
        .validate(&ids())
        .unwrap();
        Message::Stop(Stop {
            reason: StopReason::Finished,
        })
        .validate(&ids())
        .unwrap();
    }

    #[test]
    fn preferences_rejections() {
        let mut p = prefs();
        p.agent = 4;
        assert_eq!(
            p.validate(&ids()),
            Err(ProtocolError::UnknownAgent {
                agent: 4,
                agents: 4
            })
        );
        let mut p = prefs();
        p.concentrations.pop();
        assert!(matches!(
            p.validate(&ids()),
            Err(ProtocolError::LengthMismatch {
                expected: 6,
                found: 5,
                ..
            })
        ));
        let mut p = prefs();
        p.concentrations[2] = f32::NAN;
        assert!(
            matches!(p.validate(&ids()), Err(ProtocolError::NonFinite { field }) if field == "concentrations[2]")
        );
        let mut p = prefs();
        p.concentrations[0] = f32::INFINITY;
        assert!(matches!(
            p.validate(&ids()),
            Err(ProtocolError::NonFinite { .. })
        ));
        let mut p = prefs();
        p.concentrations[0] = 0.0;
        assert!(matches!(
            p.validate(&ids()),
            Err(ProtocolError::Invalid { .. })
        ));
        let mut p = prefs();
        p.kind = 7;
        assert!(matches!(
            p.validate(&ids()),
            Err(ProtocolError::Invalid { .. })
        ));
        let mut p = prefs();
        p.kind = PREF_KIND_REWARD;
        assert!(
            matches!(p.validate(&ids()), Err(ProtocolError::Invalid { .. })),
            "reward prefs with 2 rows"
        );
    }

    #[test]
    fn history_rejections() {
        let mut h = history();
        h.actor = 2;
        assert_eq!(
            h.validate(&ids()),
            Err(ProtocolError::UnknownActor {
                actor: 2,
                actors: 2
            })
        );
        let mut h = history();
        h.steps[1].efe[3] = f32::NEG_INFINITY;
        assert!(
            matches!(h.validate(&ids()), Err(ProtocolError::NonFinite { field }) if field == "steps[1].efe[3]")
        );
        let mut h = history();
        h.steps[1].post_sample.push(0);
        assert!(matches!(
            h.validate(&ids()),
            Err(ProtocolError::LengthMismatch { .. })
        ));
        let mut h = history();
        h.steps[1].prior_sample.pop();
        assert!(matches!(
            h.validate(&ids()),
            Err(ProtocolError::LengthMismatch { .. })
        ));
        let mut h = history();
        h.steps[1].prior_probs = Some(vec![0.5; 8]);
        assert!(matches!(
            h.validate(&ids()),
            Err(ProtocolError::LengthMismatch { .. })
        ));
        let mut h = history();
        for s in &mut h.steps {
            s.prior_probs = Some(vec![0.5; 7]);
        }
        assert!(
            matches!(h.validate(&ids()), Err(ProtocolError::Invalid { .. })),
            "7 is not a multiple of V = 3"
        );
        let mut h = history();
        h.steps[0].colour_shares = Some([0.0, f32::NAN, 0.0]);
        assert!(matches!(
            h.validate(&ids()),
            Err(ProtocolError::NonFinite { .. })
        ));
        let mut h = history();
        h.summary.planning_ms = f64::NAN;
        assert!(matches!(
            h.validate(&ids()),
            Err(ProtocolError::NonFinite { .. })
        ));
    }

    #[test]
    fn control_and_status_rejections() {
        let dup = Assignment {
            actor: 0,
            agents: vec![1, 1],
            epoch: 0,
        };
        assert!(matches!(
            dup.validate(&ids()),
            Err(ProtocolError::Invalid { .. })
        ));
        let unknown = Assignment {
            actor: 0,
            agents: vec![9],
            epoch: 0,
        };
        assert!(matches!(
            unknown.validate(&ids()),
            Err(ProtocolError::UnknownAgent { .. })
        ));
        let hb = Heartbeat {
            role: Role::Actor(5),
            pid: 1,
            seq: 0,
            state: RoleState::Running,
            counters: Counters::default(),
        };
        assert!(matches!(
            Message::Heartbeat(hb).validate(&ids()),
            Err(ProtocolError::UnknownActor { .. })
        ));
        let st = Status {
            role: Role::Learner,
            pid: 1,
            event: StatusEvent::EpisodeDone {
                agent: 7,
                episode: 0,
            },
            counters: Counters::default(),
        };
        assert!(matches!(
            st.validate(&ids()),
            Err(ProtocolError::UnknownAgent { .. })
        ));
    }

    #[test]
    fn service_names_and_run_ids() {
        assert_eq!(service_name("run42", Channel::Model), "pepper/run42/model");
        assert_eq!(
            event_service_name("run42", Channel::Prefs),
            "pepper/run42/prefs/event"
        );
        validate_run_id("2024-01-01_abc").unwrap();
        assert!(validate_run_id("").is_err());
        assert!(validate_run_id("a/b").is_err());
        assert!(validate_run_id(&"x".repeat(65)).is_err());
    }

    #[test]
    fn channel_roles_are_consistent() {
        for ch in Channel::ALL {
            let roles = [Role::Coordinator, Role::Learner, Role::Actor(0)];
            assert!(
                roles.iter().any(|&r| ch.published_by(r)),
                "{ch} has a publisher"
            );
            assert!(
                roles.iter().any(|&r| ch.subscribed_by(r)),
                "{ch} has a subscriber"
            );
            assert!(
                roles
                    .iter()
                    .all(|&r| !(ch.published_by(r) && ch.subscribed_by(r))),
                "{ch}: no role talks to itself"
            );
        }
    }
}
