//! Figures 3 and 4: a per-episode metric (preference entropy; log marginal likelihood per step)
//! over episodes, the mean over seeds with its 95 % interval as a band
//! (`pepper_shared::metrics::summary`), one line per volatility level and one panel per objective
//! (paper Figures 2B, 3B and 4C).

use std::path::Path;

use pepper_learner::store::EpisodeRecord;
use pepper_shared::metrics::{self, Summary};
use plotters::coord::Shift;
use plotters::prelude::*;

use super::{
    FONT, LegendEntry, Mark, Outcome, Plot, PlotFail, legend_height, legend_strip, level_colour,
    padded, render, skipped, tick,
};
use crate::report::load::{RunData, volatility_label};
use crate::report::{ReportError, ReportOptions};

/// One line: per-episode summaries over seeds.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Series {
    /// Legend label.
    pub label: String,
    /// Line colour.
    pub colour: RGBColor,
    /// `(episode, summary over seeds)`.
    pub points: Vec<(f64, Summary)>,
}

/// One panel of lines.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LinePanel {
    /// Panel title.
    pub title: String,
    /// Its lines.
    pub series: Vec<Series>,
}

/// Panels side by side (at most three per row), each with its own y range (reward and state
/// preferences have different entropy ranges), sharing one legend.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LinePlot {
    /// Figure title.
    pub title: String,
    /// y axis description (with units).
    pub y_desc: String,
    /// The panels.
    pub panels: Vec<LinePanel>,
}

impl LinePlot {
    fn grid(&self) -> (usize, usize) {
        let n = self.panels.len().max(1);
        let cols = n.min(3);
        (n.div_ceil(cols), cols)
    }

    /// The legend: every distinct series label, in order of first appearance.
    fn legend(&self) -> Vec<LegendEntry> {
        let mut out: Vec<LegendEntry> = Vec::new();
        for s in self.panels.iter().flat_map(|p| &p.series) {
            if !out.iter().any(|e| e.label == s.label) {
                out.push(LegendEntry::new(s.label.clone(), s.colour, Mark::Line));
            }
        }
        out
    }

    fn x_max(&self) -> f64 {
        self.panels
            .iter()
            .flat_map(|p| &p.series)
            .flat_map(|s| s.points.last())
            .map(|(e, _)| *e)
            .fold(1.0, f64::max)
    }
}

/// The y range of one panel: every interval, padded.
fn y_range(panel: &LinePanel) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (_, m) in panel.series.iter().flat_map(|s| &s.points) {
        lo = lo.min(m.ci95_low);
        hi = hi.max(m.ci95_high);
    }
    padded(lo, hi, 0.05)
}

impl Plot for LinePlot {
    fn size(&self) -> (u32, u32) {
        let (rows, cols) = self.grid();
        let w = (560 * cols as u32).max(640);
        (w, 60 + 420 * rows as u32 + legend_height(&self.legend(), w))
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotFail> {
        let area = root.titled(&self.title, (FONT, 22))?;
        let legend = self.legend();
        let (w, h) = area.dim_in_pixel();
        let (plots, strip) = area.split_vertically(h.saturating_sub(legend_height(&legend, w)));
        let x1 = self.x_max();
        let cells = plots.split_evenly(self.grid());
        for (panel, cell) in self.panels.iter().zip(&cells) {
            let (y0, y1) = y_range(panel);
            let mut chart = ChartBuilder::on(cell)
                .caption(&panel.title, (FONT, 17))
                .margin(10)
                .x_label_area_size(44)
                .y_label_area_size(64)
                .build_cartesian_2d(0f64..x1, y0..y1)?;
            chart
                .configure_mesh()
                .x_desc("episode")
                .y_desc(self.y_desc.as_str())
                .x_label_formatter(&|x| format!("{x:.0}"))
                .y_label_formatter(&tick)
                .max_light_lines(0)
                .label_style((FONT, 12))
                .axis_desc_style((FONT, 14))
                .draw()?;
            for s in &panel.series {
                let band: Vec<(f64, f64)> = s
                    .points
                    .iter()
                    .map(|(e, m)| (*e, m.ci95_high))
                    .chain(s.points.iter().rev().map(|(e, m)| (*e, m.ci95_low)))
                    .collect();
                chart.draw_series(std::iter::once(Polygon::new(
                    band,
                    s.colour.mix(0.18).filled(),
                )))?;
                chart.draw_series(LineSeries::new(
                    s.points.iter().map(|(e, m)| (*e, m.mean)),
                    s.colour.stroke_width(2),
                ))?;
            }
        }
        legend_strip(&strip, &legend)?;
        Ok(())
    }
}

/// Per-episode summaries over the agents of a condition of `metric`.
fn episode_summaries(
    run: &RunData,
    agents: &[usize],
    metric: fn(&EpisodeRecord) -> f64,
    what: &str,
) -> Result<Vec<(f64, Summary)>, ReportError> {
    let episodes = agents
        .iter()
        .map(|&i| run.agents[i].records.len())
        .min()
        .unwrap_or(0);
    (0..episodes)
        .map(|e| {
            let values: Vec<f64> = agents
                .iter()
                .map(|&i| metric(&run.agents[i].records[e]))
                .collect();
            metrics::summary(&values)
                .map(|s| (e as f64, s))
                .map_err(|source| ReportError::Metrics {
                    what: format!("{what}, episode {e}"),
                    source,
                })
        })
        .collect()
}

/// The panels of a metric: one per group, one line per volatility level.
fn panels(
    run: &RunData,
    metric: fn(&EpisodeRecord) -> f64,
    what: &str,
) -> Result<Vec<LinePanel>, ReportError> {
    let mut out = Vec::new();
    for (g, group) in run.groups.iter().enumerate() {
        let mut series = Vec::new();
        let mut seeds = Vec::new();
        for (index, &k) in run.levels.iter().enumerate() {
            let Some(c) = run.condition(g, k) else {
                continue;
            };
            seeds.push(c.agents.len());
            series.push(Series {
                label: volatility_label(k),
                colour: level_colour(k, index),
                points: episode_summaries(run, &c.agents, metric, what)?,
            });
        }
        let lo = seeds.iter().copied().min().unwrap_or(0);
        let hi = seeds.iter().copied().max().unwrap_or(0);
        let n = if lo == hi {
            format!("{lo} seeds")
        } else {
            format!("{lo}-{hi} seeds")
        };
        out.push(LinePanel {
            title: format!("{} ({n} per level)", group.label),
            series,
        });
    }
    Ok(out)
}

fn build_metric(
    run: &RunData,
    dir: &Path,
    name: &str,
    title: &str,
    y_desc: &str,
    metric: fn(&EpisodeRecord) -> f64,
    caption: String,
) -> Result<Vec<Outcome>, ReportError> {
    if run.episodes() == 0 {
        return Ok(vec![skipped(name, "the run has no episodes")]);
    }
    let plot = LinePlot {
        title: title.into(),
        y_desc: y_desc.into(),
        panels: panels(run, metric, name)?,
    };
    Ok(vec![Outcome::Drawn(render(
        &plot, dir, name, title, caption,
    )?)])
}

/// Preference entropy over episodes.
pub(crate) fn build_entropy(
    run: &RunData,
    _opts: &ReportOptions,
    dir: &Path,
) -> Result<Vec<Outcome>, ReportError> {
    build_metric(
        run,
        dir,
        "entropy",
        "Entropy of the expected preferences over episodes",
        "entropy (nats)",
        |r| r.entropy,
        "Entropy H[E[Dir(c)]] of the expected preference distribution after each episode's \
         update (mean over latent variables for state preferences), in nats. Lines: mean over \
         seeds; bands: 95 % Student-t interval of the mean. One panel per objective, one line per \
         volatility level."
            .into(),
    )
}

/// Log marginal likelihood per step over episodes.
pub(crate) fn build_lml(
    run: &RunData,
    _opts: &ReportOptions,
    dir: &Path,
) -> Result<Vec<Outcome>, ReportError> {
    build_metric(
        run,
        dir,
        "lml_per_step",
        "Log marginal likelihood per step over episodes",
        "log marginal likelihood per step (nats/step)",
        |r| r.lml_per_step,
        "Dirichlet-multinomial log marginal likelihood of each episode's observed counts under \
         the preferences the agent acted with, divided by the episode's steps (nats per step). \
         Lines: mean over seeds; bands: 95 % Student-t interval of the mean."
            .into(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(mean: f64, lo: f64, hi: f64) -> Summary {
        Summary {
            mean,
            std: 0.0,
            ci95_low: lo,
            ci95_high: hi,
            n: 2,
        }
    }

    #[test]
    fn each_panel_covers_its_intervals() {
        let plot = LinePlot {
            title: String::new(),
            y_desc: String::new(),
            panels: vec![
                LinePanel {
                    title: "a".into(),
                    series: vec![Series {
                        label: "x".into(),
                        colour: BLACK,
                        points: vec![(0.0, summary(1.0, 0.0, 2.0))],
                    }],
                },
                LinePanel {
                    title: "b".into(),
                    series: vec![Series {
                        label: "y".into(),
                        colour: BLACK,
                        points: vec![
                            (0.0, summary(5.0, 4.0, 10.0)),
                            (3.0, summary(5.0, 5.0, 5.0)),
                        ],
                    }],
                },
            ],
        };
        let close = |(a, b): (f64, f64), (c, d): (f64, f64)| {
            assert!((a - c).abs() < 1e-12 && (b - d).abs() < 1e-12, "{a} {b}")
        };
        close(y_range(&plot.panels[0]), (-0.1, 2.1));
        close(y_range(&plot.panels[1]), (3.7, 10.3));
        assert_eq!(plot.x_max(), 3.0);
        assert_eq!(plot.grid(), (1, 2));
        let legend = plot.legend();
        assert_eq!(legend.len(), 2);
        assert_eq!(legend[1].label, "y");
    }
}
