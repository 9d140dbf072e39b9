//! Unified action space and normalisation: pose ↔ camera-frame round trips (near π too),
//! axis-angle continuity, group helpers, and the normalisation rules.

use joyra_model::action_space::*;
use joyra_model::normalize::{
    DimStats, EmbodimentStats, NormError, NormStats, Quantity, NORM_BOUND,
};
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use proptest::prelude::*;

fn rotation_distance(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.angle_to(b)
}

fn camera() -> Isometry3<f64> {
    Isometry3::new(Vector3::new(0.1, -0.05, 1.3), Vector3::new(2.2, 0.1, -0.3))
}

proptest! {
    #[test]
    fn pose_camera_round_trip(
        t in prop::array::uniform3(-1.0f64..1.0),
        axis in prop::array::uniform3(-1.0f64..1.0),
        angle in 0.0f64..std::f64::consts::PI,
        cam_t in prop::array::uniform3(-2.0f64..2.0),
        cam_r in prop::array::uniform3(-3.0f64..3.0),
    ) {
        let a = Vector3::from(axis);
        prop_assume!(a.norm() > 1e-3);
        let base_from_ee = Isometry3::new(Vector3::from(t), a.normalize() * angle);
        let base_from_camera = Isometry3::new(Vector3::from(cam_t), Vector3::from(cam_r));
        let v = camera_vec_from_pose(&base_from_camera, &base_from_ee);
        let back = pose_from_camera_vec(&base_from_camera, &v);
        prop_assert!((back.translation.vector - base_from_ee.translation.vector).norm() < 1e-9);
        prop_assert!(rotation_distance(&back.rotation, &base_from_ee.rotation) < 1e-9);
        // The axis-angle part never exceeds π.
        prop_assert!(Vector3::new(v[3], v[4], v[5]).norm() <= std::f64::consts::PI + 1e-9);
    }

    #[test]
    fn pose_round_trip_near_pi_through_f32_vector(
        axis in prop::array::uniform3(-1.0f64..1.0),
        eps in -1e-3f64..1e-3,
    ) {
        let a = Vector3::from(axis);
        prop_assume!(a.norm() > 1e-2);
        // Camera-frame rotations within 1e-3 rad of π, both sides.
        let base_from_camera = camera();
        let camera_from_ee = Isometry3::new(Vector3::new(0.2, 0.1, 0.5), a.normalize() * (std::f64::consts::PI + eps));
        let base_from_ee = base_from_camera * camera_from_ee;
        let mut vector = vec![0.0f32; ACTION_DIM];
        write_arm_pose(&mut vector, RIGHT_ARM_POSE, &base_from_camera, &base_from_ee, None).unwrap();
        let back = read_arm_pose(&vector, RIGHT_ARM_POSE, &base_from_camera).unwrap();
        // f32 storage: 1e-6-level error.
        prop_assert!((back.translation.vector - base_from_ee.translation.vector).norm() < 1e-5);
        prop_assert!(rotation_distance(&back.rotation, &base_from_ee.rotation) < 1e-5);
    }
}

#[test]
fn continuity_across_pi_removes_the_jump() {
    let base_from_camera = Isometry3::identity();
    let mut prev: Option<Vec<f32>> = None;
    let mut max_step = 0.0f32;
    let mut max_raw_step = 0.0f64;
    let mut prev_raw: Option<[f64; 6]> = None;
    // Rotate about z from 3.0 to 3.3 rad: crosses π.
    for i in 0..=30 {
        let angle = 3.0 + 0.01 * f64::from(i);
        let pose = Isometry3::new(Vector3::zeros(), Vector3::z() * angle);
        let raw = camera_vec_from_pose(&base_from_camera, &pose);
        if let Some(p) = prev_raw {
            max_raw_step = max_raw_step.max((raw[5] - p[5]).abs());
        }
        prev_raw = Some(raw);
        let mut v = vec![0.0f32; ACTION_DIM];
        write_arm_pose(
            &mut v,
            LEFT_ARM_POSE,
            &base_from_camera,
            &pose,
            prev.as_deref().map(|p| &p[0..6]),
        )
        .unwrap();
        if let Some(p) = &prev {
            max_step = max_step.max((v[5] - p[5]).abs());
        }
        // Still the same rotation.
        let back = read_arm_pose(&v, LEFT_ARM_POSE, &base_from_camera).unwrap();
        assert!(back.rotation.angle_to(&pose.rotation) < 1e-5);
        prev = Some(v);
    }
    assert!(
        max_raw_step > 6.0,
        "the raw vector should jump by ~2π at π, got {max_raw_step}"
    );
    assert!(
        max_step < 0.011,
        "the continuous vector steps by 0.01, got {max_step}"
    );
    let last = prev.unwrap();
    assert!(
        (last[5] - 3.3).abs() < 1e-5,
        "ends at 3.3 rad about +z, got {}",
        last[5]
    );
}

#[test]
fn continuous_axis_angle_keeps_identity() {
    assert_eq!(
        continuous_axis_angle([3.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        [0.0, 0.0, 0.0]
    );
}

#[test]
fn group_helpers_check_lengths() {
    let mut v = vec![0.0f32; ACTION_DIM];
    write_group(&mut v, LEFT_GRIPPER, &[0.7]).unwrap();
    assert_eq!(read_group(&v, LEFT_GRIPPER).unwrap(), &[0.7]);
    assert_eq!(v.iter().filter(|x| **x != 0.0).count(), 1);
    assert_eq!(
        write_group(&mut v, LEFT_HAND, &[0.0; 3]),
        Err(ActionSpaceError::GroupLength {
            group: "left_hand",
            expected: 6,
            got: 3
        })
    );
    assert_eq!(
        read_group(&v[..10], LEFT_HAND),
        Err(ActionSpaceError::VectorLength { got: 10 })
    );
    assert_eq!(
        write_group(&mut v, RIGHT_GRIPPER, &[f32::NAN]),
        Err(ActionSpaceError::NonFinite {
            group: "right_gripper",
            offset: 0
        })
    );
    let id = Isometry3::identity();
    assert!(matches!(
        write_arm_pose(&mut v, LEFT_HAND, &id, &id, None),
        Err(ActionSpaceError::NotAPoseGroup {
            group: "left_hand",
            ..
        })
    ));
    assert_eq!(Arm::Left.pose_group(), LEFT_ARM_POSE);
    assert_eq!(Arm::Right.hand_group(), RIGHT_HAND);
    let m = Embodiment::SingleArmGripper.mask_f32();
    assert_eq!(m.iter().sum::<f32>(), 7.0);
    assert_eq!(m[13], 1.0);
    assert_eq!(m[12], 0.0);
}

fn stats_for_test() -> NormStats {
    let mut e = EmbodimentStats::default();
    for (i, s) in e.action.iter_mut().enumerate() {
        *s = DimStats {
            q01: -0.5 + i as f32 * 0.01,
            q99: 0.8 + i as f32 * 0.02,
            mean: 0.1,
            std: 0.3,
        };
    }
    // A gripper that never moves: degenerate.
    e.action[RIGHT_GRIPPER.start] = DimStats {
        q01: 0.4,
        q99: 0.4,
        mean: 0.4,
        std: 0.0,
    };
    let mut n = NormStats::new();
    n.insert(Embodiment::SingleArmGripper, e);
    n
}

proptest! {
    #[test]
    fn normalisation_round_trip_within_bound(values in prop::collection::vec(-30.0f32..30.0, ACTION_DIM * 2)) {
        let stats = stats_for_test();
        let e = Embodiment::SingleArmGripper;
        let table = &stats.embodiments[&e].action;
        let mut x = values.clone();
        stats.normalize(e, Quantity::Action, &mut x).unwrap();
        prop_assert!(x.iter().all(|v| (-NORM_BOUND..=NORM_BOUND).contains(v)));
        stats.denormalize(e, Quantity::Action, &mut x).unwrap();
        let mask = e.mask();
        for (i, (orig, back)) in values.iter().zip(&x).enumerate() {
            let d = i % ACTION_DIM;
            let s = table[d];
            if !mask[d] {
                prop_assert_eq!(*back, 0.0);
            } else if s.is_degenerate() {
                prop_assert_eq!(*back, s.mean);
            } else {
                let half = 0.5 * (s.q99 - s.q01);
                let lo = s.q01 - (NORM_BOUND - 1.0) * half;
                let hi = s.q99 + (NORM_BOUND - 1.0) * half;
                let clipped = orig.clamp(lo, hi);
                prop_assert!((clipped - back).abs() < 1e-5 * (1.0 + orig.abs()), "dim {}: {} -> {}", d, orig, back);
            }
        }
    }
}

#[test]
fn normalisation_maps_quantiles_to_unit_range() {
    let s = DimStats {
        q01: 2.0,
        q99: 6.0,
        mean: 4.0,
        std: 1.0,
    };
    assert_eq!(s.normalize(2.0), -1.0);
    assert_eq!(s.normalize(6.0), 1.0);
    assert_eq!(s.normalize(4.0), 0.0);
    assert_eq!(s.normalize(7.0), 1.5); // the tail is kept ...
    assert_eq!(s.denormalize(1.5), 7.0); // ... and comes back as itself
    assert_eq!(s.normalize(100.0), NORM_BOUND); // only far outliers are bounded
    assert_eq!(s.denormalize(NORM_BOUND), 2.0 + (NORM_BOUND + 1.0) * 2.0);
    let flat = DimStats {
        q01: 0.4,
        q99: 0.4,
        mean: 0.4,
        std: 0.0,
    };
    assert_eq!(flat.normalize(0.4), 0.0);
    assert_eq!(flat.denormalize(0.0), 0.4);
}

#[test]
fn norm_stats_json_round_trip_and_errors() {
    let stats = stats_for_test();
    let json = stats.to_json().unwrap();
    assert!(json.contains("\"single_arm_gripper\""));
    assert_eq!(NormStats::from_json(&json).unwrap(), stats);

    let dir = std::env::temp_dir().join(format!("joyra-norm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("norm_stats.json");
    stats.save(&path).unwrap();
    assert_eq!(NormStats::load(&path).unwrap(), stats);
    std::fs::remove_dir_all(&dir).unwrap();

    let mut bad = stats.clone();
    bad.embodiments
        .get_mut(&Embodiment::SingleArmGripper)
        .unwrap()
        .state
        .pop();
    let err = NormStats::from_json(&bad.to_json().unwrap()).unwrap_err();
    assert!(
        matches!(
            err,
            NormError::StatsLength {
                quantity: "state",
                got: 31,
                ..
            }
        ),
        "{err}"
    );

    let mut x = vec![0.0f32; ACTION_DIM];
    let err = stats
        .normalize(Embodiment::G1Gripper, Quantity::State, &mut x)
        .unwrap_err();
    assert!(matches!(
        err,
        NormError::MissingEmbodiment(Embodiment::G1Gripper)
    ));
    let err = stats
        .normalize(Embodiment::SingleArmGripper, Quantity::State, &mut x[..5])
        .unwrap_err();
    assert!(matches!(err, NormError::ValuesLength { got: 5, .. }));
    assert!(matches!(
        NormStats::from_json("{\"version\":1,"),
        Err(NormError::Json { .. })
    ));
    assert!(matches!(
        NormStats::load(std::path::Path::new("/nonexistent/x.json")),
        Err(NormError::Io { .. })
    ));
}
