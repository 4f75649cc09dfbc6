//! A hold of the learner for the end-to-end tests: a well-defined mid-point of a run at which
//! processes can be killed or fed hostile input.
//!
//! `pepper-testkit ... --hold-after K` replaces itself (same pid) with the same command minus
//! that flag and with [`HOLD_ENV`]` = K` in its environment; every process it starts inherits
//! it (role processes, Slurm jobs submitted from it). The testkit's learner role then wraps its
//! endpoint in a [`HoldGate`]: once `K` episodes (over all agents) are applied it keeps received
//! histories back until the file [`HOLD_RELEASE_FILE`] exists in the run directory, and keeps
//! doing everything else (heartbeats, replays to restarted actors, rejections); kept histories
//! are applied in arrival order once released. The learner of a distributed training run
//! (`__train-learner`) is held the same way: once `K` collected episodes are held it keeps the
//! collectors' further episodes back.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use pepper_shared::protocol::{Message, ModelSnapshot, Role};
use pepper_shared::transport::{Endpoint, EndpointStats, Incoming, TransportError};

/// The environment variable that carries `--hold-after` to the learner role.
pub const HOLD_ENV: &str = "PEPPER_TESTKIT_HOLD_AFTER";
/// Name of the file (in the run directory) that releases a hold.
pub const HOLD_RELEASE_FILE: &str = "hold.release";

/// Episodes applied (over all agents) before the learner holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Hold {
    /// Episodes applied before the learner holds.
    pub after_episodes: u64,
}

impl Hold {
    /// The hold in this process's environment ([`HOLD_ENV`]); `None` without one. A value that
    /// is not a number is an error naming the variable.
    pub fn from_env() -> Result<Option<Self>, String> {
        match std::env::var(HOLD_ENV) {
            Err(_) => Ok(None),
            Ok(v) => v
                .trim()
                .parse()
                .map(|after_episodes| Some(Self { after_episodes }))
                .map_err(|_| format!("{HOLD_ENV}={v:?}: allowed a number of episodes")),
        }
    }
}

/// An [`Endpoint`] that implements a [`Hold`]: once the learner has reported `after_episodes`
/// applied episodes (in its status and heartbeat counters), received histories (and collected
/// training episodes) are kept back until the release file exists, then handed out in arrival
/// order. Everything else passes through.
pub struct HoldGate<E> {
    inner: E,
    after: u64,
    release: PathBuf,
    applied: u64,
    released: bool,
    announced: bool,
    deferred: VecDeque<Incoming>,
}

impl<E: Endpoint> HoldGate<E> {
    /// Wraps `inner`; `release` is the file whose existence ends the hold.
    pub fn new(inner: E, hold: Hold, release: PathBuf) -> Self {
        Self {
            inner,
            after: hold.after_episodes,
            release,
            applied: 0,
            released: false,
            announced: false,
            deferred: VecDeque::new(),
        }
    }

    /// Histories (or collected episodes) kept back so far.
    pub fn deferred(&self) -> usize {
        self.deferred.len()
    }

    fn holding(&mut self) -> bool {
        if self.released || self.applied < self.after {
            return false;
        }
        if self.release.exists() {
            self.released = true;
            tracing::info!(
                applied = self.applied,
                deferred = self.deferred.len(),
                "hold released"
            );
            return false;
        }
        if !self.announced {
            self.announced = true;
            tracing::info!(
                applied = self.applied,
                release = %self.release.display(),
                "holding: histories are kept back until the release file exists"
            );
        }
        true
    }
}

impl<E: Endpoint> Endpoint for HoldGate<E> {
    fn role(&self) -> Role {
        self.inner.role()
    }

    fn send(&mut self, msg: &Message) -> Result<(), TransportError> {
        match msg {
            Message::Status(s) => self.applied = s.counters.episodes_done,
            Message::Heartbeat(h) => self.applied = h.counters.episodes_done,
            _ => {}
        }
        self.inner.send(msg)
    }

    fn publish_snapshot(&mut self, snapshot: &ModelSnapshot) -> Result<(), TransportError> {
        self.inner.publish_snapshot(snapshot)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Incoming>, TransportError> {
        let deadline = Instant::now().checked_add(timeout);
        loop {
            if !self.holding()
                && let Some(kept) = self.deferred.pop_front()
            {
                return Ok(Some(kept));
            }
            let remaining = match deadline {
                Some(d) => d.saturating_duration_since(Instant::now()),
                None => Duration::MAX,
            };
            match self.inner.recv(remaining)? {
                Some(kept @ (Incoming::History(_) | Incoming::Collected(_))) if self.holding() => {
                    match &kept {
                        Incoming::History(h) => {
                            tracing::info!(
                                agent = h.agent,
                                episode = h.episode,
                                "history kept back"
                            )
                        }
                        Incoming::Collected(c) => {
                            tracing::info!(index = c.index, "collected episode kept back")
                        }
                        _ => {}
                    }
                    self.deferred.push_back(kept);
                    if remaining.is_zero() {
                        return Ok(None);
                    }
                }
                other => return Ok(other),
            }
        }
    }

    fn stats(&self) -> EndpointStats {
        self.inner.stats()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pepper_shared::protocol::{
        Counters, EpisodeHistory, EpisodeSummary, Heartbeat, RoleState, Status, StatusEvent,
    };
    use pepper_shared::transport::TransportSettings;
    use pepper_shared::transport::in_process::InProcessTransport;

    fn history(agent: u32, episode: u32) -> EpisodeHistory {
        EpisodeHistory {
            agent,
            episode,
            actor: 0,
            steps: vec![],
            summary: EpisodeSummary {
                task_reward: 0.0,
                decisions: 0,
                planning_ms: 0.0,
            },
        }
    }

    fn applied(n: u64) -> Message {
        Message::Status(Status {
            role: Role::Learner,
            pid: 1,
            event: StatusEvent::Ready,
            counters: Counters {
                episodes_done: n,
                ..Counters::default()
            },
        })
    }

    #[test]
    fn the_gate_keeps_histories_back_until_released() {
        let t = InProcessTransport::new(TransportSettings::new("gate", 4, 1)).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let release = dir.path().join(HOLD_RELEASE_FILE);
        let mut actor = t.open(Role::Actor(0)).unwrap();
        let mut gate = HoldGate::new(
            t.open(Role::Learner).unwrap(),
            Hold { after_episodes: 2 },
            release.clone(),
        );
        let short = Duration::from_millis(20);
        // Below the threshold histories pass.
        gate.send(&applied(1)).unwrap();
        actor.send(&Message::History(history(0, 1))).unwrap();
        assert_eq!(
            gate.recv(short).unwrap(),
            Some(Incoming::History(history(0, 1)))
        );
        // At the threshold they are kept back; other messages still pass.
        gate.send(&Message::Heartbeat(Heartbeat {
            role: Role::Learner,
            pid: 1,
            seq: 1,
            state: RoleState::Running,
            counters: Counters {
                episodes_done: 2,
                ..Counters::default()
            },
        }))
        .unwrap();
        actor.send(&Message::History(history(1, 0))).unwrap();
        actor.send(&Message::History(history(2, 0))).unwrap();
        assert_eq!(gate.recv(short).unwrap(), None);
        assert_eq!(gate.deferred(), 2);
        // Released: in arrival order.
        std::fs::write(&release, b"").unwrap();
        assert_eq!(
            gate.recv(short).unwrap(),
            Some(Incoming::History(history(1, 0)))
        );
        assert_eq!(
            gate.recv(short).unwrap(),
            Some(Incoming::History(history(2, 0)))
        );
        assert_eq!(gate.recv(short).unwrap(), None);
    }
}
