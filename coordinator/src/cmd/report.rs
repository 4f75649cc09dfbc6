//! `pepper report`: the figures, CSV tables and index.html of a run directory (written by
//! [`crate::report`]).

use std::path::PathBuf;

use crate::report::{ReportOptions, report_with};
use crate::trace::resolve_run_dir;

/// Arguments of `pepper report`.
#[derive(Debug, Clone, clap::Args)]
pub struct ReportArgs {
    /// The run directory (`runs/<run-id>`), or a run id under `runs/`.
    pub run: PathBuf,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// `pepper report`: writes the report and prints the page's path and any skipped figures.
pub fn run(args: &ReportArgs) -> anyhow::Result<()> {
    let dir = resolve_run_dir(&args.run);
    if !dir.is_dir() {
        anyhow::bail!(
            "{}: no such run directory (nor runs/{})",
            args.run.display(),
            args.run.display()
        );
    }
    let opts = ReportOptions {
        progress: !args.quiet,
        ..ReportOptions::default()
    };
    let summary = report_with(&dir, &opts)?;
    for s in &summary.skipped {
        eprintln!("skipped {}: {}", s.name, s.reason);
    }
    println!(
        "{} ({} figures, {} tables)",
        summary.index.display(),
        summary.figures.len(),
        summary.tables.len()
    );
    Ok(())
}
