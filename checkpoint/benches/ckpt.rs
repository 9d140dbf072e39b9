//! Checkpoint save and load throughput beside a plain sequential write and read of the same
//! bytes on the same disk, as ratios (goal: save ≥ 0.8 of plain write).
//!
//! Save = `Store::commit` (safetensors + sha256 of every byte + fsync of files and directories +
//! rename + LATEST). Plain write = `write_all` of the same buffers to one file + `fsync`.
//! "v1 save" is the commit path as it was before the concurrent writer (kept here, in the
//! bench, as the "before" peer): the files one after the other, each written by one thread
//! while a second hashes it, then manifest, directory fsyncs, rename, and LATEST written after.
//! Load = `Store::load` (mmap + sha256 verification of every byte). Plain read = `std::fs::read`
//! of the plain file. Both reads run against a warm page cache (the files were just written).
//!
//! Run: `cargo bench -p joyra-checkpoint --bench ckpt` (sizes in MB via
//! `JOYRA_CKPT_BENCH_MB=100,1000`, directory via `JOYRA_CKPT_BENCH_DIR`, default the system
//! temp dir). Everything written is deleted.

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use joyra_checkpoint::{ManifestFields, Store, TensorRef};
use sha2::Digest;

const TENSOR_VALUES: usize = 4 << 20; // 16 MB per tensor

fn fsync_dir(dir: &Path) {
    std::fs::File::open(dir)
        .and_then(|f| f.sync_all())
        .expect("fsync dir");
}

/// The v1 per-file write: one thread writes, a second hashes, then fsync.
fn v1_write_hashed(path: &Path, chunks: &[&[u8]]) -> String {
    std::thread::scope(|s| {
        let hasher = s.spawn(|| {
            let mut h = sha2::Sha256::new();
            for c in chunks {
                for piece in c.chunks(8 << 20) {
                    h.update(piece);
                }
            }
            h.finalize()
        });
        let mut f = std::fs::File::create_new(path).expect("create");
        {
            let mut w = std::io::BufWriter::with_capacity(1 << 20, &mut f);
            for c in chunks {
                for piece in c.chunks(8 << 20) {
                    w.write_all(piece).expect("write");
                }
            }
            w.flush().expect("flush");
        }
        f.sync_all().expect("fsync");
        hex::encode(hasher.join().expect("hasher"))
    })
}

/// The v1 commit: model file, optim file, manifest one after the other; fsync the temporary
/// directory, rename, fsync the root, then LATEST (temp, fsync, rename, fsync root).
fn v1_save(root: &Path, model: &[TensorRef], optim: &[TensorRef]) {
    std::fs::create_dir_all(root).expect("root");
    let tmp = root.join(".tmp-v1");
    std::fs::create_dir(&tmp).expect("tmp");
    let mut digests = Vec::new();
    for (name, tensors) in [("model.safetensors", model), ("optim.safetensors", optim)] {
        let mut header = serde_json::Map::new();
        let mut off = 0usize;
        for t in tensors {
            let end = off + t.data.len() * 4;
            header.insert(
                t.name.to_string(),
                serde_json::json!({"dtype": "F32", "shape": t.shape, "data_offsets": [off, end]}),
            );
            off = end;
        }
        let mut json = serde_json::to_vec(&header).expect("header");
        while !json.len().is_multiple_of(8) {
            json.push(b' ');
        }
        let mut head = (json.len() as u64).to_le_bytes().to_vec();
        head.extend_from_slice(&json);
        let mut chunks: Vec<&[u8]> = vec![&head];
        chunks.extend(
            tensors
                .iter()
                .map(|t| bytemuck::cast_slice::<f32, u8>(t.data)),
        );
        digests.push(v1_write_hashed(&tmp.join(name), &chunks));
    }
    let manifest = serde_json::to_vec_pretty(&digests).expect("manifest");
    v1_write_hashed(&tmp.join("manifest.json"), &[&manifest]);
    fsync_dir(&tmp);
    std::fs::rename(&tmp, root.join("bench")).expect("rename");
    fsync_dir(root);
    let lt = root.join(".LATEST.tmp");
    v1_write_hashed(&lt, &[b"bench\n"]);
    std::fs::rename(&lt, root.join("LATEST")).expect("rename LATEST");
    fsync_dir(root);
}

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
        "{:>7} {:>5} {:>10} {:>6} {:>10} {:>10} {:>6} {:>10} {:>10} {:>6} {:>10}",
        "MB",
        "reps",
        "v1 MB/s",
        "v1 rat",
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
        let (mut save, mut write, mut load, mut read, mut sha, mut v1) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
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

            // Alternate which save goes first, so neither always follows the plain write.
            let v1_root = dir.path().join(format!("v1-{mb}-{rep}"));
            let run_v1 = |v1: &mut Vec<f64>| {
                let t = Instant::now();
                v1_save(&v1_root, model, optim);
                v1.push(bytes / t.elapsed().as_secs_f64());
            };
            if rep % 2 == 0 {
                run_v1(&mut v1);
            }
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
            if rep % 2 == 1 {
                run_v1(&mut v1);
            }
            std::fs::remove_dir_all(&v1_root).expect("delete v1 store");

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
        let v = median(v1);
        println!(
            "{mb:>7} {reps:>5} {v:>10.0} {:>6.2} {s:>10.0} {w:>10.0} {:>6.2} {l:>10.0} {r:>10.0} {:>6.2} {:>10.0}",
            v / w,
            s / w,
            l / r,
            median(sha)
        );
    }
}
