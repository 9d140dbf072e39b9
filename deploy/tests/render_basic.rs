//! The renderer draws what the camera sees: coverage of a known box, occlusion by depth,
//! near-plane clipping, surface patterns and determinism.

use joyra_deploy::sim::render::{project, render, Renderer, NO_PRIMITIVE};
use joyra_deploy::sim::scene::{Camera, Light, Primitive, Scene, Shape, Surface};
use nalgebra::{Isometry3, Point3, Vector3};

const W: u32 = 64;

/// A camera at the origin looking along world +z (the identity pose: OpenCV axes = world axes).
fn camera(size: u32) -> Camera {
    Camera {
        name: "test".into(),
        width: size,
        height: size,
        fx: size as f64,
        fy: size as f64,
        cx: size as f64 / 2.0,
        cy: size as f64 / 2.0,
        world_from_camera: Isometry3::identity(),
    }
}

fn light() -> Light {
    Light {
        direction: Vector3::new(0.0, 0.0, 1.0),
        ambient: 0.3,
        diffuse: 0.7,
    }
}

fn boxed(centre: [f64; 3], half: [f64; 3], colour: [f32; 3]) -> Primitive {
    Primitive {
        shape: Shape::Box {
            half_extents: Vector3::from(half),
        },
        world_from_shape: Isometry3::translation(centre[0], centre[1], centre[2]),
        surface: Surface::Solid(colour),
    }
}

fn px(img: &[u8], x: u32, y: u32) -> [u8; 3] {
    let i = ((y * W + x) * 3) as usize;
    [img[i], img[i + 1], img[i + 2]]
}

#[test]
fn box_covers_the_projected_square() {
    // A 0.2 m wide box face at z = 1 m: with f = 64 px it spans 12.8 px, centred.
    let scene = Scene {
        primitives: vec![boxed([0.0, 0.0, 1.1], [0.1, 0.1, 0.1], [1.0, 0.0, 0.0])],
        background: [0.0, 0.0, 1.0],
        light: light(),
    };
    let img = render(&scene, &camera(W));
    assert_eq!(img.len(), (W * W * 3) as usize);
    let mut covered = 0;
    for y in 0..W {
        for x in 0..W {
            let p = px(&img, x, y);
            let (u, v) = (x as f64 + 0.5, y as f64 + 0.5);
            let inside = (u - 32.0).abs() < 6.4 && (v - 32.0).abs() < 6.4;
            let red = p[0] > 200 && p[2] == 0;
            if red {
                covered += 1;
            }
            // Away from the edge the classification must be exact.
            let margin = ((u - 32.0).abs().max((v - 32.0).abs()) - 6.4).abs();
            if margin > 0.75 {
                assert_eq!(red, inside, "pixel ({x}, {y}) {p:?}");
                if !inside {
                    assert_eq!(p, [0, 0, 255], "background at ({x}, {y})");
                }
            }
        }
    }
    // 12.8² ≈ 164 pixels (pixel centres in [25.6, 38.4) → 13 columns × 13 rows = 169).
    assert!((144..=196).contains(&covered), "covered {covered}");
}

#[test]
fn nearer_box_occludes_farther_in_any_draw_order() {
    let near = boxed([0.0, 0.0, 1.0], [0.1, 0.1, 0.05], [0.0, 1.0, 0.0]);
    let far = boxed([0.0, 0.0, 2.0], [0.5, 0.5, 0.05], [1.0, 0.0, 0.0]);
    for prims in [
        vec![near.clone(), far.clone()],
        vec![far.clone(), near.clone()],
    ] {
        let scene = Scene {
            primitives: prims,
            background: [0.0; 3],
            light: light(),
        };
        let img = render(&scene, &camera(W));
        let centre = px(&img, 32, 32);
        assert!(centre[1] > 200 && centre[0] == 0, "centre {centre:?}");
        // Beyond the near box (half width 6.7 px at z=0.95) the far box shows.
        let side = px(&img, 32 + 10, 32);
        assert!(side[0] > 200 && side[1] == 0, "side {side:?}");
    }
}

#[test]
fn id_buffer_names_the_visible_primitive() {
    let scene = Scene {
        primitives: vec![
            boxed([0.0, 0.0, 2.0], [0.5, 0.5, 0.05], [1.0, 0.0, 0.0]),
            boxed([0.0, 0.0, 1.0], [0.1, 0.1, 0.05], [0.0, 1.0, 0.0]),
        ],
        background: [0.0; 3],
        light: light(),
    };
    let (rgb, ids) = Renderer::new().render_with_ids(&scene, &camera(W));
    assert_eq!(rgb, render(&scene, &camera(W)));
    assert_eq!(ids[(32 * W + 32) as usize], 1);
    assert_eq!(ids[(32 * W + 42) as usize], 0);
    assert_eq!(ids[0], NO_PRIMITIVE);
}

#[test]
fn geometry_crossing_the_near_plane_is_clipped_not_dropped() {
    // A floor slab from behind the camera to far ahead, below it: the lower half of the image
    // must show it, the upper half the background.
    let scene = Scene {
        primitives: vec![boxed([0.0, 0.5, 2.0], [3.0, 0.01, 3.0], [1.0, 1.0, 1.0])],
        background: [0.0; 3],
        light: Light {
            direction: Vector3::new(0.0, 1.0, 0.0),
            ambient: 0.5,
            diffuse: 0.5,
        },
    };
    let img = render(&scene, &camera(W));
    assert!(
        px(&img, 32, 60)[0] > 100,
        "floor just below the camera must be drawn"
    );
    assert!(px(&img, 32, 40)[0] > 100);
    assert_eq!(px(&img, 32, 10), [0, 0, 0]);
}

#[test]
fn objects_behind_the_camera_are_invisible() {
    let scene = Scene {
        primitives: vec![boxed([0.0, 0.0, -1.0], [0.3, 0.3, 0.3], [1.0, 1.0, 1.0])],
        background: [0.2; 3],
        light: light(),
    };
    let img = render(&scene, &camera(W));
    assert!(img.chunks(3).all(|p| p == img[..3].to_vec()));
}

#[test]
fn lambert_shading_darkens_faces_turned_from_the_light() {
    // Light travelling along +z hits the face looking at the camera (normal -z) fully.
    let lit = Scene {
        primitives: vec![boxed([0.0, 0.0, 1.1], [0.1, 0.1, 0.1], [1.0, 1.0, 1.0])],
        background: [0.0; 3],
        light: light(),
    };
    let mut dark = lit.clone();
    dark.light.direction = Vector3::new(1.0, 0.0, 0.0);
    let a = px(&render(&lit, &camera(W)), 32, 32);
    let b = px(&render(&dark, &camera(W)), 32, 32);
    assert_eq!(a, [255, 255, 255]);
    // Ambient only: linear 0.3 → sRGB ≈ 149.
    assert!((b[0] as i32 - 149).abs() <= 2, "{b:?}");
}

#[test]
fn spheres_and_cylinders_cover_their_silhouettes() {
    for shape in [
        Shape::Sphere { radius: 0.1 },
        Shape::Cylinder {
            radius: 0.1,
            half_height: 0.1,
        },
    ] {
        let scene = Scene {
            primitives: vec![Primitive {
                shape,
                world_from_shape: Isometry3::translation(0.0, 0.0, 1.0),
                surface: Surface::Solid([1.0, 1.0, 0.0]),
            }],
            background: [0.0; 3],
            light: light(),
        };
        let img = render(&scene, &camera(W));
        assert!(px(&img, 32, 32)[0] > 100, "{shape:?} centre");
        assert_eq!(px(&img, 32 + 12, 32), [0, 0, 0], "{shape:?} outside");
        assert_eq!(px(&img, 32, 32 + 12), [0, 0, 0], "{shape:?} outside");
    }
}

#[test]
fn checker_alternates_in_world_xy() {
    // A wall at z = 1 facing the camera with 0.1 m cells: columns 6.4 px wide alternate.
    let scene = Scene {
        primitives: vec![Primitive {
            shape: Shape::Box {
                half_extents: Vector3::new(1.0, 1.0, 0.01),
            },
            world_from_shape: Isometry3::translation(0.0, 0.0, 1.01),
            surface: Surface::Checker {
                a: [1.0, 1.0, 1.0],
                b: [0.0, 0.0, 0.0],
                cell: 0.1,
            },
        }],
        background: [0.5; 3],
        light: light(),
    };
    let img = render(&scene, &camera(W));
    // World x in [0, 0.1) and y in [0, 0.1) is cell (0, 0): colour a. Its neighbour in x is b.
    let a = px(&img, 35, 35);
    let b = px(&img, 35 - 6, 35);
    let c = px(&img, 35 - 6, 35 - 6);
    assert_eq!(a, [255, 255, 255]);
    assert_eq!(b, [0, 0, 0]);
    assert_eq!(c, [255, 255, 255]);
}

#[test]
fn noise_varies_by_cell_and_by_seed_and_is_deterministic() {
    let wall = |seed| Scene {
        primitives: vec![Primitive {
            shape: Shape::Box {
                half_extents: Vector3::new(1.0, 1.0, 0.01),
            },
            world_from_shape: Isometry3::translation(0.0, 0.0, 1.01),
            surface: Surface::Noise {
                base: [0.5, 0.5, 0.5],
                amplitude: 0.5,
                cell: 0.05,
                seed,
            },
        }],
        background: [0.0; 3],
        light: light(),
    };
    let a = render(&wall(1), &camera(W));
    let distinct: std::collections::BTreeSet<u8> = a.chunks(3).map(|p| p[0]).collect();
    assert!(distinct.len() > 8, "noise should vary: {distinct:?}");
    assert_eq!(a, render(&wall(1), &camera(W)));
    assert_ne!(a, render(&wall(2), &camera(W)));
}

#[test]
fn rendering_is_deterministic_and_reuse_matches_fresh() {
    let scene = Scene {
        primitives: vec![
            boxed([0.1, 0.0, 1.5], [0.2, 0.1, 0.1], [0.8, 0.2, 0.1]),
            Primitive {
                shape: Shape::Sphere { radius: 0.15 },
                world_from_shape: Isometry3::new(
                    Vector3::new(-0.2, 0.1, 1.2),
                    Vector3::new(0.3, 0.2, 0.1),
                ),
                surface: Surface::Checker {
                    a: [0.9, 0.9, 0.9],
                    b: [0.1, 0.4, 0.1],
                    cell: 0.03,
                },
            },
        ],
        background: [0.1, 0.1, 0.2],
        light: light(),
    };
    let first = render(&scene, &camera(96));
    let mut r = Renderer::new();
    let mut out = Vec::new();
    r.render_into(&scene, &camera(32), &mut out);
    r.render_into(&scene, &camera(96), &mut out);
    assert_eq!(first, out);
    assert_eq!(first, render(&scene, &camera(96)));
}

#[test]
fn project_matches_the_pinhole_model() {
    let cam = camera(W);
    let (u, v, z) = project(&cam, &Point3::new(0.1, -0.05, 1.0)).expect("in front");
    assert!(
        (u - (32.0 + 6.4)).abs() < 1e-9
            && (v - (32.0 - 3.2)).abs() < 1e-9
            && (z - 1.0).abs() < 1e-12
    );
    assert!(project(&cam, &Point3::new(0.0, 0.0, -1.0)).is_none());
}
