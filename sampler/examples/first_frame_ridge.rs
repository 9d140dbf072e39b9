//! How much of the object's place the raw pixels of an episode's first frame give away: a
//! ridge regression from the first frame's cameras (every pixel of every view, nothing
//! learned) to the frame's next keypose (`keyposes::next_keyposes` at t = 0, the label the
//! keypose head trains on), fitted per task on the training scenes and scored on held-out
//! ones, beside the blind baseline (the task's mean label). At the first frame every scene of
//! a task starts from the same state, so whatever beats the blind mean here comes from the
//! cameras, and a policy's keypose head (`openloop` prints its first-frame error) should do at
//! least as well as this linear read-out does.
//!
//! ```sh
//! cargo run --release -p joyra-sampler --example first_frame_ridge -- TRAIN_DIR HELD_OUT_DIR
//! ```
//!
//! Both directories hold the sim's Easy G1-gripper files (`sim_TASK_easy_g1_gripper.mcap`).
//! The ridge is solved in its dual form (an n × n Gram matrix, n the training scenes, in place
//! of a p × p one over the ~37,000 pixels), with nalgebra's Cholesky factorisation; its λ is
//! chosen on the last eighth of the training scenes, then the fit is redone on all of them.

use joyra_sampler::episode::VECTOR_LEN;
use joyra_sampler::keyposes::{next_keyposes, KEYPOSE_ARMS, KEYPOSE_SCALE_M};
use joyra_sampler::mcap_io::EpisodeFile;
use nalgebra::DMatrix;
use std::path::Path;

const TASKS: [&str; 6] = [
    "mouse",
    "headphones",
    "cup",
    "croissant",
    "food_scraps",
    "remedy",
];

/// Which frames of each episode the fit reads, and what it predicts there.
#[derive(Clone, Copy)]
struct Frames {
    /// Frames per episode: the first, then `per_episode - 1` at seeded ticks.
    per_episode: usize,
    /// Predict the keypose itself (the offset plus the arm's place), in place of the offset.
    absolute: bool,
}

/// The chosen frames of a file: one row of pixels in [0, 1] per frame, and its label in cm.
fn first_frames(
    path: &Path,
    frames_of: Frames,
) -> Result<(DMatrix<f64>, DMatrix<f64>), Box<dyn std::error::Error>> {
    let f = EpisodeFile::open(path)?;
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    let mut width = None;
    let mut rows = 0;
    for e in 0..f.num_episodes() {
        let meta = f
            .meta(e)
            .ok_or_else(|| format!("{}: no episode #{e}", path.display()))?;
        let low = f.read_lowdim(e)?;
        let frames = low.subtask.len();
        for i in 0..frames_of.per_episode {
            // Seeded ticks: a fixed hash of (episode, i), so every run reads the same frames.
            let t = if i == 0 {
                0
            } else {
                let h = (e as u64 * 0x9E37_79B9_7F4A_7C15 + i as u64 * 0xBF58_476D_1CE4_E5B9)
                    ^ 0x94D0_49BB_1331_11EB;
                (h.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 33) as usize % frames.max(1)
            };
            let raw_state = low
                .state
                .get(t * VECTOR_LEN..(t + 1) * VECTOR_LEN)
                .unwrap_or(&[]);
            let (mut k, _) = next_keyposes(&low.action, frames, t, raw_state, &meta.action_mask);
            if frames_of.absolute {
                for (arm, (xyz, _)) in KEYPOSE_ARMS.iter().enumerate() {
                    for (j, d) in xyz.clone().enumerate() {
                        k[arm * 3 + j] +=
                            raw_state.get(d).copied().unwrap_or(0.0) / KEYPOSE_SCALE_M;
                    }
                }
            }
            let row: Vec<f64> = f
                .read_images(e, t)?
                .iter()
                .flat_map(|im| im.rgb.iter().map(|&b| f64::from(b) / 255.0))
                .collect();
            if *width.get_or_insert(row.len()) != row.len() {
                return Err(format!(
                    "{}: episode {} has {} pixel values at its first frame, the first had {}",
                    path.display(),
                    meta.episode_id,
                    row.len(),
                    width.unwrap_or(0)
                )
                .into());
            }
            xs.extend(row);
            ys.extend(k.iter().map(|&v| f64::from(v * KEYPOSE_SCALE_M) * 100.0));
            rows += 1;
        }
    }
    let n = rows;
    let p = width.unwrap_or(0);
    Ok((
        DMatrix::from_row_slice(n, p, &xs),
        DMatrix::from_row_slice(n, 6, &ys),
    ))
}

fn col_means(m: &DMatrix<f64>) -> DMatrix<f64> {
    DMatrix::from_fn(1, m.ncols(), |_, j| m.column(j).mean())
}

fn centred(m: &DMatrix<f64>, mean: &DMatrix<f64>) -> DMatrix<f64> {
    DMatrix::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)] - mean[(0, j)])
}

/// The fitted dual ridge, one `α` per λ of its grid: predicts `ȳ + (x − x̄) Xcᵀ α`.
struct Ridge {
    x_mean: DMatrix<f64>,
    y_mean: DMatrix<f64>,
    xc: DMatrix<f64>,
    alphas: Vec<DMatrix<f64>>,
}

impl Ridge {
    /// One fit per `lambda` (relative to the Gram matrix's mean diagonal, so one grid serves
    /// every task), the Gram matrix computed once.
    fn fit_grid(x: &DMatrix<f64>, y: &DMatrix<f64>, lambdas: &[f64]) -> Result<Ridge, String> {
        let (x_mean, y_mean) = (col_means(x), col_means(y));
        let xc = centred(x, &x_mean);
        let yc = centred(y, &y_mean);
        let gram = &xc * xc.transpose();
        let scale = gram.trace() / gram.nrows() as f64;
        let alphas = lambdas
            .iter()
            .map(|&lambda| {
                let mut k = gram.clone();
                for i in 0..k.nrows() {
                    k[(i, i)] += lambda * scale;
                }
                let chol = k.cholesky().ok_or_else(|| {
                    format!("the Gram matrix + λI is not positive definite (λ {lambda})")
                })?;
                Ok(chol.solve(&yc))
            })
            .collect::<Result<_, String>>()?;
        Ok(Ridge {
            x_mean,
            y_mean,
            xc,
            alphas,
        })
    }

    /// The prediction of the fit for the grid's `i`-th λ.
    fn predict(&self, x: &DMatrix<f64>, i: usize) -> DMatrix<f64> {
        let p = centred(x, &self.x_mean) * self.xc.transpose() * &self.alphas[i];
        DMatrix::from_fn(p.nrows(), p.ncols(), |i, j| p[(i, j)] + self.y_mean[(0, j)])
    }
}

/// RMS per coordinate of the left (0..3) and right (3..6) arm, cm.
fn rms(pred: &DMatrix<f64>, y: &DMatrix<f64>) -> (f64, f64) {
    let arm = |cols: std::ops::Range<usize>| {
        let mut s = 0.0;
        for i in 0..y.nrows() {
            for j in cols.clone() {
                s += (pred[(i, j)] - y[(i, j)]).powi(2);
            }
        }
        (s / (y.nrows() * 3) as f64).sqrt()
    };
    (arm(0..3), arm(3..6))
}

/// The ridge with the λ of its grid that scores best on a validation eighth of the episodes
/// (every eighth, all of its frames), refitted on every row.
fn fit_best(
    x: &DMatrix<f64>,
    y: &DMatrix<f64>,
    per_episode: usize,
) -> Result<(Ridge, f64), Box<dyn std::error::Error>> {
    let held = |i: usize| (i / per_episode) % 8 == 7;
    let pick = |m: &DMatrix<f64>, keep: bool| {
        let rows: Vec<usize> = (0..m.nrows()).filter(|&i| held(i) == keep).collect();
        m.select_rows(rows.iter())
    };
    let (xa, ya, xv, yv) = (pick(x, false), pick(y, false), pick(x, true), pick(y, true));
    let grid = [1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0];
    let mut best = (f64::INFINITY, 1.0);
    let fits = Ridge::fit_grid(&xa, &ya, &grid)?;
    for (i, lambda) in grid.into_iter().enumerate() {
        let (l, r) = rms(&fits.predict(&xv, i), &yv);
        let score = l * l + r * r;
        if score < best.0 {
            best = (score, lambda);
        }
    }
    drop(fits);
    Ok((Ridge::fit_grid(x, y, &[best.1])?, best.1))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let usage =
        "usage: first_frame_ridge TRAIN_DIR HELD_OUT_DIR [--frames N] [--absolute] [--pooled]";
    if args.len() < 3 {
        return Err(usage.into());
    }
    let mut frames_of = Frames {
        per_episode: 1,
        absolute: false,
    };
    let mut pooled = false;
    let mut rest = args[3..].iter();
    while let Some(a) = rest.next() {
        match a.as_str() {
            "--frames" => {
                frames_of.per_episode = rest
                    .next()
                    .and_then(|v| v.parse().ok())
                    .filter(|&v: &usize| v >= 1)
                    .ok_or("--frames takes a count of at least 1")?
            }
            "--absolute" => frames_of.absolute = true,
            "--pooled" => pooled = true,
            other => return Err(format!("unknown argument {other:?}; {usage}").into()),
        }
    }
    let (train_dir, test_dir) = (Path::new(&args[1]), Path::new(&args[2]));
    let mut sets = Vec::new();
    for task in TASKS {
        let name = format!("sim_{task}_easy_g1_gripper.mcap");
        let (x, y) = first_frames(&train_dir.join(&name), frames_of)?;
        let (xt, yt) = first_frames(&test_dir.join(&name), frames_of)?;
        if x.ncols() != xt.ncols() {
            return Err(format!("{name}: the two directories' cameras differ").into());
        }
        sets.push((task, x, y, xt, yt));
    }
    // One fit over every task's frames (what a read-out that is not told the task can know).
    let pooled = if pooled {
        let stack = |m: &[&DMatrix<f64>]| {
            let cols = m[0].ncols();
            let rows: usize = m.iter().map(|m| m.nrows()).sum();
            let mut out = DMatrix::zeros(rows, cols);
            let mut at = 0;
            for m in m {
                out.rows_mut(at, m.nrows()).copy_from(*m);
                at += m.nrows();
            }
            out
        };
        let x = stack(&sets.iter().map(|s| &s.1).collect::<Vec<_>>());
        let y = stack(&sets.iter().map(|s| &s.2).collect::<Vec<_>>());
        Some(fit_best(&x, &y, frames_of.per_episode)?)
    } else {
        None
    };
    println!(
        "next keypose at {} frame(s) per episode ({}), RMS per coordinate in cm (left / right arm)",
        frames_of.per_episode,
        if frames_of.absolute {
            "the keypose"
        } else {
            "its offset from the arm"
        }
    );
    println!("| Task | frames | blind: the task's mean | ridge on the pixels, per task | λ | ridge, pooled over tasks |");
    println!("|---|---:|---:|---:|---:|---:|");
    for (task, x, y, xt, yt) in &sets {
        let (ridge, lambda) = fit_best(x, y, frames_of.per_episode)?;
        let blind = DMatrix::from_fn(yt.nrows(), 6, |_, j| y.column(j).mean());
        let (bl, br) = rms(&blind, yt);
        let (rl, rr) = rms(&ridge.predict(xt, 0), yt);
        let pooled = match &pooled {
            Some((p, l)) => {
                let (pl, pr) = rms(&p.predict(xt, 0), yt);
                format!("{pl:.2} / {pr:.2} (λ {l})")
            }
            None => "–".into(),
        };
        println!(
            "| {task} | {} / {} | {bl:.2} / {br:.2} | {rl:.2} / {rr:.2} | {lambda} | {pooled} |",
            x.nrows(),
            yt.nrows(),
        );
    }
    Ok(())
}
