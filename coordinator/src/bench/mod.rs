//! The fixed benchmark workloads W1 to W5 (DESIGN section 11), run by `pepper bench`
//! ([`crate::cmd::bench`]).
//!
//! # Layout
//! - here: the workloads' runners, the samples, summaries, targets and the table;
//! - [`planner`]: W1, one planner decision at FrozenLake paper scale, and sgemm at its shapes;
//! - [`transport`]: W3, IPC latency and snapshot throughput on both transports.
//!
//! Every workload runs `--reps` times; each repetition yields a set of named samples, and each
//! sample is reported as the median with the spread (min..max) over repetitions. Every figure
//! that has a target is a ratio of two measurements taken in the same repetition (the planner
//! against burn's forward and against sgemm at the same shapes, iceoryx2 against memcpy and
//! against the in-process transport, 2 actors against 1), so machine load moves both sides.
//!
//! - W1 planner decision at FrozenLake paper scale ([`crate::bench::planner::bench_w1`]);
//! - W2 environments: FrozenLake 16x16 steps/s at K = 1, TileWorld frames/s at 32x32;
//! - W3 IPC ([`transport::bench_w3`]) on both transports, the snapshot at
//!   the encoded size of the paper-scale FrozenLake model;
//! - W4 end to end: one fixed small sweep ([`W4_CONFIG`], a seeded untrained model) on 1 and 2
//!   actors, in-process ([`run_in_process`]) and over iceoryx2 ([`run_processes`]), plus peak
//!   memory (`VmHWM`) per child process and the run's `/dev/shm` usage; and a memory probe of a
//!   paper-scale FrozenLake run over iceoryx2 (one short episode);
//! - W5 ELBO updates/s at batch 16 x 50 on the paper-scale FrozenLake model and at batch
//!   16 x 16 on the quickstart model (`configs/quickstart.toml`), on 1 thread and, where the
//!   process may use two cores, on 2 (`train.threads`).
//!
//! W1 and W5 also run the PyTorch eager peer ([`peer`]) when Python with torch is there, and
//! report the Rust side over it (speed-ups: torch time over Rust time); W1 on two cores also
//! times the planner with its candidates split over 2 threads and reports 1 thread over 2.

pub mod peer;
pub mod planner;
pub mod transport;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::bench::planner::{W1Config, bench_w1, bench_w1_beside, w1_model};
use anyhow::Context;
use burn::tensor::Device;
use indicatif::ProgressBar;
use pepper_shared::config::ExperimentConfig;
use pepper_shared::env::{EnvConfig, EnvKind, Environment, FrozenLake, TileWorld};
use pepper_shared::infer::kernels::Threads;
use pepper_shared::metrics::quantiles::median;
use pepper_shared::model::{Rssm, Snapshot};
use pepper_shared::protocol::ModelSnapshot;
use pepper_shared::rng::{Purpose, stream};
use pepper_shared::runtime::{ModelKind, RunManifest};
use rand::Rng;
use serde::Serialize;
use transport::{W3Options, W3Transport, bench_w3};

use crate::run::{InProcessOptions, RunStats, run_in_process};
use crate::supervise::run_processes;
use pepper_actor::model::load_planning_model;
use pepper_learner::process::pref_dims;
use pepper_shared::model::input_dims;

/// The workloads of DESIGN section 11.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, clap::ValueEnum)]
pub enum Workload {
    /// Planner decision, FrozenLake paper scale.
    #[value(name = "W1")]
    W1,
    /// Environments.
    #[value(name = "W2")]
    W2,
    /// IPC.
    #[value(name = "W3")]
    W3,
    /// End to end.
    #[value(name = "W4")]
    W4,
    /// Training.
    #[value(name = "W5")]
    W5,
}

impl Workload {
    /// Every workload in order.
    pub const ALL: [Workload; 5] = [
        Workload::W1,
        Workload::W2,
        Workload::W3,
        Workload::W4,
        Workload::W5,
    ];
}

/// One measured value of one repetition.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sample {
    /// Workload.
    pub workload: Workload,
    /// Metric name, unique within the workload.
    pub metric: String,
    /// Unit.
    pub unit: String,
    /// Repetition (0-based).
    pub rep: usize,
    /// Value.
    pub value: f64,
}

/// A metric over every repetition.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Workload.
    pub workload: Workload,
    /// Metric name.
    pub metric: String,
    /// Unit.
    pub unit: String,
    /// Median over repetitions.
    pub median: f64,
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
    /// Number of repetitions.
    pub n: usize,
}

/// A target of the benchmark issue and whether the median met it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TargetCheck {
    /// What is compared.
    pub name: String,
    /// The metric it reads (median).
    pub metric: String,
    /// The measured median.
    pub value: f64,
    /// `>=` or `<=`.
    pub op: String,
    /// The bound.
    pub bound: f64,
    /// Whether the median meets the bound.
    pub met: bool,
}

/// The machine and its load when the run started and ended.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MachineInfo {
    /// CPU model name from `/proc/cpuinfo`.
    pub cpu: String,
    /// Cores this process may run on (affinity).
    pub cores: usize,
    /// `/proc/loadavg` at the start.
    pub load_start: String,
    /// `/proc/loadavg` at the end.
    pub load_end: String,
    /// The element-wise kernels' instruction set (`avx512`, `avx2` or `scalar`).
    pub simd: String,
    /// Share of the machine's CPU time taken by the hypervisor (steal) during the run, in %,
    /// from `/proc/stat`; `None` where it cannot be read.
    pub steal_percent: Option<f64>,
}

/// The `cpu` line of `/proc/stat`: (steal, total) jiffies, `None` where it cannot be read.
pub(crate) fn cpu_jiffies() -> Option<(u64, u64)> {
    let text = std::fs::read_to_string("/proc/stat").ok()?;
    let line = text.lines().find(|l| l.starts_with("cpu "))?;
    let v: Vec<u64> = line
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    // user nice system idle iowait irq softirq steal [guest guest_nice]; guests are counted in
    // user and nice already.
    let total: u64 = v.iter().take(8).sum();
    Some((*v.get(7)?, total))
}

/// Steal share in % between two [`cpu_jiffies`] readings: `100 * d_steal / d_total`.
pub(crate) fn steal_percent(start: Option<(u64, u64)>, end: Option<(u64, u64)>) -> Option<f64> {
    let ((s0, t0), (s1, t1)) = (start?, end?);
    let dt = t1.checked_sub(t0).filter(|&d| d > 0)?;
    Some(100.0 * s1.saturating_sub(s0) as f64 / dt as f64)
}

/// Whether the PyTorch peer ran.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PeerStatus {
    /// It ran with this interpreter and torch version.
    Ran(peer::Peer),
    /// It was skipped, for this reason.
    Skipped(String),
    /// No workload of this run has a peer.
    NotNeeded,
}

impl PeerStatus {
    /// The one line the bench prints about the peer (`None` when no workload needs it).
    pub fn line(&self) -> Option<String> {
        match self {
            PeerStatus::Ran(p) => Some(format!(
                "PyTorch peer: {} (torch {}), same cores as the Rust side",
                p.python, p.torch
            )),
            PeerStatus::Skipped(why) => Some(format!("PyTorch peer skipped: {why}")),
            PeerStatus::NotNeeded => None,
        }
    }
}

/// Everything `pepper bench` measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchReport {
    /// The machine.
    pub machine: MachineInfo,
    /// The PyTorch peer of W1 and W5.
    pub peer: PeerStatus,
    /// Repetitions.
    pub reps: usize,
    /// Whether the quick sizes were used.
    pub quick: bool,
    /// Every sample.
    pub samples: Vec<Sample>,
    /// Median and spread per metric.
    pub summaries: Vec<Summary>,
    /// Targets.
    pub targets: Vec<TargetCheck>,
}

/// Collects the samples of one repetition of one workload.
pub(crate) struct Rep<'a> {
    pub(crate) workload: Workload,
    pub(crate) rep: usize,
    pub(crate) out: &'a mut Vec<Sample>,
}

impl Rep<'_> {
    pub(crate) fn push(&mut self, metric: impl Into<String>, unit: &str, value: f64) {
        let metric = metric.into();
        tracing::info!(workload = ?self.workload, rep = self.rep, metric = %metric, unit, value, "bench sample");
        self.out.push(Sample {
            workload: self.workload,
            metric,
            unit: unit.into(),
            rep: self.rep,
            value,
        });
    }
}

/// What a workload needs besides its samples.
pub(crate) struct Ctx<'a> {
    pub(crate) quick: bool,
    pub(crate) rep: usize,
    pub(crate) work: &'a Path,
    pub(crate) bar: &'a ProgressBar,
    /// The PyTorch peer, if Python with torch is there.
    pub(crate) peer: Option<&'a peer::Peer>,
    /// The model W1 times beside the paper dims (`--w1-model`; default the shipped 16x16
    /// configs').
    pub(crate) chosen: &'a pepper_shared::model::ModelConfig,
}

pub(crate) fn w1(ctx: &Ctx<'_>, r: &mut Rep<'_>) -> anyhow::Result<()> {
    let cores = pepper_shared::efe::planner::available_cores();
    let threads = peer::thread_counts(cores);
    let cfg = W1Config {
        decisions: if ctx.quick { 2 } else { 5 },
        burn_decisions: if ctx.quick { 1 } else { 2 },
        threads: vec![Threads::One],
        split: threads.iter().copied().filter(|&t| t > 1).collect(),
        sgemm_reps: if ctx.quick { 5 } else { 20 },
        ..W1Config::default()
    };
    let report = bench_w1(&cfg)?;
    w1_split_and_peer(ctx, r, &cfg, &report, &threads)?;
    // The shipped 16x16 model's sizes (or `--w1-model`'s) beside the paper's, their decisions
    // alternating (target <= 1/4 of the paper dims' decision time).
    for b in bench_w1_beside(&cfg, ctx.chosen)? {
        let obj = b.objective.name();
        r.push(
            format!("{obj}: fast ms/decision at the chosen dims"),
            "ms",
            b.chosen_ms,
        );
        r.push(
            format!("{obj}: fast ms/decision at the paper dims, alternating with the chosen"),
            "ms",
            b.paper_ms,
        );
        r.push(
            format!("{obj}: chosen dims / paper dims decision time"),
            "%",
            b.ratio_pct,
        );
    }
    let sgemm = report
        .sgemm
        .first()
        .context("W1 measured no sgemm rate")?
        .clone();
    r.push("sgemm at the step's shapes", "GFLOP/s", sgemm.step_gflops);
    r.push("sgemm 1024^3", "GFLOP/s", sgemm.square_gflops);
    for t in report.timings.iter().filter(|t| t.threads != "split(2)") {
        let obj = t.objective.name();
        r.push(
            format!("{obj}: {} ms/decision", t.model),
            "ms",
            t.ms_per_decision,
        );
        r.push(
            format!("{obj}: {} transitions/s", t.model),
            "1/s",
            t.transitions_per_s,
        );
        if t.model == "fast" {
            r.push(
                format!("{obj}: fast matmul rate"),
                "GFLOP/s",
                t.matmul_gflops,
            );
            r.push(
                format!("{obj}: sgemm at the step's shapes, interleaved"),
                "GFLOP/s",
                t.sgemm_step_gflops,
            );
            r.push(
                format!("{obj}: fast matmul rate / sgemm at its shapes"),
                "%",
                100.0 * t.matmul_gflops / t.sgemm_step_gflops,
            );
        }
    }
    for (obj, _, x) in report.speedups().into_iter().filter(|s| s.1 == "one") {
        r.push(format!("{}: fast / burn speed-up", obj.name()), "x", x);
    }
    Ok(())
}

/// The fast planner's ms per decision of `objective` in `report` with the thread label `label`
/// (`one`, `split(2)`).
fn fast_ms(
    report: &crate::bench::planner::W1Report,
    objective: pepper_shared::efe::Objective,
    label: &str,
) -> Option<f64> {
    report
        .timings
        .iter()
        .find(|t| t.model == "fast" && t.objective == objective && t.threads == label)
        .map(|t| t.ms_per_decision)
}

/// W1's 2-thread rows (the candidates split over two threads: ms per decision and 1 thread
/// over 2) and the PyTorch peer of the same decisions on the same thread counts, run right
/// after the Rust side: its ms per decision and the speed-up torch ms / fast ms.
fn w1_split_and_peer(
    ctx: &Ctx<'_>,
    r: &mut Rep<'_>,
    cfg: &W1Config,
    report: &crate::bench::planner::W1Report,
    threads: &[usize],
) -> anyhow::Result<()> {
    for &objective in &cfg.objectives {
        let obj = objective.name();
        if let (Some(one), Some(two)) = (
            fast_ms(report, objective, "one"),
            fast_ms(report, objective, "split(2)"),
        ) {
            r.push(format!("{obj}: fast ms/decision, 2 threads"), "ms", two);
            r.push(format!("{obj}: fast 2 threads / 1 thread"), "x", one / two);
        }
    }
    if threads.len() < 2 && ctx.rep == 0 {
        println!("W1: one core available, so no 2-thread rows (run without taskset for them)");
    }
    let Some(peer) = ctx.peer else {
        return Ok(());
    };
    ctx.bar
        .set_message(format!("W1 rep {} PyTorch peer", ctx.rep + 1));
    let objectives: Vec<&str> = cfg.objectives.iter().map(|o| o.name()).collect();
    let args = vec![
        "--workload".into(),
        "w1".into(),
        "--threads".into(),
        peer::threads_arg(threads),
        "--objectives".into(),
        objectives.join(","),
        "--decisions".into(),
        cfg.decisions.to_string(),
        "--candidates".into(),
        cfg.candidates.to_string(),
        "--horizon".into(),
        cfg.horizon.to_string(),
    ];
    let got = peer
        .run(ctx.work, &args)
        .context("the PyTorch peer of W1")?;
    for &objective in &cfg.objectives {
        let obj = objective.name();
        for &t in threads {
            let (Some(p), Some(fast)) = (
                got.decision(t, obj),
                fast_ms(report, objective, if t == 1 { "one" } else { "split(2)" }),
            ) else {
                continue;
            };
            let th = if t == 1 { "1 thread" } else { "2 threads" };
            r.push(
                format!("{obj}: torch ms/decision, {th}"),
                "ms",
                p.ms_per_decision,
            );
            r.push(
                format!("{obj}: fast / torch speed-up, {th}"),
                "x",
                p.ms_per_decision / fast,
            );
        }
    }
    Ok(())
}

pub(crate) fn w2(ctx: &Ctx<'_>, r: &mut Rep<'_>) -> anyhow::Result<()> {
    let lake_steps = if ctx.quick { 20_000 } else { 200_000 };
    let cfg = EnvConfig {
        volatility_every: 1,
        ..EnvConfig::default()
    };
    let mut env = FrozenLake::new(&cfg, 1, 0)?;
    env.reset(0);
    let mut rng = stream(1, 0, ctx.rep as u64, Purpose::Misc);
    let t = Instant::now();
    for _ in 0..lake_steps {
        let s = env.step(rng.random_range(0..4));
        std::hint::black_box(s.category);
    }
    r.push(
        "FrozenLake 16x16 K=1 steps/s",
        "1/s",
        lake_steps as f64 / t.elapsed().as_secs_f64(),
    );
    let frames = if ctx.quick { 2_000 } else { 20_000 };
    let cfg = EnvConfig {
        kind: EnvKind::TileWorld,
        ..EnvConfig::default()
    };
    let mut env = TileWorld::new(&cfg, 1, 0)?;
    env.reset(0);
    let t = Instant::now();
    for _ in 0..frames {
        let s = env.step(rng.random_range(0..3));
        std::hint::black_box(s.obs[0]);
    }
    r.push(
        "TileWorld 32x32 frames/s (step + frame)",
        "1/s",
        frames as f64 / t.elapsed().as_secs_f64(),
    );
    Ok(())
}

/// Encoded size of the paper-scale FrozenLake model's snapshot.
fn paper_snapshot_bytes() -> anyhow::Result<usize> {
    let (rssm, cfg, input) = w1_model()?;
    Ok(Snapshot::encode(&rssm, &cfg, input)?.len())
}

pub(crate) fn w3(ctx: &Ctx<'_>, r: &mut Rep<'_>) -> anyhow::Result<()> {
    let snapshot_bytes = if ctx.quick {
        4 << 20
    } else {
        paper_snapshot_bytes()?
    };
    let mut snap = BTreeMap::new();
    for (transport, name) in [
        (W3Transport::InProcess, "in-process"),
        (W3Transport::Iceoryx2, "iceoryx2"),
    ] {
        let run_id = format!("bench-w3-{}-{}-{name}", std::process::id(), ctx.rep);
        let base = if ctx.quick {
            W3Options::quick(transport, run_id)
        } else {
            W3Options::paper_scale(transport, run_id)
        };
        let opts = W3Options {
            snapshot_bytes,
            ..base
        };
        let rep = bench_w3(&opts)?;
        r.push(format!("{name}: preferences p50"), "us", rep.prefs_p50_us);
        r.push(format!("{name}: preferences p99"), "us", rep.prefs_p99_us);
        r.push(format!("{name}: history p50"), "us", rep.history_p50_us);
        r.push(format!("{name}: history p99"), "us", rep.history_p99_us);
        r.push(
            format!("{name}: snapshot publication"),
            "MB/s",
            rep.snapshot_mb_s,
        );
        r.push(
            format!("{name}: first snapshot publication (cold)"),
            "MB/s",
            rep.snapshot_first_mb_s,
        );
        r.push(
            format!("{name}: memcpy of the snapshot"),
            "MB/s",
            rep.memcpy_mb_s,
        );
        r.push(
            format!("{name}: snapshot publication / memcpy"),
            "%",
            100.0 * rep.snapshot_mb_s / rep.memcpy_mb_s,
        );
        snap.insert(name, rep.snapshot_mb_s);
        if transport == W3Transport::Iceoryx2 {
            r.push("checksum (CRC-32)", "MB/s", rep.checksum_mb_s);
            r.push(
                "preferences encode+decode (+validation)",
                "us",
                rep.prefs_codec_us,
            );
            r.push(
                "history encode+decode (+validation)",
                "us",
                rep.history_codec_us,
            );
            r.push("snapshot size", "MB", rep.snapshot_bytes as f64 / 1e6);
            r.push("preferences frame", "B", rep.prefs_frame_bytes as f64);
            r.push("history frame", "B", rep.history_frame_bytes as f64);
        }
    }
    Ok(())
}

/// The fixed small sweep of W4: FrozenLake 8x8, 2 conditions x 2 seeds, 8 episodes of 20 steps,
/// a 16 x 16 latent model with 64 hidden units, 64 candidates over 8 steps. The world model is a
/// seeded, untrained one ([`w4_snapshot`]): planning costs the same whatever the weights.
pub const W4_CONFIG: &str = r#"
name = "bench-w4"
seed = 1
[env]
kind = "frozen_lake"
volatility_every = 0
[env.frozen_lake]
size = 8
frozen_prob = 0.8
subgoals = 2
[model]
latent_vars = 16
latent_classes = 16
deter = 64
hidden = 64
embed = 64
ensemble = 5
ensemble_hidden = 64
[agent]
objective = "state"
episodes = 8
steps = 20
[planner]
candidates = 64
horizon = 8
[sweep]
objectives = ["state"]
volatility = [0, 1]
seeds = 2
[runtime]
heartbeat_ms = 200
"#;

/// The paper-scale memory probe of W4: FrozenLake 16x16 with the default (paper) model and
/// planner, one agent, one episode of 3 steps.
pub const W4_PAPER_CONFIG: &str = r#"
name = "bench-w4-paper"
seed = 1
[env]
kind = "frozen_lake"
volatility_every = 0
[agent]
objective = "state"
episodes = 1
steps = 3
[sweep]
objectives = ["state"]
volatility = [0]
seeds = 1
[runtime]
heartbeat_ms = 200
"#;

/// A seeded untrained world model of `cfg`'s shape, as snapshot bytes.
pub fn w4_snapshot(cfg: &ExperimentConfig) -> anyhow::Result<Vec<u8>> {
    let input = input_dims(&cfg.env, &cfg.model)?;
    let rssm = Rssm::with_seed(&cfg.model, input, &Device::flex(), cfg.seed)?;
    Ok(Snapshot::encode(&rssm, &cfg.model, input)?)
}

/// Peak memory of the children of this process and shared memory of one run, sampled while it
/// runs (read-only: `/proc/<pid>/status`, `/proc/<pid>/cmdline`, file sizes in `/dev/shm`).
#[derive(Debug, Default, Clone)]
struct MemoryWatch {
    /// Largest VmHWM seen per (pid, role), bytes.
    hwm: BTreeMap<(u32, String), u64>,
    /// Largest thread count seen per (pid, role).
    threads: BTreeMap<(u32, String), u64>,
    /// Largest total apparent size of the run's `/dev/shm` files, bytes.
    shm_size: u64,
    /// Largest total allocated size of the run's `/dev/shm` files, bytes.
    shm_used: u64,
}

impl MemoryWatch {
    /// Reads memory of the children and the run's shared memory. `discover`: scan all of
    /// `/proc` for new children (costly); otherwise only the children seen before are read.
    fn poll(&mut self, shm_prefix: &str, discover: bool) {
        let me = std::process::id();
        let pids: Vec<u32> = if discover {
            std::fs::read_dir("/proc")
                .map(|entries| {
                    entries
                        .filter_map(Result::ok)
                        .filter_map(|e| e.file_name().to_string_lossy().parse::<u32>().ok())
                        .collect()
                })
                .unwrap_or_default()
        } else {
            let mut v: Vec<u32> = self.hwm.keys().map(|(pid, _)| *pid).collect();
            v.dedup();
            v
        };
        {
            for pid in pids {
                let dir = PathBuf::from(format!("/proc/{pid}"));
                let Ok(status) = std::fs::read_to_string(dir.join("status")) else {
                    continue;
                };
                let field = |name: &str| {
                    status
                        .lines()
                        .find_map(|l| l.strip_prefix(name))
                        .map(|v| v.trim().to_string())
                };
                if field("PPid:").and_then(|p| p.parse::<u32>().ok()) != Some(me) {
                    continue;
                }
                let Some(kb) = field("VmHWM:")
                    .and_then(|v| v.split_whitespace().next().map(str::to_string))
                    .and_then(|v| v.parse::<u64>().ok())
                else {
                    continue;
                };
                let cmdline = std::fs::read(dir.join("cmdline")).unwrap_or_default();
                let args: Vec<String> = cmdline
                    .split(|b| *b == 0)
                    .map(|a| String::from_utf8_lossy(a).to_string())
                    .collect();
                let role = if args.iter().any(|a| a == "__learner") {
                    "learner".to_string()
                } else if let Some(i) = args.iter().position(|a| a == "__actor") {
                    let id = args
                        .iter()
                        .skip(i)
                        .skip_while(|a| *a != "--actor")
                        .nth(1)
                        .cloned()
                        .unwrap_or_default();
                    format!("actor {id}").trim().to_string()
                } else {
                    continue;
                };
                if let Some(n) = field("Threads:").and_then(|v| v.parse::<u64>().ok()) {
                    let t = self.threads.entry((pid, role.clone())).or_default();
                    *t = (*t).max(n);
                }
                let v = self.hwm.entry((pid, role)).or_default();
                *v = (*v).max(kb * 1024);
            }
        }
        let (mut size, mut used) = (0u64, 0u64);
        if let Ok(entries) = std::fs::read_dir("/dev/shm") {
            for e in entries.filter_map(Result::ok) {
                if !e.file_name().to_string_lossy().contains(shm_prefix) {
                    continue;
                }
                if let Ok(m) = e.metadata() {
                    use std::os::unix::fs::MetadataExt;
                    size += m.len();
                    used += m.blocks() * 512;
                }
            }
        }
        self.shm_size = self.shm_size.max(size);
        self.shm_used = self.shm_used.max(used);
    }

    /// Largest thread count of any actor process.
    fn actor_threads(&self) -> u64 {
        self.threads
            .iter()
            .filter(|((_, r), _)| r.starts_with("actor"))
            .map(|(_, v)| *v)
            .max()
            .unwrap_or(0)
    }

    /// Largest VmHWM among the actors and of the learner, bytes.
    fn peaks(&self) -> (u64, u64) {
        let actor = self
            .hwm
            .iter()
            .filter(|((_, r), _)| r.starts_with("actor"))
            .map(|(_, v)| *v)
            .max()
            .unwrap_or(0);
        let learner = self
            .hwm
            .iter()
            .filter(|((_, r), _)| r == "learner")
            .map(|(_, v)| *v)
            .max()
            .unwrap_or(0);
        (actor, learner)
    }
}

/// Runs `cfg` over iceoryx2 child processes in a fresh directory under `work`, watching memory.
fn run_iceoryx2(
    cfg: &ExperimentConfig,
    work: &Path,
    name: &str,
    snapshot: &Path,
    actors: u32,
) -> anyhow::Result<(RunStats, MemoryWatch)> {
    let dir = work.join(name);
    pepper_shared::rundir::create_folders(&dir)?;
    pepper_shared::rundir::write_config(&dir, cfg)?;
    let run_id = format!("{name}-{}", std::process::id());
    let manifest = RunManifest {
        run_id: run_id.clone(),
        actors,
        snapshot: snapshot.to_path_buf(),
        model: ModelKind::Snapshot,
        shard: None,
        planning: None,
    };
    let prefix = format!("pepper_{run_id}_");
    let stop = AtomicBool::new(false);
    let (stats, watch) = std::thread::scope(|s| {
        let watcher = s.spawn(|| {
            // Every 100 ms: the known children and /dev/shm; every second: all of /proc (new
            // or restarted children), so the watch itself costs little CPU.
            let mut w = MemoryWatch::default();
            let mut tick = 0u64;
            while !stop.load(Ordering::Relaxed) {
                w.poll(&prefix, tick.is_multiple_of(10) || w.hwm.is_empty());
                tick += 1;
                std::thread::sleep(Duration::from_millis(100));
            }
            w.poll(&prefix, false);
            w
        });
        let bar = ProgressBar::hidden();
        let stats = run_processes(cfg, &dir, &manifest, actors, &bar);
        stop.store(true, Ordering::Relaxed);
        let watch = watcher.join().unwrap_or_default();
        (stats, watch)
    });
    Ok((stats?, watch))
}

/// Runs `cfg` in-process in a fresh directory under `work`.
fn run_threads(
    cfg: &ExperimentConfig,
    work: &Path,
    name: &str,
    snapshot: &ModelSnapshot,
    actors: u32,
) -> anyhow::Result<RunStats> {
    let dir = work.join(name);
    pepper_shared::rundir::create_folders(&dir)?;
    pepper_shared::rundir::write_config(&dir, cfg)?;
    let dims = pref_dims(ModelKind::Snapshot, cfg).map_err(anyhow::Error::msg)?;
    let factory = |s: &ModelSnapshot| load_planning_model(s, cfg);
    let opts = InProcessOptions {
        actors,
        quiet: true,
        done: 0,
    };
    run_in_process(cfg, &dir, name, snapshot.clone(), dims, &factory, opts)
}

/// Pushes the peak memory of a run's actor and learner processes and its `/dev/shm` use, as
/// `"{prefix}: ..."` in MiB.
fn push_memory(r: &mut Rep<'_>, prefix: &str, watch: &MemoryWatch) {
    let (actor_hwm, learner_hwm) = watch.peaks();
    r.push(
        format!("{prefix}: actor peak memory"),
        "MiB",
        actor_hwm as f64 / f64::from(1 << 20),
    );
    r.push(
        format!("{prefix}: learner peak memory"),
        "MiB",
        learner_hwm as f64 / f64::from(1 << 20),
    );
    r.push(
        format!("{prefix}: /dev/shm of the run"),
        "MiB",
        watch.shm_used as f64 / f64::from(1 << 20),
    );
}

/// Runs `cfg` with 1 and 2 actors, in-process and over iceoryx2, pushing each run's rate (and
/// the iceoryx2 runs' memory); returns the agent-steps/s by (transport, actors).
fn w4_scaling(
    ctx: &Ctx<'_>,
    r: &mut Rep<'_>,
    cfg: &ExperimentConfig,
    snapshot: &ModelSnapshot,
    snap_path: &Path,
) -> anyhow::Result<BTreeMap<(&'static str, u32), f64>> {
    let rate = |s: &RunStats| s.agent_steps as f64 / s.wall.as_secs_f64().max(1e-9);
    let mut rates = BTreeMap::new();
    for actors in [1u32, 2] {
        ctx.bar.set_message(format!(
            "W4 rep {} in-process, {actors} actor(s)",
            ctx.rep + 1
        ));
        let name = format!("w4-{}-threads-{actors}", ctx.rep);
        let s = run_threads(cfg, ctx.work, &name, snapshot, actors)?;
        r.push(
            format!("in-process {actors} actor(s)"),
            "agent-steps/s",
            rate(&s),
        );
        rates.insert(("in-process", actors), rate(&s));
        ctx.bar.set_message(format!(
            "W4 rep {} iceoryx2, {actors} actor(s)",
            ctx.rep + 1
        ));
        let name = format!("w4-{}-iox-{actors}", ctx.rep);
        let (s, watch) = run_iceoryx2(cfg, ctx.work, &name, snap_path, actors)?;
        r.push(
            format!("iceoryx2 {actors} actor(s)"),
            "agent-steps/s",
            rate(&s),
        );
        rates.insert(("iceoryx2", actors), rate(&s));
        push_memory(r, &format!("iceoryx2 {actors} actor(s)"), &watch);
        r.push(
            format!("iceoryx2 {actors} actor(s): threads per actor process"),
            "",
            watch.actor_threads() as f64,
        );
    }
    Ok(rates)
}

/// Memory of a paper-scale run (FrozenLake 16x16, 50 x 64 latents, N = 256, H = 15) over
/// iceoryx2 with one actor, and the size of its snapshot.
fn w4_paper_memory(ctx: &Ctx<'_>, r: &mut Rep<'_>) -> anyhow::Result<()> {
    ctx.bar
        .set_message(format!("W4 rep {} paper-scale memory probe", ctx.rep + 1));
    let paper = ExperimentConfig::from_toml_str(W4_PAPER_CONFIG, "W4 paper", &[])?;
    let bytes = w4_snapshot(&paper)?;
    let paper_path = ctx.work.join(format!("w4-paper-{}.snapshot", ctx.rep));
    std::fs::write(&paper_path, &bytes)
        .with_context(|| format!("writing {}", paper_path.display()))?;
    let name = format!("w4-{}-paper", ctx.rep);
    let (_, watch) = run_iceoryx2(&paper, ctx.work, &name, &paper_path, 1)?;
    push_memory(r, "paper scale", &watch);
    r.push(
        "paper scale: snapshot",
        "MiB",
        bytes.len() as f64 / f64::from(1 << 20),
    );
    Ok(())
}

pub(crate) fn w4(ctx: &Ctx<'_>, r: &mut Rep<'_>) -> anyhow::Result<()> {
    let overlays: Vec<String> = if ctx.quick {
        vec!["agent.episodes=2".into()]
    } else {
        Vec::new()
    };
    let cfg = ExperimentConfig::from_toml_str(W4_CONFIG, "W4", &overlays)?;
    let bytes = w4_snapshot(&cfg)?;
    let snap_path = ctx.work.join(format!("w4-{}.snapshot", ctx.rep));
    std::fs::write(&snap_path, &bytes)
        .with_context(|| format!("writing {}", snap_path.display()))?;
    let snapshot = ModelSnapshot::new(1, Arc::<[u8]>::from(bytes));
    let rates = w4_scaling(ctx, r, &cfg, &snapshot, &snap_path)?;
    for t in ["in-process", "iceoryx2"] {
        r.push(
            format!("{t}: 2 actors / 1 actor"),
            "x",
            rates[&(t, 2)] / rates[&(t, 1)],
        );
    }
    for a in [1u32, 2] {
        r.push(
            format!("iceoryx2 / in-process, {a} actor(s)"),
            "%",
            100.0 * rates[&("iceoryx2", a)] / rates[&("in-process", a)],
        );
    }
    w4_paper_memory(ctx, r)
}

/// The quickstart config (`configs/quickstart.toml`), whose `[model]` and `[train]` are W5's
/// second set of dims.
pub const QUICKSTART_CONFIG: &str = include_str!("../../../configs/quickstart.toml");

/// The model, training settings and environment of one set of W5 dims: `paper` (the defaults,
/// FrozenLake 16x16, batch 16 x 50) or `quickstart` ([`QUICKSTART_CONFIG`], 8x8, batch 16 x 16).
pub fn w5_setting(
    dims: &str,
) -> anyhow::Result<(
    pepper_shared::model::ModelConfig,
    pepper_shared::model::TrainConfig,
    EnvConfig,
)> {
    use pepper_shared::model::{ModelConfig, TrainConfig};
    match dims {
        "paper" => Ok((
            ModelConfig::default(),
            TrainConfig::default(),
            EnvConfig {
                volatility_every: 5,
                random_start: Some(true),
                ..EnvConfig::default()
            },
        )),
        "quickstart" => {
            let cfg = ExperimentConfig::from_toml_str(QUICKSTART_CONFIG, "quickstart", &[])?;
            let inputs = pepper_learner::train::TrainInputs::of(&cfg);
            let env = inputs.train_env();
            Ok((inputs.model, inputs.train, env))
        }
        other => anyhow::bail!("unknown W5 dims {other}"),
    }
}

/// Whether the PyTorch peer's W5 model is `m`'s kind: the plain RSSM, without the map
/// variables, their decoder, gate and category read off the planes, or the skips.
fn peer_has_model(m: &pepper_shared::model::ModelConfig) -> bool {
    m.map_vars.is_none() && !m.skips && !m.plane_reward && m.prior_copy.is_none()
}

/// Seconds per ELBO update at `dims` with `train.threads = threads` (after one warm-up update),
/// over `updates` updates on 40 collected random episodes.
fn w5_rust(
    dims: &str,
    threads: usize,
    updates: u32,
    seed: u64,
) -> anyhow::Result<(f64, [usize; 2])> {
    use pepper_learner::collect::{Replay, collect};
    use pepper_learner::train::Trainer;
    let (model, mut train, env) = w5_setting(dims)?;
    train.threads = threads;
    let input = input_dims(&env, &model)?;
    let len = train.seq_len.max(train.episode_len.min(100));
    let replay = Replay::new(collect(&env, 0, 0, 0, 40, len)?);
    let mut trainer = Trainer::new(&model, input, &train, seed, &Device::flex())?;
    trainer.step(&replay)?;
    let t = Instant::now();
    for _ in 0..updates {
        std::hint::black_box(trainer.step(&replay)?);
    }
    Ok((
        t.elapsed().as_secs_f64() / f64::from(updates.max(1)),
        [train.batch, train.seq_len],
    ))
}

pub(crate) fn w5(ctx: &Ctx<'_>, r: &mut Rep<'_>) -> anyhow::Result<()> {
    let updates = if ctx.quick { 1 } else { 3 };
    let threads = peer::thread_counts(pepper_shared::efe::planner::available_cores());
    let dims = ["paper", "quickstart"];
    let mut rust = BTreeMap::new();
    for d in dims {
        for &t in &threads {
            ctx.bar
                .set_message(format!("W5 rep {} {d} dims, {t} thread(s)", ctx.rep + 1));
            let (secs, [b, len]) = w5_rust(d, t, updates, ctx.rep as u64)?;
            let th = if t == 1 { "1 thread" } else { "2 threads" };
            r.push(
                format!("{d} dims, {th}: ELBO updates/s, batch {b}x{len}"),
                "1/s",
                1.0 / secs,
            );
            r.push(format!("{d} dims, {th}: time per update"), "ms", secs * 1e3);
            rust.insert((d, t), 1.0 / secs);
        }
    }
    if threads.len() < 2 && ctx.rep == 0 {
        println!("W5: one core available, so no 2-thread rows (run without taskset for them)");
    }
    let Some(peer) = ctx.peer else {
        return Ok(());
    };
    // The peer implements the plain RSSM: dims whose model has the map variables or the
    // skips have no peer run (the same work is not there).
    let peer_dims: Vec<&str> = dims
        .into_iter()
        .filter(|d| w5_setting(d).is_ok_and(|(m, _, _)| peer_has_model(&m)))
        .collect();
    if peer_dims.len() < dims.len() && ctx.rep == 0 {
        println!(
            "W5: no PyTorch peer at the quickstart dims (its model has map variables and skips, \
             which the peer lacks)"
        );
    }
    if peer_dims.is_empty() {
        return Ok(());
    }
    ctx.bar
        .set_message(format!("W5 rep {} PyTorch peer", ctx.rep + 1));
    let args = vec![
        "--workload".into(),
        "w5".into(),
        "--threads".into(),
        peer::threads_arg(&threads),
        "--dims".into(),
        peer_dims.join(","),
        "--updates".into(),
        updates.to_string(),
    ];
    let got = peer
        .run(ctx.work, &args)
        .context("the PyTorch peer of W5")?;
    for ((d, t), ups) in rust {
        let Some(p) = got.update(d, t) else {
            continue;
        };
        let th = if t == 1 { "1 thread" } else { "2 threads" };
        r.push(
            format!("{d} dims, {th}: torch updates/s"),
            "1/s",
            p.updates_per_s,
        );
        r.push(
            format!("{d} dims, {th}: Rust / torch updates/s"),
            "x",
            ups / p.updates_per_s,
        );
    }
    Ok(())
}

/// Median and min..max per (workload, metric), in first-seen order.
pub fn summarise(samples: &[Sample]) -> Vec<Summary> {
    let mut order: Vec<(Workload, String)> = Vec::new();
    let mut values: BTreeMap<(Workload, String), (String, Vec<f64>)> = BTreeMap::new();
    for s in samples {
        let key = (s.workload, s.metric.clone());
        let entry = values.entry(key.clone()).or_insert_with(|| {
            order.push(key);
            (s.unit.clone(), Vec::new())
        });
        entry.1.push(s.value);
    }
    order
        .into_iter()
        .filter_map(|key| {
            let (unit, mut v) = values.remove(&key)?;
            v.sort_by(f64::total_cmp);
            Some(Summary {
                workload: key.0,
                metric: key.1,
                unit,
                median: median(&v),
                min: *v.first()?,
                max: *v.last()?,
                n: v.len(),
            })
        })
        .collect()
}

/// The targets of the benchmark issue, checked on the medians that were measured.
pub fn targets(summaries: &[Summary]) -> Vec<TargetCheck> {
    let find = |w: Workload, m: &str| {
        summaries
            .iter()
            .find(|s| s.workload == w && s.metric == m)
            .map(|s| s.median)
    };
    let mut out = Vec::new();
    let mut check = |name: &str, w: Workload, metric: &str, op: &str, bound: f64| {
        if let Some(value) = find(w, metric) {
            let met = if op == ">=" {
                value >= bound
            } else {
                value <= bound
            };
            out.push(TargetCheck {
                name: name.into(),
                metric: format!("{w:?} {metric}"),
                value,
                op: op.into(),
                bound,
                met,
            });
        }
    };
    for obj in ["efe", "reward", "state"] {
        check(
            &format!("W1 {obj}: planner vs burn's forward"),
            Workload::W1,
            &format!("{obj}: fast / burn speed-up"),
            ">=",
            3.0,
        );
        check(
            &format!("W1 {obj}: planner matmul rate vs sgemm peak at its shapes"),
            Workload::W1,
            &format!("{obj}: fast matmul rate / sgemm at its shapes"),
            ">=",
            50.0,
        );
        check(
            &format!("W1 {obj}: chosen dims' decision time vs the paper dims'"),
            Workload::W1,
            &format!("{obj}: chosen dims / paper dims decision time"),
            "<=",
            25.0,
        );
    }
    for obj in ["efe", "reward", "state"] {
        check(
            &format!("W1 {obj}: planner vs the PyTorch eager peer, 1 thread"),
            Workload::W1,
            &format!("{obj}: fast / torch speed-up, 1 thread"),
            ">=",
            5.0,
        );
        check(
            &format!("W1 {obj}: planner on 2 threads vs 1"),
            Workload::W1,
            &format!("{obj}: fast 2 threads / 1 thread"),
            ">=",
            1.8,
        );
    }
    for d in ["paper", "quickstart"] {
        for th in ["1 thread", "2 threads"] {
            check(
                &format!("W5 {d} dims, {th}: ELBO updates vs the PyTorch eager peer"),
                Workload::W5,
                &format!("{d} dims, {th}: Rust / torch updates/s"),
                ">=",
                1.0,
            );
        }
    }
    check(
        "W3 preference broadcast p99 over iceoryx2",
        Workload::W3,
        "iceoryx2: preferences p99",
        "<=",
        100.0,
    );
    check(
        "W3 snapshot publication vs memcpy over iceoryx2",
        Workload::W3,
        "iceoryx2: snapshot publication / memcpy",
        ">=",
        50.0,
    );
    for t in ["in-process", "iceoryx2"] {
        check(
            &format!("W4 {t}: 2 actors vs 1"),
            Workload::W4,
            &format!("{t}: 2 actors / 1 actor"),
            ">=",
            1.8,
        );
    }
    for a in [1, 2] {
        check(
            &format!("W4 iceoryx2 vs in-process, {a} actor(s)"),
            Workload::W4,
            &format!("iceoryx2 / in-process, {a} actor(s)"),
            ">=",
            95.0,
        );
    }
    check(
        "W4 paper-scale actor peak memory",
        Workload::W4,
        "paper scale: actor peak memory",
        "<=",
        1024.0,
    );
    check(
        "W4 paper-scale /dev/shm of the run",
        Workload::W4,
        "paper scale: /dev/shm of the run",
        "<=",
        1024.0,
    );
    out
}

fn fmt_value(v: f64) -> String {
    let a = v.abs();
    if !v.is_finite() {
        format!("{v}")
    } else if a >= 1e6 {
        format!("{:.3e}", v)
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

/// The plain-text table: one line per metric (median, min..max, unit), then the targets.
pub fn table(report: &BenchReport) -> String {
    let mut s = format!(
        "pepper bench: {} rep(s){}; {} ({} core(s), {}); load {} -> {}, steal {}\n",
        report.reps,
        if report.quick { ", quick" } else { "" },
        report.machine.cpu,
        report.machine.cores,
        report.machine.simd,
        report.machine.load_start,
        report.machine.load_end,
        report
            .machine
            .steal_percent
            .map_or_else(|| "unknown".to_string(), |p| format!("{p:.1} %"))
    );
    if let Some(line) = report.peer.line() {
        s.push_str(&line);
        s.push('\n');
    }
    let width = report
        .summaries
        .iter()
        .map(|x| x.metric.chars().count())
        .max()
        .unwrap_or(10)
        .max(10);
    s.push_str(&format!(
        "{:<4} {:<width$} {:>12} {:>23}  unit\n",
        "", "metric", "median", "min..max"
    ));
    for x in &report.summaries {
        s.push_str(&format!(
            "{:<4} {:<width$} {:>12} {:>23}  {}\n",
            format!("{:?}", x.workload),
            x.metric,
            fmt_value(x.median),
            format!("{}..{}", fmt_value(x.min), fmt_value(x.max)),
            x.unit
        ));
    }
    if !report.targets.is_empty() {
        s.push_str("targets (medians):\n");
        for t in &report.targets {
            s.push_str(&format!(
                "  [{}] {}: {} {} {}\n",
                if t.met { "met" } else { "NOT met" },
                t.name,
                fmt_value(t.value),
                t.op,
                fmt_value(t.bound)
            ));
        }
    }
    s
}

pub(crate) fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

pub(crate) fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("model name"))
                .map(|v| v.trim_start_matches([' ', '\t', ':']).to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_peer_runs_w5_at_the_paper_dims_and_not_at_the_map_variable_quickstart() {
        let (paper, _, _) = w5_setting("paper").unwrap();
        let (quick, _, _) = w5_setting("quickstart").unwrap();
        assert!(peer_has_model(&paper));
        assert_eq!(quick.map_vars, Some(128));
        assert!(!peer_has_model(&quick));
        assert!(w5_setting("other").is_err());
    }

    #[test]
    fn steal_is_the_share_of_all_jiffies_between_two_readings() {
        assert_eq!(steal_percent(Some((10, 1000)), Some((60, 2000))), Some(5.0));
        // No time passed, a counter went back, or a reading failed: unknown.
        assert_eq!(steal_percent(Some((10, 1000)), Some((10, 1000))), None);
        assert_eq!(steal_percent(Some((10, 2000)), Some((10, 1000))), None);
        assert_eq!(steal_percent(None, Some((10, 1000))), None);
        // On Linux the counters read and only grow.
        if let Some((s0, t0)) = cpu_jiffies() {
            let (s1, t1) = cpu_jiffies().unwrap();
            assert!(s1 >= s0 && t1 >= t0 && s0 <= t0);
        }
    }

    #[test]
    fn the_chosen_w1_dims_are_those_of_the_shipped_16x16_configs() {
        for name in ["frozenlake-long-term.toml", "frozenlake-short-term.toml"] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../configs")
                .join(name);
            let inputs = crate::training::load_inputs(&path).unwrap();
            assert_eq!(
                inputs.model,
                crate::bench::planner::chosen_frozen_lake_model(),
                "{name}"
            );
        }
    }

    fn sample(metric: &str, rep: usize, value: f64) -> Sample {
        Sample {
            workload: Workload::W3,
            metric: metric.into(),
            unit: "us".into(),
            rep,
            value,
        }
    }

    #[test]
    fn summaries_keep_order_and_spread() {
        let s = vec![
            sample("b", 0, 5.0),
            sample("a", 0, 1.0),
            sample("b", 1, 3.0),
            sample("a", 1, 2.0),
            sample("b", 2, 4.0),
        ];
        let sum = summarise(&s);
        assert_eq!(sum.len(), 2);
        assert_eq!(sum[0].metric, "b");
        assert_eq!(
            (sum[0].median, sum[0].min, sum[0].max, sum[0].n),
            (4.0, 3.0, 5.0, 3)
        );
        assert_eq!((sum[1].median, sum[1].n), (1.5, 2));
    }

    #[test]
    fn the_w1_dims_ratio_is_checked_against_a_quarter() {
        let w1 = |metric: &str, value: f64| Sample {
            workload: Workload::W1,
            metric: metric.into(),
            unit: "%".into(),
            rep: 0,
            value,
        };
        let s = vec![
            w1("efe: chosen dims / paper dims decision time", 44.0),
            w1("state: chosen dims / paper dims decision time", 20.0),
        ];
        let t = targets(&summarise(&s));
        assert_eq!(t.len(), 2);
        assert!(t[0].name.contains("efe") && !t[0].met && t[0].op == "<=" && t[0].bound == 25.0);
        assert!(t[1].name.contains("state") && t[1].met);
    }

    #[test]
    fn targets_read_medians_and_bounds() {
        let s = vec![
            sample("iceoryx2: preferences p99", 0, 80.0),
            sample("iceoryx2: snapshot publication / memcpy", 0, 20.0),
        ];
        let t = targets(&summarise(&s));
        assert_eq!(t.len(), 2);
        assert!(t[0].met && t[0].op == "<=");
        assert!(!t[1].met && t[1].bound == 50.0);
        let text = table(&BenchReport {
            machine: MachineInfo {
                cpu: "cpu".into(),
                cores: 2,
                load_start: "0".into(),
                load_end: "0".into(),
                simd: "avx2".into(),
                steal_percent: Some(0.0),
            },
            peer: PeerStatus::Skipped("python3 cannot import torch".into()),
            reps: 1,
            quick: true,
            samples: s,
            summaries: summarise(&[sample("x", 0, 1.0)]),
            targets: t,
        });
        assert!(text.contains("[NOT met] W3 snapshot publication"));
        assert!(text.contains("PyTorch peer skipped: python3 cannot import torch"));
        assert!(text.contains("[met] W3 preference broadcast p99"));
    }

    #[test]
    fn the_w4_configs_are_valid() {
        let cfg = ExperimentConfig::from_toml_str(W4_CONFIG, "W4", &[]).unwrap();
        assert_eq!(cfg.agents().len(), 4);
        let paper = ExperimentConfig::from_toml_str(W4_PAPER_CONFIG, "W4 paper", &[]).unwrap();
        assert_eq!(paper.agents().len(), 1);
        assert_eq!(paper.planner.candidates, 256);
    }
}
