//! The process runtime: a run's learner and `N` actors as child processes over iceoryx2,
//! supervised by the coordinator. Both kinds of run use it: planning runs (`pepper run`,
//! [`run_processes`]) and distributed world-model training (`pepper train --actors N`,
//! [`crate::training::dist`]); what differs is data of the run's [`RunKind`] (the role command
//! lines, where a role's output goes, whether a role is restarted) and the driver that talks to
//! the children.
//!
//! ```text
//! write run.json; cleanup_stale (dead nodes of an earlier attempt of this run)
//! spawn (own process group) per RunKind, with DIR = the run directory:
//!   planning  <exe> __learner --run-dir DIR --restarts n            -> DIR/traces/learner.stderr
//!             <exe> __actor --index i --run-dir DIR --restarts n    -> DIR/traces/actor-i.stderr
//!   training  <exe> __train-learner --run-dir DIR --restarts 0 --backend B   -> the terminal
//!             <exe> __collector --index i --run-dir DIR --restarts n  -> DIR/traces/actor-i.stderr
//! the driver (planning: run::coordinate; training: dist::drive) receives; after every receive:
//!     observe: heartbeat/status -> latest counters of that process (rejections, episodes)
//!     check:   child exited (try_wait reaps it) or silent past runtime.deadline_ms (SIGKILL,
//!              reap): cleanup_stale; respawn with --restarts n+1 after a back-off of
//!              restart_backoff * 2^n (at most MAX_BACKOFF); the respawned roles go back to
//!              the driver, which hands a respawned actor its work again (planning: its
//!              Assignment with a higher epoch; training: the missing episodes of the round);
//!              more than max_restarts, or any end of a role its kind does not restart (the
//!              training learner) -> fail, naming the role and its last stderr line
//!     SIGINT/SIGTERM/SIGHUP -> stop with "interrupted"
//! Stop; wait for the children (stop_timeout, then SIGKILL), reap them all
//! cleanup_stale; drop the coordinator's node; remove_run_residue -> no shared memory left
//! DIR/runtime.json: per role restarts, rejected messages, episodes, pid history, exits
//! ```
//!
//! Children run in their own process group, so a Ctrl-C in the terminal reaches only the
//! coordinator, which stops them through the protocol (and reaps them) rather than leaving
//! half-dead nodes behind. A child whose coordinator dies stops by itself
//! ([`pepper_shared::runtime::Cancel::watch_parent`]). Whatever ends the coordinator, dropping
//! the [`Supervisor`] kills and reaps every child still running.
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
    /// The executable with the hidden role subcommands of the [`RunKind`] (the `pepper`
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

/// Where a child's stdout and stderr go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RoleOutput {
    /// Appended to `traces/<role>.stderr` of the run directory.
    TraceFile,
    /// The coordinator's own stdout and stderr (the terminal): for a role whose progress bar
    /// the user watches. Such a role writes its error line to `traces/<role>.stderr` itself, so
    /// that the coordinator can name it.
    Terminal,
}

/// Whether a role's process is started again when it ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Restarts {
    /// Up to [`SuperviseOptions::max_restarts`] times, after a back-off.
    Supervised,
    /// Never: its end fails the run; the text says why (it ends the error message).
    Never(&'static str),
}

/// How the processes of one role are started.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RoleCommand {
    /// The hidden subcommand of the executable, e.g. `__actor`.
    pub subcommand: String,
    /// Arguments after the common ones (`[--index i] --run-dir DIR --restarts n`).
    pub args: Vec<String>,
    /// Where its output goes.
    pub output: RoleOutput,
    /// Whether it is restarted.
    pub restarts: Restarts,
}

/// What the children of one kind of run are: the learner's and every actor's command.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunKind {
    /// The learner.
    pub learner: RoleCommand,
    /// Every actor (`--index i` names which).
    pub actor: RoleCommand,
}

impl RunKind {
    /// A planning run: `__learner` and `__actor`, output to the trace files, both restarted
    /// (the learner restores from its checkpoints).
    pub fn planning() -> Self {
        let role = |subcommand: &str| RoleCommand {
            subcommand: subcommand.into(),
            args: Vec::new(),
            output: RoleOutput::TraceFile,
            restarts: Restarts::Supervised,
        };
        Self {
            learner: role("__learner"),
            actor: role("__actor"),
        }
    }

    /// A distributed training run on burn backend `backend`: `__train-learner` (output to the
    /// terminal, for its progress bar; never restarted: it holds the collected episodes only in
    /// memory) and `__collector` (restarted; its missing episodes are collected again).
    pub fn training(backend: &str) -> Self {
        Self {
            learner: RoleCommand {
                subcommand: "__train-learner".into(),
                args: vec!["--backend".into(), backend.into()],
                output: RoleOutput::Terminal,
                restarts: Restarts::Never(
                    "a training learner is not restarted (it holds the collected episodes only \
                     in memory)",
                ),
            },
            actor: RoleCommand {
                subcommand: "__collector".into(),
                args: Vec::new(),
                output: RoleOutput::TraceFile,
                restarts: Restarts::Supervised,
            },
        }
    }

    /// The command of `role`.
    pub fn command(&self, role: Role) -> &RoleCommand {
        match role {
            Role::Actor(_) => &self.actor,
            _ => &self.learner,
        }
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

/// The children of one run: spawns, observes, reaps, kills the silent ones and restarts them,
/// writes `runtime.json`; kills and reaps what is left when dropped. Built by [`supervise`],
/// which hands it to the run's driver.
pub struct Supervisor<'a> {
    run_dir: PathBuf,
    manifest: &'a RunManifest,
    kind: &'a RunKind,
    opts: &'a SuperviseOptions,
    transport: Iceoryx2Transport,
    slots: Vec<Slot>,
    coordinator_rejected: u64,
    deadline: Duration,
    last_tick: Instant,
    cancel: Cancel,
    dirty: bool,
    cleanup: Option<String>,
}

impl Supervisor<'_> {
    /// The run directory (canonical).
    pub fn run_dir(&self) -> &Path {
        &self.run_dir
    }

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
        let command = self.kind.command(slot.role);
        let mut cmd = Command::new(&self.opts.program);
        cmd.arg(&command.subcommand);
        match slot.role {
            Role::Learner => {}
            Role::Actor(i) => {
                cmd.args(["--index", &i.to_string()]);
            }
            Role::Coordinator => bail!("the coordinator is not a child"),
        }
        cmd.arg("--run-dir")
            .arg(&self.run_dir)
            .arg("--restarts")
            .arg(slot.restarts.to_string())
            .args(&command.args)
            .stdin(Stdio::null())
            // Own process group: a terminal's Ctrl-C reaches only the coordinator.
            .process_group(0);
        match command.output {
            RoleOutput::TraceFile => {
                let log = OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&log_path)
                    .with_context(|| format!("opening {}", log_path.display()))?;
                let log2 = log
                    .try_clone()
                    .with_context(|| format!("opening {}", log_path.display()))?;
                cmd.stdout(Stdio::from(log)).stderr(Stdio::from(log2));
            }
            RoleOutput::Terminal => {
                cmd.stdout(Stdio::inherit()).stderr(Stdio::inherit());
            }
        }
        let child = cmd.spawn().with_context(|| {
            format!(
                "starting {} ({} {})",
                slot.role,
                self.opts.program.display(),
                command.subcommand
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

    /// Takes what a received message says about the children (call it with every message).
    pub fn observe(&mut self, msg: &Incoming) {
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

    /// Reaps exited children, kills silent ones, restarts both; call it after every receive.
    /// Returns the roles started again by this call (the driver hands them their work again).
    /// An error ends the run: [`Interrupted`] on a signal, or a role that may not restart.
    pub fn check(&mut self) -> anyhow::Result<Vec<Role>> {
        if self.cancel.is_cancelled() {
            return Err(Interrupted.into());
        }
        let now = Instant::now();
        let dt = now.saturating_duration_since(self.last_tick).min(MAX_TICK);
        self.last_tick = now;
        let mut respawned = Vec::new();
        for idx in 0..self.slots.len() {
            let slot = &mut self.slots[idx];
            if slot.respawn_at.is_some_and(|at| at <= now) {
                self.respawn(idx)?;
                respawned.push(self.slots[idx].role);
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
        Ok(respawned)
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
        let last = || {
            last_line(&role_stderr(&self.run_dir, role))
                .map(|l| format!("; its last words: {l}"))
                .unwrap_or_default()
        };
        if let Restarts::Never(why) = self.kind.command(role).restarts {
            bail!("{role} ended ({how}){}; {why}", last());
        }
        if slot.restarts >= self.opts.max_restarts {
            let last = last();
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

    /// Starts slot `idx`'s process again (its back-off has passed).
    fn respawn(&mut self, idx: usize) -> anyhow::Result<()> {
        self.slots[idx].respawn_at = None;
        self.slots[idx].restarts += 1;
        self.spawn(idx)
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
    let run_dir = run_dir
        .canonicalize()
        .with_context(|| format!("run directory {}", run_dir.display()))?;
    pepper_shared::rundir::create_folders(&run_dir)?;
    manifest.write(&run_dir)?;
    let agents = u32::try_from(cfg.agent_id_bound()).context("too many agents")?;
    let settings = TransportSettings::new(manifest.run_id.clone(), agents, actors);
    let kind = RunKind::planning();
    supervise(
        cfg,
        &run_dir,
        manifest,
        settings,
        &kind,
        opts,
        |sup, endpoint| {
            // coordinate() sent every actor its Assignment with epoch 1; a restarted actor gets its
            // agents again with a higher one.
            let mut epoch = 1;
            let mut alive = |ep: &mut dyn Endpoint, seen: Option<&Incoming>| {
                if let Some(msg) = seen {
                    sup.observe(msg);
                }
                for role in sup.check()? {
                    if let Role::Actor(actor) = role {
                        epoch += 1;
                        ep.send(&Message::Assignment(Assignment {
                            actor,
                            agents: agents_of(cfg, actor, actors),
                            epoch,
                        }))?;
                    }
                }
                Ok(())
            };
            coordinate(cfg, endpoint, actors, bar, &mut alive)
        },
    )
}

/// Runs the children of a run of `kind` under a [`Supervisor`] while `drive` talks to them (see
/// the module docs). `run_dir` is canonical and holds `config.toml` and `run.json`
/// (`manifest`); the heartbeat deadline is `cfg.runtime.deadline_ms`. `drive` gets the
/// supervisor and the coordinator's endpoint; it must call [`Supervisor::observe`] with every
/// message and [`Supervisor::check`] after every receive, and send the Stop itself when it
/// succeeds (on an error the Stop is sent here). Then the children are waited for and reaped, the
/// run's shared memory removed and the final `runtime.json` written.
pub fn supervise<T>(
    cfg: &ExperimentConfig,
    run_dir: &Path,
    manifest: &RunManifest,
    settings: TransportSettings,
    kind: &RunKind,
    opts: &SuperviseOptions,
    drive: impl FnOnce(&mut Supervisor<'_>, &mut dyn Endpoint) -> anyhow::Result<T>,
) -> anyhow::Result<T> {
    pepper_shared::runtime::init_iceoryx2_logging();
    let transport = Iceoryx2Transport::new(settings)?;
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
    let roles = std::iter::once(Role::Learner).chain((0..manifest.actors).map(Role::Actor));
    let slots = roles
        .map(|role| Slot {
            role,
            child: None,
            restarts: 0,
            lives: Vec::new(),
            exits: Vec::new(),
            silent_for: Duration::ZERO,
            respawn_at: None,
        })
        .collect();
    let mut sup = Supervisor {
        run_dir: run_dir.to_path_buf(),
        manifest,
        kind,
        opts,
        transport: transport.clone(),
        slots,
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
        drive(&mut sup, &mut endpoint)
    });
    // The driver sent Stop when it finished; on an error the children still need one.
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
            planning: None,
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

    /// A run of `kind` whose roles are shell scripts (`sh SCRIPT --index i --run-dir DIR ...`),
    /// driven by a loop that only observes and checks; returns its error and runtime.json.
    fn scripted_run(name: &str, kind: impl Fn(&Path) -> RunKind) -> (String, RuntimeReport) {
        let dir = tempfile::tempdir().unwrap();
        let cfg = ExperimentConfig::from_toml_str(
            "name = \"s\"\n[env]\nkind = \"frozen_lake\"\n[env.frozen_lake]\nsize = 4\n\
             [runtime]\nheartbeat_ms = 50\ndeadline_ms = 300\n",
            "test",
            &[],
        )
        .unwrap();
        let run_dir = dir.path().canonicalize().unwrap();
        pepper_shared::rundir::create_folders(&run_dir).unwrap();
        let manifest = RunManifest {
            run_id: format!("{name}-{}", std::process::id()),
            actors: 1,
            snapshot: PathBuf::from("model.snapshot"),
            model: ModelKind::Snapshot,
            shard: None,
            planning: None,
        };
        let opts = SuperviseOptions {
            program: PathBuf::from("sh"),
            max_restarts: 1,
            restart_backoff: Duration::from_millis(10),
            stop_timeout: Duration::from_millis(200),
        };
        let settings = TransportSettings::new(manifest.run_id.clone(), 4, 1);
        let kind = kind(&run_dir);
        let err = supervise(
            &cfg,
            &run_dir,
            &manifest,
            settings,
            &kind,
            &opts,
            |sup, ep| -> anyhow::Result<()> {
                loop {
                    if let Some(msg) = ep.recv(Duration::from_millis(20))? {
                        sup.observe(&msg);
                    }
                    sup.check()?;
                }
            },
        )
        .unwrap_err();
        (format!("{err:#}"), RuntimeReport::read(&run_dir).unwrap())
    }

    /// A role whose process is `sh <dir>/<file>` running `script`.
    fn script(dir: &Path, file: &str, script: &str, restarts: Restarts) -> RoleCommand {
        let path = dir.join(file);
        std::fs::write(&path, script).unwrap();
        RoleCommand {
            subcommand: path.display().to_string(),
            args: Vec::new(),
            output: RoleOutput::TraceFile,
            restarts,
        }
    }

    #[test]
    fn a_collector_that_sends_no_heartbeat_is_killed_after_the_deadline_and_restarted() {
        let (err, report) = scripted_run("silent", |dir| RunKind {
            learner: script(dir, "learner.sh", "exec sleep 30\n", Restarts::Supervised),
            actor: script(dir, "collector.sh", "exec sleep 30\n", Restarts::Supervised),
        });
        assert!(
            err.contains("ended 2 times") && err.contains("without a heartbeat"),
            "{err}"
        );
        assert_eq!(report.state, RunState::Failed);
        let a0 = &report.roles["actor-0"];
        assert_eq!(a0.restarts, 1, "{a0:?}");
        assert_eq!(a0.pids.len(), 2, "{a0:?}");
        assert!(
            a0.exits[0].starts_with("killed after") && a0.exits[0].contains("(signal 9)"),
            "{a0:?}"
        );
        // Every process was reaped: the last one at shutdown.
        assert_eq!(a0.exits.len(), 2, "{a0:?}");
    }

    #[test]
    fn a_role_that_is_never_restarted_fails_the_run_with_its_last_stderr_line() {
        let (err, report) = scripted_run("never", |dir| RunKind {
            learner: script(
                dir,
                "learner.sh",
                "echo 'error: stuck in training' >&2\nexec sleep 30\n",
                Restarts::Never("not restarted in this test"),
            ),
            actor: script(dir, "collector.sh", "exec sleep 30\n", Restarts::Supervised),
        });
        assert!(err.starts_with("learner ended (killed after"), "{err}");
        assert!(
            err.contains("its last words: error: stuck in training; not restarted in this test"),
            "{err}"
        );
        assert_eq!(err.lines().count(), 1, "{err}");
        assert_eq!(report.roles["learner"].restarts, 0);
        assert_eq!(report.roles["learner"].pids.len(), 1);
    }

    #[test]
    fn run_kinds_name_their_role_commands() {
        let p = RunKind::planning();
        assert_eq!(p.command(Role::Learner).subcommand, "__learner");
        assert_eq!(p.command(Role::Actor(3)).subcommand, "__actor");
        let t = RunKind::training("ndarray");
        let l = t.command(Role::Learner);
        assert_eq!(
            (l.subcommand.as_str(), l.args.as_slice(), l.output),
            (
                "__train-learner",
                ["--backend".to_string(), "ndarray".to_string()].as_slice(),
                RoleOutput::Terminal
            )
        );
        assert!(matches!(l.restarts, Restarts::Never(_)));
        let c = t.command(Role::Actor(0));
        assert_eq!(
            (c.subcommand.as_str(), c.output, c.restarts),
            ("__collector", RoleOutput::TraceFile, Restarts::Supervised)
        );
    }
}
