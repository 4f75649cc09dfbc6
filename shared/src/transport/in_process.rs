//! In-process transport: every role is a thread of one process and messages travel over crossbeam
//! channels, for `--in-process` runs and fast tests.
//!
//! It behaves like the iceoryx2 transport where it matters: messages travel encoded by
//! [`crate::wire`] and are decoded and validated by the receiver (so the rejection path is the
//! same), snapshots carry a [`SnapshotHeader`] whose checksum the receiver verifies, a receiver
//! holds at most one undelivered snapshot (the latest), and an endpoint opened late gets the latest
//! snapshot, the latest preferences of every agent, every actor's latest assignment and a stop.
//! Snapshot bytes are shared (`Arc`), not copied, between receivers.
//!
//! Each endpoint owns one unbounded crossbeam channel (its inbox); [`Endpoint::recv`] blocks on it
//! with a deadline.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crossbeam::channel::{Receiver, RecvTimeoutError, Sender, unbounded};

use super::{
    Endpoint, EndpointStats, Inbox, Incoming, Transport, TransportError, TransportSettings, prepare,
};
use crate::protocol::{Channel, Message, ModelSnapshot, Role, SnapshotHeader};
use crate::wire;

/// A snapshot as it travels: header and shared bytes.
#[derive(Debug, Clone)]
struct Snap {
    header: SnapshotHeader,
    bytes: Arc<[u8]>,
}

/// What the hub puts into an endpoint's inbox.
#[derive(Debug)]
enum Delivery {
    /// An encoded message frame received on a channel.
    Frame(Channel, Arc<[u8]>),
    /// The endpoint's snapshot slot was filled.
    Snapshot,
}

/// One registered endpoint.
#[derive(Debug)]
struct Peer {
    id: u64,
    tx: Sender<Delivery>,
    /// Latest undelivered snapshot (latest-value semantics).
    snapshot: Arc<Mutex<Option<Snap>>>,
}

#[derive(Debug, Default)]
struct HubState {
    peers: BTreeMap<Role, Peer>,
    next_id: u64,
    /// Latest snapshot, for late joiners.
    snapshot: Option<Snap>,
    /// Latest preferences frame per agent, for late joiners.
    prefs: BTreeMap<u32, Arc<[u8]>>,
    /// Latest assignment frame per actor, for late joiners.
    assignments: BTreeMap<u32, Arc<[u8]>>,
    /// The stop frame, once sent.
    stop: Option<Arc<[u8]>>,
}

#[derive(Debug)]
struct Hub {
    settings: TransportSettings,
    state: Mutex<HubState>,
}

/// Locks a mutex, recovering the data if another thread panicked while holding it (the hub's
/// state stays consistent: every update is a single insert or push).
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl Peer {
    /// Delivers a frame; false if the endpoint is gone.
    fn frame(&self, channel: Channel, frame: &Arc<[u8]>) -> bool {
        self.tx
            .send(Delivery::Frame(channel, Arc::clone(frame)))
            .is_ok()
    }

    /// Replaces the endpoint's pending snapshot and wakes it; false if the endpoint is gone.
    fn snapshot(&self, snap: &Snap) -> bool {
        *lock(&self.snapshot) = Some(snap.clone());
        self.tx.send(Delivery::Snapshot).is_ok()
    }
}

impl HubState {
    /// Calls `deliver` for every endpoint subscribed to `channel`; drops endpoints that are gone.
    fn broadcast(&mut self, channel: Channel, mut deliver: impl FnMut(&Peer) -> bool) {
        self.peers
            .retain(|role, peer| !channel.subscribed_by(*role) || deliver(peer));
    }
}

/// The in-process transport: a hub shared by the endpoints of all roles (clone it freely).
#[derive(Debug, Clone)]
pub struct InProcessTransport {
    hub: Arc<Hub>,
}

impl InProcessTransport {
    /// A new hub for the run described by `settings`.
    pub fn new(settings: TransportSettings) -> Result<Self, TransportError> {
        settings.validate()?;
        Ok(Self {
            hub: Arc::new(Hub {
                settings,
                state: Mutex::new(HubState::default()),
            }),
        })
    }

    /// Opens the endpoint of `role` (the concrete type; [`Transport::endpoint`] boxes it).
    ///
    /// The new endpoint immediately holds what a late joiner needs: the latest snapshot and
    /// preferences (actors) and the latest assignments and stop (learner, actors).
    pub fn open(&self, role: Role) -> Result<InProcessEndpoint, TransportError> {
        self.hub
            .settings
            .ids
            .check_role(role)
            .map_err(TransportError::Settings)?;
        let (tx, rx) = unbounded();
        let slot = Arc::new(Mutex::new(None));
        let mut st = lock(&self.hub.state);
        let id = st.next_id;
        st.next_id += 1;
        let peer = Peer {
            id,
            tx,
            snapshot: Arc::clone(&slot),
        };
        if let Some(snap) = st
            .snapshot
            .as_ref()
            .filter(|_| Channel::Model.subscribed_by(role))
        {
            peer.snapshot(snap);
        }
        if Channel::Prefs.subscribed_by(role) {
            for frame in st.prefs.values() {
                peer.frame(Channel::Prefs, frame);
            }
        }
        if Channel::Control.subscribed_by(role) {
            for frame in st.assignments.values().chain(st.stop.iter()) {
                peer.frame(Channel::Control, frame);
            }
        }
        st.peers.insert(role, peer);
        drop(st);
        Ok(InProcessEndpoint {
            role,
            hub: Arc::clone(&self.hub),
            id,
            rx,
            snapshot: slot,
            inbox: Inbox::new(role, self.hub.settings.clone()),
        })
    }

    /// Delivers raw bytes on `channel` to its subscribers as if a peer had sent them, bypassing
    /// the sender's checks: for tests of the rejection path.
    pub fn inject_frame(&self, channel: Channel, frame: &[u8]) {
        let frame: Arc<[u8]> = Arc::from(frame);
        lock(&self.hub.state).broadcast(channel, |p| p.frame(channel, &frame));
    }

    /// Delivers a snapshot with an arbitrary header to the actors, bypassing the sender's checks:
    /// for tests of checksum refusal. It does not become the latest snapshot for late joiners.
    pub fn inject_snapshot(&self, header: SnapshotHeader, bytes: &[u8]) {
        let snap = Snap {
            header,
            bytes: Arc::from(bytes),
        };
        lock(&self.hub.state).broadcast(Channel::Model, |p| p.snapshot(&snap));
    }
}

impl Transport for InProcessTransport {
    fn endpoint(&self, role: Role) -> Result<Box<dyn Endpoint>, TransportError> {
        Ok(Box::new(self.open(role)?))
    }
}

/// One role's endpoint on an [`InProcessTransport`]. `Send`: move it into the role's thread.
#[derive(Debug)]
pub struct InProcessEndpoint {
    role: Role,
    hub: Arc<Hub>,
    id: u64,
    rx: Receiver<Delivery>,
    snapshot: Arc<Mutex<Option<Snap>>>,
    inbox: Inbox,
}

impl InProcessEndpoint {
    fn handle(&mut self, delivery: Delivery) {
        match delivery {
            Delivery::Frame(channel, frame) => self.inbox.accept_frame(channel, &frame),
            Delivery::Snapshot => {
                // The slot may already be empty: two wake-ups for one coalesced snapshot.
                let snap = lock(&self.snapshot).take();
                if let Some(snap) = snap {
                    let checked =
                        wire::verify_snapshot(&snap.header, &snap.bytes).map(|()| ModelSnapshot {
                            version: snap.header.version,
                            bytes: snap.bytes,
                        });
                    self.inbox.accept_snapshot(checked);
                }
            }
        }
    }
}

impl Endpoint for InProcessEndpoint {
    fn role(&self) -> Role {
        self.role
    }

    fn send(&mut self, msg: &Message) -> Result<(), TransportError> {
        let (channel, frame) = prepare(self.role, &self.hub.settings, msg)?;
        let frame: Arc<[u8]> = frame.into();
        let mut st = lock(&self.hub.state);
        match msg {
            Message::Preferences(p) => {
                st.prefs.insert(p.agent, Arc::clone(&frame));
            }
            Message::Assignment(a) => {
                st.assignments.insert(a.actor, Arc::clone(&frame));
            }
            Message::Stop(_) => st.stop = Some(Arc::clone(&frame)),
            Message::History(_)
            | Message::Collected(_)
            | Message::Heartbeat(_)
            | Message::Status(_) => {}
        }
        st.broadcast(channel, |p| p.frame(channel, &frame));
        drop(st);
        self.inbox.stats.sent += 1;
        Ok(())
    }

    fn publish_snapshot(&mut self, snapshot: &ModelSnapshot) -> Result<(), TransportError> {
        let header = super::prepare_snapshot(self.role, snapshot)?;
        let snap = Snap {
            header,
            bytes: Arc::clone(&snapshot.bytes),
        };
        let mut st = lock(&self.hub.state);
        st.snapshot = Some(snap.clone());
        st.broadcast(Channel::Model, |p| p.snapshot(&snap));
        drop(st);
        self.inbox.stats.sent += 1;
        Ok(())
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Incoming>, TransportError> {
        let deadline = Instant::now().checked_add(timeout);
        loop {
            if let Some(msg) = self.inbox.pop() {
                return Ok(Some(msg));
            }
            let first = match deadline {
                Some(d) => self.rx.recv_deadline(d),
                None => self.rx.recv().map_err(|_| RecvTimeoutError::Disconnected),
            };
            match first {
                Ok(delivery) => self.handle(delivery),
                Err(RecvTimeoutError::Timeout) => return Ok(None),
                Err(RecvTimeoutError::Disconnected) => return Err(TransportError::Disconnected),
            }
            while let Ok(delivery) = self.rx.try_recv() {
                self.handle(delivery);
            }
        }
    }

    fn stats(&self) -> EndpointStats {
        self.inbox.stats
    }
}

impl Drop for InProcessEndpoint {
    fn drop(&mut self) {
        let mut st = lock(&self.hub.state);
        if st.peers.get(&self.role).is_some_and(|p| p.id == self.id) {
            st.peers.remove(&self.role);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::*;
    use crate::transport::test_support::*;
    use crate::transport::{RejectReason, Rejection};

    const T: Duration = Duration::from_millis(500);

    fn hub() -> InProcessTransport {
        InProcessTransport::new(TransportSettings::new("inproc", 3, 2)).unwrap()
    }

    fn recv(ep: &mut dyn Endpoint) -> Incoming {
        match ep.recv(T) {
            Ok(Some(m)) => m,
            other => panic!("{}: expected a message, got {other:?}", ep.role()),
        }
    }

    fn rejected(ep: &mut dyn Endpoint) -> RejectReason {
        match recv(ep) {
            Incoming::Rejected(Rejection { reason, .. }) => reason,
            other => panic!("expected a rejection, got {other:?}"),
        }
    }

    #[test]
    fn every_message_kind_round_trips() {
        crate::transport::suite::every_message_kind_round_trips(&hub());
    }

    #[test]
    fn recv_times_out_without_traffic() {
        crate::transport::suite::recv_times_out_without_traffic(&hub());
    }

    #[test]
    fn a_late_joiner_gets_the_latest_snapshot_prefs_and_assignment() {
        crate::transport::suite::a_late_joiner_gets_the_latest_snapshot_prefs_and_assignment(&hub());
    }

    #[test]
    fn undelivered_snapshots_coalesce_to_the_latest() {
        let t = hub();
        let mut learner = t.endpoint(Role::Learner).unwrap();
        let mut actor = t.endpoint(Role::Actor(0)).unwrap();
        for v in 1..=5 {
            learner.publish_snapshot(&snapshot(v, 32)).unwrap();
        }
        assert_eq!(recv(actor.as_mut()), Incoming::Snapshot(snapshot(5, 32)));
        assert_eq!(actor.recv(Duration::from_millis(10)).unwrap(), None);
    }

    #[test]
    fn validation_rejects_each_bad_case() {
        let t = hub();
        let mut actor = t.endpoint(Role::Actor(0)).unwrap();
        let mut learner = t.endpoint(Role::Learner).unwrap();

        let good = Message::Preferences(prefs(0, 0));
        let old = wire::encode_with_version(&good, PROTOCOL_VERSION + 1).unwrap();
        t.inject_frame(Channel::Prefs, &old);
        assert!(matches!(
            rejected(&mut actor),
            RejectReason::Wire(wire::WireError::Version { .. })
        ));

        let mut p = prefs(9, 0);
        t.inject_frame(
            Channel::Prefs,
            &wire::encode(&Message::Preferences(p.clone())).unwrap(),
        );
        assert!(matches!(
            rejected(&mut actor),
            RejectReason::Invalid(ProtocolError::UnknownAgent { agent: 9, .. })
        ));

        p = prefs(0, 0);
        p.concentrations[1] = f32::NAN;
        t.inject_frame(
            Channel::Prefs,
            &wire::encode(&Message::Preferences(p)).unwrap(),
        );
        assert!(matches!(
            rejected(&mut actor),
            RejectReason::Invalid(ProtocolError::NonFinite { .. })
        ));

        p = prefs(0, 0);
        p.rows = 3;
        t.inject_frame(
            Channel::Prefs,
            &wire::encode(&Message::Preferences(p)).unwrap(),
        );
        assert!(matches!(
            rejected(&mut actor),
            RejectReason::Invalid(ProtocolError::LengthMismatch { .. })
        ));

        t.inject_frame(Channel::Prefs, b"PEPR\x01\x00\x00\x00\xff\xff\xff");
        assert!(matches!(rejected(&mut actor), RejectReason::Wire(_)));
        t.inject_frame(Channel::Prefs, b"not a frame");
        assert!(matches!(
            rejected(&mut actor),
            RejectReason::Wire(wire::WireError::BadMagic { .. })
        ));

        let mut frame = wire::encode(&good).unwrap();
        frame.push(0);
        t.inject_frame(Channel::Prefs, &frame);
        assert!(matches!(
            rejected(&mut actor),
            RejectReason::Wire(wire::WireError::TrailingBytes { .. })
        ));

        t.inject_frame(Channel::Control, &wire::encode(&good).unwrap());
        assert!(matches!(
            rejected(&mut actor),
            RejectReason::WrongChannel { .. }
        ));
        assert!(matches!(
            rejected(&mut learner),
            RejectReason::WrongChannel { .. }
        ));

        let mut h = history(0, 0, 1);
        h.steps[0].post_sample.pop();
        t.inject_frame(
            Channel::History,
            &wire::encode(&Message::History(h)).unwrap(),
        );
        assert!(matches!(
            rejected(&mut learner),
            RejectReason::Invalid(ProtocolError::LengthMismatch { .. })
        ));

        let snap = snapshot(3, 100);
        let mut header = wire::snapshot_header(&snap);
        header.checksum ^= 1;
        t.inject_snapshot(header, &snap.bytes);
        assert!(matches!(
            rejected(&mut actor),
            RejectReason::Invalid(ProtocolError::Checksum { .. })
        ));

        // Rejections are counted, never delivered as messages; the good path still works.
        assert_eq!(actor.stats().rejected, 9);
        assert_eq!(actor.stats().received, 0);
        learner.send(&good).unwrap();
        assert_eq!(recv(actor.as_mut()), Incoming::Preferences(prefs(0, 0)));
    }

    #[test]
    fn senders_are_checked() {
        crate::transport::suite::senders_are_checked(&hub());
    }

    #[test]
    fn endpoints_move_between_threads() {
        let t = hub();
        let mut learner = t.open(Role::Learner).unwrap();
        let mut actor = t.open(Role::Actor(0)).unwrap();
        let h = std::thread::spawn(move || {
            for e in 0..50 {
                match actor.recv(T) {
                    Ok(Some(Incoming::Preferences(p))) => {
                        actor
                            .send(&Message::History(history(p.agent, p.version, 0)))
                            .unwrap();
                    }
                    other => panic!("actor got {other:?} at {e}"),
                }
            }
        });
        for e in 0..50 {
            learner.send(&Message::Preferences(prefs(1, e))).unwrap();
            assert_eq!(recv(&mut learner), Incoming::History(history(1, e, 0)));
        }
        h.join().unwrap();
    }
}
