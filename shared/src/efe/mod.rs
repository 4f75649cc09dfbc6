//! Expected free energy (EFE) terms and the random-shooting planner.
//!
//! # Sign convention
//! `G(pi, tau)` is *minimised*: a lower `G` means more information gained and preferences better
//! satisfied. Information gains and the expected log preference therefore enter `G` with a minus
//! sign, ambiguity and risk with a plus sign. The planner scores a candidate by
//! `score = -sum_tau G(pi, tau)` and executes the first action of the highest score
//! (paper Algorithm 2).
//!
//! # Terms (paper section 4 and appendix "Expected free energy for pepper")
//! Each term is a function of one candidate's outputs of one imagined step
//! ([`crate::infer::ImaginedStep`]):
//! - [`state_info_gain`] (Eq. 4b): `KL[q(s|h,o_hat) || p(s|h)]`, summed over variables;
//! - [`parameter_info_gain`] (Eq. 4c / 5c): variance of the ensemble's predictions over members,
//!   averaged over embedding dimensions;
//! - [`reward_utility`] (Eq. 4a): `E_{q(r|h,s)}[ln C~]`, `C~ ~ Dir(c)` a Thompson sample;
//! - [`ambiguity`] (Eq. 5a): `H[p(o|h,s)]` for independent Bernoulli pixels;
//! - [`state_risk`] (Eq. 5b): `ln q(s|h) - ln D~(s)` for the sampled `s`, `D~_v ~ Dir(d_v)`.
//!
//! [`Objective`] combines them into `G` for the three agents of the paper.

pub mod planner;

pub use planner::{Decision, PlanError, Planner, PlannerConfig, ScoreSummary, TermMeans};

use crate::field_error::ConfigError;
use crate::infer::kernels::ln;
use crate::infer::simd;

/// Probabilities are floored at this value before taking logarithms.
pub const PROB_FLOOR: f32 = 1e-30;

/// State information gain (Eq. 4b), the KL divergence of the posterior from the prior summed
/// over latent variables:
/// `IG_s = sum_v sum_k q_vk (ln q_vk - ln p_vk)`,
/// `q = q(s|h, enc(o_hat))`, `p = p(s|h)`. `post`, `prior`: `[V*K]`. Terms with `q_vk = 0`
/// contribute 0; `p` is floored at [`PROB_FLOOR`]. Enters `G` as `-IG_s`.
#[inline]
pub fn state_info_gain(post: &[f32], prior: &[f32]) -> f32 {
    simd::kl_sum(post, prior, PROB_FLOOR)
}

/// Parameter information gain (Eq. 4c / 5c), approximated by the disagreement of the deep
/// ensemble: the population variance over the `M` members, averaged over the `E` dimensions,
/// `IG_theta = (1/E) sum_e (1/M) sum_m (x_me - mean_m x_me)^2
///           = (1/(E M^2)) sum_e sum_{m<m'} (x_me - x_m'e)^2`.
///
/// `ensemble_pred`: `[M*N*E]` (member outermost, as in [`crate::infer::ImaginedStep`]); the value
/// is for candidate `candidate` of `candidates` (`N`). Enters `G` as `-IG_theta`.
#[inline]
pub fn parameter_info_gain(
    ensemble_pred: &[f32],
    members: usize,
    candidates: usize,
    candidate: usize,
) -> f32 {
    if members < 2 || candidates == 0 || candidate >= candidates {
        return 0.0;
    }
    let e = ensemble_pred.len() / (members * candidates);
    if e == 0 {
        return 0.0;
    }
    let row = |m: usize| {
        let at = (m * candidates + candidate) * e;
        &ensemble_pred[at..at + e]
    };
    let mut sum = 0.0;
    for m in 0..members {
        let a = row(m);
        for m2 in m + 1..members {
            for (x, y) in a.iter().zip(row(m2)) {
                sum += (x - y) * (x - y);
            }
        }
    }
    sum / (e as f32 * (members * members) as f32)
}

/// Reward utility (Eq. 4a), the expected log preference of the predicted reward category:
/// `U = E_{q(r|h,s)}[ln C~] = sum_c q(r = c | h, s) ln C~_c`, with `C~ ~ Dir(c)` a Thompson
/// sample of the reward preferences. `reward_probs`, `ln_c_tilde`: `[C]`. Enters `G` as `-U`
/// (`-E[ln P(r|C~)]`).
#[inline]
pub fn reward_utility(reward_probs: &[f32], ln_c_tilde: &[f32]) -> f32 {
    reward_probs
        .iter()
        .zip(ln_c_tilde)
        .map(|(q, l)| q * l)
        .sum()
}

/// Ambiguity (Eq. 5a), the entropy of the observation model, in closed form for independent
/// Bernoulli pixels with means `p_j`:
/// `H[p(o|h,s)] = -sum_j [p_j ln p_j + (1 - p_j) ln(1 - p_j)]`.
/// `obs_probs`: `[O]`, each clamped to `[PROB_FLOOR, 1 - 1e-7]` (so a pixel of mean 0 or 1
/// contributes about 0). Enters `G` as `+H`.
#[inline]
pub fn ambiguity(obs_probs: &[f32]) -> f32 {
    simd::bernoulli_entropy_sum(obs_probs, PROB_FLOOR)
}

/// Ambiguity (Eq. 5a) of a fixed-variance Gaussian image likelihood over `obs_len` values of
/// standard deviation `sd` (`model.image_gaussian_sd`), the same for every state:
/// `H[p(o|h,s)] = O (ln(2 pi e) / 2 + ln sd)`.
pub fn gaussian_ambiguity(obs_len: usize, sd: f32) -> f32 {
    obs_len as f32 * (0.5 * (2.0 * std::f32::consts::PI * std::f32::consts::E).ln() + sd.ln())
}

/// State risk (Eq. 5b) for the sampled state `s`, summed over variables:
/// `R = sum_v [ln q(s_v | h) - ln D~_v(s_v)]`, with `q(s|h)` the prior of the imagined step and
/// `D~_v ~ Dir(d_v)` a Thompson sample of the state preferences of variable `v`.
/// `prior_probs`, `ln_d_tilde`: `[V*K]`; `sample`: `[V]`. Enters `G` as `+R`.
#[inline]
pub fn state_risk(prior_probs: &[f32], sample: &[u16], ln_d_tilde: &[f32]) -> f32 {
    let v = sample.len();
    if v == 0 {
        return 0.0;
    }
    let k = prior_probs.len() / v;
    let mut r = 0.0;
    for (var, &s) in sample.iter().enumerate() {
        let at = var * k + usize::from(s).min(k.saturating_sub(1));
        if let (Some(&q), Some(&ld)) = (prior_probs.get(at), ln_d_tilde.get(at)) {
            r += ln(q.max(PROB_FLOOR)) - ld;
        }
    }
    r
}

/// Which expected free energy an agent minimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// The baseline EFE agent (Eq. 2, information terms only):
    /// `G = -IG_s - IG_theta`.
    Efe,
    /// Reward preferences (Eq. 4): `G = -E[ln C~] - IG_s - IG_theta`.
    Reward,
    /// State preferences (Eq. 5): `G = H[p(o|h,s)] + (ln q(s|h) - ln D~(s)) - IG_theta`.
    State,
}

impl Objective {
    /// The objective's name as written in configs (`efe`, `reward`, `state`).
    pub fn name(self) -> &'static str {
        match self {
            Objective::Efe => "efe",
            Objective::Reward => "reward",
            Objective::State => "state",
        }
    }

    /// Which terms `G` uses under this objective.
    pub fn uses(self) -> TermSet {
        match self {
            Objective::Efe => TermSet {
                state_ig: true,
                param_ig: true,
                ..TermSet::default()
            },
            Objective::Reward => TermSet {
                state_ig: true,
                param_ig: true,
                reward: true,
                ..TermSet::default()
            },
            Objective::State => TermSet {
                param_ig: true,
                ambiguity: true,
                risk: true,
                ..TermSet::default()
            },
        }
    }
}

/// A set of EFE terms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TermSet {
    /// [`state_info_gain`].
    pub state_ig: bool,
    /// [`parameter_info_gain`].
    pub param_ig: bool,
    /// [`reward_utility`].
    pub reward: bool,
    /// [`ambiguity`].
    pub ambiguity: bool,
    /// [`state_risk`].
    pub risk: bool,
}

/// Weight of each term in `G` (default 1 each; TOML `[planner.weights]`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TermWeights {
    /// Weight of the state information gain.
    pub state_info_gain: f32,
    /// Weight of the parameter information gain.
    pub parameter_info_gain: f32,
    /// Weight of the reward utility.
    pub reward: f32,
    /// Weight of the ambiguity.
    pub ambiguity: f32,
    /// Weight of the state risk.
    pub risk: f32,
}

impl Default for TermWeights {
    fn default() -> Self {
        Self {
            state_info_gain: 1.0,
            parameter_info_gain: 1.0,
            reward: 1.0,
            ambiguity: 1.0,
            risk: 1.0,
        }
    }
}

impl TermWeights {
    /// Every weight must be finite and non-negative; `prefix` names the section (e.g.
    /// `planner.weights`).
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        for (name, w) in [
            ("state_info_gain", self.state_info_gain),
            ("parameter_info_gain", self.parameter_info_gain),
            ("reward", self.reward),
            ("ambiguity", self.ambiguity),
            ("risk", self.risk),
        ] {
            if !(w.is_finite() && w >= 0.0) {
                return Err(ConfigError::new(
                    format!("{prefix}.{name}"),
                    w,
                    "a finite number >= 0",
                ));
            }
        }
        Ok(())
    }
}

/// The raw EFE terms of one candidate at one imagined step (terms an objective does not use are
/// left at 0 by the planner).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Terms {
    /// `IG_s`, [`state_info_gain`].
    pub state_info_gain: f32,
    /// `IG_theta`, [`parameter_info_gain`].
    pub parameter_info_gain: f32,
    /// `E[ln C~]`, [`reward_utility`].
    pub reward_utility: f32,
    /// `H[p(o|h,s)]`, [`ambiguity`].
    pub ambiguity: f32,
    /// `ln q(s|h) - ln D~(s)`, [`state_risk`].
    pub risk: f32,
}

/// `G(pi, tau)` of one candidate at one step under `objective` with term weights `w`:
/// - `Efe`: `G = -w_s IG_s - w_theta IG_theta`;
/// - `Reward`: `G = -w_r E[ln C~] - w_s IG_s - w_theta IG_theta`;
/// - `State`: `G = w_a H + w_risk R - w_theta IG_theta`.
#[inline]
pub fn free_energy(objective: Objective, w: &TermWeights, t: &Terms) -> f32 {
    let info = -w.state_info_gain * t.state_info_gain;
    let param = -w.parameter_info_gain * t.parameter_info_gain;
    match objective {
        Objective::Efe => info + param,
        Objective::Reward => -w.reward * t.reward_utility + info + param,
        Objective::State => w.ambiguity * t.ambiguity + w.risk * t.risk + param,
    }
}

/// The Thompson sample of the preferences a decision uses, as log probabilities.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum PrefSample {
    /// No learnt preferences (the EFE agent).
    None,
    /// `ln C~`, `[C]`, `C~ ~ Dir(c)`.
    Reward(Vec<f32>),
    /// `ln D~`, `[V*K]`, `D~_v ~ Dir(d_v)` per variable.
    State(Vec<f32>),
}

impl PrefSample {
    /// `ln C~` from a sampled categorical `C~` (floored at [`PROB_FLOOR`]).
    pub fn reward_from_probs(probs: &[f32]) -> Self {
        PrefSample::Reward(probs.iter().map(|&p| p.max(PROB_FLOOR).ln()).collect())
    }

    /// `ln D~` from sampled categoricals `D~` (`[V*K]`, floored at [`PROB_FLOOR`]).
    pub fn state_from_probs(probs: &[f32]) -> Self {
        PrefSample::State(probs.iter().map(|&p| p.max(PROB_FLOOR).ln()).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kl_of_equal_distributions_is_zero_and_positive_otherwise() {
        let p = [0.2, 0.3, 0.5, 0.25, 0.25, 0.5];
        assert!(state_info_gain(&p, &p).abs() < 1e-6);
        let q = [0.6, 0.2, 0.2, 0.25, 0.25, 0.5];
        let want =
            0.6 * (0.6_f32 / 0.2).ln() + 0.2 * (0.2_f32 / 0.3).ln() + 0.2 * (0.2_f32 / 0.5).ln();
        assert!((state_info_gain(&q, &p) - want).abs() < 1e-5);
        assert!(state_info_gain(&q, &p) > 0.0);
    }

    #[test]
    fn bernoulli_entropy_closed_form() {
        assert!((ambiguity(&[0.5]) - std::f32::consts::LN_2).abs() < 1e-6);
        assert!((ambiguity(&[0.5; 10]) - 10.0 * std::f32::consts::LN_2).abs() < 1e-5);
        assert!(ambiguity(&[0.0, 1.0]).abs() < 1e-5);
        let p = 0.1_f32;
        let want = -(p * p.ln() + (1.0 - p) * (1.0 - p).ln());
        assert!((ambiguity(&[p]) - want).abs() < 1e-6);
    }

    #[test]
    fn ensemble_variance_is_population_variance_over_members() {
        // M = 3 members, N = 2 candidates, E = 2 dims; candidate 1 disagrees, candidate 0 agrees.
        let m0 = [1.0, 1.0, 0.0, 2.0];
        let m1 = [1.0, 1.0, 3.0, 2.0];
        let m2 = [1.0, 1.0, 6.0, 2.0];
        let preds: Vec<f32> = [m0, m1, m2].concat();
        assert_eq!(parameter_info_gain(&preds, 3, 2, 0), 0.0);
        // dim 0 values 0,3,6: var 6; dim 1 constant: var 0; mean 3.
        assert!((parameter_info_gain(&preds, 3, 2, 1) - 3.0).abs() < 1e-5);
    }

    #[test]
    fn reward_utility_and_risk_by_hand() {
        let lc = [0.1_f32.ln(), 0.9_f32.ln()];
        assert!(
            (reward_utility(&[0.5, 0.5], &lc) - 0.5 * (0.1_f32.ln() + 0.9_f32.ln())).abs() < 1e-6
        );
        let prior = [0.5, 0.5, 0.1, 0.9];
        let ld = [0.25_f32.ln(), 0.75_f32.ln(), 0.5_f32.ln(), 0.5_f32.ln()];
        let r = state_risk(&prior, &[1, 0], &ld);
        let want = (0.5_f32.ln() - 0.75_f32.ln()) + (0.1_f32.ln() - 0.5_f32.ln());
        assert!((r - want).abs() < 1e-5);
    }

    fn g(obj: Objective, t: Terms) -> f32 {
        free_energy(obj, &TermWeights::default(), &t)
    }

    #[test]
    fn signs_information_gain_lowers_g() {
        let lo = Terms {
            state_info_gain: 0.1,
            parameter_info_gain: 0.1,
            ..Terms::default()
        };
        let more_state = Terms {
            state_info_gain: 0.5,
            ..lo
        };
        let more_param = Terms {
            parameter_info_gain: 0.5,
            ..lo
        };
        for obj in [Objective::Efe, Objective::Reward] {
            assert!(g(obj, more_state) < g(obj, lo), "{obj:?} state IG");
            assert!(g(obj, more_param) < g(obj, lo), "{obj:?} param IG");
        }
        assert!(g(Objective::State, more_param) < g(Objective::State, lo));
        // The state agent has no state-information term (Eq. 5).
        assert_eq!(g(Objective::State, more_state), g(Objective::State, lo));
    }

    #[test]
    fn signs_preferred_outcomes_lower_g() {
        // Reward: more mass on the preferred category lowers G.
        let lc = [0.05_f32.ln(), 0.9_f32.ln(), 0.05_f32.ln()];
        let on = reward_utility(&[0.1, 0.8, 0.1], &lc);
        let off = reward_utility(&[0.8, 0.1, 0.1], &lc);
        let t = |u| Terms {
            reward_utility: u,
            ..Terms::default()
        };
        assert!(g(Objective::Reward, t(on)) < g(Objective::Reward, t(off)));
        // State: the preferred sampled state has lower risk, so lower G.
        let prior = [0.5, 0.5];
        let ld = [0.9_f32.ln(), 0.1_f32.ln()];
        let pref = state_risk(&prior, &[0], &ld);
        let other = state_risk(&prior, &[1], &ld);
        assert!(pref < other);
        let r = |x| Terms {
            risk: x,
            ..Terms::default()
        };
        assert!(g(Objective::State, r(pref)) < g(Objective::State, r(other)));
        // Ambiguity raises G.
        let a = |x| Terms {
            ambiguity: x,
            ..Terms::default()
        };
        assert!(
            g(Objective::State, a(ambiguity(&[0.5]))) > g(Objective::State, a(ambiguity(&[0.01])))
        );
    }

    #[test]
    fn weights_validate_names_fields() {
        assert!(TermWeights::default().validate("planner.weights").is_ok());
        let w = TermWeights {
            risk: -1.0,
            ..TermWeights::default()
        };
        let e = w.validate("planner.weights").unwrap_err();
        assert_eq!(e.field, "planner.weights.risk");
        let w = TermWeights {
            ambiguity: f32::NAN,
            ..TermWeights::default()
        };
        assert_eq!(
            w.validate("planner.weights").unwrap_err().field,
            "planner.weights.ambiguity"
        );
    }

    #[test]
    fn pref_sample_logs() {
        match PrefSample::reward_from_probs(&[0.5, 0.0]) {
            PrefSample::Reward(l) => {
                assert!((l[0] - 0.5_f32.ln()).abs() < 1e-7);
                assert!(l[1].is_finite() && l[1] < -60.0);
            }
            other => panic!("unexpected {other:?}"),
        }
    }
}
