//! How much of the object's place the raw pixels of an episode's first frame give away: a
//! ridge regression from the first frame's cameras (every pixel of every view, nothing
//! learned) to the frame's next keypose (`loader::next_keyposes` at t = 0, the label the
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
use joyra_sampler::loader::{next_keyposes, KEYPOSE_SCALE_M};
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

/// The first frames of a file: one row of pixels in [0, 1] per episode, and its label in cm.
fn first_frames(path: &Path) -> Result<(DMatrix<f64>, DMatrix<f64>), Box<dyn std::error::Error>> {
    let f = EpisodeFile::open(path)?;
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    let mut width = None;
    for e in 0..f.num_episodes() {
        let meta = f
            .meta(e)
            .ok_or_else(|| format!("{}: no episode #{e}", path.display()))?;
        let low = f.read_lowdim(e)?;
        let frames = low.subtask.len();
        let (k, _) = next_keyposes(
            &low.action,
            frames,
            0,
            low.state.get(..VECTOR_LEN).unwrap_or(&[]),
            &meta.action_mask,
        );
        let row: Vec<f64> = f
            .read_images(e, 0)?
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
    }
    let n = f.num_episodes();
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

/// The fitted dual ridge: predicts `ȳ + (x − x̄) Xcᵀ α`.
struct Ridge {
    x_mean: DMatrix<f64>,
    y_mean: DMatrix<f64>,
    xc: DMatrix<f64>,
    alpha: DMatrix<f64>,
}

impl Ridge {
    /// `lambda` is relative to the Gram matrix's mean diagonal, so one grid serves every task.
    fn fit(x: &DMatrix<f64>, y: &DMatrix<f64>, lambda: f64) -> Result<Ridge, String> {
        let (x_mean, y_mean) = (col_means(x), col_means(y));
        let xc = centred(x, &x_mean);
        let mut k = &xc * xc.transpose();
        let scale = k.trace() / k.nrows() as f64;
        for i in 0..k.nrows() {
            k[(i, i)] += lambda * scale;
        }
        let chol = k
            .cholesky()
            .ok_or_else(|| format!("the Gram matrix + λI is not positive definite (λ {lambda})"))?;
        let alpha = chol.solve(&centred(y, &y_mean));
        Ok(Ridge {
            x_mean,
            y_mean,
            xc,
            alpha,
        })
    }

    fn predict(&self, x: &DMatrix<f64>) -> DMatrix<f64> {
        let p = centred(x, &self.x_mean) * self.xc.transpose() * &self.alpha;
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

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 3 {
        return Err("usage: first_frame_ridge TRAIN_DIR HELD_OUT_DIR".into());
    }
    let (train_dir, test_dir) = (Path::new(&args[1]), Path::new(&args[2]));
    println!("first-frame next keypose, RMS per coordinate in cm (left / right arm)");
    println!("| Task | scenes | blind: the task's mean | ridge on the pixels | λ |");
    println!("|---|---:|---:|---:|---:|");
    for task in TASKS {
        let name = format!("sim_{task}_easy_g1_gripper.mcap");
        let (x, y) = first_frames(&train_dir.join(&name))?;
        let (xt, yt) = first_frames(&test_dir.join(&name))?;
        if x.ncols() != xt.ncols() {
            return Err(format!("{name}: the two directories' cameras differ").into());
        }
        // λ on a validation split: the last eighth of the training scenes.
        let n = x.nrows();
        let nv = (n / 8).max(1);
        let (xa, ya) = (
            x.rows(0, n - nv).into_owned(),
            y.rows(0, n - nv).into_owned(),
        );
        let (xv, yv) = (
            x.rows(n - nv, nv).into_owned(),
            y.rows(n - nv, nv).into_owned(),
        );
        let mut best = (f64::INFINITY, 1.0);
        for lambda in [1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0] {
            let (l, r) = rms(&Ridge::fit(&xa, &ya, lambda)?.predict(&xv), &yv);
            let score = l * l + r * r;
            if score < best.0 {
                best = (score, lambda);
            }
        }
        let ridge = Ridge::fit(&x, &y, best.1)?;
        let blind = DMatrix::from_fn(yt.nrows(), 6, |_, j| y.column(j).mean());
        let (bl, br) = rms(&blind, &yt);
        let (rl, rr) = rms(&ridge.predict(&xt), &yt);
        println!(
            "| {task} | {n} / {} | {bl:.2} / {br:.2} | {rl:.2} / {rr:.2} | {} |",
            yt.nrows(),
            best.1
        );
    }
    Ok(())
}
