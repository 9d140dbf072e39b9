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

mod fit;
pub use fit::fit;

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
    /// In training, the expert is given the label plus noise of this σ (metres) instead of the
    /// prediction (`readouts.pixel_ridge.input_label_noise_m`).
    pub label_noise_m: Option<f32>,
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
            label_noise_m: cfg.readouts.pixel_ridge.input_label_noise_m,
        })
    }

    /// Whether its prediction reaches the expert (the next keypose's read-out).
    pub fn has_projection(&self) -> bool {
        self.proj.is_some()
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

/// Mixed into the flow's noise seed for the label noise of `readouts.pixel_ridge.input_label_noise_m`.
const LABEL_NOISE_SALT: u64 = 0x6b65_7970_6f73_655f; // "keypose_"

impl super::Readout for PixelRidge {
    fn name(&self) -> &'static str {
        "pixel_ridge"
    }

    /// The projected next keypose: in training the fixed prediction (or, with label noise, the
    /// label off by seeded noise: what the keyframes give at run time); at inference the next
    /// keypose the example carries (the keyframe of each arm's phase, or the oracle's) where it
    /// has one, else the prediction.
    fn token(&self, g: &mut Graph<'_>, at: &super::TokenInputs<'_>) -> Option<NodeId> {
        let images: Vec<&[Vec<f32>]> = at.examples.iter().map(|e| e.images.as_slice()).collect();
        match (at.pass, self.label_noise_m) {
            (super::Pass::Train { .. }, None) => self.forward(g, &images),
            (super::Pass::Train { noise_seed }, Some(sigma)) => {
                let sd = sigma / crate::batch::KEYPOSE_UNIT_M;
                let mut given = Vec::with_capacity(at.examples.len() * KEYPOSE_DIM);
                for (e, &i) in at.examples.iter().zip(at.indices) {
                    let mut rng = crate::flow::example_rng(noise_seed ^ LABEL_NOISE_SALT, i);
                    for j in 0..KEYPOSE_DIM {
                        let l = e.keypose.get(j).copied().unwrap_or(0.0);
                        given.push(l + sd * crate::params::standard_normal(&mut rng));
                    }
                }
                self.project(g, &given)
            }
            (super::Pass::Infer, _) => {
                let mut given = Vec::with_capacity(at.examples.len() * KEYPOSE_DIM);
                for e in at.examples {
                    if e.keypose.len() == KEYPOSE_DIM {
                        given.extend_from_slice(&e.keypose);
                    } else {
                        given.extend(self.predict(g.store, &[e.images.as_slice()]));
                    }
                }
                self.project(g, &given)
            }
        }
    }
}
