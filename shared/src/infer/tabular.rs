//! A small hand-built world model behind [`Imagination`], for behaviour tests of the planner.
//!
//! A grid world whose latent state is the agent's cell: `V = 1` variable with `K = W*H` classes
//! (cell `row*W + col`), no deterministic state (`Hd = 0`), FrozenLake actions (LEFT 0, DOWN 1,
//! RIGHT 2, UP 3; a move into the border stays), deterministic transitions. Per imagined step:
//! the prior is one-hot on the next cell (so the sample is that cell), the posterior equals the
//! prior (no state information gain), the observation is the one-hot agent plane (`O = K`, no
//! ambiguity), the reward category is the cell's tile category, and the ensemble's members
//! disagree about the next cell with the variance configured for it (the parameter information
//! gain of entering that cell).
//!
//! Two ways to know the tiles:
//! - [`TabularModel::from_map`]: a fixed map; observations are the one-hot agent plane `[K]`.
//! - [`TabularModel::lake`] (and [`TabularModel::from_env`]): a perfect model of FrozenLake that
//!   reads the agent's cell *and* the current map from each observation (the five planes
//!   `[5 * K]`: frozen, hole, sub-goal, goal, agent). The tile category of every cell is carried
//!   in the deterministic state (`Hd = K`, `h[cell] = category`), so imagined steps score the map
//!   the agent last saw, also after a map change (a volatile lake); imagination assumes the map
//!   stays as seen. Imagined observations are the tile planes of that map plus the agent plane.

use rand_chacha::ChaCha8Rng;

use super::kernels::sample_categorical;
use super::{Belief, Dims, Imagination, ImaginedStep, Observed, Rollouts};

/// Errors building a [`TabularModel`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TabularError {
    /// The map is empty, ragged or too large.
    #[error("bad map: {0}")]
    Map(String),
    /// A tile letter other than `S F H U G`.
    #[error("unknown tile {0:?}")]
    Tile(char),
    /// A per-cell vector of the wrong length.
    #[error("{what}: expected {expected} values, got {got}")]
    Len {
        /// Which vector.
        what: &'static str,
        /// Number of cells.
        expected: usize,
        /// Length found.
        got: usize,
    },
}

/// A deterministic grid world as an [`Imagination`].
#[derive(Debug, Clone, PartialEq)]
pub struct TabularModel {
    width: usize,
    height: usize,
    /// Tile category per cell (FrozenLake: 0 frozen, 1 hole, 2 sub-goal, 3 goal).
    categories: Vec<usize>,
    num_categories: usize,
    /// Ensemble variance for entering each cell.
    disagreement: Vec<f32>,
    start: usize,
    members: usize,
    embed: usize,
    /// Read the tiles from each observation's planes (carried in `h`) instead of the fixed map.
    read_tiles: bool,
}

/// FrozenLake observation planes: frozen (and start), hole, sub-goal, goal, agent.
const LAKE_PLANES: usize = 5;
/// Index of the agent plane.
const AGENT_PLANE: usize = 4;

impl TabularModel {
    /// The perfect model ([`TabularModel::lake`]) of an environment config's FrozenLake: its
    /// side from the fixed map's rows and columns (`env.frozen_lake.map`) or from
    /// `env.frozen_lake.size`; the error says why another environment has none.
    pub fn from_env(env: &crate::env::EnvConfig) -> Result<Self, String> {
        if env.kind != crate::env::EnvKind::FrozenLake {
            return Err(format!(
                "the tabular model needs env.kind = \"frozen_lake\", got {:?}",
                env.kind.to_string()
            ));
        }
        let (width, height) = match &env.frozen_lake.map {
            Some(rows) => (rows.first().map_or(0, |r| r.chars().count()), rows.len()),
            None => (env.frozen_lake.size, env.frozen_lake.size),
        };
        Self::lake(width, height).map_err(|e| e.to_string())
    }

    /// A perfect model of a `width x height` FrozenLake whose observations are the five planes
    /// `[5 * K]`: the agent's cell and every tile are read from each observation (see the module
    /// documentation), 4 reward categories, no ensemble disagreement, 5 members.
    pub fn lake(width: usize, height: usize) -> Result<Self, TabularError> {
        if width == 0 || height == 0 || width * height > usize::from(u16::MAX) {
            return Err(TabularError::Map(format!(
                "a {width}x{height} lake needs 1..=65535 cells"
            )));
        }
        let row = "F".repeat(width);
        let rows: Vec<&str> = (0..height).map(|_| row.as_str()).collect();
        let mut m = Self::from_map(&rows)?;
        m.read_tiles = true;
        Ok(m)
    }

    /// A model of a FrozenLake-style map (rows of `S F H U G`: start and frozen are category 0,
    /// hole 1, sub-goal `U` 2, goal 3), 4 reward categories, no ensemble disagreement, 5 members
    /// with 4-dimensional predictions.
    pub fn from_map(rows: &[&str]) -> Result<Self, TabularError> {
        let height = rows.len();
        let width = rows.first().map_or(0, |r| r.chars().count());
        if height == 0 || width == 0 || rows.iter().any(|r| r.chars().count() != width) {
            return Err(TabularError::Map(
                "rows must be non-empty and equally long".into(),
            ));
        }
        if width * height > usize::from(u16::MAX) {
            return Err(TabularError::Map(
                "more cells than a u16 class index holds".into(),
            ));
        }
        let mut categories = Vec::with_capacity(width * height);
        let mut start = 0;
        for (cell, ch) in rows.iter().flat_map(|r| r.chars()).enumerate() {
            let cat = match ch {
                'S' => {
                    start = cell;
                    0
                }
                'F' => 0,
                'H' => 1,
                'U' => 2,
                'G' => 3,
                other => return Err(TabularError::Tile(other)),
            };
            categories.push(cat);
        }
        let cells = width * height;
        Ok(Self {
            width,
            height,
            categories,
            num_categories: 4,
            disagreement: vec![0.0; cells],
            start,
            members: 5,
            embed: 4,
            read_tiles: false,
        })
    }

    /// The same model with ensemble variance `d[cell]` for entering each cell.
    pub fn with_disagreement(mut self, d: Vec<f32>) -> Result<Self, TabularError> {
        if d.len() != self.cells() {
            return Err(TabularError::Len {
                what: "disagreement",
                expected: self.cells(),
                got: d.len(),
            });
        }
        self.disagreement = d;
        Ok(self)
    }

    /// Number of cells `K = W*H`.
    pub fn cells(&self) -> usize {
        self.width * self.height
    }

    /// The start cell (`S`, or 0 if the map has none).
    pub fn start(&self) -> usize {
        self.start
    }

    /// `(col, row)` of a cell.
    pub fn position(&self, cell: usize) -> (usize, usize) {
        (cell % self.width, cell / self.width)
    }

    /// The tile category of a cell.
    pub fn category(&self, cell: usize) -> usize {
        self.categories.get(cell).copied().unwrap_or(0)
    }

    /// The cell reached from `cell` by `action` (LEFT 0, DOWN 1, RIGHT 2, UP 3; border and unknown
    /// actions stay).
    pub fn next_cell(&self, cell: usize, action: usize) -> usize {
        let (c, r) = self.position(cell);
        let (c, r) = match action {
            0 => (c.saturating_sub(1), r),
            1 => (c, (r + 1).min(self.height - 1)),
            2 => ((c + 1).min(self.width - 1), r),
            3 => (c, r.saturating_sub(1)),
            _ => (c, r),
        };
        r * self.width + c
    }

    /// The observation of the agent in `cell`: the one-hot agent plane `[K]` for a fixed map;
    /// for [`TabularModel::lake`] the five planes `[5 * K]` of the model's own tiles (all frozen
    /// unless built otherwise) with the agent in `cell`.
    pub fn observation(&self, cell: usize) -> Vec<f32> {
        let k = self.cells();
        if !self.read_tiles {
            let mut o = vec![0.0; k];
            if let Some(x) = o.get_mut(cell) {
                *x = 1.0;
            }
            return o;
        }
        let mut o = vec![0.0; LAKE_PLANES * k];
        for (c, &cat) in self.categories.iter().enumerate() {
            o[cat * k + c] = 1.0;
        }
        if cell < k {
            o[AGENT_PLANE * k + cell] = 1.0;
        }
        o
    }

    /// The agent plane of an observation (`[K]`).
    fn agent_plane<'a>(&self, obs: &'a [f32]) -> &'a [f32] {
        let k = self.cells();
        if self.read_tiles {
            obs.get(AGENT_PLANE * k..(AGENT_PLANE + 1) * k)
                .unwrap_or(obs)
        } else {
            obs
        }
    }

    /// The cell an observation shows (argmax of the agent plane).
    fn cell_of(&self, obs: &[f32]) -> usize {
        let plane = self.agent_plane(obs);
        let mut best = 0;
        for (i, &x) in plane.iter().enumerate().take(self.cells()) {
            if x > plane[best] {
                best = i;
            }
        }
        best
    }

    /// `h` of an observation: the tile category of every cell, `h[c] = p` for the first tile
    /// plane `p` (frozen 0, hole 1, sub-goal 2, goal 3) set at `c`, else 0.
    fn tiles_of(&self, obs: &[f32], h: &mut Vec<f32>) {
        let k = self.cells();
        h.clear();
        h.extend((0..k).map(|c| {
            (0..self.num_categories)
                .find(|&p| obs.get(p * k + c).is_some_and(|&x| x > 0.5))
                .unwrap_or(0) as f32
        }));
    }

    /// The category of `cell` in rollout state `h` (`[K]` when reading tiles, else the map's).
    fn category_in(&self, h: &[f32], cell: usize) -> usize {
        match h.get(cell) {
            Some(&c) if self.read_tiles => (c.max(0.0) as usize).min(self.num_categories - 1),
            _ => self.category(cell),
        }
    }

    /// Member `m`'s prediction value for entering `cell`: `(m - (M-1)/2) * sqrt(12 d / (M^2 - 1))`,
    /// whose population variance over members is exactly `d`.
    fn member_value(&self, m: usize, cell: usize) -> f32 {
        let mm = self.members as f32;
        if self.members < 2 {
            return 0.0;
        }
        let d = self.disagreement.get(cell).copied().unwrap_or(0.0).max(0.0);
        (m as f32 - (mm - 1.0) / 2.0) * (12.0 * d / (mm * mm - 1.0)).sqrt()
    }
}

impl Imagination for TabularModel {
    fn dims(&self) -> Dims {
        Dims {
            latent_vars: 1,
            latent_classes: self.cells(),
            deter: if self.read_tiles { self.cells() } else { 0 },
            obs_len: if self.read_tiles {
                LAKE_PLANES * self.cells()
            } else {
                self.cells()
            },
            num_actions: 4,
            reward_cats: self.num_categories,
            ensemble: self.members,
            embed: self.embed,
        }
    }

    /// The prior is one-hot on the transition of the belief's cell (uniform on the first step),
    /// the posterior one-hot on the observed cell; both are sampled (one uniform each). Reading
    /// tiles, the new belief's `h` is the observed map's categories.
    fn observe(
        &self,
        belief: &mut Belief,
        prev_action: Option<usize>,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
    ) -> Observed {
        let k = self.cells();
        let mut prior_probs = vec![0.0; k];
        match prev_action {
            Some(a) => {
                let from = belief.s.first().map_or(self.start, |&s| usize::from(s));
                prior_probs[self.next_cell(from.min(k - 1), a)] = 1.0;
            }
            None => prior_probs.fill(1.0 / k as f32),
        }
        let mut post_probs = vec![0.0; k];
        let cell = self.cell_of(obs);
        post_probs[cell] = 1.0;
        let mut prior_sample = vec![0u16];
        sample_categorical(&prior_probs, k, rng, &mut prior_sample);
        let mut post_sample = vec![0u16];
        sample_categorical(&post_probs, k, rng, &mut post_sample);
        if self.read_tiles {
            self.tiles_of(obs, &mut belief.h);
        } else {
            belief.h.clear();
        }
        belief.s = post_sample.clone();
        Observed {
            prior_probs,
            post_probs,
            prior_sample,
            post_sample,
        }
    }

    fn begin(&self, belief: &Belief, n: usize) -> Rollouts {
        let h = if self.read_tiles && belief.h.len() == self.cells() {
            belief.h.clone()
        } else if self.read_tiles {
            self.categories.iter().map(|&c| c as f32).collect()
        } else {
            Vec::new()
        };
        let b = Belief {
            h,
            s: vec![belief.s.first().copied().unwrap_or(0)],
            change: 0.0,
        };
        Rollouts::copies(&b, n)
    }

    fn step(
        &self,
        r: &mut Rollouts,
        actions: &[usize],
        rng: &mut ChaCha8Rng,
        out: &mut ImaginedStep,
    ) {
        let d = self.dims();
        let (n, k, e) = (r.n, self.cells(), self.embed);
        let (hd, o) = (d.deter, d.obs_len);
        out.resize(&d, n);
        r.s.resize(n, 0);
        r.h.resize(n * hd, 0.0);
        out.prior_probs.fill(0.0);
        if out.needs.observation {
            out.obs_probs.fill(0.0);
        }
        out.reward_probs.fill(0.0);
        for i in 0..n {
            let h = &r.h[i * hd..(i + 1) * hd];
            let from = usize::from(r.s[i]).min(k - 1);
            let to = self.next_cell(from, actions.get(i).copied().unwrap_or(usize::MAX));
            out.prior_probs[i * k + to] = 1.0;
            if out.needs.observation {
                let obs = &mut out.obs_probs[i * o..(i + 1) * o];
                if self.read_tiles {
                    // The tile planes of the map in h, then the agent plane.
                    for c in 0..k {
                        obs[self.category_in(h, c) * k + c] = 1.0;
                    }
                    obs[AGENT_PLANE * k + to] = 1.0;
                } else {
                    obs[to] = 1.0;
                }
            }
            out.reward_probs[i * d.reward_cats + self.category_in(h, to)] = 1.0;
            for m in 0..self.members {
                let at = (m * n + i) * e;
                out.ensemble_pred[at..at + e].fill(self.member_value(m, to));
            }
        }
        sample_categorical(&out.prior_probs, k, rng, &mut out.sample);
        out.post_probs.copy_from_slice(&out.prior_probs);
        r.s.copy_from_slice(&out.sample);
    }

    /// The imagined observation is the one-hot agent plane (and the known tiles): no ambiguity.
    fn fixed_ambiguity(&self) -> Option<f32> {
        Some(0.0)
    }

    /// Each rollout steps on its own and draws one uniform (the sample of its one variable).
    fn separable(&self) -> Option<super::Separable> {
        Some(super::Separable {
            words_per_rollout: 1,
            min_block: 1,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::efe::parameter_info_gain;
    use crate::rng::{Purpose, stream};

    #[test]
    fn map_parsing_and_moves() {
        let m = TabularModel::from_map(&["SFF", "FHU", "FFG"]).unwrap();
        assert_eq!(m.cells(), 9);
        assert_eq!(m.start(), 0);
        assert_eq!(m.category(4), 1);
        assert_eq!(m.category(5), 2);
        assert_eq!(m.category(8), 3);
        assert_eq!(m.next_cell(0, 0), 0, "LEFT into the border stays");
        assert_eq!(m.next_cell(0, 3), 0, "UP into the border stays");
        assert_eq!(m.next_cell(0, 2), 1);
        assert_eq!(m.next_cell(0, 1), 3);
        assert_eq!(m.next_cell(8, 1), 8);
        assert!(TabularModel::from_map(&["SF", "F"]).is_err());
        assert_eq!(
            TabularModel::from_map(&["SX"]).unwrap_err(),
            TabularError::Tile('X')
        );
    }

    #[test]
    fn step_outputs_follow_the_grid() {
        let dis = vec![0.0, 0.0, 2.0, 0.0];
        let m = TabularModel::from_map(&["SF", "UG"])
            .unwrap()
            .with_disagreement(dis)
            .unwrap();
        let mut rng = stream(0, 0, 0, Purpose::Misc);
        let mut b = Belief::initial(&m.dims());
        let o = m.observe(&mut b, None, &m.observation(0), &mut rng);
        assert_eq!(o.post_sample, vec![0]);
        let mut r = m.begin(&b, 2);
        let mut out = ImaginedStep::new(&m.dims(), 2);
        m.step(&mut r, &[1, 2], &mut rng, &mut out);
        assert_eq!(r.s, vec![2, 1]);
        assert_eq!(out.sample, vec![2, 1]);
        assert_eq!(
            &out.reward_probs[..4],
            &[0.0, 0.0, 1.0, 0.0],
            "entered the sub-goal"
        );
        assert_eq!(&out.reward_probs[4..], &[1.0, 0.0, 0.0, 0.0]);
        assert!((parameter_info_gain(&out.ensemble_pred, 5, 2, 0) - 2.0).abs() < 1e-5);
        assert_eq!(parameter_info_gain(&out.ensemble_pred, 5, 2, 1), 0.0);
        assert_eq!(out.post_probs, out.prior_probs);
    }

    /// Five planes of a 2x2 lake with the given tile categories and the agent on `agent`.
    fn planes(cats: [usize; 4], agent: usize) -> Vec<f32> {
        let mut o = vec![0f32; 5 * 4];
        for (c, &cat) in cats.iter().enumerate() {
            o[cat * 4 + c] = 1.0;
        }
        o[4 * 4 + agent] = 1.0;
        o
    }

    #[test]
    fn a_lake_model_reads_the_agent_and_the_current_map_from_each_observation() {
        let m = TabularModel::lake(2, 2).unwrap();
        let d = m.dims();
        assert_eq!((d.latent_classes, d.deter, d.obs_len), (4, 4, 20));
        let mut rng = stream(0, 0, 0, Purpose::Misc);
        let mut b = Belief::initial(&d);
        // Map 1: a hole right of the start; the agent on cell 0.
        let o = m.observe(&mut b, None, &planes([0, 1, 0, 3], 0), &mut rng);
        assert_eq!(o.post_sample, vec![0]);
        assert_eq!(b.h, vec![0.0, 1.0, 0.0, 3.0]);
        let mut r = m.begin(&b, 2);
        let mut out = ImaginedStep::new(&d, 2);
        m.step(&mut r, &[2, 1], &mut rng, &mut out);
        assert_eq!(r.s, vec![1, 2]);
        assert_eq!(
            &out.reward_probs[..4],
            &[0.0, 1.0, 0.0, 0.0],
            "RIGHT enters the hole"
        );
        assert_eq!(&out.reward_probs[4..], &[1.0, 0.0, 0.0, 0.0]);
        // The imagined observation: the tile planes of the map seen plus the agent plane.
        let mut want = planes([0, 1, 0, 3], 1);
        assert_eq!(&out.obs_probs[..20], &want[..]);
        // Map 2 (a volatile lake changed): the sub-goal is now where the hole was.
        m.observe(&mut b, Some(1), &planes([0, 2, 1, 3], 2), &mut rng);
        assert_eq!(b.s, vec![2]);
        let mut r = m.begin(&b, 1);
        let mut out = ImaginedStep::new(&d, 1);
        m.step(&mut r, &[3], &mut rng, &mut out);
        assert_eq!(r.s, vec![0]);
        m.step(&mut r, &[2], &mut rng, &mut out);
        assert_eq!(
            &out.reward_probs[..],
            &[0.0, 0.0, 1.0, 0.0],
            "now a sub-goal"
        );
        want = planes([0, 2, 1, 3], 1);
        assert_eq!(&out.obs_probs[..], &want[..]);
        assert_eq!(m.observation(3), planes([0, 0, 0, 0], 3));
    }

    #[test]
    fn from_env_sizes_the_lake_from_the_map_or_the_size() {
        let mut env = crate::env::EnvConfig::default();
        env.frozen_lake.size = 6;
        env.frozen_lake.map = None;
        assert_eq!(TabularModel::from_env(&env).unwrap().cells(), 36);
        env.frozen_lake.map = Some(vec!["SFF".into(), "FHG".into()]);
        let m = TabularModel::from_env(&env).unwrap();
        assert_eq!((m.cells(), m.dims().obs_len), (6, 30));
        env.kind = crate::env::EnvKind::TileWorld;
        assert!(
            TabularModel::from_env(&env)
                .unwrap_err()
                .contains("frozen_lake")
        );
    }
}
