//! The embodiments of [`Embodiment`] as simulated robots: where each stands, which arms and
//! effectors it has, and where its action-frame camera is.
//!
//! | embodiment | arms | effector | action camera |
//! |---|---|---|---|
//! | `g1_gripper` | left + right 7-DoF on the torso, shoulders at (0, ±0.20, 0.40) | parallel grippers | head, (0.02, 0, 0.62) looking at (0.45, 0, 0) |
//! | `g1_dexterous` | the same | six-joint hands | the same head camera |
//! | `single_arm_gripper` | one 7-DoF arm on a pedestal at (0, −0.30, 0.42) | parallel gripper | a fixed scene camera at (0.10, −0.62, 0.58) |
//! | `human_hand` | a floating right hand (no arm), skin-coloured | six-joint hand | egocentric, head height (−0.08, 0, 0.66) |
//!
//! This module builds robots; it must not step them.

use joyra_model::action_space::Embodiment;
use nalgebra::{Isometry3, Point3};

use super::robot::{g1_arm, g1_rest_posture, look_at_camera, Arm, ArmSide, Effector, Mount, Robot};

/// Largest image side a camera may have, pixels.
pub const MAX_IMAGE_SIZE: u32 = 224;
/// Smallest image side, pixels.
pub const MIN_IMAGE_SIZE: u32 = 8;

/// The action arms an embodiment realises (a declared one: each arm any of whose pose,
/// gripper or hand dimensions it realises).
pub fn arm_sides(embodiment: Embodiment) -> &'static [ArmSide] {
    match embodiment {
        Embodiment::G1Gripper | Embodiment::G1Dexterous => &[ArmSide::Left, ArmSide::Right],
        Embodiment::SingleArmGripper | Embodiment::HumanHand => &[ArmSide::Right],
        Embodiment::Declared(d) => {
            use joyra_model::action_space::Arm as A;
            let mask = d.mask();
            let has = |a: A| {
                [a.pose_group(), a.gripper_group(), a.hand_group()]
                    .iter()
                    .any(|g| g.range().any(|i| mask[i]))
            };
            match (has(A::Left), has(A::Right)) {
                (true, true) => &[ArmSide::Left, ArmSide::Right],
                (true, false) => &[ArmSide::Left],
                (false, true) => &[ArmSide::Right],
                (false, false) => &[],
            }
        }
    }
}

fn chain_arm(side: ArmSide, shoulder: Isometry3<f64>, effector: Effector) -> Arm {
    let chain = g1_arm(side, shoulder);
    let q = g1_rest_posture(side);
    Arm {
        side,
        mount: Mount::Chain {
            chain,
            q: q.clone(),
            q_rest: q,
        },
        effector,
        blocked_opening: None,
    }
}

/// Build the robot of `embodiment` with square cameras of `image_size` pixels; `None` for an
/// embodiment declared in data (the sim has no body for it).
pub fn build_robot(embodiment: Embodiment, image_size: u32, wrist_cameras: bool) -> Option<Robot> {
    let open_gripper = Effector::Gripper { opening: 1.0 };
    let open_hand = |skin| Effector::Hand {
        closure: [0.0; 6],
        skin,
    };
    Some(match embodiment {
        Embodiment::Declared(_) => return None,
        Embodiment::G1Gripper | Embodiment::G1Dexterous => {
            let eff = |_: ArmSide| {
                if embodiment == Embodiment::G1Gripper {
                    open_gripper.clone()
                } else {
                    open_hand(false)
                }
            };
            let arms = vec![
                chain_arm(
                    ArmSide::Left,
                    Isometry3::translation(0.0, 0.20, 0.40),
                    eff(ArmSide::Left),
                ),
                chain_arm(
                    ArmSide::Right,
                    Isometry3::translation(0.0, -0.20, 0.40),
                    eff(ArmSide::Right),
                ),
            ];
            let head = look_at_camera(
                "head",
                image_size,
                75.0,
                Point3::new(0.02, 0.0, 0.62),
                Point3::new(0.45, 0.0, 0.0),
            );
            Robot::new(
                embodiment,
                arms,
                head,
                wrist_cameras,
                image_size,
                Some(Isometry3::identity()),
                None,
            )
        }
        Embodiment::SingleArmGripper => {
            let arms = vec![chain_arm(
                ArmSide::Right,
                Isometry3::translation(0.0, -0.30, 0.42),
                open_gripper,
            )];
            let cam = look_at_camera(
                "head",
                image_size,
                75.0,
                Point3::new(0.10, -0.62, 0.58),
                Point3::new(0.42, -0.1, 0.0),
            );
            Robot::new(
                embodiment,
                arms,
                cam,
                wrist_cameras,
                image_size,
                None,
                Some(Point3::new(0.0, -0.30, 0.42)),
            )
        }
        Embodiment::HumanHand => {
            let start = g1_arm(ArmSide::Right, Isometry3::translation(0.0, -0.20, 0.40))
                .forward(&g1_rest_posture(ArmSide::Right));
            let arms = vec![Arm {
                side: ArmSide::Right,
                mount: Mount::Floating {
                    world_from_tool: start,
                },
                effector: open_hand(true),
                blocked_opening: None,
            }];
            let cam = look_at_camera(
                "head",
                image_size,
                80.0,
                Point3::new(-0.08, 0.0, 0.66),
                Point3::new(0.42, -0.08, 0.0),
            );
            Robot::new(embodiment, arms, cam, wrist_cameras, image_size, None, None)
        }
    })
}
