//! Figure 9: where agents end their episodes (the bimodal state preferences of the paper's
//! appendix at 100 % volatility, seen through the destinations they lead to). For each
//! objective, one row per extreme volatility level (least and most volatile), one panel per
//! agent (the lowest seed indices, at most [`AGENTS_SHOWN`]): the agent's base map, each cell
//! shaded by the share of the agent's episodes that ended on it, and orange dots on the cells
//! the episodes started from. The panel title gives the number of distinct end cells and the
//! shares of the two most frequent ones: one destination holding most episodes is a unimodal
//! preference, two of similar weight a bimodal one.

use std::collections::BTreeMap;
use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::trajectories::{MapView, map_chart, map_view};
use super::{FONT, LegendEntry, Mark, Outcome, Plot, PlotFail, legend_height, legend_strip};
use super::{render, skipped};
use crate::report::load::{RunData, volatility_label};
use crate::report::{ReportError, ReportOptions};

/// Agents (seeds) shown per volatility level.
pub(crate) const AGENTS_SHOWN: usize = 4;

/// One agent's destinations.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct DestPanel {
    /// Panel title (two lines, split at `\n`).
    pub title: String,
    /// The agent's base map.
    pub map: MapView,
    /// `(column, row) -> share of episodes that ended there`.
    pub ends: BTreeMap<(i64, i64), f64>,
    /// Cells the episodes started from.
    pub starts: Vec<(i64, i64)>,
}

/// The figure: rows of panels.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct DestPlot {
    /// Figure title.
    pub title: String,
    /// Rows (least, most volatile), each a list of panels.
    pub rows: Vec<Vec<DestPanel>>,
}

/// End-cell shares, start cells, and `(distinct end cells, largest share, second largest
/// share)`.
type Destinations = (
    BTreeMap<(i64, i64), f64>,
    Vec<(i64, i64)>,
    (usize, f64, f64),
);

/// Destination statistics of one agent's episodes (each a trajectory of positions).
pub(crate) fn destinations<'a>(
    trajectories: impl IntoIterator<Item = &'a [[f32; 2]]>,
) -> Destinations {
    let cell = |p: &[f32; 2]| (p[0].floor() as i64, p[1].floor() as i64);
    let mut counts: BTreeMap<(i64, i64), usize> = BTreeMap::new();
    let mut starts = Vec::new();
    let mut n = 0usize;
    for t in trajectories {
        if let (Some(first), Some(last)) = (t.first(), t.last()) {
            *counts.entry(cell(last)).or_default() += 1;
            let s = cell(first);
            if !starts.contains(&s) {
                starts.push(s);
            }
            n += 1;
        }
    }
    // share(cell) = episodes ending on the cell / episodes.
    let shares: BTreeMap<(i64, i64), f64> = counts
        .iter()
        .map(|(&c, &k)| (c, k as f64 / n.max(1) as f64))
        .collect();
    let mut sorted: Vec<f64> = shares.values().copied().collect();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let top = |i: usize| sorted.get(i).copied().unwrap_or(0.0);
    let summary = (shares.len(), top(0), top(1));
    (shares, starts, summary)
}

const START: RGBColor = RGBColor(255, 140, 0);
const END: RGBColor = RGBColor(120, 20, 110);

impl DestPlot {
    fn cols(&self) -> usize {
        self.rows.iter().map(Vec::len).max().unwrap_or(1).max(1)
    }

    fn legend() -> Vec<LegendEntry> {
        vec![
            LegendEntry::new("start cell", START, Mark::Dot),
            LegendEntry::new(
                "end cell (darker: more episodes end there)",
                END,
                Mark::Square,
            ),
        ]
    }
}

impl Plot for DestPlot {
    fn size(&self) -> (u32, u32) {
        let w = 340 * self.cols().max(2) as u32;
        let h = 60 + 370 * self.rows.len().max(1) as u32 + legend_height(&Self::legend(), w);
        (w, h)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotFail> {
        let area = root.titled(&self.title, (FONT, 22))?;
        let legend = Self::legend();
        let (w, h) = area.dim_in_pixel();
        let (plots, strip) = area.split_vertically(h.saturating_sub(legend_height(&legend, w)));
        legend_strip(&strip, &legend)?;
        let cols = self.cols();
        let cells = plots.split_evenly((self.rows.len().max(1), cols));
        for (r, row) in self.rows.iter().enumerate() {
            for (c, panel) in row.iter().enumerate() {
                draw_panel(panel, &cells[r * cols + c])?;
            }
        }
        Ok(())
    }
}

/// `colour` faded towards white by `keep` (0: white, 1: the colour).
fn fade(colour: RGBColor, keep: f64) -> RGBColor {
    let f = |v: u8| {
        (255.0 - (255.0 - f64::from(v)) * keep)
            .round()
            .clamp(0.0, 255.0) as u8
    };
    RGBColor(f(colour.0), f(colour.1), f(colour.2))
}

fn draw_panel<DB: DrawingBackend>(
    p: &DestPanel,
    area: &DrawingArea<DB, Shift>,
) -> Result<(), PlotFail> {
    let map = &p.map;
    let h = map.rows.max(1) as f64;
    let mut chart = map_chart(map, &p.title, area)?;
    let top = p.ends.values().copied().fold(0.0, f64::max);
    let rect = |c: i64, r: i64| {
        let (x0, y0) = (c as f64, h - r as f64 - 1.0);
        [(x0, y0), (x0 + 1.0, y0 + 1.0)]
    };
    chart.draw_series((0..map.rows).flat_map(|r| {
        (0..map.cols).map(move |c| {
            let tile = map
                .cells
                .as_ref()
                .and_then(|cells| cells.get(r * map.cols + c).copied())
                .unwrap_or(RGBColor(245, 245, 245));
            Rectangle::new(rect(c as i64, r as i64), fade(tile, 0.35).filled())
        })
    }))?;
    // Shade: share / largest share, at least a fifth so that single ends stay visible.
    chart.draw_series(p.ends.iter().map(|(&(c, r), &share)| {
        let keep = if top > 0.0 {
            0.2 + 0.8 * share / top
        } else {
            0.0
        };
        Rectangle::new(rect(c, r), fade(END, keep).filled())
    }))?;
    let grid_line = RGBColor(170, 175, 185);
    chart.draw_series((0..map.rows).flat_map(|r| {
        (0..map.cols)
            .map(move |c| Rectangle::new(rect(c as i64, r as i64), grid_line.stroke_width(1)))
    }))?;
    chart.draw_series(
        p.starts
            .iter()
            .map(|&(c, r)| Circle::new((c as f64 + 0.5, h - r as f64 - 0.5), 3, START.filled())),
    )?;
    Ok(())
}

/// One destinations figure per group with agents: rows for the least and the most volatile
/// condition.
pub(crate) fn build(
    run: &RunData,
    _opts: &ReportOptions,
    dir: &Path,
) -> Result<Vec<Outcome>, ReportError> {
    let mut out = Vec::new();
    for (g, group) in run.groups.iter().enumerate() {
        let name = format!("destinations_{}", group.slug);
        let mut rows = Vec::new();
        for k in run.extreme_levels(g) {
            let Some(c) = run.condition(g, k) else {
                continue;
            };
            let panels: Vec<DestPanel> = c
                .agents
                .iter()
                .take(AGENTS_SHOWN)
                .map(|&i| {
                    let a = &run.agents[i];
                    let (ends, starts, (distinct, first, second)) =
                        destinations(a.records.iter().map(|r| r.trajectory.as_slice()));
                    DestPanel {
                        title: format!(
                            "{}, agent {} (seed {})\n{} end cells; top two {:.0} % and {:.0} %",
                            volatility_label(k),
                            a.spec.id,
                            a.spec.seed_index,
                            distinct,
                            100.0 * first,
                            100.0 * second
                        ),
                        map: map_view(a, run.cfg.seed).0,
                        ends,
                        starts,
                    }
                })
                .collect();
            if !panels.is_empty() {
                rows.push(panels);
            }
        }
        if rows.is_empty() {
            out.push(skipped(
                &name,
                format!("group {} has no agents", group.label),
            ));
            continue;
        }
        let plot = DestPlot {
            title: format!("Where {} agents end their episodes", group.label),
            rows,
        };
        let caption = format!(
            "Each panel is one agent (the lowest seed indices of the least and the most volatile \
             condition) over all {} episodes: its base map (faded; volatile conditions replace it \
             during an episode), every cell shaded by the share of episodes that ended on it \
             (darkest: the most frequent end cell), orange dots on the cells episodes started \
             from. The title counts the distinct end cells and gives the two largest shares: a \
             unimodal preference sends most episodes to one cell, a bimodal one to two.",
            run.episodes()
        );
        out.push(Outcome::Drawn(render(
            &plot,
            dir,
            &name,
            &plot.title,
            caption,
        )?));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn destinations_share_the_episodes_by_end_cell() {
        let a = [[0.5, 0.5], [1.5, 0.5], [2.5, 0.5]];
        let b = [[0.5, 0.5], [2.5, 0.5]];
        let c = [[3.5, 3.5], [0.5, 1.5]];
        let (ends, starts, (distinct, first, second)) =
            destinations([&a[..], &b[..], &c[..], &[][..]]);
        assert_eq!(ends.get(&(2, 0)), Some(&(2.0 / 3.0)));
        assert_eq!(ends.get(&(0, 1)), Some(&(1.0 / 3.0)));
        assert_eq!(starts, vec![(0, 0), (3, 3)]);
        assert_eq!((distinct, first, second), (2, 2.0 / 3.0, 1.0 / 3.0));
        let (_, _, none) = destinations(std::iter::empty());
        assert_eq!(none, (0, 0.0, 0.0));
    }

    #[test]
    fn fading_keeps_the_colour_at_one_and_whitens_at_zero() {
        assert_eq!(fade(RGBColor(10, 20, 30), 1.0), RGBColor(10, 20, 30));
        assert_eq!(fade(RGBColor(10, 20, 30), 0.0), RGBColor(255, 255, 255));
        assert_eq!(fade(RGBColor(55, 255, 0), 0.5), RGBColor(155, 255, 128));
    }
}
