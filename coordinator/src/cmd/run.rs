//! `pepper run`: train (or reuse) the world model, run every agent of the config's grid
//! (conditions x seeds) on the learner and N actors, summarise, report; and the model of a new
//! run (its snapshot resolved, trained if missing, checked against the config and its quality
//! report).
//!
//! `pepper run` is `pepper sweep` (see [`super::sweep`]) without `--resume` and `--seeds`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::cmd::train::QualityFile;
use anyhow::{Context, bail};
use pepper_learner::quality;
use pepper_learner::train::TrainInputs;
use pepper_shared::config::ExperimentConfig;
use pepper_shared::env::EnvKind;
use pepper_shared::protocol::ModelSnapshot;
use pepper_shared::runtime::ModelKind;

use super::sweep::SweepArgs;
use pepper_actor::model::load_planning_model;
/// Arguments of `pepper run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// The config and overlays.
    #[command(flatten)]
    pub source: crate::cmd::ConfigSource,
    /// Actors (default: `runtime.actors`, else one per core).
    #[arg(long)]
    pub actors: Option<u32>,
    /// Run the learner and actors as threads of this process (in-process transport).
    #[arg(long)]
    pub in_process: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// The training inputs of an experiment config. The model is named after the environment, so
/// experiments that share environment, model and training settings share one snapshot.
pub fn train_inputs(cfg: &ExperimentConfig) -> TrainInputs {
    TrainInputs {
        name: match cfg.env.kind {
            EnvKind::FrozenLake => "frozen-lake".into(),
            EnvKind::TileWorld => "tile-world".into(),
        },
        seed: cfg.seed,
        env: cfg.env.clone(),
        model: cfg.model.clone(),
        train: cfg.train.clone(),
    }
}

/// The snapshot a run uses: `runtime.snapshot` if set, else the one `pepper train` makes for this
/// config (trained now if it does not exist yet).
pub fn ensure_snapshot(cfg: &ExperimentConfig) -> anyhow::Result<PathBuf> {
    match &cfg.runtime.snapshot {
        Some(p) => Ok(p.clone()),
        None => crate::cmd::train::train_or_reuse(&train_inputs(cfg), false),
    }
}

/// What to tell a user whose world model misses the quality targets of its report
/// (`<name>.quality.json` next to `<name>.snapshot`, a [`QualityFile`] written by `pepper
/// train`); `None` when it meets them or there is no readable report (a snapshot from
/// elsewhere).
pub fn quality_warning(snapshot: &Path) -> Option<String> {
    let stem = snapshot.to_str()?.strip_suffix(".snapshot")?;
    let path = quality::with_suffix(Path::new(stem), ".quality.json");
    let file: QualityFile = serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()?;
    let q = &file.quality;
    if q.targets.all {
        return None;
    }
    let s = &q.static_map;
    let mut parts = vec![
        format!(
            "posterior reward accuracy {:.2} (target {})",
            s.posterior_reward_acc,
            quality::TARGET_POSTERIOR_REWARD
        ),
        format!(
            "1-step prior {:.2} (target {})",
            s.prior_1step_reward_acc,
            quality::TARGET_PRIOR_REWARD
        ),
    ];
    if let Some(p) = s.position_acc {
        parts.push(format!(
            "agent position {p:.2} (target {})",
            quality::TARGET_POSITION
        ));
    }
    let hint = if file.inputs.env.kind == EnvKind::FrozenLake {
        " (--model tabular plans with a perfect model)"
    } else {
        ""
    };
    // What the missed targets mean for planning: the posterior (filtering) or the prior
    // (the imagined roll-outs the planner scores).
    let meaning = if !q.targets.position || !q.targets.posterior_reward {
        "the agents' preferences over its latent states may say little about where they are"
    } else {
        "it filters observations well but its imagined roll-outs, which the planner scores, \
         are unreliable"
    };
    Some(format!(
        "world model {}-{} misses its quality targets on held-out static maps: {}; \
         {meaning}{hint}",
        file.name,
        file.hash8,
        parts.join(", ")
    ))
}

/// Reads a snapshot file into a message (version 1: the model is frozen for the whole run).
pub fn read_snapshot(path: &Path) -> anyhow::Result<ModelSnapshot> {
    let bytes =
        std::fs::read(path).with_context(|| format!("reading snapshot {}", path.display()))?;
    Ok(ModelSnapshot::new(1, Arc::<[u8]>::from(bytes)))
}

/// `pepper run`.
pub fn run(args: &RunArgs) -> anyhow::Result<PathBuf> {
    super::sweep::run(&SweepArgs {
        config: Some(args.source.config.clone()),
        set: args.source.set.clone(),
        seeds: None,
        actors: args.actors,
        in_process: args.in_process,
        resume: None,
        quiet: args.quiet,
        model: ModelKind::Snapshot,
        run_id: None,
        shard: None,
        run_dir: None,
        slurm: false,
        slurm_opts: crate::slurm::SlurmOptions::default(),
    })
}

/// The model of a new run: for `snapshot`, the config's snapshot (trained now if missing),
/// checked against the config, as an absolute path; `None` for the tabular model.
pub fn resolve_snapshot(
    cfg: &ExperimentConfig,
    model: ModelKind,
) -> anyhow::Result<Option<PathBuf>> {
    match model {
        ModelKind::Snapshot => {
            let path = ensure_snapshot(cfg)?;
            let snapshot = read_snapshot(&path)?;
            // Refuse a snapshot that does not fit before starting anything.
            load_planning_model(&snapshot, cfg).map_err(|e| {
                anyhow::anyhow!("snapshot {} does not fit this config: {e}", path.display())
            })?;
            if let Some(warning) = quality_warning(&path) {
                tracing::warn!(snapshot = %path.display(), "{warning}");
                eprintln!("warning: {warning}");
            }
            Ok(Some(std::path::absolute(&path).with_context(|| {
                format!("resolving {}", path.display())
            })?))
        }
        ModelKind::Tabular => Ok(None),
    }
}

/// Checks `--actors`.
pub fn check_actors(actors: u32) -> anyhow::Result<u32> {
    if !(1..=64).contains(&actors) {
        bail!("--actors {actors}: allowed 1 to 64");
    }
    Ok(actors)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_model_below_its_quality_targets_is_named_in_a_warning() {
        use pepper_learner::quality::{QualityReport, SettingQuality, Targets};
        let dir = tempfile::tempdir().unwrap();
        let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/train-tiny.toml");
        let mut inputs = crate::cmd::train::load_inputs(&tiny).unwrap();
        let prefix = dir
            .path()
            .join(format!("{}-{}", inputs.name, inputs.hash8()));
        let snap = quality::with_suffix(&prefix, ".snapshot");
        let quality_path = quality::with_suffix(&prefix, ".quality.json");
        let setting = |position: Option<f64>| SettingQuality {
            setting: "static".into(),
            volatility_every: 0,
            episodes: 4,
            steps_per_episode: 10,
            posterior_reward_acc: 0.803,
            prior_1step_reward_acc: 0.799,
            prior_1step_mode_reward_acc: 0.799,
            open_loop_reward_acc: vec![0.8],
            open_loop_final_reward_acc: 0.8,
            image_log_lik: -280.0,
            pixel_acc: 0.9,
            position_acc: position,
            open_loop_position_acc: None,
            kl: 1.0,
            rollouts: 4,
            ..SettingQuality::default()
        };
        let write = |inputs: &TrainInputs, all: bool, position: Option<f64>| {
            let targets = Targets {
                posterior_reward: all,
                prior_1step_reward: all,
                position: all,
                all,
            };
            let report = QualityReport {
                static_map: setting(position),
                volatile: setting(position),
                targets,
                figures: vec![],
            };
            crate::cmd::train::write_quality(&quality_path, inputs, &snap, None, report).unwrap();
        };
        assert_eq!(quality_warning(&snap), None, "no report, no warning");
        write(&inputs, false, Some(0.004));
        let w = quality_warning(&snap).unwrap();
        let name = format!("{}-{}", inputs.name, inputs.hash8());
        assert!(w.contains(&format!("world model {name} misses")), "{w}");
        assert!(
            w.contains("posterior reward accuracy 0.80 (target 0.98)"),
            "{w}"
        );
        assert!(w.contains("1-step prior 0.80 (target 0.95)"), "{w}");
        assert!(w.contains("agent position 0.00 (target 0.95)"), "{w}");
        assert!(w.contains("--model tabular"), "{w}");
        // TileWorld reports have no position, and TileWorld has no perfect model.
        inputs.env.kind = EnvKind::TileWorld;
        write(&inputs, false, None);
        let w = quality_warning(&snap).unwrap();
        assert!(!w.contains("position") && !w.contains("tabular"), "{w}");
        inputs.env.kind = EnvKind::FrozenLake;
        write(&inputs, true, Some(0.99));
        assert_eq!(quality_warning(&snap), None);
        std::fs::write(&quality_path, "{ not json").unwrap();
        assert_eq!(
            quality_warning(&snap),
            None,
            "an unreadable report is no warning"
        );
    }
}
