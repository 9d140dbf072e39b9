//! The loader: background threads turn the sampler's batches into training [`Sample`]s.
//!
//! `threads` named worker threads (`joyra-loader-N`) each own the steps `start + k·threads + N`
//! and push finished batches into their own bounded crossbeam channel (`prefetch` batches deep);
//! [`Loader::next_batch`] reads the channels round-robin, so batches come out in step order and
//! their content does not depend on the number of threads (each batch is a pure function of the
//! step). A failing read is sent down the channel as an error and returned by `next_batch`; a
//! worker that dies closes its channel, which `next_batch` also reports as an error — never a
//! hang. Each worker keeps the files it has opened (memory-mapped, with a per-message offset
//! index and a small decompressed-chunk cache, see [`EpisodeFile`]) and the low-dimensional
//! data (state, action, subtask) of recently used episodes, so a random frame costs one chunk
//! decompression at most.
//!
//! A sample: the images of frame t, the normalised state s_t, the normalised action chunk
//! a_{t:t+H} (zero-padded past the episode end) with its mask = horizon mask × realised-dim
//! mask, the instruction, the subtask text at t and the VQA pairs about frame t. Web samples
//! carry no actions. FAST tokens and text tokens are made from a `Sample` by the model's
//! tokenizers (`joyra_model::tokens`), not here.
//!
//! This module must not choose samples (the sampler does) nor tokenize.

use crate::episode::{Image, Source, VqaPair, VECTOR_LEN};
use crate::index::{DatasetIndex, IndexError};
use crate::keyposes::{
    episode_key_rotations, episode_keyframes, next_key_rotations, next_keyposes,
};
use crate::mcap_io::{EpisodeFile, LowDim, McapIoError};
use crate::mixture::{MixtureSampler, SampleRef, SamplerError};
use crossbeam_channel::{bounded, Receiver, RecvTimeoutError};
use joyra_model::action_space::Embodiment;
use joyra_model::normalize::NormStats;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

/// One training sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Which sample of the sampler this is.
    pub sample_ref: SampleRef,
    /// Its source.
    pub source: Source,
    /// Its embodiment.
    pub embodiment: Embodiment,
    /// The episode id.
    pub episode_id: String,
    /// The frame t.
    pub frame: usize,
    /// The images at t, one per camera.
    pub images: Vec<Image>,
    /// s_t, normalised, `VECTOR_LEN` values, then any motions
    /// ([`SampleReader::with_state_history`]); web samples: the raw (empty) state row.
    pub state: Vec<f32>,
    /// a_{t:t+H}, normalised, `H × VECTOR_LEN` row-major; empty for web samples.
    pub actions: Vec<f32>,
    /// Same shape as `actions`: 1 where the step lies inside the episode and the dimension is
    /// realised by the embodiment, else 0.
    pub action_mask: Vec<f32>,
    /// The next keypose of each arm (left xyz, right xyz): where the arm's gripper command
    /// next changes (the pose it grasps or releases at), as the offset from s_t in the camera
    /// frame, in units of [`crate::keyposes::KEYPOSE_SCALE_M`]; the episode's last commanded pose once no change
    /// is ahead. Empty for web samples and unless asked for ([`SampleReader::with_keyposes`]).
    /// See [`next_keyposes`].
    pub keypose: Vec<f32>,
    /// Same shape as `keypose`: 1 where the arm has a gripper and a pose in this embodiment.
    pub keypose_mask: Vec<f32>,
    /// The episode's keyframes seen from frame t ([`episode_keyframes`]: every pose each arm
    /// grasps or releases at, in order, as offsets from s_t); empty for web samples and unless
    /// asked for ([`SampleReader::with_keyframes`]).
    pub keyframes: Vec<f32>,
    /// Same shape as `keyframes`.
    pub keyframes_mask: Vec<f32>,
    /// The rotation of each arm's next keypose (left, right axis-angle, radians, as the offset
    /// from s_t's: [`next_key_rotations`]); empty unless asked for
    /// ([`SampleReader::with_key_rotations`]), which also appends the keyframes' rotations to
    /// `keyframes` ([`episode_key_rotations`]).
    pub key_rotation: Vec<f32>,
    /// The episode's instruction.
    pub instruction: String,
    /// The subtask text at t.
    pub subtask: String,
    /// VQA pairs about frame t (web).
    pub vqa: Vec<VqaPair>,
}

/// A batch of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// The step.
    pub step: u64,
    /// The samples of this rank's slice, in order.
    pub samples: Vec<Sample>,
}

/// Loader errors; each names the step and what failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LoaderError {
    /// Reading a file failed.
    #[error("step {step}: {source}")]
    Read {
        /// The step.
        step: u64,
        /// The cause.
        source: McapIoError,
    },
    /// The sampler refused the step.
    #[error("step {step}: {source}")]
    Sampler {
        /// The step.
        step: u64,
        /// The cause.
        source: SamplerError,
    },
    /// The index has no such sample.
    #[error("step {step}: {source}")]
    Index {
        /// The step.
        step: u64,
        /// The cause.
        source: IndexError,
    },
    /// Normalisation failed (e.g. no stats for an embodiment).
    #[error("step {step}: normalisation: {what}")]
    Normalize {
        /// The step.
        step: u64,
        /// What failed.
        what: String,
    },
    /// A sampler source name that is not one of the four data sources.
    #[error("sampler source {0:?} is not a data source (web, human, sim, real)")]
    UnknownSource(String),
    /// A worker thread died.
    #[error("loader thread {0} died")]
    WorkerDied(usize),
    /// A loader setting is invalid.
    #[error("loader config: {0}")]
    Config(String),
}

/// Loader settings.
#[derive(Debug, Clone)]
pub struct LoaderConfig {
    /// Action horizon H.
    pub horizon: usize,
    /// Worker threads (≥ 1).
    pub threads: usize,
    /// Batches prefetched per worker (≥ 1).
    pub prefetch: usize,
    /// Stage index into the sampler.
    pub stage: usize,
    /// First step to load.
    pub start_step: u64,
    /// This rank.
    pub rank: usize,
    /// World size.
    pub world: usize,
}

/// Turns sample references into samples; shared by the workers (one per worker, own caches).
pub struct SampleReader {
    index: Arc<DatasetIndex>,
    stats: Arc<NormStats>,
    sources: Vec<Source>,
    horizon: usize,
    /// Past states as motions after `s_t` ([`SampleReader::with_state_history`]).
    state_history: usize,
    state_stride: usize,
    /// Whether samples carry their next keyposes ([`SampleReader::with_keyposes`]).
    keyposes: bool,
    /// Whether samples carry their episode's keyframes ([`SampleReader::with_keyframes`]).
    keyframes: bool,
    /// Whether samples carry the keyposes' rotations ([`SampleReader::with_key_rotations`]).
    key_rotations: bool,
    /// Whether the keyposes and keyframes are waypoints ([`SampleReader::with_waypoints`]).
    waypoints: bool,
    /// `(ticks, fraction)`: oversampling of episodes' first ticks
    /// ([`SampleReader::with_early_frames`]).
    early: Option<(usize, f64)>,
    files: HashMap<usize, EpisodeFile>,
    lowdim: HashMap<(usize, usize), Arc<LowDim>>,
}

const LOWDIM_CACHE: usize = 512;

impl SampleReader {
    /// A reader for the sampler's sources (which must be named as [`Source::name`]).
    pub fn new(
        index: Arc<DatasetIndex>,
        stats: Arc<NormStats>,
        sampler: &MixtureSampler,
        horizon: usize,
    ) -> Result<SampleReader, LoaderError> {
        let sources = sampler
            .sources()
            .iter()
            .map(|s| {
                Source::from_name(&s.name).ok_or_else(|| LoaderError::UnknownSource(s.name.clone()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(SampleReader {
            index,
            stats,
            sources,
            horizon,
            state_history: 0,
            state_stride: 1,
            keyposes: false,
            keyframes: false,
            key_rotations: false,
            waypoints: false,
            early: None,
            files: HashMap::new(),
            lowdim: HashMap::new(),
        })
    }

    /// Samples whose state is `s_t` followed by `n` motions `s_t − s_{t − j·stride}`
    /// ([`NormStats::encode_state`]; `ModelConfig::state_history`). Before the episode's
    /// first frame the past state is that frame's (no motion), as LeRobot pads observation
    /// history with the first frame.
    pub fn with_state_history(mut self, n: usize, stride: usize) -> Self {
        self.state_history = n;
        self.state_stride = stride.max(1);
        self
    }

    /// Samples that carry each arm's next keypose ([`Sample::keypose`], [`next_keyposes`]);
    /// off, `keypose` and `keypose_mask` stay empty and nothing is computed for them.
    pub fn with_keyposes(mut self, on: bool) -> Self {
        self.keyposes = on;
        self
    }

    /// Samples that carry their episode's keyframes ([`Sample::keyframes`],
    /// [`episode_keyframes`]); off, both fields stay empty.
    pub fn with_keyframes(mut self, on: bool) -> Self {
        self.keyframes = on;
        self
    }

    /// Samples that also carry the rotations: each arm's next keypose's
    /// ([`Sample::key_rotation`], [`next_key_rotations`]) and, after the keyframes' positions,
    /// theirs ([`episode_key_rotations`]; with [`SampleReader::with_keyframes`]).
    pub fn with_key_rotations(mut self, on: bool) -> Self {
        self.key_rotations = on;
        self
    }

    /// Samples whose keyposes, rotations and keyframes are waypoints
    /// ([`crate::waypoints`]: every corner of the commanded pose and every toggle, not only
    /// the toggles): `keypose` and `key_rotation` from [`crate::waypoints::next_waypoints`],
    /// `keyframes` from [`crate::waypoints::episode_waypoints`] (its own layout, rotations and
    /// closedness included, whether or not [`SampleReader::with_key_rotations`] is on).
    pub fn with_waypoints(mut self, on: bool) -> Self {
        self.waypoints = on;
        self
    }

    /// Oversample the first `ticks` frames of every episode: the sample indices whose seeded
    /// hash falls below `fraction` (a fixed set, the same in every epoch and at every world
    /// size) are read at frame `t mod ticks` of their episode in place of their own frame `t`,
    /// so about `fraction` of the batch comes from the window ([`early_frame`]). `ticks` 0 or
    /// `fraction` 0 turns it off.
    pub fn with_early_frames(mut self, ticks: usize, fraction: f64) -> Self {
        self.early = (ticks > 0 && fraction > 0.0).then_some((ticks, fraction));
        self
    }

    /// Decode one sample.
    pub fn read(&mut self, step: u64, r: SampleRef) -> Result<Sample, LoaderError> {
        let source = *self
            .sources
            .get(r.source as usize)
            .ok_or(LoaderError::Index {
                step,
                source: IndexError::NoSample {
                    source_name: "?",
                    index: r.index,
                    len: 0,
                },
            })?;
        let loc = self
            .index
            .locate(source, r.index)
            .map_err(|source| LoaderError::Index { step, source })?;
        if !self.files.contains_key(&loc.file) {
            let path = self.index.file_path(loc.file).ok_or(LoaderError::Index {
                step,
                source: IndexError::NoSample {
                    source_name: source.name(),
                    index: r.index,
                    len: 0,
                },
            })?;
            let f =
                EpisodeFile::open(&path).map_err(|source| LoaderError::Read { step, source })?;
            self.files.insert(loc.file, f);
        }
        let file = &self.files[&loc.file];
        let read = |source| LoaderError::Read { step, source };
        let meta = file.meta(loc.episode).ok_or_else(|| {
            read(McapIoError::NotFound {
                path: file.path().to_path_buf(),
                what: format!("episode #{}", loc.episode),
            })
        })?;
        let key = (loc.file, loc.episode);
        let low = match self.lowdim.get(&key) {
            Some(l) => l.clone(),
            None => {
                let l = Arc::new(file.read_lowdim(loc.episode).map_err(read)?);
                if self.lowdim.len() >= LOWDIM_CACHE {
                    self.lowdim.clear();
                }
                self.lowdim.insert(key, l.clone());
                l
            }
        };
        let frames = low.subtask.len();
        let t = match self.early {
            Some((ticks, fraction)) => early_frame(r, loc.frame, ticks, fraction),
            None => loc.frame,
        };
        if t >= frames {
            return Err(read(McapIoError::NotFound {
                path: file.path().to_path_buf(),
                what: format!("frame {t} of {frames}"),
            }));
        }
        let images = file.read_images(loc.episode, t).map_err(read)?;
        let emb = meta.embodiment;
        let norm = |e: joyra_model::normalize::NormError| LoaderError::Normalize {
            step,
            what: e.to_string(),
        };
        let raw_state = &low.state[t * VECTOR_LEN..(t + 1) * VECTOR_LEN];
        let mut state = raw_state.to_vec();
        let (mut actions, mut action_mask) = (Vec::new(), Vec::new());
        let (mut keypose, mut keypose_mask) = (Vec::new(), Vec::new());
        let (mut keyframes, mut keyframes_mask) = (Vec::new(), Vec::new());
        let mut key_rotation = Vec::new();
        if source != Source::Web && self.waypoints {
            let first = &low.state[..VECTOR_LEN];
            let (k, m, rot) = crate::waypoints::next_waypoints(
                &low.action,
                frames,
                t,
                first,
                raw_state,
                &meta.action_mask,
            );
            if self.keyposes {
                (keypose, keypose_mask) = (k, m);
            }
            if self.key_rotations {
                key_rotation = rot;
            }
            if self.keyframes {
                (keyframes, keyframes_mask) = crate::waypoints::episode_waypoints(
                    &low.action,
                    frames,
                    first,
                    raw_state,
                    &meta.action_mask,
                );
            }
        }
        if source != Source::Web {
            if self.keyposes && !self.waypoints {
                (keypose, keypose_mask) =
                    next_keyposes(&low.action, frames, t, raw_state, &meta.action_mask);
            }
            if self.key_rotations && !self.waypoints {
                key_rotation =
                    next_key_rotations(&low.action, frames, t, raw_state, &meta.action_mask).0;
            }
            if self.keyframes && !self.waypoints {
                let first = &low.state[..VECTOR_LEN];
                (keyframes, keyframes_mask) =
                    episode_keyframes(&low.action, frames, first, raw_state, &meta.action_mask);
                if self.key_rotations {
                    let (r, m) = episode_key_rotations(
                        &low.action,
                        frames,
                        first,
                        raw_state,
                        &meta.action_mask,
                    );
                    keyframes.extend(r);
                    keyframes_mask.extend(m);
                }
            }
            let past: Vec<&[f32]> = (1..=self.state_history)
                .map(|j| {
                    let f = t.saturating_sub(j * self.state_stride);
                    &low.state[f * VECTOR_LEN..(f + 1) * VECTOR_LEN]
                })
                .collect();
            state = self
                .stats
                .encode_state(emb, raw_state, &past, self.state_stride)
                .map_err(norm)?;
            let h = self.horizon;
            actions = vec![0.0f32; h * VECTOR_LEN];
            action_mask = vec![0.0f32; h * VECTOR_LEN];
            let realised = &meta.action_mask;
            for k in 0..h {
                let f = t + k;
                if f >= frames {
                    break;
                }
                actions[k * VECTOR_LEN..(k + 1) * VECTOR_LEN]
                    .copy_from_slice(&low.action[f * VECTOR_LEN..(f + 1) * VECTOR_LEN]);
                for d in 0..VECTOR_LEN {
                    action_mask[k * VECTOR_LEN + d] = if realised.get(d).copied().unwrap_or(false) {
                        1.0
                    } else {
                        0.0
                    };
                }
            }
            self.stats
                .encode_actions(emb, raw_state, &mut actions)
                .map_err(norm)?;
            // Padded rows stay exactly zero (normalisation of 0 may not be 0).
            for k in 0..h {
                if t + k >= frames {
                    actions[k * VECTOR_LEN..(k + 1) * VECTOR_LEN].fill(0.0);
                }
            }
        }
        Ok(Sample {
            sample_ref: r,
            source,
            embodiment: emb,
            episode_id: meta.episode_id.clone(),
            frame: t,
            images,
            state,
            actions,
            action_mask,
            keypose,
            keypose_mask,
            keyframes,
            keyframes_mask,
            key_rotation,
            instruction: meta.instruction.clone(),
            subtask: low.subtask[t].clone(),
            vqa: low.vqa.iter().filter(|q| q.frame == t).cloned().collect(),
        })
    }
}

/// The frame sample `r` (at frame `t` of its episode) is read at under
/// [`SampleReader::with_early_frames`]: `t mod ticks` when the seeded hash of `(source, index)`
/// falls below `fraction`, else `t`. A pure function of the reference, so the batch stays a
/// function of (seed, stage, step) and the choice does not depend on the world size.
pub fn early_frame(r: SampleRef, t: usize, ticks: usize, fraction: f64) -> usize {
    const SALT: u64 = 0x6561_726c_795f_6672; // "early_fr"
    let h = crate::mixture::mix64(r.index ^ SALT ^ (u64::from(r.source) << 56));
    // The top 53 bits as a uniform number in [0, 1).
    let u = (h >> 11) as f64 / (1u64 << 53) as f64;
    if ticks > 0 && u < fraction {
        t % ticks
    } else {
        t
    }
}

/// The background loader of one rank; see the module docs.
pub struct Loader {
    receivers: Vec<Receiver<Result<Batch, LoaderError>>>,
    handles: Vec<Option<JoinHandle<()>>>,
    stop: Arc<AtomicBool>,
    next: u64,
    start: u64,
    end: u64,
    failed: bool,
}

impl Loader {
    /// Start the workers.
    pub fn start(
        index: Arc<DatasetIndex>,
        stats: Arc<NormStats>,
        sampler: Arc<MixtureSampler>,
        cfg: LoaderConfig,
    ) -> Result<Loader, LoaderError> {
        if cfg.threads == 0 || cfg.prefetch == 0 || cfg.horizon == 0 {
            return Err(LoaderError::Config(
                "threads, prefetch and horizon must be positive".into(),
            ));
        }
        let steps = sampler
            .stage(cfg.stage)
            .map_err(|source| LoaderError::Sampler {
                step: cfg.start_step,
                source,
            })?
            .steps;
        sampler
            .micro_batch_range(cfg.stage, cfg.rank, cfg.world)
            .map_err(|source| LoaderError::Sampler {
                step: cfg.start_step,
                source,
            })?;
        let stop = Arc::new(AtomicBool::new(false));
        let mut receivers = Vec::with_capacity(cfg.threads);
        let mut handles = Vec::with_capacity(cfg.threads);
        for w in 0..cfg.threads {
            let (tx, rx) = bounded(cfg.prefetch);
            let mut reader =
                SampleReader::new(index.clone(), stats.clone(), &sampler, cfg.horizon)?;
            let sampler = sampler.clone();
            let stop = stop.clone();
            let cfg = cfg.clone();
            let handle = std::thread::Builder::new()
                .name(format!("joyra-loader-{w}"))
                .spawn(move || {
                    let mut step = cfg.start_step + w as u64;
                    while step < steps && !stop.load(Ordering::Relaxed) {
                        let result = (|| {
                            let refs = sampler
                                .rank_slice(cfg.stage, step, cfg.rank, cfg.world)
                                .map_err(|source| LoaderError::Sampler { step, source })?;
                            let samples = refs
                                .into_iter()
                                .map(|r| reader.read(step, r))
                                .collect::<Result<Vec<_>, _>>()?;
                            Ok(Batch { step, samples })
                        })();
                        let failed = result.is_err();
                        if tx.send(result).is_err() || failed {
                            return;
                        }
                        step += cfg.threads as u64;
                    }
                })
                .map_err(|e| LoaderError::Config(format!("cannot start a loader thread: {e}")))?;
            receivers.push(rx);
            handles.push(Some(handle));
        }
        Ok(Loader {
            receivers,
            handles,
            stop,
            next: cfg.start_step,
            start: cfg.start_step,
            end: steps,
            failed: false,
        })
    }

    /// The next batch in step order; `Ok(None)` after the stage's last step. An error of a
    /// read is returned here (once; later calls return `Ok(None)`).
    pub fn next_batch(&mut self) -> Result<Option<Batch>, LoaderError> {
        if self.failed || self.next >= self.end {
            return Ok(None);
        }
        let w = ((self.next - self.start) % self.receivers.len() as u64) as usize;
        loop {
            match self.receivers[w].recv_timeout(std::time::Duration::from_millis(200)) {
                Ok(Ok(batch)) => {
                    self.next += 1;
                    return Ok(Some(batch));
                }
                Ok(Err(e)) => {
                    self.failed = true;
                    return Err(e);
                }
                Err(RecvTimeoutError::Timeout) => {
                    let dead = self.handles[w]
                        .as_ref()
                        .map(|h| h.is_finished())
                        .unwrap_or(true);
                    if dead && self.receivers[w].is_empty() {
                        self.failed = true;
                        return Err(LoaderError::WorkerDied(w));
                    }
                }
                Err(RecvTimeoutError::Disconnected) => {
                    self.failed = true;
                    return Err(LoaderError::WorkerDied(w));
                }
            }
        }
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Unblock senders by dropping the receivers first.
        self.receivers.clear();
        for h in self.handles.iter_mut() {
            if let Some(h) = h.take() {
                let _ = h.join();
            }
        }
    }
}

#[cfg(test)]
mod early_frame_tests {
    use super::*;

    fn r(source: u16, index: u64) -> SampleRef {
        SampleRef {
            source,
            index,
            epoch: 0,
        }
    }

    #[test]
    fn the_chosen_share_of_samples_moves_into_the_window_and_the_rest_stay() {
        let n = 20_000u64;
        let mut moved = 0;
        for i in 0..n {
            let t = (i % 200) as usize;
            let e = early_frame(r(0, i), t, 8, 0.3);
            if e != t {
                assert_eq!(e, t % 8, "sample {i}");
                moved += 1;
            }
            // A pure function of the reference: the same answer every time.
            assert_eq!(e, early_frame(r(0, i), t, 8, 0.3));
        }
        // Frames already inside the window (t < 8) do not change when chosen: 8 of 200.
        let chosen = moved as f64 / (n as f64 * 192.0 / 200.0);
        assert!((chosen - 0.3).abs() < 0.02, "chosen share {chosen}");
        // Off, all and none.
        for i in 0..1000 {
            assert_eq!(early_frame(r(1, i), 150, 8, 0.0), 150);
            assert_eq!(early_frame(r(1, i), 150, 8, 1.0), 150 % 8);
            assert_eq!(early_frame(r(1, i), 150, 0, 1.0), 150);
        }
        // Another source chooses other indices.
        let differ = (0..1000)
            .filter(|&i| {
                (early_frame(r(0, i), 100, 8, 0.5) == 100)
                    != (early_frame(r(1, i), 100, 8, 0.5) == 100)
            })
            .count();
        assert!(differ > 300, "{differ} of 1000 differ between sources");
    }
}
