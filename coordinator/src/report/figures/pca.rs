//! Figure 8: latent PCA scatter (paper Figure 2D-E): posterior latent samples
//! `s ~ q(s_t | h_t, o_t)`, one-hot encoded (`[V * K]`, index `v * K + s_v`), projected onto
//! their first two principal components (`pepper_shared::metrics::pca2`, fitted once on the
//! pooled points of all agents), one panel per objective, dots coloured by the tile category the
//! agent observed at that step, black circles the k-means centroids (`metrics::kmeans`) of each
//! panel's points.
//!
//! The points are a deterministic, evenly strided subsample of all recorded steps (agents in id
//! order, then episodes, then steps), at most [`ReportOptions::pca_max_points`] of them.
//!
//! `latent_clusters` (the graphics beside paper Figure 2D-E): every recorded step of a panel's
//! agents projected and given its nearest centroid; for each cluster, the representative
//! episode (the agent x episode with the most of the cluster's steps; ties to the lowest agent,
//! then episode) drawn on its agent's map, visited tiles marked, the title
//! holding its reward profile (steps on each tile category).

use std::path::Path;

use pepper_shared::env::EnvKind;
use pepper_shared::metrics;
use pepper_shared::rng::{self, Purpose};
use plotters::coord::Shift;
use plotters::prelude::*;

use super::trajectories::{TrajPanel, TrajPlot, TrajRow, map_view, tile_legend};
use super::{
    FONT, LegendEntry, Mark, Outcome, Plot, PlotFail, legend_height, legend_strip, padded, render,
    skipped, tick,
};
use crate::report::load::RunData;
use crate::report::{ReportError, ReportOptions};

/// One panel of projected points.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PcaPanel {
    /// Panel title.
    pub title: String,
    /// `(pc1, pc2, observed category)`.
    pub points: Vec<(f64, f64, usize)>,
    /// k-means centroids.
    pub centroids: Vec<(f64, f64)>,
}

/// The scatter figure.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PcaPlot {
    /// Figure title.
    pub title: String,
    /// Axis descriptions (with the explained variance).
    pub axes: [String; 2],
    /// Category names and colours, indexed by category.
    pub categories: Vec<(String, RGBColor)>,
    /// The panels.
    pub panels: Vec<PcaPanel>,
}

impl PcaPlot {
    fn grid(&self) -> (usize, usize) {
        let n = self.panels.len().max(1);
        let cols = n.min(3);
        (n.div_ceil(cols), cols)
    }

    fn legend(&self) -> Vec<LegendEntry> {
        let mut out: Vec<LegendEntry> = self
            .categories
            .iter()
            .map(|(n, c)| LegendEntry::new(n.clone(), *c, Mark::Dot))
            .collect();
        out.push(LegendEntry::new("k-means centroid", BLACK, Mark::Ring));
        out
    }

    fn ranges(&self) -> ((f64, f64), (f64, f64)) {
        let pts = || self.panels.iter().flat_map(|p| &p.points);
        let fold = |f: fn(&(f64, f64, usize)) -> f64| {
            let lo = pts().map(f).fold(f64::INFINITY, f64::min);
            let hi = pts().map(f).fold(f64::NEG_INFINITY, f64::max);
            padded(lo, hi, 0.06)
        };
        (fold(|p| p.0), fold(|p| p.1))
    }
}

impl Plot for PcaPlot {
    fn size(&self) -> (u32, u32) {
        let (rows, cols) = self.grid();
        let w = (520 * cols as u32).max(640);
        (w, 60 + 460 * rows as u32 + legend_height(&self.legend(), w))
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotFail> {
        let area = root.titled(&self.title, (FONT, 22))?;
        let legend = self.legend();
        let (w, h) = area.dim_in_pixel();
        let (plots, strip) = area.split_vertically(h.saturating_sub(legend_height(&legend, w)));
        legend_strip(&strip, &legend)?;
        let ((x0, x1), (y0, y1)) = self.ranges();
        let cells = plots.split_evenly(self.grid());
        for (panel, cell) in self.panels.iter().zip(&cells) {
            let mut chart = ChartBuilder::on(cell)
                .caption(&panel.title, (FONT, 17))
                .margin(10)
                .x_label_area_size(44)
                .y_label_area_size(60)
                .build_cartesian_2d(x0..x1, y0..y1)?;
            chart
                .configure_mesh()
                .x_desc(self.axes[0].as_str())
                .y_desc(self.axes[1].as_str())
                .x_label_formatter(&tick)
                .y_label_formatter(&tick)
                .max_light_lines(0)
                .label_style((FONT, 12))
                .axis_desc_style((FONT, 13))
                .draw()?;
            let fallback = RGBColor(128, 128, 128);
            chart.draw_series(panel.points.iter().map(|p| {
                let colour = self.categories.get(p.2).map_or(fallback, |c| c.1);
                Circle::new((p.0, p.1), 3, colour.mix(0.6).filled())
            }))?;
            chart.draw_series(
                panel
                    .centroids
                    .iter()
                    .map(|&c| Circle::new(c, 9, BLACK.stroke_width(3))),
            )?;
        }
        Ok(())
    }
}

/// Dot colours of the observed categories (distinct on white).
fn category_colours(kind: EnvKind) -> Vec<(String, RGBColor)> {
    let names = kind.category_names();
    let colours = match kind {
        EnvKind::FrozenLake => vec![
            RGBColor(70, 130, 180),
            RGBColor(28, 44, 84),
            RGBColor(245, 150, 40),
            RGBColor(50, 170, 70),
        ],
        EnvKind::TileWorld => vec![
            RGBColor(190, 160, 100),
            RGBColor(215, 48, 48),
            RGBColor(51, 170, 77),
        ],
    };
    names
        .iter()
        .zip(colours)
        .map(|(n, c)| (format!("on {}", n.replace('_', "-")), c))
        .collect()
}

/// Indices `0, s, 2s, ...` below `total` with `s = ceil(total / max)`: at most `max` of them.
pub(crate) fn strided(total: usize, max: usize) -> impl Iterator<Item = usize> {
    let stride = total.div_ceil(max.max(1)).max(1);
    (0..total).step_by(stride)
}

/// One step chosen for the scatter.
struct Point {
    group: usize,
    category: usize,
    sample: Vec<u16>,
}

/// (agent, episode, step) of one recorded posterior sample.
type StepIndex = (usize, usize, usize);

/// [`StepIndex`] of every recorded posterior sample, with the latent sizes `(V, K)`
/// all of them share; `Err` with the reason to skip the figure when they differ or there are
/// none.
fn recorded_steps(run: &RunData) -> Result<(Vec<StepIndex>, (usize, usize)), &'static str> {
    let mut steps = Vec::new();
    let mut dims = None;
    for (i, a) in run.agents.iter().enumerate() {
        for (e, r) in a.records.iter().enumerate() {
            for t in 0..r.post_samples.len() {
                steps.push((i, e, t));
            }
            if !r.post_samples.is_empty() {
                let d = (a.cfg.model.latent_vars, a.cfg.model.latent_classes);
                if dims.is_some_and(|x| x != d) {
                    return Err("agents have different latent sizes; one PCA cannot hold them");
                }
                dims = Some(d);
            }
        }
    }
    match dims {
        Some(d) => Ok((steps, d)),
        None => Err("the records hold no posterior latent samples"),
    }
}

/// The evenly strided subsample of at most `max` of the recorded `steps`, each with its agent's
/// objective group and observed category.
fn subsample(run: &RunData, steps: &[StepIndex], max: usize) -> Vec<Point> {
    let mut group_of = vec![0; run.agents.len()];
    for c in &run.conditions {
        for &i in &c.agents {
            group_of[i] = c.group;
        }
    }
    strided(steps.len(), max)
        .map(|j| {
            let (i, e, t) = steps[j];
            let r = &run.agents[i].records[e];
            Point {
                group: group_of[i],
                category: usize::from(r.categories[t]),
                sample: r.post_samples[t].clone(),
            }
        })
        .collect()
}

/// The points' samples one-hot encoded, `[n, V*K]` row-major.
fn one_hot(points: &[Point], classes: usize, d: usize) -> Vec<f32> {
    // One-hot rows: x[v * K + s_v] = 1.
    let mut data = vec![0f32; points.len() * d];
    for (row, p) in data.chunks_exact_mut(d).zip(points) {
        for (v, &s) in p.sample.iter().enumerate() {
            row[v * classes + usize::from(s)] = 1.0;
        }
    }
    data
}

/// One panel's clustering: its group and the number of k-means clusters.
struct Clustering {
    group: usize,
    clusters: usize,
}

/// What the cluster figure needs of the PCA: every recorded step, the fitted projection and the
/// number of classes per variable.
struct Fit<'a> {
    steps: &'a [StepIndex],
    pca: &'a metrics::Pca,
    classes: usize,
}

/// One panel per objective group with points: its projected points and the k-means centroids
/// of them (k = `opts.pca_clusters`, at most the panel's points; seeded per group), and the
/// clustering behind each.
fn panels(
    run: &RunData,
    opts: &ReportOptions,
    points: &[Point],
    pca: &metrics::Pca,
    metric: impl Fn(metrics::MetricsError) -> ReportError,
) -> Result<Vec<(PcaPanel, Clustering)>, ReportError> {
    let mut panels = Vec::new();
    for (g, group) in run.groups.iter().enumerate() {
        let members: Vec<usize> = (0..points.len())
            .filter(|&j| points[j].group == g)
            .collect();
        let pts: Vec<(f64, f64, usize)> = members
            .iter()
            .map(|&j| {
                let q = &pca.projected[j];
                (f64::from(q[0]), f64::from(q[1]), points[j].category)
            })
            .collect();
        if pts.is_empty() {
            continue;
        }
        let xy: Vec<[f32; 2]> = pts.iter().map(|p| [p.0 as f32, p.1 as f32]).collect();
        let k = opts.pca_clusters.clamp(1, xy.len());
        let mut stream = rng::stream(run.cfg.seed, g as u64, 0, Purpose::Misc);
        let km = metrics::kmeans(&xy, k, &mut stream, 100).map_err(&metric)?;
        panels.push((
            PcaPanel {
                title: format!("{} ({} points)", group.label, pts.len()),
                points: pts,
                centroids: km
                    .centroids
                    .iter()
                    .map(|c| (f64::from(c[0]), f64::from(c[1])))
                    .collect(),
            },
            Clustering {
                group: g,
                clusters: k,
            },
        ));
    }
    Ok(panels)
}

/// The representative episode of each cluster: `(cluster, steps in it, (agent, episode) with
/// the most of them, how many)`, for the clusters that have steps; `labelled` holds one
/// `(agent, episode, cluster)` per step; ties go to the lowest agent, then episode.
fn representatives(
    labelled: &[(usize, usize, usize)],
    clusters: usize,
) -> Vec<(usize, usize, (usize, usize), usize)> {
    use std::collections::BTreeMap;
    let mut out = Vec::new();
    for cluster in 0..clusters {
        let mut counts: BTreeMap<(usize, usize), usize> = BTreeMap::new();
        let mut total = 0;
        for &(agent, episode, l) in labelled {
            if l == cluster {
                *counts.entry((agent, episode)).or_default() += 1;
                total += 1;
            }
        }
        // The first maximum in (agent, episode) order.
        let best = counts.iter().fold(
            None::<(&(usize, usize), usize)>,
            |best, (key, &n)| match best {
                Some((_, m)) if m >= n => best,
                _ => Some((key, n)),
            },
        );
        if let Some((&key, n)) = best {
            out.push((cluster, total, key, n));
        }
    }
    out
}

/// Every recorded step of `group`'s agents as `(agent, episode, nearest centroid)`: its
/// one-hot sample projected on the PCA without building the one-hot row,
/// `p_k = sum_v c_k[v*K + s_v] - sum_d mean_d c_k[d]`, then the centroid nearest to `(p_0, p_1)`.
fn label_steps(
    run: &RunData,
    fit: &Fit<'_>,
    group_of: &[usize],
    group: usize,
    centroids: &[(f64, f64)],
) -> Vec<(usize, usize, usize)> {
    let offset: [f64; 2] = std::array::from_fn(|k| {
        fit.pca
            .mean
            .iter()
            .zip(&fit.pca.components[k])
            .map(|(&m, &c)| f64::from(m) * f64::from(c))
            .sum()
    });
    let mut out = Vec::new();
    for &(i, e, t) in fit.steps {
        if group_of[i] != group {
            continue;
        }
        let sample = &run.agents[i].records[e].post_samples[t];
        let p: [f64; 2] = std::array::from_fn(|k| {
            let c = &fit.pca.components[k];
            let dot: f64 = sample
                .iter()
                .enumerate()
                .filter_map(|(v, &s)| c.get(v * fit.classes + usize::from(s)))
                .map(|&x| f64::from(x))
                .sum();
            dot - offset[k]
        });
        let nearest = centroids
            .iter()
            .enumerate()
            .min_by(|a, b| {
                let d = |c: &(f64, f64)| (c.0 - p[0]).powi(2) + (c.1 - p[1]).powi(2);
                d(a.1).total_cmp(&d(b.1))
            })
            .map_or(0, |(j, _)| j);
        out.push((i, e, nearest));
    }
    out
}

/// Steps on each tile category of one episode, e.g. `frozen 41, hole 1`.
fn reward_profile(kind: EnvKind, categories: &[u8]) -> String {
    let names = kind.category_names();
    let mut counts = vec![0usize; names.len()];
    for &c in categories {
        if let Some(n) = counts.get_mut(usize::from(c)) {
            *n += 1;
        }
    }
    names
        .iter()
        .zip(&counts)
        .filter(|(_, n)| **n > 0)
        .map(|(name, n)| format!("{} {n}", name.replace('_', "-")))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The `latent_clusters` figure: one row per panel, one map per cluster's representative
/// episode.
fn clusters_figure(
    run: &RunData,
    fit: &Fit<'_>,
    panels_of: &[(PcaPanel, Clustering)],
    dir: &Path,
) -> Result<Outcome, ReportError> {
    let name = "latent_clusters";
    let mut group_of = vec![0; run.agents.len()];
    for cond in &run.conditions {
        for &i in &cond.agents {
            group_of[i] = cond.group;
        }
    }
    let mut rows = Vec::new();
    for (panel, c) in panels_of {
        let labelled = label_steps(run, fit, &group_of, c.group, &panel.centroids);
        let mut panels = Vec::new();
        for (cluster, total, (agent, episode), n) in representatives(&labelled, c.clusters) {
            let a = &run.agents[agent];
            let r = &a.records[episode];
            let (map, _) = map_view(a, run.cfg.seed);
            panels.push(TrajPanel {
                title: format!(
                    "{} cluster {} ({total} steps): agent {}, episode {episode} ({n})\n{}",
                    run.groups[c.group].label,
                    cluster + 1,
                    a.spec.id,
                    reward_profile(run.env_kind, &r.categories)
                ),
                points: r
                    .trajectory
                    .iter()
                    .map(|p| (f64::from(p[0]), f64::from(p[1])))
                    .collect(),
                map: Some(map),
            });
        }
        if let Some(first) = panels.first().and_then(|p| p.map.clone()) {
            rows.push(TrajRow { map: first, panels });
        }
    }
    if rows.is_empty() {
        return Ok(skipped(name, "no cluster holds a point"));
    }
    let plot = TrajPlot {
        title: "A representative episode of each latent cluster".into(),
        rows,
        tiles: tile_legend(run.env_kind),
    };
    let caption = "For each objective's k-means clusters of the latent PCA (latent_pca), every \
                   recorded step of the objective's agents projected and given its nearest \
                   centroid, and the episode with the most of the cluster's steps, on the map \
                   its agent starts \
                   that episode on (volatile conditions replace it during the episode). Orange \
                   circle: start; blue triangles: visited tiles along the pink path; green \
                   cross: final position. The title's second line is the episode's reward \
                   profile: steps on each tile category."
        .to_string();
    Ok(Outcome::Drawn(render(
        &plot,
        dir,
        name,
        &plot.title,
        caption,
    )?))
}

/// The PCA figure (skipped when the records hold no posterior samples).
pub(crate) fn build(
    run: &RunData,
    opts: &ReportOptions,
    dir: &Path,
) -> Result<Vec<Outcome>, ReportError> {
    let name = "latent_pca";
    let (steps, (vars, classes)) = match recorded_steps(run) {
        Ok(found) => found,
        Err(reason) => return Ok(vec![skipped(name, reason)]),
    };
    let points = subsample(run, &steps, opts.pca_max_points);
    let n = points.len();
    let d = vars * classes;
    if n < 2 || d < 2 {
        return Ok(vec![skipped(
            name,
            format!("{n} latent points of dimension {d} are too few for a PCA"),
        )]);
    }
    let data = one_hot(&points, classes, d);
    let metric = |source| ReportError::Metrics {
        what: name.to_string(),
        source,
    };
    let pca = metrics::pca2(&data, n, d).map_err(metric)?;
    let panels_of = panels(run, opts, &points, &pca, metric)?;
    let panels: Vec<PcaPanel> = panels_of.iter().map(|(p, _)| p.clone()).collect();
    let share = |i: usize| {
        if pca.total_variance > 0.0 {
            100.0 * f64::from(pca.explained_variance[i]) / f64::from(pca.total_variance)
        } else {
            0.0
        }
    };
    let plot = PcaPlot {
        title: "Posterior latent states on their first two principal components".into(),
        axes: [
            format!("PC 1 ({:.1} % of variance)", share(0)),
            format!("PC 2 ({:.1} % of variance)", share(1)),
        ],
        categories: category_colours(run.env_kind),
        panels,
    };
    let caption = format!(
        "Posterior samples s ~ q(s_t | h_t, o_t) of {n} steps (an even subsample of {} recorded \
         steps), one-hot encoded over {vars} latent variables x {classes} classes ({d} \
         dimensions) and projected on the first two principal components of the pooled points. \
         Colour: the tile category the agent observed at that step; black circles: k-means \
         centroids (k = {}) of each panel's points.",
        steps.len(),
        opts.pca_clusters
    );
    let scatter = Outcome::Drawn(render(&plot, dir, name, &plot.title, caption)?);
    Ok(vec![
        scatter,
        clusters_figure(
            run,
            &Fit {
                steps: &steps,
                pca: &pca,
                classes,
            },
            &panels_of,
            dir,
        )?,
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strided_subsample_is_bounded_and_even() {
        assert_eq!(strided(10, 4).collect::<Vec<_>>(), vec![0, 3, 6, 9]);
        assert_eq!(strided(3, 10).collect::<Vec<_>>(), vec![0, 1, 2]);
        assert_eq!(strided(0, 10).count(), 0);
        for total in [1, 7, 100, 1001] {
            assert!(strided(total, 50).count() <= 50);
        }
    }

    #[test]
    fn each_cluster_is_represented_by_its_most_frequent_episode() {
        // (agent, episode, cluster) per step.
        let steps = [(0, 0, 0), (0, 1, 0), (0, 1, 0), (1, 0, 1), (1, 0, 1)];
        // Cluster 0: (0, 1) twice beats (0, 0) once; cluster 1: (1, 0); cluster 2 is empty.
        assert_eq!(
            representatives(&steps, 3),
            vec![(0, 3, (0, 1), 2), (1, 2, (1, 0), 2)]
        );
        // A tie goes to the lowest agent, then episode.
        let tie = [(1, 0, 0), (0, 2, 0), (0, 1, 0), (1, 0, 0), (0, 2, 0)];
        assert_eq!(representatives(&tie, 1), vec![(0, 5, (0, 2), 2)]);
    }

    #[test]
    fn a_reward_profile_counts_the_steps_on_each_category() {
        let names = EnvKind::FrozenLake.category_names();
        let text = reward_profile(EnvKind::FrozenLake, &[0, 0, 2, 0]);
        assert_eq!(
            text,
            format!("{} 3, {} 1", names[0], names[2].replace('_', "-"))
        );
        assert_eq!(reward_profile(EnvKind::FrozenLake, &[]), "");
    }

    #[test]
    fn every_category_has_a_colour() {
        for kind in [EnvKind::FrozenLake, EnvKind::TileWorld] {
            assert_eq!(category_colours(kind).len(), kind.category_names().len());
        }
    }
}
