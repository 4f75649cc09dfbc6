//! `pepper train <config>`: train the world model of a config (or reuse its snapshot), then
//! write the quality report and figures next to the snapshot.
//!
//! Files, with `<prefix> = <train.out_dir>/<name>-<hash8>` and `hash8` covering everything that
//! changes the trained weights ([`TrainInputs::hash8`]):
//! - `<prefix>.snapshot`: the checked snapshot bytes (written atomically);
//! - `<prefix>.quality.json`: training summary, loss curve and the quality report;
//! - `<prefix>.recon.png`, `<prefix>.rollout.png`: the figures;
//! - while training, every `train.log_every` updates: `<prefix>.partial.snapshot` (the weights),
//!   `<prefix>.partial.adam` (both optimisers' states) and `<prefix>.partial.json` (update
//!   count, stream positions, loss curve, probes and the sha256 of the other two files, written
//!   last), from which `pepper train --resume` continues to the same final bytes as an
//!   uninterrupted run. They are removed when training ends.

pub mod dist;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use burn::tensor::Device;
use indicatif::{ProgressBar, ProgressStyle};
use pepper_actor::model::load_planning_model;
use pepper_learner::collect::Episode;
use pepper_learner::quality::{self, QualityReport};
use pepper_learner::train::{self, CurvePoint, Losses, Progress, TrainInputs};
use pepper_shared::config::ExperimentConfig;
use pepper_shared::env::EnvKind;
use pepper_shared::model::Snapshot;
use pepper_shared::protocol::ModelSnapshot;
use pepper_shared::rundir::{write_atomic, write_new_atomic};
use pepper_shared::runtime::ModelKind;
use serde::{Deserialize, Serialize};

/// Prints a line above the progress bar, or plainly when the bar is hidden (output is not a
/// terminal), so logs of background runs keep every line.
fn say(bar: &ProgressBar, line: String) {
    if bar.is_hidden() {
        println!("{line}");
    } else {
        bar.println(line);
    }
}

/// Held-out static episodes of the probes at every checkpoint (at most; the final report
/// uses all `train.eval.episodes`).
const PROBE_EPISODES: usize = 20;

/// What `<prefix>.quality.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct QualityFile {
    /// Model name.
    pub name: String,
    /// The config hash in the file names.
    pub hash8: String,
    /// The snapshot file.
    pub snapshot: PathBuf,
    /// Training summary; absent when the report was made for a reused snapshot.
    pub training: Option<TrainingSummary>,
    /// The report.
    pub quality: QualityReport,
    /// Everything the model was trained from.
    pub inputs: TrainInputs,
}

/// How training went.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainingSummary {
    /// Updates done (fewer than `train.steps` when `train.early_stop` stopped it).
    pub steps: u64,
    /// Minibatch B x T.
    pub batch: [usize; 2],
    /// Seconds collecting data.
    pub collect_s: f64,
    /// Seconds training (updates and held-out evaluations).
    pub train_s: f64,
    /// W5: ELBO updates per second at B x T.
    pub updates_per_s: f64,
    /// Stored training steps.
    pub data_steps: usize,
    /// Backend used.
    pub backend: String,
    /// The last point of the loss curve.
    pub last: Option<CurvePoint>,
    /// Loss curve every `train.log_every` updates.
    pub curve: Vec<CurvePoint>,
    /// Static-map quality on a few held-out episodes every `train.log_every` updates.
    pub probes: Vec<(u64, quality::SettingQuality)>,
}

/// Reads the training sections of a config file (its `extends` chain resolved): top-level
/// `name` and `seed` and the `[env]`, `[model]`, `[train]` tables (every other section is
/// ignored).
pub fn load_inputs(path: &Path) -> anyhow::Result<TrainInputs> {
    let tree = pepper_shared::config::read_tree(path)?;
    let toml::Value::Table(table) = tree else {
        anyhow::bail!("{}: a config is a TOML table", path.display());
    };
    let mut keep = toml::Table::new();
    for key in ["name", "seed", "env", "model", "train"] {
        if let Some(v) = table.get(key) {
            keep.insert(key.to_string(), v.clone());
        }
    }
    for (key, default) in [
        ("env", toml::Value::Table(Default::default())),
        ("model", toml::Value::Table(Default::default())),
        ("train", toml::Value::Table(Default::default())),
        ("seed", toml::Value::Integer(0)),
    ] {
        keep.entry(key.to_string()).or_insert(default);
    }
    let inputs: TrainInputs = toml::Value::Table(keep)
        .try_into()
        .with_context(|| format!("reading the training sections of {}", path.display()))?;
    inputs.validate()?;
    Ok(inputs)
}

/// `<out_dir>/<name>-<hash8>`, the prefix of every file of this config.
pub fn prefix(inputs: &TrainInputs) -> PathBuf {
    Path::new(&inputs.train.out_dir).join(format!("{}-{}", inputs.name, inputs.hash8()))
}

/// The snapshot path of this config.
pub fn snapshot_path(inputs: &TrainInputs) -> PathBuf {
    quality::with_suffix(&prefix(inputs), ".snapshot")
}

/// Static-map probes taken at checkpoints: `(update, quality)`.
type Probes = Vec<(u64, quality::SettingQuality)>;

/// What `<prefix>.partial.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct PartialFile {
    /// The config hash in the file names.
    hash8: String,
    /// sha256 of `.partial.snapshot` and of `.partial.adam` as written at this checkpoint.
    snapshot_sha256: String,
    adam_sha256: String,
    /// Length of the world-model optimiser's bytes at the start of `.partial.adam`.
    adam_model_len: usize,
    /// Streams, counters and curve.
    state: train::ResumeState,
    /// Static-map probes so far.
    probes: Vec<(u64, quality::SettingQuality)>,
}

/// The three files of a checkpoint.
struct PartialPaths {
    snapshot: PathBuf,
    adam: PathBuf,
    json: PathBuf,
}

impl PartialPaths {
    fn of(prefix: &Path) -> Self {
        Self {
            snapshot: quality::with_suffix(prefix, ".partial.snapshot"),
            adam: quality::with_suffix(prefix, ".partial.adam"),
            json: quality::with_suffix(prefix, ".partial.json"),
        }
    }

    /// Writes a checkpoint: the weights and optimiser files first, the JSON (with their
    /// hashes) last, each atomically, so a crash in between leaves a checkpoint whose hashes
    /// do not match, which [`PartialPaths::load`] refuses.
    fn write(
        &self,
        hash8: &str,
        snapshot: &[u8],
        (adam_model, adam_ens): (Vec<u8>, Vec<u8>),
        state: train::ResumeState,
        probes: &[(u64, quality::SettingQuality)],
    ) -> anyhow::Result<()> {
        let adam_model_len = adam_model.len();
        let mut adam = adam_model;
        adam.extend_from_slice(&adam_ens);
        Snapshot::write_file(&self.snapshot, snapshot)?;
        write_atomic(&self.adam, &adam)
            .with_context(|| format!("writing {}", self.adam.display()))?;
        let file = PartialFile {
            hash8: hash8.to_string(),
            snapshot_sha256: pepper_shared::digest::sha256_hex(snapshot),
            adam_sha256: pepper_shared::digest::sha256_hex(&adam),
            adam_model_len,
            state,
            probes: probes.to_vec(),
        };
        let text = serde_json::to_string(&file).context("encoding the checkpoint")?;
        write_atomic(&self.json, text.as_bytes())
            .with_context(|| format!("writing {}", self.json.display()))
    }

    /// The checkpoint, `Ok(None)` when there is none, an error when it is unusable.
    fn load(&self, hash8: &str) -> anyhow::Result<Option<(train::Resume, Probes)>> {
        if !self.json.exists() {
            return Ok(None);
        }
        let bad = |what: &str| {
            anyhow::anyhow!(
                "checkpoint {} is unusable ({what}); remove the .partial.* files or train without --resume",
                self.json.display()
            )
        };
        let text = std::fs::read_to_string(&self.json)
            .with_context(|| format!("reading {}", self.json.display()))?;
        let file: PartialFile =
            serde_json::from_str(&text).map_err(|e| bad(&format!("not a checkpoint: {e}")))?;
        if file.hash8 != hash8 {
            return Err(bad("written for another config"));
        }
        let snapshot = std::fs::read(&self.snapshot).map_err(|e| bad(&e.to_string()))?;
        let adam = std::fs::read(&self.adam).map_err(|e| bad(&e.to_string()))?;
        let sha = pepper_shared::digest::sha256_hex;
        if sha(&snapshot) != file.snapshot_sha256 || sha(&adam) != file.adam_sha256 {
            return Err(bad("its files are from different checkpoints"));
        }
        if file.adam_model_len > adam.len() {
            return Err(bad("optimiser state truncated"));
        }
        let (opt_model, opt_ens) = adam.split_at(file.adam_model_len);
        Ok(Some((
            train::Resume {
                snapshot,
                opt_model: opt_model.to_vec(),
                opt_ens: opt_ens.to_vec(),
                state: file.state,
            },
            file.probes,
        )))
    }

    fn remove(&self) {
        for p in [&self.json, &self.adam, &self.snapshot] {
            let _ = std::fs::remove_file(p);
        }
    }
}

/// Trains the world model of `inputs` on Flex unless its snapshot exists (or `force`); returns
/// the snapshot path.
pub fn train_or_reuse(inputs: &TrainInputs, force: bool) -> anyhow::Result<PathBuf> {
    run_on(inputs, force, &Device::flex(), "flex")
}

fn fmt_losses(l: &Losses) -> String {
    format!(
        "loss {:.2} | image {:.2} reward {:.3} kl {:.2} ens {:.4}",
        l.total, -l.image, -l.reward, l.kl, l.ensemble
    )
}

/// Where a training run's data comes from, and who hears of its snapshots.
#[derive(Default)]
pub struct TrainHooks<'a> {
    /// Episodes collected elsewhere (in index order) and the seconds that took; `None`: collect
    /// them here.
    pub data: Option<(Vec<Episode>, f64)>,
    /// Sees the bytes of every snapshot: each checkpoint's (`last = false`, every
    /// `train.log_every` updates) and the final one (`last = true`), with the update count.
    #[allow(clippy::type_complexity)]
    pub on_snapshot: Option<&'a mut dyn FnMut(u64, &[u8], bool) -> anyhow::Result<()>>,
    /// Continue from the config's checkpoint files when they exist.
    pub resume: bool,
    /// Called after every update and between the phases of the training (before the first
    /// update, after the final snapshot, after the quality report): a distributed run's learner
    /// sends its heartbeats from here, rate-limited to their period. It sees no model and no
    /// data, so it cannot change what is trained.
    pub on_beat: Option<&'a mut dyn FnMut()>,
}

/// [`train_or_reuse`] on `device` (`backend` names it in the summary).
pub fn run_on(
    inputs: &TrainInputs,
    force: bool,
    device: &Device,
    backend: &str,
) -> anyhow::Result<PathBuf> {
    run_with(inputs, force, device, backend, TrainHooks::default())
}

/// [`run_on`] with data from elsewhere and a snapshot hook (distributed training).
pub fn run_with(
    inputs: &TrainInputs,
    force: bool,
    device: &Device,
    backend: &str,
    hooks: TrainHooks<'_>,
) -> anyhow::Result<PathBuf> {
    let TrainHooks {
        data,
        on_snapshot,
        resume,
        mut on_beat,
    } = hooks;
    let mut beat = move || {
        if let Some(b) = on_beat.as_mut() {
            b();
        }
    };
    inputs.validate()?;
    let prefix = prefix(inputs);
    let snap_path = snapshot_path(inputs);
    let dims = pepper_shared::model::input_dims(&inputs.env, &inputs.model)?;

    if snap_path.exists() && !force {
        reuse(inputs, &prefix, &snap_path, device)?;
        return Ok(snap_path);
    }

    let tc = &inputs.train;
    let partial = PartialPaths::of(&prefix);
    let resumed = resume_point(&partial, inputs, resume)?;
    print_start(&snap_path, tc);
    let bar = train_bar(tc.steps, resumed.as_ref().map_or(0, |(r, _)| r.state.step))?;
    let started = Instant::now();
    // Checkpoints: the latest snapshot (so a stopped run keeps its model) and the static-map
    // quality numbers on a few held-out episodes (the first PROBE_EPISODES static ones).
    let mut probe_eps = quality::eval_episodes(inputs)?.0;
    probe_eps.truncate(PROBE_EPISODES);
    let (resume_from, probes) = match resumed {
        Some((r, p)) => (Some(r), p),
        None => (None, Vec::new()),
    };
    let mut ckpts = Checkpoints {
        inputs,
        device,
        dims,
        bar: &bar,
        partial: &partial,
        hash8: inputs.hash8(),
        probe_eps,
        probes,
        error: None,
        on_snapshot,
    };
    beat();
    // Both hooks beat: the progress one after every update, the checkpoint one between the
    // phases of its probe.
    let beat = std::cell::RefCell::new(beat);
    let trained = train::train_world_model_on(
        inputs,
        data,
        resume_from.as_ref(),
        device,
        &mut |p: &Progress| {
            show_progress(&bar, p);
            (beat.borrow_mut())();
        },
        &mut |ck: &train::Checkpoint<'_>| ckpts.at(ck, &mut || (beat.borrow_mut())()),
    )?;
    let mut beat = beat.into_inner();
    bar.finish_and_clear();
    let Checkpoints {
        probes,
        error,
        on_snapshot,
        ..
    } = ckpts;
    if let Some(e) = error {
        return Err(e.context("writing a training checkpoint"));
    }
    partial.remove();
    finish(
        inputs,
        trained,
        probes,
        backend,
        device,
        on_snapshot,
        started,
        &mut beat,
    )?;
    Ok(snap_path)
}

/// The first line of a training: what is trained on what.
fn print_start(snap_path: &Path, tc: &pepper_shared::model::TrainConfig) {
    println!(
        "training world model {} ({} updates of {} windows x {} steps, data: {} episodes x {} steps, {})",
        snap_path.display(),
        tc.steps,
        tc.batch,
        tc.seq_len,
        tc.collect_episodes,
        tc.episode_len,
        data_volatility(tc)
    );
}

/// How the training data's maps change, in words: `map change every 5` or, with
/// `train.static_share`, `map change every 5 in 50 % of the episodes` (and `, the static ones
/// from the fixed start` with `train.static_fixed_start`).
fn data_volatility(tc: &pepper_shared::model::TrainConfig) -> String {
    match (tc.volatility_every, tc.static_share.unwrap_or(0.0)) {
        (0, _) => "static maps".to_string(),
        (k, share) if share > 0.0 => format!(
            "map change every {k} in {:.0} % of the episodes{}",
            100.0 * (1.0 - share),
            if tc.static_fixed_start {
                ", the static ones from the fixed start"
            } else {
                ""
            }
        ),
        (k, _) => format!("map change every {k}"),
    }
}

/// What a checkpoint (every `train.log_every` updates) does: probe the model on held-out
/// static maps, write the partial snapshot, optimiser state and progress, hand the snapshot to
/// the hook. The first failure is kept (and stops training).
struct Checkpoints<'a, 'h> {
    inputs: &'a TrainInputs,
    device: &'a Device,
    dims: pepper_shared::model::InputDims,
    bar: &'a ProgressBar,
    partial: &'a PartialPaths,
    hash8: String,
    probe_eps: Vec<Episode>,
    probes: Probes,
    error: Option<anyhow::Error>,
    #[allow(clippy::type_complexity)]
    on_snapshot: Option<&'h mut dyn FnMut(u64, &[u8], bool) -> anyhow::Result<()>>,
}

impl Checkpoints<'_, '_> {
    /// One checkpoint; `true` stops training (targets met with `train.early_stop`, or an error).
    fn at(&mut self, ck: &train::Checkpoint<'_>, beat: &mut dyn FnMut()) -> bool {
        let (step, model) = (ck.step, ck.model);
        let tc = &self.inputs.train;
        let spec = quality::SettingSpec {
            name: "static",
            volatility_every: 0,
            frozen_lake: self.inputs.env.kind == EnvKind::FrozenLake,
            context: tc.eval.context,
            horizon: tc.eval.open_loop,
            seed: self.inputs.seed,
            probe: false,
            tile_floor: None,
        };
        let mut stop = false;
        match quality::evaluate_setting_with(model, &self.probe_eps, spec, self.device, beat) {
            Ok(q) => {
                stop = tc.early_stop && quality::meets_targets(&q);
                say(self.bar, probe_line(step, &q));
                self.probes.push((step, q));
            }
            Err(e) => self.error = Some(e.into()),
        }
        match Snapshot::encode(model, &self.inputs.model, self.dims) {
            Ok(bytes) => {
                let written = ck
                    .trainer
                    .optimiser_bytes()
                    .map_err(anyhow::Error::from)
                    .and_then(|adam| {
                        self.partial.write(
                            &self.hash8,
                            &bytes,
                            adam,
                            ck.state.clone(),
                            &self.probes,
                        )
                    });
                if let Err(e) = written {
                    self.error = Some(e);
                }
                if let Some(hook) = self.on_snapshot.as_mut()
                    && let Err(e) = hook(step, &bytes, false)
                {
                    self.error = Some(e);
                }
            }
            Err(e) => self.error = Some(e.into()),
        }
        stop || self.error.is_some()
    }
}

/// The bar's position and losses; a line with the held-out losses when they were computed.
fn show_progress(bar: &ProgressBar, p: &Progress) {
    bar.set_position(p.step);
    let mut msg = fmt_losses(&p.losses);
    if let Some(h) = p.heldout {
        msg.push_str(&format!(" | held-out {:.2}", h.total));
        say(
            bar,
            format!(
                "step {:>6}: train {} | held-out {}",
                p.step,
                fmt_losses(&p.losses),
                fmt_losses(&h)
            ),
        );
    }
    bar.set_message(msg);
}

/// `pepper train --report`: rewrites the quality report of the config's existing snapshot
/// with the current evaluation (`train.eval`), keeping the training summary of the report it
/// replaces; the snapshot is not touched. Returns the report's path.
pub fn rereport(inputs: &TrainInputs, device: &Device) -> anyhow::Result<PathBuf> {
    inputs.validate()?;
    let prefix = prefix(inputs);
    let snap_path = snapshot_path(inputs);
    if !snap_path.exists() {
        anyhow::bail!(
            "no snapshot of this config at {} (pepper train without --report trains it)",
            snap_path.display()
        );
    }
    let model = read_model(inputs, &snap_path, device)?;
    let quality_path = quality::with_suffix(&prefix, ".quality.json");
    // The old report's training summary, when it has one that still parses.
    let training = std::fs::read_to_string(&quality_path)
        .ok()
        .and_then(|text| serde_json::from_str::<QualityFile>(&text).ok())
        .and_then(|old| old.training);
    write_report(&model, inputs, &prefix, &snap_path, device, training)?;
    println!("quality report {}", quality_path.display());
    Ok(quality_path)
}

/// The world model of `snap_path`, checked against the config.
fn read_model(
    inputs: &TrainInputs,
    snap_path: &Path,
    device: &Device,
) -> anyhow::Result<pepper_shared::model::Rssm> {
    let dims = pepper_shared::model::input_dims(&inputs.env, &inputs.model)?;
    Snapshot::read_file(snap_path, &inputs.model, dims, device)
        .with_context(|| format!("reading {}", snap_path.display()))
}

/// Evaluates `model`, prints the report and writes it to `<prefix>.quality.json` with
/// `training` as its summary.
fn write_report(
    model: &pepper_shared::model::Rssm,
    inputs: &TrainInputs,
    prefix: &Path,
    snap_path: &Path,
    device: &Device,
    training: Option<TrainingSummary>,
) -> anyhow::Result<()> {
    let report = quality::report(model, inputs, prefix, device)?;
    print_report(&report);
    let quality_path = quality::with_suffix(prefix, ".quality.json");
    write_quality(&quality_path, inputs, snap_path, training, report)
}

/// Reuses the snapshot at `snap_path`: checks that it loads for this config and writes its
/// quality report if there is none yet.
fn reuse(
    inputs: &TrainInputs,
    prefix: &Path,
    snap_path: &Path,
    device: &Device,
) -> anyhow::Result<()> {
    let model = read_model(inputs, snap_path, device)?;
    println!(
        "reusing world model {} (same config; --force retrains)",
        snap_path.display()
    );
    let quality_path = quality::with_suffix(prefix, ".quality.json");
    if !quality_path.exists() {
        // A snapshot without a report: scored here. The `pepper train` that wrote the snapshot
        // may still be scoring it; its report (with the training summary) wins either way.
        let report = quality::report(&model, inputs, prefix, device)?;
        print_report(&report);
        if !write_quality_if_absent(&quality_path, inputs, snap_path, None, report)? {
            println!(
                "kept the quality report written meanwhile at {}",
                quality_path.display()
            );
        }
    }
    Ok(())
}

/// Where training starts: the checkpoint with `--resume` (if one exists), else from the
/// beginning (saying so when a stopped training is left behind).
fn resume_point(
    partial: &PartialPaths,
    inputs: &TrainInputs,
    resume: bool,
) -> anyhow::Result<Option<(train::Resume, Probes)>> {
    if !resume {
        if partial.json.exists() {
            println!(
                "a stopped training of this config exists ({}); starting again (--resume continues it)",
                partial.json.display()
            );
        }
        return Ok(None);
    }
    let resumed = partial.load(&inputs.hash8())?;
    if let Some((r, _)) = &resumed {
        println!(
            "resuming from update {} of {}",
            r.state.step, inputs.train.steps
        );
    }
    Ok(resumed)
}

/// The progress bar of `steps` updates, at `done`.
fn train_bar(steps: u64, done: u64) -> anyhow::Result<ProgressBar> {
    let bar = ProgressBar::new(steps);
    bar.set_position(done);
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} ({per_sec}, eta {eta}) {msg}",
        )
        .context("progress template")?
        .progress_chars("=> "),
    );
    Ok(bar)
}

/// The log line of a checkpoint's static-map probe.
fn probe_line(step: u64, q: &quality::SettingQuality) -> String {
    format!(
        "step {step:>6}: static probe: posterior reward {:.4}, 1-step prior {:.4}, {}-step {:.4}, position {}, image ll {:.1}",
        q.posterior_reward_acc,
        q.prior_1step_reward_acc,
        q.open_loop_reward_acc.len(),
        q.open_loop_final_reward_acc,
        q.position_acc.map_or("n/a".into(), |p| format!("{p:.4}")),
        q.image_log_lik
    )
}

/// After the last update: the final snapshot (and its hook), the summary line, the quality
/// report; `beat` after the snapshot, between the report's phases and after it.
#[allow(clippy::type_complexity, clippy::too_many_arguments)]
fn finish(
    inputs: &TrainInputs,
    trained: train::Trained,
    probes: Probes,
    backend: &str,
    device: &Device,
    on_snapshot: Option<&mut dyn FnMut(u64, &[u8], bool) -> anyhow::Result<()>>,
    started: Instant,
    beat: &mut dyn FnMut(),
) -> anyhow::Result<()> {
    let tc = &inputs.train;
    let prefix = prefix(inputs);
    let snap_path = snapshot_path(inputs);
    let quality_path = quality::with_suffix(&prefix, ".quality.json");
    let bytes = Snapshot::encode(&trained.model, &inputs.model, trained.dims)?;
    Snapshot::write_file(&snap_path, &bytes)?;
    if let Some(hook) = on_snapshot {
        hook(trained.steps, &bytes, true)?;
    }
    beat();
    println!(
        "trained {} updates in {:.0} s (collect {:.1} s); W5: {:.3} ELBO updates/s at batch {}x{}; snapshot {} ({} bytes)",
        trained.steps,
        trained.train_s,
        trained.collect_s,
        trained.updates_per_s,
        tc.batch,
        tc.seq_len,
        snap_path.display(),
        bytes.len()
    );
    let summary = TrainingSummary {
        steps: trained.steps,
        batch: [tc.batch, tc.seq_len],
        collect_s: trained.collect_s,
        train_s: trained.train_s,
        updates_per_s: trained.updates_per_s,
        data_steps: trained.data_steps,
        backend: backend.to_string(),
        last: trained.curve.last().copied(),
        curve: trained.curve,
        probes,
    };
    let report = quality::report_with(&trained.model, inputs, &prefix, device, beat)?;
    beat();
    print_report(&report);
    write_quality(&quality_path, inputs, &snap_path, Some(summary), report)?;
    println!(
        "quality report {} ({:.0} s in all)",
        quality_path.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// TileWorld: `", memory bound: posterior P, 1-step prior Q, N-step open loop R"` (what an
/// observer that knows its pose and remembers every frame reaches); empty elsewhere.
fn memory_bounds(s: &quality::SettingQuality) -> String {
    match (
        s.memory_bound_posterior,
        s.memory_bound_prior_1step,
        s.memory_bound_open_loop,
    ) {
        (Some(p), Some(q), Some(o)) => {
            let noisy: Vec<String> = (s.memory_bound_posterior_pose_noise.iter().flatten())
                .map(|b| format!("{:.4} at sd {}", b.posterior, b.sd))
                .collect();
            let noisy = if noisy.is_empty() {
                String::new()
            } else {
                format!(" (with a noisy position: {})", noisy.join(", "))
            };
            format!(
                ", memory bound: posterior {p:.4}{noisy}, 1-step prior {q:.4}, {}-step open loop {o:.4}",
                s.open_loop_reward_acc.len()
            )
        }
        _ => String::new(),
    }
}

/// `"          posterior reward by TITLE: LABEL A (n N, base rate B), ..."` of `bins` (label,
/// accuracy, observations, base rate).
fn bins_line<'a>(title: &str, bins: impl Iterator<Item = (&'a str, f64, usize, f64)>) -> String {
    let parts: Vec<String> = bins
        .map(|(label, acc, n, base)| format!("{label} {acc:.4} (n {n}, base rate {base:.4})"))
        .collect();
    format!(
        "          posterior reward by {title}: {}",
        parts.join(", ")
    )
}

/// TileWorld: the posterior reward by frames since the tile under the agent was in view
/// ([`quality::view_age_bins`]); `None` elsewhere.
fn view_ages(s: &quality::SettingQuality) -> Option<String> {
    let bins = s.posterior_reward_acc_by_view_age.as_ref()?;
    Some(bins_line(
        "frames since the tile under the agent was in view",
        (bins.iter()).map(|b| {
            let (acc, n) = (b.posterior_reward_acc, b.observations);
            (b.frames.as_str(), acc, n, b.base_rate)
        }),
    ))
}

/// TileWorld: the posterior reward by the agent's distance to a tile of another category
/// ([`quality::boundary_bins`]); `None` elsewhere.
fn boundary_distances(s: &quality::SettingQuality) -> Option<String> {
    let bins = s.posterior_reward_acc_by_boundary_distance.as_ref()?;
    Some(bins_line(
        "the agent's distance (tiles) to a tile of another category",
        (bins.iter()).map(|b| {
            let (acc, n) = (b.posterior_reward_acc, b.observations);
            (b.tiles.as_str(), acc, n, b.base_rate)
        }),
    ))
}

fn print_report(r: &QualityReport) {
    let opt = |v: Option<f64>| v.map_or("n/a".to_string(), |p| format!("{p:.4}"));
    for s in [&r.static_map, &r.volatile] {
        println!(
            "{:>8}: posterior reward {:.4}, 1-step prior {:.4} (mode {:.4}, read off the decoder {}), {}-step open loop {:.4} \
             (reward base rate {:.4}; of the open loop's targets {}), position {} (most frequent cell or tile {}, linear probe {}, of h alone {}), \
             image ll {:.2}, pixel acc {:.4}, tile planes {} (base rate {}; of h alone {}, \
             after the open loop {}), open loop read off the decoder {}, with the prior's modes {}, \
             posterior classes changed per step {}{}{}",
            s.setting,
            s.posterior_reward_acc,
            s.prior_1step_reward_acc,
            s.prior_1step_mode_reward_acc,
            opt(s.prior_1step_decoded_reward_acc),
            s.open_loop_reward_acc.len(),
            s.open_loop_final_reward_acc,
            s.reward_base_rate,
            opt(s.open_loop_base_rate),
            opt(s.position_acc),
            opt(s.position_baseline),
            opt(s.position_probe_acc),
            opt(s.position_probe_h_acc),
            s.image_log_lik,
            s.pixel_acc,
            opt(s.tile_plane_acc),
            opt(s.tile_plane_base_rate),
            opt(s.deter_tile_plane_acc),
            opt(s
                .open_loop_tile_plane_acc
                .as_ref()
                .and_then(|v| v.last().copied())),
            opt(s
                .open_loop_decoded_reward_acc
                .as_ref()
                .and_then(|v| v.last().copied())),
            opt(s
                .open_loop_mode_reward_acc
                .as_ref()
                .and_then(|v| v.last().copied())),
            s.posterior_class_changes
                .map_or("n/a".to_string(), |c| format!("{c:.1}")),
            s.keep_gate_mean
                .map_or(String::new(), |g| format!(", map keep gate {g:.3}")),
            memory_bounds(s),
        );
        if let Some(line) = view_ages(s) {
            println!("{line}");
        }
        if let Some(line) = boundary_distances(s) {
            println!("{line}");
        }
    }
    if let Some([map, rest]) = r.prior_copy_mean {
        println!("sticky-prior weights: map variables {map:.2}, others {rest:.2} (mean, nats)");
    }
    println!("targets met: {}", r.targets.all);
}

/// Writes the quality file of `inputs` (atomically) to `path`, replacing any there.
pub(crate) fn write_quality(
    path: &Path,
    inputs: &TrainInputs,
    snapshot: &Path,
    training: Option<TrainingSummary>,
    quality: QualityReport,
) -> anyhow::Result<()> {
    let text = quality_text(inputs, snapshot, training, quality)?;
    write_atomic(path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

/// Writes the quality file of `inputs` (atomically) to `path` only if there is none: a
/// report written meanwhile (by the `pepper train` that made the snapshot and is still scoring
/// it, with its training summary) is kept. Returns whether this one was written.
pub(crate) fn write_quality_if_absent(
    path: &Path,
    inputs: &TrainInputs,
    snapshot: &Path,
    training: Option<TrainingSummary>,
    quality: QualityReport,
) -> anyhow::Result<bool> {
    let text = quality_text(inputs, snapshot, training, quality)?;
    write_new_atomic(path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

/// The JSON text of a [`QualityFile`].
fn quality_text(
    inputs: &TrainInputs,
    snapshot: &Path,
    training: Option<TrainingSummary>,
    quality: QualityReport,
) -> anyhow::Result<String> {
    let file = QualityFile {
        name: inputs.name.clone(),
        hash8: inputs.hash8(),
        snapshot: snapshot.to_path_buf(),
        training,
        quality,
        inputs: inputs.clone(),
    };
    serde_json::to_string_pretty(&file).context("encoding the quality report")
}

/// The snapshot a run uses: `runtime.snapshot` if set, else the one `pepper train` makes for this
/// config (trained now if it does not exist yet).
pub fn ensure_snapshot(cfg: &ExperimentConfig) -> anyhow::Result<PathBuf> {
    match &cfg.runtime.snapshot {
        Some(p) => Ok(p.clone()),
        None => crate::training::train_or_reuse(&TrainInputs::of(cfg), false),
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
    // Every missed target, by name and value.
    let s = &q.static_map;
    let t = &q.targets;
    let mut parts = Vec::new();
    if !t.posterior_reward {
        parts.push(format!(
            "posterior reward accuracy {:.3} (target {})",
            s.posterior_reward_acc,
            quality::posterior_reward_target(s)
        ));
    }
    if !t.prior_1step_reward {
        parts.push(format!(
            "1-step prior {:.3} (target {})",
            s.prior_1step_reward_acc,
            quality::TARGET_PRIOR_REWARD
        ));
    }
    if let Some(p) = s.position_acc.filter(|_| !t.position) {
        parts.push(format!(
            "agent position {p:.3} (target {})",
            quality::TARGET_POSITION
        ));
    }
    if !t.volatile_prior_1step_reward {
        parts.push(format!(
            "1-step prior on volatile maps {:.3} (target {})",
            q.volatile.prior_1step_reward_acc,
            quality::TARGET_VOLATILE_PRIOR_REWARD
        ));
    }
    if !t.volatile_posterior {
        let vq = &q.volatile;
        let mut v = format!(
            "posterior reward accuracy on volatile maps {:.3} (target {})",
            vq.posterior_reward_acc,
            // The bound-derived TileWorld target to three places, FrozenLake's 0.98 as is.
            (quality::posterior_reward_target(vq) * 1000.0).round() / 1000.0
        );
        if let Some(p) = vq.position_acc {
            v.push_str(&format!(
                ", agent position there {p:.3} (target {})",
                quality::TARGET_POSITION
            ));
        }
        parts.push(v);
    }
    if !t.open_loop {
        parts.push(format!(
            "{}-step open loop {:.3} (target {})",
            s.open_loop_reward_acc.len(),
            s.open_loop_final_reward_acc,
            quality::open_loop_target(s.position_acc.is_some())
        ));
    }
    if parts.is_empty() {
        // A report written before the later targets: its `all` is what it was judged by.
        parts.push("see its quality report".to_string());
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
        "world model {}-{} misses its quality targets on held-out maps: {}; \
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
                anyhow::anyhow!("the planner cannot use snapshot {}: {e}", path.display())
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

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(out: &Path) -> TrainInputs {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/train-tiny.toml");
        let mut inputs = load_inputs(&path).unwrap();
        inputs.train.out_dir = out.to_string_lossy().into_owned();
        inputs.train.steps = 20;
        inputs.train.log_every = 10;
        inputs
    }

    #[test]
    fn the_start_line_says_how_the_training_maps_change() {
        let mut tc = pepper_shared::model::TrainConfig {
            volatility_every: 0,
            ..Default::default()
        };
        assert_eq!(data_volatility(&tc), "static maps");
        tc.volatility_every = 5;
        assert_eq!(data_volatility(&tc), "map change every 5");
        tc.static_share = Some(0.25);
        assert_eq!(
            data_volatility(&tc),
            "map change every 5 in 75 % of the episodes"
        );
        tc.static_fixed_start = true;
        assert_eq!(
            data_volatility(&tc),
            "map change every 5 in 75 % of the episodes, the static ones from the fixed start"
        );
    }

    #[test]
    fn train_writes_snapshot_and_report_then_reuses_them() {
        let dir = tempfile::tempdir().unwrap();
        let inputs = tiny(dir.path());
        let path = train_or_reuse(&inputs, false).unwrap();
        assert_eq!(path, snapshot_path(&inputs));
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        assert_eq!(name, format!("tiny-{}.snapshot", inputs.hash8()));
        let qpath = quality::with_suffix(&prefix(&inputs), ".quality.json");
        let report: QualityFile =
            serde_json::from_str(&std::fs::read_to_string(&qpath).unwrap()).unwrap();
        let training = report.training.unwrap();
        assert_eq!(training.steps, 20);
        assert_eq!(training.curve.len(), 2);
        assert_eq!(training.probes.len(), 2);
        assert!(training.updates_per_s > 0.0);
        assert_eq!(report.quality.figures.len(), 2);
        assert!(report.quality.figures.iter().all(|f| f.exists()));
        assert!(!quality::with_suffix(&prefix(&inputs), ".partial.snapshot").exists());

        // A new report of the same snapshot: the same numbers (the evaluation is seeded), the
        // training summary kept, the snapshot untouched.
        let before = std::fs::read(&path).unwrap();
        assert_eq!(rereport(&inputs, &Device::flex()).unwrap(), qpath);
        let again: QualityFile =
            serde_json::from_str(&std::fs::read_to_string(&qpath).unwrap()).unwrap();
        assert_eq!(again.quality.static_map, report.quality.static_map);
        let kept = again.training.unwrap();
        assert_eq!(
            (kept.steps, kept.curve.len()),
            (training.steps, training.curve.len())
        );
        assert_eq!(kept.train_s, training.train_s);
        assert_eq!(std::fs::read(&path).unwrap(), before);
        let other = tiny(&dir.path().join("none"));
        let err = rereport(&other, &Device::flex()).unwrap_err().to_string();
        assert!(err.contains("no snapshot"), "{err}");

        // Same config: the snapshot is reused, byte for byte.
        let modified = std::fs::metadata(&path).unwrap().modified().unwrap();
        assert_eq!(train_or_reuse(&inputs, false).unwrap(), path);
        assert_eq!(
            std::fs::metadata(&path).unwrap().modified().unwrap(),
            modified
        );
        // Forced: retrained deterministically, the same bytes again, with a beat after every
        // update and between the phases that does not change them.
        let mut beats = 0u64;
        let mut count = || beats += 1;
        let hooks = TrainHooks {
            on_beat: Some(&mut count),
            ..TrainHooks::default()
        };
        run_with(&inputs, true, &Device::flex(), "flex", hooks).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), before);
        // Every update, before the first, after the snapshot and the report, and within the
        // two checkpoint probes and the report (at least once per evaluated setting).
        assert!(beats >= 20 + 3 + 2 + 2, "{beats} beats");

        // Another config gets another file; eval settings and out_dir do not change the name.
        let mut other = inputs.clone();
        other.train.steps = 21;
        assert_ne!(other.hash8(), inputs.hash8());
        let mut same = inputs.clone();
        same.train.eval.episodes = 3;
        same.train.out_dir = "elsewhere".into();
        assert_eq!(same.hash8(), inputs.hash8());
    }

    #[test]
    fn a_two_thread_training_stopped_at_a_checkpoint_resumes_to_the_same_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let mut inputs = tiny(dir.path());
        inputs.train.steps = 30;
        inputs.train.threads = 2;
        inputs.train.eval.figures = false;
        let path = train_or_reuse(&inputs, false).unwrap();
        let want = std::fs::read(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        let mut crash = |step: u64, _: &[u8], _: bool| -> anyhow::Result<()> {
            if step >= 20 {
                anyhow::bail!("simulated crash")
            }
            Ok(())
        };
        let hooks = TrainHooks {
            on_snapshot: Some(&mut crash),
            ..TrainHooks::default()
        };
        assert!(run_with(&inputs, false, &Device::flex(), "flex", hooks).is_err());
        assert!(!path.exists());
        let hooks = TrainHooks {
            resume: true,
            ..TrainHooks::default()
        };
        run_with(&inputs, false, &Device::flex(), "flex", hooks).unwrap();
        assert_eq!(
            std::fs::read(&path).unwrap(),
            want,
            "resumed != uninterrupted"
        );
        // The thread count is part of the weights, so of the name.
        let mut one = inputs.clone();
        one.train.threads = 1;
        assert_ne!(one.hash8(), inputs.hash8());
    }

    #[test]
    fn a_training_stopped_at_a_checkpoint_resumes_to_the_same_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let mut inputs = tiny(dir.path());
        inputs.train.steps = 30;
        inputs.train.eval.figures = false;
        let path = train_or_reuse(&inputs, false).unwrap();
        let want = std::fs::read(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        let partial = PartialPaths::of(&prefix(&inputs));

        // Training that fails right after the checkpoint at update `at` (its files are written
        // before the snapshot hook runs), as a crash there would; and a resumed training.
        let crash_after = |at: u64| {
            let mut crash = move |step: u64, _: &[u8], _: bool| -> anyhow::Result<()> {
                if step >= at {
                    anyhow::bail!("simulated crash")
                }
                Ok(())
            };
            let hooks = TrainHooks {
                on_snapshot: Some(&mut crash),
                ..TrainHooks::default()
            };
            run_with(&inputs, false, &Device::flex(), "flex", hooks)
        };
        let resume = || {
            let hooks = TrainHooks {
                resume: true,
                ..TrainHooks::default()
            };
            run_with(&inputs, false, &Device::flex(), "flex", hooks)
        };
        assert!(crash_after(20).is_err());
        assert!(partial.json.exists() && !path.exists());
        let (r, probes) = partial.load(&inputs.hash8()).unwrap().unwrap();
        assert_eq!(
            (r.state.step, r.state.curve.len(), probes.len()),
            (20, 2, 2)
        );

        resume().unwrap();
        assert_eq!(
            std::fs::read(&path).unwrap(),
            want,
            "resumed != uninterrupted"
        );
        assert!(!partial.json.exists() && !partial.adam.exists() && !partial.snapshot.exists());
        let qpath = quality::with_suffix(&prefix(&inputs), ".quality.json");
        let report: QualityFile =
            serde_json::from_str(&std::fs::read_to_string(&qpath).unwrap()).unwrap();
        let training = report.training.unwrap();
        assert_eq!((training.steps, training.curve.len()), (30, 3));
        assert_eq!(training.probes.len(), 3);

        // --resume without a checkpoint trains from the start, to the same bytes.
        std::fs::remove_file(&path).unwrap();
        resume().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), want);

        // A checkpoint whose files do not belong together is refused, and left as it is.
        std::fs::remove_file(&path).unwrap();
        assert!(crash_after(10).is_err());
        std::fs::write(&partial.adam, b"not the optimiser state").unwrap();
        let err = format!("{:#}", resume().unwrap_err());
        assert!(
            err.contains("unusable") && err.contains("different checkpoints"),
            "{err}"
        );
        assert!(partial.json.exists() && !path.exists());
    }

    #[test]
    fn config_sections_are_read_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("c.toml");
        std::fs::write(
            &cfg,
            "name = \"x\"\n[agent]\nwhatever = 1\n[model]\nlatent_vars = 3\n",
        )
        .unwrap();
        let inputs = load_inputs(&cfg).unwrap();
        assert_eq!(
            (inputs.name.as_str(), inputs.seed, inputs.model.latent_vars),
            ("x", 0, 3)
        );
        std::fs::write(&cfg, "name = \"x\"\n[model]\nlatent_var = 3\n").unwrap();
        assert!(load_inputs(&cfg).is_err());
        std::fs::write(&cfg, "name = \"x\"\n[train]\nbatch = 0\n").unwrap();
        let err = format!("{:#}", load_inputs(&cfg).unwrap_err());
        assert!(err.contains("train.batch"), "{err}");
    }

    #[test]
    fn a_model_below_its_quality_targets_is_named_in_a_warning() {
        use pepper_learner::quality::{QualityReport, SettingQuality, Targets};
        let dir = tempfile::tempdir().unwrap();
        let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/train-tiny.toml");
        let mut inputs = crate::training::load_inputs(&tiny).unwrap();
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
        let every = |all: bool| Targets {
            posterior_reward: all,
            prior_1step_reward: all,
            position: all,
            volatile_prior_1step_reward: all,
            volatile_posterior: all,
            open_loop: all,
            all,
        };
        let write = |inputs: &TrainInputs, all: bool, position: Option<f64>| {
            let report = QualityReport {
                prior_copy_mean: None,
                static_map: setting(position),
                volatile: setting(position),
                targets: every(all),
                figures: vec![],
            };
            crate::training::write_quality(&quality_path, inputs, &snap, None, report).unwrap();
        };
        assert_eq!(quality_warning(&snap), None, "no report, no warning");
        write(&inputs, false, Some(0.004));
        let w = quality_warning(&snap).unwrap();
        let name = format!("{}-{}", inputs.name, inputs.hash8());
        assert!(w.contains(&format!("world model {name} misses")), "{w}");
        assert!(
            w.contains("posterior reward accuracy 0.803 (target 0.98)"),
            "{w}"
        );
        assert!(w.contains("1-step prior 0.799 (target 0.95)"), "{w}");
        assert!(w.contains("agent position 0.004 (target 0.95)"), "{w}");
        assert!(
            w.contains("1-step prior on volatile maps 0.799 (target 0.9)"),
            "{w}"
        );
        assert!(
            w.contains(
                "posterior reward accuracy on volatile maps 0.803 (target 0.98), agent \
                 position there 0.004 (target 0.95)"
            ),
            "{w}"
        );
        assert!(w.contains("1-step open loop 0.800 (target 0.9)"), "{w}");
        assert!(w.contains("--model tabular"), "{w}");
        // TileWorld reports have no position, and TileWorld has no perfect model.
        inputs.env.kind = EnvKind::TileWorld;
        write(&inputs, false, None);
        let w = quality_warning(&snap).unwrap();
        assert!(!w.contains("position") && !w.contains("tabular"), "{w}");
        assert!(w.contains("open loop 0.800 (target 0.85)"), "{w}");
        inputs.env.kind = EnvKind::FrozenLake;
        // Static targets met, the open loop missed: only it is named.
        let report = QualityReport {
            prior_copy_mean: None,
            static_map: setting(Some(0.99)),
            volatile: setting(Some(0.99)),
            targets: Targets {
                posterior_reward: true,
                prior_1step_reward: true,
                position: true,
                volatile_prior_1step_reward: true,
                volatile_posterior: true,
                open_loop: false,
                all: false,
            },
            figures: vec![],
        };
        crate::training::write_quality(&quality_path, &inputs, &snap, None, report).unwrap();
        let w = quality_warning(&snap).unwrap();
        assert!(w.contains("open loop 0.800 (target 0.9)"), "{w}");
        assert!(
            !w.contains("posterior reward") && !w.contains("agent position"),
            "{w}"
        );
        assert!(w.contains("imagined roll-outs"), "{w}");
        write(&inputs, true, Some(0.99));
        assert_eq!(quality_warning(&snap), None);
        // A reusing run's report never replaces one written meanwhile (by the training).
        let missed = QualityReport {
            prior_copy_mean: None,
            static_map: setting(Some(0.004)),
            volatile: setting(Some(0.004)),
            targets: every(false),
            figures: vec![],
        };
        let written = crate::training::write_quality_if_absent(
            &quality_path,
            &inputs,
            &snap,
            None,
            missed.clone(),
        )
        .unwrap();
        assert!(!written);
        assert_eq!(quality_warning(&snap), None, "the first report is kept");
        std::fs::remove_file(&quality_path).unwrap();
        let written =
            crate::training::write_quality_if_absent(&quality_path, &inputs, &snap, None, missed)
                .unwrap();
        assert!(written);
        assert!(quality_warning(&snap).is_some());
        std::fs::write(&quality_path, "{ not json").unwrap();
        assert_eq!(
            quality_warning(&snap),
            None,
            "an unreadable report is no warning"
        );
    }
}
