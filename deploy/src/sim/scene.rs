//! What the renderer draws: a flat list of shaded primitives seen by pinhole cameras. The world
//! produces a [`Scene`] each tick; the renderer turns it into RGB. Neither knows the other's
//! internals.

use nalgebra::{Isometry3, Vector3};

/// A primitive's geometry in its own frame (centred at the origin).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// An axis-aligned box with these half extents (m).
    Box { half_extents: Vector3<f64> },
    /// A cylinder along the local z axis.
    Cylinder { radius: f64, half_height: f64 },
    /// A sphere.
    Sphere { radius: f64 },
}

/// How a primitive's surface is coloured. Colours are linear RGB in 0..=1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Surface {
    /// One colour.
    Solid([f32; 3]),
    /// A checkerboard of two colours with squares of `cell` metres (world xy), for Hard textures.
    Checker { a: [f32; 3], b: [f32; 3], cell: f64 },
    /// One colour with seeded per-cell brightness noise of `amplitude` (0..1), cells of `cell` metres.
    Noise {
        base: [f32; 3],
        amplitude: f32,
        cell: f64,
        seed: u64,
    },
}

/// One thing to draw.
#[derive(Debug, Clone, PartialEq)]
pub struct Primitive {
    pub shape: Shape,
    /// The primitive's pose in the world (robot base) frame.
    pub world_from_shape: Isometry3<f64>,
    pub surface: Surface,
}

/// A directional light plus ambient term.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// Direction the light travels, world frame (need not be unit).
    pub direction: Vector3<f64>,
    /// Ambient intensity, 0..1.
    pub ambient: f32,
    /// Diffuse intensity, 0..1 (ambient + diffuse may exceed 1; the renderer clamps).
    pub diffuse: f32,
}

/// A pinhole camera: OpenCV convention (x right, y down, z forward), intrinsics in pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// The camera's pose in the world (robot base) frame.
    pub world_from_camera: Isometry3<f64>,
}

/// Everything needed to draw one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub primitives: Vec<Primitive>,
    /// Colour of pixels that no primitive covers.
    pub background: [f32; 3],
    pub light: Light,
}
