//! Dirichlet preference maths (paper section 4, Algorithm 1; DESIGN section 8).
//!
//! An agent's prior preferences are Dirichlet concentrations over categorical distributions:
//! reward preferences `c` are one Dirichlet over the `C` reward categories (shape `1 x C`), state
//! preferences `d` are one Dirichlet per latent variable over its `K` classes (shape `V x K`,
//! flattened index `v * K + k`). Concentrations are stored row-major as `f32`; every reduction is
//! computed in `f64`.
//!
//! After every episode the concentrations learn from the episode's category counts `n`:
//! `c <- c + alpha * n` (Algorithm 1), optionally with a short-term rule ([`ShortTerm`]).
//! Planning uses Thompson samples `C~ ~ Dir(c)` ([`thompson_sample`]); logging uses the entropy
//! of the expected categorical ([`entropy_of_mean`]) and the Dirichlet-multinomial log marginal
//! likelihood of an episode's observations ([`log_marginal_likelihood`]).
//!
//! The maths is available both on the store [`Dirichlet`] (owned by the learner) and as free
//! functions over a concentration slice (for an actor holding a received copy).

use std::collections::VecDeque;

use rand::Rng;
use rand_distr::{Distribution, Gamma};
use serde::{Deserialize, Serialize};
use statrs::function::gamma::{digamma, ln_gamma};

use crate::field_error::ConfigError;

/// Smallest value a Thompson-sampled probability takes, so that `ln` of it stays finite.
pub const SAMPLE_FLOOR: f32 = 1e-30;

/// Floor for the Gamma draws before normalisation (guards a row whose draws all underflow).
const GAMMA_FLOOR: f64 = 1e-300;

/// An error of the preference maths. A rejected call leaves every state unchanged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PrefsError {
    /// A slice has the wrong length.
    #[error("shape mismatch for {what}: expected {expected} values, got {got}")]
    ShapeMismatch {
        /// What the slice holds.
        what: &'static str,
        /// The length required.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// Rows and columns that cannot describe a preference store.
    #[error("invalid shape {rows} x {cols}: {reason}")]
    InvalidShape {
        /// Number of rows (Dirichlets).
        rows: usize,
        /// Number of columns (categories per Dirichlet).
        cols: usize,
        /// Why it was refused.
        reason: &'static str,
    },
    /// A count is NaN or infinite.
    #[error("count {index} is not finite ({value})")]
    NonFiniteCount {
        /// Flat index of the count.
        index: usize,
        /// The value found.
        value: f32,
    },
    /// A count is negative.
    #[error("count {index} is negative ({value})")]
    NegativeCount {
        /// Flat index of the count.
        index: usize,
        /// The value found.
        value: f32,
    },
    /// A concentration is not a finite positive number.
    #[error("concentration {index} is not finite and positive ({value})")]
    InvalidConcentration {
        /// Flat index of the concentration.
        index: usize,
        /// The value found (or produced by an update).
        value: f32,
    },
    /// A category index outside `0..num_categories`.
    #[error("category {category} at position {index} is out of range 0..{num_categories}")]
    CategoryOutOfRange {
        /// Position in the input sequence.
        index: usize,
        /// The category found.
        category: usize,
        /// The number of categories.
        num_categories: usize,
    },
    /// An update for another episode than the next one.
    #[error("update for episode {got}, but the next episode to apply is {expected}")]
    EpisodeMismatch {
        /// The episode the store expects next.
        expected: u64,
        /// The episode given.
        got: u64,
    },
    /// A restored state violates an invariant.
    #[error("invalid preference state: {0}")]
    InvalidState(&'static str),
    /// The preference configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// Which preferences a store holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrefKind {
    /// Reward-category preferences `c`, shape `1 x C` (Eq. 4).
    Reward,
    /// Latent-state preferences `d`, shape `V x K` (Eq. 5).
    State,
}

/// Short-term preference learning (paper appendix "Behaviour under short-term preference
/// learning").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShortTerm {
    /// Long-term learning: `c_{e+1} = c_e + alpha * n_e`, counts accumulate forever.
    #[default]
    None,
    /// Reset to the initial concentration every `k` episodes: before applying the counts of
    /// episode `e` with `e % k == 0` and `e > 0`, `c` is set back to `init`. So the preferences
    /// used in episode `e + 1` are `init + alpha * sum_{j = k*floor(e/k)}^{e} n_j`.
    Reset,
    /// Sliding window: the preferences used in episode `e + 1` are
    /// `init + alpha * sum_{j = max(0, e-k+1)}^{e} n_j`, the last `k` episodes' counts.
    Window,
}

/// How state-preference counts are built from an episode's prior samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateCounts {
    /// One-hot prior samples `s ~ p(s|h)` ([`state_counts_one_hot`]).
    #[default]
    OneHot,
    /// Prior probabilities `p(s|h)` ([`state_counts_probs`]).
    Probs,
}

/// Preference-learning parameters (TOML section `[agent.prefs]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PrefConfig {
    /// Learning rate `alpha` of `c <- c + alpha * n` (> 0, finite).
    pub alpha: f32,
    /// Initial concentration of every category (> 0, finite; 1 = uniform).
    pub init: f32,
    /// Short-term learning rule.
    pub short_term: ShortTerm,
    /// Episodes per reset or window length of the short-term rule (>= 1).
    pub k: u32,
    /// How state-preference counts are built.
    pub state_counts: StateCounts,
}

impl Default for PrefConfig {
    fn default() -> Self {
        Self {
            alpha: 1.0,
            init: 1.0,
            short_term: ShortTerm::None,
            k: 5,
            state_counts: StateCounts::OneHot,
        }
    }
}

impl PrefConfig {
    /// Checks every field; errors name the field as `agent.prefs.<field>`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.alpha.is_finite() && self.alpha > 0.0) {
            return Err(ConfigError::new(
                "agent.prefs.alpha",
                self.alpha,
                "a finite number > 0",
            ));
        }
        if !(self.init.is_finite() && self.init > 0.0) {
            return Err(ConfigError::new(
                "agent.prefs.init",
                self.init,
                "a finite number > 0",
            ));
        }
        if self.k == 0 {
            return Err(ConfigError::new("agent.prefs.k", self.k, "an integer >= 1"));
        }
        Ok(())
    }
}

/// Summary of one applied episode, from [`Dirichlet::learn_episode`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    /// The episode whose counts were applied.
    pub episode: u64,
    /// Log marginal likelihood of the episode's counts under the concentrations *before* the
    /// update (the preferences the agent acted with).
    pub log_marginal_likelihood: f64,
    /// Mean over rows of the entropy of the expected categorical *after* the update.
    pub entropy_of_mean: f64,
}

/// One agent's preference store: `rows` Dirichlets over `cols` categories each.
///
/// Serialises (serde) to its complete state, including the window ring, so a checkpoint
/// restores it exactly; deserialising validates every invariant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "DirichletState", into = "DirichletState")]
pub struct Dirichlet {
    kind: PrefKind,
    rows: usize,
    cols: usize,
    cfg: PrefConfig,
    conc: Vec<f32>,
    episode: u64,
    window: VecDeque<Vec<f32>>,
}

/// The serialised form of a [`Dirichlet`] store (checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DirichletState {
    /// Which preferences.
    pub kind: PrefKind,
    /// Number of Dirichlets.
    pub rows: usize,
    /// Categories per Dirichlet.
    pub cols: usize,
    /// Learning parameters.
    pub config: PrefConfig,
    /// Concentrations, `[rows * cols]`.
    pub concentrations: Vec<f32>,
    /// Number of episodes applied.
    pub episode: u64,
    /// Raw counts of the last `k` episodes, oldest first (window mode only, else empty).
    pub window: Vec<Vec<f32>>,
}

impl From<Dirichlet> for DirichletState {
    fn from(d: Dirichlet) -> Self {
        Self {
            kind: d.kind,
            rows: d.rows,
            cols: d.cols,
            config: d.cfg,
            concentrations: d.conc,
            episode: d.episode,
            window: d.window.into(),
        }
    }
}

impl TryFrom<DirichletState> for Dirichlet {
    type Error = PrefsError;

    fn try_from(s: DirichletState) -> Result<Self, PrefsError> {
        check_shape(s.kind, s.rows, s.cols)?;
        s.config.validate()?;
        let len = s.rows * s.cols;
        check_concentrations(&s.concentrations, s.cols)?;
        if s.concentrations.len() != len {
            return Err(PrefsError::ShapeMismatch {
                what: "concentrations",
                expected: len,
                got: s.concentrations.len(),
            });
        }
        if s.config.short_term != ShortTerm::Window && !s.window.is_empty() {
            return Err(PrefsError::InvalidState(
                "window counts outside window mode",
            ));
        }
        let max_window = u64::from(s.config.k).min(s.episode);
        if s.window.len() as u64 > max_window {
            return Err(PrefsError::InvalidState(
                "more window entries than min(k, episode)",
            ));
        }
        if s.config.short_term == ShortTerm::Window && s.window.len() as u64 != max_window {
            return Err(PrefsError::InvalidState(
                "window must hold min(k, episode) entries",
            ));
        }
        for w in &s.window {
            check_counts(w, len)?;
        }
        Ok(Self {
            kind: s.kind,
            rows: s.rows,
            cols: s.cols,
            cfg: s.config,
            conc: s.concentrations,
            episode: s.episode,
            window: s.window.into(),
        })
    }
}

impl Dirichlet {
    /// A fresh store of `rows x cols` concentrations, all `cfg.init`, at episode 0.
    ///
    /// Reward preferences must have one row. Errors on an invalid config or shape.
    pub fn new(
        kind: PrefKind,
        rows: usize,
        cols: usize,
        cfg: &PrefConfig,
    ) -> Result<Self, PrefsError> {
        check_shape(kind, rows, cols)?;
        cfg.validate()?;
        Ok(Self {
            kind,
            rows,
            cols,
            cfg: cfg.clone(),
            conc: vec![cfg.init; rows * cols],
            episode: 0,
            window: VecDeque::new(),
        })
    }

    /// Reward preferences over `num_categories` categories (shape `1 x C`).
    pub fn reward(num_categories: usize, cfg: &PrefConfig) -> Result<Self, PrefsError> {
        Self::new(PrefKind::Reward, 1, num_categories, cfg)
    }

    /// State preferences over `vars` latent variables of `classes` classes (shape `V x K`).
    pub fn state(vars: usize, classes: usize, cfg: &PrefConfig) -> Result<Self, PrefsError> {
        Self::new(PrefKind::State, vars, classes, cfg)
    }

    /// Which preferences this store holds.
    pub fn kind(&self) -> PrefKind {
        self.kind
    }

    /// Number of Dirichlets (1 for reward preferences, `V` for state preferences).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Categories per Dirichlet (`C` or `K`).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// The learning parameters.
    pub fn config(&self) -> &PrefConfig {
        &self.cfg
    }

    /// Concentrations, `[rows * cols]` row-major.
    pub fn concentrations(&self) -> &[f32] {
        &self.conc
    }

    /// Number of episodes applied so far; also the index of the next episode to apply, and the
    /// preference version the agent uses in that episode.
    pub fn episode(&self) -> u64 {
        self.episode
    }

    /// Applies the counts `n` (`[rows * cols]`, finite, >= 0, not multiplied by `alpha`) of the
    /// next episode `e = self.episode()`:
    /// - [`ShortTerm::None`]: `c <- c + alpha * n`;
    /// - [`ShortTerm::Reset`]: if `e > 0 && e % k == 0`, first `c <- init`; then `c <- c + alpha * n`;
    /// - [`ShortTerm::Window`]: `c <- init + alpha * sum of the last k episodes' counts`
    ///   (this one included).
    ///
    /// Then the episode count increments. Bad counts, or an update that would overflow, are
    /// rejected and leave the state unchanged.
    pub fn update_episode(&mut self, counts: &[f32]) -> Result<(), PrefsError> {
        check_counts(counts, self.conc.len())?;
        let alpha = f64::from(self.cfg.alpha);
        let init = f64::from(self.cfg.init);
        let k = u64::from(self.cfg.k);
        let mut window = None;
        let new: Vec<f32> = match self.cfg.short_term {
            ShortTerm::None => add_scaled(&self.conc, alpha, counts),
            ShortTerm::Reset => {
                if self.episode > 0 && self.episode.is_multiple_of(k) {
                    let base = vec![self.cfg.init; self.conc.len()];
                    add_scaled(&base, alpha, counts)
                } else {
                    add_scaled(&self.conc, alpha, counts)
                }
            }
            ShortTerm::Window => {
                let mut ring = self.window.clone();
                if ring.len() as u64 >= k {
                    ring.pop_front();
                }
                ring.push_back(counts.to_vec());
                let conc = (0..self.conc.len())
                    .map(|i| {
                        let sum: f64 = ring.iter().map(|w| f64::from(w[i])).sum();
                        (init + alpha * sum) as f32
                    })
                    .collect();
                window = Some(ring);
                conc
            }
        };
        check_concentrations(&new, self.cols)?;
        self.conc = new;
        if let Some(ring) = window {
            self.window = ring;
        }
        self.episode += 1;
        Ok(())
    }

    /// [`Self::update_episode`] for an explicitly numbered episode: errors with
    /// [`PrefsError::EpisodeMismatch`] (state unchanged) unless `episode == self.episode()`.
    pub fn update_episode_at(&mut self, episode: u64, counts: &[f32]) -> Result<(), PrefsError> {
        if episode != self.episode {
            return Err(PrefsError::EpisodeMismatch {
                expected: self.episode,
                got: episode,
            });
        }
        self.update_episode(counts)
    }

    /// Scores and applies one episode: the log marginal likelihood of `counts` under the current
    /// concentrations, then [`Self::update_episode`], then the entropy of the new expected
    /// categorical.
    pub fn learn_episode(&mut self, counts: &[f32]) -> Result<EpisodeStats, PrefsError> {
        let episode = self.episode;
        let lml = self.log_marginal_likelihood(counts)?;
        self.update_episode(counts)?;
        Ok(EpisodeStats {
            episode,
            log_marginal_likelihood: lml,
            entropy_of_mean: self.entropy_of_mean(),
        })
    }

    /// One Thompson sample `D~ ~ Dir(c)` per row, `[rows * cols]`; see [`thompson_sample`].
    pub fn thompson_sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Vec<f32> {
        let mut out = vec![0.0; self.conc.len()];
        sample_rows(&self.conc, self.cols, rng, &mut out);
        out
    }

    /// [`Self::thompson_sample`] into `out` (`[rows * cols]`).
    pub fn thompson_sample_into<R: Rng + ?Sized>(
        &self,
        rng: &mut R,
        out: &mut [f32],
    ) -> Result<(), PrefsError> {
        if out.len() != self.conc.len() {
            return Err(PrefsError::ShapeMismatch {
                what: "sample output",
                expected: self.conc.len(),
                got: out.len(),
            });
        }
        sample_rows(&self.conc, self.cols, rng, out);
        Ok(())
    }

    /// Expected categorical `E[D_ij] = c_ij / sum_k c_ik`, `[rows * cols]`.
    pub fn mean(&self) -> Vec<f32> {
        mean_unchecked(&self.conc, self.cols)
    }

    /// `E[ln D_ij] = digamma(c_ij) - digamma(sum_k c_ik)`, `[rows * cols]`.
    pub fn expected_log(&self) -> Vec<f32> {
        expected_log_unchecked(&self.conc, self.cols)
    }

    /// Entropy `H[E[D_i]] = -sum_j p_ij ln p_ij` of each row's expected categorical, `[rows]`.
    pub fn entropy_of_mean_rows(&self) -> Vec<f64> {
        entropy_rows_unchecked(&self.conc, self.cols)
    }

    /// Mean over rows of [`Self::entropy_of_mean_rows`] (nats; `ln cols` when uniform).
    pub fn entropy_of_mean(&self) -> f64 {
        mean_f64(&self.entropy_of_mean_rows())
    }

    /// Log marginal likelihood of an episode's counts under the current concentrations; see
    /// [`log_marginal_likelihood`].
    pub fn log_marginal_likelihood(&self, counts: &[f32]) -> Result<f64, PrefsError> {
        check_counts(counts, self.conc.len())?;
        Ok(lml_unchecked(&self.conc, counts, self.cols))
    }
}

/// Checks a concentration slice: `cols >= 1`, length a positive multiple of `cols`, every value
/// finite and > 0. Returns the number of rows.
pub fn check_concentrations(conc: &[f32], cols: usize) -> Result<usize, PrefsError> {
    if cols == 0 || conc.is_empty() || !conc.len().is_multiple_of(cols) {
        return Err(PrefsError::InvalidShape {
            rows: conc.len().checked_div(cols).unwrap_or(0),
            cols,
            reason: "concentrations must be a non-empty multiple of cols >= 1",
        });
    }
    if let Some((index, &value)) = conc
        .iter()
        .enumerate()
        .find(|(_, c)| !(c.is_finite() && **c > 0.0))
    {
        return Err(PrefsError::InvalidConcentration { index, value });
    }
    Ok(conc.len() / cols)
}

/// Checks a count slice: length `len`, every value finite and >= 0.
pub fn check_counts(counts: &[f32], len: usize) -> Result<(), PrefsError> {
    if counts.len() != len {
        return Err(PrefsError::ShapeMismatch {
            what: "counts",
            expected: len,
            got: counts.len(),
        });
    }
    for (index, &value) in counts.iter().enumerate() {
        if !value.is_finite() {
            return Err(PrefsError::NonFiniteCount { index, value });
        }
        if value < 0.0 {
            return Err(PrefsError::NegativeCount { index, value });
        }
    }
    Ok(())
}

/// Expected categorical of each row: `E[D_ij] = c_ij / sum_k c_ik`.
///
/// conc: `[R * cols]` -> `[R * cols]`.
pub fn mean(conc: &[f32], cols: usize) -> Result<Vec<f32>, PrefsError> {
    check_concentrations(conc, cols)?;
    Ok(mean_unchecked(conc, cols))
}

/// Expected log of each row's categorical: `E[ln D_ij] = digamma(c_ij) - digamma(sum_k c_ik)`.
///
/// conc: `[R * cols]` -> `[R * cols]`.
pub fn expected_log(conc: &[f32], cols: usize) -> Result<Vec<f32>, PrefsError> {
    check_concentrations(conc, cols)?;
    Ok(expected_log_unchecked(conc, cols))
}

/// Entropy of each row's expected categorical: `H_i = -sum_j p_ij ln p_ij`, `p_ij = c_ij / A_i`.
///
/// conc: `[R * cols]` -> `[R]` (nats).
pub fn entropy_of_mean_rows(conc: &[f32], cols: usize) -> Result<Vec<f64>, PrefsError> {
    check_concentrations(conc, cols)?;
    Ok(entropy_rows_unchecked(conc, cols))
}

/// Mean over rows of [`entropy_of_mean_rows`]: `(1/R) sum_i H_i` (nats).
pub fn entropy_of_mean(conc: &[f32], cols: usize) -> Result<f64, PrefsError> {
    Ok(mean_f64(&entropy_of_mean_rows(conc, cols)?))
}

/// Dirichlet-multinomial log evidence of an episode's observed category counts `n` (raw counts,
/// not multiplied by `alpha`; fractional counts allowed) under concentrations `c`, summed over
/// rows:
///
/// `ln p(n | c) = sum_i [ ln G(A_i) - ln G(A_i + N_i) + sum_j (ln G(c_ij + n_ij) - ln G(c_ij)) ]`,
/// `A_i = sum_j c_ij`, `N_i = sum_j n_ij`, `G` the Gamma function.
///
/// This is the probability of the *sequence* of observations (the product of the posterior
/// predictives `(c_j + n_j^{<t}) / (A + t)`), so the multinomial coefficient `N! / prod n_j!` is
/// **not** included. conc, counts: `[R * cols]`.
pub fn log_marginal_likelihood(
    conc: &[f32],
    counts: &[f32],
    cols: usize,
) -> Result<f64, PrefsError> {
    check_concentrations(conc, cols)?;
    check_counts(counts, conc.len())?;
    Ok(lml_unchecked(conc, counts, cols))
}

/// One Thompson sample per row, `D~_i ~ Dir(c_i)`: `g_ij ~ Gamma(shape = c_ij, scale = 1)`,
/// `D~_ij = g_ij / sum_k g_ik`. Draws are floored at a tiny positive value before normalising
/// and the probabilities at [`SAMPLE_FLOOR`], so `ln D~` is always finite.
///
/// conc: `[R * cols]` -> `[R * cols]`, each row summing to 1 (up to the floor).
pub fn thompson_sample<R: Rng + ?Sized>(
    conc: &[f32],
    cols: usize,
    rng: &mut R,
) -> Result<Vec<f32>, PrefsError> {
    check_concentrations(conc, cols)?;
    let mut out = vec![0.0; conc.len()];
    sample_rows(conc, cols, rng, &mut out);
    Ok(out)
}

/// [`thompson_sample`] into `out` (`[R * cols]`), without allocating.
pub fn thompson_sample_into<R: Rng + ?Sized>(
    conc: &[f32],
    cols: usize,
    rng: &mut R,
    out: &mut [f32],
) -> Result<(), PrefsError> {
    check_concentrations(conc, cols)?;
    if out.len() != conc.len() {
        return Err(PrefsError::ShapeMismatch {
            what: "sample output",
            expected: conc.len(),
            got: out.len(),
        });
    }
    sample_rows(conc, cols, rng, out);
    Ok(())
}

/// Reward counts of an episode: `n_c = #{t : r_t = c}`.
///
/// categories: `[T]` -> `[num_categories]`.
pub fn reward_counts(categories: &[usize], num_categories: usize) -> Result<Vec<f32>, PrefsError> {
    let mut counts = vec![0.0f32; num_categories];
    for (index, &category) in categories.iter().enumerate() {
        match counts.get_mut(category) {
            Some(c) => *c += 1.0,
            None => {
                return Err(PrefsError::CategoryOutOfRange {
                    index,
                    category,
                    num_categories,
                });
            }
        }
    }
    Ok(counts)
}

/// State counts from one-hot prior samples: `n_vk = #{t : s_tv = k}`.
///
/// samples: `[T * V]` class per step and variable -> `[V * K]`.
pub fn state_counts_one_hot(
    samples: &[u16],
    vars: usize,
    classes: usize,
) -> Result<Vec<f32>, PrefsError> {
    let len = checked_len(vars, classes)?;
    if !samples.len().is_multiple_of(vars) {
        return Err(PrefsError::ShapeMismatch {
            what: "state samples (a multiple of V)",
            expected: vars * samples.len().div_ceil(vars),
            got: samples.len(),
        });
    }
    let mut counts = vec![0.0f32; len];
    for (index, &s) in samples.iter().enumerate() {
        let v = index % vars;
        let k = usize::from(s);
        if k >= classes {
            return Err(PrefsError::CategoryOutOfRange {
                index,
                category: k,
                num_categories: classes,
            });
        }
        counts[v * classes + k] += 1.0;
    }
    Ok(counts)
}

/// State counts from prior probabilities: `n_vk = sum_t p_t(v, k)`.
///
/// probs: `[T * V * K]` -> `[V * K]`. Probabilities must be finite and >= 0.
pub fn state_counts_probs(
    probs: &[f32],
    vars: usize,
    classes: usize,
) -> Result<Vec<f32>, PrefsError> {
    let len = checked_len(vars, classes)?;
    if !probs.len().is_multiple_of(len) {
        return Err(PrefsError::ShapeMismatch {
            what: "state probabilities (a multiple of V * K)",
            expected: len * probs.len().div_ceil(len),
            got: probs.len(),
        });
    }
    check_counts(probs, probs.len())?;
    let mut acc = vec![0.0f64; len];
    for step in probs.chunks_exact(len) {
        for (a, &p) in acc.iter_mut().zip(step) {
            *a += f64::from(p);
        }
    }
    Ok(acc.into_iter().map(|a| a as f32).collect())
}

/// `vars * classes`, both >= 1 and without overflow.
fn checked_len(vars: usize, classes: usize) -> Result<usize, PrefsError> {
    match vars.checked_mul(classes) {
        Some(len) if len > 0 => Ok(len),
        _ => Err(PrefsError::InvalidShape {
            rows: vars,
            cols: classes,
            reason: "V and K must be >= 1 and V * K must not overflow",
        }),
    }
}

fn check_shape(kind: PrefKind, rows: usize, cols: usize) -> Result<(), PrefsError> {
    if rows == 0 || cols == 0 {
        return Err(PrefsError::InvalidShape {
            rows,
            cols,
            reason: "rows and cols must be >= 1",
        });
    }
    if rows.checked_mul(cols).is_none() {
        return Err(PrefsError::InvalidShape {
            rows,
            cols,
            reason: "rows * cols overflows",
        });
    }
    if kind == PrefKind::Reward && rows != 1 {
        return Err(PrefsError::InvalidShape {
            rows,
            cols,
            reason: "reward preferences have one row",
        });
    }
    Ok(())
}

/// `c + alpha * n`, computed in f64.
fn add_scaled(conc: &[f32], alpha: f64, counts: &[f32]) -> Vec<f32> {
    conc.iter()
        .zip(counts)
        .map(|(&c, &n)| (f64::from(c) + alpha * f64::from(n)) as f32)
        .collect()
}

fn mean_f64(xs: &[f64]) -> f64 {
    if xs.is_empty() {
        0.0
    } else {
        xs.iter().sum::<f64>() / xs.len() as f64
    }
}

fn row_sum(row: &[f32]) -> f64 {
    row.iter().map(|&c| f64::from(c)).sum()
}

fn mean_unchecked(conc: &[f32], cols: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(conc.len());
    for row in conc.chunks_exact(cols) {
        let a = row_sum(row);
        out.extend(row.iter().map(|&c| (f64::from(c) / a) as f32));
    }
    out
}

fn expected_log_unchecked(conc: &[f32], cols: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(conc.len());
    for row in conc.chunks_exact(cols) {
        let psi_a = digamma(row_sum(row));
        out.extend(row.iter().map(|&c| (digamma(f64::from(c)) - psi_a) as f32));
    }
    out
}

fn entropy_rows_unchecked(conc: &[f32], cols: usize) -> Vec<f64> {
    conc.chunks_exact(cols)
        .map(|row| {
            let a = row_sum(row);
            row.iter()
                .map(|&c| {
                    let p = f64::from(c) / a;
                    if p > 0.0 { -p * p.ln() } else { 0.0 }
                })
                .sum()
        })
        .collect()
}

fn lml_unchecked(conc: &[f32], counts: &[f32], cols: usize) -> f64 {
    conc.chunks_exact(cols)
        .zip(counts.chunks_exact(cols))
        .map(|(c_row, n_row)| {
            let a = row_sum(c_row);
            let n_total = row_sum(n_row);
            let per_class: f64 = c_row
                .iter()
                .zip(n_row)
                .map(|(&c, &n)| {
                    let (c, n) = (f64::from(c), f64::from(n));
                    if n == 0.0 {
                        0.0
                    } else {
                        ln_gamma(c + n) - ln_gamma(c)
                    }
                })
                .sum();
            ln_gamma(a) - ln_gamma(a + n_total) + per_class
        })
        .sum()
}

/// Dirichlet draws per row; `conc` must already be checked, `out` of the same length.
fn sample_rows<R: Rng + ?Sized>(conc: &[f32], cols: usize, rng: &mut R, out: &mut [f32]) {
    let mut g = vec![0.0f64; cols];
    for (c_row, o_row) in conc.chunks_exact(cols).zip(out.chunks_exact_mut(cols)) {
        let mut sum = 0.0f64;
        for (gi, &c) in g.iter_mut().zip(c_row) {
            // Concentrations are checked finite and > 0, so Gamma::new cannot fail; a failure
            // would fall back to the floor rather than panic.
            let draw = Gamma::new(f64::from(c), 1.0)
                .map(|d| d.sample(rng))
                .unwrap_or(GAMMA_FLOOR);
            *gi = if draw.is_finite() {
                draw.max(GAMMA_FLOOR)
            } else {
                GAMMA_FLOOR
            };
            sum += *gi;
        }
        for (o, &gi) in o_row.iter_mut().zip(&g) {
            *o = ((gi / sum) as f32).max(SAMPLE_FLOOR);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const EULER_GAMMA: f64 = 0.577_215_664_901_532_9;

    fn cfg(short_term: ShortTerm, k: u32, alpha: f32) -> PrefConfig {
        PrefConfig {
            alpha,
            short_term,
            k,
            ..PrefConfig::default()
        }
    }

    fn assert_close(a: f64, b: f64, tol: f64) {
        assert!((a - b).abs() <= tol, "{a} vs {b} (tol {tol})");
    }

    #[test]
    fn config_defaults_and_validation() {
        let c = PrefConfig::default();
        assert_eq!((c.alpha, c.init, c.k), (1.0, 1.0, 5));
        assert_eq!(c.short_term, ShortTerm::None);
        assert_eq!(c.state_counts, StateCounts::OneHot);
        assert!(c.validate().is_ok());
        let e = PrefConfig {
            alpha: 0.0,
            ..c.clone()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "agent.prefs.alpha");
        let e = PrefConfig {
            alpha: f32::NAN,
            ..c.clone()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "agent.prefs.alpha");
        let e = PrefConfig {
            init: -1.0,
            ..c.clone()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "agent.prefs.init");
        let e = PrefConfig { k: 0, ..c.clone() }.validate().unwrap_err();
        assert_eq!(e.field, "agent.prefs.k");
        assert!(matches!(
            Dirichlet::reward(4, &PrefConfig { k: 0, ..c }),
            Err(PrefsError::Config(_))
        ));
    }

    #[test]
    fn config_toml_names_and_unknown_fields() {
        let c: PrefConfig =
            toml::from_str("alpha = 0.5\nshort_term = \"window\"\nk = 3\nstate_counts = \"probs\"")
                .unwrap();
        assert_eq!(c.alpha, 0.5);
        assert_eq!(c.init, 1.0);
        assert_eq!(c.short_term, ShortTerm::Window);
        assert_eq!(c.k, 3);
        assert_eq!(c.state_counts, StateCounts::Probs);
        let r: PrefConfig = toml::from_str("short_term = \"reset\"").unwrap();
        assert_eq!(r.short_term, ShortTerm::Reset);
        let n: PrefConfig =
            toml::from_str("short_term = \"none\"\nstate_counts = \"one_hot\"").unwrap();
        assert_eq!(n, PrefConfig::default());
        assert!(toml::from_str::<PrefConfig>("alpa = 1.0").is_err());
        assert!(toml::from_str::<PrefConfig>("short_term = \"sliding\"").is_err());
    }

    #[test]
    fn shapes_are_checked() {
        let c = PrefConfig::default();
        assert!(matches!(
            Dirichlet::new(PrefKind::Reward, 2, 4, &c),
            Err(PrefsError::InvalidShape { .. })
        ));
        assert!(matches!(
            Dirichlet::state(0, 4, &c),
            Err(PrefsError::InvalidShape { .. })
        ));
        assert!(matches!(
            Dirichlet::state(3, 0, &c),
            Err(PrefsError::InvalidShape { .. })
        ));
        let d = Dirichlet::state(3, 4, &c).unwrap();
        assert_eq!(
            (d.kind(), d.rows(), d.cols(), d.episode()),
            (PrefKind::State, 3, 4, 0)
        );
        assert_eq!(d.concentrations(), &[1.0; 12]);
    }

    #[test]
    fn mean_and_expected_log_known_values() {
        let conc = [1.0, 2.0, 3.0];
        let m = mean(&conc, 3).unwrap();
        for (got, want) in m.iter().zip([1.0 / 6.0, 2.0 / 6.0, 3.0 / 6.0]) {
            assert_close(f64::from(*got), want, 1e-7);
        }
        // psi(1) = -g, psi(2) = 1 - g, psi(3) = 3/2 - g, psi(6) = 1 + 1/2 + 1/3 + 1/4 + 1/5 - g.
        let psi6 = 1.0 + 0.5 + 1.0 / 3.0 + 0.25 + 0.2 - EULER_GAMMA;
        let want = [
            -EULER_GAMMA - psi6,
            1.0 - EULER_GAMMA - psi6,
            1.5 - EULER_GAMMA - psi6,
        ];
        let el = expected_log(&conc, 3).unwrap();
        for (got, want) in el.iter().zip(want) {
            assert_close(f64::from(*got), want, 1e-6);
        }
        assert_close(want[0], -2.283_333_333, 1e-8);
        // The store gives the same, per row.
        let mut d = Dirichlet::state(2, 3, &PrefConfig::default()).unwrap();
        d.update_episode(&[0.0, 1.0, 2.0, 0.0, 1.0, 2.0]).unwrap();
        assert_eq!(d.mean(), [m.clone(), m].concat());
        assert_eq!(d.expected_log(), [el.clone(), el].concat());
    }

    #[test]
    fn entropy_of_uniform_is_ln_k() {
        for k in [2usize, 4, 64] {
            let d = Dirichlet::state(5, k, &PrefConfig::default()).unwrap();
            assert_close(d.entropy_of_mean(), (k as f64).ln(), 1e-12);
            for h in d.entropy_of_mean_rows() {
                assert_close(h, (k as f64).ln(), 1e-12);
            }
        }
        // Mean over rows: one uniform row over 2 (ln 2) and one row (1, 3) -> p = (1/4, 3/4).
        let h1 = -(0.25f64 * 0.25f64.ln() + 0.75 * 0.75f64.ln());
        assert_close(
            entropy_of_mean(&[1.0, 1.0, 1.0, 3.0], 2).unwrap(),
            (2f64.ln() + h1) / 2.0,
            1e-12,
        );
    }

    #[test]
    fn thompson_sample_means_converge() {
        let conc = [1.0, 2.0, 3.0, 10.0, 0.5, 0.5];
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let draws = 20_000;
        let mut acc = [0.0f64; 6];
        for _ in 0..draws {
            let s = thompson_sample(&conc, 3, &mut rng).unwrap();
            for row in s.chunks_exact(3) {
                assert_close(row.iter().map(|&x| f64::from(x)).sum(), 1.0, 1e-5);
            }
            for (a, x) in acc.iter_mut().zip(&s) {
                assert!(*x >= SAMPLE_FLOOR && *x <= 1.0);
                *a += f64::from(*x);
            }
        }
        let want = mean(&conc, 3).unwrap();
        for (a, w) in acc.iter().zip(want) {
            assert_close(a / f64::from(draws), f64::from(w), 0.01);
        }
    }

    #[test]
    fn thompson_sample_is_seeded_and_store_matches_free_function() {
        let mut d = Dirichlet::state(3, 4, &PrefConfig::default()).unwrap();
        d.update_episode(&[0.0, 1.0, 2.0, 3.0, 1.0, 1.0, 0.0, 0.0, 5.0, 0.0, 0.0, 0.0])
            .unwrap();
        let a = d.thompson_sample(&mut ChaCha8Rng::seed_from_u64(3));
        let b = thompson_sample(d.concentrations(), 4, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
        let mut c = vec![0.0; 12];
        d.thompson_sample_into(&mut ChaCha8Rng::seed_from_u64(3), &mut c)
            .unwrap();
        assert_eq!(a, b);
        assert_eq!(a, c);
        assert_ne!(a, d.thompson_sample(&mut ChaCha8Rng::seed_from_u64(4)));
        assert!(
            d.thompson_sample_into(&mut ChaCha8Rng::seed_from_u64(3), &mut [0.0; 3])
                .is_err()
        );
    }

    #[test]
    fn thompson_sample_tiny_concentrations_stay_finite_in_log() {
        let conc = [1e-30, 1e-30, 1e-30, 1e-3];
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..100 {
            let s = thompson_sample(&conc, 4, &mut rng).unwrap();
            assert!(s.iter().all(|x| x.ln().is_finite()), "{s:?}");
        }
    }

    #[test]
    fn update_adds_alpha_times_counts() {
        let c = cfg(ShortTerm::None, 5, 0.5);
        let mut d = Dirichlet::reward(4, &c).unwrap();
        d.update_episode(&[2.0, 0.0, 1.0, 4.0]).unwrap();
        assert_eq!(d.concentrations(), &[2.0, 1.0, 1.5, 3.0]);
        d.update_episode_at(1, &[1.0, 1.0, 0.0, 0.0]).unwrap();
        assert_eq!(d.concentrations(), &[2.5, 1.5, 1.5, 3.0]);
        assert_eq!(d.episode(), 2);
        let before = d.clone();
        assert_eq!(
            d.update_episode_at(1, &[1.0; 4]),
            Err(PrefsError::EpisodeMismatch {
                expected: 2,
                got: 1
            })
        );
        assert_eq!(d, before);
    }

    /// Counts of episode `e` in a 1 x 2 store: `[e + 1, 0]`.
    fn episode_counts(e: u64) -> [f32; 2] {
        [(e + 1) as f32, 0.0]
    }

    #[test]
    fn reset_mode_restarts_every_k_episodes() {
        let mut d = Dirichlet::reward(2, &cfg(ShortTerm::Reset, 3, 1.0)).unwrap();
        // After applying episode e, c0 = 1 + sum of (j + 1) for j from 3*floor(e/3) to e.
        let want = [2.0, 4.0, 7.0, 5.0, 10.0, 16.0, 8.0];
        for (e, w) in want.iter().enumerate() {
            let e = e as u64;
            d.update_episode(&episode_counts(e)).unwrap();
            assert_eq!(d.concentrations(), &[*w, 1.0], "after episode {e}");
            assert_eq!(d.episode(), e + 1);
        }
    }

    #[test]
    fn window_mode_keeps_last_k_episodes() {
        let mut d = Dirichlet::reward(2, &cfg(ShortTerm::Window, 3, 2.0)).unwrap();
        for e in 0..8u64 {
            d.update_episode(&episode_counts(e)).unwrap();
            let first = e.saturating_sub(2);
            let sum: u64 = (first..=e).map(|j| j + 1).sum();
            assert_eq!(
                d.concentrations(),
                &[1.0 + 2.0 * sum as f32, 1.0],
                "after episode {e}"
            );
        }
    }

    #[test]
    fn reset_and_window_with_k_one_agree() {
        let mut r = Dirichlet::reward(2, &cfg(ShortTerm::Reset, 1, 1.0)).unwrap();
        let mut w = Dirichlet::reward(2, &cfg(ShortTerm::Window, 1, 1.0)).unwrap();
        for e in 0..5 {
            r.update_episode(&episode_counts(e)).unwrap();
            w.update_episode(&episode_counts(e)).unwrap();
            assert_eq!(r.concentrations(), w.concentrations());
            assert_eq!(r.concentrations(), &[(e + 2) as f32, 1.0]);
        }
    }

    #[test]
    fn checkpoint_round_trip_is_exact() {
        for mode in [ShortTerm::None, ShortTerm::Reset, ShortTerm::Window] {
            let mut d = Dirichlet::state(3, 4, &cfg(mode, 2, 0.3)).unwrap();
            let mut twin = d.clone();
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let counts: Vec<Vec<f32>> = (0..5)
                .map(|_| (0..12).map(|_| rng.random_range(0.0..3.0f32)).collect())
                .collect();
            for c in &counts[..3] {
                d.update_episode(c).unwrap();
            }
            let json = serde_json::to_string(&d).unwrap();
            let from_json: Dirichlet = serde_json::from_str(&json).unwrap();
            let bin = bincode::serde::encode_to_vec(&d, bincode::config::standard()).unwrap();
            let (from_bin, _): (Dirichlet, usize) =
                bincode::serde::decode_from_slice(&bin, bincode::config::standard()).unwrap();
            assert_eq!(from_json, d);
            assert_eq!(from_bin, d);
            // The restored store continues exactly like one that never stopped.
            let mut restored = from_json;
            for c in &counts {
                twin.update_episode(c).unwrap();
            }
            for c in &counts[3..] {
                d.update_episode(c).unwrap();
                restored.update_episode(c).unwrap();
            }
            assert_eq!(restored, d);
            assert_eq!(restored, twin);
        }
    }

    #[test]
    fn corrupt_checkpoints_are_rejected() {
        let mut d = Dirichlet::reward(2, &cfg(ShortTerm::Window, 2, 1.0)).unwrap();
        d.update_episode(&[1.0, 0.0]).unwrap();
        let good: DirichletState = d.into();
        let bad = |f: &dyn Fn(&mut DirichletState)| {
            let mut s = good.clone();
            f(&mut s);
            Dirichlet::try_from(s)
        };
        assert!(bad(&|_| {}).is_ok());
        assert!(bad(&|s| s.concentrations[0] = -1.0).is_err());
        assert!(bad(&|s| s.concentrations.push(1.0)).is_err());
        assert!(bad(&|s| s.window.clear()).is_err());
        assert!(bad(&|s| s.window[0][1] = f32::NAN).is_err());
        assert!(bad(&|s| s.window[0].push(1.0)).is_err());
        assert!(bad(&|s| s.config.short_term = ShortTerm::None).is_err());
        assert!(bad(&|s| s.rows = 2).is_err());
        let json = serde_json::to_string(&good)
            .unwrap()
            .replace("\"episode\":1", "\"episode\":0");
        assert!(serde_json::from_str::<Dirichlet>(&json).is_err());
    }

    #[test]
    fn marginal_likelihood_hand_values() {
        // c = [1, 1], counts [2, 0]: P = 1/2 * 2/3 = 1/3.
        assert_close(
            log_marginal_likelihood(&[1.0, 1.0], &[2.0, 0.0], 2).unwrap(),
            (1.0f64 / 3.0).ln(),
            1e-12,
        );
        // c = [1, 1], counts [1, 1]: P(a then b) = 1/2 * 1/3 = 1/6.
        assert_close(
            log_marginal_likelihood(&[1.0, 1.0], &[1.0, 1.0], 2).unwrap(),
            (1.0f64 / 6.0).ln(),
            1e-12,
        );
        // c = [2, 1, 1], counts [1, 0, 2]: 2/4 * 1/5 * 2/6 = 1/30; two rows sum.
        let lml = log_marginal_likelihood(
            &[2.0, 1.0, 1.0, 1.0, 1.0, 1.0],
            &[1.0, 0.0, 2.0, 0.0, 0.0, 0.0],
            3,
        )
        .unwrap();
        assert_close(lml, (1.0f64 / 30.0).ln(), 1e-12);
        // Nothing observed: evidence 1.
        assert_close(
            log_marginal_likelihood(&[3.0, 1.0], &[0.0, 0.0], 2).unwrap(),
            0.0,
            1e-12,
        );
    }

    #[test]
    fn learn_episode_scores_before_updating() {
        let mut d = Dirichlet::reward(2, &PrefConfig::default()).unwrap();
        let stats = d.learn_episode(&[2.0, 0.0]).unwrap();
        assert_eq!(stats.episode, 0);
        assert_close(stats.log_marginal_likelihood, (1.0f64 / 3.0).ln(), 1e-12);
        assert_eq!(d.concentrations(), &[3.0, 1.0]);
        let h = -(0.75f64 * 0.75f64.ln() + 0.25 * 0.25f64.ln());
        assert_close(stats.entropy_of_mean, h, 1e-12);
        assert_eq!(d.episode(), 1);
    }

    #[test]
    fn bad_counts_leave_state_unchanged() {
        for mode in [ShortTerm::None, ShortTerm::Reset, ShortTerm::Window] {
            let mut d = Dirichlet::state(2, 2, &cfg(mode, 2, 2.0)).unwrap();
            d.update_episode(&[1.0, 2.0, 3.0, 4.0]).unwrap();
            let before = d.clone();
            assert!(matches!(
                d.update_episode(&[1.0; 3]),
                Err(PrefsError::ShapeMismatch { .. })
            ));
            assert!(matches!(
                d.update_episode(&[1.0, f32::NAN, 0.0, 0.0]),
                Err(PrefsError::NonFiniteCount { index: 1, .. })
            ));
            assert!(matches!(
                d.update_episode(&[1.0, 0.0, f32::INFINITY, 0.0]),
                Err(PrefsError::NonFiniteCount { index: 2, .. })
            ));
            assert!(matches!(
                d.update_episode(&[1.0, 0.0, 0.0, -0.5]),
                Err(PrefsError::NegativeCount { index: 3, .. })
            ));
            // Finite counts whose update overflows f32 (alpha = 2).
            assert!(matches!(
                d.update_episode(&[f32::MAX, 0.0, 0.0, 0.0]),
                Err(PrefsError::InvalidConcentration { .. })
            ));
            assert!(d.learn_episode(&[-1.0; 4]).is_err());
            assert!(d.log_marginal_likelihood(&[1.0; 5]).is_err());
            assert_eq!(d, before);
        }
    }

    #[test]
    fn free_functions_reject_bad_concentrations() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert!(mean(&[1.0, 0.0], 2).is_err());
        assert!(expected_log(&[1.0, f32::NAN], 2).is_err());
        assert!(entropy_of_mean(&[1.0, 1.0, 1.0], 2).is_err());
        assert!(thompson_sample(&[], 2, &mut rng).is_err());
        assert!(thompson_sample(&[1.0, 1.0], 0, &mut rng).is_err());
        assert!(log_marginal_likelihood(&[1.0, -1.0], &[0.0, 0.0], 2).is_err());
        assert!(thompson_sample_into(&[1.0, 1.0], 2, &mut rng, &mut [0.0; 3]).is_err());
    }

    #[test]
    fn count_helpers() {
        assert_eq!(
            reward_counts(&[0, 2, 2, 3, 0, 0], 4).unwrap(),
            vec![3.0, 0.0, 2.0, 1.0]
        );
        assert_eq!(
            reward_counts(&[0, 4], 4),
            Err(PrefsError::CategoryOutOfRange {
                index: 1,
                category: 4,
                num_categories: 4
            })
        );
        // T = 3 steps, V = 2 variables, K = 3 classes.
        let samples = [0u16, 2, 1, 2, 0, 0];
        assert_eq!(
            state_counts_one_hot(&samples, 2, 3).unwrap(),
            vec![2.0, 1.0, 0.0, 1.0, 0.0, 2.0]
        );
        assert!(state_counts_one_hot(&samples, 4, 3).is_err());
        assert!(state_counts_one_hot(&[0, 3], 2, 3).is_err());
        // T = 2, V = 1, K = 2.
        assert_eq!(
            state_counts_probs(&[0.25, 0.75, 0.5, 0.5], 1, 2).unwrap(),
            vec![0.75, 1.25]
        );
        assert!(state_counts_probs(&[0.25, 0.75, 0.5], 1, 2).is_err());
        assert!(state_counts_probs(&[0.25, -0.75], 1, 2).is_err());
        assert!(state_counts_probs(&[], 0, 2).is_err());
    }

    fn arb_mode() -> impl Strategy<Value = ShortTerm> {
        prop_oneof![
            Just(ShortTerm::None),
            Just(ShortTerm::Reset),
            Just(ShortTerm::Window)
        ]
    }

    proptest! {
        #[test]
        fn long_term_concentrations_never_decrease(
            alpha in 0.01f32..10.0,
            episodes in prop::collection::vec(prop::collection::vec(0.0f32..50.0, 6), 1..20),
        ) {
            let mut d = Dirichlet::state(2, 3, &cfg(ShortTerm::None, 5, alpha)).unwrap();
            for counts in &episodes {
                let before = d.concentrations().to_vec();
                d.update_episode(counts).unwrap();
                for (b, a) in before.iter().zip(d.concentrations()) {
                    prop_assert!(a >= b);
                }
            }
        }

        #[test]
        fn short_term_matches_its_definition(
            mode in arb_mode(),
            k in 1u32..6,
            episodes in prop::collection::vec(prop::collection::vec(0u8..20, 3), 1..25),
        ) {
            let mut d = Dirichlet::reward(3, &cfg(mode, k, 1.0)).unwrap();
            let k = k as usize;
            for (e, counts) in episodes.iter().enumerate() {
                let counts: Vec<f32> = counts.iter().map(|&n| f32::from(n)).collect();
                d.update_episode(&counts).unwrap();
                let first = match mode {
                    ShortTerm::None => 0,
                    ShortTerm::Reset => e / k * k,
                    ShortTerm::Window => (e + 1).saturating_sub(k),
                };
                for j in 0..3 {
                    let sum: f32 = episodes[first..=e].iter().map(|c| f32::from(c[j])).sum();
                    prop_assert_eq!(d.concentrations()[j], 1.0 + sum);
                }
            }
        }

        #[test]
        fn marginal_likelihood_is_the_sequential_predictive(
            conc in prop::collection::vec(0.1f32..5.0, 3),
            seq in prop::collection::vec(0usize..3, 0..30),
        ) {
            // ln p(r_1..r_T) = sum_t ln (c_{r_t} + n_{r_t}^{<t}) / (A + t - 1).
            let mut seen = [0.0f64; 3];
            let a: f64 = conc.iter().map(|&c| f64::from(c)).sum();
            let mut want = 0.0;
            for (t, &r) in seq.iter().enumerate() {
                want += ((f64::from(conc[r]) + seen[r]) / (a + t as f64)).ln();
                seen[r] += 1.0;
            }
            let counts = reward_counts(&seq, 3).unwrap();
            let got = log_marginal_likelihood(&conc, &counts, 3).unwrap();
            prop_assert!((got - want).abs() <= 1e-9 * (1.0 + want.abs()), "{} vs {}", got, want);
        }
    }
}
