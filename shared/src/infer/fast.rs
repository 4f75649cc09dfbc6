//! Fast batched inference over a snapshot's frozen weights.
//!
//! [`FastModel`] holds the RSSM's weights as plain `f32` matrices and advances all `N` rollouts of
//! a decision through each imagined step as one batch: dense products go through `gemm` into
//! buffers kept in the rollouts' [`Scratch`](super::Scratch) (no allocation per step), and every
//! product of a one-hot input (latent state or action) with a weight matrix is a row gather
//! (`s_flat @ W = sum_v W[v*K + s_v]`). Element-wise maths runs vectorised ([`super::simd`]).
//!
//! Layers that read the same input are fused into one wider matrix:
//! - before the step, from `(s, a)`: `img_in | ens_1[0] | ... | ens_1[M-1]` (gathered rows), and
//!   the ensemble's first layers' `h` rows as one `[Hd, M*He]` product;
//! - after the step, from `h'`: `prior1 | dec1 | reward1 | post1` as one product, and from `s'`:
//!   the latent rows of `dec1 | reward1` (gathered).
//!
//! With a map decoder (`model.map_decoder`) everything an imagined step computes from the map
//! variables alone (their rows of the one-hot products, the decoded tile planes and their share
//! of the re-encoding, the map posterior) is computed once per distinct imagined map code
//! (`MapMemo`), not per rollout and step.
//!
//! Both encoder/decoder kinds are supported: the MLP (FrozenLake) and the conv (TileWorld) one,
//! whose convolutions run as im2col / col2im products ([`super::conv`]) on channels-last
//! activations (the conv decoder's first layer and the encoder's output layer are permuted once,
//! when packing, from burn's channels-first flattening).

use rand_chacha::ChaCha8Rng;

use super::conv::{Conv, ConvT, Geom, Layout};
use super::kernels::{
    Threads, add_rows, fill_rows, gather_rows_add, matmul, min_row_block, sample_categorical,
};
use super::simd::{
    elu, elu_rows, gather_add, gru_gates, layer_norm_rows, sigmoid, softmax_groups_inplace,
};
pub use super::weights::{
    ConvWeights, DecoderWeights, DenseWeights, EncoderWeights, FastError, MemberWeights,
    RssmWeights,
};
use super::{Belief, Dims, Imagination, ImaginedStep, Needs, Observed, Rollouts, Scratch};
use crate::model::ModelConfig;
use crate::model::rssm::Rssm;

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
    /// `dst_rs`); with `add`, `dst += x @ W + b` (a skip connection added to what `dst` holds).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn apply(
        &self,
        t: Threads,
        n: usize,
        x: &[f32],
        x_rs: usize,
        dst: &mut [f32],
        dst_rs: usize,
        add: bool,
    ) {
        self.apply_from(0, t, n, x, x_rs, dst, dst_rs, add);
    }

    /// [`Layer::apply`] on the output columns from `c` on: `dst[:, c..] (+)= x @ W[:, c..] +
    /// b[c..]`, `dst[:, ..c]` untouched.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn apply_from(
        &self,
        c: usize,
        t: Threads,
        n: usize,
        x: &[f32],
        x_rs: usize,
        dst: &mut [f32],
        dst_rs: usize,
        add: bool,
    ) {
        let (dst, b) = (&mut dst[c..], &self.b[c..]);
        if add {
            add_rows(dst, dst_rs, n, b);
        } else {
            fill_rows(dst, dst_rs, n, b);
        }
        let w = &self.w[c..];
        matmul(
            t,
            n,
            self.d_out - c,
            self.d_in,
            dst,
            dst_rs,
            true,
            x,
            x_rs,
            w,
            self.d_out,
        );
    }

    /// `dst = x @ W + b` ([`Layer::apply`] without `add`).
    #[inline]
    fn forward(&self, t: Threads, n: usize, x: &[f32], x_rs: usize, dst: &mut [f32], rs: usize) {
        self.apply(t, n, x, x_rs, dst, rs, false);
    }
}

/// The packed observation encoder.
#[derive(Debug, Clone)]
enum Encoder {
    /// `x' = (o - shift) * scale` per plane (if `norm`), `f = max_cells ELU(c2(ELU(c1(x'))))`
    /// (if `local`), `emb = ELU(ELU(cat(x', f) l1) l2) (+ cat(x', f) skip)`.
    Mlp {
        l1: Layer,
        l2: Layer,
        norm: Option<(Vec<f32>, Vec<f32>)>,
        local: Option<Box<[Conv; 2]>>,
        skip: Option<Layer>,
    },
    /// Three convolutions (ELU), HWC flatten, `out` (ELU; rows permuted to HWC order).
    Conv { convs: Box<[Conv; 3]>, out: Layer },
}

/// The packed observation decoder after its first layer (which is fused into the heads).
#[derive(Debug, Clone)]
enum Decoder {
    /// `logits = ELU(ELU(x1) l2) l3 (+ cat(h, s) skip)`; `skip: [Hd + S, O]`, its `h` rows
    /// first.
    Mlp {
        l2: Layer,
        l3: Layer,
        skip: Option<Layer>,
    },
    /// `x1` (no activation; columns permuted to HWC) -> two transposed convolutions (ELU) -> the
    /// last one (CHW logits).
    Conv { deconvs: Box<[ConvT; 3]> },
}

/// Column offsets of the fused after-step heads `prior1 | dec1 | reward1 | post1`.
#[derive(Debug, Clone, Copy)]
struct Heads {
    /// Start of `dec1` (= Hh).
    dec: usize,
    /// Width of `dec1` (Hh for the MLP decoder, `64 (R/8)^2` for the conv decoder).
    dec_w: usize,
    /// Start of `reward1`.
    reward: usize,
    /// Start of `post1`.
    post: usize,
    /// Total width.
    width: usize,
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
    /// `[Hh]` the `img_in` row of the map's change (`model.change_input`).
    change_w: Option<Vec<f32>>,
    /// `[Hh + Hd, 3Hd]` GRU projection over `cat(x, h)`.
    gru_w: Vec<f32>,
    ln_gamma: Vec<f32>,
    ln_beta: Option<Vec<f32>>,
    ln_eps: f32,
    heads: Heads,
    /// `[Hd, width]`: the `h` rows of `prior1 | dec1 | reward1 | post1`.
    heads_w: Vec<f32>,
    /// `[width]` their biases.
    heads_b: Vec<f32>,
    /// How many leading columns of the heads the `h` product computes: all but `reward1` where
    /// the category is read off the planes (`model.plane_reward`: nothing reads it) and
    /// `post1` where its `h` rows are all zero (`model.posterior_without_h`: its columns are
    /// the bias alone).
    heads_h_cols: usize,
    /// `[S, dec_w + Hh]`: the latent rows of `dec1 | reward1`.
    heads_s: Vec<f32>,
    /// `[E, Hh]`: the embedding rows of `post1`.
    post1_e: Vec<f32>,
    prior2: Layer,
    /// `[Hd, S]` skip from `h` to the prior logits (`model.skips`).
    prior_skip: Option<Layer>,
    /// `[S]` sticky-prior weights (`model.prior_copy`).
    prior_copy: Option<Vec<f32>>,
    /// `[Hd, M]` keep-gate logits of the map variables (`model.map_keep`).
    keep_gate: Option<Layer>,
    /// `[M*K]` the map variables' new-map prior probabilities, `softmax_K(b_prior2 +
    /// b_prior_skip)` over their columns (`model.map_prior_bias`: the weights into those
    /// columns are zero, so the logits do not depend on `h`), computed once.
    map_prior: Option<Vec<f32>>,
    /// `[T, M*K]` the map variables' posterior logits from the first `T = (C-1)*H*W`
    /// observation values (`model.map_vars`).
    post_map: Option<Layer>,
    /// `[H*W, (V-M)*K]` the other variables' posterior logits from the last plane alone
    /// (`model.agent_plane_posterior`): with it the posterior needs no encoder.
    post_agent: Option<Layer>,
    /// `[M*K, T]` the first `T` decoder logits from the map variables (`model.map_decoder`).
    dec_map: Option<Layer>,
    post2: Layer,
    /// `[E, S]` skip from the embedding to the posterior logits (`model.skips`).
    post_skip: Option<Layer>,
    reward2: Layer,
    /// The reward category is read off the decoder's logits, not `reward1 | reward2`
    /// (`model.plane_reward`).
    plane_reward: bool,
    /// Imagined steps take the prior's mode of every variable (`model.imagine_modes`).
    imagine_modes: bool,
    /// Filtering takes every variable's posterior mode (`model.posterior_modes`).
    posterior_modes: bool,
    /// The image likelihood's fixed standard deviation (`model.image_gaussian_sd`).
    image_sd: Option<f32>,
    /// Imagined steps continue from the posterior's modes of their re-encoded decoded
    /// observation (`model.imagine_reencode`).
    imagine_reencode: bool,
    encoder: Encoder,
    decoder: Decoder,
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
    /// `[N, width]` first layers of prior, decoder, reward and posterior.
    heads: Vec<f32>,
    /// `[N, Hh]` second decoder layer, then first encoder layer (MLP).
    tmp: Vec<f32>,
    /// `[N, E]` embedding of the imagined observation.
    emb: Vec<f32>,
    /// `[N, M*He]` members' second layers.
    ens2: Vec<f32>,
    /// Conv activations (two ping-pong images per rollout) and the patch/column matrix.
    img_a: Vec<f32>,
    img_b: Vec<f32>,
    cols: Vec<f32>,
    /// `[N, O]` standardised observation and `[N, O + c2]` dense-encoder input (MLP encoder
    /// with standardisation or local front-end).
    norm_obs: Vec<f32>,
    enc_in: Vec<f32>,
    /// `[N, M]` keep gates of the map variables (`model.map_keep`).
    gate: Vec<f32>,
    /// `[N, E]` the tile planes' share of the encoder's skip on imagined observations
    /// ([`FastModel::encode_imagined`]).
    enc_skip: Vec<f32>,
    /// The imagined map codes of these rollouts met so far, decoded and re-encoded once each.
    memo: MapMemo,
    /// `[N]` each rollout's entry of `memo` at the last imagined step.
    memo_row: Vec<usize>,
}

/// Most distinct imagined map codes one set of rollouts memoises; rollouts with further codes
/// are decoded and re-encoded on their own (the same values, not kept). Tests hold 3, so that
/// they meet both cases.
const MAP_MEMO_ENTRIES: usize = if cfg!(test) { 3 } else { 64 };

/// The map part of imagined steps, memoised by the map variables' classes. With
/// `model.map_decoder` these are functions of the `M` classes alone:
/// - the tile logits `T = b + sum_{v < M} dec_map[v*K + s_v]`;
/// - the map variables' posterior probabilities `softmax_K(b + sigmoid(T) @ post_map)`
///   (`model.map_vars`);
/// - the map variables' share of every product of a one-hot latent input: the sums
///   `sum_{v < M} W[v*K + s_v]` of the rows of the pre-step block, of the decoder and reward
///   heads' latent rows and of the decoder's skip;
/// - the tile planes' share of the dense encoder's first layer and skip on the re-encoded
///   observation (without local detectors), and each cell's tile category probabilities
///   (`model.plane_reward`).
///
/// An imagined map rarely changes (the keep gate's mode is the kept class), so each distinct
/// code is computed once per decision, not once per rollout and step. Each value is computed
/// by one function of the code, the same where the memo is full (then for the rollout alone),
/// so the values are the same whichever rollouts (and so whichever thread's block) meet a code
/// first.
#[derive(Debug, Clone, Default)]
struct MapMemo {
    entries: Vec<MapEntry>,
}

/// One memoised map code; each value is computed the first time a step needs it.
#[derive(Debug, Clone, Default)]
struct MapEntry {
    /// `[M]` the map variables' classes.
    key: Vec<u16>,
    /// `[T]` tile logits.
    tiles: Option<Vec<f32>>,
    /// `[M*K]` the map variables' posterior probabilities.
    post: Option<Vec<f32>>,
    /// `[Hh + M*He]` the map variables' rows of the pre-step block, summed.
    pre: Option<Vec<f32>>,
    /// `[dec_w + Hh]` the map variables' latent rows of `dec1 | reward1`, summed.
    heads: Option<Vec<f32>>,
    /// `[O - T]` the map variables' rows of the decoder's skip (its columns after the tiles),
    /// summed.
    skip: Option<Vec<f32>>,
    /// `[Hh + E]` the tile planes' share of the dense encoder's first layer and of its skip
    /// ([`enc_of`]).
    enc: Option<Vec<f32>>,
    /// `[P*C]` each cell's tile category probabilities ([`tile_probs`], `model.plane_reward`).
    tile_probs: Option<Vec<f32>>,
}

/// No memo entry: the rollout's code was met after the memo was full.
const NO_ENTRY: usize = usize::MAX;

impl MapMemo {
    /// The entry of `key`, trying `hint` (the rollout's entry at the previous step) first;
    /// `None` if absent.
    fn find(&self, key: &[u16], hint: usize) -> Option<usize> {
        if self.entries.get(hint).is_some_and(|e| e.key == key) {
            return Some(hint);
        }
        self.entries.iter().rposition(|e| e.key == key)
    }

    /// The entry of `key` (found as [`Self::find`], else added with nothing computed yet), or
    /// [`NO_ENTRY`] where the memo is full.
    fn slot(&mut self, key: &[u16], hint: usize) -> usize {
        if let Some(e) = self.find(key, hint) {
            return e;
        }
        if self.entries.len() >= MAP_MEMO_ENTRIES {
            return NO_ENTRY;
        }
        self.entries.push(MapEntry {
            key: key.to_vec(),
            ..MapEntry::default()
        });
        self.entries.len() - 1
    }

    /// `probs = softmax_K(b + sigmoid(tiles) @ W)` for `post_map` (`W: [T, M*K]`), one row,
    /// summed over the tiles in order with the scalar sigmoid, so the result depends on
    /// `tiles` alone.
    fn post_of(pm: &Layer, tiles: &[f32], k: usize) -> Vec<f32> {
        let mut out = pm.b.clone();
        for (&t, w) in tiles.iter().zip(pm.w.chunks_exact(pm.d_out)) {
            let x = super::kernels::sigmoid(t);
            out.iter_mut().zip(w).for_each(|(o, &w)| *o += x * w);
        }
        softmax_groups_inplace(&mut out, k);
        out
    }
}

/// The map variables' share of a one-hot product, one row: `sum_{v < M} w[(v*K + key_v) *
/// w_rs + c ..][..d]` (`key: [M]`, classes clamped to `K - 1`), summed from zero in variable
/// order, so the result depends on `key` alone.
fn map_rows_sum(w: &[f32], w_rs: usize, c: usize, d: usize, key: &[u16], k: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; d];
    for (j, &cls) in key.iter().enumerate() {
        let at = (j * k + (cls as usize).min(k - 1)) * w_rs + c;
        out.iter_mut()
            .zip(&w[at..at + d])
            .for_each(|(o, w)| *o += w);
    }
    out
}

/// `field` of memo entry `row`, computed by `make` the first time; where the rollout has no
/// entry ([`NO_ENTRY`]), `make`'s value for it alone, kept in `tmp`.
fn memo_value<'a>(
    memo: &'a mut MapMemo,
    row: usize,
    field: fn(&mut MapEntry) -> &mut Option<Vec<f32>>,
    tmp: &'a mut Vec<f32>,
    make: impl FnOnce() -> Vec<f32>,
) -> &'a [f32] {
    match memo.entries.get_mut(row) {
        Some(e) => field(e).get_or_insert_with(make),
        None => {
            *tmp = make();
            tmp
        }
    }
}

/// Which columns of a one-hot product [`gather_add_memo`] adds: `w: [V*K, w_rs]`, the memo
/// field `field` holding the map variables' sum of columns `c .. c + full`, of which the
/// `d` columns from `c + lo` on are added.
struct MemoCols<'a> {
    w: &'a [f32],
    w_rs: usize,
    c: usize,
    full: usize,
    lo: usize,
    d: usize,
    field: fn(&mut MapEntry) -> &mut Option<Vec<f32>>,
}

/// `dst[i, :d] += sum_v w[v*K + s_iv, c + lo ..][..d]` for the `n` rows of `dst` (row stride
/// `dst_rs`) and `s: [n*V]`: the first `M` variables' share from each row's memo entry
/// (`memo_row`; [`map_rows_sum`], computed for the row alone where it has none), the others
/// gathered.
#[allow(clippy::too_many_arguments)]
fn gather_add_memo(
    memo: &mut MapMemo,
    memo_row: &[usize],
    cols: &MemoCols<'_>,
    dst: &mut [f32],
    dst_rs: usize,
    s: &[u16],
    (v, k, m): (usize, usize, usize),
    n: usize,
) {
    let MemoCols {
        w,
        w_rs,
        c,
        full,
        lo,
        d,
        field,
    } = *cols;
    let agent_w = &w[m * k * w_rs + c + lo..];
    let mut tmp = Vec::new();
    let rows = dst.chunks_mut(dst_rs).zip(s.chunks_exact(v));
    for (i, (row, s_row)) in rows.enumerate().take(n) {
        let (key, rest) = s_row.split_at(m);
        let sum = memo_value(memo, memo_row[i], field, &mut tmp, || {
            map_rows_sum(w, w_rs, c, full, key, k)
        });
        row[..d]
            .iter_mut()
            .zip(&sum[lo..lo + d])
            .for_each(|(x, &y)| *x += y);
        gather_add(row, dst_rs, rest, v - m, k, agent_w, w_rs, d);
    }
}

/// `model.map_decoder`, one row: `dst = b + sum_{v < M} w[v*K + key_v]` (`dst: [T]`, the
/// tile planes' logits; `key: [M]` the map variables' classes, clamped to `K - 1`), summed in
/// variable order.
fn tile_logits(dm: &Layer, key: &[u16], k: usize, dst: &mut [f32]) {
    let tiles = dm.d_out;
    dst.copy_from_slice(&dm.b);
    for (j, &cls) in key.iter().enumerate() {
        let at = (j * k + (cls as usize).min(k - 1)) * tiles;
        dst.iter_mut()
            .zip(&dm.w[at..at + tiles])
            .for_each(|(d, w)| *d += w);
    }
}

/// [`tile_logits`] into a new vector.
fn tile_logits_of(dm: &Layer, key: &[u16], k: usize) -> Vec<f32> {
    let mut t = vec![0.0; dm.d_out];
    tile_logits(dm, key, k, &mut t);
    t
}

/// The map part of the dense encoder's first layer and of its skip, one row: `cat(b1 + x'
/// W1[:T], b_skip + x' skip[:T])` (`[Hh + E]`, `E = 0` without a skip), `x'_j =
/// (sigmoid(tiles_j) - shift_c) * scale_c` with `c = j / per` (the scalar sigmoid; no
/// standardisation without `norm`), summed over the tiles in order, so the result depends on
/// `tiles` alone.
fn enc_of(
    l1: &Layer,
    skip: Option<&Layer>,
    norm: Option<&(Vec<f32>, Vec<f32>)>,
    tiles: &[f32],
    per: usize,
) -> Vec<f32> {
    let hid = l1.d_out;
    let mut out = l1.b.clone();
    if let Some(sk) = skip {
        out.extend_from_slice(&sk.b);
    }
    let (a, b) = out.split_at_mut(hid);
    for (j, &t) in tiles.iter().enumerate() {
        let mut x = super::kernels::sigmoid(t);
        if let Some((shift, scale)) = norm {
            let c = j / per.max(1);
            x = (x - shift[c]) * scale[c];
        }
        let w1 = &l1.w[j * hid..(j + 1) * hid];
        a.iter_mut().zip(w1).for_each(|(o, &w)| *o += x * w);
        if let Some(sk) = skip {
            let e = sk.d_out;
            b.iter_mut()
                .zip(&sk.w[j * e..(j + 1) * e])
                .for_each(|(o, &w)| *o += x * w);
        }
    }
    out
}

/// `model.plane_reward`, the tiles' part of [`reward_of_tiles`]: the tile logits `[C*P]` (C
/// planes of P cells) -> each cell's category probabilities `softmax_c(t_i)`, `[P*C]`
/// cell-major. A function of the tile logits alone (memoised per map code).
fn tile_probs(tiles: &[f32], c: usize) -> Vec<f32> {
    let p = tiles.len() / c.max(1);
    let mut out = vec![0.0f32; p * c];
    for (i, cell) in out.chunks_exact_mut(c).enumerate() {
        for (j, t) in cell.iter_mut().enumerate() {
            *t = tiles[j * p + i];
        }
    }
    softmax_groups_inplace(&mut out, c);
    out
}

/// `model.plane_reward`: the category probabilities of the tile under the agent `[C]`,
/// `p(c) = sum_i softmax_i(a)_i softmax_c(t_i)_c` (`agent: [P]` the agent plane's logits,
/// `probs: [P*C]` the cells' [`tile_probs`]), as burn's `Rssm::reward_of_planes` (in log space
/// there).
fn reward_of_tiles(agent: &[f32], probs: &[f32], out: &mut [f32]) {
    let c = out.len();
    let top = agent.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
    out.fill(0.0);
    let mut z = 0.0f32;
    for (&a, cell) in agent.iter().zip(probs.chunks_exact(c.max(1))) {
        let wa = (a - top).exp();
        z += wa;
        out.iter_mut().zip(cell).for_each(|(o, &t)| *o += wa * t);
    }
    out.iter_mut().for_each(|o| *o /= z);
}

fn shape_err(layer: &str, expected: usize, got: usize) -> FastError {
    FastError::Shape {
        layer: layer.to_string(),
        expected,
        got,
    }
}

/// Output side of a convolution: `(h + 2p - k) / s + 1`.
fn conv_out(h: usize, k: usize, s: usize, p: usize) -> Option<usize> {
    (h + 2 * p).checked_sub(k).map(|x| x / s.max(1) + 1)
}

/// Output side of a transposed convolution: `(h - 1) s - 2p + k + p_out`.
fn deconv_out(h: usize, k: usize, s: usize, p: usize, p_out: usize) -> Option<usize> {
    ((h.max(1) - 1) * s + k + p_out).checked_sub(2 * p)
}

/// The geometry of a convolution with burn weight `[c_out, c_in, kh, kw]` on `[c, h, w]` input.
fn conv_geom(
    name: &str,
    cw: &ConvWeights,
    c: usize,
    h: usize,
    w: usize,
) -> Result<Geom, FastError> {
    let [c_out, c_in, kh, kw] = cw.shape;
    if c_in != c {
        return Err(shape_err(&format!("{name} input channels"), c, c_in));
    }
    let bad = || FastError::Unsupported(format!("{name}: kernel larger than its padded input"));
    Ok(Geom {
        c_in,
        c_out,
        h_in: h,
        w_in: w,
        h_out: conv_out(h, kh, cw.stride[0], cw.padding[0]).ok_or_else(bad)?,
        w_out: conv_out(w, kw, cw.stride[1], cw.padding[1]).ok_or_else(bad)?,
        kh,
        kw,
        stride: cw.stride,
        pad: cw.padding,
    })
}

/// The geometry of a transposed convolution with burn weight `[c_in, c_out, kh, kw]`.
fn deconv_geom(
    name: &str,
    cw: &ConvWeights,
    c: usize,
    h: usize,
    w: usize,
) -> Result<Geom, FastError> {
    let [c_in, c_out, kh, kw] = cw.shape;
    if c_in != c {
        return Err(shape_err(&format!("{name} input channels"), c, c_in));
    }
    let bad = || FastError::Unsupported(format!("{name}: padding larger than its output"));
    Ok(Geom {
        c_in,
        c_out,
        h_in: h,
        w_in: w,
        h_out: deconv_out(h, kh, cw.stride[0], cw.padding[0], cw.padding_out[0]).ok_or_else(bad)?,
        w_out: deconv_out(w, kw, cw.stride[1], cw.padding[1], cw.padding_out[1]).ok_or_else(bad)?,
        kh,
        kw,
        stride: cw.stride,
        pad: cw.padding,
    })
}

fn pack_conv(name: &str, cw: &ConvWeights, g: Geom) -> Result<Conv, FastError> {
    Conv::new(g, &cw.weight, cw.bias.as_deref()).ok_or_else(|| {
        shape_err(
            &format!("{name}.weight"),
            g.c_out * g.c_in * g.kh * g.kw,
            cw.weight.len(),
        )
    })
}

fn pack_deconv(name: &str, cw: &ConvWeights, g: Geom) -> Result<ConvT, FastError> {
    ConvT::new(g, &cw.weight, cw.bias.as_deref()).ok_or_else(|| {
        shape_err(
            &format!("{name}.weight"),
            g.c_out * g.c_in * g.kh * g.kw,
            cw.weight.len(),
        )
    })
}

/// `perm[j_hwc] = j_chw` for a `[c, h, w]` image flattened channels-first vs channels-last.
fn chw_to_hwc(c: usize, h: usize, w: usize) -> Vec<usize> {
    let mut perm = vec![0; c * h * w];
    for ch in 0..c {
        for p in 0..h * w {
            perm[p * c + ch] = ch * h * w + p;
        }
    }
    perm
}

/// Checks the shapes of every layer outside the encoder and decoder (observation shape, image
/// input, GRU and its norm, prior, posterior and reward heads, ensemble members) and returns the
/// hidden sizes `(Hh, He)` read from the weights.
fn check_core(w: &RssmWeights, dims: &Dims) -> Result<(usize, usize), FastError> {
    let (hd, o, a, c, m, e) = (
        dims.deter,
        dims.obs_len,
        dims.num_actions,
        dims.reward_cats,
        dims.ensemble,
        dims.embed,
    );
    let s = dims.latent_vars * dims.latent_classes;
    let hid = w.prior1.d_out;
    let ens_hid = w.ensemble.first().map_or(0, |mw| mw.l1.d_out);
    let [oc, oh, ow] = w.obs_shape;
    if oc * oh * ow != o {
        return Err(shape_err("obs_shape", o, oc * oh * ow));
    }
    // With `model.change_input` the image input has one more row, the map's change.
    let change_rows = usize::from(w.img_in.d_in == s + a + 1 && w.keep_gate.is_some());
    w.img_in.check("img_in", s + a + change_rows, hid)?;
    w.gru.check("gru.lin", hid + hd, 3 * hd)?;
    if w.gru_norm_gamma.len() != 3 * hd {
        return Err(shape_err("gru.norm.gamma", 3 * hd, w.gru_norm_gamma.len()));
    }
    if let Some(b) = &w.gru_norm_beta
        && b.len() != 3 * hd
    {
        return Err(shape_err("gru.norm.beta", 3 * hd, b.len()));
    }
    w.prior1.check("prior1", hd, hid)?;
    w.prior2.check("prior2", hid, s)?;
    w.post1.check("post1", hd + e, hid)?;
    w.post2.check("post2", hid, s)?;
    w.reward1.check("reward1", hd + s, hid)?;
    w.reward2.check("reward2", hid, c)?;
    if w.ensemble.len() != m {
        return Err(shape_err("ensemble", m, w.ensemble.len()));
    }
    for (i, mw) in w.ensemble.iter().enumerate() {
        mw.l1
            .check(&format!("ensemble.{i}.l1"), hd + s + a, ens_hid)?;
        mw.l2.check(&format!("ensemble.{i}.l2"), ens_hid, ens_hid)?;
        mw.out.check(&format!("ensemble.{i}.out"), ens_hid, e)?;
    }
    Ok((hid, ens_hid))
}

/// Packs the observation encoder for `[C, H, W]` observations (`obs_shape`), `Hh = hid`.
fn pack_encoder(
    enc: &EncoderWeights,
    obs_shape: [usize; 3],
    dims: &Dims,
    hid: usize,
) -> Result<Encoder, FastError> {
    let (o, e) = (dims.obs_len, dims.embed);
    let [oc, oh, ow] = obs_shape;
    match enc {
        EncoderWeights::Mlp {
            l1,
            l2,
            norm,
            local,
            skip,
        } => {
            if let Some((shift, scale)) = norm
                && (shift.len() != oc || scale.len() != oc)
            {
                return Err(shape_err("enc_mlp.norm", oc, shift.len().min(scale.len())));
            }
            let local = match local {
                Some(lc) => {
                    let g1 = conv_geom("enc_mlp.local.c1", &lc[0], oc, oh, ow)?;
                    let g2 = conv_geom("enc_mlp.local.c2", &lc[1], g1.c_out, g1.h_out, g1.w_out)?;
                    Some(Box::new([
                        pack_conv("enc_mlp.local.c1", &lc[0], g1)?,
                        pack_conv("enc_mlp.local.c2", &lc[1], g2)?,
                    ]))
                }
                None => None,
            };
            let feats = local.as_ref().map_or(0, |lc| lc[1].g.c_out);
            l1.check("enc_mlp.l1", o + feats, hid)?;
            l2.check("enc_mlp.l2", hid, e)?;
            if let Some(sk) = skip {
                sk.check("enc_mlp.skip", o + feats, e)?;
            }
            Ok(Encoder::Mlp {
                l1: Layer::from(l1),
                l2: Layer::from(l2),
                norm: norm.clone(),
                local,
                skip: skip.as_ref().map(Layer::from),
            })
        }
        EncoderWeights::Conv { convs, out } => {
            let g1 = conv_geom("enc_conv.c1", &convs[0], oc, oh, ow)?;
            let g2 = conv_geom("enc_conv.c2", &convs[1], g1.c_out, g1.h_out, g1.w_out)?;
            let g3 = conv_geom("enc_conv.c3", &convs[2], g2.c_out, g2.h_out, g2.w_out)?;
            out.check("enc_conv.out", g3.out_len(), e)?;
            // Rows of `out` from channels-first to channels-last flattening.
            let perm = chw_to_hwc(g3.c_out, g3.h_out, g3.w_out);
            let mut packed = Layer::from(out);
            for (j, &src) in perm.iter().enumerate() {
                packed.w[j * e..(j + 1) * e].copy_from_slice(out.rows(src, src + 1));
            }
            Ok(Encoder::Conv {
                convs: Box::new([
                    pack_conv("enc_conv.c1", &convs[0], g1)?,
                    pack_conv("enc_conv.c2", &convs[1], g2)?,
                    pack_conv("enc_conv.c3", &convs[2], g3)?,
                ]),
                out: packed,
            })
        }
    }
}

/// Packs the observation decoder after its first layer, and returns that first layer (fused
/// into the heads) with the permutation of its columns (identity for the MLP decoder,
/// channels-first to channels-last for the conv one).
fn pack_decoder<'w>(
    w: &'w RssmWeights,
    dims: &Dims,
    hid: usize,
) -> Result<(&'w DenseWeights, Vec<usize>, Decoder), FastError> {
    let (hd, o) = (dims.deter, dims.obs_len);
    let s = dims.latent_vars * dims.latent_classes;
    match &w.decoder {
        DecoderWeights::Mlp { l1, l2, out, skip } => {
            l1.check("dec_mlp.l1", hd + s, hid)?;
            l2.check("dec_mlp.l2", hid, hid)?;
            out.check("dec_mlp.out", hid, o)?;
            if let Some(sk) = skip {
                sk.check("dec_mlp.skip", hd + s, o)?;
            }
            let perm: Vec<usize> = (0..hid).collect();
            Ok((
                l1,
                perm,
                Decoder::Mlp {
                    l2: Layer::from(l2),
                    l3: Layer::from(out),
                    skip: skip.as_ref().map(Layer::from),
                },
            ))
        }
        DecoderWeights::Conv { lin, deconvs } => {
            let c0 = deconvs[0].shape[0];
            let side = ((lin.d_out / c0.max(1)) as f64).sqrt().round() as usize;
            lin.check("dec_conv.lin", hd + s, c0 * side * side)?;
            let g1 = deconv_geom("dec_conv.d1", &deconvs[0], c0, side, side)?;
            let g2 = deconv_geom("dec_conv.d2", &deconvs[1], g1.c_out, g1.h_out, g1.w_out)?;
            let g3 = deconv_geom("dec_conv.d3", &deconvs[2], g2.c_out, g2.h_out, g2.w_out)?;
            if [g3.c_out, g3.h_out, g3.w_out] != w.obs_shape {
                return Err(FastError::Mismatch {
                    model: format!("decoder output {:?}", [g3.c_out, g3.h_out, g3.w_out]),
                    expected: format!("observation {:?}", w.obs_shape),
                });
            }
            let decoder = Decoder::Conv {
                deconvs: Box::new([
                    pack_deconv("dec_conv.d1", &deconvs[0], g1)?,
                    pack_deconv("dec_conv.d2", &deconvs[1], g2)?,
                    pack_deconv("dec_conv.d3", &deconvs[2], g3)?,
                ]),
            };
            Ok((lin, chw_to_hwc(c0, side, side), decoder))
        }
    }
}

/// The fused pre-step block `(pre_w [S + A, Hh + M*He], pre_b [Hh + M*He], ens1_h [Hd, M*He])`:
/// columns `img_in | ens_1[0] | ...` over the latent then action rows, their biases, and the `h`
/// rows of every member's first layer.
fn pack_pre_step(
    w: &RssmWeights,
    dims: &Dims,
    hid: usize,
    ens_hid: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (hd, a, m) = (dims.deter, dims.num_actions, dims.ensemble);
    let s = dims.latent_vars * dims.latent_classes;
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
    (pre_w, pre_b, ens1_h)
}

/// The fused after-step heads `(heads_w [Hd, width], heads_b [width], heads_s [S, dec_w + Hh])`:
/// the `h` rows of `prior1 | dec1 | reward1 | post1`, their biases, and the latent rows of
/// `dec1 | reward1`; `dec1`'s columns are reordered by `dec_perm`.
fn pack_heads(
    w: &RssmWeights,
    dims: &Dims,
    heads: Heads,
    dec1: &DenseWeights,
    dec_perm: &[usize],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let hd = dims.deter;
    let s = dims.latent_vars * dims.latent_classes;
    let (hid, dec_w) = (heads.dec, heads.dec_w);
    // After-step heads: h rows of prior1 | dec1 | reward1 | post1, latent rows of
    // dec1 | reward1.
    let wh = heads.width;
    let permuted = |row: &[f32], dst: &mut [f32]| {
        for (d, &src) in dst.iter_mut().zip(dec_perm) {
            *d = row[src];
        }
    };
    let mut heads_w = vec![0.0; hd * wh];
    for r in 0..hd {
        let row = &mut heads_w[r * wh..(r + 1) * wh];
        row[..hid].copy_from_slice(w.prior1.rows(r, r + 1));
        permuted(dec1.rows(r, r + 1), &mut row[heads.dec..heads.reward]);
        row[heads.reward..heads.post].copy_from_slice(w.reward1.rows(r, r + 1));
        row[heads.post..].copy_from_slice(w.post1.rows(r, r + 1));
    }
    let mut heads_b = w.prior1.bias();
    let mut db = vec![0.0; dec_w];
    permuted(&dec1.bias(), &mut db);
    heads_b.extend(db);
    heads_b.extend(w.reward1.bias());
    heads_b.extend(w.post1.bias());
    let ws = dec_w + hid;
    let mut heads_s = vec![0.0; s * ws];
    for r in 0..s {
        let row = &mut heads_s[r * ws..(r + 1) * ws];
        permuted(dec1.rows(hd + r, hd + r + 1), &mut row[..dec_w]);
        row[dec_w..].copy_from_slice(w.reward1.rows(hd + r, hd + r + 1));
    }
    (heads_w, heads_b, heads_s)
}

impl FastModel {
    /// Packs `w` for `dims`, checking every shape.
    pub fn new(w: &RssmWeights, dims: Dims) -> Result<Self, FastError> {
        let (hd, e) = (dims.deter, dims.embed);
        let (hid, ens_hid) = check_core(w, &dims)?;
        let encoder = pack_encoder(&w.encoder, w.obs_shape, &dims, hid)?;
        // The decoder's first layer (fused into the heads), with its columns permuted for conv.
        let (dec1, dec_perm, decoder) = pack_decoder(w, &dims, hid)?;
        let dec_w = dec1.d_out;
        let heads = Heads {
            dec: hid,
            dec_w,
            reward: hid + dec_w,
            post: 2 * hid + dec_w,
            width: 3 * hid + dec_w,
        };
        let (pre_w, pre_b, ens1_h) = pack_pre_step(w, &dims, hid, ens_hid);
        let (heads_w, heads_b, heads_s) = pack_heads(w, &dims, heads, dec1, &dec_perm);
        let post_h_zero = (0..hd).all(|r| w.post1.rows(r, r + 1).iter().all(|&x| x == 0.0));
        let heads_h_cols = match (post_h_zero, w.plane_reward) {
            (true, true) => heads.reward,
            (true, false) => heads.post,
            (false, _) => heads.width,
        };
        if let Some(ps) = &w.post_skip {
            ps.check("post_skip", e, dims.stoch())?;
        }
        if let Some(ps) = &w.prior_skip {
            ps.check("prior_skip", hd, dims.stoch())?;
        }
        if let Some(c) = &w.prior_copy
            && c.len() != dims.stoch()
        {
            return Err(FastError::Shape {
                layer: "prior_copy".into(),
                expected: dims.stoch(),
                got: c.len(),
            });
        }
        // The map part: T tile values (every plane but the last), M map variables.
        let [_, oh, ow] = w.obs_shape;
        let tiles = dims.obs_len.saturating_sub(oh * ow);
        let k = dims.latent_classes;
        let map_vars = |layer: &str, cols: usize| {
            if cols.is_multiple_of(k) && cols / k >= 1 && cols / k <= dims.latent_vars {
                Ok(cols / k)
            } else {
                Err(FastError::Shape {
                    layer: layer.into(),
                    expected: dims.stoch(),
                    got: cols,
                })
            }
        };
        if let Some(pm) = &w.post_map {
            let m = map_vars("post_map.d_out", pm.d_out)?;
            pm.check("post_map", tiles, m * k)?;
            if let Some(pa) = &w.post_agent {
                pa.check("post_agent", oh * ow, (dims.latent_vars - m) * k)?;
            }
        }
        if let Some(dm) = &w.dec_map {
            let m = map_vars("dec_map.d_in", dm.d_in)?;
            dm.check("dec_map", m * k, tiles)?;
        }
        if let Some(g) = &w.keep_gate {
            let m = map_vars("keep_gate.d_out", g.d_out * k)?;
            g.check("keep_gate", hd, m)?;
        }
        // map_prior = softmax_K(b_prior2[..M*K] + b_prior_skip[..M*K]) (`model.map_prior_bias`).
        let map_prior = match (&w.keep_gate, w.map_prior_bias) {
            (Some(g), true) => {
                if w.prior_copy.is_some() {
                    return Err(FastError::Unsupported(
                        "map_prior_bias with prior_copy".to_string(),
                    ));
                }
                let mk = g.d_out * k;
                let mut p = vec![0.0f32; mk];
                let biases = [Some(&w.prior2), w.prior_skip.as_ref()];
                for b in biases.into_iter().flatten().filter_map(|l| l.b.as_deref()) {
                    p.iter_mut().zip(&b[..mk]).for_each(|(x, b)| *x += b);
                }
                softmax_groups_inplace(&mut p, k);
                Some(p)
            }
            (None, true) => {
                return Err(FastError::Unsupported(
                    "map_prior_bias without the keep gate (model.map_keep)".to_string(),
                ));
            }
            (_, false) => None,
        };
        if w.plane_reward
            && (!matches!(decoder, Decoder::Mlp { .. }) || w.obs_shape[0] != dims.reward_cats + 1)
        {
            return Err(FastError::Unsupported(format!(
                "plane_reward needs the MLP decoder and {} tile planes plus the agent's, \
                 not {} planes",
                dims.reward_cats, w.obs_shape[0]
            )));
        }

        Ok(Self {
            dims,
            hid,
            ens_hid,
            threads: Threads::One,
            pre_w,
            pre_b,
            ens1_h,
            change_w: (w.img_in.d_in == dims.stoch() + dims.num_actions + 1).then(|| {
                let r = dims.stoch() + dims.num_actions;
                w.img_in.rows(r, r + 1).to_vec()
            }),
            gru_w: w.gru.w.clone(),
            ln_gamma: w.gru_norm_gamma.clone(),
            ln_beta: w.gru_norm_beta.clone(),
            ln_eps: w.gru_norm_eps,
            heads,
            heads_h_cols,
            heads_w,
            heads_b,
            heads_s,
            post1_e: w.post1.rows(hd, hd + e).to_vec(),
            prior2: Layer::from(&w.prior2),
            prior_skip: w.prior_skip.as_ref().map(Layer::from),
            prior_copy: w.prior_copy.clone(),
            keep_gate: w.keep_gate.as_ref().map(Layer::from),
            map_prior,
            post_map: w.post_map.as_ref().map(Layer::from),
            post_agent: w.post_agent.as_ref().map(Layer::from),
            dec_map: w.dec_map.as_ref().map(Layer::from),
            post2: Layer::from(&w.post2),
            post_skip: w.post_skip.as_ref().map(Layer::from),
            reward2: Layer::from(&w.reward2),
            plane_reward: w.plane_reward,
            imagine_modes: w.imagine_modes,
            posterior_modes: w.posterior_modes,
            image_sd: w.image_sd,
            imagine_reencode: w.imagine_reencode,
            encoder,
            decoder,
            ens2: w.ensemble.iter().map(|mw| Layer::from(&mw.l2)).collect(),
            ens3: w.ensemble.iter().map(|mw| Layer::from(&mw.out)).collect(),
        })
    }

    /// The fast model of a burn [`Rssm`], checking that the model was built for `cfg` and that
    /// its sizes are `dims`.
    pub fn from_rssm(m: &Rssm, cfg: &ModelConfig, dims: Dims) -> Result<Self, FastError> {
        let shape = m.shape();
        let built = (
            shape.latent_vars,
            shape.latent_classes,
            shape.deter,
            shape.hidden,
            shape.embed,
            shape.ensemble,
            shape.ensemble_hidden,
        );
        let want = (
            cfg.latent_vars,
            cfg.latent_classes,
            cfg.deter,
            cfg.hidden,
            cfg.embed,
            cfg.ensemble,
            cfg.ensemble_hidden,
        );
        if built != want {
            return Err(FastError::Mismatch {
                model: format!("{shape:?}"),
                expected: format!("{cfg:?}"),
            });
        }
        if Dims::of(&shape) != dims {
            return Err(FastError::Mismatch {
                model: format!("{:?}", Dims::of(&shape)),
                expected: format!("{dims:?}"),
            });
        }
        Self::new(&RssmWeights::from_rssm(m)?, dims)
    }

    /// How many leading variables take their mode instead of a draw: the map variables
    /// with the keep gate (`model.map_keep`), as burn's `Rssm::mode_vars`.
    fn mode_vars(&self) -> usize {
        self.keep_gate.as_ref().map_or(0, |g| g.d_out)
    }

    /// How many leading variables the filter sets to the posterior's mode: all of them with
    /// `model.posterior_modes`, else [`Self::mode_vars`] (as burn's
    /// `Rssm::posterior_mode_vars`).
    fn posterior_mode_vars(&self) -> usize {
        if self.posterior_modes {
            self.dims.latent_vars
        } else {
            self.mode_vars()
        }
    }

    /// How many leading variables an imagined step sets to the prior's mode: all of them with
    /// `model.imagine_modes`, else [`Self::mode_vars`] (as burn's `Rssm::imagined_mode_vars`).
    fn imagined_mode_vars(&self) -> usize {
        if self.imagine_modes {
            self.dims.latent_vars
        } else {
            self.mode_vars()
        }
    }

    /// How many leading variables make up the map code the memo is keyed by
    /// (`model.map_decoder`: [`MapMemo`]), or `None` without a map decoder (no memo).
    fn map_code_vars(&self) -> Option<usize> {
        self.dec_map
            .as_ref()
            .map(|dm| dm.d_in / self.dims.latent_classes.max(1))
    }

    /// Sets each rollout's memo entry `f.memo_row[i]` to that of its map code in `s: [n*V]`
    /// (added where new and the memo has room, else [`NO_ENTRY`]); nothing without a map
    /// decoder.
    fn memo_rows(&self, f: &mut FastScratch, n: usize, s: &[u16]) {
        let Some(m) = self.map_code_vars() else {
            return;
        };
        let v = self.dims.latent_vars;
        let FastScratch { memo, memo_row, .. } = f;
        for (hint, s_row) in memo_row.iter_mut().zip(s.chunks_exact(v)).take(n) {
            *hint = memo.slot(&s_row[..m], *hint);
        }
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

    /// The `(m, n, k)` shapes of the matrix products of one imagined step for `n` rollouts when
    /// the outputs `needs` are wanted (gathers not included; each product costs `2 m n k` flops).
    pub fn step_matmul_shapes(&self, n: usize, needs: Needs) -> Vec<(usize, usize, usize)> {
        let d = &self.dims;
        let (hid, he, hd) = (self.hid, self.ens_hid, d.deter);
        let needs = needs.computed(self.imagine_reencode);
        // Prior logits, without the map variables' with `model.map_prior_bias`.
        let prior_cols = d.stoch() - self.map_prior.as_ref().map_or(0, Vec::len);
        let mut v = vec![
            (n, d.ensemble * he, hd),   // ensemble first layers, h rows
            (n, 3 * hd, hid + hd),      // GRU
            (n, self.heads_h_cols, hd), // heads (the columns read)
            (n, prior_cols, hid),       // prior logits
        ];
        if self.prior_skip.is_some() {
            v.push((n, prior_cols, hd));
        }
        if let Some(g) = &self.keep_gate {
            v.push((n, g.d_out, hd));
        }
        let plane_reward = needs.reward && self.plane_reward;
        if needs.observation || needs.posterior || plane_reward {
            match &self.decoder {
                Decoder::Mlp { skip, .. } => {
                    // Without the tile columns the map decoder fills (a gather).
                    let o = d.obs_len - self.dec_map.as_ref().map_or(0, |dm| dm.d_out);
                    v.push((n, hid, hid));
                    v.push((n, o, hid));
                    if skip.is_some() {
                        v.push((n, o, hd)); // skip, h rows (latent rows: gathers)
                    }
                }
                Decoder::Conv { deconvs } => {
                    for ct in deconvs.iter() {
                        let g = ct.g;
                        v.push((n * g.h_in * g.w_in, g.kh * g.kw * g.c_out, g.c_in));
                    }
                }
            }
        }
        if needs.reward && !self.plane_reward {
            v.push((n, d.reward_cats, hid));
        }
        // The map variables' posterior logits of an imagined step are memoised per map code
        // with `model.map_decoder` (`MapMemo`): no product per step.
        let map_product = self.dec_map.is_none();
        if needs.posterior
            && let (Some(pm), Some(pa)) = (&self.post_map, &self.post_agent)
        {
            if map_product {
                v.push((n, pm.d_out, pm.d_in));
            }
            v.push((n, pa.d_out, pa.d_in));
        } else if needs.posterior {
            match &self.encoder {
                Encoder::Mlp {
                    l1, local, skip, ..
                } => {
                    for cv in local.iter().flat_map(|lc| lc.iter()) {
                        let g = cv.g;
                        v.push((n * g.h_out * g.w_out, g.c_out, g.kh * g.kw * g.c_in));
                    }
                    // Without local detectors the tile planes' share is memoised per map
                    // code (`encode_imagined`): the products read the other columns.
                    let memo_cols = match (&self.dec_map, local) {
                        (Some(dm), None) => dm.d_out,
                        _ => 0,
                    };
                    v.push((n, hid, l1.d_in - memo_cols));
                    v.push((n, d.embed, hid));
                    if skip.is_some() {
                        v.push((n, d.embed, l1.d_in - memo_cols));
                    }
                }
                Encoder::Conv { convs, out } => {
                    for cv in convs.iter() {
                        let g = cv.g;
                        v.push((n * g.h_out * g.w_out, g.c_out, g.kh * g.kw * g.c_in));
                    }
                    v.push((n, d.embed, out.d_in));
                }
            }
            // Posterior logits of the variables other than the map's (all without map_vars).
            let others = d.stoch() - self.post_map.as_ref().map_or(0, |pm| pm.d_out);
            v.push((n, hid, d.embed)); // post1, embedding rows
            v.push((n, others, hid)); // posterior logits
            if self.post_skip.is_some() {
                v.push((n, others, d.embed));
            }
            if let Some(pm) = self.post_map.as_ref().filter(|_| map_product) {
                v.push((n, pm.d_out, pm.d_in));
            }
        }
        for _ in 0..d.ensemble {
            v.push((n, he, he));
            v.push((n, d.embed, he));
        }
        v
    }

    /// Values per rollout of the conv ping-pong buffers and of the patch/column matrix.
    fn conv_sizes(&self) -> (usize, usize) {
        let (mut img, mut cols) = (0, 0);
        let enc_convs: &[Conv] = match &self.encoder {
            Encoder::Conv { convs, .. } => &convs[..],
            Encoder::Mlp {
                local: Some(lc), ..
            } => &lc[..],
            Encoder::Mlp { local: None, .. } => &[],
        };
        for cv in enc_convs {
            img = img.max(cv.g.out_len());
            cols = cols.max(cv.cols_len(1));
        }
        if let Decoder::Conv { deconvs } = &self.decoder {
            img = img.max(self.heads.dec_w);
            for ct in deconvs.iter() {
                img = img.max(ct.g.out_len());
                cols = cols.max(ct.cols_len(1));
            }
        }
        (img, cols)
    }

    fn scratch<'a>(&self, sc: &'a mut Scratch, n: usize) -> &'a mut FastScratch {
        let f = sc.fast.get_or_insert_with(Default::default);
        let wpre = self.hid + self.dims.ensemble * self.ens_hid;
        if f.n != n || f.pre.len() != n * wpre || f.heads.len() != n * self.heads.width {
            let d = &self.dims;
            let (img, cols) = self.conv_sizes();
            f.n = n;
            f.pre = vec![0.0; n * wpre];
            f.xh = vec![0.0; n * (self.hid + d.deter)];
            f.parts = vec![0.0; n * 3 * d.deter];
            f.heads = vec![0.0; n * self.heads.width];
            f.tmp = vec![0.0; n * self.hid];
            f.emb = vec![0.0; n * d.embed];
            f.ens2 = vec![0.0; n * d.ensemble * self.ens_hid];
            f.img_a = vec![0.0; n * img];
            f.img_b = vec![0.0; n * img];
            f.cols = vec![0.0; n * cols];
            if let Encoder::Mlp {
                l1, norm, local, ..
            } = &self.encoder
                && (norm.is_some() || local.is_some() || self.dec_map.is_some())
            {
                f.norm_obs = vec![0.0; n * d.obs_len];
                f.enc_in = vec![0.0; n * l1.d_in];
            }
            f.enc_skip = vec![0.0; n * d.embed];
            f.gate = vec![0.0; n * self.mode_vars()];
            f.memo = MapMemo::default();
            f.memo_row = vec![NO_ENTRY; n];
        }
        f
    }

    /// The pre-step block for `n` rollouts: `pre = ELU(b + gather(s) + row(a) [+ c w_c]
    /// [+ h @ ens1_h])`, `[n, Hh + M*He]`, the change term in the `img_in` columns only
    /// (`model.change_input`). `s: [n*V]`, `actions: [n]` (missing actions add nothing) and
    /// `change: [n]`, or `None` for zero vectors. With `imagined` (an imagined step, whose
    /// rollouts' memo entries `f.memo_row` names: [`Self::memo_rows`]) the map variables' rows
    /// come from the memo.
    #[allow(clippy::too_many_arguments)]
    fn pre_step(
        &self,
        f: &mut FastScratch,
        n: usize,
        h: &[f32],
        s: Option<&[u16]>,
        actions: Option<&[usize]>,
        change: Option<&[f32]>,
        ensemble: bool,
        imagined: bool,
    ) {
        let d = &self.dims;
        let (hid, hd, sdim) = (self.hid, d.deter, d.stoch());
        let wpre = hid + d.ensemble * self.ens_hid;
        let cols = if ensemble { wpre } else { hid };
        fill_rows(&mut f.pre, wpre, n, &self.pre_b[..cols]);
        match (s, self.map_code_vars().filter(|_| imagined)) {
            (Some(s), Some(m)) => {
                // pre += sum_{v < M} W[v*K + s_v] (memoised per map code) + sum_{v >= M} ...
                let cols = MemoCols {
                    w: &self.pre_w,
                    w_rs: wpre,
                    c: 0,
                    full: wpre,
                    lo: 0,
                    d: cols,
                    field: |e| &mut e.pre,
                };
                let vkm = (d.latent_vars, d.latent_classes, m);
                let (memo, rows) = (&mut f.memo, &f.memo_row);
                gather_add_memo(memo, rows, &cols, &mut f.pre, wpre, s, vkm, n);
            }
            (Some(s), None) => {
                let (v, k) = (d.latent_vars, d.latent_classes);
                gather_add(&mut f.pre, wpre, &s[..n * v], v, k, &self.pre_w, wpre, cols);
            }
            (None, _) => {}
        }
        if let Some(a) = actions {
            let a = &a[..n.min(a.len())];
            gather_rows_add(
                &mut f.pre,
                wpre,
                a,
                d.num_actions,
                &self.pre_w[sdim * wpre..],
                wpre,
                cols,
            );
        }
        if let (Some(w), Some(c)) = (&self.change_w, change) {
            for (row, &c) in f.pre.chunks_exact_mut(wpre).zip(&c[..n.min(c.len())]) {
                for (x, &w) in row[..hid].iter_mut().zip(w) {
                    *x += c * w;
                }
            }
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
        gru_gates(&f.parts[..n * 3 * hd], &mut h[..n * hd], hd);
    }

    /// `heads = b + h @ [prior1 | dec1 | reward1 | post1]_h`, `[n, width]`; then the prior:
    /// `prior_probs = softmax_K(ELU(heads[:, :Hh]) @ prior2 + b (+ h @ prior_skip + b_skip)
    /// (+ c ⊙ onehot(s_prev)))`, `[n, V*K]`; with the keep gate (`model.map_keep`) the first
    /// M variables' probabilities become `g ⊙ onehot(s_prev) + (1 - g) ⊙ p`, `g =
    /// sigmoid(h @ keep_gate + b)`. `s_prev: [n*V]` the classes fed into the step (`None`
    /// before the first: no sticky term, `g = 0`).
    fn heads_and_prior(
        &self,
        f: &mut FastScratch,
        n: usize,
        h: &[f32],
        s_prev: Option<&[u16]>,
        prior: &mut [f32],
    ) {
        let (hid, hd) = (self.hid, self.dims.deter);
        let wh = self.heads.width;
        fill_rows(&mut f.heads, wh, n, &self.heads_b);
        matmul(
            self.threads,
            n,
            self.heads_h_cols,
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
        // With `map_prior_bias` the map variables' columns (the first c0) are the constant
        // `map_prior`, so only the others are computed.
        let (sd, c0) = (
            self.dims.stoch(),
            self.map_prior.as_ref().map_or(0, Vec::len),
        );
        let t = self.threads;
        self.prior2
            .apply_from(c0, t, n, &f.heads, wh, prior, sd, false);
        if let Some(ps) = &self.prior_skip {
            ps.apply_from(c0, t, n, h, hd, prior, sd, true);
        }
        if let (Some(c), Some(s)) = (&self.prior_copy, s_prev) {
            // logits[i, v*K + s_iv] += c[v*K + s_iv].
            let (v, k) = (self.dims.latent_vars, self.dims.latent_classes);
            for (i, row) in s[..n * v].chunks_exact(v).enumerate() {
                for (j, &cls) in row.iter().enumerate() {
                    let at = j * k + cls as usize;
                    prior[i * v * k + at] += c[at];
                }
            }
        }
        match &self.map_prior {
            Some(mp) => {
                for row in prior[..n * sd].chunks_exact_mut(sd) {
                    row[..c0].copy_from_slice(mp);
                    softmax_groups_inplace(&mut row[c0..], self.dims.latent_classes);
                }
            }
            None => softmax_groups_inplace(&mut prior[..n * sd], self.dims.latent_classes),
        }
        if let (Some(gate), Some(s)) = (&self.keep_gate, s_prev) {
            let (v, k, m) = (self.dims.latent_vars, self.dims.latent_classes, gate.d_out);
            gate.forward(self.threads, n, h, hd, &mut f.gate, m);
            sigmoid(&mut f.gate[..n * m]);
            for i in 0..n {
                let (g_row, s_row) = (&f.gate[i * m..(i + 1) * m], &s[i * v..i * v + m]);
                let p_row = &mut prior[i * sd..i * sd + m * k];
                for ((probs, &g), &cls) in p_row.chunks_exact_mut(k).zip(g_row).zip(s_row) {
                    // p' = g onehot(s_prev) + (1 - g) p.
                    probs.iter_mut().for_each(|p| *p *= 1.0 - g);
                    probs[(cls as usize).min(k - 1)] += g;
                }
            }
        }
    }

    /// Decoder after its first layer (`heads[:, dec..]`, activated for the MLP decoder) ->
    /// Bernoulli means `obs: [n, O]` (CHW). `hs: [n, Hd]` and `s: [n*V]` are the decoder's
    /// input `cat(h, s)`, read by the skip connection only. With `reward` (`[n, C]`,
    /// `model.plane_reward`) the reward categories are read off the logits first
    /// ([`reward_of_tiles`]).
    fn decode(
        &self,
        f: &mut FastScratch,
        n: usize,
        hs: &[f32],
        s: &[u16],
        obs: &mut [f32],
        reward: Option<&mut [f32]>,
    ) {
        let (t, hid, o) = (self.threads, self.hid, self.dims.obs_len);
        let (wh, h) = (self.heads.width, self.heads);
        match &self.decoder {
            Decoder::Mlp { l2, l3, skip } => {
                l2.forward(t, n, &f.heads[h.dec..], wh, &mut f.tmp, hid);
                elu(&mut f.tmp[..n * hid]);
                // Columns from c0 on: the first c0 (the tiles, with the map decoder) are
                // dec_map's below, so the decoder does not compute them.
                let c0 = self.dec_map.as_ref().map_or(0, |dm| dm.d_out);
                let (out, w) = (&mut obs[c0..], o - c0);
                fill_rows(out, o, n, &l3.b[c0..]);
                matmul(t, n, w, hid, out, o, true, &f.tmp, hid, &l3.w[c0..], o);
                if let Some(sk) = skip {
                    // logits += b + h W_h + sum_v W_s[v*K + s_v].
                    let (hd, d) = (self.dims.deter, &self.dims);
                    add_rows(out, o, n, &sk.b[c0..]);
                    matmul(t, n, w, hd, out, o, true, hs, hd, &sk.w[c0..hd * o], o);
                    let (v, k, ws) = (d.latent_vars, d.latent_classes, &sk.w[hd * o..]);
                    match self.map_code_vars() {
                        Some(m) => {
                            // The map variables' rows summed once per map code (`MapMemo`).
                            let cols = MemoCols {
                                w: ws,
                                w_rs: o,
                                c: c0,
                                full: w,
                                lo: 0,
                                d: w,
                                field: |e| &mut e.skip,
                            };
                            let (memo, rows) = (&mut f.memo, &f.memo_row);
                            gather_add_memo(memo, rows, &cols, out, o, s, (v, k, m), n);
                        }
                        None => gather_add(out, o, &s[..n * v], v, k, &ws[c0..], o, w),
                    }
                }
            }
            Decoder::Conv { deconvs } => {
                let [d1, d2, d3] = &**deconvs;
                for i in 0..n {
                    let src = &f.heads[i * wh + h.dec..i * wh + h.dec + h.dec_w];
                    f.img_a[i * h.dec_w..(i + 1) * h.dec_w].copy_from_slice(src);
                }
                d1.forward(t, n, &f.img_a, &mut f.cols, Layout::Hwc, &mut f.img_b);
                elu(&mut f.img_b[..n * d1.g.out_len()]);
                d2.forward(t, n, &f.img_b, &mut f.cols, Layout::Hwc, &mut f.img_a);
                elu(&mut f.img_a[..n * d2.g.out_len()]);
                d3.forward(t, n, &f.img_a, &mut f.cols, Layout::Chw, obs);
            }
        }
        if let Some(dm) = &self.dec_map {
            // logits[:, :T] = b + sum_{v < M} dec_map[v*K + s_v] (`model.map_decoder`), once
            // per distinct map code (`MapMemo`).
            let (v, k, tiles) = (self.dims.latent_vars, self.dims.latent_classes, dm.d_out);
            let m = dm.d_in / k;
            let FastScratch { memo, memo_row, .. } = &mut *f;
            let mut tmp = Vec::new();
            let rows = obs.chunks_exact_mut(o).zip(s.chunks_exact(v));
            for (i, (row, s_row)) in rows.enumerate().take(n) {
                let key = &s_row[..m];
                let logits = memo_value(
                    memo,
                    memo_row[i],
                    |e| &mut e.tiles,
                    &mut tmp,
                    || tile_logits_of(dm, key, k),
                );
                row[..tiles].copy_from_slice(logits);
            }
        }
        if let Some(r) = reward {
            // The category under the agent ([`reward_of_tiles`]); the cells' tile probabilities
            // once per map code with the map decoder (`MapMemo`).
            let c = self.dims.reward_cats;
            let t = c * (o / (c + 1));
            let memo = self.dec_map.is_some();
            let mut alone = Vec::new();
            let rows = obs.chunks_exact(o).zip(r.chunks_exact_mut(c));
            for (i, (row, dst)) in rows.enumerate().take(n) {
                let (tiles, agent) = row.split_at(t);
                let probs: &[f32] = if memo {
                    let (memo, at) = (&mut f.memo, f.memo_row[i]);
                    memo_value(
                        memo,
                        at,
                        |e| &mut e.tile_probs,
                        &mut alone,
                        || tile_probs(tiles, c),
                    )
                } else {
                    alone = tile_probs(tiles, c);
                    &alone
                };
                reward_of_tiles(agent, probs, dst);
            }
        }
        sigmoid(&mut obs[..n * o]);
    }

    /// Encoder and posterior from `obs: [n, O]` (CHW):
    /// `emb = enc(obs)`, `post_probs = softmax_K(ELU(heads[:, post..] + emb @ post1_e) @ post2 + b)`,
    /// `[n, V*K]`; with `model.map_vars` the first `M*K` logits are the map variables' own,
    /// `obs[:, :T] @ post_map + b`, and `post2` computes the others only. With `imagined`
    /// (`obs` decoded by [`Self::decode`], whose memo entries `f.memo_row` name) the map
    /// variables' logits come from the memo ([`MapMemo::post_of`]).
    fn posterior(
        &self,
        f: &mut FastScratch,
        n: usize,
        obs: &[f32],
        post: &mut [f32],
        imagined: Option<&[u16]>,
    ) {
        let d = &self.dims;
        let (t, hid) = (self.threads, self.hid);
        if let (Some(pm), Some(pa)) = (&self.post_map, &self.post_agent) {
            // post = softmax_K(cat(obs[:, :T] @ post_map, obs[:, T:] @ post_agent) + b)
            // (`model.agent_plane_posterior`): no encoder, no h.
            let (o, s, mk) = (d.obs_len, d.stoch(), pm.d_out);
            let map_probs = self.map_posterior(f, n, obs, post, imagined);
            pa.forward(t, n, &obs[pm.d_in..], o, &mut post[mk..], s);
            self.posterior_softmax(n, post, map_probs.then_some(mk));
            return;
        }
        let mut skip_done = false;
        match &self.encoder {
            Encoder::Mlp {
                l1,
                l2,
                norm,
                local: None,
                skip,
            } if imagined.is_some() && self.dec_map.is_some() => {
                self.encode_imagined(f, n, obs, l1, norm.as_ref(), skip.as_ref(), imagined);
                elu(&mut f.tmp[..n * hid]);
                l2.forward(t, n, &f.tmp, hid, &mut f.emb, d.embed);
                elu(&mut f.emb[..n * d.embed]);
                if let Some(sk) = skip {
                    // emb += the skip's map part (in `f.enc_skip`) + x'[:, T:] skip[T:].
                    let (o, e) = (d.obs_len, d.embed);
                    let c0 = self.dec_map.as_ref().map_or(0, |dm| dm.d_out);
                    for (dst, src) in f
                        .emb
                        .chunks_exact_mut(e)
                        .zip(f.enc_skip.chunks_exact(e))
                        .take(n)
                    {
                        dst.iter_mut().zip(src).for_each(|(x, &y)| *x += y);
                    }
                    let x = &f.norm_obs[c0..];
                    matmul(
                        t,
                        n,
                        e,
                        o - c0,
                        &mut f.emb,
                        e,
                        true,
                        x,
                        o,
                        &sk.w[c0 * e..],
                        e,
                    );
                }
                skip_done = true;
            }
            Encoder::Mlp {
                l1,
                l2,
                norm: None,
                local: None,
                ..
            } => {
                l1.forward(t, n, obs, d.obs_len, &mut f.tmp, hid);
                elu(&mut f.tmp[..n * hid]);
                l2.forward(t, n, &f.tmp, hid, &mut f.emb, d.embed);
            }
            Encoder::Mlp {
                l1,
                l2,
                norm,
                local,
                ..
            } => {
                let (o, w) = (d.obs_len, l1.d_in);
                let x = &mut f.norm_obs[..n * o];
                x.copy_from_slice(&obs[..n * o]);
                if let Some((shift, scale)) = norm {
                    // x'_{c,i} = (x_{c,i} - shift_c) * scale_c, P = O / C values per plane.
                    let per = o / shift.len();
                    for row in x.chunks_exact_mut(o) {
                        for (c, plane) in row.chunks_exact_mut(per).enumerate() {
                            let (m, k) = (shift[c], scale[c]);
                            plane.iter_mut().for_each(|v| *v = (*v - m) * k);
                        }
                    }
                }
                for (dst, src) in f.enc_in.chunks_exact_mut(w).zip(x.chunks_exact(o)).take(n) {
                    dst[..o].copy_from_slice(src);
                }
                if let Some(lc) = local {
                    // f_j = max over cells of ELU(c2(ELU(c1(x'))))_j = ELU(max over cells of
                    // c2(ELU(c1(x')))_j), ELU being monotone: the second ELU runs on the C
                    // maxima, not on every cell (as in training). Activations are HWC.
                    let [c1, c2] = &**lc;
                    c1.forward(t, n, &f.norm_obs, Layout::Chw, &mut f.cols, &mut f.img_a);
                    elu(&mut f.img_a[..n * c1.g.out_len()]);
                    c2.forward(t, n, &f.img_a, Layout::Hwc, &mut f.cols, &mut f.img_b);
                    let g = c2.g;
                    let (cells, ch) = (g.h_out * g.w_out, g.c_out);
                    for (img, dst) in f.enc_in.chunks_exact_mut(w).take(n).enumerate() {
                        let feats = &mut dst[o..o + ch];
                        feats.fill(f32::NEG_INFINITY);
                        let act = &f.img_b[img * cells * ch..(img + 1) * cells * ch];
                        for cell in act.chunks_exact(ch) {
                            for (m, v) in feats.iter_mut().zip(cell) {
                                *m = m.max(*v);
                            }
                        }
                        elu(feats);
                    }
                }
                l1.forward(t, n, &f.enc_in, w, &mut f.tmp, hid);
                elu(&mut f.tmp[..n * hid]);
                l2.forward(t, n, &f.tmp, hid, &mut f.emb, d.embed);
            }
            Encoder::Conv { convs, out } => {
                let [c1, c2, c3] = &**convs;
                c1.forward(t, n, obs, Layout::Chw, &mut f.cols, &mut f.img_a);
                elu(&mut f.img_a[..n * c1.g.out_len()]);
                c2.forward(t, n, &f.img_a, Layout::Hwc, &mut f.cols, &mut f.img_b);
                elu(&mut f.img_b[..n * c2.g.out_len()]);
                c3.forward(t, n, &f.img_b, Layout::Hwc, &mut f.cols, &mut f.img_a);
                elu(&mut f.img_a[..n * c3.g.out_len()]);
                out.forward(t, n, &f.img_a, out.d_in, &mut f.emb, d.embed);
            }
        }
        if !skip_done {
            elu(&mut f.emb[..n * d.embed]);
        }
        if let Encoder::Mlp {
            l1,
            norm,
            local,
            skip: Some(sk),
            ..
        } = &self.encoder
            && !skip_done
        {
            // emb += cat(x', f) skip + b, over the dense encoder's input.
            let (x, rs) = if norm.is_none() && local.is_none() {
                (obs, d.obs_len)
            } else {
                (&f.enc_in[..], l1.d_in)
            };
            sk.apply(t, n, x, rs, &mut f.emb, d.embed, true);
        }
        let wh = self.heads.width;
        let heads = &mut f.heads[self.heads.post..];
        matmul(
            t,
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
        // post[:, c..] = heads @ post2[:, c..] + b[c..] (+ emb @ skip[:, c..] + b_skip[c..]),
        // from column c = M*K on with `model.map_vars` (the map variables' logits are their own).
        let sd = d.stoch();
        let c = self.post_map.as_ref().map_or(0, |pm| pm.d_out);
        self.post2.apply_from(c, t, n, heads, wh, post, sd, false);
        if let Some(ps) = &self.post_skip {
            ps.apply_from(c, t, n, &f.emb, d.embed, post, sd, true);
        }
        let map_probs = self.map_posterior(f, n, obs, post, imagined);
        self.posterior_softmax(n, post, map_probs.then_some(c));
    }

    /// `post: [n, V*K]` logits -> probabilities, per variable; with `done = Some(c)` the
    /// first `c` columns of each row are probabilities already (the memo's map part).
    fn posterior_softmax(&self, n: usize, post: &mut [f32], done: Option<usize>) {
        let (sd, k) = (self.dims.stoch(), self.dims.latent_classes);
        match done {
            Some(c) => post
                .chunks_exact_mut(sd)
                .take(n)
                .for_each(|row| softmax_groups_inplace(&mut row[c..], k)),
            None => softmax_groups_inplace(&mut post[..n * sd], k),
        }
    }

    /// The dense encoder's first layer on imagined observations `obs: [n, O]`, whose tile
    /// planes (the first `T` columns) are decoded from the map code: `f.tmp = b1 + x'[:, :T]
    /// W1[:T] + x'[:, T:] W1[T:]` (`[n, Hh]`), the first two terms memoised per map code
    /// ([`enc_of`]) with the skip's `f.enc_skip = b_skip + x'[:, :T] skip[:T]` (`[n, E]`);
    /// `x' = (o - shift_c) * scale_c` per plane (with `norm`), written to `f.norm_obs` from
    /// column `T` on. `imagined: [n*V]` the rollouts' classes (memo entries in `f.memo_row`).
    #[allow(clippy::too_many_arguments)]
    fn encode_imagined(
        &self,
        f: &mut FastScratch,
        n: usize,
        obs: &[f32],
        l1: &Layer,
        norm: Option<&(Vec<f32>, Vec<f32>)>,
        skip: Option<&Layer>,
        imagined: Option<&[u16]>,
    ) {
        let (Some(dm), Some(s)) = (&self.dec_map, imagined) else {
            return;
        };
        let d = &self.dims;
        let (o, hid, v, k) = (d.obs_len, self.hid, d.latent_vars, d.latent_classes);
        let (c0, m, e) = (dm.d_out, dm.d_in / k, skip.map_or(0, |sk| sk.d_out));
        let per = norm.map_or(o, |(shift, _)| o / shift.len().max(1));
        let FastScratch {
            memo,
            memo_row,
            tmp,
            enc_skip,
            norm_obs,
            ..
        } = f;
        let rows = norm_obs.chunks_exact_mut(o).zip(obs.chunks_exact(o));
        for (dst, src) in rows.take(n) {
            dst[c0..].copy_from_slice(&src[c0..]);
            if let Some((shift, scale)) = norm {
                for (j, x) in dst[c0..].iter_mut().enumerate() {
                    let c = (c0 + j) / per;
                    *x = (*x - shift[c]) * scale[c];
                }
            }
        }
        let mut alone: Vec<f32>;
        for i in 0..n {
            let key = &s[i * v..i * v + m];
            let val: &[f32] = match memo.entries.get_mut(memo_row[i]) {
                Some(en) => match &mut en.enc {
                    Some(p) => p,
                    slot @ None => {
                        let t = en.tiles.get_or_insert_with(|| tile_logits_of(dm, key, k));
                        slot.insert(enc_of(l1, skip, norm, t, per))
                    }
                },
                None => {
                    alone = enc_of(l1, skip, norm, &tile_logits_of(dm, key, k), per);
                    &alone
                }
            };
            tmp[i * hid..(i + 1) * hid].copy_from_slice(&val[..hid]);
            enc_skip[i * e..(i + 1) * e].copy_from_slice(&val[hid..]);
        }
        let x = &norm_obs[c0..];
        matmul(
            self.threads,
            n,
            hid,
            o - c0,
            tmp,
            hid,
            true,
            x,
            o,
            &l1.w[c0 * hid..],
            hid,
        );
    }

    /// `post[:, :M*K] = obs[:, :T] @ post_map + b` (`model.map_vars`, raw planes): logits,
    /// and `false`. With `imagined` (the rollouts' classes `[n*V]`) and a map decoder each
    /// row's map part is its map code's probabilities [`MapMemo::post_of`] (memoised in the
    /// entry `f.memo_row` names, computed from the code where the memo was full), and `true`.
    fn map_posterior(
        &self,
        f: &mut FastScratch,
        n: usize,
        obs: &[f32],
        post: &mut [f32],
        imagined: Option<&[u16]>,
    ) -> bool {
        let Some(pm) = &self.post_map else {
            return false;
        };
        let (d, sd) = (&self.dims, self.dims.stoch());
        let (Some(s), Some(dm)) = (imagined, &self.dec_map) else {
            pm.forward(self.threads, n, obs, d.obs_len, post, sd);
            return false;
        };
        let (v, k, mk) = (d.latent_vars, d.latent_classes, pm.d_out);
        let m = mk / k;
        let FastScratch { memo, memo_row, .. } = f;
        for (i, dst) in post.chunks_exact_mut(sd).take(n).enumerate() {
            let key = &s[i * v..i * v + m];
            let dst = &mut dst[..mk];
            match memo.entries.get_mut(memo_row[i]) {
                Some(e) => {
                    let probs = match &mut e.post {
                        Some(p) => p,
                        slot @ None => {
                            let t = e.tiles.get_or_insert_with(|| tile_logits_of(dm, key, k));
                            slot.insert(MapMemo::post_of(pm, t, k))
                        }
                    };
                    dst.copy_from_slice(probs);
                }
                None => dst.copy_from_slice(&MapMemo::post_of(pm, &tile_logits_of(dm, key, k), k)),
            }
        }
        true
    }
}

impl Imagination for FastModel {
    fn fixed_ambiguity(&self) -> Option<f32> {
        self.image_sd
            .map(|sd| crate::efe::gaussian_ambiguity(self.dims.obs_len, sd))
    }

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
            Some(a) => self.pre_step(
                f,
                1,
                &belief.h,
                Some(&belief.s),
                Some(&[a]),
                Some(&[belief.change]),
                false,
                false,
            ),
            None => self.pre_step(f, 1, &belief.h, None, None, None, false, false),
        }
        self.gru(f, 1, &mut belief.h);
        let mut prior_probs = vec![0.0; d.stoch()];
        let s_prev = prev_action.map(|_| belief.s.as_slice());
        self.heads_and_prior(f, 1, &belief.h, s_prev, &mut prior_probs);
        let mut prior_sample = vec![0; d.latent_vars];
        sample_categorical(&prior_probs, d.latent_classes, rng, &mut prior_sample);
        let m = self.mode_vars();
        super::modes_into(&prior_probs, d.latent_classes, &mut prior_sample[..m]);
        let mut post_probs = vec![0.0; d.stoch()];
        self.posterior(f, 1, &o, &mut post_probs, None);
        let mut post_sample = vec![0; d.latent_vars];
        sample_categorical(&post_probs, d.latent_classes, rng, &mut post_sample);
        let pm = self.posterior_mode_vars();
        super::modes_into(&post_probs, d.latent_classes, &mut post_sample[..pm]);
        // The map's change feeds the next step only with `model.change_input`.
        let mut change = [0.0];
        if prev_action.is_some() && self.change_w.is_some() {
            super::map_change(&belief.s, &post_sample, d.latent_vars, m, &mut change);
        }
        belief.change = change[0];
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
    /// heads from `(h', s')`, the re-encoded decoder mean and the posterior (outputs not in
    /// `out.needs` are skipped). A rollout without an action (`actions` shorter than `N`) steps
    /// with the zero action vector.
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
        out.resize(&d, n);
        r.h.resize(n * hd, 0.0);
        r.s.resize(n * v, 0);
        let mut scratch = std::mem::take(&mut r.scratch);
        let f = self.scratch(&mut scratch, n);
        let t = self.threads;

        // Ensemble members from (h, s, a): l1 (fused in pre), l2, out.
        r.change.resize(n, 0.0);
        self.memo_rows(f, n, &r.s);
        self.pre_step(
            f,
            n,
            &r.h,
            Some(&r.s),
            Some(actions),
            Some(&r.change),
            true,
            true,
        );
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
            let dst = &mut out.ensemble_pred[m * n * d.embed..];
            l3.forward(t, n, &f.ens2[m * he..], mh, dst, d.embed);
        }

        // h' and the prior; s' ~ p(s'|h').
        self.gru(f, n, &mut r.h);
        self.heads_and_prior(f, n, &r.h, Some(&r.s[..n * v]), &mut out.prior_probs);
        if self.imagined_mode_vars() < v {
            sample_categorical(
                &out.prior_probs[..n * d.stoch()],
                d.latent_classes,
                rng,
                &mut out.sample[..n * v],
            );
        } else {
            // Every draw would be replaced by the mode: the stream skips the one word per
            // variable the draws take, so that later draws are the same as with them.
            rng.set_word_pos(rng.get_word_pos() + (n * v) as u128);
        }
        // The map variables take the prior's mode (`model.map_keep`), every variable with
        // `model.imagine_modes`.
        let m = self.mode_vars();
        super::modes_of_rows(
            &out.prior_probs[..n * d.stoch()],
            v,
            d.latent_classes,
            self.imagined_mode_vars(),
            &mut out.sample[..n * v],
        );
        if self.change_w.is_some() {
            super::map_change(&r.s, &out.sample[..n * v], v, m, &mut r.change);
        }
        r.s[..n * v].copy_from_slice(&out.sample[..n * v]);

        // Decoder and reward first layers: add the latent rows of dec1 | reward1.
        let needs = out.needs.computed(self.imagine_reencode);
        let plane_reward = needs.reward && self.plane_reward;
        let mlp_reward = needs.reward && !self.plane_reward;
        let decode = needs.observation || needs.posterior || plane_reward;
        let h = self.heads;
        let wh = h.width;
        let c0 = if decode { h.dec } else { h.reward };
        let c1 = if mlp_reward { h.post } else { h.reward };
        let k = d.latent_classes;
        if let Some(m) = self.map_code_vars() {
            self.memo_rows(f, n, &r.s);
            if c1 > c0 {
                // heads += sum_{v < M} W_s[v*K + s_v] (memoised per map code) + the others'.
                let ws = h.dec_w + hid;
                let cols = MemoCols {
                    w: &self.heads_s,
                    w_rs: ws,
                    c: 0,
                    full: ws,
                    lo: c0 - h.dec,
                    d: c1 - c0,
                    field: |e| &mut e.heads,
                };
                let (memo, rows) = (&mut f.memo, &f.memo_row);
                let dst = &mut f.heads[c0..];
                gather_add_memo(memo, rows, &cols, dst, wh, &r.s, (v, k, m), n);
            }
        } else if c1 > c0 {
            let ws = h.dec_w + hid;
            let heads_s = &self.heads_s[c0 - h.dec..];
            gather_add(
                &mut f.heads[c0..],
                wh,
                &r.s[..n * v],
                v,
                k,
                heads_s,
                ws,
                c1 - c0,
            );
        }
        if decode && matches!(self.decoder, Decoder::Mlp { .. }) {
            elu_rows(&mut f.heads[h.dec..], wh, n, h.dec_w);
        }
        if mlp_reward {
            elu_rows(&mut f.heads[h.reward..], wh, n, hid);
            self.reward2.forward(
                t,
                n,
                &f.heads[h.reward..],
                wh,
                &mut out.reward_probs,
                d.reward_cats,
            );
            softmax_groups_inplace(&mut out.reward_probs[..n * d.reward_cats], d.reward_cats);
        }
        if decode {
            let reward = plane_reward.then_some(&mut out.reward_probs[..]);
            self.decode(f, n, &r.h, &r.s, &mut out.obs_probs, reward);
        }
        // Posterior from re-encoding the decoder mean.
        if needs.posterior {
            let obs = &out.obs_probs[..n * d.obs_len];
            self.posterior(f, n, obs, &mut out.post_probs, Some(&r.s[..n * v]));
        }
        // The next step starts from the posterior's modes of the re-encoded observation
        // (the map variables of `map_keep` keep the prior's mode).
        if self.imagine_reencode {
            let (k, post) = (d.latent_classes, &out.post_probs[..n * d.stoch()]);
            super::reencoded_modes(post, v, k, m, &mut r.s[..n * v]);
        }
        r.scratch = scratch;
    }

    /// Rows of every step are computed row by row (element-wise kernels, gathers, per-row
    /// softmax and layer norm) except in the products, which are row-stable from
    /// [`min_row_block`] rows; a step draws one uniform (one word) per latent variable.
    fn separable(&self) -> Option<super::Separable> {
        let min_block = self
            .step_matmul_shapes(1, Needs::default())
            .iter()
            .map(|&(rows, n, k)| min_row_block(n, k).div_ceil(rows.max(1)))
            .max()
            .unwrap_or(1);
        Some(super::Separable {
            words_per_rollout: self.dims.latent_vars,
            min_block,
        })
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;
    use rand::Rng;

    use super::*;
    use crate::model::{EncoderKind, InputDims};
    use crate::rng::{Purpose, stream};

    /// Three imagined steps of 8 rollouts of a map-variable model, as (every output's bits,
    /// the rollouts' `h` bits and classes, the memo's entry count); with `full` the memo is
    /// filled with codes no rollout has before the first step, so every value is computed for
    /// its rollout alone.
    fn steps(fast: &FastModel, belief: &Belief, full: bool) -> (Vec<u32>, Vec<u16>, usize) {
        let d = fast.dims();
        let mut r = fast.begin(belief, 8);
        if full {
            let f = r.scratch.fast.as_mut().unwrap();
            let m = fast.map_code_vars().unwrap();
            f.memo.entries = (0..MAP_MEMO_ENTRIES)
                .map(|j| MapEntry {
                    key: vec![100 + j as u16; m],
                    ..MapEntry::default()
                })
                .collect();
        }
        let mut out = ImaginedStep::new(&d, 8);
        let mut rng = stream(2, 0, 0, Purpose::Planner);
        let mut bits = Vec::new();
        for t in 0..3 {
            let actions: Vec<usize> = (0..8).map(|i| (i + t) % 4).collect();
            fast.step(&mut r, &actions, &mut rng, &mut out);
            for x in [
                &out.prior_probs,
                &out.post_probs,
                &out.obs_probs,
                &out.reward_probs,
                &out.ensemble_pred,
                &r.h,
            ] {
                bits.extend(x.iter().map(|v| v.to_bits()));
            }
        }
        let used = r.scratch.fast.as_ref().unwrap().memo.entries.len();
        (bits, r.s.clone(), used)
    }

    /// The memo's values (tile logits, the map posterior and the map variables' rows of each
    /// one-hot product) are those computed without it, bit for bit, so results do not depend
    /// on which rollouts meet a code first or on the memo being full.
    #[test]
    fn a_full_memo_gives_the_same_bits_as_the_memo() {
        let cfg = ModelConfig {
            latent_vars: 6,
            latent_classes: 4,
            map_vars: Some(4),
            map_decoder: true,
            map_keep: true,
            map_prior_bias: true,
            plane_reward: true,
            skips: true,
            standardise: true,
            posterior_without_h: true,
            imagine_modes: true,
            imagine_reencode: true,
            ..ModelConfig::default()
        };
        let input = InputDims {
            obs_shape: [5, 4, 4],
            num_actions: 4,
            reward_cats: 4,
            encoder: EncoderKind::Mlp,
        };
        let rssm = Rssm::with_seed(&cfg, input, &Device::flex(), 7).unwrap();
        let fast = FastModel::from_rssm(&rssm, &cfg, Dims::of(&rssm.shape())).unwrap();
        let d = fast.dims();
        let mut belief = Belief::initial(&d);
        let mut orng = stream(4, 0, 0, Purpose::Misc);
        for t in 0..2 {
            let obs: Vec<f32> = (0..d.obs_len)
                .map(|_| f32::from(orng.random_bool(0.3)))
                .collect();
            let mut rng = stream(5, 0, t, Purpose::Latent);
            fast.observe(&mut belief, (t > 0).then_some(1), &obs, &mut rng);
        }
        let (memo_bits, memo_s, used) = steps(&fast, &belief, false);
        let (alone_bits, alone_s, full) = steps(&fast, &belief, true);
        assert!(used >= 1 && full == MAP_MEMO_ENTRIES, "{used} {full}");
        assert_eq!(memo_s, alone_s);
        assert!(memo_bits == alone_bits, "the memo changed a value");
    }
}
