//! The step API: determinism, bad input, embodiments, observations, the world's rules.

use joyra_deploy::sim::env::{Env, EnvConfig, SimError};
use joyra_deploy::sim::tasks::{ParseError, Setting, Task};
use joyra_model::action_space::{Embodiment, ACTION_DIM};

#[test]
fn names_parse_and_bad_names_list_the_valid_ones() {
    for t in Task::ALL {
        assert_eq!(t.name().parse::<Task>().unwrap(), t);
    }
    assert_eq!("Food Scraps".parse::<Task>().unwrap(), Task::FoodScraps);
    let e = "toast".parse::<Task>().unwrap_err();
    assert!(matches!(e, ParseError::UnknownTask { .. }));
    let msg = e.to_string();
    for t in Task::ALL {
        assert!(msg.contains(t.name()), "{msg}");
    }
    assert_eq!("HARD".parse::<Setting>().unwrap(), Setting::Hard);
    let msg = "medium".parse::<Setting>().unwrap_err().to_string();
    assert!(
        msg.contains("easy") && msg.contains("hard") && msg.contains("medium"),
        "{msg}"
    );
}

#[test]
fn rubrics_are_the_papers() {
    assert_eq!(Task::Croissant.rubric_items().len(), 5);
    assert_eq!(Task::FoodScraps.rubric_items().len(), 3);
    assert_eq!(Task::Remedy.rubric_items().len(), 2);
    assert_eq!(
        Task::Headphones.rubric_items(),
        &["Pick up the headphones and hang them on the bracket."]
    );
}

#[test]
fn bad_configs_are_errors() {
    let mut c = EnvConfig::new(Task::Mouse, Setting::Easy, 0, Embodiment::G1Gripper);
    c.image_size = 1000;
    assert!(matches!(
        Env::new(c),
        Err(SimError::ImageSize { got: 1000 })
    ));
    let c = EnvConfig::new(Task::Remedy, Setting::Easy, 0, Embodiment::HumanHand);
    let e = Env::new(c).unwrap_err();
    assert!(matches!(e, SimError::UnsupportedEmbodiment { .. }));
    assert!(e.to_string().contains("g1_gripper"));
}

#[test]
fn non_finite_action_is_an_error() {
    let mut env = Env::new(EnvConfig::new(
        Task::Cup,
        Setting::Easy,
        1,
        Embodiment::G1Gripper,
    ))
    .unwrap();
    let mut a = env.state();
    a[7] = f32::NAN;
    let e = env.step(&a).unwrap_err();
    assert!(e.to_string().contains("right_arm_pose"), "{e}");
    // Unrealised dimensions are ignored.
    let mut a = env.state();
    a[30] = f32::NAN;
    env.step(&a).unwrap();
}

#[test]
fn same_seed_same_world_different_seed_different_world() {
    for task in Task::ALL {
        for setting in Setting::ALL {
            let a = Env::new(EnvConfig::new(task, setting, 5, Embodiment::G1Gripper)).unwrap();
            let b = Env::new(EnvConfig::new(task, setting, 5, Embodiment::G1Gripper)).unwrap();
            let c = Env::new(EnvConfig::new(task, setting, 6, Embodiment::G1Gripper)).unwrap();
            assert_eq!(a.observation(), b.observation(), "{task} {setting}");
            assert_eq!(a.instruction(), b.instruction());
            assert_ne!(
                a.observation().scene,
                c.observation().scene,
                "{task} {setting}"
            );
        }
    }
}

#[test]
fn hard_differs_from_easy_in_look() {
    let e = Env::new(EnvConfig::new(
        Task::Mouse,
        Setting::Easy,
        3,
        Embodiment::G1Gripper,
    ))
    .unwrap();
    let h = Env::new(EnvConfig::new(
        Task::Mouse,
        Setting::Hard,
        3,
        Embodiment::G1Gripper,
    ))
    .unwrap();
    assert_ne!(e.world.appearance, h.world.appearance);
    assert!(h
        .world
        .objects
        .iter()
        .any(|o| o.name.starts_with("clutter_")));
    assert!(!e
        .world
        .objects
        .iter()
        .any(|o| o.name.starts_with("clutter_")));
}

#[test]
fn holding_still_keeps_the_state_and_scores_nothing() {
    for emb in Embodiment::ALL {
        let mut env = Env::new(EnvConfig::new(Task::Mouse, Setting::Easy, 2, emb)).unwrap();
        let s0 = env.state();
        let mask = emb.mask();
        for (i, v) in s0.iter().enumerate() {
            if !mask[i] {
                assert_eq!(*v, 0.0, "{emb:?} unrealised dim {i}");
            }
        }
        for _ in 0..20 {
            let r = env.step(&s0).unwrap();
            assert!(!r.done);
        }
        let s1 = env.state();
        for i in 0..ACTION_DIM {
            assert!(
                (s0[i] - s1[i]).abs() < 2e-3,
                "{emb:?} dim {i}: {} -> {}",
                s0[i],
                s1[i]
            );
        }
        assert_eq!(env.rubric_score(), 0.0);
        assert!(!env.success());
    }
}

#[test]
fn observation_has_cameras_of_the_asked_size() {
    let mut c = EnvConfig::new(Task::Cup, Setting::Easy, 0, Embodiment::G1Gripper);
    c.image_size = 128;
    c.wrist_cameras = true;
    let env = Env::new(c).unwrap();
    let o = env.observation();
    assert_eq!(o.cameras.len(), 3);
    assert_eq!(o.cameras[0].name, "head");
    assert!(o.cameras.iter().all(|c| c.width == 128 && c.height == 128));
    assert!(o.scene.primitives.len() > 10);
    assert!(!o.instruction.is_empty());
}
