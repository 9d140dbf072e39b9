//! The real-robot source: G1 demos with what hardware adds to a clean demo.
//!
//! - **Operator**: hesitation (pauses before moves) and corrections (overshoot beside the
//!   target, then correct), from the world expert's [`ExpertOptions::real`].
//! - **Action latency**: the robot executes the command of `L` ticks ago, `L` uniform in
//!   1..=[`MAX_LATENCY_TICKS`] per episode (the expert's `latency_ticks`); the recorded action
//!   is the one commanded, as a teleoperation log has it.
//! - **Sensor noise**: Gaussian on the state (σ [`STATE_POS_SIGMA_M`] on positions,
//!   [`STATE_ROT_SIGMA_RAD`] on axis-angle, [`STATE_EFFECTOR_SIGMA`] on gripper and hand) and on
//!   the images (per-episode channel gains 0.9–1.1, per-pixel σ [`IMAGE_SIGMA_LEVELS`] levels).
//! - **Calibration error**: the camera extrinsics written in the metadata are the true ones
//!   perturbed by σ [`CALIB_POS_SIGMA_M`] per axis and [`CALIB_ROT_SIGMA_DEG`] about a random
//!   axis; images, states and actions are those of the true camera, as on a robot whose
//!   calibration is slightly off. The truth is the sim source's metadata for the same seed.
//!
//! All of it is drawn from ChaCha streams seeded by the scene seed, so it is deterministic.
//! It must not change the world: only what the demo records.

use joyra_model::action_space::{Embodiment, LEFT_ARM_POSE, RIGHT_ARM_POSE};
use joyra_sampler::episode::Source;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::common::camera_info;
use super::rollout::{rollout, ExpertOptions, Setting};
use super::sim::episode_from;
use super::{DatagenError, GenerateOptions, Generated};

/// State noise on positions, m.
pub const STATE_POS_SIGMA_M: f64 = 0.002;
/// State noise on axis-angle components, rad.
pub const STATE_ROT_SIGMA_RAD: f64 = 0.005;
/// State noise on gripper opening and hand closures.
pub const STATE_EFFECTOR_SIGMA: f64 = 0.01;
/// Per-pixel image noise, 8-bit levels.
pub const IMAGE_SIGMA_LEVELS: f64 = 3.0;
/// Calibration error of camera positions, m.
pub const CALIB_POS_SIGMA_M: f64 = 0.01;
/// Calibration error of camera orientations, degrees.
pub const CALIB_ROT_SIGMA_DEG: f64 = 1.0;
/// Largest action latency, ticks.
pub const MAX_LATENCY_TICKS: usize = 3;

fn normal(sigma: f64) -> Normal<f64> {
    // σ is one of the positive constants above.
    Normal::new(0.0, sigma).expect("noise sigmas are positive constants")
}

/// A pose perturbed by the calibration error.
fn perturb(pose: &Isometry3<f64>, rng: &mut ChaCha8Rng) -> Isometry3<f64> {
    let n = normal(1.0);
    let dt = Vector3::new(n.sample(rng), n.sample(rng), n.sample(rng)) * CALIB_POS_SIGMA_M;
    let axis = Vector3::new(n.sample(rng), n.sample(rng), n.sample(rng));
    let angle = n.sample(rng) * CALIB_ROT_SIGMA_DEG.to_radians();
    let dr = if axis.norm() > 1e-9 {
        UnitQuaternion::from_scaled_axis(axis.normalize() * angle)
    } else {
        UnitQuaternion::identity()
    };
    Isometry3::from_parts(
        Translation3::from(pose.translation.vector + dt),
        dr * pose.rotation,
    )
}

/// One noisy G1 demo.
pub fn generate(
    task: &'static str,
    setting: Setting,
    seed: u64,
    opts: &GenerateOptions,
) -> Result<Generated, DatagenError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7ea1_0000_0000);
    let operator = ExpertOptions {
        latency_ticks: rng.gen_range(1..=MAX_LATENCY_TICKS),
        ..ExpertOptions::real(seed ^ 0x7ea1)
    };
    let traj = rollout(
        task,
        setting,
        seed,
        Embodiment::G1Gripper,
        opts.image_size,
        opts.wrist_cameras,
        &operator,
    )?;
    let mut ep = episode_from(&traj, Source::Real);
    let mask = Embodiment::G1Gripper.mask();
    let (pos, rot, eff) = (
        normal(STATE_POS_SIGMA_M),
        normal(STATE_ROT_SIGMA_RAD),
        normal(STATE_EFFECTOR_SIGMA),
    );
    let gains: [f64; 3] = std::array::from_fn(|_| rng.gen_range(0.9..1.1));
    let px = normal(IMAGE_SIGMA_LEVELS);
    for frame in &mut ep.frames {
        for (i, s) in frame.state.iter_mut().enumerate() {
            if !mask[i] {
                continue;
            }
            let pose_group = [LEFT_ARM_POSE, RIGHT_ARM_POSE]
                .into_iter()
                .find(|g| g.range().contains(&i));
            let d = match pose_group {
                Some(g) if i - g.start < 3 => pos.sample(&mut rng),
                Some(_) => rot.sample(&mut rng),
                None => eff.sample(&mut rng),
            };
            *s += d as f32;
        }
        for img in &mut frame.images {
            for (j, b) in img.rgb.iter_mut().enumerate() {
                let v = *b as f64 * gains[j % 3] + px.sample(&mut rng);
                *b = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    if let Some(tick) = traj.ticks.first() {
        for cam in &mut ep.meta.cameras {
            if let Some(c) = tick.cameras.iter().find(|c| c.name == cam.name) {
                *cam = camera_info(c, &perturb(&c.world_from_camera, &mut rng));
            }
        }
    }
    Ok(Generated {
        episode: ep,
        expert_success: traj.success,
    })
}
