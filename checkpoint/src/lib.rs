//! joyra-checkpoint: what survives every failure and what a robot runs — checkpoints as
//! safetensors plus a manifest, committed atomically, verified on load, retained by policy,
//! listed in a registry and promoted to robots through signed pointers.
//!
//! It must not know the model's architecture (it stores named f32 tensors and opaque JSON) nor
//! any transport.
