//! The fit of the model's fixed pixel read-out (`ModelConfig::pixel_ridge`,
//! `joyra_model::pixel_ridge`) before a stage's first step: the frames are the first batches,
//! in order (steps 0, 1, … at world size 1), of the stage's mixture on a stream of its own
//! (`runner::pixel_ridge_sampler`: another seed, so not the frames the stage trains on, and
//! the expert learns from the read-out's out-of-sample answers, as it gets them at run time),
//! so every rank of every world size fits on the same frames and gets the same bits; the fit
//! is the model crate's. Each rank fits for itself rather than receive the weights from rank 0: the fit is
//! a function of the data alone, and this way no rank waits on another before its first step.
//!
//! It must not train: the read-out's weights are written once, and only into a model that
//! does not already carry a fit (a resumed stage, a later stage and a fine-tuned checkpoint
//! keep theirs).

use crate::rank::ExampleSource;
use crate::train::TrainError;
use joyra_model::config::RidgeRoute;
use joyra_model::pixel_ridge::RidgeFit;
use joyra_model::vla::Vla;
use joyra_sampler::episode::Source;
use joyra_sampler::{DatasetIndex, MixtureSampler, SampleRef};

/// Fit and load the read-out when the model has one that is not yet fitted; `Ok(None)` when
/// there is nothing to do. `progress` hears a line per phase (the caller logs it to the
/// coordinator, which takes it as a sign of life: the fit of 12,000 frames takes minutes).
pub fn fit_if_needed(
    vla: &mut Vla,
    sampler: &MixtureSampler,
    index: &DatasetIndex,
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
    let by_task = vla.config().pixel_ridge_route == RidgeRoute::Task;
    let mut task_names = Vec::new();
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
            if by_task {
                task_names.push(task_of(sampler, index, &s)?);
            }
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
    // Tasks as indices, in the order of their sorted names (the same at every rank).
    let tasks = by_task.then(|| {
        let mut names: Vec<&String> = task_names.iter().collect();
        names.sort();
        names.dedup();
        progress(format!("pixel ridge: routing by task over {names:?}"));
        task_names
            .iter()
            .map(|t| names.binary_search(&t).unwrap_or(0))
            .collect::<Vec<usize>>()
    });
    Ok(vla.fit_pixel_ridge(&refs, tasks.as_deref(), progress)?)
}

/// The task of the episode a sample comes from, from the data set's index.
fn task_of(
    sampler: &MixtureSampler,
    index: &DatasetIndex,
    s: &SampleRef,
) -> Result<String, TrainError> {
    let bad = |what: String| TrainError::Example { sample: *s, what };
    let name = &sampler
        .sources()
        .get(s.source as usize)
        .ok_or_else(|| bad(format!("no source #{}", s.source)))?
        .name;
    let source = Source::from_name(name).ok_or_else(|| bad(format!("unknown source {name:?}")))?;
    let loc = index
        .locate(source, s.index)
        .map_err(|e| bad(e.to_string()))?;
    index
        .files
        .get(loc.file)
        .and_then(|f| f.episodes.get(loc.episode))
        .map(|e| e.task.clone())
        .ok_or_else(|| bad(format!("{name} sample {} is not in the index", s.index)))
}
