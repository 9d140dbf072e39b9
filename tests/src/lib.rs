//! joyra's workspace integration tests: the real `joyra` binaries as separate processes on
//! simulated hosts. [`hosts`] makes the hosts (network namespaces, private `/dev/shm`) and
//! always removes them; [`cluster`] runs a coordinator, workers and clients on them and reads
//! what a job wrote. The tests are in `tests/tests/`: `across_hosts.rs` (training across
//! hosts, bitwise against one worker, peer and client mode) and `host_faults.rs` (SIGTERM, a
//! link going down); `benches/hosts_busbw.sh` times the all-reduce between two hosts by hand.
//! [`pods`] runs what the Helm chart renders as pods on such hosts (`chart.rs`).
#![deny(missing_docs)]

pub mod cluster;
pub mod hosts;
pub mod pods;
