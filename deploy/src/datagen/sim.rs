//! The simulation source: scripted-expert demos of the G1 with grippers, the G1 with
//! dexterous hands and the single-arm gripper robot, in the unified camera-frame action space
//! with each embodiment's mask, every camera rendered every frame. Tasks that need two arms
//! (Food Scraps, Remedy) have no single-arm episodes.
//!
//! It must not add noise: clean demos are what this source is.

use joyra_model::action_space::Embodiment;
use joyra_sampler::episode::{Episode, EpisodeMeta, Frame, Source};

use super::common::{camera_info, episode_id, render_tick, timestamp_ns};
use super::rollout::{parse_task, rollout, supports, ExpertOptions, Setting, Trajectory};
use super::{DatagenError, GenerateOptions, Generated};
use crate::sim::render::Renderer;
use crate::sim::CONTROL_HZ;

/// The embodiments of the sim source, in the order their episodes are written.
pub const EMBODIMENTS: [Embodiment; 3] = [
    Embodiment::G1Gripper,
    Embodiment::G1Dexterous,
    Embodiment::SingleArmGripper,
];

/// Turns a trajectory into an episode as it is: rendered images, state and action as recorded,
/// the embodiment's mask, true camera poses.
pub fn episode_from(traj: &Trajectory, source: Source) -> Episode {
    let mut renderer = Renderer::new();
    let frames = traj
        .ticks
        .iter()
        .enumerate()
        .map(|(k, t)| Frame {
            timestamp_ns: timestamp_ns(k),
            images: render_tick(&mut renderer, t),
            state: t.state.to_vec(),
            action: t.action.to_vec(),
            subtask: t.subtask.clone(),
        })
        .collect();
    let cameras = traj
        .ticks
        .first()
        .map(|t| {
            t.cameras
                .iter()
                .map(|c| camera_info(c, &c.world_from_camera))
                .collect()
        })
        .unwrap_or_default();
    Episode {
        meta: EpisodeMeta {
            episode_id: episode_id(
                source,
                traj.embodiment.name(),
                traj.task,
                traj.setting,
                traj.seed,
            ),
            source,
            embodiment: traj.embodiment,
            task: traj.task.to_string(),
            seed: traj.seed,
            setting: traj.setting.name().to_string(),
            instruction: traj.instruction.clone(),
            control_hz: CONTROL_HZ,
            action_mask: traj.embodiment.mask().to_vec(),
            cameras,
            embodiment_spec: None,
        },
        frames,
        vqa: Vec::new(),
    }
}

/// One episode per embodiment of [`EMBODIMENTS`] (those of `opts.embodiments` when it names
/// some) for this task, setting and seed.
pub fn generate(
    task: &'static str,
    setting: Setting,
    seed: u64,
    opts: &GenerateOptions,
) -> Result<Vec<Generated>, DatagenError> {
    let t = parse_task(task)?;
    EMBODIMENTS
        .iter()
        .filter(|&&e| supports(t, e))
        .filter(|e| opts.embodiments.is_empty() || opts.embodiments.contains(e))
        .map(|&e| {
            let traj = rollout(
                task,
                setting,
                seed,
                e,
                opts.image_size,
                opts.wrist_cameras,
                &ExpertOptions {
                    seed,
                    dart_noise_m: opts.dart_noise_m,
                    ..ExpertOptions::default()
                },
            )?;
            Ok(Generated {
                episode: episode_from(&traj, Source::Sim),
                expert_success: traj.success,
            })
        })
        .collect()
}
