//! Figure 5: trajectories drawn on the map, for a representative agent (seed 0) of the least and
//! the most volatile condition of each objective, at a few episodes (paper Figure 4B and the
//! appendix trajectory figures): an orange circle marks the start, blue triangles the visited
//! positions along a pink path, a green cross the final position.
//!
//! The map is regenerated from the run's config: each episode starts on the agent's base map
//! (FrozenLake) or original floor (TileWorld), which is what is drawn; volatile conditions
//! replace it during the episode (the panel titles count the changes). If the map cannot be
//! rebuilt (e.g. a map file that has moved), trajectories are drawn on a plain grid and the
//! figure says so.

use std::path::Path;

use pepper_shared::env::render::{lake_tile_rgb, to_u8};
use pepper_shared::env::{EnvKind, FrozenLake, TileWorld};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::{
    FONT, LegendEntry, Mark, Outcome, Plot, PlotFail, Ticks, chosen_episodes, legend_height,
    legend_strip, render, skipped,
};
use crate::report::load::{AgentRun, RunData, volatility_label};
use crate::report::{ReportError, ReportOptions};

/// The map under a row of panels.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct MapView {
    /// Tiles along x (columns).
    pub cols: usize,
    /// Tiles along y (rows, drawn top to bottom).
    pub rows: usize,
    /// Tile colours, row-major; `None` draws a plain grid.
    pub cells: Option<Vec<RGBColor>>,
    /// Added to positions to reach tile centres (FrozenLake cells 0.5, TileWorld 0).
    pub offset: f64,
    /// Axis names (x, y).
    pub axes: [&'static str; 2],
}

/// Rebuilds the base map of agent `a`; on failure a plain grid and the reason.
pub(crate) fn map_view(a: &AgentRun, run_seed: u64) -> (MapView, Option<String>) {
    let env = &a.cfg.env;
    let agent = u64::from(a.spec.seed_index);
    let rgb = |c: [u8; 3]| RGBColor(c[0], c[1], c[2]);
    match env.kind {
        EnvKind::FrozenLake => match FrozenLake::new(env, run_seed, agent) {
            Ok(lake) => {
                let m = lake.base_map();
                let cells = (0..m.rows())
                    .flat_map(|r| (0..m.cols()).map(move |c| (r, c)))
                    .map(|(r, c)| m.get(r, c).map_or(WHITE, |t| rgb(lake_tile_rgb(t))))
                    .collect();
                (
                    MapView {
                        cols: m.cols(),
                        rows: m.rows(),
                        cells: Some(cells),
                        offset: 0.5,
                        axes: ["column (tiles)", "row (tiles)"],
                    },
                    None,
                )
            }
            Err(e) => {
                let n = env.frozen_lake.size;
                (
                    plain(a, n, n, 0.5, ["column (tiles)", "row (tiles)"]),
                    Some(e.to_string()),
                )
            }
        },
        EnvKind::TileWorld => match TileWorld::new(env, run_seed, agent) {
            Ok(world) => {
                let f = world.original();
                let cells = (0..f.rows())
                    .flat_map(|r| (0..f.cols()).map(move |c| (r, c)))
                    .map(|(r, c)| f.get(c, r).map_or(WHITE, |t| rgb(to_u8(t.rgb()))))
                    .collect();
                (
                    MapView {
                        cols: f.cols(),
                        rows: f.rows(),
                        cells: Some(cells),
                        offset: 0.0,
                        axes: ["x (tiles)", "z (tiles)"],
                    },
                    None,
                )
            }
            Err(e) => {
                let n = env.tile_world.room;
                (
                    plain(a, n, n, 0.0, ["x (tiles)", "z (tiles)"]),
                    Some(e.to_string()),
                )
            }
        },
    }
}

/// A plain grid large enough for the configured size and every recorded position.
fn plain(a: &AgentRun, cols: usize, rows: usize, offset: f64, axes: [&'static str; 2]) -> MapView {
    let (mut c, mut r) = (cols, rows);
    for p in a.records.iter().flat_map(|x| &x.trajectory) {
        c = c.max(p[0].max(0.0).floor() as usize + 1);
        r = r.max(p[1].max(0.0).floor() as usize + 1);
    }
    MapView {
        cols: c,
        rows: r,
        cells: None,
        offset,
        axes,
    }
}

/// One panel: one episode's positions.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct TrajPanel {
    /// Panel title (a `\n` splits it into two lines).
    pub title: String,
    /// Positions in map coordinates (x right, y down).
    pub points: Vec<(f64, f64)>,
    /// The panel's own map (an episode of another agent than the row's); `None`: the row's.
    pub map: Option<MapView>,
}

/// One agent: its map and the panels of the chosen episodes.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct TrajRow {
    /// The map drawn under every panel of the row.
    pub map: MapView,
    /// The panels, left to right.
    pub panels: Vec<TrajPanel>,
}

/// A grid of trajectory panels: one row per agent.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct TrajPlot {
    /// Figure title.
    pub title: String,
    /// Rows, top to bottom.
    pub rows: Vec<TrajRow>,
    /// Tile legend (names and colours).
    pub tiles: Vec<(String, RGBColor)>,
}

/// The tile legend of an environment.
pub(crate) fn tile_legend(kind: EnvKind) -> Vec<(String, RGBColor)> {
    use pepper_shared::env::{Floor, Tile};
    let rgb = |c: [u8; 3]| RGBColor(c[0], c[1], c[2]);
    match kind {
        EnvKind::FrozenLake => [
            ("start", Tile::Start),
            ("frozen", Tile::Frozen),
            ("hole", Tile::Hole),
            ("sub-goal", Tile::SubGoal),
            ("goal", Tile::Goal),
        ]
        .into_iter()
        .map(|(n, t)| (n.to_string(), rgb(lake_tile_rgb(t))))
        .collect(),
        EnvKind::TileWorld => [
            ("neutral", Floor::Neutral),
            ("red", Floor::Red),
            ("green", Floor::Green),
        ]
        .into_iter()
        .map(|(n, f)| (n.to_string(), rgb(to_u8(f.rgb()))))
        .collect(),
    }
}

const PATH: RGBColor = RGBColor(231, 84, 168);
const VISITED: RGBColor = RGBColor(31, 80, 200);
const START: RGBColor = RGBColor(255, 140, 0);
const END: RGBColor = RGBColor(20, 150, 40);

impl TrajPlot {
    fn cols(&self) -> usize {
        self.rows
            .iter()
            .map(|r| r.panels.len())
            .max()
            .unwrap_or(1)
            .max(1)
    }

    fn legend(&self) -> Vec<LegendEntry> {
        let mut out = vec![
            LegendEntry::new("start", START, Mark::Dot),
            LegendEntry::new("visited", VISITED, Mark::Triangle),
            LegendEntry::new("path", PATH, Mark::Line),
            LegendEntry::new("end", END, Mark::Cross),
        ];
        for (name, colour) in &self.tiles {
            out.push(LegendEntry::new(
                format!("{name} tile"),
                *colour,
                Mark::Square,
            ));
        }
        out
    }
}

impl Plot for TrajPlot {
    fn size(&self) -> (u32, u32) {
        let w = 340 * self.cols().max(2) as u32;
        let h = 60 + 360 * self.rows.len().max(1) as u32 + legend_height(&self.legend(), w);
        (w, h)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotFail> {
        let area = root.titled(&self.title, (FONT, 22))?;
        let legend = self.legend();
        let (w, h) = area.dim_in_pixel();
        let (plots, strip) = area.split_vertically(h.saturating_sub(legend_height(&legend, w)));
        legend_strip(&strip, &legend)?;
        let cols = self.cols();
        let cells = plots.split_evenly((self.rows.len().max(1), cols));
        for (r, row) in self.rows.iter().enumerate() {
            for (c, panel) in row.panels.iter().enumerate() {
                let map = panel.map.as_ref().unwrap_or(&row.map);
                draw_panel(map, panel, &cells[r * cols + c])?;
            }
        }
        Ok(())
    }
}

/// A chart over `map`'s tiles (x right, rows downward: plot y' = rows - y) with its axes drawn
/// and `title` above it (a `\n` splits it into two lines: the first above the chart's caption).
pub(crate) fn map_chart<'a, DB: DrawingBackend>(
    map: &MapView,
    title: &str,
    area: &'a DrawingArea<DB, Shift>,
) -> Result<ChartContext<'a, DB, Cartesian2d<Ticks, Ticks>>, PlotFail> {
    let (w, h) = (map.cols.max(1) as f64, map.rows.max(1) as f64);
    let step = (map.cols.max(map.rows) / 8).max(1);
    let x_keys: Vec<f64> = (0..=map.cols).step_by(step).map(|c| c as f64).collect();
    let y_keys: Vec<f64> = (0..=map.rows).step_by(step).map(|r| h - r as f64).collect();
    let (caption, size, top) = match title.split_once('\n') {
        Some((first, second)) => (second, 12, Some(first)),
        None => (title, 14, None),
    };
    let mut builder = ChartBuilder::on(area);
    builder.margin(6);
    if let Some(first) = top {
        // The first line sits above the caption, in the area's top margin.
        builder.margin_top(26);
        area.draw_text(
            first,
            &TextStyle::from((FONT, 14)).pos(Pos::new(HPos::Center, VPos::Top)),
            (area.dim_in_pixel().0 as i32 / 2, 4),
        )?;
    }
    let mut chart = builder
        .caption(caption, (FONT, size))
        .x_label_area_size(38)
        .y_label_area_size(44)
        .build_cartesian_2d(Ticks::new(0f64, w, x_keys), Ticks::new(0f64, h, y_keys))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(map.axes[0])
        .y_desc(map.axes[1])
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{:.0}", h - y))
        .label_style((FONT, 11))
        .axis_desc_style((FONT, 12))
        .draw()?;
    Ok(chart)
}

fn draw_panel<DB: DrawingBackend>(
    map: &MapView,
    p: &TrajPanel,
    area: &DrawingArea<DB, Shift>,
) -> Result<(), PlotFail> {
    let h = map.rows.max(1) as f64;
    let mut chart = map_chart(map, &p.title, area)?;
    let grid_line = RGBColor(150, 160, 175);
    chart.draw_series((0..map.rows).flat_map(|r| {
        (0..map.cols).map(move |c| {
            let colour = map
                .cells
                .as_ref()
                .and_then(|cells| cells.get(r * map.cols + c).copied())
                .unwrap_or(RGBColor(245, 245, 245));
            let (x0, y0) = (c as f64, h - r as f64 - 1.0);
            Rectangle::new([(x0, y0), (x0 + 1.0, y0 + 1.0)], colour.filled())
        })
    }))?;
    chart.draw_series((0..map.rows).flat_map(|r| {
        (0..map.cols).map(move |c| {
            let (x0, y0) = (c as f64, h - r as f64 - 1.0);
            Rectangle::new([(x0, y0), (x0 + 1.0, y0 + 1.0)], grid_line.stroke_width(1))
        })
    }))?;
    let pts: Vec<(f64, f64)> = p
        .points
        .iter()
        .map(|&(x, y)| (x + map.offset, h - (y + map.offset)))
        .collect();
    chart.draw_series(std::iter::once(PathElement::new(
        pts.clone(),
        PATH.stroke_width(2),
    )))?;
    chart.draw_series(
        pts.iter()
            .map(|&q| TriangleMarker::new(q, 4, VISITED.filled())),
    )?;
    if let (Some(&first), Some(&last)) = (pts.first(), pts.last()) {
        chart.draw_series(std::iter::once(Circle::new(first, 7, START.filled())))?;
        chart.draw_series(std::iter::once(Cross::new(last, 7, END.stroke_width(3))))?;
    }
    Ok(())
}

/// The number of trajectory panels per agent.
const EPISODES_SHOWN: usize = 4;

/// One trajectory figure per group: rows for the least and the most volatile condition.
pub(crate) fn build(
    run: &RunData,
    _opts: &ReportOptions,
    dir: &Path,
) -> Result<Vec<Outcome>, ReportError> {
    let mut out = Vec::new();
    for (g, group) in run.groups.iter().enumerate() {
        let name = format!("trajectories_{}", group.slug);
        let mut rows = Vec::new();
        let mut notes = Vec::new();
        for k in run.extreme_levels(g) {
            let Some(a) = run.condition(g, k).and_then(|c| run.representative(c)) else {
                continue;
            };
            let (map, problem) = map_view(a, run.cfg.seed);
            if let Some(why) = problem {
                notes.push(format!(
                    "agent {}: map unavailable ({why}), plain grid",
                    a.spec.id
                ));
            }
            let panels = chosen_episodes(a.records.len(), EPISODES_SHOWN)
                .into_iter()
                .map(|e| {
                    let r = &a.records[e];
                    let changes = match r.map_changes.len() {
                        0 => String::new(),
                        1 => ", 1 map change".to_string(),
                        n => format!(", {n} map changes"),
                    };
                    TrajPanel {
                        title: format!(
                            "{}, agent {}, episode {e}{changes}",
                            volatility_label(k),
                            a.spec.id
                        ),
                        points: r
                            .trajectory
                            .iter()
                            .map(|p| (f64::from(p[0]), f64::from(p[1])))
                            .collect(),
                        map: None,
                    }
                })
                .collect();
            rows.push(TrajRow { map, panels });
        }
        if rows.is_empty() {
            out.push(skipped(
                &name,
                format!("group {} has no agents", group.label),
            ));
            continue;
        }
        let title = format!("Trajectories of {} agents on their maps", group.label);
        let mut caption = format!(
            "Seed 0 of the least and the most volatile condition, at episodes {}. The map \
             is the one each episode starts on, regenerated from the config; in volatile \
             conditions it is replaced during the episode (count in each panel title). Orange \
             circle: start; blue triangles: visited positions along the pink path; green cross: \
             final position.",
            chosen_episodes(run.episodes(), EPISODES_SHOWN)
                .iter()
                .map(|e| e.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
        if !notes.is_empty() {
            caption.push_str(&format!(" Note: {}.", notes.join("; ")));
        }
        let plot = TrajPlot {
            title,
            rows,
            tiles: tile_legend(run.env_kind),
        };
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
