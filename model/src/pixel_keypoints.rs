//! [`PixelKeypoints`]: a spatial-softmax readout of *where* things are in each camera at the
//! resolution of the pixels (robomimic's and diffusion policy's conv features + SpatialSoftmax),
//! added to the action expert's state token when `ModelConfig::pixel_keypoints > 0`.
//!
//! Why beside [`crate::keypoints::SpatialKeypoints`]: that readout softmaxes over the
//! backbone's patch rows, an 8 × 8 grid on a 64-pixel image, so a keypoint can only move
//! between patch centres as the patches' contents change, and a hand that must close within
//! 3 cm of a grasp site works with a few pixels. `small` policies fit their own training
//! demonstrations no better than held-out ones (open-loop, right-hand error 1.4 cm median on
//! both), which is a model that cannot see precisely enough, not one that overfits.
//!
//! For camera `c` of an example, every pixel `i` gets a feature `h_i`: the `5 × 5 × 3` colour
//! neighbourhood around it (zero outside the image) through `fc1` (`75 → W`), GELU, `fc2`
//! (`W → W`), GELU: a two-layer convolution with a 5 × 5 receptive field, the same for every
//! camera. Keypoint `k` of camera `c` is `Σ_i softmax_i(β · key_c,k · h_i) · (x_i, y_i)`, the
//! pixel centres in [−1, 1], with a fixed gain `β` = [`LOGIT_GAIN`]; the `2K` values of a
//! camera go through its own linear map to the expert width, and the cameras' maps are summed.
//!
//! Written, like the patch keypoints, with the tape's segmented attention (one query row of
//! `β` per (example, camera), `K` heads of width 2, keys `key_c · h_i`, values the pixel's
//! `(x, y)` repeated per head), so there is no new backward to get wrong: it is the attention's,
//! matmul's and GELU's, each checked against finite differences
//! (`model/tests/gradcheck.rs::pixel_keypoints_match_finite_differences`). The neighbourhoods
//! are built on the host from the example's image (an input: nothing flows back into it).
//!
//! It must not see the backbone or the text, and must not know about the flow or the loss.

use crate::config::ModelConfig;
use crate::keypoints::{camera_projections, sum_camera_projections};
use crate::layers::{Builder, Graph, Linear};
use crate::params::Init;
use crate::tape::{NodeId, Segment};

/// Side of the square neighbourhood each pixel's feature is computed from.
pub const NEIGHBOURHOOD: usize = 5;

/// The keypoint logits' fixed gain. A softmax over 4,096 pixels needs logit gaps of about ten
/// before it singles a spot out; with AdamW's step of about one learning rate per weight, a
/// gain of 4 lets the keys get there in a few hundred steps instead of a few thousand. The
/// keys start small enough (see [`PixelKeypoints::new`]) that the initial logits are about
/// unit-scale, so the readout starts near the image centre and smooth.
pub const LOGIT_GAIN: f32 = 4.0;

/// The pixel keypoint readout's parameters. See the module doc.
#[derive(Debug, Clone)]
pub struct PixelKeypoints {
    /// Neighbourhood (`5 × 5 × 3`) → feature width.
    pub fc1: Linear,
    /// Feature → feature (a 1 × 1 convolution).
    pub fc2: Linear,
    /// Per camera: feature → one logit pair per keypoint, `W → 2K`.
    pub key: Vec<Linear>,
    /// Per camera: its `2K` keypoint coordinates → the expert width.
    pub proj: Vec<Linear>,
    /// Keypoints per camera.
    pub k: usize,
    /// Cameras.
    pub n_cameras: usize,
    /// Side of a camera image, pixels.
    pub side: usize,
}

impl PixelKeypoints {
    /// Register `expert.pixel_keypoints.*`; `None` when the config asks for none.
    pub fn new(bld: &mut Builder<'_>, cfg: &ModelConfig) -> Option<Self> {
        let k = cfg.pixel_keypoints;
        if k == 0 {
            return None;
        }
        let w = cfg.pixel_keypoint_width;
        let fan_in = 3 * NEIGHBOURHOOD * NEIGHBOURHOOD;
        // He initialisation for the convolution (GELU after it): the config's `init_std` is
        // sized for a transformer's 256-wide rows and would start these 75-wide features at
        // a hundredth of unit scale, where the softmax is flat and its gradient vanishes.
        let he = |n: usize| Init::Normal((2.0 / n as f32).sqrt());
        let fc1 = Linear::with_init(
            bld,
            "expert.pixel_keypoints.fc1",
            fan_in,
            w,
            true,
            he(fan_in),
        );
        let fc2 = Linear::with_init(bld, "expert.pixel_keypoints.fc2", w, w, true, he(w));
        // Unit-scale logits at the start: a logit pair sums two keys over `w` features of
        // about half unit scale, times the gain.
        let key_std = 1.0 / (LOGIT_GAIN * (w as f32).sqrt());
        let key = (0..cfg.n_cameras)
            .map(|c| {
                Linear::with_init(
                    bld,
                    &format!("expert.pixel_keypoints.key.{c}"),
                    w,
                    2 * k,
                    false,
                    Init::Normal(key_std),
                )
            })
            .collect();
        let proj = camera_projections(bld, "expert.pixel_keypoints", cfg, 2 * k);
        Some(PixelKeypoints {
            fc1,
            fc2,
            key,
            proj,
            k,
            n_cameras: cfg.n_cameras,
            side: cfg.image_size,
        })
    }

    /// The pixel keypoint token of each example, `n × d_e`: `images[e][c]` is example `e`'s
    /// camera `c`, `3 × side × side` CHW (the [`crate::batch::Example`] layout).
    pub fn forward(&self, g: &mut Graph<'_>, images: &[&[Vec<f32>]]) -> NodeId {
        let kp = self.coordinates(g, images);
        sum_camera_projections(g, kp, &self.proj, images.len())
    }

    /// The keypoints themselves, `n · n_cameras` rows in (example, camera) order of `2K`
    /// values, `(x, y)` per keypoint in [−1, 1]: what [`PixelKeypoints::forward`] projects.
    pub fn coordinates(&self, g: &mut Graph<'_>, images: &[&[Vec<f32>]]) -> NodeId {
        let n = images.len();
        let (nc, s, w2) = (self.n_cameras, self.side, 2 * self.k);
        let p = s * s;
        let r = NEIGHBOURHOOD / 2;
        let fan_in = 3 * NEIGHBOURHOOD * NEIGHBOURHOOD;
        // Every pixel's neighbourhood, rows in (example, camera, pixel) order; a missing
        // camera (fewer views than the config) is blank, like a mid-grey image.
        let patches = g.tape.input_with(n * nc * p, fan_in, |buf| {
            for (e, ims) in images.iter().enumerate() {
                for c in 0..nc {
                    let Some(im) = ims.get(c).filter(|im| im.len() == 3 * p) else {
                        continue;
                    };
                    let base = (e * nc + c) * p;
                    for y in 0..s {
                        for x in 0..s {
                            let row = &mut buf[(base + y * s + x) * fan_in..][..fan_in];
                            let mut j = 0;
                            for ch in 0..3 {
                                let plane = &im[ch * p..(ch + 1) * p];
                                for dy in 0..NEIGHBOURHOOD {
                                    for dx in 0..NEIGHBOURHOOD {
                                        let (yy, xx) = (y + dy, x + dx);
                                        row[j] = if yy >= r && xx >= r && yy - r < s && xx - r < s {
                                            plane[(yy - r) * s + (xx - r)]
                                        } else {
                                            0.0
                                        };
                                        j += 1;
                                    }
                                }
                            }
                        }
                    }
                }
            }
        });
        let h = self.fc1.forward(g, patches);
        let h = g.gelu(h);
        let h = self.fc2.forward(g, h);
        let h = g.gelu(h);
        // Each camera's keys from its own map: the camera's pixel rows of every example.
        let mut keys_by_cam = Vec::with_capacity(nc);
        for (c, key) in self.key.iter().enumerate() {
            let rows: Vec<usize> = (0..n)
                .flat_map(|e| ((e * nc + c) * p)..((e * nc + c + 1) * p))
                .collect();
            let hc = g.gather_rows(h, &rows);
            keys_by_cam.push(key.forward(g, hc));
        }
        // Rows back in (example, camera, pixel) order for the segments.
        let cat = g.concat_rows(&keys_by_cam);
        let order: Vec<usize> = (0..n)
            .flat_map(|e| (0..nc).flat_map(move |c| ((c * n + e) * p)..((c * n + e + 1) * p)))
            .collect();
        let keys = g.gather_rows(cat, &order);
        let q = g.input(n * nc, w2, &vec![LOGIT_GAIN; n * nc * w2]);
        let v = g.tape.input_with(n * nc * p, w2, |buf| {
            for (i, row) in buf.chunks_exact_mut(w2).enumerate() {
                let px = i % p;
                let (y, x) = (px / s, px % s);
                let fx = 2.0 * (x as f32 + 0.5) / s as f32 - 1.0;
                let fy = 2.0 * (y as f32 + 0.5) / s as f32 - 1.0;
                for pair in row.chunks_exact_mut(2) {
                    pair[0] = fx;
                    pair[1] = fy;
                }
            }
        });
        let segs: Vec<Segment> = (0..n * nc).map(|j| Segment::full(j, 1, j * p, p)).collect();
        // The attention scales logits by 1/√(head width) = 1/√2; the gain is in the query.
        g.attention(q, keys, v, self.k, &segs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::CpuBackend;
    use crate::params::ParamStore;
    use crate::tape::Tape;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// One camera, one keypoint, with hand-set weights: feature 0 is the red value of the
    /// neighbourhood entry at offset (`dy`, `dx`) from the pixel, and the keypoint's logits
    /// respond to it alone, steeply. The keypoint then sits on the pixels whose neighbour at
    /// that offset is the bright spot.
    fn keypoint_of(image: &[f32], side: usize, dy: isize, dx: isize) -> (f32, f32) {
        let mut cfg = ModelConfig::tiny();
        cfg.image_size = side;
        cfg.n_cameras = 1;
        cfg.pixel_keypoints = 1;
        cfg.pixel_keypoint_width = 2;
        let mut store = ParamStore::new();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let pk = {
            let mut bld = Builder {
                store: &mut store,
                rng: &mut rng,
                std: 0.02,
            };
            PixelKeypoints::new(&mut bld, &cfg).expect("configured")
        };
        let r = (NEIGHBOURHOOD / 2) as isize;
        let entry = ((dy + r) * NEIGHBOURHOOD as isize + (dx + r)) as usize;
        let set = |store: &mut ParamStore, name: &str, f: &dyn Fn(usize) -> f32| {
            let id = store.id(name).expect("registered");
            let range = store.view(id).range();
            for (i, w) in store.flat_mut()[range].iter_mut().enumerate() {
                *w = f(i);
            }
        };
        // fc1 is [75, 2], row-major: input `entry` (red channel) → feature 0.
        set(&mut store, "expert.pixel_keypoints.fc1.w", &|i| {
            if i == entry * 2 {
                1.0
            } else {
                0.0
            }
        });
        set(&mut store, "expert.pixel_keypoints.fc2.w", &|i| {
            if i == 0 {
                1.0
            } else {
                0.0
            }
        });
        // key.0 is [2, 2]: feature 0 → both logits of the one keypoint.
        set(&mut store, "expert.pixel_keypoints.key.0.w", &|i| {
            if i < 2 {
                10.0
            } else {
                0.0
            }
        });
        let mut tape = Tape::new(Box::new(CpuBackend::default()));
        let mut g = Graph {
            tape: &mut tape,
            store: &store,
        };
        let ims = vec![image.to_vec()];
        let kp = pk.coordinates(&mut g, &[ims.as_slice()]);
        let v = g.tape.value(g.store.flat(), kp);
        (v[0], v[1])
    }

    /// A dark image with a bright 2 × 2 spot whose top-left pixel is (`y`, `x`).
    fn spot(side: usize, y: usize, x: usize) -> Vec<f32> {
        let mut im = vec![-0.5; 3 * side * side];
        for ch in 0..3 {
            for yy in y..y + 2 {
                for xx in x..x + 2 {
                    im[ch * side * side + yy * side + xx] = 0.9;
                }
            }
        }
        im
    }

    /// Pixel centre `i` (of `side`) in [−1, 1].
    fn coord(i: f32, side: usize) -> f32 {
        2.0 * (i + 0.5) / side as f32 - 1.0
    }

    #[test]
    fn the_keypoint_lands_on_the_spot_to_the_pixel() {
        let side = 16;
        // Spots one pixel apart inside one 8-pixel patch, and one near the far corner.
        for (y, x) in [(1, 1), (1, 2), (2, 1), (5, 5), (12, 9)] {
            let (kx, ky) = keypoint_of(&spot(side, y, x), side, 0, 0);
            // The spot covers pixels y, y+1 and x, x+1: its centre is half a pixel in.
            let (ex, ey) = (coord(x as f32 + 0.5, side), coord(y as f32 + 0.5, side));
            assert!(
                (kx - ex).abs() < 0.01 && (ky - ey).abs() < 0.01,
                "spot at ({y}, {x}): keypoint ({kx}, {ky}), want ({ex}, {ey})"
            );
        }
    }

    #[test]
    fn the_neighbourhood_is_read_the_right_way_round() {
        let side = 16;
        // Pixels whose neighbour one to the right and two down is bright lie one to the
        // left and two up of the spot.
        let (kx, ky) = keypoint_of(&spot(side, 6, 6), side, 2, 1);
        let (ex, ey) = (coord(6.5 - 1.0, side), coord(6.5 - 2.0, side));
        assert!(
            (kx - ex).abs() < 0.01 && (ky - ey).abs() < 0.01,
            "keypoint ({kx}, {ky}), want ({ex}, {ey})"
        );
    }
}
