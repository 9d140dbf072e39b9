//! Checkpoint save and load throughput beside a plain sequential write and read of the same
//! bytes on the same disk, as ratios (goal: save ≥ 0.8 of plain write).
//!
//! Save = `Store::commit` (safetensors + sha256 of every byte + fsync of files and directories +
//! rename + LATEST). Plain write = `write_all` of the same buffers to one file + `fsync`.
//! Load = `Store::load` (mmap + sha256 verification of every byte). Plain read = `std::fs::read`
//! of the plain file. Both reads run against a warm page cache (the files were just written).
//!
//! Run: `cargo bench -p joyra-checkpoint --bench ckpt` (sizes in MB via
//! `JOYRA_CKPT_BENCH_MB=100,1000`, directory via `JOYRA_CKPT_BENCH_DIR`, default the system
//! temp dir). Everything written is deleted.

use std::io::Write;
use std::time::Instant;

use joyra_checkpoint::{ManifestFields, Store, TensorRef};
use sha2::Digest;

const TENSOR_VALUES: usize = 4 << 20; // 16 MB per tensor

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let sizes: Vec<usize> = std::env::var("JOYRA_CKPT_BENCH_MB")
        .unwrap_or_else(|_| "100,1000".into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    let base = std::env::var("JOYRA_CKPT_BENCH_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|_| std::env::temp_dir());
    let dir = tempfile::tempdir_in(&base).expect("bench temp dir");
    println!("dir {} (warm page cache for reads)", dir.path().display());
    println!(
        "{:>7} {:>5} {:>10} {:>10} {:>6} {:>10} {:>10} {:>6} {:>10}",
        "MB",
        "reps",
        "save MB/s",
        "write MB/s",
        "ratio",
        "load MB/s",
        "read MB/s",
        "ratio",
        "sha MB/s"
    );
    for mb in sizes {
        let total_values = mb * 1_000_000 / 4;
        let data: Vec<f32> = (0..total_values)
            .map(|i| (i % 1000) as f32 * 1e-3)
            .collect();
        let chunks: Vec<&[f32]> = data.chunks(TENSOR_VALUES).collect();
        let names: Vec<String> = (0..chunks.len()).map(|i| format!("layers.{i}.w")).collect();
        let shapes: Vec<[usize; 1]> = chunks.iter().map(|c| [c.len()]).collect();
        let tensors: Vec<TensorRef> = chunks
            .iter()
            .zip(&names)
            .zip(&shapes)
            .map(|((c, n), s)| TensorRef {
                name: n,
                shape: s,
                data: c,
            })
            .collect();
        let split = tensors.len().div_ceil(3);
        let (model, optim) = tensors.split_at(split);
        let bytes = (total_values * 4) as f64 / 1e6;
        let reps = if mb >= 500 { 3 } else { 5 };
        let (mut save, mut write, mut load, mut read, mut sha) =
            (vec![], vec![], vec![], vec![], vec![]);
        for rep in 0..reps {
            let store = Store::open(dir.path().join(format!("store-{mb}-{rep}"))).expect("store");
            let plain = dir.path().join(format!("plain-{mb}-{rep}.bin"));

            let t = Instant::now();
            {
                let mut f = std::fs::File::create(&plain).expect("create plain file");
                for c in &chunks {
                    f.write_all(bytemuck::cast_slice(c)).expect("plain write");
                }
                f.sync_all().expect("fsync plain file");
            }
            write.push(bytes / t.elapsed().as_secs_f64());

            let t = Instant::now();
            let fields = ManifestFields {
                job: "bench".into(),
                step: rep as u64,
                ..Default::default()
            };
            store
                .commit("bench", model, optim, &fields, &[])
                .expect("commit");
            save.push(bytes / t.elapsed().as_secs_f64());

            let t = Instant::now();
            let loaded = store.load("bench").expect("load");
            let first = loaded.model().get("layers.0.w").expect("tensor").data[1];
            load.push(bytes / t.elapsed().as_secs_f64());
            assert_eq!(first, data[1]);
            drop(loaded);

            let t = Instant::now();
            let back = std::fs::read(&plain).expect("plain read");
            read.push(bytes / t.elapsed().as_secs_f64());
            assert_eq!(back.len(), total_values * 4);

            let t = Instant::now();
            let d = sha2::Sha256::digest(&back);
            sha.push(bytes / t.elapsed().as_secs_f64());
            std::hint::black_box(d);
            drop(back);

            std::fs::remove_file(&plain).expect("delete plain file");
            std::fs::remove_dir_all(store.root()).expect("delete store");
            eprintln!("  {mb} MB rep {rep} done");
        }
        let (s, w, l, r) = (median(save), median(write), median(load), median(read));
        println!(
            "{mb:>7} {reps:>5} {s:>10.0} {w:>10.0} {:>6.2} {l:>10.0} {r:>10.0} {:>6.2} {:>10.0}",
            s / w,
            l / r,
            median(sha)
        );
    }
}
