//! A hostile process for the end-to-end tests: `pepper-testkit rogue --run-dir DIR --case X`.
//!
//! It joins a running run with an iceoryx2 node of its own (not through Pepper's transport, so
//! nothing it sends is checked on the way out), publishes forged or corrupt messages on the run's
//! services and waits until the roles it targeted report the rejections in their heartbeats.
//!
//! | case | sent | who rejects (counted) |
//! |---|---|---|
//! | `unknown-agent` | a history and preferences for an agent the run does not have; a heartbeat of an unknown actor | learner, every actor, coordinator |
//! | `stale-version` | a duplicate history and stale preferences of an applied episode, an assignment of an old epoch (all ignored by the exactly-once rules); frames of protocol version 0 | learner, every actor (the version-0 frames) |
//! | `undecodable` | garbage and truncated frames on history, prefs, control and status | learner (3), every actor (2), coordinator |
//! | `non-finite` | a history with a NaN position, preferences with an infinite concentration | learner, every actor |
//! | `bad-checksum` | a model snapshot whose header checksum does not match its bytes | every actor |
//!
//! Before sending, the rogue waits until the learner and every actor have reported a heartbeat
//! and every actor has run an episode (so it holds the real snapshot, which a forged one must not
//! displace), and until some agent has an applied episode (the stale messages name it). It exits
//! with 0 once every targeted role's rejection counter rose by the expected amount, with 1 on a
//! timeout. Only messages that are invalid, or that the exactly-once rules ignore, are sent: the
//! results of the run must not change.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use pepper_shared::protocol::{
    Assignment, Channel, Counters, EpisodeHistory, EpisodeSummary, Heartbeat, Message,
    PREF_KIND_REWARD, Preferences, Role, RoleState, SnapshotHeader, StepRecord, event_service_name,
    service_name,
};
use pepper_shared::rundir::read_config;
use pepper_shared::runtime::RunManifest;
use pepper_shared::transport::TransportSettings;
use pepper_shared::transport::iceoryx2::Iceoryx2Transport;
use pepper_shared::wire;
use serde::Serialize;

type Svc = ipc_threadsafe::Service;

/// What the rogue sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RogueCase {
    /// Messages naming an agent (or actor) the run does not have.
    UnknownAgent,
    /// Duplicate and stale messages, and frames of an old protocol version.
    StaleVersion,
    /// Bytes that do not decode.
    Undecodable,
    /// Messages holding NaN or infinite numbers.
    NonFinite,
    /// A snapshot whose checksum fails.
    BadChecksum,
}

impl RogueCase {
    /// Every case.
    pub const ALL: [RogueCase; 5] = [
        RogueCase::UnknownAgent,
        RogueCase::StaleVersion,
        RogueCase::Undecodable,
        RogueCase::NonFinite,
        RogueCase::BadChecksum,
    ];

    /// Rejections the learner and each actor must report for this case.
    pub fn expected(self) -> Expected {
        let (learner, actor) = match self {
            RogueCase::UnknownAgent => (1, 1),
            RogueCase::StaleVersion => (1, 1),
            RogueCase::Undecodable => (3, 2),
            RogueCase::NonFinite => (1, 1),
            RogueCase::BadChecksum => (0, 1),
        };
        Expected { learner, actor }
    }
}

/// Rejections a case causes, per receiving role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Expected {
    /// At the learner.
    pub learner: u64,
    /// At every actor.
    pub actor: u64,
}

/// What the rogue did and saw (printed as one JSON line).
#[derive(Debug, Clone, Serialize)]
pub struct RogueReport {
    /// The case.
    pub case: RogueCase,
    /// Descriptions of the messages sent.
    pub sent: Vec<String>,
    /// Rejection counters per role before sending.
    pub before: BTreeMap<String, u64>,
    /// Rejection counters per role once the expected rejections were reported.
    pub after: BTreeMap<String, u64>,
}

/// A publisher of raw frames on one channel, with the notifier that wakes the receivers.
struct FramePort {
    publisher: Publisher<Svc, [u8], ()>,
    notifier: Notifier<Svc>,
}

fn service(name: &str) -> anyhow::Result<ServiceName> {
    ServiceName::new(name).map_err(|e| anyhow::anyhow!("service name {name}: {e:?}"))
}

fn notifier(node: &Node<Svc>, run_id: &str, channel: Channel) -> anyhow::Result<Notifier<Svc>> {
    let name = event_service_name(run_id, channel);
    node.service_builder(&service(&name)?)
        .event()
        .open()
        .map_err(|e| anyhow::anyhow!("opening {name}: {e:?}"))?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("notifier on {name}: {e:?}"))
}

impl FramePort {
    fn open(node: &Node<Svc>, run_id: &str, channel: Channel) -> anyhow::Result<Self> {
        let name = service_name(run_id, channel);
        let publisher = node
            .service_builder(&service(&name)?)
            .publish_subscribe::<[u8]>()
            .open()
            .map_err(|e| anyhow::anyhow!("opening {name}: {e:?}"))?
            .publisher_builder()
            .initial_max_slice_len(64 << 10)
            .create()
            .map_err(|e| anyhow::anyhow!("publisher on {name}: {e:?}"))?;
        Ok(Self {
            publisher,
            notifier: notifier(node, run_id, channel)?,
        })
    }

    fn send(&self, frame: &[u8]) -> anyhow::Result<()> {
        let sample = self
            .publisher
            .loan_slice_uninit(frame.len())
            .map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
        sample
            .write_from_slice(frame)
            .send()
            .map_err(|e| anyhow::anyhow!("send: {e:?}"))?;
        self.notifier
            .notify_with_custom_event_id(EventId::new(0))
            .map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
        Ok(())
    }
}

/// A snapshot publisher and the notifier of the model channel.
type SnapshotPort = (Publisher<Svc, [u8], SnapshotHeader>, Notifier<Svc>);

/// The rogue's open ports, by channel (kept open until the end).
struct Ports<'n> {
    node: &'n Node<Svc>,
    run_id: &'n str,
    open: BTreeMap<Channel, FramePort>,
    snapshot: Option<SnapshotPort>,
}

impl Ports<'_> {
    /// Sends raw `frame` bytes on `channel` and wakes its receivers.
    fn send(&mut self, channel: Channel, frame: &[u8]) -> anyhow::Result<()> {
        if !self.open.contains_key(&channel) {
            let port = FramePort::open(self.node, self.run_id, channel)?;
            self.open.insert(channel, port);
        }
        match self.open.get(&channel) {
            Some(port) => port.send(frame),
            None => bail!("no port on {channel}"),
        }
    }

    /// Publishes `bytes` on the model channel with `header` (unchecked) and wakes the actors.
    fn send_snapshot(&mut self, header: SnapshotHeader, bytes: &[u8]) -> anyhow::Result<()> {
        let name = service_name(self.run_id, Channel::Model);
        let publisher = self
            .node
            .service_builder(&service(&name)?)
            .publish_subscribe::<[u8]>()
            .user_header::<SnapshotHeader>()
            .open()
            .map_err(|e| anyhow::anyhow!("opening {name}: {e:?}"))?
            .publisher_builder()
            .initial_max_slice_len(bytes.len())
            .create()
            .map_err(|e| anyhow::anyhow!("publisher on {name}: {e:?}"))?;
        let mut sample = publisher
            .loan_slice_uninit(bytes.len())
            .map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
        *sample.user_header_mut() = header;
        sample
            .write_from_slice(bytes)
            .send()
            .map_err(|e| anyhow::anyhow!("send: {e:?}"))?;
        let notifier = notifier(self.node, self.run_id, Channel::Model)?;
        notifier
            .notify_with_custom_event_id(EventId::new(0))
            .map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
        self.snapshot = Some((publisher, notifier));
        Ok(())
    }
}

/// Follows the heartbeats and status reports on the status channel.
struct Watch {
    subscriber: Subscriber<Svc, [u8], ()>,
    listener: Listener<Svc>,
    latest: BTreeMap<Role, Counters>,
}

impl Watch {
    fn open(node: &Node<Svc>, run_id: &str) -> anyhow::Result<Self> {
        let name = service_name(run_id, Channel::Status);
        let subscriber = node
            .service_builder(&service(&name)?)
            .publish_subscribe::<[u8]>()
            .open()
            .map_err(|e| anyhow::anyhow!("opening {name}: {e:?}"))?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("subscriber on {name}: {e:?}"))?;
        let ev = event_service_name(run_id, Channel::Status);
        let listener = node
            .service_builder(&service(&ev)?)
            .event()
            .open()
            .map_err(|e| anyhow::anyhow!("opening {ev}: {e:?}"))?
            .listener_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("listener on {ev}: {e:?}"))?;
        Ok(Self {
            subscriber,
            listener,
            latest: BTreeMap::new(),
        })
    }

    /// Waits for a notification (at most `wait`), then reads every report.
    fn pump(&mut self, wait: Duration) -> anyhow::Result<()> {
        self.listener
            .timed_wait(|_| {}, wait)
            .map_err(|e| anyhow::anyhow!("waiting: {e:?}"))?;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| anyhow::anyhow!("receiving status: {e:?}"))?
        {
            match wire::decode(sample.payload()) {
                Ok(Message::Heartbeat(h)) => {
                    self.latest.insert(h.role, h.counters);
                }
                Ok(Message::Status(s)) => {
                    self.latest.insert(s.role, s.counters);
                }
                _ => {}
            }
        }
        Ok(())
    }

    fn wait_until(
        &mut self,
        deadline: Instant,
        what: &str,
        done: impl Fn(&BTreeMap<Role, Counters>) -> bool,
    ) -> anyhow::Result<()> {
        while !done(&self.latest) {
            if Instant::now() >= deadline {
                bail!(
                    "timed out waiting for {what}; last reports: {:?}",
                    self.latest
                );
            }
            self.pump(Duration::from_millis(100))?;
        }
        Ok(())
    }

    fn rejected(&self) -> BTreeMap<String, u64> {
        self.latest
            .iter()
            .map(|(r, c)| (r.to_string(), c.messages_rejected))
            .collect()
    }
}

fn step(position: [f32; 2]) -> StepRecord {
    StepRecord {
        action: 0,
        position,
        category: 0,
        map_changed: false,
        prior_sample: vec![0],
        post_sample: vec![0],
        prior_probs: None,
        colour_shares: None,
        efe: [0.0; 4],
    }
}

fn history(agent: u32, episode: u32, steps: usize, position: [f32; 2]) -> Message {
    Message::History(EpisodeHistory {
        agent,
        episode,
        actor: 0,
        steps: vec![step(position); steps],
        summary: EpisodeSummary {
            task_reward: 0.0,
            decisions: steps as u32,
            planning_ms: 0.0,
        },
    })
}

fn prefs(agent: u32, version: u32, value: f32) -> Message {
    Message::Preferences(Preferences {
        agent,
        version,
        kind: PREF_KIND_REWARD,
        rows: 1,
        cols: 4,
        concentrations: vec![value; 4],
    })
}

fn encode(msg: &Message) -> anyhow::Result<Vec<u8>> {
    wire::encode(msg).map_err(|e| anyhow::anyhow!("encoding: {e}"))
}

/// An agent with at least one applied episode (its records file has a line), if any.
fn applied_agent(run_dir: &Path, agents: u32) -> Option<u32> {
    (0..agents).find(|&a| {
        std::fs::read_to_string(pepper_shared::rundir::records_file(run_dir, a))
            .is_ok_and(|t| t.lines().next().is_some())
    })
}

/// Waits for the learner's and every actor's heartbeat with a run episode, then for an agent
/// with an applied episode (the target of the forged messages).
fn wait_for_an_applied_episode(
    watch: &mut Watch,
    run_dir: &Path,
    (agents, actors): (u32, u32),
    deadline: Instant,
) -> anyhow::Result<u32> {
    watch.wait_until(
        deadline,
        "heartbeats of the learner and of every actor that has run an episode",
        |l| {
            l.contains_key(&Role::Learner)
                && (0..actors).all(|i| l.get(&Role::Actor(i)).is_some_and(|c| c.episodes_done >= 1))
        },
    )?;
    let mut target = None;
    while target.is_none() {
        target = applied_agent(run_dir, agents);
        if target.is_none() {
            if Instant::now() >= deadline {
                bail!("timed out waiting for an applied episode");
            }
            watch.pump(Duration::from_millis(100))?;
        }
    }
    let target = target.unwrap_or(0);
    Ok(target)
}

/// Sends the forged messages of `case` (at agent `target`) on `ports`; returns what was sent,
/// one line per message or group.
fn send_case(
    ports: &mut Ports<'_>,
    case: RogueCase,
    target: u32,
    (agents, actors): (u32, u32),
    steps: usize,
) -> anyhow::Result<Vec<String>> {
    let mut sent = Vec::new();
    let mut note = |s: &str| sent.push(s.to_string());
    match case {
        RogueCase::UnknownAgent => {
            ports.send(
                Channel::History,
                &encode(&history(agents + 3, 0, steps, [0.0, 0.0]))?,
            )?;
            note("history for an unknown agent");
            ports.send(Channel::Prefs, &encode(&prefs(agents + 3, 0, 1.0))?)?;
            note("preferences for an unknown agent");
            let hb = Message::Heartbeat(Heartbeat {
                role: Role::Actor(actors + 5),
                pid: std::process::id(),
                seq: 1,
                state: RoleState::Running,
                counters: Counters::default(),
            });
            ports.send(Channel::Status, &encode(&hb)?)?;
            note("heartbeat of an unknown actor");
        }
        RogueCase::StaleVersion => {
            ports.send(
                Channel::History,
                &encode(&history(target, 0, steps, [3.0, 3.0]))?,
            )?;
            note(&format!(
                "duplicate history of agent {target} episode 0 (forged steps)"
            ));
            ports.send(Channel::Prefs, &encode(&prefs(target, 0, 50.0))?)?;
            note(&format!("stale preferences of agent {target} version 0"));
            let stale = Message::Assignment(Assignment {
                actor: 0,
                agents: Vec::new(),
                epoch: 0,
            });
            ports.send(Channel::Control, &encode(&stale)?)?;
            note("assignment of actor 0 with epoch 0 and no agents");
            // Sent last on the same publishers: once these are rejected, the above were handled.
            let old = |m: &Message| {
                wire::encode_with_version(m, 0).map_err(|e| anyhow::anyhow!("encoding: {e}"))
            };
            ports.send(
                Channel::History,
                &old(&history(target, 0, steps, [0.0, 0.0]))?,
            )?;
            note("history frame of protocol version 0");
            ports.send(Channel::Prefs, &old(&prefs(target, 0, 1.0))?)?;
            note("preferences frame of protocol version 0");
        }
        RogueCase::Undecodable => {
            let garbage = b"\xde\xad\xbe\xef not a pepper frame";
            ports.send(Channel::History, garbage)?;
            let mut truncated = encode(&history(target, 0, steps, [0.0, 0.0]))?;
            truncated.truncate(truncated.len() / 2);
            ports.send(Channel::History, &truncated)?;
            note("garbage and a truncated frame on history");
            ports.send(Channel::Prefs, garbage)?;
            note("garbage on prefs");
            ports.send(Channel::Control, garbage)?;
            note("garbage on control");
            ports.send(Channel::Status, garbage)?;
            note("garbage on status");
        }
        RogueCase::NonFinite => {
            ports.send(
                Channel::History,
                &encode(&history(target, 0, steps, [f32::NAN, 1.0]))?,
            )?;
            note("history with a NaN position");
            ports.send(Channel::Prefs, &encode(&prefs(target, 1, f32::INFINITY))?)?;
            note("preferences with an infinite concentration");
        }
        RogueCase::BadChecksum => {
            let bytes = b"tampered world model";
            let header = SnapshotHeader {
                protocol: pepper_shared::protocol::PROTOCOL_VERSION,
                checksum: wire::checksum(bytes) ^ 1,
                version: 1000,
                len: bytes.len() as u64,
            };
            ports.send_snapshot(header, bytes)?;
            note("snapshot version 1000 with a wrong checksum");
        }
    }
    Ok(sent)
}

/// Runs one case against the run in `run_dir`; see the module docs.
pub fn run_rogue(
    run_dir: &Path,
    case: RogueCase,
    timeout: Duration,
) -> anyhow::Result<RogueReport> {
    let deadline = Instant::now() + timeout;
    let cfg = read_config(run_dir)?;
    let manifest = RunManifest::read(run_dir)?;
    let run_id = manifest.run_id.as_str();
    let agents = u32::try_from(cfg.agent_id_bound()).context("too many agents")?;
    let actors = manifest.actors;
    // Only for the run's iceoryx2 configuration (prefix, port limits).
    let transport =
        Iceoryx2Transport::new(TransportSettings::new(run_id.to_string(), agents, actors))?;
    let node = NodeBuilder::new()
        .name(&NodeName::new("rogue").map_err(|e| anyhow::anyhow!("node name: {e:?}"))?)
        .config(transport.config())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| anyhow::anyhow!("creating the rogue node: {e:?}"))?;
    let mut watch = Watch::open(&node, run_id)?;
    let target = wait_for_an_applied_episode(&mut watch, run_dir, (agents, actors), deadline)?;
    let before = watch.latest.clone();
    let steps = cfg.agent.steps as usize;
    // Every port stays open until the rejections are reported: samples of a publisher that is
    // gone may never be delivered.
    let mut ports = Ports {
        node: &node,
        run_id,
        open: BTreeMap::new(),
        snapshot: None,
    };
    let sent = send_case(&mut ports, case, target, (agents, actors), steps)?;
    let expected = case.expected();
    let rejected =
        |l: &BTreeMap<Role, Counters>, role: Role| l.get(&role).map_or(0, |c| c.messages_rejected);
    watch.wait_until(deadline, "the rejections to be reported", |l| {
        rejected(l, Role::Learner) >= rejected(&before, Role::Learner) + expected.learner
            && (0..actors).all(|i| {
                let r = Role::Actor(i);
                rejected(l, r) >= rejected(&before, r) + expected.actor
            })
    })?;
    let report = RogueReport {
        case,
        sent,
        before: before
            .iter()
            .map(|(r, c)| (r.to_string(), c.messages_rejected))
            .collect(),
        after: watch.rejected(),
    };
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use pepper_shared::protocol::KnownIds;

    #[test]
    fn forged_messages_are_invalid_where_they_must_be() {
        let ids = KnownIds::new(4, 2);
        assert!(history(7, 0, 3, [0.0, 0.0]).validate(&ids).is_err());
        assert!(prefs(7, 0, 1.0).validate(&ids).is_err());
        assert!(history(0, 0, 3, [f32::NAN, 0.0]).validate(&ids).is_err());
        assert!(prefs(0, 1, f32::INFINITY).validate(&ids).is_err());
        // The stale ones are valid messages: the exactly-once rules must ignore them.
        assert!(history(0, 0, 3, [3.0, 3.0]).validate(&ids).is_ok());
        assert!(prefs(0, 0, 50.0).validate(&ids).is_ok());
    }

    #[test]
    fn every_case_expects_some_rejection() {
        for case in RogueCase::ALL {
            let e = case.expected();
            assert!(e.learner + e.actor > 0, "{case:?}");
        }
    }
}
