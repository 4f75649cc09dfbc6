//! Figure 6: reward-preference Dirichlet samples on the 2-simplex (paper appendix: "learnt reward
//! preferences for a single agent in a static and highly volatile setting").
//!
//! For the representative agent (seed 0) of the least and the most volatile reward-preference
//! condition, at a few episodes, 500 Thompson samples `C~ ~ Dir(c)` of the concentrations after
//! that episode's update (`pepper_shared::prefs::thompson_sample`, stream
//! `rng::stream(run_seed, agent, episode, Purpose::Misc)`). FrozenLake's goal and sub-goal are
//! merged into one category, as in the paper: by the aggregation property of the Dirichlet,
//! `(p_f, p_h, p_s + p_g) ~ Dir(c_f, c_h, c_s + c_g)`, so summing the sampled components is a
//! sample of the merged distribution.

use std::path::Path;

use pepper_shared::env::EnvKind;
use pepper_shared::prefs::{self, PrefKind};
use pepper_shared::rng::{self, Purpose};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::{FONT, Outcome, Plot, PlotFail, chosen_episodes, fmt_num, render, skipped};
use crate::report::load::{RunData, volatility_label};
use crate::report::{ReportError, ReportOptions};

/// The height of the unit equilateral triangle.
const H: f64 = 0.866_025_403_784_438_6;

/// Merges a reward-category vector to the three simplex corners: FrozenLake
/// (frozen, hole, sub-goal + goal); a three-category environment as is.
pub(crate) fn merge3(kind: EnvKind, v: &[f64]) -> Option<[f64; 3]> {
    match (kind, v.len()) {
        (EnvKind::FrozenLake, 4) => Some([v[0], v[1], v[2] + v[3]]),
        (_, 3) => Some([v[0], v[1], v[2]]),
        _ => None,
    }
}

/// The simplex corner names of an environment.
fn corners(kind: EnvKind) -> [String; 3] {
    match kind {
        EnvKind::FrozenLake => ["frozen", "hole", "goal + sub-goal"],
        EnvKind::TileWorld => ["neutral", "red", "green"],
    }
    .map(String::from)
}

/// Barycentric `p` to the plane: corners (0, 0), (1, 0) and (1/2, sqrt(3)/2).
pub(crate) fn to_plane(p: [f64; 3]) -> (f64, f64) {
    let s = p[0] + p[1] + p[2];
    let (b, c) = if s > 0.0 {
        (p[1] / s, p[2] / s)
    } else {
        (0.0, 0.0)
    };
    (b + 0.5 * c, H * c)
}

/// One simplex panel.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct SimplexPanel {
    /// Panel title.
    pub title: String,
    /// The merged concentrations, shown under the triangle.
    pub alpha: [f64; 3],
    /// Samples in barycentric coordinates.
    pub samples: Vec<[f64; 3]>,
}

/// Rows of simplex panels.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct SimplexPlot {
    /// Figure title.
    pub title: String,
    /// Corner names.
    pub corners: [String; 3],
    /// Dot colour.
    pub colour: RGBColor,
    /// Rows of panels.
    pub rows: Vec<Vec<SimplexPanel>>,
}

impl SimplexPlot {
    fn cols(&self) -> usize {
        self.rows.iter().map(Vec::len).max().unwrap_or(1).max(1)
    }
}

impl Plot for SimplexPlot {
    fn size(&self) -> (u32, u32) {
        (
            330 * self.cols().max(2) as u32,
            60 + 330 * self.rows.len().max(1) as u32,
        )
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotFail> {
        let area = root.titled(&self.title, (FONT, 22))?;
        let cols = self.cols();
        let cells = area.split_evenly((self.rows.len().max(1), cols));
        for (r, row) in self.rows.iter().enumerate() {
            for (c, p) in row.iter().enumerate() {
                self.draw_panel(p, &cells[r * cols + c])?;
            }
        }
        Ok(())
    }
}

impl SimplexPlot {
    fn draw_panel<DB: DrawingBackend>(
        &self,
        p: &SimplexPanel,
        area: &DrawingArea<DB, Shift>,
    ) -> Result<(), PlotFail> {
        // Equal scales on both axes so the triangle is equilateral: the y span follows the
        // plotting area's aspect ratio (caption and margins taken off).
        let (w, h) = area.dim_in_pixel();
        let (pw, ph) = (
            f64::from(w.saturating_sub(12).max(1)),
            f64::from(h.saturating_sub(40).max(1)),
        );
        let x_span = 1.4f64.max(1.2 * pw / ph);
        let y_span = x_span * ph / pw;
        let (x0, y0) = (0.5 - x_span / 2.0, (H - 0.22) / 2.0 - y_span / 2.0 + 0.02);
        let mut chart = ChartBuilder::on(area)
            .caption(&p.title, (FONT, 14))
            .margin(6)
            .build_cartesian_2d(x0..x0 + x_span, y0..y0 + y_span)?;
        chart.draw_series(std::iter::once(PathElement::new(
            vec![(0.0, 0.0), (1.0, 0.0), (0.5, H), (0.0, 0.0)],
            BLACK.stroke_width(1),
        )))?;
        let dot = self.colour.mix(0.35).filled();
        chart.draw_series(p.samples.iter().map(|&s| Circle::new(to_plane(s), 2, dot)))?;
        let style = |h: HPos, v: VPos| TextStyle::from((FONT, 12).into_font()).pos(Pos::new(h, v));
        let labels = [
            ((0.0, -0.03), HPos::Center, VPos::Top, &self.corners[0]),
            ((1.0, -0.03), HPos::Center, VPos::Top, &self.corners[1]),
            (
                (0.5, H + 0.02),
                HPos::Center,
                VPos::Bottom,
                &self.corners[2],
            ),
        ];
        chart.draw_series(
            labels
                .iter()
                .map(|(at, h, v, text)| Text::new(text.to_string(), *at, style(*h, *v))),
        )?;
        let alpha = format!(
            "α = ({}, {}, {})",
            fmt_num(p.alpha[0], 1),
            fmt_num(p.alpha[1], 1),
            fmt_num(p.alpha[2], 1)
        );
        chart.draw_series(std::iter::once(Text::new(
            alpha,
            (0.5, -0.12),
            style(HPos::Center, VPos::Top),
        )))?;
        Ok(())
    }
}

/// One simplex figure per reward-preference group (skipped when the run has none).
pub(crate) fn build(
    run: &RunData,
    opts: &ReportOptions,
    dir: &Path,
) -> Result<Vec<Outcome>, ReportError> {
    let mut out = Vec::new();
    for (g, group) in run.groups.iter().enumerate() {
        let is_reward = run
            .conditions
            .iter()
            .filter(|c| c.group == g)
            .flat_map(|c| &c.agents)
            .any(|&i| {
                run.agents[i]
                    .records
                    .first()
                    .is_some_and(|r| r.pref_kind == PrefKind::Reward)
            });
        if !is_reward {
            continue;
        }
        let name = format!("reward_simplex_{}", group.slug);
        let mut rows = Vec::new();
        for k in run.extreme_levels(g) {
            let Some(a) = run.condition(g, k).and_then(|c| run.representative(c)) else {
                continue;
            };
            let mut row = Vec::new();
            for e in chosen_episodes(a.records.len(), 4) {
                let r = &a.records[e];
                let cols = r.pref_shape[1] as usize;
                let conc: Vec<f64> = r.concentrations.iter().map(|&c| f64::from(c)).collect();
                let Some(alpha) = merge3(a.cfg.env.kind, &conc) else {
                    out.push(skipped(
                        &name,
                        format!("{cols} reward categories do not fit a 2-simplex"),
                    ));
                    return Ok(out);
                };
                let mut stream =
                    rng::stream(run.cfg.seed, u64::from(a.spec.id), e as u64, Purpose::Misc);
                let mut samples = Vec::with_capacity(opts.simplex_samples);
                for _ in 0..opts.simplex_samples {
                    let s = prefs::thompson_sample(&r.concentrations, cols, &mut stream).map_err(
                        |err| ReportError::Records {
                            path: a.path.clone(),
                            message: format!("episode {e}: {err}"),
                        },
                    )?;
                    let s: Vec<f64> = s.iter().map(|&x| f64::from(x)).collect();
                    if let Some(m) = merge3(a.cfg.env.kind, &s) {
                        samples.push(m);
                    }
                }
                row.push(SimplexPanel {
                    title: format!("{}, agent {}, T = {e}", volatility_label(k), a.spec.id),
                    alpha,
                    samples,
                });
            }
            rows.push(row);
        }
        if rows.is_empty() {
            continue;
        }
        let plot = SimplexPlot {
            title: format!("Reward preferences on the simplex ({})", group.label),
            corners: corners(run.env_kind),
            colour: super::group_colour(run, g),
            rows,
        };
        let merged = if run.env_kind == EnvKind::FrozenLake {
            " Goal and sub-goal are merged into one category (a Dirichlet's aggregation \
             property), so the initial (1, 1, 1, 1) reads (1, 1, 2)."
        } else {
            ""
        };
        let caption = format!(
            "{} samples from Dir(c) of the concentrations after episode T's update, for seed 0 of \
             the least (top) and the most (bottom) volatile condition.{merged} Dots gathered in \
             one corner: precise preferences; scattered dots: imprecise ones. α: the \
             concentrations.",
            opts.simplex_samples
        );
        out.push(Outcome::Drawn(render(
            &plot,
            dir,
            &name,
            &plot.title,
            caption,
        )?));
    }
    if out.is_empty() {
        out.push(skipped(
            "reward_simplex",
            "no agent learns reward preferences in this run",
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merging_follows_the_paper() {
        assert_eq!(
            merge3(EnvKind::FrozenLake, &[1.0, 1.0, 1.0, 1.0]),
            Some([1.0, 1.0, 2.0])
        );
        assert_eq!(
            merge3(EnvKind::TileWorld, &[1.0, 2.0, 3.0]),
            Some([1.0, 2.0, 3.0])
        );
        assert_eq!(merge3(EnvKind::TileWorld, &[1.0, 2.0]), None);
    }

    #[test]
    fn corners_map_to_the_triangle() {
        assert_eq!(to_plane([1.0, 0.0, 0.0]), (0.0, 0.0));
        assert_eq!(to_plane([0.0, 1.0, 0.0]), (1.0, 0.0));
        let (x, y) = to_plane([0.0, 0.0, 2.0]);
        assert!((x - 0.5).abs() < 1e-12 && (y - H).abs() < 1e-12);
        let (x, y) = to_plane([1.0, 1.0, 1.0]);
        assert!((x - 0.5).abs() < 1e-12 && (y - H / 3.0).abs() < 1e-12);
    }
}
