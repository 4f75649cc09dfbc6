//! The preference store: every agent's Dirichlet preferences, applied exactly once per episode.
//!
//! The learner owns one [`Dirichlet`] per agent. An [`EpisodeHistory`] for `(agent, e)` is applied
//! only when `e` is the agent's next episode; a duplicate (`e` already applied) or a history from
//! the future is refused and changes nothing. Applying an episode:
//!
//! 1. builds the episode's counts (reward categories, or the prior samples of the latent state),
//! 2. scores them: log marginal likelihood under the preferences the agent acted with,
//! 3. updates `c <- c + alpha * counts` (with the short-term rule, if any),
//! 4. appends the episode record to `agents/agent-<id>.jsonl`, appends the episode's timing to
//!    `timings/agent-<id>.jsonl` and writes the agent's checkpoint atomically (temp file +
//!    rename), in that order,
//! 5. returns the preferences of version `e + 1` to broadcast.
//!
//! A restart restores every agent from its checkpoint and drops record and timing lines of
//! episodes the checkpoint does not contain, so a crash anywhere in step 4 costs nothing and
//! duplicates nothing: both files hold each applied episode exactly once.
//!
//! The records ([`EpisodeRecord`]) hold only what happened in an episode, which depends on
//! (run seed, agent, episode) alone, so two runs of one sweep write them byte for byte alike on
//! any number of actors, after restarts and after a resume. How an episode was executed (which
//! actor process ran it, the planner's wall time) differs between runs and goes to the side file
//! ([`EpisodeTiming`]) instead. A run directory written before the side file existed has no
//! `timings/` (or lacks the lines of the episodes applied before); timings are a diagnostic, and
//! nothing requires a line for every episode.

use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use pepper_shared::config::{AgentSpec, ExperimentConfig};
use pepper_shared::efe::Objective;
use pepper_shared::metrics;
use pepper_shared::prefs::{self, Dirichlet, EpisodeStats, PrefKind, StateCounts};
use pepper_shared::protocol::{EpisodeHistory, PREF_KIND_REWARD, PREF_KIND_STATE, Preferences};
use serde::{Deserialize, Serialize};

/// Why a history was not applied, or the store could not be used.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The agent id is not part of this run.
    #[error("unknown agent {0}")]
    UnknownAgent(u32),
    /// The episode was already applied (a resend); nothing changes.
    #[error("duplicate history for agent {agent} episode {episode} (next is {next})")]
    Duplicate {
        /// Agent id.
        agent: u32,
        /// Episode of the history.
        episode: u32,
        /// The episode the store waits for.
        next: u32,
    },
    /// The episode is ahead of the one the store waits for.
    #[error("out-of-order history for agent {agent} episode {episode} (next is {next})")]
    Future {
        /// Agent id.
        agent: u32,
        /// Episode of the history.
        episode: u32,
        /// The episode the store waits for.
        next: u32,
    },
    /// The agent has run all its episodes.
    #[error("agent {agent} has finished its {episodes} episodes")]
    Finished {
        /// Agent id.
        agent: u32,
        /// Episodes per agent.
        episodes: u32,
    },
    /// The history's contents do not fit the agent (shape, category range).
    #[error("history for agent {agent} episode {episode} does not fit: {reason}")]
    Malformed {
        /// Agent id.
        agent: u32,
        /// Episode of the history.
        episode: u32,
        /// What is wrong.
        reason: String,
    },
    /// Preference maths refused the counts.
    #[error(transparent)]
    Prefs(#[from] prefs::PrefsError),
    /// The run directory's folders could not be created.
    #[error(transparent)]
    RunDir(#[from] pepper_shared::rundir::RunDirError),
    /// Reading or writing the run directory failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A checkpoint or record could not be decoded.
    #[error("{path}: {message}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// One agent's persistent learner state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentCheckpoint {
    /// The agent.
    pub spec: AgentSpec,
    /// Its preferences after the last applied episode.
    pub prefs: Dirichlet,
    /// The trajectory of the last applied episode (for the Hausdorff distance to the next).
    pub last_trajectory: Vec<[f32; 2]>,
}

/// What the learner writes for every applied episode (one JSON line in `agents/<id>.jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Agent id.
    pub agent: u32,
    /// Condition label (objective, volatility, extra keys).
    pub condition: String,
    /// Objective name.
    pub objective: String,
    /// Map change period (0 = static).
    pub volatility_every: u32,
    /// Seed index within the condition.
    pub seed_index: u32,
    /// Episode index.
    pub episode: u32,
    /// Agent positions at each decision.
    pub trajectory: Vec<[f32; 2]>,
    /// Observed tile category at each decision.
    pub categories: Vec<u8>,
    /// Actions taken.
    pub actions: Vec<u8>,
    /// Steps at which the map changed.
    pub map_changes: Vec<u32>,
    /// Posterior latent sample at each decision, `[T][V]` class indices (for the latent PCA).
    pub post_samples: Vec<Vec<u16>>,
    /// Which preferences were learnt (`reward` or `state`).
    pub pref_kind: PrefKind,
    /// Concentration rows x cols.
    pub pref_shape: [u32; 2],
    /// Concentrations after this episode's update, `[rows * cols]`.
    pub concentrations: Vec<f32>,
    /// Mean over rows of the entropy of the expected categorical after the update (nats).
    pub entropy: f64,
    /// Dirichlet-multinomial log marginal likelihood of the episode's counts under the
    /// preferences the agent acted with.
    pub log_marginal_likelihood: f64,
    /// `log_marginal_likelihood / steps`.
    pub lml_per_step: f64,
    /// Symmetric Hausdorff distance to the previous episode's trajectory (none for episode 0).
    pub hausdorff_prev: Option<f32>,
    /// Sum of the environment's task reward (metrics only).
    pub task_reward: f32,
    /// Mean TileWorld colour shares (red, green, grey wall), if the environment has them.
    pub colour_shares: Option<[f32; 3]>,
    /// Mean over steps of the chosen plans' EFE terms.
    pub efe_terms: [f32; 4],
}

/// How one applied episode was executed (one JSON line in `timings/agent-<id>.jsonl`, beside
/// the agent's [`EpisodeRecord`]s): facts that differ between two runs of one sweep and so are
/// kept out of the records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeTiming {
    /// Agent id.
    pub agent: u32,
    /// Condition label (as in the record).
    pub condition: String,
    /// Episode index.
    pub episode: u32,
    /// Actor process that ran the episode.
    pub actor: u32,
    /// Planner wall time over the episode, milliseconds.
    pub planning_ms: f64,
}

/// Which preferences an objective learns. The EFE baseline does not use preferences; it keeps
/// passive state preferences so its latent-state statistics are logged like the others'.
pub fn pref_kind_for(objective: Objective) -> PrefKind {
    match objective {
        Objective::Reward => PrefKind::Reward,
        Objective::State | Objective::Efe => PrefKind::State,
    }
}

/// Every agent's preferences, with persistence in the run directory.
#[derive(Debug)]
pub struct PreferenceStore {
    agents: BTreeMap<u32, AgentCheckpoint>,
    cfg: ExperimentConfig,
    dims: PrefDims,
    dir: Option<PathBuf>,
}

/// Sizes the preferences need: reward categories, latent variables and classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PrefDims {
    /// Reward categories `C`.
    pub reward_cats: usize,
    /// Latent variables `V`.
    pub latent_vars: usize,
    /// Classes per latent variable `K`.
    pub latent_classes: usize,
}

impl PreferenceStore {
    /// A store for `cfg`'s agents. With `dir`, state is persisted under it and restored from it if
    /// checkpoints exist (a restarted learner continues where it stopped).
    pub fn open(
        cfg: &ExperimentConfig,
        dims: PrefDims,
        dir: Option<&Path>,
    ) -> Result<Self, StoreError> {
        let mut agents = BTreeMap::new();
        for spec in cfg.agents() {
            let restored = match dir {
                Some(d) => Self::restore(d, &spec)?,
                None => None,
            };
            let ck = match restored {
                Some(ck) => ck,
                None => AgentCheckpoint {
                    prefs: fresh_prefs(cfg, &spec, dims)?,
                    spec: spec.clone(),
                    last_trajectory: Vec::new(),
                },
            };
            agents.insert(spec.id, ck);
        }
        if let Some(d) = dir {
            pepper_shared::rundir::create_folders(d)?;
        }
        Ok(Self {
            agents,
            cfg: cfg.clone(),
            dims,
            dir: dir.map(Path::to_path_buf),
        })
    }

    fn restore(dir: &Path, spec: &AgentSpec) -> Result<Option<AgentCheckpoint>, StoreError> {
        let path = pepper_shared::rundir::checkpoint_file(dir, spec.id);
        let text = match fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                // No checkpoint: no episode of this agent was confirmed, so any record or timing
                // lines (written just before a crash) are unconfirmed and dropped.
                for p in [
                    pepper_shared::rundir::records_file(dir, spec.id),
                    pepper_shared::rundir::timings_file(dir, spec.id),
                ] {
                    keep_applied(&p, 0)?;
                }
                return Ok(None);
            }
            Err(source) => return Err(StoreError::Io { path, source }),
        };
        let ck: AgentCheckpoint = serde_json::from_str(&text).map_err(|e| StoreError::Corrupt {
            path: path.clone(),
            message: e.to_string(),
        })?;
        if ck.spec != *spec {
            return Err(StoreError::Corrupt {
                path,
                message: format!(
                    "checkpoint is for agent {:?}, this run has {:?}",
                    ck.spec.condition, spec.condition
                ),
            });
        }
        // Drop record and timing lines the checkpoint does not contain (a crash between the
        // appends and the checkpoint).
        let applied = ck.prefs.episode();
        for p in [
            pepper_shared::rundir::records_file(dir, spec.id),
            pepper_shared::rundir::timings_file(dir, spec.id),
        ] {
            keep_applied(&p, applied)?;
        }
        Ok(Some(ck))
    }

    /// The sizes this store was opened with.
    pub fn dims(&self) -> PrefDims {
        self.dims
    }

    /// The agent ids of this run.
    pub fn agent_ids(&self) -> impl Iterator<Item = u32> + '_ {
        self.agents.keys().copied()
    }

    /// The next episode agent `agent` runs (also the current preferences' version).
    pub fn next_episode(&self, agent: u32) -> Result<u32, StoreError> {
        self.agents
            .get(&agent)
            .map(|a| a.prefs.episode() as u32)
            .ok_or(StoreError::UnknownAgent(agent))
    }

    /// Whether every agent has run all its episodes.
    pub fn all_done(&self) -> bool {
        self.agents
            .values()
            .all(|a| a.prefs.episode() >= u64::from(self.cfg.agent.episodes))
    }

    /// Episodes applied over all agents.
    pub fn episodes_applied(&self) -> u64 {
        self.agents.values().map(|a| a.prefs.episode()).sum()
    }

    /// The current preferences of `agent`, versioned by the next episode.
    pub fn current(&self, agent: u32) -> Result<Preferences, StoreError> {
        let a = self
            .agents
            .get(&agent)
            .ok_or(StoreError::UnknownAgent(agent))?;
        Ok(preferences_message(agent, &a.prefs))
    }

    /// Applies one history exactly once and returns the next preferences, the record written and
    /// the episode's timing (written to the side file).
    pub fn apply(
        &mut self,
        h: &EpisodeHistory,
    ) -> Result<(Preferences, EpisodeRecord, EpisodeTiming), StoreError> {
        let a = self.expected_agent(h)?;
        let counts = self.episode_counts(a, h)?;
        // Work on a copy: the stored state changes only once everything has succeeded.
        let mut updated = a.prefs.clone();
        let stats = updated.learn_episode(&counts)?;
        let trajectory: Vec<[f32; 2]> = h.steps.iter().map(|s| s.position).collect();
        let hausdorff_prev = if a.last_trajectory.is_empty() {
            None
        } else {
            metrics::hausdorff(&a.last_trajectory, &trajectory).ok()
        };
        let record = episode_record(h, &a.spec, &updated, &stats, &trajectory, hausdorff_prev);
        let timing = EpisodeTiming {
            agent: h.agent,
            condition: a.spec.condition.clone(),
            episode: h.episode,
            actor: h.actor,
            planning_ms: h.summary.planning_ms,
        };
        let ck = AgentCheckpoint {
            spec: a.spec.clone(),
            prefs: updated,
            last_trajectory: trajectory,
        };
        self.persist(h.agent, &record, &timing, &ck)?;
        let prefs_msg = preferences_message(h.agent, &ck.prefs);
        self.agents.insert(h.agent, ck);
        Ok((prefs_msg, record, timing))
    }

    /// The state of the history's agent, if `h` is the episode that agent waits for: refuses an
    /// unknown agent, a duplicate (an episode already applied), an agent that has finished all
    /// its episodes, and a history from the future, in that order.
    fn expected_agent(&self, h: &EpisodeHistory) -> Result<&AgentCheckpoint, StoreError> {
        let episodes = self.cfg.agent.episodes;
        let a = self
            .agents
            .get(&h.agent)
            .ok_or(StoreError::UnknownAgent(h.agent))?;
        let next = a.prefs.episode() as u32;
        if h.episode < next {
            return Err(StoreError::Duplicate {
                agent: h.agent,
                episode: h.episode,
                next,
            });
        }
        if next >= episodes {
            return Err(StoreError::Finished {
                agent: h.agent,
                episodes,
            });
        }
        if h.episode > next {
            return Err(StoreError::Future {
                agent: h.agent,
                episode: h.episode,
                next,
            });
        }
        Ok(a)
    }

    /// The episode's counts for agent `a`'s preferences: reward categories, or the prior samples
    /// (one-hot) or prior probabilities of the latent state, as the agent's own setting says.
    /// A history whose contents do not fit the agent is [`StoreError::Malformed`].
    fn episode_counts(
        &self,
        a: &AgentCheckpoint,
        h: &EpisodeHistory,
    ) -> Result<Vec<f32>, StoreError> {
        let dims = self.dims;
        if h.steps.is_empty() {
            return Err(malformed(h, "no steps".into()));
        }
        // The agent's own resolved setting (a sweep grid may vary it), as its actor and its
        // initial preferences use it.
        let state_counts = self
            .cfg
            .for_agent(&a.spec)
            .map_err(|e| malformed(h, e.to_string()))?
            .agent
            .prefs
            .state_counts;
        Ok(match a.prefs.kind() {
            PrefKind::Reward => {
                let cats: Vec<usize> = h.steps.iter().map(|s| usize::from(s.category)).collect();
                if let Some(&bad) = cats.iter().find(|&&c| c >= dims.reward_cats) {
                    return Err(malformed(
                        h,
                        format!("category {bad} out of range 0..{}", dims.reward_cats),
                    ));
                }
                prefs::reward_counts(&cats, dims.reward_cats)?
            }
            PrefKind::State => match state_counts {
                StateCounts::OneHot => {
                    let mut samples = Vec::with_capacity(h.steps.len() * dims.latent_vars);
                    for (t, s) in h.steps.iter().enumerate() {
                        if s.prior_sample.len() != dims.latent_vars {
                            return Err(malformed(
                                h,
                                format!(
                                    "step {t}: {} latent variables, expected {}",
                                    s.prior_sample.len(),
                                    dims.latent_vars
                                ),
                            ));
                        }
                        samples.extend_from_slice(&s.prior_sample);
                    }
                    prefs::state_counts_one_hot(&samples, dims.latent_vars, dims.latent_classes)?
                }
                StateCounts::Probs => {
                    let len = dims.latent_vars * dims.latent_classes;
                    let mut probs = Vec::with_capacity(h.steps.len() * len);
                    for (t, s) in h.steps.iter().enumerate() {
                        match &s.prior_probs {
                            Some(p) if p.len() == len => probs.extend_from_slice(p),
                            _ => {
                                return Err(malformed(
                                    h,
                                    format!("step {t}: prior_probs missing or not of length {len}"),
                                ));
                            }
                        }
                    }
                    prefs::state_counts_probs(&probs, dims.latent_vars, dims.latent_classes)?
                }
            },
        })
    }

    /// Writes one applied episode to the run directory (if any): appends the record, then the
    /// timing, then replaces the agent's checkpoint atomically, in that order, so a restart
    /// (see [`Self::restore`]) drops the lines of an episode whose checkpoint was not written.
    fn persist(
        &self,
        agent: u32,
        record: &EpisodeRecord,
        timing: &EpisodeTiming,
        ck: &AgentCheckpoint,
    ) -> Result<(), StoreError> {
        let Some(dir) = &self.dir else {
            return Ok(());
        };
        append_line(&pepper_shared::rundir::records_file(dir, agent), record)?;
        append_line(&pepper_shared::rundir::timings_file(dir, agent), timing)?;
        let text = serde_json::to_vec(ck).map_err(|e| StoreError::Corrupt {
            path: pepper_shared::rundir::checkpoint_file(dir, agent),
            message: e.to_string(),
        })?;
        write_atomic(&pepper_shared::rundir::checkpoint_file(dir, agent), &text)
    }
}

/// A [`StoreError::Malformed`] for history `h`.
fn malformed(h: &EpisodeHistory, reason: String) -> StoreError {
    StoreError::Malformed {
        agent: h.agent,
        episode: h.episode,
        reason,
    }
}

/// The record of history `h` of the agent `spec`, after the update to `updated` with `stats`.
fn episode_record(
    h: &EpisodeHistory,
    spec: &AgentSpec,
    updated: &Dirichlet,
    stats: &EpisodeStats,
    trajectory: &[[f32; 2]],
    hausdorff_prev: Option<f32>,
) -> EpisodeRecord {
    let n = h.steps.len() as f32;
    EpisodeRecord {
        agent: h.agent,
        condition: spec.condition.clone(),
        objective: spec.objective.name().to_string(),
        volatility_every: spec.volatility_every,
        seed_index: spec.seed_index,
        episode: h.episode,
        trajectory: trajectory.to_vec(),
        categories: h.steps.iter().map(|s| s.category).collect(),
        actions: h.steps.iter().map(|s| s.action).collect(),
        map_changes: h
            .steps
            .iter()
            .enumerate()
            .filter(|(_, s)| s.map_changed)
            .map(|(t, _)| t as u32)
            .collect(),
        post_samples: h.steps.iter().map(|s| s.post_sample.clone()).collect(),
        pref_kind: updated.kind(),
        pref_shape: [updated.rows() as u32, updated.cols() as u32],
        concentrations: updated.concentrations().to_vec(),
        entropy: stats.entropy_of_mean,
        log_marginal_likelihood: stats.log_marginal_likelihood,
        lml_per_step: stats.log_marginal_likelihood / f64::from(n),
        hausdorff_prev,
        task_reward: h.summary.task_reward,
        colour_shares: colour_share_means(h),
        efe_terms: efe_term_means(h),
    }
}

/// Mean over the history's steps of the chosen plans' EFE terms.
fn efe_term_means(h: &EpisodeHistory) -> [f32; 4] {
    let n = h.steps.len() as f32;
    let mut efe_terms = [0f32; 4];
    for s in &h.steps {
        for (acc, v) in efe_terms.iter_mut().zip(s.efe) {
            *acc += v / n;
        }
    }
    efe_terms
}

/// Mean over the history's steps of the colour shares, if every step has them.
fn colour_share_means(h: &EpisodeHistory) -> Option<[f32; 3]> {
    if !h.steps.iter().all(|s| s.colour_shares.is_some()) {
        return None;
    }
    let n = h.steps.len() as f32;
    let mut acc = [0f32; 3];
    for s in &h.steps {
        if let Some(c) = s.colour_shares {
            for (a, v) in acc.iter_mut().zip(c) {
                *a += v / n;
            }
        }
    }
    Some(acc)
}

/// Only the episode field of a record or timing line, for restoring.
#[derive(Deserialize)]
struct EpisodeHeader {
    episode: u32,
}

/// Rewrites the JSON-lines file `path` (a records or timings file) with only its lines of
/// episodes below `applied`; a line that does not parse (torn by a crash) is dropped too. A
/// missing file, or one with nothing to drop, is left as it is.
fn keep_applied(path: &Path, applied: u64) -> Result<(), StoreError> {
    let file = match File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(source) => {
            return Err(StoreError::Io {
                path: path.to_path_buf(),
                source,
            });
        }
    };
    let mut keep = Vec::new();
    let mut dropped = false;
    for line in BufReader::new(file).lines() {
        let line = line.map_err(|source| StoreError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let episode = serde_json::from_str::<EpisodeHeader>(&line)
            .map(|h| u64::from(h.episode))
            .unwrap_or(u64::MAX);
        if episode < applied {
            keep.push(line);
        } else {
            dropped = true;
        }
    }
    if dropped {
        let mut text = keep.join("\n");
        if !text.is_empty() {
            text.push('\n');
        }
        write_atomic(path, text.as_bytes())?;
    }
    Ok(())
}

fn fresh_prefs(
    cfg: &ExperimentConfig,
    spec: &AgentSpec,
    dims: PrefDims,
) -> Result<Dirichlet, StoreError> {
    let agent_cfg = cfg.for_agent(spec).map_err(|e| StoreError::Malformed {
        agent: spec.id,
        episode: 0,
        reason: e.to_string(),
    })?;
    let p = &agent_cfg.agent.prefs;
    Ok(match pref_kind_for(spec.objective) {
        PrefKind::Reward => Dirichlet::reward(dims.reward_cats, p)?,
        PrefKind::State => Dirichlet::state(dims.latent_vars, dims.latent_classes, p)?,
    })
}

/// The broadcast message for an agent's preferences.
pub fn preferences_message(agent: u32, d: &Dirichlet) -> Preferences {
    Preferences {
        agent,
        version: d.episode() as u32,
        kind: match d.kind() {
            PrefKind::Reward => PREF_KIND_REWARD,
            PrefKind::State => PREF_KIND_STATE,
        },
        rows: d.rows() as u32,
        cols: d.cols() as u32,
        concentrations: d.concentrations().to_vec(),
    }
}

fn append_line<T: Serialize>(path: &Path, value: &T) -> Result<(), StoreError> {
    let mut line = serde_json::to_vec(value).map_err(|e| StoreError::Corrupt {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    line.push(b'\n');
    let io = |source| StoreError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut f = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(io)?;
    f.write_all(&line).map_err(io)?;
    f.flush().map_err(io)
}

/// Writes `bytes` to `path` atomically ([`pepper_shared::rundir::write_atomic`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), StoreError> {
    pepper_shared::rundir::write_atomic(path, bytes).map_err(|source| StoreError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// A well-formed history of agent 0 (`steps` identical steps), for the tests of this crate.
#[cfg(test)]
pub(crate) fn test_history(episode: u32, steps: usize) -> EpisodeHistory {
    use pepper_shared::protocol::{EpisodeSummary, StepRecord};
    let step = StepRecord {
        action: 1,
        position: [0.0, 1.0],
        category: 2,
        map_changed: false,
        prior_sample: vec![0],
        post_sample: vec![0],
        prior_probs: None,
        colour_shares: None,
        efe: [0.0; 4],
    };
    EpisodeHistory {
        agent: 0,
        episode,
        actor: 0,
        steps: vec![step; steps],
        summary: EpisodeSummary {
            task_reward: 0.0,
            decisions: steps as u32,
            planning_ms: 0.0,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> ExperimentConfig {
        let text = "name = \"s\"\n[agent]\nobjective = \"reward\"\nepisodes = 3\nsteps = 2\n";
        ExperimentConfig::from_toml_str(text, "test", &[]).unwrap()
    }

    const DIMS: PrefDims = PrefDims {
        reward_cats: 4,
        latent_vars: 1,
        latent_classes: 4,
    };

    fn history(episode: u32) -> EpisodeHistory {
        test_history(episode, 2)
    }

    /// Lines of agent 0's records file and of its timings file.
    fn lines(dir: &Path) -> (usize, usize) {
        let count = |p: PathBuf| fs::read_to_string(p).unwrap().lines().count();
        (
            count(pepper_shared::rundir::records_file(dir, 0)),
            count(pepper_shared::rundir::timings_file(dir, 0)),
        )
    }

    #[test]
    fn state_counts_follow_each_agents_own_setting_in_a_sweep_over_the_key() {
        let grid = |global: &str| {
            let text = format!(
                "name = \"s\"\n[agent]\nobjective = \"state\"\nepisodes = 3\nsteps = 2\n\
                 [agent.prefs]\nstate_counts = \"{global}\"\n[sweep]\nobjectives = [\"state\"]\n\
                 volatility = [0]\nseeds = 1\n[sweep.grid]\n\
                 \"agent.prefs.state_counts\" = [\"one_hot\", \"probs\"]\n"
            );
            ExperimentConfig::from_toml_str(&text, "test", &[]).unwrap()
        };
        // One history carrying both kinds of counts: a prior sample of class 0 and prior
        // probabilities spread over the classes.
        let mut h = history(0);
        for s in &mut h.steps {
            s.prior_probs = Some(vec![0.1, 0.2, 0.3, 0.4]);
        }
        // What a config without the grid gives for each setting.
        let single = |setting: &str| {
            let text = format!(
                "name = \"s\"\n[agent]\nobjective = \"state\"\nepisodes = 3\nsteps = 2\n\
                 [agent.prefs]\nstate_counts = \"{setting}\"\n"
            );
            let c = ExperimentConfig::from_toml_str(&text, "test", &[]).unwrap();
            let mut store = PreferenceStore::open(&c, DIMS, None).unwrap();
            store.apply(&h).unwrap().0.concentrations
        };
        let (one_hot, probs) = (single("one_hot"), single("probs"));
        assert_ne!(one_hot, probs);
        for global in ["one_hot", "probs"] {
            let c = grid(global);
            let mut store = PreferenceStore::open(&c, DIMS, None).unwrap();
            for spec in c.agents() {
                let own = c.for_agent(&spec).unwrap().agent.prefs.state_counts;
                let mut hist = h.clone();
                hist.agent = spec.id;
                let got = store.apply(&hist).unwrap().0.concentrations;
                let want = if own == StateCounts::Probs {
                    &probs
                } else {
                    &one_hot
                };
                assert_eq!(&got, want, "agent {} ({own:?}), global {global}", spec.id);
            }
        }
    }

    /// Every way a history can be refused, in one table: the error's kind, and nothing changes
    /// (the agent's next episode, its preferences, its record and timing lines).
    #[test]
    fn apply_refuses_out_of_turn_and_malformed_histories_and_changes_nothing() {
        type Case = (
            &'static str,
            u32,
            fn(&mut EpisodeHistory),
            fn(&StoreError) -> bool,
        );
        let cases: [Case; 7] = [
            (
                "duplicate",
                2,
                |h| h.episode = 1,
                |e| {
                    matches!(
                        e,
                        StoreError::Duplicate {
                            episode: 1,
                            next: 2,
                            ..
                        }
                    )
                },
            ),
            (
                "future",
                1,
                |h| h.episode = 2,
                |e| {
                    matches!(
                        e,
                        StoreError::Future {
                            episode: 2,
                            next: 1,
                            ..
                        }
                    )
                },
            ),
            (
                "finished",
                3,
                |h| h.episode = 3,
                |e| matches!(e, StoreError::Finished { episodes: 3, .. }),
            ),
            (
                "unknown agent",
                1,
                |h| {
                    h.agent = 7;
                    h.episode = 1;
                },
                |e| matches!(e, StoreError::UnknownAgent(7)),
            ),
            (
                "no steps",
                1,
                |h| {
                    h.episode = 1;
                    h.steps.clear();
                },
                |e| matches!(e, StoreError::Malformed { episode: 1, .. }),
            ),
            (
                "category out of range",
                1,
                |h| {
                    h.episode = 1;
                    h.steps[1].category = 4;
                },
                |e| matches!(e, StoreError::Malformed { reason, .. } if reason.contains("category 4")),
            ),
            (
                "episode 0 again after a restart",
                1,
                |h| h.episode = 0,
                |e| {
                    matches!(
                        e,
                        StoreError::Duplicate {
                            episode: 0,
                            next: 1,
                            ..
                        }
                    )
                },
            ),
        ];
        let c = cfg();
        for (name, applied, edit, want) in cases {
            let dir = tempfile::tempdir().unwrap();
            let mut store = PreferenceStore::open(&c, DIMS, Some(dir.path())).unwrap();
            for e in 0..applied {
                store.apply(&history(e)).unwrap();
            }
            if name.contains("restart") {
                drop(store);
                store = PreferenceStore::open(&c, DIMS, Some(dir.path())).unwrap();
            }
            let before = (store.current(0).unwrap(), lines(dir.path()));
            let mut h = history(0);
            edit(&mut h);
            let err = store.apply(&h).unwrap_err();
            assert!(want(&err), "{name}: {err}");
            assert_eq!(store.next_episode(0).unwrap(), applied, "{name}");
            assert_eq!(
                (store.current(0).unwrap(), lines(dir.path())),
                before,
                "{name}"
            );
        }
        // A state agent's history whose prior samples have the wrong number of variables.
        let text = "name = \"s\"\n[agent]\nobjective = \"state\"\nepisodes = 3\nsteps = 2\n";
        let c = ExperimentConfig::from_toml_str(text, "test", &[]).unwrap();
        let mut store = PreferenceStore::open(&c, DIMS, None).unwrap();
        let mut h = history(0);
        h.steps[0].prior_sample = vec![0, 1];
        let err = store.apply(&h).unwrap_err();
        assert!(
            matches!(&err, StoreError::Malformed { reason, .. } if reason.contains("2 latent variables")),
            "{err}"
        );
        assert_eq!(store.next_episode(0).unwrap(), 0);
        // In order, each episode is applied once and the last one finishes the agent.
        for e in 0..3 {
            assert_eq!(store.apply(&history(e)).unwrap().0.version, e + 1);
        }
        assert!(store.all_done());
    }

    #[test]
    fn a_record_without_its_checkpoint_is_dropped_on_restore() {
        let dir = tempfile::tempdir().unwrap();
        let c = cfg();
        let mut store = PreferenceStore::open(&c, DIMS, Some(dir.path())).unwrap();
        let (_, first, first_timing) = store.apply(&history(0)).unwrap();
        drop(store);
        // A crash between the first record's appends and the first checkpoint.
        fs::remove_file(pepper_shared::rundir::checkpoint_file(dir.path(), 0)).unwrap();
        let mut store = PreferenceStore::open(&c, DIMS, Some(dir.path())).unwrap();
        assert_eq!(store.next_episode(0).unwrap(), 0);
        assert_eq!(lines(dir.path()), (0, 0));
        let (_, again, timing) = store.apply(&history(0)).unwrap();
        assert_eq!(again, first);
        assert_eq!(timing, first_timing);
        assert_eq!(lines(dir.path()), (1, 1));
    }

    #[test]
    fn a_record_ahead_of_the_checkpoint_is_dropped_on_restore() {
        let dir = tempfile::tempdir().unwrap();
        let c = cfg();
        let mut store = PreferenceStore::open(&c, DIMS, Some(dir.path())).unwrap();
        store.apply(&history(0)).unwrap();
        let ck = fs::read(pepper_shared::rundir::checkpoint_file(dir.path(), 0)).unwrap();
        store.apply(&history(1)).unwrap();
        drop(store);
        // A crash after the second appends, before its checkpoint replaced the first one.
        fs::write(pepper_shared::rundir::checkpoint_file(dir.path(), 0), ck).unwrap();
        let mut store = PreferenceStore::open(&c, DIMS, Some(dir.path())).unwrap();
        assert_eq!(store.next_episode(0).unwrap(), 1);
        assert_eq!(lines(dir.path()), (1, 1));
        // Applied again after the restart: each episode once in both files.
        store.apply(&history(1)).unwrap();
        assert_eq!(lines(dir.path()), (2, 2));
        let timings =
            fs::read_to_string(pepper_shared::rundir::timings_file(dir.path(), 0)).unwrap();
        let episodes: Vec<u32> = timings
            .lines()
            .map(|l| serde_json::from_str::<EpisodeTiming>(l).unwrap().episode)
            .collect();
        assert_eq!(episodes, [0, 1]);
    }

    #[test]
    fn a_torn_timing_line_is_dropped_on_restore() {
        let dir = tempfile::tempdir().unwrap();
        let c = cfg();
        let mut store = PreferenceStore::open(&c, DIMS, Some(dir.path())).unwrap();
        store.apply(&history(0)).unwrap();
        let ck = fs::read(pepper_shared::rundir::checkpoint_file(dir.path(), 0)).unwrap();
        store.apply(&history(1)).unwrap();
        drop(store);
        // A crash in the middle of the second timing line, before the second checkpoint.
        let path = pepper_shared::rundir::timings_file(dir.path(), 0);
        let text = fs::read_to_string(&path).unwrap();
        let torn = text.len() - 10;
        fs::write(&path, &text[..torn]).unwrap();
        fs::write(pepper_shared::rundir::checkpoint_file(dir.path(), 0), ck).unwrap();
        let store = PreferenceStore::open(&c, DIMS, Some(dir.path())).unwrap();
        assert_eq!(store.next_episode(0).unwrap(), 1);
        assert_eq!(lines(dir.path()), (1, 1));
        assert!(fs::read_to_string(&path).unwrap().ends_with('\n'));
    }

    #[test]
    fn records_hold_no_execution_facts_and_the_side_file_holds_them() {
        let dir = tempfile::tempdir().unwrap();
        let c = cfg();
        let mut store = PreferenceStore::open(&c, DIMS, Some(dir.path())).unwrap();
        let mut h = history(0);
        h.actor = 3;
        h.summary.planning_ms = 12.5;
        let (_, record, timing) = store.apply(&h).unwrap();
        let line = fs::read_to_string(pepper_shared::rundir::records_file(dir.path(), 0)).unwrap();
        assert!(
            !line.contains("\"actor\"") && !line.contains("planning_ms"),
            "{line}"
        );
        // The same science from another actor at another speed: the same record bytes.
        let other = tempfile::tempdir().unwrap();
        let mut store = PreferenceStore::open(&c, DIMS, Some(other.path())).unwrap();
        let (_, same, _) = store.apply(&history(0)).unwrap();
        assert_eq!(same, record);
        let again =
            fs::read_to_string(pepper_shared::rundir::records_file(other.path(), 0)).unwrap();
        assert_eq!(again, line);
        let timings =
            fs::read_to_string(pepper_shared::rundir::timings_file(dir.path(), 0)).unwrap();
        assert_eq!(
            timings,
            format!("{}\n", serde_json::to_string(&timing).unwrap())
        );
        assert_eq!(
            timing,
            EpisodeTiming {
                agent: 0,
                condition: c.agents()[0].condition.clone(),
                episode: 0,
                actor: 3,
                planning_ms: 12.5,
            }
        );
    }

    #[test]
    fn a_record_of_an_earlier_version_with_execution_fields_still_reads() {
        let mut store = PreferenceStore::open(&cfg(), DIMS, None).unwrap();
        let (_, record, _) = store.apply(&history(0)).unwrap();
        let mut old = serde_json::to_value(&record).unwrap();
        let obj = old.as_object_mut().unwrap();
        obj.insert("actor".into(), 1.into());
        obj.insert("planning_ms".into(), 2.5.into());
        let read: EpisodeRecord = serde_json::from_value(old).unwrap();
        assert_eq!(read, record);
    }
}
