//! W5: ELBO updates per second at batch 16 x 50 on the FrozenLake paper-scale model
//! (V=50, K=64, Hd=Hh=E=200, ensemble 5 x 200, observation 5x16x16, 4 actions, 4 categories).

use burn::tensor::Device;
use criterion::{Criterion, criterion_group, criterion_main};
use pepper_learner::collect::{Replay, collect};
use pepper_learner::train::Trainer;
use pepper_shared::env::EnvConfig;
use pepper_shared::model::input_dims;
use pepper_shared::model::{ModelConfig, TrainConfig};

fn w5(c: &mut Criterion) {
    let env = EnvConfig {
        volatility_every: 5,
        random_start: Some(true),
        ..EnvConfig::default()
    };
    let dims = input_dims(&env, &ModelConfig::default()).expect("the default FrozenLake builds");
    let replay = Replay::new(collect(&env, 0, 0, 0, 40, 100).expect("collection"));
    let train = TrainConfig::default();
    let mut trainer = Trainer::new(&ModelConfig::default(), dims, &train, 0, &Device::flex())
        .expect("the paper-scale model builds");
    let mut group = c.benchmark_group("w5");
    group.sample_size(10);
    group.measurement_time(std::time::Duration::from_secs(30));
    group.bench_function("elbo_update_16x50_flex", |b| {
        b.iter(|| trainer.step(&replay).expect("an update"))
    });
    group.finish();
}

criterion_group!(benches, w5);
criterion_main!(benches);
