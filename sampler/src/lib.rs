//! joyra-sampler: what the trainer reads — the MCAP episode schema shared with the data
//! generator, the dataset index and normalisation statistics, the MixtureSampler that enforces
//! per-source, per-stage data ratios exactly, and the background loader.
//!
//! It must not know about the model's internals, transports or checkpoints: it turns files into
//! samples and (seed, stage, step) into batches, nothing more.

pub mod episode;
pub mod mcap_io;

pub use mcap_io::{EpisodeFile, EpisodeWriter, McapIoError, WriterOptions};
pub mod mixture;

pub use mixture::{ExhaustPolicy, MixtureSampler, SampleRef, SamplerError, SourceSpec, StageMixture, Weight};
