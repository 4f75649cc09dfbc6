//! Criterion benchmark of W1 (DESIGN section 11): one planner decision at FrozenLake paper scale
//! (N = 256, H = 15) with the fast inference and with the burn reference, per objective.
//!
//! `cargo bench -p pepper-coordinator --bench planner` (release profile). The same workload as a plain
//! function, with sgemm at the planner's shapes, is `pepper_coordinator::bench::planner::bench_w1`.

use burn::tensor::Device;
use criterion::{Criterion, criterion_group, criterion_main};
use pepper_coordinator::bench::planner as bench;
use pepper_shared::efe::{Objective, Planner, PlannerConfig, PrefSample};
use pepper_shared::infer::burn_ref::BurnModel;
use pepper_shared::infer::fast::FastModel;
use pepper_shared::infer::{Belief, Dims, Imagination};
use pepper_shared::rng::{Purpose, stream};

fn prefs(objective: Objective, dims: &Dims) -> PrefSample {
    match objective {
        Objective::Efe => PrefSample::None,
        Objective::Reward => PrefSample::reward_from_probs(&[0.1, 0.1, 0.7, 0.1]),
        Objective::State => PrefSample::state_from_probs(&vec![1.0 / 64.0; dims.stoch()]),
    }
}

fn decisions(c: &mut Criterion) {
    let Ok((rssm, cfg, _)) = bench::w1_model() else {
        eprintln!("W1 model could not be built");
        return;
    };
    let dims = Dims::of(&rssm.shape());
    let Ok(fast) = FastModel::from_rssm(&rssm, &cfg, dims) else {
        eprintln!("fast model could not be built");
        return;
    };
    let burn = BurnModel::new(rssm, Device::flex());
    let belief = Belief::initial(&dims);
    let mut group = c.benchmark_group("w1_decision");
    group.sample_size(10);
    for objective in [Objective::Efe, Objective::Reward, Objective::State] {
        let Ok(planner) = Planner::new(&PlannerConfig::default(), objective) else {
            continue;
        };
        let p = prefs(objective, &dims);
        let models: [(&str, &dyn Imagination); 2] = [("fast", &fast), ("burn", &burn)];
        for (name, model) in models {
            let mut rng = stream(0, 0, 0, Purpose::Planner);
            group.bench_function(format!("{name}/{}", objective.name()), |b| {
                b.iter(|| planner.plan(model, &belief, &p, &mut rng))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, decisions);
criterion_main!(benches);
