//! The RSSM's weights as plain `f32` arrays, read out of the burn modules, for the fast
//! inference ([`super::fast::FastModel`]).

use burn::module::Param;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::tensor::Tensor;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::Dims;
use crate::model::rssm::{GRU_NORM_EPS, Rssm};

/// Errors reading weights or building a [`super::fast::FastModel`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FastError {
    /// A weight matrix or vector has the wrong size.
    #[error("layer {layer}: expected {expected} values, got {got}")]
    Shape {
        /// Layer name, e.g. `prior2.weight`.
        layer: String,
        /// Expected element count.
        expected: usize,
        /// Element count found.
        got: usize,
    },
    /// A parameter tensor could not be read out of the burn module.
    #[error("reading {layer}: {message}")]
    Read {
        /// Layer name.
        layer: String,
        /// What went wrong.
        message: String,
    },
    /// The model's sizes differ from the configuration or the planner's dims.
    #[error("model sizes {model} differ from the expected {expected}")]
    Mismatch {
        /// The model's sizes.
        model: String,
        /// The expected sizes.
        expected: String,
    },
    /// The model uses a part the fast path does not implement.
    #[error("unsupported by the fast inference: {0}")]
    Unsupported(String),
}

/// One dense layer `y = x W + b` with `W: [d_in, d_out]` row-major (burn's `Linear` layout).
#[derive(Debug, Clone, PartialEq)]
pub struct DenseWeights {
    /// Input size.
    pub d_in: usize,
    /// Output size.
    pub d_out: usize,
    /// `[d_in * d_out]` row-major weight.
    pub w: Vec<f32>,
    /// `[d_out]` bias, if the layer has one.
    pub b: Option<Vec<f32>>,
}

impl DenseWeights {
    /// A layer with weights and bias drawn from `U(-1/sqrt(d_in), 1/sqrt(d_in))` (burn's default
    /// initialisation), scaled by `gain`.
    pub fn random(d_in: usize, d_out: usize, bias: bool, gain: f32, rng: &mut ChaCha8Rng) -> Self {
        let k = gain / (d_in.max(1) as f32).sqrt();
        let w = (0..d_in * d_out).map(|_| rng.random_range(-k..k)).collect();
        let b = bias.then(|| (0..d_out).map(|_| rng.random_range(-k..k)).collect());
        Self { d_in, d_out, w, b }
    }

    pub(crate) fn check(&self, name: &str, d_in: usize, d_out: usize) -> Result<(), FastError> {
        let shape = |layer: &str, expected: usize, got: usize| {
            if expected == got {
                Ok(())
            } else {
                Err(FastError::Shape {
                    layer: layer.to_string(),
                    expected,
                    got,
                })
            }
        };
        shape(&format!("{name}.d_in"), d_in, self.d_in)?;
        shape(&format!("{name}.d_out"), d_out, self.d_out)?;
        shape(&format!("{name}.weight"), d_in * d_out, self.w.len())?;
        if let Some(b) = &self.b {
            shape(&format!("{name}.bias"), d_out, b.len())?;
        }
        Ok(())
    }

    /// The bias, or zeros.
    pub(crate) fn bias(&self) -> Vec<f32> {
        self.b.clone().unwrap_or_else(|| vec![0.0; self.d_out])
    }

    /// Rows `r0..r1` of the weight.
    pub(crate) fn rows(&self, r0: usize, r1: usize) -> &[f32] {
        &self.w[r0 * self.d_out..r1 * self.d_out]
    }
}

/// One ensemble member's layers: `l1 [Hd+S+A, He]`, `l2 [He, He]`, `out [He, E]`.
#[derive(Debug, Clone, PartialEq)]
pub struct MemberWeights {
    /// First layer over `cat(h, s_flat, onehot(a))`, ELU.
    pub l1: DenseWeights,
    /// Second layer, ELU.
    pub l2: DenseWeights,
    /// Output layer: the predicted embedding.
    pub out: DenseWeights,
}

/// One convolution layer as burn stores it: `Conv2d` weight `[c_out, c_in, kh, kw]`, or
/// `ConvTranspose2d` weight `[c_in, c_out, kh, kw]`; row-major values.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvWeights {
    /// The weight's shape, in burn's order for the layer kind.
    pub shape: [usize; 4],
    /// Row-major weight values.
    pub weight: Vec<f32>,
    /// `[c_out]` bias, if any.
    pub bias: Option<Vec<f32>>,
    /// Stride (rows, columns).
    pub stride: [usize; 2],
    /// Symmetric padding (rows, columns).
    pub padding: [usize; 2],
    /// Extra output rows/columns of a transposed convolution (0 for a convolution).
    pub padding_out: [usize; 2],
}

/// The observation encoder's weights.
#[derive(Debug, Clone, PartialEq)]
pub enum EncoderWeights {
    /// Optional per-plane standardisation `x' = (x - shift) * scale`, optional local front-end
    /// `f = max_cells elu(c2(elu(c1(x'))))` (`c1` 3x3 padding 1, `c2` 1x1), then
    /// `l1 [O + c2, Hh]` ELU over `cat(x', f)`, `l2 [Hh, E]` ELU.
    Mlp {
        /// First layer.
        l1: DenseWeights,
        /// Second layer: the embedding.
        l2: DenseWeights,
        /// `([C] shift, [C] scale)` of the standardisation, if any.
        norm: Option<(Vec<f32>, Vec<f32>)>,
        /// The local front-end's two convolutions, if any.
        local: Option<Box<[ConvWeights; 2]>>,
        /// `skip [O + c2, E]` (no activation) added to the embedding (`model.skips`), if any.
        skip: Option<DenseWeights>,
    },
    /// Three `Conv2d` ELU over the `[3, R, R]` image, flatten (CHW order), `out [64 (R/8)^2, E]`
    /// ELU.
    Conv {
        /// The convolutions, in order.
        convs: Box<[ConvWeights; 3]>,
        /// The output layer.
        out: DenseWeights,
    },
}

/// The observation decoder's weights.
#[derive(Debug, Clone, PartialEq)]
pub enum DecoderWeights {
    /// `l1 [Hd+S, Hh]` ELU, `l2 [Hh, Hh]` ELU, `out [Hh, O]` (Bernoulli logits), plus
    /// `skip [Hd+S, O]` over `cat(h, s_flat)` if any (`model.skips`).
    Mlp {
        /// First layer over `cat(h, s_flat)`.
        l1: DenseWeights,
        /// Second layer.
        l2: DenseWeights,
        /// Output layer.
        out: DenseWeights,
        /// Linear skip over `cat(h, s_flat)` added to the logits, if any.
        skip: Option<DenseWeights>,
    },
    /// `lin [Hd+S, 64 (R/8)^2]` (no activation) reshaped to `[64, R/8, R/8]`, two
    /// `ConvTranspose2d` ELU and a last one giving `[3, R, R]` logits.
    Conv {
        /// First layer over `cat(h, s_flat)`.
        lin: DenseWeights,
        /// The transposed convolutions, in order.
        deconvs: Box<[ConvWeights; 3]>,
    },
}

/// All weights of the RSSM as plain arrays.
///
/// Layer shapes (see `shared::model`): `img_in [S+A, Hh]` (`[S+A+1, Hh]` with
/// `model.change_input`, the last row the map's change), `gru [Hh+Hd, 3Hd]` (no bias) with
/// layer norm `[3Hd]`, `prior1 [Hd, Hh]`, `prior2 [Hh, S]`, `post1 [Hd+E, Hh]`, `post2 [Hh, S]`,
/// `reward1 [Hd+S, Hh]`, `reward2 [Hh, C]`, the encoder and decoder as [`EncoderWeights`] and
/// [`DecoderWeights`], ensemble members as [`MemberWeights`].
#[derive(Debug, Clone, PartialEq)]
pub struct RssmWeights {
    /// Observation shape `[C, H, W]`.
    pub obs_shape: [usize; 3],
    /// Observation encoder.
    pub encoder: EncoderWeights,
    /// Observation decoder.
    pub decoder: DecoderWeights,
    /// Image-step input over `cat(s_flat, onehot(a))` (`cat(s_flat, onehot(a), c)` with
    /// `model.change_input`), ELU.
    pub img_in: DenseWeights,
    /// GRU input projection over `cat(x, h)`, no bias.
    pub gru: DenseWeights,
    /// GRU layer-norm scale `[3Hd]`.
    pub gru_norm_gamma: Vec<f32>,
    /// GRU layer-norm shift `[3Hd]`, if any.
    pub gru_norm_beta: Option<Vec<f32>>,
    /// GRU layer-norm epsilon.
    pub gru_norm_eps: f32,
    /// Prior layer 1 over `h`, ELU.
    pub prior1: DenseWeights,
    /// Prior logits.
    pub prior2: DenseWeights,
    /// `[Hd, S]` linear skip from `h` added to the prior logits, if any.
    pub prior_skip: Option<DenseWeights>,
    /// `[S]` sticky-prior weights `c`, if any: `c ⊙ onehot(s_{t-1})` is added to the prior
    /// logits (`model.prior_copy`).
    pub prior_copy: Option<Vec<f32>>,
    /// `[Hd, M]` keep-gate logits of the map variables, if any (`model.map_keep`): their
    /// prior is `g ⊙ onehot(s_{t-1}) + (1 - g) ⊙ softmax(logits)`, `g = sigmoid(h W + b)`.
    pub keep_gate: Option<DenseWeights>,
    /// `[(C-1)*H*W, M*K]` the map variables' posterior logits from every plane but the last,
    /// if any (`model.map_vars`).
    pub post_map: Option<DenseWeights>,
    /// `[H*W, (V-M)*K]` the other variables' posterior logits from the last plane alone, if
    /// any (`model.agent_plane_posterior`).
    pub post_agent: Option<DenseWeights>,
    /// `[M*K, (C-1)*H*W]` every plane but the last decoded from the map variables alone, if
    /// any (`model.map_decoder`).
    pub dec_map: Option<DenseWeights>,
    /// Posterior layer 1 over `cat(h, embed)`, ELU.
    pub post1: DenseWeights,
    /// Posterior logits.
    pub post2: DenseWeights,
    /// `[E, S]` linear skip from the embedding added to the posterior logits, if any.
    pub post_skip: Option<DenseWeights>,
    /// Reward layer 1 over `cat(h, s_flat)`, ELU.
    pub reward1: DenseWeights,
    /// Reward logits.
    pub reward2: DenseWeights,
    /// The reward category is read off the decoded observation instead of `reward1` and
    /// `reward2` (`model.plane_reward`).
    pub plane_reward: bool,
    /// Imagined steps take the prior's mode of every variable (`model.imagine_modes`).
    pub imagine_modes: bool,
    /// The map variables' new-map prior logits are the biases of `prior2` and `prior_skip`
    /// alone, their weights into those columns zero (`model.map_prior_bias`).
    pub map_prior_bias: bool,
    /// Filtering takes every variable's posterior mode (`model.posterior_modes`).
    pub posterior_modes: bool,
    /// The image likelihood's fixed standard deviation (`model.image_gaussian_sd`; Bernoulli
    /// without it).
    pub image_sd: Option<f32>,
    /// Imagined steps continue from the posterior's modes of their re-encoded decoded
    /// observation (`model.imagine_reencode`).
    pub imagine_reencode: bool,
    /// Ensemble members.
    pub ensemble: Vec<MemberWeights>,
}

impl RssmWeights {
    /// Random weights of an MLP-encoder model for `dims` with hidden size `hidden` (Hh) and
    /// ensemble hidden size `ens_hidden` (He), drawn from the given stream (for tests and
    /// benchmarks). `gain` scales every layer's initial range (1 is burn's default).
    pub fn random(
        dims: &Dims,
        hidden: usize,
        ens_hidden: usize,
        gain: f32,
        rng: &mut ChaCha8Rng,
    ) -> Self {
        let (s, a, hd, e, o) = (
            dims.stoch(),
            dims.num_actions,
            dims.deter,
            dims.embed,
            dims.obs_len,
        );
        let mut d = |i, o, b| DenseWeights::random(i, o, b, gain, rng);
        let encoder = EncoderWeights::Mlp {
            l1: d(o, hidden, true),
            l2: d(hidden, e, true),
            norm: None,
            local: None,
            skip: None,
        };
        let img_in = d(s + a, hidden, true);
        let gru = d(hidden + hd, 3 * hd, false);
        let prior1 = d(hd, hidden, true);
        let prior2 = d(hidden, s, true);
        let post1 = d(hd + e, hidden, true);
        let post2 = d(hidden, s, true);
        let decoder = DecoderWeights::Mlp {
            l1: d(hd + s, hidden, true),
            l2: d(hidden, hidden, true),
            out: d(hidden, o, true),
            skip: None,
        };
        let reward1 = d(hd + s, hidden, true);
        let reward2 = d(hidden, dims.reward_cats, true);
        let ensemble = (0..dims.ensemble)
            .map(|_| MemberWeights {
                l1: d(hd + s + a, ens_hidden, true),
                l2: d(ens_hidden, ens_hidden, true),
                out: d(ens_hidden, e, true),
            })
            .collect();
        let gamma = (0..3 * hd)
            .map(|_| 1.0 + rng.random_range(-0.1..0.1))
            .collect();
        let beta = Some((0..3 * hd).map(|_| rng.random_range(-0.1..0.1)).collect());
        Self {
            obs_shape: [o, 1, 1],
            encoder,
            decoder,
            img_in,
            gru,
            gru_norm_gamma: gamma,
            gru_norm_beta: beta,
            gru_norm_eps: 1e-5,
            prior1,
            prior2,
            prior_skip: None,
            prior_copy: None,
            keep_gate: None,
            post_map: None,
            post_agent: None,
            dec_map: None,
            post1,
            post2,
            post_skip: None,
            reward1,
            reward2,
            plane_reward: false,
            imagine_modes: false,
            map_prior_bias: false,
            posterior_modes: false,
            image_sd: None,
            imagine_reencode: false,
            ensemble,
        }
    }

    /// Random weights from a seed (see [`RssmWeights::random`]).
    pub fn random_seeded(dims: &Dims, hidden: usize, ens_hidden: usize, seed: u64) -> Self {
        Self::random(
            dims,
            hidden,
            ens_hidden,
            1.0,
            &mut ChaCha8Rng::seed_from_u64(seed),
        )
    }

    /// Reads every weight out of the burn modules.
    pub fn from_rssm(m: &Rssm) -> Result<Self, FastError> {
        let encoder = match (&m.enc_mlp, &m.enc_conv) {
            (Some(enc), None) => EncoderWeights::Mlp {
                l1: read_linear("enc_mlp.l1", &enc.l1)?,
                l2: read_linear("enc_mlp.l2", &enc.l2)?,
                norm: match &enc.norm {
                    Some(n) => Some((
                        read_vec("enc_mlp.norm.shift", &n.shift)?,
                        read_vec("enc_mlp.norm.scale", &n.scale)?,
                    )),
                    None => None,
                },
                local: match &enc.local {
                    Some(l) => Some(Box::new([
                        read_conv("enc_mlp.local.c1", &l.c1)?,
                        read_conv("enc_mlp.local.c2", &l.c2)?,
                    ])),
                    None => None,
                },
                skip: read_opt("enc_mlp.skip", &enc.skip)?,
            },
            (None, Some(enc)) => EncoderWeights::Conv {
                convs: Box::new([
                    read_conv("enc_conv.c1", &enc.c1)?,
                    read_conv("enc_conv.c2", &enc.c2)?,
                    read_conv("enc_conv.c3", &enc.c3)?,
                ]),
                out: read_linear("enc_conv.out", &enc.out)?,
            },
            _ => {
                return Err(FastError::Unsupported(
                    "a model needs exactly one encoder".into(),
                ));
            }
        };
        let decoder = match (&m.dec_mlp, &m.dec_conv) {
            (Some(dec), None) => DecoderWeights::Mlp {
                l1: read_linear("dec_mlp.l1", &dec.l1)?,
                l2: read_linear("dec_mlp.l2", &dec.l2)?,
                out: read_linear("dec_mlp.out", &dec.out)?,
                skip: read_opt("dec_mlp.skip", &dec.skip)?,
            },
            (None, Some(dec)) => DecoderWeights::Conv {
                lin: read_linear("dec_conv.lin", &dec.lin)?,
                deconvs: Box::new([
                    read_deconv("dec_conv.d1", &dec.d1)?,
                    read_deconv("dec_conv.d2", &dec.d2)?,
                    read_deconv("dec_conv.d3", &dec.d3)?,
                ]),
            },
            _ => {
                return Err(FastError::Unsupported(
                    "a model needs exactly one decoder".into(),
                ));
            }
        };
        let ensemble = m
            .ensemble
            .iter()
            .enumerate()
            .map(|(i, mw)| {
                Ok(MemberWeights {
                    l1: read_linear(&format!("ensemble.{i}.l1"), &mw.l1)?,
                    l2: read_linear(&format!("ensemble.{i}.l2"), &mw.l2)?,
                    out: read_linear(&format!("ensemble.{i}.out"), &mw.out)?,
                })
            })
            .collect::<Result<Vec<_>, FastError>>()?;
        let gru_norm_beta = match &m.gru.norm.beta {
            Some(b) => Some(read_vec("gru.norm.beta", b)?),
            None => None,
        };
        Ok(Self {
            obs_shape: m.shape().input.obs_shape,
            plane_reward: m.shape().plane_reward,
            imagine_modes: m.shape().imagine_modes,
            map_prior_bias: m.shape().map_prior_bias,
            posterior_modes: m.shape().posterior_modes,
            image_sd: m.shape().image_sd,
            imagine_reencode: m.shape().imagine_reencode,
            encoder,
            decoder,
            img_in: read_linear("img_in", &m.img_in)?,
            gru: read_linear("gru.lin", &m.gru.lin)?,
            gru_norm_gamma: read_vec("gru.norm.gamma", &m.gru.norm.gamma)?,
            gru_norm_beta,
            gru_norm_eps: GRU_NORM_EPS as f32,
            prior1: read_linear("prior1", &m.prior1)?,
            prior2: read_linear("prior2", &m.prior2)?,
            prior_skip: read_opt("prior_skip", &m.prior_skip)?,
            prior_copy: m
                .prior_copy
                .as_ref()
                .map(|c| read_vec("prior_copy", c))
                .transpose()?,
            keep_gate: read_opt("keep_gate", &m.keep_gate)?,
            post_map: read_opt("post_map", &m.post_map)?,
            post_agent: read_opt("post_agent", &m.post_agent)?,
            dec_map: read_opt("dec_map", &m.dec_map)?,
            post1: read_linear("post1", &m.post1)?,
            post2: read_linear("post2", &m.post2)?,
            post_skip: read_opt("post_skip", &m.post_skip)?,
            reward1: read_linear("reward1", &m.reward1)?,
            reward2: read_linear("reward2", &m.reward2)?,
            ensemble,
        })
    }
}

fn read_vec<const D: usize>(layer: &str, p: &Param<Tensor<D>>) -> Result<Vec<f32>, FastError> {
    p.val()
        .into_data()
        .try_into_vec::<f32>()
        .map_err(|e| FastError::Read {
            layer: layer.to_string(),
            message: format!("{e:?}"),
        })
}

/// [`read_linear`] of a layer a model may lack.
fn read_opt(name: &str, l: &Option<burn::nn::Linear>) -> Result<Option<DenseWeights>, FastError> {
    l.as_ref().map(|l| read_linear(name, l)).transpose()
}

fn read_linear(name: &str, l: &burn::nn::Linear) -> Result<DenseWeights, FastError> {
    let [d_in, d_out] = l.weight.dims();
    let w = read_vec(&format!("{name}.weight"), &l.weight)?;
    let b = match &l.bias {
        Some(b) => Some(read_vec(&format!("{name}.bias"), b)?),
        None => None,
    };
    Ok(DenseWeights { d_in, d_out, w, b })
}

fn unsupported(name: &str, what: &str) -> FastError {
    FastError::Unsupported(format!("{name}: {what}"))
}

fn read_conv(name: &str, c: &Conv2d) -> Result<ConvWeights, FastError> {
    if c.dilation != [1, 1] || c.groups != 1 {
        return Err(unsupported(name, "dilation or groups other than 1"));
    }
    let padding = match c.padding {
        PaddingConfig2d::Valid => [0, 0],
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => {
            [top, left]
        }
        _ => {
            return Err(unsupported(
                name,
                "padding other than symmetric explicit or valid",
            ));
        }
    };
    Ok(ConvWeights {
        shape: c.weight.dims(),
        weight: read_vec(&format!("{name}.weight"), &c.weight)?,
        bias: match &c.bias {
            Some(b) => Some(read_vec(&format!("{name}.bias"), b)?),
            None => None,
        },
        stride: c.stride,
        padding,
        padding_out: [0, 0],
    })
}

fn read_deconv(name: &str, c: &ConvTranspose2d) -> Result<ConvWeights, FastError> {
    if c.dilation != [1, 1] || c.groups != 1 {
        return Err(unsupported(name, "dilation or groups other than 1"));
    }
    Ok(ConvWeights {
        shape: c.weight.dims(),
        weight: read_vec(&format!("{name}.weight"), &c.weight)?,
        bias: match &c.bias {
            Some(b) => Some(read_vec(&format!("{name}.bias"), b)?),
            None => None,
        },
        stride: c.stride,
        padding: c.padding,
        padding_out: c.padding_out,
    })
}
