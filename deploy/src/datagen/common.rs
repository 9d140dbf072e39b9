//! Pieces every source shares: camera records, rendering every camera of a tick, episode ids,
//! timestamps, PNG files and the progress bar.
//!
//! It must not decide what a source adds (noise, retargeting, questions): the source modules do.

use std::path::Path;

use indicatif::{ProgressBar, ProgressStyle};
use joyra_sampler::episode::{CameraInfo, Image, Source};

use super::rollout::{Setting, Tick};
use super::DatagenError;
use crate::sim::embodiment::{MAX_IMAGE_SIZE, MIN_IMAGE_SIZE};
use crate::sim::render::Renderer;
use crate::sim::scene::Camera;
use crate::sim::CONTROL_HZ;
use nalgebra::Isometry3;

/// Checks an image side against what the robot's cameras support.
pub fn check_image_size(px: u32) -> Result<(), DatagenError> {
    if (MIN_IMAGE_SIZE..=MAX_IMAGE_SIZE).contains(&px) {
        Ok(())
    } else {
        Err(DatagenError::BadOption {
            option: "--size",
            reason: format!("{px} px is outside {MIN_IMAGE_SIZE}..={MAX_IMAGE_SIZE}"),
        })
    }
}

/// The episode record of a camera, with its pose `base_from_camera` (the truth, or a
/// perturbed calibration).
pub fn camera_info(camera: &Camera, base_from_camera: &Isometry3<f64>) -> CameraInfo {
    let q = base_from_camera.rotation;
    let t = base_from_camera.translation.vector;
    CameraInfo {
        name: camera.name.clone(),
        width: camera.width,
        height: camera.height,
        fx: camera.fx,
        fy: camera.fy,
        cx: camera.cx,
        cy: camera.cy,
        base_from_camera_translation: [t.x, t.y, t.z],
        base_from_camera_rotation_xyzw: [q.i, q.j, q.k, q.w],
    }
}

/// Renders every camera of `tick`.
pub fn render_tick(renderer: &mut Renderer, tick: &Tick) -> Vec<Image> {
    tick.cameras
        .iter()
        .map(|cam| {
            let mut rgb = Vec::new();
            renderer.render_into(&tick.scene, cam, &mut rgb);
            Image {
                camera: cam.name.clone(),
                width: cam.width,
                height: cam.height,
                rgb,
            }
        })
        .collect()
}

/// Nanoseconds since the episode start of frame `k` at the control rate.
pub fn timestamp_ns(k: usize) -> u64 {
    (k as f64 * 1e9 / CONTROL_HZ).round() as u64
}

/// `<source>-<embodiment>-<task>-<setting>-<seed>`, safe as an MCAP topic part.
pub fn episode_id(
    source: Source,
    embodiment: &str,
    task: &str,
    setting: Setting,
    seed: u64,
) -> String {
    format!(
        "{}-{}-{}-{}-{:06}",
        source.name(),
        embodiment,
        task,
        setting.name(),
        seed
    )
}

/// A progress bar on stderr (hidden when `visible` is false).
pub fn progress_bar(total: u64, visible: bool, what: &str) -> ProgressBar {
    if !visible {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(total);
    let style = ProgressStyle::with_template(
        "{prefix:>6} [{bar:30}] {pos}/{len} episodes {per_sec} eta {eta}",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar())
    .progress_chars("=> ");
    bar.set_style(style);
    bar.set_prefix(what.to_string());
    bar
}

/// Writes an RGB8 image as a PNG file.
pub fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), DatagenError> {
    let file = std::fs::File::create(path).map_err(|source| DatagenError::Output {
        path: path.to_path_buf(),
        source,
    })?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let png_err = |e: png::EncodingError| DatagenError::Png {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let mut w = enc.write_header().map_err(png_err)?;
    w.write_image_data(rgb).map_err(png_err)?;
    w.finish().map_err(png_err)
}

/// Closes a per-file writer that may never have been opened: finishes `writer` (true), or,
/// when nothing was written, removes a stale `path` of an earlier run (false). Files are
/// created with their first episode, so that an empty one never reaches the dataset index.
pub fn finish_or_remove(
    writer: Option<joyra_sampler::mcap_io::EpisodeWriter>,
    path: &Path,
) -> Result<bool, DatagenError> {
    match writer {
        Some(w) => {
            w.finish()?;
            Ok(true)
        }
        None => {
            if path.exists() {
                std::fs::remove_file(path).map_err(|source| DatagenError::Output {
                    path: path.to_path_buf(),
                    source,
                })?;
            }
            Ok(false)
        }
    }
}
