//! Runs: the run directory, assignments, the in-process runtime and the run summary.
//!
//! A run directory `runs/<run-id>/` holds `config.toml` (the resolved config), `traces/`
//! (one JSON-lines file per process), `agents/` (per-agent episode records), `checkpoints/`
//! (per-agent learner state) and, after `pepper report`, `report/`.
//!
//! [`run_in_process`] runs the learner and `N` actors as threads of this process over the
//! in-process transport; the process runtime ([`crate::supervise`]) runs the same role loops as
//! child processes over iceoryx2. Both produce identical records for the same config.

use std::collections::BTreeMap;
use std::io::Write;

use pepper_shared::rundir::LOCK_FILE;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use pepper_actor::role::{ActorOptions, ModelFactory, run_actor};
use pepper_learner::role::{LearnerOptions, run_learner};
use pepper_learner::store::{EpisodeRecord, PrefDims};
use pepper_shared::config::ExperimentConfig;
use pepper_shared::protocol::{
    Assignment, Message, ModelSnapshot, Role, RoleState, StatusEvent, Stop, StopReason,
};
use pepper_shared::transport::in_process::InProcessTransport;
use pepper_shared::transport::{Endpoint, Incoming, TransportSettings};

/// A fresh run id: `<name>-<UTC yyyymmdd-hhmmss>-<pid>`.
pub fn new_run_id(cfg: &ExperimentConfig) -> String {
    let secs = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    run_id_at(cfg, secs, std::process::id())
}

/// The run id of config `cfg` started `secs` seconds after the Unix epoch by process `pid`.
fn run_id_at(cfg: &ExperimentConfig, secs: u64, pid: u32) -> String {
    let when = i64::try_from(secs)
        .ok()
        .and_then(|s| chrono::DateTime::from_timestamp(s, 0))
        .unwrap_or_default();
    let mut name: String = cfg.name.chars().take(32).collect();
    if name.is_empty() {
        name.push_str("run");
    }
    format!("{name}-{}-{}", when.format("%Y%m%d-%H%M%S"), pid % 100_000)
}

/// Creates `runs_dir/<run_id>/` with its subfolders and writes the resolved config into it.
pub fn create_run_dir(
    cfg: &ExperimentConfig,
    runs_dir: &Path,
    run_id: &str,
) -> anyhow::Result<PathBuf> {
    let dir = runs_dir.join(run_id);
    pepper_shared::rundir::create(&dir, cfg)?;
    Ok(dir)
}

/// The agents of actor `actor` out of `actors`: the run's agents (a shard's, for a sharded
/// sweep) dealt round-robin in id order.
pub fn agents_of(cfg: &ExperimentConfig, actor: u32, actors: u32) -> Vec<u32> {
    cfg.agents()
        .into_iter()
        .enumerate()
        .filter(|(i, _)| actors > 0 && *i as u32 % actors == actor)
        .map(|(_, s)| s.id)
        .collect()
}

/// Checks `--actors`.
pub fn check_actors(actors: u32) -> anyhow::Result<u32> {
    if !(1..=64).contains(&actors) {
        bail!("--actors {actors}: allowed 1 to 64");
    }
    Ok(actors)
}

/// Number of actors to use: the config's, else one per core.
pub fn default_actors(cfg: &ExperimentConfig) -> u32 {
    cfg.runtime.actors.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get() as u32)
            .unwrap_or(1)
    })
}

/// A progress bar over the run's episodes.
pub fn episode_bar(total: u64, done: u64, quiet: bool) -> ProgressBar {
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:32} {pos}/{len} episodes  {msg}  eta {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position(done);
    bar
}

/// The coordinator's liveness hook: called on every wake-up with what arrived (if anything); an
/// error ends the run.
pub type AliveCheck<'a> =
    dyn FnMut(&mut dyn Endpoint, Option<&Incoming>) -> anyhow::Result<()> + 'a;

/// How an in-process run is laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct InProcessOptions {
    /// Actor threads.
    pub actors: u32,
    /// No progress bar.
    pub quiet: bool,
    /// Episodes already done (a resumed run): where the progress bar starts.
    pub done: u64,
}

/// Counts from a run: what the coordinator saw.
#[derive(Debug, Clone, Default)]
pub struct RunStats {
    /// Episodes applied by the learner.
    pub episodes: u64,
    /// Agent-steps run.
    pub agent_steps: u64,
    /// Wall time.
    pub wall: Duration,
}

/// The coordinator side of a run over any transport: send assignments, follow the learner's
/// progress until every agent has finished, then send Stop.
///
/// `alive` is called after every receive (at least every 200 ms) with what arrived (`None` on a
/// timeout): it sees every heartbeat and status, and returns an error when a role died in a way
/// the caller cannot repair (the process runtime restarts children there instead).
///
/// The run is finished when the learner reports `Finished`, or sends a heartbeat in state
/// `Waiting` with every episode applied (in case the status report was dropped).
pub fn coordinate(
    cfg: &ExperimentConfig,
    endpoint: &mut dyn Endpoint,
    actors: u32,
    bar: &ProgressBar,
    alive: &mut AliveCheck<'_>,
) -> anyhow::Result<RunStats> {
    let started = Instant::now();
    for actor in 0..actors {
        endpoint.send(&Message::Assignment(Assignment {
            actor,
            agents: agents_of(cfg, actor, actors),
            epoch: 1,
        }))?;
    }
    let steps = u64::from(cfg.agent.steps);
    let total = cfg.agents().len() as u64 * u64::from(cfg.agent.episodes);
    let mut stats = RunStats::default();
    let done_at_start = bar.position();
    loop {
        let msg = endpoint.recv(Duration::from_millis(200))?;
        alive(endpoint, msg.as_ref())?;
        let Some(msg) = msg else {
            continue;
        };
        match msg {
            Incoming::Heartbeat(h)
                if h.role == Role::Learner
                    && h.state == RoleState::Waiting
                    && h.counters.episodes_done >= total =>
            {
                stats.episodes = h.counters.episodes_done;
                bar.set_position(stats.episodes);
                break;
            }
            Incoming::Status(s) if s.role == Role::Learner => match s.event {
                StatusEvent::EpisodeDone { .. } | StatusEvent::Ready => {
                    stats.episodes = s.counters.episodes_done;
                    bar.set_position(stats.episodes);
                    let secs = started.elapsed().as_secs_f64().max(1e-9);
                    bar.set_message(format!(
                        "{:.1} agent-steps/s",
                        stats.episodes.saturating_sub(done_at_start) as f64 * steps as f64 / secs
                    ));
                }
                StatusEvent::Finished => {
                    stats.episodes = s.counters.episodes_done;
                    bar.set_position(stats.episodes);
                    break;
                }
                StatusEvent::Failed(reason) => bail!("learner failed: {reason}"),
                StatusEvent::AgentFinished { .. } => {}
            },
            Incoming::Status(s) => {
                if let StatusEvent::Failed(reason) = s.event {
                    bail!("{} failed: {reason}", s.role);
                }
            }
            Incoming::Rejected(r) => {
                tracing::error!(channel = ?r.channel, reason = %r.reason, "message rejected");
            }
            _ => {}
        }
    }
    endpoint.send(&Message::Stop(Stop {
        reason: StopReason::Finished,
    }))?;
    stats.wall = started.elapsed();
    stats.agent_steps = stats.episodes * steps;
    Ok(stats)
}

/// Runs every agent of `cfg` with the learner and `actors` actors as threads of this process.
///
/// `run_dir` receives the records and checkpoints; `snapshot` is published by the learner;
/// `make_model` turns it into the planning model in every actor thread.
pub fn run_in_process(
    cfg: &ExperimentConfig,
    run_dir: &Path,
    run_id: &str,
    snapshot: ModelSnapshot,
    dims: PrefDims,
    make_model: &ModelFactory<'_>,
    opts: InProcessOptions,
) -> anyhow::Result<RunStats> {
    let InProcessOptions {
        actors,
        quiet,
        done,
    } = opts;
    let agents = cfg.agent_id_bound() as u32;
    let transport = InProcessTransport::new(TransportSettings::new(run_id, agents, actors))?;
    let heartbeat = Duration::from_millis(cfg.runtime.heartbeat_ms);
    let total = cfg.agents().len() as u64 * u64::from(cfg.agent.episodes);
    // The cores the actors leave free split each decision's candidates (same decisions).
    let planner_threads = pepper_shared::efe::planner::threads_per_actor(
        pepper_shared::efe::planner::available_cores(),
        actors as usize,
        cfg.agents().len(),
    );
    let bar = episode_bar(total, done, quiet);
    let mut coordinator = transport.open(Role::Coordinator)?;
    let snapshot = &snapshot;
    let result = std::thread::scope(|scope| -> anyhow::Result<RunStats> {
        let mut learner_ep = transport.open(Role::Learner)?;
        let learner = std::thread::Builder::new()
            .name("learner".into())
            .spawn_scoped(scope, move || {
                run_learner(
                    cfg,
                    dims,
                    Some(run_dir),
                    snapshot,
                    &mut learner_ep,
                    &LearnerOptions {
                        heartbeat,
                        restarts: 0,
                        republish_idle: pepper_learner::role::REPUBLISH_IDLE,
                    },
                )
            })?;
        let mut handles = Vec::new();
        for actor in 0..actors {
            let mut ep = transport.open(Role::Actor(actor))?;
            let factory: &ModelFactory<'_> = make_model;
            handles.push(
                std::thread::Builder::new()
                    .name(format!("actor-{actor}"))
                    .spawn_scoped(scope, move || {
                        run_actor(
                            cfg,
                            &mut ep,
                            factory,
                            &ActorOptions {
                                actor,
                                heartbeat,
                                resend_after: Duration::from_secs(5),
                                restarts: 0,
                                planner_threads,
                            },
                        )
                    })?,
            );
        }
        let mut alive = |_: &mut dyn Endpoint, _: Option<&Incoming>| -> anyhow::Result<()> {
            if learner.is_finished() {
                bail!("the learner thread ended early");
            }
            if let Some(i) = handles.iter().position(|h| h.is_finished()) {
                bail!("actor thread {i} ended early");
            }
            Ok(())
        };
        let stats = coordinate(cfg, &mut coordinator, actors, &bar, &mut alive);
        if stats.is_err() {
            // Make every thread return so the scope can end.
            let _ = coordinator.send(&Message::Stop(Stop {
                reason: StopReason::Failed("coordinator error".into()),
            }));
        }
        let learner_result = learner
            .join()
            .map_err(|_| anyhow::anyhow!("learner thread panicked"))?;
        let mut actor_results = Vec::new();
        for (i, h) in handles.into_iter().enumerate() {
            actor_results.push(
                h.join()
                    .map_err(|_| anyhow::anyhow!("actor thread {i} panicked"))?,
            );
        }
        // Report the root cause first: a role's own error explains a coordinator error.
        learner_result.context("learner")?;
        for (i, r) in actor_results.into_iter().enumerate() {
            r.with_context(|| format!("actor {i}"))?;
        }
        stats
    });
    bar.finish_and_clear();
    result
}

/// Reads every agent's records from a run directory, ordered by agent then episode.
pub fn read_records(
    run_dir: &Path,
    cfg: &ExperimentConfig,
) -> anyhow::Result<BTreeMap<u32, Vec<EpisodeRecord>>> {
    let mut out = BTreeMap::new();
    for spec in cfg.agents() {
        let path = pepper_shared::rundir::records_file(run_dir, spec.id);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        let mut recs = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let r: EpisodeRecord = serde_json::from_str(line)
                .with_context(|| format!("{}:{}: not an episode record", path.display(), i + 1))?;
            recs.push(r);
        }
        out.insert(spec.id, recs);
    }
    Ok(out)
}

/// One line per condition: final preference entropy, mean Hausdorff distance between consecutive
/// episodes and mean log marginal likelihood per step, each as mean ± standard deviation over
/// seeds.
pub fn summary_table(records: &BTreeMap<u32, Vec<EpisodeRecord>>) -> String {
    let mut by_condition: BTreeMap<String, Vec<&Vec<EpisodeRecord>>> = BTreeMap::new();
    for recs in records.values() {
        if let Some(first) = recs.first() {
            by_condition
                .entry(first.condition.clone())
                .or_default()
                .push(recs);
        }
    }
    let mut out = format!(
        "{:<28} {:>5} {:>8} {:>18} {:>18} {:>18}\n",
        "condition", "seeds", "episodes", "final entropy", "mean Hausdorff", "lml per step"
    );
    let fmt = |v: &[f64]| -> String {
        if v.is_empty() {
            return "-".into();
        }
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let sd = if v.len() > 1 {
            (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
        } else {
            0.0
        };
        format!("{mean:.3} ± {sd:.3}")
    };
    for (cond, agents) in &by_condition {
        let entropy: Vec<f64> = agents
            .iter()
            .filter_map(|r| r.last().map(|l| l.entropy))
            .collect();
        let hausdorff: Vec<f64> = agents
            .iter()
            .filter_map(|r| {
                let h: Vec<f64> = r
                    .iter()
                    .filter_map(|e| e.hausdorff_prev.map(f64::from))
                    .collect();
                (!h.is_empty()).then(|| h.iter().sum::<f64>() / h.len() as f64)
            })
            .collect();
        let lml: Vec<f64> = agents
            .iter()
            .filter(|r| !r.is_empty())
            .map(|r| r.iter().map(|e| e.lml_per_step).sum::<f64>() / r.len() as f64)
            .collect();
        let episodes = agents.iter().map(|r| r.len()).max().unwrap_or(0);
        out.push_str(&format!(
            "{:<28} {:>5} {:>8} {:>18} {:>18} {:>18}\n",
            cond,
            agents.len(),
            episodes,
            fmt(&entropy),
            fmt(&hausdorff),
            fmt(&lml)
        ));
    }
    out
}

/// Episodes recorded so far in `dir` (0 for an agent without records).
pub fn episodes_done(dir: &Path, cfg: &ExperimentConfig) -> u64 {
    cfg.agents()
        .iter()
        .map(|spec| {
            let path = pepper_shared::rundir::records_file(dir, spec.id);
            std::fs::read_to_string(path)
                .map(|t| t.lines().filter(|l| !l.trim().is_empty()).count() as u64)
                .unwrap_or(0)
                .min(u64::from(cfg.agent.episodes))
        })
        .sum()
}

/// The coordinator's claim on a run directory: an exclusive lock (`flock`, std's
/// [`File::try_lock`](std::fs::File::try_lock)) on `DIR/coordinator.lock`, which also holds the
/// holder's pid and host name for the error message. The operating system releases the lock
/// when the process ends, however it ends (a killed coordinator leaves nothing to take over);
/// the file is removed when the lock is dropped.
#[derive(Debug)]
pub struct RunLock {
    path: PathBuf,
    file: std::fs::File,
}

impl RunLock {
    /// Takes the lock of `dir`, or fails naming the process that holds it.
    pub fn acquire(dir: &Path) -> anyhow::Result<Self> {
        use std::os::unix::fs::MetadataExt;
        let path = dir.join(LOCK_FILE);
        let open = || {
            std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .with_context(|| format!("opening {}", path.display()))
        };
        // A holder that is just ending removes the file after we opened it: lock the file
        // that is at the path, so try again when the locked one is no longer there.
        for _ in 0..3 {
            let mut file = open()?;
            match file.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => {
                    let text = std::fs::read_to_string(&path).unwrap_or_default();
                    let mut lines = text.lines().map(str::trim);
                    let pid = lines.next().filter(|l| !l.is_empty()).unwrap_or("unknown");
                    let host = lines.next().filter(|h| !h.is_empty()).unwrap_or("unknown");
                    bail!(
                        "run directory {} is in use by another coordinator (pid {pid} on host \
                         {host})",
                        dir.display()
                    );
                }
                Err(std::fs::TryLockError::Error(e)) => {
                    return Err(e).with_context(|| format!("locking {}", path.display()));
                }
            }
            let same = std::fs::metadata(&path)
                .ok()
                .zip(file.metadata().ok())
                .is_some_and(|(at_path, locked)| at_path.ino() == locked.ino());
            if !same {
                continue;
            }
            file.set_len(0)
                .and_then(|()| writeln!(file, "{}\n{}", std::process::id(), this_host()))
                .and_then(|()| file.flush())
                .with_context(|| format!("writing {}", path.display()))?;
            return Ok(Self { path, file });
        }
        bail!("cannot take the lock {}", path.display())
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Removed while still locked, so nobody locks a file that is about to go.
        let _ = std::fs::remove_file(&self.path);
        let _ = self.file.unlock();
    }
}

/// This machine's host name (empty if unknown).
fn this_host() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_ids_name_the_utc_time_and_the_process() {
        let cfg = ExperimentConfig::from_toml_str("name = \"q\"\n", "test", &[]).unwrap();
        assert_eq!(run_id_at(&cfg, 0, 42), "q-19700101-000000-42");
        // 2024-02-29 23:59:59 UTC, a leap day; pids keep their last five digits.
        assert_eq!(
            run_id_at(&cfg, 1_709_251_199, 1_234_567),
            "q-20240229-235959-34567"
        );
        assert_eq!(run_id_at(&cfg, 1_798_761_600, 7), "q-20270101-000000-7");
    }

    #[test]
    fn a_lock_is_exclusive_while_held_and_free_once_its_holder_is_gone() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let lock = RunLock::acquire(tmp.path()).expect("first");
        let err = RunLock::acquire(tmp.path()).expect_err("second");
        let want = format!("pid {} on host {}", std::process::id(), this_host());
        assert!(err.to_string().contains(&want), "{err}");
        drop(lock);
        assert!(!tmp.path().join(LOCK_FILE).exists());
        // A file left behind with nobody holding its lock (a killed coordinator's) is no claim.
        std::fs::write(tmp.path().join(LOCK_FILE), "4294967\nsome-host\n").expect("write");
        let again = RunLock::acquire(tmp.path()).expect("a file without a holder");
        let text = std::fs::read_to_string(tmp.path().join(LOCK_FILE)).expect("read");
        assert_eq!(text, format!("{}\n{}\n", std::process::id(), this_host()));
        drop(again);
    }

    #[test]
    fn episodes_done_counts_record_lines_per_agent() {
        let cfg = ExperimentConfig::from_toml_str(
            "name = \"t\"\n[sweep]\nseeds = 2\n[agent]\nepisodes = 3\n",
            "test",
            &[],
        )
        .expect("config");
        let tmp = tempfile::tempdir().expect("tempdir");
        assert_eq!(episodes_done(tmp.path(), &cfg), 0);
        let specs = cfg.agents();
        let p0 = pepper_shared::rundir::records_file(tmp.path(), specs[0].id);
        std::fs::create_dir_all(p0.parent().expect("parent")).expect("mkdir");
        std::fs::write(&p0, "{}\n{}\n").expect("write");
        assert_eq!(episodes_done(tmp.path(), &cfg), 2);
    }
}
