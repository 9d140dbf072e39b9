//! The scripted experts: a few seeds per task succeed, Easy and Hard; rollouts are
//! deterministic; the other embodiments do the tasks that suit them; the operator options
//! (hesitation, corrections, latency) still succeed.

use joyra_deploy::sim::env::EnvConfig;
use joyra_deploy::sim::expert::{
    expert_failed_seeds, rollout, supported, ExpertError, ExpertOptions,
};
use joyra_deploy::sim::tasks::{Setting, Task};
use joyra_model::action_space::Embodiment;

fn quiet() -> ExpertOptions {
    ExpertOptions {
        record_scenes: false,
        ..ExpertOptions::default()
    }
}

#[test]
fn experts_succeed_on_a_few_seeds_per_task() {
    for task in Task::ALL {
        for setting in Setting::ALL {
            let mut ok = 0;
            for seed in 0..3 {
                let r = rollout(
                    &EnvConfig::new(task, setting, seed, Embodiment::G1Gripper),
                    &quiet(),
                )
                .unwrap();
                if r.success {
                    ok += 1;
                    assert_eq!(r.score, 1.0);
                }
            }
            assert!(ok >= 2, "{task} {setting}: {ok}/3");
        }
    }
}

#[test]
fn rollouts_are_deterministic_and_carry_subtasks() {
    let cfg = EnvConfig::new(Task::Mouse, Setting::Hard, 4, Embodiment::G1Gripper);
    let a = rollout(&cfg, &ExpertOptions::default()).unwrap();
    let b = rollout(&cfg, &ExpertOptions::default()).unwrap();
    assert_eq!(a, b);
    assert!(a
        .frames
        .iter()
        .all(|f| f.scene.is_some() && !f.cameras.is_empty()));
    let subtasks: std::collections::BTreeSet<_> =
        a.frames.iter().map(|f| f.subtask.as_str()).collect();
    assert!(subtasks.contains("grasp the mouse"), "{subtasks:?}");
    assert!(subtasks.len() >= 4);
}

#[test]
fn other_embodiments_do_the_one_arm_tasks() {
    for emb in [
        Embodiment::G1Dexterous,
        Embodiment::SingleArmGripper,
        Embodiment::HumanHand,
    ] {
        for task in [Task::Mouse, Task::Headphones] {
            let r = rollout(&EnvConfig::new(task, Setting::Easy, 1, emb), &quiet()).unwrap();
            assert!(r.success, "{emb:?} {task}: {:?}", r.rubric);
            let mask = emb.mask();
            for f in &r.frames {
                for (i, v) in f.action.iter().enumerate() {
                    if !mask[i] {
                        assert_eq!(*v, 0.0);
                    }
                }
            }
        }
    }
    assert!(!supported(Task::Remedy, Embodiment::HumanHand));
    let e = rollout(
        &EnvConfig::new(
            Task::FoodScraps,
            Setting::Easy,
            0,
            Embodiment::SingleArmGripper,
        ),
        &quiet(),
    )
    .unwrap_err();
    assert!(matches!(e, ExpertError::Unsupported { .. }));
}

#[test]
fn the_operator_model_still_succeeds_and_differs() {
    let cfg = EnvConfig::new(Task::Cup, Setting::Easy, 2, Embodiment::G1Gripper);
    let clean = rollout(&cfg, &quiet()).unwrap();
    let mut real = ExpertOptions::real(9);
    real.record_scenes = false;
    let noisy = rollout(&cfg, &real).unwrap();
    assert!(noisy.success, "{:?}", noisy.rubric);
    assert_ne!(clean.frames.len(), noisy.frames.len());
}

#[test]
fn failed_seeds_are_listed() {
    let failed = expert_failed_seeds(Task::Mouse, Setting::Easy, Embodiment::G1Gripper, 3).unwrap();
    assert!(failed.iter().all(|s| *s < 3));
}

/// The grasp-distance diagnostic: replaying the Mouse expert's actions, the hand starts far
/// from every grasp site, comes within the capture radius, and grasps once the gripper closes
/// there; before the first tick the world has seen no grasp.
#[test]
fn the_expert_comes_within_the_capture_radius_and_grasps() {
    use joyra_deploy::sim::env::Env;
    use joyra_deploy::sim::world::CAPTURE_RADIUS_M;
    let cfg = EnvConfig::new(Task::Mouse, Setting::Easy, 3, Embodiment::G1Gripper);
    let demo = rollout(&cfg, &ExpertOptions::default()).expect("expert runs");
    assert!(demo.success);
    let mut env = Env::new(cfg).expect("env");
    let start = env.nearest_grasp_site_m().expect("the mouse is free");
    assert!(start > 2.0 * CAPTURE_RADIUS_M, "start {start}");
    assert_eq!(env.world.grasps(), 0);
    let mut closest = start;
    for f in &demo.frames {
        env.step(&f.action).expect("step");
        if let Some(d) = env.nearest_grasp_site_m() {
            closest = closest.min(d);
        }
    }
    assert!(closest <= CAPTURE_RADIUS_M, "closest {closest}");
    assert!(env.world.grasps() >= 1);
}

/// DART noise: the robot is pushed off the expert's path during transport moves while the
/// frames keep the clean command. On the first move (the reach above the mouse) the recorded
/// actions are the clean rollout's, bit for bit, while the states drift from the clean ones;
/// the demonstration still succeeds on most seeds, and it is deterministic.
#[test]
fn dart_noise_moves_the_robot_and_records_the_clean_command() {
    let dart = ExpertOptions {
        dart_noise_m: 0.03,
        ..quiet()
    };
    let mut successes = 0;
    for seed in 0..4 {
        let cfg = EnvConfig::new(Task::Mouse, Setting::Easy, seed, Embodiment::G1Gripper);
        let clean = rollout(&cfg, &quiet()).unwrap();
        let noisy = rollout(&cfg, &dart).unwrap();
        assert_eq!(
            noisy,
            rollout(&cfg, &dart).unwrap(),
            "seed {seed}: not deterministic"
        );
        // The reach above the mouse takes more than 8 ticks at the expert's speed.
        for t in 0..8 {
            assert_eq!(
                clean.frames[t].action, noisy.frames[t].action,
                "seed {seed}, tick {t}: the recorded action is not the clean command"
            );
        }
        let drift = (4..8)
            .map(|t| {
                clean.frames[t]
                    .state
                    .iter()
                    .zip(&noisy.frames[t].state)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max)
            })
            .fold(0.0f32, f32::max);
        assert!(drift > 0.003, "seed {seed}: the state drifted only {drift}");
        successes += usize::from(noisy.success);
    }
    assert!(successes >= 3, "{successes} of 4 DART demos succeed");
}
