//! [`SpatialKeypoints`]: a spatial-softmax readout of *where* things are in each camera
//! (robomimic's and diffusion policy's SpatialSoftmax, applied to the backbone's patch rows),
//! added to the action expert's state token when `ModelConfig::keypoints > 0`.
//!
//! For camera `c` of an example and keypoint `k`: `α_i = softmax_i(w_k · z_i / √2)` over the
//! camera's patch rows `z_i` (the backbone's final hidden states), and the keypoint is
//! `Σ_i α_i · (x_i, y_i)`, the patch centres in [−1, 1]. The `2K` values of a camera go
//! through that camera's own linear map to the expert width; the cameras' maps are summed.
//!
//! It is written with the tape's segmented attention: one query row of ones per (example,
//! camera) with `K` heads of width 2, keys `W·z_i` (so each head's logit is a linear function
//! `w_k · z_i` of the patch), values the patch's `(x, y)` repeated per head. No new backward:
//! the attention's is checked against finite differences with the rest of the model.
//!
//! It must not see the text rows, and must not know about the flow or the loss.

use crate::config::ModelConfig;
use crate::layers::{Builder, Graph, Linear};
use crate::tape::{NodeId, Segment};

/// The keypoint readout's parameters. See the module doc.
#[derive(Debug, Clone)]
pub struct SpatialKeypoints {
    /// Patch row → one logit pair per keypoint, `d_model → 2K`.
    pub key: Linear,
    /// Per camera: its `2K` keypoint coordinates → the expert width.
    pub proj: Vec<Linear>,
    /// Keypoints per camera.
    pub k: usize,
    /// Cameras.
    pub n_cameras: usize,
    /// Patches per camera image.
    pub per_image: usize,
    /// Patches along one side of an image.
    pub grid: usize,
}

impl SpatialKeypoints {
    /// Register `expert.keypoints.key` and `expert.keypoints.proj.{c}`; `None` when the
    /// config asks for no keypoints.
    pub fn new(bld: &mut Builder<'_>, cfg: &ModelConfig) -> Option<Self> {
        let k = cfg.readouts.keypoints.count;
        if k == 0 {
            return None;
        }
        let key = Linear::new(
            bld,
            "expert.keypoints.key",
            cfg.backbone.d_model,
            2 * k,
            false,
        );
        let proj = camera_projections(bld, "expert.keypoints", cfg, 2 * k);
        let grid = cfg.backbone.image_size / cfg.backbone.patch_size.max(1);
        Some(SpatialKeypoints {
            key,
            proj,
            k,
            n_cameras: cfg.backbone.n_cameras,
            per_image: grid * grid,
            grid,
        })
    }

    /// The keypoint token of each example, `n × d_e`: `image_rows[e]` is the first row of
    /// example `e`'s camera patches in `hidden` (its `n_cameras · per_image` rows follow).
    pub fn forward(&self, g: &mut Graph<'_>, hidden: NodeId, image_rows: &[usize]) -> NodeId {
        let n = image_rows.len();
        let (p, nc, w) = (self.per_image, self.n_cameras, 2 * self.k);
        let idx: Vec<usize> = image_rows
            .iter()
            .flat_map(|&off| off..off + nc * p)
            .collect();
        let patches = g.gather_rows(hidden, &idx);
        let keys = self.key.forward(g, patches);
        let q = g.input(n * nc, w, &vec![1.0; n * nc * w]);
        let mut coords = Vec::with_capacity(n * nc * p * w);
        for _ in 0..n * nc {
            for i in 0..p {
                let (r, c) = (i / self.grid, i % self.grid);
                let x = 2.0 * (c as f32 + 0.5) / self.grid as f32 - 1.0;
                let y = 2.0 * (r as f32 + 0.5) / self.grid as f32 - 1.0;
                for _ in 0..self.k {
                    coords.push(x);
                    coords.push(y);
                }
            }
        }
        let v = g.input(n * nc * p, w, &coords);
        let segs: Vec<Segment> = (0..n * nc).map(|j| Segment::full(j, 1, j * p, p)).collect();
        let kp = g.attention(q, keys, v, self.k, &segs);
        sum_camera_projections(g, kp, &self.proj, n)
    }
}

/// Per camera, the map of its `width` read-out values (a keypoint read-out's `2k`
/// coordinates) to the expert width: `{prefix}.proj.{c}` (shared by the patch and pixel
/// keypoints and the linear pixel read-out).
pub(crate) fn camera_projections(
    bld: &mut Builder<'_>,
    prefix: &str,
    cfg: &ModelConfig,
    width: usize,
) -> Vec<Linear> {
    (0..cfg.backbone.n_cameras)
        .map(|c| {
            Linear::new(
                bld,
                &format!("{prefix}.proj.{c}"),
                width,
                cfg.expert.d_model,
                true,
            )
        })
        .collect()
}

/// The keypoint token of each of `n` examples, `n × d_e`: `kp`'s rows, `n · proj.len()` in
/// (example, camera) order, each through its camera's map, the cameras summed.
pub(crate) fn sum_camera_projections(
    g: &mut Graph<'_>,
    kp: NodeId,
    proj: &[Linear],
    n: usize,
) -> NodeId {
    let nc = proj.len();
    let mut sum = None;
    for (c, p) in proj.iter().enumerate() {
        let rows: Vec<usize> = (0..n).map(|e| e * nc + c).collect();
        let x = g.gather_rows(kp, &rows);
        let y = p.forward(g, x);
        sum = Some(match sum {
            None => y,
            Some(s) => g.add(s, y),
        });
    }
    // A validated config has at least one camera (`n_cameras` must be positive).
    sum.expect("a config with keypoints has at least one camera")
}

impl super::Readout for SpatialKeypoints {
    fn name(&self) -> &'static str {
        "keypoints"
    }

    fn token(&self, g: &mut Graph<'_>, at: &super::TokenInputs<'_>) -> Option<NodeId> {
        Some(self.forward(g, at.hidden, at.image_rows))
    }
}
