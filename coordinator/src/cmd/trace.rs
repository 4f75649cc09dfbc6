//! `pepper trace`: the per-process table of a run's traces and the Chrome trace-event export
//! (read and summarised by [`crate::trace`]).

use std::path::PathBuf;

use crate::trace::{Report, load, resolve_run_dir, write_chrome};

/// Arguments of `pepper trace`.
#[derive(Debug, Clone, clap::Args)]
pub struct TraceArgs {
    /// The run directory (`runs/<id>`), or a run id under `runs/`.
    pub run: PathBuf,
    /// Also write the trace as Chrome trace-event JSON (open it in ui.perfetto.dev).
    #[arg(long, value_name = "FILE")]
    pub chrome: Option<PathBuf>,
}

/// `pepper trace`: prints the table and, with `--chrome`, writes the export.
pub fn run(args: &TraceArgs) -> anyhow::Result<()> {
    let run_dir = resolve_run_dir(&args.run);
    let (trace, restarts) = load(&run_dir)?;
    let report = Report::new(run_dir, &trace, &restarts);
    print!("{report}");
    if let Some(path) = &args.chrome {
        let events = write_chrome(&trace, path)?;
        println!(
            "wrote {events} trace events to {} (open in https://ui.perfetto.dev or chrome://tracing)",
            path.display()
        );
    }
    Ok(())
}
