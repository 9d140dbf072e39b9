//! What a rank trains on: the job's data prepared once (one dataset index over every source
//! directory, normalisation statistics, tokenizers trained on the data) and
//! [`DatasetExamples`], the real [`ExampleSource`] that turns a sampler's [`SampleRef`] into
//! the model's [`Example`] by reading the frame from its MCAP file and tokenizing it.
//!
//! Preparation ([`prepare`]) gathers the plan's source directories into
//! `run_dir/prepared/data` (hard links, a copy where linking fails), indexes it, computes the
//! per-embodiment statistics and trains the text BPE (instructions, subtasks, VQA text) and
//! the FAST tokenizer (normalised action chunks at the model's horizon). The results are
//! cached as `run_dir/prepared/{norm_stats.json,tokenizers.json}` with the data fingerprint
//! beside them (`fingerprint.txt`), each written atomically; a second rank or a resumed job
//! with the same data reuses them, so every rank tokenizes with identical files.
//!
//! This module must not choose samples (the sampler does) nor train: it reads and tokenizes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use joyra_model::action_space::ACTION_DIM;
use joyra_model::batch::Example;
use joyra_model::config::ModelConfig;
use joyra_model::normalize::NormStats;
use joyra_model::readouts::action_prior::{keypose_prior, PriorSpeed};
use joyra_model::tokens::{
    ExampleInput, ExampleLimits, FastConfig, FastTokenizer, ImageInput, LocationTokenizer,
    TextTokenizer, Tokenizers,
};
use joyra_sampler::episode::Source;
use joyra_sampler::index::{compute_stats_from, compute_stats_per_step, compute_stats_with};
use joyra_sampler::loader::SampleReader;
use joyra_sampler::splits::SeedRanges;
use joyra_sampler::{
    DatasetIndex, EpisodeFile, ExhaustPolicy, MixtureSampler, SampleRef, SourceSpec,
};
use sha2::Digest;

use crate::rank::ExampleSource;
use crate::train::TrainError;

/// Version of the preparation recipe; bumping it invalidates cached preparations (2: the
/// statistics are of relative arm-pose actions, [`NormStats::relative_actions`]).
pub const PREPARE_VERSION: u32 = 2;
/// The cached statistics' file name under `run_dir/prepared` (and the checkpoint extra name
/// deploy's `export_checkpoint` reads).
pub const NORM_STATS_FILE: &str = "norm_stats.json";
/// The cached tokenizers' file name under `run_dir/prepared`.
pub const TOKENIZERS_FILE: &str = "tokenizers.json";
/// The checkpoint extra file deploy's `export_checkpoint` reads the tokenizers from.
pub const CHECKPOINT_TOKENIZER_FILE: &str = "tokenizer.json";
/// The fingerprint of the data the cached files were made from.
pub const FINGERPRINT_FILE: &str = "fingerprint.txt";
/// At most this many action chunks train the FAST tokenizer (evenly strided over the data).
pub const MAX_FAST_CHUNKS: usize = 4096;

/// An error preparing or reading the data, naming the file or sample.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DataError {
    /// A file or directory could not be read or written.
    #[error("{what} {path}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A plan source's name is not one of the four data sources.
    #[error("source {name:?} (dir {dir}): not one of web, human, sim, real")]
    UnknownSource {
        /// The name.
        name: String,
        /// Its directory.
        dir: PathBuf,
    },
    /// A statistics source is not one of the plan's sources.
    #[error("statistics source {name:?}: not one of the job's sources [{sources}]")]
    StatsSource {
        /// The name.
        name: String,
        /// The job's sources, comma-separated.
        sources: String,
    },
    /// The dataset index could not be built.
    #[error("index: {0}")]
    Index(#[from] joyra_sampler::IndexError),
    /// An episode file could not be read.
    #[error("episodes: {0}")]
    Episodes(#[from] joyra_sampler::McapIoError),
    /// The tokenizers could not be trained or read.
    #[error("tokenizers: {0}")]
    Tokens(#[from] joyra_model::tokens::TokenError),
    /// The statistics could not be computed, normalised with or read.
    #[error("norm stats: {0}")]
    Norm(#[from] joyra_model::normalize::NormError),
    /// The sampler refused the sources.
    #[error("loader: {0}")]
    Loader(#[from] joyra_sampler::LoaderError),
}

/// The job's prepared data: shared by every stage of the job and identical on every rank.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// The index over `run_dir/prepared/data`.
    pub index: Arc<DatasetIndex>,
    /// Per-embodiment statistics of state and action.
    pub stats: Arc<NormStats>,
    /// The joint vocabulary trained on the data.
    pub tokenizers: Arc<Tokenizers>,
    /// The sampler sources, in the plan's source order, with sizes and fingerprints.
    pub sources: Vec<SourceSpec>,
    /// The digest of the data and recipe the statistics and tokenizers were made from.
    pub fingerprint: String,
    /// `norm_stats.json` as written (checkpoint extra).
    pub norm_json: String,
    /// The tokenizers' JSON as written (checkpoint extra).
    pub tokenizers_json: String,
    /// The scene seeds of every episode in the index; the runner adds those of the
    /// checkpoint it starts from (`ManifestFields::training_seeds`).
    pub training_seeds: SeedRanges,
}

fn io(what: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> DataError {
    let path = path.to_path_buf();
    move |source| DataError::Io { what, path, source }
}

/// Writes `bytes` to `path` atomically (a temporary file of this process, then a rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    static SERIAL: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = SERIAL.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = path.with_extension(format!("tmp-{}-{n}", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(io("write", &tmp))?;
    std::fs::rename(&tmp, path).map_err(io("rename into", path))
}

/// The `.mcap` files of `dir`, sorted by name. A symbolic link counts as the file it points
/// to (a data set assembled from links to other directories' files is read, not skipped).
fn mcap_files(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io("read directory", dir))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| std::fs::metadata(p).map(|m| m.is_file()).unwrap_or(false))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    out.sort();
    Ok(out)
}

/// Gathers every source directory's MCAP files into `combined` (hard links named
/// `<source>--<file>`, a copy where linking fails), removing files no source has any more.
fn gather(sources: &[(String, PathBuf)], combined: &Path) -> Result<(), DataError> {
    std::fs::create_dir_all(combined).map_err(io("create directory", combined))?;
    let mut wanted = BTreeMap::new();
    let mut seen_dirs = Vec::new();
    for (name, dir) in sources {
        let canon = std::fs::canonicalize(dir).map_err(io("open source directory", dir))?;
        if seen_dirs.contains(&canon) {
            continue;
        }
        seen_dirs.push(canon.clone());
        for f in mcap_files(&canon)? {
            let file = f
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            // Link the file a symbolic link points to, not the link (whose relative target
            // would not resolve from `combined`).
            let f = std::fs::canonicalize(&f).map_err(io("resolve", &f))?;
            wanted.insert(format!("{name}--{file}"), f);
        }
    }
    for existing in mcap_files(combined)? {
        let n = existing
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let stale = match wanted.get(&n) {
            None => true,
            Some(src) => {
                let (a, b) = (std::fs::metadata(src), std::fs::metadata(&existing));
                match (a, b) {
                    (Ok(a), Ok(b)) => a.len() != b.len() || a.modified().ok() != b.modified().ok(),
                    _ => true,
                }
            }
        };
        if stale {
            std::fs::remove_file(&existing).map_err(io("remove stale", &existing))?;
        }
    }
    for (n, src) in &wanted {
        let dst = combined.join(n);
        if dst.exists() {
            continue;
        }
        if let Err(e) = std::fs::hard_link(src, &dst) {
            if e.kind() == std::io::ErrorKind::AlreadyExists {
                continue;
            }
            // Another filesystem: copy under a temporary name, then rename.
            let tmp = combined.join(
                format!(
                    ".{n}.tmp-{}-{:?}",
                    std::process::id(),
                    std::thread::current().id()
                )
                .replace(['(', ')'], ""),
            );
            std::fs::copy(src, &tmp).map_err(io("copy", src))?;
            std::fs::rename(&tmp, &dst).map_err(io("rename into", &dst))?;
        }
    }
    Ok(())
}

/// The text vocabulary size (specials and bytes included) the recipe asks for a model.
fn text_vocab(cfg: &ModelConfig) -> usize {
    joyra_model::tokens::text::MIN_VOCAB + (cfg.backbone.d_model * 4).clamp(128, 8192)
}

/// The FAST configuration for a model: its horizon, the unified action space, scale 10 and
/// the alphabet plus a merge budget that grows with the model.
fn fast_config(cfg: &ModelConfig) -> FastConfig {
    let mut c = FastConfig {
        horizon: cfg.flow.horizon,
        action_dim: ACTION_DIM,
        scale: 10.0,
        vocab_size: 0,
    };
    c.vocab_size = c.alphabet_size() + (cfg.backbone.d_model * 2).clamp(64, 1024);
    c
}

/// Trains the tokenizers on the index's text and normalised action chunks.
fn train_tokenizers(
    index: &DatasetIndex,
    stats: &NormStats,
    cfg: &ModelConfig,
) -> Result<Tokenizers, DataError> {
    let mut text: Vec<String> = Vec::new();
    let mut chunks: Vec<Vec<f32>> = Vec::new();
    let h = cfg.flow.horizon;
    let total_frames: u64 = [Source::Human, Source::Sim, Source::Real]
        .iter()
        .map(|&s| index.source_len(s))
        .sum();
    let stride = (total_frames as usize).div_ceil(MAX_FAST_CHUNKS).max(1);
    let mut k = 0usize;
    for fi in 0..index.files.len() {
        let Some(path) = index.file_path(fi) else {
            continue;
        };
        let file = EpisodeFile::open(&path)?;
        for e in 0..file.num_episodes() {
            let Some(meta) = file.meta(e) else { continue };
            let low = file.read_lowdim(e)?;
            text.push(meta.instruction.clone());
            let mut last = String::new();
            for s in &low.subtask {
                if *s != last {
                    text.push(s.clone());
                    last = s.clone();
                }
            }
            for q in &low.vqa {
                text.push(q.question.clone());
                text.push(q.answer.clone());
            }
            if meta.source == Source::Web {
                continue;
            }
            let frames = low.subtask.len();
            for t in 0..frames {
                k += 1;
                if !(k - 1).is_multiple_of(stride) {
                    continue;
                }
                let mut chunk = vec![0.0f32; h * ACTION_DIM];
                for j in 0..h.min(frames - t) {
                    let f = t + j;
                    if let Some(row) = low.action.get(f * ACTION_DIM..(f + 1) * ACTION_DIM) {
                        chunk[j * ACTION_DIM..(j + 1) * ACTION_DIM].copy_from_slice(row);
                    }
                }
                // A missing state row is refused by `encode_actions` (length 0).
                let state = low
                    .state
                    .get(t * ACTION_DIM..(t + 1) * ACTION_DIM)
                    .unwrap_or(&[]);
                stats.encode_actions(meta.embodiment, state, &mut chunk)?;
                for j in frames - t..h {
                    chunk[j * ACTION_DIM..(j + 1) * ACTION_DIM].fill(0.0);
                }
                chunks.push(chunk);
            }
        }
    }
    let text_tok = if text.iter().all(|t| t.is_empty()) {
        TextTokenizer::bytes_only()
    } else {
        TextTokenizer::train(text.iter().map(|s| s.as_str()), text_vocab(cfg))?
    };
    let fast_cfg = fast_config(cfg);
    if chunks.is_empty() {
        chunks.push(vec![0.0; h * ACTION_DIM]);
    }
    let fast = FastTokenizer::train(chunks.iter().map(|c| c.as_slice()), fast_cfg)?;
    Ok(Tokenizers::new(
        text_tok,
        LocationTokenizer::default(),
        fast,
    ))
}

/// Prepares the job's data under `run_dir/prepared` (see the module docs): reuses the cached
/// statistics and tokenizers when their fingerprint matches the data and recipe, otherwise
/// computes and writes them. `sources` are the plan's (name, directory) pairs; each name must
/// be a [`Source`] name.
pub fn prepare(
    sources: &[(String, PathBuf)],
    run_dir: &Path,
    cfg: &ModelConfig,
) -> Result<Prepared, DataError> {
    let all: Vec<String> = sources.iter().map(|(n, _)| n.clone()).collect();
    prepare_with(sources, &all, run_dir, cfg, None)
}

/// The statistics and tokenizers a fine-tuned job keeps from the checkpoint it starts from
/// (`ModelPlan::init_from`), as the JSON the checkpoint carries: the weights were trained
/// against them, so the job's own data must not re-derive them.
#[derive(Debug, Clone, PartialEq)]
pub struct Inherited {
    /// `norm_stats.json`.
    pub norm_json: String,
    /// The tokenizers' JSON.
    pub tokenizers_json: String,
}

/// As [`prepare`], with the normalisation statistics of each embodiment the `stats_from`
/// sources cover taken from their episodes alone
/// ([`joyra_sampler::index::compute_stats_from`]; every source listed: all the data), or,
/// with `inherited`, the statistics and tokenizers given (the data is still indexed).
pub fn prepare_with(
    sources: &[(String, PathBuf)],
    stats_from: &[String],
    run_dir: &Path,
    cfg: &ModelConfig,
    inherited: Option<&Inherited>,
) -> Result<Prepared, DataError> {
    let mut kinds = Vec::with_capacity(sources.len());
    for (name, dir) in sources {
        let s = Source::from_name(name).ok_or_else(|| DataError::UnknownSource {
            name: name.clone(),
            dir: dir.clone(),
        })?;
        kinds.push(s);
    }
    let mut stats_kinds = Vec::with_capacity(stats_from.len());
    for name in stats_from {
        let s = sources
            .iter()
            .zip(&kinds)
            .find(|((n, _), _)| n == name)
            .map(|(_, &k)| k)
            .ok_or_else(|| DataError::StatsSource {
                name: name.clone(),
                sources: sources
                    .iter()
                    .map(|(n, _)| n.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })?;
        stats_kinds.push(s);
    }
    // Only a strict subset changes the statistics (and the fingerprint).
    let stats_subset = stats_kinds.len() < kinds.len() && !stats_kinds.is_empty();
    let prepared = run_dir.join("prepared");
    let combined = prepared.join("data");
    gather(sources, &combined)?;
    // Ranks sharing the run directory index it at once; the index's cache file is renamed
    // into place, so a rank that loses that race tries again.
    let mut attempt = 0;
    let index = loop {
        match DatasetIndex::build(&combined, false) {
            Ok(i) => break i,
            Err(joyra_sampler::IndexError::Io { .. }) if attempt < 5 => {
                attempt += 1;
                std::thread::sleep(std::time::Duration::from_millis(50 * attempt));
            }
            Err(e) => return Err(e.into()),
        }
    };
    let specs: Vec<SourceSpec> = sources
        .iter()
        .zip(&kinds)
        .map(|((name, _), &s)| SourceSpec {
            name: name.clone(),
            len: index.source_len(s),
            policy: ExhaustPolicy::Repeat,
            fingerprint: index.source_fingerprint(s),
        })
        .collect();
    let mut h = sha2::Sha256::new();
    h.update(PREPARE_VERSION.to_le_bytes());
    h.update(cfg.flow.horizon.to_le_bytes());
    if cfg.flow.per_step_action_stats {
        // Only then, so that the fingerprints of pooled preparations stay as they were.
        h.update(b"per-step action stats");
    }
    if stats_subset {
        h.update(b"statistics from");
        for s in &stats_kinds {
            h.update(s.name().as_bytes());
            h.update([0]);
        }
    }
    if let Some(i) = inherited {
        h.update(b"inherited statistics and tokenizers");
        h.update(sha2::Sha256::digest(i.norm_json.as_bytes()));
        h.update(sha2::Sha256::digest(i.tokenizers_json.as_bytes()));
    }
    h.update(text_vocab(cfg).to_le_bytes());
    h.update(fast_config(cfg).vocab_size.to_le_bytes());
    for s in &specs {
        h.update(s.name.as_bytes());
        h.update([0]);
        h.update(s.fingerprint.as_bytes());
    }
    let fingerprint = hex::encode(h.finalize());
    let (norm_path, tok_path, fp_path) = (
        prepared.join(NORM_STATS_FILE),
        prepared.join(TOKENIZERS_FILE),
        prepared.join(FINGERPRINT_FILE),
    );
    let cached = std::fs::read_to_string(&fp_path)
        .ok()
        .filter(|f| f.trim() == fingerprint)
        .and_then(|_| {
            let n = std::fs::read_to_string(&norm_path).ok()?;
            let t = std::fs::read_to_string(&tok_path).ok()?;
            Some((n, t))
        });
    let (stats, tokenizers, norm_json, tokenizers_json) = match (cached, inherited) {
        (Some((n, t)), _) => {
            let stats = NormStats::from_json(&n)?;
            let tok = Tokenizers::from_json(&t)?;
            tracing::info!(dir = %prepared.display(), "reusing prepared statistics and tokenizers");
            (stats, tok, n, t)
        }
        (None, Some(i)) => {
            let stats = NormStats::from_json(&i.norm_json)?;
            let tok = Tokenizers::from_json(&i.tokenizers_json)?;
            tracing::info!(dir = %prepared.display(), "statistics and tokenizers inherited from the initial checkpoint");
            write_atomic(&norm_path, i.norm_json.as_bytes())?;
            write_atomic(&tok_path, i.tokenizers_json.as_bytes())?;
            write_atomic(&fp_path, fingerprint.as_bytes())?;
            (stats, tok, i.norm_json.clone(), i.tokenizers_json.clone())
        }
        (None, None) => {
            tracing::info!(dir = %prepared.display(), "computing statistics and training tokenizers");
            let stats = if stats_subset {
                compute_stats_from(
                    &index,
                    Some(cfg.flow.horizon),
                    cfg.flow.per_step_action_stats,
                    &stats_kinds,
                )?
            } else if cfg.flow.per_step_action_stats {
                compute_stats_per_step(&index, cfg.flow.horizon)?
            } else {
                compute_stats_with(&index, Some(cfg.flow.horizon))?
            };
            let tok = train_tokenizers(&index, &stats, cfg)?;
            let (n, t) = (stats.to_json()?, tok.to_json()?);
            write_atomic(&norm_path, n.as_bytes())?;
            write_atomic(&tok_path, t.as_bytes())?;
            write_atomic(&fp_path, fingerprint.as_bytes())?;
            (stats, tok, n, t)
        }
    };
    Ok(Prepared {
        training_seeds: index.seeds(),
        index: Arc::new(index),
        stats: Arc::new(stats),
        tokenizers: Arc::new(tokenizers),
        sources: specs,
        fingerprint,
        norm_json,
        tokenizers_json,
    })
}

/// What one stage asks of its examples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageNeeds {
    /// FAST action tokens in the targets (stage 1).
    pub fast_targets: bool,
    /// The stage's oversampling of episodes' first ticks (`StagePlan::early_frames`).
    pub early_frames: Option<joyra_wire::EarlyFrames>,
}

/// The real [`ExampleSource`]: reads a sample's frame (images, normalised state and action
/// chunk, instruction, subtask, VQA) through the sampler's [`SampleReader`] (which keeps its
/// open [`EpisodeFile`]s) and builds the model's example with the job's tokenizers. The
/// example of a [`SampleRef`] depends on nothing else: deterministic.
pub struct DatasetExamples {
    reader: Mutex<SampleReader>,
    tokenizers: Arc<Tokenizers>,
    limits: ExampleLimits,
    n_cameras: usize,
    subtask_text: bool,
    state_len: usize,
    /// The statistics and the step of the keypose prior (`ModelConfig::keypose_prior_m_per_step`),
    /// and the chunk's horizon; `None` without it.
    prior: Option<(Arc<NormStats>, PriorSpeed, usize)>,
}

impl DatasetExamples {
    /// Examples for `sampler`'s sources from `prepared`, shaped for `cfg`.
    pub fn new(
        prepared: &Prepared,
        sampler: &MixtureSampler,
        cfg: &ModelConfig,
        needs: StageNeeds,
    ) -> Result<Self, DataError> {
        let reader = SampleReader::new(
            prepared.index.clone(),
            prepared.stats.clone(),
            sampler,
            cfg.flow.horizon,
        )?
        .with_state_history(cfg.expert.state_history, cfg.expert.state_history_stride)
        // The next-keypose label, only for a model that has the auxiliary head or the fitted
        // pixel read-out (`ModelConfig::pixel_ridge`, fitted on it).
        .with_keyposes(cfg.readouts.keypose.weight > 0.0 || cfg.readouts.pixel_ridge.frames > 0)
        // The keyframes, only for a model with their read-out (fitted on first frames).
        .with_keyframes(cfg.readouts.pixel_ridge.keyframes > 0)
        // The rotations, only for a keypose prior that turns the hands too.
        .with_key_rotations(cfg.readouts.action_prior.rad_per_step.is_some())
        // All of them at the demonstration's waypoints, not only its toggles.
        .with_waypoints(cfg.readouts.pixel_ridge.waypoints);
        let reader = match needs.early_frames {
            Some(e) => reader.with_early_frames(e.ticks as usize, e.fraction),
            None => reader,
        };
        Ok(DatasetExamples {
            reader: Mutex::new(reader),
            tokenizers: prepared.tokenizers.clone(),
            limits: ExampleLimits {
                image_size: cfg.backbone.image_size,
                with_fast: needs.fast_targets,
                max_prefix: cfg.backbone.max_prefix_tokens,
                max_target: cfg.backbone.max_target_tokens.max(3),
            },
            n_cameras: cfg.backbone.n_cameras,
            subtask_text: cfg.backbone.subtask_text,
            state_len: cfg.state_len(),
            prior: PriorSpeed::of(cfg)
                .map(|speed| (prepared.stats.clone(), speed, cfg.flow.horizon)),
        })
    }
}

impl ExampleSource for DatasetExamples {
    fn example(&self, s: &SampleRef) -> Result<Example, TrainError> {
        let bad = |what: String| TrainError::Example { sample: *s, what };
        let sample = {
            let mut reader = self
                .reader
                .lock()
                .map_err(|_| bad("the sample reader's lock is poisoned".into()))?;
            reader.read(0, *s).map_err(|e| bad(e.to_string()))?
        };
        if sample.images.is_empty() {
            return Err(bad(format!(
                "episode {} frame {} has no camera images",
                sample.episode_id, sample.frame
            )));
        }
        // The model's first n_cameras views (the policy at inference takes the same); an
        // episode with fewer views repeats its last one.
        let images: Vec<ImageInput<'_>> = (0..self.n_cameras)
            .map(|i| {
                let im = &sample.images[i.min(sample.images.len() - 1)];
                ImageInput {
                    width: im.width,
                    height: im.height,
                    rgb: &im.rgb,
                }
            })
            .collect();
        let vqa = if sample.vqa.is_empty() {
            None
        } else {
            let q = &sample.vqa[((s.index ^ s.epoch) % sample.vqa.len() as u64) as usize];
            Some((q.question.as_str(), q.answer.as_str()))
        };
        let actions = if sample.actions.is_empty() {
            None
        } else {
            Some((sample.actions.as_slice(), sample.action_mask.as_slice()))
        };
        // A policy without subtask text (`ModelConfig::subtask_text`) never sees one.
        let subtask =
            (self.subtask_text && !sample.subtask.is_empty()).then_some(sample.subtask.as_str());
        let state_zero;
        // A sample without a full state (web, with motions asked for) gets zeros.
        let state: &[f32] = if sample.state.len() == self.state_len {
            &sample.state
        } else {
            state_zero = vec![0.0f32; self.state_len];
            &state_zero
        };
        let input = ExampleInput {
            images: &images,
            instruction: &sample.instruction,
            subtask,
            vqa: if actions.is_none() { vqa } else { None },
            state,
            actions,
        };
        let mut example = self
            .tokenizers
            .build_example(&input, &self.limits)
            .map_err(|e| {
                bad(format!(
                    "episode {} frame {}: {e}",
                    sample.episode_id, sample.frame
                ))
            })?;
        // The auxiliary keypose head's label (empty unless the reader was asked for it).
        example.keypose = sample.keypose;
        example.keypose_mask = sample.keypose_mask;
        example.keyframes = sample.keyframes;
        example.keypose_rotation = sample.key_rotation;
        // The keypose prior from the label, for a sample with actions to learn.
        if let (Some((stats, speed, horizon)), false) = (&self.prior, example.actions.is_empty()) {
            example.action_prior = keypose_prior(
                stats,
                sample.embodiment,
                &example.keypose,
                &example.keypose_mask,
                &example.keypose_rotation,
                *horizon,
                *speed,
            )
            .map_err(|e| {
                bad(format!(
                    "episode {} frame {}: {e}",
                    sample.episode_id, sample.frame
                ))
            })?;
        }
        Ok(example)
    }
}
