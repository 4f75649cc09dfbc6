//! Tests of the whole report on small synthetic run directories.

use std::collections::BTreeSet;
use std::fs;
use std::path::Path;

use pepper_learner::store::EpisodeRecord;
use pepper_shared::config::ExperimentConfig;
use pepper_shared::efe::Objective;
use pepper_shared::metrics;
use pepper_shared::prefs::{self, PrefKind};
use pepper_shared::rng::{self, Purpose};
use rand::Rng;
use tempfile::TempDir;

use super::tables::{CONDITIONS_COLUMNS, EPISODES_COLUMNS};
use super::*;
use pepper_shared::rundir::{REPORT_DIR, records_file};

/// Options that keep the tests quick and silent.
fn opts() -> ReportOptions {
    ReportOptions {
        progress: false,
        simplex_samples: 200,
        pca_max_points: 300,
        pca_clusters: 3,
    }
}

const FROZEN_LAKE: &str = r#"
name = "synthetic-lake"
seed = 7
[env]
kind = "frozen_lake"
[env.frozen_lake]
size = 5
subgoals = 1
[model]
latent_vars = 3
latent_classes = 4
deter = 8
hidden = 8
embed = 8
ensemble = 2
ensemble_hidden = 8
[agent]
objective = "state"
episodes = 4
steps = 6
[sweep]
objectives = ["reward", "state"]
volatility = [0, 1]
seeds = 2
"#;

const TILE_WORLD: &str = r#"
name = "synthetic-room"
seed = 3
[env]
kind = "tile_world"
[env.tile_world]
room = 4
resolution = 8
[model]
latent_vars = 2
latent_classes = 3
deter = 8
hidden = 8
embed = 8
ensemble = 2
ensemble_hidden = 8
[agent]
objective = "efe"
episodes = 3
steps = 5
[sweep]
objectives = ["efe", "reward"]
volatility = [0, 10]
seeds = 2
"#;

/// A run directory with records built from seeded random walks, written as the learner writes
/// them (one JSON line per episode).
struct Synthetic {
    dir: TempDir,
    records: Vec<Vec<EpisodeRecord>>,
}

impl Synthetic {
    fn new(config: &str) -> Self {
        let cfg = ExperimentConfig::from_toml_str(config, "test", &[]).unwrap();
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join("config.toml"), cfg.to_toml_string()).unwrap();
        fs::create_dir_all(dir.path().join("agents")).unwrap();
        let tile_world = cfg.env.kind == pepper_shared::env::EnvKind::TileWorld;
        let cats = cfg.env.kind.category_names().len();
        let (vars, classes) = (cfg.model.latent_vars, cfg.model.latent_classes);
        let side = if tile_world {
            cfg.env.tile_world.room
        } else {
            cfg.env.frozen_lake.size
        } as f32;
        let mut all = Vec::new();
        for spec in cfg.agents() {
            let mut r = rng::stream(99, u64::from(spec.id), 0, Purpose::Misc);
            let kind = match spec.objective {
                Objective::Reward => PrefKind::Reward,
                _ => PrefKind::State,
            };
            let (rows, cols) = match kind {
                PrefKind::Reward => (1, cats),
                PrefKind::State => (vars, classes),
            };
            let mut conc = vec![1.0f32; rows * cols];
            let mut prev: Option<Vec<[f32; 2]>> = None;
            let mut records = Vec::new();
            for e in 0..cfg.agent.episodes {
                let steps = cfg.agent.steps as usize;
                let mut pos = [
                    r.random_range(0.0..side).floor(),
                    r.random_range(0.0..side).floor(),
                ];
                let mut trajectory = Vec::new();
                for _ in 0..steps {
                    let d: f32 = if tile_world { 0.5 } else { 1.0 };
                    let axis = r.random_range(0..2);
                    let sign = if r.random_bool(0.5) { 1.0 } else { -1.0 };
                    pos[axis] = (pos[axis] + sign * d).clamp(0.0, side - d);
                    if tile_world {
                        trajectory.push([pos[0] + 0.25, pos[1] + 0.25]);
                    } else {
                        trajectory.push(pos);
                    }
                }
                let categories: Vec<u8> =
                    (0..steps).map(|_| r.random_range(0..cats) as u8).collect();
                let post_samples: Vec<Vec<u16>> = (0..steps)
                    .map(|_| {
                        (0..vars)
                            .map(|_| r.random_range(0..classes) as u16)
                            .collect()
                    })
                    .collect();
                let counts = match kind {
                    PrefKind::Reward => {
                        let c: Vec<usize> = categories.iter().map(|&c| usize::from(c)).collect();
                        prefs::reward_counts(&c, cats).unwrap()
                    }
                    PrefKind::State => {
                        let flat: Vec<u16> = post_samples.concat();
                        prefs::state_counts_one_hot(&flat, vars, classes).unwrap()
                    }
                };
                let lml = prefs::log_marginal_likelihood(&conc, &counts, cols).unwrap();
                for (c, n) in conc.iter_mut().zip(&counts) {
                    *c += n;
                }
                let hausdorff_prev = prev
                    .as_ref()
                    .map(|p| metrics::hausdorff(p, &trajectory).unwrap());
                let colour_shares = tile_world.then(|| {
                    let red: f32 = r.random_range(0.0..0.4);
                    let green: f32 = r.random_range(0.0..0.4);
                    [red, green, r.random_range(0.0..0.2)]
                });
                records.push(EpisodeRecord {
                    agent: spec.id,
                    condition: spec.condition.clone(),
                    objective: spec.objective.name().to_string(),
                    volatility_every: spec.volatility_every,
                    seed_index: spec.seed_index,
                    episode: e,
                    trajectory: trajectory.clone(),
                    categories,
                    actions: (0..steps).map(|_| r.random_range(0..3) as u8).collect(),
                    map_changes: if spec.volatility_every > 0 {
                        vec![2, 4]
                    } else {
                        vec![]
                    },
                    post_samples,
                    pref_kind: kind,
                    pref_shape: [rows as u32, cols as u32],
                    concentrations: conc.clone(),
                    entropy: prefs::entropy_of_mean(&conc, cols).unwrap(),
                    log_marginal_likelihood: lml,
                    lml_per_step: lml / steps as f64,
                    hausdorff_prev,
                    task_reward: r.random_range(0..2) as f32,
                    colour_shares,
                    efe_terms: [0.1, 0.2, 0.3, 0.4],
                });
                prev = Some(trajectory);
            }
            all.push(records);
        }
        let s = Self { dir, records: all };
        for agent in 0..s.records.len() {
            s.write_lines(agent as u32, &s.lines(agent as u32));
        }
        s
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }

    fn lines(&self, agent: u32) -> Vec<String> {
        self.records[agent as usize]
            .iter()
            .map(|r| serde_json::to_string(r).unwrap())
            .collect()
    }

    fn write_lines(&self, agent: u32, lines: &[String]) {
        let mut text = lines.join("\n");
        text.push('\n');
        fs::write(records_file(self.path(), agent), text).unwrap();
    }

    /// Replaces record `episode` of `agent` with `f(record)`.
    fn damage(&self, agent: u32, episode: usize, f: impl FnOnce(&mut EpisodeRecord)) {
        let mut lines = self.lines(agent);
        let mut r = self.records[agent as usize][episode].clone();
        f(&mut r);
        lines[episode] = serde_json::to_string(&r).unwrap();
        self.write_lines(agent, &lines);
    }

    fn report_err(&self) -> String {
        let e = report_with(self.path(), &opts()).unwrap_err();
        assert!(
            !self.path().join(REPORT_DIR).exists(),
            "a run that does not load must not produce a report"
        );
        e.to_string()
    }
}

fn assert_png(path: &Path) {
    let bytes = fs::read(path).unwrap();
    assert!(bytes.len() > 1000, "{} is nearly empty", path.display());
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}", path.display());
}

fn assert_svg(path: &Path) {
    let text = fs::read_to_string(path).unwrap();
    assert!(text.len() > 1000, "{} is nearly empty", path.display());
    assert!(text.contains("<svg"), "{}", path.display());
    assert!(text.contains("<text"), "{} has no text", path.display());
}

fn names(summary: &ReportSummary) -> BTreeSet<String> {
    summary.figures.iter().map(|f| f.name.clone()).collect()
}

fn csv_header(path: &Path) -> Vec<String> {
    let mut reader = csv::Reader::from_path(path).unwrap();
    reader.headers().unwrap().iter().map(String::from).collect()
}

/// The rows of a CSV file, without its header.
fn csv_rows(path: &Path) -> Vec<Vec<String>> {
    let mut reader = csv::Reader::from_path(path).unwrap();
    reader
        .records()
        .map(|r| r.unwrap().iter().map(String::from).collect())
        .collect()
}

/// Every `src="..."` and `href="..."` value of the page.
fn links(html: &str) -> Vec<String> {
    let mut out = Vec::new();
    for attr in ["src=\"", "href=\""] {
        let mut rest = html;
        while let Some(at) = rest.find(attr) {
            rest = &rest[at + attr.len()..];
            let end = rest.find('"').unwrap();
            out.push(rest[..end].to_string());
            rest = &rest[end..];
        }
    }
    out
}

#[test]
fn frozen_lake_run_produces_every_applicable_file() {
    let run = Synthetic::new(FROZEN_LAKE);
    let s = report_with(run.path(), &opts()).unwrap();
    let expected: BTreeSet<String> = [
        "concentration_reward",
        "concentration_state",
        "hausdorff_violins",
        "entropy",
        "lml_per_step",
        "trajectories_reward",
        "trajectories_state",
        "reward_simplex_reward",
        "latent_pca",
        "latent_clusters",
        "destinations_reward",
        "destinations_state",
    ]
    .map(String::from)
    .into();
    assert_eq!(names(&s), expected);
    let skipped: Vec<&str> = s.skipped.iter().map(|x| x.name.as_str()).collect();
    assert_eq!(skipped, vec!["colour_shares"]);
    for f in &s.figures {
        assert_png(&f.png);
        assert_svg(&f.svg);
        assert_eq!(f.png.parent(), Some(s.report_dir.as_path()));
    }
    assert_eq!(s.index, run.path().join("report/index.html"));
    for p in s.files() {
        assert!(fs::metadata(&p).unwrap().len() > 0, "{}", p.display());
    }

    // Tables: the documented columns, one row per agent x episode and per condition.
    let [episodes, conditions] = [&s.tables[0], &s.tables[1]];
    let documented = |cols: &[(&str, &str)]| -> Vec<String> {
        cols.iter().map(|(c, _)| c.to_string()).collect()
    };
    assert_eq!(csv_header(episodes), documented(EPISODES_COLUMNS));
    assert_eq!(csv_header(conditions), documented(CONDITIONS_COLUMNS));
    let rows = csv_rows(episodes);
    assert_eq!(rows.len(), 8 * 4);
    let row = &rows[1];
    assert_eq!(row.len(), EPISODES_COLUMNS.len());
    // Agent 0, episode 1: the recorded Hausdorff distance and entropy.
    let r = &run.records[0][1];
    assert_eq!(row[0], "0");
    assert_eq!(row[5], "1");
    assert_eq!(row[11], r.hausdorff_prev.unwrap().to_string());
    assert_eq!(row[8], r.entropy.to_string());
    assert_eq!(rows[0][11], "");
    let rows = csv_rows(conditions);
    assert_eq!(rows.len(), 4);
    assert_eq!(rows[0][0], "reward/K=0");
    assert_eq!(rows[0][4], "2");
    // Final entropy of reward/K=0 over its two seeds.
    let finals = [run.records[0][3].entropy, run.records[1][3].entropy];
    let mean: f64 = rows[0][6].parse().unwrap();
    assert!((mean - (finals[0] + finals[1]) / 2.0).abs() < 1e-12);
    let (lo, hi): (f64, f64) = (rows[0][7].parse().unwrap(), rows[0][8].parse().unwrap());
    assert!(lo <= mean && mean <= hi);
}

#[test]
fn html_links_only_to_files_that_exist() {
    let run = Synthetic::new(FROZEN_LAKE);
    let s = report_with(run.path(), &opts()).unwrap();
    let html = fs::read_to_string(&s.index).unwrap();
    let links = links(&html);
    let mut files = BTreeSet::new();
    for l in &links {
        if let Some(anchor) = l.strip_prefix('#') {
            assert!(
                html.contains(&format!("id=\"{anchor}\"")),
                "dangling anchor {l}"
            );
            continue;
        }
        assert!(
            !l.contains('/') && !l.contains(':') && !l.contains(".."),
            "not a plain relative link: {l}"
        );
        assert!(s.report_dir.join(l).is_file(), "{l} does not exist");
        files.insert(l.clone());
    }
    // Every figure and table is on the page.
    for f in &s.figures {
        for p in [&f.png, &f.svg] {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            assert!(files.contains(&name), "{name} is not linked");
        }
    }
    assert!(files.contains("episodes.csv") && files.contains("conditions.csv"));
    // The column documentation is on the page, and the skipped figure with its reason.
    for (c, _) in EPISODES_COLUMNS.iter().chain(CONDITIONS_COLUMNS) {
        assert!(
            html.contains(&format!("<code>{c}</code>")),
            "column {c} undocumented"
        );
    }
    assert!(html.contains("<code>colour_shares</code>"));
    assert!(!html.contains("<script"));
}

#[test]
fn tile_world_run_draws_colour_bars_and_a_three_category_simplex() {
    let run = Synthetic::new(TILE_WORLD);
    let s = report_with(run.path(), &opts()).unwrap();
    let n = names(&s);
    for name in [
        "colour_shares",
        "reward_simplex_reward",
        "trajectories_efe",
        "concentration_efe",
        "latent_pca",
        "hausdorff_violins",
    ] {
        assert!(n.contains(name), "{name} missing from {n:?}");
    }
    assert!(s.skipped.is_empty(), "{:?}", s.skipped);
    for f in &s.figures {
        assert_png(&f.png);
        assert_svg(&f.svg);
    }
    let header = csv_header(&s.tables[0]);
    let red = header.iter().position(|c| c == "red_share").unwrap();
    let first = &csv_rows(&s.tables[0])[0];
    assert_eq!(
        first[red],
        run.records[0][0].colour_shares.unwrap()[0].to_string()
    );
}

#[test]
fn reports_are_deterministic() {
    let run = Synthetic::new(FROZEN_LAKE);
    let a = report_with(run.path(), &opts()).unwrap();
    let first: Vec<Vec<u8>> = a.files().iter().map(|p| fs::read(p).unwrap()).collect();
    let b = report_with(run.path(), &opts()).unwrap();
    let second: Vec<Vec<u8>> = b.files().iter().map(|p| fs::read(p).unwrap()).collect();
    assert_eq!(a, b);
    assert!(first == second, "a second report differs from the first");
}

#[test]
fn missing_records_file_is_named() {
    let run = Synthetic::new(FROZEN_LAKE);
    fs::remove_file(records_file(run.path(), 5)).unwrap();
    let msg = run.report_err();
    assert!(msg.contains("agent-00005.jsonl"), "{msg}");
    assert!(msg.contains("missing records file of agent 5"), "{msg}");
}

#[test]
fn missing_config_and_agents_folder_are_named() {
    let run = Synthetic::new(FROZEN_LAKE);
    fs::remove_dir_all(run.path().join("agents")).unwrap();
    assert!(run.report_err().contains("agents: missing"));
    fs::remove_file(run.path().join("config.toml")).unwrap();
    assert!(run.report_err().contains("config.toml: missing"));
}

#[test]
fn truncated_line_names_file_and_line() {
    let run = Synthetic::new(FROZEN_LAKE);
    let mut lines = run.lines(3);
    let cut = lines[2].len() / 2;
    lines[2].truncate(cut);
    run.write_lines(3, &lines);
    let msg = run.report_err();
    assert!(
        msg.contains("agent-00003.jsonl:3: not a valid episode record"),
        "{msg}"
    );
}

#[test]
fn non_json_and_empty_lines_fail() {
    let run = Synthetic::new(FROZEN_LAKE);
    let mut lines = run.lines(0);
    lines[1] = "this is not json".into();
    run.write_lines(0, &lines);
    assert!(
        run.report_err()
            .contains("agent-00000.jsonl:2: not a valid episode record")
    );
    let mut lines = run.lines(0);
    lines.insert(1, String::new());
    run.write_lines(0, &lines);
    assert!(run.report_err().contains("agent-00000.jsonl:2: empty line"));
}

#[test]
fn wrong_concentration_shape_fails() {
    let run = Synthetic::new(FROZEN_LAKE);
    run.damage(6, 1, |r| {
        r.concentrations.pop();
    });
    let msg = run.report_err();
    assert!(msg.contains("agent-00006.jsonl:2"), "{msg}");
    assert!(
        msg.contains("11 concentrations for a 3 x 4 preference shape"),
        "{msg}"
    );
}

#[test]
fn other_mismatched_records_fail() {
    let run = Synthetic::new(FROZEN_LAKE);
    type Damage = Box<dyn Fn(&mut EpisodeRecord)>;
    let cases: Vec<(Damage, &str)> = vec![
        (Box::new(|r| r.categories.push(0)), "trajectory points but"),
        (Box::new(|r| r.categories[0] = 9), "category 9 out of range"),
        (Box::new(|r| r.agent = 4), "agent 4 in the file of agent 2"),
        (Box::new(|r| r.condition = "state/K=3".into()), "condition"),
        (Box::new(|r| r.post_samples[0][0] = 77), "holds class 77"),
        (
            Box::new(|r| r.pref_shape = [4, 1]),
            "preferences of shape 4 x 1",
        ),
        (
            Box::new(|r| r.concentrations[0] = -1.0),
            "must be finite and > 0",
        ),
        (
            Box::new(|r| r.map_changes = vec![99]),
            "map change at step 99",
        ),
    ];
    for (f, expected) in cases {
        run.damage(2, 2, f);
        let msg = run.report_err();
        assert!(msg.contains("agent-00002.jsonl:3: episode 2: "), "{msg}");
        assert!(msg.contains(expected), "{msg} lacks {expected}");
    }
}

#[test]
fn missing_and_repeated_episodes_fail() {
    let run = Synthetic::new(FROZEN_LAKE);
    let lines = run.lines(1);
    // A gap: episode 1 is absent.
    run.write_lines(1, &[lines[0].clone(), lines[2].clone(), lines[3].clone()]);
    let msg = run.report_err();
    assert!(
        msg.contains("agent-00001.jsonl:2: episode 1 is missing (this line holds episode 2)"),
        "{msg}"
    );
    // The last episode is absent.
    run.write_lines(1, &lines[..3]);
    let msg = run.report_err();
    assert!(
        msg.contains("agent-00001.jsonl: episode 3 is missing"),
        "{msg}"
    );
    // An episode twice.
    run.write_lines(1, &[lines[0].clone(), lines[1].clone(), lines[1].clone()]);
    assert!(
        run.report_err()
            .contains("agent-00001.jsonl:3: episode 1 again or out of order")
    );
    // More episodes than the config has.
    let mut extra = lines.clone();
    let mut r = run.records[1][3].clone();
    r.episode = 4;
    extra.push(serde_json::to_string(&r).unwrap());
    run.write_lines(1, &extra);
    assert!(
        run.report_err()
            .contains("agent-00001.jsonl:5: episode 4 is beyond")
    );
}

#[test]
fn a_foreign_records_file_fails() {
    let run = Synthetic::new(FROZEN_LAKE);
    let lines = run.lines(0);
    fs::write(
        run.path().join("agents/agent-00042.jsonl"),
        lines.join("\n"),
    )
    .unwrap();
    let msg = run.report_err();
    assert!(
        msg.contains("agent-00042.jsonl: no agent of config.toml"),
        "{msg}"
    );
}

#[test]
fn a_missing_hausdorff_value_is_recomputed() {
    let run = Synthetic::new(FROZEN_LAKE);
    let want = run.records[0][2].hausdorff_prev.unwrap();
    run.damage(0, 2, |r| r.hausdorff_prev = None);
    let loaded = load::RunData::load(run.path()).unwrap();
    assert_eq!(loaded.agents[0].hausdorff[2], Some(want));
    assert_eq!(loaded.agents[0].hausdorff[0], None);
}
