//! Renderer and data-generation throughput on one core.
//!
//! `cargo bench -p joyra-deploy --bench render` prints frames/s of the software rasteriser at
//! 64×64, 128×128 and 224×224 for a synthetic task-sized scene (a table, a wall, ten objects
//! and a two-arm robot of 26 links: 38 primitives) and for the first tick of every task of the
//! world in its Hard setting (the G1's head camera), the median of several timed batches; the
//! peer in the same run is the cost of filling the frame with the background alone. Then
//! episodes/minute of `joyra data generate` per source at small N (1 episode per task and setting).

use std::time::Instant;

use joyra_deploy::datagen::rollout::initial_tick;
use joyra_deploy::datagen::{self, GenerateOptions, Setting};
use joyra_deploy::sim::render::Renderer;
use joyra_deploy::sim::scene::{Camera, Light, Primitive, Scene, Shape, Surface};
use joyra_model::action_space::Embodiment;
use joyra_sampler::episode::Source;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// A head camera at (0.02, 0, 0.62) looking at (0.45, 0, 0), 75° horizontal field of view.
fn head_camera(size: u32) -> Camera {
    let eye = Point3::new(0.02, 0.0, 0.62);
    let forward = (Point3::new(0.45, 0.0, 0.0) - eye).normalize();
    let right = forward.cross(&Vector3::z()).normalize();
    let down = forward.cross(&right);
    let rot = nalgebra::Rotation3::from_basis_unchecked(&[right, down, forward]);
    let f = size as f64 / 2.0 / (75f64.to_radians() / 2.0).tan();
    Camera {
        name: "head".into(),
        width: size,
        height: size,
        fx: f,
        fy: f,
        cx: size as f64 / 2.0,
        cy: size as f64 / 2.0,
        world_from_camera: Isometry3::from_parts(
            Translation3::from(eye.coords),
            UnitQuaternion::from_rotation_matrix(&rot),
        ),
    }
}

fn task_sized_scene() -> Scene {
    let mut p = Vec::new();
    let solid = Surface::Solid;
    p.push(Primitive {
        shape: Shape::Box {
            half_extents: Vector3::new(0.4, 0.7, 0.02),
        },
        world_from_shape: Isometry3::translation(0.52, 0.0, -0.02),
        surface: Surface::Checker {
            a: [0.7, 0.6, 0.45],
            b: [0.5, 0.4, 0.3],
            cell: 0.08,
        },
    });
    p.push(Primitive {
        shape: Shape::Box {
            half_extents: Vector3::new(0.02, 1.5, 1.0),
        },
        world_from_shape: Isometry3::translation(1.3, 0.0, 0.3),
        surface: Surface::Noise {
            base: [0.8, 0.8, 0.85],
            amplitude: 0.2,
            cell: 0.1,
            seed: 7,
        },
    });
    for i in 0..10 {
        let x = 0.3 + 0.05 * i as f64;
        let y = -0.35 + 0.07 * i as f64;
        let shape = match i % 3 {
            0 => Shape::Box {
                half_extents: Vector3::new(0.03, 0.04, 0.025),
            },
            1 => Shape::Cylinder {
                radius: 0.035,
                half_height: 0.05,
            },
            _ => Shape::Sphere { radius: 0.03 },
        };
        p.push(Primitive {
            shape,
            world_from_shape: Isometry3::new(
                Vector3::new(x, y, 0.05),
                Vector3::new(0.0, 0.0, 0.3 * i as f64),
            ),
            surface: solid([0.2 + 0.07 * i as f32, 0.5, 0.9 - 0.08 * i as f32]),
        });
    }
    // Two arms of 13 links each (cylinders along the chain, spheres at joints).
    for side in [-1.0f64, 1.0] {
        for j in 0..13 {
            let t = j as f64 / 12.0;
            let centre = Vector3::new(0.05 + 0.3 * t, side * (0.2 - 0.05 * t), 0.4 - 0.3 * t);
            let shape = if j % 2 == 0 {
                Shape::Sphere { radius: 0.035 }
            } else {
                Shape::Cylinder {
                    radius: 0.03,
                    half_height: 0.05,
                }
            };
            p.push(Primitive {
                shape,
                world_from_shape: Isometry3::new(centre, Vector3::new(0.0, 0.9, 0.0)),
                surface: solid([0.55, 0.57, 0.6]),
            });
        }
    }
    Scene {
        primitives: p,
        background: [0.9, 0.92, 0.95],
        light: Light {
            direction: Vector3::new(0.3, 0.2, -1.0),
            ambient: 0.45,
            diffuse: 0.6,
        },
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Frames per second: the median over `batches` batches of `frames` renders.
fn fps(scene: &Scene, camera: &Camera, frames: usize, batches: usize) -> f64 {
    let mut r = Renderer::new();
    let mut out = Vec::new();
    r.render_into(scene, camera, &mut out);
    let rates: Vec<f64> = (0..batches)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..frames {
                r.render_into(scene, camera, &mut out);
                std::hint::black_box(&out);
            }
            frames as f64 / t.elapsed().as_secs_f64()
        })
        .collect();
    median(rates)
}

fn main() {
    let scene = task_sized_scene();
    let empty = Scene {
        primitives: Vec::new(),
        ..scene.clone()
    };
    println!(
        "renderer, one core, {} primitives; median of 7 batches",
        scene.primitives.len()
    );
    println!(
        "{:>9} {:>12} {:>16} {:>8}",
        "size", "frames/s", "clear-only fps", "ratio"
    );
    for size in [64u32, 128, 224] {
        let cam = head_camera(size);
        let n = (200_000 / (size as usize * size as usize / 16)).max(20);
        let f = fps(&scene, &cam, n, 7);
        let c = fps(&empty, &cam, n * 4, 7);
        println!(
            "{:>9} {:>12.0} {:>16.0} {:>8.2}",
            format!("{size}x{size}"),
            f,
            c,
            c / f
        );
    }
    println!();
    println!("task scenes (Hard, seed 0, G1 head camera), frames/s; median of 5 batches");
    println!(
        "{:>12} {:>11} {:>9} {:>9} {:>9}",
        "task", "primitives", "64x64", "128x128", "224x224"
    );
    for task in datagen::TASKS {
        let mut row = Vec::new();
        let mut prims = 0;
        for size in [64u32, 128, 224] {
            match initial_tick(task, Setting::Hard, 0, Embodiment::G1Gripper, size, false) {
                Ok(tick) => {
                    prims = tick.scene.primitives.len();
                    let n = (100_000 / (size as usize * size as usize / 16)).max(10);
                    row.push(format!("{:>9.0}", fps(&tick.scene, &tick.cameras[0], n, 5)));
                }
                Err(e) => row.push(format!("{e}")),
            }
        }
        println!("{:>12} {:>11} {}", task, prims, row.join(" "));
    }
    println!();
    println!("generation, one core, 64x64 head camera, seed 0");
    println!(
        "{:>7} {:>9} {:>8} {:>10} {:>13}",
        "source", "episodes", "frames", "seconds", "episodes/min"
    );
    for source in Source::ALL {
        let dir = match tempfile::tempdir() {
            Ok(d) => d,
            Err(e) => {
                println!(
                    "{:>7} cannot make a temporary directory: {e}",
                    source.name()
                );
                continue;
            }
        };
        let opts = GenerateOptions::new(source, dir.path().to_path_buf())
            .episodes(1)
            .tasks_all()
            .progress(false);
        let t = Instant::now();
        match datagen::generate(&opts) {
            Ok(report) => {
                let s = t.elapsed().as_secs_f64();
                println!(
                    "{:>7} {:>9} {:>8} {:>10.2} {:>13.1}",
                    source.name(),
                    report.episodes,
                    report.frames,
                    s,
                    report.episodes as f64 / s * 60.0
                );
            }
            Err(e) => println!("{:>7} failed: {e}", source.name()),
        }
    }
}
