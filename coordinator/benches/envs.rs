//! W2 environments: FrozenLake 16x16 steps/s with the map replaced every step (K = 1), and
//! TileWorld frames/s at 32x32 (one step renders one frame).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use pepper_shared::env::{EnvConfig, EnvKind, Environment, FrozenLake, TileWorld};
use pepper_shared::rng::{Purpose, stream};
use rand::Rng;

fn frozen_lake_k1(c: &mut Criterion) {
    let cfg = EnvConfig {
        volatility_every: 1,
        ..EnvConfig::default()
    };
    let mut env = match FrozenLake::new(&cfg, 1, 0) {
        Ok(env) => env,
        Err(e) => panic!("W2 FrozenLake config: {e}"),
    };
    env.reset(0);
    let mut rng = stream(1, 0, 0, Purpose::Misc);
    let mut group = c.benchmark_group("w2_frozen_lake_16x16_k1");
    group.throughput(Throughput::Elements(1));
    group.bench_function("step", |b| {
        b.iter(|| {
            let s = env.step(rng.random_range(0..4));
            std::hint::black_box(s.category)
        })
    });
    group.finish();
}

fn tile_world_32(c: &mut Criterion) {
    let cfg = EnvConfig {
        kind: EnvKind::TileWorld,
        ..EnvConfig::default()
    };
    let mut env = match TileWorld::new(&cfg, 1, 0) {
        Ok(env) => env,
        Err(e) => panic!("W2 TileWorld config: {e}"),
    };
    env.reset(0);
    let mut rng = stream(1, 0, 0, Purpose::Misc);
    let mut group = c.benchmark_group("w2_tile_world_32x32");
    group.throughput(Throughput::Elements(1));
    group.bench_function("step_and_frame", |b| {
        b.iter(|| {
            let s = env.step(rng.random_range(0..3));
            std::hint::black_box(s.obs[0])
        })
    });
    group.bench_function("frame_only", |b| {
        b.iter(|| std::hint::black_box(env.frame()))
    });
    group.finish();
}

criterion_group!(benches, frozen_lake_k1, tile_world_32);
criterion_main!(benches);
