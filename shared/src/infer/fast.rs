//! Fast batched inference over a snapshot's frozen weights.
//!
//! [`FastModel`] holds the RSSM's weights as plain `f32` matrices and advances all `N` rollouts of
//! a decision through each imagined step as one batch: dense products go through `gemm` into
//! buffers kept in the rollouts' [`Scratch`](super::Scratch) (no allocation per step), and every
//! product of a one-hot input (latent state or action) with a weight matrix is a row gather
//! (`s_flat @ W = sum_v W[v*K + s_v]`).
//!
//! Layers that read the same input are fused into one wider matrix:
//! - before the step, from `(s, a)`: `img_in | ens_1[0] | ... | ens_1[M-1]` (gathered rows), and
//!   the ensemble's first layers' `h` rows as one `[Hd, M*He]` product;
//! - after the step, from `h'`: `prior1 | dec1 | reward1 | post1` as one `[Hd, 4*Hh]` product,
//!   and from `s'`: the latent rows of `dec1 | reward1` (gathered).
//!
//! Only the MLP (FrozenLake) encoder and decoder are implemented here; a model with the conv
//! (TileWorld) encoder or decoder is refused with [`FastError::Unsupported`] (use
//! [`super::burn_ref::BurnModel`] for it).

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::kernels::{
    Threads, elu, elu_rows, fill_rows, gather_add, gather_rows_add, layer_norm_rows, matmul,
    sample_categorical, sigmoid, softmax_groups_inplace, tanh,
};
use super::{Belief, Dims, Imagination, ImaginedStep, Observed, Rollouts, Scratch};

/// Errors building a [`FastModel`].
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

    fn check(&self, name: &str, d_in: usize, d_out: usize) -> Result<(), FastError> {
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
    fn bias(&self) -> Vec<f32> {
        self.b.clone().unwrap_or_else(|| vec![0.0; self.d_out])
    }

    /// Rows `r0..r1` of the weight.
    fn rows(&self, r0: usize, r1: usize) -> &[f32] {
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

/// All weights of the RSSM with an MLP encoder and decoder, as plain matrices.
///
/// Layer shapes (see `shared::model`): `enc1 [O, Hh]`, `enc2 [Hh, E]`, `img_in [S+A, Hh]`,
/// `gru [Hh+Hd, 3Hd]` (no bias) with layer norm `[3Hd]`, `prior1 [Hd, Hh]`, `prior2 [Hh, S]`,
/// `post1 [Hd+E, Hh]`, `post2 [Hh, S]`, `dec1 [Hd+S, Hh]`, `dec2 [Hh, Hh]`, `dec3 [Hh, O]`,
/// `reward1 [Hd+S, Hh]`, `reward2 [Hh, C]`, ensemble members as [`MemberWeights`].
#[derive(Debug, Clone, PartialEq)]
pub struct RssmWeights {
    /// Encoder layer 1, ELU.
    pub enc1: DenseWeights,
    /// Encoder layer 2, ELU: the embedding.
    pub enc2: DenseWeights,
    /// Image-step input over `cat(s_flat, onehot(a))`, ELU.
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
    /// Posterior layer 1 over `cat(h, embed)`, ELU.
    pub post1: DenseWeights,
    /// Posterior logits.
    pub post2: DenseWeights,
    /// Decoder layer 1 over `cat(h, s_flat)`, ELU.
    pub dec1: DenseWeights,
    /// Decoder layer 2, ELU.
    pub dec2: DenseWeights,
    /// Decoder output: Bernoulli logits.
    pub dec3: DenseWeights,
    /// Reward layer 1 over `cat(h, s_flat)`, ELU.
    pub reward1: DenseWeights,
    /// Reward logits.
    pub reward2: DenseWeights,
    /// Ensemble members.
    pub ensemble: Vec<MemberWeights>,
}

impl RssmWeights {
    /// Random weights for `dims` with hidden size `hidden` (Hh) and ensemble hidden size
    /// `ens_hidden` (He), drawn from the given stream (for tests and benchmarks). `gain` scales
    /// every layer's initial range (1 is burn's default).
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
        let enc1 = d(o, hidden, true);
        let enc2 = d(hidden, e, true);
        let img_in = d(s + a, hidden, true);
        let gru = d(hidden + hd, 3 * hd, false);
        let prior1 = d(hd, hidden, true);
        let prior2 = d(hidden, s, true);
        let post1 = d(hd + e, hidden, true);
        let post2 = d(hidden, s, true);
        let dec1 = d(hd + s, hidden, true);
        let dec2 = d(hidden, hidden, true);
        let dec3 = d(hidden, o, true);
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
            enc1,
            enc2,
            img_in,
            gru,
            gru_norm_gamma: gamma,
            gru_norm_beta: beta,
            gru_norm_eps: 1e-5,
            prior1,
            prior2,
            post1,
            post2,
            dec1,
            dec2,
            dec3,
            reward1,
            reward2,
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
}

/// A dense layer packed for the hot loop: weight `[d_in, d_out]` and a bias (zeros if none).
#[derive(Debug, Clone)]
struct Layer {
    w: Vec<f32>,
    b: Vec<f32>,
    d_in: usize,
    d_out: usize,
}

impl Layer {
    fn from(d: &DenseWeights) -> Self {
        Self {
            w: d.w.clone(),
            b: d.bias(),
            d_in: d.d_in,
            d_out: d.d_out,
        }
    }

    /// `dst = x @ W + b`: `x: [n, d_in]` (row stride `x_rs`) -> `dst: [n, d_out]` (row stride
    /// `dst_rs`).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn forward(
        &self,
        t: Threads,
        n: usize,
        x: &[f32],
        x_rs: usize,
        dst: &mut [f32],
        dst_rs: usize,
    ) {
        fill_rows(dst, dst_rs, n, &self.b);
        matmul(
            t, n, self.d_out, self.d_in, dst, dst_rs, true, x, x_rs, &self.w, self.d_out,
        );
    }
}

/// The RSSM's frozen weights as plain matrices, implementing [`Imagination`] with batched `gemm`
/// products and row gathers.
#[derive(Debug, Clone)]
pub struct FastModel {
    dims: Dims,
    /// Hh.
    hid: usize,
    /// He.
    ens_hid: usize,
    threads: Threads,
    /// `[S + A, Hh + M*He]`: latent then action rows of `img_in | ens_1[m]...`.
    pre_w: Vec<f32>,
    /// `[Hh + M*He]` biases of `img_in | ens_1[m]...`.
    pre_b: Vec<f32>,
    /// `[Hd, M*He]`: the `h` rows of every member's first layer.
    ens1_h: Vec<f32>,
    /// `[Hh + Hd, 3Hd]` GRU projection over `cat(x, h)`.
    gru_w: Vec<f32>,
    ln_gamma: Vec<f32>,
    ln_beta: Option<Vec<f32>>,
    ln_eps: f32,
    /// `[Hd, 4Hh]`: the `h` rows of `prior1 | dec1 | reward1 | post1`.
    heads_w: Vec<f32>,
    /// `[4Hh]` their biases.
    heads_b: Vec<f32>,
    /// `[S, 2Hh]`: the latent rows of `dec1 | reward1`.
    heads_s: Vec<f32>,
    /// `[E, Hh]`: the embedding rows of `post1`.
    post1_e: Vec<f32>,
    prior2: Layer,
    post2: Layer,
    dec2: Layer,
    dec3: Layer,
    reward2: Layer,
    enc1: Layer,
    enc2: Layer,
    ens2: Vec<Layer>,
    ens3: Vec<Layer>,
}

/// Working buffers of [`FastModel`] for `n` rollouts (kept in [`Scratch`]).
#[derive(Debug, Clone, Default)]
pub struct FastScratch {
    n: usize,
    /// `[N, Hh + M*He]` pre-step activations (`img_in` and the members' first layers).
    pre: Vec<f32>,
    /// `[N, Hh + Hd]` GRU input `cat(x, h)`.
    xh: Vec<f32>,
    /// `[N, 3Hd]` GRU gate pre-activations.
    parts: Vec<f32>,
    /// `[N, 4Hh]` first layers of prior, decoder, reward and posterior.
    heads: Vec<f32>,
    /// `[N, Hh]` second decoder layer, then first encoder layer.
    tmp: Vec<f32>,
    /// `[N, E]` embedding of the imagined observation.
    emb: Vec<f32>,
    /// `[N, M*He]` members' second layers.
    ens2: Vec<f32>,
}

impl FastModel {
    /// Packs `w` for `dims`, checking every shape.
    pub fn new(w: &RssmWeights, dims: Dims) -> Result<Self, FastError> {
        let (v, k, hd, o, a, c, m, e) = (
            dims.latent_vars,
            dims.latent_classes,
            dims.deter,
            dims.obs_len,
            dims.num_actions,
            dims.reward_cats,
            dims.ensemble,
            dims.embed,
        );
        let s = v * k;
        let hid = w.prior1.d_out;
        let ens_hid = w.ensemble.first().map_or(0, |mw| mw.l1.d_out);
        w.enc1.check("enc1", o, hid)?;
        w.enc2.check("enc2", hid, e)?;
        w.img_in.check("img_in", s + a, hid)?;
        w.gru.check("gru.lin", hid + hd, 3 * hd)?;
        if w.gru_norm_gamma.len() != 3 * hd {
            return Err(FastError::Shape {
                layer: "gru.norm.gamma".into(),
                expected: 3 * hd,
                got: w.gru_norm_gamma.len(),
            });
        }
        if let Some(b) = &w.gru_norm_beta
            && b.len() != 3 * hd
        {
            return Err(FastError::Shape {
                layer: "gru.norm.beta".into(),
                expected: 3 * hd,
                got: b.len(),
            });
        }
        w.prior1.check("prior1", hd, hid)?;
        w.prior2.check("prior2", hid, s)?;
        w.post1.check("post1", hd + e, hid)?;
        w.post2.check("post2", hid, s)?;
        w.dec1.check("dec_mlp.l1", hd + s, hid)?;
        w.dec2.check("dec_mlp.l2", hid, hid)?;
        w.dec3.check("dec_mlp.out", hid, o)?;
        w.reward1.check("reward1", hd + s, hid)?;
        w.reward2.check("reward2", hid, c)?;
        if w.ensemble.len() != m {
            return Err(FastError::Shape {
                layer: "ensemble".into(),
                expected: m,
                got: w.ensemble.len(),
            });
        }
        for (i, mw) in w.ensemble.iter().enumerate() {
            mw.l1
                .check(&format!("ensemble.{i}.l1"), hd + s + a, ens_hid)?;
            mw.l2.check(&format!("ensemble.{i}.l2"), ens_hid, ens_hid)?;
            mw.out.check(&format!("ensemble.{i}.out"), ens_hid, e)?;
        }

        // Pre-step block: columns img_in | ens_1[0] | ... over rows (latent rows, action rows).
        let wpre = hid + m * ens_hid;
        let mut pre_w = vec![0.0; (s + a) * wpre];
        for r in 0..s + a {
            let row = &mut pre_w[r * wpre..(r + 1) * wpre];
            row[..hid].copy_from_slice(w.img_in.rows(r, r + 1));
            for (j, mw) in w.ensemble.iter().enumerate() {
                let col = hid + j * ens_hid;
                row[col..col + ens_hid].copy_from_slice(mw.l1.rows(hd + r, hd + r + 1));
            }
        }
        let mut pre_b = w.img_in.bias();
        let mut ens1_h = vec![0.0; hd * m * ens_hid];
        for (j, mw) in w.ensemble.iter().enumerate() {
            pre_b.extend(mw.l1.bias());
            for r in 0..hd {
                let dst = r * m * ens_hid + j * ens_hid;
                ens1_h[dst..dst + ens_hid].copy_from_slice(mw.l1.rows(r, r + 1));
            }
        }

        // After-step heads: h rows of prior1 | dec1 | reward1 | post1, latent rows of dec1 | reward1.
        let wh = 4 * hid;
        let mut heads_w = vec![0.0; hd * wh];
        for r in 0..hd {
            let row = &mut heads_w[r * wh..(r + 1) * wh];
            row[..hid].copy_from_slice(w.prior1.rows(r, r + 1));
            row[hid..2 * hid].copy_from_slice(w.dec1.rows(r, r + 1));
            row[2 * hid..3 * hid].copy_from_slice(w.reward1.rows(r, r + 1));
            row[3 * hid..].copy_from_slice(w.post1.rows(r, r + 1));
        }
        let mut heads_b = w.prior1.bias();
        heads_b.extend(w.dec1.bias());
        heads_b.extend(w.reward1.bias());
        heads_b.extend(w.post1.bias());
        let mut heads_s = vec![0.0; s * 2 * hid];
        for r in 0..s {
            let row = &mut heads_s[r * 2 * hid..(r + 1) * 2 * hid];
            row[..hid].copy_from_slice(w.dec1.rows(hd + r, hd + r + 1));
            row[hid..].copy_from_slice(w.reward1.rows(hd + r, hd + r + 1));
        }

        Ok(Self {
            dims,
            hid,
            ens_hid,
            threads: Threads::One,
            pre_w,
            pre_b,
            ens1_h,
            gru_w: w.gru.w.clone(),
            ln_gamma: w.gru_norm_gamma.clone(),
            ln_beta: w.gru_norm_beta.clone(),
            ln_eps: w.gru_norm_eps,
            heads_w,
            heads_b,
            heads_s,
            post1_e: w.post1.rows(hd, hd + e).to_vec(),
            prior2: Layer::from(&w.prior2),
            post2: Layer::from(&w.post2),
            dec2: Layer::from(&w.dec2),
            dec3: Layer::from(&w.dec3),
            reward2: Layer::from(&w.reward2),
            enc1: Layer::from(&w.enc1),
            enc2: Layer::from(&w.enc2),
            ens2: w.ensemble.iter().map(|mw| Layer::from(&mw.l2)).collect(),
            ens3: w.ensemble.iter().map(|mw| Layer::from(&mw.out)).collect(),
        })
    }

    /// The same model with `gemm` using `threads`.
    pub fn with_threads(mut self, threads: Threads) -> Self {
        self.threads = threads;
        self
    }

    /// How `gemm` uses threads.
    pub fn threads(&self) -> Threads {
        self.threads
    }

    /// Hidden size `Hh` and ensemble hidden size `He`.
    pub fn hidden_sizes(&self) -> (usize, usize) {
        (self.hid, self.ens_hid)
    }

    /// Floating-point operations of the matrix products of one imagined step for `n` rollouts
    /// (`2 m n k` per product; gathers not counted), and the `(m, n, k)` shapes of those products.
    pub fn step_matmul_shapes(&self, n: usize) -> Vec<(usize, usize, usize)> {
        let d = &self.dims;
        let (hid, he, hd) = (self.hid, self.ens_hid, d.deter);
        let mut v = vec![
            (n, d.ensemble * he, hd), // ensemble first layers, h rows
            (n, 3 * hd, hid + hd),    // GRU
            (n, 4 * hid, hd),         // heads
            (n, d.stoch(), hid),      // prior logits
            (n, hid, hid),            // dec2
            (n, d.obs_len, hid),      // dec3
            (n, d.reward_cats, hid),  // reward2
            (n, hid, d.obs_len),      // enc1
            (n, d.embed, hid),        // enc2
            (n, hid, d.embed),        // post1, embedding rows
            (n, d.stoch(), hid),      // posterior logits
        ];
        for _ in 0..d.ensemble {
            v.push((n, he, he));
            v.push((n, d.embed, he));
        }
        v
    }

    fn scratch<'a>(&self, sc: &'a mut Scratch, n: usize) -> &'a mut FastScratch {
        let f = sc.fast.get_or_insert_with(Default::default);
        if f.n != n || f.pre.len() != n * (self.hid + self.dims.ensemble * self.ens_hid) {
            let d = &self.dims;
            f.n = n;
            f.pre = vec![0.0; n * (self.hid + d.ensemble * self.ens_hid)];
            f.xh = vec![0.0; n * (self.hid + d.deter)];
            f.parts = vec![0.0; n * 3 * d.deter];
            f.heads = vec![0.0; n * 4 * self.hid];
            f.tmp = vec![0.0; n * self.hid];
            f.emb = vec![0.0; n * d.embed];
            f.ens2 = vec![0.0; n * d.ensemble * self.ens_hid];
        }
        f
    }

    /// The pre-step block for `n` rollouts: `pre = ELU(b + gather(s) + row(a) [+ h @ ens1_h])`,
    /// `[n, Hh + M*He]`. `s: [n*V]` and `actions: [n]`, or `None` for zero vectors.
    fn pre_step(
        &self,
        f: &mut FastScratch,
        n: usize,
        h: &[f32],
        s: Option<&[u16]>,
        actions: Option<&[usize]>,
        ensemble: bool,
    ) {
        let d = &self.dims;
        let (hid, hd, sdim) = (self.hid, d.deter, d.stoch());
        let wpre = hid + d.ensemble * self.ens_hid;
        let cols = if ensemble { wpre } else { hid };
        fill_rows(&mut f.pre, wpre, n, &self.pre_b[..cols]);
        if let Some(s) = s {
            gather_add(
                &mut f.pre,
                wpre,
                &s[..n * d.latent_vars],
                d.latent_vars,
                d.latent_classes,
                &self.pre_w,
                wpre,
                cols,
            );
        }
        if let Some(a) = actions {
            gather_rows_add(
                &mut f.pre,
                wpre,
                &a[..n.min(a.len())],
                d.num_actions,
                &self.pre_w[sdim * wpre..],
                wpre,
                cols,
            );
        }
        if ensemble && d.ensemble > 0 {
            let mh = d.ensemble * self.ens_hid;
            matmul(
                self.threads,
                n,
                mh,
                hd,
                &mut f.pre[hid..],
                wpre,
                true,
                h,
                hd,
                &self.ens1_h,
                mh,
            );
        }
        elu_rows(&mut f.pre, wpre, n, cols);
    }

    /// The GRU cell on `x = pre[:, :Hh]`, in place on `h: [n, Hd]`:
    /// `parts = LN(cat(x, h) W)`, split `reset | cand | update`;
    /// `reset = sigmoid(reset)`, `cand = tanh(reset * cand)`, `update = sigmoid(update - 1)`,
    /// `h' = update * cand + (1 - update) * h`.
    fn gru(&self, f: &mut FastScratch, n: usize, h: &mut [f32]) {
        let (hid, hd) = (self.hid, self.dims.deter);
        let wpre = hid + self.dims.ensemble * self.ens_hid;
        let wx = hid + hd;
        for i in 0..n {
            let row = &mut f.xh[i * wx..(i + 1) * wx];
            row[..hid].copy_from_slice(&f.pre[i * wpre..i * wpre + hid]);
            row[hid..].copy_from_slice(&h[i * hd..(i + 1) * hd]);
        }
        matmul(
            self.threads,
            n,
            3 * hd,
            wx,
            &mut f.parts,
            3 * hd,
            false,
            &f.xh,
            wx,
            &self.gru_w,
            3 * hd,
        );
        layer_norm_rows(
            &mut f.parts,
            3 * hd,
            n,
            &self.ln_gamma,
            self.ln_beta.as_deref(),
            self.ln_eps,
        );
        for i in 0..n {
            let p = &f.parts[i * 3 * hd..(i + 1) * 3 * hd];
            let (reset, rest) = p.split_at(hd);
            let (cand, update) = rest.split_at(hd);
            let hrow = &mut h[i * hd..(i + 1) * hd];
            for j in 0..hd {
                let r = sigmoid(reset[j]);
                let c = tanh(r * cand[j]);
                let u = sigmoid(update[j] - 1.0);
                hrow[j] = u * c + (1.0 - u) * hrow[j];
            }
        }
    }

    /// `heads = b + h @ [prior1 | dec1 | reward1 | post1]_h`, `[n, 4Hh]`; then the prior:
    /// `prior_probs = softmax_K(ELU(heads[:, :Hh]) @ prior2 + b)`, `[n, V*K]`.
    fn heads_and_prior(&self, f: &mut FastScratch, n: usize, h: &[f32], prior: &mut [f32]) {
        let (hid, hd) = (self.hid, self.dims.deter);
        let wh = 4 * hid;
        fill_rows(&mut f.heads, wh, n, &self.heads_b);
        matmul(
            self.threads,
            n,
            wh,
            hd,
            &mut f.heads,
            wh,
            true,
            h,
            hd,
            &self.heads_w,
            wh,
        );
        elu_rows(&mut f.heads, wh, n, hid);
        self.prior2
            .forward(self.threads, n, &f.heads, wh, prior, self.dims.stoch());
        softmax_groups_inplace(
            &mut prior[..n * self.dims.stoch()],
            self.dims.latent_classes,
        );
    }

    /// Encoder and posterior from `obs: [n, O]`:
    /// `emb = ELU(ELU(obs @ enc1 + b) @ enc2 + b)`,
    /// `post_probs = softmax_K(ELU(heads[:, 3Hh:] + emb @ post1_e) @ post2 + b)`, `[n, V*K]`.
    fn posterior(&self, f: &mut FastScratch, n: usize, obs: &[f32], post: &mut [f32]) {
        let d = &self.dims;
        let hid = self.hid;
        let wh = 4 * hid;
        self.enc1
            .forward(self.threads, n, obs, d.obs_len, &mut f.tmp, hid);
        elu(&mut f.tmp[..n * hid]);
        self.enc2
            .forward(self.threads, n, &f.tmp, hid, &mut f.emb, d.embed);
        elu(&mut f.emb[..n * d.embed]);
        let heads = &mut f.heads[3 * hid..];
        matmul(
            self.threads,
            n,
            hid,
            d.embed,
            heads,
            wh,
            true,
            &f.emb,
            d.embed,
            &self.post1_e,
            hid,
        );
        elu_rows(heads, wh, n, hid);
        self.post2
            .forward(self.threads, n, heads, wh, post, d.stoch());
        softmax_groups_inplace(&mut post[..n * d.stoch()], d.latent_classes);
    }
}

impl Imagination for FastModel {
    fn dims(&self) -> Dims {
        self.dims
    }

    fn observe(
        &self,
        belief: &mut Belief,
        prev_action: Option<usize>,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
    ) -> Observed {
        let d = self.dims;
        let mut sc = Scratch::default();
        let f = self.scratch(&mut sc, 1);
        belief.h.resize(d.deter, 0.0);
        belief.s.resize(d.latent_vars, 0);
        let mut o = obs.to_vec();
        o.resize(d.obs_len, 0.0);
        match prev_action {
            Some(a) => self.pre_step(f, 1, &belief.h, Some(&belief.s), Some(&[a]), false),
            None => self.pre_step(f, 1, &belief.h, None, None, false),
        }
        self.gru(f, 1, &mut belief.h);
        let mut prior_probs = vec![0.0; d.stoch()];
        self.heads_and_prior(f, 1, &belief.h, &mut prior_probs);
        let mut prior_sample = vec![0; d.latent_vars];
        sample_categorical(&prior_probs, d.latent_classes, rng, &mut prior_sample);
        let mut post_probs = vec![0.0; d.stoch()];
        self.posterior(f, 1, &o, &mut post_probs);
        let mut post_sample = vec![0; d.latent_vars];
        sample_categorical(&post_probs, d.latent_classes, rng, &mut post_sample);
        belief.s.copy_from_slice(&post_sample);
        Observed {
            prior_probs,
            post_probs,
            prior_sample,
            post_sample,
        }
    }

    fn begin(&self, belief: &Belief, n: usize) -> Rollouts {
        let mut r = Rollouts::copies(belief, n);
        self.scratch(&mut r.scratch, n);
        r
    }

    /// Per step, for `N` rollouts: the pre-step block from `(h, s, a)`, the ensemble from it,
    /// the GRU to `h'`, the heads from `h'`, the prior and its sample `s'`, decoder and reward
    /// heads from `(h', s')`, the re-encoded decoder mean and the posterior.
    fn step(
        &self,
        r: &mut Rollouts,
        actions: &[usize],
        rng: &mut ChaCha8Rng,
        out: &mut ImaginedStep,
    ) {
        let d = self.dims;
        let n = r.n;
        let (hid, he, hd, v) = (self.hid, self.ens_hid, d.deter, d.latent_vars);
        out.resize(&d, r.n);
        r.h.resize(r.n * hd, 0.0);
        r.s.resize(r.n * v, 0);
        let mut scratch = std::mem::take(&mut r.scratch);
        let f = self.scratch(&mut scratch, n);
        let t = self.threads;

        // Ensemble members from (h, s, a): l1 (fused in pre), l2, out.
        self.pre_step(f, n, &r.h, Some(&r.s), Some(actions), true);
        let wpre = hid + d.ensemble * he;
        let mh = d.ensemble * he;
        for (m, (l2, l3)) in self.ens2.iter().zip(&self.ens3).enumerate() {
            l2.forward(
                t,
                n,
                &f.pre[hid + m * he..],
                wpre,
                &mut f.ens2[m * he..],
                mh,
            );
            elu_rows(&mut f.ens2[m * he..], mh, n, he);
            let dst = &mut out.ensemble_pred[m * r.n * d.embed..];
            l3.forward(t, n, &f.ens2[m * he..], mh, dst, d.embed);
        }

        // h' and the prior; s' ~ p(s'|h').
        self.gru(f, n, &mut r.h);
        self.heads_and_prior(f, n, &r.h, &mut out.prior_probs);
        sample_categorical(
            &out.prior_probs[..n * d.stoch()],
            d.latent_classes,
            rng,
            &mut out.sample[..n * v],
        );
        r.s[..n * v].copy_from_slice(&out.sample[..n * v]);

        // Decoder and reward first layers: add the latent rows of dec1 | reward1.
        let wh = 4 * hid;
        gather_add(
            &mut f.heads[hid..],
            wh,
            &r.s[..n * v],
            v,
            d.latent_classes,
            &self.heads_s,
            2 * hid,
            2 * hid,
        );
        elu_rows(&mut f.heads[hid..], wh, n, 2 * hid);
        self.dec2
            .forward(t, n, &f.heads[hid..], wh, &mut f.tmp, hid);
        elu(&mut f.tmp[..n * hid]);
        self.dec3
            .forward(t, n, &f.tmp, hid, &mut out.obs_probs, d.obs_len);
        for x in &mut out.obs_probs[..n * d.obs_len] {
            *x = sigmoid(*x);
        }
        self.reward2.forward(
            t,
            n,
            &f.heads[2 * hid..],
            wh,
            &mut out.reward_probs,
            d.reward_cats,
        );
        softmax_groups_inplace(&mut out.reward_probs[..n * d.reward_cats], d.reward_cats);

        // Posterior from re-encoding the decoder mean.
        self.posterior(f, n, &out.obs_probs[..n * d.obs_len], &mut out.post_probs);
        r.scratch = scratch;
    }
}
