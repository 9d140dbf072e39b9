//! joyra-worker: one rank of data-parallel training — its training loop, and the collectives
//! that all-reduce the flat gradient buffer in a fixed summation order (iceoryx2 shared memory
//! within a host, zenoh across hosts), so that every rank holds the same parameter bits.
//!
//! It must not schedule jobs or own membership decisions: the coordinator does that.
//!
//! # Overview
//! - [`collective`]: the [`collective::Collective`] trait (`all_reduce_sum`, bucketed), the
//!   fixed-tree algorithm [`collective::RecursiveHalving`] over a [`collective::Link`]
//!   (iceoryx2, zenoh, hierarchical), [`collective::Local`] for W = 1, and
//!   [`collective::tree`] (the in-rank tree sum).
//! - [`rank`]: one training step of one rank; [`train`]: the stage loop with metrics,
//!   rank-0 checkpoints and resume.
//! - [`peer`] and the `joyra-allreduce-peer` / `joyra-train-peer` binaries: processes for the
//!   multi-process tests and the `allreduce` benchmark; [`cli`]: `joyra collective …`.
//! - [`data`]: the job's prepared data (index, norm stats, tokenizers) and
//!   [`data::DatasetExamples`], the MCAP-backed example source; [`runner`]:
//!   [`runner::ModelRunner`], the real `joyra_wire::StageRunner`; [`group`]: the collective
//!   a stage's host layout needs (iceoryx2, zenoh, or both).
#![deny(missing_docs)]

pub mod cli;
pub mod collective;
pub mod data;
pub mod group;
pub mod peer;
pub mod pixel_ridge;
pub mod rank;
pub mod runner;
pub mod train;
