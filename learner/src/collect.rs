//! Random-policy data for world-model training, and sequence replay over it.
//!
//! Collection is a plain function over an [`Environment`], so it can run in an actor process as
//! well as here. Actions are uniform, drawn from
//! `rng::stream(run_seed, agent, episode, Purpose::Collect)`; the environment's own randomness
//! comes from its streams, so an episode is a pure function of (config, seed, agent, episode).

use pepper_shared::env::{EnvConfig, EnvError, Environment, make_env};
use pepper_shared::rng::{self, Purpose};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Observation values are stored as `round(x * 255)`; FrozenLake's binary planes are exact.
const OBS_SCALE: f32 = 255.0;

/// One recorded episode of `len` actions and `len + 1` observations.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Observation length O.
    pub obs_len: usize,
    /// Observations `[(len+1) * O]`, quantised to `u8` (`x * 255`).
    pub obs: Vec<u8>,
    /// `actions[t]` is taken after observation `t`: `[len]`.
    pub actions: Vec<u8>,
    /// Reward category under the agent at observation `t`: `[len + 1]`.
    pub categories: Vec<u8>,
    /// Agent position at observation `t`: `[len + 1]`.
    pub positions: Vec<[f32; 2]>,
    /// The map changed at observation `t`: `[len + 1]`.
    pub map_changed: Vec<bool>,
}

impl Episode {
    /// Number of actions (observations minus one).
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// Whether the episode has no action.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Observation `t` as `f32` values in [0, 1], appended to `out`.
    pub fn obs_into(&self, t: usize, out: &mut Vec<f32>) {
        let o = self.obs_len;
        out.extend(
            self.obs[t * o..(t + 1) * o]
                .iter()
                .map(|&v| v as f32 / OBS_SCALE),
        );
    }

    fn push(&mut self, obs: &[f32], category: usize, position: [f32; 2], changed: bool) {
        self.obs.extend(
            obs.iter()
                .map(|&x| (x.clamp(0.0, 1.0) * OBS_SCALE).round() as u8),
        );
        self.categories.push(category.min(u8::MAX as usize) as u8);
        self.positions.push(position);
        self.map_changed.push(changed);
    }
}

/// Plays one episode of `len` uniform random actions: `env.reset(episode)` then `len` steps.
pub fn collect_episode(
    env: &mut dyn Environment,
    episode: u64,
    len: usize,
    rng: &mut ChaCha8Rng,
) -> Episode {
    let obs_len: usize = env.obs_shape().iter().product();
    let n_actions = env.num_actions().max(1);
    let mut ep = Episode {
        obs_len,
        obs: Vec::with_capacity((len + 1) * obs_len),
        actions: Vec::with_capacity(len),
        categories: Vec::with_capacity(len + 1),
        positions: Vec::with_capacity(len + 1),
        map_changed: Vec::with_capacity(len + 1),
    };
    let first = env.reset(episode);
    ep.push(&first.obs, first.category, first.position, false);
    for _ in 0..len {
        let a = rng.random_range(0..n_actions);
        let step = env.step(a);
        ep.actions.push(a as u8);
        ep.push(&step.obs, step.category, step.position, step.map_changed);
    }
    ep
}

/// Collects episodes `first..first + count` of `agent` on `cfg` with uniform actions.
pub fn collect(
    cfg: &EnvConfig,
    run_seed: u64,
    agent: u64,
    first: u64,
    count: usize,
    len: usize,
) -> Result<Vec<Episode>, EnvError> {
    let mut env = make_env(cfg, run_seed, agent)?;
    Ok((first..first + count as u64)
        .map(|e| {
            let mut rng = rng::stream(run_seed, agent, e, Purpose::Collect);
            collect_episode(env.as_mut(), e, len, &mut rng)
        })
        .collect())
}

/// Collects `count` episodes, each from its own agent `agent0 + i` (so each static-map episode
/// has its own base map).
pub fn collect_spread(
    cfg: &EnvConfig,
    run_seed: u64,
    agent0: u64,
    count: usize,
    len: usize,
) -> Result<Vec<Episode>, EnvError> {
    let mut out = Vec::with_capacity(count);
    for i in 0..count as u64 {
        out.extend(collect(cfg, run_seed, agent0 + i, 0, 1, len)?);
    }
    Ok(out)
}

/// Per-plane statistics of every stored observation, for the encoder's standardisation:
/// `shift_c = mean_c`, `scale_c = 1 / sd_c` over all values of plane `c` (`planes` planes of
/// `O / planes` values each). A plane whose values barely vary (`sd < 1e-3`) keeps scale 1.
pub fn plane_stats(episodes: &[Episode], planes: usize) -> (Vec<f32>, Vec<f32>) {
    let mut sum = vec![0f64; planes];
    let mut sq = vec![0f64; planes];
    let mut count = 0f64;
    for ep in episodes {
        let per = ep.obs_len / planes.max(1);
        if per == 0 {
            continue;
        }
        for obs in ep.obs.chunks_exact(ep.obs_len) {
            for (c, plane) in obs.chunks_exact(per).take(planes).enumerate() {
                for &v in plane {
                    let x = f64::from(v) / f64::from(OBS_SCALE);
                    sum[c] += x;
                    sq[c] += x * x;
                }
            }
            count += per as f64;
        }
    }
    let mut shift = vec![0f32; planes];
    let mut scale = vec![1f32; planes];
    if count > 0.0 {
        for c in 0..planes {
            let mean = sum[c] / count;
            let var = (sq[c] / count - mean * mean).max(0.0);
            shift[c] = mean as f32;
            if var.sqrt() >= 1e-3 {
                scale[c] = (1.0 / var.sqrt()) as f32;
            }
        }
    }
    (shift, scale)
}

/// A minibatch of `B` windows of `T` steps, time-major (row `t*B + b`).
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// B.
    pub batch: usize,
    /// T.
    pub seq_len: usize,
    /// O.
    pub obs_len: usize,
    /// Observations `[T*B*O]` in [0, 1].
    pub obs: Vec<f32>,
    /// `actions[t*B + b]` is taken after observation `t`: `[T*B]`.
    pub actions: Vec<usize>,
    /// Reward categories `[T*B]`.
    pub categories: Vec<usize>,
    /// The simulator's agent positions `[T*B]` (targets of the training-only pose term).
    pub positions: Vec<[f32; 2]>,
}

impl Batch {
    /// The windows `start..start + len` of this minibatch (columns `b` of every row `t*B + b`),
    /// as a minibatch of `len` windows in the same time-major layout.
    pub fn columns(&self, start: usize, len: usize) -> Batch {
        let (b, o) = (self.batch, self.obs_len);
        let end = (start + len).min(b);
        let len = end.saturating_sub(start);
        let mut obs = Vec::with_capacity(self.seq_len * len * o);
        let mut actions = Vec::with_capacity(self.seq_len * len);
        let mut categories = Vec::with_capacity(self.seq_len * len);
        let mut positions = Vec::with_capacity(self.seq_len * len);
        for t in 0..self.seq_len {
            let rows = t * b + start..t * b + end;
            obs.extend_from_slice(&self.obs[rows.start * o..rows.end * o]);
            actions.extend_from_slice(&self.actions[rows.clone()]);
            categories.extend_from_slice(&self.categories[rows.clone()]);
            positions.extend_from_slice(&self.positions[rows]);
        }
        Batch {
            batch: len,
            seq_len: self.seq_len,
            obs_len: o,
            obs,
            actions,
            categories,
            positions,
        }
    }
}

/// Uniform sequence replay over stored episodes.
#[derive(Debug, Clone, Default)]
pub struct Replay {
    episodes: Vec<Episode>,
}

impl Replay {
    /// Replay over `episodes`.
    pub fn new(episodes: Vec<Episode>) -> Self {
        Self { episodes }
    }

    /// The stored episodes.
    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// Total stored steps (actions).
    pub fn steps(&self) -> usize {
        self.episodes.iter().map(Episode::len).sum()
    }

    /// Samples `b` windows of `t` observations (and the `t` actions taken after them): an episode
    /// uniformly, then a start uniformly among those leaving `t` actions. `None` when no episode
    /// has `t` actions.
    pub fn sample(&self, b: usize, t: usize, rng: &mut ChaCha8Rng) -> Option<Batch> {
        let eligible: Vec<&Episode> = self.episodes.iter().filter(|e| e.len() >= t).collect();
        if eligible.is_empty() || b == 0 || t == 0 {
            return None;
        }
        let picks: Vec<(&Episode, usize)> = (0..b)
            .map(|_| {
                let ep = eligible[rng.random_range(0..eligible.len())];
                (ep, rng.random_range(0..=ep.len() - t))
            })
            .collect();
        Some(Self::assemble(&picks, t))
    }

    /// Every episode's non-overlapping windows of `t` observations (and the `t` actions after
    /// them), from its start: `(episode, start)` for `start = 0, t, 2t, ...` while
    /// `start + t <= len`, episodes in order. Empty when no episode has `t` actions.
    pub fn windows(&self, t: usize) -> Vec<(&Episode, usize)> {
        if t == 0 {
            return Vec::new();
        }
        self.episodes
            .iter()
            .flat_map(|e| {
                (0..)
                    .map(move |i| i * t)
                    .take_while(move |s| s + t <= e.len())
                    .map(move |s| (e, s))
            })
            .collect()
    }

    /// The window `[start, start + t)` of each `(episode, start)`, time-major.
    pub fn assemble(picks: &[(&Episode, usize)], t: usize) -> Batch {
        let b = picks.len();
        let obs_len = picks.first().map_or(0, |(e, _)| e.obs_len);
        let mut obs = Vec::with_capacity(t * b * obs_len);
        let mut actions = Vec::with_capacity(t * b);
        let mut categories = Vec::with_capacity(t * b);
        let mut positions = Vec::with_capacity(t * b);
        for step in 0..t {
            for (ep, start) in picks {
                let i = start + step;
                ep.obs_into(i, &mut obs);
                actions.push(ep.actions.get(i).copied().unwrap_or(0) as usize);
                categories.push(ep.categories[i] as usize);
                positions.push(ep.positions[i]);
            }
        }
        Batch {
            batch: b,
            seq_len: t,
            obs_len,
            obs,
            actions,
            categories,
            positions,
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use pepper_shared::env::Step;
    use rand::SeedableRng;

    /// A 1-D corridor of `n` cells: observation = one-hot of the cell (plane 0) and of the
    /// "colour" of the cell (plane 1, cells alternate categories 0/1); actions left/right.
    pub(crate) struct Corridor {
        pub n: usize,
        pub pos: usize,
    }

    impl Corridor {
        fn observe(&self) -> Step {
            let mut obs = vec![0.0; 2 * self.n];
            obs[self.pos] = 1.0;
            obs[self.n + self.pos] = (self.pos % 2) as f32;
            Step {
                obs,
                category: self.pos % 2,
                position: [self.pos as f32, 0.0],
                map_changed: false,
                task_reward: 0.0,
            }
        }
    }

    impl Environment for Corridor {
        fn num_actions(&self) -> usize {
            2
        }
        fn obs_shape(&self) -> [usize; 3] {
            [2, 1, self.n]
        }
        fn num_categories(&self) -> usize {
            2
        }
        fn reset(&mut self, episode: u64) -> Step {
            self.pos = episode as usize % self.n;
            self.observe()
        }
        fn step(&mut self, action: usize) -> Step {
            if action == 0 {
                self.pos = self.pos.saturating_sub(1);
            } else {
                self.pos = (self.pos + 1).min(self.n - 1);
            }
            self.observe()
        }
    }

    pub(crate) fn corridor_episodes(count: usize, len: usize) -> Vec<Episode> {
        let mut env = Corridor { n: 6, pos: 0 };
        (0..count as u64)
            .map(|e| {
                let mut rng = rng::stream(1, 0, e, Purpose::Collect);
                collect_episode(&mut env, e, len, &mut rng)
            })
            .collect()
    }

    #[test]
    fn plane_stats_are_the_mean_and_inverse_sd_of_each_plane() {
        // Two planes of 4 values; plane 0 always [1, 0, 0, 0] (mean 1/4, sd sqrt(3)/4), plane 1
        // constant 0.5 (sd 0: scale stays 1).
        let obs: Vec<u8> = [255u8, 0, 0, 0, 128, 128, 128, 128].repeat(3);
        let ep = Episode {
            obs_len: 8,
            obs,
            actions: vec![0, 0],
            categories: vec![0; 3],
            positions: vec![[0.0; 2]; 3],
            map_changed: vec![false; 3],
        };
        let (shift, scale) = plane_stats(&[ep.clone(), ep], 2);
        assert!((shift[0] - 0.25).abs() < 1e-6, "{shift:?}");
        assert!((scale[0] - 4.0 / 3f32.sqrt()).abs() < 1e-4, "{scale:?}");
        assert!((shift[1] - 128.0 / 255.0).abs() < 1e-6);
        assert_eq!(scale[1], 1.0);
        // The standardised agent-like plane has unit variance.
        let z: Vec<f32> = [1.0f32, 0.0, 0.0, 0.0]
            .iter()
            .map(|x| (x - shift[0]) * scale[0])
            .collect();
        let var = z.iter().map(|v| v * v).sum::<f32>() / 4.0;
        assert!((var - 1.0).abs() < 1e-4, "{var}");
        assert_eq!(plane_stats(&[], 2), (vec![0.0; 2], vec![1.0; 2]));
    }

    #[test]
    fn episodes_record_every_step_consistently() {
        let eps = corridor_episodes(3, 10);
        let ep = &eps[1];
        assert_eq!(ep.len(), 10);
        assert_eq!(ep.obs.len(), 11 * 12);
        assert_eq!(ep.categories.len(), 11);
        // Replay the actions: positions follow the corridor dynamics.
        let mut pos = 1usize;
        for t in 0..10 {
            assert_eq!(ep.positions[t][0] as usize, pos);
            assert_eq!(ep.categories[t] as usize, pos % 2);
            pos = if ep.actions[t] == 0 {
                pos.saturating_sub(1)
            } else {
                (pos + 1).min(5)
            };
        }
        // Deterministic, and different episodes draw different actions.
        assert_eq!(corridor_episodes(3, 10), eps);
        assert_ne!(eps[0].actions, eps[2].actions);
    }

    #[test]
    fn replay_windows_are_time_major_slices_of_episodes() {
        let replay = Replay::new(corridor_episodes(4, 12));
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let batch = replay.sample(5, 7, &mut rng).unwrap();
        assert_eq!((batch.batch, batch.seq_len, batch.obs_len), (5, 7, 12));
        assert_eq!(batch.obs.len(), 7 * 5 * 12);
        for t in 0..7 {
            for b in 0..5 {
                let row = t * 5 + b;
                let o = &batch.obs[row * 12..(row + 1) * 12];
                let cell = o[..6].iter().position(|&x| x == 1.0).unwrap();
                assert_eq!(batch.categories[row], cell % 2);
                if t + 1 < 7 {
                    // The next observation is the effect of this action.
                    let next = &batch.obs[(row + 5) * 12..(row + 6) * 12];
                    let cell2 = next[..6].iter().position(|&x| x == 1.0).unwrap();
                    let want = if batch.actions[row] == 0 {
                        cell.saturating_sub(1)
                    } else {
                        (cell + 1).min(5)
                    };
                    assert_eq!(cell2, want);
                }
            }
        }
        assert!(replay.sample(2, 13, &mut rng).is_none());
    }

    #[test]
    fn windows_cut_every_episode_into_non_overlapping_windows_from_its_start() {
        let mut eps = corridor_episodes(2, 12);
        eps.extend(corridor_episodes(1, 7));
        let replay = Replay::new(eps);
        let starts: Vec<(usize, usize)> = replay
            .windows(5)
            .iter()
            .map(|(e, s)| (e.len(), *s))
            .collect();
        assert_eq!(starts, vec![(12, 0), (12, 5), (12, 0), (12, 5), (7, 0)]);
        assert_eq!(replay.windows(12).len(), 2);
        assert!(replay.windows(13).is_empty());
        assert!(replay.windows(0).is_empty());
    }

    #[test]
    fn column_blocks_of_a_minibatch_are_the_minibatches_of_their_windows() {
        let eps = corridor_episodes(4, 12);
        let picks: Vec<(&Episode, usize)> =
            vec![(&eps[0], 1), (&eps[1], 0), (&eps[2], 3), (&eps[3], 2)];
        let whole = Replay::assemble(&picks, 6);
        for (start, len) in [(0, 2), (2, 2), (1, 3)] {
            let part = whole.columns(start, len);
            assert_eq!(part, Replay::assemble(&picks[start..start + len], 6));
        }
    }
}
