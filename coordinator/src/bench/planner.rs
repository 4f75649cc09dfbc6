//! Benchmark W1 (DESIGN section 11): one planner decision at FrozenLake paper scale.
//!
//! `N = 256` candidates, `H = 15`, GRU 200, hidden 200, latents 50 x 64, observation 16x16x5,
//! 4 reward categories, ensemble 5 (hidden 200). Reported per objective and per model
//! ([`FastModel`] with each thread setting, [`BurnModel`] on Flex): milliseconds per decision and
//! imagined transitions per second (`N*H` per decision); and the machine's sgemm rate at the
//! matrix shapes of one imagined step, so the planner's matrix work can be put against it.
//!
//! [`bench_w1`] is a plain function (the `pepper bench` command calls it; `coordinator/benches/planner.rs` times the same decision under criterion);
//! [`bench_w1_beside`] times a second model's sizes (the shipped 16x16 model's, or
//! `--w1-model`'s) beside the paper's in alternating rounds, for the chosen-dims ratio;
//! timings are wall-clock, so they belong in reports, never in test assertions.

use std::time::Instant;

use burn::tensor::Device;

use pepper_shared::efe::{Objective, PlanError, Planner, PlannerConfig, PrefSample};
use pepper_shared::infer::burn_ref::BurnModel;
use pepper_shared::infer::fast::{FastError, FastModel};
use pepper_shared::infer::kernels::{Threads, matmul};
use pepper_shared::infer::{Belief, Dims, Imagination, Needs};
use pepper_shared::model::{AgentDecoder, EncoderKind, InputDims, ModelConfig, ModelError, Rssm};
use pepper_shared::rng::{Purpose, stream};

/// What W1 runs.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct W1Config {
    /// `N` (256).
    pub candidates: usize,
    /// `H` (15).
    pub horizon: usize,
    /// Timed decisions per objective with the fast model (after one warm-up decision).
    pub decisions: usize,
    /// Timed decisions per objective with the burn reference (after one warm-up decision).
    pub burn_decisions: usize,
    /// Thread settings of the fast model's `gemm`.
    pub threads: Vec<Threads>,
    /// Candidate-split thread counts above 1 ([`Planner::with_threads`]; `gemm` on one thread
    /// each), timed after the `threads` settings, labelled `split(n)`.
    pub split: Vec<usize>,
    /// Objectives timed.
    pub objectives: Vec<Objective>,
    /// Repetitions of each product when measuring sgemm.
    pub sgemm_reps: usize,
    /// The model's sizes (FrozenLake 16x16 observations): the paper's by default, or
    /// [`chosen_frozen_lake_model`].
    pub model: ModelConfig,
}

impl Default for W1Config {
    fn default() -> Self {
        Self {
            candidates: 256,
            horizon: 15,
            decisions: 5,
            burn_decisions: 2,
            threads: vec![Threads::One, Threads::Rayon(2)],
            split: vec![2],
            objectives: vec![Objective::Efe, Objective::Reward, Objective::State],
            sgemm_reps: 20,
            model: ModelConfig::default(),
        }
    }
}

/// Errors of the benchmark.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The model could not be built.
    #[error("model: {0}")]
    Model(#[from] ModelError),
    /// The fast model could not be built.
    #[error("fast model: {0}")]
    Fast(#[from] FastError),
    /// A decision failed.
    #[error("planner: {0}")]
    Plan(#[from] PlanError),
    /// The planner config is invalid.
    #[error("planner config: {0}")]
    Config(#[from] pepper_shared::config::ConfigError),
}

/// Timing of one (model, threads, objective).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct W1Timing {
    /// `fast` or `burn`.
    pub model: String,
    /// Thread setting of the products (`one`, `rayon(2)`; burn: its own), or `split(n)`: the
    /// candidates split over `n` threads.
    pub threads: String,
    /// The objective.
    pub objective: Objective,
    /// Timed decisions.
    pub decisions: usize,
    /// Mean wall time of a decision, milliseconds.
    pub ms_per_decision: f64,
    /// Imagined transitions per second (`N*H / decision time`).
    pub transitions_per_s: f64,
    /// Matrix-product rate of the decision: the fast model's product flops for this objective's
    /// outputs over the decision's wall time (for burn, the same flops: the work it saves nothing
    /// of, so its own one-hot products are not counted).
    pub matmul_gflops: f64,
    /// sgemm rate at the shapes of one imagined step (every output), measured interleaved with
    /// these decisions (one step's products after each decision), so that machine load moves
    /// both; `matmul_gflops / sgemm_step_gflops` is the decision's share of the matmul peak.
    pub sgemm_step_gflops: f64,
}

/// sgemm rate at one product shape `[m, k] x [k, n]`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SgemmShape {
    /// Rows of the product.
    pub m: usize,
    /// Columns of the product.
    pub n: usize,
    /// Inner size.
    pub k: usize,
    /// GFLOP/s (`2 m n k` per product).
    pub gflops: f64,
}

/// sgemm at the planner's shapes with one thread setting.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SgemmReport {
    /// Thread setting.
    pub threads: String,
    /// Each product of one imagined step.
    pub shapes: Vec<SgemmShape>,
    /// All of one step's products together: total flops over total time.
    pub step_gflops: f64,
    /// Time of one step's products alone, milliseconds.
    pub step_ms: f64,
    /// A large square product (1024^3), for the machine's peak.
    pub square_gflops: f64,
}

/// The W1 results.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct W1Report {
    /// What was run.
    pub config: W1Config,
    /// The planner's sizes.
    pub dims: Dims,
    /// Matrix-product flops of one imagined step for `N` rollouts with every output.
    pub step_flops: f64,
    /// Every timing.
    pub timings: Vec<W1Timing>,
    /// sgemm at the planner's shapes, per thread setting.
    pub sgemm: Vec<SgemmReport>,
}

impl W1Report {
    /// Fast-over-burn speed-up of each objective for each fast thread setting:
    /// `(objective, threads, burn ms / fast ms)`.
    pub fn speedups(&self) -> Vec<(Objective, String, f64)> {
        let mut out = Vec::new();
        for f in self.timings.iter().filter(|t| t.model == "fast") {
            if let Some(b) = self
                .timings
                .iter()
                .find(|t| t.model == "burn" && t.objective == f.objective)
            {
                out.push((
                    f.objective,
                    f.threads.clone(),
                    b.ms_per_decision / f.ms_per_decision,
                ));
            }
        }
        out
    }

    /// A plain-text table of the results.
    pub fn table(&self) -> String {
        let mut s = format!(
            "W1: N={} H={} V={} K={} Hd={} O={} C={} M={}; matmul {:.1} MFLOP per step\n",
            self.config.candidates,
            self.config.horizon,
            self.dims.latent_vars,
            self.dims.latent_classes,
            self.dims.deter,
            self.dims.obs_len,
            self.dims.reward_cats,
            self.dims.ensemble,
            self.step_flops / 1e6
        );
        s.push_str("model  threads   objective  ms/decision  transitions/s  matmul GFLOP/s\n");
        for t in &self.timings {
            s.push_str(&format!(
                "{:<6} {:<9} {:<10} {:>11.1} {:>14.0} {:>15.1}\n",
                t.model,
                t.threads,
                t.objective.name(),
                t.ms_per_decision,
                t.transitions_per_s,
                t.matmul_gflops
            ));
        }
        for g in &self.sgemm {
            s.push_str(&format!(
                "sgemm {}: step shapes {:.1} GFLOP/s ({:.2} ms per step), 1024^3 {:.1} GFLOP/s\n",
                g.threads, g.step_gflops, g.step_ms, g.square_gflops
            ));
        }
        for (obj, th, x) in self.speedups() {
            s.push_str(&format!(
                "speed-up fast({th}) / burn, {}: {x:.1}x\n",
                obj.name()
            ));
        }
        s
    }
}

fn threads_name(t: Threads) -> String {
    match t {
        Threads::One => "one".into(),
        Threads::Rayon(n) => format!("rayon({n})"),
    }
}

/// The paper-scale FrozenLake model of W1 (seeded initial weights).
pub fn w1_model() -> Result<(Rssm, ModelConfig, InputDims), BenchError> {
    w1_model_of(&ModelConfig::default())
}

/// The world model of the shipped 16x16 FrozenLake configs (`configs/frozenlake-long-term.toml`,
/// `[model]`; a test keeps the two equal): smaller than the paper's, chosen for learnability
/// on a CPU and for planning cost.
pub fn chosen_frozen_lake_model() -> ModelConfig {
    ModelConfig {
        latent_vars: 576,
        latent_classes: 4,
        deter: 256,
        hidden: 128,
        embed: 128,
        ensemble: 5,
        ensemble_hidden: 64,
        encoder: None,
        standardise: true,
        local_channels: None,
        skips: true,
        prior_copy: None,
        map_vars: Some(512),
        map_decoder: true,
        map_keep: true,
        change_input: false,
        plane_reward: true,
        agent_decoder: AgentDecoder::MapDetached,
        dynamics_without_map: true,
        posterior_without_h: true,
        agent_plane_posterior: false,
        imagine_modes: true,
        map_prior_bias: true,
        posterior_modes: false,
        imagine_reencode: true,
        image_gaussian_sd: None,
        pose_grid: None,
    }
}

/// A W1 model of the sizes `cfg` on FrozenLake's 16x16 planes (seeded initial weights).
pub fn w1_model_of(cfg: &ModelConfig) -> Result<(Rssm, ModelConfig, InputDims), BenchError> {
    let cfg = cfg.clone();
    let input = InputDims {
        obs_shape: [5, 16, 16],
        num_actions: 4,
        reward_cats: 4,
        encoder: EncoderKind::Mlp,
    };
    let rssm = Rssm::with_seed(&cfg, input, &Device::flex(), 1)?;
    Ok((rssm, cfg, input))
}

/// A belief after a few filtered random observations, and preference samples for each kind.
fn setup(model: &dyn Imagination) -> (Belief, PrefSample, PrefSample) {
    use rand::Rng;
    let d = model.dims();
    let mut rng = stream(0, 0, 0, Purpose::Misc);
    let mut belief = Belief::initial(&d);
    for t in 0..3 {
        let obs: Vec<f32> = (0..d.obs_len)
            .map(|_| f32::from(rng.random_bool(0.2)))
            .collect();
        model.observe(&mut belief, (t > 0).then_some(t % 4), &obs, &mut rng);
    }
    let c: Vec<f32> = vec![0.1, 0.1, 0.7, 0.1];
    let dd: Vec<f32> = (0..d.stoch())
        .map(|i| {
            if i % d.latent_classes == 3 {
                0.5
            } else {
                0.5 / 63.0
            }
        })
        .collect();
    (
        belief,
        PrefSample::reward_from_probs(&c),
        PrefSample::state_from_probs(&dd),
    )
}

/// Wall time of one decision, seconds.
fn time_decision(
    planner: &Planner,
    model: &dyn Imagination,
    belief: &Belief,
    prefs: &PrefSample,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Result<f64, BenchError> {
    let start = Instant::now();
    std::hint::black_box(planner.plan(model, belief, prefs, rng)?);
    Ok(start.elapsed().as_secs_f64())
}

/// One product `[m, k] x [k, n] -> [m, n]` with its operands.
struct Product {
    m: usize,
    n: usize,
    k: usize,
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
}

/// Operands of one imagined step's products, allocated once.
struct StepProducts {
    ops: Vec<Product>,
}

impl StepProducts {
    fn new(shapes: &[(usize, usize, usize)]) -> Self {
        let ops = shapes
            .iter()
            .map(|&(m, n, k)| {
                let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
                let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
                Product {
                    m,
                    n,
                    k,
                    a,
                    b,
                    c: vec![0.0f32; m * n],
                }
            })
            .collect();
        Self { ops }
    }

    /// Runs every product once; returns the wall time, seconds.
    fn run(&mut self, t: Threads) -> f64 {
        let start = Instant::now();
        for p in &mut self.ops {
            let (m, n, k) = (p.m, p.n, p.k);
            matmul(t, m, n, k, &mut p.c, n, false, &p.a, k, &p.b, n);
            std::hint::black_box(&mut p.c);
        }
        start.elapsed().as_secs_f64()
    }
}

/// sgemm GFLOP/s of `[m, k] x [k, n]` over `reps` products.
fn sgemm_rate(t: Threads, m: usize, n: usize, k: usize, reps: usize) -> (f64, f64) {
    let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
    let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
    let mut c = vec![0.0f32; m * n];
    matmul(t, m, n, k, &mut c, n, false, &a, k, &b, n);
    let start = Instant::now();
    for _ in 0..reps.max(1) {
        matmul(t, m, n, k, &mut c, n, false, &a, k, &b, n);
        std::hint::black_box(&mut c);
    }
    let secs = start.elapsed().as_secs_f64() / reps.max(1) as f64;
    (2.0 * (m * n * k) as f64 / secs / 1e9, secs)
}

/// Flops of the products `(m, n, k)`: `2 m n k` each.
fn flops_of(shapes: &[(usize, usize, usize)]) -> f64 {
    shapes
        .iter()
        .map(|&(m, n, k)| 2.0 * (m * n * k) as f64)
        .sum()
}

/// The timed decisions of one model at one thread setting, and the sgemm passes interleaved
/// with them.
struct Measured {
    decisions: usize,
    ms_per_decision: f64,
    sgemm_step_gflops: f64,
}

/// What the timed rounds of W1 share: the config, both models, the belief planned from and the
/// operands of one imagined step's products.
struct W1Bench<'a> {
    cfg: &'a W1Config,
    fast: &'a FastModel,
    burn: &'a BurnModel,
    belief: &'a Belief,
    /// Flops of one imagined step's products (every output).
    step_flops: f64,
    products: StepProducts,
}

impl W1Bench<'_> {
    /// The row of one model's timings; `flops` are the fast model's product flops of one step
    /// for the objective's outputs.
    fn timing(
        &self,
        model: &str,
        threads: String,
        objective: Objective,
        m: Measured,
        flops: f64,
    ) -> W1Timing {
        let (cfg, ms) = (self.cfg, m.ms_per_decision);
        let transitions = (cfg.candidates * cfg.horizon) as f64;
        W1Timing {
            model: model.into(),
            threads,
            objective,
            decisions: m.decisions,
            ms_per_decision: ms,
            transitions_per_s: transitions / (ms / 1e3),
            matmul_gflops: flops * cfg.horizon as f64 / (ms / 1e3) / 1e9,
            sgemm_step_gflops: m.sgemm_step_gflops,
        }
    }

    /// Times `planner`'s decisions with `prefs` on the fast model using `t` threads, and on burn
    /// too if `with_burn`; `obj_flops` as in [`W1Bench::timing`].
    ///
    /// Decisions of the fast model, of burn and sgemm passes alternate, one of each per round,
    /// so that a change of machine load between them moves every side of the ratios alike.
    fn time_threads(
        &mut self,
        planner: &Planner,
        prefs: &PrefSample,
        obj_flops: f64,
        t: Threads,
        with_burn: bool,
    ) -> Result<Vec<W1Timing>, BenchError> {
        let cfg = self.cfg;
        let (belief, burn) = (self.belief, self.burn);
        let model = self.fast.clone().with_threads(t);
        let label = if planner.threads > 1 {
            format!("split({})", planner.threads)
        } else {
            threads_name(t)
        };
        let mut rng_fast = stream(1, 0, 0, Purpose::Planner);
        let mut rng_burn = stream(1, 0, 0, Purpose::Planner);
        // Warm-up: one of each.
        time_decision(planner, &model, belief, prefs, &mut rng_fast)?;
        if with_burn {
            time_decision(planner, burn, belief, prefs, &mut rng_burn)?;
        }
        self.products.run(t);
        let rounds = cfg
            .decisions
            .max(if with_burn { cfg.burn_decisions } else { 0 });
        let (mut fast_s, mut burn_s, mut sg_s, mut sg_n) = (0.0, 0.0, 0.0, 0usize);
        let (mut burn_sg_s, mut burn_sg_n) = (0.0, 0usize);
        for round in 0..rounds.max(1) {
            let mut sg = || {
                let mut s = 0.0;
                for _ in 0..cfg.horizon.max(1) {
                    s += self.products.run(t);
                }
                (s, cfg.horizon.max(1))
            };
            if round < cfg.decisions.max(1) {
                fast_s += time_decision(planner, &model, belief, prefs, &mut rng_fast)?;
            }
            let (s, n) = sg();
            sg_s += s;
            sg_n += n;
            if with_burn && round < cfg.burn_decisions {
                burn_s += time_decision(planner, burn, belief, prefs, &mut rng_burn)?;
                burn_sg_s += s;
                burn_sg_n += n;
            }
        }
        let sg_rate = |secs: f64, n: usize| self.step_flops * n as f64 / secs.max(1e-12) / 1e9;
        let fast_n = cfg.decisions.max(1);
        let objective = planner.objective;
        let fast = Measured {
            decisions: fast_n,
            ms_per_decision: fast_s * 1e3 / fast_n as f64,
            sgemm_step_gflops: sg_rate(sg_s, sg_n),
        };
        let mut timings = vec![self.timing("fast", label, objective, fast, obj_flops)];
        if with_burn {
            let burn = Measured {
                decisions: cfg.burn_decisions,
                ms_per_decision: burn_s * 1e3 / cfg.burn_decisions as f64,
                sgemm_step_gflops: sg_rate(burn_sg_s, burn_sg_n),
            };
            timings.push(self.timing("burn", "burn".into(), objective, burn, obj_flops));
        }
        Ok(timings)
    }
}

/// The sgemm rates at the products `shapes` of one imagined step (`step_flops` in all) and of a
/// 1024-cube, per thread setting of `cfg`.
fn sgemm_reports(
    cfg: &W1Config,
    shapes: &[(usize, usize, usize)],
    step_flops: f64,
) -> Vec<SgemmReport> {
    let mut sgemm = Vec::new();
    for &t in &cfg.threads {
        let mut rows = Vec::new();
        let mut secs = 0.0;
        for &(m, n, k) in shapes {
            let (gflops, s) = sgemm_rate(t, m, n, k, cfg.sgemm_reps);
            secs += s;
            rows.push(SgemmShape { m, n, k, gflops });
        }
        let (square, _) = sgemm_rate(t, 1024, 1024, 1024, 3);
        sgemm.push(SgemmReport {
            threads: threads_name(t),
            shapes: rows,
            step_gflops: step_flops / secs / 1e9,
            step_ms: secs * 1e3,
            square_gflops: square,
        });
    }
    sgemm
}

/// The seeded model of `m`'s sizes (FrozenLake 16x16 inputs) and its fast inference.
fn fast_w1_model(m: &ModelConfig) -> Result<(Rssm, FastModel), BenchError> {
    let (rssm, mcfg, _) = w1_model_of(m)?;
    let dims = Dims::of(&rssm.shape());
    let fast = FastModel::from_rssm(&rssm, &mcfg, dims)?;
    Ok((rssm, fast))
}

/// The planner of W1: `cfg`'s candidates and horizon, the rest default.
fn planner_config(cfg: &W1Config) -> PlannerConfig {
    PlannerConfig {
        candidates: cfg.candidates,
        horizon: cfg.horizon,
        ..PlannerConfig::default()
    }
}

/// The preference sample an `objective`'s decision plans with ([`setup`]'s samples).
fn prefs_for(objective: Objective, reward: &PrefSample, state: &PrefSample) -> PrefSample {
    match objective {
        Objective::Efe => PrefSample::None,
        Objective::Reward => reward.clone(),
        Objective::State => state.clone(),
    }
}

/// Runs W1 and returns the report (takes tens of seconds at the default settings).
pub fn bench_w1(cfg: &W1Config) -> Result<W1Report, BenchError> {
    let (rssm, fast) = fast_w1_model(&cfg.model)?;
    let dims = fast.dims();
    let shapes = fast.step_matmul_shapes(cfg.candidates, Needs::default());
    let step_flops = flops_of(&shapes);
    let burn = BurnModel::new(rssm, Device::flex());
    let (belief, reward_prefs, state_prefs) = setup(&fast);
    let pcfg = planner_config(cfg);
    let mut bench = W1Bench {
        cfg,
        fast: &fast,
        burn: &burn,
        belief: &belief,
        step_flops,
        products: StepProducts::new(&shapes),
    };
    let mut timings = Vec::new();
    for &objective in &cfg.objectives {
        let planner = Planner::new(&pcfg, objective)?;
        let obj_flops = flops_of(&fast.step_matmul_shapes(cfg.candidates, planner.needs()));
        let prefs = prefs_for(objective, &reward_prefs, &state_prefs);
        for (ti, &t) in cfg.threads.iter().enumerate() {
            let with_burn = ti == 0 && cfg.burn_decisions > 0;
            timings.extend(bench.time_threads(&planner, &prefs, obj_flops, t, with_burn)?);
        }
        for &n in cfg.split.iter().filter(|&&n| n > 1) {
            let split = planner.clone().with_threads(n);
            timings.extend(bench.time_threads(&split, &prefs, obj_flops, Threads::One, false)?);
        }
    }
    Ok(W1Report {
        config: cfg.clone(),
        dims,
        step_flops,
        timings,
        sgemm: sgemm_reports(cfg, &shapes, step_flops),
    })
}

/// One objective's decision time at a second model's sizes beside the paper dims
/// ([`bench_w1_beside`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct W1Beside {
    /// The objective.
    pub objective: Objective,
    /// Timed rounds (one decision of each model per round).
    pub rounds: usize,
    /// Mean wall time of a decision at the paper dims, milliseconds.
    pub paper_ms: f64,
    /// Mean wall time of a decision at the chosen dims, milliseconds.
    pub chosen_ms: f64,
    /// `100 * chosen_ms / paper_ms` (the ratio of the summed times).
    pub ratio_pct: f64,
    /// Smallest per-round ratio, percent.
    pub round_ratio_min_pct: f64,
    /// Largest per-round ratio, percent.
    pub round_ratio_max_pct: f64,
}

/// Times the fast planner at `cfg.model`'s sizes (the paper's by default) and at `chosen`'s in
/// alternating rounds: one decision of each per round, the order swapped every round, after
/// one warm-up decision of each. A change of machine speed between the two (other work, a
/// slower spell of a shared host) then moves both sides of the ratio alike, which two
/// separate blocks of decisions do not. One thread; `cfg.decisions` rounds per objective.
pub fn bench_w1_beside(cfg: &W1Config, chosen: &ModelConfig) -> Result<Vec<W1Beside>, BenchError> {
    let build = |m: &ModelConfig| -> Result<_, BenchError> {
        let fast = fast_w1_model(m)?.1.with_threads(Threads::One);
        let (belief, reward, state) = setup(&fast);
        Ok((fast, belief, reward, state))
    };
    let sides = [build(&cfg.model)?, build(chosen)?];
    let pcfg = planner_config(cfg);
    let mut out = Vec::new();
    for &objective in &cfg.objectives {
        let planner = Planner::new(&pcfg, objective)?;
        let prefs = sides
            .each_ref()
            .map(|(_, _, reward, state)| prefs_for(objective, reward, state));
        let mut rngs = [
            stream(1, 0, 0, Purpose::Planner),
            stream(1, 0, 0, Purpose::Planner),
        ];
        let mut time = |i: usize| {
            let (model, belief, ..) = &sides[i];
            time_decision(&planner, model, belief, &prefs[i], &mut rngs[i])
        };
        time(0)?;
        time(1)?;
        let rounds = cfg.decisions.max(1);
        let (mut sum, mut lo, mut hi) = ([0.0f64; 2], f64::INFINITY, 0.0f64);
        for round in 0..rounds {
            let order = if round % 2 == 0 { [0, 1] } else { [1, 0] };
            let mut s = [0.0; 2];
            for i in order {
                s[i] = time(i)?;
                sum[i] += s[i];
            }
            let r = 100.0 * s[1] / s[0].max(1e-12);
            lo = lo.min(r);
            hi = hi.max(r);
        }
        let per = |x: f64| x * 1e3 / rounds as f64;
        out.push(W1Beside {
            objective,
            rounds,
            paper_ms: per(sum[0]),
            chosen_ms: per(sum[1]),
            ratio_pct: 100.0 * sum[1] / sum[0].max(1e-12),
            round_ratio_min_pct: lo,
            round_ratio_max_pct: hi,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// W1 at full size; run by hand:
    /// `cargo test -p pepper-coordinator --lib -- --ignored --nocapture bench::planner::tests::w1`.
    #[test]
    #[ignore]
    fn w1() {
        let report = bench_w1(&W1Config::default()).unwrap();
        println!("{}", report.table());
        println!("{}", serde_json::to_string_pretty(&report).unwrap());
    }

    /// The fast model only, one thread (for profiling by hand).
    #[test]
    #[ignore]
    fn w1_fast() {
        let cfg = W1Config {
            burn_decisions: 0,
            threads: vec![Threads::One],
            sgemm_reps: 5,
            ..W1Config::default()
        };
        println!("{}", bench_w1(&cfg).unwrap().table());
    }

    /// The burn reference only (for profiling by hand).
    #[test]
    #[ignore]
    fn w1_burn() {
        let cfg = W1Config {
            threads: vec![],
            objectives: vec![Objective::Efe],
            ..W1Config::default()
        };
        println!("{}", bench_w1(&cfg).unwrap().table());
    }

    #[test]
    fn a_paper_scale_decision_is_the_same_on_one_and_two_threads() {
        let (rssm, mcfg, _) = w1_model().unwrap();
        let dims = Dims::of(&rssm.shape());
        let fast = FastModel::from_rssm(&rssm, &mcfg, dims).unwrap();
        let (belief, reward_prefs, state_prefs) = setup(&fast);
        let pcfg = PlannerConfig {
            candidates: 12,
            horizon: 3,
            ..PlannerConfig::default()
        };
        for (objective, prefs) in [
            (Objective::Efe, PrefSample::None),
            (Objective::Reward, reward_prefs),
            (Objective::State, state_prefs),
        ] {
            let p = Planner::new(&pcfg, objective).unwrap();
            let plan = |threads: usize| {
                let mut rng = stream(1, 0, 0, Purpose::Planner);
                let d = p
                    .clone()
                    .with_threads(threads)
                    .plan(&fast, &belief, &prefs, &mut rng)
                    .unwrap();
                (d, rng.get_word_pos())
            };
            assert_eq!(p.clone().with_threads(2).blocks(fast.separable()).len(), 2);
            assert_eq!(plan(1), plan(2), "{objective:?}");
        }
    }

    #[test]
    fn w1_runs_at_tiny_settings() {
        let cfg = W1Config {
            candidates: 4,
            horizon: 2,
            decisions: 1,
            burn_decisions: 1,
            threads: vec![Threads::One],
            split: vec![2],
            objectives: vec![Objective::State],
            sgemm_reps: 1,
            model: ModelConfig::default(),
        };
        let r = bench_w1(&cfg).unwrap();
        assert_eq!(r.timings.len(), 3);
        assert_eq!(r.timings[2].threads, "split(2)");
        assert_eq!(r.sgemm.len(), 1);
        assert_eq!(r.sgemm[0].shapes.len(), 11 + 2 * 5);
        assert!(r.step_flops > 0.0);
        assert!(r.table().contains("state"));
        // The chosen dims: the skips and the keep gate add four products (no local
        // detectors; the map's posterior and the tile planes' share of the encoder are
        // memoised).
        let chosen = bench_w1(&W1Config {
            model: chosen_frozen_lake_model(),
            ..cfg
        })
        .unwrap();
        assert_eq!(chosen.sgemm[0].shapes.len(), 11 + 4 + 2 * 5);
        assert!(chosen.step_flops < r.step_flops);
    }

    #[test]
    fn w1_beside_times_both_models_per_objective() {
        let cfg = W1Config {
            candidates: 8,
            horizon: 3,
            decisions: 2,
            objectives: vec![Objective::Efe, Objective::State],
            ..W1Config::default()
        };
        let rows = bench_w1_beside(&cfg, &chosen_frozen_lake_model()).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].objective, Objective::Efe);
        assert_eq!(rows[1].objective, Objective::State);
        for r in &rows {
            assert_eq!(r.rounds, 2);
            assert!(r.paper_ms > 0.0 && r.chosen_ms > 0.0);
            let ratio = 100.0 * r.chosen_ms / r.paper_ms;
            assert!((r.ratio_pct - ratio).abs() < 1e-9 * ratio.max(1.0));
            assert!(r.round_ratio_min_pct <= r.round_ratio_max_pct);
        }
    }
}
