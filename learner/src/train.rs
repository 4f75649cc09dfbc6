//! World-model training: the DreamerV2 ELBO over replayed random-policy sequences.
//!
//! Per minibatch of B windows of T steps (time-major, row `t*B + b`):
//! ```text
//! e_t   = enc(o_t)                                   all T*B rows at once
//! h_t   = gru(img_in(s_{t-1}, a_{t-1}), h_{t-1})      h_0 = 0, s_{-1} = 0, a_{-1} = 0
//! s_t   = onehot(k ~ q(.|h_t, e_t)) + q - sg(q)        straight-through sample (Gumbel-max)
//! image = mean_{t,b} sum_o ln Bernoulli(o | dec(h_t, s_t))
//!         (fitted as sum_o w_o ln Bernoulli(..), w = agent_plane_scale on FrozenLake's agent
//!          plane and 1 elsewhere, when `train.agent_plane_scale` is set)
//! rew   = mean_{t,b} ln Cat(r_t | rew(h_t, s_t))
//! kl    = a max(mean KL(sg(q)||p), free) + (1-a) max(mean KL(q||sg(p)), free),  p = p(.|h_t)
//! prew  = mean_{t,b} ln Cat(r_t | rew(h_t, s'_t)),  s'_t ~ p(.|h_t) straight-through
//!         (only with `train.prior_reward_scale` w; 0 otherwise)
//! pimg  = mean_{t,b} sum_o w_o ln Bernoulli(o_t | dec(h_t, s'_t)),  the same s'_t
//!         (only with `train.prior_image_scale` x; 0 otherwise)
//! orew  = mean_{k=1..T-1} mean_b ln Cat(r_k | rew(h'_k, s'_k)),  open loop from (h_0, s_0):
//!         h'_k = gru(img_in(s'_{k-1}, a_{k-1}), h'_{k-1}),  s'_k ~ p(.|h'_k) straight-through
//!         (only with `train.open_loop_reward_scale` u; 0 otherwise)
//! oimg  = mean_{k=1..T-1} mean_b sum_o w_o ln Bernoulli(o_k | dec(h'_k, s'_k)),  the same roll-out
//!         (only with `train.open_loop_image_scale` y; 0 otherwise)
//! dimg  = mean_{t,b} sum_o w_o ln Bernoulli(o_t | dec(h_t, 0)),  the deterministic state alone
//!         (only with `train.deter_image_scale` z; 0 otherwise)
//! odimg = mean_{k=1..T-1} mean_b sum_o w_o ln Bernoulli(o_k | dec(h'_k, 0)),  the same roll-out
//!         (only with `train.open_loop_deter_scale` q; 0 otherwise)
//! pose  = mean_{t,b} ln Cat(place_t | pose(h_t, s_t)),  the simulator's place of the agent
//!         (only with `train.pose_scale` g and `model.pose_grid`; 0 otherwise)
//! opose = mean_{k=1..T-1} mean_b ln Cat(place_k | pose(h'_k, s'_k)),  the same roll-out
//!         (only with `train.open_loop_pose_scale` j; 0 otherwise)
//! loss  = -image - reward_scale * rew + kl_scale * kl - w * prew - x * pimg - u * orew - y * oimg
//!         - z * dimg - q * odimg - g * pose - j * opose
//! ens   = sum_m mean (member_m(sg(h_t, s_t), a_t) - sg(e_{t+1}))^2     t < T-1
//! ```
//! The world model and the ensemble have their own Adam optimisers; each gradient is clipped to
//! a global norm (`g *= min(1, clip / ||g||_2)` over all of that optimiser's tensors).
//! Minibatches and Gumbel noise come from `rng::stream(seed, 0, i, Purpose::Train)` streams and
//! weights from a seeded ChaCha stream, so a run is a function of its configuration.

use std::time::Instant;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor, TensorData};
use pepper_shared::config::ConfigError;
use pepper_shared::env::{EnvConfig, EnvError};
use pepper_shared::infer::map_change;
use pepper_shared::model::loss::{
    balanced_kl_map, categorical_log_lik, image_log_lik, sample_with_modes,
};
use pepper_shared::model::rssm::OneHotLatent;
use pepper_shared::model::{InputDims, ModelConfig, ModelError, Rssm, TrainConfig, input_dims};
use pepper_shared::rng::{self, Purpose};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::collect::{self, Batch, Episode, Replay};

/// Agent index of the held-out episodes used for the held-out loss during training.
pub const HELDOUT_AGENT: u64 = 1 << 40;
/// First agent index of the static-map episodes of the quality report.
pub const EVAL_STATIC_AGENT: u64 = 2 << 40;
/// Agent index of the volatile-map episodes of the quality report.
pub const EVAL_VOLATILE_AGENT: u64 = 3 << 40;

/// Everything a training run depends on; the snapshot name hashes all of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainInputs {
    /// Model name, the prefix of the snapshot file.
    pub name: String,
    /// Run seed of data collection, initialisation and minibatches.
    pub seed: u64,
    /// The environment (its `volatility_every` is replaced by `train.volatility_every` for
    /// collection; the quality report uses 0 and `train.volatility_every`).
    pub env: EnvConfig,
    /// Architecture.
    pub model: ModelConfig,
    /// Training settings.
    pub train: TrainConfig,
}

impl TrainInputs {
    /// The training inputs of an experiment config: its seed, environment, model and training
    /// sections, named after the environment (`frozen-lake`, `tile-world`), so experiments that
    /// share environment, model and training settings share one snapshot.
    pub fn of(cfg: &pepper_shared::config::ExperimentConfig) -> Self {
        Self {
            name: match cfg.env.kind {
                pepper_shared::env::EnvKind::FrozenLake => "frozen-lake".into(),
                pepper_shared::env::EnvKind::TileWorld => "tile-world".into(),
            },
            seed: cfg.seed,
            env: cfg.env.clone(),
            model: cfg.model.clone(),
            train: cfg.train.clone(),
        }
    }

    /// Validates every section.
    pub fn validate(&self) -> Result<(), TrainError> {
        self.env.validate().map_err(EnvError::from)?;
        self.model.validate().map_err(ModelError::Config)?;
        self.train.validate().map_err(ModelError::Config)?;
        if let Some(w) = self.train.agent_plane_scale
            && self.env.kind != pepper_shared::env::EnvKind::FrozenLake
        {
            return Err(ModelError::Config(ConfigError::new(
                "train.agent_plane_scale",
                w,
                "only with env.kind = \"frozen_lake\" (its observation's agent plane)",
            ))
            .into());
        }
        if self.train.tile_plane_scale.is_some()
            && self.env.kind != pepper_shared::env::EnvKind::FrozenLake
        {
            return Err(ModelError::Config(ConfigError::new(
                "train.tile_plane_scale",
                "set",
                "only with env.kind = \"frozen_lake\" (its observation's tile planes)",
            ))
            .into());
        }
        let pose_on = self.train.pose_scale.is_some() || self.train.open_loop_pose_scale.is_some();
        match self.model.pose_grid {
            None if pose_on => {
                return Err(ModelError::Config(ConfigError::new(
                    "model.pose_grid",
                    "absent",
                    "[cols, rows] of the floor when train.pose_scale or \
                     train.open_loop_pose_scale is set (the pose head's classes)",
                ))
                .into());
            }
            Some(grid) => {
                let want = self.place_grid()?;
                if grid != want {
                    return Err(ModelError::Config(ConfigError::new(
                        "model.pose_grid",
                        format!("[{}, {}]", grid[0], grid[1]),
                        format!(
                            "[{}, {}], this environment's [cols, rows]",
                            want[0], want[1]
                        ),
                    ))
                    .into());
                }
            }
            None => {}
        }
        Ok(())
    }

    /// The environment's grid of agent places `[cols, rows]`: TileWorld's floor, FrozenLake's
    /// lake.
    pub fn place_grid(&self) -> Result<[usize; 2], EnvError> {
        Ok(match self.env.kind {
            pepper_shared::env::EnvKind::TileWorld => {
                let tw = pepper_shared::env::TileWorld::new(&self.env, self.seed, 0)?;
                [tw.original().cols(), tw.original().rows()]
            }
            pepper_shared::env::EnvKind::FrozenLake => {
                let [_, rows, cols] = input_dims(&self.env, &self.model)?.obs_shape;
                [cols, rows]
            }
        })
    }

    /// The first 8 hex digits of the sha256 of everything that changes the trained weights
    /// (name, seed, env, model, train without `out_dir`, `log_every` and `eval`).
    pub fn hash8(&self) -> String {
        let mut key = self.clone();
        key.train.out_dir = String::new();
        key.train.log_every = 1;
        key.train.eval = Default::default();
        // Serialising plain config structs cannot fail; an empty key would only merge names.
        let text = serde_json::to_string(&key).unwrap_or_default();
        pepper_shared::digest::hash8(text.as_bytes())
    }

    /// The training environment: the configured one with `volatility_every =
    /// train.volatility_every` and random starts when volatile.
    pub fn train_env(&self) -> EnvConfig {
        let mut env = self.env.clone();
        env.volatility_every = self.train.volatility_every;
        env.random_start = Some(self.train.volatility_every > 0);
        env
    }

    /// The environment of collected episode `index` (training or held-out): the training
    /// environment, without its map changes when `train.static_share` makes the episode static
    /// (it keeps the random start, so static episodes visit the cells the volatile ones do,
    /// unless `train.static_fixed_start` puts it at the environment's fixed start).
    pub fn episode_env(&self, index: u64) -> EnvConfig {
        let mut env = self.train_env();
        if self.train.is_static_episode(index) {
            env.volatility_every = 0;
            if self.train.static_fixed_start {
                env.random_start = Some(false);
            }
        }
        env
    }

    /// The static-map evaluation environment (fixed start).
    pub fn static_env(&self) -> EnvConfig {
        let mut env = self.env.clone();
        env.volatility_every = 0;
        env.random_start = Some(false);
        env
    }
}

/// Why training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The environment could not be built.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The model could not be built.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// No stored episode is long enough for a window.
    #[error("no episode has {0} steps for a training window")]
    NoData(usize),
    /// A loss became NaN or infinite.
    #[error(
        "training diverged at step {step}: loss {loss} (image {}, reward {}, kl {}, ensemble {})",
        terms.image, terms.reward, terms.kl, terms.ensemble
    )]
    Diverged {
        /// Update index.
        step: u64,
        /// The loss value.
        loss: f32,
        /// Every term of that minibatch, to tell which one overflowed.
        terms: Box<Losses>,
    },
    /// A checkpoint to resume from is unusable.
    #[error("cannot resume training: {0}")]
    Resume(String),
    /// The gradients were not finite for too many updates in a row (each was skipped).
    #[error(
        "training diverged at step {step}: {in_a_row} updates in a row had non-finite gradients \
         (try a lower train.lr or train.grad_clip)"
    )]
    NonFiniteGradients {
        /// Update index.
        step: u64,
        /// Consecutive skipped updates.
        in_a_row: u32,
    },
}

/// Updates in a row whose gradients may be non-finite (and are skipped) before training stops.
pub const MAX_NON_FINITE_IN_A_ROW: u32 = 10;

/// Keeps a non-finite gradient out of the parameters: Adam would turn one infinite element into
/// NaN weights for good, and clipping cannot scale an infinite norm. An update whose model or
/// ensemble gradient norm is not finite is skipped (the step counter still advances, so the
/// minibatch sequence is unchanged); [`MAX_NON_FINITE_IN_A_ROW`] skips in a row stop training.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GradGuard {
    /// Updates skipped so far.
    pub skipped: u64,
    /// Of them, the current run of consecutive ones.
    pub in_a_row: u32,
}

impl GradGuard {
    /// Records the gradient norms of one update; `Ok(true)`: apply it, `Ok(false)`: skip it,
    /// `Err(n)`: `n` non-finite updates in a row, stop.
    pub fn admit(&mut self, norms: &[f32]) -> Result<bool, u32> {
        if norms.iter().all(|n| n.is_finite()) {
            self.in_a_row = 0;
            return Ok(true);
        }
        self.skipped += 1;
        self.in_a_row += 1;
        if self.in_a_row >= MAX_NON_FINITE_IN_A_ROW {
            return Err(self.in_a_row);
        }
        Ok(false)
    }
}

/// Loss terms of one minibatch (means per step; `image` and `reward` are log-likelihoods).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Losses {
    /// The world-model loss `-image - reward_scale * reward + kl_scale * kl_loss`.
    pub total: f32,
    /// Image log-likelihood per step (sum over O).
    pub image: f32,
    /// Reward-category log-likelihood per step.
    pub reward: f32,
    /// Mean KL(post || prior) per step (nats, before free nats).
    pub kl: f32,
    /// The balanced, free-nats KL loss.
    pub kl_loss: f32,
    /// Ensemble loss (sum over members of the mean squared error).
    pub ensemble: f32,
    /// Global gradient norm of the world model before clipping (0 when not training).
    pub grad_norm: f32,
}

/// The loss tensors of one minibatch.
struct LossTensors {
    model: Tensor<1>,
    ensemble: Tensor<1>,
    image: Tensor<1>,
    reward: Tensor<1>,
    kl: Tensor<1>,
    kl_loss: Tensor<1>,
}

fn scalar(t: Tensor<1>) -> f32 {
    t.into_scalar::<f32>()
}

/// Onehot rows `[N, n]` of `idx` (each `< n`).
fn onehot_rows(idx: &[usize], n: usize, dev: &Device) -> Tensor<2> {
    let mut data = vec![0f32; idx.len() * n];
    for (r, &i) in idx.iter().enumerate() {
        data[r * n + i.min(n - 1)] = 1.0;
    }
    Tensor::from_data(TensorData::new(data, [idx.len(), n]), dev)
}

/// The filtered window of one minibatch: the posterior pass over its T steps.
struct Filtered {
    /// h_t of every step, `[T*B, Hd]` (time-major).
    hs: Tensor<2>,
    /// Posterior logits of every step, `[T*B, V, K]`.
    posts: Tensor<3>,
    /// The posterior samples s_t of every step (straight-through to their probabilities).
    lat: OneHotLatent,
    /// Their classes `[T*B*V]`.
    classes: Vec<u16>,
    /// `(h_0, s_0)`: where the open-loop term starts.
    first: Option<(Tensor<2>, OneHotLatent)>,
}

/// The posterior pass over a window: `h_t = gru(img_in(s_{t-1}, a_{t-1}), h_{t-1})` from
/// `h_0`'s zero input, `s_t ~ q(s | h_t, e_t)` by Gumbel-max, straight-through to
/// `softmax(post)`. embed: `[T*B, E]`, act: `[T*B, A]` (time-major, `b` windows).
fn filter_window(
    model: &Rssm,
    (embed, map): (&Tensor<2>, Option<&Tensor<2>>),
    act: &Tensor<2>,
    (t, b): (usize, usize),
    noise: &mut ChaCha8Rng,
    dev: &Device,
) -> Filtered {
    let sh = model.shape();
    let (v, k, s_len, a_len) = (
        sh.latent_vars,
        sh.latent_classes,
        sh.stoch(),
        sh.num_actions(),
    );
    let mut h = Tensor::<2>::zeros([b, sh.deter], dev);
    let mut prev: Option<OneHotLatent> = None;
    let mut hs = Vec::with_capacity(t);
    let mut posts = Vec::with_capacity(t);
    let mut probs = Vec::with_capacity(t);
    let mut classes = Vec::with_capacity(t * b * v);
    let mut first = None;
    // c_{t-1}: the map's change between s_{t-2} and s_{t-1} (`model.change_input`; 0 for the
    // first two steps).
    let mut change = vec![0.0f32; b];
    for step in 0..t {
        let a_prev = if step == 0 {
            Tensor::<2>::zeros([b, a_len], dev)
        } else {
            act.clone().narrow(0, (step - 1) * b, b)
        };
        h = model.img_step_sparse(h, prev.as_ref(), model.with_change(a_prev, &change));
        let post = model.post_logits_map(
            h.clone(),
            embed.clone().narrow(0, step * b, b),
            map.map(|m| m.clone().narrow(0, step * b, b)),
        );
        // s_t ~ q(s | h_t, e_t) by Gumbel-max (the map variables' mode with `model.map_keep`);
        // straight-through to p = softmax(post).
        let idx = sample_with_modes(&post, model.posterior_mode_vars(), noise);
        let p = softmax(post.clone(), 2).reshape([b, s_len]);
        let s = OneHotLatent::new(&idx, b, v, k, Some(p.clone()), dev);
        if step == 0 {
            first = Some((h.clone(), s.clone()));
        } else if model.shape().change_input {
            let last = &classes[(step - 1) * b * v..];
            map_change(last, &idx, v, model.mode_vars(), &mut change);
        }
        prev = Some(s);
        classes.extend_from_slice(&idx);
        hs.push(h.clone());
        posts.push(post);
        probs.push(p);
    }
    let lat = OneHotLatent::new(&classes, t * b, v, k, Some(Tensor::cat(probs, 0)), dev);
    Filtered {
        hs: Tensor::cat(hs, 0),
        posts: Tensor::cat(posts, 0),
        lat,
        classes,
        first,
    }
}

/// The fitted image term: with `agent_plane_scale` w (FrozenLake), the last of the five
/// planes (the agent's cell) counts w times, and with `tile_plane_scale` u the tile plane
/// `p < 4` counts `u_p` times,
///   `fit = image + sum_p (w_p - 1) mean sum_{o in plane p} ln Bernoulli(o | dec)`.
/// logits, obs: `[N, O]`; `image` is the plain mean log-likelihood.
fn fitted_image(
    cfg: &TrainConfig,
    sd: Option<f32>,
    logits: Tensor<2>,
    obs: Tensor<2>,
    image: Tensor<1>,
) -> Tensor<1> {
    let o = obs.dims()[1];
    let planes = pepper_shared::env::frozen_lake::NUM_PLANES;
    let plane = o / planes;
    let tiles = cfg.tile_plane_scale.unwrap_or([1.0; 4]);
    let weights = tiles
        .into_iter()
        .chain([cfg.agent_plane_scale.unwrap_or(1.0)]);
    let mut fit = image;
    for (p, w) in weights.enumerate() {
        if w != 1.0 {
            let ll = image_log_lik(
                logits.clone().narrow(1, p * plane, plane),
                obs.clone().narrow(1, p * plane, plane),
                sd,
            );
            fit = fit + ll.mean() * (w - 1.0);
        }
    }
    fit
}

/// The 1-step prior terms: `s'_t ~ p(s | h_t)` straight-through (one draw for both),
///   `prior_reward = mean ln Cat(r_t | rew(h_t, s'_t))` (with `prior_reward_scale` w),
///   `prior_image = fit of dec(h_t, s'_t) to o_t` (with `prior_image_scale` x, fitted as
///   [`fitted_image`]); returns `w * prior_reward + x * prior_image`, `None` when both are off.
/// hs: `[N, Hd]`, prior: `[N, V, K]`, cats: `[N, C]` one-hot, obs: `[N, O]`.
fn prior_terms(
    model: &Rssm,
    cfg: &TrainConfig,
    hs: Tensor<2>,
    prior: &Tensor<3>,
    (cats, obs): (Tensor<2>, Tensor<2>),
    noise: &mut ChaCha8Rng,
    dev: &Device,
) -> Option<Tensor<1>> {
    if cfg.prior_reward_scale.is_none() && cfg.prior_image_scale.is_none() {
        return None;
    }
    let [n, v, k] = prior.dims();
    // The map variables take the prior's mode (`model.map_keep`), as in imagination.
    let idx = sample_with_modes(prior, model.mode_vars(), noise);
    let p = softmax(prior.clone(), 2).reshape([n, v * k]);
    let prior_lat = OneHotLatent::new(&idx, n, v, k, Some(p), dev);
    let mut sum = Tensor::<1>::zeros([1], dev);
    if let Some(w) = cfg.prior_reward_scale {
        sum =
            sum + categorical_log_lik(model.reward_sparse(hs.clone(), &prior_lat), cats).mean() * w;
    }
    if let Some(x) = cfg.prior_image_scale {
        sum = sum + image_fit(model, cfg, hs, &prior_lat, obs) * x;
    }
    Some(sum)
}

/// The fitted image term of `dec(h, s)` against `obs` ([`fitted_image`]).
/// hs: `[N, Hd]`, lat: N samples, obs: `[N, O]`.
fn image_fit(
    model: &Rssm,
    cfg: &TrainConfig,
    hs: Tensor<2>,
    lat: &OneHotLatent,
    obs: Tensor<2>,
) -> Tensor<1> {
    let logits = model.decode_sparse(hs, lat);
    let sd = model.shape().image_sd;
    let image = image_log_lik(logits.clone(), obs.clone(), sd).mean();
    fitted_image(cfg, sd, logits, obs, image)
}

/// The fitted image term of the recurrent state alone, `dec(h, 0)` (the latent sample replaced
/// by zeros), against `obs` ([`fitted_image`]). hs: `[N, Hd]`, obs: `[N, O]`.
fn deter_fit(model: &Rssm, cfg: &TrainConfig, hs: Tensor<2>, obs: Tensor<2>) -> Tensor<1> {
    let logits = model.decode_deter(hs);
    let sd = model.shape().image_sd;
    let image = image_log_lik(logits.clone(), obs.clone(), sd).mean();
    fitted_image(cfg, sd, logits, obs, image)
}

/// The open-loop terms from `(h_0, s_0)` along the window's actions:
///   `h'_k = gru(img_in(s'_{k-1}, a_{k-1}), h'_{k-1})`, `s'_k ~ p(s | h'_k)` straight-through,
///   `open_reward = mean_{k=1..T-1} mean_b ln Cat(r_k | rew(h'_k, s'_k))` (weight u =
///   `open_loop_reward_scale`) and `open_image = mean_{k=1..T-1}` of the fitted image term of
///   `dec(h'_k, s'_k)` against `o_k` (weight y = `open_loop_image_scale`) and `open_deter`, the
///   same of `dec(h'_k, 0)` (weight q = `open_loop_deter_scale`) and `open_pose =
///   mean_{k=1..T-1} mean_b ln Cat(place_k | pose(h'_k, s'_k))` (weight j =
///   `open_loop_pose_scale`, with `places`); returns `u * open_reward + y * open_image + q *
///   open_deter + j * open_pose` (an unset scale is 0).
/// act, cats, obs, places: `[T*B, A]`, `[T*B, C]` one-hot, `[T*B, O]`, `[T*B, cols * rows]`
/// one-hot (time-major, `b` windows).
#[allow(clippy::too_many_arguments)]
fn open_loop_terms(
    model: &Rssm,
    cfg: &TrainConfig,
    ((h0, s0), s0_classes): ((Tensor<2>, OneHotLatent), &[u16]),
    act: &Tensor<2>,
    (cats, obs, places): (&Tensor<2>, &Tensor<2>, Option<&Tensor<2>>),
    (t, b): (usize, usize),
    noise: &mut ChaCha8Rng,
    dev: &Device,
) -> Tensor<1> {
    let sh = model.shape();
    let (v, k) = (sh.latent_vars, sh.latent_classes);
    let (mut hk, mut sk) = (h0, s0);
    let mut last = s0_classes.to_vec();
    // The map's change fed into each imagined step (0 into the first, as in the window).
    let mut change = vec![0.0f32; b];
    let mut sum = Tensor::<1>::zeros([1], dev);
    for step in 1..t {
        let a = model.with_change(act.clone().narrow(0, (step - 1) * b, b), &change);
        hk = model.img_step_sparse(hk, Some(&sk), a);
        let pl = model.prior_logits_sparse(hk.clone(), Some(&sk));
        let idx = sample_with_modes(&pl, model.mode_vars(), noise);
        if model.shape().change_input {
            map_change(&last, &idx, v, model.mode_vars(), &mut change);
            last.clone_from(&idx);
        }
        let p = softmax(pl, 2).reshape([b, v * k]);
        sk = OneHotLatent::new(&idx, b, v, k, Some(p), dev);
        if let Some(u) = cfg.open_loop_reward_scale {
            let want = cats.clone().narrow(0, step * b, b);
            sum = sum + categorical_log_lik(model.reward_sparse(hk.clone(), &sk), want).mean() * u;
        }
        let want = || obs.clone().narrow(0, step * b, b);
        if let Some(y) = cfg.open_loop_image_scale {
            sum = sum + image_fit(model, cfg, hk.clone(), &sk, want()) * y;
        }
        if let Some(q) = cfg.open_loop_deter_scale {
            sum = sum + deter_fit(model, cfg, hk.clone(), want()) * q;
        }
        if let (Some(j), Some(places)) = (cfg.open_loop_pose_scale, places)
            && let Some(logits) = model.pose_sparse(hk.clone(), &sk)
        {
            let want = places.clone().narrow(0, step * b, b);
            sum = sum + categorical_log_lik(logits, want).mean() * j;
        }
    }
    sum / (t.max(2) - 1) as f64
}

/// The ensemble loss: from `sg(h_t, s_t)` and `a_t` predict `sg(e_{t+1})`, `t = 0..T-2`,
/// summed over members of the mean squared error. embed: `[T*B, E]`, act: `[T*B, A]`.
fn ensemble_loss(
    model: &Rssm,
    f: &Filtered,
    embed: Tensor<2>,
    act: Tensor<2>,
    (t, b): (usize, usize),
    dev: &Device,
) -> Tensor<1> {
    let sh = model.shape();
    let (v, k) = (sh.latent_vars, sh.latent_classes);
    let n = (t - 1) * b;
    let lat_in = OneHotLatent::new(&f.classes[..n * v], n, v, k, None, dev);
    let h_in = f.hs.clone().narrow(0, 0, n).detach();
    let target = embed.narrow(0, b, n).detach();
    model
        .ensemble_sparse(h_in, &lat_in, act.narrow(0, 0, n))
        .into_iter()
        .map(|p| (p - target.clone()).powi_scalar(2).mean())
        .reduce(|x, y| x + y)
        .unwrap_or_else(|| Tensor::zeros([1], dev))
}

/// The ELBO and ensemble losses of `batch` under `model` (see the module docs).
///
/// Latent samples stay sparse ([`OneHotLatent`]): every layer reading `s` gathers V weight
/// rows instead of multiplying a one-hot [N, S] matrix; the straight-through gradient still
/// reaches the posterior probabilities. Noise is drawn in a fixed order: the posterior pass,
/// the 1-step prior term, the open-loop term.
fn elbo(
    model: &Rssm,
    batch: &Batch,
    cfg: &TrainConfig,
    noise: &mut ChaCha8Rng,
    dev: &Device,
) -> LossTensors {
    let sh = model.shape();
    let (b, t, o) = (batch.batch, batch.seq_len, batch.obs_len);
    let obs = Tensor::<2>::from_data(TensorData::new(batch.obs.clone(), [t * b, o]), dev);
    let act = onehot_rows(&batch.actions, sh.num_actions(), dev);
    let cats = onehot_rows(&batch.categories, sh.reward_cats(), dev);
    // The pose term's targets: the simulator's place of the agent, one-hot over the grid.
    let places = sh
        .pose_grid
        .filter(|_| cfg.pose_scale.is_some() || cfg.open_loop_pose_scale.is_some())
        .map(|grid| {
            let idx: Vec<usize> = (batch.positions.iter())
                .map(|p| Rssm::pose_class(*p, grid))
                .collect();
            onehot_rows(&idx, grid[0] * grid[1], dev)
        });
    let embed = model.encode_for_training(obs.clone());
    let map = model.map_logits(obs.clone());
    let f = filter_window(model, (&embed, map.as_ref()), &act, (t, b), noise, dev);
    // The latent fed into each step: zeros before the first, s_{t-1} after (sticky or gated
    // prior only).
    let prev = model.prior_reads_prev().then(|| {
        let zeros = Tensor::<2>::zeros([b, sh.stoch()], dev);
        match t {
            1 => zeros,
            _ => Tensor::cat(vec![zeros, f.lat.dense().narrow(0, 0, (t - 1) * b)], 0),
        }
    });
    let prior = model.prior_logits(f.hs.clone(), prev);

    let logits = model.decode_sparse(f.hs.clone(), &f.lat);
    let image = image_log_lik(logits.clone(), obs.clone(), sh.image_sd).mean();
    // With `model.plane_reward` the reward is read off these same logits (not decoded twice).
    let reward_logits = if sh.plane_reward {
        model.reward_of_planes(logits.clone())
    } else {
        model.reward_sparse(f.hs.clone(), &f.lat)
    };
    let fit = fitted_image(cfg, sh.image_sd, logits, obs.clone(), image.clone());
    let reward = categorical_log_lik(reward_logits, cats.clone()).mean();
    let prior_fit = prior_terms(
        model,
        cfg,
        f.hs.clone(),
        &prior,
        (cats.clone(), obs.clone()),
        noise,
        dev,
    );
    let open_on = cfg.open_loop_reward_scale.is_some()
        || cfg.open_loop_image_scale.is_some()
        || cfg.open_loop_deter_scale.is_some()
        || (cfg.open_loop_pose_scale.is_some() && places.is_some());
    let open_fit = match f.first.clone() {
        Some(first) if open_on && t > 1 => Some(open_loop_terms(
            model,
            cfg,
            (first, &f.classes[..b * sh.latent_vars]),
            &act,
            (&cats, &obs, places.as_ref()),
            (t, b),
            noise,
            dev,
        )),
        _ => None,
    };
    let pose_term = match (cfg.pose_scale, places) {
        (Some(g), Some(places)) => model
            .pose_sparse(f.hs.clone(), &f.lat)
            .map(|logits| categorical_log_lik(logits, places).mean() * g),
        _ => None,
    };
    let deter_term = cfg
        .deter_image_scale
        .map(|z| deter_fit(model, cfg, f.hs.clone(), obs.clone()) * z);
    let (kl_loss, kl) = balanced_kl_map(
        f.posts.clone(),
        prior,
        model.mode_vars(),
        cfg.kl_balance,
        cfg.free_nats,
    );
    let mut total = fit.neg() - reward.clone() * cfg.reward_scale + kl_loss.clone() * cfg.kl_scale;
    for term in [prior_fit, open_fit, deter_term, pose_term]
        .into_iter()
        .flatten()
    {
        total = total - term;
    }
    let ensemble = ensemble_loss(model, &f, embed, act, (t, b), dev);
    LossTensors {
        model: total,
        ensemble,
        image,
        reward,
        kl,
        kl_loss,
    }
}

/// The losses and gradients of one block of a minibatch.
struct BlockGradients {
    losses: Losses,
    model: GradientsParams,
    ens: GradientsParams,
}

/// The ELBO and ensemble losses of `batch` under `model` and their gradients, split into the
/// world model's (`ids.0`) and the ensemble's (`ids.1`) parameters.
fn block_gradients(
    model: &Rssm,
    batch: &Batch,
    cfg: &TrainConfig,
    noise: &mut ChaCha8Rng,
    dev: &Device,
    ids: (&[ParamId], &[ParamId]),
) -> BlockGradients {
    let l = elbo(model, batch, cfg, noise, dev);
    let losses = Losses {
        total: scalar(l.model.clone()),
        image: scalar(l.image),
        reward: scalar(l.reward),
        kl: scalar(l.kl),
        kl_loss: scalar(l.kl_loss),
        ensemble: scalar(l.ensemble.clone()),
        grad_norm: 0.0,
    };
    if !losses.total.is_finite() || !losses.ensemble.is_finite() {
        // The update is refused; no gradient is needed.
        return BlockGradients {
            losses,
            model: GradientsParams::new(),
            ens: GradientsParams::new(),
        };
    }
    let mut grads = (l.model + l.ensemble).backward();
    BlockGradients {
        model: GradientsParams::from_params(&mut grads, model, ids.0),
        ens: GradientsParams::from_params(&mut grads, model, ids.1),
        losses,
    }
}

/// The mean of the blocks' losses (the losses themselves for one block).
fn mean_losses<'a>(parts: impl Iterator<Item = &'a Losses>) -> Losses {
    let mut acc = Losses::default();
    let mut n = 0usize;
    for p in parts {
        add(&mut acc, p);
        n += 1;
    }
    if n > 1 {
        scaled(&acc, 1.0 / n as f32)
    } else {
        acc
    }
}

/// Maps a module to a copy whose trainable parameters are new autodiff leaves with the same
/// ids and values: a forward pass on the copy builds a graph of its own that no other copy's
/// pass shares, so copies can run forward and backward on separate threads.
struct FreshLeaves;

impl ModuleMapper for FreshLeaves {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.map(|t| {
            if t.is_require_grad() {
                t.detach().require_grad()
            } else {
                t
            }
        })
    }
}

/// Adds `w` times the gradients of `from` to those of `into`, for the visited parameters.
struct AddScaled<'a> {
    into: &'a mut GradientsParams,
    from: &'a GradientsParams,
    w: f32,
}

impl ModuleVisitor for AddScaled<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.from.get::<D>(param.id) {
            let g = g.mul_scalar(self.w);
            let sum = match self.into.remove::<D>(param.id) {
                Some(acc) => acc + g,
                None => g,
            };
            self.into.register::<D>(param.id, sum);
        }
    }
}

/// Collects the ids of every float parameter.
#[derive(Default)]
struct Ids(Vec<ParamId>);

impl ModuleVisitor for Ids {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.id);
    }
}

/// Sums the squares of the gradients of the visited parameters.
struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    parts: Vec<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            self.parts.push(g.powi_scalar(2).sum());
        }
    }
}

/// Multiplies the gradients of the visited parameters by `scale`.
struct Scale<'a> {
    grads: &'a mut GradientsParams,
    scale: f32,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register::<D>(param.id, g.mul_scalar(self.scale));
        }
    }
}

/// Clips `grads` to global norm `clip`: `g *= min(1, clip / ||g||)`, `||g||^2 = sum of every
/// squared element of every tensor`. Returns the norm before clipping.
pub fn clip_global_norm<M: Module>(module: &M, grads: &mut GradientsParams, clip: f64) -> f32 {
    let mut sq = SquaredNorm {
        grads,
        parts: Vec::new(),
    };
    module.visit(&mut sq);
    let Some(total) = sq.parts.into_iter().reduce(|a, b| a + b) else {
        return 0.0;
    };
    let norm = scalar(total).sqrt();
    if norm.is_finite() && norm as f64 > clip {
        let scale = (clip / (norm as f64 + 1e-6)) as f32;
        module.visit(&mut Scale { grads, scale });
    }
    norm
}

/// Trains an [`Rssm`] on replayed sequences.
pub struct Trainer {
    model: Option<Rssm>,
    opt_model: ModuleOptimizer,
    opt_ens: ModuleOptimizer,
    cfg: TrainConfig,
    model_ids: Vec<ParamId>,
    ens_ids: Vec<ParamId>,
    batch_rng: ChaCha8Rng,
    noise_rng: ChaCha8Rng,
    device: Device,
    step: u64,
    guard: GradGuard,
}

impl Trainer {
    /// A fresh model (weights from `seed`) on `device` with autodiff enabled.
    pub fn new(
        model_cfg: &ModelConfig,
        dims: InputDims,
        cfg: &TrainConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Self, TrainError> {
        cfg.validate().map_err(ModelError::Config)?;
        let device = device.clone().autodiff();
        let init_seed = rng::stream_seed(seed, 0, 2, Purpose::Train);
        let mut model = Rssm::with_seed(model_cfg, dims, &device, init_seed)?;
        if cfg.post_init_gain != 1.0 {
            // W_post2 <- gain * W_post2 (a new leaf; the parameter id is kept).
            let id = model.post2.weight.id;
            let w = model.post2.weight.val().detach();
            let mut scaled = Param::from_tensor(w.mul_scalar(cfg.post_init_gain).detach());
            scaled.id = id;
            model.post2.weight = scaled;
        }
        let mut ens = Ids::default();
        model.ensemble.visit(&mut ens);
        let mut all = Ids::default();
        model.visit(&mut all);
        let model_ids = all.0.into_iter().filter(|id| !ens.0.contains(id)).collect();
        let adam = AdamConfig::new().with_epsilon(cfg.adam_eps as f32);
        Ok(Self {
            model: Some(model),
            opt_model: adam.init(),
            opt_ens: adam.init(),
            cfg: cfg.clone(),
            model_ids,
            ens_ids: ens.0,
            batch_rng: rng::stream(seed, 0, 0, Purpose::Train),
            noise_rng: rng::stream(seed, 0, 1, Purpose::Train),
            device,
            step: 0,
            guard: GradGuard::default(),
        })
    }

    fn model_ref(&self) -> &Rssm {
        // The model is only taken out for the duration of an optimiser step.
        self.model
            .as_ref()
            .unwrap_or_else(|| unreachable!("model present between steps"))
    }

    /// Sets the encoder's per-plane standardisation (see [`Rssm::set_input_norm`]); no effect on
    /// a model without `model.standardise`.
    pub fn set_input_norm(&mut self, shift: &[f32], scale: &[f32]) {
        if let Some(m) = self.model.as_mut() {
            m.set_input_norm(shift, scale);
        }
    }

    /// Updates done so far.
    pub fn steps_done(&self) -> u64 {
        self.step
    }

    /// A copy of the model without autodiff, for inference and snapshots.
    pub fn model(&self) -> Rssm {
        self.model_ref().valid()
    }

    /// The optimisers' states (world model, ensemble) as burn record bytes.
    pub fn optimiser_bytes(&self) -> Result<(Vec<u8>, Vec<u8>), TrainError> {
        let bytes = |o: &ModuleOptimizer| {
            o.into_bytes()
                .map(|b| b.to_vec())
                .map_err(|e| TrainError::Resume(format!("optimiser state: {e}")))
        };
        Ok((bytes(&self.opt_model)?, bytes(&self.opt_ens)?))
    }

    /// Word positions of the minibatch and Gumbel-noise streams and the gradient guard.
    fn stream_state(&self) -> (u128, u128, GradGuard) {
        (
            self.batch_rng.get_word_pos(),
            self.noise_rng.get_word_pos(),
            self.guard,
        )
    }

    /// Puts the trainer where a checkpoint left it: weights from `snapshot` (bytes of
    /// [`pepper_shared::model::Snapshot`]), optimiser states, stream positions and update count.
    /// The trainer must have been built with the same configuration and seed.
    pub fn restore(
        &mut self,
        model_cfg: &ModelConfig,
        snapshot: &[u8],
        optimisers: (&[u8], &[u8]),
        state: &ResumeState,
    ) -> Result<(), TrainError> {
        let dims = self.model_ref().shape().input;
        let model = pepper_shared::model::Snapshot::decode(snapshot, model_cfg, dims, &self.device)
            .map_err(|e| TrainError::Resume(format!("partial snapshot: {e}")))?;
        let load = |o: ModuleOptimizer, b: &[u8]| {
            o.from_bytes(burn::tensor::Bytes::from_bytes_vec(b.to_vec()))
                .map_err(|e| TrainError::Resume(format!("optimiser state: {e}")))
        };
        let adam = AdamConfig::new().with_epsilon(self.cfg.adam_eps as f32);
        self.opt_model = load(adam.init(), optimisers.0)?;
        self.opt_ens = load(adam.init(), optimisers.1)?;
        self.batch_rng.set_word_pos(state.batch_rng_word()?);
        self.noise_rng.set_word_pos(state.noise_rng_word()?);
        self.guard = GradGuard {
            skipped: state.guard_skipped,
            in_a_row: state.guard_in_a_row,
        };
        self.step = state.step;
        self.model = Some(model);
        Ok(())
    }

    /// One update on a minibatch sampled from `replay`.
    pub fn step(&mut self, replay: &Replay) -> Result<Losses, TrainError> {
        let batch = replay
            .sample(self.cfg.batch, self.cfg.seq_len, &mut self.batch_rng)
            .ok_or(TrainError::NoData(self.cfg.seq_len))?;
        self.step_on(&batch)
    }

    /// One update on `batch`. With `train.threads = n > 1` the batch is split into `n` column
    /// blocks of `B / n` windows; block `i` runs on its own thread, on a copy of the model with
    /// fresh autodiff leaves, with Gumbel noise from a ChaCha stream seeded by the `i`-th draw
    /// of the noise stream, and the update applies the mean of the blocks' gradients,
    /// `g = (1/n) sum_i g_i` (summed in block order, so the result does not depend on timing).
    /// Each block's KL free nats apply to that block's mean.
    pub fn step_on(&mut self, batch: &Batch) -> Result<Losses, TrainError> {
        let model = self
            .model
            .take()
            .unwrap_or_else(|| unreachable!("model present between steps"));
        let (mut losses, mut g_model, mut g_ens) = self.gradients(&model, batch);
        model.mask_held_grads(&mut g_model);
        if !losses.total.is_finite() || !losses.ensemble.is_finite() {
            self.model = Some(model);
            let loss = if losses.total.is_finite() {
                losses.ensemble
            } else {
                losses.total
            };
            return Err(TrainError::Diverged {
                step: self.step,
                loss,
                terms: Box::new(losses),
            });
        }
        losses.grad_norm = clip_global_norm(&model, &mut g_model, self.cfg.grad_clip);
        let ens_norm = clip_global_norm(&model, &mut g_ens, self.cfg.grad_clip);
        let apply = match self.guard.admit(&[losses.grad_norm, ens_norm]) {
            Ok(apply) => apply,
            Err(in_a_row) => {
                self.model = Some(model);
                return Err(TrainError::NonFiniteGradients {
                    step: self.step,
                    in_a_row,
                });
            }
        };
        let model = if apply {
            let model = self
                .opt_model
                .step(self.cfg.lr_at(self.step), model, g_model);
            self.opt_ens.step(self.cfg.ensemble_lr, model, g_ens)
        } else {
            tracing::warn!(
                step = self.step,
                grad_norm = losses.grad_norm,
                ensemble_grad_norm = ens_norm,
                skipped = self.guard.skipped,
                "non-finite gradient: update skipped"
            );
            model
        };
        self.model = Some(model);
        self.step += 1;
        Ok(losses)
    }

    /// The losses of `batch` under `model` (the trainer's model) and the gradients of the
    /// update, world model's and ensemble's, before clipping (see [`Self::step_on`] for the
    /// threads); draws from the noise stream.
    fn gradients(
        &mut self,
        model: &Rssm,
        batch: &Batch,
    ) -> (Losses, GradientsParams, GradientsParams) {
        let n = self.cfg.threads.max(1);
        let mut parts = if n == 1 {
            vec![block_gradients(
                model,
                batch,
                &self.cfg,
                &mut self.noise_rng,
                &self.device,
                (&self.model_ids, &self.ens_ids),
            )]
        } else {
            let per = batch.batch / n;
            let seeds: Vec<u64> = (0..n).map(|_| self.noise_rng.random()).collect();
            let ids: (&[ParamId], &[ParamId]) = (&self.model_ids, &self.ens_ids);
            let (cfg, dev) = (&self.cfg, &self.device);
            std::thread::scope(|s| {
                let handles: Vec<_> = seeds
                    .iter()
                    .enumerate()
                    .map(|(i, &seed)| {
                        let replica = model.clone().map(&mut FreshLeaves);
                        let block = batch.columns(i * per, per);
                        s.spawn(move || {
                            let mut noise = ChaCha8Rng::seed_from_u64(seed);
                            block_gradients(&replica, &block, cfg, &mut noise, dev, ids)
                        })
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                    .collect()
            })
        };
        let losses = mean_losses(parts.iter().map(|p| &p.losses));
        let (g_model, g_ens) = if n == 1 {
            let p = parts.remove(0);
            (p.model, p.ens)
        } else {
            let w = 1.0 / n as f32;
            let (mut g_model, mut g_ens) = (GradientsParams::new(), GradientsParams::new());
            for p in &parts {
                model.visit(&mut AddScaled {
                    into: &mut g_model,
                    from: &p.model,
                    w,
                });
                model.visit(&mut AddScaled {
                    into: &mut g_ens,
                    from: &p.ens,
                    w,
                });
            }
            (g_model, g_ens)
        };
        (losses, g_model, g_ens)
    }

    /// Losses of `batch` without updating (no gradient), with the noise stream `noise`.
    pub fn evaluate(&self, batch: &Batch, noise: &mut ChaCha8Rng) -> Losses {
        let model = self.model();
        let dev = model
            .devices()
            .first()
            .cloned()
            .unwrap_or_else(Device::flex);
        evaluate(&model, batch, &self.cfg, noise, &dev)
    }
}

/// Losses of `batch` under `model` (no update).
pub fn evaluate(
    model: &Rssm,
    batch: &Batch,
    cfg: &TrainConfig,
    noise: &mut ChaCha8Rng,
    dev: &Device,
) -> Losses {
    let l = elbo(model, batch, cfg, noise, dev);
    Losses {
        total: scalar(l.model),
        image: scalar(l.image),
        reward: scalar(l.reward),
        kl: scalar(l.kl),
        kl_loss: scalar(l.kl_loss),
        ensemble: scalar(l.ensemble),
        grad_norm: 0.0,
    }
}

/// What the progress callback sees after each update.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    /// Updates done.
    pub step: u64,
    /// Updates planned.
    pub total: u64,
    /// Losses of the last update.
    pub losses: Losses,
    /// Held-out losses, on steps that are a multiple of `train.log_every` (and the last).
    pub heldout: Option<Losses>,
    /// Seconds since the first update started.
    pub elapsed_s: f64,
}

/// One logged point of the loss curve.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Updates done.
    pub step: u64,
    /// Seconds since training started.
    pub elapsed_s: f64,
    /// Mean training losses since the previous point.
    pub train: Losses,
    /// Held-out losses.
    pub heldout: Losses,
}

/// Everything of a training run at a checkpoint besides the weights and the optimiser
/// states, so that a stopped run resumes to the same bytes (stored as JSON beside the partial
/// snapshot; 128-bit stream positions as decimal strings).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ResumeState {
    /// Updates done.
    pub step: u64,
    /// Word position of the minibatch stream.
    pub batch_rng: String,
    /// Word position of the Gumbel-noise stream.
    pub noise_rng: String,
    /// Updates skipped for non-finite gradients, in all and in the current run.
    pub guard_skipped: u64,
    /// Of them, in a row at the checkpoint.
    pub guard_in_a_row: u32,
    /// The loss curve so far.
    pub curve: Vec<CurvePoint>,
    /// Seconds spent in updates so far.
    pub update_s: f64,
    /// Seconds of training so far.
    pub elapsed_s: f64,
}

impl ResumeState {
    fn word(field: &str, v: &str) -> Result<u128, TrainError> {
        v.parse()
            .map_err(|_| TrainError::Resume(format!("{field} is not a stream position: {v:?}")))
    }

    fn batch_rng_word(&self) -> Result<u128, TrainError> {
        Self::word("batch_rng", &self.batch_rng)
    }

    fn noise_rng_word(&self) -> Result<u128, TrainError> {
        Self::word("noise_rng", &self.noise_rng)
    }
}

/// What `on_checkpoint` sees every `train.log_every` updates and after the last.
pub struct Checkpoint<'a> {
    /// Updates done.
    pub step: u64,
    /// The model (without autodiff).
    pub model: &'a Rssm,
    /// The trainer (optimiser states: [`Trainer::optimiser_bytes`]).
    pub trainer: &'a Trainer,
    /// The rest of the state a resumed run needs.
    pub state: ResumeState,
}

/// A checkpoint to continue from: the partial snapshot's bytes, the optimiser states and the
/// [`ResumeState`] written at the same checkpoint.
pub struct Resume {
    /// Snapshot bytes of the weights.
    pub snapshot: Vec<u8>,
    /// World-model optimiser state bytes.
    pub opt_model: Vec<u8>,
    /// Ensemble optimiser state bytes.
    pub opt_ens: Vec<u8>,
    /// Streams, counters and curve.
    pub state: ResumeState,
}

/// The result of [`train_world_model`].
pub struct Trained {
    /// The trained model (no autodiff).
    pub model: Rssm,
    /// Input sizes.
    pub dims: InputDims,
    /// Loss curve.
    pub curve: Vec<CurvePoint>,
    /// Seconds spent collecting data.
    pub collect_s: f64,
    /// Seconds spent in updates (including held-out evaluations).
    pub train_s: f64,
    /// Updates done (fewer than `train.steps` when stopped early).
    pub steps: u64,
    /// Updates per second (updates / time in updates alone).
    pub updates_per_s: f64,
    /// Stored training steps.
    pub data_steps: usize,
}

/// The held-out episodes (never trained on) of `inputs`, from the training environment.
/// Each from its own agent index (so its own base map), as the training episodes.
/// With `train.static_share`, held-out episode `i` is static as training episode `i` is.
pub fn heldout_episodes(inputs: &TrainInputs) -> Result<Vec<Episode>, TrainError> {
    let mut out = Vec::with_capacity(inputs.train.heldout_episodes);
    for i in 0..inputs.train.heldout_episodes as u64 {
        out.extend(collect::collect(
            &inputs.episode_env(i),
            inputs.seed,
            HELDOUT_AGENT + i,
            0,
            1,
            inputs.train.episode_len,
        )?);
    }
    Ok(out)
}

/// Collects random-policy data, trains for `train.steps` updates and returns the model and its
/// loss curve. `on_progress` sees every update; `on_checkpoint` sees the model (without
/// autodiff) every `train.log_every` updates and after the last, and stops training early by
/// returning `true`.
pub fn train_world_model(
    inputs: &TrainInputs,
    device: &Device,
    on_progress: &mut dyn FnMut(&Progress),
    on_checkpoint: &mut dyn FnMut(&Checkpoint<'_>) -> bool,
) -> Result<Trained, TrainError> {
    train_world_model_on(inputs, None, None, device, on_progress, on_checkpoint)
}

/// Training episode `index` of `inputs` (episode `index` of agent `index` in the training
/// environment): what [`train_world_model`] collects itself, and what an actor process collects
/// for it in a distributed training run.
///
/// Each episode is played by its own agent index (`index`), so each starts on its own base map:
/// with one agent for all of them, every episode would begin on the same map (and a static
/// training environment would show one map only).
pub fn training_episode(inputs: &TrainInputs, index: u64) -> Result<Episode, TrainError> {
    let tc = &inputs.train;
    let mut eps = collect::collect(
        &inputs.episode_env(index),
        inputs.seed,
        index,
        index,
        1,
        tc.episode_len,
    )?;
    eps.pop().ok_or(TrainError::NoData(tc.seq_len))
}

/// [`train_world_model`] on episodes collected elsewhere (`Some((episodes, seconds it took))`,
/// in index order), or collected here (`None`), from the start or from a checkpoint
/// (`resume`; the data are collected again, a pure function of the seed).
pub fn train_world_model_on(
    inputs: &TrainInputs,
    data: Option<(Vec<Episode>, f64)>,
    resume: Option<&Resume>,
    device: &Device,
    on_progress: &mut dyn FnMut(&Progress),
    on_checkpoint: &mut dyn FnMut(&Checkpoint<'_>) -> bool,
) -> Result<Trained, TrainError> {
    inputs.validate()?;
    let tc = &inputs.train;
    let dims = input_dims(&inputs.train_env(), &inputs.model)?;
    let (replay, heldout, collect_s) = training_data(inputs, data)?;
    let mut trainer = Trainer::new(&inputs.model, dims, tc, inputs.seed, device)?;
    if inputs.model.standardise {
        let (shift, scale) = collect::plane_stats(replay.episodes(), dims.obs_shape[0]);
        tracing::info!(
            ?shift,
            ?scale,
            "input standardisation from the training data"
        );
        trainer.set_input_norm(&shift, &scale);
    }
    let mut run = LoopState::start(inputs, &mut trainer, resume)?;
    let first = run.done + 1;
    for step in first..=tc.steps {
        let u0 = Instant::now();
        let losses = trainer.step(&replay)?;
        run.update_s += u0.elapsed().as_secs_f64();
        add(&mut run.acc, &losses);
        run.acc_n += 1;
        let heldout_losses = if step.is_multiple_of(tc.log_every) || step == tc.steps {
            let (h, stop) = run.checkpoint(inputs, step, &trainer, &heldout, on_checkpoint)?;
            run.stop = stop;
            Some(h)
        } else {
            None
        };
        on_progress(&Progress {
            step,
            total: tc.steps,
            losses,
            heldout: heldout_losses,
            elapsed_s: run.elapsed_s(),
        });
        run.done = step;
        if run.stop {
            tracing::info!(step, "training stopped early");
            break;
        }
    }
    let (done, update_s) = (run.done, run.update_s);
    Ok(Trained {
        model: trainer.model(),
        dims,
        train_s: run.elapsed_s(),
        curve: run.curve,
        collect_s,
        steps: done,
        updates_per_s: if update_s > 0.0 {
            done as f64 / update_s
        } else {
            0.0
        },
        data_steps: replay.steps(),
    })
}

/// The training and held-out replays and the seconds their collection took (with the time
/// of the episodes collected elsewhere).
fn training_data(
    inputs: &TrainInputs,
    data: Option<(Vec<Episode>, f64)>,
) -> Result<(Replay, Replay, f64), TrainError> {
    let t0 = Instant::now();
    let (episodes, collected_s) = match data {
        Some(d) => d,
        None => (
            (0..inputs.train.collect_episodes as u64)
                .map(|i| training_episode(inputs, i))
                .collect::<Result<Vec<_>, _>>()?,
            0.0,
        ),
    };
    let replay = Replay::new(episodes);
    let heldout = Replay::new(heldout_episodes(inputs)?);
    let collect_s = collected_s + t0.elapsed().as_secs_f64();
    tracing::info!(
        episodes = replay.episodes().len(),
        steps = replay.steps(),
        seconds = collect_s,
        "collected random-policy episodes"
    );
    Ok((replay, heldout, collect_s))
}

/// What the training loop carries between updates (and, through [`ResumeState`], across a
/// stop and `--resume`).
struct LoopState {
    curve: Vec<CurvePoint>,
    /// Sum of the losses since the last checkpoint, and their count.
    acc: Losses,
    acc_n: u32,
    /// Seconds in updates, and of training before this run (a resumed one).
    update_s: f64,
    elapsed0: f64,
    started: Instant,
    /// Updates done.
    done: u64,
    stop: bool,
}

impl LoopState {
    /// A fresh loop, or the one of `resume` (restoring the trainer from it).
    fn start(
        inputs: &TrainInputs,
        trainer: &mut Trainer,
        resume: Option<&Resume>,
    ) -> Result<Self, TrainError> {
        let mut run = Self {
            curve: Vec::new(),
            acc: Losses::default(),
            acc_n: 0,
            update_s: 0.0,
            elapsed0: 0.0,
            started: Instant::now(),
            done: 0,
            stop: false,
        };
        if let Some(r) = resume {
            trainer.restore(
                &inputs.model,
                &r.snapshot,
                (&r.opt_model, &r.opt_ens),
                &r.state,
            )?;
            run.curve = r.state.curve.clone();
            run.update_s = r.state.update_s;
            run.elapsed0 = r.state.elapsed_s;
            run.done = r.state.step;
            tracing::info!(step = r.state.step, "resumed from a checkpoint");
        }
        Ok(run)
    }

    /// Seconds of training, this run's and the earlier ones'.
    fn elapsed_s(&self) -> f64 {
        self.elapsed0 + self.started.elapsed().as_secs_f64()
    }

    /// The checkpoint after update `step`: the held-out losses ([`heldout_losses`]), a curve
    /// point, the resume state and the hook (`true` from it stops training). Returns the
    /// held-out losses.
    fn checkpoint(
        &mut self,
        inputs: &TrainInputs,
        step: u64,
        trainer: &Trainer,
        heldout: &Replay,
        on_checkpoint: &mut dyn FnMut(&Checkpoint<'_>) -> bool,
    ) -> Result<(Losses, bool), TrainError> {
        let tc = &inputs.train;
        let mut noise = rng::stream(inputs.seed, HELDOUT_AGENT, step, Purpose::Train);
        let h = heldout_losses(heldout, tc, &mut |b| trainer.evaluate(b, &mut noise))?;
        let train = scaled(&self.acc, 1.0 / self.acc_n as f32);
        let elapsed_s = self.elapsed_s();
        tracing::info!(
            step,
            elapsed_s,
            loss = train.total,
            image = train.image,
            reward = train.reward,
            kl = train.kl,
            ensemble = train.ensemble,
            grad_norm = train.grad_norm,
            heldout_loss = h.total,
            heldout_image = h.image,
            heldout_reward = h.reward,
            "world-model training"
        );
        self.curve.push(CurvePoint {
            step,
            elapsed_s,
            train,
            heldout: h,
        });
        let (batch_w, noise_w, guard) = trainer.stream_state();
        let state = ResumeState {
            step,
            batch_rng: batch_w.to_string(),
            noise_rng: noise_w.to_string(),
            guard_skipped: guard.skipped,
            guard_in_a_row: guard.in_a_row,
            curve: self.curve.clone(),
            update_s: self.update_s,
            elapsed_s,
        };
        let model = trainer.model();
        let stop = on_checkpoint(&Checkpoint {
            step,
            model: &model,
            trainer,
            state,
        });
        self.acc = Losses::default();
        self.acc_n = 0;
        Ok((h, stop))
    }
}

fn add(acc: &mut Losses, l: &Losses) {
    acc.total += l.total;
    acc.image += l.image;
    acc.reward += l.reward;
    acc.kl += l.kl;
    acc.kl_loss += l.kl_loss;
    acc.ensemble += l.ensemble;
    acc.grad_norm += l.grad_norm;
}

/// The held-out losses: the mean over every window of [`Replay::windows`] (each held-out
/// episode cut into non-overlapping windows of `train.seq_len` steps), evaluated in
/// minibatches of `train.batch` windows by `eval`, each minibatch weighted by its windows:
/// `L = sum_b n_b L_b / sum_b n_b`. One sampled minibatch (16 windows) was too noisy to tell
/// overfitting from chance; every window is the same set at every checkpoint.
fn heldout_losses(
    heldout: &Replay,
    tc: &TrainConfig,
    eval: &mut dyn FnMut(&Batch) -> Losses,
) -> Result<Losses, TrainError> {
    let windows = heldout.windows(tc.seq_len);
    if windows.is_empty() {
        return Err(TrainError::NoData(tc.seq_len));
    }
    let mut acc = Losses::default();
    for chunk in windows.chunks(tc.batch.max(1)) {
        let l = eval(&Replay::assemble(chunk, tc.seq_len));
        add(&mut acc, &scaled(&l, chunk.len() as f32));
    }
    Ok(scaled(&acc, 1.0 / windows.len() as f32))
}

fn scaled(l: &Losses, f: f32) -> Losses {
    Losses {
        total: l.total * f,
        image: l.image * f,
        reward: l.reward * f,
        kl: l.kl * f,
        kl_loss: l.kl_loss * f,
        ensemble: l.ensemble * f,
        grad_norm: l.grad_norm * f,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collect::tests::corridor_episodes;
    use pepper_shared::model::{AgentDecoder, EncoderKind};
    use rand::SeedableRng;

    #[test]
    fn heldout_losses_are_the_window_weighted_mean_over_every_window() {
        // 5 windows of 6 steps (two 12-step episodes, one 7-step) in minibatches of 2: 2, 2, 1.
        let mut eps = corridor_episodes(2, 12);
        eps.extend(corridor_episodes(1, 7));
        let replay = Replay::new(eps);
        let tc = TrainConfig {
            batch: 2,
            seq_len: 6,
            ..TrainConfig::default()
        };
        let mut seen = Vec::new();
        let h = heldout_losses(&replay, &tc, &mut |b| {
            seen.push(b.batch);
            Losses {
                total: b.batch as f32,
                ..Losses::default()
            }
        })
        .unwrap();
        assert_eq!(seen, vec![2, 2, 1]);
        // (2 * 2 + 2 * 2 + 1 * 1) / 5
        assert!((h.total - 1.8).abs() < 1e-6, "{h:?}");
        let short = TrainConfig {
            seq_len: 13,
            ..tc.clone()
        };
        assert!(matches!(
            heldout_losses(&replay, &short, &mut |_| Losses::default()),
            Err(TrainError::NoData(13))
        ));
    }

    fn tiny_model() -> ModelConfig {
        ModelConfig {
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
        }
    }

    #[test]
    fn static_share_makes_every_other_episode_static_and_keeps_the_rest_volatile() {
        let toml = "name = \"s\"\nseed = 4\n[env]\nkind = \"frozen_lake\"\n\
                    [env.frozen_lake]\nsize = 4\n[train]\nepisode_len = 30\nseq_len = 10\n\
                    volatility_every = 5\nheldout_episodes = 4\n";
        let cfg =
            pepper_shared::config::ExperimentConfig::from_toml_str(toml, "test", &[]).unwrap();
        let plain = TrainInputs::of(&cfg);
        let mut mixed = plain.clone();
        mixed.train.static_share = Some(0.5);
        let changes = |e: &Episode| e.map_changed.iter().filter(|&&c| c).count();
        for i in 0..4 {
            let ep = training_episode(&mixed, i).unwrap();
            let want = if i % 2 == 1 { 0 } else { 6 };
            assert_eq!(changes(&ep), want, "episode {i}");
            // The volatile ones are the episodes of the unmixed config, bit for bit.
            if i % 2 == 0 {
                assert_eq!(ep, training_episode(&plain, i).unwrap());
            }
        }
        let held = heldout_episodes(&mixed).unwrap();
        let held_changes: Vec<usize> = held.iter().map(changes).collect();
        assert_eq!(held_changes, [6, 0, 6, 0]);
        assert_ne!(
            plain.hash8(),
            mixed.hash8(),
            "the share names a new snapshot"
        );
    }

    #[test]
    fn a_fixed_static_start_puts_only_the_static_episodes_at_the_start_pose() {
        let toml = "name = \"s\"\nseed = 4\n[env]\nkind = \"tile_world\"\n\
                    [env.tile_world]\nroom = 4\nresolution = 8\n[train]\nepisode_len = 6\n\
                    seq_len = 3\nvolatility_every = 3\nstatic_share = 0.5\nheldout_episodes = 4\n";
        let cfg =
            pepper_shared::config::ExperimentConfig::from_toml_str(toml, "test", &[]).unwrap();
        let random = TrainInputs::of(&cfg);
        let mut fixed = random.clone();
        fixed.train.static_fixed_start = true;
        for i in 0..6 {
            let (r, f) = (
                training_episode(&random, i).unwrap(),
                training_episode(&fixed, i).unwrap(),
            );
            if i % 2 == 1 {
                // Static: the room centre of a 4-tile room, whatever the episode.
                assert_eq!(f.positions[0], [2.0, 2.0], "episode {i}");
                assert_ne!(r.positions[0], [2.0, 2.0], "episode {i}: random start");
            } else {
                assert_eq!(
                    f, r,
                    "episode {i}: volatile episodes keep their random start"
                );
            }
        }
        let held = heldout_episodes(&fixed).unwrap();
        assert_eq!(held[1].positions[0], [2.0, 2.0]);
        assert_ne!(held[0].positions[0], [2.0, 2.0]);
        assert_ne!(random.hash8(), fixed.hash8(), "a new snapshot name");
        let plain = serde_json::to_string(&random.train).unwrap();
        assert!(
            !plain.contains("static_fixed_start"),
            "unset: not serialised"
        );
    }
    fn corridor_dims() -> InputDims {
        InputDims {
            obs_shape: [2, 1, 6],
            num_actions: 2,
            reward_cats: 2,
            encoder: EncoderKind::Mlp,
        }
    }

    /// The L2 norm of a tensor's values (of a gradient, in these tests).
    fn l2(t: Tensor<2>) -> f32 {
        pepper_shared::model::loss::tensor_values(t)
            .iter()
            .map(|x| x * x)
            .sum::<f32>()
            .sqrt()
    }

    /// The tiny model of seed 3 and a batch of 4 windows of 6 steps of corridor episodes.
    fn corridor_model_and_batch(dev: &Device) -> (Rssm, Batch) {
        let m = Rssm::with_seed(&tiny_model(), corridor_dims(), dev, 3).unwrap();
        let replay = Replay::new(corridor_episodes(8, 16));
        let batch = replay
            .sample(4, 6, &mut ChaCha8Rng::seed_from_u64(1))
            .unwrap();
        (m, batch)
    }

    fn tiny_train() -> TrainConfig {
        TrainConfig {
            batch: 8,
            seq_len: 8,
            lr: 3e-3,
            ensemble_lr: 3e-3,
            episode_len: 16,
            ..TrainConfig::default()
        }
    }

    #[test]
    fn the_agent_plane_scale_is_frozen_lake_only_and_unset_keeps_snapshot_names() {
        let mut inputs = TrainInputs {
            name: "frozen-lake".into(),
            seed: 3,
            env: EnvConfig::default(),
            model: tiny_model(),
            train: tiny_train(),
        };
        assert_eq!(inputs.env.kind, pepper_shared::env::EnvKind::FrozenLake);
        let unset = inputs.hash8();
        let text = serde_json::to_string(&inputs.train).unwrap();
        assert!(!text.contains("agent_plane_scale"), "{text}");
        inputs.train.agent_plane_scale = Some(30.0);
        inputs.validate().unwrap();
        assert_ne!(
            inputs.hash8(),
            unset,
            "a scale changes the weights, so the name"
        );
        inputs.train.agent_plane_scale = Some(-1.0);
        let e = inputs.validate().unwrap_err().to_string();
        assert!(e.contains("train.agent_plane_scale"), "{e}");
        inputs.train.agent_plane_scale = Some(30.0);
        inputs.env.kind = pepper_shared::env::EnvKind::TileWorld;
        let e = inputs.validate().unwrap_err().to_string();
        assert!(
            e.contains("train.agent_plane_scale") && e.contains("frozen_lake"),
            "{e}"
        );
    }

    #[test]
    fn the_loss_of_a_tiny_model_falls_on_a_tiny_data_set() {
        let replay = Replay::new(corridor_episodes(16, 16));
        let dev = Device::flex();
        let mut tr = Trainer::new(&tiny_model(), corridor_dims(), &tiny_train(), 5, &dev).unwrap();
        let mut fixed = ChaCha8Rng::seed_from_u64(1);
        let batch = replay.sample(8, 8, &mut fixed).unwrap();
        let before = tr.evaluate(&batch, &mut ChaCha8Rng::seed_from_u64(2));
        let mut last = Losses::default();
        for _ in 0..150 {
            last = tr.step(&replay).unwrap();
        }
        let after = tr.evaluate(&batch, &mut ChaCha8Rng::seed_from_u64(2));
        assert!(after.total < 0.5 * before.total, "{before:?} -> {after:?}");
        assert!(
            after.image > before.image && after.reward > before.reward,
            "{before:?} -> {after:?}"
        );
        // The ensemble learnt its targets: a fresh ensemble on the trained model does worse.
        let mut fresh = tr.model();
        fresh.ensemble = Rssm::with_seed(&tiny_model(), corridor_dims(), &dev, 99)
            .unwrap()
            .ensemble;
        let cfg = tiny_train();
        let trained = evaluate(
            &tr.model(),
            &batch,
            &cfg,
            &mut ChaCha8Rng::seed_from_u64(2),
            &dev,
        );
        let untrained = evaluate(
            &fresh,
            &batch,
            &cfg,
            &mut ChaCha8Rng::seed_from_u64(2),
            &dev,
        );
        assert!(
            trained.ensemble < 0.5 * untrained.ensemble,
            "{trained:?} vs {untrained:?}"
        );
        assert!(last.grad_norm > 0.0);
        assert_eq!(tr.steps_done(), 150);
    }

    #[test]
    fn training_is_reproducible_from_the_seed() {
        let replay = Replay::new(corridor_episodes(8, 16));
        let dev = Device::flex();
        let run = |seed| {
            let mut tr =
                Trainer::new(&tiny_model(), corridor_dims(), &tiny_train(), seed, &dev).unwrap();
            let l: Vec<f32> = (0..5).map(|_| tr.step(&replay).unwrap().total).collect();
            (
                l,
                pepper_shared::model::Snapshot::encode(&tr.model(), &tiny_model(), corridor_dims())
                    .unwrap(),
            )
        };
        let (a, sa) = run(3);
        let (b, sb) = run(3);
        let (c, _) = run(4);
        assert_eq!(a, b);
        assert_eq!(sa, sb);
        assert_ne!(a, c);
    }

    /// The largest `|got - want| / max(1, |want|)` over the visited parameters, where `want`
    /// is the mean of the blocks' gradients.
    struct MeanGap<'a> {
        got: &'a GradientsParams,
        blocks: Vec<&'a GradientsParams>,
        worst: f32,
        compared: usize,
    }

    impl ModuleVisitor for MeanGap<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let Some(got) = self.got.get::<D>(param.id) else {
                return;
            };
            let n = self.blocks.len() as f32;
            let want = self
                .blocks
                .iter()
                .map(|g| g.get::<D>(param.id).unwrap().mul_scalar(1.0 / n))
                .reduce(|a, b| a + b)
                .unwrap();
            let got = pepper_shared::model::loss::tensor_values(got);
            let want = pepper_shared::model::loss::tensor_values(want);
            for (g, w) in got.iter().zip(&want) {
                self.worst = self.worst.max((g - w).abs() / w.abs().max(1.0));
            }
            self.compared += 1;
        }
    }

    #[test]
    fn a_two_thread_update_applies_the_mean_of_its_blocks_gradients() {
        let replay = Replay::new(corridor_episodes(8, 16));
        let dev = Device::flex();
        let cfg = TrainConfig {
            threads: 2,
            ..tiny_train()
        };
        let mut tr = Trainer::new(&tiny_model(), corridor_dims(), &cfg, 3, &dev).unwrap();
        for _ in 0..3 {
            tr.step(&replay).unwrap();
        }
        let batch = replay
            .sample(8, 8, &mut ChaCha8Rng::seed_from_u64(1))
            .unwrap();
        let model = tr.model.take().unwrap();
        // Each block's noise stream is seeded by one draw of the trainer's noise stream.
        let mut noise = tr.noise_rng.clone();
        let seeds: Vec<u64> = (0..2).map(|_| noise.random()).collect();
        let (losses, g_model, g_ens) = tr.gradients(&model, &batch);
        // The same blocks one after the other, on the trainer's own model (no copies).
        let ids: (&[ParamId], &[ParamId]) = (&tr.model_ids, &tr.ens_ids);
        let blocks: Vec<BlockGradients> = (0..2)
            .map(|i| {
                let mut rng = ChaCha8Rng::seed_from_u64(seeds[i]);
                block_gradients(&model, &batch.columns(4 * i, 4), &cfg, &mut rng, &dev, ids)
            })
            .collect();
        let mean = (blocks[0].losses.total + blocks[1].losses.total) * 0.5;
        assert!(
            (losses.total - mean).abs() <= 1e-6 * mean.abs(),
            "{losses:?}"
        );
        assert_ne!(blocks[0].losses.total, blocks[1].losses.total);
        for (got, part) in [(&g_model, 0), (&g_ens, 1)] {
            let mut gap = MeanGap {
                got,
                blocks: blocks
                    .iter()
                    .map(|b| if part == 0 { &b.model } else { &b.ens })
                    .collect(),
                worst: 0.0,
                compared: 0,
            };
            model.visit(&mut gap);
            assert!(gap.compared > 4, "{} tensors compared", gap.compared);
            assert!(gap.worst < 1e-5, "largest gap {}", gap.worst);
        }
        // Two runs of the threaded update give the same weights, and the thread count is part
        // of the snapshot name (only when it is not 1).
        let run = || {
            let mut tr = Trainer::new(&tiny_model(), corridor_dims(), &cfg, 3, &dev).unwrap();
            for _ in 0..3 {
                tr.step(&replay).unwrap();
            }
            pepper_shared::model::Snapshot::encode(&tr.model(), &tiny_model(), corridor_dims())
                .unwrap()
        };
        assert_eq!(run(), run());
        let text = serde_json::to_string(&tiny_train()).unwrap();
        assert!(!text.contains("threads"), "{text}");
        assert!(
            serde_json::to_string(&cfg)
                .unwrap()
                .contains("\"threads\":2")
        );
        let odd = TrainConfig {
            threads: 3,
            ..tiny_train()
        };
        let e = odd.validate().unwrap_err().to_string();
        assert!(e.contains("train.threads") && e.contains("divisor"), "{e}");
    }

    #[test]
    fn non_finite_gradients_are_skipped_until_too_many_in_a_row() {
        let mut g = GradGuard::default();
        assert_eq!(g.admit(&[3.0, 1.0]), Ok(true));
        assert_eq!(g.admit(&[f32::INFINITY, 1.0]), Ok(false));
        assert_eq!(g.admit(&[1.0, f32::NAN]), Ok(false));
        assert_eq!(
            g.admit(&[2.0, 2.0]),
            Ok(true),
            "a finite update ends the run"
        );
        assert_eq!((g.skipped, g.in_a_row), (2, 0));
        for _ in 1..MAX_NON_FINITE_IN_A_ROW {
            assert_eq!(g.admit(&[f32::NAN, 0.0]), Ok(false));
        }
        assert_eq!(
            g.admit(&[f32::NAN, 0.0]),
            Err(MAX_NON_FINITE_IN_A_ROW),
            "the tenth in a row stops"
        );
    }

    #[test]
    fn global_norm_clipping_scales_all_gradients_together() {
        let dev = Device::flex().autodiff();
        let m = Rssm::new(&tiny_model(), corridor_dims(), &dev).unwrap();
        let x = Tensor::<2>::ones([3, 12], &dev);
        let loss = m.encode(x).sum() * 100.0;
        let mut grads = GradientsParams::from_grads(loss.backward(), &m);
        let before = clip_global_norm(&m, &mut grads, 1e9);
        assert!(before > 1.0);
        let n1 = clip_global_norm(&m, &mut grads, 1.0);
        assert!((n1 - before).abs() < 1e-3 * before);
        let n2 = clip_global_norm(&m, &mut grads, 1e9);
        assert!((n2 - 1.0).abs() < 1e-3, "norm after clipping: {n2}");
    }

    #[test]
    fn the_image_loss_alone_reaches_the_encoder_through_the_latent_samples() {
        // Only the reconstruction term: the encoder is reached solely through the
        // straight-through posterior samples (it feeds nothing else of the image loss).
        let cfg = TrainConfig {
            kl_scale: 0.0,
            reward_scale: 0.0,
            ..tiny_train()
        };
        let dev = Device::flex().autodiff();
        let (m, batch) = corridor_model_and_batch(&dev);
        let l = elbo(&m, &batch, &cfg, &mut ChaCha8Rng::seed_from_u64(2), &dev);
        let g = l.model.backward();
        let norm = |w: &Param<Tensor<2>>| l2(w.val().grad(&g).unwrap());
        let enc = m.enc_mlp.as_ref().unwrap();
        for (name, w) in [
            ("enc.l1", &enc.l1.weight),
            ("enc.l2", &enc.l2.weight),
            ("post1", &m.post1.weight),
            ("post2", &m.post2.weight),
        ] {
            assert!(norm(w) > 1e-4, "{name}: no gradient from the image loss");
        }
        // The prior is not part of the image loss.
        assert!(m.prior2.weight.val().grad(&g).is_none_or(|t| {
            pepper_shared::model::loss::tensor_values(t)
                .iter()
                .all(|x| *x == 0.0)
        }));
    }

    #[test]
    fn the_kl_term_trains_the_sticky_prior_weights() {
        // Only the KL term: its gradient reaches the sticky weights, which take part in the
        // prior of every step after the first (so the KL differs from the plain model's).
        let dev = Device::flex().autodiff();
        let cfg = TrainConfig {
            reward_scale: 0.0,
            ..tiny_train()
        };
        let (plain, batch) = corridor_model_and_batch(&dev);
        let sticky = Rssm::with_seed(
            &ModelConfig {
                prior_copy: Some(2),
                ..tiny_model()
            },
            corridor_dims(),
            &dev,
            3,
        )
        .unwrap();
        let kl = |m: &Rssm| {
            let l = elbo(m, &batch, &cfg, &mut ChaCha8Rng::seed_from_u64(2), &dev);
            (scalar(l.kl.clone()), l.kl_loss.backward())
        };
        let (kl_plain, _) = kl(&plain);
        let (kl_sticky, g) = kl(&sticky);
        assert_ne!(kl_plain, kl_sticky);
        let c = sticky.prior_copy.as_ref().unwrap();
        let grad = c.val().grad(&g).map_or(0.0, |t| {
            pepper_shared::model::loss::tensor_values(t)
                .iter()
                .map(|x| x.abs())
                .sum::<f32>()
        });
        assert!(
            grad > 1e-5,
            "no KL gradient reaches the sticky weights: {grad}"
        );
        // The weights start at the configured value.
        assert_eq!(
            pepper_shared::model::loss::tensor_values(c.val()),
            vec![2.0; sticky.shape().stoch()]
        );
    }

    #[test]
    fn the_open_loop_and_prior_sample_terms_train_the_prior_and_are_off_at_zero() {
        // Without a KL term nothing but these terms reaches the prior layers.
        let dev = Device::flex().autodiff();
        let (m, batch) = corridor_model_and_batch(&dev);
        type Set = fn(&mut TrainConfig, Option<f64>);
        let terms: [(&str, Set); 4] = [
            ("train.open_loop_reward_scale", |c, w| {
                c.open_loop_reward_scale = w
            }),
            ("train.open_loop_image_scale", |c, w| {
                c.open_loop_image_scale = w
            }),
            ("train.prior_image_scale", |c, w| c.prior_image_scale = w),
            ("train.open_loop_deter_scale", |c, w| {
                c.open_loop_deter_scale = w
            }),
        ];
        for (field, set) in terms {
            let run = |scale: Option<f64>| {
                let mut cfg = TrainConfig {
                    kl_scale: 0.0,
                    ..tiny_train()
                };
                set(&mut cfg, scale);
                let l = elbo(&m, &batch, &cfg, &mut ChaCha8Rng::seed_from_u64(2), &dev);
                let total = scalar(l.model.clone());
                let g = l.model.backward();
                let prior_grad = m.prior2.weight.val().grad(&g).map_or(0.0, l2);
                (total, prior_grad)
            };
            let (off, off_grad) = run(None);
            let (zero, zero_grad) = run(Some(0.0));
            let (on, on_grad) = run(Some(10.0));
            assert_eq!(off, zero, "{field}: scale 0 is the plain objective");
            assert_eq!((off_grad, zero_grad), (0.0, 0.0), "{field}");
            // The term is a weighted negative log-likelihood: it adds to the loss.
            assert!(on > off, "{field}: {on} vs {off}");
            assert!(
                on_grad > 1e-4,
                "{field}: no gradient reaches the prior: {on_grad}"
            );
            let mut bad = tiny_train();
            set(&mut bad, Some(-1.0));
            let e = bad.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
    }

    #[test]
    fn the_pose_terms_train_the_pose_head_and_are_off_without_a_scale() {
        let dev = Device::flex().autodiff();
        let (_, batch) = corridor_model_and_batch(&dev);
        let with_head = ModelConfig {
            pose_grid: Some([6, 1]),
            ..tiny_model()
        };
        let m = Rssm::with_seed(&with_head, corridor_dims(), &dev, 3).unwrap();
        let run = |pose: Option<f64>, open: Option<f64>| {
            let cfg = TrainConfig {
                kl_scale: 0.0,
                pose_scale: pose,
                open_loop_pose_scale: open,
                ..tiny_train()
            };
            let l = elbo(&m, &batch, &cfg, &mut ChaCha8Rng::seed_from_u64(2), &dev);
            let total = scalar(l.model.clone());
            let g = l.model.backward();
            let grad = |w: &Param<Tensor<2>>| w.val().grad(&g).map_or(0.0, l2);
            let head = grad(&m.pose2.as_ref().unwrap().weight);
            (total, head, grad(&m.prior2.weight), grad(&m.post2.weight))
        };
        let (off, head_off, prior_off, _) = run(None, None);
        assert_eq!(
            run(Some(0.0), Some(0.0)).0,
            off,
            "scale 0 is the plain objective"
        );
        assert_eq!((head_off, prior_off), (0.0, 0.0));
        // On the posterior states: the head and the posterior learn, not the prior (no KL).
        let (on, head, prior, post) = run(Some(10.0), None);
        assert!(
            on > off + 1.0,
            "a weighted negative log-likelihood: {on} vs {off}"
        );
        assert!(head > 1e-4 && post > 0.0, "{head} {post}");
        assert_eq!(prior, 0.0);
        // On the open-loop states the prior learns to follow the moves.
        let (open, head, prior, _) = run(None, Some(10.0));
        assert!(
            open > off && head > 1e-4 && prior > 1e-4,
            "{open} {head} {prior}"
        );
        // The targets are the cells of the positions: a head that names each window's cells
        // scores no loss. Cells run 0..6 in the corridor.
        assert!(batch.positions.iter().all(|p| (0.0..6.0).contains(&p[0])));
        let classes: Vec<usize> = (batch.positions.iter())
            .map(|p| Rssm::pose_class(*p, [6, 1]))
            .collect();
        assert_eq!(
            classes,
            batch
                .positions
                .iter()
                .map(|p| p[0] as usize)
                .collect::<Vec<_>>()
        );
        // A model without the head cannot take the term, and the config names the field.
        let mut bad = tiny_train();
        bad.pose_scale = Some(-1.0);
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("train.pose_scale")
        );
    }

    #[test]
    fn the_pose_grid_must_be_the_environments_and_is_needed_by_the_pose_terms() {
        let toml = "name = \"s\"\nseed = 4\n[env]\nkind = \"tile_world\"\n\
                    [env.tile_world]\nroom = 5\nresolution = 8\n[train]\npose_scale = 1.0\n";
        let cfg =
            pepper_shared::config::ExperimentConfig::from_toml_str(toml, "test", &[]).unwrap();
        let mut inputs = TrainInputs::of(&cfg);
        assert_eq!(inputs.place_grid().unwrap(), [5, 5]);
        let field = |i: &TrainInputs| match i.validate() {
            Err(TrainError::Model(ModelError::Config(e))) => (e.field.clone(), e.to_string()),
            other => panic!("{other:?}"),
        };
        assert_eq!(field(&inputs).0, "model.pose_grid", "the head is needed");
        inputs.model.pose_grid = Some([5, 4]);
        let (f, msg) = field(&inputs);
        assert_eq!(f, "model.pose_grid");
        assert!(msg.contains("[5, 5]"), "{msg}");
        inputs.model.pose_grid = Some([5, 5]);
        inputs.validate().unwrap();
        let plain = TrainInputs::of(&cfg);
        let text = serde_json::to_string(&plain.model).unwrap();
        assert!(!text.contains("pose_grid"), "unset: not serialised, {text}");
    }

    /// The ELBO's posterior pass over `batch` with noise seed 2, as `elbo` with that seed runs
    /// it, and the observations `[T*B, O]`.
    fn posterior_pass(m: &Rssm, batch: &Batch, dev: &Device) -> (Filtered, Tensor<2>) {
        let (b, t, o) = (batch.batch, batch.seq_len, batch.obs_len);
        let obs = Tensor::<2>::from_data(TensorData::new(batch.obs.clone(), [t * b, o]), dev);
        let act = onehot_rows(&batch.actions, m.shape().num_actions(), dev);
        let embed = m.encode(obs.clone());
        let mut noise = ChaCha8Rng::seed_from_u64(2);
        let f = filter_window(m, (&embed, None), &act, (t, b), &mut noise, dev);
        (f, obs)
    }

    #[test]
    fn a_gaussian_image_likelihood_is_fitted_around_the_decoded_means() {
        let dev = Device::flex();
        let (bern, batch) = corridor_model_and_batch(&dev);
        let sd = 0.2f32;
        let cfg = ModelConfig {
            image_gaussian_sd: Some(sd as f64),
            ..tiny_model()
        };
        let gauss = Rssm::with_seed(&cfg, corridor_dims(), &dev, 3).unwrap();
        assert_eq!(gauss.shape().image_sd, Some(sd));
        let image = |m: &Rssm| {
            let l = elbo(
                m,
                &batch,
                &tiny_train(),
                &mut ChaCha8Rng::seed_from_u64(2),
                &dev,
            );
            scalar(l.image)
        };
        // The same weights and posterior draws; the Gaussian term of the same decoded means.
        let (f, obs) = posterior_pass(&gauss, &batch, &dev);
        let logits = gauss.decode_sparse(f.hs, &f.lat);
        let want = scalar(
            pepper_shared::model::loss::gaussian_log_lik(logits.clone(), obs.clone(), sd).mean(),
        );
        let got = image(&gauss);
        assert!((got - want).abs() < 1e-3 * want.abs(), "{got} vs {want}");
        let bernoulli = scalar(pepper_shared::model::loss::bernoulli_log_lik(logits, obs).mean());
        assert!((image(&bern) - bernoulli).abs() < 1e-3 * bernoulli.abs());
        assert!(
            (got - bernoulli).abs() > 1.0,
            "the likelihoods differ: {got} / {bernoulli}"
        );
    }

    #[test]
    fn the_deter_image_term_is_the_decoder_on_h_alone_and_off_at_zero() {
        let dev = Device::flex();
        let (m, batch) = corridor_model_and_batch(&dev);
        let run = |scale: Option<f64>| {
            let cfg = TrainConfig {
                deter_image_scale: scale,
                ..tiny_train()
            };
            scalar(elbo(&m, &batch, &cfg, &mut ChaCha8Rng::seed_from_u64(2), &dev).model)
        };
        let (off, zero, on) = (run(None), run(Some(0.0)), run(Some(10.0)));
        assert_eq!(off, zero, "scale 0 is the plain objective");
        // The same posterior pass (the term draws no noise), then dec(h_t, 0) against o_t.
        let (f, obs) = posterior_pass(&m, &batch, &dev);
        let zeros = Tensor::<2>::zeros([batch.seq_len * batch.batch, m.shape().stoch()], &dev);
        let want = scalar(
            pepper_shared::model::loss::bernoulli_log_lik(m.decode_logits(f.hs, zeros), obs).mean(),
        );
        let got = (off - on) / 10.0;
        assert!(
            (got - want).abs() < 1e-3 * want.abs(),
            "loss moved by -10 x {got}, want -10 x {want}"
        );
        let mut bad = tiny_train();
        bad.deter_image_scale = Some(-1.0);
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("train.deter_image_scale"), "{e}");
    }

    #[test]
    fn the_plane_reward_term_reads_the_posterior_image_logits() {
        // Corridor observations (12 values) read as three planes of 1 x 4: two "tile" planes
        // and the agent's, for the two reward categories.
        let dev = Device::flex();
        let dims = InputDims {
            obs_shape: [3, 1, 4],
            ..corridor_dims()
        };
        let cfg = ModelConfig {
            map_vars: Some(2),
            map_decoder: true,
            skips: true,
            plane_reward: true,
            agent_decoder: Default::default(),
            dynamics_without_map: false,
            posterior_without_h: false,
            ..tiny_model()
        };
        let m = Rssm::with_seed(&cfg, dims, &dev, 3).unwrap();
        let (_, batch) = corridor_model_and_batch(&dev);
        let got = scalar(
            elbo(
                &m,
                &batch,
                &tiny_train(),
                &mut ChaCha8Rng::seed_from_u64(2),
                &dev,
            )
            .reward,
        );
        // The same posterior pass, then ln Cat(r_t | the category of the tile under the agent
        // in dec(h_t, s_t)).
        let (b, t, o) = (batch.batch, batch.seq_len, batch.obs_len);
        let obs = Tensor::<2>::from_data(TensorData::new(batch.obs.clone(), [t * b, o]), &dev);
        let act = onehot_rows(&batch.actions, m.shape().num_actions(), &dev);
        let cats = onehot_rows(&batch.categories, m.shape().reward_cats(), &dev);
        let embed = m.encode(obs.clone());
        let map = m.map_logits(obs);
        let mut noise = ChaCha8Rng::seed_from_u64(2);
        let f = filter_window(&m, (&embed, map.as_ref()), &act, (t, b), &mut noise, &dev);
        let planes = m.reward_of_planes(m.decode_sparse(f.hs, &f.lat));
        let want = scalar(categorical_log_lik(planes, cats).mean());
        assert!(
            (got - want).abs() < 1e-5 * want.abs().max(1.0),
            "{got} against {want}"
        );
    }

    /// Corridor observations read as two tile planes of 1 x 4 and the agent's; 6 latent
    /// variables of 4 classes, the first 4 of them map variables, with the map decoder and
    /// skips: the model config and a function training it 20 updates.
    fn map_corridor() -> (ModelConfig, impl Fn(&ModelConfig) -> Rssm) {
        let dims = InputDims {
            obs_shape: [3, 1, 4],
            ..corridor_dims()
        };
        let cfg = ModelConfig {
            latent_vars: 6,
            map_vars: Some(4),
            map_decoder: true,
            skips: true,
            ..tiny_model()
        };
        let replay = Replay::new(corridor_episodes(16, 16));
        let trained = move |cfg: &ModelConfig| {
            let mut tr = Trainer::new(cfg, dims, &tiny_train(), 5, &Device::flex()).unwrap();
            for _ in 0..20 {
                tr.step(&replay).unwrap();
            }
            tr.model()
        };
        (cfg, trained)
    }

    #[test]
    fn an_agent_decoder_without_map_keeps_its_map_weights_at_zero() {
        use pepper_shared::model::loss::tensor_values;
        let dev = Device::flex();
        let (base, trained) = map_corridor();
        let cfg = ModelConfig {
            agent_decoder: AgentDecoder::WithoutMap,
            ..base
        };
        let (hd, mk) = (16, 4 * 4);
        let map_rows = |m: &Rssm| {
            let dec = m.dec_mlp.as_ref().unwrap();
            let mut v = tensor_values(dec.l1.weight.val().narrow(0, hd, mk));
            v.extend(tensor_values(
                dec.skip.as_ref().unwrap().weight.val().narrow(0, hd, mk),
            ));
            v
        };
        let m = trained(&cfg);
        assert!(map_rows(&m).iter().all(|&w| w == 0.0));
        // Two latents that differ in the map variables only: the tile planes (columns 0..8)
        // differ, the agent plane (8..12) does not.
        let h = Tensor::<2>::from_data(
            TensorData::new((0..16).map(|i| (i as f32 * 0.37).sin()).collect(), [1, 16]),
            &dev,
        );
        let hot = |cls: [usize; 6]| {
            let mut v = vec![0.0f32; 24];
            for (var, c) in cls.iter().enumerate() {
                v[var * 4 + c] = 1.0;
            }
            Tensor::<2>::from_data(TensorData::new(v, [1, 24]), &dev)
        };
        let a = tensor_values(m.decode_logits(h.clone(), hot([0, 1, 2, 3, 1, 2])));
        let b = tensor_values(m.decode_logits(h.clone(), hot([3, 2, 1, 0, 1, 2])));
        assert_ne!(a[..8], b[..8]);
        assert_eq!(a[8..], b[8..]);
        let c = tensor_values(m.decode_logits(h, hot([0, 1, 2, 3, 0, 0])));
        assert_ne!(a[8..], c[8..], "the agent's variables are read");
        // Without the option the same training leaves those weights non-zero.
        let joint = trained(&ModelConfig {
            agent_decoder: Default::default(),
            dynamics_without_map: false,
            posterior_without_h: false,
            ..cfg.clone()
        });
        assert!(map_rows(&joint).iter().any(|&w| w != 0.0));
        let bad = ModelConfig {
            map_decoder: false,
            ..cfg
        };
        assert_eq!(bad.validate().unwrap_err().field, "model.agent_decoder");
    }

    #[test]
    fn dynamics_without_map_keep_the_gru_input_weights_from_the_map_at_zero() {
        use pepper_shared::model::loss::tensor_values;
        // img_in's rows 0..16 read the map variables and rows 16..24 the agent's.
        let dev = Device::flex();
        let (base, trained) = map_corridor();
        let cfg = ModelConfig {
            map_keep: true,
            dynamics_without_map: true,
            ..base
        };
        let rows = |m: &Rssm, from: usize, len: usize| {
            tensor_values(m.img_in.weight.val().narrow(0, from, len))
        };
        let m = trained(&cfg);
        assert!(rows(&m, 0, 16).iter().all(|&w| w == 0.0));
        assert!(rows(&m, 16, 8).iter().any(|&w| w != 0.0));
        // Two latents that differ in the map variables only give the same next h.
        let h = Tensor::<2>::from_data(
            TensorData::new((0..16).map(|i| (i as f32 * 0.37).sin()).collect(), [1, 16]),
            &dev,
        );
        let a = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 1.0], [1, 2]), &dev);
        let next = |cls: [u16; 6]| {
            let lat = OneHotLatent::new(&cls, 1, 6, 4, None, &dev);
            tensor_values(m.img_step_sparse(h.clone(), Some(&lat), a.clone()))
        };
        assert_eq!(next([0, 1, 2, 3, 1, 2]), next([3, 2, 1, 0, 1, 2]));
        assert_ne!(next([0, 1, 2, 3, 1, 2]), next([0, 1, 2, 3, 0, 0]));
        // Without the option the same training moves those weights.
        let joint = trained(&ModelConfig {
            dynamics_without_map: false,
            posterior_without_h: false,
            ..cfg.clone()
        });
        assert!(rows(&joint, 0, 16).iter().any(|&w| w != 0.0));
        let bad = ModelConfig {
            map_vars: None,
            map_decoder: false,
            map_keep: false,
            ..cfg
        };
        assert_eq!(
            bad.validate().unwrap_err().field,
            "model.dynamics_without_map"
        );
    }

    #[test]
    fn a_posterior_without_h_keeps_its_weights_from_h_at_zero() {
        use pepper_shared::model::loss::tensor_values;
        // post1's rows 0..16 read h (deter 16), the rest the embedding.
        let dev = Device::flex();
        let (base, trained) = map_corridor();
        let cfg = ModelConfig {
            posterior_without_h: true,
            ..base
        };
        let (hd, e) = (cfg.deter, cfg.embed);
        let rows = |m: &Rssm, from: usize, len: usize| {
            tensor_values(m.post1.weight.val().narrow(0, from, len))
        };
        let m = trained(&cfg);
        assert!(rows(&m, 0, hd).iter().all(|&w| w == 0.0));
        assert!(rows(&m, hd, e).iter().any(|&w| w != 0.0));
        // Two recurrent states give the same posterior for the same embedding.
        let vals = |n: usize, f: f32| (0..n).map(|i| (i as f32 * f).sin()).collect::<Vec<_>>();
        let emb = Tensor::<2>::from_data(TensorData::new(vals(e, 0.21), [1, e]), &dev);
        let post = |h: Vec<f32>| {
            let h = Tensor::<2>::from_data(TensorData::new(h, [1, hd]), &dev);
            tensor_values(m.post_logits(h, emb.clone()))
        };
        assert_eq!(post(vals(hd, 0.37)), post(vals(hd, 1.3)));
        // Without the option the same training moves those weights.
        let joint = trained(&ModelConfig {
            posterior_without_h: false,
            ..cfg
        });
        assert!(rows(&joint, 0, hd).iter().any(|&w| w != 0.0));
    }

    #[test]
    fn a_map_prior_bias_keeps_the_prior_weights_into_the_map_at_zero() {
        use pepper_shared::model::loss::tensor_values;
        // prior2 [Hh, S] and prior_skip [Hd, S]: columns 0..16 are the 4 map variables' logits
        // (4 classes), 16..24 the agent's.
        let dev = Device::flex();
        let (base, trained) = map_corridor();
        let cfg = ModelConfig {
            map_keep: true,
            map_prior_bias: true,
            ..base
        };
        let (hd, mk, s) = (cfg.deter, 16, 24);
        let cols = |m: &Rssm, from: usize, len: usize| {
            let mut v = tensor_values(m.prior2.weight.val().narrow(1, from, len));
            let skip = m.prior_skip.as_ref().unwrap().weight.val();
            v.extend(tensor_values(skip.narrow(1, from, len)));
            v
        };
        let m = trained(&cfg);
        assert!(cols(&m, 0, mk).iter().all(|&w| w == 0.0));
        assert!(cols(&m, mk, s - mk).iter().any(|&w| w != 0.0));
        // Two recurrent states give the same new-map logits and different agent logits.
        let prior = |f: f32| {
            let h = (0..hd).map(|i| (i as f32 * f).sin()).collect::<Vec<_>>();
            let h = Tensor::<2>::from_data(TensorData::new(h, [1, hd]), &dev);
            tensor_values(m.prior_logits(h, None))
        };
        let (a, b) = (prior(0.37), prior(1.3));
        assert_eq!(a[..mk], b[..mk]);
        assert_ne!(a[mk..], b[mk..]);
        // The biases are trained: the constant is not the initial one.
        let init = Rssm::with_seed(&cfg, m.shape().input, &dev, 5).unwrap();
        let zero_h = Tensor::<2>::zeros([1, hd], &dev);
        assert_ne!(
            tensor_values(init.prior_logits(zero_h.clone(), None))[..mk],
            tensor_values(m.prior_logits(zero_h, None))[..mk]
        );
        // Without the option the same training moves those weights.
        let free = trained(&ModelConfig {
            map_prior_bias: false,
            posterior_modes: false,
            imagine_reencode: false,
            ..cfg.clone()
        });
        assert!(cols(&free, 0, mk).iter().any(|&w| w != 0.0));
        let bad = ModelConfig {
            map_keep: false,
            ..cfg
        };
        assert_eq!(bad.validate().unwrap_err().field, "model.map_prior_bias");
    }

    #[test]
    fn the_change_input_feeds_the_map_change_into_the_step_after_it() {
        // Two windows of 4 steps over 3 planes of 1 x 4 (two tile planes, the agent's): the
        // first keeps its tiles, the second changes them between steps 1 and 2. The change
        // c = change(s_1, s_2) enters the GRU at step 3, so zeroing its `img_in` row changes
        // only the second window's h_3.
        let dev = Device::flex();
        let dims = InputDims {
            obs_shape: [3, 1, 4],
            ..corridor_dims()
        };
        let cfg = ModelConfig {
            latent_vars: 8,
            map_vars: Some(6),
            map_keep: true,
            change_input: true,
            ..tiny_model()
        };
        let m = Rssm::with_seed(&cfg, dims, &dev, 3).unwrap();
        let (t, b, o) = (4, 2, 12);
        let tiles_a = [1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0, 0.0];
        let tiles_b = [0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 1.0];
        let mut obs = Vec::with_capacity(t * b * o);
        for step in 0..t {
            for window in 0..b {
                let tiles = if window == 1 && step >= 2 {
                    tiles_b
                } else {
                    tiles_a
                };
                obs.extend_from_slice(&tiles);
                let mut agent = [0.0; 4];
                agent[step] = 1.0;
                obs.extend_from_slice(&agent);
            }
        }
        let obs = Tensor::<2>::from_data(TensorData::new(obs, [t * b, o]), &dev);
        let act = onehot_rows(&[1; 8], 2, &dev);
        let run = |m: &Rssm| {
            let embed = m.encode(obs.clone());
            let map = m.map_logits(obs.clone());
            let mut noise = ChaCha8Rng::seed_from_u64(2);
            filter_window(m, (&embed, map.as_ref()), &act, (t, b), &mut noise, &dev)
        };
        let on = run(&m);
        // The map code changed in the second window between steps 1 and 2, and only there.
        let v = 8;
        let codes = |step: usize, w: usize| &on.classes[(step * b + w) * v..][..6];
        assert_eq!(codes(1, 0), codes(2, 0));
        assert_ne!(codes(1, 1), codes(2, 1));
        let mut off = m.clone();
        let [rows, cols] = off.img_in.weight.dims();
        let mut w = pepper_shared::model::loss::tensor_values(off.img_in.weight.val());
        w[(rows - 1) * cols..].fill(0.0);
        off.img_in.weight =
            Param::from_tensor(Tensor::from_data(TensorData::new(w, [rows, cols]), &dev));
        let off = run(&off);
        let hs = |f: &Filtered| pepper_shared::model::loss::tensor_values(f.hs.clone());
        let (h_on, h_off) = (hs(&on), hs(&off));
        let d = cfg.deter;
        for step in 0..t {
            for window in 0..b {
                let r = (step * b + window) * d;
                let same = h_on[r..r + d] == h_off[r..r + d];
                assert_eq!(
                    same,
                    !(window == 1 && step == 3),
                    "step {step} window {window}"
                );
            }
        }
        // Without the keep gate there is no change input.
        let bad = ModelConfig {
            map_keep: false,
            ..cfg
        };
        assert_eq!(bad.validate().unwrap_err().field, "model.change_input");
    }

    #[test]
    fn the_agent_plane_scale_weights_only_the_last_plane_of_the_fitted_image_term() {
        // Corridor observations: 12 values, so the "agent plane" is the last 12 / 5 = 2.
        let dev = Device::flex();
        let (m, batch) = corridor_model_and_batch(&dev);
        let run = |scale: Option<f64>| {
            let cfg = TrainConfig {
                agent_plane_scale: scale,
                ..tiny_train()
            };
            let l = elbo(&m, &batch, &cfg, &mut ChaCha8Rng::seed_from_u64(2), &dev);
            (scalar(l.model), scalar(l.image))
        };
        let (plain, image) = run(None);
        let (one, image1) = run(Some(1.0));
        assert!((plain - one).abs() < 1e-4 * plain.abs(), "{plain} vs {one}");
        assert_eq!(image, image1);
        // The reported image term stays the plain log-likelihood; the loss moves by
        // (w - 1) * (the last plane's log-likelihood), which is negative.
        let (zero, image0) = run(Some(0.0));
        let (three, image3) = run(Some(3.0));
        assert_eq!((image0, image3), (image, image));
        assert!(zero < plain && plain < three, "{zero} {plain} {three}");
        let (d0, d3) = (plain - zero, three - plain);
        assert!((d3 - 2.0 * d0).abs() < 1e-3 * d3, "{d0} {d3}");
    }

    #[test]
    fn the_tile_plane_scale_weights_each_tile_plane_of_the_fitted_image_term() {
        // Corridor observations: 12 values in five "planes" of 2 (the last two values unused).
        let dev = Device::flex();
        let (m, batch) = corridor_model_and_batch(&dev);
        let run = |scale: Option<[f64; 4]>| {
            let cfg = TrainConfig {
                tile_plane_scale: scale,
                ..tiny_train()
            };
            scalar(elbo(&m, &batch, &cfg, &mut ChaCha8Rng::seed_from_u64(2), &dev).model)
        };
        let plain = run(None);
        let ones = run(Some([1.0; 4]));
        assert!(
            (plain - ones).abs() < 1e-4 * plain.abs(),
            "{plain} vs {ones}"
        );
        // Each plane's weight moves the loss by (w - 1) times that plane's log-likelihood
        // (negative); the moves of two planes add up.
        let d = |p: usize| {
            let mut w = [1.0; 4];
            w[p] = 2.0;
            run(Some(w)) - plain
        };
        let (d0, d2) = (d(0), d(2));
        assert!(d0 > 0.0 && d2 > 0.0, "{d0} {d2}");
        let both = run(Some([2.0, 1.0, 2.0, 1.0])) - plain;
        assert!((both - d0 - d2).abs() < 1e-3 * both, "{both} {d0} {d2}");
        let bad = TrainConfig {
            tile_plane_scale: Some([1.0, -1.0, 1.0, 1.0]),
            ..tiny_train()
        };
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("train.tile_plane_scale[1]"), "{e}");
    }

    #[test]
    fn the_posterior_init_gain_scales_only_the_posterior_logits() {
        let dev = Device::flex();
        let plain = Trainer::new(&tiny_model(), corridor_dims(), &tiny_train(), 7, &dev).unwrap();
        let cfg = TrainConfig {
            post_init_gain: 20.0,
            ..tiny_train()
        };
        let gained = Trainer::new(&tiny_model(), corridor_dims(), &cfg, 7, &dev).unwrap();
        let vals = |t: Tensor<2>| pepper_shared::model::loss::tensor_values(t);
        let (a, b) = (plain.model(), gained.model());
        for (x, y) in vals(a.post2.weight.val())
            .iter()
            .zip(vals(b.post2.weight.val()))
        {
            assert!((20.0 * x - y).abs() < 1e-5 * (1.0 + y.abs()));
        }
        assert_eq!(vals(a.prior2.weight.val()), vals(b.prior2.weight.val()));
        assert_eq!(a.post2.weight.id, b.post2.weight.id);
        // The gained model still trains.
        let replay = Replay::new(corridor_episodes(8, 16));
        let mut gained = gained;
        assert!(gained.step(&replay).unwrap().total.is_finite());
    }
}
