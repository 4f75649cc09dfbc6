//! The learner's message loop: publish the snapshot and preferences, apply histories exactly once.
//!
//! ```text
//! publish snapshot; publish preferences (version = next episode) of every agent
//! loop:
//!     recv (blocks; wakes at least every heartbeat period)
//!     History(a, e)  -> store.apply: ok -> publish prefs(a, e + 1)   (the acknowledgement)
//!                                   duplicate -> publish the current prefs again (lost ack)
//!                                   other -> rejected: logged, counted, never applied
//!     Stop           -> last heartbeat (final counters), return
//!     every heartbeat period -> Heartbeat; once every agent is done -> Status(Finished)
//! ```
//!
//! The same loop runs as a thread (in-process runs) or as its own process (over iceoryx2).

use std::path::Path;
use std::time::{Duration, Instant};

use pepper_shared::config::ExperimentConfig;
use pepper_shared::protocol::{
    Counters, Heartbeat, Message, ModelSnapshot, Role, RoleState, Status, StatusEvent,
};
use pepper_shared::transport::{Endpoint, Incoming, TransportError};

use crate::store::{PrefDims, PreferenceStore, StoreError};

/// Why the learner stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] TransportError),
    /// The preference store failed (I/O on the run directory, corrupt checkpoint).
    #[error("preference store: {0}")]
    Store(#[from] StoreError),
}

/// How the learner loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LearnerOutcome {
    /// Histories applied by this process (not counting those restored from checkpoints).
    pub applied: u64,
    /// Messages rejected.
    pub rejected: u64,
    /// Duplicate histories answered with the current preferences.
    pub duplicates: u64,
    /// Whether every agent finished all its episodes.
    pub all_done: bool,
}

/// Settings of the learner loop.
#[derive(Debug, Clone)]
pub struct LearnerOptions {
    /// Heartbeat period.
    pub heartbeat: Duration,
    /// Restarts of this role so far (reported in counters).
    pub restarts: u32,
    /// With work left and no history for this long, the snapshot is published again, so an
    /// actor that joined after a forged or corrupt snapshot displaced the real one in the model
    /// channel's history still gets its model ([`REPUBLISH_IDLE`] by default).
    pub republish_idle: Duration,
}

/// Default [`LearnerOptions::republish_idle`].
pub const REPUBLISH_IDLE: Duration = Duration::from_secs(30);

/// Runs the learner until a Stop arrives. `run_dir` holds the checkpoints and records (restored
/// from, if present); `snapshot` is the frozen world model published to the actors.
pub fn run_learner(
    cfg: &ExperimentConfig,
    dims: PrefDims,
    run_dir: Option<&Path>,
    snapshot: &ModelSnapshot,
    endpoint: &mut dyn Endpoint,
    opts: &LearnerOptions,
) -> Result<LearnerOutcome, LearnerError> {
    let mut store = PreferenceStore::open(cfg, dims, run_dir)?;
    let pid = std::process::id();
    let mut counters = Counters {
        episodes_done: store.episodes_applied(),
        restarts: opts.restarts,
        ..Counters::default()
    };
    let mut seq = 0u64;
    let mut outcome = LearnerOutcome {
        applied: 0,
        rejected: 0,
        duplicates: 0,
        all_done: store.all_done(),
    };
    endpoint.publish_snapshot(snapshot)?;
    let ids: Vec<u32> = store.agent_ids().collect();
    for &agent in &ids {
        let prefs = store.current(agent)?;
        endpoint.send(&Message::Preferences(prefs))?;
    }
    endpoint.send(&Message::Status(Status {
        role: Role::Learner,
        pid,
        event: StatusEvent::Ready,
        counters,
    }))?;
    tracing::info!(
        agents = ids.len(),
        restored = counters.episodes_done,
        "learner ready"
    );
    let mut finished_sent = false;
    let mut next_beat = Instant::now();
    let mut last_history = Instant::now();
    loop {
        if !outcome.all_done && last_history.elapsed() >= opts.republish_idle {
            // Actors ignore a version they hold; one that has no model yet takes it.
            endpoint.publish_snapshot(snapshot)?;
            tracing::info!(
                idle_s = last_history.elapsed().as_secs_f64(),
                version = snapshot.version,
                "no history for a while: snapshot published again"
            );
            last_history = Instant::now();
        }
        if Instant::now() >= next_beat {
            seq += 1;
            endpoint.send(&Message::Heartbeat(Heartbeat {
                role: Role::Learner,
                pid,
                seq,
                state: if outcome.all_done {
                    RoleState::Waiting
                } else {
                    RoleState::Running
                },
                counters,
            }))?;
            next_beat = Instant::now() + opts.heartbeat;
        }
        if outcome.all_done && !finished_sent {
            endpoint.send(&Message::Status(Status {
                role: Role::Learner,
                pid,
                event: StatusEvent::Finished,
                counters,
            }))?;
            finished_sent = true;
        }
        let incoming = {
            let _span = tracing::info_span!("receive").entered();
            endpoint.recv_until(next_beat)?
        };
        let Some(incoming) = incoming else { continue };
        match incoming {
            Incoming::History(h) => {
                last_history = Instant::now();
                let result = {
                    let _span = tracing::info_span!("update", agent = h.agent, episode = h.episode)
                        .entered();
                    store.apply(&h)
                };
                match result {
                    Ok((prefs, _record, timing)) => {
                        // The execution facts kept out of the records (also in `timings/`).
                        tracing::info!(
                            agent = timing.agent,
                            episode = timing.episode,
                            actor = timing.actor,
                            planning_ms = timing.planning_ms,
                            "episode timing"
                        );
                        {
                            let _span = tracing::info_span!("send", kind = "preferences").entered();
                            endpoint.send(&Message::Preferences(prefs))?;
                        }
                        outcome.applied += 1;
                        counters.episodes_done += 1;
                        endpoint.send(&Message::Status(Status {
                            role: Role::Learner,
                            pid,
                            event: StatusEvent::EpisodeDone {
                                agent: h.agent,
                                episode: h.episode,
                            },
                            counters,
                        }))?;
                        outcome.all_done = store.all_done();
                    }
                    Err(
                        StoreError::Duplicate { agent, .. } | StoreError::Finished { agent, .. },
                    ) => {
                        // The acknowledgement was lost: send the current preferences again.
                        outcome.duplicates += 1;
                        tracing::info!(
                            agent,
                            episode = h.episode,
                            "duplicate history, re-acknowledged"
                        );
                        endpoint.send(&Message::Preferences(store.current(agent)?))?;
                    }
                    Err(e @ StoreError::Io { .. }) => return Err(e.into()),
                    Err(e) => {
                        outcome.rejected += 1;
                        counters.messages_rejected += 1;
                        tracing::error!(error = %e, "history rejected");
                    }
                }
            }
            Incoming::Stop(stop) => {
                tracing::info!(reason = ?stop.reason, "learner stopping");
                // A last heartbeat carries the final counters to the coordinator.
                seq += 1;
                let last = Message::Heartbeat(Heartbeat {
                    role: Role::Learner,
                    pid,
                    seq,
                    state: RoleState::Stopping,
                    counters,
                });
                if let Err(e) = endpoint.send(&last) {
                    tracing::warn!(error = %e, "cannot send the last heartbeat");
                }
                break;
            }
            Incoming::Rejected(r) => {
                outcome.rejected += 1;
                counters.messages_rejected += 1;
                tracing::error!(channel = ?r.channel, reason = %r.reason, "message rejected");
            }
            Incoming::Collected(c) => {
                // Training data has no place in a planning run.
                outcome.rejected += 1;
                counters.messages_rejected += 1;
                tracing::error!(
                    index = c.index,
                    actor = c.actor,
                    "collected episode rejected: this run trains no model"
                );
            }
            other => {
                counters.messages_received += 1;
                tracing::debug!(?other, "ignored message");
            }
        }
    }
    Ok(outcome)
}

#[cfg(test)]
mod tests {
    use super::*;
    use pepper_shared::protocol::{Stop, StopReason};
    use pepper_shared::transport::TransportSettings;
    use pepper_shared::transport::in_process::InProcessTransport;

    #[test]
    fn an_idle_learner_publishes_its_snapshot_again_for_actors_without_a_model() {
        let cfg = ExperimentConfig::from_toml_str(
            "name = \"t\"\n[agent]\nepisodes = 2\nsteps = 3\n",
            "test",
            &[],
        )
        .expect("config");
        let dims = PrefDims {
            reward_cats: 4,
            latent_vars: 1,
            latent_classes: 16,
        };
        let transport = InProcessTransport::new(TransportSettings::new("t", 1, 1)).expect("t");
        let mut learner_ep = transport.open(Role::Learner).expect("learner");
        let mut actor = transport.open(Role::Actor(0)).expect("actor");
        let mut coordinator = transport.open(Role::Coordinator).expect("coordinator");
        let snapshot = ModelSnapshot::new(1, vec![7u8; 64]);
        let opts = LearnerOptions {
            heartbeat: Duration::from_millis(20),
            restarts: 0,
            republish_idle: Duration::from_millis(100),
        };
        std::thread::scope(|scope| {
            let learner =
                scope.spawn(|| run_learner(&cfg, dims, None, &snapshot, &mut learner_ep, &opts));
            // No history ever arrives: the snapshot keeps coming, every republish_idle.
            let mut snapshots = 0;
            let until = Instant::now() + Duration::from_secs(20);
            while snapshots < 3 && Instant::now() < until {
                if let Ok(Some(Incoming::Snapshot(s))) = actor.recv(Duration::from_millis(50)) {
                    assert_eq!(s.version, 1);
                    assert_eq!(&s.bytes[..], &[7u8; 64][..]);
                    snapshots += 1;
                }
            }
            coordinator
                .send(&Message::Stop(Stop {
                    reason: StopReason::Finished,
                }))
                .expect("stop");
            let outcome = learner.join().expect("learner thread").expect("learner");
            assert_eq!(outcome.applied, 0);
            assert!(snapshots >= 3, "{snapshots} snapshots");
        });
    }
}
