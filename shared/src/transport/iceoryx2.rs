//! Shared-memory transport over iceoryx2 0.10: one node per process, one publish-subscribe
//! service plus one event service per [`Channel`].
//!
//! # Configuration
//! The iceoryx2 configuration is built explicitly ([`run_config`]): iceoryx2's defaults (or a file
//! given to [`Iceoryx2Transport::with_config_file`]), never a file found through `$PWD/config`, with
//! `global.prefix = ` [`iox_prefix`]`(run_id)` (`pp_<head>_<hash>_`, at most 29 bytes whatever the
//! run id's length) so that two runs (or two tests) never share a resource, and
//! the default port limits raised for the run's actors. Nodes are named after their role
//! (`coordinator`, `learner`, `actor-3`); they ignore signals (the process's own handlers decide).
//!
//! # Services and buffer sizing
//! Every payload is a `[u8]` slice. `A` actors, `G` agents, spare `S = 2` ports per side (a
//! restarted process whose dead predecessor was not cleaned up yet, a monitoring tool).
//!
//! | service | publishers | subscribers | subscriber buffer | history | max slice |
//! |---|---|---|---|---|---|
//! | `model` (+ `SnapshotHeader`) | 2 | A + S | 1 | 1 | the snapshot's size |
//! | `prefs` | 2 | A + S | G + 16 | 0 | `max_prefs_bytes` (64 KiB) |
//! | `history` | A + S | 2 | 16 | 0 | `max_history_bytes` (4 MiB) |
//! | `control` | 2 | A + 1 + S | 2A + 8 | 0 | `max_control_bytes` (16 KiB) |
//! | `status` | A + 1 + S | 2 | 64 | 0 | `max_control_bytes` |
//!
//! Buffers overflow safely (the oldest sample is dropped), which never loses data: histories are
//! resent until acknowledged, preferences and assignments are replayed to late joiners and can be
//! re-requested by resending, heartbeat and status counters are cumulative. The prefs buffer holds
//! one replay of every agent plus live traffic. Publishers allocate statically
//! (`AllocationStrategy::Static`), one loan at a time. iceoryx2 preallocates, per publisher,
//! `subscribers x (buffer + borrowed) + history + loans` slots of the maximum slice, which is
//! wasteful for big slices: the snapshot publisher is created for the exact snapshot size (and
//! recreated if a larger one comes) with 4 slots (the history sample, an older one still held by
//! a slow reader, the new loan, one spare: a sample sent to many subscribers occupies one slot),
//! and a history publisher with `buffer + 2` slots. Shared memory is only backed where written.
//!
//! # Blocking and late joiners
//! [`Endpoint::recv`] drains the listeners, then the subscribers, and only then waits on a
//! `WaitSet` of the listeners with the remaining timeout, so a notification between the drain and
//! the wait still wakes it. Every send is followed by a notify (event id 0) on the channel's event
//! service. A new endpoint notifies event id 1 ("joined") on the channels it publishes on; the
//! learner answers a join on `history` by updating its snapshot publisher's connections (iceoryx2
//! delivers history only from the publisher side) and replaying the latest preferences of every
//! agent, the coordinator answers a join on `status` by replaying assignments and stop.
//!
//! # Dead processes
//! A process that dies leaves its node's resources behind. [`Iceoryx2Transport::cleanup_stale`]
//! removes those of every dead node of the run (iceoryx2 also does it when a node is created); the
//! dead process must have been reaped (`waitpid`), since a zombie still looks alive.

use std::collections::BTreeMap;
use std::fmt::Debug;
use std::path::Path as StdPath;
use std::time::{Duration, Instant};

use ::iceoryx2::config::Config;
use ::iceoryx2::node::NodeView;
use ::iceoryx2::port::listener::Listener;
use ::iceoryx2::port::notifier::Notifier;
use ::iceoryx2::port::publisher::Publisher;
use ::iceoryx2::port::subscriber::Subscriber;
use ::iceoryx2::port::update_connections::UpdateConnections;
use ::iceoryx2::prelude::*;
use ::iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::{
    Endpoint, EndpointStats, Inbox, Incoming, Transport, TransportError, TransportSettings, prepare,
};
use crate::protocol::{
    Channel, Message, ModelSnapshot, Role, SnapshotHeader, event_service_name, service_name,
};
use crate::wire;

/// The iceoryx2 service flavour: inter-process, ports usable from any thread (so endpoints are
/// `Send`).
type Svc = ipc_threadsafe::Service;
type FramePublisher = Publisher<Svc, [u8], ()>;
type FrameSubscriber = Subscriber<Svc, [u8], ()>;
type SnapshotPublisher = Publisher<Svc, [u8], SnapshotHeader>;
type SnapshotSubscriber = Subscriber<Svc, [u8], SnapshotHeader>;

/// Event id notified after every send.
const EVENT_DATA: EventId = EventId::new(0);
/// Event id notified by a new endpoint on the channels it publishes on.
const EVENT_JOINED: EventId = EventId::new(1);
/// Spare ports per side, see the module docs.
const SPARE: usize = 2;
/// Slots preallocated for the snapshot publisher.
const SNAPSHOT_SLOTS: usize = 4;
/// Key of the stop frame in the coordinator's replay cache.
const STOP_KEY: u32 = u32::MAX;

/// Port counts and buffers of one channel's services.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Sizing {
    publishers: usize,
    subscribers: usize,
    nodes: usize,
    buffer: usize,
    history: usize,
}

fn sizing(channel: Channel, settings: &TransportSettings) -> Sizing {
    let actors = settings.ids.actors as usize;
    let agents = settings.ids.agents as usize;
    let nodes = actors + 2 + 2 * SPARE;
    let (publishers, subscribers, buffer, history) = match channel {
        Channel::Model => (2, actors + SPARE, 1, 1),
        Channel::Prefs => (2, actors + SPARE, agents + 16, 0),
        Channel::History => (actors + SPARE, 2, 16, 0),
        Channel::Control => (2, actors + 1 + SPARE, 2 * actors + 8, 0),
        Channel::Status => (actors + 1 + SPARE, 2, 64, 0),
    };
    Sizing {
        publishers,
        subscribers,
        nodes,
        buffer,
        history,
    }
}

/// Longest run-id head kept readable in [`iox_prefix`].
const PREFIX_HEAD: usize = 12;

/// The iceoryx2 prefix of run `run_id`: `pp_<head>_<hash>_`, `head` the run id's first 12
/// characters that are ASCII letters, digits or `-`, `hash` the first 12 hex digits of the
/// SHA-256 of the whole run id. Its length is bounded (at most 29 bytes) because iceoryx2 names
/// every event listener's Unix socket `<root>/<prefix><34-digit id>.event`, and a socket path
/// has at most 108 bytes (`sun_path`): with the run id itself in the prefix, a config name of
/// about 25 characters or more made listener creation fail (`ResourceCreationFailed`), on
/// some starts only, as the id's digit count varies.
pub fn iox_prefix(run_id: &str) -> String {
    let head: String = run_id
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || *c == '-')
        .take(PREFIX_HEAD)
        .collect();
    let mut hash = crate::digest::sha256_hex(run_id.as_bytes());
    hash.truncate(12);
    format!("pp_{head}_{hash}_")
}

/// Builds the iceoryx2 configuration of a run from `base`: per-run prefix, raised port limits.
pub fn run_config(settings: &TransportSettings, base: &Config) -> Result<Config, TransportError> {
    settings.validate()?;
    let mut config = base.clone();
    let prefix = iox_prefix(&settings.run_id);
    config.global.prefix = FileName::new(prefix.as_bytes())
        .map_err(|e| TransportError::iox(format!("prefix {prefix:?}"), e))?;
    let worst = Channel::ALL.iter().map(|&c| sizing(c, settings)).fold(
        sizing(Channel::Model, settings),
        |a, b| Sizing {
            publishers: a.publishers.max(b.publishers),
            subscribers: a.subscribers.max(b.subscribers),
            nodes: a.nodes.max(b.nodes),
            buffer: a.buffer.max(b.buffer),
            history: a.history.max(b.history),
        },
    );
    let ps = &mut config.defaults.publish_subscribe;
    ps.max_publishers = ps.max_publishers.max(worst.publishers);
    ps.max_subscribers = ps.max_subscribers.max(worst.subscribers);
    ps.max_nodes = ps.max_nodes.max(worst.nodes);
    let ev = &mut config.defaults.event;
    ev.max_listeners = ev.max_listeners.max(worst.nodes);
    ev.max_notifiers = ev.max_notifiers.max(worst.nodes);
    ev.max_nodes = ev.max_nodes.max(worst.nodes);
    Ok(config)
}

/// A node seen by [`Iceoryx2Transport::nodes`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeEntry {
    /// Node name (`learner`, `actor-0`...), if its details were readable.
    pub name: Option<String>,
    /// Process id, if known.
    pub pid: Option<i32>,
    /// Whether the owning process is alive.
    pub alive: bool,
}

/// What [`Iceoryx2Transport::cleanup_stale`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CleanupReport {
    /// Live nodes left alone.
    pub alive: usize,
    /// Dead nodes whose resources were removed.
    pub removed: usize,
    /// Dead nodes that could not be removed (permissions, another process cleaning).
    pub failed: usize,
}

/// The iceoryx2 transport of one run.
#[derive(Debug, Clone)]
pub struct Iceoryx2Transport {
    settings: TransportSettings,
    config: Config,
}

impl Iceoryx2Transport {
    /// The transport for `settings`, starting from iceoryx2's built-in defaults.
    pub fn new(settings: TransportSettings) -> Result<Self, TransportError> {
        Self::with_base_config(settings, &Config::default())
    }

    /// The transport for `settings`, starting from an iceoryx2 configuration file (its prefix and
    /// too-low port limits are overridden).
    pub fn with_config_file(
        settings: TransportSettings,
        path: &StdPath,
    ) -> Result<Self, TransportError> {
        let text = path
            .to_str()
            .ok_or_else(|| TransportError::iox("config path", path))?;
        let file = FilePath::new(text.as_bytes())
            .map_err(|e| TransportError::iox(format!("config path {text}"), e))?;
        let base = Config::from_file(&file)
            .map_err(|e| TransportError::iox(format!("reading {text}"), e))?;
        Self::with_base_config(settings, &base)
    }

    /// The transport for `settings`, starting from `base`.
    pub fn with_base_config(
        settings: TransportSettings,
        base: &Config,
    ) -> Result<Self, TransportError> {
        let config = run_config(&settings, base)?;
        Ok(Self { settings, config })
    }

    /// The run's iceoryx2 configuration.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The run's settings.
    pub fn settings(&self) -> &TransportSettings {
        &self.settings
    }

    /// Opens the endpoint of `role` (the concrete type; [`Transport::endpoint`] boxes it).
    pub fn open(&self, role: Role) -> Result<Iceoryx2Endpoint, TransportError> {
        Iceoryx2Endpoint::open(role, &self.settings, &self.config)
    }

    /// Lists the run's nodes (those under its prefix).
    pub fn nodes(&self) -> Result<Vec<NodeEntry>, TransportError> {
        let mut out = Vec::new();
        Node::<Svc>::list(&self.config, |state| {
            let entry = |details: &Option<::iceoryx2::node::NodeDetails>, alive| NodeEntry {
                name: details.as_ref().map(|d| d.name().as_str().to_string()),
                pid: details.as_ref().map(|d| d.process_id().value()),
                alive,
            };
            match &state {
                NodeState::Alive(v) => out.push(entry(v.details(), true)),
                NodeState::Dead(v) => out.push(entry(v.details(), false)),
                NodeState::Inaccessible(_) | NodeState::Undefined(_) => out.push(NodeEntry {
                    name: None,
                    pid: None,
                    alive: false,
                }),
            }
            CallbackProgression::Continue
        })
        .map_err(|e| TransportError::iox("listing nodes", e))?;
        Ok(out)
    }

    /// Removes the run's last shared-memory file once no node of the run is left: iceoryx2 keeps
    /// a 16-byte node counter per prefix (`<prefix>..._node.0_10_0.global_mgmt` in `/dev/shm`)
    /// after every node is gone. Call it when the run is over (the coordinator, after reaping every
    /// child; a test, after dropping its endpoints). Returns `Ok(false)` and removes nothing while
    /// any node of the run (alive or dead) is listed.
    pub fn remove_run_residue(&self) -> Result<bool, TransportError> {
        if !self.nodes()?.is_empty() {
            return Ok(false);
        }
        // SAFETY: iceoryx2 requires that no process uses the prefix's domain. No node of the run
        // exists (checked just above), and the caller promises that the run is over, so no node
        // will be created under this run's prefix.
        unsafe { ::iceoryx2::testing::remove_global_mgmt_segment::<Svc>(&self.config) }
            .map_err(|e| TransportError::iox("removing the node counter", e))
    }

    /// Removes the resources of every dead node of the run. Call it at start (before opening
    /// endpoints) and after reaping a crashed child.
    pub fn cleanup_stale(&self) -> Result<CleanupReport, TransportError> {
        let mut report = CleanupReport::default();
        Node::<Svc>::list(&self.config, |state| {
            match state {
                NodeState::Alive(_) => report.alive += 1,
                NodeState::Dead(dead) => {
                    let name = dead.details().as_ref().map(|d| d.name().as_str().to_string());
                    match dead.try_remove_stale_resources() {
                        Ok(()) => {
                            tracing::info!(node = ?name, "removed stale resources of a dead node");
                            report.removed += 1;
                        }
                        Err(e) => {
                            tracing::warn!(node = ?name, error = ?e, "cannot remove stale resources");
                            report.failed += 1;
                        }
                    }
                }
                NodeState::Inaccessible(id) | NodeState::Undefined(id) => {
                    tracing::warn!(node = ?id, "node in an inaccessible or undefined state");
                    report.failed += 1;
                }
            }
            CallbackProgression::Continue
        })
        .map_err(|e| TransportError::iox("listing nodes", e))?;
        Ok(report)
    }
}

impl Transport for Iceoryx2Transport {
    fn endpoint(&self, role: Role) -> Result<Box<dyn Endpoint>, TransportError> {
        Ok(Box::new(self.open(role)?))
    }
}

/// The snapshot publisher, created on the first publish for the snapshot's size.
struct SnapshotPort {
    factory: PubSubFactory<Svc, [u8], SnapshotHeader>,
    publisher: Option<(SnapshotPublisher, usize)>,
}

/// One role's endpoint on an [`Iceoryx2Transport`]: an iceoryx2 node with the ports of its role.
pub struct Iceoryx2Endpoint {
    role: Role,
    settings: TransportSettings,
    snapshot_port: Option<SnapshotPort>,
    snapshot_sub: Option<SnapshotSubscriber>,
    /// Frame publishers by channel.
    publishers: Vec<(Channel, FramePublisher)>,
    /// Frame subscribers, control first.
    subscribers: Vec<(Channel, FrameSubscriber)>,
    /// Notifiers of the channels this role publishes on.
    notifiers: Vec<(Channel, Notifier<Svc>)>,
    /// Listeners of the channels this role subscribes to.
    listeners: Vec<(Channel, Listener<Svc>)>,
    waitset: WaitSet<Svc>,
    /// Latest-value frames replayed to late joiners: (channel, agent or actor) -> frame.
    replay: BTreeMap<(Channel, u32), Vec<u8>>,
    /// Buffer of the last snapshot delivered, reused for the next one of the same size once
    /// nobody else holds it ([`wire::open_snapshot_into`]).
    snapshot_spare: Option<std::sync::Arc<[u8]>>,
    inbox: Inbox,
    // Dropped last: the ports above belong to it.
    node: Node<Svc>,
}

impl Debug for Iceoryx2Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Iceoryx2Endpoint")
            .field("role", &self.role)
            .field("run_id", &self.settings.run_id)
            .field("node", self.node.name())
            .field("stats", &self.inbox.stats)
            .finish_non_exhaustive()
    }
}

fn open_pubsub<H: Debug + ZeroCopySend>(
    node: &Node<Svc>,
    settings: &TransportSettings,
    channel: Channel,
) -> Result<PubSubFactory<Svc, [u8], H>, TransportError> {
    let name = service_name(&settings.run_id, channel);
    let sname = ServiceName::new(&name)
        .map_err(|e| TransportError::iox(format!("service name {name}"), e))?;
    let s = sizing(channel, settings);
    node.service_builder(&sname)
        .publish_subscribe::<[u8]>()
        .user_header::<H>()
        .max_publishers(s.publishers)
        .max_subscribers(s.subscribers)
        .max_nodes(s.nodes)
        .subscriber_max_buffer_size(s.buffer)
        .subscriber_max_borrowed_samples(1)
        .history_size(s.history)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| TransportError::iox(format!("opening service {name}"), e))
}

fn open_event(
    node: &Node<Svc>,
    settings: &TransportSettings,
    channel: Channel,
) -> Result<::iceoryx2::service::port_factory::event::PortFactory<Svc>, TransportError> {
    let name = event_service_name(&settings.run_id, channel);
    let sname = ServiceName::new(&name)
        .map_err(|e| TransportError::iox(format!("service name {name}"), e))?;
    let n = sizing(channel, settings).nodes;
    node.service_builder(&sname)
        .event()
        .max_listeners(n)
        .max_notifiers(n)
        .max_nodes(n)
        .open_or_create()
        .map_err(|e| TransportError::iox(format!("opening event service {name}"), e))
}

/// Order in which subscribers are drained: a stop first.
fn drain_priority(channel: Channel) -> u8 {
    match channel {
        Channel::Control => 0,
        Channel::Model => 1,
        Channel::Prefs => 2,
        Channel::History => 3,
        Channel::Status => 4,
    }
}

/// The ports of one role, opened channel by channel when its endpoint opens.
#[derive(Default)]
struct Ports {
    snapshot_port: Option<SnapshotPort>,
    snapshot_sub: Option<SnapshotSubscriber>,
    publishers: Vec<(Channel, FramePublisher)>,
    subscribers: Vec<(Channel, FrameSubscriber)>,
    notifiers: Vec<(Channel, Notifier<Svc>)>,
    listeners: Vec<(Channel, Listener<Svc>)>,
}

impl Ports {
    /// Every port `role` needs: per channel it publishes on or subscribes to, the data ports
    /// and the event ports; subscribers sorted by [`drain_priority`].
    fn open(
        node: &Node<Svc>,
        settings: &TransportSettings,
        role: Role,
    ) -> Result<Self, TransportError> {
        let mut ports = Self::default();
        for channel in Channel::ALL {
            let publishes = channel.published_by(role);
            let subscribes = channel.subscribed_by(role);
            if !publishes && !subscribes {
                continue;
            }
            if channel == Channel::Model {
                ports.open_snapshot(node, settings, publishes, subscribes)?;
            } else {
                ports.open_frames(node, settings, channel, publishes, subscribes)?;
            }
            ports.open_events(node, settings, channel, publishes, subscribes)?;
        }
        ports.subscribers.sort_by_key(|(c, _)| drain_priority(*c));
        Ok(ports)
    }

    /// The snapshot subscriber and/or the snapshot port (whose publisher is created on the
    /// first publish) of [`Channel::Model`].
    fn open_snapshot(
        &mut self,
        node: &Node<Svc>,
        settings: &TransportSettings,
        publishes: bool,
        subscribes: bool,
    ) -> Result<(), TransportError> {
        let channel = Channel::Model;
        let buffer = sizing(channel, settings).buffer;
        let factory = open_pubsub::<SnapshotHeader>(node, settings, channel)?;
        if subscribes {
            self.snapshot_sub = Some(
                factory
                    .subscriber_builder()
                    .buffer_size(buffer)
                    .create()
                    .map_err(|e| {
                        TransportError::iox(format!("creating {channel} subscriber"), e)
                    })?,
            );
        }
        if publishes {
            self.snapshot_port = Some(SnapshotPort {
                factory,
                publisher: None,
            });
        }
        Ok(())
    }

    /// The frame subscriber and/or publisher of a channel other than [`Channel::Model`].
    fn open_frames(
        &mut self,
        node: &Node<Svc>,
        settings: &TransportSettings,
        channel: Channel,
        publishes: bool,
        subscribes: bool,
    ) -> Result<(), TransportError> {
        let buffer = sizing(channel, settings).buffer;
        let factory = open_pubsub::<()>(node, settings, channel)?;
        if subscribes {
            self.subscribers.push((
                channel,
                factory
                    .subscriber_builder()
                    .buffer_size(buffer)
                    .create()
                    .map_err(|e| {
                        TransportError::iox(format!("creating {channel} subscriber"), e)
                    })?,
            ));
        }
        if publishes {
            let slots = buffer + 2;
            let mut builder = factory
                .publisher_builder()
                .initial_max_slice_len(settings.max_frame(channel))
                .allocation_strategy(AllocationStrategy::Static)
                .max_loaned_samples(1);
            if channel == Channel::History {
                builder = builder.override_sample_preallocation(move |worst| worst.min(slots));
            }
            let publisher = builder
                .create()
                .map_err(|e| TransportError::iox(format!("creating {channel} publisher"), e))?;
            self.publishers.push((channel, publisher));
        }
        Ok(())
    }

    /// The listener (if `subscribes`) and/or notifier (if `publishes`) of `channel`'s event
    /// service.
    fn open_events(
        &mut self,
        node: &Node<Svc>,
        settings: &TransportSettings,
        channel: Channel,
        publishes: bool,
        subscribes: bool,
    ) -> Result<(), TransportError> {
        let event = open_event(node, settings, channel)?;
        if subscribes {
            let l = event
                .listener_builder()
                .create()
                .map_err(|e| TransportError::iox(format!("creating {channel} listener"), e))?;
            self.listeners.push((channel, l));
        }
        if publishes {
            let n = event
                .notifier_builder()
                .create()
                .map_err(|e| TransportError::iox(format!("creating {channel} notifier"), e))?;
            self.notifiers.push((channel, n));
        }
        Ok(())
    }
}

impl Iceoryx2Endpoint {
    fn open(
        role: Role,
        settings: &TransportSettings,
        config: &Config,
    ) -> Result<Self, TransportError> {
        settings
            .ids
            .check_role(role)
            .map_err(TransportError::Settings)?;
        let node_name = role.to_string();
        let node = NodeBuilder::new()
            .name(&NodeName::new(&node_name).map_err(|e| TransportError::iox("node name", e))?)
            .config(config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| TransportError::iox(format!("creating node {node_name}"), e))?;
        let Ports {
            snapshot_port,
            snapshot_sub,
            publishers,
            subscribers,
            notifiers,
            listeners,
        } = Ports::open(&node, settings, role)?;
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| TransportError::iox("creating waitset", e))?;
        let ep = Self {
            role,
            settings: settings.clone(),
            snapshot_port,
            snapshot_sub,
            publishers,
            subscribers,
            notifiers,
            listeners,
            waitset,
            replay: BTreeMap::new(),
            snapshot_spare: None,
            inbox: Inbox::new(role, settings.clone()),
            node,
        };
        // Tell the publishers of what this role subscribes to that it is here (see module docs).
        for (channel, _) in &ep.notifiers {
            ep.notify(*channel, EVENT_JOINED)?;
        }
        tracing::debug!(role = %role, run = %settings.run_id, "iceoryx2 endpoint open");
        Ok(ep)
    }

    fn notify(&self, channel: Channel, id: EventId) -> Result<(), TransportError> {
        if let Some((_, n)) = self.notifiers.iter().find(|(c, _)| *c == channel) {
            n.notify_with_custom_event_id(id)
                .map_err(|e| TransportError::iox(format!("notifying {channel}"), e))?;
        }
        Ok(())
    }

    /// Copies one encoded frame into shared memory and sends it (no notify).
    fn put_frame(&self, channel: Channel, frame: &[u8]) -> Result<(), TransportError> {
        let Some((_, publisher)) = self.publishers.iter().find(|(c, _)| *c == channel) else {
            return Err(TransportError::NotPermitted {
                role: self.role,
                channel,
            });
        };
        let max = self.settings.max_frame(channel);
        if frame.len() > max {
            return Err(TransportError::TooLarge {
                channel,
                len: frame.len(),
                max,
            });
        }
        let sample = publisher
            .loan_slice_uninit(frame.len())
            .map_err(|e| TransportError::iox(format!("loaning {channel}"), e))?;
        sample
            .write_from_slice(frame)
            .send()
            .map_err(|e| TransportError::iox(format!("sending {channel}"), e))?;
        Ok(())
    }

    /// Sends raw frame bytes on `channel` and notifies, bypassing every check but the size limit
    /// (the rejection tests forge frames with it).
    fn send_frame(&mut self, channel: Channel, frame: &[u8]) -> Result<(), TransportError> {
        self.put_frame(channel, frame)?;
        self.notify(channel, EVENT_DATA)?;
        self.inbox.stats.sent += 1;
        Ok(())
    }

    /// Publishes snapshot bytes with the given header and notifies (no checks on the header).
    fn send_snapshot(
        &mut self,
        header: SnapshotHeader,
        bytes: &[u8],
    ) -> Result<(), TransportError> {
        let Some(port) = self.snapshot_port.as_mut() else {
            return Err(TransportError::NotPermitted {
                role: self.role,
                channel: Channel::Model,
            });
        };
        if port
            .publisher
            .as_ref()
            .is_none_or(|(_, max)| *max < bytes.len())
        {
            // Drop the old publisher first: the service allows 2 (one for a restarted learner).
            port.publisher = None;
            let publisher = port
                .factory
                .publisher_builder()
                .initial_max_slice_len(bytes.len())
                .allocation_strategy(AllocationStrategy::Static)
                .max_loaned_samples(1)
                .override_sample_preallocation(|worst| worst.min(SNAPSHOT_SLOTS))
                .create()
                .map_err(|e| TransportError::iox("creating model publisher", e))?;
            port.publisher = Some((publisher, bytes.len()));
        }
        let Some((publisher, _)) = port.publisher.as_ref() else {
            return Err(TransportError::iox("model publisher", "missing"));
        };
        let mut sample = publisher
            .loan_slice_uninit(bytes.len())
            .map_err(|e| TransportError::iox("loaning a snapshot", e))?;
        *sample.user_header_mut() = header;
        sample
            .write_from_slice(bytes)
            .send()
            .map_err(|e| TransportError::iox("sending a snapshot", e))?;
        self.notify(Channel::Model, EVENT_DATA)?;
        self.inbox.stats.sent += 1;
        Ok(())
    }

    /// Answers a late joiner: delivers the snapshot history and replays latest-value frames.
    fn serve_joiner(&mut self) -> Result<(), TransportError> {
        if let Some((publisher, _)) = self
            .snapshot_port
            .as_ref()
            .and_then(|p| p.publisher.as_ref())
        {
            publisher
                .update_connections()
                .map_err(|e| TransportError::iox("updating model connections", e))?;
            self.notify(Channel::Model, EVENT_DATA)?;
        }
        let mut touched = Vec::new();
        for ((channel, _), frame) in &self.replay {
            self.put_frame(*channel, frame)?;
            self.inbox.stats.sent += 1;
            if !touched.contains(channel) {
                touched.push(*channel);
            }
        }
        for channel in touched {
            self.notify(channel, EVENT_DATA)?;
        }
        Ok(())
    }

    /// Consumes pending notifications; serves joiners if one announced itself.
    fn drain_listeners(&mut self) -> Result<(), TransportError> {
        let mut joined = false;
        for (channel, listener) in &self.listeners {
            let serves = matches!(
                (self.role, channel),
                (Role::Learner, Channel::History) | (Role::Coordinator, Channel::Status)
            );
            listener
                .try_wait(|e| joined |= serves && e.id == EVENT_JOINED)
                .map_err(|e| TransportError::iox(format!("draining {channel} listener"), e))?;
        }
        if joined {
            self.serve_joiner()?;
        }
        Ok(())
    }

    /// Moves every available sample into the inbox (decoded and validated).
    fn drain_subscribers(&mut self) -> Result<(), TransportError> {
        for (channel, sub) in &self.subscribers {
            while let Some(sample) = sub
                .receive()
                .map_err(|e| TransportError::iox(format!("receiving {channel}"), e))?
            {
                self.inbox.accept_frame(*channel, sample.payload());
            }
        }
        if let Some(sub) = &self.snapshot_sub {
            while let Some(sample) = sub
                .receive()
                .map_err(|e| TransportError::iox("receiving a snapshot", e))?
            {
                let opened = wire::open_snapshot_into(
                    sample.user_header(),
                    sample.payload(),
                    &mut self.snapshot_spare,
                );
                self.inbox.accept_snapshot(opened);
            }
        }
        Ok(())
    }

    /// Blocks on the listeners until one fires or `timeout` passes.
    fn wait(&self, timeout: Duration) -> Result<(), TransportError> {
        let mut guards = Vec::with_capacity(self.listeners.len());
        for (channel, listener) in &self.listeners {
            guards.push(
                self.waitset
                    .attach_notification(listener)
                    .map_err(|e| TransportError::iox(format!("attaching {channel} listener"), e))?,
            );
        }
        if guards.is_empty() {
            std::thread::sleep(timeout.min(Duration::from_secs(3600)));
            return Ok(());
        }
        // The callback only wakes us; the listeners are drained by the caller.
        self.waitset
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
            .map_err(|e| TransportError::iox("waiting", e))?;
        Ok(())
    }
}

impl Endpoint for Iceoryx2Endpoint {
    fn role(&self) -> Role {
        self.role
    }

    fn send(&mut self, msg: &Message) -> Result<(), TransportError> {
        let (channel, frame) = prepare(self.role, &self.settings, msg)?;
        self.send_frame(channel, &frame)?;
        match msg {
            Message::Preferences(p) => {
                self.replay.insert((channel, p.agent), frame);
            }
            Message::Assignment(a) => {
                self.replay.insert((channel, a.actor), frame);
            }
            Message::Stop(_) => {
                self.replay.insert((channel, STOP_KEY), frame);
            }
            Message::History(_)
            | Message::Collected(_)
            | Message::Heartbeat(_)
            | Message::Status(_) => {}
        }
        Ok(())
    }

    fn publish_snapshot(&mut self, snapshot: &ModelSnapshot) -> Result<(), TransportError> {
        let header = super::prepare_snapshot(self.role, snapshot)?;
        self.send_snapshot(header, &snapshot.bytes)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Incoming>, TransportError> {
        let deadline = Instant::now().checked_add(timeout);
        loop {
            if let Some(msg) = self.inbox.pop() {
                return Ok(Some(msg));
            }
            self.drain_listeners()?;
            self.drain_subscribers()?;
            if let Some(msg) = self.inbox.pop() {
                return Ok(Some(msg));
            }
            let remaining = match deadline {
                Some(d) => d.saturating_duration_since(Instant::now()),
                None => Duration::MAX,
            };
            if remaining.is_zero() {
                return Ok(None);
            }
            self.wait(remaining)?;
        }
    }

    fn stats(&self) -> EndpointStats {
        self.inbox.stats
    }
}

#[cfg(test)]
mod tests {
    use std::process::{Child, Command, Stdio};
    use std::sync::atomic::{AtomicU32, Ordering};

    use super::*;
    use crate::protocol::*;
    use crate::transport::test_support::*;
    use crate::transport::{RejectReason, Rejection};

    const T: Duration = Duration::from_secs(10);
    const PEER_ENV: &str = "PEPPER_IPC_PEER";
    const PEER_TEST: &str = "transport::iceoryx2::tests::peer_process";

    /// A run id unique to this test and process.
    fn run_id(name: &str) -> String {
        static N: AtomicU32 = AtomicU32::new(0);
        format!(
            "t{}-{}-{name}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        )
    }

    fn transport(name: &str) -> Iceoryx2Transport {
        Iceoryx2Transport::new(TransportSettings::new(run_id(name), 3, 2)).unwrap()
    }

    /// Checks that the test left no node behind and removes the run's last file.
    fn finish(t: &Iceoryx2Transport) {
        assert_eq!(t.nodes().unwrap(), vec![], "every endpoint was dropped");
        assert!(t.remove_run_residue().unwrap());
    }

    /// Receives the next message, skipping nothing; panics on timeout.
    fn recv(ep: &mut dyn Endpoint) -> Incoming {
        match ep.recv(T) {
            Ok(Some(m)) => m,
            other => panic!("{}: expected a message, got {other:?}", ep.role()),
        }
    }

    #[test]
    fn run_config_isolates_and_sizes() {
        let settings = TransportSettings::new("cfg-test", 150, 16);
        let c = run_config(&settings, &Config::default()).unwrap();
        assert_eq!(
            c.global.prefix.as_bytes(),
            iox_prefix("cfg-test").as_bytes()
        );
        assert!(iox_prefix("cfg-test").starts_with("pp_cfg-test_"));
        assert!(c.defaults.publish_subscribe.max_publishers >= 18);
        assert!(c.defaults.publish_subscribe.max_subscribers >= 19);
        assert!(c.defaults.event.max_listeners >= 22);
        assert_eq!(sizing(Channel::Prefs, &settings).buffer, 166);
        assert_eq!(sizing(Channel::Model, &settings).history, 1);
    }

    #[test]
    fn prefixes_are_short_distinct_and_stable() {
        let long = "frozenlake-short-term-control-20261224-104049-28429";
        let p = iox_prefix(long);
        assert_eq!(
            p,
            iox_prefix(long),
            "every process of a run computes the same prefix"
        );
        assert!(p.starts_with("pp_frozenlake-s_"), "{p}");
        assert_eq!(p.len(), 29);
        assert!(iox_prefix(&"x".repeat(500)).len() <= 29);
        assert_ne!(
            iox_prefix(long),
            iox_prefix(&long.replace("28429", "28430"))
        );
        assert_eq!(
            iox_prefix("a/b c"),
            format!("pp_abc_{}_", &crate::digest::sha256_hex(b"a/b c")[..12])
        );
    }

    #[test]
    fn a_run_with_a_long_name_opens_every_endpoint() {
        // The run id of a long config name: with the run id in the prefix, the listeners'
        // socket paths went past 108 bytes and creating them failed.
        let name = format!(
            "{}-long-config-name-control-20261224-104049-28429",
            run_id("l")
        );
        let t = Iceoryx2Transport::new(TransportSettings::new(name, 3, 2)).unwrap();
        crate::transport::suite::every_message_kind_round_trips(&t);
        finish(&t);
    }

    #[test]
    fn two_nodes_exchange_every_message_kind() {
        let t = transport("kinds");
        crate::transport::suite::every_message_kind_round_trips(&t);
        finish(&t);
    }

    #[test]
    fn senders_are_checked() {
        let t = transport("senders");
        crate::transport::suite::senders_are_checked(&t);
        finish(&t);
    }

    #[test]
    fn a_late_joiner_gets_the_latest_snapshot_prefs_and_assignment() {
        let t = transport("late");
        crate::transport::suite::a_late_joiner_gets_the_latest_snapshot_prefs_and_assignment(&t);
        finish(&t);
    }

    #[test]
    fn bad_checksum_and_bad_frames_are_refused() {
        let t = transport("refuse");
        let mut learner = t.open(Role::Learner).unwrap();
        let mut actor = t.open(Role::Actor(0)).unwrap();

        let snap = snapshot(5, 4096);
        let mut header = wire::snapshot_header(&snap);
        header.checksum ^= 0x10;
        learner.send_snapshot(header, &snap.bytes).unwrap();
        match recv(&mut actor) {
            Incoming::Rejected(Rejection {
                channel: Channel::Model,
                reason,
            }) => {
                assert!(
                    matches!(
                        reason,
                        RejectReason::Invalid(ProtocolError::Checksum { .. })
                    ),
                    "{reason:?}"
                )
            }
            other => panic!("expected a refused snapshot, got {other:?}"),
        }

        learner
            .send_frame(Channel::Prefs, b"garbage bytes")
            .unwrap();
        let old = wire::encode_with_version(&Message::Preferences(prefs(0, 0)), 0).unwrap();
        learner.send_frame(Channel::Prefs, &old).unwrap();
        let unknown = wire::encode(&Message::Preferences(prefs(7, 0))).unwrap();
        learner.send_frame(Channel::Prefs, &unknown).unwrap();
        let reasons: Vec<_> = (0..3)
            .map(|_| match recv(&mut actor) {
                Incoming::Rejected(r) => r.reason,
                other => panic!("expected a rejection, got {other:?}"),
            })
            .collect();
        assert!(matches!(
            reasons[0],
            RejectReason::Wire(wire::WireError::BadMagic { .. })
        ));
        assert!(matches!(
            reasons[1],
            RejectReason::Wire(wire::WireError::Version { found: 0, .. })
        ));
        assert!(matches!(
            reasons[2],
            RejectReason::Invalid(ProtocolError::UnknownAgent { .. })
        ));
        assert_eq!(actor.stats().rejected, 4);

        // The good path still works after the refusals.
        learner.publish_snapshot(&snap).unwrap();
        assert_eq!(recv(&mut actor), Incoming::Snapshot(snap));
        drop((learner, actor));
        finish(&t);
    }

    #[test]
    fn recv_times_out_without_traffic() {
        let t = transport("timeout");
        crate::transport::suite::recv_times_out_without_traffic(&t);
        finish(&t);
    }

    fn spawn_peer(mode: &str, run: &str) -> Child {
        let exe = std::env::current_exe().unwrap();
        Command::new(exe)
            .args(["--exact", PEER_TEST, "--nocapture", "--test-threads=1"])
            .env(PEER_ENV, format!("{mode}:{run}"))
            .stdin(Stdio::null())
            .spawn()
            .unwrap()
    }

    /// The peer side of the cross-process tests: does nothing unless started by `spawn_peer`.
    #[test]
    fn peer_process() {
        let Ok(spec) = std::env::var(PEER_ENV) else {
            return;
        };
        let (mode, run) = spec.split_once(':').unwrap();
        let t = Iceoryx2Transport::new(TransportSettings::new(run, 3, 2)).unwrap();
        match mode {
            "actor" => {
                let mut actor = t.open(Role::Actor(0)).unwrap();
                let (mut snap, mut pref, mut assignment) = (None, None, None);
                while snap.is_none() || pref.is_none() || assignment.is_none() {
                    match recv(&mut actor) {
                        Incoming::Snapshot(s) => snap = Some(s),
                        Incoming::Preferences(p) => pref = Some(p),
                        Incoming::Assignment(a) => assignment = Some(a),
                        other => panic!("peer got {other:?}"),
                    }
                }
                assert_eq!(snap, Some(snapshot(9, 1 << 20)));
                assert_eq!(pref, Some(prefs(1, 4)));
                assert_eq!(
                    assignment,
                    Some(Assignment {
                        actor: 0,
                        agents: vec![1],
                        epoch: 2
                    })
                );
                actor.send(&Message::History(history(1, 4, 0))).unwrap();
                actor
                    .send(&Message::Heartbeat(heartbeat(Role::Actor(0), 1)))
                    .unwrap();
                actor
                    .send(&Message::Status(status(Role::Actor(0))))
                    .unwrap();
                loop {
                    match recv(&mut actor) {
                        Incoming::Stop(s) => {
                            assert_eq!(s.reason, StopReason::Finished);
                            break;
                        }
                        Incoming::Preferences(p) => assert_eq!(p, prefs(1, 4), "only replays"),
                        other => panic!("peer got {other:?}"),
                    }
                }
            }
            "hang" => {
                let mut actor = t.open(Role::Actor(1)).unwrap();
                actor
                    .send(&Message::Status(status(Role::Actor(1))))
                    .unwrap();
                std::thread::sleep(Duration::from_secs(120));
            }
            other => panic!("unknown peer mode {other}"),
        }
    }

    #[test]
    fn messages_cross_processes() {
        let t = transport("xproc");
        let run = t.settings().run_id.clone();
        let mut learner = t.open(Role::Learner).unwrap();
        let mut coord = t.open(Role::Coordinator).unwrap();
        // Everything is published before the peer exists: it must arrive as a late joiner.
        learner.publish_snapshot(&snapshot(9, 1 << 20)).unwrap();
        learner.send(&Message::Preferences(prefs(1, 4))).unwrap();
        coord
            .send(&Message::Assignment(Assignment {
                actor: 0,
                agents: vec![1],
                epoch: 2,
            }))
            .unwrap();

        let mut child = spawn_peer("actor", &run);
        let learner_side = std::thread::spawn(move || {
            let deadline = Instant::now() + Duration::from_secs(60);
            loop {
                match learner.recv_until(deadline).unwrap() {
                    Some(Incoming::History(h)) => break h,
                    Some(Incoming::Assignment(_)) => {} // the learner subscribes to control too
                    other => panic!("learner: expected the peer's history, got {other:?}"),
                }
            }
        });
        let deadline = Instant::now() + Duration::from_secs(60);
        let (mut hb, mut st) = (None, None);
        while hb.is_none() || st.is_none() {
            match coord.recv_until(deadline).unwrap() {
                Some(Incoming::Heartbeat(h)) => hb = Some(h),
                Some(Incoming::Status(s)) => st = Some(s),
                Some(other) => panic!("coordinator got {other:?}"),
                None => panic!("coordinator: nothing from the peer"),
            }
        }
        assert_eq!(learner_side.join().unwrap(), history(1, 4, 0));
        let hb = hb.unwrap();
        assert_eq!(hb.role, Role::Actor(0));
        assert_eq!(hb.pid, child.id());
        assert_eq!(st.unwrap().role, Role::Actor(0));
        coord
            .send(&Message::Stop(Stop {
                reason: StopReason::Finished,
            }))
            .unwrap();
        let code = child.wait().unwrap();
        assert!(code.success(), "peer exited with {code}");
        assert_eq!(
            t.nodes().unwrap().len(),
            1,
            "the peer left no node behind (only the coordinator is left)"
        );
        drop(coord);
        finish(&t);
    }

    #[test]
    fn cleanup_removes_a_killed_peers_node() {
        let t = transport("cleanup");
        let run = t.settings().run_id.clone();
        let mut coord = t.open(Role::Coordinator).unwrap();
        let mut learner = t.open(Role::Learner).unwrap();
        let mut child = spawn_peer("hang", &run);
        match coord.recv(Duration::from_secs(60)).unwrap() {
            Some(Incoming::Status(s)) => assert_eq!(s.role, Role::Actor(1)),
            other => panic!("expected the peer's status, got {other:?}"),
        }
        child.kill().unwrap();
        child.wait().unwrap(); // reap: a zombie still looks alive
        // Publishing to the dead peer's ports neither blocks nor fails.
        for v in 0..40 {
            learner.send(&Message::Preferences(prefs(2, v))).unwrap();
        }
        learner.publish_snapshot(&snapshot(1, 1 << 16)).unwrap();

        let nodes = t.nodes().unwrap();
        assert!(
            nodes
                .iter()
                .any(|n| !n.alive && n.name.as_deref() == Some("actor-1")),
            "the killed peer's node is dead: {nodes:?}"
        );
        let report = t.cleanup_stale().unwrap();
        assert_eq!(report.removed, 1, "{report:?}");
        assert_eq!(report.failed, 0);
        let nodes = t.nodes().unwrap();
        assert!(
            nodes.iter().all(|n| n.alive),
            "no stale node left: {nodes:?}"
        );
        assert_eq!(
            nodes.len(),
            2,
            "only the coordinator and the learner: {nodes:?}"
        );

        // The actor's role can be opened again and works: it gets the latest snapshot and prefs.
        let mut actor = t.open(Role::Actor(1)).unwrap();
        actor
            .send(&Message::Heartbeat(heartbeat(Role::Actor(1), 1)))
            .unwrap();
        assert_eq!(
            recv(&mut coord),
            Incoming::Heartbeat(heartbeat(Role::Actor(1), 1))
        );
        assert_eq!(learner.recv(Duration::from_millis(100)).unwrap(), None);
        let mut got = Vec::new();
        while let Some(m) = actor.recv(Duration::from_millis(200)).unwrap() {
            got.push(m);
        }
        assert!(
            got.contains(&Incoming::Snapshot(snapshot(1, 1 << 16))),
            "{got:?}"
        );
        assert!(
            got.contains(&Incoming::Preferences(prefs(2, 39))),
            "{got:?}"
        );
        assert!(
            t.remove_run_residue().is_ok_and(|removed| !removed),
            "refused while nodes exist"
        );
        drop((actor, coord, learner));
        finish(&t);
    }
}
