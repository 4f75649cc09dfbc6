//! Benchmark workload W3 (IPC): latency of a preference broadcast and of an episode history, and
//! snapshot publication throughput next to a plain memcpy of the same bytes.
//!
//! A learner endpoint (calling thread) and an actor endpoint (a second thread) of the chosen
//! transport play ping-pong: the learner sends preferences version `i`, the actor answers with
//! the history of episode `i` as soon as it has them. Both threads stamp send and receive times on
//! the same monotonic clock, so each direction's one-way latency is measured without queueing.
//! Then the learner publishes `snapshot_rounds` snapshots, one at a time, each acknowledged by
//! the actor once received, copied and checksum-verified; throughput = bytes / (publish start to
//! verified receipt).

use std::fmt;
use std::hint::black_box;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;

use pepper_shared::protocol::{
    EpisodeHistory, EpisodeSummary, Message, ModelSnapshot, PREF_KIND_STATE, Preferences, Role,
    StepRecord,
};
use pepper_shared::transport::iceoryx2::Iceoryx2Transport;
use pepper_shared::transport::in_process::InProcessTransport;
use pepper_shared::transport::{Endpoint, Incoming, Transport, TransportError, TransportSettings};
use pepper_shared::wire;

/// Which transport W3 measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum W3Transport {
    /// Crossbeam channels between two threads.
    InProcess,
    /// iceoryx2 shared memory between two nodes (two threads of this process).
    Iceoryx2,
}

/// Parameters of a W3 run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct W3Options {
    /// Transport under test.
    pub transport: W3Transport,
    /// Run id (names the iceoryx2 resources; must be unique among live runs).
    pub run_id: String,
    /// Measured preference/history round trips.
    pub round_trips: usize,
    /// Unmeasured round trips first.
    pub warmup: usize,
    /// Preferences matrix: rows x cols concentrations (paper: state preferences 50 x 64).
    pub pref_rows: u32,
    /// See `pref_rows`.
    pub pref_cols: u32,
    /// Steps per episode history (paper FrozenLake: 50).
    pub history_steps: usize,
    /// Latent variables per step's samples (paper: 50).
    pub latent_vars: usize,
    /// Snapshot size, bytes.
    pub snapshot_bytes: usize,
    /// Measured snapshot publications.
    pub snapshot_rounds: usize,
}

impl W3Options {
    /// The fixed W3 workload at paper scale: 1000 round trips of 50 x 64 state preferences and
    /// 50-step histories with 50 latent variables; 20 snapshots of 16 MiB.
    pub fn paper_scale(transport: W3Transport, run_id: impl Into<String>) -> Self {
        Self {
            transport,
            run_id: run_id.into(),
            round_trips: 1000,
            warmup: 50,
            pref_rows: 50,
            pref_cols: 64,
            history_steps: 50,
            latent_vars: 50,
            snapshot_bytes: 16 << 20,
            snapshot_rounds: 20,
        }
    }

    /// A test-sized version of [`W3Options::paper_scale`]: 200 round trips, 5 snapshots of 4 MiB.
    pub fn quick(transport: W3Transport, run_id: impl Into<String>) -> Self {
        Self {
            round_trips: 200,
            warmup: 20,
            snapshot_bytes: 4 << 20,
            snapshot_rounds: 5,
            ..Self::paper_scale(transport, run_id)
        }
    }
}

/// W3 results. Latencies in microseconds, throughputs in MB/s (10^6 bytes per second).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct W3Report {
    /// Transport measured.
    pub transport: W3Transport,
    /// Measured round trips.
    pub round_trips: usize,
    /// Encoded size of one preferences frame, bytes.
    pub prefs_frame_bytes: usize,
    /// Preference broadcast one-way latency, median.
    pub prefs_p50_us: f64,
    /// Preference broadcast one-way latency, 99th percentile.
    pub prefs_p99_us: f64,
    /// Encoded size of one history frame, bytes.
    pub history_frame_bytes: usize,
    /// Episode history one-way latency, median.
    pub history_p50_us: f64,
    /// Episode history one-way latency, 99th percentile.
    pub history_p99_us: f64,
    /// Snapshot size, bytes.
    pub snapshot_bytes: usize,
    /// Snapshot publication, publish start to verified copy at the receiver (median round).
    pub snapshot_mb_s: f64,
    /// The first publication alone: it also creates the publisher and touches every page of the
    /// shared memory and of the receiver's buffer for the first time (what a run pays once).
    pub snapshot_first_mb_s: f64,
    /// Plain memcpy of the same bytes into a preallocated buffer (median).
    pub memcpy_mb_s: f64,
    /// CRC-32 of the same bytes (median); publication computes it at both ends.
    pub checksum_mb_s: f64,
    /// Encode + validate + decode + validate of one preferences frame, no transport (median).
    pub prefs_codec_us: f64,
    /// Encode + validate + decode + validate of one history frame, no transport (median).
    pub history_codec_us: f64,
}

impl fmt::Display for W3Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "W3 {:?}: prefs ({} B) p50 {:.1} us p99 {:.1} us; history ({} B) p50 {:.1} us p99 {:.1} us; \
             snapshot {} B {:.0} MB/s (first {:.0} MB/s; memcpy {:.0} MB/s, crc32 {:.0} MB/s)",
            self.transport,
            self.prefs_frame_bytes,
            self.prefs_p50_us,
            self.prefs_p99_us,
            self.history_frame_bytes,
            self.history_p50_us,
            self.history_p99_us,
            self.snapshot_bytes,
            self.snapshot_mb_s,
            self.snapshot_first_mb_s,
            self.memcpy_mb_s,
            self.checksum_mb_s,
        )
    }
}

/// How long either side waits for the other before giving up.
const PATIENCE: Duration = Duration::from_secs(30);
/// Episode numbers of the snapshot acknowledgements (distinct from the ping-pong's).
const ACK_BASE: u32 = 1 << 30;

fn bench_prefs(opts: &W3Options, version: u32) -> Preferences {
    let n = (opts.pref_rows * opts.pref_cols) as usize;
    Preferences {
        agent: 0,
        version,
        kind: PREF_KIND_STATE,
        rows: opts.pref_rows,
        cols: opts.pref_cols,
        concentrations: (0..n).map(|i| 1.0 + (i % 7) as f32 * 0.25).collect(),
    }
}

fn bench_history(opts: &W3Options, episode: u32, steps: usize) -> EpisodeHistory {
    let v = opts.latent_vars;
    let step = |t: usize| StepRecord {
        action: (t % 4) as u8,
        position: [(t % 16) as f32, (t / 16) as f32],
        category: (t % 4) as u8,
        map_changed: false,
        prior_sample: (0..v).map(|i| ((i * 7 + t) % 64) as u16).collect(),
        post_sample: (0..v).map(|i| ((i * 5 + t) % 64) as u16).collect(),
        prior_probs: None,
        colour_shares: None,
        efe: [0.1, 0.2, 0.3, 0.4],
    };
    EpisodeHistory {
        agent: 0,
        episode,
        actor: 0,
        steps: (0..steps).map(step).collect(),
        summary: EpisodeSummary {
            task_reward: 0.0,
            decisions: steps as u32,
            planning_ms: 1.0,
        },
    }
}

fn wait_for<T>(
    ep: &mut dyn Endpoint,
    what: &str,
    mut pick: impl FnMut(Incoming) -> Option<T>,
) -> Result<T, TransportError> {
    let deadline = Instant::now() + PATIENCE;
    loop {
        match ep.recv_until(deadline)? {
            Some(m) => {
                if let Some(t) = pick(m) {
                    return Ok(t);
                }
            }
            None => {
                return Err(TransportError::Timeout {
                    waiting_for: what.to_string(),
                });
            }
        }
    }
}

/// Three series of time stamps: the actor's preference receipts, history sends and snapshot
/// receipts, or the learner's preference sends, history receipts and snapshot publications.
type Stamps = (Vec<Instant>, Vec<Instant>, Vec<Instant>);

fn actor_side(mut ep: Box<dyn Endpoint>, opts: &W3Options) -> Result<Stamps, TransportError> {
    let total = opts.warmup + opts.round_trips;
    let (mut prefs_recv, mut hist_send, mut snap_recv) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..total as u32 {
        wait_for(ep.as_mut(), "preferences", |m| match m {
            Incoming::Preferences(p) if p.version == i => Some(()),
            _ => None,
        })?;
        prefs_recv.push(Instant::now());
        let h = bench_history(opts, i, opts.history_steps);
        hist_send.push(Instant::now());
        ep.send(&Message::History(h))?;
    }
    for j in 0..opts.snapshot_rounds as u64 {
        let len = wait_for(ep.as_mut(), "snapshot", |m| match m {
            Incoming::Snapshot(s) if s.version == j + 1 => Some(s.bytes.len()),
            _ => None,
        })?;
        snap_recv.push(Instant::now());
        black_box(len);
        ep.send(&Message::History(bench_history(
            opts,
            ACK_BASE + j as u32,
            0,
        )))?;
    }
    Ok((prefs_recv, hist_send, snap_recv))
}

fn micros(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

/// Nearest-rank quantile `q` of ascending `v` (NaN when empty).
fn quantile(v: &[f64], q: f64) -> f64 {
    pepper_shared::metrics::quantiles::nearest_rank(v, q).unwrap_or(f64::NAN)
}

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(f64::total_cmp);
    v
}

fn mb_s(bytes: usize, d: Duration) -> f64 {
    bytes as f64 / d.as_secs_f64().max(1e-12) / 1e6
}

/// The transport under test, and the iceoryx2 one again (to remove its run's residue at the
/// end) when that is the one.
fn open_transport(
    opts: &W3Options,
) -> Result<(Box<dyn Transport>, Option<Iceoryx2Transport>), TransportError> {
    let settings = TransportSettings {
        max_prefs_bytes: 1 << 20,
        max_history_bytes: 16 << 20,
        ..TransportSettings::new(opts.run_id.clone(), 1, 1)
    };
    let mut iceoryx2 = None;
    let transport: Box<dyn Transport> = match opts.transport {
        W3Transport::InProcess => Box::new(InProcessTransport::new(settings)?),
        W3Transport::Iceoryx2 => {
            let t = Iceoryx2Transport::new(settings)?;
            iceoryx2 = Some(t.clone());
            Box::new(t)
        }
    };
    Ok((transport, iceoryx2))
}

/// The learner's half of the ping-pong and of the snapshot rounds (the actor's is
/// [`actor_side`]): its preference sends, history receipts and snapshot publications.
fn learner_side(
    learner: &mut dyn Endpoint,
    opts: &W3Options,
    snapshot_bytes: &Arc<[u8]>,
) -> Result<Stamps, TransportError> {
    let total = opts.warmup + opts.round_trips;
    let (mut prefs_send, mut hist_recv, mut snap_send) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..total as u32 {
        let p = Message::Preferences(bench_prefs(opts, i));
        prefs_send.push(Instant::now());
        learner.send(&p)?;
        wait_for(learner, "history", |m| match m {
            Incoming::History(h) if h.episode == i => Some(()),
            _ => None,
        })?;
        hist_recv.push(Instant::now());
    }
    for j in 0..opts.snapshot_rounds as u64 {
        let snap = ModelSnapshot {
            version: j + 1,
            bytes: Arc::clone(snapshot_bytes),
        };
        snap_send.push(Instant::now());
        learner.publish_snapshot(&snap)?;
        let ack = ACK_BASE + j as u32;
        wait_for(learner, "snapshot acknowledgement", |m| match m {
            Incoming::History(h) if h.episode == ack => Some(()),
            _ => None,
        })?;
    }
    Ok((prefs_send, hist_recv, snap_send))
}

/// Ascending one-way latencies in microseconds of the pairs `(send, recv)` after the first
/// `skip`.
fn one_way_us(send: &[Instant], recv: &[Instant], skip: usize) -> Vec<f64> {
    sorted(
        send.iter()
            .zip(recv)
            .skip(skip)
            .map(|(s, r)| micros(r.saturating_duration_since(*s)))
            .collect(),
    )
}

/// Ascending MB/s of `rounds` plain copies of `bytes` into a preallocated buffer, and of
/// `rounds` CRC-32 computations over them.
fn memcpy_and_crc_mb_s(bytes: &[u8], rounds: usize) -> (Vec<f64>, Vec<f64>) {
    let mut dst = vec![0u8; bytes.len()];
    let memcpy = sorted(
        (0..rounds)
            .map(|_| {
                let t = Instant::now();
                dst.copy_from_slice(bytes);
                black_box(&mut dst);
                mb_s(bytes.len(), t.elapsed())
            })
            .collect(),
    );
    let crc = sorted(
        (0..rounds)
            .map(|_| {
                let t = Instant::now();
                black_box(wire::checksum(black_box(bytes)));
                mb_s(bytes.len(), t.elapsed())
            })
            .collect(),
    );
    (memcpy, crc)
}

/// Median microseconds of `rounds` encode + validate + decode + validate cycles of `msg`.
fn codec_us(msg: &Message, rounds: usize) -> Result<f64, TransportError> {
    let ids = pepper_shared::protocol::KnownIds::new(1, 1);
    let mut v = Vec::with_capacity(rounds);
    for _ in 0..rounds {
        let t = Instant::now();
        msg.validate(&ids).map_err(TransportError::Invalid)?;
        let frame = wire::encode(black_box(msg)).map_err(TransportError::Wire)?;
        let back = wire::decode(black_box(&frame)).map_err(TransportError::Wire)?;
        back.validate(&ids).map_err(TransportError::Invalid)?;
        black_box(back);
        v.push(micros(t.elapsed()));
    }
    Ok(quantile(&sorted(v), 0.5))
}

/// Runs W3 as described in the module docs and returns the numbers (printing nothing).
pub fn bench_w3(opts: &W3Options) -> Result<W3Report, TransportError> {
    let (transport, iceoryx2) = open_transport(opts)?;
    let actor = transport.endpoint(Role::Actor(0))?;
    let mut learner = transport.endpoint(Role::Learner)?;
    let prefs_frame_bytes = wire::encode(&Message::Preferences(bench_prefs(opts, 0)))
        .map_err(TransportError::Wire)?
        .len();
    let history_frame_bytes = wire::encode(&Message::History(bench_history(
        opts,
        0,
        opts.history_steps,
    )))
    .map_err(TransportError::Wire)?
    .len();
    let snapshot_bytes: Arc<[u8]> = (0..opts.snapshot_bytes)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();

    let (learner_stamps, actor_stamps) = std::thread::scope(|s| {
        let actor_thread = s.spawn(|| actor_side(actor, opts));
        let learner_run = learner_side(learner.as_mut(), opts, &snapshot_bytes);
        let actor_result = actor_thread.join().unwrap_or_else(|_| {
            Err(TransportError::Timeout {
                waiting_for: "the actor thread (it panicked)".to_string(),
            })
        });
        (learner_run, actor_result)
    });
    drop(learner);
    if let Some(t) = iceoryx2 {
        t.remove_run_residue()?;
    }
    let (prefs_send, hist_recv, snap_send) = learner_stamps?;
    let (prefs_recv, hist_send, snap_recv) = actor_stamps?;

    let prefs_lat = one_way_us(&prefs_send, &prefs_recv, opts.warmup);
    let hist_lat = one_way_us(&hist_send, &hist_recv, opts.warmup);
    let snap_rounds: Vec<f64> = snap_send
        .iter()
        .zip(&snap_recv)
        .map(|(s, r)| mb_s(opts.snapshot_bytes, r.saturating_duration_since(*s)))
        .collect();
    let snapshot_first_mb_s = snap_rounds.first().copied().unwrap_or(f64::NAN);
    let snap_mb = sorted(snap_rounds);
    let (memcpy, crc) = memcpy_and_crc_mb_s(&snapshot_bytes, opts.snapshot_rounds.max(1));

    let codec_rounds = opts.round_trips.max(1);
    let prefs_codec_us = codec_us(&Message::Preferences(bench_prefs(opts, 1)), codec_rounds)?;
    let history_codec_us = codec_us(
        &Message::History(bench_history(opts, 1, opts.history_steps)),
        codec_rounds,
    )?;

    Ok(W3Report {
        prefs_codec_us,
        history_codec_us,
        transport: opts.transport,
        round_trips: opts.round_trips,
        prefs_frame_bytes,
        prefs_p50_us: quantile(&prefs_lat, 0.5),
        prefs_p99_us: quantile(&prefs_lat, 0.99),
        history_frame_bytes,
        history_p50_us: quantile(&hist_lat, 0.5),
        history_p99_us: quantile(&hist_lat, 0.99),
        snapshot_bytes: opts.snapshot_bytes,
        snapshot_mb_s: quantile(&snap_mb, 0.5),
        snapshot_first_mb_s,
        memcpy_mb_s: quantile(&memcpy, 0.5),
        checksum_mb_s: quantile(&crc, 0.5),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Test-sized W3 on both transports; prints the numbers (timings are not asserted).
    #[test]
    fn w3_quick_prints_numbers() {
        for transport in [W3Transport::InProcess, W3Transport::Iceoryx2] {
            let mut opts = W3Options::quick(
                transport,
                format!("w3-{}-{transport:?}", std::process::id()),
            );
            opts.round_trips = 100;
            opts.snapshot_rounds = 3;
            let report = bench_w3(&opts).unwrap();
            println!("{report}");
            assert_eq!(report.round_trips, 100);
            assert!(report.prefs_frame_bytes > 4 * 50 * 64);
            assert!(report.prefs_p50_us <= report.prefs_p99_us);
            assert!(report.snapshot_mb_s > 0.0 && report.memcpy_mb_s > 0.0);
        }
    }

    /// The full W3 workload (a few seconds); run with `--ignored --nocapture`.
    #[test]
    #[ignore = "benchmark"]
    fn w3_paper_scale() {
        for transport in [W3Transport::InProcess, W3Transport::Iceoryx2] {
            let opts = W3Options::paper_scale(
                transport,
                format!("w3p-{}-{transport:?}", std::process::id()),
            );
            println!("{}", bench_w3(&opts).unwrap());
        }
    }
}
