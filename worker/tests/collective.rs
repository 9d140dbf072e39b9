//! Collectives with real processes and real transports: `joyra-allreduce-peer` ranks
//! all-reduce over iceoryx2 (shared memory) and over zenoh (loopback TCP); their results must
//! equal the fixed-tree sum computed in this process, bit for bit, and a SIGKILLed peer must
//! make the survivor fail with Timeout/PeerLost instead of hanging.
//!
//! New transport tests go here; the fixed-tree arithmetic itself is tested in the library.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU16, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use joyra_worker::collective::iceoryx2::IceLink;
use joyra_worker::collective::tree::{synthetic_leaf, tree_sum};
use joyra_worker::collective::zenoh::{ZenohLink, ZenohOptions};
use joyra_worker::collective::{Collective, CollectiveError, RecursiveHalving};

const PEER: &str = env!("CARGO_BIN_EXE_joyra-allreduce-peer");

/// Ports for zenoh endpoints: distinct per test and per test-binary run, and all below
/// Linux's ephemeral range (32768 on by default), where the outgoing sockets of the tests
/// running beside them could already hold one ("Address already in use" in a CI run).
fn base_port() -> u16 {
    static NEXT: AtomicU16 = AtomicU16::new(0);
    let slot = NEXT.fetch_add(1, Ordering::SeqCst);
    // 20,000 + 699 · 16 + 16 slots · 8 = 31,312 at most.
    20_000 + (std::process::id() % 700) as u16 * 16 + slot * 8
}

fn group(name: &str) -> String {
    format!("t{}-{name}", std::process::id())
}

struct Run<'a> {
    transport: &'a str,
    group: String,
    world: usize,
    local_world: usize,
    len: usize,
    micro: usize,
    calls: u64,
    bucket: usize,
    port: u16,
    /// Elements per piece of a round (0: the link's default).
    chunk_len: usize,
    /// iceoryx2 pieces in flight (0: the library's default).
    window: usize,
}

fn spawn(run: &Run, rank: usize, out: &Path, extra: &[&str]) -> Child {
    Command::new(PEER)
        .args([
            "--transport",
            run.transport,
            "--group",
            &run.group,
            "--rank",
            &rank.to_string(),
            "--world",
            &run.world.to_string(),
            "--local-world",
            &run.local_world.to_string(),
            "--base-port",
            &run.port.to_string(),
            "--max-len",
            &run.len.to_string(),
            "--len",
            &run.len.to_string(),
            "--micro",
            &run.micro.to_string(),
            "--calls",
            &run.calls.to_string(),
            "--bucket",
            &run.bucket.to_string(),
            "--seed",
            "11",
            "--chunk-len",
            &run.chunk_len.to_string(),
            "--window",
            &run.window.to_string(),
            "--out",
        ])
        .arg(out)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the peer binary starts")
}

/// Waits for a child, killing it (and failing) if it outlives `limit`.
fn wait_bounded(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let until = Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().expect("try_wait") {
            return status;
        }
        if Instant::now() > until {
            let _ = child.kill();
            let _ = child.wait();
            panic!("a peer hung past {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn stderr_of(child: &mut Child) -> String {
    let mut s = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut s);
    }
    s
}

/// The fixed-tree sum over all micro-batches, as one process computes it.
fn reference(run: &Run, call: u64) -> Vec<f32> {
    let leaves: Vec<Vec<f32>> = (0..run.micro)
        .map(|m| synthetic_leaf(11 + call, m as u64, run.len))
        .collect();
    let refs: Vec<&[f32]> = leaves.iter().map(|v| v.as_slice()).collect();
    let mut out = vec![0.0; run.len];
    tree_sum(&refs, &mut out).expect("equal lengths");
    out
}

fn check_all_ranks_match_the_tree(run: Run) {
    let dir = tempfile::tempdir().expect("tempdir");
    let outs: Vec<_> = (0..run.world)
        .map(|r| dir.path().join(format!("rank{r}.f32")))
        .collect();
    let mut children: Vec<Child> = (0..run.world)
        .map(|r| spawn(&run, r, &outs[r], &[]))
        .collect();
    for (r, c) in children.iter_mut().enumerate() {
        let status = wait_bounded(c, Duration::from_secs(90));
        let err = stderr_of(c);
        assert!(status.success(), "rank {r} failed: {status} {err}");
    }
    let mut any_order_sensitive = false;
    for call in 0..run.calls {
        let want = reference(&run, call);
        // The data must distinguish orders, or the test could not fail.
        let seq: Vec<f32> = (0..run.len)
            .map(|i| {
                (0..run.micro).fold(0.0f32, |a, m| {
                    a + synthetic_leaf(11 + call, m as u64, run.len)[i]
                })
            })
            .collect();
        any_order_sensitive |= seq
            .iter()
            .zip(&want)
            .any(|(a, b)| a.to_bits() != b.to_bits());
        for (r, out) in outs.iter().enumerate() {
            let bytes = std::fs::read(out).expect("rank output");
            assert_eq!(bytes.len(), run.len * 4 * run.calls as usize, "rank {r}");
            let start = call as usize * run.len * 4;
            let got: &[u8] = &bytes[start..start + run.len * 4];
            let want_bytes: Vec<u8> = want.iter().flat_map(|x| x.to_ne_bytes()).collect();
            assert!(
                got == want_bytes.as_slice(),
                "{} W={} rank {r} call {call}: not bit-identical to the fixed tree",
                run.transport,
                run.world
            );
        }
    }
    assert!(
        any_order_sensitive,
        "test data does not distinguish summation orders"
    );
}

#[test]
fn iceoryx2_two_ranks_bit_identical_to_the_tree() {
    check_all_ranks_match_the_tree(Run {
        transport: "iceoryx2",
        group: group("ice2"),
        world: 2,
        local_world: 1,
        len: 4099,
        micro: 8,
        calls: 3,
        bucket: 0,
        port: base_port(),
        chunk_len: 0,
        window: 0,
    });
}

#[test]
fn iceoryx2_four_ranks_bucketed_bit_identical_to_the_tree() {
    check_all_ranks_match_the_tree(Run {
        transport: "iceoryx2",
        group: group("ice4"),
        world: 4,
        local_world: 1,
        len: 3001,
        micro: 8,
        calls: 2,
        bucket: 1000,
        port: base_port(),
        chunk_len: 0,
        window: 0,
    });
}

#[test]
fn zenoh_two_ranks_bit_identical_to_the_tree() {
    check_all_ranks_match_the_tree(Run {
        transport: "zenoh",
        group: group("zen2"),
        world: 2,
        local_world: 1,
        len: 4099,
        micro: 8,
        calls: 3,
        bucket: 0,
        port: base_port(),
        chunk_len: 0,
        window: 0,
    });
}

#[test]
fn zenoh_four_ranks_bit_identical_to_the_tree() {
    check_all_ranks_match_the_tree(Run {
        transport: "zenoh",
        group: group("zen4"),
        world: 4,
        local_world: 1,
        len: 2053,
        micro: 8,
        calls: 2,
        bucket: 0,
        port: base_port(),
        chunk_len: 0,
        window: 0,
    });
}

#[test]
fn hierarchical_four_ranks_two_per_host_bit_identical_to_the_tree() {
    check_all_ranks_match_the_tree(Run {
        transport: "hier",
        group: group("hier4"),
        world: 4,
        local_world: 2,
        len: 2053,
        micro: 8,
        calls: 2,
        bucket: 0,
        port: base_port(),
        chunk_len: 0,
        window: 0,
    });
}

#[test]
fn iceoryx2_three_ranks_bit_identical_to_the_tree() {
    // W = 3, M = 6: the direct reduce-scatter over the tree padded to 8 leaves.
    check_all_ranks_match_the_tree(Run {
        transport: "iceoryx2",
        group: group("ice3"),
        world: 3,
        local_world: 1,
        len: 3001,
        micro: 6,
        calls: 2,
        bucket: 1000,
        port: base_port(),
        chunk_len: 0,
        window: 0,
    });
}

#[test]
fn zenoh_five_ranks_bit_identical_to_the_tree() {
    check_all_ranks_match_the_tree(Run {
        transport: "zenoh",
        group: group("zen5"),
        world: 5,
        local_world: 1,
        len: 2053,
        micro: 10,
        calls: 2,
        bucket: 0,
        port: base_port(),
        chunk_len: 0,
        window: 0,
    });
}

#[test]
fn hierarchical_six_ranks_two_per_host_bit_identical_to_the_tree() {
    // Three hosts of two: each rank's same-host partner over iceoryx2, the four others over
    // zenoh.
    check_all_ranks_match_the_tree(Run {
        transport: "hier",
        group: group("hier6"),
        world: 6,
        local_world: 2,
        len: 2053,
        micro: 12,
        calls: 2,
        bucket: 0,
        port: base_port(),
        chunk_len: 0,
        window: 0,
    });
}

/// Rank 1 connects, then stalls and is SIGKILLed; rank 0 must fail (Timeout or PeerLost)
/// rather than hang.
fn killed_peer_is_reported(transport: &str, name: &str) {
    let run = Run {
        transport,
        group: group(name),
        world: 2,
        local_world: 1,
        len: 1000,
        micro: 2,
        calls: 1,
        bucket: 0,
        port: base_port(),
        chunk_len: 0,
        window: 0,
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let mut victim = spawn(&run, 1, &dir.path().join("r1"), &["--stall"]);
    let mut survivor = spawn(&run, 0, &dir.path().join("r0"), &["--deadline-ms", "4000"]);
    // Kill the victim once both have joined the group.
    for (who, child) in [("victim", &mut victim), ("survivor", &mut survivor)] {
        let mut line = String::new();
        let stdout = child.stdout.take().expect("piped stdout");
        BufReader::new(stdout)
            .read_line(&mut line)
            .expect("read ready");
        assert_eq!(line.trim(), "ready", "{who}: {}", stderr_of(child));
    }
    victim.kill().expect("SIGKILL the victim");
    let _ = victim.wait();
    let status = wait_bounded(&mut survivor, Duration::from_secs(60));
    let err = stderr_of(&mut survivor);
    let code = status.code();
    assert!(
        code == Some(joyra_worker::peer::EXIT_TIMEOUT)
            || code == Some(joyra_worker::peer::EXIT_PEER_LOST),
        "survivor exited {status}: {err}"
    );
    assert!(
        err.contains("rank 1"),
        "the error names the lost peer: {err}"
    );
    if transport == "iceoryx2" {
        joyra_worker::collective::iceoryx2::cleanup_dead_nodes(&run.group);
    }
}

#[test]
fn iceoryx2_killed_peer_gives_an_error_not_a_hang() {
    killed_peer_is_reported("iceoryx2", "icekill");
}

#[test]
fn zenoh_killed_peer_gives_an_error_not_a_hang() {
    killed_peer_is_reported("zenoh", "zenkill");
}

/// Rounds cut into many pieces (64 elements, so a 4099-element buffer's halves are 33
/// pieces, the last one short, and the window of pieces in flight wraps many times).
#[test]
fn iceoryx2_pieces_of_a_round_bit_identical_to_the_tree() {
    check_all_ranks_match_the_tree(Run {
        transport: "iceoryx2",
        group: group("icepieces2"),
        world: 2,
        local_world: 1,
        len: 4099,
        micro: 8,
        calls: 3,
        bucket: 0,
        port: base_port(),
        chunk_len: 64,
        window: 3,
    });
    check_all_ranks_match_the_tree(Run {
        transport: "iceoryx2",
        group: group("icepieces4"),
        world: 4,
        local_world: 1,
        len: 3001,
        micro: 8,
        calls: 2,
        bucket: 1000,
        port: base_port(),
        chunk_len: 37,
        window: 3,
    });
    check_all_ranks_match_the_tree(Run {
        transport: "hier",
        group: group("hierpieces4"),
        world: 4,
        local_world: 2,
        len: 2053,
        micro: 8,
        calls: 2,
        bucket: 0,
        port: base_port(),
        chunk_len: 50,
        window: 2,
    });
}

/// The same over zenoh: many pieces per round, the stash holding pieces of later rounds.
#[test]
fn zenoh_pieces_of_a_round_bit_identical_to_the_tree() {
    check_all_ranks_match_the_tree(Run {
        transport: "zenoh",
        group: group("zenpieces2"),
        world: 2,
        local_world: 1,
        len: 4099,
        micro: 8,
        calls: 3,
        bucket: 0,
        port: base_port(),
        chunk_len: 64,
        window: 3,
    });
    check_all_ranks_match_the_tree(Run {
        transport: "zenoh",
        group: group("zenpieces4"),
        world: 4,
        local_world: 1,
        len: 3001,
        micro: 8,
        calls: 2,
        bucket: 1000,
        port: base_port(),
        chunk_len: 37,
        window: 3,
    });
}

/// Starts rank 1 as a peer that joins the group and never takes part, and waits until it has.
fn stalled_partner(run: &Run, dir: &Path) -> Child {
    let mut child = spawn(run, 1, &dir.join("r1"), &["--stall"]);
    let mut line = String::new();
    let stdout = child.stdout.take().expect("piped stdout");
    // `ready` is printed once the partner is connected, which needs this rank too: read it
    // on a thread while the caller connects.
    std::thread::spawn(move || {
        let _ = BufReader::new(stdout).read_line(&mut line);
    });
    child
}

/// Rank 0 (in this process) waits in an all-reduce on a partner that never sends; another
/// thread sets the stop flag, and the call must end with `Cancelled` naming the partner —
/// long before its deadline, which would give `Timeout` instead.
fn blocked_all_reduce_is_cancelled(run: &Run, coll: &mut dyn Collective) {
    let stop = Arc::new(AtomicBool::new(false));
    let setter = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(300));
            stop.store(true, Ordering::Relaxed);
        })
    };
    coll.set_step(7);
    let mut buf = synthetic_leaf(3, 0, run.len);
    let got = coll.all_reduce_sum_cancellable(&mut buf, Duration::from_secs(90), &stop);
    setter.join().expect("setter thread");
    assert!(
        matches!(
            got,
            Err(CollectiveError::Cancelled {
                peer: 1,
                step: 7,
                ..
            })
        ),
        "{} all-reduce on a stalled partner: {got:?}",
        run.transport
    );
}

#[test]
fn iceoryx2_stop_flag_cancels_a_blocked_all_reduce() {
    let run = Run {
        transport: "iceoryx2",
        group: group("icecancel"),
        world: 2,
        local_world: 1,
        len: 1000,
        micro: 2,
        calls: 1,
        bucket: 0,
        port: base_port(),
        chunk_len: 0,
        window: 0,
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let mut partner = stalled_partner(&run, dir.path());
    let link = IceLink::connect(&run.group, 0, 2, run.len, Duration::from_secs(30))
        .expect("rank 0 joins the stalled partner");
    let mut coll = RecursiveHalving::new(link, 0, 2).expect("W = 2");
    blocked_all_reduce_is_cancelled(&run, &mut coll);
    drop(coll);
    partner.kill().expect("kill the stalled partner");
    let _ = partner.wait();
    joyra_worker::collective::iceoryx2::cleanup_dead_nodes(&run.group);
}

#[test]
fn zenoh_stop_flag_cancels_a_blocked_all_reduce() {
    let run = Run {
        transport: "zenoh",
        group: group("zencancel"),
        world: 2,
        local_world: 1,
        len: 1000,
        micro: 2,
        calls: 1,
        bucket: 0,
        port: base_port(),
        chunk_len: 0,
        window: 0,
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let mut partner = stalled_partner(&run, dir.path());
    let options = ZenohOptions {
        endpoints: (0..2)
            .map(|r| format!("tcp/127.0.0.1:{}", run.port as usize + r))
            .collect(),
        lease_ms: 1000,
    };
    let link = ZenohLink::connect(&run.group, 0, &[1], &options, Duration::from_secs(30))
        .expect("rank 0 joins the stalled partner");
    let mut coll = RecursiveHalving::new(link, 0, 2).expect("W = 2");
    blocked_all_reduce_is_cancelled(&run, &mut coll);
    drop(coll);
    partner.kill().expect("kill the stalled partner");
    let _ = partner.wait();
}
