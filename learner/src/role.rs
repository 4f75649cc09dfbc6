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
    Counters, EpisodeHistory, Message, ModelSnapshot, Role, RoleState, Status, StatusEvent,
};
use pepper_shared::runtime::Pulse;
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

/// What to do after a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Next {
    /// Go on.
    Continue,
    /// A Stop arrived: the loop ends.
    Stop,
}

/// The learner's state between messages; the loop of [`run_learner`] calls one handler per
/// event.
pub struct LearnerState<'a> {
    store: PreferenceStore,
    snapshot: &'a ModelSnapshot,
    opts: &'a LearnerOptions,
    /// Heartbeats, and the counters they and the statuses carry.
    pulse: Pulse,
    outcome: LearnerOutcome,
    finished_sent: bool,
    last_history: Instant,
}

impl<'a> LearnerState<'a> {
    /// Opens the store (restoring every agent from `run_dir`'s checkpoints, if present).
    pub fn open(
        cfg: &ExperimentConfig,
        dims: PrefDims,
        run_dir: Option<&Path>,
        snapshot: &'a ModelSnapshot,
        opts: &'a LearnerOptions,
    ) -> Result<Self, LearnerError> {
        let store = PreferenceStore::open(cfg, dims, run_dir)?;
        let mut pulse = Pulse::new(Role::Learner, opts.heartbeat, opts.restarts);
        pulse.counters.episodes_done = store.episodes_applied();
        let outcome = LearnerOutcome {
            applied: 0,
            rejected: 0,
            duplicates: 0,
            all_done: store.all_done(),
        };
        Ok(Self {
            store,
            snapshot,
            opts,
            pulse,
            outcome,
            finished_sent: false,
            last_history: Instant::now(),
        })
    }

    /// How the learner has done so far.
    pub fn outcome(&self) -> LearnerOutcome {
        self.outcome
    }

    /// The counters its heartbeats carry.
    pub fn counters(&self) -> Counters {
        self.pulse.counters
    }

    /// When the next heartbeat is due (the loop's receive waits until then at most).
    pub fn next_beat(&self) -> Instant {
        self.pulse.next_due()
    }

    fn status(&self, event: StatusEvent) -> Message {
        Message::Status(Status {
            role: Role::Learner,
            pid: self.pulse.pid(),
            event,
            counters: self.pulse.counters,
        })
    }

    /// Start: the snapshot, every agent's current preferences, then `Ready`.
    pub fn on_start(&mut self, endpoint: &mut dyn Endpoint) -> Result<(), LearnerError> {
        endpoint.publish_snapshot(self.snapshot)?;
        let ids: Vec<u32> = self.store.agent_ids().collect();
        for &agent in &ids {
            endpoint.send(&Message::Preferences(self.store.current(agent)?))?;
        }
        endpoint.send(&self.status(StatusEvent::Ready))?;
        tracing::info!(
            agents = ids.len(),
            restored = self.pulse.counters.episodes_done,
            "learner ready"
        );
        Ok(())
    }

    /// Between messages: the snapshot again after [`LearnerOptions::republish_idle`] without a
    /// history (work left), a heartbeat when due, `Finished` once every agent is done.
    pub fn on_tick(&mut self, endpoint: &mut dyn Endpoint) -> Result<(), LearnerError> {
        if !self.outcome.all_done && self.last_history.elapsed() >= self.opts.republish_idle {
            // Actors ignore a version they hold; one that has no model yet takes it.
            endpoint.publish_snapshot(self.snapshot)?;
            tracing::info!(
                idle_s = self.last_history.elapsed().as_secs_f64(),
                version = self.snapshot.version,
                "no history for a while: snapshot published again"
            );
            self.last_history = Instant::now();
        }
        let state = if self.outcome.all_done {
            RoleState::Waiting
        } else {
            RoleState::Running
        };
        self.pulse.due(endpoint, state)?;
        if self.outcome.all_done && !self.finished_sent {
            endpoint.send(&self.status(StatusEvent::Finished))?;
            self.finished_sent = true;
        }
        Ok(())
    }

    /// A history: applied exactly once (answered with the next preferences, the
    /// acknowledgement, and an `EpisodeDone` status); a duplicate is answered with the current
    /// preferences again (its acknowledgement was lost); anything else invalid is rejected,
    /// counted and never applied. Only a failure to write the run directory is an error.
    pub fn on_history(
        &mut self,
        endpoint: &mut dyn Endpoint,
        h: &EpisodeHistory,
    ) -> Result<(), LearnerError> {
        self.last_history = Instant::now();
        let result = {
            let _span =
                tracing::info_span!("update", agent = h.agent, episode = h.episode).entered();
            self.store.apply(h)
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
                self.outcome.applied += 1;
                self.pulse.counters.episodes_done += 1;
                endpoint.send(&self.status(StatusEvent::EpisodeDone {
                    agent: h.agent,
                    episode: h.episode,
                }))?;
                self.outcome.all_done = self.store.all_done();
            }
            Err(StoreError::Duplicate { agent, .. } | StoreError::Finished { agent, .. }) => {
                self.outcome.duplicates += 1;
                tracing::info!(
                    agent,
                    episode = h.episode,
                    "duplicate history, re-acknowledged"
                );
                endpoint.send(&Message::Preferences(self.store.current(agent)?))?;
            }
            Err(e @ (StoreError::Io { .. } | StoreError::RunDir(_))) => return Err(e.into()),
            Err(e) => {
                self.reject();
                tracing::error!(error = %e, "history rejected");
            }
        }
        Ok(())
    }

    fn reject(&mut self) {
        self.outcome.rejected += 1;
        self.pulse.counters.messages_rejected += 1;
    }

    /// One received message; `Stop` ends the loop (after a last heartbeat with the final
    /// counters).
    pub fn on_message(
        &mut self,
        endpoint: &mut dyn Endpoint,
        msg: Incoming,
    ) -> Result<Next, LearnerError> {
        match msg {
            Incoming::History(h) => self.on_history(endpoint, &h)?,
            Incoming::Stop(stop) => {
                tracing::info!(reason = ?stop.reason, "learner stopping");
                self.pulse.last(endpoint);
                return Ok(Next::Stop);
            }
            Incoming::Rejected(r) => {
                self.reject();
                tracing::error!(channel = ?r.channel, reason = %r.reason, "message rejected");
            }
            Incoming::Collected(c) => {
                // Training data has no place in a planning run.
                self.reject();
                tracing::error!(
                    index = c.index,
                    actor = c.actor,
                    "collected episode rejected: this run trains no model"
                );
            }
            other => {
                self.pulse.counters.messages_received += 1;
                tracing::debug!(?other, "ignored message");
            }
        }
        Ok(Next::Continue)
    }
}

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
    let mut state = LearnerState::open(cfg, dims, run_dir, snapshot, opts)?;
    state.on_start(endpoint)?;
    loop {
        state.on_tick(endpoint)?;
        let incoming = {
            let _span = tracing::info_span!("receive").entered();
            endpoint.recv_until(state.next_beat())?
        };
        if let Some(msg) = incoming
            && state.on_message(endpoint, msg)? == Next::Stop
        {
            return Ok(state.outcome());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pepper_shared::protocol::{CollectedEpisode, Stop, StopReason};
    use pepper_shared::transport::TransportSettings;
    use pepper_shared::transport::in_process::InProcessTransport;

    /// A config whose `[agent]` section is `agent`.
    fn cfg(agent: &str) -> ExperimentConfig {
        ExperimentConfig::from_toml_str(&format!("name = \"t\"\n[agent]\n{agent}\n"), "test", &[])
            .expect("config")
    }

    const DIMS: PrefDims = PrefDims {
        reward_cats: 4,
        latent_vars: 1,
        latent_classes: 16,
    };

    fn history(episode: u32, steps: usize) -> EpisodeHistory {
        crate::store::test_history(episode, steps)
    }

    /// What the learner sent, as (preferences versions, statuses) in order.
    fn sent(actor: &mut dyn Endpoint, coordinator: &mut dyn Endpoint) -> (Vec<u32>, Vec<String>) {
        let mut prefs = Vec::new();
        while let Ok(Some(m)) = actor.recv(Duration::from_millis(20)) {
            if let Incoming::Preferences(p) = m {
                prefs.push(p.version);
            }
        }
        let mut statuses = Vec::new();
        while let Ok(Some(m)) = coordinator.recv(Duration::from_millis(20)) {
            if let Incoming::Status(s) = m {
                statuses.push(format!("{:?}", s.event));
            }
        }
        (prefs, statuses)
    }

    #[test]
    fn histories_are_applied_once_acknowledged_and_the_rest_rejected_or_re_acknowledged() {
        let cfg = cfg("objective = \"reward\"\nepisodes = 2\nsteps = 2");
        let dims = DIMS;
        let t = InProcessTransport::new(TransportSettings::new("learner-role", 1, 1)).unwrap();
        let mut ep = t.open(Role::Learner).unwrap();
        let mut actor = t.open(Role::Actor(0)).unwrap();
        let mut coordinator = t.open(Role::Coordinator).unwrap();
        let snapshot = ModelSnapshot::new(1, vec![7u8; 8]);
        let opts = LearnerOptions {
            heartbeat: Duration::from_secs(60),
            restarts: 0,
            republish_idle: Duration::from_secs(60),
        };
        let mut s = LearnerState::open(&cfg, dims, None, &snapshot, &opts).unwrap();
        s.on_start(&mut ep).unwrap();
        assert_eq!(
            sent(&mut actor, &mut coordinator),
            (vec![0], vec!["Ready".to_string()])
        );
        // Episode 0 applied: preferences version 1 acknowledge it.
        s.on_history(&mut ep, &history(0, 2)).unwrap();
        let (prefs, statuses) = sent(&mut actor, &mut coordinator);
        assert_eq!(prefs, vec![1]);
        assert!(statuses[0].starts_with("EpisodeDone"), "{statuses:?}");
        // Its duplicate is answered with the current preferences, not applied again.
        s.on_history(&mut ep, &history(0, 2)).unwrap();
        assert_eq!(sent(&mut actor, &mut coordinator).0, vec![1]);
        // A future episode and a malformed one (no steps) are rejected and counted.
        s.on_history(&mut ep, &history(3, 2)).unwrap();
        s.on_history(&mut ep, &history(1, 0)).unwrap();
        let collected = Incoming::Collected(CollectedEpisode {
            index: 0,
            actor: 0,
            obs_len: 1,
            obs: vec![0],
            actions: vec![],
            categories: vec![0],
            positions: vec![[0.0, 0.0]],
            map_changed: vec![false],
        });
        assert_eq!(s.on_message(&mut ep, collected).unwrap(), Next::Continue);
        let o = s.outcome();
        assert_eq!((o.applied, o.duplicates, o.rejected), (1, 1, 3));
        assert_eq!(s.counters().messages_rejected, 3);
        assert!(!o.all_done);
        // The last episode: all done, and the next tick says Finished (once).
        s.on_history(&mut ep, &history(1, 2)).unwrap();
        assert!(s.outcome().all_done);
        s.on_tick(&mut ep).unwrap();
        s.on_tick(&mut ep).unwrap();
        let (_, statuses) = sent(&mut actor, &mut coordinator);
        assert_eq!(
            statuses.iter().filter(|s| *s == "Finished").count(),
            1,
            "{statuses:?}"
        );
        let stop = Incoming::Stop(Stop {
            reason: StopReason::Finished,
        });
        assert_eq!(s.on_message(&mut ep, stop).unwrap(), Next::Stop);
    }

    #[test]
    fn an_idle_learner_publishes_its_snapshot_again_for_actors_without_a_model() {
        let cfg = cfg("episodes = 2\nsteps = 3");
        let dims = DIMS;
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
