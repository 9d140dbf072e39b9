//! FAST benchmark: reconstruction error, compression ratio and encode/decode time on
//! realistic smooth chunks (minimum-jerk arm moves between random waypoints with gripper
//! steps, G1 with grippers), until the sim's real data arrives.
//!
//! Run: `cargo bench -p joyra-model --bench fast`. The peer in the same run is naive
//! per-value binning (one token per value, `H × ACTION_DIM` tokens, as RT-2-style tokenizers do).

use std::time::Instant;

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::tokens::{FastConfig, FastTokenizer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One episode of `steps` unified action vectors (raw units: m, rad, 0..1).
fn episode(rng: &mut ChaCha8Rng, steps: usize) -> Vec<f32> {
    let mask = Embodiment::G1Gripper.mask();
    let mut out = vec![0.0f32; steps * ACTION_DIM];
    for d in 0..ACTION_DIM {
        if !mask[d] {
            continue;
        }
        let gripper = d == 12 || d == 13;
        let range = if d % 6 < 3 { 0.3 } else { 0.8 }; // translation m / rotation rad
        let mut n = 0;
        let mut from: f32 = if gripper {
            1.0
        } else {
            rng.gen_range(-range..range)
        };
        while n < steps {
            let seg = rng.gen_range(20..60usize);
            let to: f32 = if gripper {
                if from > 0.5 {
                    0.0
                } else {
                    1.0
                }
            } else {
                rng.gen_range(-range..range)
            };
            for i in 0..seg.min(steps - n) {
                let t = i as f32 / seg as f32;
                let v = if gripper {
                    // A gripper closes or opens within ~3 steps.
                    from + (to - from) * (t * seg as f32 / 3.0).min(1.0)
                } else {
                    from + (to - from) * (10.0 * t.powi(3) - 15.0 * t.powi(4) + 6.0 * t.powi(5))
                };
                out[(n + i) * ACTION_DIM + d] = v + rng.gen_range(-1e-3..1e-3);
            }
            n += seg;
            from = to;
        }
    }
    out
}

/// q01/q99 normalisation to [-1, 1] (the sampler does this for real data).
fn normalise(chunks: &mut [Vec<f32>], all: &[Vec<f32>]) {
    for d in 0..ACTION_DIM {
        let mut vals: Vec<f32> = all
            .iter()
            .flat_map(|e| e.chunks(ACTION_DIM).map(move |r| r[d]))
            .collect();
        vals.sort_by(f32::total_cmp);
        let q01 = vals[vals.len() / 100];
        let q99 = vals[vals.len() * 99 / 100];
        for c in chunks.iter_mut() {
            for row in c.chunks_mut(ACTION_DIM) {
                row[d] = if q99 - q01 > 1e-6 {
                    (2.0 * (row[d] - q01) / (q99 - q01) - 1.0).clamp(-1.0, 1.0)
                } else {
                    0.0
                };
            }
        }
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let episodes: Vec<Vec<f32>> = (0..120).map(|_| episode(&mut rng, 300)).collect();
    let mask = Embodiment::G1Gripper.mask();
    let realised = mask.iter().filter(|m| **m).count();
    println!("FAST on {} synthetic G1-gripper episodes × 300 steps; {realised} realised dims of {ACTION_DIM}", episodes.len());
    println!(
        "{:>3} {:>6} {:>6} {:>9} {:>9} {:>9} {:>9} {:>10} {:>11} {:>10} {:>10} {:>8}",
        "H",
        "scale",
        "vocab",
        "tok_med",
        "tok_max",
        "ratio_all",
        "ratio_re",
        "rmse",
        "max_abs",
        "enc_us",
        "dec_us",
        "train_s"
    );
    for (h, scale) in [(16usize, 10.0f32), (16, 5.0), (16, 20.0), (50, 10.0)] {
        // Chunks every 4 steps; first 100 episodes train, last 20 test.
        let mut chunks: Vec<Vec<f32>> = Vec::new();
        let mut split = 0;
        for (i, e) in episodes.iter().enumerate() {
            if i == 100 {
                split = chunks.len();
            }
            for s in (0..300 - h).step_by(4) {
                chunks.push(e[s * ACTION_DIM..(s + h) * ACTION_DIM].to_vec());
            }
        }
        normalise(&mut chunks, &episodes);
        let (train, test) = chunks.split_at(split);
        let config = FastConfig {
            horizon: h,
            action_dim: ACTION_DIM,
            scale,
            vocab_size: 1024,
        };
        let t0 = Instant::now();
        let fast = match FastTokenizer::train(train.iter().map(Vec::as_slice), config) {
            Ok(f) => f,
            Err(e) => {
                eprintln!("training failed: {e}");
                return;
            }
        };
        let train_s = t0.elapsed().as_secs_f64();
        let (mut toks, mut enc, mut dec) = (Vec::new(), Vec::new(), Vec::new());
        let (mut sq, mut n, mut max_abs) = (0.0f64, 0usize, 0.0f32);
        for c in test {
            let t = Instant::now();
            let ids = match fast.encode(c) {
                Ok(ids) => ids,
                Err(e) => {
                    eprintln!("encode failed: {e}");
                    return;
                }
            };
            enc.push(t.elapsed().as_secs_f64() * 1e6);
            let t = Instant::now();
            let back = fast.decode(&ids);
            dec.push(t.elapsed().as_secs_f64() * 1e6);
            toks.push(ids.len() as f64);
            for (i, (a, b)) in c.iter().zip(&back).enumerate() {
                if mask[i % ACTION_DIM] {
                    sq += f64::from(a - b).powi(2);
                    max_abs = max_abs.max((a - b).abs());
                    n += 1;
                }
            }
        }
        let tok_max = toks.iter().copied().fold(0.0, f64::max);
        let tok_med = median(&mut toks);
        println!(
            "{:>3} {:>6} {:>6} {:>9.0} {:>9.0} {:>9.1} {:>9.1} {:>10.4} {:>11.4} {:>10.1} {:>10.1} {:>8.1}",
            h,
            scale,
            fast.trained_vocab_size(),
            tok_med,
            tok_max,
            (h * ACTION_DIM) as f64 / tok_med,
            (h * realised) as f64 / tok_med,
            (sq / n as f64).sqrt(),
            max_abs,
            median(&mut enc),
            median(&mut dec),
            train_s
        );
    }
    println!("ratio_all: H·{ACTION_DIM} values (the per-value binning peer's token count) / FAST tokens, median chunk;");
    println!("ratio_re: H·{realised} realised values / FAST tokens. Errors over realised dims, normalised units ([-1, 1]), held-out episodes.");
}
