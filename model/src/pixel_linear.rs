//! [`PixelLinear`]: a linear read-out of each camera's raw pixels, added to the action
//! expert's state token when `ModelConfig::pixel_linear > 0`.
//!
//! Why: at an episode's first frame of an Easy scene the task's object lies within a few
//! centimetres of its average place, a shift of one or two pixels in a 64-pixel camera. A
//! ridge regression from the raw pixels of that frame to the next grasp pose places it within
//! half a centimetre on held-out scenes (`sampler/examples/first_frame_ridge.rs`, recipe 15 in
//! `docs/recipe.md`), while the backbone's patches, the patch and pixel keypoints and the
//! expert's attention, trained by SGD, do no better than the task's average scene. For small
//! shifts the image is linear in the shift (its first-order Taylor term), so a linear map of
//! the pixels is the read-out that can find them, and SGD on a linear map has no saddle to
//! cross.
//!
//! Camera `c` of an example, its `3 · side²` values as the example holds them (CHW), goes
//! through its own linear map to `D` features (`map.c`, `3 · side² → D`, initialised at
//! `1/√fan-in` so the features start at about unit scale), then through its own map to the
//! expert width (`proj.c`, `D → d_e`); the cameras are summed. A missing camera (fewer views
//! than the config) is blank. Only matmuls and adds: no new backward
//! (`model/tests/gradcheck.rs::pixel_linear_matches_finite_differences`).
//!
//! It must not see the backbone or the text, and must not know about the flow or the loss.

use crate::config::ModelConfig;
use crate::keypoints::camera_projections;
use crate::layers::{Builder, Graph, Linear};
use crate::params::Init;
use crate::tape::NodeId;

/// The linear pixel read-out's parameters. See the module doc.
#[derive(Debug, Clone)]
pub struct PixelLinear {
    /// Per camera: its pixels → `D` features.
    pub map: Vec<Linear>,
    /// Per camera: its `D` features → the expert width.
    pub proj: Vec<Linear>,
    /// Cameras.
    pub n_cameras: usize,
    /// Side of a camera image, pixels.
    pub side: usize,
}

impl PixelLinear {
    /// Register `expert.pixel_linear.*`; `None` when the config asks for none.
    pub fn new(bld: &mut Builder<'_>, cfg: &ModelConfig) -> Option<Self> {
        let width = cfg.pixel_linear;
        if width == 0 {
            return None;
        }
        let fan_in = 3 * cfg.image_size * cfg.image_size;
        let map = (0..cfg.n_cameras)
            .map(|c| {
                Linear::with_init(
                    bld,
                    &format!("expert.pixel_linear.map.{c}"),
                    fan_in,
                    width,
                    true,
                    Init::Normal(1.0 / (fan_in as f32).sqrt()),
                )
            })
            .collect();
        let proj = camera_projections(bld, "expert.pixel_linear", cfg, width);
        Some(PixelLinear {
            map,
            proj,
            n_cameras: cfg.n_cameras,
            side: cfg.image_size,
        })
    }

    /// The token of each example, `n × d_e`: `images[e][c]` is example `e`'s camera `c`,
    /// `3 × side × side` CHW (the [`crate::batch::Example`] layout).
    pub fn forward(&self, g: &mut Graph<'_>, images: &[&[Vec<f32>]]) -> NodeId {
        let n = images.len();
        let fan_in = 3 * self.side * self.side;
        let mut sum = None;
        for (c, (map, proj)) in self.map.iter().zip(&self.proj).enumerate() {
            let x = g.tape.input_with(n, fan_in, |buf| {
                for (e, ims) in images.iter().enumerate() {
                    if let Some(im) = ims.get(c).filter(|im| im.len() == fan_in) {
                        buf[e * fan_in..(e + 1) * fan_in].copy_from_slice(im);
                    }
                }
            });
            let h = map.forward(g, x);
            let y = proj.forward(g, h);
            sum = Some(match sum {
                None => y,
                Some(s) => g.add(s, y),
            });
        }
        // A validated config has at least one camera (`n_cameras` must be positive).
        sum.expect("a config with a pixel read-out has at least one camera")
    }
}
