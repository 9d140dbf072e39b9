//! The closed-form fit of a [`PixelRidge`]: k-means or task routing, blocked Gram matrices,
//! λ chosen on held-out eighths, one ridge per cluster (faer's Cholesky).

use super::*;

/// k-means on the rows of `x` (`n × p`): centres seeded by farthest-point traversal from row
/// 0, then [`KMEANS_ITERATIONS`] Lloyd steps (an emptied cluster keeps its centre).
fn kmeans(x: &[f32], n: usize, p: usize, k: usize) -> Vec<f32> {
    let row = |i: usize| &x[i * p..(i + 1) * p];
    let mut centroids: Vec<f32> = row(0).to_vec();
    let mut closest: Vec<f64> = (0..n).map(|i| sq_dist(row(i), row(0))).collect();
    for _ in 1..k {
        let far = (0..n).fold(0, |b, i| if closest[i] > closest[b] { i } else { b });
        let c = row(far).to_vec();
        for (i, d) in closest.iter_mut().enumerate() {
            *d = d.min(sq_dist(row(i), &c));
        }
        centroids.extend(c);
    }
    for _ in 0..KMEANS_ITERATIONS {
        let mut sums = vec![0.0f64; k * p];
        let mut counts = vec![0usize; k];
        for i in 0..n {
            let j = nearest(row(i), &centroids, k);
            counts[j] += 1;
            for (s, &v) in sums[j * p..(j + 1) * p].iter_mut().zip(row(i)) {
                *s += f64::from(v);
            }
        }
        for j in 0..k {
            if counts[j] > 0 {
                for (c, s) in centroids[j * p..(j + 1) * p]
                    .iter_mut()
                    .zip(&sums[j * p..(j + 1) * p])
                {
                    *c = (*s / counts[j] as f64) as f32;
                }
            }
        }
    }
    centroids
}

/// One ridge's result: its primal map, intercept, λ, and how it does on its held-out eighth.
struct OneFit {
    w: Vec<f32>,
    b: Vec<f32>,
    /// The λ most outputs chose (the first of equals) …
    lambda: f64,
    /// … and each output's own.
    output_lambdas: Vec<f64>,
    /// Σ of squared held-out errors (ridge, mean label) and their count.
    val_sq: f64,
    blind_sq: f64,
    val_count: usize,
    /// The held-out rows (indices into the fit's frames) and the chosen λ's predictions
    /// there, `dim` per row, fitted on the other seven eighths.
    val_rows: Vec<usize>,
    val_pred: Vec<f64>,
}

/// Fit the read-out on `frames` (those without a keypose label, e.g. web VQA, are skipped;
/// an arm the embodiment lacks has a label of zeros there, which the fit then predicts).
/// With `tasks` (each frame's task as a small index, for `RidgeRoute::Task`) there is one
/// ridge per task and a router; without, `clusters` groups by k-means (1: one pooled ridge).
/// `progress` hears a line after each phase, so that a caller can show it is alive. See the
/// module doc. Errors name the frame that does not fit and say when too few are labelled.
pub fn fit(
    frames: &[&Example],
    target: Target,
    tasks: Option<&[usize]>,
    n_cameras: usize,
    side: usize,
    clusters: usize,
    progress: &mut dyn FnMut(String),
) -> Result<RidgeFit, ModelError> {
    let per = 3 * side * side;
    let p = n_cameras * per;
    let k = clusters.max(1);
    if let Some(t) = tasks {
        if t.len() != frames.len() {
            return Err(ModelError::BadHyperparameter {
                name: "pixel_ridge_route",
                reason: format!("{} tasks for {} frames", t.len(), frames.len()),
            });
        }
        if let Some(&bad) = t.iter().find(|&&g| g >= k) {
            return Err(ModelError::BadHyperparameter {
                name: "pixel_ridge_clusters",
                reason: format!(
                    "the fit's frames show task #{bad} (at least {} tasks); routing by task \
                     needs a cluster per task",
                    bad + 1
                ),
            });
        }
    }
    let dim = target.dim();
    let keep: Vec<usize> = (0..frames.len())
        .filter(|&i| target.label(frames[i]).len() == dim)
        .collect();
    let labelled: Vec<&Example> = keep.iter().map(|&i| frames[i]).collect();
    let n = labelled.len();
    if n < MIN_FIT_FRAMES.max(k) {
        return Err(ModelError::BadHyperparameter {
            name: "pixel_ridge",
            reason: format!(
                "{n} of {} frames have a keypose label; the fit needs at least {}",
                frames.len(),
                MIN_FIT_FRAMES.max(k)
            ),
        });
    }
    for (r, e) in labelled.iter().enumerate() {
        if let Some((c, im)) = e
            .images
            .iter()
            .take(n_cameras)
            .enumerate()
            .find(|(_, im)| im.len() != per)
        {
            return Err(ModelError::BadExample {
                index: r,
                field: "images",
                reason: format!("camera {c} has {} values, expected {per}", im.len()),
            });
        }
    }
    let mut x = vec![0.0f32; n * p];
    for (r, e) in labelled.iter().enumerate() {
        flatten(&e.images, n_cameras, side, &mut x[r * p..(r + 1) * p]);
    }
    let keypose = |r: usize, j: usize| f64::from(target.label(labelled[r])[j]);
    let (centroids, assign, router, route_accuracy) = match tasks {
        Some(t) => {
            let assign: Vec<usize> = keep.iter().map(|&i| t[i]).collect();
            if k > 1 {
                // The router: a ridge from the pixels to the task's one-hot code.
                let onehot = |r: usize, j: usize| if assign[r] == j { 1.0 } else { 0.0 };
                let f = fit_one(
                    &x,
                    p,
                    &(0..n).collect::<Vec<_>>(),
                    k,
                    &onehot,
                    "router",
                    progress,
                )?;
                let right = f
                    .val_rows
                    .iter()
                    .enumerate()
                    .filter(|(i, &r)| argmax(&f.val_pred[i * k..(i + 1) * k]) == assign[r])
                    .count();
                let acc = right as f64 / f.val_rows.len().max(1) as f64;
                progress(format!(
                    "pixel ridge: router over {k} tasks fitted, λ {}, {:.1} % right on its held-out eighth",
                    f.lambda,
                    100.0 * acc
                ));
                (Vec::new(), assign, Some((f.w, f.b)), Some(acc))
            } else {
                (Vec::new(), assign, None, None)
            }
        }
        None if k > 1 => {
            let c = kmeans(&x, n, p, k);
            let assign: Vec<usize> = (0..n)
                .map(|i| nearest(&x[i * p..(i + 1) * p], &c, k))
                .collect();
            (c, assign, None, None)
        }
        None => (Vec::new(), vec![0; n], None, None),
    };
    let cluster_sizes: Vec<usize> = (0..k)
        .map(|j| assign.iter().filter(|&&a| a == j).count())
        .collect();
    if k > 1 {
        progress(format!(
            "pixel ridge: {n} frames in {k} groups of {cluster_sizes:?}"
        ));
    }
    let rows_of = |j: usize| -> Vec<usize> { (0..n).filter(|&i| assign[i] == j).collect() };
    let mut pooled: Option<OneFit> = None;
    let (mut w, mut b, mut lambdas) = (Vec::with_capacity(k * p * dim), Vec::new(), Vec::new());
    let (mut val_sq, mut blind_sq, mut val_count) = (0.0, 0.0, 0);
    for j in 0..k {
        let rows = rows_of(j);
        let one = if rows.len() >= MIN_FIT_FRAMES {
            let f = fit_one(
                &x,
                p,
                &rows,
                dim,
                &keypose,
                &format!("group {}", j + 1),
                progress,
            )?;
            val_sq += f.val_sq;
            blind_sq += f.blind_sq;
            val_count += f.val_count;
            f
        } else {
            // Too few frames for a ridge of its own: the pooled fit (its frames are scored
            // there, inside the pooled fit's own held-out eighth).
            if pooled.is_none() {
                pooled = Some(fit_one(
                    &x,
                    p,
                    &(0..n).collect::<Vec<_>>(),
                    dim,
                    &keypose,
                    "pooled",
                    progress,
                )?);
            }
            let f = pooled.as_ref().expect("just fitted");
            OneFit {
                w: f.w.clone(),
                b: f.b.clone(),
                lambda: f.lambda,
                output_lambdas: f.output_lambdas.clone(),
                val_sq: 0.0,
                blind_sq: 0.0,
                val_count: 0,
                val_rows: Vec::new(),
                val_pred: Vec::new(),
            }
        };
        let mut distinct = one.output_lambdas.clone();
        distinct.sort_by(f64::total_cmp);
        distinct.dedup();
        progress(format!(
            "pixel ridge: group {} of {k} ({} frames) fitted, λ {} (most outputs; {} λs in all)",
            j + 1,
            rows.len(),
            one.lambda,
            distinct.len()
        ));
        w.extend(one.w);
        b.extend(one.b);
        lambdas.push(one.lambda);
    }
    let rms = |sq: f64| {
        if val_count == 0 {
            f64::NAN
        } else {
            (sq / val_count as f64).sqrt()
        }
    };
    Ok(RidgeFit {
        w,
        b,
        centroids,
        router,
        route_accuracy,
        frames: n,
        cluster_sizes,
        lambdas,
        val_rms: rms(val_sq),
        blind_rms: rms(blind_sq),
    })
}

/// The dual ridge on `rows` of `x` (`· × p`, f32) against `label(row, j)` (`dim` columns,
/// `row` an index into `x`'s rows): λ chosen on every eighth of `rows`, then refitted on all
/// of them.
fn fit_one(
    x: &[f32],
    p: usize,
    rows: &[usize],
    dim: usize,
    label: &dyn Fn(usize, usize) -> f64,
    what: &str,
    progress: &mut dyn FnMut(String),
) -> Result<OneFit, ModelError> {
    let n = rows.len();
    let xrow = |r: usize| &x[rows[r] * p..(rows[r] + 1) * p];
    let x_mean: Vec<f64> = {
        let mut m = vec![0.0f64; p];
        for r in 0..n {
            for (a, &v) in m.iter_mut().zip(xrow(r)) {
                *a += f64::from(v);
            }
        }
        m.iter_mut().for_each(|a| *a /= n as f64);
        m
    };
    let xc = Mat::<f64>::from_fn(n, p, |r, j| f64::from(xrow(r)[j]) - x_mean[j]);
    let y_mean: Vec<f64> = (0..dim)
        .map(|j| (0..n).map(|r| label(rows[r], j)).sum::<f64>() / n as f64)
        .collect();
    let y = Mat::<f64>::from_fn(n, dim, |r, j| label(rows[r], j) - y_mean[j]);
    // The Gram matrix in blocks of rows, a progress line after each: on 12,000 frames it
    // takes minutes, and the coordinator takes a silent worker for a stuck one. faer splits
    // each block over rayon's threads by output tiles, never along the sum, so the bits do
    // not depend on the thread count (`gram_bits_do_not_depend_on_threads`).
    let mut gram = Mat::<f64>::zeros(n, n);
    let blocks = n.div_ceil(GRAM_BLOCK);
    for (i, at) in (0..n).step_by(GRAM_BLOCK).enumerate() {
        let len = GRAM_BLOCK.min(n - at);
        matmul(
            gram.as_mut().subrows_mut(at, len),
            Accum::Replace,
            xc.as_ref().subrows(at, len),
            xc.transpose(),
            1.0,
            Par::rayon(0),
        );
        if blocks > 1 {
            progress(format!(
                "pixel ridge: {what}: Gram rows block {} of {blocks}",
                i + 1
            ));
        }
    }
    let scale = (0..n).map(|i| gram[(i, i)]).sum::<f64>() / n as f64;
    // λ: fitted on seven eighths (the Gram matrix's blocks), scored on the eighth left out.
    let held = |i: usize| i % 8 == 7;
    let train: Vec<usize> = (0..n).filter(|&i| !held(i)).collect();
    let val: Vec<usize> = (0..n).filter(|&i| held(i)).collect();
    let sub =
        |a: &[usize], b: &[usize]| Mat::<f64>::from_fn(a.len(), b.len(), |i, j| gram[(a[i], b[j])]);
    let g_tt = sub(&train, &train);
    let g_vt = sub(&val, &train);
    // The training rows' mean differs from the full mean by a constant: re-centre them.
    let yt_mean: Vec<f64> = (0..dim)
        .map(|j| train.iter().map(|&i| y[(i, j)]).sum::<f64>() / train.len() as f64)
        .collect();
    let y_tc = Mat::<f64>::from_fn(train.len(), dim, |i, j| y[(train[i], j)] - yt_mean[j]);
    let sq_of = |pred: &dyn Fn(usize, usize) -> f64| {
        let mut s = 0.0;
        for (i, &r) in val.iter().enumerate() {
            for j in 0..dim {
                s += (pred(i, j) - y[(r, j)]).powi(2);
            }
        }
        s
    };
    let blind_sq = sq_of(&|_, j| yt_mean[j]);
    // Each output's best λ of the grid: its own held-out squared error, and its predictions
    // there back in the label's units (the full mean added back).
    let mut best: Vec<Option<(f64, usize)>> = vec![None; dim];
    let mut val_pred = vec![0.0f64; val.len() * dim];
    for (g, lambda) in LAMBDA_GRID.iter().enumerate() {
        let Some(alpha) = solve(&g_tt, lambda * scale, &y_tc) else {
            continue;
        };
        if n > GRAM_BLOCK {
            progress(format!("pixel ridge: {what}: λ {lambda} scored"));
        }
        let pred = &g_vt * &alpha;
        for (j, b) in best.iter_mut().enumerate() {
            let sq: f64 = val
                .iter()
                .enumerate()
                .map(|(i, &r)| (pred[(i, j)] + yt_mean[j] - y[(r, j)]).powi(2))
                .sum();
            if b.is_none_or(|(bs, _)| sq < bs) {
                *b = Some((sq, g));
                for i in 0..val.len() {
                    val_pred[i * dim + j] = pred[(i, j)] + yt_mean[j] + y_mean[j];
                }
            }
        }
    }
    progress(format!("pixel ridge: {what}: λ chosen"));
    let chosen: Vec<(f64, usize)> =
        best.into_iter()
            .collect::<Option<_>>()
            .ok_or_else(|| ModelError::BadHyperparameter {
                name: "pixel_ridge",
                reason: "the Gram matrix + λI is not positive definite for any λ of the grid"
                    .into(),
            })?;
    let val_sq: f64 = chosen.iter().map(|(sq, _)| sq).sum();
    let mut votes = [0usize; LAMBDA_GRID.len()];
    chosen.iter().for_each(|&(_, g)| votes[g] += 1);
    let lambda = LAMBDA_GRID[(0..votes.len())
        .max_by_key(|&g| (votes[g], std::cmp::Reverse(g)))
        .unwrap_or(0)];
    // The fit on all the frames, one solve per λ some output chose.
    let mut alpha = Mat::<f64>::zeros(n, dim);
    for (g, &l) in LAMBDA_GRID.iter().enumerate() {
        let cols: Vec<usize> = (0..dim).filter(|&j| chosen[j].1 == g).collect();
        if cols.is_empty() {
            continue;
        }
        let y_g = Mat::<f64>::from_fn(n, cols.len(), |r, c| y[(r, cols[c])]);
        let a = solve(&gram, l * scale, &y_g).ok_or_else(|| ModelError::BadHyperparameter {
            name: "pixel_ridge",
            reason: format!("the Gram matrix + λI is not positive definite (λ {l})"),
        })?;
        for (c, &j) in cols.iter().enumerate() {
            for r in 0..n {
                alpha[(r, j)] = a[(r, c)];
            }
        }
    }
    // Primal weights W = Xcᵀ α (p × dim); b = ȳ − x̄·W.
    let mut w = Mat::<f64>::zeros(p, dim);
    matmul(
        w.as_mut(),
        Accum::Replace,
        xc.transpose(),
        alpha.as_ref(),
        1.0,
        // One thread: cheap (dim columns), and the test covers only the Gram product's bits.
        Par::Seq,
    );
    let b: Vec<f32> = (0..dim)
        .map(|j| (y_mean[j] - (0..p).map(|i| x_mean[i] * w[(i, j)]).sum::<f64>()) as f32)
        .collect();
    let w: Vec<f32> = (0..p)
        .flat_map(|i| (0..dim).map(move |j| (i, j)))
        .map(|(i, j)| w[(i, j)] as f32)
        .collect();
    Ok(OneFit {
        w,
        b,
        lambda,
        output_lambdas: chosen.iter().map(|&(_, g)| LAMBDA_GRID[g]).collect(),
        val_sq,
        blind_sq,
        val_count: val.len() * dim,
        val_rows: val.iter().map(|&i| rows[i]).collect(),
        val_pred,
    })
}

/// `(G + λI)⁻¹ Y` by Cholesky; `None` when not positive definite.
fn solve(g: &Mat<f64>, lambda: f64, y: &Mat<f64>) -> Option<Mat<f64>> {
    let mut k = g.clone();
    for i in 0..k.nrows() {
        k[(i, i)] += lambda;
    }
    let llt = k.llt(Side::Lower).ok()?;
    Some(llt.solve(y))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Gram product on rayon's threads gives the same bits as on one (the fit, and so a
    /// policy's digest, must not depend on how many cores ran it).
    #[test]
    fn gram_bits_do_not_depend_on_threads() {
        let (n, p) = (300, 2000);
        let x = Mat::<f64>::from_fn(n, p, |i, j| ((i * 31 + j * 17) % 101) as f64 / 7.0 - 6.0);
        let gram = |par: Par| {
            let mut g = Mat::<f64>::zeros(n, n);
            matmul(
                g.as_mut(),
                Accum::Replace,
                x.as_ref(),
                x.transpose(),
                1.0,
                par,
            );
            g
        };
        let seq = gram(Par::Seq);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let par = pool.install(|| gram(Par::rayon(0)));
        for i in 0..n {
            for j in 0..n {
                assert_eq!(seq[(i, j)].to_bits(), par[(i, j)].to_bits(), "({i}, {j})");
            }
        }
    }

    /// Each output chooses its own λ: one an exact linear function of the inputs takes a small
    /// one, one of pure noise the largest (the mean is its best guess), and a fit with both
    /// predicts the first as well as a fit with it alone.
    #[test]
    fn each_output_chooses_its_own_lambda() {
        let (n, p) = (96, 40);
        // A fixed pseudo-random stream (splitmix64), so the test is the same everywhere.
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let x: Vec<f32> = (0..n * p).map(|_| next() as f32).collect();
        let noise: Vec<f64> = (0..n).map(|_| next()).collect();
        let exact = |r: usize| {
            (0..p)
                .map(|j| f64::from(x[r * p + j]) * (j as f64 - 20.0) / 20.0)
                .sum::<f64>()
        };
        let both = |r: usize, j: usize| if j == 0 { exact(r) } else { noise[r] };
        let rows: Vec<usize> = (0..n).collect();
        let f = fit_one(&x, p, &rows, 2, &both, "test", &mut |_| {}).expect("fits");
        assert!(
            f.output_lambdas[0] < f.output_lambdas[1],
            "{:?}",
            f.output_lambdas
        );
        assert_eq!(f.output_lambdas[1], LAMBDA_GRID[LAMBDA_GRID.len() - 1]);
        let alone = fit_one(&x, p, &rows, 1, &|r, _| exact(r), "test", &mut |_| {}).expect("fits");
        assert_eq!(alone.output_lambdas[0], f.output_lambdas[0]);
        for i in 0..p {
            assert_eq!(f.w[i * 2], alone.w[i], "the exact output's weight {i}");
        }
    }
}
