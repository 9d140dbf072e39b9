//! Forward kinematics and geometric Jacobians of serial revolute chains (the G1's 7-DoF arms),
//! with nalgebra.
//!
//! A [`Chain`] is a base pose, a list of revolute [`Joint`]s (each a fixed origin transform from
//! the previous frame followed by a rotation about a unit axis) and a tool transform. This module
//! is pure geometry: it must not know about the world, the tasks or the solver.

use nalgebra::{Isometry3, Matrix6xX, Point3, Translation3, Unit, UnitQuaternion, Vector3};

/// One revolute joint of a chain.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// Stable name, e.g. `right_shoulder_pitch`.
    pub name: String,
    /// Pose of this joint's frame (before its rotation) in the previous joint's frame.
    pub parent_from_joint: Isometry3<f64>,
    /// Rotation axis in the joint's own frame.
    pub axis: Unit<Vector3<f64>>,
    /// Lower position limit (rad).
    pub lower_rad: f64,
    /// Upper position limit (rad).
    pub upper_rad: f64,
    /// Velocity limit (rad/s), symmetric.
    pub max_velocity_rad_s: f64,
}

/// A serial chain of revolute joints from a base pose to a tool frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Chain {
    /// Pose of the chain's root in the world (robot base) frame.
    pub world_from_root: Isometry3<f64>,
    /// The joints, root first.
    pub joints: Vec<Joint>,
    /// The tool (end-effector) frame in the last joint's frame, after its rotation.
    pub last_from_tool: Isometry3<f64>,
}

/// The world poses of every joint frame (after rotation) and of the tool, for one configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct ChainPoses {
    /// `world_from_joint[i]`: joint i's frame after its rotation.
    pub world_from_joint: Vec<Isometry3<f64>>,
    /// The tool frame.
    pub world_from_tool: Isometry3<f64>,
}

impl Chain {
    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// True when `q` has one entry per joint and each lies within its limits (with `slack_rad`).
    pub fn within_limits(&self, q: &[f64], slack_rad: f64) -> bool {
        q.len() == self.dof()
            && self.joints.iter().zip(q).all(|(j, &v)| {
                v.is_finite() && v >= j.lower_rad - slack_rad && v <= j.upper_rad + slack_rad
            })
    }

    /// Clamp each entry of `q` into its joint's limits.
    pub fn clamp(&self, q: &mut [f64]) {
        for (j, v) in self.joints.iter().zip(q.iter_mut()) {
            *v = v.clamp(j.lower_rad, j.upper_rad);
        }
    }

    /// World poses of every joint and of the tool. `q` shorter than the chain leaves the
    /// missing joints at zero; extra entries are ignored.
    pub fn poses(&self, q: &[f64]) -> ChainPoses {
        let mut world_from_joint = Vec::with_capacity(self.dof());
        let mut pose = self.world_from_root;
        for (i, joint) in self.joints.iter().enumerate() {
            let angle = q.get(i).copied().unwrap_or(0.0);
            pose = pose
                * joint.parent_from_joint
                * UnitQuaternion::from_axis_angle(&joint.axis, angle);
            world_from_joint.push(pose);
        }
        let world_from_tool = pose * self.last_from_tool;
        ChainPoses {
            world_from_joint,
            world_from_tool,
        }
    }

    /// Forward kinematics: the tool pose in the world frame.
    pub fn forward(&self, q: &[f64]) -> Isometry3<f64> {
        self.poses(q).world_from_tool
    }

    /// The geometric Jacobian (6 × dof) of the tool frame in the world frame: rows 0..3 the
    /// linear velocity of the tool origin, rows 3..6 the angular velocity, per unit joint rate.
    pub fn jacobian(&self, q: &[f64]) -> Matrix6xX<f64> {
        let poses = self.poses(q);
        jacobian_from_poses(self, &poses)
    }
}

/// The geometric Jacobian from already computed [`ChainPoses`] (saves a forward pass).
pub fn jacobian_from_poses(chain: &Chain, poses: &ChainPoses) -> Matrix6xX<f64> {
    let n = chain.dof();
    let mut j = Matrix6xX::zeros(n);
    let tool = poses.world_from_tool.translation.vector;
    for (i, (joint, pose)) in chain.joints.iter().zip(&poses.world_from_joint).enumerate() {
        let axis = pose.rotation * joint.axis.into_inner();
        let origin = pose.translation.vector;
        let linear = axis.cross(&(tool - origin));
        for r in 0..3 {
            j[(r, i)] = linear[r];
            j[(r + 3, i)] = axis[r];
        }
    }
    j
}

/// The 6-vector pose error `(target − current)`: translation difference and the rotation
/// vector of `target · current⁻¹` (world frame), so a small step `J dq = error` moves toward
/// the target.
pub fn pose_error(current: &Isometry3<f64>, target: &Isometry3<f64>) -> nalgebra::Vector6<f64> {
    let dp = target.translation.vector - current.translation.vector;
    let dr = (target.rotation * current.rotation.inverse()).scaled_axis();
    nalgebra::Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

/// Translation (m) and rotation (rad) distance between two poses.
pub fn pose_distance(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let dp = (a.translation.vector - b.translation.vector).norm();
    let dr = a.rotation.angle_to(&b.rotation);
    (dp, dr)
}

/// A pose from a translation and a rotation given by its columns (the target frame's x, y, z
/// axes expressed in the parent frame). The columns are re-orthonormalised.
pub fn pose_from_axes(origin: Point3<f64>, x: Vector3<f64>, z: Vector3<f64>) -> Isometry3<f64> {
    let z = z.normalize();
    let x = (x - z * x.dot(&z)).normalize();
    let y = z.cross(&x);
    let m = nalgebra::Matrix3::from_columns(&[x, y, z]);
    let rot = nalgebra::Rotation3::from_matrix_unchecked(m);
    Isometry3::from_parts(
        Translation3::from(origin.coords),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}
