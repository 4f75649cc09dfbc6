//! The whole runtime (learner, actors, coordinator) as threads over the in-process transport.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use pepper::testing::{lake_tabular, run_files, same_files, timings, tiny_config};
use pepper_coordinator::run::{InProcessOptions, create_run_dir, read_records, run_in_process};
use pepper_learner::store::{EpisodeRecord, PrefDims};
use pepper_shared::infer::Imagination;
use pepper_shared::protocol::ModelSnapshot;

/// Runs the tiny sweep on `actors` actor threads; returns the temporary root, the run directory
/// and the records.
fn run(
    actors: u32,
) -> (
    tempfile::TempDir,
    PathBuf,
    BTreeMap<u32, Vec<EpisodeRecord>>,
) {
    let cfg = tiny_config();
    let tmp = tempfile::tempdir().expect("tempdir");
    let run_id = format!("tiny-{actors}");
    let dir = create_run_dir(&cfg, tmp.path(), &run_id).expect("run dir");
    let snapshot = ModelSnapshot::new(1, Arc::<[u8]>::from(&b"tabular"[..]));
    let dims = PrefDims {
        reward_cats: 4,
        latent_vars: 1,
        latent_classes: 16,
    };
    let factory = |_: &ModelSnapshot| -> Result<Box<dyn Imagination>, String> {
        Ok(Box::new(lake_tabular()))
    };
    let stats = run_in_process(
        &cfg,
        &dir,
        &run_id,
        snapshot,
        dims,
        &factory,
        InProcessOptions {
            actors,
            quiet: true,
            done: 0,
        },
    )
    .expect("run finishes");
    let agents = cfg.agents().len() as u64;
    assert_eq!(stats.episodes, agents * 3);
    let records = read_records(&dir, &cfg).expect("records");
    (tmp, dir, records)
}

#[test]
fn every_agent_runs_every_episode_once_with_learnt_preferences() {
    let (_tmp, _, records) = run(2);
    assert_eq!(records.len(), 12);
    for (agent, recs) in &records {
        let episodes: Vec<u32> = recs.iter().map(|r| r.episode).collect();
        assert_eq!(episodes, vec![0, 1, 2], "agent {agent}");
        for r in recs {
            assert_eq!(r.trajectory.len(), 6);
            // After e + 1 episodes of 6 steps each with alpha = 1 and init = 1, the
            // concentrations of each row sum to cols + 6 (e + 1).
            let [rows, cols] = r.pref_shape;
            let total: f32 = r.concentrations.iter().sum();
            let expected = rows as f32 * (cols as f32 + 6.0 * (r.episode as f32 + 1.0));
            assert!(
                (total - expected).abs() < 1e-3,
                "agent {agent}: {total} vs {expected}"
            );
        }
        assert!(recs[0].hausdorff_prev.is_none());
        assert!(recs[1].hausdorff_prev.is_some());
    }
}

#[test]
fn records_are_byte_identical_on_any_number_of_actors_and_timings_say_who_ran_what() {
    let (_a, one, _) = run(1);
    let (_b, three, _) = run(3);
    let records = |dir: &Path| run_files(dir, "agents", "jsonl").expect("records");
    if let Err(diff) = same_files("agents", &records(&one), &records(&three)) {
        panic!("1 vs 3 actors: {diff}");
    }
    let cfg = tiny_config();
    for (dir, actors) in [(&one, 1), (&three, 3)] {
        let timings = timings(dir, &cfg).expect("timings");
        for t in timings.values().flatten() {
            assert!(t.actor < actors, "{t:?}");
            assert!(t.planning_ms.is_finite() && t.planning_ms >= 0.0, "{t:?}");
        }
    }
}
