//! The fit of the model's fixed pixel read-out (`ModelConfig::pixel_ridge`,
//! `joyra_model::pixel_ridge`) before a stage's first step: the frames are the stage's own
//! first batches, in order (steps 0, 1, … of its sampler at world size 1), so every rank of
//! every world size fits on the same frames and gets the same bits; the fit is the model
//! crate's. Each rank fits for itself rather than receive the weights from rank 0: the fit is
//! a function of the data alone, and this way no rank waits on another before its first step.
//!
//! It must not train: the read-out's weights are written once, and only into a model that
//! does not already carry a fit (a resumed stage, a later stage and a fine-tuned checkpoint
//! keep theirs).

use crate::rank::ExampleSource;
use crate::train::TrainError;
use joyra_model::pixel_ridge::RidgeFit;
use joyra_model::vla::Vla;
use joyra_sampler::MixtureSampler;

/// Fit and load the read-out when the model has one that is not yet fitted; `Ok(None)` when
/// there is nothing to do. `progress` hears a line per phase (the caller logs it to the
/// coordinator, which takes it as a sign of life: the fit of 12,000 frames takes minutes).
pub fn fit_if_needed(
    vla: &mut Vla,
    sampler: &MixtureSampler,
    examples: &dyn ExampleSource,
    progress: &mut dyn FnMut(String),
) -> Result<Option<RidgeFit>, TrainError> {
    if !vla.needs_pixel_ridge_fit() {
        return Ok(None);
    }
    // As many frames as asked, or as the stage has.
    let stage = sampler.stage(0)?;
    let want = vla
        .config()
        .pixel_ridge
        .min(stage.steps as usize * stage.batch_size);
    let mut frames = Vec::with_capacity(want);
    let bar = indicatif::ProgressBar::new(want as u64).with_message("pixel ridge: frames");
    for step in 0..stage.steps {
        if frames.len() == want {
            break;
        }
        for s in sampler.rank_slice(0, step, 0, 1)? {
            if frames.len() == want {
                break;
            }
            frames.push(examples.example(&s)?);
            bar.inc(1);
            if frames.len() % 2000 == 0 {
                progress(format!(
                    "pixel ridge: read {} of {want} frames",
                    frames.len()
                ));
            }
        }
    }
    bar.finish_and_clear();
    let refs: Vec<_> = frames.iter().collect();
    Ok(vla.fit_pixel_ridge(&refs, progress)?)
}
