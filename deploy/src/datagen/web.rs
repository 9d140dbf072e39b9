//! The web source: rendered scene images with question/answer text, as VQA data sets have
//! them, about the same scenes the robot works in.
//!
//! Per episode, [`VIEWS`] views of a G1 demo (its first tick and two later ones) with:
//! a caption, the colour of an object, a count of the visible objects, a point (`<loc_x><loc_y>`)
//! and a box (`<loc_x0><loc_y0><loc_x1><loc_y1>`) of an object, the right end-effector's 2-D
//! trajectory over the next two seconds as a sequence of points, "what is the next subtask",
//! and (on the first view) the task's decomposition into subtasks.
//!
//! Locations use the tokens engineer's [`LocationTokenizer`] (its default bins), on
//! coordinates normalised by the image size: points are object centres projected through the
//! camera intrinsics and extrinsics; boxes are the projection of each part's bounding box,
//! clipped to the image. An object counts as visible when at least [`min_visible_px`] pixels
//! of the id buffer show it (so occlusion by the robot counts).
//!
//! Web episodes carry no action supervision: their mask is all false.
//! It must not invent facts: every answer is computed from the scene that was rendered.

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::tokens::LocationTokenizer;
use joyra_sampler::episode::{Episode, EpisodeMeta, Frame, Image, Source, VqaPair};
use nalgebra::{Point3, Vector3};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::common::{camera_info, episode_id, timestamp_ns};
use super::rollout::{objects_at, rollout, ExpertOptions, ObjectView, Setting, Tick, Trajectory};
use super::{DatagenError, GenerateOptions, Generated};
use crate::sim::render::{project, Renderer, NO_PRIMITIVE};
use crate::sim::robot::ArmSide;
use crate::sim::scene::{Camera, Primitive, Shape};
use crate::sim::CONTROL_HZ;

/// Views per episode.
pub const VIEWS: usize = 3;
/// Pixels an object must cover to count as visible, per 1024 pixels of image (at least 1).
pub const MIN_VISIBLE_PX_PER_1024: usize = 2;

/// Pixels an object must cover to count as visible in a `width`×`height` image.
pub fn min_visible_px(width: u32, height: u32) -> usize {
    (width as usize * height as usize * MIN_VISIBLE_PX_PER_1024 / 1024).max(1)
}
/// Points of an end-effector trajectory answer.
pub const TRAJECTORY_POINTS: usize = 8;
/// Ticks between trajectory points.
pub const TRAJECTORY_STRIDE: usize = 5;

/// Colours objects may have beyond the world's palette (linear RGB), for colour answers.
const EXTRA_COLOURS: [(&str, [f32; 3]); 4] = [
    ("grey", [0.3, 0.3, 0.32]),
    ("brown", [0.35, 0.18, 0.07]),
    ("beige", [0.72, 0.6, 0.45]),
    ("silver", [0.6, 0.6, 0.62]),
];

/// The name of the colour nearest to a linear-RGB colour: the world's
/// [`crate::sim::tasks::PALETTE`] (from which the tasks draw object colours, so those are named
/// exactly) and a few greys and browns.
pub fn colour_name(linear: [f32; 3]) -> &'static str {
    crate::sim::tasks::PALETTE
        .iter()
        .chain(EXTRA_COLOURS.iter())
        .min_by(|a, b| dist2(a.1, linear).total_cmp(&dist2(b.1, linear)))
        .map(|p| p.0)
        .unwrap_or("grey")
}

fn dist2(a: [f32; 3], b: [f32; 3]) -> f32 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum()
}

/// An object's place in one view.
#[derive(Debug, Clone, PartialEq)]
pub struct Seen {
    /// Index into the tick's objects.
    pub object: usize,
    /// Pixels of the id buffer showing it.
    pub pixels: usize,
    /// Projected centre, normalised to 0..1.
    pub centre: [f32; 2],
    /// Projected bounding box, normalised and clipped: x0, y0, x1, y1.
    pub bbox: [f32; 4],
}

fn local_corners(shape: &Shape) -> Vec<Vector3<f64>> {
    let h = match *shape {
        Shape::Box { half_extents } => half_extents,
        Shape::Cylinder {
            radius,
            half_height,
        } => Vector3::new(radius, radius, half_height),
        Shape::Sphere { radius } => Vector3::new(radius, radius, radius),
    };
    let mut out = Vec::with_capacity(8);
    for sx in [-1.0, 1.0] {
        for sy in [-1.0, 1.0] {
            for sz in [-1.0, 1.0] {
                out.push(Vector3::new(sx * h.x, sy * h.y, sz * h.z));
            }
        }
    }
    out
}

/// The projected centre and box of an object, normalised; `None` when its centre is behind
/// the camera or outside the image.
fn place_of(camera: &Camera, prims: &[Primitive]) -> Option<([f32; 2], [f32; 4])> {
    if prims.is_empty() {
        return None;
    }
    let (w, h) = (camera.width as f64, camera.height as f64);
    let c = prims
        .iter()
        .map(|p| p.world_from_shape.translation.vector)
        .sum::<Vector3<f64>>()
        / prims.len() as f64;
    let (u, v, _) = project(camera, &Point3::from(c))?;
    if !(0.0..w).contains(&u) || !(0.0..h).contains(&v) {
        return None;
    }
    let mut b = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    for p in prims {
        for k in local_corners(&p.shape) {
            if let Some((x, y, _)) = project(camera, &(p.world_from_shape * Point3::from(k))) {
                b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
            }
        }
    }
    let bbox = [
        (b[0] / w).clamp(0.0, 1.0),
        (b[1] / h).clamp(0.0, 1.0),
        (b[2] / w).clamp(0.0, 1.0),
        (b[3] / h).clamp(0.0, 1.0),
    ];
    Some(([(u / w) as f32, (v / h) as f32], bbox.map(|x| x as f32)))
}

/// The objects visible in the head camera of `tick`, with the rendered image.
pub fn seen_objects(renderer: &mut Renderer, tick: &Tick, camera: &Camera) -> (Vec<u8>, Vec<Seen>) {
    let (rgb, ids) = renderer.render_with_ids(&tick.scene, camera);
    // Primitive index → object index, by the primitives each object contributed.
    let owner: Vec<Option<usize>> = tick
        .scene
        .primitives
        .iter()
        .map(|p| {
            tick.objects
                .iter()
                .position(|o: &ObjectView| o.primitives.contains(p))
        })
        .collect();
    let mut counts = vec![0usize; tick.objects.len()];
    for &id in &ids {
        if id != NO_PRIMITIVE {
            if let Some(Some(o)) = owner.get(id as usize) {
                counts[*o] += 1;
            }
        }
    }
    let min_px = min_visible_px(camera.width, camera.height);
    let seen = counts
        .iter()
        .enumerate()
        .filter(|(_, &n)| n >= min_px)
        .filter_map(|(i, &n)| {
            let (centre, bbox) = place_of(camera, &tick.objects[i].primitives)?;
            Some(Seen {
                object: i,
                pixels: n,
                centre,
                bbox,
            })
        })
        .collect();
    (rgb, seen)
}

fn article_free(label: &str) -> &str {
    label.strip_prefix("the ").unwrap_or(label)
}

#[allow(clippy::too_many_arguments)]
fn questions(
    traj: &Trajectory,
    tick: &Tick,
    k: usize,
    view: usize,
    seen: &[Seen],
    camera: &Camera,
    loc: &LocationTokenizer,
    rng: &mut ChaCha8Rng,
) -> Vec<VqaPair> {
    let mut out = Vec::new();
    let mut qa = |q: String, a: String| {
        out.push(VqaPair {
            frame: view,
            question: q,
            answer: a,
        })
    };
    let labels: Vec<String> = seen
        .iter()
        .map(|s| article_free(&tick.objects[s.object].label).to_string())
        .collect();
    let caption = if labels.is_empty() {
        "A robot at an empty table.".to_string()
    } else {
        format!(
            "A robot at a table with {}.",
            join_and(&labels.iter().map(|l| format!("a {l}")).collect::<Vec<_>>())
        )
    };
    qa("Describe the image.".into(), caption);
    qa(
        "How many objects can you see on the table?".into(),
        seen.len().to_string(),
    );
    if let Some(s) = seen.choose(rng) {
        let o = &tick.objects[s.object];
        qa(
            format!("What colour is {}?", o.label),
            colour_name(o.colour).to_string(),
        );
        qa(
            format!("Point to {}.", o.label),
            loc.format_point(s.centre[0], s.centre[1]),
        );
    }
    if let Some(s) = seen.choose(rng) {
        let o = &tick.objects[s.object];
        qa(format!("Detect {}.", o.label), loc.format_box(s.bbox));
    }
    let (w, h) = (camera.width as f64, camera.height as f64);
    let path: Vec<String> = (0..TRAJECTORY_POINTS)
        .filter_map(|j| traj.ticks.get(k + j * TRAJECTORY_STRIDE))
        .filter_map(|t| t.tools.iter().find(|(s, _)| *s == ArmSide::Right))
        .filter_map(|(_, pose)| project(camera, &Point3::from(pose.translation.vector)))
        .map(|(u, v, _)| loc.format_point((u / w) as f32, (v / h) as f32))
        .collect();
    if !path.is_empty() {
        let secs = (TRAJECTORY_POINTS * TRAJECTORY_STRIDE) as f64 / CONTROL_HZ;
        qa(
            format!(
                "The task is: {} Trace the right gripper's path for the next {secs:.0} seconds.",
                traj.instruction
            ),
            path.concat(),
        );
    }
    let pos = traj.plan.iter().position(|s| *s == tick.subtask);
    let next = match pos {
        Some(i) if i + 1 < traj.plan.len() => traj.plan[i + 1].clone(),
        Some(_) => "done".to_string(),
        None => traj.plan.first().cloned().unwrap_or_else(|| "done".into()),
    };
    qa(
        format!(
            "The task is: {} The robot is doing: {}. What is the next subtask?",
            traj.instruction, tick.subtask
        ),
        next,
    );
    if view == 0 {
        let steps: Vec<String> = traj
            .plan
            .iter()
            .enumerate()
            .map(|(i, s)| format!("{}. {s}", i + 1))
            .collect();
        qa(
            format!("Break the task into subtasks: {}", traj.instruction),
            steps.join(" "),
        );
    }
    out
}

fn join_and(items: &[String]) -> String {
    match items.len() {
        0 => String::new(),
        1 => items[0].clone(),
        n => format!("{} and {}", items[..n - 1].join(", "), items[n - 1]),
    }
}

/// One web episode: [`VIEWS`] head-camera views of a G1 demo with their questions.
pub fn generate(
    task: &'static str,
    setting: Setting,
    seed: u64,
    opts: &GenerateOptions,
) -> Result<Generated, DatagenError> {
    let traj = rollout(
        task,
        setting,
        seed,
        Embodiment::G1Gripper,
        opts.image_size,
        false,
        &ExpertOptions {
            seed,
            ..ExpertOptions::default()
        },
    )?;
    let loc = LocationTokenizer::default();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0ee_b000);
    let mut renderer = Renderer::new();
    let n = traj.ticks.len();
    let mut frames = Vec::new();
    let mut vqa = Vec::new();
    let mut picks: Vec<usize> = (0..VIEWS)
        .map(|v| v * n.saturating_sub(1) / VIEWS)
        .collect();
    picks.dedup();
    let mut cameras = Vec::new();
    let objects = objects_at(&traj, &picks)?;
    for (view, (&k, objs)) in picks.iter().zip(objects).enumerate() {
        let Some(recorded) = traj.ticks.get(k) else {
            continue;
        };
        let tick = Tick {
            objects: objs,
            ..recorded.clone()
        };
        let tick = &tick;
        let Some(camera) = tick.cameras.first() else {
            continue;
        };
        if cameras.is_empty() {
            cameras.push(camera_info(camera, &camera.world_from_camera));
        }
        let (rgb, seen) = seen_objects(&mut renderer, tick, camera);
        vqa.extend(questions(
            &traj, tick, k, view, &seen, camera, &loc, &mut rng,
        ));
        frames.push(Frame {
            timestamp_ns: timestamp_ns(k),
            images: vec![Image {
                camera: camera.name.clone(),
                width: camera.width,
                height: camera.height,
                rgb,
            }],
            state: tick.state.to_vec(),
            action: tick.action.to_vec(),
            subtask: tick.subtask.clone(),
        });
    }
    let episode = Episode {
        meta: EpisodeMeta {
            episode_id: episode_id(
                Source::Web,
                Embodiment::G1Gripper.name(),
                task,
                setting,
                seed,
            ),
            source: Source::Web,
            embodiment: Embodiment::G1Gripper,
            task: task.to_string(),
            seed,
            setting: setting.name().to_string(),
            instruction: traj.instruction.clone(),
            control_hz: CONTROL_HZ,
            action_mask: vec![false; ACTION_DIM],
            cameras,
            embodiment_spec: None,
        },
        frames,
        vqa,
    };
    Ok(Generated {
        episode,
        expert_success: traj.success,
    })
}
