//! Criterion benchmarks of the hot paths under W3 (DESIGN section 11): encoding and decoding a
//! paper-scale preference broadcast (50 x 64 concentrations) and a 50-step episode history, and
//! receiving a paper-scale model snapshot (copy out of the sender's buffer plus CRC-32 of the
//! private copy, into a fresh buffer and into a recycled one) next to a plain memcpy and one
//! CRC-32 pass.
//!
//! `cargo bench -p pepper-coordinator --bench wire`. The end-to-end numbers over both transports are
//! `pepper bench --workload W3`.

use std::hint::black_box;
use std::sync::Arc;

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use pepper_shared::protocol::{
    EpisodeHistory, EpisodeSummary, Message, ModelSnapshot, PREF_KIND_STATE, Preferences,
    StepRecord,
};
use pepper_shared::wire;

/// Paper-scale FrozenLake snapshot size (the encoded 50 x 64 latent model), bytes.
const SNAPSHOT_BYTES: usize = 32_200_000;

fn prefs() -> Message {
    Message::Preferences(Preferences {
        agent: 0,
        version: 1,
        kind: PREF_KIND_STATE,
        rows: 50,
        cols: 64,
        concentrations: (0..50 * 64).map(|i| 1.0 + (i % 7) as f32 * 0.25).collect(),
    })
}

fn history() -> Message {
    let step = |t: usize| StepRecord {
        action: (t % 4) as u8,
        position: [(t % 16) as f32, (t / 16) as f32],
        category: (t % 4) as u8,
        map_changed: false,
        prior_sample: (0..50).map(|i| ((i * 7 + t) % 64) as u16).collect(),
        post_sample: (0..50).map(|i| ((i * 5 + t) % 64) as u16).collect(),
        prior_probs: None,
        colour_shares: None,
        efe: [0.1, 0.2, 0.3, 0.4],
    };
    Message::History(EpisodeHistory {
        agent: 0,
        episode: 1,
        actor: 0,
        steps: (0..50).map(step).collect(),
        summary: EpisodeSummary {
            task_reward: 0.0,
            decisions: 50,
            planning_ms: 1.0,
        },
    })
}

fn frames(c: &mut Criterion) {
    let mut group = c.benchmark_group("w3_frames");
    for (name, msg) in [("prefs_50x64", prefs()), ("history_50_steps", history())] {
        let frame = wire::encode(&msg).expect("encodes");
        group.throughput(Throughput::Bytes(frame.len() as u64));
        group.bench_function(format!("encode_{name}"), |b| {
            b.iter(|| black_box(wire::encode(black_box(&msg)).expect("encodes")))
        });
        group.bench_function(format!("decode_{name}"), |b| {
            b.iter(|| black_box(wire::decode(black_box(&frame)).expect("decodes")))
        });
    }
    group.finish();
}

fn snapshot(c: &mut Criterion) {
    let bytes: Arc<[u8]> = (0..SNAPSHOT_BYTES)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    let snap = ModelSnapshot {
        version: 1,
        bytes: Arc::clone(&bytes),
    };
    let header = wire::snapshot_header(&snap);
    let mut group = c.benchmark_group("w3_snapshot");
    group.sample_size(20);
    group.throughput(Throughput::Bytes(SNAPSHOT_BYTES as u64));
    let mut dst = vec![0u8; SNAPSHOT_BYTES];
    group.bench_function("memcpy", |b| {
        b.iter(|| {
            dst.copy_from_slice(black_box(&bytes));
            black_box(&mut dst);
        })
    });
    group.bench_function("crc32", |b| {
        b.iter(|| black_box(wire::checksum(black_box(&bytes))))
    });
    group.bench_function("open_fresh_buffer", |b| {
        b.iter_batched(
            || None,
            |mut spare| black_box(wire::open_snapshot_into(&header, &bytes, &mut spare)),
            BatchSize::PerIteration,
        )
    });
    let mut spare = None;
    group.bench_function("open_recycled_buffer", |b| {
        b.iter(|| {
            let s = wire::open_snapshot_into(&header, &bytes, &mut spare).expect("verifies");
            black_box(s.bytes.len())
        })
    });
    group.finish();
}

criterion_group!(benches, frames, snapshot);
criterion_main!(benches);
