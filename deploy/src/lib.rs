//! joyra-deploy: where a policy meets a robot — the simulated AgiBot G1 world (kinematics,
//! QP inverse kinematics, renderer, the six benchmark tasks and their scripted experts), the
//! generator of the four data sources, the robot runtime, evaluation and DAgger's recovery
//! demonstrations (the policy drives, the scripted expert takes over).
//!
//! It must not contain the training loop: the robot runtime never pulls in the worker or the
//! coordinator.

pub mod cli;
pub mod dagger;
pub mod datagen;
pub mod eval;
pub mod promote;
pub mod quickstart;
pub mod runtime;
pub mod sim;
