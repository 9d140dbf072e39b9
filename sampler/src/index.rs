//! The dataset index (`joyra data index DIR`) and the normalisation statistics
//! (`joyra data stats DIR`).
//!
//! The index scans `DIR/*.mcap` (sorted by name) into samples: one sample per frame of every
//! episode, grouped by [`Source`]; the `k`-th sample of a source is found by binary search over
//! per-episode prefix sums. Each file is opened, checked (channels, schemas, counts) and verified
//! (every chunk decompressed and CRC-checked); its sha256 is recorded. The result is cached in
//! `DIR/.joyra-index.json`, keyed per file by size + mtime (+ the sha256 recorded at indexing):
//! unchanged files are not read again, changed or new ones are, vanished ones drop out.
//! A bad file is an [`IndexError::BadFile`] naming it and what is wrong, unless `skip_bad`,
//! which records it in [`DatasetIndex::bad`] and keeps everything else.
//!
//! Statistics: one streaming pass over the state and action vectors of every non-web episode,
//! per embodiment and dimension: mean/std by Welford's update, and **exact** q01/q99 (all values
//! are kept per dimension and selected at the end, linear interpolation between order
//! statistics as numpy's default) — fine at our data sizes (8 bytes per frame per dimension).
//! Web (VQA) episodes carry placeholder vectors and are left out. Unrealised dimensions get
//! `DimStats::default()`.
//!
//! This module must not decide batches (the sampler does) nor decode images.

use crate::episode::Source;
use crate::mcap_io::{EpisodeFile, McapIoError};
use crate::mixture::{ExhaustPolicy, SourceSpec};
use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::normalize::{DimStats, EmbodimentStats, NormStats};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Name of the cache file written beside the data.
pub const INDEX_CACHE_NAME: &str = ".joyra-index.json";
const CACHE_VERSION: u32 = 2;

/// Errors of indexing and statistics; each names the file or directory.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum IndexError {
    /// The directory could not be listed, or the cache could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A data file is corrupt, truncated, of the wrong schema or missing a channel.
    #[error("bad data file {path}: {reason}")]
    BadFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Reading a file for statistics failed.
    #[error(transparent)]
    Read(#[from] McapIoError),
    /// A directory (and its subdirectories) holds no `.mcap` file.
    #[error("{0}: no .mcap files here or in its subdirectories (generate some with `joyra data generate --out DIR`)")]
    NoFiles(PathBuf),
    /// There is nothing to compute statistics from.
    #[error("{0}: no robot episodes to compute statistics from")]
    NoData(PathBuf),
    /// A sample index past the source's size.
    #[error("source {source_name}: sample {index} of {len}")]
    NoSample {
        /// The source.
        source_name: &'static str,
        /// The index asked for.
        index: u64,
        /// The source's size.
        len: u64,
    },
    /// Writing the statistics failed.
    #[error("stats: {0}")]
    Stats(String),
}

/// One episode in the index.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEntry {
    /// The episode id.
    pub episode_id: String,
    /// Its source.
    pub source: Source,
    /// Its embodiment.
    pub embodiment: Embodiment,
    /// Its task.
    pub task: String,
    /// Number of frames (= samples).
    pub frames: u64,
    /// The seed that generated the episode's scene (its split: [`crate::splits::Split::of`]).
    pub seed: u64,
}

/// One good file in the index.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    /// File name relative to the data directory.
    pub name: String,
    /// Size in bytes when indexed.
    pub size: u64,
    /// Modification time (ns since the epoch) when indexed.
    pub mtime_ns: u128,
    /// sha256 of the file's bytes.
    pub sha256: String,
    /// Its episodes, in file order.
    pub episodes: Vec<EpisodeEntry>,
}

/// A file that failed and was skipped (`--skip-bad`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BadFile {
    /// File name relative to the data directory.
    pub name: String,
    /// Size in bytes when checked.
    pub size: u64,
    /// Modification time (ns) when checked.
    pub mtime_ns: u128,
    /// What is wrong.
    pub reason: String,
}

/// Where a sample lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleLoc {
    /// Index into [`DatasetIndex::files`].
    pub file: usize,
    /// Episode index within the file.
    pub episode: usize,
    /// Frame within the episode.
    pub frame: usize,
}

#[derive(Debug, Clone, Default)]
struct SourceTable {
    /// (first sample, file, episode, frames), in order.
    runs: Vec<(u64, usize, usize, u64)>,
    len: u64,
}

/// The index of a data directory.
#[derive(Debug, Clone)]
pub struct DatasetIndex {
    /// The data directory.
    pub root: PathBuf,
    /// Good files, sorted by name.
    pub files: Vec<FileEntry>,
    /// Files skipped as bad.
    pub bad: Vec<BadFile>,
    /// Files read (not served from the cache) when this index was built.
    pub files_read: usize,
    /// Bytes read when this index was built.
    pub bytes_read: u64,
    tables: BTreeMap<Source, SourceTable>,
}

#[derive(Serialize, Deserialize)]
struct Cache {
    version: u32,
    files: Vec<FileEntry>,
    bad: Vec<BadFile>,
}

fn mtime_ns(meta: &std::fs::Metadata) -> u128 {
    meta.modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map(|d| d.as_nanos())
        .unwrap_or(0)
}

fn sha256_file(path: &Path) -> Result<String, std::io::Error> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize()))
}

fn index_file(path: &Path, name: &str, size: u64, mtime: u128) -> Result<FileEntry, String> {
    let f = EpisodeFile::open(path).map_err(|e| e.to_string())?;
    f.verify().map_err(|e| e.to_string())?;
    let sha256 = sha256_file(path).map_err(|e| e.to_string())?;
    let mut episodes = Vec::with_capacity(f.num_episodes());
    for e in 0..f.num_episodes() {
        let (Some(meta), Some(frames)) = (f.meta(e), f.num_frames(e)) else {
            continue;
        };
        episodes.push(EpisodeEntry {
            episode_id: meta.episode_id.clone(),
            source: meta.source,
            embodiment: meta.embodiment,
            task: meta.task.clone(),
            frames: frames as u64,
            seed: meta.seed,
        });
    }
    Ok(FileEntry {
        name: name.to_string(),
        size,
        mtime_ns: mtime,
        sha256,
        episodes,
    })
}

impl DatasetIndex {
    /// Index `dir`, reusing `dir/.joyra-index.json` for unchanged files and rewriting it.
    pub fn build(dir: impl AsRef<Path>, skip_bad: bool) -> Result<DatasetIndex, IndexError> {
        let root = dir.as_ref().to_path_buf();
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| IndexError::Io { path, source }
        };
        let mut names: Vec<String> = std::fs::read_dir(&root)
            .map_err(io(&root))?
            .filter_map(|e| e.ok())
            // A symbolic link counts as the file it points to.
            .filter(|e| std::fs::metadata(e.path()).is_ok_and(|m| m.is_file()))
            .filter_map(|e| e.file_name().into_string().ok())
            .filter(|n| n.ends_with(".mcap"))
            .collect();
        names.sort();
        let cache_path = root.join(INDEX_CACHE_NAME);
        let cache: Option<Cache> = std::fs::read(&cache_path)
            .ok()
            .and_then(|b| serde_json::from_slice::<Cache>(&b).ok())
            .filter(|c| c.version == CACHE_VERSION);
        let (cached_good, cached_bad): (BTreeMap<String, FileEntry>, BTreeMap<String, BadFile>) =
            match cache {
                Some(c) => (
                    c.files.into_iter().map(|f| (f.name.clone(), f)).collect(),
                    c.bad.into_iter().map(|f| (f.name.clone(), f)).collect(),
                ),
                None => Default::default(),
            };
        let mut stats = Vec::with_capacity(names.len());
        let mut total_new = 0u64;
        for n in &names {
            let p = root.join(n);
            let meta = std::fs::metadata(&p).map_err(io(&p))?;
            let (size, mtime) = (meta.len(), mtime_ns(&meta));
            let fresh = match (cached_good.get(n), cached_bad.get(n)) {
                (Some(c), _) if c.size == size && c.mtime_ns == mtime => false,
                (_, Some(c)) if c.size == size && c.mtime_ns == mtime => false,
                _ => true,
            };
            if fresh {
                total_new += size;
            }
            stats.push((n.clone(), size, mtime, fresh));
        }
        let bar = indicatif::ProgressBar::new(total_new);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "indexing {bar:30} {bytes}/{total_bytes} {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        if total_new == 0 {
            bar.finish_and_clear();
        }
        let mut files = Vec::new();
        let mut bad = Vec::new();
        let mut files_read = 0;
        for (n, size, mtime, fresh) in stats {
            let p = root.join(&n);
            let result = if fresh {
                bar.set_message(n.clone());
                files_read += 1;
                let r = index_file(&p, &n, size, mtime);
                bar.inc(size);
                r
            } else if let Some(c) = cached_good.get(&n) {
                Ok(c.clone())
            } else if let Some(c) = cached_bad.get(&n) {
                Err(c.reason.clone())
            } else {
                Err("internal: cache entry vanished".to_string())
            };
            match result {
                Ok(entry) => files.push(entry),
                Err(reason) => {
                    tracing::warn!(file = %p.display(), %reason, "bad data file");
                    bad.push(BadFile {
                        name: n,
                        size,
                        mtime_ns: mtime,
                        reason,
                    });
                }
            }
        }
        bar.finish_and_clear();
        let cache = Cache {
            version: CACHE_VERSION,
            files: files.clone(),
            bad: bad.clone(),
        };
        let tmp = root.join(format!("{INDEX_CACHE_NAME}.tmp"));
        // Plain data always serialises.
        let bytes = serde_json::to_vec_pretty(&cache).expect("index cache serialises");
        std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
        std::fs::rename(&tmp, &cache_path).map_err(io(&cache_path))?;
        if !skip_bad {
            if let Some(b) = bad.first() {
                return Err(IndexError::BadFile {
                    path: root.join(&b.name),
                    reason: b.reason.clone(),
                });
            }
        }
        let mut index = DatasetIndex {
            root,
            files,
            bad,
            files_read,
            bytes_read: total_new,
            tables: BTreeMap::new(),
        };
        index.build_tables();
        Ok(index)
    }

    fn build_tables(&mut self) {
        let mut tables: BTreeMap<Source, SourceTable> = Source::ALL
            .iter()
            .map(|&s| (s, SourceTable::default()))
            .collect();
        for (fi, f) in self.files.iter().enumerate() {
            for (ei, e) in f.episodes.iter().enumerate() {
                let t = tables.entry(e.source).or_default();
                t.runs.push((t.len, fi, ei, e.frames));
                t.len += e.frames;
            }
        }
        self.tables = tables;
    }

    /// Number of samples (frames) of `source`.
    pub fn source_len(&self, source: Source) -> u64 {
        self.tables.get(&source).map(|t| t.len).unwrap_or(0)
    }

    /// Total number of samples.
    pub fn len(&self) -> u64 {
        self.tables.values().map(|t| t.len).sum()
    }

    /// Whether the index holds no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The sample index of every episode's first frame in `source`, in index order.
    pub fn episode_starts(&self, source: Source) -> Vec<u64> {
        self.tables
            .get(&source)
            .map(|t| t.runs.iter().map(|r| r.0).collect())
            .unwrap_or_default()
    }

    /// Where the `index`-th sample of `source` lives.
    pub fn locate(&self, source: Source, index: u64) -> Result<SampleLoc, IndexError> {
        let len = self.source_len(source);
        let t = self.tables.get(&source).filter(|_| index < len);
        let t = t.ok_or(IndexError::NoSample {
            source_name: source.name(),
            index,
            len,
        })?;
        let run = t.runs.partition_point(|r| r.0 <= index) - 1;
        let (start, file, episode, _) = t.runs[run];
        Ok(SampleLoc {
            file,
            episode,
            frame: (index - start) as usize,
        })
    }

    /// Full path of file `i`.
    pub fn file_path(&self, i: usize) -> Option<PathBuf> {
        self.files.get(i).map(|f| self.root.join(&f.name))
    }

    /// The scene seeds of every episode in the index (every source).
    pub fn seeds(&self) -> crate::splits::SeedRanges {
        crate::splits::SeedRanges::from_seeds(
            self.files
                .iter()
                .flat_map(|f| f.episodes.iter().map(|e| e.seed)),
        )
    }

    /// A digest of the files and episodes that make up `source`.
    pub fn source_fingerprint(&self, source: Source) -> String {
        let mut h = Sha256::new();
        if let Some(t) = self.tables.get(&source) {
            for &(_, fi, ei, frames) in &t.runs {
                let f = &self.files[fi];
                h.update(f.sha256.as_bytes());
                h.update(f.episodes[ei].episode_id.as_bytes());
                h.update(frames.to_le_bytes());
            }
        }
        hex::encode(h.finalize())
    }

    /// Sampler sources for the four data sources, named by [`Source::name`], in
    /// [`Source::ALL`] order, with their sizes and fingerprints; `policy` per source (default
    /// repeat).
    pub fn source_specs(&self, policy: &BTreeMap<Source, ExhaustPolicy>) -> Vec<SourceSpec> {
        Source::ALL
            .iter()
            .map(|&s| SourceSpec {
                name: s.name().to_string(),
                len: self.source_len(s),
                policy: policy.get(&s).copied().unwrap_or_default(),
                fingerprint: self.source_fingerprint(s),
            })
            .collect()
    }

    /// Samples per (source, embodiment, task), for reports.
    pub fn summary(&self) -> BTreeMap<(Source, Embodiment, String), u64> {
        let mut out = BTreeMap::new();
        for f in &self.files {
            for e in &f.episodes {
                *out.entry((e.source, e.embodiment, e.task.clone()))
                    .or_insert(0) += e.frames;
            }
        }
        out
    }
}

/// Running statistics of one dimension: Welford mean/variance plus all values for exact
/// quantiles.
#[derive(Debug, Clone, Default)]
struct DimAcc {
    n: u64,
    mean: f64,
    m2: f64,
    values: Vec<f32>,
}

impl DimAcc {
    fn push(&mut self, x: f32) {
        self.n += 1;
        let d = x as f64 - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (x as f64 - self.mean);
        self.values.push(x);
    }

    fn finish(mut self) -> DimStats {
        if self.n == 0 {
            return DimStats::default();
        }
        self.values.sort_by(f32::total_cmp);
        let std = (self.m2 / self.n as f64).sqrt() as f32;
        DimStats {
            q01: quantile(&self.values, 0.01),
            q99: quantile(&self.values, 0.99),
            mean: self.mean as f32,
            std,
        }
    }
}

/// Quantile `q` of sorted values, linear interpolation between order statistics.
pub fn quantile(sorted: &[f32], q: f64) -> f32 {
    if sorted.is_empty() {
        return 0.0;
    }
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let f = pos - lo as f64;
    (sorted[lo] as f64 * (1.0 - f) + sorted[hi] as f64 * f) as f32
}

/// Per-embodiment, per-dimension q01/q99/mean/std of state and action over every non-web
/// episode of the index, in one pass; actions absolute.
pub fn compute_stats(index: &DatasetIndex) -> Result<NormStats, IndexError> {
    compute_stats_with(index, None)
}

/// Every frame `t` with this stride contributes its whole chunk's offsets to the relative
/// statistics (one in four keeps the value buffers at the size of the absolute pass's ×4).
const RELATIVE_FRAME_STRIDE: usize = 4;

/// As [`compute_stats`]; with `relative_horizon = Some(H)` the statistics are those of
/// [`NormStats::relative_actions`] chunks: on the arm-pose dimensions
/// ([`joyra_model::normalize::RELATIVE_DIMS`]) the offsets `a_{t+k} − s_t` for `k < H` (every
/// `RELATIVE_FRAME_STRIDE`th frame `t`), the other action dimensions as they are.
pub fn compute_stats_with(
    index: &DatasetIndex,
    relative_horizon: Option<usize>,
) -> Result<NormStats, IndexError> {
    stats_pass(index, relative_horizon, false, None)
}

/// As [`compute_stats_with`]`(index, Some(horizon))`, plus the statistics of the offsets at
/// each chunk step `k < horizon` alone ([`joyra_model::normalize::EmbodimentStats::action_steps`],
/// the normalisation of [`joyra_model::config::ModelConfig::per_step_action_stats`]).
pub fn compute_stats_per_step(
    index: &DatasetIndex,
    horizon: usize,
) -> Result<NormStats, IndexError> {
    stats_pass(index, Some(horizon), true, None)
}

/// As [`compute_stats_with`] (or, with `per_step`, [`compute_stats_per_step`]), but each
/// embodiment that episodes of `sources` cover takes its statistics from those episodes alone;
/// an embodiment they do not cover keeps the statistics of every source. This is openpi's
/// practice of normalising by the target data's statistics: the G1 gripper's clean sim
/// demonstrations move the hand ≈ 2.4 cm (1st–99th percentile) in the first step of a chunk,
/// the operator-driven real episodes of the same robot ≈ 9.8 cm, and pooled statistics would
/// scale a post-training run's first actions by the real data's spread.
pub fn compute_stats_from(
    index: &DatasetIndex,
    relative_horizon: Option<usize>,
    per_step: bool,
    sources: &[Source],
) -> Result<NormStats, IndexError> {
    let mut all = stats_pass(index, relative_horizon, per_step, None)?;
    let only = match stats_pass(index, relative_horizon, per_step, Some(sources)) {
        Err(IndexError::NoData(_)) => {
            let names: Vec<&str> = sources.iter().map(|s| s.name()).collect();
            return Err(IndexError::Stats(format!(
                "no episodes of the statistics sources [{}] under {}",
                names.join(", "),
                index.root.display()
            )));
        }
        other => other?,
    };
    for (emb, s) in only.embodiments {
        all.insert(emb, s);
    }
    Ok(all)
}

/// One pass over the episodes (those of `only`'s sources, when given): state, action
/// (pooled) and, with `per_step`, per-step relative statistics.
fn stats_pass(
    index: &DatasetIndex,
    relative_horizon: Option<usize>,
    per_step: bool,
    only: Option<&[Source]>,
) -> Result<NormStats, IndexError> {
    let relative = joyra_model::normalize::RELATIVE_DIMS;
    type Accs = (Vec<DimAcc>, Vec<DimAcc>, Vec<Vec<DimAcc>>);
    let mut acc: BTreeMap<Embodiment, Accs> = BTreeMap::new();
    let steps = if per_step {
        relative_horizon.unwrap_or(0)
    } else {
        0
    };
    let total: u64 = index.files.iter().map(|f| f.size).sum();
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template("stats {bar:30} {bytes}/{total_bytes} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    for entry in &index.files {
        if entry.episodes.iter().all(|e| e.source == Source::Web) {
            bar.inc(entry.size);
            continue;
        }
        let path = index.root.join(&entry.name);
        let file = EpisodeFile::open(&path)?;
        for (ei, e) in entry.episodes.iter().enumerate() {
            if e.source == Source::Web || only.is_some_and(|o| !o.contains(&e.source)) {
                continue;
            }
            let mask = e.embodiment.mask();
            let low = file.read_lowdim(ei)?;
            let (state_acc, action_acc, step_acc) = acc.entry(e.embodiment).or_insert_with(|| {
                (
                    vec![DimAcc::default(); ACTION_DIM],
                    vec![DimAcc::default(); ACTION_DIM],
                    vec![vec![DimAcc::default(); ACTION_DIM]; steps],
                )
            });
            for row in low.state.chunks_exact(ACTION_DIM) {
                for d in (0..ACTION_DIM).filter(|&d| mask[d]) {
                    state_acc[d].push(row[d]);
                }
            }
            match relative_horizon {
                None => {
                    for row in low.action.chunks_exact(ACTION_DIM) {
                        for d in (0..ACTION_DIM).filter(|&d| mask[d]) {
                            action_acc[d].push(row[d]);
                        }
                    }
                }
                Some(h) => {
                    let rows: Vec<&[f32]> = low.action.chunks_exact(ACTION_DIM).collect();
                    let states: Vec<&[f32]> = low.state.chunks_exact(ACTION_DIM).collect();
                    for (t, row) in rows.iter().enumerate() {
                        for d in (0..ACTION_DIM).filter(|&d| mask[d] && !relative.contains(&d)) {
                            action_acc[d].push(row[d]);
                        }
                        if !t.is_multiple_of(RELATIVE_FRAME_STRIDE) || t >= states.len() {
                            continue;
                        }
                        for (k, later) in rows.iter().skip(t).take(h).enumerate() {
                            for d in relative.clone().filter(|&d| mask[d]) {
                                let offset = later[d] - states[t][d];
                                action_acc[d].push(offset);
                                if let Some(step) = step_acc.get_mut(k) {
                                    step[d].push(offset);
                                }
                            }
                        }
                    }
                }
            }
        }
        bar.inc(entry.size);
    }
    bar.finish_and_clear();
    if acc.is_empty() {
        return Err(IndexError::NoData(index.root.clone()));
    }
    let mut stats = NormStats::new();
    stats.relative_actions = relative_horizon.is_some();
    for (emb, (s, a, steps)) in acc {
        let action: Vec<DimStats> = a.into_iter().map(DimAcc::finish).collect();
        // A step no frame reached (an episode shorter than the chunk everywhere) keeps the
        // pooled statistics; so do the dimensions that are not relative.
        let action_steps = steps
            .into_iter()
            .map(|step| {
                step.into_iter()
                    .enumerate()
                    .map(|(d, acc)| {
                        if acc.n == 0 || !relative.contains(&d) {
                            action[d]
                        } else {
                            acc.finish()
                        }
                    })
                    .collect()
            })
            .collect();
        stats.insert(
            emb,
            EmbodimentStats {
                state: s.into_iter().map(DimAcc::finish).collect(),
                action,
                action_steps,
            },
        );
    }
    stats
        .validate()
        .map_err(|e| IndexError::Stats(e.to_string()))?;
    Ok(stats)
}
