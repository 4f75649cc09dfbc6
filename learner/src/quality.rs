//! The world model's quality report on held-out episodes (never trained on), with figures.
//!
//! For a set of equally long episodes the model filters every observation with the real
//! actions (`h_t = gru(img_in(s_{t-1}, a_{t-1}), h_{t-1})`, `s_t ~ q(s | h_t, o_t)`) and reports:
//! - posterior reward accuracy: `argmax q(r | h_t, s_t) == r_t`, `s_t` the posterior sample;
//! - 1-step prior reward accuracy: the same with `s_t ~ p(s | h_t)` (h_t has not seen o_t), and
//!   with the prior's mode per variable;
//! - open-loop accuracy after k = 1..=H imagined steps from a filtered state at t0, with the
//!   real actions and prior samples, `argmax q(r | h, s) == r_{t0+k}`;
//! - image log-likelihood `sum_o ln Bernoulli(o | dec(h_t, s_t))` per step and per-value accuracy
//!   (`p > 0.5` iff `o > 0.5`);
//! - FrozenLake: the agent cell read off the reconstruction (argmax of the agent plane) equals
//!   the true cell, from the posterior and after k open-loop steps.
//!
//! Each on static-map episodes (volatility 0, fixed start, each episode its own base map) and on
//! volatile ones (the training volatility, random starts).

use std::path::{Path, PathBuf};

use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor, TensorData};
use pepper_shared::env::render::RgbImage;
use pepper_shared::env::tile_world::ViewMemory;
use pepper_shared::env::{EnvConfig, EnvError, EnvKind, Environment, TileWorld};
use pepper_shared::infer::map_change;
use pepper_shared::model::Rssm;
use pepper_shared::model::loss::{one_hot, sample_with_modes, tensor_values};
use pepper_shared::rng::{self, Purpose};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::collect::{self, Episode};
use crate::train::{EVAL_STATIC_AGENT, EVAL_VOLATILE_AGENT, TrainInputs};

/// FrozenLake observation plane of the agent.
pub const AGENT_PLANE: usize = 4;

/// Targets of the FrozenLake paper configuration, on static-map episodes.
pub const TARGET_POSTERIOR_REWARD: f64 = 0.98;
/// TileWorld: posterior reward-accuracy target on static maps.
pub const TARGET_POSTERIOR_REWARD_TILE_WORLD: f64 = 0.95;
/// TileWorld: on volatile maps the posterior reward target is this far below the setting's
/// memory bound ([`memory_bounds`]; random starts and map changes leave about a quarter of the
/// tiles under the agent never in view, so 0.95 cannot be reached there).
pub const TILE_WORLD_VOLATILE_MARGIN: f64 = 0.05;
/// 1-step prior reward-accuracy target.
pub const TARGET_PRIOR_REWARD: f64 = 0.95;
/// Agent-position accuracy target.
pub const TARGET_POSITION: f64 = 0.95;
/// FrozenLake: 1-step prior reward-accuracy target on volatile maps (a map change makes the
/// next tile unpredictable, which bounds it at about 0.96).
pub const TARGET_VOLATILE_PRIOR_REWARD: f64 = 0.90;
/// Open-loop reward-accuracy target after the full horizon on static maps: FrozenLake.
pub const TARGET_OPEN_LOOP_FROZEN_LAKE: f64 = 0.90;
/// Open-loop reward-accuracy target after the full horizon on static maps: TileWorld.
pub const TARGET_OPEN_LOOP_TILE_WORLD: f64 = 0.85;

/// Why the report failed.
#[derive(Debug, thiserror::Error)]
pub enum QualityError {
    /// Episodes could not be collected.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// A figure could not be written.
    #[error("figure {path}: {message}")]
    Figure {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// Episodes are unusable (empty, unequal lengths, shorter than the open-loop span).
    #[error("bad evaluation episodes: {0}")]
    Episodes(String),
}

/// Quality numbers of one setting.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SettingQuality {
    /// `static` or `volatile`.
    pub setting: String,
    /// Map-change period of the episodes (0 = static).
    pub volatility_every: u32,
    /// Episodes evaluated.
    pub episodes: usize,
    /// Observations per episode.
    pub steps_per_episode: usize,
    /// Reward-category accuracy from the posterior.
    pub posterior_reward_acc: f64,
    /// Reward-category accuracy of 1-step prior predictions (`s_t ~ p(s | h_t)` sampled).
    pub prior_1step_reward_acc: f64,
    /// The same with the prior's mode (`argmax_k p(s_v = k | h_t)` per variable) for `s_t`.
    pub prior_1step_mode_reward_acc: f64,
    /// Open-loop reward accuracy after k = 1..=H imagined steps (index k-1).
    pub open_loop_reward_acc: Vec<f64>,
    /// Open-loop reward accuracy after H steps (the last of `open_loop_reward_acc`).
    pub open_loop_final_reward_acc: f64,
    /// Image log-likelihood per observation (nats, summed over its values).
    pub image_log_lik: f64,
    /// Fraction of observation values reconstructed on the right side of 0.5.
    pub pixel_acc: f64,
    /// FrozenLake: agent cell read off the posterior reconstruction.
    pub position_acc: Option<f64>,
    /// FrozenLake: agent cell read off the open-loop reconstruction after k steps (index k-1).
    pub open_loop_position_acc: Option<Vec<f64>>,
    /// Mean KL(posterior || prior) per step (nats).
    pub kl: f64,
    /// Open-loop roll-outs evaluated.
    pub rollouts: usize,
    /// Share of the most frequent reward category among the evaluated observations: the
    /// accuracy of always naming it (the baseline of every reward accuracy).
    #[serde(default)]
    pub reward_base_rate: f64,
    /// Posterior reward-category confusion counts, `[true category][predicted category]`.
    #[serde(default)]
    pub reward_confusion: Vec<Vec<usize>>,
    /// Share of 1-step prior predictions made across a map change (the next map cannot be
    /// predicted there, so `1 - share` bounds what the map part of a prediction can reach).
    #[serde(default)]
    pub map_change_share: f64,
    /// FrozenLake: share of the most frequent true agent cell (the start cell in static
    /// episodes): the position accuracy of always naming that cell. TileWorld: the same for
    /// the agent's tile, the baseline of its position probe.
    #[serde(default)]
    pub position_baseline: Option<f64>,
    /// Held-out accuracy of a linear probe (softmax regression) of the agent's cell (FrozenLake)
    /// or tile (TileWorld, `floor(z) * cols + floor(x)`) from `(h_t, s_t)`, fitted on the first
    /// half of the episodes and tested on the second (chance `1 / cells`; beside it
    /// `position_baseline`).
    #[serde(default)]
    pub position_probe_acc: Option<f64>,
    /// The same probe from `h_t` alone, the recurrent state before `o_t` is seen:
    /// how much of the agent's current cell the dynamics carry (chance `1 / cells`). Where the
    /// posterior places the agent and this stays near chance, the prior has nothing to place it
    /// from.
    #[serde(default)]
    pub position_probe_h_acc: Option<f64>,
    /// FrozenLake: per-value accuracy of the tile planes (all planes but the agent's) of the
    /// posterior reconstruction.
    #[serde(default)]
    pub tile_plane_acc: Option<f64>,
    /// FrozenLake: the tile-plane accuracy of naming each plane's most frequent value.
    #[serde(default)]
    pub tile_plane_base_rate: Option<f64>,
    /// FrozenLake: 1-step prior reward-category accuracy read off the decoder instead of the
    /// reward head: the tile plane that is most probable at the decoded agent cell of
    /// `dec(h_t, s_t)`, `s_t ~ p(s | h_t)`. Beside `prior_1step_reward_acc` it tells whether
    /// the prior sample holds the next tile and the reward head fails to read it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior_1step_decoded_reward_acc: Option<f64>,
    /// FrozenLake: tile-plane accuracy of `dec(h_t, 0)`, the recurrent state alone with the
    /// latent sample replaced by zeros: how much of the map `h` itself carries (beside
    /// `tile_plane_base_rate`; meaningful for models trained with `train.deter_image_scale`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deter_tile_plane_acc: Option<f64>,
    /// FrozenLake: tile-plane accuracy of the open-loop reconstruction after k = 1..=H
    /// imagined steps (index k-1): whether the imagined state still holds the map.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_loop_tile_plane_acc: Option<Vec<f64>>,
    /// FrozenLake: open-loop reward-category accuracy after k steps read off the decoder (the
    /// most probable tile plane at the decoded agent cell) instead of the reward head.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_loop_decoded_reward_acc: Option<Vec<f64>>,
    /// Open-loop reward-category accuracy after k steps when every imagined latent is the
    /// prior's most probable class per variable instead of a draw (a diagnostic: the planner
    /// draws): beside `open_loop_reward_acc` it tells how much the draws' noise costs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_loop_mode_reward_acc: Option<Vec<f64>>,
    /// Mean number of latent variables (of `model.latent_vars`) whose most probable posterior
    /// class changes from one step to the next: on static maps, what the agent's move alone
    /// changes in the code (a latent that keeps the map where it is changes few).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub posterior_class_changes: Option<f64>,
    /// With `model.map_keep`: the mean keep gate `g` of the map variables over the filtered
    /// steps after the first (how often the prior expects a map variable to keep its class).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keep_gate_mean: Option<f64>,
    /// TileWorld: the posterior reward accuracy an observer reaches that knows its pose and
    /// remembers every frame ([`memory_bounds`]): a frame shows the tile under the agent only
    /// from near its edge, so a tile never in view is unknowable and the most frequent
    /// category is named for it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub memory_bound_posterior: Option<f64>,
    /// TileWorld: the same bound for the 1-step prior (frames before the step only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub memory_bound_prior_1step: Option<f64>,
    /// TileWorld: the same bound for the open loop after the horizon (frames up to its start).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub memory_bound_open_loop: Option<f64>,
    /// TileWorld: the posterior memory bound of an observer whose idea of its position is off
    /// by isotropic Gaussian noise of `sd` tiles ([`MemoryBounds::pose_noise`]): how precisely
    /// a model has to know where it stands to reach a given accuracy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub memory_bound_posterior_pose_noise: Option<Vec<PoseNoiseBound>>,
    /// Share of the most frequent category among the open loop's targets after the horizon:
    /// the accuracy of always naming it there (`reward_base_rate` counts every step).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_loop_base_rate: Option<f64>,
    /// TileWorld: the posterior reward accuracy split by how many frames ago the tile under
    /// the agent was last in view on the floor in force ([`view_age_bins`]): whether the
    /// model forgets what it saw, or never reads it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub posterior_reward_acc_by_view_age: Option<Vec<ViewAgeBin>>,
    /// TileWorld: the posterior reward accuracy split by the agent's distance to the nearest
    /// tile of another category on the floor in force ([`boundary_bins`]): how much of the
    /// misses lie where the category turns on the agent's exact position.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub posterior_reward_acc_by_boundary_distance: Option<Vec<BoundaryBin>>,
    /// Per episode and observation, whether the posterior named the category (not saved).
    #[serde(skip)]
    pub posterior_hits: Vec<Vec<bool>>,
}

/// The posterior reward accuracy over the observations whose tile under the agent was last in
/// view `frames` frames earlier (TileWorld, [`ViewMemory`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewAgeBin {
    /// Frames since the tile under the agent was last in view on the floor in force (`"0"`,
    /// `"1-2"`, ..., `"11+"`), or `"never"`.
    pub frames: String,
    /// Observations in the bin.
    pub observations: usize,
    /// Posterior reward-category accuracy over them.
    pub posterior_reward_acc: f64,
    /// Share of their most frequent category (the accuracy of always naming it).
    pub base_rate: f64,
}

/// The posterior memory bound with a noisy position ([`MemoryBounds::pose_noise`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseNoiseBound {
    /// Standard deviation of the position error per axis, in tiles.
    pub sd: f64,
    /// Expected accuracy of the observer.
    pub posterior: f64,
}

/// Position-error standard deviations (tiles) of [`MemoryBounds::pose_noise`].
pub const POSE_NOISE_SDS: [f64; 4] = [0.02, 0.05, 0.1, 0.2];

/// Position draws per observation for [`MemoryBounds::pose_noise`].
const POSE_NOISE_DRAWS: usize = 64;

/// The bins of [`ViewAgeBin`]: frames `lo..=hi` since the tile was last in view.
const VIEW_AGE_BINS: [(u32, u32); 5] = [(0, 0), (1, 2), (3, 5), (6, 10), (11, u32::MAX)];

/// Per bin `0..bins` of `bin_of(episode, observation)`: (observations, the posterior's
/// accuracy over them, the share of their most frequent category), from `hits` (per episode
/// and observation, whether the posterior named the category) and `eps`' categories.
fn split_hits(
    hits: &[Vec<bool>],
    eps: &[Episode],
    bins: usize,
    bin_of: impl Fn(usize, usize) -> usize,
) -> Vec<(usize, f64, f64)> {
    let mut hit_n = vec![(0usize, 0usize); bins];
    let mut cats = vec![[0usize; 256]; bins];
    for (i, (h, e)) in hits.iter().zip(eps).enumerate() {
        for (t, (&hit, &cat)) in h.iter().zip(&e.categories).enumerate() {
            let b = bin_of(i, t).min(bins - 1);
            hit_n[b].0 += hit as usize;
            hit_n[b].1 += 1;
            cats[b][cat as usize] += 1;
        }
    }
    (hit_n.iter().zip(&cats))
        .map(|(&hn, c)| (hn.1, ratio(hn), Tally::top_share(c)))
        .collect()
}

/// [`ViewAgeBin`]s of `hits` (per episode and observation, whether the posterior named the
/// category), `ago` ([`MemoryBounds::ago`], the same shape) and `eps`' categories: one per
/// [`VIEW_AGE_BINS`] entry and one for the tiles never in view, empty bins left out.
pub fn view_age_bins(
    hits: &[Vec<bool>],
    ago: &[Vec<Option<u32>>],
    eps: &[Episode],
) -> Vec<ViewAgeBin> {
    // The last bin is "never"; the last range ends at u32::MAX, so every age has a bin.
    let never = VIEW_AGE_BINS.len();
    let bin_of = |i: usize, t: usize| {
        let age = ago.get(i).and_then(|a| a.get(t).copied()).flatten();
        age.map_or(never, |age| {
            (VIEW_AGE_BINS.iter())
                .position(|&(lo, hi)| (lo..=hi).contains(&age))
                .unwrap_or(never - 1)
        })
    };
    let label = |b: usize| match VIEW_AGE_BINS.get(b) {
        None => "never".to_string(),
        Some(&(lo, hi)) if lo == hi => lo.to_string(),
        Some(&(lo, u32::MAX)) => format!("{lo}+"),
        Some(&(lo, hi)) => format!("{lo}-{hi}"),
    };
    (split_hits(hits, eps, never + 1, bin_of)
        .into_iter()
        .enumerate())
    .filter(|(_, (n, _, _))| *n > 0)
    .map(|(b, (observations, acc, base_rate))| ViewAgeBin {
        frames: label(b),
        observations,
        posterior_reward_acc: acc,
        base_rate,
    })
    .collect()
}

/// The posterior reward accuracy over the observations whose agent stands `tiles` from the
/// nearest tile of another category (TileWorld, [`FloorMap::boundary_distance`]).
///
/// [`FloorMap::boundary_distance`]: pepper_shared::env::tile_world::FloorMap::boundary_distance
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoundaryBin {
    /// Distance range in tiles (`"0-0.1"`, ..., `"1+"`), or `"none"` (one category only).
    pub tiles: String,
    /// Observations in the bin.
    pub observations: usize,
    /// Posterior reward-category accuracy over them.
    pub posterior_reward_acc: f64,
    /// Share of their most frequent category (the accuracy of always naming it).
    pub base_rate: f64,
}

/// Upper ends (exclusive) of the [`BoundaryBin`]s, in tiles; the last bin is open.
const BOUNDARY_BINS: [f32; 5] = [0.1, 0.25, 0.5, 1.0, f32::INFINITY];

/// [`BoundaryBin`]s of `hits` (per episode and observation, whether the posterior named the
/// category), `dist` ([`MemoryBounds::boundary`], the same shape) and `eps`' categories, empty
/// bins left out.
pub fn boundary_bins(
    hits: &[Vec<bool>],
    dist: &[Vec<Option<f32>>],
    eps: &[Episode],
) -> Vec<BoundaryBin> {
    let none = BOUNDARY_BINS.len();
    let bin_of = |i: usize, t: usize| {
        let d = dist.get(i).and_then(|a| a.get(t).copied()).flatten();
        d.map_or(none, |d| {
            BOUNDARY_BINS
                .iter()
                .position(|&hi| d < hi)
                .unwrap_or(none - 1)
        })
    };
    let label = |b: usize| match b {
        _ if b == none => "none".to_string(),
        0 => format!("0-{}", BOUNDARY_BINS[0]),
        _ if b == none - 1 => format!("{}+", BOUNDARY_BINS[b - 1]),
        _ => format!("{}-{}", BOUNDARY_BINS[b - 1], BOUNDARY_BINS[b]),
    };
    (split_hits(hits, eps, none + 1, bin_of)
        .into_iter()
        .enumerate())
    .filter(|(_, (n, _, _))| *n > 0)
    .map(|(b, (observations, acc, base_rate))| BoundaryBin {
        tiles: label(b),
        observations,
        posterior_reward_acc: acc,
        base_rate,
    })
    .collect()
}

/// Pass/fail against the quality targets: the first three on static-map episodes (what
/// `train.early_stop` checks on its probe), the next two on the full report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Targets {
    /// Posterior reward accuracy >= 0.98.
    pub posterior_reward: bool,
    /// 1-step prior reward accuracy >= 0.95.
    pub prior_1step_reward: bool,
    /// Position accuracy >= 0.95 (FrozenLake only; true elsewhere).
    pub position: bool,
    /// FrozenLake: 1-step prior reward accuracy on volatile maps >= 0.90 (true elsewhere).
    /// Absent from reports written before it (read as `false`; their `all` is as written).
    #[serde(default)]
    pub volatile_prior_1step_reward: bool,
    /// Posterior reward accuracy >= 0.98 and (FrozenLake) position accuracy >= 0.95 on
    /// volatile maps too. Absent from reports written before it (read as `false`; their `all`
    /// is as written).
    #[serde(default)]
    pub volatile_posterior: bool,
    /// Open-loop reward accuracy after the horizon on static maps >= 0.90 (FrozenLake) or
    /// >= 0.85 (TileWorld). Absent from older reports (read as `false`).
    #[serde(default)]
    pub open_loop: bool,
    /// All of the above.
    pub all: bool,
}

/// The quality report written next to a snapshot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualityReport {
    /// Static-map held-out episodes.
    pub static_map: SettingQuality,
    /// Volatile held-out episodes.
    pub volatile: SettingQuality,
    /// The paper targets on `static_map`.
    pub targets: Targets,
    /// Figures written (paths).
    pub figures: Vec<PathBuf>,
    /// With `model.prior_copy`: the mean learnt sticky-prior weight of the map variables
    /// (`model.map_vars`; all variables without them) and of the others (0 when there are
    /// none), in nats.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior_copy_mean: Option<[f64; 2]>,
}

/// Per-step filtering results of B episodes.
struct Filtered {
    /// h_t per step: [B, Hd] values.
    h: Vec<Tensor<2>>,
    /// One-hot posterior samples per step: [B, S].
    s: Vec<Tensor<2>>,
    /// Posterior reconstruction probabilities per step: [B, O].
    recon: Vec<Vec<f32>>,
    /// The map's change at each step per episode: [B] ([`map_change`] of the classes before
    /// and after the step; read by the GRU with `model.change_input`).
    change: Vec<Vec<f32>>,
}

/// The class of each variable of one-hot rows `[N, V*K]`: `[N*V]`.
fn classes_of(s: &Tensor<2>, k: usize) -> Vec<u16> {
    tensor_values(s.clone())
        .chunks_exact(k)
        .map(|g| argmax(g) as u16)
        .collect()
}

/// The map's change per row between the one-hot latents `prev` and `next` (`[N, V*K]`):
/// [`map_change`] over the model's mode variables, `[N]`.
fn change_between(model: &Rssm, prev: &Tensor<2>, next: &Tensor<2>) -> Vec<f32> {
    let sh = model.shape();
    let [n, _] = next.dims();
    let mut out = vec![0.0; n];
    if sh.change_input {
        let k = sh.latent_classes;
        let (p, q) = (classes_of(prev, k), classes_of(next, k));
        map_change(&p, &q, sh.latent_vars, model.mode_vars(), &mut out);
    }
    out
}

/// The index of the maximum of `v`, ties broken uniformly at random (a reconstruction whose
/// agent plane is flat must not score the first cell, which is the static start).
fn argmax_fair(v: &[f32], rng: &mut ChaCha8Rng) -> usize {
    let best = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let ties: Vec<usize> = (0..v.len()).filter(|&i| v[i] == best).collect();
    match ties.len() {
        0 => 0,
        1 => ties[0],
        n => ties[rng.random_range(0..n)],
    }
}

fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, x) in v.iter().enumerate() {
        if *x > v[best] {
            best = i;
        }
    }
    best
}

fn rows(t: Tensor<2>) -> (usize, Vec<f32>) {
    let [_, n] = t.dims();
    (n, tensor_values(t))
}

/// onehot actions [B, A] of `actions[b]`.
fn actions_tensor(actions: &[usize], a: usize, dev: &Device) -> Tensor<2> {
    let mut data = vec![0f32; actions.len() * a];
    for (r, &i) in actions.iter().enumerate() {
        data[r * a + i.min(a - 1)] = 1.0;
    }
    Tensor::from_data(TensorData::new(data, [actions.len(), a]), dev)
}

/// The mode of each variable of `logits` [N, V, K] as flat one-hot rows [N, V*K].
fn mode_flat(logits: Tensor<3>) -> Tensor<2> {
    let [n, v, k] = logits.dims();
    let idx: Vec<u16> = tensor_values(logits.clone())
        .chunks_exact(k)
        .map(|l| argmax(l) as u16)
        .collect();
    one_hot(&idx, n, v, k, &logits.device()).reshape([n, v * k])
}

/// A categorical sample of `logits` [N, V, K] as flat one-hot rows [N, V*K], with the first
/// `m` variables at their most probable class (the map variables with `model.map_keep`).
fn sample_flat_modes(logits: Tensor<3>, m: usize, rng: &mut ChaCha8Rng) -> Tensor<2> {
    let [n, v, k] = logits.dims();
    let idx = sample_with_modes(&logits, m, rng);
    one_hot(&idx, n, v, k, &logits.device()).reshape([n, v * k])
}

/// Accumulates the numbers of one setting.
#[derive(Default)]
struct Tally {
    post_reward: (usize, usize),
    prior_reward: (usize, usize),
    prior_mode_reward: (usize, usize),
    image_ll: f64,
    pixel: (usize, usize),
    position: (usize, usize),
    kl: f64,
    steps: usize,
    /// `[true][predicted]` posterior reward categories.
    confusion: Vec<Vec<usize>>,
    /// 1-step predictions across a map change.
    map_changes: usize,
    /// Visits per true agent cell.
    cells: Vec<usize>,
    /// Tile-plane values right, and per plane the count of values above 0.5 and all values.
    tiles: (usize, usize),
    tile_ones: Vec<(usize, usize)>,
    /// FrozenLake: 1-step prior categories read off the decoded prior sample.
    prior_decoded: (usize, usize),
    /// FrozenLake: tile-plane values of `dec(h_t, 0)` right, and all.
    deter_tiles: (usize, usize),
    /// Latent variables whose most probable posterior class differs from the previous step's.
    class_changes: usize,
    /// Sum and count of the map variables' keep gates after the first step.
    gate: (f64, usize),
    /// Per episode, per observation in order: the posterior named the category.
    post_hits: Vec<Vec<bool>>,
}

impl Tally {
    /// The share of the most frequent entry of `counts`.
    fn top_share(counts: &[usize]) -> f64 {
        let n: usize = counts.iter().sum();
        let top = counts.iter().copied().max().unwrap_or(0);
        if n == 0 { 0.0 } else { top as f64 / n as f64 }
    }
}

fn ratio((hit, n): (usize, usize)) -> f64 {
    if n == 0 { 0.0 } else { hit as f64 / n as f64 }
}

/// Position index `row * W + col` of a FrozenLake `(col, row)` position.
fn cell_index(pos: [f32; 2], width: usize) -> usize {
    pos[1].round().max(0.0) as usize * width + pos[0].round().max(0.0) as usize
}

/// Agent cell predicted from reconstruction probabilities of one observation: the argmax of
/// the agent plane, ties broken at random (`None` without an agent plane).
fn predicted_cell(recon: &[f32], obs_shape: [usize; 3], rng: &mut ChaCha8Rng) -> Option<usize> {
    let plane = obs_shape[1] * obs_shape[2];
    recon
        .get(AGENT_PLANE * plane..(AGENT_PLANE + 1) * plane)
        .map(|p| argmax_fair(p, rng))
}

/// FrozenLake reward category read off reconstruction probabilities of one observation: the
/// most probable tile plane (frozen, hole, sub-goal, goal: the category's index) at the agent
/// cell of [`predicted_cell`] (`None` without an agent plane).
fn decoded_category(recon: &[f32], obs_shape: [usize; 3], rng: &mut ChaCha8Rng) -> Option<usize> {
    let plane = obs_shape[1] * obs_shape[2];
    let cell = predicted_cell(recon, obs_shape, rng)?;
    let probs: Vec<f32> = (0..AGENT_PLANE).map(|p| recon[p * plane + cell]).collect();
    Some(argmax(&probs))
}

/// The reward heads' logits of one filtered step, `[B*C]` each (C categories), and the
/// decoded 1-step prior `[B*O]` (FrozenLake only).
struct StepHeads<'a> {
    c: usize,
    post: &'a [f32],
    prior: &'a [f32],
    mode: &'a [f32],
    prior_recon: Option<&'a [f32]>,
}

impl Tally {
    /// Episode `i`'s reward predictions at step `t`: the posterior's (and its confusion row),
    /// and from `t = 1` the 1-step prior's (sample, mode, read off the decoder).
    fn rewards(
        &mut self,
        heads: &StepHeads<'_>,
        i: usize,
        e: &Episode,
        t: usize,
        obs_shape: [usize; 3],
        rng: &mut ChaCha8Rng,
    ) {
        let c = heads.c;
        if self.confusion.len() != c {
            self.confusion = vec![vec![0; c]; c];
        }
        let cat = e.categories[t] as usize;
        let post_cat = argmax(&heads.post[i * c..(i + 1) * c]);
        self.post_reward.0 += (post_cat == cat) as usize;
        self.post_reward.1 += 1;
        if self.post_hits.len() <= i {
            self.post_hits.resize(i + 1, Vec::new());
        }
        self.post_hits[i].push(post_cat == cat);
        if let Some(row) = self.confusion.get_mut(cat) {
            row[post_cat] += 1;
        }
        if t == 0 {
            return;
        }
        self.map_changes += e.map_changed[t] as usize;
        self.prior_reward.0 += (argmax(&heads.prior[i * c..(i + 1) * c]) == cat) as usize;
        self.prior_reward.1 += 1;
        self.prior_mode_reward.0 += (argmax(&heads.mode[i * c..(i + 1) * c]) == cat) as usize;
        self.prior_mode_reward.1 += 1;
        if let Some(pr) = heads.prior_recon {
            let o = obs_shape.iter().product::<usize>();
            let got = decoded_category(&pr[i * o..(i + 1) * o], obs_shape, rng);
            self.prior_decoded.0 += (got == Some(cat)) as usize;
            self.prior_decoded.1 += 1;
        }
    }

    /// FrozenLake: the agent's cell read off the reconstruction `r` of observation `x` (both
    /// `[O]`), the cell counts (for the most-frequent-cell baseline), and the tile planes
    /// (every plane before the agent's) against their majority values.
    fn cells_and_tiles(
        &mut self,
        r: &[f32],
        x: &[f32],
        pos: [f32; 2],
        obs_shape: [usize; 3],
        rng: &mut ChaCha8Rng,
    ) {
        let [_, hh, ww] = obs_shape;
        let want = cell_index(pos, ww);
        let got = predicted_cell(r, obs_shape, rng);
        self.position.0 += (got == Some(want)) as usize;
        self.position.1 += 1;
        if self.cells.len() != hh * ww {
            self.cells = vec![0; hh * ww];
        }
        if let Some(n) = self.cells.get_mut(want) {
            *n += 1;
        }
        let plane = hh * ww;
        let tiles = AGENT_PLANE * plane;
        if self.tile_ones.len() != AGENT_PLANE {
            self.tile_ones = vec![(0, 0); AGENT_PLANE];
        }
        for (p, ones) in self.tile_ones.iter_mut().enumerate() {
            let xs = &x[p * plane..(p + 1) * plane];
            ones.0 += xs.iter().filter(|v| **v > 0.5).count();
            ones.1 += plane;
        }
        let (hit, n) = tile_hits(r, x, obs_shape);
        self.tiles.0 += hit;
        self.tiles.1 += n;
        debug_assert_eq!(n, tiles);
    }
}

/// FrozenLake: tile-plane values (every plane before the agent's) of reconstruction `r` on
/// the right side of 0.5 against observation `x` (both `[O]`), and their count.
fn tile_hits(r: &[f32], x: &[f32], obs_shape: [usize; 3]) -> (usize, usize) {
    let tiles = AGENT_PLANE * obs_shape[1] * obs_shape[2];
    let hit = r[..tiles]
        .iter()
        .zip(&x[..tiles])
        .filter(|(p, v)| (**p > 0.5) == (**v > 0.5))
        .count();
    (hit, tiles)
}

/// Filters `eps` (equal lengths) through `model`; tallies posterior and 1-step prior numbers.
fn filter(
    model: &Rssm,
    eps: &[Episode],
    frozen_lake: bool,
    rng: &mut ChaCha8Rng,
    dev: &Device,
    tally: &mut Tally,
) -> Filtered {
    let sh = model.shape();
    let b = eps.len();
    let steps = eps[0].len() + 1;
    let o = sh.obs_len();
    let mut h = Tensor::<2>::zeros([b, sh.deter], dev);
    let mut s = Tensor::<2>::zeros([b, sh.stoch()], dev);
    let mut out = Filtered {
        h: Vec::new(),
        s: Vec::new(),
        recon: Vec::new(),
        change: Vec::new(),
    };
    let mut change = vec![0.0f32; b];
    let mut prev_modes: Vec<usize> = Vec::new();
    for t in 0..steps {
        let a_prev = if t == 0 {
            Tensor::<2>::zeros([b, sh.num_actions()], dev)
        } else {
            let acts: Vec<usize> = eps.iter().map(|e| e.actions[t - 1] as usize).collect();
            actions_tensor(&acts, sh.num_actions(), dev)
        };
        h = model.img_step(h, s.clone(), model.with_change(a_prev, &change));
        let mut obs = Vec::with_capacity(b * o);
        for e in eps {
            e.obs_into(t, &mut obs);
        }
        let obs_t = Tensor::<2>::from_data(TensorData::new(obs.clone(), [b, o]), dev);
        let post = model.post_logits_map(
            h.clone(),
            model.encode(obs_t.clone()),
            model.map_logits(obs_t.clone()),
        );
        // The posterior's most probable class per variable, against the previous step's.
        let k = sh.latent_classes;
        let modes: Vec<usize> = tensor_values(post.clone()).chunks(k).map(argmax).collect();
        if t > 0 {
            tally.class_changes += (modes.iter().zip(&prev_modes))
                .filter(|(a, b)| a != b)
                .count();
        }
        prev_modes = modes;
        if let (Some(gate), true) = (&model.keep_gate, t > 0) {
            let g = tensor_values(sigmoid(gate.forward(h.clone())));
            tally.gate.0 += g.iter().map(|x| *x as f64).sum::<f64>();
            tally.gate.1 += g.len();
        }
        let prior = model.prior_logits(h.clone(), Some(s.clone()));
        tally.kl += tensor_values(pepper_shared::model::loss::kl_categorical(
            post.clone(),
            prior.clone(),
        ))
        .iter()
        .map(|x| *x as f64)
        .sum::<f64>();
        let s_next = sample_flat_modes(post, model.posterior_mode_vars(), rng);
        if t > 0 {
            change = change_between(model, &s, &s_next);
        }
        s = s_next;
        let s_mode = mode_flat(prior.clone());
        let s_prior = sample_flat_modes(prior, model.mode_vars(), rng);
        let (_, mode_r) = rows(model.reward_logits(h.clone(), s_mode));
        let (c, post_r) = rows(model.reward_logits(h.clone(), s.clone()));
        let prior_recon = frozen_lake
            .then(|| tensor_values(sigmoid(model.decode_logits(h.clone(), s_prior.clone()))));
        let (_, prior_r) = rows(model.reward_logits(h.clone(), s_prior));
        let logits = model.decode_logits(h.clone(), s.clone());
        let ll = pepper_shared::model::loss::image_log_lik(
            logits.clone(),
            obs_t,
            model.shape().image_sd,
        );
        tally.image_ll += tensor_values(ll).iter().map(|x| *x as f64).sum::<f64>();
        let recon = tensor_values(sigmoid(logits));
        if frozen_lake {
            let zeros = Tensor::<2>::zeros([b, sh.stoch()], dev);
            let deter = tensor_values(sigmoid(model.decode_logits(h.clone(), zeros)));
            for i in 0..b {
                let (hit, n) = tile_hits(
                    &deter[i * o..(i + 1) * o],
                    &obs[i * o..(i + 1) * o],
                    sh.input.obs_shape,
                );
                tally.deter_tiles.0 += hit;
                tally.deter_tiles.1 += n;
            }
        }
        if tally.confusion.len() != c {
            tally.confusion = vec![vec![0; c]; c];
        }
        let heads = StepHeads {
            c,
            post: &post_r,
            prior: &prior_r,
            mode: &mode_r,
            prior_recon: prior_recon.as_deref(),
        };
        for (i, e) in eps.iter().enumerate() {
            // One episode at a time, in this order: the tie-breaking draws come from `rng`.
            tally.rewards(&heads, i, e, t, sh.input.obs_shape, rng);
            let r = &recon[i * o..(i + 1) * o];
            let x = &obs[i * o..(i + 1) * o];
            tally.pixel.0 += r
                .iter()
                .zip(x)
                .filter(|(p, v)| (**p > 0.5) == (**v > 0.5))
                .count();
            tally.pixel.1 += o;
            if frozen_lake {
                tally.cells_and_tiles(r, x, e.positions[t], sh.input.obs_shape, rng);
            }
        }
        tally.steps += b;
        out.h.push(h.clone());
        out.s.push(s.clone());
        out.recon.push(recon);
        out.change.push(change.clone());
    }
    out
}

/// Imagines `horizon` steps from the filtered state at `t0` of every episode with the real
/// actions, each latent drawn from the prior (or with `mode` its most probable class per
/// variable); with `model.imagine_reencode` each next step starts from
/// [`Rssm::reencoded_state`] of the step's decoded probabilities; returns per k the reward
/// predictions' hits, the position hits and the decoded
/// probabilities `[B*O]`.
#[allow(clippy::too_many_arguments)]
fn open_loop(
    model: &Rssm,
    eps: &[Episode],
    filtered: &Filtered,
    t0: usize,
    horizon: usize,
    mode: bool,
    rng: &mut ChaCha8Rng,
    dev: &Device,
) -> Vec<(usize, usize, Vec<f32>)> {
    let sh = model.shape();
    let o = sh.obs_len();
    let mut h = filtered.h[t0].clone();
    let mut s = filtered.s[t0].clone();
    let mut change = filtered.change[t0].clone();
    let mut out = Vec::with_capacity(horizon);
    for k in 1..=horizon {
        let acts: Vec<usize> = eps.iter().map(|e| e.actions[t0 + k - 1] as usize).collect();
        let a = model.with_change(actions_tensor(&acts, sh.num_actions(), dev), &change);
        h = model.img_step(h, s.clone(), a);
        let prior = model.prior_logits(h.clone(), Some(s.clone()));
        let s_next = if mode {
            mode_flat(prior)
        } else {
            sample_flat_modes(prior, model.imagined_mode_vars(), rng)
        };
        change = change_between(model, &s, &s_next);
        s = s_next;
        let (c, r) = rows(model.reward_logits(h.clone(), s.clone()));
        let probs = sigmoid(model.decode_logits(h.clone(), s.clone()));
        let recon = tensor_values(probs.clone());
        if sh.imagine_reencode {
            s = model.reencoded_state(h.clone(), s, probs);
        }
        let mut reward_hits = 0;
        let mut pos_hits = 0;
        for (i, e) in eps.iter().enumerate() {
            reward_hits +=
                (argmax(&r[i * c..(i + 1) * c]) == e.categories[t0 + k] as usize) as usize;
            let want = cell_index(e.positions[t0 + k], sh.input.obs_shape[2]);
            pos_hits += (predicted_cell(&recon[i * o..(i + 1) * o], sh.input.obs_shape, rng)
                == Some(want)) as usize;
        }
        out.push((reward_hits, pos_hits, recon));
    }
    out
}

/// What one evaluated setting is.
#[derive(Debug, Clone, Copy)]
pub struct SettingSpec<'a> {
    /// `static` or `volatile`.
    pub name: &'a str,
    /// Map-change period of its episodes.
    pub volatility_every: u32,
    /// FrozenLake (position accuracy from the agent plane).
    pub frozen_lake: bool,
    /// Filtered steps before the first open-loop start.
    pub context: usize,
    /// Open-loop horizon H.
    pub horizon: usize,
    /// Run seed (latent-sample streams).
    pub seed: u64,
    /// Also fit the linear position probe (FrozenLake, and TileWorld with `tile_floor`; seconds
    /// at the paper dims; the final report does, the probes during training do not).
    pub probe: bool,
    /// TileWorld: the floor's `[cols, rows]`, the classes of the position probe (the agent's
    /// tile `floor(z) * cols + floor(x)`); `None` elsewhere.
    pub tile_floor: Option<[usize; 2]>,
}

/// Evaluates one setting on `eps` (equal lengths, at least `context + horizon` actions).
pub fn evaluate_setting(
    model: &Rssm,
    eps: &[Episode],
    spec: SettingSpec<'_>,
    dev: &Device,
) -> Result<SettingQuality, QualityError> {
    evaluate_setting_with(model, eps, spec, dev, &mut || {})
}

/// [`evaluate_setting`], calling `beat` between its phases (after the filtering pass, after
/// every open-loop start, after the probe): a distributed training's learner heartbeats from
/// it. `beat` sees nothing of the model, so it cannot change the numbers.
pub fn evaluate_setting_with(
    model: &Rssm,
    eps: &[Episode],
    spec: SettingSpec<'_>,
    dev: &Device,
    beat: &mut dyn FnMut(),
) -> Result<SettingQuality, QualityError> {
    let SettingSpec {
        name: setting,
        volatility_every,
        frozen_lake,
        context,
        horizon,
        seed,
        probe,
        tile_floor,
    } = spec;
    let Some(first) = eps.first() else {
        return Err(QualityError::Episodes("no episode".into()));
    };
    let len = first.len();
    if eps.iter().any(|e| e.len() != len) || len < context + horizon {
        return Err(QualityError::Episodes(format!(
            "need equal lengths of at least {} actions",
            context + horizon
        )));
    }
    let mut rng = rng::stream(
        seed,
        EVAL_STATIC_AGENT,
        volatility_every as u64,
        Purpose::Latent,
    );
    let mut tally = Tally::default();
    let filtered = filter(model, eps, frozen_lake, &mut rng, dev, &mut tally);
    beat();
    // Open-loop roll-outs from every start t0 = context, context + 5, ... that fits.
    let mut reward_hits = vec![0usize; horizon];
    let mut pos_hits = vec![0usize; horizon];
    let mut tile = vec![(0usize, 0usize); horizon];
    let mut decoded_hits = vec![0usize; horizon];
    let mut mode_hits = vec![0usize; horizon];
    // The categories the open loop must name after the horizon (their own base rate).
    let mut final_cats: Vec<usize> = Vec::new();
    // The decoded categories' tie-breaking draws come from a stream of their own, so the
    // numbers above are those of reports written before them.
    let mut tie_rng = rng::stream(
        seed,
        EVAL_STATIC_AGENT,
        volatility_every as u64,
        Purpose::Misc,
    );
    let obs_shape = model.shape().input.obs_shape;
    let o = model.shape().obs_len();
    let mut rollouts = 0usize;
    let mut t0 = context;
    while t0 + horizon <= len {
        let mode = open_loop(model, eps, &filtered, t0, horizon, true, &mut tie_rng, dev);
        for (k, (rh, _, _)) in mode.into_iter().enumerate() {
            mode_hits[k] += rh;
        }
        let sampled = open_loop(model, eps, &filtered, t0, horizon, false, &mut rng, dev);
        for (k, (rh, ph, recon)) in sampled.into_iter().enumerate() {
            reward_hits[k] += rh;
            pos_hits[k] += ph;
            if frozen_lake {
                let mut x = Vec::with_capacity(o);
                for (i, e) in eps.iter().enumerate() {
                    let r = &recon[i * o..(i + 1) * o];
                    x.clear();
                    e.obs_into(t0 + k + 1, &mut x);
                    let (hit, n) = tile_hits(r, &x, obs_shape);
                    tile[k].0 += hit;
                    tile[k].1 += n;
                    let got = decoded_category(r, obs_shape, &mut tie_rng);
                    decoded_hits[k] += (got == Some(e.categories[t0 + k + 1] as usize)) as usize;
                }
            }
        }
        for e in eps {
            let cat = e.categories[t0 + horizon] as usize;
            if final_cats.len() <= cat {
                final_cats.resize(cat + 1, 0);
            }
            final_cats[cat] += 1;
        }
        rollouts += eps.len();
        t0 += 5;
        beat();
    }
    let per = |hits: &[usize]| {
        hits.iter()
            .map(|h| *h as f64 / rollouts.max(1) as f64)
            .collect::<Vec<_>>()
    };
    let open = per(&reward_hits);
    let cats: Vec<usize> = tally.confusion.iter().map(|r| r.iter().sum()).collect();
    let tile_base = (tally.tile_ones.iter())
        .map(|(ones, n)| (*ones).max(n - ones))
        .sum::<usize>() as f64
        / tally.tiles.1.max(1) as f64;
    // The probe's classes: FrozenLake's cells (integer positions), TileWorld's tiles.
    let [_, hh, ww] = model.shape().input.obs_shape;
    let grid = if frozen_lake {
        Some([ww, hh])
    } else {
        tile_floor
    };
    let (probe, probe_h, probe_base) = match grid {
        Some(grid) if probe => (
            Some(position_probe(&filtered, eps, grid, true, dev)),
            Some(position_probe(&filtered, eps, grid, false, dev)),
            (!frozen_lake).then(|| {
                let mut n = vec![0usize; grid[0] * grid[1]];
                for e in eps {
                    (e.positions.iter()).for_each(|p| n[Rssm::pose_class(*p, grid)] += 1);
                }
                Tally::top_share(&n)
            }),
        ),
        _ => (None, None, None),
    };
    beat();
    Ok(SettingQuality {
        setting: setting.to_string(),
        volatility_every,
        episodes: eps.len(),
        steps_per_episode: len + 1,
        posterior_reward_acc: ratio(tally.post_reward),
        prior_1step_reward_acc: ratio(tally.prior_reward),
        prior_1step_mode_reward_acc: ratio(tally.prior_mode_reward),
        open_loop_final_reward_acc: open.last().copied().unwrap_or(0.0),
        open_loop_reward_acc: open,
        image_log_lik: tally.image_ll / tally.steps.max(1) as f64,
        pixel_acc: ratio(tally.pixel),
        position_acc: frozen_lake.then(|| ratio(tally.position)),
        open_loop_position_acc: frozen_lake.then(|| per(&pos_hits)),
        kl: tally.kl / tally.steps.max(1) as f64,
        rollouts,
        reward_base_rate: Tally::top_share(&cats),
        reward_confusion: tally.confusion.clone(),
        map_change_share: tally.map_changes as f64 / tally.prior_reward.1.max(1) as f64,
        position_baseline: if frozen_lake {
            Some(Tally::top_share(&tally.cells))
        } else {
            probe_base
        },
        position_probe_acc: probe,
        position_probe_h_acc: probe_h,
        tile_plane_acc: frozen_lake.then(|| ratio(tally.tiles)),
        tile_plane_base_rate: frozen_lake.then_some(tile_base),
        prior_1step_decoded_reward_acc: frozen_lake.then(|| ratio(tally.prior_decoded)),
        deter_tile_plane_acc: frozen_lake.then(|| ratio(tally.deter_tiles)),
        open_loop_tile_plane_acc: frozen_lake.then(|| tile.iter().map(|t| ratio(*t)).collect()),
        open_loop_decoded_reward_acc: frozen_lake.then(|| per(&decoded_hits)),
        open_loop_mode_reward_acc: Some(per(&mode_hits)),
        open_loop_base_rate: Some(Tally::top_share(&final_cats)),
        memory_bound_posterior: None,
        memory_bound_prior_1step: None,
        memory_bound_open_loop: None,
        memory_bound_posterior_pose_noise: None,
        posterior_class_changes: Some(
            tally.class_changes as f64 / (tally.steps.saturating_sub(eps.len())).max(1) as f64,
        ),
        keep_gate_mean: model
            .keep_gate
            .as_ref()
            .map(|_| tally.gate.0 / tally.gate.1.max(1) as f64),
        posterior_reward_acc_by_view_age: None,
        posterior_reward_acc_by_boundary_distance: None,
        posterior_hits: std::mem::take(&mut tally.post_hits),
    })
}

/// Steps of full-batch Adam for the linear position probe.
const PROBE_STEPS: usize = 300;

/// Held-out accuracy of a softmax regression of the agent's cell from `cat(h_t, s_t)` (or from
/// `h_t` alone when `with_s` is false): fitted (zero initial weights, Adam 1e-2,
/// [`PROBE_STEPS`] full-batch steps, cross-entropy) on the filtered states of the first half
/// of `eps`, scored on the second half. Classes: the places of the `[cols, rows]` grid
/// ([`Rssm::pose_class`]). Deterministic.
fn position_probe(
    filtered: &Filtered,
    eps: &[Episode],
    grid: [usize; 2],
    with_s: bool,
    dev: &Device,
) -> f64 {
    use burn::module::Module;
    use burn::nn::{Initializer, LinearConfig};
    use burn::optim::{AdamConfig, GradientsParams};
    let cells = grid[0] * grid[1];
    let b = eps.len();
    let split = b / 2;
    if split == 0 || split == b {
        return 0.0;
    }
    let ad = dev.clone().autodiff();
    // Rows per half: every step of each episode of that half; features cat(h, s) [rows, F].
    let half = |lo: usize, hi: usize| {
        let mut xs = Vec::new();
        let mut ys = Vec::new();
        for (t, (h, s)) in filtered.h.iter().zip(&filtered.s).enumerate() {
            let f = if with_s {
                Tensor::cat(vec![h.clone(), s.clone()], 1)
            } else {
                h.clone()
            }
            .narrow(0, lo, hi - lo);
            xs.push(f);
            ys.extend(
                eps[lo..hi]
                    .iter()
                    .map(|e| Rssm::pose_class(e.positions[t], grid)),
            );
        }
        (Tensor::cat(xs, 0), ys)
    };
    let (x_fit, y_fit) = half(0, split);
    let (x_test, y_test) = half(split, b);
    let [_, feat] = x_fit.dims();
    let mut probe = LinearConfig::new(feat, cells)
        .with_initializer(Initializer::Zeros)
        .init(&ad);
    let mut opt = AdamConfig::new().init();
    let x = Tensor::<2>::from_data(x_fit.into_data(), &ad);
    let targets = {
        let mut v = vec![0f32; y_fit.len() * cells];
        for (r, &c) in y_fit.iter().enumerate() {
            v[r * cells + c.min(cells - 1)] = 1.0;
        }
        Tensor::<2>::from_data(TensorData::new(v, [y_fit.len(), cells]), &ad)
    };
    for _ in 0..PROBE_STEPS {
        let logits = probe.forward(x.clone());
        let loss = pepper_shared::model::loss::categorical_log_lik(logits, targets.clone())
            .mean()
            .neg();
        let grads = GradientsParams::from_grads(loss.backward(), &probe);
        probe = opt.step(1e-2, probe, grads);
    }
    let probe = probe.valid();
    let (c, logits) = rows(probe.forward(x_test));
    let hits = y_test
        .iter()
        .enumerate()
        .filter(|(r, want)| argmax(&logits[r * c..(r + 1) * c]) == **want)
        .count();
    hits as f64 / y_test.len().max(1) as f64
}

/// TileWorld accuracies of an ideal observer on `eps`, see [`SettingQuality`]'s
/// `memory_bound_*` fields.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MemoryBounds {
    /// Posterior (frames up to and including `t`).
    pub posterior: f64,
    /// 1-step prior (frames before `t`, for `t >= 1`).
    pub prior_1step: f64,
    /// Open loop after `horizon` steps from `t0 = context, context + 5, ...` (frames up to
    /// `t0`), as the report's roll-outs.
    pub open_loop: f64,
    /// Per episode and observation: frames since the tile under the agent was last in view
    /// on the floor in force (0: this frame; `None`: never).
    pub ago: Vec<Vec<Option<u32>>>,
    /// Per episode and observation: the agent's distance to the nearest tile of another
    /// category on the floor in force ([`FloorMap::boundary_distance`]; `None`: one category).
    ///
    /// [`FloorMap::boundary_distance`]: pepper_shared::env::tile_world::FloorMap::boundary_distance
    pub boundary: Vec<Vec<Option<f32>>>,
    /// Per [`POSE_NOISE_SDS`] entry `sd`: the posterior bound of an observer that remembers
    /// as the one of `posterior` but reads the floor in force at its position plus
    /// `N(0, sd^2)` noise per axis (where it knows the tile; it names the most frequent
    /// category elsewhere): the mean over observations of the share of
    /// [`POSE_NOISE_DRAWS`] seeded draws whose point lies on a tile of the true category.
    pub pose_noise: Vec<f64>,
}

/// What an observer that knows its pose and remembers every frame can know of the category
/// under the agent in TileWorld episodes `eps`, which [`collect::collect_spread`] collected
/// from `cfg`, `seed` and `agent0`: the episodes are replayed with their actions and
/// [`ViewMemory`] tells, for every observation, whether the tile under the agent has been in
/// view on the floor in force. The observer names it then, and the most frequent category of
/// `eps` otherwise. An episode whose replay does not give its recorded categories is an error.
pub fn memory_bounds(
    cfg: &EnvConfig,
    seed: u64,
    agent0: u64,
    eps: &[Episode],
    context: usize,
    horizon: usize,
) -> Result<MemoryBounds, QualityError> {
    let mut counts = [0usize; 256];
    for e in eps {
        for &c in &e.categories {
            counts[c as usize] += 1;
        }
    }
    let guess = argmax(&counts.map(|n| n as f32)) as u8;
    // (right, all) for the posterior, the 1-step prior and the open loop.
    let (mut post, mut prior, mut open) = ((0usize, 0usize), (0usize, 0usize), (0usize, 0usize));
    let mut ago = Vec::with_capacity(eps.len());
    let mut boundary = Vec::with_capacity(eps.len());
    let dist = |env: &TileWorld| env.floor().boundary_distance(env.pose().x, env.pose().z);
    // Per observation and sd: the share of noisy positions on a tile of the true category.
    let noisy_hits = |env: &TileWorld, rng: &mut ChaCha8Rng| -> Vec<f64> {
        let (p, floor) = (env.pose(), env.floor());
        let here = floor.at_point(p.x, p.z).category();
        (POSE_NOISE_SDS.iter())
            .map(|&sd| {
                let sd = sd as f32;
                let hits = (0..POSE_NOISE_DRAWS)
                    .filter(|_| {
                        let dx: f32 = rng.sample(StandardNormal);
                        let dz: f32 = rng.sample(StandardNormal);
                        floor.at_point(p.x + sd * dx, p.z + sd * dz).category() == here
                    })
                    .count();
                hits as f64 / POSE_NOISE_DRAWS as f64
            })
            .collect()
    };
    let mut noisy = vec![0.0f64; POSE_NOISE_SDS.len()];
    for (i, e) in eps.iter().enumerate() {
        let mut env = TileWorld::new(cfg, seed, agent0 + i as u64)?;
        let first = env.reset(0);
        let mut rng = rng::stream(seed, agent0 + i as u64, 0, Purpose::Misc);
        let mut dists = vec![dist(&env)];
        let mut reads = vec![noisy_hits(&env, &mut rng)];
        let mut mem = ViewMemory::new(&env);
        let mut known = vec![mem.observe(&env, true, false)];
        let mut cats = vec![first.category];
        // The memory as it stood after each frame, and the step of the floor's last change.
        let mut memories = vec![mem.clone()];
        let mut last_change = 0;
        for (step_t, &a) in e.actions.iter().enumerate() {
            let t = step_t + 1;
            let step = env.step(a as usize);
            if step.map_changed {
                last_change = t;
            }
            known.push(mem.observe(&env, false, step.map_changed));
            dists.push(dist(&env));
            reads.push(noisy_hits(&env, &mut rng));
            memories.push(mem.clone());
            cats.push(step.category);
            // The open loop from t0 = t - horizon (t0 = context, context + 5, ...) ends here.
            if let Some(t0) = t.checked_sub(horizon)
                && t0 >= context
                && (t0 - context).is_multiple_of(5)
            {
                let knew = memories[t0].knows(&env, last_change > t0);
                open.0 += (knew || e.categories.get(t) == Some(&guess)) as usize;
                open.1 += 1;
            }
        }
        if cats
            .iter()
            .map(|&c| c as u8)
            .ne(e.categories.iter().copied())
        {
            return Err(QualityError::Episodes(format!(
                "episode {i} does not replay to its recorded categories"
            )));
        }
        ago.push(known.iter().map(|k| k.ago).collect());
        boundary.push(dists);
        for (t, k) in known.iter().enumerate() {
            let right = |knew: bool| (knew || e.categories[t] == guess) as usize;
            post.0 += right(k.now);
            post.1 += 1;
            for (sum, &read) in noisy.iter_mut().zip(&reads[t]) {
                *sum += if k.now {
                    read
                } else {
                    (e.categories[t] == guess) as u8 as f64
                };
            }
            if t > 0 {
                prior.0 += right(k.before);
                prior.1 += 1;
            }
        }
    }
    Ok(MemoryBounds {
        posterior: ratio(post),
        prior_1step: ratio(prior),
        open_loop: ratio(open),
        ago,
        boundary,
        pose_noise: noisy.iter().map(|&h| h / post.1.max(1) as f64).collect(),
    })
}

/// The static-map and volatile held-out episodes of the report.
pub fn eval_episodes(inputs: &TrainInputs) -> Result<(Vec<Episode>, Vec<Episode>), QualityError> {
    let ev = &inputs.train.eval;
    let len = ev.episode_len;
    let statics = collect::collect_spread(
        &inputs.static_env(),
        inputs.seed,
        EVAL_STATIC_AGENT,
        ev.episodes,
        len,
    )?;
    let volatile = collect::collect_spread(
        &inputs.train_env(),
        inputs.seed,
        EVAL_VOLATILE_AGENT,
        ev.episodes,
        len,
    )?;
    Ok((statics, volatile))
}

/// Runs the report for `model` trained from `inputs`; figures go to `<prefix>.recon.png` and
/// `<prefix>.rollout.png` when `train.eval.figures` is set.
pub fn report(
    model: &Rssm,
    inputs: &TrainInputs,
    prefix: &Path,
    dev: &Device,
) -> Result<QualityReport, QualityError> {
    report_with(model, inputs, prefix, dev, &mut || {})
}

/// [`report`], calling `beat` between its phases (see [`evaluate_setting_with`]).
pub fn report_with(
    model: &Rssm,
    inputs: &TrainInputs,
    prefix: &Path,
    dev: &Device,
    beat: &mut dyn FnMut(),
) -> Result<QualityReport, QualityError> {
    let ev = &inputs.train.eval;
    let frozen_lake = inputs.env.kind == EnvKind::FrozenLake;
    let (statics, volatile) = eval_episodes(inputs)?;
    let tile_floor = (!frozen_lake).then(|| inputs.place_grid()).transpose()?;
    let spec = SettingSpec {
        name: "static",
        volatility_every: 0,
        frozen_lake,
        context: ev.context,
        horizon: ev.open_loop,
        seed: inputs.seed,
        probe: true,
        tile_floor,
    };
    let mut static_map = evaluate_setting_with(model, &statics, spec, dev, beat)?;
    let spec = SettingSpec {
        name: "volatile",
        volatility_every: inputs.train.volatility_every,
        ..spec
    };
    let mut vol = evaluate_setting_with(model, &volatile, spec, dev, beat)?;
    if !frozen_lake {
        let settings = [
            (
                &mut static_map,
                &inputs.static_env(),
                EVAL_STATIC_AGENT,
                &statics,
            ),
            (
                &mut vol,
                &inputs.train_env(),
                EVAL_VOLATILE_AGENT,
                &volatile,
            ),
        ];
        for (q, cfg, agent0, eps) in settings {
            let b = memory_bounds(cfg, inputs.seed, agent0, eps, ev.context, ev.open_loop)?;
            q.memory_bound_posterior = Some(b.posterior);
            q.memory_bound_prior_1step = Some(b.prior_1step);
            q.memory_bound_open_loop = Some(b.open_loop);
            q.memory_bound_posterior_pose_noise = Some(
                (POSE_NOISE_SDS.iter().zip(&b.pose_noise))
                    .map(|(&sd, &posterior)| PoseNoiseBound { sd, posterior })
                    .collect(),
            );
            q.posterior_reward_acc_by_view_age =
                Some(view_age_bins(&q.posterior_hits, &b.ago, eps));
            q.posterior_reward_acc_by_boundary_distance =
                Some(boundary_bins(&q.posterior_hits, &b.boundary, eps));
        }
    }
    let targets = report_targets(&static_map, &vol);
    let mut figures = Vec::new();
    if ev.figures {
        let recon_path = with_suffix(prefix, ".recon.png");
        reconstruction_figure(model, &volatile, frozen_lake, inputs.seed, dev, &recon_path)?;
        figures.push(recon_path);
        beat();
        let roll_path = with_suffix(prefix, ".rollout.png");
        rollout_figure(
            model,
            &statics,
            frozen_lake,
            ev.context,
            ev.open_loop,
            inputs.seed,
            dev,
            &roll_path,
        )?;
        figures.push(roll_path);
    }
    let prior_copy_mean = model.prior_copy.as_ref().map(|c| {
        let c = tensor_values(c.val());
        // The map variables' classes come first: as many as `post_map` has outputs.
        let m = (model.post_map.as_ref()).map_or(c.len(), |l| l.weight.dims()[1].min(c.len()));
        let mean = |v: &[f32]| {
            if v.is_empty() {
                0.0
            } else {
                v.iter().map(|x| *x as f64).sum::<f64>() / v.len() as f64
            }
        };
        [mean(&c[..m]), mean(&c[m..])]
    });
    Ok(QualityReport {
        static_map,
        volatile: vol,
        targets,
        figures,
        prior_copy_mean,
    })
}

/// The posterior reward-accuracy target of one setting: FrozenLake's 0.98; TileWorld's 0.95,
/// on volatile maps at most its memory bound less [`TILE_WORLD_VOLATILE_MARGIN`].
/// FrozenLake is told by its position accuracy (FrozenLake reports have one).
pub fn posterior_reward_target(q: &SettingQuality) -> f64 {
    match (q.position_acc, q.memory_bound_posterior) {
        (Some(_), _) => TARGET_POSTERIOR_REWARD,
        (None, Some(bound)) if q.volatility_every > 0 => {
            (bound - TILE_WORLD_VOLATILE_MARGIN).min(TARGET_POSTERIOR_REWARD_TILE_WORLD)
        }
        (None, _) => TARGET_POSTERIOR_REWARD_TILE_WORLD,
    }
}

/// The static-map targets checked on one setting's numbers (the report's last two fields are
/// left `true`; [`report_targets`] fills them).
pub fn targets_of(q: &SettingQuality) -> Targets {
    let position = q.position_acc.is_none_or(|p| p >= TARGET_POSITION);
    let posterior_reward = q.posterior_reward_acc >= posterior_reward_target(q);
    let prior_1step_reward = q.prior_1step_reward_acc >= TARGET_PRIOR_REWARD;
    Targets {
        posterior_reward,
        prior_1step_reward,
        position,
        volatile_prior_1step_reward: true,
        volatile_posterior: true,
        open_loop: true,
        all: posterior_reward && prior_1step_reward && position,
    }
}

/// Every target of a report: [`targets_of`] on the static maps, the volatile 1-step prior
/// (FrozenLake), the posterior reward and position on volatile maps, and the static open
/// loop after the horizon. FrozenLake is told by its position accuracy (FrozenLake reports
/// have one).
pub fn report_targets(static_map: &SettingQuality, volatile: &SettingQuality) -> Targets {
    let mut t = targets_of(static_map);
    let frozen_lake = static_map.position_acc.is_some();
    t.volatile_prior_1step_reward =
        !frozen_lake || volatile.prior_1step_reward_acc >= TARGET_VOLATILE_PRIOR_REWARD;
    let v = targets_of(volatile);
    t.volatile_posterior = v.posterior_reward && v.position;
    t.open_loop = static_map.open_loop_final_reward_acc >= open_loop_target(frozen_lake);
    t.all = t.all && t.volatile_prior_1step_reward && t.volatile_posterior && t.open_loop;
    t
}

/// The open-loop target after the horizon on static maps: FrozenLake's or TileWorld's.
pub fn open_loop_target(frozen_lake: bool) -> f64 {
    if frozen_lake {
        TARGET_OPEN_LOOP_FROZEN_LAKE
    } else {
        TARGET_OPEN_LOOP_TILE_WORLD
    }
}

/// Whether `q` meets every static-map target (what `train.early_stop` checks).
pub fn meets_targets(q: &SettingQuality) -> bool {
    targets_of(q).all
}

/// `prefix` with `suffix` appended to its file name.
pub fn with_suffix(prefix: &Path, suffix: &str) -> PathBuf {
    let mut s = prefix.as_os_str().to_owned();
    s.push(suffix);
    PathBuf::from(s)
}

/// Writes `img` as a PNG at `path` (creating its folder).
fn save_png(img: &RgbImage, path: &Path) -> Result<(), QualityError> {
    let err = |m: String| QualityError::Figure {
        path: path.to_path_buf(),
        message: m,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
    }
    img.write_png(path).map_err(|e| err(e.to_string()))
}

/// Fills the `w x h` rectangle at (`x`, `y`) of `img` (clipped).
fn rect(img: &mut RgbImage, x: usize, y: usize, w: usize, h: usize, rgb: [u8; 3]) {
    let (x, y) = (x as i64, y as i64);
    img.fill_rect(x, y, x + w as i64, y + h as i64, rgb);
}

/// Tile colours of the FrozenLake planes: frozen, hole, sub-goal, goal; the agent is drawn on
/// top in red with its plane's probability as opacity.
const PLANE_RGB: [[f32; 3]; 4] = [
    [210.0, 235.0, 255.0],
    [25.0, 45.0, 120.0],
    [250.0, 200.0, 30.0],
    [30.0, 170.0, 60.0],
];
const AGENT_RGB: [f32; 3] = [220.0, 20.0, 20.0];

/// Draws one observation (values or probabilities) with its top-left corner at (x, y).
fn draw_obs(
    c: &mut RgbImage,
    obs: &[f32],
    shape: [usize; 3],
    frozen_lake: bool,
    x: usize,
    y: usize,
    cell: usize,
) {
    let [ch, hh, ww] = shape;
    let plane = hh * ww;
    for r in 0..hh {
        for col in 0..ww {
            let i = r * ww + col;
            let rgb = if frozen_lake && ch >= 5 {
                let mut acc = [0f32; 3];
                let mut total = 0f32;
                for (p, colour) in PLANE_RGB.iter().enumerate() {
                    let w = obs[p * plane + i].clamp(0.0, 1.0);
                    total += w;
                    for j in 0..3 {
                        acc[j] += w * colour[j];
                    }
                }
                let base: Vec<f32> = acc
                    .iter()
                    .map(|v| if total > 0.0 { v / total } else { 255.0 })
                    .collect();
                let a = obs[AGENT_PLANE * plane + i].clamp(0.0, 1.0);
                [0, 1, 2].map(|j| ((1.0 - a) * base[j] + a * AGENT_RGB[j]) as u8)
            } else {
                [0, 1, 2].map(|j| (obs[(j % ch) * plane + i].clamp(0.0, 1.0) * 255.0) as u8)
            };
            rect(c, x + col * cell, y + r * cell, cell, cell, rgb);
        }
    }
}

/// Two rows, `cols` columns of observations: `top[j]` above `bottom[j]`.
fn two_rows(
    top: &[Vec<f32>],
    bottom: &[Vec<f32>],
    shape: [usize; 3],
    frozen_lake: bool,
    marks: &[bool],
    path: &Path,
) -> Result<(), QualityError> {
    let cell = if frozen_lake { 8 } else { 4 };
    let (w, h) = (shape[2] * cell, shape[1] * cell);
    let gap = 6;
    let (cw, ch) = (top.len() * (w + gap) + gap, 2 * (h + gap) + gap + 4);
    let mut c =
        RgbImage::new(cw as u64, ch as u64, 1, [255; 3]).map_err(|e| QualityError::Figure {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    for (j, obs) in top.iter().enumerate() {
        let x = gap + j * (w + gap);
        if marks.get(j).copied().unwrap_or(false) {
            // A map change at this step: a black bar above the column.
            rect(&mut c, x, 0, w, 4, [0, 0, 0]);
        }
        draw_obs(&mut c, obs, shape, frozen_lake, x, gap + 4, cell);
        if let Some(b) = bottom.get(j) {
            draw_obs(&mut c, b, shape, frozen_lake, x, 2 * gap + 4 + h, cell);
        }
    }
    save_png(&c, path)
}

/// True observations (top) and posterior reconstructions (bottom) of the first 10 steps of the
/// first volatile episode with a map change in them; a bar marks steps where the map changed.
pub fn reconstruction_figure(
    model: &Rssm,
    volatile: &[Episode],
    frozen_lake: bool,
    seed: u64,
    dev: &Device,
    path: &Path,
) -> Result<(), QualityError> {
    let steps = 10;
    let ep = volatile
        .iter()
        .find(|e| e.map_changed.iter().take(steps).any(|m| *m))
        .or(volatile.first())
        .ok_or_else(|| QualityError::Episodes("no volatile episode".into()))?;
    let mut rng = rng::stream(seed, EVAL_VOLATILE_AGENT, 1, Purpose::Latent);
    let mut tally = Tally::default();
    let one = std::slice::from_ref(ep);
    let f = filter(model, one, frozen_lake, &mut rng, dev, &mut tally);
    let n = steps.min(ep.len() + 1);
    let truth: Vec<Vec<f32>> = (0..n)
        .map(|t| {
            let mut v = Vec::new();
            ep.obs_into(t, &mut v);
            v
        })
        .collect();
    let recon: Vec<Vec<f32>> = f.recon.into_iter().take(n).collect();
    two_rows(
        &truth,
        &recon,
        model.shape().input.obs_shape,
        frozen_lake,
        &ep.map_changed[..n],
        path,
    )
}

/// True observations (top) and an imagined roll-out decoded to images (bottom): `horizon` steps
/// imagined with the real actions from the filtered state at `context` of a static episode.
#[allow(clippy::too_many_arguments)]
pub fn rollout_figure(
    model: &Rssm,
    statics: &[Episode],
    frozen_lake: bool,
    context: usize,
    horizon: usize,
    seed: u64,
    dev: &Device,
    path: &Path,
) -> Result<(), QualityError> {
    let ep = statics
        .first()
        .ok_or_else(|| QualityError::Episodes("no static episode".into()))?;
    if ep.len() < context + horizon {
        return Err(QualityError::Episodes(
            "episode shorter than the roll-out".into(),
        ));
    }
    let mut rng = rng::stream(seed, EVAL_STATIC_AGENT, 1, Purpose::Latent);
    let mut tally = Tally::default();
    let one = std::slice::from_ref(ep);
    let f = filter(model, one, frozen_lake, &mut rng, dev, &mut tally);
    let imagined: Vec<Vec<f32>> = open_loop(model, one, &f, context, horizon, false, &mut rng, dev)
        .into_iter()
        .map(|(_, _, r)| r)
        .collect();
    let truth: Vec<Vec<f32>> = (1..=horizon)
        .map(|k| {
            let mut v = Vec::new();
            ep.obs_into(context + k, &mut v);
            v
        })
        .collect();
    two_rows(
        &truth,
        &imagined,
        model.shape().input.obs_shape,
        frozen_lake,
        &[],
        path,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collect::Replay;
    use crate::collect::tests::corridor_episodes;
    use crate::train::Trainer;
    use pepper_shared::model::{EncoderKind, InputDims, ModelConfig, TrainConfig};

    fn spec() -> SettingSpec<'static> {
        SettingSpec {
            name: "static",
            volatility_every: 0,
            frozen_lake: false,
            context: 2,
            horizon: 4,
            seed: 3,
            probe: true,
            tile_floor: None,
        }
    }

    fn tiny() -> (ModelConfig, InputDims, TrainConfig) {
        let m = ModelConfig {
            latent_vars: 4,
            latent_classes: 4,
            deter: 16,
            hidden: 16,
            embed: 16,
            ensemble: 2,
            ensemble_hidden: 16,
            encoder: None,
            standardise: false,
            local_channels: None,
            skips: false,
            prior_copy: None,
            map_vars: None,
            map_decoder: false,
            map_keep: false,
            change_input: false,
            plane_reward: false,
            agent_decoder: Default::default(),
            dynamics_without_map: false,
            posterior_without_h: false,
            agent_plane_posterior: false,
            imagine_modes: false,
            map_prior_bias: false,
            posterior_modes: false,
            imagine_reencode: false,
            image_gaussian_sd: None,
            pose_grid: None,
        };
        let d = InputDims {
            obs_shape: [2, 1, 6],
            num_actions: 2,
            reward_cats: 2,
            encoder: EncoderKind::Mlp,
        };
        let t = TrainConfig {
            batch: 8,
            seq_len: 8,
            lr: 3e-3,
            ensemble_lr: 3e-3,
            episode_len: 16,
            ..TrainConfig::default()
        };
        (m, d, t)
    }

    #[test]
    fn the_agent_cell_is_read_off_the_agent_plane() {
        let shape = [5, 3, 4];
        let mut recon = vec![0.1f32; 5 * 12];
        recon[AGENT_PLANE * 12 + 7] = 0.9; // row 1, col 3
        recon[7] = 0.95; // a frozen tile there does not count
        let mut rng = rng::stream(0, 0, 0, Purpose::Latent);
        assert_eq!(predicted_cell(&recon, shape, &mut rng), Some(7));
        assert_eq!(predicted_cell(&recon[..40], shape, &mut rng), None);
        assert_eq!(cell_index([3.0, 1.0], 4), 7);
    }

    #[test]
    fn a_flat_agent_plane_names_a_random_cell_not_the_first() {
        // Every cell tied: the start cell (0) must not win every time.
        let shape = [5, 4, 4];
        let recon = vec![1.0f32; 5 * 16];
        let mut rng = rng::stream(0, 0, 0, Purpose::Latent);
        let picks: Vec<usize> = (0..200)
            .map(|_| predicted_cell(&recon, shape, &mut rng).unwrap())
            .collect();
        let zeros = picks.iter().filter(|c| **c == 0).count();
        assert!(
            (3..=30).contains(&zeros),
            "cell 0 named {zeros} times of 200"
        );
        assert!(picks.iter().all(|c| *c < 16));
        // A unique maximum is always named.
        let mut one = recon.clone();
        one[AGENT_PLANE * 16 + 9] = 1.5;
        assert!((0..20).all(|_| predicted_cell(&one, shape, &mut rng) == Some(9)));
    }

    #[test]
    fn true_frozen_lake_observations_give_the_true_cell() {
        let cfg = pepper_shared::env::EnvConfig {
            volatility_every: 3,
            ..Default::default()
        };
        let eps = collect::collect(&cfg, 4, 0, 0, 2, 30).unwrap();
        let shape = [5, 16, 16];
        for e in &eps {
            for t in 0..=e.len() {
                let mut obs = Vec::new();
                e.obs_into(t, &mut obs);
                assert_eq!(
                    predicted_cell(&obs, shape, &mut rng::stream(0, 0, 0, Purpose::Latent)),
                    Some(cell_index(e.positions[t], 16))
                );
                // The category is the tile plane set at that cell.
                let cell = cell_index(e.positions[t], 16);
                let cat = (0..4).find(|p| obs[p * 256 + cell] == 1.0).unwrap();
                assert_eq!(cat, e.categories[t] as usize);
                // The tile planes of the observation itself are all right, of its negation
                // all wrong, and the agent plane is not counted.
                assert_eq!(tile_hits(&obs, &obs, shape), (4 * 256, 4 * 256));
                let neg: Vec<f32> = obs.iter().map(|v| 1.0 - v).collect();
                assert_eq!(tile_hits(&neg, &obs, shape), (0, 4 * 256));
                let mut moved = obs.clone();
                moved[AGENT_PLANE * 256..].fill(1.0);
                assert_eq!(tile_hits(&moved, &obs, shape).0, 4 * 256);
            }
        }
    }

    #[test]
    fn the_decoded_category_is_the_tile_under_the_agent() {
        use pepper_shared::env::Environment;
        let mut env =
            pepper_shared::env::frozen_lake::on_map(&["SFFF", "FHUH", "FFFH", "HFFG"]).unwrap();
        let mut rng = <ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
        let mut step = env.reset(0);
        // RIGHT, DOWN: onto the hole at (1, 1); RIGHT: the sub-goal at (1, 2); then around.
        for a in [2, 1, 2, 2, 1, 1, 0, 3] {
            let got = decoded_category(&step.obs, [5, 4, 4], &mut rng);
            assert_eq!(got, Some(step.category), "{:?}", step.position);
            step = env.step(a);
        }
        assert_eq!(decoded_category(&[0.5; 12], [0, 2, 2], &mut rng), None);
    }

    #[test]
    fn a_trained_model_scores_better_than_an_untrained_one() {
        let (m, d, t) = tiny();
        let dev = Device::flex();
        let eval = corridor_episodes(6, 12);
        let mut tr = Trainer::new(&m, d, &t, 1, &dev).unwrap();
        let before = evaluate_setting(&tr.model(), &eval, spec(), &dev).unwrap();
        let replay = Replay::new(corridor_episodes(24, 16));
        for _ in 0..200 {
            tr.step(&replay).unwrap();
        }
        let after = evaluate_setting(&tr.model(), &eval, spec(), &dev).unwrap();
        for q in [&before, &after] {
            for x in [
                q.posterior_reward_acc,
                q.prior_1step_reward_acc,
                q.pixel_acc,
            ] {
                assert!((0.0..=1.0).contains(&x));
            }
            assert_eq!(q.open_loop_reward_acc.len(), 4);
            assert_eq!((q.episodes, q.steps_per_episode), (6, 13));
            assert!(q.position_acc.is_none());
            assert!(q.prior_1step_decoded_reward_acc.is_none());
        }
        assert!(after.posterior_reward_acc > 0.95, "{after:?}");
        assert!(
            after.prior_1step_reward_acc > before.prior_1step_reward_acc,
            "{before:?} {after:?}"
        );
        assert!(after.image_log_lik > before.image_log_lik);
        // Rollouts start at t0 = 2 and 7 (the last that fits 4 steps in 12).
        assert_eq!(after.rollouts, 12);
        let again = evaluate_setting(&tr.model(), &eval, spec(), &dev).unwrap();
        assert_eq!(again, after, "the report is deterministic");
        // With a beat: the same numbers, a beat after the filtering pass and after each of
        // the two open-loop starts (no probe off FrozenLake).
        let mut beats = 0;
        let beaten =
            evaluate_setting_with(&tr.model(), &eval, spec(), &dev, &mut || beats += 1).unwrap();
        assert_eq!(beaten, after);
        assert_eq!(beats, 1 + 2 + 1);
        assert_eq!(
            after.position_probe_acc, None,
            "no probe without a grid off FrozenLake"
        );
        // With the corridor as a 6 x 1 floor of places, as TileWorld's report passes its
        // floor: a probe of the agent's cell, beside the most frequent cell's share.
        let placed = SettingSpec {
            tile_floor: Some([6, 1]),
            ..spec()
        };
        let q = evaluate_setting(&tr.model(), &eval, placed, &dev).unwrap();
        let mut n = [0usize; 6];
        for e in &eval {
            e.positions.iter().for_each(|p| n[p[0] as usize] += 1);
        }
        let top = *n.iter().max().unwrap() as f64 / n.iter().sum::<usize>() as f64;
        assert_eq!(q.position_baseline, Some(top));
        // The posterior sample must carry the cell to decode its one-hot plane.
        let probe = q.position_probe_acc.unwrap();
        assert!(probe > top + 0.2, "probe {probe}, most frequent cell {top}");
        assert!(q.position_probe_h_acc.is_some());
        assert_eq!((q.position_acc, q.tile_plane_acc), (None, None));
    }

    /// The 4x4 lake of the recipe test, with or without the input standardisation, the local
    /// front-end and the agent-plane weight.
    fn lake_4x4(recipe: bool) -> TrainInputs {
        let mut env = pepper_shared::env::EnvConfig::default();
        env.frozen_lake.size = 4;
        env.frozen_lake.subgoals = 1;
        TrainInputs {
            name: "t4".into(),
            seed: 3,
            env,
            model: ModelConfig {
                latent_vars: 8,
                latent_classes: 8,
                deter: 32,
                hidden: 32,
                embed: 32,
                ensemble: 2,
                ensemble_hidden: 32,
                encoder: None,
                standardise: recipe,
                local_channels: recipe.then_some([16, 8]),
                skips: false,
                prior_copy: None,
                map_vars: None,
                map_decoder: false,
                map_keep: false,
                change_input: false,
                plane_reward: false,
                agent_decoder: Default::default(),
                dynamics_without_map: false,
                posterior_without_h: false,
                agent_plane_posterior: false,
                imagine_modes: false,
                map_prior_bias: false,
                posterior_modes: false,
                imagine_reencode: false,
                image_gaussian_sd: None,
                pose_grid: None,
            },
            train: TrainConfig {
                batch: 8,
                seq_len: 16,
                steps: 600,
                lr: 2e-3,
                ensemble_lr: 2e-3,
                kl_scale: 0.1,
                reward_scale: 10.0,
                agent_plane_scale: recipe.then_some(10.0),
                collect_episodes: 100,
                episode_len: 20,
                volatility_every: 5,
                heldout_episodes: 4,
                log_every: 600,
                eval: pepper_shared::model::EvalConfig {
                    episodes: 10,
                    episode_len: 20,
                    open_loop: 5,
                    context: 5,
                    figures: false,
                },
                ..TrainConfig::default()
            },
        }
    }

    #[test]
    fn a_tile_world_report_splits_every_posterior_hit_by_view_age_and_edge_distance() {
        let mut inputs = lake_4x4(false);
        inputs.env = EnvConfig {
            kind: EnvKind::TileWorld,
            ..EnvConfig::default()
        };
        inputs.train.volatility_every = 10;
        inputs.train.eval.episodes = 4;
        let dev = Device::flex();
        let dims = pepper_shared::model::input_dims(&inputs.env, &inputs.model).unwrap();
        let model = Rssm::new(&inputs.model, dims, &dev).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let r = report(&model, &inputs, &dir.path().join("tw"), &dev).unwrap();
        for q in [&r.static_map, &r.volatile] {
            let n: usize = q.posterior_hits.iter().map(Vec::len).sum();
            let bound = q.memory_bound_posterior.unwrap();
            for bins in [
                (q.posterior_reward_acc_by_view_age.as_ref().unwrap().iter())
                    .map(|b| (b.observations, b.posterior_reward_acc))
                    .collect::<Vec<_>>(),
                (q.posterior_reward_acc_by_boundary_distance
                    .as_ref()
                    .unwrap()
                    .iter())
                .map(|b| (b.observations, b.posterior_reward_acc))
                .collect(),
            ] {
                // Every observation is in one bin, and the bins average to the accuracy.
                assert_eq!(bins.iter().map(|b| b.0).sum::<usize>(), n, "{q:?}");
                let mean = bins.iter().map(|&(o, a)| o as f64 * a).sum::<f64>() / n as f64;
                assert!((mean - q.posterior_reward_acc).abs() < 1e-9, "{q:?}");
            }
            let noisy = q.memory_bound_posterior_pose_noise.as_ref().unwrap();
            let sds: Vec<f64> = noisy.iter().map(|b| b.sd).collect();
            assert_eq!(sds, POSE_NOISE_SDS.to_vec());
            assert!(
                noisy.iter().all(|b| b.posterior <= bound + 1e-12),
                "{noisy:?}"
            );
        }
    }

    #[test]
    fn the_recipe_localises_the_agent_on_a_4x4_lake_and_the_plain_elbo_does_not() {
        let dev = Device::flex();
        let quality = |recipe: bool| {
            let inputs = lake_4x4(recipe);
            let trained =
                crate::train::train_world_model(&inputs, &dev, &mut |_| {}, &mut |_| false)
                    .unwrap();
            let (statics, volatile) = eval_episodes(&inputs).unwrap();
            let spec = SettingSpec {
                name: "static",
                volatility_every: 0,
                frozen_lake: true,
                context: 5,
                horizon: 5,
                seed: inputs.seed,
                probe: true,
                tile_floor: None,
            };
            let s = evaluate_setting(&trained.model, &statics, spec, &dev).unwrap();
            let spec = SettingSpec {
                name: "volatile",
                volatility_every: 5,
                ..spec
            };
            (
                s,
                evaluate_setting(&trained.model, &volatile, spec, &dev).unwrap(),
            )
        };
        let (s, v) = quality(true);
        for q in [&s, &v] {
            let pos = q.position_acc.unwrap();
            assert!(pos >= 0.9, "{}: position {pos}", q.setting);
            assert!(pos > 2.0 * q.position_baseline.unwrap(), "{q:?}");
            assert!(q.posterior_reward_acc >= 0.95, "{q:?}");
            assert!(q.posterior_reward_acc > q.reward_base_rate, "{q:?}");
            assert!(q.position_probe_acc.unwrap() > 0.5, "{q:?}");
            // h alone, before o_t, carries some of the cell (test-sized training: well above
            // chance, 1/16, short of the probe with s).
            let from_h = q.position_probe_h_acc.unwrap();
            assert!(from_h > 2.0 / 16.0, "{q:?}");
            assert!(from_h < q.position_probe_acc.unwrap(), "{q:?}");
            let decoded = q.prior_1step_decoded_reward_acc.unwrap();
            assert!((0.0..=1.0).contains(&decoded), "{q:?}");
            // The map of the posterior reconstruction beats naming each plane's majority
            // value; the open-loop numbers come per imagined step.
            assert!(
                q.tile_plane_acc.unwrap() > q.tile_plane_base_rate.unwrap(),
                "{q:?}"
            );
            assert!((0.0..=1.0).contains(&q.deter_tile_plane_acc.unwrap()));
            assert!(
                (0.25..=1.0).contains(&q.open_loop_base_rate.unwrap()),
                "{q:?}"
            );
            for per_k in [
                &q.open_loop_tile_plane_acc,
                &q.open_loop_decoded_reward_acc,
                &q.open_loop_mode_reward_acc,
            ] {
                let per_k = per_k.as_ref().unwrap();
                assert_eq!(per_k.len(), 5, "{q:?}");
                assert!(per_k.iter().all(|x| (0.0..=1.0).contains(x)), "{q:?}");
            }
        }
        // Without the input transform and the agent-plane weight the same budget does not
        // localise the agent.
        let (s, _) = quality(false);
        assert!(s.position_acc.unwrap() < 0.6, "{s:?}");
        assert!(s.posterior_reward_acc < 0.95, "{s:?}");
    }

    #[test]
    fn figures_are_pngs_of_two_rows() {
        let (m, d, _) = tiny();
        let dev = Device::flex();
        let model = Rssm::new(&m, d, &dev).unwrap();
        let eps = corridor_episodes(2, 20);
        let dir = tempfile::tempdir().unwrap();
        let recon = dir.path().join("r.png");
        reconstruction_figure(&model, &eps, false, 1, &dev, &recon).unwrap();
        let roll = dir.path().join("o.png");
        rollout_figure(&model, &eps, false, 2, 5, 1, &dev, &roll).unwrap();
        for (path, cols) in [(recon, 10), (roll, 5)] {
            let bytes = std::fs::read(&path).unwrap();
            assert_eq!(&bytes[1..4], b"PNG");
            let w = u32::from_be_bytes([bytes[16], bytes[17], bytes[18], bytes[19]]) as usize;
            assert_eq!(w, cols * (6 * 4 + 6) + 6);
        }
        assert!(matches!(
            rollout_figure(
                &model,
                &eps,
                false,
                18,
                5,
                1,
                &dev,
                &dir.path().join("x.png")
            ),
            Err(QualityError::Episodes(_))
        ));
    }

    /// Two episodes of categories `[0, 1, 1, 0]` and `[2, 0, 0]` and the posterior's hits on
    /// them, for the binning tests.
    fn two_episodes_and_hits() -> ([Episode; 2], Vec<Vec<bool>>) {
        let ep = |cats: &[u8]| Episode {
            obs_len: 1,
            obs: vec![0; cats.len()],
            actions: vec![0; cats.len() - 1],
            categories: cats.to_vec(),
            positions: vec![[0.0; 2]; cats.len()],
            map_changed: vec![false; cats.len()],
        };
        let eps = [ep(&[0, 1, 1, 0]), ep(&[2, 0, 0])];
        let hits = vec![vec![false, true, false, true], vec![true, true, false]];
        (eps, hits)
    }

    #[test]
    fn view_age_bins_split_the_posterior_hits_by_frames_since_the_tile_was_in_view() {
        let (eps, hits) = two_episodes_and_hits();
        let ago = vec![
            vec![None, Some(1), Some(2), Some(12)],
            vec![None, Some(4), Some(0)],
        ];
        let bins = view_age_bins(&hits, &ago, &eps);
        let got: Vec<(&str, usize, f64, f64)> = bins
            .iter()
            .map(|b| {
                (
                    b.frames.as_str(),
                    b.observations,
                    b.posterior_reward_acc,
                    b.base_rate,
                )
            })
            .collect();
        assert_eq!(
            got,
            vec![
                ("0", 1, 0.0, 1.0),
                ("1-2", 2, 0.5, 1.0),
                ("3-5", 1, 1.0, 1.0),
                ("11+", 1, 1.0, 1.0),
                ("never", 2, 0.5, 0.5),
            ]
        );
    }

    #[test]
    fn boundary_bins_split_the_posterior_hits_by_distance_to_another_category() {
        let (eps, hits) = two_episodes_and_hits();
        let dist = vec![
            vec![Some(0.05), Some(0.1), Some(0.3), None],
            vec![Some(0.0), Some(2.5), Some(0.99)],
        ];
        let got: Vec<(String, usize, f64, f64)> = boundary_bins(&hits, &dist, &eps)
            .into_iter()
            .map(|b| (b.tiles, b.observations, b.posterior_reward_acc, b.base_rate))
            .collect();
        let want = [
            ("0-0.1", 2, 0.5, 0.5),
            ("0.1-0.25", 1, 1.0, 1.0),
            ("0.25-0.5", 1, 0.0, 1.0),
            ("0.5-1", 1, 0.0, 1.0),
            ("1+", 1, 1.0, 1.0),
            ("none", 1, 1.0, 1.0),
        ];
        let want: Vec<(String, usize, f64, f64)> = want
            .iter()
            .map(|&(l, n, a, b)| (l.to_string(), n, a, b))
            .collect();
        assert_eq!(got, want);
    }

    #[test]
    fn report_targets_add_the_volatile_prior_posterior_and_position_and_the_open_loop() {
        let good = SettingQuality {
            posterior_reward_acc: 0.99,
            prior_1step_reward_acc: 0.96,
            position_acc: Some(0.99),
            open_loop_final_reward_acc: 0.91,
            ..SettingQuality::default()
        };
        let vol = SettingQuality {
            prior_1step_reward_acc: 0.91,
            ..good.clone()
        };
        assert!(report_targets(&good, &vol).all);
        // The volatile 1-step prior is held to 0.90, not to the static 0.95.
        let weak = SettingQuality {
            prior_1step_reward_acc: 0.89,
            ..vol.clone()
        };
        let t = report_targets(&good, &weak);
        assert!(!t.volatile_prior_1step_reward && !t.all && t.open_loop);
        assert!(
            meets_targets(&good),
            "early stop looks at the static targets only"
        );
        let drift = SettingQuality {
            open_loop_final_reward_acc: 0.89,
            ..good.clone()
        };
        let t = report_targets(&drift, &vol);
        assert!(!t.open_loop && !t.all && t.prior_1step_reward);
        // The posterior and the position are held to their targets on volatile maps too.
        for lost in [
            SettingQuality {
                posterior_reward_acc: 0.97,
                ..vol.clone()
            },
            SettingQuality {
                position_acc: Some(0.9),
                ..vol.clone()
            },
        ] {
            let t = report_targets(&good, &lost);
            assert!(!t.volatile_posterior && !t.all && t.volatile_prior_1step_reward);
        }
        assert!(report_targets(&good, &vol).volatile_posterior);
        // TileWorld (no position): open loop against 0.85, no volatile prior target.
        let tile = SettingQuality {
            position_acc: None,
            open_loop_final_reward_acc: 0.86,
            ..good
        };
        let t = report_targets(&tile, &weak);
        assert!(t.open_loop && t.volatile_prior_1step_reward && t.all);
    }

    #[test]
    fn tile_world_posterior_targets_are_095_static_and_below_the_memory_bound_volatile() {
        let stat = SettingQuality {
            posterior_reward_acc: 0.96,
            prior_1step_reward_acc: 0.96,
            open_loop_final_reward_acc: 0.86,
            memory_bound_posterior: Some(1.0),
            ..SettingQuality::default()
        };
        assert_eq!(posterior_reward_target(&stat), 0.95);
        assert!(
            targets_of(&stat).all,
            "0.96 meets TileWorld's 0.95 (FrozenLake's is 0.98)"
        );
        let fl = SettingQuality {
            position_acc: Some(1.0),
            ..stat.clone()
        };
        assert_eq!(posterior_reward_target(&fl), TARGET_POSTERIOR_REWARD);
        assert!(!targets_of(&fl).posterior_reward);
        // Volatile maps: 0.05 below what an ideal observer reaches, 0.95 at most.
        let vol = |acc: f64, bound: f64| SettingQuality {
            volatility_every: 10,
            posterior_reward_acc: acc,
            memory_bound_posterior: Some(bound),
            ..stat.clone()
        };
        assert!((posterior_reward_target(&vol(0.0, 0.93)) - 0.88).abs() < 1e-12);
        assert_eq!(posterior_reward_target(&vol(0.0, 1.0)), 0.95);
        assert!(report_targets(&stat, &vol(0.89, 0.93)).volatile_posterior);
        assert!(!report_targets(&stat, &vol(0.87, 0.93)).volatile_posterior);
        // Without a bound (a report written before it) the static target stands.
        let old = SettingQuality {
            memory_bound_posterior: None,
            ..vol(0.9, 0.93)
        };
        assert!(!report_targets(&stat, &old).volatile_posterior);
    }

    #[test]
    fn memory_bounds_are_exact_on_fixed_starts_and_below_one_on_volatile_maps() {
        let tile = |k: u32| EnvConfig {
            kind: EnvKind::TileWorld,
            volatility_every: k,
            ..EnvConfig::default()
        };
        let (statics, volatile) = (tile(0), tile(10));
        let eps_s = collect::collect_spread(&statics, 9, 100, 12, 40).unwrap();
        let eps_v = collect::collect_spread(&volatile, 9, 200, 12, 40).unwrap();
        let s = memory_bounds(&statics, 9, 100, &eps_s, 5, 15).unwrap();
        let v = memory_bounds(&volatile, 9, 200, &eps_v, 5, 15).unwrap();
        // From the room's centre facing +x the first frame shows the start tile, and on a
        // static floor dead reckoning keeps every later tile known once seen.
        assert!(s.posterior > 0.99, "{s:?}");
        assert!(s.prior_1step > 0.9 && s.prior_1step <= s.posterior, "{s:?}");
        // Random starts and fresh floors leave tiles never in view.
        let base = {
            let cats: Vec<u8> = eps_v.iter().flat_map(|e| e.categories.clone()).collect();
            let top = (0..3)
                .map(|c| cats.iter().filter(|&&x| x == c).count())
                .max();
            top.unwrap() as f64 / cats.len() as f64
        };
        assert!(
            v.posterior < 0.99 && v.posterior > base,
            "{v:?}, base rate {base}"
        );
        assert!(v.prior_1step <= v.posterior && v.open_loop <= 1.0, "{v:?}");
        // A noisy position costs accuracy near tile boundaries, more the noisier it is, and
        // the observations' distances to another category say where.
        for b in [&s, &v] {
            assert_eq!(b.pose_noise.len(), POSE_NOISE_SDS.len());
            assert!(b.pose_noise[0] <= b.posterior + 1e-12, "{b:?}");
            assert!(b.pose_noise.windows(2).all(|w| w[1] < w[0]), "{b:?}");
            assert!(b.pose_noise[3] > base - 0.2, "{b:?}");
            assert_eq!(b.boundary.len(), b.ago.len());
        }
        let near = s.boundary.iter().flatten().flatten().filter(|&&d| d < 0.1);
        assert!(near.count() > 0, "the static walks cross tile boundaries");
        // The same episodes give the same bounds.
        assert_eq!(
            memory_bounds(&statics, 9, 100, &eps_s, 5, 15)
                .unwrap()
                .pose_noise,
            s.pose_noise
        );
        // An episode that does not replay (its actions changed) is an error.
        let mut bad = eps_v.clone();
        let e = &mut bad[3];
        for a in e.actions.iter_mut() {
            *a = 2;
        }
        assert!(matches!(
            memory_bounds(&volatile, 9, 200, &bad, 5, 15),
            Err(QualityError::Episodes(_))
        ));
        // Another config's episodes do not replay either.
        assert!(memory_bounds(&volatile, 10, 200, &eps_v, 5, 15).is_err());
    }
}
