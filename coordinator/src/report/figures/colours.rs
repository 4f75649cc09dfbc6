//! Figure 7: TileWorld colour bars (paper Figure 4A): the share of the agent's 32x32 view that is
//! red floor, green floor and grey wall, by objective, one panel per volatility level.
//!
//! Each agent contributes the mean over its episodes of the recorded per-episode shares; bars are
//! the mean over seeds with the 95 % interval of the mean as error bars.

use std::path::Path;

use pepper_shared::metrics::{self, Summary};
use plotters::coord::Shift;
use plotters::prelude::*;

use super::{
    FONT, LegendEntry, Mark, Outcome, Plot, PlotFail, Ticks, group_colour, legend_height,
    legend_strip, render, skipped, tick,
};
use crate::report::load::{RunData, volatility_label};
use crate::report::{ReportError, ReportOptions};

/// The bar categories, in record order.
const COLOURS: [&str; 3] = ["red (floor)", "green (floor)", "grey (wall)"];

/// One panel: `bars[group][colour]` summaries in percent.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct BarPanel {
    /// Panel title.
    pub title: String,
    /// `bars[group][colour]`, `None` where the group has no condition at this level.
    pub bars: Vec<Option<[Summary; 3]>>,
}

/// Grouped bars, one panel per volatility level.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ColourPlot {
    /// Figure title.
    pub title: String,
    /// Series (groups): label and colour.
    pub groups: Vec<(String, RGBColor)>,
    /// The panels.
    pub panels: Vec<BarPanel>,
}

impl Plot for ColourPlot {
    fn size(&self) -> (u32, u32) {
        ((520 * self.panels.len().max(1) as u32).max(640), 560)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotFail> {
        let area = root.titled(&self.title, (FONT, 22))?;
        let legend: Vec<LegendEntry> = self
            .groups
            .iter()
            .map(|(label, colour)| LegendEntry::new(label.clone(), *colour, Mark::Square))
            .collect();
        let (w, _) = area.dim_in_pixel();
        let (strip, area) = area.split_vertically(legend_height(&legend, w));
        legend_strip(&strip, &legend)?;
        let top = self
            .panels
            .iter()
            .flat_map(|p| p.bars.iter().flatten().flatten())
            .map(|s| s.ci95_high)
            .fold(0.0, f64::max);
        let y1 = (top * 1.1).clamp(1.0, 100.0);
        let cells = area.split_evenly((1, self.panels.len().max(1)));
        let groups = self.groups.len().max(1);
        let slot = 0.8 / groups as f64;
        for (panel, cell) in self.panels.iter().zip(&cells) {
            let keys = vec![0.5, 1.5, 2.5];
            let mut chart = ChartBuilder::on(cell)
                .caption(&panel.title, (FONT, 17))
                .margin(10)
                .x_label_area_size(44)
                .y_label_area_size(60)
                .build_cartesian_2d(Ticks::new(0f64, 3f64, keys), 0f64..y1)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_desc("colour in the view")
                .y_desc("share of observed pixels (%)")
                .x_label_formatter(&|x| COLOURS.get(x.floor() as usize).map_or("", |v| v).into())
                .y_label_formatter(&tick)
                .max_light_lines(0)
                .label_style((FONT, 12))
                .axis_desc_style((FONT, 14))
                .draw()?;
            for (g, (_, colour)) in self.groups.iter().enumerate() {
                let Some(Some(bars)) = panel.bars.get(g) else {
                    continue;
                };
                let x = |c: usize| c as f64 + 0.1 + g as f64 * slot;
                let colour = *colour;
                chart.draw_series(bars.iter().enumerate().map(|(c, s)| {
                    Rectangle::new(
                        [
                            (x(c) + 0.05 * slot, 0.0),
                            (x(c) + 0.95 * slot, s.mean.max(0.0)),
                        ],
                        colour.filled(),
                    )
                }))?;
                chart.draw_series(bars.iter().enumerate().map(|(c, s)| {
                    ErrorBar::new_vertical(
                        x(c) + 0.5 * slot,
                        s.ci95_low.max(0.0),
                        s.mean,
                        s.ci95_high,
                        BLACK.stroke_width(1),
                        8,
                    )
                }))?;
            }
        }
        Ok(())
    }
}

/// The colour-bar figure (skipped unless the records hold TileWorld colour shares).
pub(crate) fn build(
    run: &RunData,
    _opts: &ReportOptions,
    dir: &Path,
) -> Result<Vec<Outcome>, ReportError> {
    let name = "colour_shares";
    let records = || {
        run.agents
            .iter()
            .flat_map(|a| a.records.iter().map(move |r| (a, r)))
    };
    if records().all(|(_, r)| r.colour_shares.is_none()) {
        return Ok(vec![skipped(
            name,
            "the records hold no TileWorld colour shares (not a TileWorld run)",
        )]);
    }
    if let Some((a, r)) = records().find(|(_, r)| r.colour_shares.is_none()) {
        return Err(ReportError::Records {
            path: a.path.clone(),
            message: format!(
                "episode {} has no colour_shares while other records have them",
                r.episode
            ),
        });
    }
    let mut panels = Vec::new();
    for &k in &run.levels {
        let mut bars = Vec::new();
        for g in 0..run.groups.len() {
            let Some(c) = run.condition(g, k) else {
                bars.push(None);
                continue;
            };
            let mut per_colour = Vec::with_capacity(3);
            for colour in 0..3 {
                let per_seed: Vec<f64> = c
                    .agents
                    .iter()
                    .map(|&i| {
                        let recs = &run.agents[i].records;
                        let sum: f64 = recs
                            .iter()
                            .filter_map(|r| r.colour_shares)
                            .map(|s| f64::from(s[colour]))
                            .sum();
                        100.0 * sum / recs.len().max(1) as f64
                    })
                    .collect();
                per_colour.push(metrics::summary(&per_seed).map_err(|source| {
                    ReportError::Metrics {
                        what: format!("{name}, {}", c.label),
                        source,
                    }
                })?);
            }
            bars.push(Some([per_colour[0], per_colour[1], per_colour[2]]));
        }
        panels.push(BarPanel {
            title: volatility_label(k),
            bars,
        });
    }
    let plot = ColourPlot {
        title: "Share of the view per colour in TileWorld".into(),
        groups: run
            .groups
            .iter()
            .enumerate()
            .map(|(g, x)| (x.label.clone(), group_colour(run, g)))
            .collect(),
        panels,
    };
    let caption = "Percentage of the pixels of the agent's first-person view that are red floor, \
                   green floor or grey wall: per agent the mean over steps and episodes, bars the \
                   mean over seeds, error bars the 95 % Student-t interval of the mean."
        .to_string();
    Ok(vec![Outcome::Drawn(render(
        &plot,
        dir,
        name,
        &plot.title,
        caption,
    )?)])
}
