//! joyra-model: the policy's mathematics — tensors with reverse-mode autodiff on faer, the VLM
//! backbone, the Perceiver flow-matching action expert, FAST action tokens, the three stage
//! losses, AdamW, and the unified action space.
//!
//! It must not do I/O beyond (de)serialising its own configs and tokenizers, and must never
//! depend on the sampler, checkpoint, deploy, worker or coordinator crates.

pub mod action_space;
pub mod batch;
pub mod normalize;
pub mod tokens;
