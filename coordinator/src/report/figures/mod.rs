//! The report's figures, each drawn with plotters once as PNG and once as SVG.
//!
//! Every figure is a plain data struct (prepared from the run, testable without drawing) that
//! implements [`Plot`]; [`render`] draws it on both backends. Colours follow the paper: the EFE
//! agent red, reward preferences blue, state preferences green; volatility levels pink (0 %),
//! blue (25 %), green (50 %), black (75 %) and red (100 %).

mod colours;
mod destinations;
mod heatmap;
mod lines;
mod pca;
mod simplex;
mod trajectories;
mod violin;

use std::ops::Range;
use std::path::Path;

use pepper_shared::efe::Objective;
use plotters::coord::Shift;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use super::load::RunData;
use super::{FigureFiles, ReportError, ReportOptions, SkippedFigure};

/// The font family of every text (resolved through fontconfig; DejaVu Sans on most Linux systems).
pub(crate) const FONT: &str = "sans-serif";

/// What one figure builder made: drawn files, or a figure that does not apply to this run.
#[derive(Debug, Clone)]
pub(crate) enum Outcome {
    /// Both files were written.
    Drawn(FigureFiles),
    /// The figure does not apply (and why).
    Skipped(SkippedFigure),
}

/// A figure builder: prepares one kind of figure from the run and writes its files into `dir`.
pub(crate) type Builder = fn(&RunData, &ReportOptions, &Path) -> Result<Vec<Outcome>, ReportError>;

/// Every kind of figure, in the order the report shows them: (name, builder).
pub(crate) const BUILDERS: &[(&str, Builder)] = &[
    ("concentration", heatmap::build),
    ("hausdorff_violins", violin::build),
    ("entropy", lines::build_entropy),
    ("lml_per_step", lines::build_lml),
    ("trajectories", trajectories::build),
    ("reward_simplex", simplex::build),
    ("colour_shares", colours::build),
    ("latent_pca", pca::build),
    ("destinations", destinations::build),
];

/// A drawing failure, as text (the two backends have different error types).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PlotFail(pub String);

impl<E: std::error::Error + Send + Sync> From<DrawingAreaErrorKind<E>> for PlotFail {
    fn from(e: DrawingAreaErrorKind<E>) -> Self {
        Self(e.to_string())
    }
}

/// A figure that can draw itself on any plotters backend.
pub(crate) trait Plot {
    /// Canvas size in pixels (PNG) or user units (SVG).
    fn size(&self) -> (u32, u32);
    /// Draws the whole figure on `root` (already filled white).
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotFail>;
}

/// Draws `plot` into `dir/<name>.png` and `dir/<name>.svg`.
pub(crate) fn render<P: Plot>(
    plot: &P,
    dir: &Path,
    name: &str,
    title: &str,
    caption: String,
) -> Result<FigureFiles, ReportError> {
    let png = dir.join(format!("{name}.png"));
    let svg = dir.join(format!("{name}.svg"));
    let fail = |backend: &str, e: PlotFail| ReportError::Plot {
        figure: format!("{name}.{backend}"),
        message: e.0,
    };
    let size = plot.size();
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        draw_on(plot, &root).map_err(|e| fail("png", e))?;
    }
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        draw_on(plot, &root).map_err(|e| fail("svg", e))?;
    }
    Ok(FigureFiles {
        name: name.to_string(),
        title: title.to_string(),
        caption,
        png,
        svg,
    })
}

fn draw_on<P: Plot, DB: DrawingBackend>(
    plot: &P,
    root: &DrawingArea<DB, Shift>,
) -> Result<(), PlotFail> {
    root.fill(&WHITE)?;
    plot.draw(root)?;
    root.present()?;
    Ok(())
}

/// A linear `f64` axis whose ticks sit exactly at chosen values (category centres, grid lines),
/// labelled through the chart's label formatter.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Ticks {
    range: Range<f64>,
    keys: Vec<f64>,
}

impl Ticks {
    /// The axis `lo..hi` with ticks at `keys`.
    pub fn new(lo: f64, hi: f64, keys: Vec<f64>) -> Self {
        Self {
            range: lo..hi,
            keys,
        }
    }
}

impl Ranged for Ticks {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        RangedCoordf64::from(self.range.clone()).map(value, limit)
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.keys.clone()
        }
    }

    fn range(&self) -> Range<f64> {
        self.range.clone()
    }
}

/// A skipped figure.
pub(crate) fn skipped(name: &str, reason: impl Into<String>) -> Outcome {
    Outcome::Skipped(SkippedFigure {
        name: name.to_string(),
        reason: reason.into(),
    })
}

/// The paper's colour of an objective: EFE red, reward preferences blue, state preferences green.
pub(crate) fn objective_colour(o: Objective) -> RGBColor {
    match o {
        Objective::Efe => RGBColor(214, 39, 40),
        Objective::Reward => RGBColor(31, 119, 180),
        Objective::State => RGBColor(44, 160, 44),
    }
}

/// The colour of group `g`: its objective's colour when no two groups share an objective, else a
/// palette colour per group.
pub(crate) fn group_colour(run: &RunData, g: usize) -> RGBColor {
    let objective = run.groups[g].objective;
    let shared = run
        .groups
        .iter()
        .filter(|x| x.objective == objective)
        .count()
        > 1;
    if shared {
        let c = Palette99::pick(g).to_rgba();
        RGBColor(c.0, c.1, c.2)
    } else {
        objective_colour(objective)
    }
}

/// The paper's colour of a volatility level (pink, blue, green, black, red for K = never, 40,
/// 20, 10, 1); other levels get palette colours by their index among the run's levels.
pub(crate) fn level_colour(k: u32, index: usize) -> RGBColor {
    match k {
        0 => RGBColor(231, 84, 168),
        40 => RGBColor(31, 119, 180),
        20 => RGBColor(44, 160, 44),
        10 => RGBColor(0, 0, 0),
        1 => RGBColor(214, 39, 40),
        _ => {
            let c = Palette99::pick(index + 3).to_rgba();
            RGBColor(c.0, c.1, c.2)
        }
    }
}

/// How a legend entry is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Mark {
    /// A short line.
    Line,
    /// A filled square.
    Square,
    /// A filled disc.
    Dot,
    /// A hollow circle.
    Ring,
    /// A filled triangle.
    Triangle,
    /// A cross.
    Cross,
}

/// One legend entry.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LegendEntry {
    /// Text.
    pub label: String,
    /// Colour of the mark.
    pub colour: RGBColor,
    /// The mark.
    pub mark: Mark,
}

impl LegendEntry {
    /// An entry.
    pub fn new(label: impl Into<String>, colour: RGBColor, mark: Mark) -> Self {
        Self {
            label: label.into(),
            colour,
            mark,
        }
    }
}

/// Height of one legend line in pixels.
const LEGEND_LINE: u32 = 28;

/// Estimated pixel width of an entry (mark, gap, text at 14 px). An estimate rather than a font
/// measurement, so that the PNG and SVG layouts are the same.
fn entry_width(e: &LegendEntry) -> i32 {
    e.label.chars().count() as i32 * 8 + 50
}

/// The entries of each legend line for a strip `width` pixels wide.
fn legend_lines(entries: &[LegendEntry], width: u32) -> Vec<&[LegendEntry]> {
    let mut lines = Vec::new();
    let mut start = 0;
    let mut used = 0;
    for (i, e) in entries.iter().enumerate() {
        let w = entry_width(e);
        if i > start && used + w > width as i32 - 16 {
            lines.push(&entries[start..i]);
            start = i;
            used = 0;
        }
        used += w;
    }
    if start < entries.len() {
        lines.push(&entries[start..]);
    }
    lines
}

/// Height of the strip [`legend_strip`] needs for `entries` at `width` pixels.
pub(crate) fn legend_height(entries: &[LegendEntry], width: u32) -> u32 {
    LEGEND_LINE * legend_lines(entries, width).len().max(1) as u32 + 8
}

/// Draws a centred legend (wrapped into lines) on its own strip of the figure.
pub(crate) fn legend_strip<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[LegendEntry],
) -> Result<(), PlotFail> {
    use plotters::style::text_anchor::{HPos, Pos, VPos};
    let (w, _) = area.dim_in_pixel();
    let font = TextStyle::from((FONT, 14).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
    for (row, line) in legend_lines(entries, w).iter().enumerate() {
        let total: i32 = line.iter().map(entry_width).sum();
        let mut x = ((w as i32 - total) / 2).max(8);
        let y = 4 + LEGEND_LINE as i32 * row as i32 + LEGEND_LINE as i32 / 2;
        for e in line.iter() {
            let c = e.colour;
            let m = (x + 10, y);
            match e.mark {
                Mark::Line => area.draw(&PathElement::new(
                    vec![(x, y), (x + 22, y)],
                    c.stroke_width(3),
                ))?,
                Mark::Square => area.draw(&Rectangle::new(
                    [(x + 3, y - 7), (x + 17, y + 7)],
                    c.filled(),
                ))?,
                Mark::Dot => area.draw(&Circle::new(m, 6, c.filled()))?,
                Mark::Ring => area.draw(&Circle::new(m, 6, c.stroke_width(2)))?,
                Mark::Triangle => area.draw(&TriangleMarker::new(m, 6, c.filled()))?,
                Mark::Cross => area.draw(&Cross::new(m, 6, c.stroke_width(3)))?,
            }
            area.draw(&Text::new(e.label.clone(), (x + 28, y), font.clone()))?;
            x += entry_width(e);
        }
    }
    Ok(())
}

/// `(lo, hi)` widened by `pad` of its span on both sides; a degenerate range becomes `v +- 1`
/// (or `v +- |v| pad` for large `v`).
pub(crate) fn padded(lo: f64, hi: f64, pad: f64) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    let span = hi - lo;
    if span <= f64::EPSILON * hi.abs().max(1.0) {
        let d = (lo.abs() * pad).max(1.0);
        return (lo - d, hi + d);
    }
    (lo - pad * span, hi + pad * span)
}

/// Up to `n` evenly spread episodes of `0..episodes`, always the first and the last.
pub(crate) fn chosen_episodes(episodes: usize, n: usize) -> Vec<usize> {
    if episodes == 0 || n == 0 {
        return Vec::new();
    }
    if n == 1 || episodes == 1 {
        return vec![episodes - 1];
    }
    let mut out: Vec<usize> = (0..n)
        .map(|i| ((i * (episodes - 1)) as f64 / (n - 1) as f64).round() as usize)
        .collect();
    out.dedup();
    out
}

/// Number formatting for labels: at most `digits` decimals, trailing zeros removed.
pub(crate) fn fmt_num(v: f64, digits: usize) -> String {
    let s = format!("{v:.digits$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    };
    if s == "-0" { "0".to_string() } else { s }
}

/// Tick label of an axis value: up to 3 decimals, no negative zero.
pub(crate) fn tick(v: &f64) -> String {
    fmt_num(*v, 3)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chosen_episodes_spread_and_keep_the_ends() {
        assert_eq!(chosen_episodes(50, 4), vec![0, 16, 33, 49]);
        assert_eq!(chosen_episodes(3, 4), vec![0, 1, 2]);
        assert_eq!(chosen_episodes(1, 4), vec![0]);
        assert_eq!(chosen_episodes(0, 4), Vec::<usize>::new());
    }

    #[test]
    fn padded_ranges_never_collapse() {
        assert_eq!(padded(0.0, 10.0, 0.1), (-1.0, 11.0));
        assert_eq!(padded(3.0, 3.0, 0.1), (2.0, 4.0));
        assert_eq!(padded(f64::NAN, 1.0, 0.1), (0.0, 1.0));
    }

    #[test]
    fn numbers_format_compactly() {
        assert_eq!(fmt_num(2.50, 2), "2.5");
        assert_eq!(fmt_num(3.0, 1), "3");
        assert_eq!(fmt_num(-0.1234, 2), "-0.12");
        assert_eq!(fmt_num(-0.0001, 2), "0");
        assert_eq!(tick(&0.30000000000000004), "0.3");
    }

    #[test]
    fn legends_wrap_into_lines_that_fit() {
        let entries: Vec<LegendEntry> = (0..6)
            .map(|i| LegendEntry::new(format!("entry number {i}"), BLACK, Mark::Line))
            .collect();
        // Each entry is 14 * 8 + 50 = 162 px wide.
        assert_eq!(legend_lines(&entries, 2000).len(), 1);
        let lines = legend_lines(&entries, 520);
        assert_eq!(
            lines.iter().map(|l| l.len()).collect::<Vec<_>>(),
            vec![3, 3]
        );
        assert_eq!(legend_height(&entries, 520), 2 * LEGEND_LINE + 8);
        assert_eq!(legend_lines(&entries[..1], 10).len(), 1);
    }

    #[test]
    fn paper_colours() {
        assert_eq!(objective_colour(Objective::Efe), RGBColor(214, 39, 40));
        assert_eq!(level_colour(10, 0), RGBColor(0, 0, 0));
        assert_ne!(level_colour(7, 0), level_colour(7, 1));
    }
}
