//! The simulated G1 world.

pub mod scene;

pub mod embodiment;
pub mod env;
pub mod expert;
pub mod ik;
pub mod kinematics;
pub mod objects;
pub mod render;
pub mod robot;
pub mod tasks;
pub mod world;

/// The fixed control rate of every simulated robot, Hz (one `Env::step` is 1/20 s).
pub const CONTROL_HZ: f64 = 20.0;
