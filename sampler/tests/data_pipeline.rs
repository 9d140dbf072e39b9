//! Index, stats and loader over real MCAP files written by the EpisodeWriter.

mod common;

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::normalize::NORM_BOUND;
use joyra_sampler::episode::Source;
use joyra_sampler::index::{
    compute_stats, compute_stats_from, compute_stats_per_step, compute_stats_with,
};
use joyra_sampler::{
    DatasetIndex, EpisodeWriter, IndexError, Loader, LoaderConfig, LoaderError, MixtureSampler,
    StageMixture, Weight,
};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

fn write_dataset(dir: &Path) {
    let mut w = EpisodeWriter::create(dir.join("a_sim.mcap")).expect("create");
    w.write_episode(&common::episode(
        "sim-1",
        Source::Sim,
        Embodiment::G1Gripper,
        12,
        1,
        4,
        4,
    ))
    .expect("w");
    w.write_episode(&common::episode(
        "sim-2",
        Source::Sim,
        Embodiment::SingleArmGripper,
        9,
        1,
        4,
        4,
    ))
    .expect("w");
    w.finish().expect("finish");
    let mut w = EpisodeWriter::create(dir.join("b_real.mcap")).expect("create");
    w.write_episode(&common::episode(
        "real-1",
        Source::Real,
        Embodiment::G1Gripper,
        15,
        2,
        4,
        4,
    ))
    .expect("w");
    w.finish().expect("finish");
    let mut w = EpisodeWriter::create(dir.join("c_web.mcap")).expect("create");
    w.write_episode(&common::episode(
        "web-1",
        Source::Web,
        Embodiment::G1Gripper,
        4,
        1,
        4,
        4,
    ))
    .expect("w");
    w.finish().expect("finish");
}

#[test]
fn index_counts_caches_and_rebuilds() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path());
    let idx = DatasetIndex::build(dir.path(), false).expect("index");
    assert_eq!(idx.source_len(Source::Sim), 21);
    assert_eq!(idx.source_len(Source::Real), 15);
    assert_eq!(idx.source_len(Source::Web), 4);
    assert_eq!(idx.files_read, 3);
    let loc = idx.locate(Source::Sim, 13).expect("loc");
    assert_eq!((loc.file, loc.episode, loc.frame), (0, 1, 1));
    assert!(idx.locate(Source::Sim, 21).is_err());
    // Second build: served from the cache.
    let again = DatasetIndex::build(dir.path(), false).expect("index");
    assert_eq!(again.files_read, 0);
    assert_eq!(again.files, idx.files);
    // A changed file is read again and the fingerprint changes.
    let mut w = EpisodeWriter::create(dir.path().join("b_real.mcap")).expect("create");
    w.write_episode(&common::episode(
        "real-9",
        Source::Real,
        Embodiment::G1Gripper,
        5,
        1,
        4,
        4,
    ))
    .expect("w");
    w.finish().expect("finish");
    let changed = DatasetIndex::build(dir.path(), false).expect("index");
    assert_eq!(changed.files_read, 1);
    assert_eq!(changed.source_len(Source::Real), 5);
    assert_ne!(
        changed.source_fingerprint(Source::Real),
        idx.source_fingerprint(Source::Real)
    );
    assert_eq!(
        changed.source_fingerprint(Source::Sim),
        idx.source_fingerprint(Source::Sim)
    );
}

#[test]
fn bad_files_error_or_are_skipped() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path());
    let good = std::fs::read(dir.path().join("b_real.mcap")).expect("read");
    std::fs::write(
        dir.path().join("d_truncated.mcap"),
        &good[..good.len() * 2 / 3],
    )
    .expect("write");
    std::fs::write(dir.path().join("e_noise.mcap"), b"not an mcap file at all").expect("write");
    let err = DatasetIndex::build(dir.path(), false).expect_err("bad files fail the index");
    match &err {
        IndexError::BadFile { path, .. } => assert!(path.ends_with("d_truncated.mcap"), "{err}"),
        other => panic!("unexpected {other}"),
    }
    let idx = DatasetIndex::build(dir.path(), true).expect("skip-bad");
    assert_eq!(idx.bad.len(), 2);
    assert_eq!(idx.files.len(), 3, "nothing already indexed is lost");
    assert_eq!(idx.source_len(Source::Real), 15);
}

#[test]
fn stats_match_direct_computation() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path());
    let idx = DatasetIndex::build(dir.path(), false).expect("index");
    let stats = compute_stats(&idx).expect("stats");
    let g1 = &stats.embodiments[&Embodiment::G1Gripper];
    // G1 gripper frames: sim-1 (12) + real-1 (15); the web episode is left out.
    let eps = [
        common::episode("sim-1", Source::Sim, Embodiment::G1Gripper, 12, 1, 4, 4),
        common::episode("real-1", Source::Real, Embodiment::G1Gripper, 15, 2, 4, 4),
    ];
    let d = 3;
    let mut vals: Vec<f32> = eps
        .iter()
        .flat_map(|e| e.frames.iter().map(|f| f.action[d]))
        .collect();
    assert_eq!(vals.len(), 27);
    let mean = vals.iter().map(|&x| x as f64).sum::<f64>() / 27.0;
    assert!((g1.action[d].mean as f64 - mean).abs() < 1e-5);
    vals.sort_by(f32::total_cmp);
    let q99 = vals[25] as f64 + 0.26 * (vals[26] - vals[25]) as f64;
    assert!(
        (g1.action[d].q99 as f64 - q99).abs() < 1e-5,
        "{} vs {q99}",
        g1.action[d].q99
    );
    // An unrealised dimension keeps the default.
    assert_eq!(g1.action[20], Default::default());
    assert!(stats
        .embodiments
        .contains_key(&Embodiment::SingleArmGripper));
}

#[test]
fn relative_stats_pooled_and_per_step_are_those_of_the_offsets_from_each_frames_state() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path());
    let idx = DatasetIndex::build(dir.path(), false).expect("index");
    let h = 4;
    let stats = compute_stats_with(&idx, Some(h)).expect("stats");
    let absolute = compute_stats(&idx).expect("absolute stats");
    assert!(stats.relative_actions && !absolute.relative_actions);
    let g1 = &stats.embodiments[&Embodiment::G1Gripper];
    let eps = [
        common::episode("sim-1", Source::Sim, Embodiment::G1Gripper, 12, 1, 4, 4),
        common::episode("real-1", Source::Real, Embodiment::G1Gripper, 15, 2, 4, 4),
    ];
    // An arm-pose dimension: a_{t+k} − s_t for every 4th frame t and k < h inside the episode.
    let d = 3;
    let mut offsets = Vec::new();
    for e in &eps {
        for t in (0..e.frames.len()).step_by(4) {
            for f in e.frames.iter().skip(t).take(h) {
                offsets.push(f.action[d] as f64 - e.frames[t].state[d] as f64);
            }
        }
    }
    let mean = offsets.iter().sum::<f64>() / offsets.len() as f64;
    assert!(
        (g1.action[d].mean as f64 - mean).abs() < 1e-5,
        "{} vs {mean}",
        g1.action[d].mean
    );
    assert_ne!(
        g1.action[d],
        absolute.embodiments[&Embodiment::G1Gripper].action[d]
    );
    // The right gripper (dim 13) and the state stay as in the absolute pass.
    let abs_g1 = &absolute.embodiments[&Embodiment::G1Gripper];
    assert_eq!(g1.action[13], abs_g1.action[13]);
    assert_eq!(g1.state, abs_g1.state);
    assert!(g1.action_steps.is_empty(), "pooled unless asked");

    // Per step: the pooled tables are unchanged and each step k has the statistics of the
    // offsets a_{t+k} − s_t at that k alone.
    let per_step = compute_stats_per_step(&idx, h).expect("per step");
    assert!(per_step.relative_actions);
    let g1_pooled = g1;
    let g1 = &per_step.embodiments[&Embodiment::G1Gripper];
    assert_eq!(&g1.action, &g1_pooled.action);
    assert_eq!(g1.action_steps.len(), h);
    for k in 0..h {
        let mut offsets = Vec::new();
        for e in &eps {
            for t in (0..e.frames.len()).step_by(4) {
                if let Some(f) = e.frames.get(t + k) {
                    offsets.push(f.action[d] as f64 - e.frames[t].state[d] as f64);
                }
            }
        }
        let mean = offsets.iter().sum::<f64>() / offsets.len() as f64;
        let got = g1.action_steps[k][d].mean as f64;
        assert!((got - mean).abs() < 1e-5, "step {k}: {got} vs {mean}");
        // The gripper is absolute: its per-step entry is the pooled one.
        assert_eq!(g1.action_steps[k][13], g1.action[13]);
    }
    assert_ne!(g1.action_steps[0][d], g1.action_steps[h - 1][d]);
    per_step.validate().expect("valid");
}

#[test]
fn statistics_from_one_source_are_that_sources_for_the_embodiments_it_covers() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path());
    let idx = DatasetIndex::build(dir.path(), false).expect("index");
    let h = 4;
    // The G1 gripper is in sim and real; the single arm only in sim.
    let from_real = compute_stats_from(&idx, Some(h), true, &[Source::Real]).expect("from real");
    let pooled = compute_stats_per_step(&idx, h).expect("pooled");
    // The real source alone, indexed by itself: its G1 statistics must be exactly these.
    let real_dir = tempfile::tempdir().expect("tempdir");
    std::fs::copy(
        dir.path().join("b_real.mcap"),
        real_dir.path().join("b_real.mcap"),
    )
    .expect("copy");
    let real_idx = DatasetIndex::build(real_dir.path(), false).expect("real index");
    let real_only = compute_stats_per_step(&real_idx, h).expect("real only");
    let g1 = Embodiment::G1Gripper;
    assert_eq!(from_real.embodiments[&g1], real_only.embodiments[&g1]);
    assert_ne!(from_real.embodiments[&g1], pooled.embodiments[&g1]);
    // An embodiment the real source does not cover keeps the statistics of all sources.
    let arm = Embodiment::SingleArmGripper;
    assert_eq!(from_real.embodiments[&arm], pooled.embodiments[&arm]);
    assert!(from_real.relative_actions);
    assert_eq!(from_real.embodiments[&g1].action_steps.len(), h);
    // Pooled per-step form off: no per-step tables.
    let plain = compute_stats_from(&idx, Some(h), false, &[Source::Real]).expect("plain");
    assert!(plain.embodiments[&g1].action_steps.is_empty());
    assert_eq!(
        plain.embodiments[&g1].action,
        real_only.embodiments[&g1].action
    );
    // A source with no episodes to take statistics from is refused by name.
    let err = compute_stats_from(&idx, Some(h), true, &[Source::Human]).expect_err("no human");
    assert!(err.to_string().contains("human"), "{err}");
}

fn sampler_for(idx: &DatasetIndex, steps: u64) -> MixtureSampler {
    let mut weights = BTreeMap::new();
    weights.insert("sim".to_string(), Weight::Constant(0.5));
    weights.insert("real".to_string(), Weight::Constant(0.3));
    weights.insert("web".to_string(), Weight::Constant(0.2));
    let stage = StageMixture {
        name: "stage2".into(),
        steps,
        batch_size: 10,
        micro_batches: 2,
        weights,
    };
    MixtureSampler::new(5, idx.source_specs(&BTreeMap::new()), vec![stage]).expect("sampler")
}

fn collect(
    idx: &Arc<DatasetIndex>,
    stats: &Arc<joyra_model::normalize::NormStats>,
    threads: usize,
) -> Vec<joyra_sampler::Batch> {
    let sampler = Arc::new(sampler_for(idx, 6));
    let cfg = LoaderConfig {
        horizon: 5,
        threads,
        prefetch: 2,
        stage: 0,
        start_step: 0,
        rank: 0,
        world: 1,
    };
    let mut loader = Loader::start(idx.clone(), stats.clone(), sampler, cfg).expect("loader");
    let mut out = vec![];
    while let Some(b) = loader.next_batch().expect("batch") {
        out.push(b);
    }
    out
}

#[test]
fn loader_content_independent_of_threads_and_masks_right() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path());
    let idx = Arc::new(DatasetIndex::build(dir.path(), false).expect("index"));
    let stats = Arc::new(compute_stats(&idx).expect("stats"));
    let one = collect(&idx, &stats, 1);
    let three = collect(&idx, &stats, 3);
    assert_eq!(one.len(), 6);
    assert_eq!(one, three);
    for b in &one {
        assert_eq!(b.samples.len(), 10);
        for s in &b.samples {
            if s.source == Source::Web {
                assert!(s.actions.is_empty());
                continue;
            }
            assert_eq!(s.actions.len(), 5 * ACTION_DIM);
            let frames = match s.episode_id.as_str() {
                "sim-1" => 12,
                "sim-2" => 9,
                _ => 15,
            };
            let mask = s.embodiment.mask();
            for k in 0..5 {
                for (d, &realised) in mask.iter().enumerate() {
                    let want = if s.frame + k < frames && realised {
                        1.0
                    } else {
                        0.0
                    };
                    assert_eq!(
                        s.action_mask[k * ACTION_DIM + d],
                        want,
                        "{} frame {} k {k} d {d}",
                        s.episode_id,
                        s.frame
                    );
                }
            }
            assert!(s
                .state
                .iter()
                .chain(&s.actions)
                .all(|v| (-NORM_BOUND..=NORM_BOUND).contains(v)));
            assert_eq!(s.subtask, format!("subtask {}", s.frame / 3));
        }
    }
}

#[test]
fn a_failing_read_is_an_error_not_a_hang() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path());
    let idx = Arc::new(DatasetIndex::build(dir.path(), false).expect("index"));
    let stats = Arc::new(compute_stats(&idx).expect("stats"));
    // Damage the files after indexing: the loader must report it.
    for name in ["a_sim.mcap", "b_real.mcap", "c_web.mcap"] {
        std::fs::write(dir.path().join(name), b"gone").expect("write");
    }
    let sampler = Arc::new(sampler_for(&idx, 4));
    let cfg = LoaderConfig {
        horizon: 5,
        threads: 2,
        prefetch: 1,
        stage: 0,
        start_step: 0,
        rank: 0,
        world: 1,
    };
    let mut loader = Loader::start(idx, stats, sampler, cfg).expect("loader");
    let err = loader.next_batch().expect_err("read fails");
    assert!(matches!(err, LoaderError::Read { step: 0, .. }), "{err}");
}

#[test]
fn python_mcap_reads_our_file() {
    let ok = std::process::Command::new("python3")
        .args(["-c", "import mcap"])
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    if !ok {
        println!("skipped: python3 with the `mcap` package is not installed (.ci/run installs it)");
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path());
    let script = r#"
import sys, json, base64
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    r = make_reader(f)
    n = 0; imgs = 0; eps = 0
    for schema, channel, message in r.iter_messages():
        n += 1
        if schema.name == "foxglove.RawImage":
            m = json.loads(message.data)
            assert len(base64.b64decode(m["data"])) == m["width"] * m["height"] * 3
            assert m["encoding"] == "rgb8"
            imgs += 1
    for md in r.iter_metadata():
        if md.name == "joyra.episode":
            eps += 1
    print(n, imgs, eps)
"#;
    let out = std::process::Command::new("python3")
        .args([
            "-c",
            script,
            &dir.path().join("b_real.mcap").to_string_lossy(),
        ])
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    // 15 frames × (2 cameras + state + action + subtask) + instruction + mask.
    assert_eq!(text.trim(), format!("{} 30 1", 15 * 5 + 2));
}

#[test]
fn cli_index_and_stats_through_the_library() {
    use joyra_sampler::cli::{run, DataArgs, DataCommand};
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path());
    run(DataArgs {
        command: DataCommand::Index {
            dir: dir.path().to_path_buf(),
            skip_bad: false,
        },
    })
    .expect("index");
    assert!(dir
        .path()
        .join(joyra_sampler::index::INDEX_CACHE_NAME)
        .exists());
    let out = dir.path().join("stats.json");
    run(DataArgs {
        command: DataCommand::Stats {
            dir: dir.path().to_path_buf(),
            out: Some(out.clone()),
            skip_bad: false,
        },
    })
    .expect("stats");
    let text = std::fs::read_to_string(&out).expect("stats file");
    let stats = joyra_model::normalize::NormStats::from_json(&text).expect("valid stats JSON");
    assert!(stats.embodiments.contains_key(&Embodiment::G1Gripper));
    std::fs::write(dir.path().join("zz_bad.mcap"), b"junk").expect("write");
    let err = run(DataArgs {
        command: DataCommand::Index {
            dir: dir.path().to_path_buf(),
            skip_bad: false,
        },
    })
    .expect_err("bad file");
    assert!(err.to_string().contains("zz_bad.mcap"), "{err}");
    run(DataArgs {
        command: DataCommand::Index {
            dir: dir.path().to_path_buf(),
            skip_bad: true,
        },
    })
    .expect("skip-bad");
}

#[test]
fn state_history_appends_the_motions_since_earlier_frames() {
    use joyra_sampler::loader::SampleReader;
    use joyra_sampler::mixture::SampleRef;
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path());
    let idx = Arc::new(DatasetIndex::build(dir.path(), false).expect("index"));
    let stats = Arc::new(compute_stats_per_step(&idx, 8).expect("stats"));
    let sampler = sampler_for(&idx, 2);
    let real = sampler
        .sources()
        .iter()
        .position(|s| s.name == "real")
        .expect("real source") as u16;
    let (n, stride) = (2, 3);
    let mut plain = SampleReader::new(idx.clone(), stats.clone(), &sampler, 4).expect("reader");
    let mut with = SampleReader::new(idx.clone(), stats.clone(), &sampler, 4)
        .expect("reader")
        .with_state_history(n, stride);
    let raw = common::episode("real-1", Source::Real, Embodiment::G1Gripper, 15, 2, 4, 4);
    for t in [0usize, 2, 4, 10] {
        let r = SampleRef {
            source: real,
            index: t as u64,
            epoch: 0,
        };
        let (a, b) = (
            plain.read(0, r).expect("plain"),
            with.read(0, r).expect("with"),
        );
        assert_eq!(b.frame, t);
        assert_eq!(b.state.len(), (1 + n) * ACTION_DIM);
        assert_eq!(
            &b.state[..ACTION_DIM],
            a.state.as_slice(),
            "s_t first, as before"
        );
        assert_eq!(b.actions, a.actions, "the chunk is unchanged");
        // Past frames before the episode's start are its first frame.
        let past: Vec<&[f32]> = (1..=n)
            .map(|j| raw.frames[t.saturating_sub(j * stride)].state.as_slice())
            .collect();
        let want = stats
            .encode_state(Embodiment::G1Gripper, &raw.frames[t].state, &past, stride)
            .expect("encode");
        assert_eq!(b.state, want, "frame {t}");
    }
    // Inside the episode the motions are not those of a hand standing still (frame 0's).
    let at = |t: u64, with: &mut SampleReader| {
        let r = SampleRef {
            source: real,
            index: t,
            epoch: 0,
        };
        with.read(0, r).expect("with").state[ACTION_DIM..].to_vec()
    };
    assert_ne!(at(10, &mut with), at(0, &mut with));
}

/// The test data set in a temporary directory (kept alive by the first value), its index,
/// per-step statistics, a sampler over it and the sampler's index of the `real` source.
fn real_fixture() -> (
    tempfile::TempDir,
    Arc<DatasetIndex>,
    Arc<joyra_model::normalize::NormStats>,
    MixtureSampler,
    u16,
) {
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path());
    let idx = Arc::new(DatasetIndex::build(dir.path(), false).expect("index"));
    let stats = Arc::new(compute_stats_per_step(&idx, 8).expect("stats"));
    let sampler = sampler_for(&idx, 2);
    let real = sampler
        .sources()
        .iter()
        .position(|s| s.name == "real")
        .expect("real source") as u16;
    (dir, idx, stats, sampler, real)
}

#[test]
fn keyposes_come_only_when_asked_for_and_are_the_episodes_own() {
    use joyra_sampler::keyposes::next_keyposes;
    use joyra_sampler::loader::SampleReader;
    use joyra_sampler::mixture::SampleRef;
    let (_dir, idx, stats, sampler, real) = real_fixture();
    let mut plain = SampleReader::new(idx.clone(), stats.clone(), &sampler, 4).expect("reader");
    let mut with = SampleReader::new(idx.clone(), stats.clone(), &sampler, 4)
        .expect("reader")
        .with_keyposes(true);
    let raw = common::episode("real-1", Source::Real, Embodiment::G1Gripper, 15, 2, 4, 4);
    let actions: Vec<f32> = raw.frames.iter().flat_map(|f| f.action.clone()).collect();
    let n = raw.frames.len();
    for t in [0usize, 3, 14] {
        let r = SampleRef {
            source: real,
            index: t as u64,
            epoch: 0,
        };
        let (a, b) = (
            plain.read(0, r).expect("plain"),
            with.read(0, r).expect("with"),
        );
        assert!(a.keypose.is_empty() && a.keypose_mask.is_empty());
        let want = next_keyposes(
            &actions,
            n,
            t,
            &raw.frames[t].state,
            &Embodiment::G1Gripper.mask(),
        );
        assert_eq!((b.keypose, b.keypose_mask), want, "frame {t}");
        assert_eq!(want.1, vec![1.0; 6], "both G1 arms are labelled");
        assert_eq!(b.actions, a.actions, "the chunk is unchanged");
    }
}

#[test]
fn early_frames_read_the_episodes_first_ticks_whole() {
    use joyra_sampler::loader::{early_frame, SampleReader};
    use joyra_sampler::mixture::SampleRef;
    let (_dir, idx, stats, sampler, real) = real_fixture();
    let mut plain = SampleReader::new(idx.clone(), stats.clone(), &sampler, 4).expect("reader");
    let mut early = SampleReader::new(idx.clone(), stats.clone(), &sampler, 4)
        .expect("reader")
        .with_early_frames(4, 0.5);
    // The first episode of the real source has 15 frames: sample t is its frame t.
    let (mut moved, mut kept) = (0, 0);
    for t in 0..15u64 {
        let r = SampleRef {
            source: real,
            index: t,
            epoch: 0,
        };
        let e = early.read(0, r).expect("early");
        let want = early_frame(r, t as usize, 4, 0.5);
        assert_eq!(e.frame, want, "sample {t}");
        // A moved sample is its episode's frame `want` entire: images, state, chunk.
        let same = plain
            .read(
                0,
                SampleRef {
                    index: want as u64,
                    ..r
                },
            )
            .expect("plain");
        assert_eq!(e.frame, same.frame);
        assert_eq!(e.state, same.state, "sample {t}");
        assert_eq!(e.actions, same.actions, "sample {t}");
        assert_eq!(e.images.len(), same.images.len());
        for (a, b) in e.images.iter().zip(&same.images) {
            assert_eq!(a.rgb, b.rgb, "sample {t}");
        }
        if want != t as usize {
            moved += 1;
        } else {
            kept += 1;
        }
    }
    assert!(moved > 0 && kept > 4, "moved {moved}, kept {kept}");
}
