//! The action pipeline end to end, without a learned model: what a policy trained on the
//! generated data would have to output, pushed through the same path a policy's output takes
//! (normalise with the data set's statistics → the model's [−1, 1] → denormalise → the robot's
//! QP IK through `Env::step`), must still solve every task. If this fails, no amount of
//! training can succeed, so it guards the data ↔ evaluation contract: the recorded state is
//! what the evaluation env reports at the same tick, and the recorded actions, after the
//! normalisation round trip, drive the robot to success. Every action form is checked: absolute,
//! relative arm poses (offsets from the frame's state, what training prepares) with pooled
//! statistics, and relative with per-step statistics.

use joyra_deploy::datagen::{self, GenerateOptions, Setting};
use joyra_deploy::sim::env::{Env, EnvConfig};
use joyra_deploy::sim::tasks::Task;
use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::normalize::NORM_BOUND;
use joyra_sampler::episode::Source;
use joyra_sampler::index::{
    compute_stats, compute_stats_per_step, compute_stats_with, DatasetIndex,
};
use joyra_sampler::mcap_io::EpisodeFile;

const SIZE: u32 = 16;
const EPISODES: usize = 3;

#[test]
fn recorded_actions_through_the_normalisation_round_trip_solve_every_task() {
    let dir = tempfile::tempdir().expect("dir");
    for source in [Source::Sim, Source::Real] {
        let o = GenerateOptions::new(source, dir.path().to_path_buf())
            .tasks_all()
            .episodes(EPISODES)
            .seed(11)
            .settings(&[Setting::Easy])
            .image_size(SIZE)
            .progress(false);
        datagen::generate(&o).expect("generate");
    }
    let index = DatasetIndex::build(dir.path(), false).expect("index");
    let absolute = compute_stats(&index).expect("stats");
    let relative = compute_stats_with(&index, Some(16)).expect("relative stats");
    let per_step = compute_stats_per_step(&index, 16).expect("per-step stats");
    assert!(!absolute.relative_actions && relative.relative_actions);
    assert!(
        per_step.embodiments[&Embodiment::G1Gripper]
            .action_steps
            .len()
            == 16
    );
    let mut replayed = 0;
    for ((form, stats), task) in [
        ("absolute", &absolute),
        ("relative", &relative),
        ("relative per step", &per_step),
    ]
    .into_iter()
    .flat_map(|s| Task::ALL.into_iter().map(move |t| (s, t)))
    {
        let path = datagen::file_path(dir.path(), Source::Sim, task.name(), Setting::Easy);
        let file = EpisodeFile::open(&path).expect("open");
        for ep in file.read_all().expect("read") {
            if ep.meta.embodiment != Embodiment::G1Gripper {
                continue;
            }
            let mut cfg = EnvConfig::new(task, Setting::Easy, ep.meta.seed, Embodiment::G1Gripper);
            cfg.image_size = SIZE;
            let mut env = Env::new(cfg).expect("env");
            let mut worst_state = 0.0f32;
            for (k, frame) in ep.frames.iter().enumerate() {
                let obs = env.observation();
                for (i, (a, b)) in obs.state.iter().zip(&frame.state).enumerate() {
                    let d = (a - b).abs();
                    assert!(
                        d < 1e-4,
                        "{task} seed {}: tick {k} state dim {i}: env {a}, recorded {b}",
                        ep.meta.seed
                    );
                    worst_state = worst_state.max(d);
                }
                // The chunk training prepares at this frame (the next 16 recorded actions,
                // fewer at the episode's end), through the round trip; its first row drives.
                let mut a: Vec<f32> = ep.frames[k..(k + 16).min(ep.frames.len())]
                    .iter()
                    .flat_map(|f| f.action.iter().copied())
                    .collect();
                stats
                    .encode_actions(Embodiment::G1Gripper, &obs.state, &mut a)
                    .expect("encode");
                assert!(a.iter().all(|v| (-NORM_BOUND..=NORM_BOUND).contains(v)));
                stats
                    .decode_actions(Embodiment::G1Gripper, &obs.state, &mut a)
                    .expect("decode");
                let mut act = [0.0f32; ACTION_DIM];
                act.copy_from_slice(&a[..ACTION_DIM]);
                if env.step(&act).expect("step").done {
                    break;
                }
            }
            assert!(
                env.success(),
                "{task} seed {} ({form}): the recorded demo after the normalisation round trip fails: {:?}",
                ep.meta.seed,
                env.rubric()
            );
            replayed += 1;
        }
    }
    assert_eq!(replayed, 3 * Task::ALL.len() * EPISODES);
}
