//! The collection phase of a distributed training run's learner (`pepper __train-learner`):
//! the collectors' episodes in, acknowledgements out, until every episode index is held.
//!
//! ```text
//! Status Ready (the subscriber exists: the coordinator starts the collection rounds)
//! loop until every index 0..train.collect_episodes is held:
//!     Collected(e): wrong shape -> counted as rejected; new index -> kept; a duplicate (a
//!         reassigned round, a restarted collector) -> dropped; either way Status EpisodeDone(e)
//!     Stop -> an error (stopped before training)
//!     after every message or timeout: a heartbeat when one is due
//! ```
//!
//! The training on the gathered episodes and the rest of the training learner
//! (`pepper_coordinator::training::dist`) stay in the coordinator: they call `run_with` of
//! `pepper_coordinator::training`, the training library behind `pepper train` (checkpoint files
//! and `--resume`, the quality file, the progress bar), which this crate cannot call without
//! depending on the coordinator. Moving the loop would mean moving that whole library; only the
//! collection phase, which needs nothing beyond this crate's episode type, lives here.

use std::time::Duration;

use pepper_shared::env::EnvError;
use pepper_shared::protocol::{
    CollectedEpisode, Message, Role, RoleState, Status, StatusEvent, StopReason,
};
use pepper_shared::runtime::Pulse;
use pepper_shared::transport::{Endpoint, Incoming, TransportError};

use crate::collect::Episode;
use crate::train::TrainInputs;

/// Why the collection phase ended with an error.
#[derive(Debug, thiserror::Error)]
pub enum GatherError {
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] TransportError),
    /// The environment (and so the observation size) could not be built.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// A Stop arrived before every episode was collected.
    #[error("stopped before training: {0:?}")]
    Stopped(StopReason),
}

/// The episode of a (validated) message.
pub fn from_message(c: CollectedEpisode) -> Episode {
    Episode {
        obs_len: c.obs_len as usize,
        obs: c.obs,
        actions: c.actions,
        categories: c.categories,
        positions: c.positions,
        map_changed: c.map_changed,
    }
}

/// Receives the collectors' episodes on `endpoint` until every index of the collection is
/// held; returns them in index order. `pulse` sends the learner's heartbeats (and keeps its
/// counters: `episodes_done` is the number of distinct episodes held).
pub fn gather_episodes(
    endpoint: &mut dyn Endpoint,
    inputs: &TrainInputs,
    pulse: &mut Pulse,
) -> Result<Vec<Episode>, GatherError> {
    let role = Role::Learner;
    let pid = std::process::id();
    // Its subscriber exists now: the coordinator starts the collection rounds.
    endpoint.send(&Message::Status(Status {
        role,
        pid,
        event: StatusEvent::Ready,
        counters: pulse.counters,
    }))?;
    let total = inputs.train.collect_episodes;
    let expected = inputs.train.episode_len;
    let obs_len = pepper_shared::model::input_dims(&inputs.env, &inputs.model)?.obs_len();
    let mut slots: Vec<Option<Episode>> = vec![None; total];
    let mut have = 0usize;
    while have < total {
        pulse.due(endpoint, RoleState::Waiting)?;
        let Some(msg) = endpoint.recv(Duration::from_millis(100))? else {
            continue;
        };
        match msg {
            Incoming::Collected(c) => {
                let index = c.index as usize;
                if c.actions.len() != expected || c.obs_len as usize != obs_len || index >= total {
                    pulse.counters.messages_rejected += 1;
                    tracing::error!(
                        index,
                        actions = c.actions.len(),
                        expected,
                        obs_len = c.obs_len,
                        expected_obs_len = obs_len,
                        "collected episode rejected: wrong shape"
                    );
                    continue;
                }
                pulse.counters.messages_received += 1;
                if slots[index].is_none() {
                    slots[index] = Some(from_message(c));
                    have += 1;
                    pulse.counters.episodes_done += 1;
                } else {
                    tracing::info!(index, "duplicate collected episode, acknowledged again");
                }
                endpoint.send(&Message::Status(Status {
                    role,
                    pid,
                    event: StatusEvent::EpisodeDone {
                        agent: index as u32,
                        episode: 0,
                    },
                    counters: pulse.counters,
                }))?;
            }
            Incoming::Stop(stop) => return Err(GatherError::Stopped(stop.reason)),
            Incoming::Rejected(r) => {
                pulse.counters.messages_rejected += 1;
                tracing::error!(channel = ?r.channel, reason = %r.reason, "message rejected");
            }
            _ => {}
        }
    }
    Ok(slots.into_iter().flatten().collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use pepper_shared::config::ExperimentConfig;
    use pepper_shared::transport::TransportSettings;
    use pepper_shared::transport::in_process::InProcessTransport;

    fn inputs() -> TrainInputs {
        let cfg = ExperimentConfig::from_toml_str(
            "name = \"g\"\nseed = 4\n[env]\nkind = \"frozen_lake\"\n[env.frozen_lake]\nsize = 4\n\
             [train]\ncollect_episodes = 3\nepisode_len = 5\nseq_len = 4\n",
            "test",
            &[],
        )
        .unwrap();
        TrainInputs::of(&cfg)
    }

    fn message(inputs: &TrainInputs, index: u32) -> CollectedEpisode {
        let e = crate::train::training_episode(inputs, u64::from(index)).unwrap();
        CollectedEpisode {
            index,
            actor: 0,
            obs_len: e.obs_len as u32,
            obs: e.obs,
            actions: e.actions,
            categories: e.categories,
            positions: e.positions,
            map_changed: e.map_changed,
        }
    }

    #[test]
    fn episodes_are_gathered_in_index_order_once_each_and_bad_shapes_are_refused() {
        let t = InProcessTransport::new(TransportSettings::new("gather", 3, 1)).unwrap();
        let mut actor = t.open(Role::Actor(0)).unwrap();
        let mut coord = t.open(Role::Coordinator).unwrap();
        let mut learner = t.open(Role::Learner).unwrap();
        let inputs = inputs();
        // A well-formed episode of another length: the sender passes it, the learner refuses it.
        let mut other = inputs.clone();
        other.train.episode_len = 4;
        let short = message(&other, 1);
        for m in [
            message(&inputs, 2),
            short,
            message(&inputs, 2),
            message(&inputs, 0),
            message(&inputs, 1),
        ] {
            actor.send(&Message::Collected(m)).unwrap();
        }
        let mut pulse = Pulse::new(Role::Learner, Duration::from_millis(10), 0);
        let got = gather_episodes(&mut learner, &inputs, &mut pulse).unwrap();
        let want: Vec<Episode> = (0..3)
            .map(|i| crate::train::training_episode(&inputs, i).unwrap())
            .collect();
        assert_eq!(got, want);
        assert_eq!(pulse.counters.episodes_done, 3);
        assert_eq!(pulse.counters.messages_rejected, 1);
        assert!(pulse.sent() >= 1, "a heartbeat at the start");
        // Ready, then one acknowledgement per accepted copy (the duplicate too).
        let mut acks = Vec::new();
        while let Some(msg) = coord.recv(Duration::from_millis(20)).unwrap() {
            if let Incoming::Status(s) = msg {
                acks.push(s.event);
            }
        }
        let done = |agent| StatusEvent::EpisodeDone { agent, episode: 0 };
        assert_eq!(
            acks,
            vec![StatusEvent::Ready, done(2), done(2), done(0), done(1)]
        );
    }
}
