//! The transport test suite: the behaviour both transports promise, run against each
//! ([`super::in_process`] and [`super::iceoryx2`] call every function here from their tests).
//! Each function takes a fresh transport with 3 agents and 2 actors and drops every endpoint
//! it opens before it returns.

use std::time::{Duration, Instant};

use super::test_support::*;
use super::{Endpoint, Incoming, Transport, TransportError};
use crate::protocol::{Assignment, Channel, Message, Role, Stop, StopReason};

const T: Duration = Duration::from_secs(5);

fn recv(ep: &mut dyn Endpoint) -> Incoming {
    match ep.recv(T) {
        Ok(Some(m)) => m,
        other => panic!("{}: expected a message, got {other:?}", ep.role()),
    }
}

/// Snapshot, preferences, history, assignment, heartbeat, status and stop each reach exactly
/// the roles that subscribe to them, unchanged; nothing else arrives and nothing is rejected.
pub fn every_message_kind_round_trips(t: &dyn Transport) {
    let mut coord = t.endpoint(Role::Coordinator).unwrap();
    let mut learner = t.endpoint(Role::Learner).unwrap();
    let mut actor = t.endpoint(Role::Actor(1)).unwrap();
    // Serve the joins now, so that replays do not duplicate what is sent below.
    assert_eq!(learner.recv(Duration::from_millis(50)).unwrap(), None);
    assert_eq!(coord.recv(Duration::from_millis(50)).unwrap(), None);

    let snap = snapshot(1, 100_000);
    learner.publish_snapshot(&snap).unwrap();
    assert_eq!(recv(actor.as_mut()), Incoming::Snapshot(snap));

    learner.send(&Message::Preferences(prefs(2, 0))).unwrap();
    assert_eq!(recv(actor.as_mut()), Incoming::Preferences(prefs(2, 0)));

    actor.send(&Message::History(history(2, 0, 1))).unwrap();
    assert_eq!(recv(learner.as_mut()), Incoming::History(history(2, 0, 1)));

    let assignment = Assignment {
        actor: 1,
        agents: vec![0, 2],
        epoch: 1,
    };
    coord
        .send(&Message::Assignment(assignment.clone()))
        .unwrap();
    assert_eq!(
        recv(actor.as_mut()),
        Incoming::Assignment(assignment.clone())
    );
    assert_eq!(recv(learner.as_mut()), Incoming::Assignment(assignment));

    actor
        .send(&Message::Heartbeat(heartbeat(Role::Actor(1), 7)))
        .unwrap();
    assert_eq!(
        recv(coord.as_mut()),
        Incoming::Heartbeat(heartbeat(Role::Actor(1), 7))
    );
    learner
        .send(&Message::Status(status(Role::Learner)))
        .unwrap();
    assert_eq!(
        recv(coord.as_mut()),
        Incoming::Status(status(Role::Learner))
    );

    let stop = Stop {
        reason: StopReason::Finished,
    };
    coord.send(&Message::Stop(stop.clone())).unwrap();
    assert_eq!(recv(actor.as_mut()), Incoming::Stop(stop.clone()));
    assert_eq!(recv(learner.as_mut()), Incoming::Stop(stop));

    for ep in [&mut coord, &mut learner, &mut actor] {
        assert_eq!(
            ep.recv(Duration::from_millis(50)).unwrap(),
            None,
            "{} has nothing left",
            ep.role()
        );
        assert_eq!(ep.stats().rejected, 0);
    }
}

/// An actor that joins late gets the latest snapshot, the latest preferences of every agent
/// and the latest assignment, and none of the superseded ones.
pub fn a_late_joiner_gets_the_latest_snapshot_prefs_and_assignment(t: &dyn Transport) {
    let mut learner = t.endpoint(Role::Learner).unwrap();
    let mut coord = t.endpoint(Role::Coordinator).unwrap();
    learner.publish_snapshot(&snapshot(1, 5000)).unwrap();
    learner.publish_snapshot(&snapshot(2, 5000)).unwrap();
    learner.send(&Message::Preferences(prefs(0, 0))).unwrap();
    learner.send(&Message::Preferences(prefs(0, 1))).unwrap();
    learner.send(&Message::Preferences(prefs(1, 0))).unwrap();
    let old = Assignment {
        actor: 0,
        agents: vec![0],
        epoch: 3,
    };
    let new = Assignment {
        actor: 0,
        agents: vec![0, 1],
        epoch: 4,
    };
    coord.send(&Message::Assignment(old.clone())).unwrap();
    coord.send(&Message::Assignment(new.clone())).unwrap();

    let mut actor = t.endpoint(Role::Actor(0)).unwrap();
    // Replays may be served from inside the publishers' recv: let them run.
    while let Some(m) = learner.recv(Duration::from_millis(200)).unwrap() {
        assert!(
            matches!(m, Incoming::Assignment(_)),
            "the learner subscribes to control only: {m:?}"
        );
    }
    while coord.recv(Duration::from_millis(200)).unwrap().is_some() {}
    let mut got = Vec::new();
    while let Some(m) = actor.recv(Duration::from_millis(200)).unwrap() {
        got.push(m);
    }
    for want in [
        Incoming::Snapshot(snapshot(2, 5000)),
        Incoming::Preferences(prefs(0, 1)),
        Incoming::Preferences(prefs(1, 0)),
        Incoming::Assignment(new),
    ] {
        assert!(got.contains(&want), "{want:?} missing from {got:?}");
    }
    for stale in [
        Incoming::Snapshot(snapshot(1, 5000)),
        Incoming::Preferences(prefs(0, 0)),
        Incoming::Assignment(old),
    ] {
        assert!(!got.contains(&stale), "{stale:?} replayed in {got:?}");
    }
    // A larger snapshot than any before still arrives.
    learner.publish_snapshot(&snapshot(3, 9000)).unwrap();
    assert_eq!(recv(actor.as_mut()), Incoming::Snapshot(snapshot(3, 9000)));
}

/// Each role sends only on its own channels, only messages that name itself and are valid,
/// and only roles the settings have can open an endpoint.
pub fn senders_are_checked(t: &dyn Transport) {
    let mut actor = t.endpoint(Role::Actor(0)).unwrap();
    assert!(matches!(
        actor.send(&Message::Preferences(prefs(0, 0))),
        Err(TransportError::NotPermitted {
            channel: Channel::Prefs,
            ..
        })
    ));
    assert!(matches!(
        actor.publish_snapshot(&snapshot(0, 4)),
        Err(TransportError::NotPermitted { .. })
    ));
    // A history naming actor 1, sent by actor 0.
    assert!(matches!(
        actor.send(&Message::History(history(0, 0, 1))),
        Err(TransportError::Invalid(_))
    ));
    assert!(matches!(
        t.endpoint(Role::Actor(2)),
        Err(TransportError::Settings(_))
    ));
}

/// `recv` without traffic waits its timeout and returns nothing.
pub fn recv_times_out_without_traffic(t: &dyn Transport) {
    let mut actor = t.endpoint(Role::Actor(0)).unwrap();
    let start = Instant::now();
    assert_eq!(actor.recv(Duration::from_millis(50)).unwrap(), None);
    assert!(start.elapsed() >= Duration::from_millis(50));
}
