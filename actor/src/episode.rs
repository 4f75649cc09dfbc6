//! One episode of one agent: observe, plan, act, record.
//!
//! The episode loop of the paper's Algorithm 1, inner loop:
//!
//! ```text
//! reset environment (episode e), belief = (h = 0, s = 0)
//! for t in 0..T:
//!     filter o_t:  h_t, p(s_t|h_t), q(s_t|h_t,o_t)        (Imagination::observe)
//!     C~ or D~ ~ Dir(concentrations)                       (Thompson sample, one per decision)
//!     a_t = first action of argmax_pi -sum_tau G(pi, tau)  (Planner::plan)
//!     record (position_t, category_t, prior sample_t, a_t)
//!     o_{t+1} = env.step(a_t)
//! ```
//!
//! Every random draw comes from the agent's own streams for this episode
//! (`rng::stream(run_seed, agent, episode, purpose)`), so the history depends only on the config,
//! the agent, the episode and the preferences it was run with.

use std::time::Instant;

use pepper_shared::config::{AgentSpec, ExperimentConfig};
use pepper_shared::efe::{Objective, PlanError, Planner, PrefSample};
use pepper_shared::env::{self, EnvKind};
use pepper_shared::infer::{Belief, Imagination};
use pepper_shared::prefs;
use pepper_shared::prefs::StateCounts;
use pepper_shared::protocol::{EpisodeHistory, EpisodeSummary, Preferences, StepRecord};
use pepper_shared::rng::{self, Purpose};

/// Why an episode could not run.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    /// The environment could not be built.
    #[error("environment: {0}")]
    Env(#[from] env::EnvError),
    /// The preferences do not fit the agent or the model.
    #[error("preferences for agent {agent} do not fit: {reason}")]
    Prefs {
        /// Agent id.
        agent: u32,
        /// What is wrong.
        reason: String,
    },
    /// The planner refused the inputs.
    #[error("planner: {0}")]
    Plan(#[from] PlanError),
    /// The agent's config could not be resolved.
    #[error("config: {0}")]
    Config(String),
}

/// One agent's resolved config (its sweep cell's overlays applied) and planner, built once when
/// the agent is assigned to an actor and reused for each of its episodes.
#[derive(Debug, Clone)]
pub struct AgentPlan {
    /// The agent.
    pub spec: AgentSpec,
    /// The experiment's seed (of every random stream).
    pub run_seed: u64,
    /// The agent's own config.
    pub cfg: ExperimentConfig,
    /// The agent's planner.
    pub planner: Planner,
}

impl AgentPlan {
    /// Resolves agent `spec` of experiment `cfg`.
    pub fn new(cfg: &ExperimentConfig, spec: &AgentSpec) -> Result<Self, EpisodeError> {
        let agent_cfg = cfg
            .for_agent(spec)
            .map_err(|e| EpisodeError::Config(e.to_string()))?;
        let planner = Planner::new(&agent_cfg.planner, spec.objective)
            .map_err(|e| EpisodeError::Config(e.to_string()))?;
        Ok(Self {
            spec: spec.clone(),
            run_seed: cfg.seed,
            cfg: agent_cfg,
            planner,
        })
    }

    /// The same agent planning on `threads` threads (its decisions do not change).
    pub fn with_planner_threads(mut self, threads: usize) -> Self {
        self.planner = self.planner.with_threads(threads);
        self
    }
}

/// Runs episode `prefs.version` of agent `plan` and returns its history.
///
/// `model` is the frozen world model; `actor` is recorded in the history. `tick` is called
/// after every step (the actor sends heartbeats from it).
pub fn run_episode(
    plan: &AgentPlan,
    prefs_msg: &Preferences,
    model: &dyn Imagination,
    actor: u32,
    tick: &mut dyn FnMut(),
) -> Result<EpisodeHistory, EpisodeError> {
    let (spec, agent_cfg, planner) = (&plan.spec, &plan.cfg, &plan.planner);
    let episode = prefs_msg.version;
    let dims = model.dims();
    let rows = prefs_msg.rows as usize;
    let cols = prefs_msg.cols as usize;
    if rows * cols != prefs_msg.concentrations.len() || cols == 0 {
        return Err(EpisodeError::Prefs {
            agent: spec.id,
            reason: format!(
                "{} concentrations for shape {rows} x {cols}",
                prefs_msg.concentrations.len()
            ),
        });
    }
    let keep_probs = agent_cfg.agent.prefs.state_counts == StateCounts::Probs;
    let mut environment = env::make_env(&agent_cfg.env, plan.run_seed, u64::from(spec.seed_index))?;
    let is_tile_world = agent_cfg.env.kind == EnvKind::TileWorld;
    let resolution = agent_cfg.env.tile_world.resolution;

    let agent = u64::from(spec.id);
    let ep = u64::from(episode);
    let mut latent_rng = rng::stream(plan.run_seed, agent, ep, Purpose::Latent);
    let mut plan_rng = rng::stream(plan.run_seed, agent, ep, Purpose::Planner);
    let mut thompson_rng = rng::stream(plan.run_seed, agent, ep, Purpose::Thompson);

    let mut belief = Belief::initial(&dims);
    let mut obs = environment.reset(ep);
    let mut prev_action: Option<usize> = None;
    let mut steps = Vec::with_capacity(agent_cfg.agent.steps as usize);
    let mut sample = vec![0f32; prefs_msg.concentrations.len()];
    let mut planning = 0f64;
    let mut task_reward = 0f32;
    for _t in 0..agent_cfg.agent.steps {
        let observed = model.observe(&mut belief, prev_action, &obs.obs, &mut latent_rng);
        prefs::thompson_sample_into(
            &prefs_msg.concentrations,
            cols,
            &mut thompson_rng,
            &mut sample,
        )
        .map_err(|e| EpisodeError::Prefs {
            agent: spec.id,
            reason: e.to_string(),
        })?;
        let pref_sample = match spec.objective {
            Objective::Efe => PrefSample::None,
            Objective::Reward => PrefSample::reward_from_probs(&sample),
            Objective::State => PrefSample::state_from_probs(&sample),
        };
        let started = Instant::now();
        let decision = {
            let _span = tracing::info_span!("decision", agent = spec.id, episode).entered();
            planner.plan(model, &belief, &pref_sample, &mut plan_rng)?
        };
        planning += started.elapsed().as_secs_f64() * 1e3;
        let colour_shares =
            is_tile_world.then(|| env::tile_world::colour_shares(&obs.obs, resolution));
        steps.push(StepRecord {
            action: decision.action as u8,
            position: obs.position,
            category: obs.category as u8,
            map_changed: obs.map_changed,
            prior_sample: observed.prior_sample,
            post_sample: observed.post_sample,
            prior_probs: keep_probs.then_some(observed.prior_probs),
            colour_shares,
            efe: [
                decision.best_terms.state_info_gain,
                decision.best_terms.parameter_info_gain,
                decision.best_terms.reward_utility,
                decision.best_terms.ambiguity + decision.best_terms.risk,
            ],
        });
        obs = environment.step(decision.action);
        task_reward += obs.task_reward;
        prev_action = Some(decision.action);
        tick();
    }
    Ok(EpisodeHistory {
        agent: spec.id,
        episode,
        actor,
        summary: EpisodeSummary {
            task_reward,
            decisions: steps.len() as u32,
            planning_ms: planning,
        },
        steps,
    })
}
