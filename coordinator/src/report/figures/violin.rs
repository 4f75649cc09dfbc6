//! Figure 2: violins of the Hausdorff distance between consecutive episodes' trajectories, by
//! volatility (x) and objective (colour), pooled over seeds (paper Figure 3A).
//!
//! Each violin is a Gaussian kernel density estimate, drawn mirrored and scaled so that its
//! widest point fills the violin's slot, cut at the data's minimum and maximum; a black bar marks
//! the interquartile range and a white dot the median.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{
    FONT, LegendEntry, Mark, Outcome, Plot, PlotFail, Ticks, group_colour, legend_height,
    legend_strip, padded, render, skipped, tick,
};
use crate::report::load::{RunData, volatility_label};
use crate::report::{ReportError, ReportOptions};
use pepper_shared::metrics::quantiles::linear as quantile;

/// Points at which each density is evaluated.
const GRID: usize = 64;

/// Silverman's rule of thumb `h = 0.9 min(s, IQR / 1.34) n^(-1/5)`, falling back to `s` (then to
/// a tiny positive width) when the spread measure is zero. `sorted` must be sorted ascending.
pub(crate) fn silverman_bandwidth(sorted: &[f64]) -> f64 {
    let n = sorted.len();
    if n < 2 {
        return 1e-3;
    }
    let mean = sorted.iter().sum::<f64>() / n as f64;
    let sd = (sorted.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
    let iqr = quantile(sorted, 0.75) - quantile(sorted, 0.25);
    let spread = if iqr > 0.0 { sd.min(iqr / 1.34) } else { sd };
    let h = 0.9 * spread * (n as f64).powf(-0.2);
    if h > 0.0 {
        h
    } else {
        1e-3 * sorted[n - 1].abs().max(1.0)
    }
}

/// Gaussian kernel density estimate `f(y) = 1/(n h) sum_i phi((y - x_i) / h)` at each of `at`.
pub(crate) fn gaussian_kde(values: &[f64], h: f64, at: &[f64]) -> Vec<f64> {
    let n = values.len() as f64;
    let norm = 1.0 / (n * h * (2.0 * std::f64::consts::PI).sqrt());
    at.iter()
        .map(|&y| {
            values
                .iter()
                .map(|&x| (-0.5 * ((y - x) / h).powi(2)).exp())
                .sum::<f64>()
                * norm
        })
        .collect()
}

/// One violin, ready to draw.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Violin {
    /// Evaluation points (y), ascending, from the minimum to the maximum of the data.
    pub ys: Vec<f64>,
    /// Density at each point divided by the largest density (0..=1).
    pub widths: Vec<f64>,
    /// Quartiles (25 %, 50 %, 75 %).
    pub quartiles: [f64; 3],
    /// Number of values.
    pub n: usize,
}

impl Violin {
    /// The violin of `values` (at least one, finite).
    pub fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() || values.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let (lo, hi) = (sorted[0], sorted[sorted.len() - 1]);
        let quartiles = [0.25, 0.5, 0.75].map(|q| quantile(&sorted, q));
        if hi - lo <= f64::EPSILON * hi.abs().max(1.0) {
            return Some(Self {
                ys: vec![lo],
                widths: vec![1.0],
                quartiles,
                n: sorted.len(),
            });
        }
        let ys: Vec<f64> = (0..GRID)
            .map(|i| lo + (hi - lo) * i as f64 / (GRID - 1) as f64)
            .collect();
        let dens = gaussian_kde(&sorted, silverman_bandwidth(&sorted), &ys);
        let peak = dens.iter().copied().fold(0.0, f64::max);
        let widths = dens
            .iter()
            .map(|d| d / peak.max(f64::MIN_POSITIVE))
            .collect();
        Some(Self {
            ys,
            widths,
            quartiles,
            n: sorted.len(),
        })
    }

    /// Outline polygon centred at `x` with half-width `half` at the densest point.
    fn outline(&self, x: f64, half: f64) -> Vec<(f64, f64)> {
        let left = self
            .ys
            .iter()
            .zip(&self.widths)
            .map(|(&y, &w)| (x - w * half, y));
        let right = self
            .ys
            .iter()
            .zip(&self.widths)
            .rev()
            .map(|(&y, &w)| (x + w * half, y));
        left.chain(right).collect()
    }
}

/// The violin figure: `data[level][group]` values.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ViolinPlot {
    /// Figure title.
    pub title: String,
    /// y axis description.
    pub y_desc: String,
    /// x slot labels (volatility levels).
    pub levels: Vec<String>,
    /// Series (groups): label and colour.
    pub groups: Vec<(String, RGBColor)>,
    /// `violins[level][group]`, `None` where a condition is absent or has no values.
    pub violins: Vec<Vec<Option<Violin>>>,
}

impl Plot for ViolinPlot {
    fn size(&self) -> (u32, u32) {
        ((220 * self.levels.len() as u32 + 160).max(800), 600)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotFail> {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in self.violins.iter().flatten().flatten() {
            lo = lo.min(v.ys[0]);
            hi = hi.max(v.ys[v.ys.len() - 1]);
        }
        let (y0, y1) = padded(lo.min(0.0), hi, 0.05);
        let levels = self.levels.len().max(1);
        let keys: Vec<f64> = (0..levels).map(|i| i as f64 + 0.5).collect();
        let area = root.titled(&self.title, (FONT, 22))?;
        let legend: Vec<LegendEntry> = self
            .groups
            .iter()
            .map(|(label, colour)| LegendEntry::new(label.clone(), *colour, Mark::Square))
            .collect();
        let (w, _) = area.dim_in_pixel();
        let (strip, plot) = area.split_vertically(legend_height(&legend, w));
        legend_strip(&strip, &legend)?;
        let mut chart = ChartBuilder::on(&plot)
            .margin(12)
            .x_label_area_size(50)
            .y_label_area_size(64)
            .build_cartesian_2d(Ticks::new(0f64, levels as f64, keys), y0.max(0.0)..y1)?;
        let names = self.levels.clone();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_desc("environment volatility (map change every K steps)")
            .y_desc(self.y_desc.as_str())
            .x_label_formatter(&|x| names.get(x.floor() as usize).cloned().unwrap_or_default())
            .y_label_formatter(&tick)
            .max_light_lines(0)
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 15))
            .draw()?;
        let groups = self.groups.len().max(1);
        let slot = 0.8 / groups as f64;
        for (g, (_, colour)) in self.groups.iter().enumerate() {
            let colour = *colour;
            let centre = |level: usize| level as f64 + 0.1 + (g as f64 + 0.5) * slot;
            let half = 0.45 * slot;
            let shapes =
                self.violins.iter().enumerate().filter_map(|(l, row)| {
                    row.get(g).and_then(|v| v.as_ref()).map(|v| (centre(l), v))
                });
            let mut polys = Vec::new();
            for (x, v) in shapes {
                if v.ys.len() == 1 {
                    polys.push(PathElement::new(
                        vec![(x - half, v.ys[0]), (x + half, v.ys[0])],
                        colour.stroke_width(3),
                    ));
                } else {
                    let mut outline = v.outline(x, half);
                    if let Some(&first) = outline.first() {
                        outline.push(first);
                    }
                    polys.push(PathElement::new(outline, colour.stroke_width(1)));
                }
            }
            chart.draw_series(self.violins.iter().enumerate().filter_map(|(l, row)| {
                row.get(g)
                    .and_then(|v| v.as_ref())
                    .filter(|v| v.ys.len() > 1)
                    .map(|v| Polygon::new(v.outline(centre(l), half), colour.mix(0.55).filled()))
            }))?;
            chart.draw_series(polys)?;
            // Interquartile bar and median dot.
            chart.draw_series(self.violins.iter().enumerate().filter_map(|(l, row)| {
                row.get(g).and_then(|v| v.as_ref()).map(|v| {
                    PathElement::new(
                        vec![(centre(l), v.quartiles[0]), (centre(l), v.quartiles[2])],
                        BLACK.stroke_width(4),
                    )
                })
            }))?;
            chart.draw_series(self.violins.iter().enumerate().filter_map(|(l, row)| {
                row.get(g)
                    .and_then(|v| v.as_ref())
                    .map(|v| Circle::new((centre(l), v.quartiles[1]), 3, WHITE.filled()))
            }))?;
        }
        Ok(())
    }
}

/// The violin figure of the run (skipped when no agent has two episodes).
pub(crate) fn build(
    run: &RunData,
    _opts: &ReportOptions,
    dir: &Path,
) -> Result<Vec<Outcome>, ReportError> {
    let name = "hausdorff_violins";
    let mut violins = Vec::new();
    let mut any = false;
    for &k in &run.levels {
        let mut row = Vec::new();
        for g in 0..run.groups.len() {
            let values: Vec<f64> = run
                .condition(g, k)
                .map(|c| {
                    c.agents
                        .iter()
                        .flat_map(|&i| run.agents[i].hausdorff.iter().flatten())
                        .map(|&h| f64::from(h))
                        .collect()
                })
                .unwrap_or_default();
            let v = Violin::of(&values);
            any |= v.is_some();
            row.push(v);
        }
        violins.push(row);
    }
    if !any {
        return Ok(vec![skipped(
            name,
            "no agent has two episodes, so there are no consecutive-episode distances",
        )]);
    }
    let plot = ViolinPlot {
        title: "Hausdorff distance between consecutive episodes' trajectories".into(),
        y_desc: "Hausdorff distance (tiles)".into(),
        levels: run.levels.iter().map(|&k| volatility_label(k)).collect(),
        groups: run
            .groups
            .iter()
            .enumerate()
            .map(|(g, x)| (x.label.clone(), group_colour(run, g)))
            .collect(),
        violins,
    };
    let caption = format!(
        "Symmetric Hausdorff distance (Euclidean, in tiles) between the trajectories of each \
         agent's episodes e-1 and e, pooled over seeds and episodes 1..{}. Violins are Gaussian \
         kernel density estimates (Silverman bandwidth) cut at the data range; black bar: \
         interquartile range, white dot: median. Low distances: the agent repeats itself \
         (preference satisfaction); high: it explores.",
        run.episodes().saturating_sub(1)
    );
    Ok(vec![Outcome::Drawn(render(
        &plot,
        dir,
        name,
        &plot.title,
        caption,
    )?)])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn silverman_matches_the_formula() {
        let xs: Vec<f64> = (0..10).map(f64::from).collect();
        // s = sqrt(110/12) = 3.0277; IQR = 6.75 - 2.25 = 4.5, /1.34 = 3.358; min = s.
        let s = (110.0f64 / 12.0).sqrt();
        let h = 0.9 * s * 10f64.powf(-0.2);
        assert!((silverman_bandwidth(&xs) - h).abs() < 1e-12);
        assert!(silverman_bandwidth(&[2.0, 2.0, 2.0]) > 0.0);
    }

    #[test]
    fn kde_integrates_to_one_and_is_symmetric() {
        let xs = [-1.0, 0.0, 0.0, 1.0];
        let h = 0.5;
        let grid: Vec<f64> = (0..4001).map(|i| -10.0 + i as f64 * 0.005).collect();
        let f = gaussian_kde(&xs, h, &grid);
        let integral: f64 = f.iter().sum::<f64>() * 0.005;
        assert!((integral - 1.0).abs() < 1e-6, "{integral}");
        let n = f.len();
        for i in 0..n / 2 {
            assert!((f[i] - f[n - 1 - i]).abs() < 1e-12);
        }
        // Peak at the mode 0 (index 2000).
        let peak = f.iter().copied().fold(0.0, f64::max);
        assert_eq!(f[2000], peak);
    }

    #[test]
    fn violins_span_the_data_and_are_normalised() {
        let v = Violin::of(&[1.0, 2.0, 2.0, 3.0, 8.0]).unwrap();
        assert_eq!(v.ys[0], 1.0);
        assert_eq!(*v.ys.last().unwrap(), 8.0);
        assert!(v.widths.iter().all(|w| (0.0..=1.0).contains(w)));
        assert!(v.widths.contains(&1.0));
        assert_eq!(v.quartiles, [2.0, 2.0, 3.0]);
        let flat = Violin::of(&[4.0, 4.0]).unwrap();
        assert_eq!(flat.ys, vec![4.0]);
        assert!(Violin::of(&[]).is_none());
        assert!(Violin::of(&[f64::NAN]).is_none());
        let outline = v.outline(5.0, 0.5);
        assert_eq!(outline.len(), 2 * v.ys.len());
        assert!(outline.iter().all(|&(x, _)| (4.5..=5.5).contains(&x)));
    }
}
