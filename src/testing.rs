//! Helpers for the end-to-end tests: a tiny FrozenLake config and a tabular planning model that
//! reads FrozenLake observations, so the runtime can be exercised without a trained world model.

use pepper_shared::config::ExperimentConfig;
use pepper_shared::infer::tabular::TabularModel;
use pepper_shared::infer::{Belief, Dims, Imagination, ImaginedStep, Observed, Rollouts};
use rand_chacha::ChaCha8Rng;

/// The 4x4 map of the tiny config.
pub const MAP: [&str; 4] = ["SFFF", "FHFH", "FFFU", "HFFG"];

/// A tiny sweep: 3 objectives x 2 volatility levels x 2 seeds on a 4x4 lake, 3 episodes x 6 steps.
pub fn tiny_config() -> ExperimentConfig {
    let text = format!(
        r#"
name = "tiny"
seed = 11
[env]
kind = "frozen_lake"
[env.frozen_lake]
size = 4
map = [{}]
subgoals = 1
[agent]
episodes = 3
steps = 6
[planner]
candidates = 8
horizon = 3
[sweep]
objectives = ["efe", "reward", "state"]
volatility = [0, 1]
seeds = 2
"#,
        MAP.iter()
            .map(|r| format!("\"{r}\""))
            .collect::<Vec<_>>()
            .join(", ")
    );
    match ExperimentConfig::from_toml_str(&text, "tiny", &[]) {
        Ok(cfg) => cfg,
        Err(e) => panic!("the tiny config is valid: {e}"),
    }
}

/// [`TabularModel`] of [`MAP`] that reads the agent plane (plane 4) of FrozenLake observations.
#[derive(Debug, Clone)]
pub struct LakeTabular {
    inner: TabularModel,
}

impl LakeTabular {
    /// The tabular model of [`MAP`].
    pub fn new() -> Self {
        match TabularModel::from_map(&MAP) {
            Ok(inner) => Self { inner },
            Err(e) => panic!("the tiny map is valid: {e}"),
        }
    }
}

impl Default for LakeTabular {
    fn default() -> Self {
        Self::new()
    }
}

impl Imagination for LakeTabular {
    fn dims(&self) -> Dims {
        self.inner.dims()
    }

    /// `obs`: `[5 * 16]` FrozenLake planes; the agent plane is passed on.
    fn observe(
        &self,
        belief: &mut Belief,
        prev_action: Option<usize>,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
    ) -> Observed {
        let cells = self.inner.cells();
        let plane = obs.get(4 * cells..5 * cells).unwrap_or(obs);
        self.inner.observe(belief, prev_action, plane, rng)
    }

    fn begin(&self, belief: &Belief, n: usize) -> Rollouts {
        self.inner.begin(belief, n)
    }

    fn step(
        &self,
        r: &mut Rollouts,
        actions: &[usize],
        rng: &mut ChaCha8Rng,
        out: &mut ImaginedStep,
    ) {
        self.inner.step(r, actions, rng, out)
    }
}
