//! Random-shooting model-predictive control (paper Algorithm 2).
//!
//! Per decision: `N` uniformly random action sequences of length `H`; all `N` are imagined as one
//! batch per step through [`Imagination::step`]; each candidate's score is
//! `score_i = -sum_tau G(pi_i, tau)` ([`super::free_energy`]); the first action of the best
//! candidate is executed, and the agent replans at the next step.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{
    Objective, PrefSample, TermSet, TermWeights, Terms, ambiguity, free_energy,
    parameter_info_gain, reward_utility, state_info_gain, state_risk,
};
use crate::field_error::ConfigError;
use crate::infer::{Belief, Dims, Imagination, ImaginedStep, Needs, Separable};

/// Largest accepted `planner.candidates`.
pub const MAX_CANDIDATES: usize = 1 << 16;
/// Largest accepted `planner.horizon`.
pub const MAX_HORIZON: usize = 1000;

/// Planner settings (TOML `[planner]`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerConfig {
    /// `N`: random action sequences evaluated per decision (default 256).
    pub candidates: usize,
    /// `H`: imagined steps per sequence (default 15).
    pub horizon: usize,
    /// Weight of each EFE term (default 1 each).
    pub weights: TermWeights,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            candidates: 256,
            horizon: 15,
            weights: TermWeights::default(),
        }
    }
}

impl PlannerConfig {
    /// Checks every field, naming it as `planner.*`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=MAX_CANDIDATES).contains(&self.candidates) {
            return Err(ConfigError::new(
                "planner.candidates",
                self.candidates,
                format!("an integer in 1..={MAX_CANDIDATES}"),
            ));
        }
        if !(1..=MAX_HORIZON).contains(&self.horizon) {
            return Err(ConfigError::new(
                "planner.horizon",
                self.horizon,
                format!("an integer in 1..={MAX_HORIZON}"),
            ));
        }
        self.weights.validate("planner.weights")
    }
}

/// Errors of one planning call; nothing is planned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// The objective needs a preference sample of another kind.
    #[error("objective {objective:?} needs {needed} preferences")]
    MissingPrefs {
        /// The planner's objective.
        objective: Objective,
        /// `"reward"` or `"state"`.
        needed: &'static str,
    },
    /// The preference sample has the wrong length.
    #[error("preference sample has {got} values, the model needs {expected}")]
    PrefShape {
        /// `C` or `V*K`.
        expected: usize,
        /// Length found.
        got: usize,
    },
    /// The preference sample holds NaN or infinite values.
    #[error("preference sample holds non-finite values")]
    NonFinitePrefs,
    /// The belief does not match the model's sizes.
    #[error("belief has h of {h} and s of {s} values, the model needs {deter} and {vars}")]
    BeliefShape {
        /// `h.len()`.
        h: usize,
        /// `s.len()`.
        s: usize,
        /// `Hd`.
        deter: usize,
        /// `V`.
        vars: usize,
    },
    /// The model has no actions.
    #[error("the model has no actions")]
    NoActions,
}

/// Mean, spread and range of the candidates' scores.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct ScoreSummary {
    /// Mean score.
    pub mean: f32,
    /// Population standard deviation of the scores.
    pub std: f32,
    /// Lowest score.
    pub min: f32,
    /// Highest score (the best candidate's).
    pub max: f32,
}

/// Each raw term averaged over candidates and imagined steps; `None` for terms the objective
/// does not use (not computed).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct TermMeans {
    /// Mean state information gain.
    pub state_info_gain: Option<f32>,
    /// Mean parameter information gain.
    pub parameter_info_gain: Option<f32>,
    /// Mean `E[ln C~]`.
    pub reward_utility: Option<f32>,
    /// Mean ambiguity.
    pub ambiguity: Option<f32>,
    /// Mean state risk.
    pub risk: Option<f32>,
}

/// The outcome of one planning call.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Decision {
    /// The first action of the best candidate: the action to execute.
    pub action: usize,
    /// The best candidate's score `-sum_tau G`.
    pub best_score: f32,
    /// Index of the best candidate (the first of equal scores).
    pub best_candidate: usize,
    /// The best candidate's whole action sequence `[H]`.
    pub best_plan: Vec<usize>,
    /// Summary of all candidates' scores.
    pub scores: ScoreSummary,
    /// Raw terms averaged over candidates and steps.
    pub term_means: TermMeans,
    /// The best candidate's raw terms summed over the horizon.
    pub best_terms: Terms,
}

/// The random-shooting planner of one agent.
#[derive(Debug, Clone, PartialEq)]
pub struct Planner {
    /// `N`: candidates per decision.
    pub candidates: usize,
    /// `H`: horizon.
    pub horizon: usize,
    /// The expected free energy minimised.
    pub objective: Objective,
    /// Term weights.
    pub weights: TermWeights,
    /// Threads one decision may use (1: the calling thread only); see [`Planner::plan`].
    pub threads: usize,
}

/// Threads for each actor's decisions when `actors` actors plan for `agents` agents on
/// `cores` cores: the cores left over by the actors that have agents to plan for,
/// `max(1, cores / min(actors, agents))`. One actor on two cores plans on both; two actors
/// on two cores plan on one each.
pub fn threads_per_actor(cores: usize, actors: usize, agents: usize) -> usize {
    let busy = actors.min(agents).max(1);
    (cores / busy).max(1)
}

/// The cores this process may run on (its affinity; 1 if unknown).
pub fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

impl Planner {
    /// A planner from a validated config (one thread; see [`Planner::with_threads`]).
    pub fn new(cfg: &PlannerConfig, objective: Objective) -> Result<Self, ConfigError> {
        cfg.validate()?;
        Ok(Self {
            candidates: cfg.candidates,
            horizon: cfg.horizon,
            objective,
            weights: cfg.weights,
            threads: 1,
        })
    }

    /// The same planner splitting its candidates over `threads` threads (at least 1). The
    /// decisions do not change: see [`Planner::plan`].
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

    /// The contiguous candidate blocks `[start, end)` one decision is split into: one per
    /// thread, sizes differing by at most one (larger first), none below the model's
    /// `min_block`; a single block when the model is not [`Separable`] or `threads` is 1.
    pub fn blocks(&self, separable: Option<Separable>) -> Vec<(usize, usize)> {
        let n = self.candidates.max(1);
        let parts = match separable {
            Some(sep) => self.threads.min(n / sep.min_block.max(1)).max(1),
            None => 1,
        };
        let (base, extra) = (n / parts, n % parts);
        let mut out = Vec::with_capacity(parts);
        let mut start = 0;
        for b in 0..parts {
            let len = base + usize::from(b < extra);
            out.push((start, start + len));
            start += len;
        }
        out
    }

    /// The terms this planner computes: those its objective uses with a non-zero weight.
    pub fn terms(&self) -> TermSet {
        let w = &self.weights;
        let uses = self.objective.uses();
        TermSet {
            state_ig: uses.state_ig && w.state_info_gain != 0.0,
            param_ig: uses.param_ig && w.parameter_info_gain != 0.0,
            reward: uses.reward && w.reward != 0.0,
            ambiguity: uses.ambiguity && w.ambiguity != 0.0,
            risk: uses.risk && w.risk != 0.0,
        }
    }

    /// The optional imagination outputs these terms read.
    pub fn needs(&self) -> Needs {
        let t = self.terms();
        Needs {
            posterior: t.state_ig,
            observation: t.ambiguity,
            reward: t.reward,
        }
    }

    /// Plans one action from `belief`.
    ///
    /// Random draws, all from `rng` (the agent's planner stream) and in this order: the `N*H`
    /// actions, candidate-major (`a[i][tau]` for `i` in `0..N`, `tau` in `0..H`, each uniform in
    /// `0..A`), then the imagination's latent samples step by step. `prefs` must match the
    /// objective: [`PrefSample::Reward`] (`[C]`) for [`Objective::Reward`],
    /// [`PrefSample::State`] (`[V*K]`) for [`Objective::State`]; it is ignored for
    /// [`Objective::Efe`].
    ///
    /// With more than one thread and a [`Separable`] model, the candidates are split into
    /// contiguous blocks ([`Planner::blocks`]), one per thread; each thread imagines its block
    /// through all `H` steps with its own rollouts and scratch, and draws its latent samples from
    /// a copy of `rng` moved to the word where its first candidate's draws of that step lie in
    /// the one-thread order; afterwards `rng` is moved past all of the decision's draws. So the
    /// decision (action, every score and term, and the state of `rng`) is bit-identical whatever
    /// the thread count.
    pub fn plan(
        &self,
        model: &dyn Imagination,
        belief: &Belief,
        prefs: &PrefSample,
        rng: &mut ChaCha8Rng,
    ) -> Result<Decision, PlanError> {
        let dims = model.dims();
        let (n, horizon) = (self.candidates.max(1), self.horizon.max(1));
        let (ln_c, ln_d) = self.check_inputs(&dims, belief, prefs)?;
        let actions = draw_actions(rng, n, horizon, dims.num_actions);
        let scoring = Scoring {
            dims,
            terms: self.terms(),
            // H[p(o|h,s)] is a constant for a model whose observations are deterministic (0)
            // or Gaussian of fixed variance: no decoding needed for it.
            amb_fixed: model.fixed_ambiguity(),
            ln_c,
            ln_d,
        };
        let separable = model.separable();
        let blocks = self.blocks(separable);
        let (g_sum, term_sum) = match (separable, blocks.len()) {
            (Some(sep), parts) if parts > 1 => {
                self.imagine_split(model, belief, &actions, &scoring, rng, sep, &blocks)
            }
            _ => self.imagine(model, belief, &actions, &scoring, (0, n), rng, None),
        };
        Ok(self.decide(&g_sum, &term_sum, &actions, horizon))
    }

    /// [`Planner::imagine`] of each block on its own thread (the first on the calling one),
    /// each from a copy of `rng` positioned by the model's [`Separable::words_per_rollout`];
    /// the blocks' sums in block order, and `rng` moved past every draw of the decision.
    #[allow(clippy::too_many_arguments)]
    fn imagine_split(
        &self,
        model: &dyn Imagination,
        belief: &Belief,
        actions: &[usize],
        scoring: &Scoring<'_>,
        rng: &mut ChaCha8Rng,
        sep: Separable,
        blocks: &[(usize, usize)],
    ) -> (Vec<f32>, Vec<Terms>) {
        let n = self.candidates.max(1);
        let horizon = actions.len() / n;
        let start = rng.get_word_pos();
        let words = sep.words_per_rollout as u128;
        let seek = Some((start, words));
        let base: &ChaCha8Rng = rng;
        let parts: Vec<(Vec<f32>, Vec<Terms>)> = std::thread::scope(|scope| {
            let handles: Vec<_> = blocks[1..]
                .iter()
                .map(|&block| {
                    let mut own = base.clone();
                    scope.spawn(move || {
                        self.imagine(model, belief, actions, scoring, block, &mut own, seek)
                    })
                })
                .collect();
            let mut own = base.clone();
            let first = self.imagine(model, belief, actions, scoring, blocks[0], &mut own, seek);
            std::iter::once(first)
                .chain(
                    handles
                        .into_iter()
                        .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))),
                )
                .collect()
        });
        rng.set_word_pos(start + (horizon * n) as u128 * words);
        let mut g_sum = Vec::with_capacity(n);
        let mut term_sum = Vec::with_capacity(n);
        for (g, t) in parts {
            g_sum.extend(g);
            term_sum.extend(t);
        }
        (g_sum, term_sum)
    }

    /// Checks the model, the belief and the preference sample against each other, and returns
    /// the log preferences the objective reads: `(ln C~ [C], ln D~ [V*K])`, empty where unused.
    fn check_inputs<'p>(
        &self,
        dims: &Dims,
        belief: &Belief,
        prefs: &'p PrefSample,
    ) -> Result<(&'p [f32], &'p [f32]), PlanError> {
        if dims.num_actions == 0 {
            return Err(PlanError::NoActions);
        }
        if belief.h.len() != dims.deter || belief.s.len() != dims.latent_vars {
            return Err(PlanError::BeliefShape {
                h: belief.h.len(),
                s: belief.s.len(),
                deter: dims.deter,
                vars: dims.latent_vars,
            });
        }
        let empty: &[f32] = &[];
        match (self.objective, prefs) {
            (Objective::Efe, _) => Ok((empty, empty)),
            (Objective::Reward, PrefSample::Reward(l)) => {
                Ok((checked(l, dims.reward_cats)?, empty))
            }
            (Objective::State, PrefSample::State(l)) => Ok((empty, checked(l, dims.stoch())?)),
            (Objective::Reward, _) => Err(PlanError::MissingPrefs {
                objective: self.objective,
                needed: "reward",
            }),
            (Objective::State, _) => Err(PlanError::MissingPrefs {
                objective: self.objective,
                needed: "state",
            }),
        }
    }

    /// Imagines the candidates `block = [i0, i1)` of `N` (`actions: [H*N]`, step-major) through
    /// the horizon as one batch per step, and returns per candidate `sum_tau G` (`[i1 - i0]`)
    /// and its raw terms summed over the horizon.
    ///
    /// `seek = Some((start, w))`: before step `tau`, `rng` is moved to word
    /// `start + (tau*N + i0) * w` (where candidate `i0`'s draws of that step lie when all `N`
    /// step as one batch from word `start`), and the step must leave it at
    /// `start + (tau*N + i1) * w`; `None`: `rng` is drawn from as it is.
    #[allow(clippy::too_many_arguments)]
    fn imagine(
        &self,
        model: &dyn Imagination,
        belief: &Belief,
        actions: &[usize],
        scoring: &Scoring<'_>,
        (i0, i1): (usize, usize),
        rng: &mut ChaCha8Rng,
        seek: Option<(u128, u128)>,
    ) -> (Vec<f32>, Vec<Terms>) {
        let dims = &scoring.dims;
        let n = self.candidates.max(1);
        let horizon = actions.len() / n;
        let nb = i1 - i0;
        let want = scoring.terms;
        let mut rollouts = model.begin(belief, nb);
        let mut out = ImaginedStep::new(dims, nb);
        out.needs = Needs {
            posterior: want.state_ig,
            observation: want.ambiguity && scoring.amb_fixed.is_none(),
            reward: want.reward,
        };
        let mut g_sum = vec![0.0f32; nb];
        let mut term_sum = vec![Terms::default(); nb];
        let word = |tau: usize, i: usize| seek.map(|(start, w)| start + (tau * n + i) as u128 * w);
        for tau in 0..horizon {
            if let Some(at) = word(tau, i0) {
                rng.set_word_pos(at);
            }
            model.step(
                &mut rollouts,
                &actions[tau * n + i0..tau * n + i1],
                rng,
                &mut out,
            );
            if let Some(end) = word(tau, i1) {
                assert_eq!(
                    rng.get_word_pos(),
                    end,
                    "the model's step drew other than Separable::words_per_rollout per rollout"
                );
            }
            for i in 0..nb {
                let t = scoring.terms_of(&out, nb, i);
                g_sum[i] += free_energy(self.objective, &self.weights, &t);
                let acc = &mut term_sum[i];
                acc.state_info_gain += t.state_info_gain;
                acc.parameter_info_gain += t.parameter_info_gain;
                acc.reward_utility += t.reward_utility;
                acc.ambiguity += t.ambiguity;
                acc.risk += t.risk;
            }
        }
        (g_sum, term_sum)
    }

    /// The decision from each candidate's `sum_tau G` (`g_sum: [N]`) and summed raw terms
    /// (`term_sum: [N]`), for `actions: [H*N]` (step-major).
    fn decide(
        &self,
        g_sum: &[f32],
        term_sum: &[Terms],
        actions: &[usize],
        horizon: usize,
    ) -> Decision {
        let n = g_sum.len();
        // score = -sum_tau G; NaN scores never win; ties go to the lowest index.
        let scores: Vec<f32> = g_sum
            .iter()
            .map(|g| if g.is_nan() { f32::NEG_INFINITY } else { -g })
            .collect();
        let mut best = 0;
        for (i, &s) in scores.iter().enumerate() {
            if s > scores[best] {
                best = i;
            }
        }
        let want = self.terms();
        let denom = (n * horizon) as f32;
        let mean_of = |on: bool, f: fn(&Terms) -> f32| {
            on.then(|| term_sum.iter().map(f).sum::<f32>() / denom)
        };
        let term_means = TermMeans {
            state_info_gain: mean_of(want.state_ig, |t| t.state_info_gain),
            parameter_info_gain: mean_of(want.param_ig, |t| t.parameter_info_gain),
            reward_utility: mean_of(want.reward, |t| t.reward_utility),
            ambiguity: mean_of(want.ambiguity, |t| t.ambiguity),
            risk: mean_of(want.risk, |t| t.risk),
        };
        Decision {
            action: actions[best],
            best_score: scores[best],
            best_candidate: best,
            best_plan: (0..horizon).map(|tau| actions[tau * n + best]).collect(),
            scores: summarise(&scores, best),
            term_means,
            best_terms: term_sum[best],
        }
    }
}

/// Everything scoring one imagined step reads besides the step itself.
struct Scoring<'p> {
    dims: Dims,
    /// The terms computed.
    terms: TermSet,
    /// The model's ambiguity where it is the same for every state (not computed per
    /// candidate): [`Imagination::fixed_ambiguity`].
    amb_fixed: Option<f32>,
    /// `ln C~ [C]` (empty unless the objective is [`Objective::Reward`]).
    ln_c: &'p [f32],
    /// `ln D~ [V*K]` (empty unless the objective is [`Objective::State`]).
    ln_d: &'p [f32],
}

impl Scoring<'_> {
    /// The raw terms of candidate `i` of `n` at the imagined step `out` (terms not computed are
    /// zero).
    fn terms_of(&self, out: &ImaginedStep, n: usize, i: usize) -> Terms {
        let dims = &self.dims;
        let want = self.terms;
        let (s_len, v, o, c) = (
            dims.stoch(),
            dims.latent_vars,
            dims.obs_len,
            dims.reward_cats,
        );
        let mut t = Terms::default();
        if want.state_ig {
            let sl = i * s_len..(i + 1) * s_len;
            t.state_info_gain = state_info_gain(&out.post_probs[sl.clone()], &out.prior_probs[sl]);
        }
        if want.param_ig {
            t.parameter_info_gain = parameter_info_gain(&out.ensemble_pred, dims.ensemble, n, i);
        }
        if want.reward {
            t.reward_utility = reward_utility(&out.reward_probs[i * c..(i + 1) * c], self.ln_c);
        }
        if want.ambiguity {
            t.ambiguity = match self.amb_fixed {
                Some(h) => h,
                None => ambiguity(&out.obs_probs[i * o..(i + 1) * o]),
            };
        }
        if want.risk {
            t.risk = state_risk(
                &out.prior_probs[i * s_len..(i + 1) * s_len],
                &out.sample[i * v..(i + 1) * v],
                self.ln_d,
            );
        }
        t
    }
}

/// Candidate-major draws, stored step-major for the batched steps: `actions[tau*N + i]`,
/// `[H*N]`.
fn draw_actions(rng: &mut ChaCha8Rng, n: usize, horizon: usize, num_actions: usize) -> Vec<usize> {
    let mut actions = vec![0usize; horizon * n];
    for i in 0..n {
        for tau in 0..horizon {
            actions[tau * n + i] = rng.random_range(0..num_actions);
        }
    }
    actions
}

/// Mean, population spread and minimum of the finite `scores`; `max` is the best candidate's.
fn summarise(scores: &[f32], best: usize) -> ScoreSummary {
    let finite: Vec<f32> = scores.iter().copied().filter(|s| s.is_finite()).collect();
    let nf = finite.len().max(1) as f32;
    let mean = finite.iter().sum::<f32>() / nf;
    let var = finite.iter().map(|s| (s - mean) * (s - mean)).sum::<f32>() / nf;
    ScoreSummary {
        mean,
        std: var.sqrt(),
        min: finite.iter().copied().fold(f32::INFINITY, f32::min),
        max: scores[best],
    }
}

/// `l` if it has `expected` finite values.
fn checked(l: &[f32], expected: usize) -> Result<&[f32], PlanError> {
    if l.len() != expected {
        return Err(PlanError::PrefShape {
            expected,
            got: l.len(),
        });
    }
    if l.iter().any(|x| !x.is_finite()) {
        return Err(PlanError::NonFinitePrefs);
    }
    Ok(l)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::infer::tabular::TabularModel;
    use crate::infer::{Dims, Rollouts};
    use crate::rng::{Purpose, stream};

    fn planner(objective: Objective, candidates: usize) -> Planner {
        let cfg = PlannerConfig {
            candidates,
            ..PlannerConfig::default()
        };
        Planner::new(&cfg, objective).unwrap()
    }

    /// Runs the agent closed-loop in the tabular world for `steps` steps; returns the cells
    /// visited after each step.
    fn run(
        model: &TabularModel,
        p: &Planner,
        prefs: &PrefSample,
        steps: usize,
        seed: u64,
    ) -> Vec<usize> {
        let mut latent = stream(seed, 0, 0, Purpose::Latent);
        let mut plan_rng = stream(seed, 0, 0, Purpose::Planner);
        let mut belief = Belief::initial(&model.dims());
        let mut cell = model.start();
        model.observe(&mut belief, None, &model.observation(cell), &mut latent);
        let mut visited = Vec::new();
        for _ in 0..steps {
            let d = p.plan(model, &belief, prefs, &mut plan_rng).unwrap();
            cell = model.next_cell(cell, d.action);
            model.observe(
                &mut belief,
                Some(d.action),
                &model.observation(cell),
                &mut latent,
            );
            visited.push(cell);
        }
        visited
    }

    /// 9 x 9, start (1, 4), sub-goals at (1, 6) (2 steps away) and (7, 1) (9 steps away).
    const MAP: [&str; 9] = [
        "FFFFFFFFF", //
        "FFFFFFFUF", //
        "FFFFFFFFF", //
        "FFFFFFFFF", //
        "FSFFFFFFF", //
        "FFFFFFFFF", //
        "FUFFFFFFF", //
        "FFFFFFFFF", //
        "FFFFFFFFF", //
    ];

    #[test]
    fn precise_reward_preferences_walk_to_the_nearest_sub_goal() {
        let model = TabularModel::from_map(&MAP).unwrap();
        let near = 6 * 9 + 1;
        let far = 9 + 7;
        let prefs = PrefSample::reward_from_probs(&[0.01, 0.01, 0.97, 0.01]);
        for seed in 0..5 {
            let visited = run(&model, &planner(Objective::Reward, 256), &prefs, 12, seed);
            let first = visited
                .iter()
                .position(|&c| model.category(c) == 2)
                .unwrap();
            assert_eq!(visited[first], near, "seed {seed}: {visited:?}");
            assert!(
                first <= 8,
                "seed {seed}: reached the sub-goal only at step {first}: {visited:?}"
            );
            assert!(!visited.contains(&far), "seed {seed}");
            // It stays: every later position is within two steps of the sub-goal, and it comes
            // back to it.
            let after = &visited[first..];
            let on = after.iter().filter(|&&c| c == near).count();
            assert!(on >= 2, "seed {seed}: {visited:?}");
            for &c in after {
                let (x, y) = model.position(c);
                assert!(
                    x.abs_diff(1) + y.abs_diff(6) <= 2,
                    "seed {seed}: wandered to {c}: {visited:?}"
                );
            }
        }
    }

    #[test]
    fn efe_agent_with_flat_preferences_heads_for_ensemble_disagreement() {
        let map = ["SFFFF", "FFFFF", "FFFFF", "FFFFF", "FFFFF"];
        let base = TabularModel::from_map(&map).unwrap();
        let corner = |c: usize| {
            let (x, y) = base.position(c);
            x >= 3 && y >= 3
        };
        let dis = (0..base.cells())
            .map(|c| if corner(c) { 1.0 } else { 0.0 })
            .collect();
        let model = base.clone().with_disagreement(dis).unwrap();
        for seed in 0..3 {
            let visited = run(
                &model,
                &planner(Objective::Efe, 256),
                &PrefSample::None,
                20,
                seed,
            );
            let last = &visited[visited.len() - 5..];
            assert!(last.iter().all(|&c| corner(c)), "seed {seed}: {visited:?}");
        }
        // Without disagreement every candidate scores 0, so the agent just takes the first
        // candidate's action and does not head anywhere in particular.
        let visited = run(
            &base,
            &planner(Objective::Efe, 256),
            &PrefSample::None,
            20,
            0,
        );
        assert!(visited.iter().filter(|&&c| corner(c)).count() < 10);
    }

    #[test]
    fn precise_state_preferences_reach_the_preferred_cell() {
        let model = TabularModel::from_map(&MAP).unwrap();
        let target = 2 * 9 + 4;
        let mut d = vec![0.2 / 80.0; model.cells()];
        d[target] = 0.8;
        let prefs = PrefSample::state_from_probs(&d);
        let visited = run(&model, &planner(Objective::State, 256), &prefs, 14, 4);
        assert!(visited.contains(&target), "{visited:?}");
    }

    #[test]
    fn same_seed_same_decisions() {
        let model = TabularModel::from_map(&MAP).unwrap();
        let prefs = PrefSample::reward_from_probs(&[0.25, 0.25, 0.4, 0.1]);
        let p = planner(Objective::Reward, 64);
        let a = run(&model, &p, &prefs, 10, 9);
        let b = run(&model, &p, &prefs, 10, 9);
        assert_eq!(a, b);
        let belief = Belief {
            h: vec![],
            s: vec![24],
            change: 0.0,
        };
        let d1 = p
            .plan(
                &model,
                &belief,
                &prefs,
                &mut stream(1, 2, 3, Purpose::Planner),
            )
            .unwrap();
        let d2 = p
            .plan(
                &model,
                &belief,
                &prefs,
                &mut stream(1, 2, 3, Purpose::Planner),
            )
            .unwrap();
        assert_eq!(d1, d2);
        let d3 = p
            .plan(
                &model,
                &belief,
                &prefs,
                &mut stream(1, 2, 4, Purpose::Planner),
            )
            .unwrap();
        assert_ne!(d1.best_plan, d3.best_plan);
    }

    #[test]
    fn decision_reports_scores_and_terms() {
        let model = TabularModel::from_map(&MAP).unwrap();
        let prefs = PrefSample::reward_from_probs(&[0.1, 0.1, 0.7, 0.1]);
        let p = planner(Objective::Reward, 32);
        let belief = Belief {
            h: vec![],
            s: vec![model.start() as u16],
            change: 0.0,
        };
        let d = p
            .plan(
                &model,
                &belief,
                &prefs,
                &mut stream(0, 0, 0, Purpose::Planner),
            )
            .unwrap();
        assert_eq!(d.best_plan.len(), 15);
        assert_eq!(d.action, d.best_plan[0]);
        assert_eq!(d.scores.max, d.best_score);
        assert!(d.scores.min <= d.scores.mean && d.scores.mean <= d.scores.max);
        assert!(
            (d.best_score - d.best_terms.reward_utility).abs() < 1e-4,
            "score = sum of E[ln C~]"
        );
        assert!(d.term_means.reward_utility.is_some() && d.term_means.ambiguity.is_none());
        assert_eq!(d.term_means.state_info_gain, Some(0.0));
    }

    /// The tabular model, but claiming a stochastic decoder: the planner decodes and computes
    /// the ambiguity of every imagined observation.
    struct Decoding(TabularModel);

    impl Imagination for Decoding {
        fn dims(&self) -> Dims {
            self.0.dims()
        }
        fn observe(
            &self,
            belief: &mut Belief,
            prev_action: Option<usize>,
            obs: &[f32],
            rng: &mut ChaCha8Rng,
        ) -> crate::infer::Observed {
            self.0.observe(belief, prev_action, obs, rng)
        }
        fn begin(&self, belief: &Belief, n: usize) -> Rollouts {
            self.0.begin(belief, n)
        }
        fn step(
            &self,
            r: &mut Rollouts,
            actions: &[usize],
            rng: &mut ChaCha8Rng,
            out: &mut ImaginedStep,
        ) {
            self.0.step(r, actions, rng, out)
        }
    }

    #[test]
    fn deterministic_observations_score_zero_ambiguity_without_decoding() {
        let model = TabularModel::from_map(&MAP).unwrap();
        let mut d = vec![0.5 / 80.0; model.cells()];
        d[2 * 9 + 4] = 0.5;
        let prefs = PrefSample::state_from_probs(&d);
        let p = planner(Objective::State, 64);
        let belief = Belief {
            h: vec![],
            s: vec![model.start() as u16],
            change: 0.0,
        };
        let plan = |m: &dyn Imagination| {
            p.plan(m, &belief, &prefs, &mut stream(0, 0, 0, Purpose::Planner))
                .unwrap()
        };
        let fast = plan(&model);
        let decoded = plan(&Decoding(model.clone()));
        assert_eq!(fast.term_means.ambiguity, Some(0.0));
        // One-hot pixels: the decoded ambiguity is only the clamp's floor, the same for every
        // candidate, so the choice does not change.
        let floor = decoded.term_means.ambiguity.unwrap();
        assert!(floor > 0.0 && floor < 0.05, "{floor}");
        assert_eq!(fast.best_plan, decoded.best_plan);
    }

    #[test]
    fn a_gaussian_image_likelihood_scores_a_constant_ambiguity_and_plans_as_without_it() {
        use crate::efe::gaussian_ambiguity;
        use crate::infer::burn_ref::BurnModel;
        let sd = 0.5f32;
        let gauss_cfg = crate::model::ModelConfig {
            image_gaussian_sd: Some(sd as f64),
            ..small_cfg(false)
        };
        // The same seed and sizes: the same weights, only the likelihood differs.
        let gauss = fast_model_of([3, 4, 4], gauss_cfg.clone());
        let bern = fast_model_of([3, 4, 4], small_cfg(false));
        let dims = bern.dims();
        let want = gaussian_ambiguity(dims.obs_len, sd);
        let (pi, e) = (std::f32::consts::PI, std::f32::consts::E);
        assert!((want - 48.0 * (0.5 * (2.0 * pi * e).ln() + sd.ln())).abs() < 1e-4);
        assert_eq!(gauss.fixed_ambiguity(), Some(want));
        assert_eq!(bern.fixed_ambiguity(), None);
        let rssm = crate::model::Rssm::with_seed(
            &gauss_cfg,
            crate::model::InputDims {
                obs_shape: [3, 4, 4],
                num_actions: 4,
                reward_cats: 4,
                encoder: crate::model::EncoderKind::Mlp,
            },
            &burn::tensor::Device::flex(),
            7,
        )
        .unwrap();
        let burn = BurnModel::new(rssm, burn::tensor::Device::flex());
        assert_eq!(burn.fixed_ambiguity(), Some(want));

        let belief = filtered_belief(&bern);
        let prefs = prefs_for(Objective::State, &dims);
        let plan = |m: &dyn Imagination, p: &Planner| {
            p.plan(m, &belief, &prefs, &mut stream(2, 0, 0, Purpose::Planner))
                .unwrap()
        };
        let p = planner(Objective::State, 64);
        let g = plan(&gauss, &p);
        let amb = g.term_means.ambiguity.unwrap();
        assert!((amb - want).abs() < 1e-3 * want.abs(), "{amb} vs {want}");
        // The Bernoulli's ambiguity depends on the decoded means: it is not that constant.
        let b = plan(&bern, &p);
        assert!((b.term_means.ambiguity.unwrap() - want).abs() > 1.0);
        // A constant added to every candidate's score leaves the choice where the Bernoulli
        // model without its ambiguity term puts it.
        let mut cfg = PlannerConfig {
            candidates: 64,
            ..PlannerConfig::default()
        };
        cfg.weights.ambiguity = 0.0;
        let without = plan(&bern, &Planner::new(&cfg, Objective::State).unwrap());
        assert_eq!(g.best_plan, without.best_plan);
    }

    #[test]
    fn bad_preferences_are_refused() {
        let model = TabularModel::from_map(&MAP).unwrap();
        let belief = Belief {
            h: vec![],
            s: vec![0],
            change: 0.0,
        };
        let mut rng = stream(0, 0, 0, Purpose::Planner);
        let p = planner(Objective::Reward, 8);
        assert_eq!(
            p.plan(&model, &belief, &PrefSample::None, &mut rng)
                .unwrap_err(),
            PlanError::MissingPrefs {
                objective: Objective::Reward,
                needed: "reward"
            }
        );
        assert_eq!(
            p.plan(&model, &belief, &PrefSample::Reward(vec![0.0; 3]), &mut rng)
                .unwrap_err(),
            PlanError::PrefShape {
                expected: 4,
                got: 3
            }
        );
        assert_eq!(
            p.plan(
                &model,
                &belief,
                &PrefSample::Reward(vec![f32::NAN; 4]),
                &mut rng
            )
            .unwrap_err(),
            PlanError::NonFinitePrefs
        );
        let bad_belief = Belief {
            h: vec![0.0],
            s: vec![0],
            change: 0.0,
        };
        assert!(matches!(
            p.plan(
                &model,
                &bad_belief,
                &PrefSample::Reward(vec![0.0; 4]),
                &mut rng
            ),
            Err(PlanError::BeliefShape { .. })
        ));
        let s = planner(Objective::State, 8);
        assert!(matches!(
            s.plan(&model, &belief, &PrefSample::State(vec![0.0; 3]), &mut rng),
            Err(PlanError::PrefShape {
                expected: 81,
                got: 3
            })
        ));
    }

    /// A seeded FastModel of small sizes on `obs_shape` planes (MLP encoder; with the
    /// standardisation and local front-end if `local`).
    fn fast_model(obs_shape: [usize; 3], local: bool) -> crate::infer::fast::FastModel {
        fast_model_of(obs_shape, small_cfg(local))
    }

    /// [`fast_model`]'s sizes with map variables: 4 of the 6 variables code the tile planes,
    /// are decoded back to them on their own and kept by the gate, and the reward category
    /// is read off the decoded planes.
    fn fast_map_model() -> crate::infer::fast::FastModel {
        let cfg = crate::model::ModelConfig {
            latent_classes: 4,
            skips: true,
            map_vars: Some(4),
            map_decoder: true,
            map_keep: true,
            plane_reward: true,
            ..small_cfg(true)
        };
        fast_model_of([5, 4, 4], cfg)
    }

    fn fast_model_of(
        obs_shape: [usize; 3],
        cfg: crate::model::ModelConfig,
    ) -> crate::infer::fast::FastModel {
        use crate::model::{EncoderKind, InputDims, Rssm};
        let input = InputDims {
            obs_shape,
            num_actions: 4,
            reward_cats: 4,
            encoder: EncoderKind::Mlp,
        };
        let rssm = Rssm::with_seed(&cfg, input, &burn::tensor::Device::flex(), 7).unwrap();
        let dims = Dims::of(&rssm.shape());
        crate::infer::fast::FastModel::from_rssm(&rssm, &cfg, dims).unwrap()
    }

    fn small_cfg(local: bool) -> crate::model::ModelConfig {
        crate::model::ModelConfig {
            latent_vars: 6,
            latent_classes: 8,
            deter: 24,
            hidden: 20,
            embed: 18,
            ensemble: 3,
            ensemble_hidden: 10,
            encoder: None,
            standardise: local,
            local_channels: local.then_some([6, 4]),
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

    /// A belief after three filtered random observations.
    fn filtered_belief(model: &dyn Imagination) -> Belief {
        use rand::Rng;
        let d = model.dims();
        let mut rng = stream(5, 0, 0, Purpose::Misc);
        let mut belief = Belief::initial(&d);
        for t in 0..3 {
            let obs: Vec<f32> = (0..d.obs_len)
                .map(|_| f32::from(rng.random_bool(0.3)))
                .collect();
            model.observe(&mut belief, (t > 0).then_some(t % 4), &obs, &mut rng);
        }
        belief
    }

    fn prefs_for(objective: Objective, d: &Dims) -> PrefSample {
        match objective {
            Objective::Efe => PrefSample::None,
            Objective::Reward => PrefSample::reward_from_probs(&[0.1, 0.2, 0.6, 0.1]),
            Objective::State => {
                let p: Vec<f32> = (0..d.stoch())
                    .map(|i| {
                        if i % d.latent_classes == 2 {
                            0.5
                        } else {
                            0.5 / (d.latent_classes - 1) as f32
                        }
                    })
                    .collect();
                PrefSample::state_from_probs(&p)
            }
        }
    }

    /// Every candidate's summed G and terms, the decision and the stream position after it,
    /// planned with `threads` threads.
    fn plan_with(
        p: &Planner,
        model: &dyn Imagination,
        belief: &Belief,
        prefs: &PrefSample,
        threads: usize,
    ) -> (Vec<u32>, Vec<Terms>, Decision, u128) {
        let p = p.clone().with_threads(threads);
        let dims = model.dims();
        let mut rng = stream(3, 1, 4, Purpose::Planner);
        let (ln_c, ln_d) = p.check_inputs(&dims, belief, prefs).unwrap();
        let n = p.candidates;
        let actions = draw_actions(&mut rng, n, p.horizon, dims.num_actions);
        let scoring = Scoring {
            dims,
            terms: p.terms(),
            amb_fixed: model.fixed_ambiguity(),
            ln_c,
            ln_d,
        };
        let blocks = p.blocks(model.separable());
        let (g, t) = match model.separable() {
            Some(sep) if blocks.len() > 1 => {
                p.imagine_split(model, belief, &actions, &scoring, &mut rng, sep, &blocks)
            }
            _ => p.imagine(model, belief, &actions, &scoring, (0, n), &mut rng, None),
        };
        let after = rng.get_word_pos();
        let mut again = stream(3, 1, 4, Purpose::Planner);
        let decision = p.plan(model, belief, prefs, &mut again).unwrap();
        assert_eq!(again.get_word_pos(), after, "plan draws what imagine draws");
        (g.iter().map(|x| x.to_bits()).collect(), t, decision, after)
    }

    #[test]
    fn decisions_are_bit_identical_whatever_the_thread_count() {
        // The third model's imagined map codes go through the fast model's memo, which holds
        // 3 codes in tests, so that rollouts may also meet codes it has no room for.
        let models = [
            fast_model([5, 4, 4], false),
            fast_model([5, 5, 5], true),
            fast_map_model(),
        ];
        for (mi, model) in models.iter().enumerate() {
            let belief = filtered_belief(model);
            for objective in [Objective::Efe, Objective::Reward, Objective::State] {
                let cfg = PlannerConfig {
                    candidates: 37,
                    horizon: 4,
                    ..PlannerConfig::default()
                };
                let p = Planner::new(&cfg, objective).unwrap();
                let prefs = prefs_for(objective, &model.dims());
                let one = plan_with(&p, model, &belief, &prefs, 1);
                assert_eq!(p.clone().with_threads(1).blocks(model.separable()).len(), 1);
                for threads in [2, 3, 5] {
                    assert_eq!(
                        p.clone()
                            .with_threads(threads)
                            .blocks(model.separable())
                            .len(),
                        threads,
                        "model {mi}: split in {threads}"
                    );
                    let many = plan_with(&p, model, &belief, &prefs, threads);
                    assert_eq!(one.0, many.0, "model {mi} {objective:?} {threads}: G sums");
                    let bits = |t: &[Terms]| -> Vec<[u32; 5]> {
                        t.iter()
                            .map(|x| {
                                [
                                    x.state_info_gain.to_bits(),
                                    x.parameter_info_gain.to_bits(),
                                    x.reward_utility.to_bits(),
                                    x.ambiguity.to_bits(),
                                    x.risk.to_bits(),
                                ]
                            })
                            .collect()
                    };
                    assert_eq!(bits(&one.1), bits(&many.1), "model {mi} {objective:?}");
                    assert_eq!(
                        one.2, many.2,
                        "model {mi} {objective:?} {threads}: decision"
                    );
                    assert_eq!(one.3, many.3, "stream position after the decision");
                }
                // The scores differ between candidates, so equality above is not trivial.
                assert!(one.0.windows(2).any(|w| w[0] != w[1]));
            }
        }
    }

    #[test]
    fn the_tabular_model_plans_the_same_on_several_threads() {
        let model = TabularModel::from_map(&MAP).unwrap();
        let prefs = PrefSample::reward_from_probs(&[0.25, 0.25, 0.4, 0.1]);
        let p = planner(Objective::Reward, 64);
        let belief = Belief {
            h: vec![],
            s: vec![model.start() as u16],
            change: 0.0,
        };
        let one = plan_with(&p, &model, &belief, &prefs, 1);
        let two = plan_with(&p, &model, &belief, &prefs, 2);
        assert_eq!(one.0, two.0);
        assert_eq!(one.2, two.2);
        assert_eq!(one.3, two.3);
    }

    #[test]
    fn blocks_are_even_contiguous_and_no_smaller_than_the_models_minimum() {
        let p = planner(Objective::Efe, 10).with_threads(3);
        let sep = |min_block| {
            Some(Separable {
                words_per_rollout: 1,
                min_block,
            })
        };
        assert_eq!(p.blocks(sep(1)), vec![(0, 4), (4, 7), (7, 10)]);
        assert_eq!(p.blocks(sep(4)), vec![(0, 5), (5, 10)]);
        assert_eq!(p.blocks(sep(6)), vec![(0, 10)]);
        assert_eq!(p.blocks(None), vec![(0, 10)]);
        assert_eq!(
            planner(Objective::Efe, 2)
                .with_threads(8)
                .blocks(sep(1))
                .len(),
            2
        );
        // A product with at most 64 columns over more than 512 inputs (the encoder's first
        // layer over 5 x 11 x 11 planes into 20 units) needs blocks of 65 rows.
        let wide = fast_model([5, 11, 11], false);
        assert_eq!(wide.separable().unwrap().min_block, 65);
        assert_eq!(
            planner(Objective::Efe, 130)
                .with_threads(2)
                .blocks(wide.separable()),
            vec![(0, 65), (65, 130)]
        );
        assert_eq!(
            planner(Objective::Efe, 129)
                .with_threads(2)
                .blocks(wide.separable())
                .len(),
            1
        );
        let small = fast_model([5, 4, 4], false).separable().unwrap();
        assert_eq!((small.min_block, small.words_per_rollout), (2, 6));
    }

    #[test]
    fn threads_per_actor_share_the_cores() {
        assert_eq!(threads_per_actor(2, 1, 4), 2);
        assert_eq!(threads_per_actor(2, 2, 4), 1);
        assert_eq!(threads_per_actor(2, 2, 1), 2, "one actor has no agent");
        assert_eq!(threads_per_actor(8, 3, 9), 2);
        assert_eq!(threads_per_actor(1, 4, 4), 1);
        assert_eq!(threads_per_actor(0, 0, 0), 1);
        assert!(available_cores() >= 1);
    }

    #[test]
    fn config_defaults_and_validation() {
        let c = PlannerConfig::default();
        assert_eq!((c.candidates, c.horizon), (256, 15));
        assert!(c.validate().is_ok());
        let e = PlannerConfig {
            candidates: 0,
            ..c.clone()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "planner.candidates");
        let e = PlannerConfig {
            horizon: 0,
            ..c.clone()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "planner.horizon");
        let parsed: PlannerConfig =
            toml::from_str("candidates = 64\n[weights]\nrisk = 0.5\n").unwrap();
        assert_eq!(parsed.candidates, 64);
        assert_eq!(parsed.horizon, 15);
        assert_eq!(parsed.weights.risk, 0.5);
        assert_eq!(parsed.weights.ambiguity, 1.0);
        assert!(
            toml::from_str::<PlannerConfig>("candidate = 3").is_err(),
            "unknown fields refused"
        );
    }
}
