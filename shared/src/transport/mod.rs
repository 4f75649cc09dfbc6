//! Message transport between the coordinator, the learner and the actors.
//!
//! Two implementations share one interface:
//! - [`iceoryx2`]: shared memory between processes (one iceoryx2 node per process);
//! - [`in_process`]: crossbeam channels between threads, for `--in-process` runs and fast tests.
//!
//! A process gets one [`Endpoint`] for its [`Role`] from a [`Transport`]. It sends with
//! [`Endpoint::send`] (every message but the snapshot) and [`Endpoint::publish_snapshot`], and
//! receives with [`Endpoint::recv`], which blocks until something arrives or the timeout passes
//! (never busy-polls). Everything received is decoded and validated first: a message that fails
//! comes back as [`Incoming::Rejected`], is logged and counted, and must never be applied.
//!
//! # Channels and roles
//! | channel | publisher | subscribers | late joiners get |
//! |---|---|---|---|
//! | `model` | learner | actors | the latest snapshot |
//! | `prefs` | learner | actors | the latest preferences of every agent |
//! | `history` | actors | learner | nothing (actors resend until acknowledged) |
//! | `control` | coordinator | learner, actors | every actor's latest assignment, and a stop |
//! | `status` | learner, actors | coordinator | nothing (counters are cumulative) |
//!
//! Late-joiner replays are delivered to the joining endpoint and, over iceoryx2, possibly again to
//! the others: receivers treat preferences, assignments and snapshots as idempotent (keep the
//! highest version / epoch). Replays are served from inside the publisher's [`Endpoint::recv`], so
//! the learner and the coordinator must keep calling it.
//!
//! The sender checks what it sends as well (right role, valid content, size limit), so a bug is
//! reported where it happens, as a [`TransportError`].

pub mod iceoryx2;
pub mod in_process;

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use crate::protocol::{
    Assignment, Channel, CollectedEpisode, EpisodeHistory, Heartbeat, KnownIds, Message,
    ModelSnapshot, Preferences, ProtocolError, Role, SnapshotHeader, Status, Stop, validate_run_id,
};
use crate::wire::{self, WireError};

/// Largest number of actors a run may have (sizes the services' port counts).
pub const MAX_ACTORS: u32 = 64;
/// Largest number of agents a run may have (sizes the preference buffers).
pub const MAX_AGENTS: u32 = 4096;

/// What a transport needs to know about the run. Every process of a run must use the same values.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TransportSettings {
    /// Run id: names the services and prefixes every shared-memory resource, so that two runs
    /// never share anything. 1 to 64 characters of `[A-Za-z0-9_-]`.
    pub run_id: String,
    /// Agents and actors of the run (validation of received ids; port and buffer counts).
    pub ids: KnownIds,
    /// Largest encoded preferences frame, bytes. Default 64 KiB: state preferences of
    /// 50 x 64 f32 take 12.8 KB.
    pub max_prefs_bytes: usize,
    /// Largest encoded episode history, bytes. Default 4 MiB: a 200-step episode with
    /// 50 x 64 prior probabilities per step takes about 2.6 MB, without them about 30 KB.
    pub max_history_bytes: usize,
    /// Largest encoded control, heartbeat or status frame, bytes. Default 16 KiB.
    pub max_control_bytes: usize,
}

impl TransportSettings {
    /// Settings for `run_id` with `agents` agents on `actors` actors and default size limits.
    pub fn new(run_id: impl Into<String>, agents: u32, actors: u32) -> Self {
        Self {
            run_id: run_id.into(),
            ids: KnownIds::new(agents, actors),
            max_prefs_bytes: 64 << 10,
            max_history_bytes: 4 << 20,
            max_control_bytes: 16 << 10,
        }
    }

    /// Checks the run id, the agent and actor counts and the size limits.
    pub fn validate(&self) -> Result<(), TransportError> {
        validate_run_id(&self.run_id).map_err(TransportError::Settings)?;
        let bad = |field: &str, reason: String| {
            Err(TransportError::Settings(ProtocolError::Invalid {
                field: field.into(),
                reason,
            }))
        };
        if !(1..=MAX_AGENTS).contains(&self.ids.agents) {
            return bad(
                "agents",
                format!("{} (allowed 1..={MAX_AGENTS})", self.ids.agents),
            );
        }
        if !(1..=MAX_ACTORS).contains(&self.ids.actors) {
            return bad(
                "actors",
                format!("{} (allowed 1..={MAX_ACTORS})", self.ids.actors),
            );
        }
        for (field, v) in [
            ("max_prefs_bytes", self.max_prefs_bytes),
            ("max_history_bytes", self.max_history_bytes),
            ("max_control_bytes", self.max_control_bytes),
        ] {
            if !(64..=wire::MAX_BODY_BYTES).contains(&v) {
                return bad(
                    field,
                    format!("{v} (allowed 64..={})", wire::MAX_BODY_BYTES),
                );
            }
        }
        Ok(())
    }

    /// Size limit of an encoded frame on `channel` (the model channel has none: snapshot
    /// publishers are sized to the snapshot).
    pub fn max_frame(&self, channel: Channel) -> usize {
        match channel {
            Channel::Prefs => self.max_prefs_bytes,
            Channel::History => self.max_history_bytes,
            Channel::Control | Channel::Status => self.max_control_bytes,
            Channel::Model => usize::MAX,
        }
    }
}

/// Errors of the transport itself (not of a received message: those are [`Incoming::Rejected`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TransportError {
    /// Bad [`TransportSettings`].
    #[error("bad transport settings: {0}")]
    Settings(ProtocolError),
    /// This role does not publish on that channel.
    #[error("{role} does not publish on channel `{channel}`")]
    NotPermitted {
        /// Sender.
        role: Role,
        /// Channel.
        channel: Channel,
    },
    /// The outgoing message is invalid.
    #[error("refusing to send an invalid message: {0}")]
    Invalid(ProtocolError),
    /// The outgoing message could not be encoded.
    #[error("cannot encode: {0}")]
    Wire(WireError),
    /// The encoded message exceeds the channel's size limit.
    #[error("{len}-byte frame exceeds the {max}-byte limit of channel `{channel}`")]
    TooLarge {
        /// Channel.
        channel: Channel,
        /// Encoded length.
        len: usize,
        /// Limit.
        max: usize,
    },
    /// Nothing arrived in time where something had to.
    #[error("timed out waiting for {waiting_for}")]
    Timeout {
        /// What was awaited.
        waiting_for: String,
    },
    /// The in-process hub is gone.
    #[error("the in-process transport was shut down")]
    Disconnected,
    /// An iceoryx2 operation failed.
    #[error("iceoryx2: {op} failed: {detail}")]
    Iceoryx2 {
        /// What was being done.
        op: String,
        /// iceoryx2's error.
        detail: String,
    },
}

impl TransportError {
    pub(crate) fn iox(op: impl Into<String>, err: impl std::fmt::Debug) -> Self {
        TransportError::Iceoryx2 {
            op: op.into(),
            detail: format!("{err:?}"),
        }
    }
}

/// Why a received message was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RejectReason {
    /// The bytes did not decode (bad magic, wrong version, truncated, trailing bytes...).
    #[error("{0}")]
    Wire(WireError),
    /// The message decoded but is invalid (unknown agent, non-finite number, bad lengths,
    /// snapshot checksum...).
    #[error("{0}")]
    Invalid(ProtocolError),
    /// A message of this kind does not belong on this channel.
    #[error("a {kind} message does not belong on this channel")]
    WrongChannel {
        /// The message kind found.
        kind: &'static str,
    },
    /// The frame exceeds the channel's size limit.
    #[error("{len}-byte frame exceeds the {max}-byte limit")]
    TooLarge {
        /// Frame length.
        len: usize,
        /// Limit.
        max: usize,
    },
}

/// A refused message: where it came from and why. Log it, count it, never apply it.
#[derive(Debug, Clone, PartialEq)]
pub struct Rejection {
    /// Channel it arrived on.
    pub channel: Channel,
    /// Why it was refused.
    pub reason: RejectReason,
}

/// A received, decoded and validated message, or a rejection.
#[derive(Debug, Clone, PartialEq)]
pub enum Incoming {
    /// A model snapshot whose checksum matched.
    Snapshot(ModelSnapshot),
    /// One agent's preferences.
    Preferences(Preferences),
    /// One agent's finished episode.
    History(EpisodeHistory),
    /// A random-policy episode for world-model training.
    Collected(CollectedEpisode),
    /// An actor's agents.
    Assignment(Assignment),
    /// Stop the run.
    Stop(Stop),
    /// A liveness report.
    Heartbeat(Heartbeat),
    /// A progress report.
    Status(Status),
    /// Something arrived that must not be applied.
    Rejected(Rejection),
}

impl From<Message> for Incoming {
    fn from(msg: Message) -> Self {
        match msg {
            Message::Preferences(p) => Incoming::Preferences(p),
            Message::History(h) => Incoming::History(h),
            Message::Collected(c) => Incoming::Collected(c),
            Message::Assignment(a) => Incoming::Assignment(a),
            Message::Stop(s) => Incoming::Stop(s),
            Message::Heartbeat(h) => Incoming::Heartbeat(h),
            Message::Status(s) => Incoming::Status(s),
        }
    }
}

/// Counters of one endpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EndpointStats {
    /// Messages and snapshots sent (replays included).
    pub sent: u64,
    /// Messages and snapshots received and accepted.
    pub received: u64,
    /// Messages and snapshots refused.
    pub rejected: u64,
}

/// One process's (or thread's) connection to the run.
pub trait Endpoint: Send {
    /// The role this endpoint was opened for.
    fn role(&self) -> Role;

    /// Sends `msg` on its channel (see [`Message::channel`]) and wakes the receivers. Fails if this
    /// role does not publish there, the message is invalid or too large.
    fn send(&mut self, msg: &Message) -> Result<(), TransportError>;

    /// Publishes a model snapshot (learner only). Receivers that join later get the latest one.
    fn publish_snapshot(&mut self, snapshot: &ModelSnapshot) -> Result<(), TransportError>;

    /// Blocks until a message arrives or `timeout` passes (`Ok(None)`). Never busy-polls.
    fn recv(&mut self, timeout: Duration) -> Result<Option<Incoming>, TransportError>;

    /// [`Endpoint::recv`] with an absolute deadline.
    fn recv_until(&mut self, deadline: Instant) -> Result<Option<Incoming>, TransportError> {
        self.recv(deadline.saturating_duration_since(Instant::now()))
    }

    /// This endpoint's counters.
    fn stats(&self) -> EndpointStats;
}

impl<E: Endpoint + ?Sized> Endpoint for Box<E> {
    fn role(&self) -> Role {
        (**self).role()
    }
    fn send(&mut self, msg: &Message) -> Result<(), TransportError> {
        (**self).send(msg)
    }
    fn publish_snapshot(&mut self, snapshot: &ModelSnapshot) -> Result<(), TransportError> {
        (**self).publish_snapshot(snapshot)
    }
    fn recv(&mut self, timeout: Duration) -> Result<Option<Incoming>, TransportError> {
        (**self).recv(timeout)
    }
    fn stats(&self) -> EndpointStats {
        (**self).stats()
    }
}

/// A way of opening endpoints for a run.
pub trait Transport: Send + Sync {
    /// Opens the endpoint of `role`. Opening a role again (a restarted process) replaces the
    /// previous endpoint of that role as a receiver of replays.
    fn endpoint(&self, role: Role) -> Result<Box<dyn Endpoint>, TransportError>;
}

/// Checks an outgoing message and encodes it: the role may publish on its channel, the sender
/// named inside the message is this endpoint, the content is valid, the frame fits.
pub(crate) fn prepare(
    role: Role,
    settings: &TransportSettings,
    msg: &Message,
) -> Result<(Channel, Vec<u8>), TransportError> {
    let channel = msg.channel();
    if !channel.published_by(role) {
        return Err(TransportError::NotPermitted { role, channel });
    }
    let sender = match msg {
        Message::History(h) => Some(Role::Actor(h.actor)),
        Message::Heartbeat(h) => Some(h.role),
        Message::Status(s) => Some(s.role),
        _ => None,
    };
    match sender {
        Some(sender) if sender != role => {
            return Err(TransportError::Invalid(ProtocolError::Invalid {
                field: "sender".into(),
                reason: format!("{} sent by {role} names {sender} as its sender", msg.kind()),
            }));
        }
        _ => {}
    }
    msg.validate(&settings.ids)
        .map_err(TransportError::Invalid)?;
    let frame = wire::encode(msg).map_err(TransportError::Wire)?;
    let max = settings.max_frame(channel);
    if frame.len() > max {
        return Err(TransportError::TooLarge {
            channel,
            len: frame.len(),
            max,
        });
    }
    Ok((channel, frame))
}

/// Checks an outgoing snapshot: learner only, not empty.
pub(crate) fn prepare_snapshot(
    role: Role,
    snapshot: &ModelSnapshot,
) -> Result<SnapshotHeader, TransportError> {
    if !Channel::Model.published_by(role) {
        return Err(TransportError::NotPermitted {
            role,
            channel: Channel::Model,
        });
    }
    if snapshot.bytes.is_empty() {
        return Err(TransportError::Invalid(ProtocolError::Invalid {
            field: "snapshot".into(),
            reason: "empty snapshot".into(),
        }));
    }
    Ok(wire::snapshot_header(snapshot))
}

/// Receive-side bookkeeping shared by both transports: decoding, validation, rejection logging and
/// counting, and the queue of messages not yet handed out. Snapshots coalesce: a newer snapshot
/// replaces an older one still waiting in the queue.
#[derive(Debug)]
pub(crate) struct Inbox {
    role: Role,
    settings: TransportSettings,
    pending: VecDeque<Incoming>,
    pub(crate) stats: EndpointStats,
}

impl Inbox {
    pub(crate) fn new(role: Role, settings: TransportSettings) -> Self {
        Self {
            role,
            settings,
            pending: VecDeque::new(),
            stats: EndpointStats::default(),
        }
    }

    pub(crate) fn pop(&mut self) -> Option<Incoming> {
        self.pending.pop_front()
    }

    fn reject(&mut self, channel: Channel, reason: RejectReason) {
        tracing::warn!(role = %self.role, %channel, %reason, "message rejected");
        self.stats.rejected += 1;
        self.pending
            .push_back(Incoming::Rejected(Rejection { channel, reason }));
    }

    /// Decodes and validates one frame received on `channel`.
    pub(crate) fn accept_frame(&mut self, channel: Channel, frame: &[u8]) {
        let max = self.settings.max_frame(channel);
        if frame.len() > max {
            return self.reject(
                channel,
                RejectReason::TooLarge {
                    len: frame.len(),
                    max,
                },
            );
        }
        let msg = match wire::decode(frame) {
            Ok(msg) => msg,
            Err(e) => return self.reject(channel, RejectReason::Wire(e)),
        };
        if msg.channel() != channel {
            return self.reject(channel, RejectReason::WrongChannel { kind: msg.kind() });
        }
        if let Err(e) = msg.validate(&self.settings.ids) {
            return self.reject(channel, RejectReason::Invalid(e));
        }
        self.stats.received += 1;
        self.pending.push_back(msg.into());
    }

    /// Accepts a snapshot that passed [`wire::verify_snapshot`], or rejects it.
    pub(crate) fn accept_snapshot(&mut self, snapshot: Result<ModelSnapshot, ProtocolError>) {
        match snapshot {
            Err(e) => self.reject(Channel::Model, RejectReason::Invalid(e)),
            Ok(snap) => {
                self.stats.received += 1;
                if let Some(slot) = self
                    .pending
                    .iter_mut()
                    .find(|m| matches!(m, Incoming::Snapshot(_)))
                {
                    *slot = Incoming::Snapshot(snap);
                } else {
                    self.pending.push_back(Incoming::Snapshot(snap));
                }
            }
        }
    }
}

#[cfg(test)]
mod suite;

#[cfg(test)]
pub(crate) mod test_support {
    //! Sample messages for the transport tests.

    use crate::protocol::*;

    pub fn prefs(agent: u32, version: u32) -> Preferences {
        Preferences {
            agent,
            version,
            kind: PREF_KIND_STATE,
            rows: 2,
            cols: 3,
            concentrations: (0..6).map(|i| 1.0 + i as f32 + version as f32).collect(),
        }
    }

    pub fn history(agent: u32, episode: u32, actor: u32) -> EpisodeHistory {
        let step = |t: u16| StepRecord {
            action: (t % 4) as u8,
            position: [f32::from(t), 1.0],
            category: 0,
            map_changed: t == 1,
            prior_sample: vec![t, 1, 2],
            post_sample: vec![2, 1, t],
            prior_probs: Some(vec![0.25; 12]),
            colour_shares: None,
            efe: [0.5, -0.5, 1.5, 2.5],
        };
        EpisodeHistory {
            agent,
            episode,
            actor,
            steps: (0..3).map(step).collect(),
            summary: EpisodeSummary {
                task_reward: 0.0,
                decisions: 3,
                planning_ms: 1.25,
            },
        }
    }

    pub fn heartbeat(role: Role, seq: u64) -> Heartbeat {
        Heartbeat {
            role,
            pid: std::process::id(),
            seq,
            state: RoleState::Running,
            counters: Counters {
                episodes_done: seq,
                messages_received: 2,
                messages_rejected: 0,
                restarts: 0,
            },
        }
    }

    pub fn status(role: Role) -> Status {
        Status {
            role,
            pid: std::process::id(),
            event: StatusEvent::EpisodeDone {
                agent: 1,
                episode: 0,
            },
            counters: Counters::default(),
        }
    }

    pub fn snapshot(version: u64, len: usize) -> ModelSnapshot {
        let bytes: Vec<u8> = (0..len).map(|i| (i as u64 * 31 + version) as u8).collect();
        ModelSnapshot::new(version, bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{Channel, Role};
    use test_support::*;

    #[test]
    fn settings_validation() {
        TransportSettings::new("run-1", 3, 2).validate().unwrap();
        assert!(TransportSettings::new("bad id", 3, 2).validate().is_err());
        assert!(TransportSettings::new("r", 0, 2).validate().is_err());
        assert!(
            TransportSettings::new("r", 3, MAX_ACTORS + 1)
                .validate()
                .is_err()
        );
        let mut s = TransportSettings::new("r", 3, 2);
        s.max_history_bytes = 1;
        assert!(s.validate().is_err());
    }

    #[test]
    fn prepare_checks_role_sender_content_and_size() {
        let mut settings = TransportSettings::new("r", 3, 2);
        let msg = Message::History(history(0, 0, 1));
        assert!(prepare(Role::Actor(1), &settings, &msg).is_ok());
        assert_eq!(
            prepare(Role::Learner, &settings, &msg),
            Err(TransportError::NotPermitted {
                role: Role::Learner,
                channel: Channel::History
            })
        );
        assert!(matches!(
            prepare(Role::Actor(0), &settings, &msg),
            Err(TransportError::Invalid(_))
        ));
        let mut bad = prefs(0, 0);
        bad.concentrations[0] = f32::NAN;
        assert!(matches!(
            prepare(Role::Learner, &settings, &Message::Preferences(bad)),
            Err(TransportError::Invalid(ProtocolError::NonFinite { .. }))
        ));
        settings.max_history_bytes = 64;
        assert!(matches!(
            prepare(Role::Actor(1), &settings, &msg),
            Err(TransportError::TooLarge { .. })
        ));
        assert!(prepare_snapshot(Role::Actor(0), &snapshot(0, 8)).is_err());
        assert!(prepare_snapshot(Role::Learner, &snapshot(0, 0)).is_err());
    }

    #[test]
    fn inbox_coalesces_snapshots_and_rejects_wrong_channel() {
        let mut inbox = Inbox::new(Role::Actor(0), TransportSettings::new("r", 3, 2));
        inbox.accept_snapshot(Ok(snapshot(1, 4)));
        let frame = wire::encode(&Message::Preferences(prefs(0, 0))).unwrap();
        inbox.accept_frame(Channel::Prefs, &frame);
        inbox.accept_snapshot(Ok(snapshot(2, 4)));
        inbox.accept_frame(Channel::Control, &frame);
        assert_eq!(inbox.pop(), Some(Incoming::Snapshot(snapshot(2, 4))));
        assert_eq!(inbox.pop(), Some(Incoming::Preferences(prefs(0, 0))));
        assert!(matches!(
            inbox.pop(),
            Some(Incoming::Rejected(Rejection {
                channel: Channel::Control,
                reason: RejectReason::WrongChannel { .. }
            }))
        ));
        assert_eq!(inbox.pop(), None);
        assert_eq!(
            inbox.stats,
            EndpointStats {
                sent: 0,
                received: 3,
                rejected: 1
            }
        );
    }
}
