//! Training across simulated hosts with the real `tiny` model and the real binaries: a
//! `joyra coordinator` on host 0, `joyra worker` processes on hosts 1 and 2, W ranks
//! host-major. Same-host levels of the all-reduce go over iceoryx2 (each host's private
//! `/dev/shm`), cross-host levels over zenoh between the hosts' addresses; the final
//! parameters of a three-stage job equal one worker's (`joyra train --local`) bit for bit,
//! for power-of-two W (recursive halving) and for W = 3 and 6 (the direct reduce-scatter over
//! the padded tree) alike.
//!
//! New tests of training across hosts go here; fault tests go in `host_faults.rs`.

use std::sync::OnceLock;
use std::time::{Duration, Instant};

use joyra_tests::cluster::{
    differing_values, final_checkpoint, model_bits, model_spec_batch, model_spec_text,
    reference_bits, shared_data, Cluster, TensorBits,
};
use joyra_wire::JobState;

/// Steps per stage.
const STEPS: u64 = 4;
/// Micro-batches per global batch (the largest W here).
const MICRO: u32 = 4;

/// The spec every test of this file trains, for `workers` wanted.
fn spec(workers: u32) -> String {
    model_spec_text("hosts", shared_data(), STEPS, workers, MICRO, 20_000)
}

/// Micro-batches of the any-W spec: W = 1, 3 and 6 take blocks of 6, 2 and 1 (a global
/// batch of 12, two samples a micro-batch); 6 is not a power of two, so W = 1 sums it with
/// the padded tree too.
const MICRO_6: u32 = 6;

/// The spec of the any-W tests (W = 3 and 6), for `workers` wanted.
fn spec6(workers: u32) -> String {
    model_spec_batch(
        "hosts6",
        shared_data(),
        STEPS,
        workers,
        (12, MICRO_6),
        20_000,
    )
}

/// W = 1's final tensors of `spec(1)`, computed once for the file's tests.
fn reference() -> &'static Vec<TensorBits> {
    static REF: OnceLock<Vec<TensorBits>> = OnceLock::new();
    REF.get_or_init(|| reference_of("reference", &spec(1)))
}

/// W = 1's final tensors of `spec6(1)`, computed once for the file's tests.
fn reference6() -> &'static Vec<TensorBits> {
    static REF: OnceLock<Vec<TensorBits>> = OnceLock::new();
    REF.get_or_init(|| reference_of("reference6", &spec6(1)))
}

fn reference_of(name: &str, spec: &str) -> Vec<TensorBits> {
    let c = Cluster::new(name, 1);
    let t = Instant::now();
    let bits = reference_bits(&c.hosts, spec);
    eprintln!("{name} (W = 1): {:?}", t.elapsed());
    bits
}

/// What one run across hosts gave.
struct Run {
    /// The final model tensors.
    bits: Vec<TensorBits>,
    /// Bytes the coordinator's host received while the job ran.
    coordinator_rx: u64,
}

/// Trains `spec(per_host.iter().sum())` on a coordinator host plus one host per entry of
/// `per_host` (that many peer-mode workers each, or client-mode ones with `router`).
fn train_across(test: &str, per_host: &[usize], router: bool) -> Run {
    train_spec_across(test, per_host, router, spec)
}

/// [`train_across`] of `spec_for(W)`.
fn train_spec_across(
    test: &str,
    per_host: &[usize],
    router: bool,
    spec_for: fn(u32) -> String,
) -> Run {
    let mut c = Cluster::new(test, per_host.len() + 1);
    c.coordinator(if router { &["--mode", "router"] } else { &[] });
    for (h, &n) in per_host.iter().enumerate() {
        for k in 0..n {
            let id = format!("w{}{k}", h + 1);
            if router {
                c.worker_with(h + 1, &id, &["--mode", "client"]);
            } else {
                c.peer_worker(h + 1, &id);
            }
        }
    }
    let w: usize = per_host.iter().sum();
    let ids: Vec<String> = per_host
        .iter()
        .enumerate()
        .flat_map(|(h, &n)| (0..n).map(move |k| format!("w{}{k}", h + 1)))
        .collect();
    c.wait_joined(&ids.iter().map(String::as_str).collect::<Vec<_>>());
    let t = Instant::now();
    let rx0 = c.hosts.rx_bytes(0);
    let (job, dir) = c.submit(test, &spec_for(w as u32));
    let s = c.wait_for(&job, "the job's end", Duration::from_secs(240), |s| {
        s.state.is_terminal()
    });
    let coordinator_rx = c.hosts.rx_bytes(0) - rx0;
    eprintln!(
        "{test}: {per_host:?} workers per host, {:?}, coordinator host received {coordinator_rx} B",
        t.elapsed()
    );
    let logs = c.logs(&job);
    if s.state != JobState::Succeeded {
        c.hosts.dump_logs(60);
        panic!("{test} ended {s:?}\n{logs}");
    }
    // One generation a stage, each of all W workers in host-major order, no re-form.
    let quoted: Vec<String> = ids.iter().map(|id| format!("\"{id}\"")).collect();
    let ranks = format!("ranks [{}]", quoted.join(", "));
    assert_eq!(s.generation, 3, "one generation a stage:\n{logs}");
    assert_eq!(
        logs.matches(&ranks).count(),
        3,
        "{ranks} in every stage:\n{logs}"
    );
    // Every worker used the transports its layout asks for.
    for (h, &n) in per_host.iter().enumerate() {
        for k in 0..n {
            let log = c.hosts.log(&format!("w{}{k}", h + 1));
            let want_ice = format!("iceoryx2_partners={}", n - 1);
            assert!(
                log.contains("hierarchical all-reduce") && log.contains(&want_ice),
                "w{}{k}: expected {want_ice}:\n{log}",
                h + 1
            );
        }
    }
    Run {
        bits: model_bits(&final_checkpoint(&dir.join("run"))),
        coordinator_rx,
    }
}

/// The bytes the all-reduce moves between two ranks over a job: each rank sends its whole
/// gradient once a step (half in the reduce-scatter, half in the all-gather) at W = 2.
fn gradient_bytes_w2() -> u64 {
    let params: usize = reference().iter().map(|t| t.2.len()).sum();
    2 * 4 * params as u64 * 3 * STEPS
}

fn assert_equal_to_reference(test: &str, got: &[TensorBits]) {
    assert_equal_to(test, got, reference());
}

fn assert_equal_to(test: &str, got: &[TensorBits], want: &[TensorBits]) {
    let diff = differing_values(got, want);
    let total: usize = want.iter().map(|t| t.2.len()).sum();
    assert_eq!(
        diff, 0,
        "{test}: {diff} of {total} values differ from W = 1"
    );
}

#[test]
fn two_workers_on_two_hosts_peer_mode_equal_one_worker_and_bypass_the_coordinator() {
    let run = train_across("w2-peer", &[1, 1], false);
    assert_equal_to_reference("w2-peer", &run.bits);
    // The gradients went host to host: the coordinator's host saw control traffic only.
    let grads = gradient_bytes_w2();
    assert!(
        run.coordinator_rx < grads / 10,
        "the coordinator's host received {} B, the gradients are {grads} B: relayed?",
        run.coordinator_rx
    );
}

#[test]
fn four_workers_two_per_host_equal_one_worker() {
    let run = train_across("w4-2x2", &[2, 2], false);
    assert_equal_to_reference("w4-2x2", &run.bits);
}

#[test]
fn two_workers_as_clients_of_the_coordinator_router_equal_one_worker() {
    let run = train_across("w2-router", &[1, 1], true);
    assert_equal_to_reference("w2-router", &run.bits);
    // Client mode relays every gradient byte through the router (the coordinator).
    let grads = gradient_bytes_w2();
    assert!(
        run.coordinator_rx > grads,
        "the coordinator's host received {} B, less than the gradients' {grads} B",
        run.coordinator_rx
    );
}

#[test]
fn three_workers_on_three_hosts_equal_one_worker() {
    let run = train_spec_across("w3-3x1", &[1, 1, 1], false, spec6);
    assert_equal_to("w3-3x1", &run.bits, reference6());
}

#[test]
fn six_workers_two_per_host_on_three_hosts_equal_one_worker() {
    let run = train_spec_across("w6-3x2", &[2, 2, 2], false, spec6);
    assert_equal_to("w6-3x2", &run.bits, reference6());
}
