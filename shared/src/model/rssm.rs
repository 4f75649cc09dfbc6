//! The RSSM world model (DreamerV2 with discrete latents) as burn modules.
//!
//! Dims: B batch, V latent variables, K classes, S = V*K, Hd deterministic (GRU) size, Hh hidden,
//! E embedding, A actions, C reward categories, O = observation length (C*H*W, CHW layout),
//! M ensemble members, He ensemble hidden. ELU activations (alpha 1) everywhere unless stated.
//! The flattened latent index is `v*K + k`. A burn [`Linear`] weight is `[d_in, d_out]`
//! (`y = x W + b`).
//!
//! One real step, with `h_0 = 0`, `s_{-1} = 0`, `a_{-1} = 0` (zero vector):
//! ```text
//! h_t   = gru(img_in(cat(s_{t-1}, onehot(a_{t-1}))), h_{t-1})
//! prior = softmax(prior2(elu(prior1(h_t))))              p(s_t | h_t)
//! post  = softmax(post2(elu(post1(cat(h_t, enc(o_t))))))  q(s_t | h_t, o_t)
//! feat  = cat(h_t, s_t)                                   decoder, reward head
//! ens_m = member_m(cat(h_t, s_t, onehot(a_t)))            predicts enc(o_{t+1})
//! ```
//! With `model.change_input` the GRU input also reads `c_{t-1}`, the fraction of map variables
//! whose class changed from `s_{t-2}` to `s_{t-1}` (`img_in(cat(s_{t-1}, onehot(a_{t-1}),
//! c_{t-1}))`, [`Rssm::with_change`]; `c = 0` at the first two steps).
//! Every forward method takes observations flattened to `[B, O]`, whatever the encoder kind.

use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::optim::GradientsParams;
use burn::tensor::activation::{log_softmax, sigmoid, softmax, tanh};
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::ModelError;
use super::config::{AgentDecoder, ModelConfig};

/// ELU (`alpha` > 0) with a finite gradient for every finite input:
/// `elu(x) = x` for `x > 0`, `alpha (e^x - 1)` otherwise.
///
/// burn 0.22.1's `activation::elu` evaluates `e^x` on every element and then picks `x` where
/// `x > 0`; above `x ~ 88.7` that `e^x` is `inf` in f32, and the unused branch's backward gives
/// `0 * inf = NaN`, which makes the whole gradient non-finite once one pre-activation of a
/// batch is that large. Here the exponential only sees `min(x, 0)`. The values equal burn's
/// bit for bit (`min(x, 0) = x` wherever the exponential is used).
pub fn elu<const D: usize>(x: Tensor<D>, alpha: f64) -> Tensor<D> {
    let neg = x.clone().lower_equal_scalar(0.0);
    let exp_branch = x
        .clone()
        .clamp_max(0.0)
        .exp()
        .sub_scalar(1.0)
        .mul_scalar(alpha);
    x.mask_where(neg, exp_branch)
}

/// Epsilon of the GRU cell's layer norm (DreamerV2 / Keras default).
pub const GRU_NORM_EPS: f64 = 1e-3;

/// The keep gate's starting bias (`model.map_keep`): `g = sigmoid(2) = 0.88`.
pub const KEEP_GATE_INIT: f32 = 2.0;

/// The smallest probability of a gated prior's class before its log (`model.map_keep`):
/// keeps `log` finite where a class has neither the kept mass nor the prior's.
pub const KEEP_MIN_PROB: f32 = 1e-30;

/// Up to this many classes per variable, [`onehot_matmul`] multiplies the dense
/// straight-through rows `onehot + p - sg(p)` by `W_s` (one product forward, two backward)
/// instead of gathering V rows per sample: at K = 4 the gather materialises `N*V*D` floats
/// and its scatter-add backward zero-fills a `[S, D]` gradient per call, slower than the
/// product it replaces (`model.latent_classes = 64`, the paper's, keeps the gather).
pub const DENSE_MAX_CLASSES: usize = 8;

/// Channels of the three convolution stages of the image encoder (the decoder mirrors them).
pub const CONV_CHANNELS: [usize; 3] = [16, 32, 64];

/// Which observation encoder and decoder the model uses; it follows the environment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderKind {
    /// MLP over the flattened binary planes (FrozenLake).
    Mlp,
    /// Three stride-2 convolutions over a square RGB image (TileWorld).
    Conv,
}

/// Sizes the environment dictates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct InputDims {
    /// Observation shape `[C, H, W]`.
    pub obs_shape: [usize; 3],
    /// A: number of discrete actions.
    pub num_actions: usize,
    /// C: number of reward categories.
    pub reward_cats: usize,
    /// Encoder/decoder kind.
    pub encoder: EncoderKind,
}

impl InputDims {
    /// O = C*H*W, the flattened observation length.
    pub fn obs_len(&self) -> usize {
        self.obs_shape.iter().product()
    }

    /// Checks that the sizes can be modelled (conv: square image with side divisible by 8).
    pub fn validate(&self) -> Result<(), ModelError> {
        let [c, h, w] = self.obs_shape;
        if c == 0 || h == 0 || w == 0 || self.num_actions == 0 || self.reward_cats == 0 {
            return Err(ModelError::Dims(format!(
                "every size must be positive: {self:?}"
            )));
        }
        if self.encoder == EncoderKind::Conv && (h != w || h % 8 != 0) {
            return Err(ModelError::Dims(format!(
                "the conv encoder needs a square image with side divisible by 8, got {h}x{w}"
            )));
        }
        Ok(())
    }
}

/// Every size of a built model, in one copyable value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RssmShape {
    /// V.
    pub latent_vars: usize,
    /// K.
    pub latent_classes: usize,
    /// Hd.
    pub deter: usize,
    /// Hh.
    pub hidden: usize,
    /// E.
    pub embed: usize,
    /// M.
    pub ensemble: usize,
    /// He.
    pub ensemble_hidden: usize,
    /// The environment's sizes.
    pub input: InputDims,
    /// The reward category is read off the decoded observation (`model.plane_reward`).
    pub plane_reward: bool,
    /// The GRU input has one more column, the map's change at the last step
    /// (`model.change_input`).
    pub change_input: bool,
    /// What the agent plane's decoder reads of the map variables (`model.agent_decoder`).
    pub agent_decoder: AgentDecoder,
    /// The GRU input layer's weights from the map variables are held at zero
    /// (`model.dynamics_without_map`).
    pub dynamics_without_map: bool,
    /// The first posterior layer's weights from `h` are held at zero
    /// (`model.posterior_without_h`).
    pub posterior_without_h: bool,
    /// Imagined steps take the prior's mode of every variable (`model.imagine_modes`).
    pub imagine_modes: bool,
    /// The map variables' new-map prior logits are the prior layers' biases alone
    /// (`model.map_prior_bias`).
    pub map_prior_bias: bool,
    /// Training and filtering take every variable's posterior mode (`model.posterior_modes`).
    pub posterior_modes: bool,
    /// Imagined steps continue from the posterior's modes of their re-encoded decoded
    /// observation (`model.imagine_reencode`).
    pub imagine_reencode: bool,
    /// The image likelihood's fixed standard deviation (`model.image_gaussian_sd`; Bernoulli
    /// without it).
    pub image_sd: Option<f32>,
    /// The training-only pose head's `[cols, rows]` (`model.pose_grid`).
    pub pose_grid: Option<[usize; 2]>,
}

impl RssmShape {
    /// The shape of a model built from `cfg` for `input`.
    pub fn new(cfg: &ModelConfig, input: InputDims) -> Self {
        Self {
            latent_vars: cfg.latent_vars,
            latent_classes: cfg.latent_classes,
            deter: cfg.deter,
            hidden: cfg.hidden,
            embed: cfg.embed,
            ensemble: cfg.ensemble,
            ensemble_hidden: cfg.ensemble_hidden,
            input,
            plane_reward: cfg.plane_reward,
            change_input: cfg.change_input,
            agent_decoder: cfg.agent_decoder,
            dynamics_without_map: cfg.dynamics_without_map,
            posterior_without_h: cfg.posterior_without_h,
            imagine_modes: cfg.imagine_modes,
            map_prior_bias: cfg.map_prior_bias,
            posterior_modes: cfg.posterior_modes,
            imagine_reencode: cfg.imagine_reencode,
            image_sd: cfg.image_gaussian_sd.map(|sd| sd as f32),
            pose_grid: cfg.pose_grid,
        }
    }

    /// S = V*K.
    pub fn stoch(&self) -> usize {
        self.latent_vars * self.latent_classes
    }

    /// Hd + S, the feature size of the decoder and reward head.
    pub fn feat(&self) -> usize {
        self.deter + self.stoch()
    }

    /// O.
    pub fn obs_len(&self) -> usize {
        self.input.obs_len()
    }

    /// A.
    pub fn num_actions(&self) -> usize {
        self.input.num_actions
    }

    /// C.
    pub fn reward_cats(&self) -> usize {
        self.input.reward_cats
    }
}

/// Per-plane standardisation of an observation, `x'_{c,i} = (x_{c,i} - shift_c) * scale_c`
/// (`scale_c = 1 / sd_c`). Its two vectors are set from the training data and never trained
/// (the forward pass reads them without gradient), but travel in the snapshot.
#[derive(Module, Debug)]
pub struct InputNorm {
    /// `[C]` per-plane mean.
    pub shift: Param<Tensor<1>>,
    /// `[C]` per-plane inverse standard deviation.
    pub scale: Param<Tensor<1>>,
}

impl InputNorm {
    /// x: [B, C*P] (CHW flattened, `P` values per plane) -> standardised [B, C*P].
    pub fn forward(&self, x: Tensor<2>, planes: usize) -> Tensor<2> {
        let [b, o] = x.dims();
        let per = o / planes;
        let shift = self.shift.val().detach().reshape([1, planes, 1]);
        let scale = self.scale.val().detach().reshape([1, planes, 1]);
        ((x.reshape([b, planes, per]) - shift) * scale).reshape([b, o])
    }
}

/// Weight-shared local front-end of the MLP encoder: `c2` position-invariant detectors,
/// `f = max_{y,x} elu(c2(elu(c1(x))))[:, :, y, x]`.
#[derive(Module, Debug)]
pub struct LocalFeatures {
    /// Conv2d(C -> c1, k3, s1, p1).
    pub c1: Conv2d,
    /// Conv2d(c1 -> c2, k1).
    pub c2: Conv2d,
}

impl LocalFeatures {
    /// x: [B, C, H, W] -> [B, c2] (the maximum of each detector over all cells).
    ///
    /// The convolutions are computed as matrix products over patches (the same values as
    /// `Conv2d::forward`, many times faster in training on the CPU backends):
    /// ```text
    /// P    = patches of pad(x, 1): [B*H*W, 9C], column (ky*3 + kx)*C + ci
    /// a1   = elu(P W1 + b1)        W1 = c1.weight [c1, C, 3, 3] as [(ky, kx, ci), c1]
    /// a2   = a1 W2                 W2 = c2.weight [c2, c1, 1, 1] as [c1, c2]
    /// f    = elu(max over the H*W cells of a2 + b2): [B, c2]
    ///      = max over the cells of elu(a1 W2 + b2) (elu and + b2 are monotone)
    /// ```
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let [b, c, h, w] = x.dims();
        let xp = x.pad((1, 1, 1, 1), burn::tensor::ops::PadMode::Constant(0.0));
        let mut shifted = Vec::with_capacity(9);
        for ky in 0..3 {
            for kx in 0..3 {
                shifted.push(xp.clone().narrow(2, ky, h).narrow(3, kx, w));
            }
        }
        // [B, 9C, H, W] -> [B*H*W, 9C].
        let patches = Tensor::cat(shifted, 1)
            .reshape([b, 9 * c, h * w])
            .swap_dims(1, 2)
            .reshape([b * h * w, 9 * c]);
        let [c1, _, _, _] = self.c1.weight.dims();
        let w1 = self
            .c1
            .weight
            .val()
            .permute([2, 3, 1, 0])
            .reshape([9 * c, c1]);
        let mut a1 = patches.matmul(w1);
        if let Some(b1) = &self.c1.bias {
            a1 = a1 + b1.val().unsqueeze_dim::<2>(0);
        }
        let a1 = elu(a1, 1.0);
        let [c2, _, _, _] = self.c2.weight.dims();
        let w2 = self.c2.weight.val().reshape([c2, c1]).transpose();
        // max_cells elu(z + b2) = elu(max_cells(z) + b2): elu and the bias are monotone, so
        // both act on the [B, c2] maxima instead of every cell's [B*H*W, c2].
        let mut f = a1
            .matmul(w2)
            .reshape([b, h * w, c2])
            .max_dim(1)
            .reshape([b, c2]);
        if let Some(b2) = &self.c2.bias {
            f = f + b2.val().unsqueeze_dim::<2>(0);
        }
        elu(f, 1.0)
    }
}

/// MLP observation encoder: `elu(l2(elu(l1(cat(norm(x), local(norm(x)))))))`, `[B, O] -> [B, E]`;
/// `norm` and `local` are optional (identity and nothing when absent).
#[derive(Module, Debug)]
pub struct MlpEncoder {
    /// Linear(O + c2, Hh) (c2 = 0 without the local front-end).
    pub l1: Linear,
    /// Linear(Hh, E).
    pub l2: Linear,
    /// Per-plane standardisation (`model.standardise`).
    pub norm: Option<InputNorm>,
    /// Local front-end (`model.local_channels`).
    pub local: Option<LocalFeatures>,
    /// Linear(O + c2, E), no activation, added to the embedding (`model.skips`).
    pub skip: Option<Linear>,
}

impl MlpEncoder {
    /// The dense encoder's input: x: [B, O] (CHW of `obs_shape`) -> [B, O + c2], the
    /// standardised planes followed by the local detectors.
    pub fn input(&self, x: Tensor<2>, obs_shape: [usize; 3]) -> Tensor<2> {
        let [c, h, w] = obs_shape;
        let x = match &self.norm {
            Some(n) => n.forward(x, c),
            None => x,
        };
        match &self.local {
            Some(l) => {
                let [b, _] = x.dims();
                let f = l.forward(x.clone().reshape([b, c, h, w]));
                Tensor::cat(vec![x, f], 1)
            }
            None => x,
        }
    }

    /// x: [B, O] -> [B, E]: `elu(l2(elu(l1(x')))) (+ skip(x'))`, `x'` the dense input.
    pub fn forward(&self, x: Tensor<2>, obs_shape: [usize; 3]) -> Tensor<2> {
        let x = self.input(x, obs_shape);
        let e = elu(self.l2.forward(elu(self.l1.forward(x.clone()), 1.0)), 1.0);
        match &self.skip {
            Some(skip) => e + skip.forward(x),
            None => e,
        }
    }
}

/// Convolutional image encoder for `[B, 3, R, R]` images.
///
/// c1 Conv2d(3->16, k4, s2, p1) ELU, c2 (16->32) ELU, c3 (32->64) ELU, flatten (CHW order)
/// `[B, 64*(R/8)^2]`, out Linear(64*(R/8)^2, E) ELU.
#[derive(Module, Debug)]
pub struct ConvEncoder {
    /// Conv2d(3 -> 16, k4, s2, p1).
    pub c1: Conv2d,
    /// Conv2d(16 -> 32, k4, s2, p1).
    pub c2: Conv2d,
    /// Conv2d(32 -> 64, k4, s2, p1).
    pub c3: Conv2d,
    /// Linear(64*(R/8)^2, E).
    pub out: Linear,
}

impl ConvEncoder {
    /// x: [B, C, R, R] -> [B, E].
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let x = elu(self.c1.forward(x), 1.0);
        let x = elu(self.c2.forward(x), 1.0);
        let x = elu(self.c3.forward(x), 1.0);
        let [b, c, h, w] = x.dims();
        elu(self.out.forward(x.reshape([b, c * h * w])), 1.0)
    }
}

/// MLP observation decoder giving Bernoulli logits: `out(elu(l2(elu(l1(feat))))) (+ skip(feat))`.
#[derive(Module, Debug)]
pub struct MlpDecoder {
    /// Linear(Hd + S, Hh).
    pub l1: Linear,
    /// Linear(Hh, Hh).
    pub l2: Linear,
    /// Linear(Hh, O), no activation (logits).
    pub out: Linear,
    /// Linear(Hd + S, O), no activation, added to the logits (`model.skips`).
    pub skip: Option<Linear>,
}

impl MlpDecoder {
    /// feat: [B, Hd+S] -> logits [B, O].
    pub fn forward(&self, feat: Tensor<2>) -> Tensor<2> {
        self.forward_from(feat, 0)
    }

    /// feat: [B, Hd+S] -> the logits' columns from `from` on, [B, O - from]: the output layer
    /// and the skip evaluated on those columns only (with `model.map_decoder` the tile columns
    /// come from the map decoder, and computing them here would only be thrown away).
    pub fn forward_from(&self, feat: Tensor<2>, from: usize) -> Tensor<2> {
        let x = elu(self.l1.forward(feat.clone()), 1.0);
        let x = elu(self.l2.forward(x), 1.0);
        let y = linear_from(&self.out, x, from);
        match &self.skip {
            Some(skip) => y + linear_from(skip, feat, from),
            None => y,
        }
    }
}

/// x: [B, I] -> `x W[:, from..] + b[from..]`: [B, O - from], the output columns of `lin` from
/// `from` on (all of them, `lin.forward(x)`, for `from = 0`).
fn linear_from(lin: &Linear, x: Tensor<2>, from: usize) -> Tensor<2> {
    if from == 0 {
        return lin.forward(x);
    }
    let [_, o] = lin.weight.dims();
    let y = x.matmul(lin.weight.val().narrow(1, from, o - from));
    match &lin.bias {
        Some(b) => y + b.val().narrow(0, from, o - from).unsqueeze_dim::<2>(0),
        None => y,
    }
}

/// Transposed-convolution image decoder giving Bernoulli logits.
///
/// lin Linear(Hd+S, 64*(R/8)^2) (no activation) -> reshape [B, 64, R/8, R/8] ->
/// d1 ConvTranspose2d(64->32, k4, s2, p1) ELU -> d2 (32->16) ELU -> d3 (16->3) -> [B, 3, R, R].
#[derive(Module, Debug)]
pub struct ConvDecoder {
    /// Linear(Hd + S, 64*(R/8)^2).
    pub lin: Linear,
    /// ConvTranspose2d(64 -> 32, k4, s2, p1).
    pub d1: ConvTranspose2d,
    /// ConvTranspose2d(32 -> 16, k4, s2, p1).
    pub d2: ConvTranspose2d,
    /// ConvTranspose2d(16 -> 3, k4, s2, p1), no activation (logits).
    pub d3: ConvTranspose2d,
}

impl ConvDecoder {
    /// feat: [B, Hd+S] -> logits [B, 3, R, R] (`side8` = R/8).
    pub fn forward(&self, feat: Tensor<2>, side8: usize) -> Tensor<4> {
        let x = self.lin.forward(feat);
        let [b, _] = x.dims();
        let x = x.reshape([b, CONV_CHANNELS[2], side8, side8]);
        let x = elu(self.d1.forward(x), 1.0);
        let x = elu(self.d2.forward(x), 1.0);
        self.d3.forward(x)
    }
}

/// DreamerV2 GRU cell with layer norm.
///
/// ```text
/// parts = norm(lin(cat(x, h)))          [B, 3*Hd], split in this order:
/// reset  = sigmoid(parts[0:Hd])
/// cand   = tanh(reset * parts[Hd:2Hd])
/// update = sigmoid(parts[2Hd:3Hd] - 1)
/// h'     = update * cand + (1 - update) * h
/// ```
#[derive(Module, Debug)]
pub struct GruCell {
    /// Linear(Hh + Hd, 3*Hd), no bias, over `cat(x, h)`.
    pub lin: Linear,
    /// LayerNorm(3*Hd), epsilon [`GRU_NORM_EPS`].
    pub norm: LayerNorm,
}

impl GruCell {
    /// x: [B, Hh], h: [B, Hd] -> h': [B, Hd].
    pub fn forward(&self, x: Tensor<2>, h: Tensor<2>) -> Tensor<2> {
        let parts = self
            .norm
            .forward(self.lin.forward(Tensor::cat(vec![x, h.clone()], 1)));
        let mut it = parts.chunk(3, 1).into_iter();
        let (Some(reset), Some(cand), Some(update)) = (it.next(), it.next(), it.next()) else {
            unreachable!("chunk(3) of a [B, 3*Hd] tensor gives three parts")
        };
        let reset = sigmoid(reset);
        let cand = tanh(reset * cand);
        let update = sigmoid(update - 1.0);
        update.clone() * cand + (update.neg() + 1.0) * h
    }
}

/// One ensemble member: `out(elu(l2(elu(l1(cat(h, s, onehot(a)))))))`, predicting enc(o_{t+1}).
#[derive(Module, Debug)]
pub struct EnsembleMember {
    /// Linear(Hd + S + A, He).
    pub l1: Linear,
    /// Linear(He, He).
    pub l2: Linear,
    /// Linear(He, E), no activation.
    pub out: Linear,
}

impl EnsembleMember {
    /// x = cat(h, s_flat, onehot(a)): [B, Hd+S+A] -> [B, E].
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let x = elu(self.l1.forward(x), 1.0);
        let x = elu(self.l2.forward(x), 1.0);
        self.out.forward(x)
    }
}

/// The world model. Field names, layer shapes and concatenation orders are part of the shared
/// interface: the planner's fast inference reads these weights directly.
#[derive(Module, Debug)]
pub struct Rssm {
    /// FrozenLake: l1 Linear(O, Hh) ELU, l2 Linear(Hh, E) ELU.
    pub enc_mlp: Option<MlpEncoder>,
    /// TileWorld: c1, c2, c3 Conv2d(k4, s2, p1) ELU, flatten, out Linear(1024, E) ELU.
    pub enc_conv: Option<ConvEncoder>,
    /// Linear(S + A, Hh) ELU over cat(s_flat, onehot(a)); Linear(S + A + 1, Hh) over
    /// cat(s_flat, onehot(a), c) with `model.change_input` ([`Rssm::with_change`]).
    pub img_in: Linear,
    /// GRU cell over (img_in output, h).
    pub gru: GruCell,
    /// Linear(Hd, Hh) ELU.
    pub prior1: Linear,
    /// Linear(Hh, S): prior logits, reshaped to [B, V, K].
    pub prior2: Linear,
    /// Linear(Hd, S), no activation, added to the prior logits (`model.skips`).
    pub prior_skip: Option<Linear>,
    /// `[S]` sticky-prior weights `c` (`model.prior_copy`): `c ⊙ s_{t-1}` is added to the prior
    /// logits.
    pub prior_copy: Option<Param<Tensor<1>>>,
    /// Linear(Hd, M): the map variables' keep-gate logits (`model.map_keep`), `g =
    /// sigmoid(keep_gate(h))`.
    pub keep_gate: Option<Linear>,
    /// Linear(Hd + E, Hh) ELU over cat(h, embed).
    pub post1: Linear,
    /// Linear(Hh, S): posterior logits, reshaped to [B, V, K].
    pub post2: Linear,
    /// Linear(E, S), no activation, added to the posterior logits (`model.skips`).
    pub post_skip: Option<Linear>,
    /// Linear((C - 1) * H * W, M * K): the map variables' posterior logits from every plane
    /// but the last (`model.map_vars`).
    pub post_map: Option<Linear>,
    /// Linear(H * W, (V - M) * K): the other variables' posterior logits from the last plane,
    /// the agent's, alone (`model.agent_plane_posterior`).
    pub post_agent: Option<Linear>,
    /// Linear(M * K, (C - 1) * H * W): every plane but the last decoded from the map
    /// variables alone (`model.map_decoder`).
    pub dec_map: Option<Linear>,
    /// MLP decoder (FrozenLake): Bernoulli logits of every plane cell.
    pub dec_mlp: Option<MlpDecoder>,
    /// Conv decoder (TileWorld): Bernoulli logits of every pixel channel.
    pub dec_conv: Option<ConvDecoder>,
    /// Linear(Hd + S, Hh) ELU.
    pub reward1: Linear,
    /// Linear(Hh, C): reward-category logits.
    pub reward2: Linear,
    /// M one-step predictors of the next embedding.
    pub ensemble: Vec<EnsembleMember>,
    /// Linear(Hd + S, Hh) ELU: the training-only pose head's hidden layer (`model.pose_grid`).
    pub pose1: Option<Linear>,
    /// Linear(Hh, cols * rows): pose logits (`model.pose_grid`).
    pub pose2: Option<Linear>,
    /// Sizes of this model.
    #[module(skip)]
    pub shape: RssmShape,
}

/// Replaces the values of a vector parameter by `v`, keeping its id (so snapshot bytes stay a
/// function of the values).
fn set_param(p: &mut Param<Tensor<1>>, v: &[f32]) {
    let dev = p.val().device();
    let mut fresh = Param::from_tensor(Tensor::<1>::from_data(
        TensorData::new(v.to_vec(), [v.len()]),
        &dev,
    ));
    fresh.id = p.id;
    *p = fresh;
}

/// x `[B, S]` -> `cat(sg(x[:, :cols]), x[:, cols:])`: the same values, no gradient to the first
/// `cols` columns (all of them when `cols >= S`).
fn detach_prefix(x: Tensor<2>, cols: usize) -> Tensor<2> {
    let [_, s] = x.dims();
    if cols >= s {
        return x.detach();
    }
    Tensor::cat(
        vec![
            x.clone().narrow(1, 0, cols).detach(),
            x.narrow(1, cols, s - cols),
        ],
        1,
    )
}

/// Sets rows `rows` of a weight matrix to zero, keeping its id.
fn zero_rows(p: &mut Param<Tensor<2>>, rows: std::ops::Range<usize>) {
    let [_, cols] = p.val().dims();
    zero_block(p, rows, 0..cols);
}

/// Sets the block `rows x cols` of a weight matrix to zero, keeping its id.
fn zero_block(
    p: &mut Param<Tensor<2>>,
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
) {
    let w = p.val();
    let zeros = Tensor::<2>::zeros([rows.len(), cols.len()], &w.device());
    let mut fresh = Param::from_tensor(w.slice_assign([rows, cols], zeros).detach());
    fresh.id = p.id;
    *p = fresh;
}

/// Builds a Linear layer (parameters are replaced by [`DeterministicInit`] afterwards).
fn linear(d_in: usize, d_out: usize, dev: &Device) -> Linear {
    LinearConfig::new(d_in, d_out).init(dev)
}

/// Conv2d(c_in -> c_out, k4, s2, p1).
fn conv(c_in: usize, c_out: usize, dev: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [4, 4])
        .with_stride([2, 2])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init(dev)
}

/// ConvTranspose2d(c_in -> c_out, k4, s2, p1): doubles the side.
fn deconv(c_in: usize, c_out: usize, dev: &Device) -> ConvTranspose2d {
    ConvTranspose2dConfig::new([c_in, c_out], [4, 4])
        .with_stride([2, 2])
        .with_padding([1, 1])
        .init(dev)
}

impl Rssm {
    /// Builds a model with the deterministic initialisation of seed 0.
    pub fn new(cfg: &ModelConfig, input: InputDims, dev: &Device) -> Result<Self, ModelError> {
        Self::with_seed(cfg, input, dev, 0)
    }

    /// Builds a model whose initial weights are a pure function of `seed`.
    ///
    /// Weights: Glorot uniform, `U(-l, l)`, `l = sqrt(6 / (fan_in + fan_out))` (DreamerV2's Keras
    /// default); biases 0; layer-norm gains 1. Drawn from a ChaCha8 stream in module order, and
    /// parameter ids numbered in the same order, so equal seeds give bit-identical models and
    /// snapshot bytes. burn's global RNG is not used.
    pub fn with_seed(
        cfg: &ModelConfig,
        input: InputDims,
        dev: &Device,
        seed: u64,
    ) -> Result<Self, ModelError> {
        cfg.validate().map_err(ModelError::Config)?;
        cfg.validate_for(input.encoder)
            .map_err(ModelError::Config)?;
        input.validate()?;
        if cfg.plane_reward
            && (input.encoder != EncoderKind::Mlp || input.obs_shape[0] != input.reward_cats + 1)
        {
            return Err(ModelError::Config(crate::field_error::ConfigError::new(
                "model.plane_reward",
                true,
                format!(
                    "false unless the observation is {} tile planes and the agent's \
                     (FrozenLake); this one has {} planes, {} reward categories",
                    input.reward_cats, input.obs_shape[0], input.reward_cats
                ),
            )));
        }
        let shape = RssmShape::new(cfg, input);
        let (s, hd, hh, e) = (shape.stoch(), shape.deter, shape.hidden, shape.embed);
        let (a, c, o) = (input.num_actions, input.reward_cats, input.obs_len());
        let [ch, side, _] = input.obs_shape;
        let conv_flat = CONV_CHANNELS[2] * (side / 8) * (side / 8);
        let (enc_mlp, enc_conv, dec_mlp, dec_conv) = match input.encoder {
            EncoderKind::Mlp => (
                Some(MlpEncoder {
                    l1: linear(o + cfg.local_channels.map_or(0, |c| c[1]), hh, dev),
                    l2: linear(hh, e, dev),
                    norm: cfg.standardise.then(|| InputNorm {
                        shift: Param::from_tensor(Tensor::zeros([ch], dev)),
                        scale: Param::from_tensor(Tensor::ones([ch], dev)),
                    }),
                    local: cfg.local_channels.map(|[c1, c2]| LocalFeatures {
                        c1: Conv2dConfig::new([ch, c1], [3, 3])
                            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                            .init(dev),
                        c2: Conv2dConfig::new([c1, c2], [1, 1]).init(dev),
                    }),
                    skip: cfg
                        .skips
                        .then(|| linear(o + cfg.local_channels.map_or(0, |c| c[1]), e, dev)),
                }),
                None,
                Some(MlpDecoder {
                    l1: linear(hd + s, hh, dev),
                    l2: linear(hh, hh, dev),
                    out: linear(hh, o, dev),
                    skip: cfg.skips.then(|| linear(hd + s, o, dev)),
                }),
                None,
            ),
            EncoderKind::Conv => (
                None,
                Some(ConvEncoder {
                    c1: conv(ch, CONV_CHANNELS[0], dev),
                    c2: conv(CONV_CHANNELS[0], CONV_CHANNELS[1], dev),
                    c3: conv(CONV_CHANNELS[1], CONV_CHANNELS[2], dev),
                    out: linear(conv_flat, e, dev),
                }),
                None,
                Some(ConvDecoder {
                    lin: linear(hd + s, conv_flat, dev),
                    d1: deconv(CONV_CHANNELS[2], CONV_CHANNELS[1], dev),
                    d2: deconv(CONV_CHANNELS[1], CONV_CHANNELS[0], dev),
                    d3: deconv(CONV_CHANNELS[0], ch, dev),
                }),
            ),
        };
        let ensemble = (0..shape.ensemble)
            .map(|_| EnsembleMember {
                l1: linear(hd + s + a, shape.ensemble_hidden, dev),
                l2: linear(shape.ensemble_hidden, shape.ensemble_hidden, dev),
                out: linear(shape.ensemble_hidden, e, dev),
            })
            .collect();
        let model = Rssm {
            enc_mlp,
            enc_conv,
            img_in: linear(s + a + usize::from(shape.change_input), hh, dev),
            gru: GruCell {
                lin: LinearConfig::new(hh + hd, 3 * hd)
                    .with_bias(false)
                    .init(dev),
                norm: LayerNormConfig::new(3 * hd)
                    .with_epsilon(GRU_NORM_EPS)
                    .init(dev),
            },
            prior1: linear(hd, hh, dev),
            prior2: linear(hh, s, dev),
            prior_skip: (cfg.skips && input.encoder == EncoderKind::Mlp)
                .then(|| linear(hd, s, dev)),
            prior_copy: cfg
                .prior_copy
                .map(|_| Param::from_tensor(Tensor::zeros([s], dev))),
            keep_gate: cfg
                .map_vars
                .filter(|_| cfg.map_keep && input.encoder == EncoderKind::Mlp)
                .map(|m| linear(hd, m.min(cfg.latent_vars), dev)),
            post1: linear(hd + e, hh, dev),
            post2: linear(hh, s, dev),
            post_skip: (cfg.skips && input.encoder == EncoderKind::Mlp).then(|| linear(e, s, dev)),
            post_map: cfg
                .map_vars
                .filter(|_| input.encoder == EncoderKind::Mlp)
                .map(|m| {
                    linear(
                        (ch - 1) * input.obs_shape[1] * input.obs_shape[2],
                        m * cfg.latent_classes,
                        dev,
                    )
                }),
            post_agent: cfg
                .map_vars
                .filter(|&m| {
                    cfg.agent_plane_posterior
                        && input.encoder == EncoderKind::Mlp
                        && m < cfg.latent_vars
                })
                .map(|m| {
                    linear(
                        input.obs_shape[1] * input.obs_shape[2],
                        (cfg.latent_vars - m) * cfg.latent_classes,
                        dev,
                    )
                }),
            dec_map: cfg
                .map_vars
                .filter(|_| cfg.map_decoder && input.encoder == EncoderKind::Mlp)
                .map(|m| {
                    linear(
                        m * cfg.latent_classes,
                        (ch - 1) * input.obs_shape[1] * input.obs_shape[2],
                        dev,
                    )
                }),
            dec_mlp,
            dec_conv,
            reward1: linear(hd + s, hh, dev),
            reward2: linear(hh, c, dev),
            ensemble,
            pose1: cfg.pose_grid.map(|_| linear(hd + s, hh, dev)),
            pose2: cfg
                .pose_grid
                .map(|[cols, rows]| linear(hh, cols * rows, dev)),
            shape,
        };
        let mut init = DeterministicInit::new(seed, dev.clone());
        let mut model = model.map(&mut init);
        // The initialiser zeroes every vector; the standardisation starts as the identity and
        // the sticky-prior weights at their configured value.
        model.set_input_norm(&vec![0.0; ch], &vec![1.0; ch]);
        if let (Some(c), Some(p)) = (cfg.prior_copy, model.prior_copy.as_mut()) {
            // With map variables only theirs start at `c` (the others at 0): what the agent's
            // move changes must not be held back.
            let sticky = cfg.map_vars.map_or(s, |m| (m * cfg.latent_classes).min(s));
            let init: Vec<f32> = (0..s)
                .map(|i| if i < sticky { c as f32 } else { 0.0 })
                .collect();
            set_param(p, &init);
        }
        if let Some(gate) = model.keep_gate.as_mut() {
            // The gate starts open: g = sigmoid(2) = 0.88 (keep the previous class).
            if let Some(bias) = gate.bias.as_mut() {
                let n = bias.val().dims()[0];
                set_param(bias, &vec![KEEP_GATE_INIT; n]);
            }
        }
        model.zero_held_rows();
        Ok(model)
    }

    /// The rows of the agent plane's decoder weights that read the map variables'
    /// one-hot inputs (`model.agent_decoder = "without_map"`): rows `Hd .. Hd + M*K` of `dec_mlp.l1`
    /// (`[Hd + S, Hh]`) and of `dec_mlp.skip` (`[Hd + S, O]`), or `None` without the option.
    fn agent_decoder_map_rows(&self) -> Option<std::ops::Range<usize>> {
        let mk = self.dec_map.as_ref()?.weight.dims()[0];
        let hd = self.shape.deter;
        (self.shape.agent_decoder == AgentDecoder::WithoutMap && self.dec_mlp.is_some())
            .then_some(hd..hd + mk)
    }

    /// The rows of the GRU input layer `img_in` (`[S + A, Hh]`) that read the map variables'
    /// one-hot inputs (`model.dynamics_without_map`): rows `0 .. M*K`, or `None` without the
    /// option.
    fn dynamics_map_rows(&self) -> Option<std::ops::Range<usize>> {
        let mk = self.post_map.as_ref()?.weight.dims()[1];
        self.shape.dynamics_without_map.then_some(0..mk)
    }

    /// The rows of the first posterior layer `post1` (`[Hd + E, Hh]`) that read the recurrent
    /// state (`model.posterior_without_h`): rows `0 .. Hd`, or `None` without the option.
    fn posterior_h_rows(&self) -> Option<std::ops::Range<usize>> {
        self.shape
            .posterior_without_h
            .then_some(0..self.shape.deter)
    }

    /// The columns of `prior2` (`[Hh, S]`) and `prior_skip` (`[Hd, S]`) that make the map
    /// variables' prior logits (`model.map_prior_bias`): columns `0 .. M*K`, or `None`
    /// without the option.
    fn map_prior_cols(&self) -> Option<std::ops::Range<usize>> {
        let mk = self.post_map.as_ref()?.weight.dims()[1];
        self.shape.map_prior_bias.then_some(0..mk)
    }

    /// Zeroes the weights held at zero: the agent plane's decoder weights from the map
    /// variables (`model.agent_decoder = "without_map"`), the GRU input layer's
    /// (`model.dynamics_without_map`), the posterior's from `h`
    /// (`model.posterior_without_h`) and the prior's into the map variables
    /// (`model.map_prior_bias`); no effect without any. Keeps the parameter ids.
    pub(crate) fn zero_held_rows(&mut self) {
        if let Some(cols) = self.map_prior_cols() {
            let rows = self.prior2.weight.dims()[0];
            zero_block(&mut self.prior2.weight, 0..rows, cols.clone());
            if let Some(skip) = self.prior_skip.as_mut() {
                let rows = skip.weight.dims()[0];
                zero_block(&mut skip.weight, 0..rows, cols);
            }
        }
        if let Some(rows) = self.dynamics_map_rows() {
            zero_rows(&mut self.img_in.weight, rows);
        }
        if let Some(rows) = self.posterior_h_rows() {
            zero_rows(&mut self.post1.weight, rows);
        }
        let Some(rows) = self.agent_decoder_map_rows() else {
            return;
        };
        let dec = self
            .dec_mlp
            .as_mut()
            .unwrap_or_else(|| unreachable!("checked by agent_decoder_map_rows"));
        zero_rows(&mut dec.l1.weight, rows.clone());
        if let Some(skip) = dec.skip.as_mut() {
            zero_rows(&mut skip.weight, rows);
        }
    }

    /// Holds the weights of [`Self::zero_held_rows`] at zero: their gradients in
    /// `grads` (of this model's parameters) are zeroed, so Adam leaves them where they
    /// started, at zero. No effect without `model.agent_decoder = "without_map"`,
    /// `model.dynamics_without_map`, `model.posterior_without_h` or `model.map_prior_bias`.
    pub fn mask_held_grads(&self, grads: &mut GradientsParams) {
        // (weight, rows, columns) held at zero; `None` is every row or column.
        type Range = Option<std::ops::Range<usize>>;
        let mut held: Vec<(&Param<Tensor<2>>, Range, Range)> = Vec::new();
        if let Some(cols) = self.map_prior_cols() {
            held.push((&self.prior2.weight, None, Some(cols.clone())));
            if let Some(skip) = self.prior_skip.as_ref() {
                held.push((&skip.weight, None, Some(cols)));
            }
        }
        if let Some(rows) = self.dynamics_map_rows() {
            held.push((&self.img_in.weight, Some(rows), None));
        }
        if let Some(rows) = self.posterior_h_rows() {
            held.push((&self.post1.weight, Some(rows), None));
        }
        if let (Some(rows), Some(dec)) = (self.agent_decoder_map_rows(), self.dec_mlp.as_ref()) {
            held.push((&dec.l1.weight, Some(rows.clone()), None));
            if let Some(skip) = dec.skip.as_ref() {
                held.push((&skip.weight, Some(rows), None));
            }
        }
        for (w, rows, cols) in held {
            if let Some(g) = grads.remove::<2>(w.id) {
                let [r, c] = g.dims();
                let (rows, cols) = (rows.unwrap_or(0..r), cols.unwrap_or(0..c));
                let zeros = Tensor::<2>::zeros([rows.len(), cols.len()], &g.device());
                grads.register(w.id, g.slice_assign([rows, cols], zeros));
            }
        }
    }

    /// Sets the per-plane standardisation `x' = (x - shift) * scale` (`[C]` each), keeping the
    /// parameter ids (so snapshot bytes stay a function of the values). No effect on a model
    /// without `model.standardise`; vectors of another length are ignored.
    pub fn set_input_norm(&mut self, shift: &[f32], scale: &[f32]) {
        let c = self.shape.input.obs_shape[0];
        let Some(norm) = self.enc_mlp.as_mut().and_then(|e| e.norm.as_mut()) else {
            return;
        };
        if shift.len() != c || scale.len() != c {
            return;
        }
        set_param(&mut norm.shift, shift);
        set_param(&mut norm.scale, scale);
    }

    /// The sizes of this model.
    pub fn shape(&self) -> RssmShape {
        self.shape
    }

    /// obs: [B, O] (CHW flattened, values in [0, 1]) -> embedding [B, E].
    pub fn encode(&self, obs: Tensor<2>) -> Tensor<2> {
        if let Some(enc) = &self.enc_conv {
            let [c, h, w] = self.shape.input.obs_shape;
            let [b, _] = obs.dims();
            enc.forward(obs.reshape([b, c, h, w]))
        } else if let Some(enc) = &self.enc_mlp {
            enc.forward(obs, self.shape.input.obs_shape)
        } else {
            unreachable!("a model is built with exactly one encoder")
        }
    }

    /// obs: [B, O] -> the embedding [B, E] as training needs it: [`Self::encode`] when the
    /// posterior reads it; with `model.agent_plane_posterior` (the embedding then feeds only
    /// the ensemble's detached targets) through an untracked copy of the encoder, since an
    /// autodiff graph that no loss consumes stays alive beside the parameters.
    pub fn encode_for_training(&self, obs: Tensor<2>) -> Tensor<2> {
        match (&self.post_agent, &self.enc_mlp) {
            (Some(_), Some(enc)) => enc
                .clone()
                .no_grad()
                .forward(obs, self.shape.input.obs_shape),
            _ => self.encode(obs),
        }
    }

    /// a: [B, A], change: [B] (the map's change at the last step, [`crate::infer::map_change`])
    /// -> the action part of the GRU input: `cat(a, change)` [B, A + 1] with
    /// `model.change_input`, else `a` unchanged.
    pub fn with_change(&self, a: Tensor<2>, change: &[f32]) -> Tensor<2> {
        if !self.shape.change_input {
            return a;
        }
        let [b, _] = a.dims();
        let mut c = change.to_vec();
        c.resize(b, 0.0);
        let c = Tensor::<2>::from_data(TensorData::new(c, [b, 1]), &a.device());
        Tensor::cat(vec![a, c], 1)
    }

    /// s_flat: [B, S], a: [B, A] (one-hot, or zeros for "no action"; [B, A + 1] with
    /// `model.change_input`, [`Rssm::with_change`]) -> elu(img_in(cat(s, a))) [B, Hh].
    pub fn img_input(&self, s_flat: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
        elu(self.img_in.forward(Tensor::cat(vec![s_flat, a], 1)), 1.0)
    }

    /// h: [B, Hd], s_flat: [B, S], a: [B, A] ([B, A + 1] with `model.change_input`) ->
    /// h' = gru(img_input(s, a), h): [B, Hd].
    pub fn img_step(&self, h: Tensor<2>, s_flat: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
        self.gru.forward(self.img_input(s_flat, a), h)
    }

    /// How many leading variables take their posterior's mode instead of a draw, and in
    /// imagination their prior's: the map variables with `model.map_keep` (their code is a
    /// deterministic function of the tile planes, so on a static map it never changes and the
    /// gate can keep it; the prior's mode is the kept class whenever the gate is above 1/2),
    /// else 0.
    pub fn mode_vars(&self) -> usize {
        self.keep_gate.as_ref().map_or(0, |g| g.weight.dims()[1])
    }

    /// How many leading variables take their posterior's mode instead of a draw in training
    /// and filtering: all of them with `model.posterior_modes`, else [`Self::mode_vars`].
    pub fn posterior_mode_vars(&self) -> usize {
        if self.shape.posterior_modes {
            self.shape.latent_vars
        } else {
            self.mode_vars()
        }
    }

    /// How many leading variables an imagined step sets to the prior's mode instead of a
    /// draw: all of them with `model.imagine_modes`, else the map variables with the keep
    /// gate ([`Self::mode_vars`]).
    pub fn imagined_mode_vars(&self) -> usize {
        if self.shape.imagine_modes {
            self.shape.latent_vars
        } else {
            self.mode_vars()
        }
    }

    /// Whether the prior reads `s_{t-1}` (`model.prior_copy` or `model.map_keep`).
    pub fn prior_reads_prev(&self) -> bool {
        self.prior_copy.is_some() || self.keep_gate.is_some()
    }

    /// h: [B, Hd], s_prev: [B, S] (the one-hot latent fed into the step that made `h`; `None`
    /// or zeros before the first step) -> prior logits [B, V, K] of p(s | h, s_prev):
    /// `l = prior2(elu(prior1(h))) (+ prior_skip(h)) (+ c ⊙ s_prev)`, the last with
    /// `model.prior_copy`; with `model.map_keep` the first M variables' logits are
    /// `log(g ⊙ s_prev + (1 - g) ⊙ softmax(l))`, `g = sigmoid(keep_gate(h)) * sum_k s_prev`
    /// (0 for a zero `s_prev`).
    pub fn prior_logits(&self, h: Tensor<2>, s_prev: Option<Tensor<2>>) -> Tensor<3> {
        let x = elu(self.prior1.forward(h.clone()), 1.0);
        let y = self.prior2.forward(x);
        let y = match &self.prior_skip {
            Some(skip) => y + skip.forward(h.clone()),
            None => y,
        };
        let y = match (&self.prior_copy, s_prev.clone()) {
            (Some(c), Some(s)) => y + s * c.val().unsqueeze::<2>(),
            _ => y,
        };
        let y = self.to_vk(y);
        match (&self.keep_gate, s_prev) {
            (Some(gate), Some(prev)) => {
                let [b, v, k] = y.dims();
                let m = gate.weight.dims()[1];
                // prev: [B, M, K] without gradient (keeping a class is no evidence for the
                // class kept: a gradient here makes every map posterior more certain of its
                // own mode until the straight-through gradient vanishes); g: [B, M, 1], zero
                // where prev is the zero vector.
                let prev = prev.narrow(1, 0, m * k).reshape([b, m, k]).detach();
                let on = prev.clone().sum_dim(2);
                let g = sigmoid(gate.forward(h)).unsqueeze_dim::<3>(2) * on;
                let p = softmax(y.clone().narrow(1, 0, m), 2);
                let mix = prev * g.clone() + p * (g.neg() + 1.0);
                let kept = mix.clamp_min(KEEP_MIN_PROB).log();
                if m >= v {
                    kept
                } else {
                    Tensor::cat(vec![kept, y.narrow(1, m, v - m)], 1)
                }
            }
            _ => y,
        }
    }

    /// h: [B, Hd], e: [B, E] -> posterior logits [B, V, K] of q(s | h, o) over cat(h, e):
    /// `post2(elu(post1(cat(h, e)))) (+ post_skip(e))`.
    pub fn post_logits(&self, h: Tensor<2>, e: Tensor<2>) -> Tensor<3> {
        let x = elu(self.post1.forward(Tensor::cat(vec![h, e.clone()], 1)), 1.0);
        let y = self.post2.forward(x);
        let y = match &self.post_skip {
            Some(skip) => y + skip.forward(e),
            None => y,
        };
        self.to_vk(y)
    }

    /// obs: [B, O] -> the map variables' posterior logits [B, M*K] from every plane but the
    /// last, `post_map(obs[:, :O - H*W])` (`None` without `model.map_vars`); with
    /// `model.agent_plane_posterior` followed by the other variables' from the last plane,
    /// `post_agent(obs[:, O - H*W:])`, so `[B, V*K]` in all.
    pub fn map_logits(&self, obs: Tensor<2>) -> Option<Tensor<2>> {
        let lin = self.post_map.as_ref()?;
        let [_, h, w] = self.shape.input.obs_shape;
        let [_, o] = obs.dims();
        let map = lin.forward(obs.clone().narrow(1, 0, o - h * w));
        Some(match &self.post_agent {
            Some(agent) => {
                Tensor::cat(vec![map, agent.forward(obs.narrow(1, o - h * w, h * w))], 1)
            }
            None => map,
        })
    }

    /// [`Rssm::post_logits`] with the map variables' logits `map: [B, M*K]` (from
    /// [`Rssm::map_logits`]) in place of the first M variables' -> [B, V, K]. When `map`
    /// covers every variable (`model.agent_plane_posterior`) it is the posterior, and `h`
    /// and `e` are not read.
    pub fn post_logits_map(&self, h: Tensor<2>, e: Tensor<2>, map: Option<Tensor<2>>) -> Tensor<3> {
        let (v, k) = (self.shape.latent_vars, self.shape.latent_classes);
        match map {
            Some(map) if map.dims()[1] >= v * k => {
                let b = map.dims()[0];
                map.reshape([b, v, k])
            }
            Some(map) => {
                let post = self.post_logits(h, e);
                let [b, _, _] = post.dims();
                let m = map.dims()[1] / k;
                Tensor::cat(vec![map.reshape([b, m, k]), post.narrow(1, m, v - m)], 1)
            }
            None => self.post_logits(h, e),
        }
    }

    /// The state an imagined step continues from with `model.imagine_reencode`: the decoder
    /// means `obs` of `(h, s)` are re-encoded, the first [`Self::mode_vars`] variables keep
    /// `s`'s classes and every other variable takes the posterior's most probable class,
    /// `s_v = argmax_k q(k | h, enc(obs))` (the first of ties).
    /// h: [B, Hd], s_flat: [B, S] one-hot, obs: [B, O] -> [B, S] one-hot.
    pub fn reencoded_state(&self, h: Tensor<2>, s_flat: Tensor<2>, obs: Tensor<2>) -> Tensor<2> {
        let (v, k) = (self.shape.latent_vars, self.shape.latent_classes);
        let (b, dev) = (obs.dims()[0], obs.device());
        let post = self.post_logits_map(h, self.encode(obs.clone()), self.map_logits(obs));
        let mut idx: Vec<u16> = super::loss::tensor_values(s_flat.reshape([b, v, k]))
            .chunks_exact(k)
            .map(super::loss::argmax_u16)
            .collect();
        let post = super::loss::tensor_values(post);
        crate::infer::reencoded_modes(&post, v, k, self.mode_vars(), &mut idx);
        super::loss::one_hot(&idx, b, v, k, &dev).reshape([b, v * k])
    }

    /// h: [B, Hd], s_flat: [B, S] -> cat(h, s): [B, Hd+S].
    pub fn features(h: Tensor<2>, s_flat: Tensor<2>) -> Tensor<2> {
        Tensor::cat(vec![h, s_flat], 1)
    }

    /// h: [B, Hd], s_flat: [B, S] -> Bernoulli logits of p(o | h, s): [B, O] (CHW flattened).
    pub fn decode_logits(&self, h: Tensor<2>, s_flat: Tensor<2>) -> Tensor<2> {
        let feat = Self::features(h, self.agent_decoder_latent(s_flat.clone()));
        if let Some(dec) = &self.dec_conv {
            let side8 = self.shape.input.obs_shape[1] / 8;
            let x = dec.forward(feat, side8);
            let [b, c, h, w] = x.dims();
            x.reshape([b, c * h * w])
        } else if let Some(dec) = &self.dec_mlp {
            let agent = dec.forward_from(feat, self.map_columns());
            self.with_map_planes(agent, s_flat)
        } else {
            unreachable!("a model is built with exactly one decoder")
        }
    }

    /// s_flat `[B, S]` -> what the agent plane's decoder reads of it: with
    /// `model.agent_decoder = "map_detached"` `cat(sg(s[:, :M*K]), s[:, M*K:])` (the same
    /// values, no gradient to the map variables), else `s_flat` itself.
    fn agent_decoder_latent(&self, s_flat: Tensor<2>) -> Tensor<2> {
        match self.detached_map_columns() {
            Some(mk) => detach_prefix(s_flat, mk),
            None => s_flat,
        }
    }

    /// `M*K` with `model.agent_decoder = "map_detached"` and a map decoder, else `None`.
    fn detached_map_columns(&self) -> Option<usize> {
        let mk = self.dec_map.as_ref()?.weight.dims()[0];
        (self.shape.agent_decoder == AgentDecoder::MapDetached && self.dec_mlp.is_some())
            .then_some(mk)
    }

    /// How many leading output columns (the tile planes) the map decoder gives
    /// (`model.map_decoder`), else 0: the MLP decoder computes the columns from there on.
    fn map_columns(&self) -> usize {
        self.dec_map.as_ref().map_or(0, |d| d.weight.dims()[1])
    }

    /// The MLP decoder's columns from [`Rssm::map_columns`] on, `rest: [B, O - T]`, with the
    /// tile planes `dec_map(s_flat[:, :M*K])` put before them (`model.map_decoder`; without it
    /// `rest` is every column and is returned as it is) -> [B, O]. s_flat `[B, S]`,
    /// straight-through one-hot or zeros.
    fn with_map_planes(&self, rest: Tensor<2>, s_flat: Tensor<2>) -> Tensor<2> {
        let Some(dec) = &self.dec_map else {
            return rest;
        };
        let [mk, _] = dec.weight.dims();
        let map = dec.forward(s_flat.narrow(1, 0, mk));
        Tensor::cat(vec![map, rest], 1)
    }

    /// h: [B, Hd], s_flat: [B, S] -> reward-category logits of q(r | h, s): [B, C] (with
    /// `model.plane_reward`, log-probabilities read off the decoded observation).
    pub fn reward_logits(&self, h: Tensor<2>, s_flat: Tensor<2>) -> Tensor<2> {
        if self.shape.plane_reward {
            return self.reward_of_planes(self.decode_logits(h, s_flat));
        }
        self.reward_feat(Self::features(h, s_flat))
    }

    /// `model.plane_reward`: decoder logits `[B, (C+1)*P]` (C tile planes, then the agent's;
    /// P = H*W cells) -> log-probabilities of the category of the tile under the agent `[B, C]`:
    /// `ln p(c) = logsumexp_i (log_softmax_i(a)_i + log_softmax_c(t_i)_c)`, the agent plane's
    /// logits `a` normalised over the cells and the tile logits `t_i` over the C planes.
    pub fn reward_of_planes(&self, logits: Tensor<2>) -> Tensor<2> {
        let [b, _] = logits.dims();
        let c = self.shape.input.reward_cats;
        let [_, hh, ww] = self.shape.input.obs_shape;
        let p = hh * ww;
        let x = logits.reshape([b, c + 1, p]);
        let agent = log_softmax(x.clone().narrow(1, c, 1), 2); // [B, 1, P]
        let tiles = log_softmax(x.narrow(1, 0, c), 1); // [B, C, P]
        let joint = tiles + agent; // [B, C, P]
        let top = joint.clone().max_dim(2).detach(); // [B, C, 1]
        ((joint - top.clone()).exp().sum_dim(2).log() + top).reshape([b, c])
    }

    /// feat = cat(h, s): [B, Hd+S] -> reward-category logits [B, C].
    pub fn reward_feat(&self, feat: Tensor<2>) -> Tensor<2> {
        self.reward2.forward(elu(self.reward1.forward(feat), 1.0))
    }

    /// h: [B, Hd], s_flat: [B, S], a: [B, A] one-hot -> M predictions of enc(o_{t+1}), each [B, E].
    pub fn ensemble_preds(&self, h: Tensor<2>, s_flat: Tensor<2>, a: Tensor<2>) -> Vec<Tensor<2>> {
        self.ensemble_input(Tensor::cat(vec![h, s_flat, a], 1))
    }

    /// x = cat(h, s_flat, onehot(a)): [B, Hd+S+A] -> M predictions, each [B, E].
    pub fn ensemble_input(&self, x: Tensor<2>) -> Vec<Tensor<2>> {
        self.ensemble.iter().map(|m| m.forward(x.clone())).collect()
    }

    /// logits [B, S] -> [B, V, K].
    fn to_vk(&self, x: Tensor<2>) -> Tensor<3> {
        let [b, _] = x.dims();
        x.reshape([b, self.shape.latent_vars, self.shape.latent_classes])
    }
}

/// A batch of one-hot latent samples for the sparse training path: a one-hot row times a
/// weight matrix is a sum of V weight rows, so `s W_s` costs `N*V*D` instead of `N*S*D`
/// (above [`DENSE_MAX_CLASSES`] classes; at fewer, the dense product is faster and is used).
#[derive(Debug, Clone)]
pub struct OneHotLatent {
    /// N.
    pub n: usize,
    /// V.
    pub vars: usize,
    /// Flat class indices `v*K + k_v`, row-major `[N*V]`.
    pub idx: Tensor<1, Int>,
    /// Probabilities `[N, S]` that the straight-through estimator passes gradients to
    /// (`s = onehot + p - sg(p)`); `None` for a sample without gradient.
    pub probs: Option<Tensor<2>>,
    /// The one-hot rows `[N, S]` themselves, for products whose dense form is cheaper than
    /// the gather's scatter-add backward (wide outputs over small `S`).
    pub hot: Tensor<2>,
}

impl OneHotLatent {
    /// From per-variable class indices `[N*V]` (each `< K`).
    pub fn new(
        classes: &[u16],
        n: usize,
        vars: usize,
        k: usize,
        probs: Option<Tensor<2>>,
        dev: &Device,
    ) -> Self {
        let flat: Vec<i64> = classes
            .iter()
            .enumerate()
            .map(|(i, &c)| ((i % vars) * k + c as usize) as i64)
            .collect();
        let mut hot = vec![0f32; n * vars * k];
        for (row, &f) in flat.iter().enumerate() {
            hot[(row / vars) * vars * k + f as usize] = 1.0;
        }
        let hot = Tensor::<2>::from_data(TensorData::new(hot, [n, vars * k]), dev);
        let idx = Tensor::<1, Int>::from_data(TensorData::new(flat, [n * vars]), dev);
        Self {
            n,
            vars,
            idx,
            probs,
            hot,
        }
    }

    /// The dense one-hot rows `[N, S]`, straight-through to the probabilities when present:
    /// `onehot + p - sg(p)`.
    pub fn dense(&self) -> Tensor<2> {
        match &self.probs {
            Some(p) => self.hot.clone() + (p.clone() - p.clone().detach()),
            None => self.hot.clone(),
        }
    }

    /// The same sample with no gradient to the probabilities of its first `cols` columns
    /// (`probs = cat(sg(p[:, :cols]), p[:, cols:])`).
    pub fn with_detached_prefix(&self, cols: usize) -> Self {
        let probs = self.probs.as_ref().map(|p| detach_prefix(p.clone(), cols));
        Self {
            probs,
            ..self.clone()
        }
    }

    /// The same sample without gradient to the probabilities.
    pub fn detached(&self) -> Self {
        Self {
            probs: None,
            ..self.clone()
        }
    }
}

/// `s W_s` for the one-hot rows `s` of `lat`. w_s: [S, D] -> [N, D].
///
/// Up to [`DENSE_MAX_CLASSES`] classes per variable: `(onehot + p - sg(p)) W_s`, one dense
/// product. Above: `y_n = sum_v W_s[v*K + k_nv]` (a gather; its gradient reaches `W_s` by
/// scatter-add, exactly `s^T dy`), and with probabilities the straight-through term
/// `(p - sg(p)) sg(W_s)` adds zero to the value and passes `dL/dp = dy W_s^T`, the gradient of
/// `onehot + p - sg(p)`. Both give the same values and gradients.
pub fn onehot_matmul(w_s: Tensor<2>, lat: &OneHotLatent) -> Tensor<2> {
    let [s, d] = w_s.dims();
    if s <= DENSE_MAX_CLASSES * lat.vars {
        return lat.dense().matmul(w_s);
    }
    let rows = w_s.clone().select(0, lat.idx.clone());
    let y = rows
        .reshape([lat.n, lat.vars, d])
        .sum_dim(1)
        .reshape([lat.n, d]);
    match &lat.probs {
        Some(p) => y + (p.clone() - p.clone().detach()).matmul(w_s.detach()),
        None => y,
    }
}

/// `cat(pre, s, post) W + b` for a Linear whose input is a dense block of `pre` columns, the
/// one-hot latent and a dense block of `post` columns, without forming the one-hot rows.
fn linear_sparse(
    lin: &Linear,
    pre: Option<Tensor<2>>,
    lat: Option<&OneHotLatent>,
    stoch: usize,
    post: Option<Tensor<2>>,
) -> Tensor<2> {
    let w = lin.weight.val();
    let mut off = 0;
    let mut y: Option<Tensor<2>> = None;
    let mut add = |t: Tensor<2>| {
        y = Some(match y.take() {
            Some(acc) => acc + t,
            None => t,
        })
    };
    if let Some(x) = pre {
        let [_, c] = x.dims();
        add(x.matmul(w.clone().narrow(0, off, c)));
        off += c;
    }
    if let Some(l) = lat {
        add(onehot_matmul(w.clone().narrow(0, off, stoch), l));
    }
    off += stoch;
    if let Some(x) = post {
        let [_, c] = x.dims();
        add(x.matmul(w.narrow(0, off, c)));
    }
    let y = y.unwrap_or_else(|| unreachable!("callers pass at least one input block"));
    match &lin.bias {
        Some(b) => y + b.val().unsqueeze_dim::<2>(0),
        None => y,
    }
}

/// The sparse training path: the same functions as the dense methods, for one-hot latents.
impl Rssm {
    /// [`Rssm::img_step`] with `s_{t-1}` as a one-hot latent (`None` = the zero vector).
    /// h: [N, Hd], a: [N, A] ([N, A + 1] with `model.change_input`) -> [N, Hd].
    pub fn img_step_sparse(
        &self,
        h: Tensor<2>,
        s: Option<&OneHotLatent>,
        a: Tensor<2>,
    ) -> Tensor<2> {
        let stoch = self.shape.stoch();
        let x = match s {
            Some(lat) => linear_sparse(&self.img_in, None, Some(lat), stoch, Some(a)),
            // The zero latent contributes nothing: x = a W_a + b.
            None => linear_sparse(&self.img_in, None, None, stoch, Some(a)),
        };
        self.gru.forward(elu(x, 1.0), h)
    }

    /// [`Rssm::prior_logits`] with `s_{t-1}` as a one-hot latent (`None` = the zero vector),
    /// straight-through to its probabilities. h: [N, Hd] -> [N, V, K].
    pub fn prior_logits_sparse(&self, h: Tensor<2>, prev: Option<&OneHotLatent>) -> Tensor<3> {
        let prev = prev
            .filter(|_| self.prior_reads_prev())
            .map(OneHotLatent::dense);
        self.prior_logits(h, prev)
    }

    /// [`Rssm::decode_logits`] for a one-hot latent. h: [N, Hd] -> [N, O].
    pub fn decode_sparse(&self, h: Tensor<2>, s: &OneHotLatent) -> Tensor<2> {
        let stoch = self.shape.stoch();
        if let Some(dec) = &self.dec_conv {
            let x = linear_sparse(&dec.lin, Some(h), Some(s), stoch, None);
            let side8 = self.shape.input.obs_shape[1] / 8;
            let [b, _] = x.dims();
            let x = x.reshape([b, CONV_CHANNELS[2], side8, side8]);
            let x = elu(dec.d1.forward(x), 1.0);
            let x = elu(dec.d2.forward(x), 1.0);
            let x = dec.d3.forward(x);
            let [b, c, hh, w] = x.dims();
            x.reshape([b, c * hh * w])
        } else if let Some(dec) = &self.dec_mlp {
            let full = s;
            let detached;
            let s = match self.detached_map_columns() {
                Some(mk) => {
                    detached = s.with_detached_prefix(mk);
                    &detached
                }
                None => s,
            };
            self.with_map_planes(self.mlp_columns(dec, h, Some(s)), full.dense())
        } else {
            unreachable!("a model is built with exactly one decoder")
        }
    }

    /// `dec(h, 0)`, [`Rssm::decode_logits`] with the latent sample replaced by zeros, from the
    /// rows of `h` alone: the zero columns add nothing to any product, so only the first `Hd`
    /// rows of the first layer and of the skip are multiplied, and the map decoder's planes are
    /// its bias. Same values and gradients as `decode_logits(h, zeros)`.
    /// h: [N, Hd] -> [N, O].
    pub fn decode_deter(&self, h: Tensor<2>) -> Tensor<2> {
        let Some(dec) = &self.dec_mlp else {
            let [n, _] = h.dims();
            let zeros = Tensor::<2>::zeros([n, self.shape.stoch()], &h.device());
            return self.decode_logits(h, zeros);
        };
        let y = self.mlp_columns(dec, h.clone(), None);
        match &self.dec_map {
            Some(map) => {
                let [n, _] = h.dims();
                let [_, t] = map.weight.dims();
                let planes = Tensor::<2>::zeros([n, t], &h.device());
                let planes = match &map.bias {
                    Some(b) => planes + b.val().unsqueeze_dim::<2>(0),
                    None => planes,
                };
                Tensor::cat(vec![planes, y], 1)
            }
            None => y,
        }
    }

    /// The MLP decoder's columns from [`Rssm::map_columns`] on for `h` and the one-hot latent
    /// `s` (`None`: the zero latent, whose products are left out): `out(elu(l2(elu(l1(cat(h,
    /// s)))))) (+ skip(cat(h, s)))`. The skip is dense, `cat(h, onehot + p - sg(p)) W + b`:
    /// at O outputs the gather's scatter-add backward costs more than the product.
    /// h: [N, Hd] -> [N, O - T].
    fn mlp_columns(&self, dec: &MlpDecoder, h: Tensor<2>, s: Option<&OneHotLatent>) -> Tensor<2> {
        let stoch = self.shape.stoch();
        let x = elu(linear_sparse(&dec.l1, Some(h.clone()), s, stoch, None), 1.0);
        let x = elu(dec.l2.forward(x), 1.0);
        let from = self.map_columns();
        let y = linear_from(&dec.out, x, from);
        let Some(skip) = &dec.skip else {
            return y;
        };
        match s {
            Some(s) => {
                // `(hot + p) - sg(p)`, not `s.dense()`'s `hot + (p - sg(p))`: the same value up
                // to rounding, kept in this order so that snapshots trained before
                // `decode_deter` shared this code are reproduced bit for bit.
                let st = match &s.probs {
                    Some(p) => s.hot.clone() + p.clone() - p.clone().detach(),
                    None => s.hot.clone(),
                };
                y + linear_from(skip, Self::features(h, st), from)
            }
            None => {
                let [hd, o] = [self.shape.deter, skip.weight.dims()[1]];
                let w = skip.weight.val().narrow(0, 0, hd).narrow(1, from, o - from);
                let z = h.matmul(w);
                match &skip.bias {
                    Some(b) => y + z + b.val().narrow(0, from, o - from).unsqueeze_dim::<2>(0),
                    None => y + z,
                }
            }
        }
    }

    /// [`Rssm::reward_logits`] for a one-hot latent. h: [N, Hd] -> [N, C].
    pub fn reward_sparse(&self, h: Tensor<2>, s: &OneHotLatent) -> Tensor<2> {
        if self.shape.plane_reward {
            return self.reward_of_planes(self.decode_sparse(h, s));
        }
        let x = linear_sparse(&self.reward1, Some(h), Some(s), self.shape.stoch(), None);
        self.reward2.forward(elu(x, 1.0))
    }

    /// The training-only pose head (`model.pose_grid`) for a one-hot latent:
    /// `pose2(elu(pose1(cat(h, s))))`. h: [N, Hd] -> logits of the agent's place [N, cols * rows];
    /// `None` without the head.
    pub fn pose_sparse(&self, h: Tensor<2>, s: &OneHotLatent) -> Option<Tensor<2>> {
        let (p1, p2) = (self.pose1.as_ref()?, self.pose2.as_ref()?);
        let x = linear_sparse(p1, Some(h), Some(s), self.shape.stoch(), None);
        Some(p2.forward(elu(x, 1.0)))
    }

    /// The place class of a position `(x, z)` on the pose grid `[cols, rows]`:
    /// `floor(z) * cols + floor(x)`, each clamped into the grid (FrozenLake's integer cells map
    /// to themselves, TileWorld's continuous positions to their tile).
    pub fn pose_class(pos: [f32; 2], [cols, rows]: [usize; 2]) -> usize {
        let clamp = |v: f32, n: usize| (v.max(0.0) as usize).min(n.saturating_sub(1));
        clamp(pos[1], rows) * cols + clamp(pos[0], cols)
    }

    /// [`Rssm::ensemble_preds`] for a one-hot latent. h: [N, Hd], a: [N, A] -> M x [N, E].
    pub fn ensemble_sparse(&self, h: Tensor<2>, s: &OneHotLatent, a: Tensor<2>) -> Vec<Tensor<2>> {
        let stoch = self.shape.stoch();
        self.ensemble
            .iter()
            .map(|m| {
                let x = linear_sparse(&m.l1, Some(h.clone()), Some(s), stoch, Some(a.clone()));
                let x = elu(m.l2.forward(elu(x, 1.0)), 1.0);
                m.out.forward(x)
            })
            .collect()
    }
}

/// Replaces every float parameter, in module order, with a deterministic Glorot-uniform draw
/// (2-D and 4-D weights), ones (layer-norm `gamma`) or zeros (biases, `beta`), and numbers the
/// parameter ids 1, 2, 3, ... in the same order.
pub struct DeterministicInit {
    rng: ChaCha8Rng,
    device: Device,
    next_id: u64,
    path: Vec<String>,
}

impl DeterministicInit {
    /// A new initialiser drawing from `ChaCha8Rng::seed_from_u64(seed)`.
    pub fn new(seed: u64, device: Device) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            device,
            next_id: 1,
            path: Vec::new(),
        }
    }
}

impl ModuleMapper for DeterministicInit {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let shape = param.lazy_shape();
        let dims: Vec<usize> = shape.iter().copied().collect();
        let n: usize = dims.iter().product();
        let values: Vec<f32> = if D == 1 {
            let is_gain = self.path.last().is_some_and(|p| p == "gamma");
            vec![if is_gain { 1.0 } else { 0.0 }; n]
        } else {
            let receptive: usize = dims.iter().skip(2).product();
            let fans = (dims[0] + dims[1]) * receptive.max(1);
            let limit = (6.0f64 / fans as f64).sqrt() as f32;
            (0..n)
                .map(|_| self.rng.random_range(-limit..=limit))
                .collect()
        };
        let tensor = Tensor::<D>::from_data(TensorData::new(values, dims), &self.device);
        let mut fresh = Param::from_tensor(tensor);
        fresh.id = ParamId::from(self.next_id);
        self.next_id += 1;
        fresh
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_cfg() -> ModelConfig {
        ModelConfig {
            latent_vars: 3,
            latent_classes: 4,
            deter: 8,
            hidden: 6,
            embed: 5,
            ensemble: 2,
            ensemble_hidden: 7,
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

    fn mlp_dims() -> InputDims {
        InputDims {
            obs_shape: [5, 2, 3],
            num_actions: 4,
            reward_cats: 4,
            encoder: EncoderKind::Mlp,
        }
    }

    fn vec_of<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_into_vec_as::<f32>().unwrap()
    }

    #[test]
    fn layer_shapes_follow_the_interface() {
        let dev = Device::flex();
        let m = Rssm::new(&tiny_cfg(), mlp_dims(), &dev).unwrap();
        let (s, a, hd, hh, e, o) = (12, 4, 8, 6, 5, 30);
        let enc = m.enc_mlp.as_ref().unwrap();
        assert_eq!(enc.l1.weight.dims(), [o, hh]);
        assert_eq!(enc.l2.weight.dims(), [hh, e]);
        assert_eq!(m.img_in.weight.dims(), [s + a, hh]);
        assert_eq!(m.gru.lin.weight.dims(), [hh + hd, 3 * hd]);
        assert!(m.gru.lin.bias.is_none());
        assert_eq!(m.prior2.weight.dims(), [hh, s]);
        assert_eq!(m.post1.weight.dims(), [hd + e, hh]);
        let dec = m.dec_mlp.as_ref().unwrap();
        assert_eq!(dec.l1.weight.dims(), [hd + s, hh]);
        assert_eq!(dec.out.weight.dims(), [hh, o]);
        assert_eq!(m.reward2.weight.dims(), [hh, 4]);
        assert_eq!(m.ensemble.len(), 2);
        assert_eq!(m.ensemble[0].l1.weight.dims(), [hd + s + a, 7]);
        assert_eq!(m.ensemble[0].out.weight.dims(), [7, e]);
        assert!(m.enc_conv.is_none() && m.dec_conv.is_none());
    }

    #[test]
    fn the_sticky_prior_adds_its_weight_to_the_previous_class_only() {
        let dev = Device::flex();
        let cfg = ModelConfig {
            prior_copy: Some(3),
            ..tiny_cfg()
        };
        let m = Rssm::with_seed(&cfg, mlp_dims(), &dev, 4).unwrap();
        // Classes 1, 0, 3 of the 3 x 4 latent.
        let classes = [1u16, 0, 3];
        let lat = OneHotLatent::new(&classes, 1, 3, 4, None, &dev);
        let h = m.img_step(
            Tensor::<2>::zeros([1, 8], &dev),
            lat.hot.clone(),
            Tensor::<2>::zeros([1, 4], &dev),
        );
        let plain = vec_of(m.prior_logits(h.clone(), None));
        let sticky = vec_of(m.prior_logits(h.clone(), Some(lat.hot.clone())));
        for (i, (p, q)) in plain.iter().zip(&sticky).enumerate() {
            let hit = classes[i / 4] as usize == i % 4;
            let want = p + if hit { 3.0 } else { 0.0 };
            assert!((q - want).abs() < 1e-5, "logit {i}: {q} against {want}");
        }
        // The sparse form is the same, and a model without the weights ignores s_prev.
        assert_eq!(vec_of(m.prior_logits_sparse(h.clone(), Some(&lat))), sticky);
        assert_eq!(vec_of(m.prior_logits_sparse(h.clone(), None)), plain);
        let off = Rssm::with_seed(&tiny_cfg(), mlp_dims(), &dev, 4).unwrap();
        assert!(off.prior_copy.is_none());
        assert_eq!(
            vec_of(off.prior_logits(h.clone(), Some(lat.hot.clone()))),
            vec_of(off.prior_logits(h, None))
        );
    }

    #[test]
    fn the_plane_reward_is_the_category_of_the_tile_under_the_agent() {
        let dev = Device::default();
        let cfg = ModelConfig {
            plane_reward: true,
            agent_decoder: Default::default(),
            dynamics_without_map: false,
            posterior_without_h: false,
            ..tiny_cfg()
        };
        let m = Rssm::new(&cfg, mlp_dims(), &dev).unwrap();
        // 4 tile planes then the agent's, over 6 cells: logits [5 * 6].
        let big = 30.0f32;
        let mut certain = vec![-big; 30];
        certain[4 * 6 + 2] = big; // the agent on cell 2
        certain[6 + 2] = big; // a hole (plane 1) there
        certain[3 * 6] = big; // the goal elsewhere does not count
        // Agent on cell 0 or 1 with logits 0 and ln 3 (p = 1/4, 3/4); tiles there: cell 0
        // planes 0/2 at even odds, cell 1 frozen.
        let mut mixed = vec![-big; 30];
        mixed[4 * 6] = 0.0;
        mixed[4 * 6 + 1] = 3f32.ln();
        mixed[0] = 0.0;
        mixed[2 * 6] = 0.0;
        mixed[1] = big;
        let x = Tensor::<2>::from_data(TensorData::new([certain, mixed].concat(), [2, 30]), &dev);
        let p: Vec<f32> = vec_of(m.reward_of_planes(x))
            .iter()
            .map(|l| l.exp())
            .collect();
        let want = [0.0, 1.0, 0.0, 0.0, 0.25 * 0.5 + 0.75, 0.0, 0.125, 0.0];
        for (got, want) in p.iter().zip(want) {
            assert!((got - want).abs() < 1e-5, "{p:?}");
        }
        // The head follows the decoder: the same latent, the same category.
        let (h, s) = (
            Tensor::<2>::ones([3, 8], &dev),
            Tensor::<2>::zeros([3, 12], &dev),
        );
        let via_decoder = vec_of(m.reward_of_planes(m.decode_logits(h.clone(), s.clone())));
        assert_eq!(vec_of(m.reward_logits(h, s)), via_decoder);
        // Only for tile planes plus the agent's.
        let rgb = InputDims {
            obs_shape: [3, 8, 8],
            encoder: EncoderKind::Mlp,
            ..mlp_dims()
        };
        match Rssm::new(&cfg, rgb, &dev) {
            Err(ModelError::Config(e)) => assert_eq!(e.field, "model.plane_reward"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn the_keep_gate_mixes_the_previous_class_into_the_map_variables_prior() {
        let dev = Device::flex();
        let cfg = ModelConfig {
            map_vars: Some(2),
            map_keep: true,
            change_input: false,
            plane_reward: false,
            agent_decoder: Default::default(),
            dynamics_without_map: false,
            posterior_without_h: false,
            ..tiny_cfg()
        };
        let m = Rssm::with_seed(&cfg, mlp_dims(), &dev, 6).unwrap();
        let gate = m.keep_gate.as_ref().unwrap();
        assert_eq!(gate.weight.dims(), [8, 2]);
        assert_eq!(
            vec_of(gate.bias.as_ref().unwrap().val()),
            vec![KEEP_GATE_INIT; 2]
        );
        let classes = [2u16, 1, 3];
        let lat = OneHotLatent::new(&classes, 1, 3, 4, None, &dev);
        let h = Tensor::<2>::from_data(
            TensorData::new((0..8).map(|i| i as f32 * 0.1 - 0.3).collect(), [1, 8]),
            &dev,
        );
        let soft = |t: Tensor<3>| vec_of(softmax(t, 2));
        let plain = soft(m.prior_logits(h.clone(), None));
        let kept = soft(m.prior_logits(h.clone(), Some(lat.hot.clone())));
        let g = vec_of(sigmoid(gate.forward(h.clone())));
        for (i, (p, q)) in plain.iter().zip(&kept).enumerate() {
            let (var, cls) = (i / 4, i % 4);
            // Map variables: g onehot + (1 - g) p; the third variable is untouched.
            let want = if var < 2 {
                let hot = if classes[var] as usize == cls {
                    1.0
                } else {
                    0.0
                };
                g[var] * hot + (1.0 - g[var]) * p
            } else {
                *p
            };
            assert!((q - want).abs() < 1e-5, "prob {i}: {q} against {want}");
        }
        // The zero latent (before the first step) keeps nothing; the sparse path agrees.
        let zeros = Tensor::<2>::zeros([1, 12], &dev);
        let first = soft(m.prior_logits(h.clone(), Some(zeros)));
        assert!(first.iter().zip(&plain).all(|(a, b)| (a - b).abs() < 1e-6));
        let sparse = soft(m.prior_logits_sparse(h, Some(&lat)));
        assert!(sparse.iter().zip(&kept).all(|(a, b)| (a - b).abs() < 1e-6));
        // Without map variables the key is refused.
        let bad = ModelConfig {
            map_keep: true,
            change_input: false,
            plane_reward: false,
            agent_decoder: Default::default(),
            dynamics_without_map: false,
            posterior_without_h: false,
            ..tiny_cfg()
        };
        assert_eq!(bad.validate().unwrap_err().field, "model.map_keep");
    }

    #[test]
    fn an_agent_plane_posterior_reads_the_agent_plane_only() {
        let dev = Device::flex();
        let cfg = ModelConfig {
            map_vars: Some(2),
            agent_plane_posterior: true,
            ..tiny_cfg()
        };
        let m = Rssm::with_seed(&cfg, mlp_dims(), &dev, 5).unwrap();
        let post = |obs: &[f32], h: f32| {
            let o = Tensor::<2>::from_data(TensorData::new(obs.to_vec(), [1, 30]), &dev);
            let h = Tensor::<2>::full([1, 8], h, &dev);
            vec_of(m.post_logits_map(h, m.encode(o.clone()), m.map_logits(o)))
        };
        // Tiles: the first 24 of 30 values; the agent plane: the last 6.
        let base: Vec<f32> = (0..30).map(|i| ((i * 7) % 3 == 0) as u8 as f32).collect();
        let a = post(&base, 0.0);
        assert_eq!(a.len(), 12);
        // Another h and other tiles leave the agent's variable (logits 8..12) where it was;
        // the tiles move the map's.
        let mut tiles = base.clone();
        tiles[3] = 1.0 - tiles[3];
        let b = post(&tiles, 0.7);
        assert_eq!(a[8..], b[8..]);
        assert_ne!(a[..8], b[..8]);
        // Moving the agent moves its variable only.
        let mut moved = base.clone();
        moved[24..].iter_mut().for_each(|v| *v = 1.0 - *v);
        let c = post(&moved, 0.0);
        assert_eq!(a[..8], c[..8]);
        assert_ne!(a[8..], c[8..]);
        // The planner's fast inference takes the layer (equality: infer::burn_ref).
        let w = crate::infer::weights::RssmWeights::from_rssm(&m).unwrap();
        assert_eq!(
            w.post_agent.as_ref().map(|l| (l.d_in, l.d_out)),
            Some((6, 4))
        );
        // It needs map variables below the variable count.
        for map_vars in [None, Some(3)] {
            let bad = ModelConfig {
                map_vars,
                ..cfg.clone()
            };
            assert_eq!(
                bad.validate().unwrap_err().field,
                "model.agent_plane_posterior"
            );
        }
    }

    #[test]
    fn map_variables_read_the_tile_planes_only() {
        let dev = Device::flex();
        let cfg = ModelConfig {
            map_vars: Some(2),
            ..tiny_cfg()
        };
        let m = Rssm::with_seed(&cfg, mlp_dims(), &dev, 5).unwrap();
        // Two observations that differ in the agent plane only (the last 6 of 30 values),
        // under two different recurrent states.
        let base: Vec<f32> = (0..30).map(|i| ((i * 7) % 3 == 0) as u8 as f32).collect();
        let mut moved = base.clone();
        moved[24..].iter_mut().for_each(|v| *v = 1.0 - *v);
        let post = |obs: &[f32], h: f32| {
            let o = Tensor::<2>::from_data(TensorData::new(obs.to_vec(), [1, 30]), &dev);
            let h = Tensor::<2>::full([1, 8], h, &dev);
            vec_of(m.post_logits_map(h, m.encode(o.clone()), m.map_logits(o)))
        };
        let (a, b) = (post(&base, 0.0), post(&moved, 0.7));
        // Variables 0 and 1 (8 logits) are the map's: the same; variable 2 reads everything.
        assert_eq!(a[..8], b[..8]);
        assert_ne!(a[8..], b[8..]);
        // A tile change moves the map variables.
        let mut tiles = base.clone();
        tiles[3] = 1.0 - tiles[3];
        assert_ne!(post(&tiles, 0.0)[..8], a[..8]);
        // The planner's fast inference reads the map part (equality: infer::burn_ref).
        let w = crate::infer::weights::RssmWeights::from_rssm(&m).unwrap();
        assert_eq!(
            w.post_map.as_ref().map(|l| (l.d_in, l.d_out)),
            Some((24, 8))
        );
        // The conv encoder has no planes to split.
        let e = cfg.validate_for(EncoderKind::Conv).unwrap_err();
        assert_eq!(e.field, "model.map_vars");
        // With a sticky prior only the map variables' weights start at its value.
        let sticky = Rssm::with_seed(
            &ModelConfig {
                prior_copy: Some(3),
                ..cfg
            },
            mlp_dims(),
            &dev,
            5,
        )
        .unwrap();
        let c = vec_of(sticky.prior_copy.as_ref().unwrap().val());
        assert_eq!(c[..8], [3.0; 8]);
        assert_eq!(c[8..], [0.0; 4]);
        // With the map decoder the tile planes (the first 24 of 30 values) are the map
        // variables' alone: h and the other variable do not move them, a map class does,
        // and the agent plane is still the decoder's; the sparse path agrees.
        let dm = Rssm::with_seed(
            &ModelConfig {
                map_decoder: true,
                ..cfg.clone()
            },
            mlp_dims(),
            &dev,
            5,
        )
        .unwrap();
        let lat = |classes: [u16; 3]| OneHotLatent::new(&classes, 1, 3, 4, None, &dev);
        let dec = |h: f32, classes: [u16; 3]| {
            let h = Tensor::<2>::full([1, 8], h, &dev);
            let dense = vec_of(dm.decode_logits(h.clone(), lat(classes).hot.clone()));
            let sparse = vec_of(dm.decode_sparse(h, &lat(classes)));
            for (a, b) in dense.iter().zip(&sparse) {
                assert!((a - b).abs() < 1e-5, "{a} against {b}");
            }
            dense
        };
        let a = dec(0.0, [1, 2, 0]);
        let b = dec(0.9, [1, 2, 3]);
        assert_eq!(a[..24], b[..24]);
        assert_ne!(a[24..], b[24..]);
        assert_ne!(dec(0.0, [0, 2, 0])[..24], a[..24]);
        let bad = ModelConfig {
            map_vars: None,
            map_decoder: true,
            ..tiny_cfg()
        };
        assert_eq!(bad.validate().unwrap_err().field, "model.map_decoder");
    }

    #[test]
    fn forward_pieces_have_documented_shapes() {
        let dev = Device::flex();
        let m = Rssm::new(&tiny_cfg(), mlp_dims(), &dev).unwrap();
        let b = 3;
        let obs = Tensor::<2>::ones([b, 30], &dev);
        let e = m.encode(obs);
        assert_eq!(e.dims(), [b, 5]);
        let h = Tensor::<2>::zeros([b, 8], &dev);
        let s = Tensor::<2>::zeros([b, 12], &dev);
        let a = Tensor::<2>::zeros([b, 4], &dev);
        let h = m.img_step(h, s.clone(), a.clone());
        assert_eq!(h.dims(), [b, 8]);
        assert_eq!(m.prior_logits(h.clone(), None).dims(), [b, 3, 4]);
        assert_eq!(m.post_logits(h.clone(), e).dims(), [b, 3, 4]);
        assert_eq!(m.decode_logits(h.clone(), s.clone()).dims(), [b, 30]);
        assert_eq!(m.reward_logits(h.clone(), s.clone()).dims(), [b, 4]);
        let preds = m.ensemble_preds(h, s, a);
        assert_eq!(preds.len(), 2);
        assert_eq!(preds[1].dims(), [b, 5]);
    }

    #[test]
    fn conv_model_maps_images_to_images() {
        let dev = Device::flex();
        let dims = InputDims {
            obs_shape: [3, 16, 16],
            num_actions: 3,
            reward_cats: 3,
            encoder: EncoderKind::Conv,
        };
        let m = Rssm::new(&tiny_cfg(), dims, &dev).unwrap();
        assert_eq!(
            m.enc_conv.as_ref().unwrap().out.weight.dims(),
            [64 * 2 * 2, 5]
        );
        let e = m.encode(Tensor::<2>::ones([2, 3 * 16 * 16], &dev));
        assert_eq!(e.dims(), [2, 5]);
        let out = m.decode_logits(Tensor::zeros([2, 8], &dev), Tensor::zeros([2, 12], &dev));
        assert_eq!(out.dims(), [2, 3 * 16 * 16]);
        let bad = InputDims {
            obs_shape: [3, 12, 12],
            ..dims
        };
        assert!(matches!(
            Rssm::new(&tiny_cfg(), bad, &dev),
            Err(ModelError::Dims(_))
        ));
    }

    #[test]
    fn the_local_front_end_equals_burns_convolutions() {
        let dev = Device::flex();
        let cfg = ModelConfig {
            standardise: true,
            local_channels: Some([6, 4]),
            ..tiny_cfg()
        };
        let dims = InputDims {
            obs_shape: [5, 3, 4],
            ..mlp_dims()
        };
        let m = Rssm::with_seed(&cfg, dims, &dev, 2).unwrap();
        let local = m.enc_mlp.as_ref().unwrap().local.as_ref().unwrap();
        let x = Tensor::<4>::from_data(
            TensorData::new(
                (0..2 * 60)
                    .map(|i| ((i * 7) % 11) as f32 * 0.3 - 1.2)
                    .collect(),
                [2, 5, 3, 4],
            ),
            &dev,
        );
        let got = vec_of(local.forward(x.clone()));
        let a = elu(local.c1.forward(x), 1.0);
        let a = elu(local.c2.forward(a), 1.0);
        let want = vec_of(a.reshape([2, 4, 12]).max_dim(2).reshape([2, 4]));
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-5, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn gru_cell_matches_the_formula() {
        let dev = Device::flex();
        let m = Rssm::new(&tiny_cfg(), mlp_dims(), &dev).unwrap();
        let x = Tensor::<2>::from_data(
            TensorData::new((0..6).map(|i| i as f32 * 0.1).collect(), [1, 6]),
            &dev,
        );
        let h = Tensor::<2>::from_data(
            TensorData::new((0..8).map(|i| 0.5 - i as f32 * 0.1).collect(), [1, 8]),
            &dev,
        );
        let got = vec_of(m.gru.forward(x.clone(), h.clone()));
        // By hand: y = cat(x, h) W, layer norm (gain 1, bias 0), gates.
        let xs: Vec<f32> = vec_of(Tensor::cat(vec![x, h.clone()], 1));
        let w = vec_of(m.gru.lin.weight.val());
        let n = 24;
        let mut y = vec![0f32; n];
        for (j, yj) in y.iter_mut().enumerate() {
            *yj = xs.iter().enumerate().map(|(i, xi)| xi * w[i * n + j]).sum();
        }
        let mean = y.iter().sum::<f32>() / n as f32;
        let var = y.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n as f32;
        let y: Vec<f32> = y
            .iter()
            .map(|v| (v - mean) / (var + GRU_NORM_EPS as f32).sqrt())
            .collect();
        let hv = vec_of(h);
        let sig = |v: f32| 1.0 / (1.0 + (-v).exp());
        for k in 0..8 {
            let r = sig(y[k]);
            let c = (r * y[8 + k]).tanh();
            let u = sig(y[16 + k] - 1.0);
            let want = u * c + (1.0 - u) * hv[k];
            assert!((got[k] - want).abs() < 1e-5, "{k}: {} vs {want}", got[k]);
        }
    }

    #[test]
    fn elu_equals_burns_values_and_keeps_large_inputs_finite_in_the_backward_pass() {
        let dev = Device::flex().autodiff();
        let xs = vec![-90.0f32, -3.0, -0.5, 0.0, 0.25, 2.0, 89.0, 120.0, 1e30];
        let n = xs.len();
        let x = Tensor::<1>::from_data(TensorData::new(xs.clone(), [n]), &dev).require_grad();
        let ours = elu(x.clone(), 1.0);
        assert_eq!(
            vec_of(ours.clone()),
            vec_of(burn::tensor::activation::elu(x.clone(), 1.0)),
            "values bit-identical to burn's elu"
        );
        let grads = ours.sum().backward();
        let g = vec_of(x.grad(&grads).unwrap());
        for (xi, gi) in xs.iter().zip(&g) {
            let want = if *xi > 0.0 { 1.0 } else { xi.exp() };
            assert!(gi.is_finite(), "gradient at {xi} is {gi}");
            assert!(
                (gi - want).abs() < 1e-6,
                "gradient at {xi}: {gi}, want {want}"
            );
        }
    }

    #[test]
    fn the_sparse_path_equals_the_dense_one_in_values_and_gradients() {
        sparse_equals_dense(&tiny_cfg());
        sparse_equals_dense(&ModelConfig {
            skips: true,
            ..tiny_cfg()
        });
        // The map decoder gives the tile columns; the MLP decoder computes the agent plane's.
        for agent_decoder in [
            AgentDecoder::Joint,
            AgentDecoder::WithoutMap,
            AgentDecoder::MapDetached,
        ] {
            sparse_equals_dense(&ModelConfig {
                skips: true,
                map_vars: Some(2),
                map_decoder: true,
                agent_decoder,
                ..tiny_cfg()
            });
        }
    }

    #[test]
    fn a_map_detached_agent_decoder_reads_the_map_without_training_it() {
        // 3 variables of 4 classes, the first 2 map variables (columns 0..8 of s); 5 planes
        // of 2 x 3, the agent's in columns 24..30.
        let dev = Device::flex().autodiff();
        let cfg = ModelConfig {
            skips: true,
            map_vars: Some(2),
            map_decoder: true,
            ..tiny_cfg()
        };
        let joint = Rssm::with_seed(&cfg, mlp_dims(), &dev, 5).unwrap();
        let detached = Rssm::with_seed(
            &ModelConfig {
                agent_decoder: AgentDecoder::MapDetached,
                ..cfg
            },
            mlp_dims(),
            &dev,
            5,
        )
        .unwrap();
        let h = Tensor::<2>::from_data(
            TensorData::new((0..16).map(|i| (i as f32 * 0.37).sin()).collect(), [2, 8]),
            &dev,
        );
        let s0: Vec<f32> = (0..24).map(|i| ((i * 5) % 7) as f32 / 7.0).collect();
        let s0 = Tensor::<2>::from_data(TensorData::new(s0, [2, 12]), &dev);
        assert_eq!(
            vec_of(joint.decode_logits(h.clone(), s0.clone())),
            vec_of(detached.decode_logits(h.clone(), s0.clone()))
        );
        // d(columns)/ds for the agent plane's columns and for the tile planes'.
        let grad = |m: &Rssm, from: usize, len: usize| {
            let s = s0.clone().require_grad();
            let g = m
                .decode_logits(h.clone(), s.clone())
                .narrow(1, from, len)
                .sum()
                .backward();
            vec_of(s.grad(&g).unwrap())
        };
        let (gj, gd) = (grad(&joint, 24, 6), grad(&detached, 24, 6));
        let map = |g: &[f32]| -> Vec<f32> { g.chunks(12).flat_map(|r| r[..8].to_vec()).collect() };
        let agent =
            |g: &[f32]| -> Vec<f32> { g.chunks(12).flat_map(|r| r[8..].to_vec()).collect() };
        assert!(map(&gj).iter().any(|&x| x != 0.0));
        assert!(map(&gd).iter().all(|&x| x == 0.0));
        assert_eq!(agent(&gj), agent(&gd));
        assert!(agent(&gd).iter().any(|&x| x != 0.0));
        // The tile planes still train the map variables.
        assert_eq!(grad(&joint, 0, 24), grad(&detached, 0, 24));
        assert!(map(&grad(&detached, 0, 24)).iter().any(|&x| x != 0.0));
    }

    fn sparse_equals_dense(cfg: &ModelConfig) {
        let dev = Device::flex().autodiff();
        let m = Rssm::with_seed(cfg, mlp_dims(), &dev, 5).unwrap();
        let (n, v, k) = (3, 3, 4);
        let classes: Vec<u16> = vec![0, 3, 1, 2, 2, 0, 3, 1, 1];
        let raw: Vec<f32> = (0..n * v * k)
            .map(|i| ((i * 5) % 7) as f32 * 0.4 - 1.0)
            .collect();
        let logits = Tensor::<2>::from_data(TensorData::new(raw, [n, v * k]), &dev).require_grad();
        // Each graph is built from the leaves on its own (burn consumes a graph on backward).
        let probs = || {
            burn::tensor::activation::softmax(logits.clone().reshape([n, v, k]), 2)
                .reshape([n, v * k])
        };
        let mut hot = vec![0f32; n * v * k];
        for (i, c) in classes.iter().enumerate() {
            hot[i * k + *c as usize] = 1.0;
        }
        let hot = Tensor::<2>::from_data(TensorData::new(hot, [n, v * k]), &dev);
        let h = Tensor::<2>::from_data(
            TensorData::new(
                (0..n * 8).map(|i| (i as f32 * 0.37).sin()).collect(),
                [n, 8],
            ),
            &dev,
        );
        let a = Tensor::<2>::from_data(
            TensorData::new(
                vec![1f32, 0., 0., 0., 0., 1., 0., 0., 0., 0., 0., 1.],
                [n, 4],
            ),
            &dev,
        );
        let p = probs();
        let st = hot + p.clone() - p.detach();
        let dense = m.img_step(h.clone(), st.clone(), a.clone()).sum()
            + m.decode_logits(h.clone(), st.clone()).sum()
            + m.reward_logits(h.clone(), st.clone()).powi_scalar(2).sum()
            + m.ensemble_preds(h.clone(), st.clone().detach(), a.clone())[1]
                .clone()
                .sum();
        let lat = OneHotLatent::new(&classes, n, v, k, Some(probs()), &dev);
        let sparse = m.img_step_sparse(h.clone(), Some(&lat), a.clone()).sum()
            + m.decode_sparse(h.clone(), &lat).sum()
            + m.reward_sparse(h.clone(), &lat).powi_scalar(2).sum()
            + m.ensemble_sparse(h.clone(), &lat.detached(), a.clone())[1]
                .clone()
                .sum();
        let (dv, sv) = (vec_of(dense.clone()), vec_of(sparse.clone()));
        assert!(
            (dv[0] - sv[0]).abs() < 1e-4 * (1.0 + dv[0].abs()),
            "{dv:?} vs {sv:?}"
        );
        let gd = dense.backward();
        let gs = sparse.backward();
        let close = |a: Vec<f32>, b: Vec<f32>| {
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-4 * (1.0 + x.abs()), "{x} vs {y}");
            }
        };
        close(
            vec_of(logits.grad(&gd).unwrap()),
            vec_of(logits.grad(&gs).unwrap()),
        );
        for w in [
            &m.img_in.weight,
            &m.reward1.weight,
            &m.dec_mlp.as_ref().unwrap().l1.weight,
            &m.ensemble[1].l1.weight,
        ] {
            close(
                vec_of(w.val().grad(&gd).unwrap()),
                vec_of(w.val().grad(&gs).unwrap()),
            );
        }
        // The zero latent of the first step.
        let zero = Tensor::<2>::zeros([n, 12], &dev);
        close(
            vec_of(m.img_step(h.clone(), zero.clone(), a.clone())),
            vec_of(m.img_step_sparse(h.clone(), None, a)),
        );
        // The decoder of h alone: the zero latent's products left out, the same values and
        // gradients.
        let hg = h.require_grad();
        let full = m.decode_logits(hg.clone(), zero).powi_scalar(2).sum();
        let deter = m.decode_deter(hg.clone()).powi_scalar(2).sum();
        close(vec_of(full.clone()), vec_of(deter.clone()));
        let (gf, gd) = (full.backward(), deter.backward());
        close(vec_of(hg.grad(&gf).unwrap()), vec_of(hg.grad(&gd).unwrap()));
        let dec = m.dec_mlp.as_ref().unwrap();
        let mut params = vec![&dec.l1.weight, &dec.out.weight];
        params.extend(dec.skip.as_ref().map(|l| &l.weight));
        for w in params {
            close(
                vec_of(w.val().grad(&gf).unwrap()),
                vec_of(w.val().grad(&gd).unwrap()),
            );
        }
        if let Some(b) = m.dec_map.as_ref().and_then(|l| l.bias.as_ref()) {
            close(
                vec_of(b.val().grad(&gf).unwrap()),
                vec_of(b.val().grad(&gd).unwrap()),
            );
        }
    }

    #[test]
    fn the_gather_and_the_dense_product_of_a_one_hot_latent_agree() {
        // K = 16 > DENSE_MAX_CLASSES: the gather path, against the dense straight-through rows.
        let dev = Device::flex().autodiff();
        let (n, v, k, d) = (3, 2, 16, 5);
        assert!(k > DENSE_MAX_CLASSES);
        let classes: Vec<u16> = vec![0, 15, 7, 3, 9, 9];
        let raw: Vec<f32> = (0..n * v * k)
            .map(|i| ((i * 5) % 7) as f32 * 0.4 - 1.0)
            .collect();
        let logits = Tensor::<2>::from_data(TensorData::new(raw, [n, v * k]), &dev).require_grad();
        let w: Vec<f32> = (0..v * k * d).map(|i| (i as f32 * 0.21).cos()).collect();
        let w = Tensor::<2>::from_data(TensorData::new(w, [v * k, d]), &dev).require_grad();
        let probs = || {
            burn::tensor::activation::softmax(logits.clone().reshape([n, v, k]), 2)
                .reshape([n, v * k])
        };
        let lat = OneHotLatent::new(&classes, n, v, k, Some(probs()), &dev);
        let gathered = onehot_matmul(w.clone(), &lat).powi_scalar(2).sum();
        let lat2 = OneHotLatent::new(&classes, n, v, k, Some(probs()), &dev);
        let dense = lat2.dense().matmul(w.clone()).powi_scalar(2).sum();
        let (a, b) = (vec_of(gathered.clone()), vec_of(dense.clone()));
        assert!(
            (a[0] - b[0]).abs() < 1e-4 * (1.0 + a[0].abs()),
            "{a:?} vs {b:?}"
        );
        let (ga, gb) = (gathered.backward(), dense.backward());
        for (x, y) in [
            (vec_of(w.grad(&ga).unwrap()), vec_of(w.grad(&gb).unwrap())),
            (
                vec_of(logits.grad(&ga).unwrap()),
                vec_of(logits.grad(&gb).unwrap()),
            ),
        ] {
            for (p, q) in x.iter().zip(&y) {
                assert!((p - q).abs() < 1e-4 * (1.0 + p.abs()), "{p} vs {q}");
            }
            assert!(x.iter().any(|p| p.abs() > 1e-4));
        }
    }

    #[test]
    fn initialisation_is_a_function_of_the_seed() {
        let dev = Device::flex();
        let a = Rssm::with_seed(&tiny_cfg(), mlp_dims(), &dev, 3).unwrap();
        let b = Rssm::with_seed(&tiny_cfg(), mlp_dims(), &dev, 3).unwrap();
        let c = Rssm::with_seed(&tiny_cfg(), mlp_dims(), &dev, 4).unwrap();
        let wa = vec_of(a.post2.weight.val());
        assert_eq!(wa, vec_of(b.post2.weight.val()));
        assert_ne!(wa, vec_of(c.post2.weight.val()));
        assert_eq!(a.post2.weight.id, b.post2.weight.id);
        assert!(
            vec_of(a.post2.bias.as_ref().unwrap().val())
                .iter()
                .all(|v| *v == 0.0)
        );
        assert!(vec_of(a.gru.norm.gamma.val()).iter().all(|v| *v == 1.0));
        let limit = (6.0f32 / (6 + 12) as f32).sqrt();
        assert!(wa.iter().all(|v| v.abs() <= limit) && wa.iter().any(|v| v.abs() > limit / 2.0));
    }
}
