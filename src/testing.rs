//! Helpers for the end-to-end tests: a tiny FrozenLake config and a tabular planning model that
//! reads FrozenLake observations, so the runtime can be exercised without a trained world model;
//! and, for the tests that start real processes, a handle on a run of `pepper-testkit processes`
//! ([`ProcessRun`]) with probes for what a run may leave behind ([`leftovers`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use pepper_actor::model::planning_model;
use pepper_coordinator::run::{InProcessOptions, create_run_dir, read_records, run_in_process};
use pepper_coordinator::supervise::RuntimeReport;
use pepper_learner::process::pref_dims;
use pepper_learner::store::{EpisodeRecord, EpisodeTiming};
use pepper_shared::config::ExperimentConfig;
use pepper_shared::infer::tabular::TabularModel;
use pepper_shared::protocol::ModelSnapshot;
use pepper_shared::runtime::ModelKind;

use crate::hold::HOLD_RELEASE_FILE;
use pepper_shared::transport::TransportSettings;
use pepper_shared::transport::iceoryx2::Iceoryx2Transport;

/// The 4x4 map of the tiny config.
pub const MAP: [&str; 4] = ["SFFF", "FHFH", "FFFU", "HFFG"];

/// A tiny sweep: 3 objectives x 2 volatility levels x 2 seeds on a 4x4 lake, 3 episodes x 6 steps.
pub fn tiny_config() -> ExperimentConfig {
    tiny_config_with(&[])
}

/// [`tiny_config`] with `--set`-style overlays (`runtime.heartbeat_ms=100`).
pub fn tiny_config_with(overlays: &[&str]) -> ExperimentConfig {
    let overlays: Vec<String> = overlays.iter().map(|s| s.to_string()).collect();
    let text = format!(
        r#"
name = "tiny"
seed = 11
[env]
kind = "frozen_lake"
[env.frozen_lake]
size = 4
map = [{}]
subgoals = 1
[agent]
episodes = 3
steps = 6
[planner]
candidates = 8
horizon = 3
[sweep]
objectives = ["efe", "reward", "state"]
volatility = [0, 1]
seeds = 2
"#,
        MAP.iter()
            .map(|r| format!("\"{r}\""))
            .collect::<Vec<_>>()
            .join(", ")
    );
    match ExperimentConfig::from_toml_str(&text, "tiny", &overlays) {
        Ok(cfg) => cfg,
        Err(e) => panic!("the tiny config is valid: {e}"),
    }
}

/// The tabular planning model of the tiny config (the runtime's [`ModelKind::Tabular`] model:
/// it reads the agent's cell and the tiles of [`MAP`] from FrozenLake observations).
pub fn lake_tabular() -> TabularModel {
    match TabularModel::from_env(&tiny_config().env) {
        Ok(m) => m,
        Err(e) => panic!("the tiny lake is valid: {e}"),
    }
}

/// Runs `cfg` in-process (threads, crossbeam transport) with the tabular model in `dir` and
/// returns its run directory (`dir/ref-<actors>`): the reference whose `agents/` the process
/// runtime must reproduce byte for byte.
pub fn in_process_run(cfg: &ExperimentConfig, dir: &Path, actors: u32) -> PathBuf {
    let run_id = format!("ref-{actors}");
    let run_dir = match create_run_dir(cfg, dir, &run_id) {
        Ok(d) => d,
        Err(e) => panic!("creating the reference run directory: {e:#}"),
    };
    let dims = match pref_dims(ModelKind::Tabular, cfg) {
        Ok(d) => d,
        Err(e) => panic!("tabular dims: {e}"),
    };
    let factory = |snap: &ModelSnapshot| planning_model(ModelKind::Tabular, snap, cfg);
    let snapshot = ModelSnapshot::new(1, Arc::<[u8]>::from(&b"tabular\n"[..]));
    if let Err(e) = run_in_process(
        cfg,
        &run_dir,
        &run_id,
        snapshot,
        dims,
        &factory,
        InProcessOptions {
            actors,
            quiet: true,
            done: 0,
        },
    ) {
        panic!("the in-process reference run failed: {e:#}");
    }
    run_dir
}

/// [`in_process_run`]'s records, by agent.
pub fn in_process_records(
    cfg: &ExperimentConfig,
    dir: &Path,
    actors: u32,
) -> BTreeMap<u32, Vec<EpisodeRecord>> {
    let run_dir = in_process_run(cfg, dir, actors);
    match read_records(&run_dir, cfg) {
        Ok(r) => r,
        Err(e) => panic!("reading the reference records: {e:#}"),
    }
}

/// How long a test waits for a run to reach a state before it fails.
pub const PROCESS_WAIT: Duration = Duration::from_secs(120);

/// A finished command's stdout followed by its stderr, as text.
pub fn output_text(o: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The run directory a `pepper run` / `sweep` printed (`run directory: DIR`); panics without one.
pub fn printed_run_dir(output: &str) -> PathBuf {
    match output
        .lines()
        .find_map(|l| l.strip_prefix("run directory: "))
    {
        Some(d) => PathBuf::from(d.trim()),
        None => panic!("no run directory in:\n{output}"),
    }
}

/// The `pepper` binary next to the running test executable: tests run from
/// `target/<profile>/deps/`, the binary is `target/<profile>/pepper`; the environment variable
/// `PEPPER_BIN` overrides it. Panics with a clear message when it is missing (build it first:
/// `cargo build --bins`).
pub fn pepper_bin() -> PathBuf {
    built_bin("pepper", "PEPPER_BIN")
}

/// The `pepper-testkit` binary (the `pepper` command line plus `processes`, `rogue` and
/// `--hold-after`), found like [`pepper_bin`]; `PEPPER_TESTKIT_BIN` overrides it.
pub fn testkit_bin() -> PathBuf {
    built_bin("pepper-testkit", "PEPPER_TESTKIT_BIN")
}

fn built_bin(name: &str, var: &str) -> PathBuf {
    if let Some(bin) = std::env::var_os(var) {
        let bin = PathBuf::from(bin);
        if !bin.is_file() {
            panic!("{var}={} is not a file", bin.display());
        }
        return bin;
    }
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => panic!("cannot locate the test executable: {e}"),
    };
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .unwrap_or(Path::new("."));
    let bin = profile_dir.join(name);
    if !bin.is_file() {
        panic!(
            "the {name} binary is missing at {}: build it before running these tests \
             (cargo build --bins)",
            bin.display()
        );
    }
    bin
}

/// Sends `signal` (`KILL`, `STOP`, `CONT`, `TERM`, `INT`) to process `pid` with `kill(1)`.
pub fn send_signal(pid: u32, signal: &str) {
    match Command::new("kill")
        .args(["-s", signal, &pid.to_string()])
        .status()
    {
        Ok(s) if s.success() => {}
        other => panic!("kill -s {signal} {pid} failed: {other:?}"),
    }
}

/// Polls `cond` every 10 ms until it holds (`true`) or [`PROCESS_WAIT`] has passed (`false`).
pub fn wait_for(mut cond: impl FnMut() -> bool) -> bool {
    let until = Instant::now() + PROCESS_WAIT;
    while !cond() {
        if Instant::now() >= until {
            return false;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    true
}

/// A run of `pepper-testkit processes` (the coordinator supervising a learner and actor processes over
/// iceoryx2) with the tabular model, in its own directory and under its own run id.
#[derive(Debug)]
pub struct ProcessRun {
    /// Run id (`pt<test pid>-<name>`; iceoryx2 prefix `iox_prefix(run id)`).
    pub run_id: String,
    /// Run directory.
    pub dir: PathBuf,
    /// The coordinator's stdout and stderr.
    pub output: PathBuf,
    /// The run's config.
    pub cfg: ExperimentConfig,
    /// Actor processes.
    pub actors: u32,
    child: Option<Child>,
}

impl ProcessRun {
    /// Starts `cfg` on `actors` actor processes in `root/<name>` with the tabular model; with
    /// `hold_after`, the learner holds once that many episodes are applied until
    /// [`ProcessRun::release`].
    pub fn start(
        root: &Path,
        name: &str,
        cfg: &ExperimentConfig,
        actors: u32,
        hold_after: Option<u64>,
    ) -> Self {
        let mut args = vec!["--model".to_string(), "tabular".to_string()];
        if let Some(k) = hold_after {
            args.extend(["--hold-after".to_string(), k.to_string()]);
        }
        Self::start_with(root, name, cfg, actors, &args)
    }

    /// Starts `pepper-testkit processes` for `cfg` on `actors` actor processes in `root/<name>` with
    /// extra arguments (`--model`, `--snapshot`, `--hold-after`).
    pub fn start_with(
        root: &Path,
        name: &str,
        cfg: &ExperimentConfig,
        actors: u32,
        args: &[String],
    ) -> Self {
        let run_id = format!("pt{}-{name}", std::process::id());
        let dir = root.join(name);
        let config = root.join(format!("{name}.toml"));
        let output = root.join(format!("{name}.out"));
        if let Err(e) = std::fs::write(&config, cfg.to_toml_string()) {
            panic!("writing {}: {e}", config.display());
        }
        let out = match std::fs::File::create(&output) {
            Ok(f) => f,
            Err(e) => panic!("creating {}: {e}", output.display()),
        };
        let err = match out.try_clone() {
            Ok(f) => f,
            Err(e) => panic!("cloning {}: {e}", output.display()),
        };
        let child = Command::new(testkit_bin())
            .arg("processes")
            .arg(&config)
            .arg("--run-dir")
            .arg(&dir)
            .args([
                "--run-id",
                &run_id,
                "--actors",
                &actors.to_string(),
                "--quiet",
            ])
            .args(args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn();
        let child = match child {
            Ok(c) => c,
            Err(e) => panic!("starting pepper-testkit processes: {e}"),
        };
        Self {
            run_id,
            dir,
            output,
            cfg: cfg.clone(),
            actors,
            child: Some(child),
        }
    }

    /// Starts `pepper sweep` for `cfg` with the tabular model on `actors` actor processes; the run
    /// directory is `root/<run id>` (the sweep's own layout under `runtime.runs_dir`). Extra
    /// arguments follow (`--hold-after`).
    pub fn start_sweep(
        root: &Path,
        name: &str,
        cfg: &ExperimentConfig,
        actors: u32,
        args: &[String],
    ) -> Self {
        let run_id = format!("pt{}-{name}", std::process::id());
        let config = root.join(format!("{name}.toml"));
        if let Err(e) = std::fs::write(&config, cfg.to_toml_string()) {
            panic!("writing {}: {e}", config.display());
        }
        let mut argv = vec![
            "sweep".to_string(),
            config.to_string_lossy().to_string(),
            "--set".to_string(),
            format!("runtime.runs_dir=\"{}\"", root.display()),
            "--run-id".to_string(),
            run_id.clone(),
        ];
        argv.extend(args.iter().cloned());
        let mut run = Self {
            dir: root.join(&run_id),
            run_id,
            output: root.join(format!("{name}.out")),
            cfg: cfg.clone(),
            actors,
            child: None,
        };
        run.spawn(&argv, false);
        run
    }

    /// Starts `pepper sweep --resume DIR` on this run's directory (after the previous
    /// coordinator has exited); its output is appended to the same file.
    pub fn resume(&mut self, args: &[String]) {
        if self.child.is_some() {
            panic!("resume: the previous coordinator was not waited for");
        }
        let mut argv = vec![
            "sweep".to_string(),
            "--resume".to_string(),
            self.dir.to_string_lossy().to_string(),
        ];
        argv.extend(args.iter().cloned());
        self.spawn(&argv, true);
    }

    /// Spawns `pepper <argv> --actors N --quiet` with its output in `self.output`.
    fn spawn(&mut self, argv: &[String], append: bool) {
        let out = std::fs::OpenOptions::new()
            .create(true)
            .append(append)
            .write(true)
            .truncate(!append)
            .open(&self.output);
        let out = match out {
            Ok(f) => f,
            Err(e) => panic!("opening {}: {e}", self.output.display()),
        };
        let err = match out.try_clone() {
            Ok(f) => f,
            Err(e) => panic!("cloning {}: {e}", self.output.display()),
        };
        let child = Command::new(testkit_bin())
            .args(argv)
            .args(["--actors", &self.actors.to_string(), "--quiet"])
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn();
        match child {
            Ok(c) => self.child = Some(c),
            Err(e) => panic!("starting pepper {argv:?}: {e}"),
        }
    }

    /// The coordinator's output so far.
    pub fn output_text(&self) -> String {
        std::fs::read_to_string(&self.output).unwrap_or_default()
    }

    /// The coordinator's process id.
    pub fn coordinator_pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// Episodes applied so far (lines in the records files).
    pub fn applied(&self) -> usize {
        let Ok(entries) = std::fs::read_dir(self.dir.join("agents")) else {
            return 0;
        };
        entries
            .filter_map(Result::ok)
            .filter_map(|e| std::fs::read_to_string(e.path()).ok())
            .map(|t| t.matches('\n').count())
            .sum()
    }

    /// Whether the coordinator has exited (it is reaped then).
    fn exited(&mut self) -> Option<ExitStatus> {
        self.child
            .as_mut()
            .and_then(|c| c.try_wait().ok().flatten())
    }

    /// Waits until `cond` holds; panics with the run's context on a timeout or if the
    /// coordinator exits first.
    pub fn wait_until(&mut self, what: &str, mut cond: impl FnMut(&Self) -> bool) {
        let mut exited = None;
        let ok = wait_for(|| {
            if cond(self) {
                return true;
            }
            exited = self.exited();
            exited.is_some()
        });
        if !ok {
            panic!("timed out waiting for {what}\n{}", self.context());
        }
        if let Some(status) = exited {
            panic!(
                "the coordinator exited ({status}) before {what}\n{}",
                self.context()
            );
        }
    }

    /// Waits until `runtime.json` satisfies `cond` and returns it.
    pub fn wait_report(
        &mut self,
        what: &str,
        cond: impl Fn(&RuntimeReport) -> bool,
    ) -> RuntimeReport {
        self.wait_until(what, |run| run.report().is_some_and(|r| cond(&r)));
        match self.report() {
            Some(r) => r,
            None => panic!("runtime.json vanished\n{}", self.context()),
        }
    }

    /// Waits until at least `n` episodes are applied.
    pub fn wait_applied(&mut self, n: usize) {
        self.wait_until(&format!("{n} applied episodes"), |run| run.applied() >= n);
    }

    /// `runtime.json` as it is now, if readable.
    pub fn report(&self) -> Option<RuntimeReport> {
        RuntimeReport::read(&self.dir).ok()
    }

    /// What a failure message shows: the coordinator's output and the roles' stderr files.
    pub fn context(&self) -> String {
        let mut out = format!(
            "run {} in {}\n--- coordinator output:\n{}",
            self.run_id,
            self.dir.display(),
            std::fs::read_to_string(&self.output).unwrap_or_default()
        );
        if let Ok(entries) = std::fs::read_dir(self.dir.join("traces")) {
            for e in entries.filter_map(Result::ok) {
                let p = e.path();
                if p.extension().is_some_and(|x| x == "stderr") {
                    let text = std::fs::read_to_string(&p).unwrap_or_default();
                    if !text.is_empty() {
                        out.push_str(&format!("--- {}:\n{text}", p.display()));
                    }
                }
            }
        }
        if let Some(r) = self.report() {
            out.push_str(&format!("--- runtime.json: {r:?}\n"));
        }
        out
    }

    /// The process id of `role` (`learner`, `actor-1`) once its current process has reported
    /// (its endpoint is open: killing a process while it creates its iceoryx2 ports leaves
    /// resources iceoryx2 0.10 cannot clean).
    pub fn pid(&mut self, role: &str) -> u32 {
        let r = self.wait_report(&format!("{role} to be up"), |r| {
            r.roles.get(role).is_some_and(|x| x.reported)
        });
        r.roles
            .get(role)
            .and_then(|x| x.pids.last().copied())
            .unwrap_or(0)
    }

    /// Ends a hold: creates `DIR/hold.release`.
    pub fn release(&self) {
        let path = self.dir.join(HOLD_RELEASE_FILE);
        if let Err(e) = std::fs::write(&path, b"") {
            panic!("writing {}: {e}", path.display());
        }
    }

    /// Waits for the coordinator to exit (killing it after [`PROCESS_WAIT`]); returns its exit
    /// status.
    pub fn wait(&mut self) -> ExitStatus {
        let Some(mut child) = self.child.take() else {
            panic!("the coordinator was already waited for");
        };
        let until = Instant::now() + PROCESS_WAIT;
        loop {
            match child.try_wait() {
                Ok(Some(status)) => return status,
                Ok(None) if Instant::now() < until => std::thread::sleep(Duration::from_millis(10)),
                Ok(None) => {
                    let _ = child.kill();
                    let _ = child.wait();
                    panic!("the coordinator did not finish\n{}", self.context());
                }
                Err(e) => panic!("waiting for the coordinator: {e}"),
            }
        }
    }

    /// Waits for a successful end and returns the final `runtime.json`.
    pub fn finish(&mut self) -> RuntimeReport {
        let status = self.wait();
        if !status.success() {
            panic!("the run failed with {status}\n{}", self.context());
        }
        match self.report() {
            Some(r) => r,
            None => panic!("no runtime.json\n{}", self.context()),
        }
    }

    /// The records of every agent.
    pub fn records(&self) -> BTreeMap<u32, Vec<EpisodeRecord>> {
        match read_records(&self.dir, &self.cfg) {
            Ok(r) => r,
            Err(e) => panic!("reading records: {e:#}\n{}", self.context()),
        }
    }

    /// The timings of every agent, each episode exactly once: see [`timings`].
    pub fn timings(&self) -> BTreeMap<u32, Vec<EpisodeTiming>> {
        match timings(&self.dir, &self.cfg) {
            Ok(t) => t,
            Err(e) => panic!("reading timings: {e}\n{}", self.context()),
        }
    }

    /// Whatever the run left behind: see [`leftovers`].
    pub fn leftovers(&self) -> Vec<String> {
        let pids: Vec<u32> = self
            .report()
            .map(|r| r.roles.values().flat_map(|x| x.pids.clone()).collect())
            .unwrap_or_default();
        leftovers(&self.run_id, &self.dir, &pids)
    }
}

impl Drop for ProcessRun {
    fn drop(&mut self) {
        let Some(mut child) = self.child.take() else {
            return;
        };
        // A failed test: the coordinator's children stop by themselves once it is gone; then
        // the run's shared memory is cleaned through iceoryx2 (never by hand).
        let _ = child.kill();
        let _ = child.wait();
        let dir = self.dir.to_string_lossy().to_string();
        let gone = wait_for(|| {
            leftovers(&self.run_id, Path::new(&dir), &[])
                .iter()
                .all(|l| !l.starts_with("process"))
        });
        let agents = self.cfg.agent_id_bound() as u32;
        if gone
            && let Ok(t) = Iceoryx2Transport::new(TransportSettings::new(
                self.run_id.clone(),
                agents,
                self.actors,
            ))
        {
            let _ = t.cleanup_stale();
            let _ = t.remove_run_residue();
        }
    }
}

/// What a finished run must not leave behind: shared-memory files of its iceoryx2 prefix
/// ([`iox_prefix`](pepper_shared::transport::iceoryx2::iox_prefix)) in `/dev/shm` or under
/// `/tmp/iceoryx2`, processes whose command line names its directory, zombies among its
/// `pids`. Each finding is one line.
pub fn leftovers(run_id: &str, dir: &Path, pids: &[u32]) -> Vec<String> {
    let prefix = pepper_shared::transport::iceoryx2::iox_prefix(run_id);
    let mut found = Vec::new();
    let mut stack = vec![PathBuf::from("/dev/shm"), PathBuf::from("/tmp/iceoryx2")];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.filter_map(Result::ok) {
            let p = e.path();
            if p.file_name()
                .is_some_and(|n| n.to_string_lossy().contains(&prefix))
            {
                found.push(format!("shared-memory file {}", p.display()));
            } else if e.file_type().is_ok_and(|t| t.is_dir()) {
                stack.push(p);
            }
        }
    }
    let dir = dir.to_string_lossy().to_string();
    if let Ok(entries) = std::fs::read_dir("/proc") {
        for e in entries.filter_map(Result::ok) {
            let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
                continue;
            };
            let cmdline = std::fs::read(e.path().join("cmdline"))
                .map(|b| String::from_utf8_lossy(&b).replace('\0', " "))
                .unwrap_or_default();
            if cmdline.contains(&dir) {
                found.push(format!("process {pid} still runs: {cmdline}"));
            }
        }
    }
    for pid in pids {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
        // `pid (comm) state ...`: the state follows the last ')'.
        if let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r.trim_start())
            && rest.starts_with('Z')
        {
            found.push(format!("zombie process {pid}"));
        }
    }
    found
}

/// The files named `*.<ext>` directly in `dir/<sub>` (e.g. `agents`, `jsonl`), by file name, as
/// bytes.
pub fn run_files(dir: &Path, sub: &str, ext: &str) -> Result<BTreeMap<String, Vec<u8>>, String> {
    let folder = dir.join(sub);
    let entries = std::fs::read_dir(&folder).map_err(|e| format!("{}: {e}", folder.display()))?;
    let mut files = BTreeMap::new();
    for e in entries {
        let path = e.map_err(|e| format!("{}: {e}", folder.display()))?.path();
        if !path.is_file() || path.extension().and_then(|x| x.to_str()) != Some(ext) {
            continue;
        }
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        files.insert(name, bytes);
    }
    Ok(files)
}

/// Checks that two sets of files ([`run_files`]) have the same names and the same bytes; the
/// error names the first file that differs and its first differing line (`what` prefixes the
/// file names, e.g. `agents`).
pub fn same_files(
    what: &str,
    a: &BTreeMap<String, Vec<u8>>,
    b: &BTreeMap<String, Vec<u8>>,
) -> Result<(), String> {
    let (na, nb): (Vec<&String>, Vec<&String>) = (a.keys().collect(), b.keys().collect());
    if na != nb {
        return Err(format!("{what}/ files differ: {na:?} vs {nb:?}"));
    }
    for (name, x) in a {
        let y = &b[name];
        if x == y {
            continue;
        }
        let (tx, ty) = (String::from_utf8_lossy(x), String::from_utf8_lossy(y));
        let (lx, ly): (Vec<&str>, Vec<&str>) = (tx.lines().collect(), ty.lines().collect());
        let line = lx
            .iter()
            .zip(&ly)
            .position(|(p, q)| p != q)
            .unwrap_or(lx.len().min(ly.len()));
        let show = |l: &[&str]| l.get(line).copied().unwrap_or("(no line)").to_string();
        return Err(format!(
            "{what}/{name}:{}: the bytes differ ({} vs {} lines):\n{}\n{}",
            line + 1,
            lx.len(),
            ly.len(),
            show(&lx),
            show(&ly)
        ));
    }
    Ok(())
}

/// Compares two run directories of one sweep byte for byte: the same `agents/*.jsonl` files
/// with the same bytes, and the same `report/*.csv` files (`episodes.csv`, `conditions.csv`)
/// with the same bytes. The records and tables hold only what happened in each episode, which
/// does not depend on how the run was executed (actor count, shards, restarts, resumes); the
/// execution facts are in `timings/`, which is not compared. Returns the first difference.
pub fn compare_runs(a: &Path, b: &Path) -> Result<(), String> {
    let agents = run_files(a, "agents", "jsonl")?;
    if agents.is_empty() {
        return Err(format!("{}: no agent records", a.display()));
    }
    same_files("agents", &agents, &run_files(b, "agents", "jsonl")?)?;
    let report = run_files(a, "report", "csv")?;
    if report.is_empty() {
        return Err(format!("{}: no report tables", a.display()));
    }
    same_files("report", &report, &run_files(b, "report", "csv")?)
}

/// Reads the timing side files (`timings/agent-<id>.jsonl`) of every agent of `cfg` in `dir`
/// and checks that each holds every episode of its agent exactly once, in order; returns them by
/// agent, or the first problem.
pub fn timings(
    dir: &Path,
    cfg: &ExperimentConfig,
) -> Result<BTreeMap<u32, Vec<EpisodeTiming>>, String> {
    let mut out = BTreeMap::new();
    for spec in cfg.agents() {
        let path = pepper_shared::rundir::timings_file(dir, spec.id);
        let text =
            std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut lines = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let t: EpisodeTiming = serde_json::from_str(line)
                .map_err(|e| format!("{}:{}: {e}", path.display(), i + 1))?;
            if (t.agent, t.episode, &t.condition) != (spec.id, i as u32, &spec.condition) {
                return Err(format!(
                    "{}:{}: agent {} episode {} ({}), expected agent {} episode {i} ({})",
                    path.display(),
                    i + 1,
                    t.agent,
                    t.episode,
                    t.condition,
                    spec.id,
                    spec.condition
                ));
            }
            lines.push(t);
        }
        if lines.len() as u32 != cfg.agent.episodes {
            return Err(format!(
                "{}: {} timing lines for {} episodes",
                path.display(),
                lines.len(),
                cfg.agent.episodes
            ));
        }
        out.insert(spec.id, lines);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn files(pairs: &[(&str, &str)]) -> BTreeMap<String, Vec<u8>> {
        pairs
            .iter()
            .map(|(n, t)| (n.to_string(), t.as_bytes().to_vec()))
            .collect()
    }

    #[test]
    fn files_compare_by_name_and_bytes_and_name_the_first_differing_line() {
        let a = files(&[
            ("agent-00000.jsonl", "{\"a\":1}\n{\"a\":2}\n"),
            ("x.jsonl", ""),
        ]);
        assert_eq!(same_files("agents", &a, &a.clone()), Ok(()));
        let b = files(&[
            ("agent-00000.jsonl", "{\"a\":1}\n{\"a\":3}\n"),
            ("x.jsonl", ""),
        ]);
        let e = same_files("agents", &a, &b).unwrap_err();
        assert!(
            e.starts_with("agents/agent-00000.jsonl:2: the bytes differ"),
            "{e}"
        );
        assert!(e.ends_with("{\"a\":2}\n{\"a\":3}"), "{e}");
        // A missing final newline is a difference too.
        let c = files(&[
            ("agent-00000.jsonl", "{\"a\":1}\n{\"a\":2}"),
            ("x.jsonl", ""),
        ]);
        assert!(same_files("agents", &a, &c).is_err());
        let d = files(&[("agent-00000.jsonl", "{\"a\":1}\n{\"a\":2}\n")]);
        let e = same_files("agents", &a, &d).unwrap_err();
        assert!(e.starts_with("agents/ files differ"), "{e}");
    }

    #[test]
    fn run_files_lists_one_folder_by_extension() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("report");
        std::fs::create_dir_all(dir.join("nested.csv")).unwrap();
        std::fs::write(dir.join("episodes.csv"), "a\n1\n").unwrap();
        std::fs::write(dir.join("index.html"), "<html>").unwrap();
        let got = run_files(tmp.path(), "report", "csv").unwrap();
        assert_eq!(got, files(&[("episodes.csv", "a\n1\n")]));
        assert!(run_files(tmp.path(), "agents", "jsonl").is_err());
    }
}
