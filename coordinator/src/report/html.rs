//! `index.html`: one self-contained page (inline style, no scripts, relative links only) showing
//! every figure, the list of figures that do not apply, the per-condition table and the column
//! documentation of both CSV files.

use std::fmt::Write as _;
use std::path::Path;

use super::load::RunData;
use super::tables::{
    CONDITIONS_COLUMNS, CONDITIONS_CSV, ConditionRow, EPISODES_COLUMNS, EPISODES_CSV,
};
use super::{FigureFiles, SkippedFigure};

/// File name of the page.
pub const INDEX_HTML: &str = "index.html";

/// Escapes `&`, `<`, `>`, `"` and `'` for HTML text and attribute values.
pub(crate) fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// The file name of `path` (figures live next to the page, so this is the relative link).
fn link(path: &Path) -> String {
    escape(
        &path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
    )
}

const STYLE: &str = "body{font-family:DejaVu Sans,Helvetica,Arial,sans-serif;margin:2em auto;\
max-width:1400px;padding:0 1em;color:#222}h1{margin-bottom:.2em}img{max-width:100%;\
border:1px solid #ddd}figure{margin:2em 0}figcaption{max-width:1100px;color:#444}\
table{border-collapse:collapse;font-size:.85em}td,th{border:1px solid #ccc;padding:.25em .5em;\
text-align:right}th{background:#f3f3f3}td:first-child{text-align:left}dl.columns dt{font-weight:bold;\
margin-top:.4em}dl.columns dd{margin-left:1.5em}.meta td{text-align:left}";

/// The page.
pub(crate) fn index_html(
    run: &RunData,
    figures: &[FigureFiles],
    skipped: &[SkippedFigure],
    rows: &[ConditionRow],
) -> String {
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n\
         <title>Pepper report: {name}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n\
         <h1>Pepper report: {name}</h1>\n",
        name = escape(&run.cfg.name)
    );
    write_meta(&mut h, run);
    write_contents(&mut h, figures);
    write_figures(&mut h, figures);
    write_skipped(&mut h, skipped);
    write_conditions(&mut h, rows);
    write_columns(&mut h);
    h.push_str("</body>\n</html>\n");
    h
}

/// The table of the run's facts: directory, environment, objectives, volatility, agents,
/// episodes, seed and config hash.
fn write_meta(h: &mut String, run: &RunData) {
    let cfg = &run.cfg;
    let levels: Vec<String> = run
        .levels
        .iter()
        .map(|&k| super::load::volatility_label(k))
        .collect();
    let groups: Vec<&str> = run.groups.iter().map(|g| g.label.as_str()).collect();
    let meta = [
        ("run directory", run.dir.display().to_string()),
        ("environment", run.env_kind.to_string()),
        ("objectives", groups.join("; ")),
        ("volatility", levels.join(", ")),
        (
            "agents",
            format!(
                "{} ({} conditions x {} seeds)",
                run.agents.len(),
                run.conditions.len(),
                cfg.sweep.seeds
            ),
        ),
        (
            "episodes x steps",
            format!("{} x {}", run.episodes(), cfg.agent.steps),
        ),
        ("run seed", cfg.seed.to_string()),
        ("config hash", cfg.hash8()),
    ];
    h.push_str("<table class=\"meta\">\n");
    for (k, v) in meta {
        let _ = writeln!(h, "<tr><th>{}</th><td>{}</td></tr>", escape(k), escape(&v));
    }
    h.push_str("</table>\n");
}

/// The list of contents: every figure, then the page's other sections.
fn write_contents(h: &mut String, figures: &[FigureFiles]) {
    h.push_str("<h2>Contents</h2>\n<ul>\n");
    for f in figures {
        let _ = writeln!(
            h,
            "<li><a href=\"#{}\">{}</a></li>",
            escape(&f.name),
            escape(&f.title)
        );
    }
    h.push_str(
        "<li><a href=\"#skipped\">Figures that do not apply</a></li>\n\
         <li><a href=\"#conditions\">Conditions</a></li>\n\
         <li><a href=\"#columns\">About the tables</a></li>\n</ul>\n",
    );
}

/// Every figure: title, PNG linking to the SVG, caption and links to both files.
fn write_figures(h: &mut String, figures: &[FigureFiles]) {
    h.push_str("<h2>Figures</h2>\n");
    for f in figures {
        let _ = write!(
            h,
            "<figure id=\"{id}\">\n<h3>{title}</h3>\n<a href=\"{svg}\"><img src=\"{png}\" \
             alt=\"{title}\"></a>\n<figcaption>{caption} <a href=\"{png}\">PNG</a> \
             <a href=\"{svg}\">SVG</a></figcaption>\n</figure>\n",
            id = escape(&f.name),
            title = escape(&f.title),
            svg = link(&f.svg),
            png = link(&f.png),
            caption = escape(&f.caption),
        );
    }
}

/// The figures that do not apply, each with its reason.
fn write_skipped(h: &mut String, skipped: &[SkippedFigure]) {
    h.push_str("<h2 id=\"skipped\">Figures that do not apply</h2>\n");
    if skipped.is_empty() {
        h.push_str("<p>None: every figure applies to this run.</p>\n");
    } else {
        h.push_str("<ul>\n");
        for s in skipped {
            let _ = writeln!(
                h,
                "<li><code>{}</code>: {}</li>",
                escape(&s.name),
                escape(&s.reason)
            );
        }
        h.push_str("</ul>\n");
    }
}

/// The per-condition table.
fn write_conditions(h: &mut String, rows: &[ConditionRow]) {
    let _ = writeln!(
        h,
        "<h2 id=\"conditions\">Conditions</h2>\n<p>From <a href=\"{c}\">{c}</a>; every \
         episode is in <a href=\"{e}\">{e}</a>. Means over seeds with their 95 % interval.</p>",
        c = CONDITIONS_CSV,
        e = EPISODES_CSV
    );
    h.push_str("<table>\n<tr>");
    for (name, _) in CONDITIONS_COLUMNS {
        let _ = write!(h, "<th>{}</th>", escape(name));
    }
    h.push_str("</tr>\n");
    for r in rows {
        h.push_str("<tr>");
        for (i, cell) in r.cells.iter().enumerate() {
            // Metric columns (from the 7th on) show 4 decimals; the CSV keeps full precision.
            let shown = match cell.parse::<f64>() {
                Ok(v) if i >= 6 => format!("{v:.4}"),
                _ => cell.clone(),
            };
            let _ = write!(h, "<td>{}</td>", escape(&shown));
        }
        h.push_str("</tr>\n");
    }
    h.push_str("</table>\n");
}

/// The column documentation of both CSV files.
fn write_columns(h: &mut String) {
    let _ = write!(
        h,
        "<h2 id=\"columns\">About the tables</h2>\n<p>Both tables are comma-separated with one \
         header line and RFC 4180 quoting; numbers are written in full precision; an empty \
         cell is a value that does not exist (e.g. the Hausdorff distance of episode 0).</p>\n\
         <h3><a href=\"{e}\">{e}</a>: one row per agent and episode</h3>\n{ecols}\
         <h3><a href=\"{c}\">{c}</a>: one row per condition</h3>\n<p>Each seed contributes one \
         value per metric; columns give the mean over seeds and the two-sided 95 % Student-t \
         interval of the mean (equal bounds with one seed).</p>\n{ccols}",
        e = EPISODES_CSV,
        c = CONDITIONS_CSV,
        ecols = columns_html(EPISODES_COLUMNS),
        ccols = columns_html(CONDITIONS_COLUMNS),
    );
}

/// The column documentation as an HTML definition list (for the report's README section).
pub(crate) fn columns_html(columns: &[(&str, &str)]) -> String {
    let mut out = String::from("<dl class=\"columns\">\n");
    for (name, meaning) in columns {
        let _ = writeln!(
            out,
            "<dt><code>{}</code></dt><dd>{}</dd>",
            escape(name),
            escape(meaning)
        );
    }
    out.push_str("</dl>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escapes_markup() {
        assert_eq!(
            escape("a<b & \"c\" 'd'>"),
            "a&lt;b &amp; &quot;c&quot; &#39;d&#39;&gt;"
        );
    }
}
