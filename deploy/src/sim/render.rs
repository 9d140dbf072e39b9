//! The software renderer: turns a [`Scene`] seen by a [`Camera`] into RGB8 bytes.
//!
//! A small triangle rasteriser. Each [`Shape`] has a unit mesh, built once and cached (a box of
//! 12 triangles, a cylinder of [`CYLINDER_SEGMENTS`] segments, a UV sphere of
//! [`SPHERE_SEGMENTS`] × [`SPHERE_RINGS`]); a primitive scales it by its dimensions, moves it
//! into the camera frame, drops it when its bounding sphere lies outside the view frustum,
//! culls back faces, clips against the near plane ([`NEAR_M`]), and rasterises with a
//! z-buffer of 1/z and perspective-correct interpolation. Shading is Lambert plus ambient from
//! the scene's [`Light`], evaluated per vertex (Gouraud) with smooth normals on spheres and
//! cylinder sides; surface patterns ([`Surface::Checker`], [`Surface::Noise`]) are evaluated
//! per pixel at the world position. Colours are linear; the output is sRGB-encoded.
//!
//! The output is a pure function of its inputs: no threads, no global state other than the
//! immutable mesh cache, so the same scene gives the same bytes.
//!
//! This module must not know the world: it draws what [`Scene`] lists and nothing else.

use std::sync::OnceLock;

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

use super::scene::{Camera, Light, Scene, Shape, Surface};

/// Distance of the near clipping plane in front of the camera (m).
pub const NEAR_M: f64 = 0.01;
/// Segments around a cylinder's axis.
pub const CYLINDER_SEGMENTS: usize = 24;
/// Segments around a sphere's axis (longitude).
pub const SPHERE_SEGMENTS: usize = 18;
/// Rings from pole to pole (latitude).
pub const SPHERE_RINGS: usize = 10;
/// Largest image side the renderer accepts (pixels); larger cameras are clamped.
pub const MAX_SIDE_PX: u32 = 1024;

/// Marks a pixel that no primitive covers in an id buffer from [`Renderer::render_with_ids`].
pub const NO_PRIMITIVE: u32 = u32::MAX;

/// An indexed triangle mesh of unit size in the shape's frame.
#[derive(Debug)]
struct UnitMesh {
    /// Vertex positions.
    positions: Vec<[f32; 3]>,
    /// Outward unit normals, one per vertex.
    normals: Vec<[f32; 3]>,
    /// Triangles, counter-clockwise seen from outside.
    triangles: Vec<[u32; 3]>,
}

impl UnitMesh {
    fn new() -> Self {
        UnitMesh {
            positions: Vec::new(),
            normals: Vec::new(),
            triangles: Vec::new(),
        }
    }

    fn vertex(&mut self, p: [f32; 3], n: [f32; 3]) -> u32 {
        let i = self.positions.len() as u32;
        self.positions.push(p);
        self.normals.push(n);
        i
    }

    /// Adds a triangle, ordering it so that its geometric normal points along the mean of its
    /// vertex normals (outward), and skipping degenerate ones (sphere poles).
    fn triangle(&mut self, a: u32, b: u32, c: u32) {
        let p = |i: u32| Vector3::from(self.positions[i as usize]);
        let n = |i: u32| Vector3::from(self.normals[i as usize]);
        let geometric = (p(b) - p(a)).cross(&(p(c) - p(a)));
        if geometric.norm() < 1e-9 {
            return;
        }
        if geometric.dot(&(n(a) + n(b) + n(c))) >= 0.0 {
            self.triangles.push([a, b, c]);
        } else {
            self.triangles.push([a, c, b]);
        }
    }
}

/// The cube `[-1, 1]^3` with flat faces.
fn unit_box() -> UnitMesh {
    let mut m = UnitMesh::new();
    for axis in 0..3 {
        for sign in [-1.0f32, 1.0] {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let mut n = [0.0f32; 3];
            n[axis] = sign;
            let mut corner = |su: f32, sv: f32| {
                let mut p = [0.0f32; 3];
                p[axis] = sign;
                p[u] = su;
                p[v] = sv;
                m.vertex(p, n)
            };
            let a = corner(-1.0, -1.0);
            let b = corner(1.0, -1.0);
            let c = corner(1.0, 1.0);
            let d = corner(-1.0, 1.0);
            m.triangle(a, b, c);
            m.triangle(a, c, d);
        }
    }
    m
}

/// The cylinder of radius 1 along z from -1 to 1: smooth sides, flat caps.
fn unit_cylinder() -> UnitMesh {
    let mut m = UnitMesh::new();
    let ring: Vec<(f32, f32)> = (0..=CYLINDER_SEGMENTS)
        .map(|i| {
            let a = std::f64::consts::TAU * i as f64 / CYLINDER_SEGMENTS as f64;
            (a.cos() as f32, a.sin() as f32)
        })
        .collect();
    for w in ring.windows(2) {
        let ((c0, s0), (c1, s1)) = (w[0], w[1]);
        let a = m.vertex([c0, s0, -1.0], [c0, s0, 0.0]);
        let b = m.vertex([c1, s1, -1.0], [c1, s1, 0.0]);
        let c = m.vertex([c1, s1, 1.0], [c1, s1, 0.0]);
        let d = m.vertex([c0, s0, 1.0], [c0, s0, 0.0]);
        m.triangle(a, b, c);
        m.triangle(a, c, d);
    }
    for z in [-1.0f32, 1.0] {
        let n = [0.0, 0.0, z];
        let centre = m.vertex([0.0, 0.0, z], n);
        let rim: Vec<u32> = ring.iter().map(|&(c, s)| m.vertex([c, s, z], n)).collect();
        for w in rim.windows(2) {
            m.triangle(centre, w[0], w[1]);
        }
    }
    m
}

/// The UV sphere of radius 1 with smooth normals.
fn unit_sphere() -> UnitMesh {
    let mut m = UnitMesh::new();
    let mut index = vec![vec![0u32; SPHERE_SEGMENTS + 1]; SPHERE_RINGS + 1];
    for (r, row) in index.iter_mut().enumerate() {
        let theta = std::f64::consts::PI * r as f64 / SPHERE_RINGS as f64;
        for (s, slot) in row.iter_mut().enumerate() {
            let phi = std::f64::consts::TAU * s as f64 / SPHERE_SEGMENTS as f64;
            let p = [
                (theta.sin() * phi.cos()) as f32,
                (theta.sin() * phi.sin()) as f32,
                theta.cos() as f32,
            ];
            *slot = m.vertex(p, p);
        }
    }
    for r in 0..SPHERE_RINGS {
        for s in 0..SPHERE_SEGMENTS {
            let (a, b) = (index[r][s], index[r][s + 1]);
            let (c, d) = (index[r + 1][s + 1], index[r + 1][s]);
            m.triangle(a, b, c);
            m.triangle(a, c, d);
        }
    }
    m
}

struct Meshes {
    cube: UnitMesh,
    cylinder: UnitMesh,
    sphere: UnitMesh,
}

fn meshes() -> &'static Meshes {
    static MESHES: OnceLock<Meshes> = OnceLock::new();
    MESHES.get_or_init(|| Meshes {
        cube: unit_box(),
        cylinder: unit_cylinder(),
        sphere: unit_sphere(),
    })
}

/// Linear 0..1 → sRGB byte, by a table of [`SRGB_LUT_LEN`] entries.
const SRGB_LUT_LEN: usize = 4096;

fn srgb_lut() -> &'static [u8; SRGB_LUT_LEN] {
    static LUT: OnceLock<[u8; SRGB_LUT_LEN]> = OnceLock::new();
    LUT.get_or_init(|| {
        let mut t = [0u8; SRGB_LUT_LEN];
        for (i, slot) in t.iter_mut().enumerate() {
            let c = i as f64 / (SRGB_LUT_LEN - 1) as f64;
            let s = if c <= 0.003_130_8 {
                12.92 * c
            } else {
                1.055 * c.powf(1.0 / 2.4) - 0.055
            };
            *slot = (s * 255.0).round().clamp(0.0, 255.0) as u8;
        }
        t
    })
}

/// Encodes one linear channel (clamped to 0..1) as an sRGB byte.
#[inline]
pub fn linear_to_srgb8(c: f32) -> u8 {
    let c = if c.is_nan() { 0.0 } else { c.clamp(0.0, 1.0) };
    srgb_lut()[(c * (SRGB_LUT_LEN - 1) as f32 + 0.5) as usize]
}

/// A 64-bit mix (SplitMix64 finaliser): a deterministic hash for noise cells.
#[inline]
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The colour of `surface` at world point `p` (linear RGB).
#[inline]
fn surface_colour(surface: &Surface, p: [f32; 3]) -> [f32; 3] {
    match *surface {
        Surface::Solid(c) => c,
        Surface::Checker { a, b, cell } => {
            let cell = cell.max(1e-6) as f32;
            let ix = (p[0] / cell).floor() as i64;
            let iy = (p[1] / cell).floor() as i64;
            if (ix + iy).rem_euclid(2) == 0 {
                a
            } else {
                b
            }
        }
        Surface::Noise {
            base,
            amplitude,
            cell,
            seed,
        } => {
            let cell = cell.max(1e-6) as f32;
            let ix = (p[0] / cell).floor() as i64 as u64;
            let iy = (p[1] / cell).floor() as i64 as u64;
            let iz = (p[2] / cell).floor() as i64 as u64;
            let h = mix64(
                seed ^ mix64(ix.wrapping_mul(0x9e37_79b9_7f4a_7c15))
                    ^ mix64(iy.wrapping_mul(0xc2b2_ae3d_27d4_eb4f) ^ 1)
                    ^ mix64(iz.wrapping_mul(0x1656_67b1_9e37_79f9) ^ 2),
            );
            // Uniform in [-1, 1).
            let u = (h >> 40) as f32 / (1u64 << 23) as f32 - 1.0;
            let f = 1.0 + amplitude * u;
            [base[0] * f, base[1] * f, base[2] * f]
        }
    }
}

/// A vertex after transformation: camera-frame position, world position, shade.
#[derive(Debug, Clone, Copy)]
struct Vert {
    cam: [f32; 3],
    world: [f32; 3],
    shade: f32,
}

impl Vert {
    fn lerp(a: &Vert, b: &Vert, t: f32) -> Vert {
        let l = |x: f32, y: f32| x + (y - x) * t;
        Vert {
            cam: [
                l(a.cam[0], b.cam[0]),
                l(a.cam[1], b.cam[1]),
                l(a.cam[2], b.cam[2]),
            ],
            world: [
                l(a.world[0], b.world[0]),
                l(a.world[1], b.world[1]),
                l(a.world[2], b.world[2]),
            ],
            shade: l(a.shade, b.shade),
        }
    }
}

/// The camera's intrinsics in the form the rasteriser uses.
#[derive(Debug, Clone, Copy)]
struct Intrinsics {
    width: usize,
    height: usize,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
}

/// Frustum side planes through the camera centre, as inward unit normals.
fn frustum_planes(k: &Intrinsics) -> [Vector3<f64>; 4] {
    let (fx, fy, cx, cy) = (k.fx as f64, k.fy as f64, k.cx as f64, k.cy as f64);
    let (w, h) = (k.width as f64, k.height as f64);
    [
        Vector3::new(fx, 0.0, cx).normalize(),
        Vector3::new(-fx, 0.0, w - cx).normalize(),
        Vector3::new(0.0, fy, cy).normalize(),
        Vector3::new(0.0, -fy, h - cy).normalize(),
    ]
}

/// Scale of the unit mesh and radius of the bounding sphere of a shape.
fn shape_scale(shape: &Shape) -> (Vector3<f64>, f64) {
    match *shape {
        Shape::Box { half_extents } => {
            let s = half_extents.abs();
            (s, s.norm())
        }
        Shape::Cylinder {
            radius,
            half_height,
        } => {
            let (r, h) = (radius.abs(), half_height.abs());
            (Vector3::new(r, r, h), (r * r + h * h).sqrt())
        }
        Shape::Sphere { radius } => {
            let r = radius.abs();
            (Vector3::new(r, r, r), r)
        }
    }
}

/// A reusable renderer: holds the z-buffer and scratch space so that rendering many frames
/// allocates nothing after the first.
#[derive(Debug, Default)]
pub struct Renderer {
    depth: Vec<f32>,
    ids: Vec<u32>,
    verts: Vec<Vert>,
}

impl Renderer {
    /// A renderer with empty buffers (they grow to the first camera's size).
    pub fn new() -> Self {
        Self::default()
    }

    /// Renders `scene` from `camera` into `out` (resized to `width * height * 3`, row-major
    /// RGB8, sRGB-encoded).
    pub fn render_into(&mut self, scene: &Scene, camera: &Camera, out: &mut Vec<u8>) {
        self.draw(scene, camera, out, false);
    }

    /// Renders `scene` and also returns, per pixel, the index into `scene.primitives` of the
    /// primitive seen there ([`NO_PRIMITIVE`] for background). Used to find what is visible
    /// (boxes and counts for VQA).
    pub fn render_with_ids(&mut self, scene: &Scene, camera: &Camera) -> (Vec<u8>, Vec<u32>) {
        let mut out = Vec::new();
        self.draw(scene, camera, &mut out, true);
        (out, self.ids.clone())
    }

    fn draw(&mut self, scene: &Scene, camera: &Camera, out: &mut Vec<u8>, with_ids: bool) {
        let k = Intrinsics {
            width: camera.width.min(MAX_SIDE_PX) as usize,
            height: camera.height.min(MAX_SIDE_PX) as usize,
            fx: camera.fx as f32,
            fy: camera.fy as f32,
            cx: camera.cx as f32,
            cy: camera.cy as f32,
        };
        let n_px = k.width * k.height;
        out.clear();
        let bg = scene.background.map(linear_to_srgb8);
        out.reserve(n_px * 3);
        for _ in 0..n_px {
            out.extend_from_slice(&bg);
        }
        self.depth.clear();
        self.depth.resize(n_px, 0.0);
        self.ids.clear();
        if with_ids {
            self.ids.resize(n_px, NO_PRIMITIVE);
        }
        if n_px == 0 {
            return;
        }
        let camera_from_world = camera.world_from_camera.inverse();
        let planes = frustum_planes(&k);
        let light = light_direction(&scene.light);
        let meshes = meshes();
        for (index, prim) in scene.primitives.iter().enumerate() {
            let (scale, radius) = shape_scale(&prim.shape);
            if !scale.iter().all(|s| s.is_finite()) {
                continue;
            }
            let camera_from_shape: Isometry3<f64> = camera_from_world * prim.world_from_shape;
            let centre = camera_from_shape.translation.vector;
            if centre.z + radius < NEAR_M || planes.iter().any(|n| n.dot(&centre) < -radius) {
                continue;
            }
            let mesh = match prim.shape {
                Shape::Box { .. } => &meshes.cube,
                Shape::Cylinder { .. } => &meshes.cylinder,
                Shape::Sphere { .. } => &meshes.sphere,
            };
            let id = if with_ids { Some(index as u32) } else { None };
            self.draw_mesh(
                mesh,
                &scale,
                &camera_from_shape,
                &prim.world_from_shape,
                &prim.surface,
                &scene.light,
                &light,
                &k,
                out,
                id,
            );
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn draw_mesh(
        &mut self,
        mesh: &UnitMesh,
        scale: &Vector3<f64>,
        camera_from_shape: &Isometry3<f64>,
        world_from_shape: &Isometry3<f64>,
        surface: &Surface,
        light: &Light,
        light_dir: &Vector3<f64>,
        k: &Intrinsics,
        out: &mut [u8],
        id: Option<u32>,
    ) {
        let rc: Matrix3<f32> = camera_from_shape
            .rotation
            .to_rotation_matrix()
            .matrix()
            .cast();
        let tc: Vector3<f32> = camera_from_shape.translation.vector.cast();
        let rw: Matrix3<f32> = world_from_shape
            .rotation
            .to_rotation_matrix()
            .matrix()
            .cast();
        let tw: Vector3<f32> = world_from_shape.translation.vector.cast();
        let s: Vector3<f32> = scale.cast();
        let l: Vector3<f32> = (-light_dir).cast();
        let (ambient, diffuse) = (light.ambient, light.diffuse);
        self.verts.clear();
        for (p, n) in mesh.positions.iter().zip(&mesh.normals) {
            let local = Vector3::new(p[0] * s.x, p[1] * s.y, p[2] * s.z);
            let cam = rc * local + tc;
            let world = rw * local + tw;
            let normal = rw * Vector3::from(*n);
            let shade = ambient + diffuse * normal.dot(&l).max(0.0);
            self.verts.push(Vert {
                cam: cam.into(),
                world: world.into(),
                shade,
            });
        }
        let near = NEAR_M as f32;
        let verts = std::mem::take(&mut self.verts);
        for tri in &mesh.triangles {
            let [a, b, c] = tri.map(|i| verts[i as usize]);
            // Back-face culling: the camera sits at the origin of the camera frame.
            let (pa, pb, pc) = (
                Vector3::from(a.cam),
                Vector3::from(b.cam),
                Vector3::from(c.cam),
            );
            if (pb - pa).cross(&(pc - pa)).dot(&pa) >= 0.0 {
                continue;
            }
            let inside = [a.cam[2] >= near, b.cam[2] >= near, c.cam[2] >= near];
            match inside.iter().filter(|&&x| x).count() {
                3 => self.raster(&a, &b, &c, surface, k, out, id),
                0 => {}
                _ => {
                    // Sutherland–Hodgman against z = near: at most 4 vertices.
                    let poly = [a, b, c];
                    let mut clipped: [Vert; 4] = [a; 4];
                    let mut n = 0;
                    for i in 0..3 {
                        let (cur, next) = (&poly[i], &poly[(i + 1) % 3]);
                        let (ci, ni) = (cur.cam[2] >= near, next.cam[2] >= near);
                        if ci {
                            clipped[n] = *cur;
                            n += 1;
                        }
                        if ci != ni {
                            let t = (near - cur.cam[2]) / (next.cam[2] - cur.cam[2]);
                            clipped[n] = Vert::lerp(cur, next, t);
                            n += 1;
                        }
                    }
                    for j in 1..n.saturating_sub(1) {
                        self.raster(
                            &clipped[0],
                            &clipped[j],
                            &clipped[j + 1],
                            surface,
                            k,
                            out,
                            id,
                        );
                    }
                }
            }
        }
        self.verts = verts;
    }

    /// Rasterises one triangle whose vertices all lie in front of the near plane.
    #[allow(clippy::too_many_arguments)]
    fn raster(
        &mut self,
        a: &Vert,
        b: &Vert,
        c: &Vert,
        surface: &Surface,
        k: &Intrinsics,
        out: &mut [u8],
        id: Option<u32>,
    ) {
        let project = |v: &Vert| {
            let iz = 1.0 / v.cam[2];
            (k.fx * v.cam[0] * iz + k.cx, k.fy * v.cam[1] * iz + k.cy, iz)
        };
        let (x0, y0, iz0) = project(a);
        let (x1, y1, iz1) = project(b);
        let (x2, y2, iz2) = project(c);
        let area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0);
        if !area.is_finite() || area.abs() < 1e-12 {
            return;
        }
        let inv_area = 1.0 / area;
        let min_x = x0.min(x1).min(x2);
        let max_x = x0.max(x1).max(x2);
        let min_y = y0.min(y1).min(y2);
        let max_y = y0.max(y1).max(y2);
        // Pixel i covers [i, i+1); its centre is i + 0.5.
        let px0 = (min_x - 0.5).ceil().max(0.0);
        let px1 = (max_x - 0.5).floor().min(k.width as f32 - 1.0);
        let py0 = (min_y - 0.5).ceil().max(0.0);
        let py1 = (max_y - 0.5).floor().min(k.height as f32 - 1.0);
        if px0 > px1 || py0 > py1 {
            return;
        }
        let (px0, px1, py0, py1) = (px0 as usize, px1 as usize, py0 as usize, py1 as usize);
        let solid = match surface {
            Surface::Solid(c) => Some(*c),
            _ => None,
        };
        // Edge functions, normalised so that the three barycentrics sum to one.
        let e = |xa: f32, ya: f32, xb: f32, yb: f32, x: f32, y: f32| {
            ((xb - xa) * (y - ya) - (yb - ya) * (x - xa)) * inv_area
        };
        let (sa, sb, sc) = (a.shade * iz0, b.shade * iz1, c.shade * iz2);
        for py in py0..=py1 {
            let y = py as f32 + 0.5;
            let fx0 = px0 as f32 + 0.5;
            // Barycentric of vertex a is the edge b→c, etc.; step per pixel in x.
            let mut w0 = e(x1, y1, x2, y2, fx0, y);
            let mut w1 = e(x2, y2, x0, y0, fx0, y);
            let mut w2 = e(x0, y0, x1, y1, fx0, y);
            let d0 = -(y2 - y1) * inv_area;
            let d1 = -(y0 - y2) * inv_area;
            let d2 = -(y1 - y0) * inv_area;
            let row = py * k.width;
            for px in px0..=px1 {
                if w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0 {
                    let iz = w0 * iz0 + w1 * iz1 + w2 * iz2;
                    let p = row + px;
                    if iz > self.depth[p] {
                        self.depth[p] = iz;
                        let inv = 1.0 / iz;
                        let shade = (w0 * sa + w1 * sb + w2 * sc) * inv;
                        let colour = match solid {
                            Some(c) => c,
                            None => {
                                let (q0, q1, q2) = (w0 * iz0 * inv, w1 * iz1 * inv, w2 * iz2 * inv);
                                let world = [
                                    q0 * a.world[0] + q1 * b.world[0] + q2 * c.world[0],
                                    q0 * a.world[1] + q1 * b.world[1] + q2 * c.world[1],
                                    q0 * a.world[2] + q1 * b.world[2] + q2 * c.world[2],
                                ];
                                surface_colour(surface, world)
                            }
                        };
                        let o = p * 3;
                        out[o] = linear_to_srgb8(colour[0] * shade);
                        out[o + 1] = linear_to_srgb8(colour[1] * shade);
                        out[o + 2] = linear_to_srgb8(colour[2] * shade);
                        if let Some(id) = id {
                            self.ids[p] = id;
                        }
                    }
                }
                w0 += d0;
                w1 += d1;
                w2 += d2;
            }
        }
    }
}

/// The unit direction the light travels; straight down when the scene's is zero or not finite.
fn light_direction(light: &Light) -> Vector3<f64> {
    let d = light.direction;
    let n = d.norm();
    if n.is_finite() && n > 1e-12 {
        d / n
    } else {
        Vector3::new(0.0, 0.0, -1.0)
    }
}

/// Renders `scene` as seen by `camera`: RGB8, row-major, `width * height * 3` bytes
/// (sRGB-encoded). Deterministic: the same inputs give the same bytes.
pub fn render(scene: &Scene, camera: &Camera) -> Vec<u8> {
    let mut out = Vec::new();
    Renderer::new().render_into(scene, camera, &mut out);
    out
}

/// Projects a world point through `camera`'s intrinsics and extrinsics: `Some((u, v, depth))`
/// in pixels (OpenCV convention; pixel `i` spans `[i, i+1)`) when it lies in front of the near
/// plane, `None` behind the camera. The pixel may fall outside the image.
pub fn project(camera: &Camera, world: &Point3<f64>) -> Option<(f64, f64, f64)> {
    let p = camera.world_from_camera.inverse_transform_point(world);
    if p.z < NEAR_M {
        return None;
    }
    Some((
        camera.fx * p.x / p.z + camera.cx,
        camera.fy * p.y / p.z + camera.cy,
        p.z,
    ))
}

/// The number of triangles of the unit mesh of `shape` (for benchmarks and tests).
pub fn triangle_count(shape: &Shape) -> usize {
    let m = meshes();
    match shape {
        Shape::Box { .. } => m.cube.triangles.len(),
        Shape::Cylinder { .. } => m.cylinder.triangles.len(),
        Shape::Sphere { .. } => m.sphere.triangles.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every triangle of every unit mesh winds counter-clockwise seen from outside: its
    /// geometric normal points away from the shape's centre.
    #[test]
    fn unit_meshes_wind_outward() {
        let m = meshes();
        for (name, mesh) in [
            ("box", &m.cube),
            ("cylinder", &m.cylinder),
            ("sphere", &m.sphere),
        ] {
            assert!(!mesh.triangles.is_empty(), "{name}");
            for t in &mesh.triangles {
                let p = t.map(|i| Vector3::from(mesh.positions[i as usize]));
                let n = (p[1] - p[0]).cross(&(p[2] - p[0]));
                let centroid = (p[0] + p[1] + p[2]) / 3.0;
                assert!(n.dot(&centroid) > 0.0, "{name} triangle {t:?} winds inward");
            }
        }
    }

    #[test]
    fn srgb_endpoints() {
        assert_eq!(linear_to_srgb8(0.0), 0);
        assert_eq!(linear_to_srgb8(1.0), 255);
        assert_eq!(linear_to_srgb8(2.0), 255);
        assert_eq!(linear_to_srgb8(f32::NAN), 0);
        // Linear 0.214 is sRGB ≈ 0.5.
        assert!((linear_to_srgb8(0.214) as i32 - 128).abs() <= 1);
    }
}
