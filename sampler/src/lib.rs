//! joyra-sampler: what the trainer reads — the MCAP episode schema shared with the data
//! generator, the dataset index and normalisation statistics, the MixtureSampler that enforces
//! per-source, per-stage data ratios exactly, and the background loader.
//!
//! - [`episode`]: the episode types; [`mcap_io`]: their MCAP encoding ([`EpisodeWriter`],
//!   [`EpisodeFile`]).
//! - [`index`]: [`DatasetIndex`] over a directory of MCAP files, and [`index::compute_stats`]
//!   giving `joyra_model::normalize::NormStats`.
//! - [`mixture`]: [`MixtureSampler`], (seed, stage, step) → global batch of [`SampleRef`]s and
//!   per-rank slices.
//! - [`loader`]: [`Loader`], background threads turning a rank's slices into [`Sample`]s.
//! - [`waypoints`]: the keyposes at every corner of the commanded pose, not only the grasps.
//! - [`cli`]: `joyra data index|stats`.
//!
//! It must not know about the model's internals, transports or checkpoints: it turns files into
//! samples and (seed, stage, step) into batches, nothing more.

pub mod cli;
pub mod episode;
pub mod index;
pub mod keyposes;
pub mod loader;
pub mod mcap_io;
pub mod mixture;
pub mod splits;
pub mod waypoints;

pub use index::{DatasetIndex, IndexError};
pub use loader::{Batch, Loader, LoaderConfig, LoaderError, Sample};
pub use mcap_io::{EpisodeFile, EpisodeWriter, McapIoError, WriterOptions};
pub use mixture::{
    ExhaustPolicy, MixtureSampler, SampleRef, SamplerError, SourceSpec, StageMixture, Weight,
};
