//! joyra-worker: one rank of data-parallel training — its training loop, and the collectives
//! that all-reduce the flat gradient buffer in a fixed summation order (iceoryx2 shared memory
//! within a host, zenoh across hosts), so that every rank holds the same parameter bits.
//!
//! It must not schedule jobs or own membership decisions: the coordinator does that.
#![deny(missing_docs)]

pub mod collective;
pub mod peer;
pub mod rank;
pub mod train;
