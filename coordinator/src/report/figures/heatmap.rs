//! Figure 1: concentration heatmaps (categories x episodes) of a representative agent per
//! condition (paper appendix: "learnt state preferences for a single agent in a static and highly
//! volatile setting"), white = high concentration, black = low.
//!
//! Reward preferences show their `C` categories. State preferences show one latent variable: the
//! one whose expected preferences are most precise (lowest entropy) after the last episode, so
//! the panel shows what the agent actually learnt; the panel title names it.

use std::path::Path;

use pepper_shared::prefs::{self, PrefKind};
use plotters::coord::Shift;
use plotters::prelude::*;

use super::{FONT, Outcome, Plot, PlotFail, Ticks, fmt_num, render, skipped};
use crate::report::load::{AgentRun, RunData, volatility_label};
use crate::report::{ReportError, ReportOptions};

/// One heatmap: `episodes` rows of `cols` values.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct HeatPanel {
    /// Panel title.
    pub title: String,
    /// Columns (categories).
    pub cols: usize,
    /// Rows (episodes).
    pub episodes: usize,
    /// Values, episode-major `[episodes * cols]`.
    pub values: Vec<f64>,
    /// Column names (reward categories), or `None` for numbered columns.
    pub col_names: Option<Vec<String>>,
    /// The x axis description.
    pub x_desc: String,
}

impl HeatPanel {
    /// The value range `(min, max)`.
    fn range(&self) -> (f64, f64) {
        let lo = self.values.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = self
            .values
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        (lo, hi)
    }
}

/// Grey level of `v` in `[lo, hi]`: white for `hi`, black for `lo` (mid grey when `lo == hi`).
pub(crate) fn grey(v: f64, lo: f64, hi: f64) -> RGBColor {
    let t = if hi > lo {
        ((v - lo) / (hi - lo)).clamp(0.0, 1.0)
    } else {
        0.5
    };
    let g = (t * 255.0).round() as u8;
    RGBColor(g, g, g)
}

/// The heatmaps of one group, one panel per volatility level.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct HeatmapPlot {
    /// Figure title.
    pub title: String,
    /// Panels, left to right.
    pub panels: Vec<HeatPanel>,
}

impl Plot for HeatmapPlot {
    fn size(&self) -> (u32, u32) {
        let per = if self.panels.iter().any(|p| p.cols > 8) {
            460
        } else {
            320
        };
        ((per * self.panels.len() as u32).max(640), 600)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotFail> {
        let area = root.titled(&self.title, (FONT, 22))?;
        let cells = area.split_evenly((1, self.panels.len().max(1)));
        for (panel, cell) in self.panels.iter().zip(&cells) {
            draw_panel(panel, cell)?;
        }
        Ok(())
    }
}

fn draw_panel<DB: DrawingBackend>(
    p: &HeatPanel,
    area: &DrawingArea<DB, Shift>,
) -> Result<(), PlotFail> {
    let (w, _) = area.dim_in_pixel();
    let (main, bar) = area.split_horizontally(w.saturating_sub(90));
    let (lo, hi) = p.range();
    let cols = p.cols.max(1);
    let episodes = p.episodes.max(1);
    let x_step = (cols / 8).max(1);
    let x_keys: Vec<f64> = (0..cols).step_by(x_step).map(|c| c as f64 + 0.5).collect();
    let y_step = (episodes / 10).max(1);
    let y_keys: Vec<f64> = (0..episodes)
        .step_by(y_step)
        .map(|e| e as f64 + 0.5)
        .collect();
    let mut chart = ChartBuilder::on(&main)
        .caption(&p.title, (FONT, 15))
        .margin(8)
        .x_label_area_size(48)
        .y_label_area_size(52)
        .build_cartesian_2d(
            Ticks::new(0f64, cols as f64, x_keys),
            Ticks::new(0f64, episodes as f64, y_keys),
        )?;
    let names = p.col_names.clone();
    let x_fmt = move |x: &f64| {
        let c = x.floor().max(0.0) as usize;
        match &names {
            Some(n) => n.get(c).cloned().unwrap_or_default(),
            None => c.to_string(),
        }
    };
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(p.x_desc.as_str())
        .y_desc("episode")
        .x_label_formatter(&x_fmt)
        .y_label_formatter(&|y| format!("{}", y.floor()))
        .label_style((FONT, 12))
        .axis_desc_style((FONT, 14))
        .draw()?;
    chart.draw_series((0..p.episodes).flat_map(|e| {
        (0..p.cols).map(move |c| {
            let v = p.values[e * p.cols + c];
            Rectangle::new(
                [(c as f64, e as f64), (c as f64 + 1.0, e as f64 + 1.0)],
                grey(v, lo, hi).filled(),
            )
        })
    }))?;

    // Colour bar with the value scale.
    let (blo, bhi) = if hi > lo {
        (lo, hi)
    } else {
        (lo - 0.5, hi + 0.5)
    };
    let mut scale = ChartBuilder::on(&bar)
        .caption(" ", (FONT, 15))
        .margin(8)
        .margin_left(4)
        .x_label_area_size(48)
        .right_y_label_area_size(56)
        .build_cartesian_2d(0f64..1f64, blo..bhi)?;
    scale
        .configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_desc("concentration")
        .y_label_formatter(&|v| fmt_num(*v, 1))
        .label_style((FONT, 11))
        .axis_desc_style((FONT, 12))
        .draw()?;
    let strips = 64;
    scale.draw_series((0..strips).map(|i| {
        let a = blo + (bhi - blo) * i as f64 / strips as f64;
        let b = blo + (bhi - blo) * (i + 1) as f64 / strips as f64;
        Rectangle::new([(0.0, a), (1.0, b)], grey((a + b) / 2.0, lo, hi).filled())
    }))?;
    Ok(())
}

/// The latent variable with the lowest entropy of its expected preferences at the end.
fn most_precise_variable(conc: &[f32], cols: usize) -> Result<usize, prefs::PrefsError> {
    let entropies = prefs::entropy_of_mean_rows(conc, cols)?;
    let mut best = 0;
    for (v, h) in entropies.iter().enumerate() {
        if *h < entropies[best] {
            best = v;
        }
    }
    Ok(best)
}

/// The panel of one agent: reward categories, or the most precise latent variable.
pub(crate) fn agent_panel(a: &AgentRun, level: &str) -> Result<HeatPanel, ReportError> {
    let last = a.records.last().ok_or_else(|| ReportError::Records {
        path: a.path.clone(),
        message: "no episodes".into(),
    })?;
    let cols = last.pref_shape[1] as usize;
    let episodes = a.records.len();
    match last.pref_kind {
        PrefKind::Reward => {
            let mut values = Vec::with_capacity(episodes * cols);
            for r in &a.records {
                values.extend(r.concentrations.iter().map(|&c| f64::from(c)));
            }
            let kind = a.cfg.env.kind;
            let names = (0..cols)
                .map(|c| kind.category_name(c).replace('_', "-"))
                .collect();
            Ok(HeatPanel {
                title: format!("{level}: agent {}", a.spec.id),
                cols,
                episodes,
                values,
                col_names: Some(names),
                x_desc: "reward category".into(),
            })
        }
        PrefKind::State => {
            let v = most_precise_variable(&last.concentrations, cols).map_err(|e| {
                ReportError::Records {
                    path: a.path.clone(),
                    message: format!("episode {}: {e}", last.episode),
                }
            })?;
            let mut values = Vec::with_capacity(episodes * cols);
            for r in &a.records {
                let row = &r.concentrations[v * cols..(v + 1) * cols];
                values.extend(row.iter().map(|&c| f64::from(c)));
            }
            Ok(HeatPanel {
                title: format!("{level}: agent {}, latent variable {v}", a.spec.id),
                cols,
                episodes,
                values,
                col_names: None,
                x_desc: "latent class (state category)".into(),
            })
        }
    }
}

/// One heatmap figure per group.
pub(crate) fn build(
    run: &RunData,
    _opts: &ReportOptions,
    dir: &Path,
) -> Result<Vec<Outcome>, ReportError> {
    let mut out = Vec::new();
    for (g, group) in run.groups.iter().enumerate() {
        let mut panels = Vec::new();
        let mut kind = None;
        for &k in &run.levels {
            let Some(c) = run.condition(g, k) else {
                continue;
            };
            let Some(a) = run.representative(c) else {
                continue;
            };
            kind = a.records.last().map(|r| r.pref_kind);
            panels.push(agent_panel(a, &volatility_label(k))?);
        }
        if panels.is_empty() {
            out.push(skipped(
                &format!("concentration_{}", group.slug),
                format!("group {} has no agents", group.label),
            ));
            continue;
        }
        let (what, how) = match kind {
            Some(PrefKind::Reward) => (
                "reward preferences c",
                "Each row is an episode; each column a reward category.".to_string(),
            ),
            _ => (
                "state preferences d",
                "Each row is an episode; each column a class of one latent variable: the variable \
                 whose expected preferences have the lowest entropy after the last episode (named \
                 in each panel)."
                    .to_string(),
            ),
        };
        let title = format!(
            "Dirichlet concentrations of the {what} ({}), seed 0 of each volatility level",
            group.label
        );
        let caption = format!(
            "{how} Concentrations after each episode's update; white = high, black = low (each \
             panel has its own scale, shown on its right). The agent with the lowest seed index \
             of each condition is shown.{}",
            if group.objective == pepper_shared::efe::Objective::Efe {
                " The EFE agent does not plan with preferences; it accumulates them passively."
            } else {
                ""
            }
        );
        let name = format!("concentration_{}", group.slug);
        let plot = HeatmapPlot { title, panels };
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
    fn grey_maps_high_to_white_and_low_to_black() {
        assert_eq!(grey(10.0, 0.0, 10.0), RGBColor(255, 255, 255));
        assert_eq!(grey(0.0, 0.0, 10.0), RGBColor(0, 0, 0));
        assert_eq!(grey(5.0, 5.0, 5.0), RGBColor(128, 128, 128));
        assert_eq!(grey(-3.0, 0.0, 1.0), RGBColor(0, 0, 0));
    }

    #[test]
    fn most_precise_variable_has_the_peakiest_row() {
        // Row 0 uniform, row 1 peaked, row 2 mildly peaked.
        let conc = [1.0, 1.0, 1.0, 1.0, 30.0, 1.0, 3.0, 1.0, 1.0];
        assert_eq!(most_precise_variable(&conc, 3).unwrap(), 1);
        assert!(most_precise_variable(&conc, 4).is_err());
    }
}
