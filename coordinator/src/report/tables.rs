//! The summary tables of a report (CSV, comma-separated, one header line, RFC 4180 quoting;
//! numbers in Rust's shortest round-trip form; an empty cell is a value that does not exist).
//!
//! # `episodes.csv`: one row per agent x episode
//!
//! | column | meaning |
//! |---|---|
//! | `agent` | agent id |
//! | `condition` | condition label, e.g. `state/K=20` |
//! | `objective` | `efe`, `reward` or `state` |
//! | `volatility_every` | map change period K in steps (0 = never) |
//! | `seed_index` | seed index within the condition |
//! | `episode` | episode index (0-based) |
//! | `steps` | decisions in the episode |
//! | `pref_kind` | learnt preferences: `reward` (C) or `state` (D) |
//! | `entropy` | mean over rows of the entropy of the expected preferences after the update (nats) |
//! | `log_marginal_likelihood` | Dirichlet-multinomial log marginal likelihood of the episode's counts (nats) |
//! | `lml_per_step` | `log_marginal_likelihood / steps` (nats per step) |
//! | `hausdorff_prev` | Hausdorff distance to the previous episode's trajectory (tiles); empty for episode 0 |
//! | `task_reward` | sum of the environment's task reward (metrics only) |
//! | `map_changes` | number of map changes in the episode |
//! | `red_share` | TileWorld mean share of red pixels in the view (0-1); empty for FrozenLake |
//! | `green_share` | TileWorld mean share of green pixels (0-1); empty for FrozenLake |
//! | `wall_share` | TileWorld mean share of grey wall pixels (0-1); empty for FrozenLake |
//! | `efe_state_info_gain` | mean over steps of the chosen plan's state information gain term |
//! | `efe_param_info_gain` | mean over steps of the parameter information gain term |
//! | `efe_reward_pref` | mean over steps of the reward preference term |
//! | `efe_state_pref` | mean over steps of the state preference term |
//! | `entropy_map_vars` | state preferences of a model with map variables (`model.map_vars`, the first rows): `entropy` over those rows only; empty otherwise |
//! | `entropy_agent_vars` | likewise over the other rows (the variables that carry the agent) |
//!
//! Every cell depends only on the run seed, the agent and the episode, so two runs of one sweep
//! (on any number of actors, sharded and merged, restarted or resumed) write the same bytes. How
//! an episode was executed is not in the table: which actor process ran it and the planner's wall
//! time are in the run's side files `timings/agent-<id:05>.jsonl`, one JSON line per episode
//! (`agent`, `condition`, `episode`, `actor`, `planning_ms`; see
//! `pepper_learner::store::EpisodeTiming`), and in the learner's trace (`episode timing` events).
//!
//! # `conditions.csv`: one row per condition
//!
//! Each seed gives one value per metric; the row holds their mean and the two-sided 95 %
//! Student-t interval of the mean over seeds (`pepper_shared::metrics::summary`; equal bounds with
//! one seed).
//!
//! | column | meaning |
//! |---|---|
//! | `condition` | condition label |
//! | `objective` | `efe`, `reward` or `state` |
//! | `volatility_every` | map change period K in steps (0 = never) |
//! | `volatility` | K as a label, with the paper's percentage where it has one |
//! | `seeds` | number of seeds (agents) |
//! | `episodes` | episodes per agent |
//! | `final_entropy_mean` | mean over seeds of the preference entropy after the last episode (nats) |
//! | `final_entropy_ci_low` | lower 95 % bound of that mean |
//! | `final_entropy_ci_high` | upper 95 % bound |
//! | `hausdorff_mean` | mean over seeds of each seed's mean Hausdorff distance between consecutive episodes (tiles); empty with one episode |
//! | `hausdorff_ci_low` | lower 95 % bound |
//! | `hausdorff_ci_high` | upper 95 % bound |
//! | `lml_per_step_mean` | mean over seeds of each seed's mean log marginal likelihood per step (nats per step) |
//! | `lml_per_step_ci_low` | lower 95 % bound |
//! | `lml_per_step_ci_high` | upper 95 % bound |
//! | `task_reward_mean` | mean over seeds of each seed's mean task reward per episode |
//! | `task_reward_ci_low` | lower 95 % bound |
//! | `task_reward_ci_high` | upper 95 % bound |

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use csv::{QuoteStyle, Terminator};

use pepper_learner::store::EpisodeRecord;
use pepper_shared::metrics::{self, Summary};
use pepper_shared::prefs::PrefKind;

use super::ReportError;
use super::load::{RunData, volatility_label};

/// File name of the per-episode table.
pub const EPISODES_CSV: &str = "episodes.csv";
/// File name of the per-condition table.
pub const CONDITIONS_CSV: &str = "conditions.csv";

/// The columns of `episodes.csv`, in order, with their meaning.
pub const EPISODES_COLUMNS: &[(&str, &str)] = &[
    ("agent", "agent id"),
    ("condition", "condition label, e.g. state/K=20"),
    ("objective", "efe, reward or state"),
    (
        "volatility_every",
        "map change period K in steps (0 = never)",
    ),
    ("seed_index", "seed index within the condition"),
    ("episode", "episode index (0-based)"),
    ("steps", "decisions in the episode"),
    ("pref_kind", "learnt preferences: reward (C) or state (D)"),
    (
        "entropy",
        "mean over rows of the entropy of the expected preferences after the update (nats)",
    ),
    (
        "log_marginal_likelihood",
        "Dirichlet-multinomial log marginal likelihood of the episode's counts (nats)",
    ),
    (
        "lml_per_step",
        "log_marginal_likelihood / steps (nats per step)",
    ),
    (
        "hausdorff_prev",
        "Hausdorff distance to the previous episode's trajectory (tiles); empty for episode 0",
    ),
    (
        "task_reward",
        "sum of the environment's task reward (metrics only)",
    ),
    ("map_changes", "number of map changes in the episode"),
    (
        "red_share",
        "TileWorld mean share of red pixels in the view (0-1); empty for FrozenLake",
    ),
    (
        "green_share",
        "TileWorld mean share of green pixels (0-1); empty for FrozenLake",
    ),
    (
        "wall_share",
        "TileWorld mean share of grey wall pixels (0-1); empty for FrozenLake",
    ),
    (
        "efe_state_info_gain",
        "mean over steps of the chosen plan's state information gain term",
    ),
    (
        "efe_param_info_gain",
        "mean over steps of the parameter information gain term",
    ),
    (
        "efe_reward_pref",
        "mean over steps of the reward preference term",
    ),
    (
        "efe_state_pref",
        "mean over steps of the state preference term",
    ),
    (
        "entropy_map_vars",
        "state preferences of a model with map variables (model.map_vars, the first rows): entropy over those rows only; empty otherwise",
    ),
    (
        "entropy_agent_vars",
        "likewise over the other rows (the variables that carry the agent)",
    ),
];

/// The columns of `conditions.csv`, in order, with their meaning.
pub const CONDITIONS_COLUMNS: &[(&str, &str)] = &[
    ("condition", "condition label"),
    ("objective", "efe, reward or state"),
    (
        "volatility_every",
        "map change period K in steps (0 = never)",
    ),
    (
        "volatility",
        "K as a label, with the paper's percentage where it has one",
    ),
    ("seeds", "number of seeds (agents)"),
    ("episodes", "episodes per agent"),
    (
        "final_entropy_mean",
        "mean over seeds of the preference entropy after the last episode (nats)",
    ),
    ("final_entropy_ci_low", "lower 95 % bound of that mean"),
    ("final_entropy_ci_high", "upper 95 % bound"),
    (
        "hausdorff_mean",
        "mean over seeds of each seed's mean Hausdorff distance between consecutive episodes (tiles); empty with one episode",
    ),
    ("hausdorff_ci_low", "lower 95 % bound"),
    ("hausdorff_ci_high", "upper 95 % bound"),
    (
        "lml_per_step_mean",
        "mean over seeds of each seed's mean log marginal likelihood per step (nats per step)",
    ),
    ("lml_per_step_ci_low", "lower 95 % bound"),
    ("lml_per_step_ci_high", "upper 95 % bound"),
    (
        "task_reward_mean",
        "mean over seeds of each seed's mean task reward per episode",
    ),
    ("task_reward_ci_low", "lower 95 % bound"),
    ("task_reward_ci_high", "upper 95 % bound"),
];

/// One row of `conditions.csv`, kept for the HTML table.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ConditionRow {
    /// The cells, in [`CONDITIONS_COLUMNS`] order.
    pub cells: Vec<String>,
}

/// Writes `columns` (their names) as the header line and then `rows` as CSV into `out`:
/// comma-separated, `\n` line ends, a field quoted (`"` doubled) only when it holds a comma, a
/// quote or a line break (RFC 4180); every row must have as many cells as there are columns.
fn write_csv<W: Write>(
    out: W,
    columns: &[(&str, &str)],
    rows: impl IntoIterator<Item = Vec<String>>,
) -> csv::Result<W> {
    let mut w = csv::WriterBuilder::new()
        .quote_style(QuoteStyle::Necessary)
        .terminator(Terminator::Any(b'\n'))
        .from_writer(out);
    w.write_record(columns.iter().map(|(c, _)| c))?;
    for row in rows {
        w.write_record(&row)?;
    }
    w.into_inner().map_err(|e| e.into_error().into())
}

fn opt<T: ToString>(v: Option<T>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

fn pref_kind_name(k: PrefKind) -> &'static str {
    match k {
        PrefKind::Reward => "reward",
        PrefKind::State => "state",
    }
}

/// The rows of `episodes.csv` (without the header).
fn episode_rows(run: &RunData) -> Vec<Vec<String>> {
    let mut rows = Vec::new();
    for a in &run.agents {
        for (r, h) in a.records.iter().zip(&a.hausdorff) {
            let shares = r.colour_shares;
            let cells = vec![
                r.agent.to_string(),
                r.condition.clone(),
                r.objective.clone(),
                r.volatility_every.to_string(),
                r.seed_index.to_string(),
                r.episode.to_string(),
                r.trajectory.len().to_string(),
                pref_kind_name(r.pref_kind).to_string(),
                r.entropy.to_string(),
                r.log_marginal_likelihood.to_string(),
                r.lml_per_step.to_string(),
                opt(*h),
                r.task_reward.to_string(),
                r.map_changes.len().to_string(),
                opt(shares.map(|s| s[0])),
                opt(shares.map(|s| s[1])),
                opt(shares.map(|s| s[2])),
                r.efe_terms[0].to_string(),
                r.efe_terms[1].to_string(),
                r.efe_terms[2].to_string(),
                r.efe_terms[3].to_string(),
            ];
            let mut cells = cells;
            let split = split_entropy(r, a.cfg.model.map_vars.unwrap_or(0));
            cells.push(opt(split.map(|s| s.0)));
            cells.push(opt(split.map(|s| s.1)));
            debug_assert_eq!(cells.len(), EPISODES_COLUMNS.len());
            rows.push(cells);
        }
    }
    rows
}

/// The state-preference entropy split into the map variables (the first `map_vars` rows) and
/// the other rows: `(mean_{i < M} H_i, mean_{i >= M} H_i)`, `H_i` the entropy of row `i`'s
/// expected preferences; `None` for reward preferences, without map variables, or when the
/// record's shape does not hold both parts.
fn split_entropy(r: &EpisodeRecord, map_vars: usize) -> Option<(f64, f64)> {
    let [rows, cols] = r.pref_shape.map(|x| x as usize);
    if r.pref_kind != PrefKind::State || map_vars == 0 || rows <= map_vars {
        return None;
    }
    let h = pepper_shared::prefs::entropy_of_mean_rows(&r.concentrations, cols).ok()?;
    if h.len() != rows {
        return None;
    }
    Some((mean(&h[..map_vars])?, mean(&h[map_vars..])?))
}

fn mean(xs: &[f64]) -> Option<f64> {
    (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
}

/// Summary over seeds of one value per seed, as three cells (mean, low, high), empty when no
/// seed has a value.
fn summary_cells(per_seed: &[f64]) -> Result<[String; 3], ReportError> {
    if per_seed.is_empty() {
        return Ok([String::new(), String::new(), String::new()]);
    }
    let s: Summary = metrics::summary(per_seed).map_err(|source| ReportError::Metrics {
        what: CONDITIONS_CSV.to_string(),
        source,
    })?;
    Ok([
        s.mean.to_string(),
        s.ci95_low.to_string(),
        s.ci95_high.to_string(),
    ])
}

/// The rows of `conditions.csv` (without the header).
pub(crate) fn condition_rows(run: &RunData) -> Result<Vec<ConditionRow>, ReportError> {
    let mut rows = Vec::new();
    for c in &run.conditions {
        let agents: Vec<_> = c.agents.iter().map(|&i| &run.agents[i]).collect();
        let final_entropy: Vec<f64> = agents
            .iter()
            .filter_map(|a| a.records.last().map(|r| r.entropy))
            .collect();
        let hausdorff: Vec<f64> = agents
            .iter()
            .filter_map(|a| {
                mean(
                    &a.hausdorff
                        .iter()
                        .flatten()
                        .map(|&h| f64::from(h))
                        .collect::<Vec<_>>(),
                )
            })
            .collect();
        let lml: Vec<f64> = agents
            .iter()
            .filter_map(|a| mean(&a.records.iter().map(|r| r.lml_per_step).collect::<Vec<_>>()))
            .collect();
        let reward: Vec<f64> = agents
            .iter()
            .filter_map(|a| {
                mean(
                    &a.records
                        .iter()
                        .map(|r| f64::from(r.task_reward))
                        .collect::<Vec<_>>(),
                )
            })
            .collect();
        let episodes = agents.iter().map(|a| a.records.len()).max().unwrap_or(0);
        let mut cells = vec![
            c.label.clone(),
            c.objective.name().to_string(),
            c.volatility_every.to_string(),
            volatility_label(c.volatility_every),
            agents.len().to_string(),
            episodes.to_string(),
        ];
        for values in [&final_entropy, &hausdorff, &lml, &reward] {
            cells.extend(summary_cells(values)?);
        }
        debug_assert_eq!(cells.len(), CONDITIONS_COLUMNS.len());
        rows.push(ConditionRow { cells });
    }
    Ok(rows)
}

/// Writes both tables into `dir`; returns their paths and the condition rows.
pub(crate) fn write_tables(
    run: &RunData,
    dir: &Path,
) -> Result<(Vec<PathBuf>, Vec<ConditionRow>), ReportError> {
    let rows = condition_rows(run)?;
    let mut paths = Vec::new();
    for (name, columns, cells) in [
        (EPISODES_CSV, EPISODES_COLUMNS, episode_rows(run)),
        (
            CONDITIONS_CSV,
            CONDITIONS_COLUMNS,
            rows.iter().map(|r| r.cells.clone()).collect(),
        ),
    ] {
        let path = dir.join(name);
        let io = |source| ReportError::Io {
            path: path.clone(),
            source,
        };
        let file = File::create(&path).map_err(io)?;
        write_csv(file, columns, cells).map_err(|e| io(e.into()))?;
        paths.push(path);
    }
    Ok((paths, rows))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn written(rows: &[&[&str]]) -> String {
        let rows = rows
            .iter()
            .map(|r| r.iter().map(|c| c.to_string()).collect());
        String::from_utf8(write_csv(Vec::new(), &[("a", ""), ("b", "")], rows).unwrap()).unwrap()
    }

    #[test]
    fn fields_are_quoted_only_when_needed() {
        assert_eq!(
            written(&[&["state/K=20", "K=never (0 %)"], &["", "-1.5"]]),
            "a,b\nstate/K=20,K=never (0 %)\n,-1.5\n"
        );
        assert_eq!(
            written(&[&["a,b", "say \"hi\""], &["two\nlines", "cr\r"]]),
            "a,b\n\"a,b\",\"say \"\"hi\"\"\"\n\"two\nlines\",\"cr\r\"\n"
        );
    }

    #[test]
    fn a_field_with_a_comma_a_quote_and_a_line_break_reads_back_the_same() {
        let fields = ["x", "a,b \"c\"\nd\r\ne", ""];
        let text = written(&[&fields[..2], &fields[1..]]);
        let mut reader = csv::Reader::from_reader(text.as_bytes());
        let header = reader.headers().unwrap().clone();
        assert_eq!(header.iter().collect::<Vec<_>>(), ["a", "b"]);
        let rows: Vec<Vec<String>> = reader
            .records()
            .map(|r| r.unwrap().iter().map(String::from).collect())
            .collect();
        assert_eq!(rows, [&fields[..2], &fields[1..]]);
    }

    fn state_record(shape: [u32; 2], concentrations: Vec<f32>, kind: PrefKind) -> EpisodeRecord {
        EpisodeRecord {
            agent: 0,
            condition: "state/K=0".into(),
            objective: "state".into(),
            volatility_every: 0,
            seed_index: 0,
            episode: 0,
            trajectory: vec![],
            categories: vec![],
            actions: vec![],
            map_changes: vec![],
            post_samples: vec![],
            pref_kind: kind,
            pref_shape: shape,
            concentrations,
            entropy: 0.0,
            log_marginal_likelihood: 0.0,
            lml_per_step: 0.0,
            hausdorff_prev: None,
            task_reward: 0.0,
            colour_shares: None,
            efe_terms: [0.0; 4],
        }
    }

    #[test]
    fn the_entropy_splits_into_map_and_agent_variables() {
        // Rows 0-1 (map): uniform (ln 2) and certain-ish; row 2 (agent): uniform.
        let conc = vec![1.0, 1.0, 99.0, 1.0, 5.0, 5.0];
        let r = state_record([3, 2], conc, PrefKind::State);
        let (map, agent) = split_entropy(&r, 2).unwrap();
        let h = |p: f64| -(p * p.ln() + (1.0 - p) * (1.0 - p).ln());
        assert!((map - (h(0.5) + h(0.99)) / 2.0).abs() < 1e-9, "{map}");
        assert!((agent - h(0.5)).abs() < 1e-9, "{agent}");
        assert_eq!(split_entropy(&r, 0), None, "no map variables");
        assert_eq!(split_entropy(&r, 3), None, "no agent rows");
        let reward = state_record([1, 2], vec![1.0, 1.0], PrefKind::Reward);
        assert_eq!(split_entropy(&reward, 1), None, "reward preferences");
    }

    #[test]
    fn a_row_of_the_wrong_length_is_an_error() {
        let rows = [vec!["1".to_string()]];
        assert!(write_csv(Vec::new(), &[("a", ""), ("b", "")], rows).is_err());
    }

    #[test]
    fn module_docs_list_every_column_in_order() {
        let source = include_str!("tables.rs");
        for (section, columns) in [
            ("//! # `episodes.csv`", EPISODES_COLUMNS),
            ("//! # `conditions.csv`", CONDITIONS_COLUMNS),
        ] {
            let mut from = source.find(section).expect("section heading");
            for (name, _) in columns {
                let row = format!("//! | `{name}` |");
                let at = source[from..]
                    .find(&row)
                    .unwrap_or_else(|| panic!("column {name} is not documented in order"));
                from += at + row.len();
            }
        }
    }

    #[test]
    fn summary_cells_are_empty_without_values_and_degenerate_with_one() {
        assert_eq!(summary_cells(&[]).unwrap(), ["", "", ""].map(String::from));
        assert_eq!(
            summary_cells(&[2.5]).unwrap(),
            ["2.5", "2.5", "2.5"].map(String::from)
        );
        let [m, lo, hi] = summary_cells(&[1.0, 2.0, 3.0]).unwrap();
        assert_eq!(m, "2");
        let (lo, hi): (f64, f64) = (lo.parse().unwrap(), hi.parse().unwrap());
        // t_{0.975, 2} = 4.302653; s = 1; half width = 4.302653 / sqrt(3).
        assert!((hi - 2.0 - 4.302_653 / 3f64.sqrt()).abs() < 1e-5);
        assert!((2.0 - lo - (hi - 2.0)).abs() < 1e-12);
    }
}
