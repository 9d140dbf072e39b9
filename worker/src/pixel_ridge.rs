//! The fit of the model's fixed pixel read-out (`ModelConfig::pixel_ridge`,
//! `joyra_model::readouts::pixel_ridge`) before a stage's first step: the frames are the first batches,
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
use joyra_model::batch::Example;
use joyra_model::config::RidgeRoute;
use joyra_model::readouts::pixel_ridge::RidgeFit;
use joyra_model::vla::Vla;
use joyra_sampler::episode::Source;
use joyra_sampler::{DatasetIndex, MixtureSampler, SampleRef};

/// The shape of [`fit_if_needed`] and [`fit_keyframes_if_needed`], which the runner calls in
/// turn.
pub type FitFn = fn(
    &mut Vla,
    &MixtureSampler,
    &DatasetIndex,
    &dyn ExampleSource,
    &mut dyn FnMut(String),
) -> Result<Option<RidgeFit>, TrainError>;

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
    // As many frames as asked, or as the fit's stream has (`runner::pixel_ridge_sampler`
    // runs it for at least as many steps as the frames take).
    let stage = sampler.stage(0)?;
    let want = vla
        .config()
        .readouts
        .pixel_ridge
        .frames
        .min(stage.steps as usize * stage.batch_size);
    let mut chosen = Vec::with_capacity(want);
    for step in 0..stage.steps {
        if chosen.len() == want {
            break;
        }
        let slice = sampler.rank_slice(0, step, 0, 1)?;
        chosen.extend(slice.into_iter().take(want - chosen.len()));
    }
    let by_task = vla.config().readouts.pixel_ridge.route == RidgeRoute::Task;
    let (frames, tasks) = read_frames(
        &chosen, "frames", by_task, sampler, index, examples, progress,
    )?;
    let refs: Vec<_> = frames.iter().collect();
    Ok(vla.fit_pixel_ridge(&refs, tasks.as_deref(), progress)?)
}

/// The task of the episode a sample comes from, from the data set's index.
/// Fit and load the keyframes' read-out (`ModelConfig::keyframe_ridge`) when the model has one
/// that is not yet fitted: on the first frames of `keyframe_ridge` episodes spread evenly over
/// the stage's sources with actions (every source but web, in the sampler's order), each
/// carrying its episode's keyframes; `Ok(None)` when there is nothing to do. The episodes are
/// a function of the data set alone, so every rank fits the same bits.
pub fn fit_keyframes_if_needed(
    vla: &mut Vla,
    sampler: &MixtureSampler,
    index: &DatasetIndex,
    examples: &dyn ExampleSource,
    progress: &mut dyn FnMut(String),
) -> Result<Option<RidgeFit>, TrainError> {
    if !vla.needs_keyframe_fit() {
        return Ok(None);
    }
    let mut starts = Vec::new();
    for (i, spec) in sampler.sources().iter().enumerate() {
        match Source::from_name(&spec.name) {
            Some(Source::Web) | None => {}
            Some(source) => {
                starts.extend(index.episode_starts(source).into_iter().map(|s| SampleRef {
                    source: i as u16,
                    index: s,
                    epoch: 0,
                }))
            }
        }
    }
    let want = vla
        .config()
        .readouts
        .pixel_ridge
        .keyframes
        .min(starts.len());
    // Evenly spread: episode ⌊j · len / want⌋ for j < want.
    let chosen: Vec<SampleRef> = (0..want)
        .map(|j| starts[j * starts.len() / want.max(1)])
        .collect();
    let by_task = vla.config().readouts.pixel_ridge.route == RidgeRoute::Task;
    let (frames, tasks) = read_frames(
        &chosen,
        "first frames",
        by_task,
        sampler,
        index,
        examples,
        progress,
    )?;
    let refs: Vec<_> = frames.iter().collect();
    Ok(vla.fit_keyframe_ridge(&refs, tasks.as_deref(), progress)?)
}

/// The examples of `chosen`, in order, with a progress bar and a log line every 1,000, and,
/// routing by task, each one's task as an index ([`task_indices`]).
fn read_frames(
    chosen: &[SampleRef],
    what: &str,
    by_task: bool,
    sampler: &MixtureSampler,
    index: &DatasetIndex,
    examples: &dyn ExampleSource,
    progress: &mut dyn FnMut(String),
) -> Result<(Vec<Example>, Option<Vec<usize>>), TrainError> {
    let want = chosen.len();
    let bar = indicatif::ProgressBar::new(want as u64).with_message(format!("pixel ridge: {what}"));
    let mut frames = Vec::with_capacity(want);
    let mut task_names = Vec::new();
    for s in chosen {
        frames.push(examples.example(s)?);
        if by_task {
            task_names.push(task_of(sampler, index, s)?);
        }
        bar.inc(1);
        if frames.len() % 1000 == 0 {
            progress(format!(
                "pixel ridge: read {} of {want} {what}",
                frames.len()
            ));
        }
    }
    bar.finish_and_clear();
    let tasks = by_task.then(|| task_indices(&task_names, progress));
    Ok((frames, tasks))
}

/// Tasks as indices, in the order of their sorted names (the same at every rank).
fn task_indices(task_names: &[String], progress: &mut dyn FnMut(String)) -> Vec<usize> {
    let mut names: Vec<&String> = task_names.iter().collect();
    names.sort();
    names.dedup();
    progress(format!("pixel ridge: routing by task over {names:?}"));
    task_names
        .iter()
        .map(|t| names.binary_search(&t).unwrap_or(0))
        .collect()
}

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

// The sampler labels what the model's keyframes' read-out predicts: one layout in both.
const _: () = assert!(joyra_sampler::keyposes::KEYFRAME_DIM == joyra_model::batch::KEYFRAME_DIM);
