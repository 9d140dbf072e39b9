//! joyra-model: the policy's mathematics — tensors with reverse-mode autodiff on faer, the VLM
//! backbone, the Perceiver flow-matching action expert, FAST action tokens, the three stage
//! losses, AdamW, and the unified action space.
//!
//! It must not do I/O beyond (de)serialising its own configs and tokenizers, and must never
//! depend on the sampler, checkpoint, deploy, worker or coordinator crates.
//!
//! # Overview (what the trainer and deploy call)
//!
//! - [`config::ModelConfig`]: serde sizes; `ModelConfig::named("tiny" | "small" | "base")`,
//!   `with_vocab_size(n)` with the tokenizers' joint vocabulary.
//! - [`vla::Vla`]: the policy. `Vla::new(cfg, seed) -> Result<Vla, ModelError>` (deterministic
//!   init); `params()` / `params_mut()` give the [`params::ParamStore`];
//!   `loss_and_grad(&examples, &stage, noise_seed, &mut grads) -> Result<LossReport, _>`
//!   OVERWRITES the flat `grads` (same layout as the parameters) with d loss / d params;
//!   `loss_and_grad_with_hook(…, &mut |range| …)` also reports each parameter's gradient range
//!   as soon as it is final during backward, and `loss_and_grad_with_values(…, &mut |range,
//!   values| …)` hands over those final values too (the worker's bucketed all-reduce overlapped
//!   with backward reduces them while backward goes on); `loss(…)` is the
//!   forward only; `infer(&example, max_subtask_tokens, eos, noise_seed) -> Inference
//!   { subtask_tokens, actions }` generates the subtask greedily from the KV-cached prefix, then
//!   the `horizon × ACTION_DIM` chunk by `flow.steps` Euler steps from noise (τ = 0) to data.
//! - [`params::ParamStore`]: ONE flat `Vec<f32>` with named views (`backbone.layers.0.attn.wq.w`);
//!   `iter()` → (name, shape, values), `flat()` / `flat_mut()`, `len()`, `load_named(name, values)`.
//! - [`loss::StageLoss`] (`Stage1`, `Stage2 { alpha }`, `Stage3`) and [`loss::LossReport`]
//!   (`total`, `nll`, `flow`, `nll_tokens`, `flow_elements`).
//! - [`optim::AdamW`] with [`optim::LrSchedule`] (warm-up + cosine) and global-norm clipping,
//!   on flat slices: `adamw.step(params.flat_mut(), &grads)`; [`ema::Ema`], the moving average
//!   of the weights a policy is exported with.
//! - Below them: [`tape`] (reverse-mode autodiff, a Wengert list), [`backend`] (the GEMM seam,
//!   faer on the CPU), [`layers`], [`backbone`], [`expert`], [`flow`], [`kernels`].
//! - Beside the paper's blocks: [`readouts`], the add-ons a config may switch on (keypoints,
//!   the fitted pixel read-outs, the keypose head, the keypose prior), each behind
//!   [`readouts::Readout`].
//!
//! The input type is [`batch::Example`]; the tokenizers ([`tokens`]) build it.

pub mod action_space;
pub mod backbone;
pub mod backend;
pub mod batch;
pub mod config;
pub mod ema;
pub mod error;
pub mod expert;
pub mod flow;
pub mod kernels;
pub mod layers;
pub mod loss;
pub mod normalize;
pub mod optim;
pub mod params;
pub mod readouts;
pub mod tape;
pub mod tokens;
pub mod vla;
