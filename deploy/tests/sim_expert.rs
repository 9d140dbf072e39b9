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
