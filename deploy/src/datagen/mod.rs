//! `joyra data generate`: the four data sources of the paper, produced in the simulated world
//! and written as MCAP through the sampler's [`joyra_sampler::mcap_io::EpisodeWriter`].
//!
//! | source  | module    | what an episode is |
//! |---------|-----------|--------------------|
//! | `sim`   | [`sim`]   | a scripted-expert demo of the G1 (gripper and dexterous) and the single-arm robot, every camera rendered every frame |
//! | `real`  | [`real`]  | a G1 demo with what hardware adds: sensor noise, action latency, calibration error, hesitation and corrections |
//! | `human` | [`human`] | the floating human hand from a head-height egocentric camera, retargeted to the G1 layout |
//! | `web`   | [`web`]   | a few rendered views of a demo with question/answer text (captions, colours, counts, points, boxes, trajectories, next subtask) |
//!
//! Every source goes through [`rollout`], the one seam to the world's tasks and experts. Files
//! are `DIR/<source>_<task>_<setting>.mcap`, one per task and setting; episode `i` of a task
//! uses scene seed `seed + i`, so `joyra sim render --seed` shows the same scene, and the
//! same options give the same bytes.
//!
//! This module must not define the episode schema or its encoding (the sampler owns both) and
//! must not change the world's rules; it only drives them and records what happens.

pub mod common;
pub mod human;
pub mod real;
pub mod rollout;
pub mod sim;
pub mod web;

use std::path::{Path, PathBuf};
use std::time::Instant;

use joyra_sampler::episode::{Episode, Source};
use joyra_sampler::mcap_io::{EpisodeWriter, McapIoError};

pub use rollout::{Setting, Task, TASKS};

/// Why generation failed; each variant names what and where.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatagenError {
    /// A task name that the world does not know.
    #[error("unknown task {name:?}; known tasks: {known}")]
    UnknownTask {
        /// What was asked for.
        name: String,
        /// The known names, comma-separated.
        known: String,
    },
    /// A source name that is not one of web, human, sim, real.
    #[error("unknown source {name:?}; known sources: web, human, sim, real")]
    UnknownSource {
        /// What was asked for.
        name: String,
    },
    /// A setting that is not easy, hard or both.
    #[error(
        "unknown setting {name:?}; known settings: easy, hard (and `both` for data generation)"
    )]
    UnknownSetting {
        /// What was asked for.
        name: String,
    },
    /// An option out of its range.
    #[error("bad option {option}: {reason}")]
    BadOption {
        /// The option.
        option: &'static str,
        /// Why.
        reason: String,
    },
    /// The output directory or file could not be created or written.
    #[error("cannot write {path}")]
    Output {
        /// The path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The episode writer refused an episode or failed to write.
    #[error(transparent)]
    Mcap(#[from] McapIoError),
    /// The world could not build the task or the robot could not follow the expert.
    #[error("task {task} ({setting}), seed {seed}: {reason}")]
    World {
        /// Task name.
        task: String,
        /// `easy` or `hard`.
        setting: &'static str,
        /// Scene seed.
        seed: u64,
        /// What went wrong.
        reason: String,
    },
    /// A PNG could not be encoded.
    #[error("cannot encode PNG {path}: {reason}")]
    Png {
        /// The file.
        path: PathBuf,
        /// The encoder's message.
        reason: String,
    },
}

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateOptions {
    /// The data source.
    pub source: Source,
    /// Output directory (created if missing).
    pub out_dir: PathBuf,
    /// Task names; empty means every task.
    pub tasks: Vec<String>,
    /// Episodes per task and setting.
    pub episodes: usize,
    /// Base seed: episode `i` uses scene seed `seed + i`.
    pub seed: u64,
    /// Settings to generate.
    pub settings: Vec<Setting>,
    /// Square image side of every camera, pixels (8..=224).
    pub image_size: u32,
    /// Whether to render wrist cameras too (sim and real G1).
    pub wrist_cameras: bool,
    /// The sim source's embodiments to generate; empty means all of [`sim::EMBODIMENTS`]
    /// (e.g. only the G1 gripper for a target-robot post-training set).
    pub embodiments: Vec<joyra_model::action_space::Embodiment>,
    /// DART noise of the sim source's expert (metres; 0 = clean demonstrations): see
    /// [`crate::sim::expert::ExpertOptions::dart_noise_m`].
    pub dart_noise_m: f64,
    /// Show an indicatif progress bar on stderr.
    pub progress: bool,
}

impl GenerateOptions {
    /// Defaults: every task, 1 episode, seed 0, Easy and Hard, 64×64 head camera, progress on.
    pub fn new(source: Source, out_dir: PathBuf) -> Self {
        GenerateOptions {
            source,
            out_dir,
            tasks: Vec::new(),
            episodes: 1,
            seed: 0,
            settings: vec![Setting::Easy, Setting::Hard],
            image_size: 64,
            wrist_cameras: false,
            embodiments: Vec::new(),
            dart_noise_m: 0.0,
            progress: true,
        }
    }

    /// Sets episodes per task and setting.
    pub fn episodes(mut self, n: usize) -> Self {
        self.episodes = n;
        self
    }

    /// Every task.
    pub fn tasks_all(mut self) -> Self {
        self.tasks.clear();
        self
    }

    /// These tasks.
    pub fn tasks(mut self, tasks: &[&str]) -> Self {
        self.tasks = tasks.iter().map(|s| s.to_string()).collect();
        self
    }

    /// Sets the base seed.
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Sets the settings.
    pub fn settings(mut self, settings: &[Setting]) -> Self {
        self.settings = settings.to_vec();
        self
    }

    /// Shows or hides the progress bar.
    pub fn progress(mut self, on: bool) -> Self {
        self.progress = on;
        self
    }

    /// Sets the image side.
    pub fn image_size(mut self, px: u32) -> Self {
        self.image_size = px;
        self
    }

    /// The task names to generate, validated.
    pub fn resolved_tasks(&self) -> Result<Vec<&'static str>, DatagenError> {
        if self.tasks.is_empty() {
            return Ok(TASKS.to_vec());
        }
        self.tasks.iter().map(|t| rollout::task_name(t)).collect()
    }
}

/// What a generation run produced.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateReport {
    /// The source.
    pub source: Source,
    /// Episodes written.
    pub episodes: usize,
    /// Frames written, over all episodes.
    pub frames: usize,
    /// VQA pairs written.
    pub vqa_pairs: usize,
    /// The files written.
    pub files: Vec<PathBuf>,
    /// Seeds whose expert did not succeed (task, setting, seed); their episodes are still
    /// written (a failed demo is data too) and flagged here, as RoboTwin records them. With
    /// DART noise on they are not written: a failure there is the noise's doing, not the
    /// operator's, and would teach the policy the noise.
    pub expert_failures: Vec<(String, &'static str, u64)>,
    /// Wall time, seconds.
    pub seconds: f64,
}

impl GenerateReport {
    /// Episodes per minute of wall time.
    pub fn episodes_per_minute(&self) -> f64 {
        if self.seconds > 0.0 {
            self.episodes as f64 / self.seconds * 60.0
        } else {
            0.0
        }
    }
}

/// The file of one source, task and setting under `dir`.
pub fn file_path(dir: &Path, source: Source, task: &str, setting: Setting) -> PathBuf {
    dir.join(format!(
        "{}_{}_{}.mcap",
        source.name(),
        task,
        setting.name()
    ))
}

/// One generated episode plus whether its expert succeeded.
#[derive(Debug, Clone, PartialEq)]
pub struct Generated {
    /// The episode.
    pub episode: Episode,
    /// Whether the expert demo met every rubric item.
    pub expert_success: bool,
}

/// Generates the episodes of one source, task, setting and scene seed (one or more: the sim
/// source makes one per embodiment).
pub fn generate_one(
    source: Source,
    task: &'static str,
    setting: Setting,
    seed: u64,
    opts: &GenerateOptions,
) -> Result<Vec<Generated>, DatagenError> {
    match source {
        Source::Sim => sim::generate(task, setting, seed, opts),
        Source::Real => real::generate(task, setting, seed, opts).map(|g| vec![g]),
        Source::Human => human::generate(task, setting, seed, opts),
        Source::Web => web::generate(task, setting, seed, opts).map(|g| vec![g]),
    }
}

fn validate(opts: &GenerateOptions) -> Result<Vec<&'static str>, DatagenError> {
    let tasks = opts.resolved_tasks()?;
    if opts.episodes == 0 {
        return Err(DatagenError::BadOption {
            option: "--episodes",
            reason: "must be at least 1".into(),
        });
    }
    if opts.settings.is_empty() {
        return Err(DatagenError::BadOption {
            option: "--setting",
            reason: "no setting chosen".into(),
        });
    }
    common::check_image_size(opts.image_size)?;
    Ok(tasks)
}

/// One file's share of a [`GenerateReport`].
struct FilePart {
    episodes: usize,
    frames: usize,
    vqa_pairs: usize,
    file: Option<PathBuf>,
    expert_failures: Vec<(String, &'static str, u64)>,
}

/// The file of `task` and `setting` under `opts.out_dir` (a chosen set of embodiments is named
/// apart, so that it can share a source directory with the full set, e.g. a target-robot
/// post-training set).
fn output_path(opts: &GenerateOptions, task: &str, setting: Setting) -> PathBuf {
    let mut path = file_path(&opts.out_dir, opts.source, task, setting);
    if !opts.embodiments.is_empty() {
        let names: Vec<&str> = opts.embodiments.iter().map(|e| e.name()).collect();
        path.set_extension("");
        let stem = path.file_name().map(|n| n.to_string_lossy().into_owned());
        path.set_file_name(format!(
            "{}_{}.mcap",
            stem.unwrap_or_default(),
            names.join("_")
        ));
    }
    path
}

/// Writes the episodes of one task and setting to their file.
fn generate_file(
    opts: &GenerateOptions,
    task: &'static str,
    setting: Setting,
    bar: &indicatif::ProgressBar,
) -> Result<FilePart, DatagenError> {
    let path = output_path(opts, task, setting);
    let mut part = FilePart {
        episodes: 0,
        frames: 0,
        vqa_pairs: 0,
        file: None,
        expert_failures: Vec::new(),
    };
    // The file is created with its first episode: a source that cannot do a task (the human
    // hand and the two-arm tasks) writes no file rather than an empty one, which the dataset
    // index would rightly refuse as "not a joyra episode file".
    let mut writer: Option<EpisodeWriter> = None;
    for i in 0..opts.episodes {
        let seed = opts.seed.wrapping_add(i as u64);
        for g in generate_one(opts.source, task, setting, seed, opts)? {
            if !g.expert_success {
                part.expert_failures
                    .push((task.to_string(), setting.name(), seed));
                if opts.dart_noise_m > 0.0 {
                    continue;
                }
            }
            part.episodes += 1;
            part.frames += g.episode.frames.len();
            part.vqa_pairs += g.episode.vqa.len();
            let w = match writer.as_mut() {
                Some(w) => w,
                None => writer.insert(EpisodeWriter::create(&path)?),
            };
            w.write_episode(&g.episode)?;
        }
        bar.inc(1);
    }
    if common::finish_or_remove(writer, &path)? {
        tracing::debug!(file = %path.display(), "wrote");
        part.file = Some(path);
    } else {
        tracing::debug!(task = %task, setting = setting.name(), "no episodes for this source");
    }
    Ok(part)
}

/// Generates `opts.episodes` episodes per task and setting of `opts.source` into
/// `opts.out_dir`, showing progress, and returns what was written. The files (one per task
/// and setting) are written in parallel on rayon's pool; each holds the same episodes in the
/// same order whatever the thread count, and the report lists them in task, setting order.
pub fn generate(opts: &GenerateOptions) -> Result<GenerateReport, DatagenError> {
    use rayon::prelude::*;
    let tasks = validate(opts)?;
    std::fs::create_dir_all(&opts.out_dir).map_err(|source| DatagenError::Output {
        path: opts.out_dir.clone(),
        source,
    })?;
    let total = (tasks.len() * opts.settings.len() * opts.episodes) as u64;
    let bar = common::progress_bar(total, opts.progress, opts.source.name());
    let start = Instant::now();
    let files: Vec<(&'static str, Setting)> = tasks
        .iter()
        .flat_map(|&t| opts.settings.iter().map(move |&s| (t, s)))
        .collect();
    let parts = files
        .par_iter()
        .map(|&(task, setting)| generate_file(opts, task, setting, &bar))
        .collect::<Result<Vec<_>, _>>()?;
    let mut report = GenerateReport {
        source: opts.source,
        episodes: 0,
        frames: 0,
        vqa_pairs: 0,
        files: Vec::new(),
        expert_failures: Vec::new(),
        seconds: 0.0,
    };
    for p in parts {
        report.episodes += p.episodes;
        report.frames += p.frames;
        report.vqa_pairs += p.vqa_pairs;
        report.files.extend(p.file);
        report.expert_failures.extend(p.expert_failures);
    }
    bar.finish_and_clear();
    report.seconds = start.elapsed().as_secs_f64();
    tracing::info!(
        source = opts.source.name(),
        episodes = report.episodes,
        frames = report.frames,
        episodes_per_minute = format!("{:.1}", report.episodes_per_minute()),
        "generated"
    );
    Ok(report)
}
