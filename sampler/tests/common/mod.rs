//! Helpers shared by the integration tests: small synthetic episodes.
#![allow(dead_code)]

use joyra_model::action_space::Embodiment;
use joyra_sampler::episode::{
    CameraInfo, Episode, EpisodeMeta, Frame, Image, Source, VqaPair, VECTOR_LEN,
};

/// A deterministic episode with `frames` frames and `cams` cameras of `w`×`h`.
pub fn episode(
    id: &str,
    source: Source,
    embodiment: Embodiment,
    frames: usize,
    cams: usize,
    w: u32,
    h: u32,
) -> Episode {
    let cameras: Vec<CameraInfo> = (0..cams)
        .map(|c| CameraInfo {
            name: if c == 0 {
                "head".to_string()
            } else {
                format!("wrist{c}")
            },
            width: w,
            height: h,
            fx: 100.0 + c as f64,
            fy: 101.5,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
            base_from_camera_translation: [0.1, -0.2, 1.3],
            base_from_camera_rotation_xyzw: [0.0, 0.0, 0.38268343236508984, 0.9238795325112867],
        })
        .collect();
    let seed = id
        .bytes()
        .fold(7u64, |a, b| a.wrapping_mul(31).wrapping_add(b as u64));
    let mask = embodiment.mask().to_vec();
    let frames: Vec<Frame> = (0..frames)
        .map(|k| Frame {
            timestamp_ns: 1_000_000 + k as u64 * 33_333_333,
            images: cameras
                .iter()
                .map(|c| Image {
                    camera: c.name.clone(),
                    width: w,
                    height: h,
                    rgb: (0..(w * h * 3) as usize)
                        .map(|i| (i as u64 * 7 + k as u64 * 13 + seed) as u8)
                        .collect(),
                })
                .collect(),
            state: (0..VECTOR_LEN)
                .map(|d| {
                    if mask[d] {
                        ((k * 3 + d) as f32 * 0.37 + seed as f32 * 1e-3).sin()
                    } else {
                        0.0
                    }
                })
                .collect(),
            action: (0..VECTOR_LEN)
                .map(|d| {
                    if mask[d] {
                        ((k * 5 + d) as f32 * 0.11).cos() * 0.5
                    } else {
                        0.0
                    }
                })
                .collect(),
            subtask: format!("subtask {}", k / 3),
        })
        .collect();
    let vqa = if source == Source::Web {
        vec![
            VqaPair {
                frame: 0,
                question: "what colour is the cup?".into(),
                answer: "red".into(),
            },
            VqaPair {
                frame: frames.len() - 1,
                question: "point to the cup".into(),
                answer: "<loc_0012><loc_0400>".into(),
            },
        ]
    } else {
        vec![]
    };
    Episode {
        meta: EpisodeMeta {
            episode_id: id.to_string(),
            source,
            embodiment,
            task: "cup".to_string(),
            seed,
            setting: "easy".to_string(),
            instruction: "put the cup on the plate".to_string(),
            control_hz: 30.0,
            action_mask: mask,
            cameras,
            embodiment_spec: None,
        },
        frames,
        vqa,
    }
}
