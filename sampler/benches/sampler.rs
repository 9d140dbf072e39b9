//! Benchmark of joyra-sampler: sampler indices/s (sequential cursor and random-step access),
//! the ratio error of the MixtureSampler beside i.i.d. multinomial sampling at the same batch
//! size over 10,000 steps, loader samples/s on inputs shaped like the `small` model's
//! (2 cameras of 64×64, horizon 16), and index build MB/s.
//!
//! Run: `cargo bench -p joyra-sampler --bench sampler` (one core is enough; figures are medians
//! of 5 repetitions).

use joyra_model::action_space::Embodiment;
use joyra_sampler::episode::{CameraInfo, Episode, EpisodeMeta, Frame, Image, Source, VECTOR_LEN};
use joyra_sampler::index::compute_stats;
use joyra_sampler::{
    DatasetIndex, EpisodeWriter, Loader, LoaderConfig, MixtureSampler, SourceSpec, StageMixture,
    Weight,
};
use rand::{Rng, SeedableRng};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn stage(steps: u64, b: usize) -> (Vec<SourceSpec>, StageMixture) {
    let sources = ["web", "human", "sim", "real"]
        .iter()
        .zip([50_000u64, 200_000, 1_000_000, 30_000])
        .map(|(n, len)| SourceSpec {
            name: n.to_string(),
            len,
            policy: Default::default(),
            fingerprint: String::new(),
        })
        .collect();
    let mut weights = BTreeMap::new();
    // Stage 2 of the paper's style: VQA introduced progressively.
    weights.insert(
        "web".to_string(),
        Weight::Schedule(vec![(0, 0.0), (steps / 2, 0.15)]),
    );
    weights.insert("human".to_string(), Weight::Constant(0.2));
    weights.insert("sim".to_string(), Weight::Constant(0.45));
    weights.insert("real".to_string(), Weight::Constant(0.2));
    (
        sources,
        StageMixture {
            name: "stage2".into(),
            steps,
            batch_size: b,
            micro_batches: 8,
            weights,
        },
    )
}

fn bench_sampler() {
    let steps = 10_000;
    let b = 256;
    let (sources, st) = stage(steps, b);
    let t0 = Instant::now();
    let s = MixtureSampler::new(7, sources.clone(), vec![st.clone()]).expect("sampler");
    println!(
        "sampler construction ({steps} steps, checkpoints): {:.1} ms",
        t0.elapsed().as_secs_f64() * 1e3
    );
    let mut seq = vec![];
    for _ in 0..5 {
        let t = Instant::now();
        let mut c = s.cursor(0, 0).expect("cursor");
        let mut n = 0usize;
        let mut checksum = 0u64;
        while let Some(batch) = c.next_batch() {
            let batch = batch.expect("batch");
            n += batch.len();
            checksum = checksum.wrapping_add(batch[0].index);
        }
        std::hint::black_box(checksum);
        seq.push(n as f64 / t.elapsed().as_secs_f64());
    }
    let mut rnd = vec![];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    for _ in 0..5 {
        let t = Instant::now();
        let mut n = 0usize;
        for _ in 0..2000 {
            let step = rng.gen_range(0..steps);
            n += std::hint::black_box(s.global_batch(0, step).expect("batch")).len();
        }
        rnd.push(n as f64 / t.elapsed().as_secs_f64());
    }
    println!(
        "sampler indices/s, sequential cursor, B={b}: {:.2} M/s (median of 5)",
        median(seq) / 1e6
    );
    println!(
        "sampler indices/s, random-step global_batch, B={b}: {:.2} M/s (median of 5)",
        median(rnd) / 1e6
    );

    // Ratio error: ours vs i.i.d. multinomial with the same per-step shares.
    let names: Vec<String> = sources.iter().map(|s| s.name.clone()).collect();
    let mut target = vec![0.0f64; names.len()];
    let mut ours = vec![0u64; names.len()];
    let mut iid = vec![0u64; names.len()];
    let (mut max_o, mut sum_o, mut max_i, mut sum_i) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let mut c = s.cursor(0, 0).expect("cursor");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    for t in 0..steps {
        let w: Vec<f64> = names.iter().map(|n| st.weights[n].at(t)).collect();
        let total: f64 = w.iter().sum();
        for (i, wi) in w.iter().enumerate() {
            target[i] += b as f64 * wi / total;
        }
        for r in c.next_batch().expect("step").expect("batch") {
            ours[r.source as usize] += 1;
        }
        for _ in 0..b {
            let mut u = rng.gen::<f64>() * total;
            let mut pick = names.len() - 1;
            for (i, wi) in w.iter().enumerate() {
                if u < *wi {
                    pick = i;
                    break;
                }
                u -= wi;
            }
            iid[pick] += 1;
        }
        for i in 0..names.len() {
            let eo = (ours[i] as f64 - target[i]).abs();
            let ei = (iid[i] as f64 - target[i]).abs();
            max_o = max_o.max(eo);
            max_i = max_i.max(ei);
            sum_o += eo;
            sum_i += ei;
        }
    }
    let cells = (steps as usize * names.len()) as f64;
    println!("ratio error over {steps} steps, B={b}, 4 sources (|cumulative - target|, samples):");
    println!(
        "  MixtureSampler      max {max_o:.3}  mean {:.3}",
        sum_o / cells
    );
    println!(
        "  i.i.d. multinomial  max {max_i:.1}  mean {:.1}",
        sum_i / cells
    );
}

fn small_episode(id: &str, source: Source, frames: usize) -> Episode {
    let emb = if source == Source::Human {
        Embodiment::HumanHand
    } else {
        Embodiment::G1Gripper
    };
    let cams: Vec<CameraInfo> = ["head", "right_wrist"]
        .iter()
        .map(|n| CameraInfo {
            name: n.to_string(),
            width: 64,
            height: 64,
            fx: 60.0,
            fy: 60.0,
            cx: 32.0,
            cy: 32.0,
            base_from_camera_translation: [0.0, 0.0, 1.2],
            base_from_camera_rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
        })
        .collect();
    let mask = emb.mask().to_vec();
    let frames = (0..frames)
        .map(|k| Frame {
            timestamp_ns: k as u64 * 33_333_333,
            images: cams
                .iter()
                .map(|c| Image {
                    camera: c.name.clone(),
                    width: 64,
                    height: 64,
                    rgb: (0..64 * 64 * 3)
                        .map(|i| ((i / 7 + k * 3) % 251) as u8)
                        .collect(),
                })
                .collect(),
            state: (0..VECTOR_LEN)
                .map(|d| {
                    if mask[d] {
                        (k as f32 * 0.1 + d as f32).sin()
                    } else {
                        0.0
                    }
                })
                .collect(),
            action: (0..VECTOR_LEN)
                .map(|d| {
                    if mask[d] {
                        (k as f32 * 0.1 + d as f32).cos()
                    } else {
                        0.0
                    }
                })
                .collect(),
            subtask: "pick up the cup".into(),
        })
        .collect();
    Episode {
        meta: EpisodeMeta {
            episode_id: id.into(),
            source,
            embodiment: emb,
            task: "cup".into(),
            seed: 1,
            setting: "easy".into(),
            instruction: "put the cup on the plate".into(),
            control_hz: 30.0,
            action_mask: mask,
            cameras: cams,
            embodiment_spec: None,
        },
        frames,
        vqa: vec![],
    }
}

fn bench_data() {
    let dir = tempfile::tempdir().expect("tempdir");
    let t = Instant::now();
    for (fi, source) in [Source::Sim, Source::Real, Source::Human]
        .into_iter()
        .enumerate()
    {
        let mut w = EpisodeWriter::create(dir.path().join(format!("{fi}_{}.mcap", source.name())))
            .expect("create");
        for e in 0..8 {
            w.write_episode(&small_episode(
                &format!("{}-{e}", source.name()),
                source,
                100,
            ))
            .expect("write");
        }
        w.finish().expect("finish");
    }
    let bytes: u64 = std::fs::read_dir(dir.path())
        .expect("dir")
        .filter_map(|e| e.ok())
        .filter_map(|e| e.metadata().ok())
        .map(|m| m.len())
        .sum();
    println!(
        "wrote 2400 frames (2 cameras 64x64) = {:.1} MB in {:.2} s ({:.1} MB/s)",
        bytes as f64 / 1e6,
        t.elapsed().as_secs_f64(),
        bytes as f64 / 1e6 / t.elapsed().as_secs_f64()
    );
    let mut mbs = vec![];
    for _ in 0..5 {
        let _ = std::fs::remove_file(dir.path().join(joyra_sampler::index::INDEX_CACHE_NAME));
        let t = Instant::now();
        let idx = DatasetIndex::build(dir.path(), false).expect("index");
        mbs.push(idx.bytes_read as f64 / 1e6 / t.elapsed().as_secs_f64());
    }
    let t = Instant::now();
    let idx = Arc::new(DatasetIndex::build(dir.path(), false).expect("index"));
    println!(
        "index build (open + verify + sha256): {:.0} MB/s (median of 5); cached rebuild {:.2} ms",
        median(mbs),
        t.elapsed().as_secs_f64() * 1e3
    );
    let stats = Arc::new(compute_stats(&idx).expect("stats"));
    let mut weights = BTreeMap::new();
    for n in ["sim", "real", "human"] {
        weights.insert(n.to_string(), Weight::Constant(1.0));
    }
    let steps = 40;
    let st = StageMixture {
        name: "stage2".into(),
        steps,
        batch_size: 32,
        micro_batches: 4,
        weights,
    };
    let sampler = Arc::new(
        MixtureSampler::new(3, idx.source_specs(&BTreeMap::new()), vec![st]).expect("sampler"),
    );
    let mut rates = vec![];
    for _ in 0..5 {
        let cfg = LoaderConfig {
            horizon: 16,
            threads: 1,
            prefetch: 2,
            stage: 0,
            start_step: 0,
            rank: 0,
            world: 1,
        };
        let t = Instant::now();
        let mut loader =
            Loader::start(idx.clone(), stats.clone(), sampler.clone(), cfg).expect("loader");
        let mut n = 0;
        while let Some(b) = loader.next_batch().expect("batch") {
            n += b.samples.len();
        }
        rates.push(n as f64 / t.elapsed().as_secs_f64());
    }
    println!("loader samples/s, 1 thread, small inputs (2x64x64 RGB, H=16), random access: {:.0} (median of 5)", median(rates));
}

fn main() {
    bench_sampler();
    bench_data();
}
