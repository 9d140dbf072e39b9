//! All-reduce bus bandwidth at W = 2 (two `joyra-allreduce-peer` processes) over iceoryx2 and
//! over zenoh (loopback TCP), beside memcpy bandwidth measured in the same run.
//!
//! busbw = algbw · 2(W−1)/W with algbw = bytes / time, as nccl-tests define it; medians of
//! the timed iterations. iceoryx2 runs twice: as the link is by default (each segment one
//! sample) and with rounds cut into 256 KiB pieces through a window of 4 (`ice pieces`), so
//! that the two compare under the same machine load. Run:
//! `cargo bench -p joyra-worker --bench allreduce` (`JOYRA_BENCH_MIB=1,16` and
//! `JOYRA_BENCH_ITERS=3` shorten it).

use std::process::Command;
use std::time::Instant;

const PEER: &str = env!("CARGO_BIN_EXE_joyra-allreduce-peer");

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

/// Median seconds to copy `mib` MiB of f32 from one buffer to another.
fn memcpy_seconds(mib: usize, iters: usize) -> f64 {
    let n = mib * (1 << 20) / 4;
    let src: Vec<f32> = (0..n).map(|i| i as f32).collect();
    let mut dst = vec![0.0f32; n];
    let mut t = Vec::new();
    for i in 0..iters + 1 {
        let s = Instant::now();
        dst.copy_from_slice(&src);
        std::hint::black_box(&mut dst);
        if i > 0 {
            t.push(s.elapsed().as_secs_f64());
        }
    }
    median(t)
}

/// Median seconds per all-reduce for each size, from two peer processes.
fn allreduce_seconds(
    transport: &str,
    sizes: &[usize],
    iters: usize,
    port: u16,
    extra: &[String],
) -> Vec<f64> {
    let dir = tempfile::tempdir().expect("tempdir");
    let group = format!("bench{}-{transport}", std::process::id());
    let max_len = sizes.iter().max().copied().unwrap_or(1) * (1 << 20) / 4;
    let sizes_arg = sizes
        .iter()
        .map(|s| s.to_string())
        .collect::<Vec<_>>()
        .join(",");
    let children: Vec<_> = (0..2)
        .map(|rank| {
            Command::new(PEER)
                .args(["--transport", transport, "--group", &group])
                .args(["--rank", &rank.to_string(), "--world", "2"])
                .args(["--base-port", &port.to_string()])
                .args(["--max-len", &max_len.to_string()])
                .args(["--bench-mib", &sizes_arg, "--iters", &iters.to_string()])
                .args(["--deadline-ms", "120000"])
                .args(extra)
                .arg("--out")
                .arg(dir.path().join(format!("r{rank}.jsonl")))
                .stdout(std::process::Stdio::null())
                .spawn()
                .expect("peer starts")
        })
        .collect();
    for mut c in children {
        let status = c.wait().expect("wait");
        assert!(status.success(), "{transport} peer failed: {status}");
    }
    let text = std::fs::read_to_string(dir.path().join("r0.jsonl")).expect("rank 0 output");
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("json line");
            let secs: Vec<f64> = v["seconds"]
                .as_array()
                .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
                .unwrap_or_default();
            median(secs)
        })
        .collect()
}

fn main() {
    let sizes: Vec<usize> = std::env::var("JOYRA_BENCH_MIB")
        .ok()
        .map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![1, 16, 64, 256]);
    let iters: usize = std::env::var("JOYRA_BENCH_ITERS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(7);
    let world = 2.0f64;
    let factor = 2.0 * (world - 1.0) / world;
    // One pair of processes per size, their segments sized to it (as in training, where the
    // gradient buffer's length is fixed): oversized shared-memory slots cost page faults.
    let mut ice = Vec::new();
    let mut ice_pieces = Vec::new();
    let mut zen = Vec::new();
    for (i, &mib) in sizes.iter().enumerate() {
        ice.extend(allreduce_seconds("iceoryx2", &[mib], iters, 0, &[]));
        // 256 KiB pieces, four in flight: the cache-resident alternative.
        let pieces = [
            "--chunk-len".to_string(),
            (1usize << 16).to_string(),
            "--window".to_string(),
            "4".to_string(),
        ];
        ice_pieces.extend(allreduce_seconds("iceoryx2", &[mib], iters, 0, &pieces));
        zen.extend(allreduce_seconds(
            "zenoh",
            &[mib],
            iters,
            27447 + 8 * i as u16,
            &[],
        ));
    }
    println!("all-reduce W=2, {iters} timed iterations, medians; GB/s = 1e9 bytes/s");
    println!(
        "{:>8} {:>12} {:>14} {:>12} {:>14} {:>12} {:>10} {:>14} {:>12}",
        "MiB",
        "memcpy GB/s",
        "iceoryx2 busbw",
        "ice/memcpy",
        "zenoh busbw",
        "zenoh/memcpy",
        "ice ms",
        "ice pieces",
        "pieces/mc"
    );
    for (i, &mib) in sizes.iter().enumerate() {
        let bytes = (mib * (1 << 20)) as f64;
        let mc = bytes / memcpy_seconds(mib, iters) / 1e9;
        let ib = bytes / ice[i] * factor / 1e9;
        let zb = bytes / zen[i] * factor / 1e9;
        let wb = bytes / ice_pieces[i] * factor / 1e9;
        println!(
            "{:>8} {:>12.2} {:>14.2} {:>11.0}% {:>14.2} {:>11.0}% {:>10.2} {:>14.2} {:>11.0}%",
            mib,
            mc,
            ib,
            100.0 * ib / mc,
            zb,
            100.0 * zb / mc,
            ice[i] * 1e3,
            wb,
            100.0 * wb / mc
        );
    }
}
