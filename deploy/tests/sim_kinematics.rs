//! Kinematics and the QP IK of the G1 arm: Jacobians against finite differences, reachable
//! targets reached to 1 mm / 1°, joint limits never left (property tests).

use joyra_deploy::sim::ik::{ik_tick, solve_pose, IkConfig, IkError};
use joyra_deploy::sim::kinematics::{pose_distance, pose_error, Chain};
use joyra_deploy::sim::robot::{g1_arm, g1_rest_posture, ArmSide};
use nalgebra::{Isometry3, Vector3};
use proptest::prelude::*;

fn arm(side: ArmSide) -> Chain {
    let y = if side == ArmSide::Left { 0.2 } else { -0.2 };
    g1_arm(side, Isometry3::translation(0.0, y, 0.4))
}

#[test]
fn jacobian_matches_finite_differences() {
    for side in [ArmSide::Left, ArmSide::Right] {
        let chain = arm(side);
        let q = vec![-0.4, 0.2, 0.3, -1.1, 0.5, 0.7, -0.3];
        let j = chain.jacobian(&q);
        let f0 = chain.forward(&q);
        let h = 1e-6;
        for i in 0..chain.dof() {
            let mut qp = q.clone();
            qp[i] += h;
            let e = pose_error(&f0, &chain.forward(&qp)) / h;
            for r in 0..6 {
                assert!(
                    (e[r] - j[(r, i)]).abs() < 1e-4,
                    "{side:?} joint {i} row {r}: fd {} vs J {}",
                    e[r],
                    j[(r, i)]
                );
            }
        }
    }
}

#[test]
fn rest_posture_is_within_limits_and_in_front() {
    for side in [ArmSide::Left, ArmSide::Right] {
        let chain = arm(side);
        let q = g1_rest_posture(side);
        assert!(chain.within_limits(&q, 0.0));
        let p = chain.forward(&q).translation.vector;
        assert!(p.x > 0.15 && p.z > 0.0, "rest tool at {p:?}");
    }
}

#[test]
fn non_finite_target_is_an_error_not_a_nan() {
    let chain = arm(ArmSide::Right);
    let q = g1_rest_posture(ArmSide::Right);
    let bad = Isometry3::translation(f64::NAN, 0.0, 0.0);
    let err = ik_tick(&chain, &q, &bad, &q, &IkConfig::default()).unwrap_err();
    assert!(matches!(err, IkError::BadTarget { .. }));
    let err = ik_tick(
        &chain,
        &q[..3],
        &chain.forward(&q),
        &q,
        &IkConfig::default(),
    )
    .unwrap_err();
    assert!(matches!(
        err,
        IkError::BadConfiguration {
            got: 3,
            want: 7,
            ..
        }
    ));
}

#[test]
fn unreachable_target_stays_within_limits_and_finite() {
    let chain = arm(ArmSide::Right);
    let rest = g1_rest_posture(ArmSide::Right);
    let far = Isometry3::new(Vector3::new(2.0, -1.0, 1.5), Vector3::new(0.0, 2.0, 0.0));
    let mut q = rest.clone();
    for _ in 0..100 {
        q = ik_tick(&chain, &q, &far, &rest, &IkConfig::default()).unwrap();
        assert!(chain.within_limits(&q, 1e-9), "{q:?}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]

    /// Targets made by FK of a configuration near the rest posture are reached to 1 mm / 1°.
    #[test]
    fn reachable_targets_are_reached(d in proptest::collection::vec(-0.5f64..0.5, 7), left in any::<bool>()) {
        let side = if left { ArmSide::Left } else { ArmSide::Right };
        let chain = arm(side);
        let rest = g1_rest_posture(side);
        let mut goal: Vec<f64> = rest.iter().zip(&d).map(|(a, b)| a + b).collect();
        chain.clamp(&mut goal);
        let target = chain.forward(&goal);
        let (q, dp, dr) = solve_pose(&chain, &rest, &target, &rest, &IkConfig::default(), 400).unwrap();
        prop_assert!(dp < 1e-3, "translation error {dp}");
        prop_assert!(dr < 1f64.to_radians(), "rotation error {dr}");
        prop_assert!(chain.within_limits(&q, 1e-9));
        let (dp2, _) = pose_distance(&chain.forward(&q), &target);
        prop_assert!((dp2 - dp).abs() < 1e-12);
    }

    /// Whatever the target, every tick stays within the joint position and velocity limits.
    #[test]
    fn limits_never_left(x in -0.5f64..1.2, y in -1.0f64..1.0, z in -0.6f64..1.0,
                         rx in -3.0f64..3.0, ry in -3.0f64..3.0, rz in -3.0f64..3.0) {
        let chain = arm(ArmSide::Right);
        let rest = g1_rest_posture(ArmSide::Right);
        let target = Isometry3::new(Vector3::new(x, y, z), Vector3::new(rx, ry, rz));
        let cfg = IkConfig::default();
        let mut q = rest.clone();
        for _ in 0..30 {
            let next = ik_tick(&chain, &q, &target, &rest, &cfg).unwrap();
            prop_assert!(chain.within_limits(&next, 1e-9), "{next:?}");
            for (i, j) in chain.joints.iter().enumerate() {
                prop_assert!((next[i] - q[i]).abs() <= j.max_velocity_rad_s * cfg.dt_s + 1e-6);
            }
            q = next;
        }
    }
}
