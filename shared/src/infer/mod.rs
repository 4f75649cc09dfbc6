//! The planning interface: batched imagination behind one trait.
//!
//! The planner ([`crate::efe::Planner`]) talks to a world model only through [`Imagination`]:
//! filter a real observation into a [`Belief`] ([`Imagination::observe`]), copy the belief into `N`
//! rollouts ([`Imagination::begin`]) and advance all rollouts by one action each, as one batch
//! ([`Imagination::step`]). Three implementations exist:
//!
//! - [`fast::FastModel`]: the frozen weights of a snapshot as plain `f32` matrices, with matrix
//!   products through `gemm` and one-hot latent inputs as row gathers (the planner's hot path);
//! - [`burn_ref::BurnModel`]: the RSSM's own burn forward over batch tensors (the reference the fast
//!   path is tested and benchmarked against);
//! - [`tabular::TabularModel`]: a small hand-built grid world for behaviour tests of the planner.
//!
//! Dimension names: `N` rollouts, `V` latent variables, `K` classes per variable, `S = V*K`,
//! `Hd` deterministic (GRU) size, `O` observation length, `A` actions, `C` reward categories,
//! `M` ensemble members, `E` embedding size. The flattened latent index is `v*K + k`. All batched
//! buffers are row-major with the rollout index outermost (ensemble: member outermost).

pub mod burn_ref;
pub mod conv;
pub mod fast;
pub mod kernels;
pub mod simd;
pub mod tabular;
pub mod weights;

use rand_chacha::ChaCha8Rng;

/// Sizes of a world model as seen by the planner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct Dims {
    /// `V`: number of categorical latent variables.
    pub latent_vars: usize,
    /// `K`: classes per latent variable.
    pub latent_classes: usize,
    /// `Hd`: size of the deterministic (GRU) state.
    pub deter: usize,
    /// `O`: length of a flattened observation (`C*H*W`).
    pub obs_len: usize,
    /// `A`: number of discrete actions.
    pub num_actions: usize,
    /// `C`: number of reward categories.
    pub reward_cats: usize,
    /// `M`: number of ensemble members.
    pub ensemble: usize,
    /// `E`: size of the observation embedding the ensemble predicts.
    pub embed: usize,
}

impl Dims {
    /// `S = V*K`, the length of a flattened one-hot latent state.
    pub fn stoch(&self) -> usize {
        self.latent_vars * self.latent_classes
    }

    /// The planner's view of a model's sizes.
    pub fn of(shape: &crate::model::RssmShape) -> Self {
        Dims {
            latent_vars: shape.latent_vars,
            latent_classes: shape.latent_classes,
            deter: shape.deter,
            obs_len: shape.obs_len(),
            num_actions: shape.num_actions(),
            reward_cats: shape.reward_cats(),
            ensemble: shape.ensemble,
            embed: shape.embed,
        }
    }
}

/// The agent's belief about the current latent state: `h` (deterministic) and one class per
/// latent variable (the posterior sample).
#[derive(Debug, Clone, PartialEq)]
pub struct Belief {
    /// `[Hd]` deterministic state.
    pub h: Vec<f32>,
    /// `[V]` class index per latent variable.
    pub s: Vec<u16>,
    /// The fraction of map variables whose class changed at the last observation,
    /// [`map_change`] of the `s` before and after it (0 at the first); read by the next step's
    /// GRU with `model.change_input`, else unused.
    pub change: f32,
}

impl Belief {
    /// The belief before the first observation of an episode: `h = 0`, `s = 0` (class 0 in every
    /// variable). The first [`Imagination::observe`] of an episode passes `prev_action = None`,
    /// which replaces `s` and the action by zero vectors (see [`Imagination::observe`]).
    pub fn initial(dims: &Dims) -> Self {
        Self {
            h: vec![0.0; dims.deter],
            s: vec![0; dims.latent_vars],
            change: 0.0,
        }
    }
}

/// What filtering one real observation produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Observed {
    /// `[V*K]` prior `p(s_t | h_t)`.
    pub prior_probs: Vec<f32>,
    /// `[V*K]` posterior `q(s_t | h_t, enc(o_t))`.
    pub post_probs: Vec<f32>,
    /// `[V]` a sample of the prior (used for state-preference learning).
    pub prior_sample: Vec<u16>,
    /// `[V]` a sample of the posterior (the new belief's `s`).
    pub post_sample: Vec<u16>,
}

/// `N` imagined rollouts: their deterministic states and latent samples, plus the scratch memory
/// an implementation needs to step them without allocating.
#[derive(Debug, Clone, Default)]
pub struct Rollouts {
    /// `N`: number of rollouts.
    pub n: usize,
    /// `[N*Hd]` deterministic states.
    pub h: Vec<f32>,
    /// `[N*V]` class index per rollout and latent variable.
    pub s: Vec<u16>,
    /// `[N]` the map's change at each rollout's last step ([`Belief::change`]).
    pub change: Vec<f32>,
    /// Working memory owned by the implementation that created these rollouts (sized on first
    /// use, then reused by every step). Opaque to callers; cloning clones the buffers.
    pub scratch: Scratch,
}

impl Rollouts {
    /// `N` copies of `belief` with empty scratch.
    pub fn copies(belief: &Belief, n: usize) -> Self {
        let mut h = Vec::with_capacity(n * belief.h.len());
        let mut s = Vec::with_capacity(n * belief.s.len());
        for _ in 0..n {
            h.extend_from_slice(&belief.h);
            s.extend_from_slice(&belief.s);
        }
        Self {
            n,
            h,
            s,
            change: vec![belief.change; n],
            scratch: Scratch::default(),
        }
    }
}

/// Opaque working memory carried by [`Rollouts`]; each implementation keeps its buffers here.
#[derive(Debug, Clone, Default)]
pub struct Scratch {
    pub(crate) fast: Option<Box<fast::FastScratch>>,
}

/// Outputs of one imagined step for `N` rollouts.
///
/// Create once with [`ImaginedStep::new`] and pass to every [`Imagination::step`]; an
/// implementation resizes the buffers if needed, so a reused value never allocates.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImaginedStep {
    /// `[N*V*K]` prior `p(s' | h')`.
    pub prior_probs: Vec<f32>,
    /// `[N*V]` `s' ~ p(s' | h')`, the new rollout state (with `model.imagine_reencode` the
    /// rollout continues from the re-encoded state in [`Rollouts::s`] instead; see
    /// [`reencoded_modes`]).
    pub sample: Vec<u16>,
    /// `[N*V*K]` posterior `q(s' | h', enc(o_hat))` with `o_hat` the decoder's Bernoulli means.
    pub post_probs: Vec<f32>,
    /// `[N*O]` Bernoulli means of `p(o' | h', s')`.
    pub obs_probs: Vec<f32>,
    /// `[N*C]` reward-category probabilities `q(r' | h', s')`.
    pub reward_probs: Vec<f32>,
    /// `[M*N*E]` each member's prediction of `enc(o')` from `(h, s, a)` (member outermost).
    pub ensemble_pred: Vec<f32>,
    /// Which optional outputs the caller reads (default: all). An implementation may leave the
    /// buffers of outputs not needed unchanged; `prior_probs`, `sample` and `ensemble_pred` are
    /// always filled.
    pub needs: Needs,
}

/// The optional outputs of an imagined step a caller needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Needs {
    /// `post_probs` (re-encoding the decoder mean and the posterior).
    pub posterior: bool,
    /// `obs_probs`.
    pub observation: bool,
    /// `reward_probs`.
    pub reward: bool,
}

impl Needs {
    /// What an imagined step computes for these needs: with `model.imagine_reencode`
    /// (`reencode`) the posterior of the decoded observation too, whose modes the roll-out
    /// continues from.
    pub fn computed(self, reencode: bool) -> Self {
        Self {
            posterior: self.posterior || reencode,
            ..self
        }
    }
}

impl Default for Needs {
    fn default() -> Self {
        Self {
            posterior: true,
            observation: true,
            reward: true,
        }
    }
}

impl ImaginedStep {
    /// Buffers sized for `n` rollouts of a model with `dims`.
    pub fn new(dims: &Dims, n: usize) -> Self {
        let mut out = Self::default();
        out.resize(dims, n);
        out
    }

    /// Resizes every buffer for `n` rollouts (a no-op when the sizes already match).
    pub fn resize(&mut self, dims: &Dims, n: usize) {
        let s = dims.stoch();
        self.prior_probs.resize(n * s, 0.0);
        self.sample.resize(n * dims.latent_vars, 0);
        self.post_probs.resize(n * s, 0.0);
        self.obs_probs.resize(n * dims.obs_len, 0.0);
        self.reward_probs.resize(n * dims.reward_cats, 0.0);
        self.ensemble_pred
            .resize(dims.ensemble * n * dims.embed, 0.0);
    }
}

/// How an [`Imagination`] lets a batch of `N` rollouts be stepped as separate blocks.
///
/// A step of rollouts `i0..i1` on their own, with the random stream positioned at the word
/// where rollout `i0`'s draws of the whole batch's step begin, gives those rollouts' outputs bit
/// for bit as the step of the whole batch, and leaves the stream where rollout `i1`'s draws
/// would begin, provided the block has at least `min_block` rollouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Separable {
    /// 32-bit words of the random stream one rollout's step draws: the same for every rollout
    /// and step, rollout `i`'s draws being words `i*w..(i+1)*w` of the step's.
    pub words_per_rollout: usize,
    /// Fewest rollouts in a block for which the outputs do not depend on the block's size.
    pub min_block: usize,
}

/// The map's change between two latents, per row: `c_b = (1/m) sum_{i<m} [prev[b, i] !=
/// next[b, i]]` over the first `m` of each row's `v` variables (the map variables with
/// `model.change_input`), written to `out` (`[N]`); `prev`, `next`: `[N, V]`. Zero for `m = 0`.
pub fn map_change(prev: &[u16], next: &[u16], v: usize, m: usize, out: &mut [f32]) {
    let m = m.min(v);
    for ((c, p), q) in out
        .iter_mut()
        .zip(prev.chunks_exact(v))
        .zip(next.chunks_exact(v))
    {
        let changed = p[..m].iter().zip(&q[..m]).filter(|(a, b)| a != b).count();
        *c = if m == 0 {
            0.0
        } else {
            changed as f32 / m as f32
        };
    }
}

/// [`modes_into`] for the first `m` variables of each of the rows of `probs` (`[N, V*K]`) and
/// `classes` (`[N, V]`): the map variables' draws replaced by their modes (`model.map_keep`).
pub fn modes_of_rows(probs: &[f32], v: usize, k: usize, m: usize, classes: &mut [u16]) {
    if m == 0 {
        return;
    }
    for (p, c) in probs.chunks_exact(v * k).zip(classes.chunks_exact_mut(v)) {
        modes_into(p, k, &mut c[..m.min(v)]);
    }
}

/// The re-encoded state of `model.imagine_reencode`: in each row of `post_probs` (`[N, V*K]`,
/// the posterior of the re-encoded decoder mean) and `classes` (`[N, V]`), the variables from
/// `first` on (the map variables of `map_keep` before it) take the posterior's most probable
/// class, `s_v = argmax_k q(k | h', enc(o_hat))`.
pub fn reencoded_modes(post_probs: &[f32], v: usize, k: usize, first: usize, classes: &mut [u16]) {
    let first = first.min(v);
    for (p, c) in post_probs
        .chunks_exact(v * k)
        .zip(classes.chunks_exact_mut(v))
    {
        modes_into(&p[first * k..], k, &mut c[first..]);
    }
}

/// Sets each of `classes` (the first `classes.len()` variables) to the most probable class of
/// its group of `k` in `probs` (`[V*K]`, the first of ties): the map variables' deterministic
/// code with `model.map_keep`.
pub fn modes_into(probs: &[f32], k: usize, classes: &mut [u16]) {
    if k == 4 {
        // The same comparisons as `argmax_u16`, unrolled for the 4-class latents.
        for (c, g) in classes.iter_mut().zip(probs.chunks_exact(4)) {
            let (mut best, mut top) = (0u16, g[0]);
            for (i, &x) in (1u16..).zip(&g[1..]) {
                if x > top {
                    (best, top) = (i, x);
                }
            }
            *c = best;
        }
        return;
    }
    for (c, group) in classes.iter_mut().zip(probs.chunks_exact(k)) {
        *c = crate::model::loss::argmax_u16(group);
    }
}

/// Batched imagination over a frozen world model.
///
/// Shapes use the names of the module documentation. Implementations are deterministic: the
/// outputs depend only on the inputs and on the draws taken from `rng`, in a documented order
/// (one uniform per latent variable, rollouts outer, variables inner, via
/// [`kernels::sample_categorical`]).
pub trait Imagination: Send + Sync {
    /// The model's sizes.
    fn dims(&self) -> Dims;

    /// Filter a real observation: advance `belief` with the previous action, return prior and
    /// posterior.
    ///
    /// `h_t = gru(img_in(s_{t-1}, a_{t-1}), h_{t-1})`, prior `p(s_t | h_t)`, posterior
    /// `q(s_t | h_t, enc(o_t))`; the prior is sampled first, then the posterior (one uniform per
    /// variable each). `belief` becomes `(h_t, post_sample)`. `prev_action = None` marks the first
    /// step of an episode: `s_{t-1}` and `a_{t-1}` are zero vectors and `h_{t-1} = belief.h`
    /// (zero for [`Belief::initial`]). `obs`: `[O]`.
    fn observe(
        &self,
        belief: &mut Belief,
        prev_action: Option<usize>,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
    ) -> Observed;

    /// `n` copies of the belief.
    fn begin(&self, belief: &Belief, n: usize) -> Rollouts;

    /// Advance every rollout `i` by `actions[i]` (`actions`: `[N]`); fills `out`, updates `r` to
    /// `(h', s')`.
    fn step(
        &self,
        r: &mut Rollouts,
        actions: &[usize],
        rng: &mut ChaCha8Rng,
        out: &mut ImaginedStep,
    );

    /// Whether a batch of rollouts may be split into blocks that are stepped apart (on other
    /// threads) with results bit-identical to stepping the whole batch, and how: see
    /// [`Separable`]. `None` (the default): never split.
    fn separable(&self) -> Option<Separable> {
        None
    }

    /// The ambiguity `H[p(o | h, s)]` where it is the same for every imagined state, so that
    /// `obs_probs` need not be computed for it: 0 where `p(o | h, s)` puts all its mass on one
    /// observation (the tabular model), `O (ln(2 pi e) / 2 + ln sd)` for a fixed-variance
    /// Gaussian image likelihood ([`crate::efe::gaussian_ambiguity`]). `None` (the default):
    /// a Bernoulli decoder, whose entropy depends on the decoded means.
    fn fixed_ambiguity(&self) -> Option<f32> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The unrolled 4-class modes are `argmax_u16`'s, ties (to the first) and NaN included.
    #[test]
    fn four_class_modes_are_argmax_u16() {
        use rand::Rng;
        let mut rng = crate::rng::stream(1, 0, 0, crate::rng::Purpose::Misc);
        let vals = [0.0, 0.25, 0.5, 1.0, f32::NAN, -1.0];
        let probs: Vec<f32> = (0..4 * 500)
            .map(|_| vals[rng.random_range(0..vals.len())])
            .collect();
        let mut got = vec![0u16; 500];
        modes_into(&probs, 4, &mut got);
        let want: Vec<u16> = probs
            .chunks_exact(4)
            .map(crate::model::loss::argmax_u16)
            .collect();
        assert_eq!(got, want);
        assert!(got.contains(&3) && got.contains(&0));
    }

    fn dims() -> Dims {
        Dims {
            latent_vars: 3,
            latent_classes: 4,
            deter: 5,
            obs_len: 6,
            num_actions: 2,
            reward_cats: 3,
            ensemble: 2,
            embed: 7,
        }
    }

    #[test]
    fn imagined_step_sizes_follow_dims() {
        let d = dims();
        let out = ImaginedStep::new(&d, 10);
        assert_eq!(out.prior_probs.len(), 10 * 12);
        assert_eq!(out.post_probs.len(), 10 * 12);
        assert_eq!(out.sample.len(), 10 * 3);
        assert_eq!(out.obs_probs.len(), 60);
        assert_eq!(out.reward_probs.len(), 30);
        assert_eq!(out.ensemble_pred.len(), 2 * 10 * 7);
    }

    #[test]
    fn copies_repeat_the_belief() {
        let d = dims();
        let mut b = Belief::initial(&d);
        b.h[2] = 1.5;
        b.s[1] = 3;
        b.change = 0.25;
        let r = Rollouts::copies(&b, 4);
        assert_eq!(r.change, vec![0.25; 4]);
        assert_eq!(r.n, 4);
        assert_eq!(r.h.len(), 20);
        assert_eq!(r.s.len(), 12);
        for i in 0..4 {
            assert_eq!(&r.h[i * 5..(i + 1) * 5], &b.h[..]);
            assert_eq!(&r.s[i * 3..(i + 1) * 3], &b.s[..]);
        }
    }

    #[test]
    fn the_map_change_counts_the_changed_map_variables_of_each_row() {
        // Two rows of 4 variables, the first 2 of them map variables.
        let prev = [0, 1, 2, 3, 1, 1, 0, 0];
        let next = [0, 2, 0, 0, 3, 0, 0, 0];
        let mut out = [9.0; 2];
        map_change(&prev, &next, 4, 2, &mut out);
        // Row 0: variable 1 changed (variables 2 and 3 are not map variables); row 1: both.
        assert_eq!(out, [0.5, 1.0]);
        map_change(&prev, &next, 4, 0, &mut out);
        assert_eq!(out, [0.0, 0.0]);
    }
}
