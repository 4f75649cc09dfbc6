//! The process runtime: the learner and `N` actors as child processes over iceoryx2, supervised
//! by the coordinator.
//!
//! ```text
//! write run.json; cleanup_stale (dead nodes of an earlier attempt of this run)
//! spawn  <exe> __learner --run-dir DIR            stdout+stderr -> DIR/traces/learner.stderr
//! spawn  <exe> __actor --run-dir DIR --index i    stdout+stderr -> DIR/traces/actor-i.stderr
//! coordinate(): assignments, progress; after every receive:
//!     heartbeat/status -> latest counters of that process (rejections, episodes)
//!     child exited (try_wait reaps it) or silent past runtime.deadline_ms (SIGKILL, reap):
//!         cleanup_stale; respawn with --restarts n+1 after a back-off of
//!         restart_backoff * 2^n (at most MAX_BACKOFF); an actor also gets its Assignment again
//!         with a higher epoch (the learner restores from its checkpoints and republishes the
//!         snapshot and every agent's preferences); more than max_restarts -> fail
//!     SIGINT/SIGTERM/SIGHUP -> stop with "interrupted"
//! Stop; wait for the children (stop_timeout, then SIGKILL), reap them all
//! cleanup_stale; drop the coordinator's node; remove_run_residue -> no shared memory left
//! DIR/runtime.json: per role restarts, rejected messages, episodes, pid history, exits
//! ```
//!
//! Children run in their own process group, so a Ctrl-C in the terminal reaches only the
//! coordinator, which stops them through the protocol (and reaps them) rather than leaving
//! half-dead nodes behind. A child whose coordinator dies stops by itself
//! ([`pepper_shared::runtime::Cancel::watch_parent`]).
//!
//! Silence is measured on the coordinator's own clock of wake-ups: a gap between two wake-ups
//! (the coordinator itself was descheduled) counts at most [`MAX_TICK`], so a stalled coordinator
//! does not mistake its own backlog of heartbeats for silent children.

use std::collections::BTreeMap;
use std::fs::OpenOptions;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use indicatif::ProgressBar;
use pepper_shared::config::ExperimentConfig;
use pepper_shared::protocol::{Assignment, Counters, Message, Role, Stop, StopReason};
use pepper_shared::rundir::{RUNTIME_FILE, role_stderr};
use pepper_shared::runtime::Cancel;
pub use pepper_shared::runtime::{ModelKind, RunManifest};
use pepper_shared::transport::iceoryx2::Iceoryx2Transport;
use pepper_shared::transport::{Endpoint, Incoming, TransportSettings};
use serde::{Deserialize, Serialize};

use crate::run::{RunStats, agents_of, coordinate};

/// Restarts allowed per role (the learner, each actor) before the run fails.
pub const MAX_RESTARTS: u32 = 5;
/// Wait before a role's first restart; it doubles with every further restart of that role.
pub const RESTART_BACKOFF: Duration = Duration::from_millis(250);
/// Longest wait before a restart.
pub const MAX_BACKOFF: Duration = Duration::from_secs(8);
/// Largest gap between two supervisor wake-ups counted as silence of the children.
pub const MAX_TICK: Duration = Duration::from_millis(500);

/// The run was interrupted by a signal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("interrupted")]
pub struct Interrupted;

/// How the process runtime starts and supervises its children.
#[derive(Debug, Clone)]
pub struct SuperviseOptions {
    /// The executable with the hidden role subcommands `__learner` and `__actor` (the `pepper`
    /// binary).
    pub program: PathBuf,
    /// Restarts allowed per role.
    pub max_restarts: u32,
    /// Wait before a role's first restart (doubled for every later one, at most
    /// [`MAX_BACKOFF`]), so that a role failing at start-up does not use up its restarts at once.
    pub restart_backoff: Duration,
    /// How long children get to exit after Stop before they are killed.
    pub stop_timeout: Duration,
}

impl SuperviseOptions {
    /// Options that spawn this executable ([`std::env::current_exe`]).
    pub fn current_exe() -> anyhow::Result<Self> {
        Ok(Self {
            program: std::env::current_exe().context("locating the pepper executable")?,
            max_restarts: MAX_RESTARTS,
            restart_backoff: RESTART_BACKOFF,
            stop_timeout: Duration::from_secs(10),
        })
    }
}

/// What `runtime.json` says about the run as a whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunState {
    /// Children are running.
    Running,
    /// Every agent finished; everything was stopped and cleaned up.
    Finished,
    /// The run failed (see `error`).
    Failed,
    /// A signal stopped the run.
    Interrupted,
}

/// One role's history in `runtime.json`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RoleReport {
    /// Times the role was restarted.
    pub restarts: u32,
    /// Messages its processes rejected (sum over all its processes, as last reported).
    pub rejected: u64,
    /// Learner: episodes applied (restored ones included). Actor: episodes run, summed over its
    /// processes (a restarted actor may run an episode again; the learner applies it once).
    pub episodes: u64,
    /// Process ids, oldest first.
    pub pids: Vec<u32>,
    /// How each process that ended ended, oldest first (`exit code 0`, `signal 9`,
    /// `killed: ...`).
    pub exits: Vec<String>,
    /// Whether the role's current process is running and has reported (heartbeat or status),
    /// i.e. has opened its endpoint.
    #[serde(default)]
    pub reported: bool,
}

/// The coordinator's own line in `runtime.json`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct CoordinatorReport {
    /// Its process id.
    pub pid: u32,
    /// Messages it rejected (status channel).
    pub rejected: u64,
}

/// `runtime.json`: written when the children start, whenever a restart or a rejection count
/// changes, and at the end.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RuntimeReport {
    /// Run id.
    pub run_id: String,
    /// Where the run stands.
    pub state: RunState,
    /// Why it failed, if it did.
    pub error: Option<String>,
    /// Actor processes.
    pub actors: u32,
    /// The coordinator.
    pub coordinator: CoordinatorReport,
    /// Per role (`learner`, `actor-0`, ...).
    pub roles: BTreeMap<String, RoleReport>,
    /// What could not be cleaned up at the end, if anything (shared memory of the run is left).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cleanup: Option<String>,
}

impl RuntimeReport {
    /// Path of the report in `run_dir`.
    pub fn path(run_dir: &Path) -> PathBuf {
        run_dir.join(RUNTIME_FILE)
    }

    /// Reads `run_dir/runtime.json`.
    pub fn read(run_dir: &Path) -> anyhow::Result<Self> {
        let path = Self::path(run_dir);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("decoding {}", path.display()))
    }

    /// Sum of the rejections of every role and the coordinator.
    pub fn total_rejected(&self) -> u64 {
        self.coordinator.rejected + self.roles.values().map(|r| r.rejected).sum::<u64>()
    }

    fn write(&self, run_dir: &Path) -> anyhow::Result<()> {
        let path = Self::path(run_dir);
        let tmp = run_dir.join(format!("{RUNTIME_FILE}.tmp"));
        let text = serde_json::to_string_pretty(self).context("encoding runtime.json")?;
        std::fs::write(&tmp, text + "\n").with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, &path).with_context(|| format!("writing {}", path.display()))
    }
}

/// One process of a role: its pid and its latest counters.
#[derive(Debug, Clone, Copy)]
struct Life {
    pid: u32,
    counters: Counters,
    /// It has sent a heartbeat or a status (its endpoint is open).
    reported: bool,
}

/// A supervised role.
#[derive(Debug)]
struct Slot {
    role: Role,
    child: Option<Child>,
    restarts: u32,
    lives: Vec<Life>,
    exits: Vec<String>,
    silent_for: Duration,
    /// When the ended process is started again (none while one runs).
    respawn_at: Option<Instant>,
}

/// The wait before restart number `n + 1` of a role: `base * 2^n`, at most [`MAX_BACKOFF`].
pub fn backoff(base: Duration, n: u32) -> Duration {
    base.saturating_mul(1u32 << n.min(16)).min(MAX_BACKOFF)
}

impl Slot {
    fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    fn report(&self) -> RoleReport {
        let rejected = self
            .lives
            .iter()
            .map(|l| l.counters.messages_rejected)
            .sum();
        let episodes = match self.role {
            // The learner's count includes what it restored from its checkpoints.
            Role::Learner => self
                .lives
                .iter()
                .map(|l| l.counters.episodes_done)
                .max()
                .unwrap_or(0),
            _ => self.lives.iter().map(|l| l.counters.episodes_done).sum(),
        };
        RoleReport {
            restarts: self.restarts,
            rejected,
            episodes,
            pids: self.lives.iter().map(|l| l.pid).collect(),
            exits: self.exits.clone(),
            reported: self.child.is_some() && self.lives.last().is_some_and(|l| l.reported),
        }
    }
}

fn describe(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exit code {code}"),
        (None, Some(sig)) => format!("signal {sig}"),
        _ => status.to_string(),
    }
}

/// The last non-empty line of a role's stderr file, for error messages.
fn last_line(path: &Path) -> Option<String> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .map(|l| l.trim().chars().take(300).collect())
}

struct Supervisor<'a> {
    cfg: &'a ExperimentConfig,
    run_dir: PathBuf,
    manifest: &'a RunManifest,
    opts: &'a SuperviseOptions,
    transport: Iceoryx2Transport,
    slots: Vec<Slot>,
    epoch: u32,
    coordinator_rejected: u64,
    deadline: Duration,
    last_tick: Instant,
    cancel: Cancel,
    dirty: bool,
    cleanup: Option<String>,
}

impl Supervisor<'_> {
    fn slot_index(&self, role: Role) -> Option<usize> {
        match role {
            Role::Learner => Some(0),
            Role::Actor(i) if i < self.manifest.actors => Some(i as usize + 1),
            _ => None,
        }
    }

    fn report(&self, state: RunState, error: Option<String>) -> RuntimeReport {
        RuntimeReport {
            cleanup: self.cleanup.clone(),
            run_id: self.manifest.run_id.clone(),
            state,
            error,
            actors: self.manifest.actors,
            coordinator: CoordinatorReport {
                pid: std::process::id(),
                rejected: self.coordinator_rejected,
            },
            roles: self
                .slots
                .iter()
                .map(|s| (s.role.to_string(), s.report()))
                .collect(),
        }
    }

    fn write_report(&mut self, state: RunState, error: Option<String>) -> anyhow::Result<()> {
        self.dirty = false;
        self.report(state, error).write(&self.run_dir)
    }

    /// Starts the process of slot `idx`.
    fn spawn(&mut self, idx: usize) -> anyhow::Result<()> {
        let slot = &mut self.slots[idx];
        let log_path = role_stderr(&self.run_dir, slot.role);
        let log = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("opening {}", log_path.display()))?;
        let log2 = log
            .try_clone()
            .with_context(|| format!("opening {}", log_path.display()))?;
        let mut cmd = Command::new(&self.opts.program);
        match slot.role {
            Role::Learner => {
                cmd.arg("__learner");
            }
            Role::Actor(i) => {
                cmd.args(["__actor", "--index", &i.to_string()]);
            }
            Role::Coordinator => bail!("the coordinator is not a child"),
        }
        cmd.arg("--run-dir")
            .arg(&self.run_dir)
            .arg("--restarts")
            .arg(slot.restarts.to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::from(log))
            .stderr(Stdio::from(log2))
            // Own process group: a terminal's Ctrl-C reaches only the coordinator.
            .process_group(0);
        let child = cmd.spawn().with_context(|| {
            format!(
                "starting {} ({} {})",
                slot.role,
                self.opts.program.display(),
                if slot.role == Role::Learner {
                    "__learner"
                } else {
                    "__actor"
                }
            )
        })?;
        tracing::info!(role = %slot.role, pid = child.id(), restarts = slot.restarts, "spawned");
        slot.lives.push(Life {
            pid: child.id(),
            counters: Counters::default(),
            reported: false,
        });
        slot.child = Some(child);
        slot.silent_for = Duration::ZERO;
        self.dirty = true;
        Ok(())
    }

    /// Takes what a received message says about the children.
    fn observe(&mut self, msg: &Incoming) {
        let (role, pid, counters) = match msg {
            Incoming::Heartbeat(h) => (h.role, h.pid, h.counters),
            Incoming::Status(s) => (s.role, s.pid, s.counters),
            Incoming::Rejected(_) => {
                self.coordinator_rejected += 1;
                self.dirty = true;
                return;
            }
            _ => return,
        };
        let Some(idx) = self.slot_index(role) else {
            return;
        };
        let slot = &mut self.slots[idx];
        if slot.pid() == Some(pid) {
            slot.silent_for = Duration::ZERO;
        }
        // Reports of an earlier process of the role may still arrive after its restart.
        if let Some(life) = slot.lives.iter_mut().rev().find(|l| l.pid == pid) {
            if life.counters.messages_rejected != counters.messages_rejected || !life.reported {
                self.dirty = true;
            }
            life.counters = counters;
            life.reported = true;
        }
    }

    /// Reaps exited children, kills silent ones, restarts both. Called after every receive.
    fn check(&mut self, endpoint: &mut dyn Endpoint) -> anyhow::Result<()> {
        if self.cancel.is_cancelled() {
            return Err(Interrupted.into());
        }
        let now = Instant::now();
        let dt = now.saturating_duration_since(self.last_tick).min(MAX_TICK);
        self.last_tick = now;
        for idx in 0..self.slots.len() {
            let slot = &mut self.slots[idx];
            if slot.respawn_at.is_some_and(|at| at <= now) {
                self.respawn(idx, endpoint)?;
                continue;
            }
            let Some(child) = slot.child.as_mut() else {
                continue;
            };
            slot.silent_for += dt;
            let role = slot.role;
            let how = match child
                .try_wait()
                .with_context(|| format!("waiting for {role}"))?
            {
                Some(status) => describe(status),
                None if slot.silent_for > self.deadline => {
                    let silent = slot.silent_for;
                    tracing::warn!(%role, pid = child.id(), ?silent, "no heartbeat; killing");
                    // An error here means it exited in the meantime; wait() reaps it either way.
                    let _ = child.kill();
                    let status = child.wait().with_context(|| format!("reaping {role}"))?;
                    format!(
                        "killed after {:.1} s without a heartbeat ({})",
                        silent.as_secs_f64(),
                        describe(status)
                    )
                }
                None => continue,
            };
            self.restart(idx, how)?;
        }
        if self.dirty {
            self.write_report(RunState::Running, None)?;
        }
        Ok(())
    }

    /// Slot `idx`'s process has ended (and was reaped): clean its resources and schedule another
    /// after the back-off.
    fn restart(&mut self, idx: usize, how: String) -> anyhow::Result<()> {
        let slot = &mut self.slots[idx];
        let role = slot.role;
        let pid = slot.pid().unwrap_or(0);
        slot.child = None;
        slot.exits.push(how.clone());
        self.dirty = true;
        tracing::warn!(%role, pid, how = %how, restarts = slot.restarts, "process ended");
        if slot.restarts >= self.opts.max_restarts {
            let last = last_line(&role_stderr(&self.run_dir, role))
                .map(|l| format!("; its last words: {l}"))
                .unwrap_or_default();
            bail!(
                "{role} ended {} times (last: {how}){last}; giving up after {} restarts",
                slot.restarts + 1,
                self.opts.max_restarts
            );
        }
        match self.transport.cleanup_stale() {
            Ok(r) => tracing::info!(
                removed = r.removed,
                failed = r.failed,
                alive = r.alive,
                "stale nodes cleaned"
            ),
            Err(e) => tracing::warn!(error = %e, "cannot clean stale nodes"),
        }
        let wait = backoff(self.opts.restart_backoff, self.slots[idx].restarts);
        tracing::info!(%role, wait_ms = wait.as_millis() as u64, "restarting after a back-off");
        self.slots[idx].respawn_at = Some(Instant::now() + wait);
        Ok(())
    }

    /// Starts slot `idx`'s process again (its back-off has passed); an actor gets its agents.
    fn respawn(&mut self, idx: usize, endpoint: &mut dyn Endpoint) -> anyhow::Result<()> {
        let role = self.slots[idx].role;
        self.slots[idx].respawn_at = None;
        self.slots[idx].restarts += 1;
        self.spawn(idx)?;
        if let Role::Actor(actor) = role {
            self.epoch += 1;
            endpoint.send(&Message::Assignment(Assignment {
                actor,
                agents: agents_of(self.cfg, actor, self.manifest.actors),
                epoch: self.epoch,
            }))?;
        }
        Ok(())
    }

    /// Waits for every child to exit (receiving meanwhile, so final heartbeats are counted and
    /// late joiners still get the Stop), then kills and reaps what is left.
    fn wait_children(&mut self, endpoint: &mut dyn Endpoint) {
        let until = Instant::now() + self.opts.stop_timeout;
        loop {
            let mut running = 0;
            for slot in &mut self.slots {
                let Some(child) = slot.child.as_mut() else {
                    continue;
                };
                match child.try_wait() {
                    Ok(Some(status)) => {
                        slot.exits.push(describe(status));
                        slot.child = None;
                    }
                    Ok(None) => running += 1,
                    Err(e) => {
                        tracing::warn!(role = %slot.role, error = %e, "cannot wait");
                        running += 1;
                    }
                }
            }
            if running == 0 || Instant::now() >= until {
                break;
            }
            match endpoint.recv(Duration::from_millis(50)) {
                Ok(Some(msg)) => self.observe(&msg),
                Ok(None) => {}
                Err(e) => {
                    tracing::warn!(error = %e, "receive failed while stopping");
                    std::thread::sleep(Duration::from_millis(50));
                }
            }
        }
        // Drain what is still queued (the last heartbeats).
        while let Ok(Some(msg)) = endpoint.recv(Duration::ZERO) {
            self.observe(&msg);
        }
        self.kill_all("killed at shutdown");
    }

    /// SIGKILLs and reaps every child still running.
    fn kill_all(&mut self, why: &str) {
        for slot in &mut self.slots {
            if let Some(mut child) = slot.child.take() {
                tracing::warn!(role = %slot.role, pid = child.id(), "{why}");
                let _ = child.kill();
                match child.wait() {
                    Ok(status) => slot.exits.push(format!("{why} ({})", describe(status))),
                    Err(e) => slot.exits.push(format!("{why} (not reaped: {e})")),
                }
            }
        }
    }
}

impl Drop for Supervisor<'_> {
    fn drop(&mut self) {
        // Never leave a child behind, whatever happened.
        self.kill_all("killed by the coordinator's exit");
    }
}

/// Runs `cfg` with the learner and `actors` actors as child processes of this executable
/// ([`SuperviseOptions::current_exe`]); see the module docs. `run_dir` must hold `config.toml`
/// (the resolved config) and the snapshot file named by `manifest`; `run.json` is written here.
pub fn run_processes(
    cfg: &ExperimentConfig,
    run_dir: &Path,
    manifest: &RunManifest,
    actors: u32,
    bar: &ProgressBar,
) -> anyhow::Result<RunStats> {
    run_processes_with(
        cfg,
        run_dir,
        manifest,
        actors,
        bar,
        &SuperviseOptions::current_exe()?,
    )
}

/// [`run_processes`] with explicit options.
pub fn run_processes_with(
    cfg: &ExperimentConfig,
    run_dir: &Path,
    manifest: &RunManifest,
    actors: u32,
    bar: &ProgressBar,
    opts: &SuperviseOptions,
) -> anyhow::Result<RunStats> {
    if manifest.actors != actors {
        bail!(
            "the manifest names {} actors, the run asks for {actors}",
            manifest.actors
        );
    }
    manifest.validate().map_err(anyhow::Error::msg)?;
    pepper_shared::runtime::init_iceoryx2_logging();
    let run_dir = run_dir
        .canonicalize()
        .with_context(|| format!("run directory {}", run_dir.display()))?;
    pepper_shared::rundir::create_folders(&run_dir)?;
    manifest.write(&run_dir)?;
    let agents = u32::try_from(cfg.agent_id_bound()).context("too many agents")?;
    let transport = Iceoryx2Transport::new(TransportSettings::new(
        manifest.run_id.clone(),
        agents,
        actors,
    ))?;
    let report = transport.cleanup_stale()?;
    if report.removed + report.failed > 0 {
        tracing::warn!(
            removed = report.removed,
            failed = report.failed,
            "stale nodes at start"
        );
    }
    let cancel = match Cancel::on_signals() {
        Ok(c) => {
            c.reset();
            c
        }
        Err(e) => {
            tracing::warn!(error = %e, "no signal handling");
            Cancel::new()
        }
    };
    let mut slots = vec![Slot {
        role: Role::Learner,
        child: None,
        restarts: 0,
        lives: Vec::new(),
        exits: Vec::new(),
        silent_for: Duration::ZERO,
        respawn_at: None,
    }];
    slots.extend((0..actors).map(|i| Slot {
        role: Role::Actor(i),
        child: None,
        restarts: 0,
        lives: Vec::new(),
        exits: Vec::new(),
        silent_for: Duration::ZERO,
        respawn_at: None,
    }));
    let mut sup = Supervisor {
        cfg,
        run_dir: run_dir.clone(),
        manifest,
        opts,
        transport: transport.clone(),
        slots,
        epoch: 1,
        coordinator_rejected: 0,
        deadline: Duration::from_millis(cfg.runtime.deadline_ms.max(1)),
        last_tick: Instant::now(),
        cancel,
        dirty: true,
        cleanup: None,
    };
    let mut endpoint = transport.open(Role::Coordinator)?;
    let started = (0..sup.slots.len()).try_for_each(|idx| sup.spawn(idx));
    let result = started.and_then(|()| {
        sup.write_report(RunState::Running, None)?;
        let mut alive = |ep: &mut dyn Endpoint, seen: Option<&Incoming>| {
            if let Some(msg) = seen {
                sup.observe(msg);
            }
            sup.check(ep)
        };
        coordinate(cfg, &mut endpoint, actors, bar, &mut alive)
    });
    // coordinate() sent Stop when it finished; on an error the children still need one.
    let (state, error) = match &result {
        Ok(_) => (RunState::Finished, None),
        Err(e) if e.is::<Interrupted>() => (RunState::Interrupted, Some(e.to_string())),
        Err(e) => (RunState::Failed, Some(format!("{e:#}"))),
    };
    if let Err(e) = &result {
        let reason = match state {
            RunState::Interrupted => StopReason::Interrupted,
            _ => StopReason::Failed(format!("{e:#}").chars().take(512).collect()),
        };
        if let Err(e) = endpoint.send(&Message::Stop(Stop { reason })) {
            tracing::warn!(error = %e, "cannot send stop");
        }
    }
    sup.wait_children(&mut endpoint);
    drop(endpoint);
    // A leftover does not change the results: it is reported, not fatal.
    if let Err(e) = cleanup(&transport) {
        let e = format!("{e:#}");
        tracing::warn!(error = %e, "the run's shared memory could not be removed completely");
        sup.cleanup = Some(e);
    }
    sup.write_report(state, error)?;
    result
}

/// Removes what the run left in shared memory: resources of dead nodes, then the run's node
/// counter once no node is left.
///
/// iceoryx2 0.10 cannot clean a node whose process died while it was creating a port (the port's
/// tag file outlives the cleanup, and the node stays listed as dead); such a node, and so the
/// run's node counter, stays behind and is reported here.
fn cleanup(transport: &Iceoryx2Transport) -> anyhow::Result<()> {
    let report = transport.cleanup_stale()?;
    if !transport.remove_run_residue()? {
        let nodes = transport.nodes()?;
        bail!(
            "{} iceoryx2 node(s) of the run remain after every process stopped \
             ({} could not be cleaned): {nodes:?}",
            nodes.len(),
            report.failed
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn role_reports_sum_over_lives() {
        let life = |pid, episodes, rejected| Life {
            pid,
            counters: Counters {
                episodes_done: episodes,
                messages_rejected: rejected,
                ..Counters::default()
            },
            reported: true,
        };
        let mut slot = Slot {
            role: Role::Actor(0),
            child: None,
            restarts: 1,
            lives: vec![life(10, 4, 1), life(11, 3, 2)],
            exits: vec!["signal 9".into()],
            silent_for: Duration::ZERO,
            respawn_at: None,
        };
        let r = slot.report();
        assert_eq!((r.episodes, r.rejected, r.restarts), (7, 3, 1));
        assert_eq!(r.pids, vec![10, 11]);
        slot.role = Role::Learner;
        assert_eq!(
            slot.report().episodes,
            4,
            "the learner's count is cumulative"
        );
    }

    #[test]
    fn exit_statuses_are_described() {
        assert_eq!(describe(ExitStatus::from_raw(0)), "exit code 0");
        assert_eq!(describe(ExitStatus::from_raw(1 << 8)), "exit code 1");
        assert_eq!(describe(ExitStatus::from_raw(9)), "signal 9");
    }

    #[test]
    fn runtime_report_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let mut roles = BTreeMap::new();
        roles.insert(
            "learner".to_string(),
            RoleReport {
                restarts: 1,
                rejected: 2,
                episodes: 36,
                pids: vec![5, 6],
                exits: vec!["signal 9".into(), "exit code 0".into()],
                reported: false,
            },
        );
        let r = RuntimeReport {
            run_id: "r".into(),
            state: RunState::Finished,
            error: None,
            actors: 2,
            coordinator: CoordinatorReport {
                pid: 1,
                rejected: 3,
            },
            roles,
            cleanup: None,
        };
        r.write(dir.path()).unwrap();
        assert_eq!(RuntimeReport::read(dir.path()).unwrap(), r);
        assert_eq!(r.total_rejected(), 5);
    }

    #[test]
    fn last_line_skips_blank_lines() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.stderr");
        std::fs::write(&p, "one\nerror: two\n\n").unwrap();
        assert_eq!(last_line(&p).as_deref(), Some("error: two"));
        assert_eq!(last_line(&dir.path().join("missing")), None);
    }

    #[test]
    fn restarts_back_off_exponentially_up_to_a_cap() {
        let base = Duration::from_millis(250);
        let waits: Vec<u128> = (0..7).map(|n| backoff(base, n).as_millis()).collect();
        assert_eq!(waits, vec![250, 500, 1000, 2000, 4000, 8000, 8000]);
        assert_eq!(backoff(base, u32::MAX), MAX_BACKOFF);
        assert_eq!(backoff(Duration::ZERO, 3), Duration::ZERO);
    }

    #[test]
    fn a_role_failing_at_start_up_backs_off_between_restarts_then_the_run_fails() {
        // Children that exit at once (`false`): every role is restarted after 100 ms, then
        // 200 ms, and the run gives up on the third exit of a role, not within a millisecond.
        let dir = tempfile::tempdir().unwrap();
        let cfg = ExperimentConfig::from_toml_str(
            "name = \"b\"\n[env]\nkind = \"frozen_lake\"\n[env.frozen_lake]\nsize = 4\n",
            "test",
            &[],
        )
        .unwrap();
        let manifest = RunManifest {
            run_id: format!("backoff-{}", std::process::id()),
            actors: 1,
            snapshot: PathBuf::from("model.snapshot"),
            model: ModelKind::Tabular,
            shard: None,
        };
        std::fs::write(dir.path().join("model.snapshot"), b"tabular\n").unwrap();
        let opts = SuperviseOptions {
            program: PathBuf::from("false"),
            max_restarts: 2,
            restart_backoff: Duration::from_millis(100),
            stop_timeout: Duration::from_secs(2),
        };
        let t0 = Instant::now();
        let err = run_processes_with(
            &cfg,
            dir.path(),
            &manifest,
            1,
            &ProgressBar::hidden(),
            &opts,
        )
        .unwrap_err();
        let waited = t0.elapsed();
        let msg = format!("{err:#}");
        assert!(
            msg.contains("ended 3 times") && msg.contains("giving up after 2 restarts"),
            "{msg}"
        );
        assert!(waited >= Duration::from_millis(300), "{waited:?}");
        let report = RuntimeReport::read(dir.path()).unwrap();
        assert_eq!(report.state, RunState::Failed);
        assert!(
            report
                .roles
                .values()
                .any(|r| r.restarts == 2 && r.exits.len() == 3),
            "{report:?}"
        );
    }
}
