//! Reading and checking a run directory: the resolved config and every agent's episode records.
//!
//! Nothing is drawn from a record that does not fit its agent: a missing records file, a line
//! that is not JSON, a record whose shapes disagree with themselves or with the config, and a
//! missing, duplicated or out-of-order episode each fail with a [`ReportError`] naming the file
//! and, where there is one, the line.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use pepper_learner::store::EpisodeRecord;
use pepper_shared::config::{AgentSpec, ExperimentConfig};
use pepper_shared::efe::Objective;
use pepper_shared::env::EnvKind;
use pepper_shared::metrics;
use pepper_shared::prefs::PrefKind;

use pepper_shared::rundir::{AGENTS_DIR, CONFIG_FILE, records_file};

use super::ReportError;

/// One agent: its spec, its resolved config and its checked records, one per episode in order.
#[derive(Debug, Clone)]
pub(crate) struct AgentRun {
    /// The agent.
    pub spec: AgentSpec,
    /// The config the agent ran with (objective, volatility and grid keys applied).
    pub cfg: ExperimentConfig,
    /// Its records file.
    pub path: PathBuf,
    /// Episode `e` is `records[e]`.
    pub records: Vec<EpisodeRecord>,
    /// Hausdorff distance of episode `e` to episode `e - 1` (`None` for episode 0): the recorded
    /// value, or recomputed from the two trajectories when a record has none.
    pub hausdorff: Vec<Option<f32>>,
}

/// The agents of one condition (objective, volatility, grid keys), by seed index.
#[derive(Debug, Clone)]
pub(crate) struct Condition {
    /// The condition label, e.g. `state/K=20`.
    pub label: String,
    /// Index of the condition's group in [`RunData::groups`].
    pub group: usize,
    /// The objective.
    pub objective: Objective,
    /// Map change period K (0 = never).
    pub volatility_every: u32,
    /// Indices into [`RunData::agents`], by increasing seed index.
    pub agents: Vec<usize>,
}

/// Conditions that differ only in volatility: an objective plus any extra grid keys.
#[derive(Debug, Clone)]
pub(crate) struct Group {
    /// Display label, e.g. `state` or `state, agent.prefs.alpha=2`.
    pub label: String,
    /// File-name-safe form of the label.
    pub slug: String,
    /// The objective.
    pub objective: Objective,
}

/// A loaded and checked run.
#[derive(Debug, Clone)]
pub(crate) struct RunData {
    /// The run directory.
    pub dir: PathBuf,
    /// The resolved config of the run.
    pub cfg: ExperimentConfig,
    /// The environment of the run.
    pub env_kind: EnvKind,
    /// Every agent of the config, by id.
    pub agents: Vec<AgentRun>,
    /// Every condition, in the config's sweep order.
    pub conditions: Vec<Condition>,
    /// Every group, in order of first appearance.
    pub groups: Vec<Group>,
    /// The volatility levels of the run, least volatile first (K = never, then decreasing K).
    pub levels: Vec<u32>,
}

impl RunData {
    /// Reads `run_dir/config.toml` and every agent's records, checking each line.
    pub fn load(run_dir: &Path) -> Result<Self, ReportError> {
        let cfg_path = run_dir.join(CONFIG_FILE);
        if !cfg_path.is_file() {
            return Err(ReportError::MissingFile {
                path: cfg_path,
                what: "the run's resolved config",
            });
        }
        let cfg = ExperimentConfig::load(&cfg_path, &[]).map_err(|source| ReportError::Config {
            path: cfg_path.clone(),
            source,
        })?;
        let specs = cfg.agents();
        check_no_foreign_files(run_dir, &specs)?;
        // A run of the tabular stand-in model (run.json says so) has its own latent shape.
        let latents = match pepper_shared::runtime::RunManifest::read(run_dir) {
            Ok(m) if m.model == pepper_shared::runtime::ModelKind::Tabular => {
                pepper_learner::process::pref_dims(m.model, &cfg)
                    .ok()
                    .map(|d| (d.latent_vars, d.latent_classes))
            }
            _ => None,
        };
        let mut agents = Vec::with_capacity(specs.len());
        for spec in specs {
            let agent_cfg = cfg.for_agent(&spec).map_err(|source| ReportError::Config {
                path: cfg_path.clone(),
                source,
            })?;
            agents.push(load_agent(run_dir, spec, agent_cfg, latents)?);
        }

        let mut groups: Vec<Group> = Vec::new();
        let mut conditions: Vec<Condition> = Vec::new();
        for (index, a) in agents.iter().enumerate() {
            let label = group_label(&a.spec);
            let group = match groups.iter().position(|g| g.label == label) {
                Some(g) => g,
                None => {
                    groups.push(Group {
                        slug: slug(&label),
                        label,
                        objective: a.spec.objective,
                    });
                    groups.len() - 1
                }
            };
            match conditions.iter_mut().find(|c| c.label == a.spec.condition) {
                Some(c) => c.agents.push(index),
                None => conditions.push(Condition {
                    label: a.spec.condition.clone(),
                    group,
                    objective: a.spec.objective,
                    volatility_every: a.spec.volatility_every,
                    agents: vec![index],
                }),
            }
        }
        for c in &mut conditions {
            c.agents.sort_by_key(|&i| agents[i].spec.seed_index);
        }
        dedupe_slugs(&mut groups);
        let mut levels: Vec<u32> = conditions.iter().map(|c| c.volatility_every).collect();
        levels.sort_by_key(|&k| volatility_order(k));
        levels.dedup();
        Ok(Self {
            dir: run_dir.to_path_buf(),
            env_kind: cfg.env.kind,
            cfg,
            agents,
            conditions,
            groups,
            levels,
        })
    }

    /// The condition of `group` at volatility `k`, if the run has it.
    pub fn condition(&self, group: usize, k: u32) -> Option<&Condition> {
        self.conditions
            .iter()
            .find(|c| c.group == group && c.volatility_every == k)
    }

    /// The representative agent of a condition: its lowest seed index.
    pub fn representative(&self, c: &Condition) -> Option<&AgentRun> {
        c.agents.first().map(|&i| &self.agents[i])
    }

    /// The least and the most volatile level of `group` (one entry when they coincide).
    pub fn extreme_levels(&self, group: usize) -> Vec<u32> {
        let present: Vec<u32> = self
            .levels
            .iter()
            .copied()
            .filter(|&k| self.condition(group, k).is_some())
            .collect();
        let mut out: Vec<u32> = present
            .first()
            .into_iter()
            .chain(present.last())
            .copied()
            .collect();
        out.dedup();
        out
    }

    /// Episodes per agent (every agent has them all, see [`RunData::load`]).
    pub fn episodes(&self) -> usize {
        self.agents
            .iter()
            .map(|a| a.records.len())
            .max()
            .unwrap_or(0)
    }
}

/// Sort key of a volatility level: K = 0 (never) first, then decreasing K (more volatile).
pub(crate) fn volatility_order(k: u32) -> (bool, std::cmp::Reverse<u32>) {
    (k != 0, std::cmp::Reverse(k))
}

/// The label of a volatility level: `K=never`, `K=40`, ..., with the paper's percentage
/// (0, 25, 50, 75, 100 % for K = never, 40, 20, 10, 1) where it has one.
pub(crate) fn volatility_label(k: u32) -> String {
    let pct = match k {
        0 => Some(0),
        40 => Some(25),
        20 => Some(50),
        10 => Some(75),
        1 => Some(100),
        _ => None,
    };
    let name = if k == 0 {
        "K=never".to_string()
    } else {
        format!("K={k}")
    };
    match pct {
        Some(p) => format!("{name} ({p} %)"),
        None => name,
    }
}

/// An objective plus the agent's extra grid keys, e.g. `state, agent.prefs.alpha=2`.
fn group_label(spec: &AgentSpec) -> String {
    let mut label = spec.objective.name().to_string();
    for (key, value) in &spec.extra {
        label.push_str(&format!(", {key}={value}"));
    }
    label
}

/// Lower-case ASCII letters, digits and `-`; anything else becomes `_`.
pub(crate) fn slug(text: &str) -> String {
    let s: String = text
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .collect();
    let s = s.trim_matches('_').to_string();
    if s.is_empty() { "group".to_string() } else { s }
}

/// Appends `-2`, `-3`, ... to slugs that two groups share.
fn dedupe_slugs(groups: &mut [Group]) {
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    for g in groups.iter_mut() {
        let n = seen.entry(g.slug.clone()).or_insert(0);
        *n += 1;
        if *n > 1 {
            g.slug = format!("{}-{}", g.slug, n);
        }
    }
}

/// Fails on a `*.jsonl` file under `agents/` that belongs to no agent of the config (a records
/// file from another run or config).
fn check_no_foreign_files(run_dir: &Path, specs: &[AgentSpec]) -> Result<(), ReportError> {
    let dir = run_dir.join(AGENTS_DIR);
    if !dir.is_dir() {
        return Err(ReportError::MissingFile {
            path: dir,
            what: "the folder of agent records",
        });
    }
    let entries = fs::read_dir(&dir).map_err(|source| ReportError::Io {
        path: dir.clone(),
        source,
    })?;
    for entry in entries {
        let entry = entry.map_err(|source| ReportError::Io {
            path: dir.clone(),
            source,
        })?;
        let path = entry.path();
        if path.extension().and_then(|e| e.to_str()) != Some("jsonl") {
            continue;
        }
        let known = specs.iter().any(|s| records_file(run_dir, s.id) == path);
        if !known {
            return Err(ReportError::Records {
                path,
                message: format!(
                    "no agent of {CONFIG_FILE} writes this file (the config has {} agents)",
                    specs.len()
                ),
            });
        }
    }
    Ok(())
}

/// Reads and checks one agent's records.
fn load_agent(
    run_dir: &Path,
    spec: AgentSpec,
    cfg: ExperimentConfig,
    latents: Option<(usize, usize)>,
) -> Result<AgentRun, ReportError> {
    let path = records_file(run_dir, spec.id);
    if !path.is_file() {
        return Err(ReportError::MissingRecords {
            path,
            agent: spec.id,
            condition: spec.condition.clone(),
        });
    }
    let text = fs::read_to_string(&path).map_err(|source| ReportError::Io {
        path: path.clone(),
        source,
    })?;
    let mut expect = Expected::new(&spec, &cfg);
    if let Some((vars, classes)) = latents {
        expect.latent_vars = vars;
        expect.latent_classes = classes;
    }
    let mut records: Vec<EpisodeRecord> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let lineno = i + 1;
        let bad = |message: String| ReportError::Record {
            path: path.clone(),
            line: lineno,
            message,
        };
        if line.trim().is_empty() {
            return Err(bad("empty line".into()));
        }
        let record: EpisodeRecord = serde_json::from_str(line)
            .map_err(|e| bad(format!("not a valid episode record: {e}")))?;
        let next = records.len() as u32;
        if record.episode != next {
            return Err(bad(if record.episode > next {
                format!(
                    "episode {next} is missing (this line holds episode {})",
                    record.episode
                )
            } else {
                format!(
                    "episode {} again or out of order (expected episode {next})",
                    record.episode
                )
            }));
        }
        if next >= expect.episodes {
            return Err(bad(format!(
                "episode {next} is beyond the config's {} episodes",
                expect.episodes
            )));
        }
        expect
            .check(&record, records.first())
            .map_err(|m| bad(format!("episode {}: {m}", record.episode)))?;
        records.push(record);
    }
    if (records.len() as u32) < expect.episodes {
        return Err(ReportError::Records {
            path,
            message: format!(
                "episode {} is missing: {} of the config's {} episodes are recorded",
                records.len(),
                records.len(),
                expect.episodes
            ),
        });
    }
    let mut hausdorff = Vec::with_capacity(records.len());
    for (e, r) in records.iter().enumerate() {
        let h = match (e, r.hausdorff_prev) {
            (0, _) => None,
            (_, Some(h)) => Some(h),
            (_, None) => {
                let prev = &records[e - 1].trajectory;
                Some(
                    metrics::hausdorff(prev, &r.trajectory).map_err(|m| ReportError::Records {
                        path: path.clone(),
                        message: format!("episode {e}: Hausdorff distance: {m}"),
                    })?,
                )
            }
        };
        hausdorff.push(h);
    }
    Ok(AgentRun {
        spec,
        cfg,
        path,
        records,
        hausdorff,
    })
}

/// The record's scalar metrics are finite, its Hausdorff distance is not negative, its EFE
/// terms are finite and its colour shares lie in `[0, 1]`.
fn check_values(r: &EpisodeRecord) -> Result<(), String> {
    let finite = [
        ("entropy", r.entropy),
        ("log_marginal_likelihood", r.log_marginal_likelihood),
        ("lml_per_step", r.lml_per_step),
        ("task_reward", f64::from(r.task_reward)),
        ("hausdorff_prev", r.hausdorff_prev.map_or(0.0, f64::from)),
    ];
    if let Some((name, v)) = finite.iter().find(|(_, v)| !v.is_finite()) {
        return Err(format!("{name} is {v}"));
    }
    if r.hausdorff_prev.is_some_and(|h| h < 0.0) {
        return Err("negative hausdorff_prev".into());
    }
    if r.efe_terms.iter().any(|v| !v.is_finite()) {
        return Err("efe_terms are not finite".into());
    }
    if let Some(shares) = r.colour_shares
        && shares.iter().any(|v| !(0.0..=1.0).contains(v))
    {
        return Err(format!("colour_shares {shares:?} outside [0, 1]"));
    }
    Ok(())
}

/// What every record of one agent must agree with.
struct Expected<'a> {
    spec: &'a AgentSpec,
    episodes: u32,
    categories: usize,
    latent_vars: usize,
    latent_classes: usize,
}

impl<'a> Expected<'a> {
    fn new(spec: &'a AgentSpec, cfg: &ExperimentConfig) -> Self {
        Self {
            spec,
            episodes: cfg.agent.episodes,
            categories: cfg.env.kind.category_names().len(),
            latent_vars: cfg.model.latent_vars,
            latent_classes: cfg.model.latent_classes,
        }
    }

    /// Checks one record; `first` is the agent's episode-0 record (shapes must not change).
    fn check(&self, r: &EpisodeRecord, first: Option<&EpisodeRecord>) -> Result<(), String> {
        self.check_identity(r)?;
        let steps = self.check_steps(r)?;
        self.check_prefs(r, first)?;
        self.check_post_samples(r, steps)?;
        check_values(r)
    }

    /// The record names this agent, its condition, objective, volatility and seed index.
    fn check_identity(&self, r: &EpisodeRecord) -> Result<(), String> {
        let s = self.spec;
        if r.agent != s.id {
            return Err(format!("agent {} in the file of agent {}", r.agent, s.id));
        }
        if r.condition != s.condition {
            return Err(format!(
                "condition {:?}, the config has {:?} for agent {}",
                r.condition, s.condition, s.id
            ));
        }
        if r.objective != s.objective.name() {
            return Err(format!(
                "objective {:?}, the config has {:?}",
                r.objective,
                s.objective.name()
            ));
        }
        if r.volatility_every != s.volatility_every || r.seed_index != s.seed_index {
            return Err(format!(
                "volatility_every {} seed_index {}, the config has {} and {}",
                r.volatility_every, r.seed_index, s.volatility_every, s.seed_index
            ));
        }
        Ok(())
    }

    /// The per-step series: a non-empty finite trajectory, one category (in range) and one
    /// action per point, map changes within the episode. Returns the number of steps.
    fn check_steps(&self, r: &EpisodeRecord) -> Result<usize, String> {
        let steps = r.trajectory.len();
        if steps == 0 {
            return Err("empty trajectory".into());
        }
        if r.categories.len() != steps || r.actions.len() != steps {
            return Err(format!(
                "{steps} trajectory points but {} categories and {} actions",
                r.categories.len(),
                r.actions.len()
            ));
        }
        if let Some(p) = r
            .trajectory
            .iter()
            .position(|p| !p.iter().all(|v| v.is_finite()))
        {
            return Err(format!("trajectory point {p} is not finite"));
        }
        if let Some(&c) = r
            .categories
            .iter()
            .find(|&&c| usize::from(c) >= self.categories)
        {
            return Err(format!("category {c} out of range 0..{}", self.categories));
        }
        if let Some(&t) = r.map_changes.iter().find(|&&t| t as usize >= steps) {
            return Err(format!("map change at step {t} of a {steps}-step episode"));
        }
        Ok(steps)
    }

    /// The posterior samples, if any: one per step, each of `V` classes below `K`.
    fn check_post_samples(&self, r: &EpisodeRecord, steps: usize) -> Result<(), String> {
        if r.post_samples.is_empty() {
            return Ok(());
        }
        if r.post_samples.len() != steps {
            return Err(format!(
                "{} posterior samples for {steps} steps",
                r.post_samples.len()
            ));
        }
        for (t, sample) in r.post_samples.iter().enumerate() {
            if sample.len() != self.latent_vars {
                return Err(format!(
                    "posterior sample {t} has {} latent variables, the model has {}",
                    sample.len(),
                    self.latent_vars
                ));
            }
            if let Some(&k) = sample
                .iter()
                .find(|&&k| usize::from(k) >= self.latent_classes)
            {
                return Err(format!(
                    "posterior sample {t} holds class {k}, the model has {} classes",
                    self.latent_classes
                ));
            }
        }
        Ok(())
    }

    fn check_prefs(&self, r: &EpisodeRecord, first: Option<&EpisodeRecord>) -> Result<(), String> {
        let [rows, cols] = r.pref_shape;
        let len = (rows as usize).checked_mul(cols as usize);
        if rows == 0 || cols == 0 || len != Some(r.concentrations.len()) {
            return Err(format!(
                "{} concentrations for a {rows} x {cols} preference shape",
                r.concentrations.len()
            ));
        }
        if let Some(i) = r
            .concentrations
            .iter()
            .position(|c| !(c.is_finite() && *c > 0.0))
        {
            return Err(format!(
                "concentration {i} is {} (must be finite and > 0)",
                r.concentrations[i]
            ));
        }
        let expected = match r.pref_kind {
            PrefKind::Reward => [1, self.categories],
            PrefKind::State => [self.latent_vars, self.latent_classes],
        };
        if [rows as usize, cols as usize] != expected {
            return Err(format!(
                "{:?} preferences of shape {rows} x {cols}, the config gives {} x {}",
                r.pref_kind, expected[0], expected[1]
            ));
        }
        if let Some(f) = first
            && f.pref_kind != r.pref_kind
        {
            return Err(format!(
                "preference kind changed from {:?} to {:?}",
                f.pref_kind, r.pref_kind
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn volatility_levels_sort_and_label_like_the_paper() {
        let mut ks = vec![1, 40, 0, 10, 20, 7];
        ks.sort_by_key(|&k| volatility_order(k));
        assert_eq!(ks, vec![0, 40, 20, 10, 7, 1]);
        assert_eq!(volatility_label(0), "K=never (0 %)");
        assert_eq!(volatility_label(40), "K=40 (25 %)");
        assert_eq!(volatility_label(1), "K=1 (100 %)");
        assert_eq!(volatility_label(7), "K=7");
    }

    #[test]
    fn slugs_are_file_name_safe() {
        assert_eq!(slug("state"), "state");
        assert_eq!(
            slug("state, agent.prefs.alpha=2"),
            "state__agent_prefs_alpha_2"
        );
        assert_eq!(slug("///"), "group");
        let mut groups = vec![
            Group {
                label: "a b".into(),
                slug: "a_b".into(),
                objective: Objective::State,
            },
            Group {
                label: "a.b".into(),
                slug: "a_b".into(),
                objective: Objective::State,
            },
        ];
        dedupe_slugs(&mut groups);
        assert_eq!(groups[1].slug, "a_b-2");
    }
}
