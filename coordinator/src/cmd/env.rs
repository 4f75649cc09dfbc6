//! `pepper env`: render an environment state to PNG, or replay an action sequence as JSON lines.
//!
//! ```text
//! pepper env render --kind frozen_lake [--map FILE | --seed N] [--step-actions 0,1,2] --out x.png
//! pepper env render --kind tile_world --seed 3 --out view.png     # also writes view_topdown.png
//! pepper env replay --kind tile_world --actions 2,2,1,2 --set volatility_every=2
//! ```
//!
//! The environment config starts from the `[env]` section of `--config` (or the defaults), then
//! `--kind`, then each `--set key=value` (keys relative to `[env]`, an `env.` prefix is accepted;
//! values are TOML, bare words are strings), then `--map` / `--seed` for the chosen kind.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use pepper_shared::env::render::{
    render_frozen_lake_png, render_tile_world_topdown_png, render_tile_world_view_png,
};
use pepper_shared::env::{EnvConfig, EnvKind, Environment, FrozenLake, Step, TileWorld};

/// Arguments of `pepper env`.
#[derive(Debug, Clone, clap::Args)]
pub struct EnvArgs {
    /// What to do.
    #[command(subcommand)]
    pub command: EnvCommand,
}

/// The `pepper env` subcommands.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum EnvCommand {
    /// Render a state to PNG (FrozenLake: the map; TileWorld: the view and a top-down map).
    Render(RenderArgs),
    /// Replay an action sequence, printing one JSON line per step (step 0 is the reset).
    Replay(ReplayArgs),
}

/// Which environment, and how it is configured and seeded.
#[derive(Debug, Clone, clap::Args)]
pub struct EnvSource {
    /// Environment kind: frozen_lake or tile_world (default: the config's, else frozen_lake).
    #[arg(long)]
    pub kind: Option<EnvKind>,
    /// Experiment config (TOML) whose [env] section is the starting point.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Base map file (FrozenLake rows of S F H G U; TileWorld rows of . R G).
    #[arg(long, value_name = "FILE", conflicts_with = "seed")]
    pub map: Option<PathBuf>,
    /// Seed of the generated base map (`map_seed`).
    #[arg(long, value_name = "N")]
    pub seed: Option<u64>,
    /// Run seed (start positions, slippery moves, volatile maps).
    #[arg(long, default_value_t = 0)]
    pub run_seed: u64,
    /// Agent index (its own streams and, without a map or seed, its own base map).
    #[arg(long, default_value_t = 0)]
    pub agent: u64,
    /// Episode to reset to.
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    /// Override a field of the [env] section, e.g. `volatility_every=5`,
    /// `frozen_lake.slippery=true`, `tile_world.room=6`; repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// Arguments of `pepper env render`.
#[derive(Debug, Clone, clap::Args)]
pub struct RenderArgs {
    /// The environment.
    #[command(flatten)]
    pub source: EnvSource,
    /// Actions to take after the reset before rendering, comma-separated.
    #[arg(long, value_name = "A,A,...")]
    pub step_actions: Option<String>,
    /// Output PNG (TileWorld: the first-person view; the top-down map goes to `<stem>_topdown.png`).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Pixels per FrozenLake cell / TileWorld top-down tile.
    #[arg(long, default_value_t = 32)]
    pub cell: u32,
    /// Upscaling of the TileWorld first-person view.
    #[arg(long, default_value_t = 8)]
    pub scale: u32,
}

/// Arguments of `pepper env replay`.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// The environment.
    #[command(flatten)]
    pub source: EnvSource,
    /// Actions, comma-separated (FrozenLake 0 left 1 down 2 right 3 up; TileWorld 0 turn-left
    /// 1 turn-right 2 forward).
    #[arg(long, value_name = "A,A,...")]
    pub actions: String,
}

/// Runs `pepper env`; replay lines go to stdout.
pub fn run(args: &EnvArgs) -> anyhow::Result<()> {
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    match &args.command {
        EnvCommand::Render(a) => render(a, &mut out),
        EnvCommand::Replay(a) => replay(a, &mut out),
    }
}

/// Sets `path` (dotted, relative to `[env]`) to `value` in `table`, creating sub-tables.
fn set_path(table: &mut toml::Table, path: &str, value: toml::Value) -> anyhow::Result<()> {
    let path = path.strip_prefix("env.").unwrap_or(path);
    let parts: Vec<&str> = path.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        bail!("bad --set key {path:?}: expected dotted field names like frozen_lake.size");
    }
    let mut t = table;
    for part in &parts[..parts.len() - 1] {
        let entry = t
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        t = entry
            .as_table_mut()
            .with_context(|| format!("bad --set key {path:?}: `{part}` is not a table"))?;
    }
    t.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

/// Parses a `--set` value as TOML (`5`, `true`, `[1.0, 2.0]`, `"x"`), else as a bare string.
fn parse_value(raw: &str) -> toml::Value {
    toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()))
}

/// The environment config from `--config`, `--kind`, `--set`, `--map` and `--seed`, validated.
pub fn resolve_config(src: &EnvSource) -> anyhow::Result<EnvConfig> {
    let mut table = match &src.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read config {}", path.display()))?;
            let mut doc: toml::Table = toml::from_str(&text)
                .with_context(|| format!("cannot parse config {}", path.display()))?;
            match doc.remove("env") {
                Some(toml::Value::Table(t)) => t,
                Some(_) => bail!("{}: `env` is not a table", path.display()),
                None => toml::Table::new(),
            }
        }
        None => toml::Table::new(),
    };
    if let Some(kind) = src.kind {
        table.insert("kind".into(), toml::Value::String(kind.as_str().into()));
    }
    for item in &src.set {
        let (key, value) = item
            .split_once('=')
            .with_context(|| format!("bad --set {item:?}: expected KEY=VALUE"))?;
        set_path(&mut table, key.trim(), parse_value(value.trim()))?;
    }
    let kind = match table.get("kind") {
        Some(toml::Value::String(s)) => s.parse::<EnvKind>()?,
        Some(other) => bail!("bad env.kind {other}: expected \"frozen_lake\" or \"tile_world\""),
        None => EnvKind::default(),
    };
    if let Some(map) = &src.map {
        let value = toml::Value::String(map.display().to_string());
        set_path(&mut table, &format!("{kind}.map_file"), value)?;
    }
    if let Some(seed) = src.seed {
        let seed = i64::try_from(seed).context("--seed must be below 2^63")?;
        set_path(
            &mut table,
            &format!("{kind}.map_seed"),
            toml::Value::Integer(seed),
        )?;
    }
    let cfg: EnvConfig = toml::Value::Table(table)
        .try_into()
        .context("bad [env] configuration")?;
    cfg.validate()?;
    Ok(cfg)
}

/// Parses comma-separated action indices, each below `num_actions`; empty input gives none.
pub fn parse_actions(list: &str, num_actions: usize) -> anyhow::Result<Vec<usize>> {
    let list = list.trim();
    if list.is_empty() {
        return Ok(Vec::new());
    }
    list.split(',')
        .enumerate()
        .map(|(i, s)| {
            let a: usize = s
                .trim()
                .parse()
                .with_context(|| format!("action {i} ({:?}) is not a number", s.trim()))?;
            if a >= num_actions {
                bail!("action {i} is {a}; allowed 0..{num_actions}");
            }
            Ok(a)
        })
        .collect()
}

/// An environment of either kind, kept concrete for rendering.
enum AnyEnv {
    Lake(FrozenLake),
    Tiles(TileWorld),
}

impl AnyEnv {
    fn new(cfg: &EnvConfig, src: &EnvSource) -> anyhow::Result<Self> {
        Ok(match cfg.kind {
            EnvKind::FrozenLake => Self::Lake(FrozenLake::new(cfg, src.run_seed, src.agent)?),
            EnvKind::TileWorld => Self::Tiles(TileWorld::new(cfg, src.run_seed, src.agent)?),
        })
    }

    fn env(&mut self) -> &mut dyn Environment {
        match self {
            Self::Lake(e) => e,
            Self::Tiles(e) => e,
        }
    }
}

/// One JSON line of `replay` / `render`, fields in this order.
#[derive(Debug, serde::Serialize)]
struct StepLine {
    step: usize,
    action: Option<usize>,
    position: [f32; 2],
    category: usize,
    category_name: &'static str,
    map_changed: bool,
    task_reward: f32,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    files: Vec<String>,
}

fn step_line(kind: EnvKind, t: usize, action: Option<usize>, s: &Step) -> StepLine {
    StepLine {
        step: t,
        action,
        position: s.position,
        category: s.category,
        category_name: kind.category_name(s.category),
        map_changed: s.map_changed,
        task_reward: s.task_reward,
        files: Vec::new(),
    }
}

/// `pepper env replay`: one JSON line per step to `out`, step 0 being the reset.
pub fn replay(args: &ReplayArgs, out: &mut impl Write) -> anyhow::Result<()> {
    let cfg = resolve_config(&args.source)?;
    let mut any = AnyEnv::new(&cfg, &args.source)?;
    let env = any.env();
    let actions = parse_actions(&args.actions, env.num_actions())?;
    let s = env.reset(args.source.episode);
    writeln!(
        out,
        "{}",
        serde_json::to_string(&step_line(cfg.kind, 0, None, &s))?
    )?;
    for (i, &a) in actions.iter().enumerate() {
        let s = env.step(a);
        let line = step_line(cfg.kind, i + 1, Some(a), &s);
        writeln!(out, "{}", serde_json::to_string(&line)?)?;
    }
    Ok(())
}

/// `<stem>_topdown.<ext>` next to `out`.
fn topdown_path(out: &Path) -> PathBuf {
    let stem = out.file_stem().map_or_else(
        || "tile_world".to_string(),
        |s| s.to_string_lossy().into_owned(),
    );
    out.with_file_name(format!("{stem}_topdown.png"))
}

/// `pepper env render`: writes the PNG(s) and prints a JSON line naming them and the state.
pub fn render(args: &RenderArgs, out: &mut impl Write) -> anyhow::Result<()> {
    let cfg = resolve_config(&args.source)?;
    let mut any = AnyEnv::new(&cfg, &args.source)?;
    let env = any.env();
    let actions = parse_actions(
        args.step_actions.as_deref().unwrap_or(""),
        env.num_actions(),
    )?;
    let mut s = env.reset(args.source.episode);
    for &a in &actions {
        s = env.step(a);
    }
    let mut files = vec![args.out.display().to_string()];
    match &any {
        AnyEnv::Lake(e) => {
            let (row, col) = e.cell();
            render_frozen_lake_png(e.map(), Some([col, row]), args.cell, &args.out)?;
        }
        AnyEnv::Tiles(e) => {
            let res = e.view().resolution;
            render_tile_world_view_png(&s.obs, res, args.scale, &args.out)?;
            let top = topdown_path(&args.out);
            render_tile_world_topdown_png(e.floor(), Some(&e.pose()), args.cell, &top)?;
            files.push(top.display().to_string());
        }
    }
    let mut line = step_line(cfg.kind, actions.len(), actions.last().copied(), &s);
    line.files = files;
    writeln!(out, "{}", serde_json::to_string(&line)?)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        env: EnvArgs,
    }

    fn parse(args: &[&str]) -> EnvArgs {
        Cli::try_parse_from(std::iter::once("env").chain(args.iter().copied()))
            .unwrap()
            .env
    }

    fn run_to_string(args: &[&str]) -> anyhow::Result<String> {
        let mut buf = Vec::new();
        match parse(args).command {
            EnvCommand::Render(a) => render(&a, &mut buf)?,
            EnvCommand::Replay(a) => replay(&a, &mut buf)?,
        }
        Ok(String::from_utf8(buf)?)
    }

    fn lines(text: &str) -> Vec<serde_json::Value> {
        text.lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }

    #[test]
    fn replay_prints_one_line_per_step() {
        let dir = tempfile::tempdir().unwrap();
        let map = dir.path().join("m.txt");
        std::fs::write(&map, "SFF\nFHU\nFFG\n").unwrap();
        let map = map.to_str().unwrap();
        let out = run_to_string(&["replay", "--map", map, "--actions", "2,1,2,1,1"]).unwrap();
        let l = lines(&out);
        assert_eq!(l.len(), 6);
        assert_eq!(l[0]["step"], 0);
        assert!(out.starts_with("{\"step\":0,\"action\":null,\"position\":[0.0,0.0],"));
        assert_eq!(l[0]["action"], serde_json::Value::Null);
        assert_eq!(l[0]["category_name"], "frozen");
        assert_eq!(l[2]["position"], serde_json::json!([1.0, 1.0]));
        assert_eq!(l[2]["category_name"], "hole");
        assert_eq!(l[3]["category_name"], "sub_goal");
        assert_eq!(l[4]["category"], 3);
        assert_eq!(l[4]["task_reward"], 1.0);
        assert_eq!(l[5]["position"], serde_json::json!([2.0, 2.0]));
        assert!(l.iter().all(|x| x["map_changed"] == false));
    }

    #[test]
    fn replay_applies_set_overrides_and_seeds() {
        let args = [
            "replay",
            "--seed",
            "4",
            "--actions",
            "1,1,1,1",
            "--set",
            "volatility_every=2",
            "--set",
            "env.random_start=false",
        ];
        let l = lines(&run_to_string(&args).unwrap());
        let changed: Vec<bool> = l
            .iter()
            .map(|x| x["map_changed"].as_bool().unwrap())
            .collect();
        assert_eq!(changed, [false, false, true, false, true]);
        assert_eq!(l[0]["position"], serde_json::json!([0.0, 0.0]));
        assert_eq!(run_to_string(&args).unwrap(), run_to_string(&args).unwrap());
        let tw = run_to_string(&[
            "replay",
            "--kind",
            "tile_world",
            "--actions",
            "2,2,0",
            "--set",
            "tile_world.room=4",
        ])
        .unwrap();
        let l = lines(&tw);
        assert_eq!(l.len(), 4);
        assert_eq!(l[0]["position"], serde_json::json!([2.0, 2.0]));
        assert_eq!(l[2]["position"], serde_json::json!([3.0, 2.0]));
    }

    #[test]
    fn bad_inputs_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            p.to_str().unwrap().to_string()
        };
        let ragged = write("ragged.txt", "SFF\nFF\nFFG\n");
        let letter = write("letter.txt", "SFF\nFXF\nFFG\n");
        let nostart = write("nostart.txt", "FFF\nFFG\n");
        let err = |args: &[&str]| run_to_string(args).unwrap_err().to_string();
        let chain = |args: &[&str]| format!("{:#}", run_to_string(args).unwrap_err());
        assert!(err(&["replay", "--map", &ragged, "--actions", "1"]).contains("row 1"));
        assert!(err(&["replay", "--map", &letter, "--actions", "1"]).contains("'X'"));
        assert!(err(&["replay", "--map", &nostart, "--actions", "1"]).contains("no start"));
        assert!(
            err(&["replay", "--map", "/nonexistent/m.txt", "--actions", "1"])
                .contains("cannot read")
        );
        assert!(err(&["replay", "--actions", "1,4"]).contains("action 1 is 4"));
        assert!(err(&["replay", "--actions", "1,x"]).contains("not a number"));
        assert!(
            err(&["replay", "--kind", "tile_world", "--actions", "3"]).contains("allowed 0..3")
        );
        assert!(
            chain(&["replay", "--actions", "1", "--set", "frozen_lake.sise=3"]).contains("sise")
        );
        assert!(err(&["replay", "--actions", "1", "--set", "frozen_lake.size=1"]).contains("size"));
        assert!(err(&["replay", "--actions", "1", "--set", "novalue"]).contains("KEY=VALUE"));
        assert!(err(&["replay", "--actions", "1", "--set", "kind=maze"]).contains("env.kind"));
        assert!(
            Cli::try_parse_from([
                "env",
                "replay",
                "--map",
                "a",
                "--seed",
                "1",
                "--actions",
                "1"
            ])
            .is_err()
        );
    }

    #[test]
    fn render_writes_pngs() {
        let dir = tempfile::tempdir().unwrap();
        let lake = dir.path().join("lake.png");
        let out = run_to_string(&[
            "render",
            "--seed",
            "1",
            "--step-actions",
            "2,1",
            "--cell",
            "8",
            "--out",
            lake.to_str().unwrap(),
        ])
        .unwrap();
        let l = lines(&out);
        assert_eq!(l[0]["position"], serde_json::json!([1.0, 1.0]));
        assert!(std::fs::metadata(&lake).unwrap().len() > 0);
        let view = dir.path().join("view.png");
        let out = run_to_string(&[
            "render",
            "--kind",
            "tile_world",
            "--seed",
            "2",
            "--out",
            view.to_str().unwrap(),
        ])
        .unwrap();
        assert!(std::fs::metadata(&view).unwrap().len() > 0);
        assert!(std::fs::metadata(dir.path().join("view_topdown.png")).is_ok());
        assert_eq!(lines(&out)[0]["files"].as_array().unwrap().len(), 2);
        let cfg = dir.path().join("exp.toml");
        std::fs::write(
            &cfg,
            "[env]\nkind = \"tile_world\"\n[env.tile_world]\nroom = 5\n[planner]\nhorizon = 15\n",
        )
        .unwrap();
        let src = EnvSource {
            kind: None,
            config: Some(cfg),
            map: None,
            seed: Some(3),
            run_seed: 0,
            agent: 0,
            episode: 0,
            set: vec![],
        };
        let resolved = resolve_config(&src).unwrap();
        assert_eq!(resolved.kind, EnvKind::TileWorld);
        assert_eq!(resolved.tile_world.room, 5);
        assert_eq!(resolved.tile_world.map_seed, Some(3));
    }
}
