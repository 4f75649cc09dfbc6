//! The collector: an actor of a distributed training run (`pepper train --actors N`). It runs
//! the random-policy training episodes it is assigned and sends each to the learner.
//!
//! ```text
//! loop: recv (at most one heartbeat period)
//!     Assignment(actor, indices, epoch) of a newer epoch: for each index e, episode e of the
//!         training environment (pepper_learner::train::training_episode) -> Collected;
//!         a heartbeat between episodes when one is due
//!     Snapshot: counted (the learner's checkpoints)
//!     Stop: last heartbeat (state Stopping, final counters), return
//!     after every message or timeout: a heartbeat when one is due (state Waiting)
//! ```
//!
//! Episode `e` is a pure function of the config's seed and `e`, so an episode collected twice
//! (a restarted collector, a reassigned round) is the same episode; the learner keeps one copy.

use std::time::Duration;

use pepper_learner::collect::Episode;
use pepper_learner::train::{self, TrainError, TrainInputs};
use pepper_shared::protocol::{CollectedEpisode, Message, Role, RoleState};
use pepper_shared::runtime::Pulse;
use pepper_shared::transport::{Endpoint, Incoming, TransportError};

/// Why the collector stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] TransportError),
    /// An episode could not be collected.
    #[error("episode: {0}")]
    Episode(#[from] TrainError),
}

/// Settings of the collector loop.
#[derive(Debug, Clone)]
pub struct CollectorOptions {
    /// This actor's index.
    pub actor: u32,
    /// Heartbeat period.
    pub heartbeat: Duration,
    /// Restarts of this actor so far (reported in counters).
    pub restarts: u32,
}

/// How the collector loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CollectorOutcome {
    /// Episodes collected and sent by this process.
    pub episodes: u64,
    /// Snapshot versions received.
    pub snapshots: u64,
    /// Messages rejected.
    pub rejected: u64,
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

/// Runs the collector on `endpoint` until a Stop arrives (see the module docs).
pub fn run_collector(
    endpoint: &mut dyn Endpoint,
    inputs: &TrainInputs,
    opts: &CollectorOptions,
) -> Result<CollectorOutcome, CollectError> {
    let mut pulse = Pulse::new(Role::Actor(opts.actor), opts.heartbeat, opts.restarts);
    let mut outcome = CollectorOutcome::default();
    let mut epoch = 0u32;
    // Receives never block past a heartbeat period, so an idle collector keeps beating.
    let wait = opts
        .heartbeat
        .clamp(Duration::from_millis(1), Duration::from_millis(500));
    loop {
        pulse.due(endpoint, RoleState::Waiting)?;
        let Some(msg) = endpoint.recv(wait)? else {
            continue;
        };
        pulse.counters.messages_received += 1;
        match msg {
            Incoming::Assignment(a) if a.actor == opts.actor && a.epoch > epoch => {
                epoch = a.epoch;
                for &index in &a.agents {
                    pulse.due(endpoint, RoleState::Running)?;
                    let _span = tracing::info_span!("episode", index).entered();
                    let ep = train::training_episode(inputs, u64::from(index))?;
                    let _send = tracing::info_span!("send", kind = "collected").entered();
                    endpoint.send(&Message::Collected(to_message(&ep, index, opts.actor)))?;
                    outcome.episodes += 1;
                    pulse.counters.episodes_done += 1;
                }
                tracing::info!(epoch, episodes = a.agents.len(), "round collected");
            }
            Incoming::Snapshot(s) => {
                outcome.snapshots += 1;
                tracing::info!(
                    version = s.version,
                    bytes = s.bytes.len(),
                    "model snapshot received"
                );
            }
            Incoming::Stop(stop) => {
                tracing::info!(
                    reason = ?stop.reason,
                    episodes = outcome.episodes,
                    snapshots = outcome.snapshots,
                    "collector stopping"
                );
                pulse.last(endpoint);
                return Ok(outcome);
            }
            Incoming::Rejected(r) => {
                outcome.rejected += 1;
                pulse.counters.messages_rejected += 1;
                tracing::error!(channel = ?r.channel, reason = %r.reason, "message rejected");
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pepper_shared::config::ExperimentConfig;
    use pepper_shared::protocol::{Assignment, Heartbeat, Stop, StopReason};
    use pepper_shared::transport::TransportSettings;
    use pepper_shared::transport::in_process::InProcessTransport;
    use std::time::Instant;

    fn inputs() -> TrainInputs {
        let cfg = ExperimentConfig::from_toml_str(
            "name = \"c\"\nseed = 3\n[env]\nkind = \"frozen_lake\"\n[env.frozen_lake]\nsize = 4\n\
             [train]\ncollect_episodes = 8\nepisode_len = 6\nseq_len = 4\n",
            "test",
            &[],
        )
        .unwrap();
        TrainInputs::of(&cfg)
    }

    /// The coordinator's next heartbeat of actor 0, within `within`.
    fn heartbeat(ep: &mut dyn Endpoint, within: Duration) -> Option<Heartbeat> {
        let until = Instant::now() + within;
        while Instant::now() < until {
            if let Some(Incoming::Heartbeat(h)) = ep.recv(Duration::from_millis(20)).unwrap()
                && h.role == Role::Actor(0)
            {
                return Some(h);
            }
        }
        None
    }

    #[test]
    fn the_collector_heartbeats_while_idle_collects_its_assignment_and_stops() {
        let t = InProcessTransport::new(TransportSettings::new("collector", 8, 1)).unwrap();
        let mut coord = t.open(Role::Coordinator).unwrap();
        let mut learner = t.open(Role::Learner).unwrap();
        let inputs = inputs();
        let opts = CollectorOptions {
            actor: 0,
            heartbeat: Duration::from_millis(20),
            restarts: 1,
        };
        let tc = t.clone();
        let (i2, o2) = (inputs.clone(), opts.clone());
        let collector = std::thread::spawn(move || {
            let mut ep = tc.open(Role::Actor(0)).unwrap();
            run_collector(&mut ep, &i2, &o2)
        });
        // Nothing assigned: heartbeats keep coming, one period apart, in state Waiting.
        let beats: Vec<Heartbeat> = (0..4)
            .map(|_| heartbeat(&mut coord, Duration::from_secs(5)).expect("an idle heartbeat"))
            .collect();
        assert!(
            beats.iter().all(|h| h.state == RoleState::Waiting),
            "{beats:?}"
        );
        assert!(beats.windows(2).all(|w| w[1].seq > w[0].seq), "{beats:?}");
        assert_eq!(beats[0].counters.restarts, 1);

        coord
            .send(&Message::Assignment(Assignment {
                actor: 0,
                agents: vec![5, 2],
                epoch: 1,
            }))
            .unwrap();
        let mut got = Vec::new();
        let until = Instant::now() + Duration::from_secs(10);
        while got.len() < 2 && Instant::now() < until {
            if let Some(Incoming::Collected(c)) = learner.recv(Duration::from_millis(20)).unwrap() {
                got.push(c);
            }
        }
        let want: Vec<CollectedEpisode> = [5u32, 2]
            .iter()
            .map(|&i| {
                to_message(
                    &train::training_episode(&inputs, u64::from(i)).unwrap(),
                    i,
                    0,
                )
            })
            .collect();
        assert_eq!(
            got, want,
            "the assigned episodes, in order, as training makes them"
        );
        // Still beating afterwards, with the episodes counted.
        let until = Instant::now() + Duration::from_secs(5);
        let mut counted = false;
        while !counted && Instant::now() < until {
            counted = heartbeat(&mut coord, Duration::from_secs(1))
                .is_some_and(|h| h.counters.episodes_done == 2);
        }
        assert!(counted, "no heartbeat counted the collected episodes");

        coord
            .send(&Message::Stop(Stop {
                reason: StopReason::Finished,
            }))
            .unwrap();
        let outcome = collector.join().unwrap().unwrap();
        assert_eq!(outcome.episodes, 2);
        let mut last = None;
        while let Some(h) = heartbeat(&mut coord, Duration::from_millis(100)) {
            last = Some(h);
        }
        let last = last.expect("a last heartbeat");
        assert_eq!(
            (last.state, last.counters.episodes_done),
            (RoleState::Stopping, 2)
        );
    }
}
