//! The keypose prior (`ModelConfig::keypose_prior_m_per_step`): the action chunk a straight
//! glide of each hand toward its next keypose would be, at a fixed speed, in the expert's own
//! normalised units. With it the flow models the chunk *less* this prior (training subtracts
//! it from the target, `Vla::infer` adds it back), so what the expert has to get right near a
//! grasp is a residual close to zero, not an offset it must copy from its keypose input to
//! the millimetre (with the keypose oracle the hand still stopped 1–3 cm off the
//! cup's handle, outside the 3 cm capture radius).
//!
//! The arms' xyz carry a prior, and with `ModelConfig::keypose_prior_rad_per_step` their
//! rotations too (a turn toward the keypose's axis-angle at a fixed rate, component-wise as
//! the relative actions are); grippers and hands are 0. The prior is a
//! fixed function of the keypose and the statistics, no parameters, so it has no backward.
//! It must not read anything a policy does not have at run time: the keypose it is given is
//! the label in training and the read-out's (or the oracle's) at inference.

use crate::action_space::{Embodiment, ACTION_DIM};
use crate::batch::{KEYPOSE_DIM, KEYPOSE_UNIT_M};
use crate::config::ModelConfig;
use crate::normalize::{DimStats, NormError, NormStats};

/// How fast the prior's glide goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PriorSpeed {
    /// Metres per tick (`ModelConfig::keypose_prior_m_per_step`).
    pub m_per_step: f32,
    /// Radians per tick (`ModelConfig::keypose_prior_rad_per_step`); `None`: no rotations.
    pub rad_per_step: Option<f32>,
}

impl PriorSpeed {
    /// The config's prior; `None` without one.
    pub fn of(cfg: &ModelConfig) -> Option<PriorSpeed> {
        cfg.readouts.action_prior.m_per_step.map(|m| PriorSpeed {
            m_per_step: m,
            rad_per_step: cfg.readouts.action_prior.rad_per_step,
        })
    }
}

/// Where each arm's xyz sits in the unified action vector (left, right), in the order of
/// `Example::keypose`.
const ARM_XYZ: [usize; 2] = [0, 6];

/// The prior chunk, `horizon × ACTION_DIM` normalised values: row `k` moves each arm whose
/// keypose is labelled (`keypose_mask` > 0, and the embodiment realises the dimension) from
/// the hand toward its keypose (`keypose`, `Example::keypose` units: offsets of 10 cm) by
/// `step_m · (k + 1)` metres, stopping there, scaled as row `k` of a chunk is (the per-step
/// statistics where there are some, else the pooled action ones; a degenerate dimension
/// gets 0). An empty keypose gives all zeros. With `speed.rad_per_step`, a labelled arm's
/// rotation turns the same way toward `key_rotation` (6 values, each arm's axis-angle offset in
/// radians, `Example::keypose_rotation`) by `rad_per_step · (k + 1)`; an empty
/// `key_rotation` leaves the rotations at 0.
///
/// Errors: the embodiment has no statistics or its tables are the wrong length; a keypose
/// that is neither empty nor [`KEYPOSE_DIM`] values with a mask of the same length; a step
/// that is not finite and positive.
pub fn keypose_prior(
    stats: &NormStats,
    embodiment: Embodiment,
    keypose: &[f32],
    keypose_mask: &[f32],
    key_rotation: &[f32],
    horizon: usize,
    speed: PriorSpeed,
) -> Result<Vec<f32>, NormError> {
    let mut out = vec![0.0f32; horizon * ACTION_DIM];
    let step_m = speed.m_per_step;
    if !(step_m.is_finite() && step_m > 0.0) {
        return Err(NormError::Prior(format!(
            "step {step_m} m: must be finite and > 0"
        )));
    }
    let rotations = match speed.rad_per_step {
        Some(rate) if !(rate.is_finite() && rate > 0.0) => {
            return Err(NormError::Prior(format!(
                "rate {rate} rad: must be finite and > 0"
            )))
        }
        Some(rate) if !key_rotation.is_empty() => {
            if key_rotation.len() != KEYPOSE_DIM || key_rotation.iter().any(|v| !v.is_finite()) {
                return Err(NormError::Prior(format!(
                    "a keypose rotation of {} values, expected {KEYPOSE_DIM}, all finite",
                    key_rotation.len()
                )));
            }
            Some(rate)
        }
        _ => None,
    };
    if keypose.is_empty() {
        return Ok(out);
    }
    if keypose.len() != KEYPOSE_DIM || keypose_mask.len() != KEYPOSE_DIM {
        return Err(NormError::Prior(format!(
            "a keypose of {} values with a mask of {}, expected {KEYPOSE_DIM} each",
            keypose.len(),
            keypose_mask.len()
        )));
    }
    if let Some(i) = keypose.iter().position(|v| !v.is_finite()) {
        return Err(NormError::Prior(format!(
            "keypose value {i} is {}",
            keypose[i]
        )));
    }
    let es = stats
        .embodiments
        .get(&embodiment)
        .ok_or(NormError::MissingEmbodiment(embodiment))?;
    if es.action.len() != ACTION_DIM || es.action_steps.iter().any(|s| s.len() != ACTION_DIM) {
        return Err(NormError::StatsLength {
            embodiment,
            quantity: "action",
            got: es.action.len(),
        });
    }
    let realised = embodiment.mask();
    for (arm, &at) in ARM_XYZ.iter().enumerate() {
        let labelled = (0..3).all(|j| keypose_mask[3 * arm + j] > 0.0 && realised[at + j]);
        if !labelled {
            continue;
        }
        let p: [f32; 3] = std::array::from_fn(|j| KEYPOSE_UNIT_M * keypose[3 * arm + j]);
        glide(es, &mut out, horizon, at, p, step_m);
        if let Some(rate) = rotations {
            if (0..3).all(|j| realised[at + 3 + j]) {
                let r: [f32; 3] = std::array::from_fn(|j| key_rotation[3 * arm + j]);
                glide(es, &mut out, horizon, at + 3, r, rate);
            }
        }
    }
    Ok(out)
}

/// Rows `0..horizon` of dimensions `at..at + 3`: `offset` reached at `step` per row, then
/// held, each row scaled by its statistics (per step where the table has them, a longer
/// chunk keeping the last; else pooled).
fn glide(
    es: &crate::normalize::EmbodimentStats,
    out: &mut [f32],
    horizon: usize,
    at: usize,
    offset: [f32; 3],
    step: f32,
) {
    let dist = offset.iter().map(|v| v * v).sum::<f32>().sqrt();
    if dist == 0.0 {
        return;
    }
    for k in 0..horizon {
        let frac = (step * (k + 1) as f32 / dist).min(1.0);
        let table: &[DimStats] = es
            .action_steps
            .get(k)
            .or(es.action_steps.last())
            .map(|s| s.as_slice())
            .unwrap_or(&es.action);
        for (j, oj) in offset.iter().enumerate() {
            let d = at + j;
            out[k * ACTION_DIM + d] = scale(&table[d]) * oj * frac;
        }
    }
}

/// What [`DimStats::normalize`] multiplies a difference by (0 for a degenerate dimension).
fn scale(s: &DimStats) -> f32 {
    if s.is_degenerate() {
        0.0
    } else {
        2.0 / (s.q99 - s.q01)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::normalize::EmbodimentStats;

    fn stats(range: f32) -> NormStats {
        let d = DimStats {
            q01: -range / 2.0,
            q99: range / 2.0,
            mean: 0.0,
            std: range / 4.0,
        };
        // Step k's range grows with k, as a relative chunk's does.
        let action_steps = (0..4)
            .map(|k| {
                let r = range * (k + 1) as f32;
                vec![
                    DimStats {
                        q01: -r / 2.0,
                        q99: r / 2.0,
                        mean: 0.0,
                        std: r / 4.0
                    };
                    ACTION_DIM
                ]
            })
            .collect();
        let es = EmbodimentStats {
            action: vec![d; ACTION_DIM],
            action_steps,
            ..EmbodimentStats::default()
        };
        let mut s = NormStats::default();
        s.embodiments.insert(Embodiment::G1Gripper, es);
        s.relative_actions = true;
        s
    }

    fn speed(m: f32) -> PriorSpeed {
        PriorSpeed {
            m_per_step: m,
            rad_per_step: None,
        }
    }

    #[test]
    fn the_prior_turns_toward_the_keyposes_rotation_at_its_rate() {
        let st = stats(0.1);
        let kp = [0.0, 0.0, 0.0, 0.0, 0.0, 0.2];
        let mask = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0];
        // The right hand turns 0.3 rad about z (and the left, unlabelled, would turn too).
        let rot = [0.5, 0.0, 0.0, 0.0, 0.0, 0.3];
        let sp = PriorSpeed {
            m_per_step: 0.01,
            rad_per_step: Some(0.1),
        };
        let p = keypose_prior(&st, Embodiment::G1Gripper, &kp, &mask, &rot, 5, sp).unwrap();
        for k in 0..5 {
            let r = 0.1 * (k.min(3) + 1) as f32 / 2.0;
            let turned = p[k * ACTION_DIM + 11] * r;
            let want = (0.1 * (k + 1) as f32).min(0.3);
            assert!(
                (turned - want).abs() < 1e-6,
                "row {k}: {turned}, want {want}"
            );
            let moved = p[k * ACTION_DIM + 8] * r;
            assert!((moved - (0.01 * (k + 1) as f32).min(0.02)).abs() < 1e-6);
            for d in [0, 1, 2, 3, 4, 5, 9, 10] {
                assert_eq!(p[k * ACTION_DIM + d], 0.0, "row {k} dim {d}");
            }
        }
        // Without a rate the rotation is ignored; a rotation of the wrong length is refused.
        let q =
            keypose_prior(&st, Embodiment::G1Gripper, &kp, &mask, &rot, 5, speed(0.01)).unwrap();
        assert!((0..5).all(|k| q[k * ACTION_DIM + 11] == 0.0));
        let e =
            keypose_prior(&st, Embodiment::G1Gripper, &kp, &mask, &rot[..4], 5, sp).unwrap_err();
        assert!(e.to_string().contains("4 values"), "{e}");
    }

    #[test]
    fn the_prior_glides_to_the_keypose_and_stops_there_in_each_steps_units() {
        let st = stats(0.1);
        // Right arm 3 cm along x (0.3 units of 10 cm); left arm unlabelled.
        let kp = [0.5, 0.5, 0.5, 0.3, 0.0, 0.0];
        let mask = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0];
        let p = keypose_prior(
            &st,
            Embodiment::G1Gripper,
            &kp,
            &mask,
            &[],
            6,
            speed(0.0125),
        )
        .unwrap();
        assert_eq!(p.len(), 6 * ACTION_DIM);
        let metres: Vec<f32> = (0..6)
            .map(|k| {
                // Undo step k's scale (steps past the table keep the last one's).
                let r = 0.1 * (k.min(3) + 1) as f32;
                p[k * ACTION_DIM + 6] * r / 2.0
            })
            .collect();
        let want = [0.0125, 0.025, 0.03, 0.03, 0.03, 0.03];
        for (k, (&got, &w)) in metres.iter().zip(&want).enumerate() {
            assert!((got - w).abs() < 1e-6, "row {k}: {got} m, want {w}");
        }
        // Only the right arm's x moves: the left arm is unlabelled, y and z are 0 here.
        for (i, &v) in p.iter().enumerate() {
            if i % ACTION_DIM != 6 {
                assert_eq!(v, 0.0, "element {i}");
            }
        }
    }

    #[test]
    fn the_prior_refuses_a_bad_keypose_and_is_zero_without_one() {
        let st = stats(0.1);
        let p = keypose_prior(&st, Embodiment::G1Gripper, &[], &[], &[], 3, speed(0.01)).unwrap();
        assert!(p.iter().all(|&v| v == 0.0) && p.len() == 3 * ACTION_DIM);
        let e = keypose_prior(
            &st,
            Embodiment::G1Gripper,
            &[0.0; 5],
            &[1.0; 5],
            &[],
            3,
            speed(0.01),
        )
        .unwrap_err();
        assert!(e.to_string().contains("5 values"), "{e}");
        let e = keypose_prior(
            &st,
            Embodiment::G1Gripper,
            &[0.0; 6],
            &[1.0; 6],
            &[],
            3,
            speed(0.0),
        )
        .unwrap_err();
        assert!(e.to_string().contains("step 0"), "{e}");
        let e = keypose_prior(
            &st,
            Embodiment::HumanHand,
            &[0.0; 6],
            &[1.0; 6],
            &[],
            3,
            speed(0.01),
        )
        .unwrap_err();
        assert!(e.to_string().contains("human_hand"), "{e}");
    }
}
