//! `joyra data generate` through the library: determinism (same seed → same bytes), files
//! that the sampler's reader and Python's `mcap` read back, what each source adds, and clear
//! errors on bad input.

use std::path::Path;

use joyra_deploy::cli::{generate_options, GenerateArgs};
use joyra_deploy::datagen::{
    self, file_path, generate_one, DatagenError, GenerateOptions, Setting,
};
use joyra_model::action_space::{Embodiment, RIGHT_GRIPPER, RIGHT_HAND};
use joyra_sampler::episode::Source;
use joyra_sampler::mcap_io::EpisodeFile;

const SIZE: u32 = 16;

fn opts(source: Source, dir: &Path, task: &str) -> GenerateOptions {
    GenerateOptions::new(source, dir.to_path_buf())
        .tasks(&[task])
        .episodes(1)
        .seed(5)
        .settings(&[Setting::Hard])
        .image_size(SIZE)
        .progress(false)
}

#[test]
fn same_seed_gives_the_same_bytes_for_every_source() {
    for source in Source::ALL {
        let (a, b) = (
            tempfile::tempdir().expect("dir"),
            tempfile::tempdir().expect("dir"),
        );
        let ra = datagen::generate(&opts(source, a.path(), "mouse")).expect("generate");
        datagen::generate(&opts(source, b.path(), "mouse")).expect("generate");
        assert_eq!(ra.files.len(), 1);
        let fa = std::fs::read(&ra.files[0]).expect("read");
        let fb = std::fs::read(file_path(b.path(), source, "mouse", Setting::Hard)).expect("read");
        assert!(fa.len() > 1000, "{source:?}: {} bytes", fa.len());
        assert!(fa == fb, "{source:?}: two runs with one seed differ");
        let c = tempfile::tempdir().expect("dir");
        datagen::generate(&opts(source, c.path(), "mouse").seed(6)).expect("generate");
        let fc = std::fs::read(file_path(c.path(), source, "mouse", Setting::Hard)).expect("read");
        assert!(fa != fc, "{source:?}: another seed gave the same bytes");
    }
}

#[test]
fn the_sampler_reads_back_what_was_generated() {
    let dir = tempfile::tempdir().expect("dir");
    for source in Source::ALL {
        let o = opts(source, dir.path(), "cup");
        let report = datagen::generate(&o).expect("generate");
        let file = EpisodeFile::open(&report.files[0]).expect("open");
        file.verify().expect("verify");
        let read = file.read_all().expect("read");
        let made = generate_one(source, "cup", Setting::Hard, 5, &o).expect("generate");
        assert_eq!(read.len(), made.len(), "{source:?}");
        for (r, m) in read.iter().zip(&made) {
            assert!(
                r == &m.episode,
                "{source:?}: episode {} differs after the round trip",
                m.episode.meta.episode_id
            );
        }
        assert_eq!(report.episodes, made.len());
    }
}

#[test]
fn sim_source_has_three_embodiments_with_their_masks_and_rendered_cameras() {
    let dir = tempfile::tempdir().expect("dir");
    let eps = generate_one(
        Source::Sim,
        "headphones",
        Setting::Easy,
        1,
        &opts(Source::Sim, dir.path(), "headphones"),
    )
    .expect("gen");
    let kinds: Vec<Embodiment> = eps.iter().map(|g| g.episode.meta.embodiment).collect();
    assert_eq!(
        kinds,
        vec![
            Embodiment::G1Gripper,
            Embodiment::G1Dexterous,
            Embodiment::SingleArmGripper
        ]
    );
    for g in &eps {
        let ep = &g.episode;
        assert_eq!(ep.meta.action_mask, ep.meta.embodiment.mask().to_vec());
        assert_eq!(ep.meta.cameras[0].name, "head");
        assert!(ep.frames.len() > 20);
        for f in &ep.frames {
            assert_eq!(f.images.len(), ep.meta.cameras.len());
            assert_eq!(f.images[0].rgb.len(), (SIZE * SIZE * 3) as usize);
            assert!(!f.subtask.is_empty());
            for (i, (&m, &v)) in ep.meta.action_mask.iter().zip(&f.action).enumerate() {
                assert!(m || v == 0.0, "unrealised dim {i} is {v}");
            }
        }
        // The arm moves: the realised pose dims change over the episode.
        let first = &ep.frames[0].state;
        let last = &ep.frames[ep.frames.len() - 1].state;
        assert!(
            (6..9).any(|i| (first[i] - last[i]).abs() > 0.02),
            "right arm did not move"
        );
    }
}

#[test]
fn real_source_adds_noise_latency_and_calibration_error() {
    let dir = tempfile::tempdir().expect("dir");
    let o = opts(Source::Real, dir.path(), "mouse");
    let real = &generate_one(Source::Real, "mouse", Setting::Hard, 5, &o).expect("real")[0].episode;
    let sim = &generate_one(Source::Sim, "mouse", Setting::Hard, 5, &o).expect("sim")[0].episode;
    assert_eq!(real.meta.embodiment, Embodiment::G1Gripper);
    // Calibration error: the recorded extrinsics are off the truth by millimetres to centimetres.
    let (rt, st) = (
        real.meta.cameras[0].base_from_camera_translation,
        sim.meta.cameras[0].base_from_camera_translation,
    );
    let d = ((rt[0] - st[0]).powi(2) + (rt[1] - st[1]).powi(2) + (rt[2] - st[2]).powi(2)).sqrt();
    assert!(d > 1e-4 && d < 0.08, "calibration offset {d} m");
    assert_eq!(real.meta.cameras[0].fx, sim.meta.cameras[0].fx);
    // Sensor noise: the state is not the clean state of the executed motion.
    assert!(real.frames.iter().any(|f| f.state[6] != 0.0));
    assert!(real.frames[0].state[6] != sim.frames[0].state[6]);
    // Hesitation, corrections and latency change the demo: it is not the clean one re-timed.
    assert_ne!(
        real.frames.len(),
        sim.frames.len(),
        "the operator model changed nothing"
    );
    // Images carry noise: two equal-looking frames are not byte-identical to the clean render.
    assert_ne!(real.frames[0].images[0].rgb, sim.frames[0].images[0].rgb);
}

#[test]
fn human_source_is_the_hand_retargeted_to_the_g1_layout() {
    let dir = tempfile::tempdir().expect("dir");
    let o = opts(Source::Human, dir.path(), "cup");
    let ep = &generate_one(Source::Human, "cup", Setting::Easy, 2, &o).expect("human")[0].episode;
    assert_eq!(ep.meta.embodiment, Embodiment::HumanHand);
    assert!(ep.meta.action_mask[RIGHT_GRIPPER.start]);
    assert!(RIGHT_HAND.range().all(|i| ep.meta.action_mask[i]));
    assert!(!ep.meta.action_mask[0], "no left arm");
    let mut saw_closed = false;
    for f in &ep.frames {
        let mean: f32 = f.action[RIGHT_HAND.range()].iter().sum::<f32>() / 6.0;
        assert!((f.action[RIGHT_GRIPPER.start] - (1.0 - mean)).abs() < 1e-6);
        saw_closed |= mean > 0.5;
    }
    assert!(saw_closed, "the hand never closed");
    let subtasks: std::collections::BTreeSet<&str> =
        ep.frames.iter().map(|f| f.subtask.as_str()).collect();
    assert!(subtasks.len() >= 3, "{subtasks:?}");
}

#[test]
fn web_source_asks_about_what_was_rendered() {
    let dir = tempfile::tempdir().expect("dir");
    let o = opts(Source::Web, dir.path(), "remedy").image_size(64);
    let ep = &generate_one(Source::Web, "remedy", Setting::Easy, 0, &o).expect("web")[0].episode;
    assert!(ep.meta.action_mask.iter().all(|m| !m));
    assert_eq!(ep.frames.len(), joyra_deploy::datagen::web::VIEWS);
    let answers = |q: &str| {
        ep.vqa
            .iter()
            .filter(|p| p.question.starts_with(q))
            .map(|p| p.answer.clone())
            .collect::<Vec<_>>()
    };
    let points = answers("Point to");
    assert!(!points.is_empty());
    for p in &points {
        assert_eq!(p.matches("<loc_").count(), 2, "{p}");
    }
    for b in answers("Detect") {
        assert_eq!(b.matches("<loc_").count(), 4, "{b}");
    }
    let counts = answers("How many");
    // The first view, before the arm reaches in, shows the bag and most of the 4–5 boxes.
    assert_eq!(counts.len(), ep.frames.len());
    let first: usize = counts[0].parse().expect("a count is a number");
    assert!((3..=6).contains(&first), "{counts:?}");
    assert!(
        counts
            .iter()
            .all(|c| c.parse::<usize>().map(|n| n >= 1).unwrap_or(false)),
        "{counts:?}"
    );
    let next = answers("The task is");
    assert!(
        next.iter().any(|a| a.contains("<loc_")),
        "trajectory answer"
    );
    assert!(
        next.iter().any(|a| a.contains("bag") || a == "done"),
        "next-subtask answer: {next:?}"
    );
    assert!(ep
        .vqa
        .iter()
        .any(|p| p.question.starts_with("Break the task")));
    // The caption lists the medicine boxes and the bag.
    let captions = answers("Describe");
    assert!(
        captions[0].contains(" box") && captions[0].contains("bag"),
        "{captions:?}"
    );
    // Remedy's labels name each box's colour: the colour answers must agree with them.
    for p in ep
        .vqa
        .iter()
        .filter(|p| p.question.starts_with("What colour is"))
    {
        assert!(
            p.question.contains(&format!(" {} ", p.answer)),
            "{} => {}",
            p.question,
            p.answer
        );
    }
    for p in &ep.vqa {
        println!("[{}] {} => {}", p.frame, p.question, p.answer);
    }
}

fn gen_args(source: &str, tasks: &str, setting: &str, out: &Path) -> GenerateArgs {
    GenerateArgs {
        source: source.into(),
        tasks: tasks.into(),
        episodes: 1,
        seed: 0,
        out: out.to_path_buf(),
        setting: setting.into(),
        size: SIZE,
        wrist_cameras: false,
        embodiments: "all".into(),
        dart_noise: 0.0,
        quiet: true,
    }
}

#[test]
fn bad_input_is_a_clear_error() {
    let dir = tempfile::tempdir().expect("dir");
    let e = generate_options(&gen_args("youtube", "all", "both", dir.path())).unwrap_err();
    assert!(
        matches!(e, DatagenError::UnknownSource { .. }) && e.to_string().contains("youtube"),
        "{e}"
    );
    let e = generate_options(&gen_args("sim", "cup,laundry", "both", dir.path())).unwrap_err();
    assert!(
        matches!(e, DatagenError::UnknownTask { .. }) && e.to_string().contains("laundry"),
        "{e}"
    );
    let e = generate_options(&gen_args("sim", "cup", "medium", dir.path())).unwrap_err();
    assert!(matches!(e, DatagenError::UnknownSetting { .. }), "{e}");
    let e = generate_options(&gen_args("sim", ",", "easy", dir.path())).unwrap_err();
    assert!(
        matches!(
            e,
            DatagenError::BadOption {
                option: "--tasks",
                ..
            }
        ),
        "{e}"
    );
    let mut a = gen_args("real", "cup", "easy", dir.path());
    a.embodiments = "g1_gripper".into();
    let e = generate_options(&a).unwrap_err();
    assert!(
        e.to_string().contains("--embodiments") && e.to_string().contains("real"),
        "{e}"
    );
    let mut a = gen_args("sim", "cup", "easy", dir.path());
    a.embodiments = "g1_gripper,human_hand".into();
    let e = generate_options(&a).unwrap_err();
    assert!(e.to_string().contains("human_hand"), "{e}");
    a.embodiments = "g1_gripper,tentacle".into();
    let e = generate_options(&a).unwrap_err();
    assert!(e.to_string().contains("tentacle"), "{e}");
    a.embodiments = "g1_gripper".into();
    let only = generate_options(&a).expect("options");
    assert_eq!(only.embodiments, vec![Embodiment::G1Gripper]);
    let mut a = gen_args("sim", "cup", "easy", dir.path());
    a.dart_noise = 0.5;
    let e = generate_options(&a).unwrap_err();
    assert!(
        e.to_string().contains("--dart-noise") && e.to_string().contains("0.5"),
        "{e}"
    );
    a.dart_noise = f64::NAN;
    assert!(generate_options(&a).is_err());
    a.dart_noise = 0.02;
    assert_eq!(generate_options(&a).expect("options").dart_noise_m, 0.02);
    let mut a = gen_args("real", "cup", "easy", dir.path());
    a.dart_noise = 0.02;
    let e = generate_options(&a).unwrap_err();
    assert!(
        e.to_string().contains("--dart-noise") && e.to_string().contains("real"),
        "{e}"
    );
    let mut a = gen_args("sim", "cup", "easy", dir.path());
    a.episodes = 0;
    let e = datagen::generate(&generate_options(&a).expect("options")).unwrap_err();
    assert!(
        matches!(
            e,
            DatagenError::BadOption {
                option: "--episodes",
                ..
            }
        ),
        "{e}"
    );
    // An output "directory" that is a file.
    let file = dir.path().join("plain_file");
    std::fs::write(&file, b"x").expect("write");
    let e = datagen::generate(
        &generate_options(&gen_args("sim", "cup", "easy", &file)).expect("options"),
    )
    .unwrap_err();
    assert!(e.to_string().contains("plain_file"), "{e}");
    // Nothing half-written stays behind as a result.
    assert!(std::fs::metadata(&file)
        .map(|m| m.is_file())
        .unwrap_or(false));
}

#[test]
fn options_from_the_command_line_cover_all_tasks_and_both_settings() {
    let dir = tempfile::tempdir().expect("dir");
    let o = generate_options(&gen_args("web", "all", "both", dir.path())).expect("options");
    assert_eq!(o.resolved_tasks().expect("tasks").len(), 6);
    assert_eq!(o.settings, vec![Setting::Easy, Setting::Hard]);
    let o = generate_options(&gen_args("real", "cup, mouse", "hard", dir.path())).expect("options");
    assert_eq!(o.resolved_tasks().expect("tasks"), vec!["cup", "mouse"]);
}

/// Python's `mcap` package reads a generated file: topics, Foxglove image schema, messages.
#[test]
fn python_mcap_reads_a_generated_file() {
    let have = std::process::Command::new("python3")
        .args(["-c", "import mcap"])
        .output();
    match have {
        Ok(o) if o.status.success() => {}
        Ok(_) | Err(_) => {
            println!(
                "SKIPPED: python3 with the `mcap` package is not available (.ci/run installs it)"
            );
            return;
        }
    }
    let dir = tempfile::tempdir().expect("dir");
    let report = datagen::generate(&opts(Source::Sim, dir.path(), "cup")).expect("generate");
    let script = r#"
import sys, json
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    r = make_reader(f)
    schemas, topics, n, images = set(), set(), 0, 0
    for schema, channel, message in r.iter_messages():
        schemas.add(schema.name); topics.add(channel.topic); n += 1
        if schema.name == "foxglove.RawImage":
            m = json.loads(message.data); images += 1
            assert m["encoding"] == "rgb8", m["encoding"]
    md = [m for m in r.iter_metadata()]
print(json.dumps({"schemas": sorted(schemas), "topics": len(topics), "messages": n, "images": images, "metadata": len(md)}))
"#;
    let out = std::process::Command::new("python3")
        .args([
            "-c",
            script,
            report.files[0].to_str().expect("utf-8 temp path"),
        ])
        .output()
        .expect("python3 ran a moment ago");
    assert!(
        out.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("python printed JSON");
    assert!(
        v["schemas"]
            .as_array()
            .expect("list")
            .iter()
            .any(|s| s == "foxglove.RawImage"),
        "{v}"
    );
    assert_eq!(
        v["metadata"], 3,
        "one metadata record per episode (3 embodiments): {v}"
    );
    assert_eq!(v["images"].as_u64(), Some(report.frames as u64), "{v}");
}

/// The recorded demos meet the world's own rubric (on the one-object tasks, for the G1 and the
/// human hand; the experts' full success table is the sim's own command).
#[test]
fn recorded_demos_pass_the_rubric_of_the_pick_and_place_tasks() {
    let mut failures = Vec::new();
    for task in ["headphones", "mouse"] {
        for seed in 0..2 {
            let t = joyra_deploy::datagen::rollout::rollout(
                task,
                Setting::Hard,
                seed,
                if seed == 0 {
                    Embodiment::G1Gripper
                } else {
                    Embodiment::HumanHand
                },
                SIZE,
                false,
                &Default::default(),
            )
            .expect("rollout");
            if !t.success {
                failures.push((task, seed));
            }
        }
    }
    assert!(failures.is_empty(), "expert failed on {failures:?}");
}

/// With wrist cameras on, every camera of the G1 is rendered in every frame and described in
/// the metadata (intrinsics and the true extrinsics of the first frame).
#[test]
fn wrist_cameras_are_rendered_and_described() {
    let dir = tempfile::tempdir().expect("dir");
    let mut o = opts(Source::Sim, dir.path(), "mouse");
    o.wrist_cameras = true;
    let eps = generate_one(Source::Sim, "mouse", Setting::Easy, 0, &o).expect("sim");
    let g1 = &eps[0].episode;
    let names: Vec<&str> = g1.meta.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, vec!["head", "left_wrist", "right_wrist"]);
    for c in &g1.meta.cameras {
        assert!(c.fx > 0.0 && c.width == SIZE);
        let q = c.base_from_camera_rotation_xyzw;
        let n = (q.iter().map(|x| x * x).sum::<f64>()).sqrt();
        assert!((n - 1.0).abs() < 1e-9, "unit quaternion: {q:?}");
    }
    for f in &g1.frames {
        assert_eq!(f.images.len(), 3);
    }
    // The right wrist camera moves with the arm: its view changes over the demo.
    let first = &g1.frames[0].images[2].rgb;
    assert!(g1.frames.iter().any(|f| &f.images[2].rgb != first));
}

/// Regression: `joyra quickstart` (all tasks) failed at training because the human source
/// wrote an empty MCAP file for each two-arm task it cannot do, which the dataset index
/// refuses. A source that cannot do a task now writes no file, and the directory indexes.
#[test]
fn a_source_that_cannot_do_a_task_writes_no_file_and_the_directory_indexes() {
    let dir = tempfile::tempdir().expect("tempdir");
    // A stale file of an earlier run must not survive either.
    let stale = file_path(dir.path(), Source::Human, "food_scraps", Setting::Hard);
    std::fs::write(&stale, b"stale").expect("write stale file");
    let report = datagen::generate(
        &GenerateOptions::new(Source::Human, dir.path().to_path_buf())
            .tasks(&["food_scraps", "mouse"])
            .episodes(1)
            .seed(5)
            .settings(&[Setting::Hard])
            .image_size(SIZE)
            .progress(false),
    )
    .expect("generate");
    assert_eq!(
        report.files,
        vec![file_path(dir.path(), Source::Human, "mouse", Setting::Hard)]
    );
    assert!(!stale.exists(), "no file for the two-arm task");
    let index = joyra_sampler::index::DatasetIndex::build(dir.path(), false)
        .expect("the directory indexes without --skip-bad");
    assert!(index.source_len(Source::Human) > 0);
}
