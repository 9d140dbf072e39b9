//! [`PixelRidge`]: a read-out of the next keypose from the raw pixels that is *fitted*, in
//! closed form, before training, and then held fixed; its prediction is an input of the
//! action expert (`ModelConfig::pixel_ridge`, the number of training frames it is fitted on).
//!
//! Why: a ridge regression from every raw pixel of the cameras to the next keypose (the
//! label of the keypose head, `Example::keypose`) places the next grasp within about a
//! centimetre on held-out Easy scenes, at the first frame and at frames anywhere in the
//! episode (`sampler/examples/first_frame_ridge.rs`, `docs/research/lessons.md`),
//! while SGD on a linear map of the same pixels, trained with the policy, took a thousand steps to beat the
//! task's average scene. Least squares has no saddle to cross and no step size: solve it once.
//!
//! The map is `ŷ = b + x·W`, `x` the example's cameras' values as the example holds them
//! (camera-major, each `3 · side²` CHW, in [−1, 1]; a missing camera is zeros), `ŷ` the six
//! keypose values (left xyz, right xyz offsets from the hand, units of 10 cm). `W` and `b`
//! are parameters (`expert.pixel_ridge.w`, `.b`, not decayed), so a checkpoint and an
//! exported policy carry them, but they never enter the tape: their gradient is zero, and
//! AdamW leaves a parameter with a zero gradient and no decay exactly where it is. The
//! prediction enters the tape as an input, through a trained `6 → d_e` projection
//! (`expert.pixel_ridge.proj`) added to the expert's state token beside the other read-outs.
//!
//! **Clusters** (`ModelConfig::pixel_ridge_clusters = K`, 1 by default): pooled over the six
//! tasks one linear map must serve six different scenes, and leaves about 2.7 cm where a map
//! per task leaves about 1.2. The read-out is told no task, so with `K > 1` the
//! fit first groups the frames by what the cameras show: k-means on the raw pixels (seeded by
//! farthest-point traversal from the first frame, a fixed number of Lloyd iterations, all
//! deterministic), then one ridge per group. A frame is read by the map of its nearest
//! centre (`expert.pixel_ridge.centroids`, `[K, p]`). A group with fewer than
//! [`MIN_FIT_FRAMES`] frames takes the pooled fit.
//!
//! **Routing by task** (`ModelConfig::pixel_ridge_route = "task"`): k-means on the raw
//! pixels groups frames by where the arm is more than by which task they show (measured:
//! clusters of 6,149 / 543 / 2,505 / 241 / 832 / 1,730 of 12,000 frames, where the six tasks
//! hold 3,288 / 1,623 / 3,284 / 903 / 694 / 2,208). With
//! `"task"`, the fit is told each frame's task (the worker reads it from the data set's
//! index), fits one ridge per task, and fits a linear *router* that picks the task from the
//! pixels (a ridge to the task's one-hot code, `expert.pixel_ridge.router.*`, `[p, K]` and
//! `[K]`; its arg-max). At run time the policy is still told nothing but the observation.
//!
//! [`fit`] solves each ridge in its dual form (an `n × n` Gram matrix over the `n` fitting
//! frames in place of a `p × p` one over the ~37,000 pixels; faer's matmul and Cholesky, in
//! f64, sequential, so the same frames give the same bits everywhere), with λ chosen on every
//! eighth frame from a fixed grid and the fit then redone on all of them. λ is chosen for each
//! output on its own: one λ for all of them let the many outputs in one unit outvote the few
//! in another (the waypoints' positions chose λ 0.3 for the headphones, where the
//! toggles' read-out, with fewer positions, had 0.03, and the grasp's rotation read worse).
//!
//! Fit it on frames the expert does not train on (the worker draws them from a stream of
//! their own): with more inputs than frames, a ridge is nearly exact on the frames it was
//! fitted on, and an expert trained on those answers learns to trust it more than it will
//! deserve anywhere else.
//!
//! It must not read data sets itself (the worker hands it the frames) and must not know
//! about the flow or the loss.

use crate::batch::{Example, KEYFRAME_DIM, KEYPOSE_DIM, WAYPOINT_DIM};
use crate::config::{ModelConfig, RidgeRoute};
use crate::error::ModelError;
use crate::layers::{Builder, Graph, Linear};
use crate::params::{Init, ParamId, ParamStore};
use crate::tape::NodeId;
use faer::linalg::matmul::matmul;
use faer::linalg::solvers::Solve;
use faer::{Accum, Mat, Par, Side};

/// The λ grid, relative to the Gram matrix's mean diagonal (so one grid serves any scale).
pub const LAMBDA_GRID: [f64; 9] = [1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0];

pub use crate::config::MIN_FIT_FRAMES;

/// Rows of the Gram matrix computed between two progress lines.
pub const GRAM_BLOCK: usize = 1000;

/// Lloyd iterations of the clustering.
pub const KMEANS_ITERATIONS: usize = 12;

/// What a fitted read-out predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// The next keypose, `Example::keypose` ([`KEYPOSE_DIM`] values), at any frame
    /// (`ModelConfig::pixel_ridge`).
    NextKeypose,
    /// The episode's keyframes, `Example::keyframes` ([`KEYFRAME_DIM`] values), from its first
    /// frame (`ModelConfig::keyframe_ridge`).
    Keyframes,
    /// The keyframes and then each one's rotation (`2 · KEYFRAME_DIM` values: the positions as
    /// `Keyframes`, then `[arm][k][axis-angle]` offsets in radians, the sampler's
    /// `episode_key_rotations`), when the keypose prior turns the hands too
    /// (`ModelConfig::keypose_prior_rad_per_step`).
    KeyframePoses,
    /// The episode's waypoints (`ModelConfig::keyframe_waypoints`; [`WAYPOINT_DIM`] values:
    /// every corner of the commanded pose and every gripper toggle, each with its rotation and
    /// closedness, the sampler's `episode_waypoints`), from its first frame.
    Waypoints,
}

impl Target {
    /// Values per prediction.
    pub fn dim(self) -> usize {
        match self {
            Target::NextKeypose => KEYPOSE_DIM,
            Target::Keyframes => KEYFRAME_DIM,
            Target::KeyframePoses => 2 * KEYFRAME_DIM,
            Target::Waypoints => WAYPOINT_DIM,
        }
    }

    /// The example's label for it (empty when it has none).
    pub fn label(self, e: &Example) -> &[f32] {
        match self {
            Target::NextKeypose => &e.keypose,
            Target::Keyframes | Target::KeyframePoses | Target::Waypoints => &e.keyframes,
        }
    }

    fn prefix(self) -> &'static str {
        match self {
            Target::NextKeypose => "expert.pixel_ridge",
            Target::Keyframes | Target::KeyframePoses | Target::Waypoints => {
                "expert.keyframe_ridge"
            }
        }
    }
}

/// The fitted read-out's parameters. See the module doc.
#[derive(Debug, Clone)]
pub struct PixelRidge {
    /// What it predicts (`dim = target.dim()` values).
    pub target: Target,
    /// `[K · p, dim]`, `p = n_cameras · 3 · side²`: cluster `k`'s map is rows
    /// `k·p .. (k+1)·p`.
    pub w: ParamId,
    /// `[K · dim]`.
    pub b: ParamId,
    /// `[K, p]`, only with `K > 1` routed by the pixels.
    pub centroids: Option<ParamId>,
    /// `[p, K]` and `[K]`, only with `K > 1` routed by task.
    pub router: Option<(ParamId, ParamId)>,
    /// The prediction → the expert width (trained); only the next keypose's read-out has one
    /// (the keyframes' prediction reaches the expert through it, `deploy`'s policy turning
    /// the keyframe of each arm's phase into a next keypose).
    pub proj: Option<Linear>,
    /// Cameras.
    pub n_cameras: usize,
    /// Side of a camera image, pixels.
    pub side: usize,
    /// Clusters `K`.
    pub clusters: usize,
}

/// What a fit found: the parameters' values and, for the log, how well they do.
#[derive(Debug, Clone, PartialEq)]
pub struct RidgeFit {
    /// `[K · p, KEYPOSE_DIM]`, row-major.
    pub w: Vec<f32>,
    /// `[K · KEYPOSE_DIM]`.
    pub b: Vec<f32>,
    /// `[K, p]`, empty for `K = 1` and for routing by task.
    pub centroids: Vec<f32>,
    /// `[p, K]` then `[K]`, only for routing by task with `K > 1`.
    pub router: Option<(Vec<f32>, Vec<f32>)>,
    /// The router's share of right picks on its held-out eighth (routing by task).
    pub route_accuracy: Option<f64>,
    /// Frames fitted on.
    pub frames: usize,
    /// Frames per cluster.
    pub cluster_sizes: Vec<usize>,
    /// The λ chosen per cluster (relative to the mean diagonal of its Gram matrix).
    pub lambdas: Vec<f64>,
    /// RMS per coordinate on the held-out eighths, in the label's units (10 cm; for
    /// [`Target::KeyframePoses`] the rotations' radians count among them), with each
    /// cluster's λ fitted on its other seven eighths.
    pub val_rms: f64,
    /// The same for each cluster's mean label (the blind baseline).
    pub blind_rms: f64,
}

impl PixelRidge {
    /// Register `expert.pixel_ridge.*`; `None` when the config asks for none.
    pub fn new(bld: &mut Builder<'_>, cfg: &ModelConfig) -> Option<Self> {
        Self::register(bld, cfg, Target::NextKeypose)
    }

    /// Register `expert.keyframe_ridge.*` (`ModelConfig::keyframe_ridge`, grouped as the
    /// pixel read-out is); `None` when the config asks for none.
    /// With the keypose prior's rotations the keyframes carry their rotations too
    /// ([`Target::KeyframePoses`]); with `keyframe_waypoints` they are the waypoints
    /// ([`Target::Waypoints`]).
    pub fn keyframes(bld: &mut Builder<'_>, cfg: &ModelConfig) -> Option<Self> {
        let target = if cfg.readouts.pixel_ridge.waypoints {
            Target::Waypoints
        } else if cfg.readouts.action_prior.rad_per_step.is_some() {
            Target::KeyframePoses
        } else {
            Target::Keyframes
        };
        Self::register(bld, cfg, target)
    }

    fn register(bld: &mut Builder<'_>, cfg: &ModelConfig, target: Target) -> Option<Self> {
        let wanted = match target {
            Target::NextKeypose => cfg.readouts.pixel_ridge.frames,
            Target::Keyframes | Target::KeyframePoses | Target::Waypoints => {
                cfg.readouts.pixel_ridge.keyframes
            }
        };
        if wanted == 0 {
            return None;
        }
        let (dim, pre) = (target.dim(), target.prefix());
        let k = cfg.readouts.pixel_ridge.clusters.max(1);
        let p = cfg.backbone.n_cameras * 3 * cfg.backbone.image_size * cfg.backbone.image_size;
        let w = bld.reg(&format!("{pre}.w"), &[k * p, dim], Init::Zeros, false);
        let b = bld.reg(&format!("{pre}.b"), &[k * dim], Init::Zeros, false);
        let proj = (target == Target::NextKeypose)
            .then(|| Linear::new(bld, &format!("{pre}.proj"), dim, cfg.expert.d_model, true));
        // Registered after the projection, so that a config with one cluster keeps the
        // layout it had before clusters existed.
        let by_task = cfg.readouts.pixel_ridge.route == RidgeRoute::Task;
        let centroids = (k > 1 && !by_task)
            .then(|| bld.reg(&format!("{pre}.centroids"), &[k, p], Init::Zeros, false));
        let router = (k > 1 && by_task).then(|| {
            (
                bld.reg(&format!("{pre}.router.w"), &[p, k], Init::Zeros, false),
                bld.reg(&format!("{pre}.router.b"), &[k], Init::Zeros, false),
            )
        });
        Some(PixelRidge {
            target,
            w,
            b,
            centroids,
            router,
            proj,
            n_cameras: cfg.backbone.n_cameras,
            side: cfg.backbone.image_size,
            clusters: k,
        })
    }

    /// Values per example: `n_cameras · 3 · side²`.
    pub fn inputs(&self) -> usize {
        self.n_cameras * 3 * self.side * self.side
    }

    /// Whether the read-out has been fitted (a fresh one is all zeros).
    pub fn is_fitted(&self, store: &ParamStore) -> bool {
        store.get(self.w).iter().any(|&v| v != 0.0) || store.get(self.b).iter().any(|&v| v != 0.0)
    }

    /// The prediction of each example, `n × dim` row-major, outside the tape.
    pub fn predict(&self, store: &ParamStore, images: &[&[Vec<f32>]]) -> Vec<f32> {
        let dim = self.target.dim();
        let (w, b) = (store.get(self.w), store.get(self.b));
        let centroids = self.centroids.map(|c| store.get(c));
        let router = self.router.map(|(w, b)| (store.get(w), store.get(b)));
        let p = self.inputs();
        let mut out = Vec::with_capacity(images.len() * dim);
        let mut x = vec![0.0f32; p];
        for ims in images {
            flatten(ims, self.n_cameras, self.side, &mut x);
            let k = match (router, centroids) {
                (Some((rw, rb)), _) => route(&x, rw, rb, self.clusters),
                (None, Some(c)) => nearest(&x, c, self.clusters),
                (None, None) => 0,
            };
            let wk = &w[k * p * dim..(k + 1) * p * dim];
            let mut y = vec![0.0f64; dim];
            for (i, &xi) in x.iter().enumerate() {
                let row = &wk[i * dim..(i + 1) * dim];
                for (acc, &wij) in y.iter_mut().zip(row) {
                    *acc += f64::from(xi) * f64::from(wij);
                }
            }
            let bk = &b[k * dim..(k + 1) * dim];
            out.extend(y.iter().zip(bk).map(|(&v, &bj)| (v + f64::from(bj)) as f32));
        }
        out
    }

    /// The token of each example, `n × d_e`: the fixed prediction, projected (`None` for a
    /// read-out without a projection, the keyframes').
    pub fn forward(&self, g: &mut Graph<'_>, images: &[&[Vec<f32>]]) -> Option<NodeId> {
        let pred = self.predict(g.store, images);
        self.project(g, &pred)
    }

    /// The token of given next keyposes (`n × KEYPOSE_DIM`, row-major): what
    /// [`Self::forward`] does after the fitted map. Inference uses it to hand the expert a
    /// next keypose from elsewhere in place of the map's (the keyframes' read-out, or the
    /// keypose oracle: `Vla::infer`).
    pub fn project(&self, g: &mut Graph<'_>, pred: &[f32]) -> Option<NodeId> {
        let proj = self.proj.as_ref()?;
        let x = g.input(pred.len() / KEYPOSE_DIM, KEYPOSE_DIM, pred);
        Some(proj.forward(g, x))
    }

    /// Write a fit into the store.
    pub fn load(&self, store: &mut ParamStore, fit: &RidgeFit) -> Result<(), ModelError> {
        let name = |store: &ParamStore, id: ParamId| store.view(id).name.clone();
        let (wn, bn) = (name(store, self.w), name(store, self.b));
        store.load_named(&wn, &fit.w)?;
        store.load_named(&bn, &fit.b)?;
        if let Some(c) = self.centroids {
            let cn = name(store, c);
            store.load_named(&cn, &fit.centroids)?;
        }
        if let (Some((rw, rb)), Some((w, b))) = (self.router, &fit.router) {
            let (rwn, rbn) = (name(store, rw), name(store, rb));
            store.load_named(&rwn, w)?;
            store.load_named(&rbn, b)?;
        }
        Ok(())
    }
}

/// An example's cameras, camera-major, into `x` (`n_cameras · 3 · side²`; a missing or
/// misshapen camera is zeros).
fn flatten(ims: &[Vec<f32>], n_cameras: usize, side: usize, x: &mut [f32]) {
    let per = 3 * side * side;
    for c in 0..n_cameras {
        let dst = &mut x[c * per..(c + 1) * per];
        match ims.get(c).filter(|im| im.len() == per) {
            Some(im) => dst.copy_from_slice(im),
            None => dst.iter_mut().for_each(|v| *v = 0.0),
        }
    }
}

fn sq_dist(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = f64::from(x) - f64::from(y);
            d * d
        })
        .sum()
}

/// The centre nearest `x` (the first of equals).
fn nearest(x: &[f32], centroids: &[f32], k: usize) -> usize {
    let p = x.len();
    (0..k)
        .map(|j| (j, sq_dist(x, &centroids[j * p..(j + 1) * p])))
        .fold(
            (0, f64::INFINITY),
            |best, (j, d)| if d < best.1 { (j, d) } else { best },
        )
        .0
}

/// The router's pick for `x`: the arg-max of `x·W + b` (`W` `[p, k]`; the first of equals).
fn route(x: &[f32], w: &[f32], b: &[f32], k: usize) -> usize {
    let mut score: Vec<f64> = b.iter().map(|&v| f64::from(v)).collect();
    for (i, &xi) in x.iter().enumerate() {
        for (s, &wij) in score.iter_mut().zip(&w[i * k..(i + 1) * k]) {
            *s += f64::from(xi) * f64::from(wij);
        }
    }
    argmax(&score)
}

fn argmax(v: &[f64]) -> usize {
    (0..v.len()).fold(0, |b, i| if v[i] > v[b] { i } else { b })
}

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
    // takes minutes, and the coordinator takes a silent worker for a stuck one.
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
            Par::Seq,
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
