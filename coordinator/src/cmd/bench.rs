//! `pepper bench`: runs the workloads of [`crate::bench`] `--reps` times, prints the table of
//! medians, spreads and targets, and writes the JSON.

use std::path::{Path, PathBuf};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};

use crate::bench::peer::Peer;
use crate::bench::{
    BenchReport, Ctx, MachineInfo, PeerStatus, Rep, Workload, cpu_jiffies, cpu_model, loadavg,
    steal_percent, summarise, table, targets, w1, w2, w3, w4, w5,
};

/// Arguments of `pepper bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Workloads to run (repeatable; default: all).
    #[arg(long = "workload", value_enum, ignore_case = true)]
    pub workloads: Vec<Workload>,
    /// Repetitions of each workload (the table shows the median and min..max over them).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Also write every sample, summary and target as JSON to this file.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Smaller workloads (fewer decisions, round trips and episodes) for a fast check.
    #[arg(long)]
    pub quick: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Keep the W4 run directories (traces for `pepper trace`) in DIR, which must not exist;
    /// default: a temporary directory removed at the end.
    #[arg(long, value_name = "DIR")]
    pub keep: Option<PathBuf>,
    /// W1's "chosen dims" from this FrozenLake 16x16 config's `[model]` (with its `extends`),
    /// timed beside the paper dims; default: the shipped 16x16 configs' model.
    #[arg(long, value_name = "CONFIG")]
    pub w1_model: Option<PathBuf>,
}

/// The model W1 times beside the paper dims: `path`'s `[model]` (a FrozenLake config of
/// the 16x16 lake, the planes W1 plans on), or the shipped 16x16 configs' model.
pub fn w1_chosen_model(path: Option<&Path>) -> anyhow::Result<pepper_shared::model::ModelConfig> {
    let Some(path) = path else {
        return Ok(crate::bench::planner::chosen_frozen_lake_model());
    };
    let inputs = crate::training::load_inputs(path)?;
    let env = &inputs.env;
    if env.kind != pepper_shared::env::EnvKind::FrozenLake || env.frozen_lake.size != 16 {
        anyhow::bail!(
            "--w1-model {}: env is {} of size {}; allowed: a frozen_lake config with \
             env.frozen_lake.size = 16 (W1 plans on the 16x16 lake)",
            path.display(),
            env.kind,
            env.frozen_lake.size
        );
    }
    Ok(inputs.model)
}

/// `pepper bench`: runs the workloads, prints the table and the targets, writes the JSON.
pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    if args.reps == 0 || args.reps > 1000 {
        anyhow::bail!("--reps {}: allowed 1 to 1000", args.reps);
    }
    let mut workloads = if args.workloads.is_empty() {
        Workload::ALL.to_vec()
    } else {
        args.workloads.clone()
    };
    workloads.sort();
    workloads.dedup();
    let chosen = w1_chosen_model(args.w1_model.as_deref())?;
    let work = WorkDir::create(args.keep.as_deref())?;
    let peer = peer_status(&workloads);
    if let Some(line) = peer.line() {
        println!("{line}");
    }
    let peer_ref = match &peer {
        PeerStatus::Ran(p) => Some(p),
        _ => None,
    };
    let load_start = loadavg();
    let jiffies_start = cpu_jiffies();
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new((workloads.len() * args.reps) as u64)
    };
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:32} {pos}/{len}  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut samples = Vec::new();
    for &w in &workloads {
        for rep in 0..args.reps {
            bar.set_message(format!("{w:?} rep {}/{}", rep + 1, args.reps));
            tracing::info!(workload = ?w, rep, "bench workload start");
            let mut r = Rep {
                workload: w,
                rep,
                out: &mut samples,
            };
            let ctx = Ctx {
                quick: args.quick,
                rep,
                work: &work.path,
                bar: &bar,
                peer: peer_ref,
                chosen: &chosen,
            };
            match w {
                Workload::W1 => w1(&ctx, &mut r),
                Workload::W2 => w2(&ctx, &mut r),
                Workload::W3 => w3(&ctx, &mut r),
                Workload::W4 => w4(&ctx, &mut r),
                Workload::W5 => w5(&ctx, &mut r),
            }
            .with_context(|| format!("workload {w:?}"))?;
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let summaries = summarise(&samples);
    let targets = targets(&summaries);
    let report = BenchReport {
        machine: MachineInfo {
            cpu: cpu_model(),
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            load_start,
            load_end: loadavg(),
            simd: pepper_shared::infer::simd::instruction_set().into(),
            steal_percent: steal_percent(jiffies_start, cpu_jiffies()),
        },
        peer,
        reps: args.reps,
        quick: args.quick,
        samples,
        summaries,
        targets,
    };
    print!("{}", table(&report));
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report).context("encoding the report")?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
        println!("json: {}", path.display());
    }
    Ok(())
}

/// Whether the PyTorch peer runs: only W1 and W5 have one, and only when
/// `PEPPER_TORCH_PYTHON` (default `python3`) imports torch.
fn peer_status(workloads: &[Workload]) -> PeerStatus {
    if !workloads
        .iter()
        .any(|w| matches!(w, Workload::W1 | Workload::W5))
    {
        return PeerStatus::NotNeeded;
    }
    match Peer::from_env() {
        Ok(p) => PeerStatus::Ran(p),
        Err(e) => PeerStatus::Skipped(format!(
            "{e} (set {} to a Python with torch to run it)",
            crate::bench::peer::PYTHON_VAR
        )),
    }
}

/// The scratch directory of this run: a temporary one removed at the end, or a kept one.
struct WorkDir {
    path: PathBuf,
    keep: bool,
}

impl WorkDir {
    fn create(keep: Option<&Path>) -> anyhow::Result<Self> {
        let (path, kept) = match keep {
            Some(p) => {
                if p.exists() {
                    anyhow::bail!("--keep {}: already exists", p.display());
                }
                (p.to_path_buf(), true)
            }
            None => (
                std::env::temp_dir().join(format!("pepper-bench-{}", std::process::id())),
                false,
            ),
        };
        if !kept && path.exists() {
            std::fs::remove_dir_all(&path)
                .with_context(|| format!("clearing {}", path.display()))?;
        }
        std::fs::create_dir_all(&path).with_context(|| format!("creating {}", path.display()))?;
        Ok(Self { path, keep: kept })
    }
}

impl Drop for WorkDir {
    fn drop(&mut self) {
        if !self.keep {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../configs")
            .join(name)
    }

    #[test]
    fn w1_times_the_shipped_model_or_a_16x16_configs() {
        let shipped = crate::bench::planner::chosen_frozen_lake_model();
        assert_eq!(w1_chosen_model(None).unwrap(), shipped);
        let paper = w1_chosen_model(Some(&config("frozenlake-paper-dims.toml"))).unwrap();
        assert_eq!(paper.latent_vars, 50);
        assert_ne!(paper, shipped);
        // The quickstart's lake is 8x8: W1 plans on 16x16 planes.
        let err = w1_chosen_model(Some(&config("quickstart.toml"))).unwrap_err();
        assert!(
            err.to_string().contains("env.frozen_lake.size = 16"),
            "{err}"
        );
        let err = w1_chosen_model(Some(&config("tileworld.toml"))).unwrap_err();
        assert!(err.to_string().contains("tile_world"), "{err}");
    }
}
