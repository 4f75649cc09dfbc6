//! `pepper report <run>`: figures, summary tables and an `index.html` for one run directory.
//!
//! # Input
//!
//! A run directory `runs/<run-id>/` with `config.toml` (the resolved
//! [`ExperimentConfig`](pepper_shared::config::ExperimentConfig)) and `agents/agent-<id:05>.jsonl`,
//! one JSON [`EpisodeRecord`](pepper_learner::store::EpisodeRecord) per line and applied episode.
//! Every agent of the config must have every episode, in order. A missing file, a line that is not
//! a record (truncated, not JSON), a record that does not fit (e.g. `concentrations.len() !=
//! rows * cols`, a category out of range, a foreign agent or condition) and a missing, repeated or
//! out-of-order episode fail with a [`ReportError`] naming the file and line; nothing is drawn
//! from a run that does not load.
//!
//! # Output, under `runs/<run-id>/report/`
//!
//! - `index.html`: every figure with its caption, the figures that do not apply, the
//!   per-condition table and the column documentation (relative links only).
//! - `episodes.csv`, `conditions.csv`: see [`tables`] for every column.
//! - Figures, each as `.png` and `.svg` (names with `<group>` carry the objective, plus any extra
//!   sweep-grid keys, as a file-name-safe slug):
//!   1. `concentration_<group>`: concentration heatmaps (categories x episodes), seed 0 of each
//!      volatility level; state preferences show the latent variable with the most precise final
//!      preferences.
//!   2. `hausdorff_violins`: violins (own Gaussian KDE) of the Hausdorff distance between
//!      consecutive episodes by volatility and objective.
//!   3. `entropy`: preference entropy over episodes, mean and 95 % interval over seeds, one line
//!      per volatility level, one panel per objective.
//!   4. `lml_per_step`: log marginal likelihood per step, likewise.
//!   5. `trajectories_<group>`: trajectories on the regenerated map, seed 0 of the least and most
//!      volatile condition, four episodes.
//!   6. `reward_simplex_<group>`: 500 Thompson samples of the reward preferences on the
//!      2-simplex (FrozenLake's goal and sub-goal merged), reward-preference groups only.
//!   7. `colour_shares`: TileWorld red / green / wall shares of the view by objective.
//!   8. `latent_pca`: PCA of one-hot posterior latents with k-means centroids, and
//!      `latent_clusters`: each cluster's representative episode on its map with its reward
//!      profile (paper Figure 2D-E).
//!   9. `destinations_<group>`: where each agent's episodes end (the shares of end cells on its
//!      map, start cells marked), the lowest seeds of the least and most volatile condition.
//!
//!   Figures that do not apply (no reward agents, not TileWorld, no posterior samples) are listed
//!   in [`ReportSummary::skipped`] and on the page.

mod figures;
pub mod html;
pub mod load;
pub mod tables;

use std::fs;
use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use pepper_shared::config::LoadError;
use pepper_shared::metrics::MetricsError;

use figures::{BUILDERS, Outcome};
use load::RunData;

/// Why a report could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// A required file or folder does not exist.
    #[error("{}: missing ({what})", .path.display())]
    MissingFile {
        /// The path.
        path: PathBuf,
        /// What it should hold.
        what: &'static str,
    },
    /// The run's config does not load or does not resolve for an agent.
    #[error("{}: {source}", .path.display())]
    Config {
        /// The config file.
        path: PathBuf,
        /// Why.
        source: LoadError,
    },
    /// An agent of the config has no records file.
    #[error("{}: missing records file of agent {agent} ({condition})", .path.display())]
    MissingRecords {
        /// The expected file.
        path: PathBuf,
        /// The agent.
        agent: u32,
        /// Its condition.
        condition: String,
    },
    /// One line of a records file is damaged or does not fit its agent.
    #[error("{}:{line}: {message}", .path.display())]
    Record {
        /// The records file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A records file as a whole does not fit (episodes missing at the end, foreign file).
    #[error("{}: {message}", .path.display())]
    Records {
        /// The records file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Reading or writing a file failed.
    #[error("{}: {source}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A metric could not be computed.
    #[error("{what}: {source}")]
    Metrics {
        /// Which figure or table.
        what: String,
        /// Why.
        source: MetricsError,
    },
    /// plotters failed to draw or write a figure.
    #[error("drawing {figure}: {message}")]
    Plot {
        /// The figure file.
        figure: String,
        /// plotters' message.
        message: String,
    },
}

/// Settings of a report.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportOptions {
    /// Show a progress bar over the figures on stderr (only drawn on a terminal).
    pub progress: bool,
    /// Thompson samples per simplex panel.
    pub simplex_samples: usize,
    /// Most points in the latent PCA (an even subsample of all recorded steps).
    pub pca_max_points: usize,
    /// k of the k-means centroids in each PCA panel.
    pub pca_clusters: usize,
}

impl Default for ReportOptions {
    fn default() -> Self {
        Self {
            progress: true,
            simplex_samples: 500,
            pca_max_points: 1500,
            pca_clusters: 4,
        }
    }
}

/// One figure written as PNG and SVG.
#[derive(Debug, Clone, PartialEq)]
pub struct FigureFiles {
    /// File stem, e.g. `hausdorff_violins` (also the figure's anchor in `index.html`).
    pub name: String,
    /// Title drawn on the figure.
    pub title: String,
    /// Caption shown under it on the page.
    pub caption: String,
    /// The PNG.
    pub png: PathBuf,
    /// The SVG.
    pub svg: PathBuf,
}

/// A figure that does not apply to the run.
#[derive(Debug, Clone, PartialEq)]
pub struct SkippedFigure {
    /// Figure name.
    pub name: String,
    /// Why it does not apply.
    pub reason: String,
}

/// What a report wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportSummary {
    /// `runs/<run-id>/report/`.
    pub report_dir: PathBuf,
    /// `report/index.html`.
    pub index: PathBuf,
    /// `episodes.csv` and `conditions.csv`.
    pub tables: Vec<PathBuf>,
    /// Every figure drawn, in page order.
    pub figures: Vec<FigureFiles>,
    /// Figures that do not apply, with the reason.
    pub skipped: Vec<SkippedFigure>,
}

impl ReportSummary {
    /// Every file written: the page, the tables and both files of each figure.
    pub fn files(&self) -> Vec<PathBuf> {
        let mut out = vec![self.index.clone()];
        out.extend(self.tables.iter().cloned());
        for f in &self.figures {
            out.push(f.png.clone());
            out.push(f.svg.clone());
        }
        out
    }
}

/// Makes the report of `run_dir` with the default options (see [`report_with`]).
pub fn report(run_dir: &Path) -> Result<ReportSummary, ReportError> {
    report_with(run_dir, &ReportOptions::default())
}

/// Loads and checks the run in `run_dir`, then writes the tables, every figure that applies and
/// `index.html` into `run_dir/report/`. Nothing is written when the run does not load.
pub fn report_with(run_dir: &Path, opts: &ReportOptions) -> Result<ReportSummary, ReportError> {
    let run = RunData::load(run_dir)?;
    let dir = run_dir.join(pepper_shared::rundir::REPORT_DIR);
    fs::create_dir_all(&dir).map_err(|source| ReportError::Io {
        path: dir.clone(),
        source,
    })?;
    let (tables, rows) = tables::write_tables(&run, &dir)?;

    let bar = if opts.progress {
        ProgressBar::with_draw_target(Some(BUILDERS.len() as u64), ProgressDrawTarget::stderr())
    } else {
        ProgressBar::hidden()
    };
    if let Ok(style) = ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg}") {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_prefix("report");
    let mut figures = Vec::new();
    let mut skipped = Vec::new();
    for (name, build) in BUILDERS {
        bar.set_message(*name);
        for outcome in build(&run, opts, &dir)? {
            match outcome {
                Outcome::Drawn(f) => figures.push(f),
                Outcome::Skipped(s) => skipped.push(s),
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();

    let index = dir.join(html::INDEX_HTML);
    let page = html::index_html(&run, &figures, &skipped, &rows);
    fs::write(&index, page).map_err(|source| ReportError::Io {
        path: index.clone(),
        source,
    })?;
    Ok(ReportSummary {
        report_dir: dir,
        index,
        tables,
        figures,
        skipped,
    })
}

#[cfg(test)]
mod tests;
