//! The simulated G1 world.

pub mod scene;
