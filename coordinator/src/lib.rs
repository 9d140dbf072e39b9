//! joyra-coordinator: the `joyra` CLI's library — job specs ([`spec`]), the durable job
//! journal ([`journal`]), worker membership by zenoh liveliness ([`membership`]), the
//! coordinator service that validates jobs, forms groups and runs stages 1→2→3 ([`service`]),
//! its clients ([`client`]), the worker side of the protocol ([`agent`]) with a synthetic
//! training loop for rehearsals and tests ([`synthetic`]), per-step metrics and plots
//! ([`metrics`]), local mode ([`local`]), the job's end — evaluation and promotion of the
//! final checkpoint through the deploy crate ([`job_end`]) — and the subcommands ([`cli`]).
//! The control plane's security: the storage root a job's paths cannot leave ([`storage`]),
//! job owners and admins ([`security`]), the cluster's CA, certificates and zenoh access
//! control ([`keys`], `joyra keys cluster`) and `--zenoh-config` ([`transport`]). For
//! Kubernetes: health queryables and `joyra health` ([`health`]), `joyra worker --ranks N`
//! ([`ranks`]).
//!
//! It must not compute gradients or touch model parameters: workers train; the coordinator
//! decides who trains what, from which checkpoint, and remembers it across restarts.
#![deny(missing_docs)]

pub mod agent;
pub mod cli;
pub mod client;
pub mod datagen;
pub mod health;
pub mod job_end;
pub mod journal;
pub mod keys;
pub mod local;
pub mod membership;
pub mod metrics;
pub mod quickstart;
pub mod ranks;
pub mod security;
pub mod service;
pub mod spec;
pub mod storage;
pub mod synthetic;
pub mod transport;
