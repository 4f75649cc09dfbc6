//! The actor's message loop: wait for the snapshot and an assignment, then run its agents'
//! episodes as their preferences arrive.
//!
//! ```text
//! wait for Snapshot -> build the planning model; wait for Assignment(actor, agents)
//! loop:
//!     drain incoming: Preferences(a, v) keep the highest version per agent; a version above an
//!                     unacknowledged history's episode acknowledges it
//!     pick the next agent (round-robin) holding preferences of version e with e not yet sent
//!         and e < episodes: run episode e, send its history (kept until acknowledged)
//!     nothing to run: block on recv; on timeout resend unacknowledged histories
//!     Stop: last heartbeat (final counters), return
//! ```
//!
//! Episode `e` of an agent starts only when the actor holds preferences version `e` for it, so
//! every agent sees exactly the preferences the learner computed, whatever the timing. While the
//! learner updates one agent, the actor plans for another.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use pepper_shared::config::{AgentSpec, ExperimentConfig};
use pepper_shared::infer::Imagination;
use pepper_shared::protocol::{
    Assignment, EpisodeHistory, Message, ModelSnapshot, Preferences, Role, RoleState, Status,
    StatusEvent,
};
use pepper_shared::runtime::Pulse;
use pepper_shared::transport::{Endpoint, Incoming, Rejection, TransportError};

use crate::episode::{AgentPlan, EpisodeError, run_episode};

/// Builds the planning model from snapshot bytes.
pub type ModelFactory<'a> =
    dyn Fn(&ModelSnapshot) -> Result<Box<dyn Imagination>, String> + Sync + 'a;

/// Why the actor stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] TransportError),
    /// An episode could not run.
    #[error("episode: {0}")]
    Episode(#[from] EpisodeError),
    /// The snapshot could not be turned into a model.
    #[error("model snapshot: {0}")]
    Model(String),
}

/// Settings of the actor loop.
#[derive(Debug, Clone)]
pub struct ActorOptions {
    /// This actor's index.
    pub actor: u32,
    /// Heartbeat period.
    pub heartbeat: Duration,
    /// An unacknowledged history is sent again after this long.
    pub resend_after: Duration,
    /// Restarts of this actor so far (reported in counters).
    pub restarts: u32,
    /// Threads of each decision ([`pepper_shared::efe::Planner::with_threads`]): the callers
    /// give [`pepper_shared::efe::planner::threads_per_actor`] of the run, so an actor alone on
    /// two cores splits its candidates over both. Decisions do not depend on it.
    pub planner_threads: usize,
}

/// How the actor loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ActorOutcome {
    /// Episodes run by this process.
    pub episodes: u64,
    /// Histories sent again because no acknowledgement came.
    pub resends: u64,
    /// Messages rejected.
    pub rejected: u64,
}

struct AgentSlot {
    plan: AgentPlan,
    prefs: Option<Preferences>,
    unacked: Option<(EpisodeHistory, Instant)>,
}

impl AgentSlot {
    /// The episode this agent can run now, if any.
    fn runnable(&self, episodes: u32) -> Option<u32> {
        let v = self.prefs.as_ref()?.version;
        if v >= episodes {
            return None;
        }
        match &self.unacked {
            Some((h, _)) if h.episode >= v => None,
            _ => Some(v),
        }
    }
}

/// The actor's state between messages; the loop of [`run_actor`] calls one handler per event.
pub struct ActorState<'a> {
    cfg: &'a ExperimentConfig,
    opts: &'a ActorOptions,
    make_model: &'a ModelFactory<'a>,
    specs: BTreeMap<u32, AgentSpec>,
    outcome: ActorOutcome,
    beat: Pulse,
    model: Option<Box<dyn Imagination>>,
    model_version: u64,
    epoch: Option<u32>,
    slots: BTreeMap<u32, AgentSlot>,
    /// Preferences that arrived before the assignment that names their agent.
    early: BTreeMap<u32, Preferences>,
    cursor: usize,
    ready_sent: bool,
}

/// What to do after a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Next {
    /// Go on.
    Continue,
    /// A Stop arrived: the loop ends.
    Stop,
}

impl<'a> ActorState<'a> {
    /// A fresh actor: no model, no assignment.
    pub fn new(
        cfg: &'a ExperimentConfig,
        make_model: &'a ModelFactory<'a>,
        opts: &'a ActorOptions,
    ) -> Self {
        Self {
            cfg,
            opts,
            make_model,
            specs: cfg.agents().into_iter().map(|s| (s.id, s)).collect(),
            outcome: ActorOutcome::default(),
            beat: Pulse::new(Role::Actor(opts.actor), opts.heartbeat, opts.restarts),
            model: None,
            model_version: 0,
            epoch: None,
            slots: BTreeMap::new(),
            early: BTreeMap::new(),
            cursor: 0,
            ready_sent: false,
        }
    }

    /// How the actor has done so far.
    pub fn outcome(&self) -> ActorOutcome {
        self.outcome
    }

    /// The agents assigned to this actor, in id order.
    pub fn agents(&self) -> Vec<u32> {
        self.slots.keys().copied().collect()
    }

    /// The preferences version held for `agent` (assigned or early).
    pub fn prefs_version(&self, agent: u32) -> Option<u32> {
        match self.slots.get(&agent) {
            Some(slot) => slot.prefs.as_ref().map(|p| p.version),
            None => self.early.get(&agent).map(|p| p.version),
        }
    }

    /// The episode of `agent` sent and not yet acknowledged.
    pub fn unacked(&self, agent: u32) -> Option<u32> {
        self.slots
            .get(&agent)?
            .unacked
            .as_ref()
            .map(|(h, _)| h.episode)
    }

    /// A snapshot: a newer version (or the first) becomes the planning model.
    pub fn on_snapshot(&mut self, snap: &ModelSnapshot) -> Result<(), ActorError> {
        if self.model.is_none() || snap.version > self.model_version {
            let m = (self.make_model)(snap).map_err(ActorError::Model)?;
            tracing::info!(
                version = snap.version,
                bytes = snap.bytes.len(),
                "model snapshot loaded"
            );
            self.model = Some(m);
            self.model_version = snap.version;
        }
        Ok(())
    }

    /// An assignment of a newer epoch to this actor replaces its agents; an agent it keeps
    /// keeps its state, a new one takes the preferences that arrived early. Others' and older
    /// assignments are ignored.
    pub fn on_assignment(&mut self, a: Assignment) -> Result<(), ActorError> {
        if a.actor != self.opts.actor || self.epoch.is_some_and(|e| a.epoch <= e) {
            return Ok(());
        }
        self.epoch = Some(a.epoch);
        let mut next = BTreeMap::new();
        for id in a.agents {
            let Some(spec) = self.specs.get(&id) else {
                continue;
            };
            let slot = match self.slots.remove(&id) {
                Some(slot) => slot,
                // Resolved once per assignment, not per episode.
                None => AgentSlot {
                    plan: AgentPlan::new(self.cfg, spec)?
                        .with_planner_threads(self.opts.planner_threads),
                    prefs: self.early.remove(&id),
                    unacked: None,
                },
            };
            next.insert(id, slot);
        }
        self.slots = next;
        tracing::info!(epoch = a.epoch, agents = self.slots.len(), "assignment");
        Ok(())
    }

    /// Preferences: the highest version per agent is kept; a version above the episode of an
    /// unacknowledged history acknowledges it. For an agent not (yet) assigned they wait.
    pub fn on_preferences(&mut self, p: Preferences) {
        let agent = p.agent;
        let Some(slot) = self.slots.get_mut(&agent) else {
            if self
                .early
                .get(&agent)
                .is_none_or(|old| p.version > old.version)
            {
                self.early.insert(agent, p);
            }
            return;
        };
        match slot.prefs.as_ref().map(|old| old.version) {
            Some(old) if p.version < old => {
                // Older than what this actor already acted on: never applied.
                tracing::info!(agent, version = p.version, "stale preferences ignored");
            }
            Some(old) if p.version == old => {}
            _ => {
                if let Some((h, _)) = &slot.unacked
                    && p.version > h.episode
                {
                    slot.unacked = None;
                }
                slot.prefs = Some(p);
            }
        }
    }

    /// A message a peer rejected: counted.
    pub fn on_rejected(&mut self, r: &Rejection) {
        self.outcome.rejected += 1;
        self.beat.counters.messages_rejected += 1;
        tracing::error!(channel = ?r.channel, reason = %r.reason, "message rejected");
    }

    /// One received message; `Stop` ends the loop (after the last heartbeat).
    pub fn on_message(
        &mut self,
        endpoint: &mut dyn Endpoint,
        msg: Incoming,
    ) -> Result<Next, ActorError> {
        self.beat.counters.messages_received += 1;
        match msg {
            Incoming::Snapshot(snap) => self.on_snapshot(&snap)?,
            Incoming::Assignment(a) => self.on_assignment(a)?,
            Incoming::Preferences(p) => self.on_preferences(p),
            Incoming::Stop(stop) => {
                tracing::info!(reason = ?stop.reason, "actor stopping");
                self.beat.last(endpoint);
                return Ok(Next::Stop);
            }
            Incoming::Rejected(r) => self.on_rejected(&r),
            Incoming::History(_)
            | Incoming::Collected(_)
            | Incoming::Heartbeat(_)
            | Incoming::Status(_) => {}
        }
        if self.model.is_some() && self.epoch.is_some() && !self.ready_sent {
            endpoint.send(&Message::Status(Status {
                role: Role::Actor(self.opts.actor),
                pid: self.beat.pid(),
                event: StatusEvent::Ready,
                counters: self.beat.counters,
            }))?;
            self.ready_sent = true;
        }
        Ok(Next::Continue)
    }

    /// The next (agent, episode) to run, round-robin from the agent after the last one run;
    /// none without a model.
    pub fn next_work(&self) -> Option<(u32, u32)> {
        self.model.as_ref()?;
        let ids: Vec<u32> = self.slots.keys().copied().collect();
        (0..ids.len()).find_map(|k| {
            let id = ids[(self.cursor + k) % ids.len()];
            self.slots[&id]
                .runnable(self.cfg.agent.episodes)
                .map(|e| (id, e))
        })
    }

    /// Runs episode `episode` of `agent` and sends its history (kept until acknowledged).
    pub fn run_one(
        &mut self,
        endpoint: &mut dyn Endpoint,
        agent: u32,
        episode: u32,
    ) -> Result<(), ActorError> {
        if let Some(pos) = self.slots.keys().position(|&id| id == agent) {
            self.cursor = pos + 1;
        }
        let (Some(m), Some(slot)) = (self.model.as_deref(), self.slots.get_mut(&agent)) else {
            return Ok(());
        };
        let Some(prefs) = slot.prefs.clone() else {
            return Ok(());
        };
        let beat = &mut self.beat;
        let history = {
            let _span = tracing::info_span!("episode", agent, episode).entered();
            let mut tick = || {
                // Heartbeats keep flowing during long episodes.
                let _ = beat.due(endpoint, RoleState::Running);
            };
            run_episode(&slot.plan, &prefs, m, self.opts.actor, &mut tick)?
        };
        {
            let _span = tracing::info_span!("send", kind = "history", agent, episode).entered();
            endpoint.send(&Message::History(history.clone()))?;
        }
        slot.unacked = Some((history, Instant::now()));
        self.outcome.episodes += 1;
        self.beat.counters.episodes_done += 1;
        Ok(())
    }

    /// Nothing to run: resends the histories whose acknowledgement is overdue.
    pub fn on_tick(&mut self, endpoint: &mut dyn Endpoint) -> Result<(), ActorError> {
        let now = Instant::now();
        for slot in self.slots.values_mut() {
            if let Some((h, sent)) = &mut slot.unacked
                && now.duration_since(*sent) >= self.opts.resend_after
            {
                tracing::info!(agent = h.agent, episode = h.episode, "resending history");
                endpoint.send(&Message::History(h.clone()))?;
                *sent = now;
                self.outcome.resends += 1;
            }
        }
        Ok(())
    }
}

/// Runs the actor until a Stop arrives.
pub fn run_actor(
    cfg: &ExperimentConfig,
    endpoint: &mut dyn Endpoint,
    make_model: &ModelFactory<'_>,
    opts: &ActorOptions,
) -> Result<ActorOutcome, ActorError> {
    let mut state = ActorState::new(cfg, make_model, opts);
    loop {
        state.beat.due(endpoint, RoleState::Running)?;
        let work = state.next_work();
        let timeout = if work.is_some() {
            Duration::ZERO
        } else {
            opts.heartbeat.min(opts.resend_after)
        };
        let incoming = {
            let _span = tracing::info_span!("receive").entered();
            endpoint.recv(timeout)?
        };
        if let Some(msg) = incoming {
            if state.on_message(endpoint, msg)? == Next::Stop {
                return Ok(state.outcome());
            }
            // Drain everything pending before running an episode.
            continue;
        }
        match work {
            Some((agent, episode)) => state.run_one(endpoint, agent, episode)?,
            None => state.on_tick(endpoint)?,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pepper_shared::infer::tabular::TabularModel;
    use pepper_shared::protocol::PREF_KIND_REWARD;
    use pepper_shared::transport::TransportSettings;
    use pepper_shared::transport::in_process::InProcessTransport;

    fn cfg() -> ExperimentConfig {
        let text = "name = \"a\"\n[env]\nkind = \"frozen_lake\"\n[env.frozen_lake]\nsize = 4\n\
                    map = [\"SFFF\", \"FHFH\", \"FFFU\", \"HFFG\"]\n[agent]\nobjective = \
                    \"reward\"\nepisodes = 3\nsteps = 3\n[planner]\ncandidates = 8\nhorizon = 2\n\
                    [sweep]\nobjectives = [\"reward\"]\nseeds = 3\n";
        ExperimentConfig::from_toml_str(text, "test", &[]).unwrap()
    }

    fn prefs(agent: u32, version: u32) -> Preferences {
        Preferences {
            agent,
            version,
            kind: PREF_KIND_REWARD,
            rows: 1,
            cols: 4,
            concentrations: vec![1.0; 4],
        }
    }

    fn opts(resend_after: Duration) -> ActorOptions {
        ActorOptions {
            actor: 0,
            heartbeat: Duration::from_secs(60),
            resend_after,
            restarts: 0,
            planner_threads: 1,
        }
    }

    fn assignment(epoch: u32, agents: &[u32]) -> Assignment {
        Assignment {
            actor: 0,
            agents: agents.to_vec(),
            epoch,
        }
    }

    fn tabular(
        cfg: &ExperimentConfig,
    ) -> impl Fn(&ModelSnapshot) -> Result<Box<dyn Imagination>, String> {
        let env = cfg.env.clone();
        move |_s: &ModelSnapshot| {
            TabularModel::from_env(&env)
                .map(|m| Box::new(m) as Box<dyn Imagination>)
                .map_err(|e| e.to_string())
        }
    }

    #[test]
    fn preferences_wait_for_their_assignment_and_only_newer_ones_replace_them() {
        let cfg = cfg();
        let factory = tabular(&cfg);
        let o = opts(Duration::from_secs(60));
        let mut s = ActorState::new(&cfg, &factory, &o);
        // Before the assignment: the highest version waits.
        s.on_preferences(prefs(1, 1));
        s.on_preferences(prefs(1, 0));
        assert_eq!(s.prefs_version(1), Some(1));
        // Another actor's assignment and then an older epoch change nothing.
        s.on_assignment(Assignment {
            actor: 1,
            ..assignment(5, &[0])
        })
        .unwrap();
        assert!(s.agents().is_empty());
        s.on_assignment(assignment(2, &[0, 1])).unwrap();
        s.on_assignment(assignment(1, &[2])).unwrap();
        assert_eq!(s.agents(), vec![0, 1]);
        // The early preferences moved into the slot; stale ones are ignored.
        assert_eq!(s.prefs_version(1), Some(1));
        assert_eq!(s.prefs_version(0), None);
        s.on_preferences(prefs(1, 0));
        assert_eq!(s.prefs_version(1), Some(1));
        s.on_preferences(prefs(1, 2));
        assert_eq!(s.prefs_version(1), Some(2));
        // A newer epoch keeps the agents it keeps (with their preferences) and drops the rest.
        s.on_assignment(assignment(3, &[1, 2])).unwrap();
        assert_eq!(s.agents(), vec![1, 2]);
        assert_eq!(s.prefs_version(1), Some(2));
    }

    #[test]
    fn work_needs_a_model_and_goes_round_robin_and_histories_wait_for_acknowledgement() {
        let cfg = cfg();
        let factory = tabular(&cfg);
        let o = opts(Duration::ZERO);
        let t = InProcessTransport::new(TransportSettings::new("actor-role", 3, 1)).unwrap();
        let mut actor = t.open(Role::Actor(0)).unwrap();
        let mut learner = t.open(Role::Learner).unwrap();
        let mut s = ActorState::new(&cfg, &factory, &o);
        s.on_assignment(assignment(1, &[0, 1, 2])).unwrap();
        for a in 0..3 {
            s.on_preferences(prefs(a, 0));
        }
        assert_eq!(s.next_work(), None, "no model yet");
        s.on_snapshot(&ModelSnapshot::new(1, b"tabular".to_vec()))
            .unwrap();
        let mut order = Vec::new();
        while let Some((agent, episode)) = s.next_work() {
            s.run_one(&mut actor, agent, episode).unwrap();
            order.push((agent, episode));
        }
        // Each agent's episode 0 once, in turn; then nothing until preferences version 1.
        assert_eq!(order, vec![(0, 0), (1, 0), (2, 0)]);
        assert_eq!(s.unacked(1), Some(0));
        assert_eq!(s.outcome().episodes, 3);
        let mut sent = Vec::new();
        while let Some(Incoming::History(h)) = learner.recv(Duration::from_millis(50)).unwrap() {
            sent.push((h.agent, h.episode));
        }
        assert_eq!(sent, order);
        // Overdue (resend_after = 0): every unacknowledged history goes again.
        s.on_tick(&mut actor).unwrap();
        assert_eq!(s.outcome().resends, 3);
        // Version 1 acknowledges episode 0 and makes episode 1 runnable.
        s.on_preferences(prefs(1, 1));
        assert_eq!(s.unacked(1), None);
        assert_eq!(s.next_work(), Some((1, 1)));
        s.on_tick(&mut actor).unwrap();
        assert_eq!(s.outcome().resends, 5, "agent 1 has nothing to resend");
    }

    #[test]
    fn a_stop_ends_the_loop_and_rejections_are_counted() {
        let cfg = cfg();
        let factory = tabular(&cfg);
        let o = opts(Duration::from_secs(60));
        let t = InProcessTransport::new(TransportSettings::new("actor-stop", 3, 1)).unwrap();
        let mut actor = t.open(Role::Actor(0)).unwrap();
        let mut s = ActorState::new(&cfg, &factory, &o);
        let r = Rejection {
            channel: pepper_shared::protocol::Channel::History,
            reason: pepper_shared::transport::RejectReason::WrongChannel { kind: "test" },
        };
        assert_eq!(
            s.on_message(&mut actor, Incoming::Rejected(r)).unwrap(),
            Next::Continue
        );
        assert_eq!(s.outcome().rejected, 1);
        let stop = pepper_shared::protocol::Stop {
            reason: pepper_shared::protocol::StopReason::Finished,
        };
        assert_eq!(
            s.on_message(&mut actor, Incoming::Stop(stop)).unwrap(),
            Next::Stop
        );
    }
}
