//! [`EpisodeFile`]: an opened, memory-mapped episode file with an index of every message,
//! checked on open; every failure is a [`McapIoError`] naming the file.

use super::*;

/// Where one message lies: chunk number (into the summary's chunk indexes) and byte offset in
/// the chunk's uncompressed records.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct MsgLoc {
    chunk: u32,
    offset: u64,
}

/// The channels of one episode in a file and the location of each of their messages.
#[derive(Debug, Clone)]
struct EpisodeChannels {
    meta: EpisodeMeta,
    frames: usize,
    vqa_pairs: usize,
    state: Vec<MsgLoc>,
    action: Vec<MsgLoc>,
    subtask: Vec<MsgLoc>,
    instruction: Vec<MsgLoc>,
    mask: Vec<MsgLoc>,
    vqa: Vec<MsgLoc>,
    /// Per camera, in the order of `meta.cameras`.
    images: Vec<Vec<MsgLoc>>,
}

/// State, action and subtask text of a whole episode: what the loader keeps per episode.
#[derive(Debug, Clone, PartialEq)]
pub struct LowDim {
    /// `frames × VECTOR_LEN` row-major.
    pub state: Vec<f32>,
    /// `frames × VECTOR_LEN` row-major.
    pub action: Vec<f32>,
    /// Subtask text per frame.
    pub subtask: Vec<String>,
    /// VQA pairs of the episode.
    pub vqa: Vec<VqaPair>,
}

/// An opened (memory-mapped) episode file: its summary, its episodes and an index of every
/// message's location, so a random frame read decompresses one chunk (cached, last few).
pub struct EpisodeFile {
    path: PathBuf,
    map: memmap2::Mmap,
    chunks: Vec<mcap::records::ChunkIndex>,
    episodes: Vec<EpisodeChannels>,
    by_id: HashMap<String, usize>,
    cache: Mutex<Vec<(u32, Arc<Vec<u8>>)>>,
}

const CHUNK_CACHE: usize = 4;

impl std::fmt::Debug for EpisodeFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeFile")
            .field("path", &self.path)
            .field("episodes", &self.episodes.len())
            .finish()
    }
}

impl EpisodeFile {
    /// Open and check `path`: MCAP magic and summary, one Metadata record per episode, every
    /// required channel present with its schema and encoding, message counts matching the
    /// frame count. Does not decompress chunks (see [`EpisodeFile::verify`]).
    pub fn open(path: impl AsRef<Path>) -> Result<EpisodeFile, McapIoError> {
        let path = path.as_ref().to_path_buf();
        let file = File::open(&path).map_err(|source| McapIoError::Io {
            path: path.clone(),
            source,
        })?;
        let map = mmap_file(&file, &path)?;
        let summary = mcap::Summary::read(&map)
            .map_err(mcap_err(&path))?
            .ok_or(McapIoError::NoSummary { path: path.clone() })?;
        let corrupt = |what: String| McapIoError::Corrupt {
            path: path.clone(),
            what,
        };

        // Episodes from metadata records.
        let mut metas: Vec<(EpisodeMeta, usize, usize)> = Vec::new();
        for idx in &summary.metadata_indexes {
            if idx.name != EPISODE_METADATA_NAME {
                continue;
            }
            let md = mcap::read::metadata(&map, idx).map_err(mcap_err(&path))?;
            let meta_json = md.metadata.get("meta").ok_or_else(|| {
                corrupt(format!(
                    "metadata record at {} has no 'meta' key",
                    idx.offset
                ))
            })?;
            let meta: EpisodeMeta = serde_json::from_str(meta_json).map_err(|e| {
                corrupt(format!(
                    "metadata record at {}: bad episode meta: {e}",
                    idx.offset
                ))
            })?;
            let num = |key: &str| -> Result<usize, McapIoError> {
                md.metadata
                    .get(key)
                    .and_then(|v| v.parse().ok())
                    .ok_or_else(|| {
                        corrupt(format!(
                            "episode {:?}: metadata key {key:?} missing or not a number",
                            meta.episode_id
                        ))
                    })
            };
            let frames = num("frames")?;
            let vqa = num("vqa_pairs")?;
            metas.push((meta, frames, vqa));
        }
        if metas.is_empty() {
            return Err(corrupt(format!(
                "no '{EPISODE_METADATA_NAME}' metadata records: not a joyra episode file"
            )));
        }

        // Classify channels.
        let mut by_id = HashMap::new();
        let mut episodes = Vec::with_capacity(metas.len());
        for (meta, frames, vqa_pairs) in metas {
            if by_id
                .insert(meta.episode_id.clone(), episodes.len())
                .is_some()
            {
                return Err(corrupt(format!(
                    "episode {:?} appears twice",
                    meta.episode_id
                )));
            }
            let n_cams = meta.cameras.len();
            episodes.push(EpisodeChannels {
                meta,
                frames,
                vqa_pairs,
                state: vec![],
                action: vec![],
                subtask: vec![],
                instruction: vec![],
                mask: vec![],
                vqa: vec![],
                images: vec![vec![]; n_cams],
            });
        }
        // channel id -> (episode, kind, camera index)
        let mut chan_map: HashMap<u16, (usize, ChannelKind, usize)> = HashMap::new();
        for (id, ch) in &summary.channels {
            let Some(ep_id) = ch.metadata.get("episode_id") else {
                continue;
            };
            let Some(&e) = by_id.get(ep_id) else {
                return Err(corrupt(format!(
                    "channel {:?} belongs to episode {ep_id:?} that has no metadata record",
                    ch.topic
                )));
            };
            let bad = |what: String| McapIoError::BadChannel {
                path: path.clone(),
                episode: ep_id.clone(),
                what,
            };
            let kind_name = ch.metadata.get("kind").map(String::as_str).unwrap_or("");
            let kind = ChannelKind::from_name(kind_name).ok_or_else(|| {
                bad(format!(
                    "channel {:?}: unknown kind {kind_name:?}",
                    ch.topic
                ))
            })?;
            let schema_name = ch.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("");
            if schema_name != kind.schema_name() {
                return Err(bad(format!(
                    "channel {:?}: schema {schema_name:?}, want {:?}",
                    ch.topic,
                    kind.schema_name()
                )));
            }
            if ch.message_encoding != "json" {
                return Err(bad(format!(
                    "channel {:?}: message encoding {:?}, want \"json\"",
                    ch.topic, ch.message_encoding
                )));
            }
            let cam = if kind == ChannelKind::Image {
                let cam_name = ch.metadata.get("camera").cloned().unwrap_or_default();
                episodes[e]
                    .meta
                    .cameras
                    .iter()
                    .position(|c| c.name == cam_name)
                    .ok_or_else(|| {
                        bad(format!(
                            "channel {:?}: camera {cam_name:?} not in the episode's cameras",
                            ch.topic
                        ))
                    })?
            } else {
                0
            };
            chan_map.insert(*id, (e, kind, cam));
        }

        // Message locations from the chunk indexes' message indexes.
        let mut entries: HashMap<u16, Vec<(u64, u32, u64)>> = HashMap::new();
        for (ci, chunk) in summary.chunk_indexes.iter().enumerate() {
            if chunk.message_index_offsets.is_empty() {
                // A chunk holding only schema/channel records has no message index.
                continue;
            }
            let idx = summary
                .read_message_indexes(&map, chunk)
                .map_err(mcap_err(&path))?;
            for (ch, list) in idx {
                let v = entries.entry(ch.id).or_default();
                for m in list {
                    v.push((m.log_time, ci as u32, m.offset));
                }
            }
        }
        for (ch, mut list) in entries {
            let Some(&(e, kind, cam)) = chan_map.get(&ch) else {
                continue;
            };
            list.sort_unstable();
            let locs: Vec<MsgLoc> = list
                .into_iter()
                .map(|(_, chunk, offset)| MsgLoc { chunk, offset })
                .collect();
            let ep = &mut episodes[e];
            match kind {
                ChannelKind::Image => ep.images[cam] = locs,
                ChannelKind::State => ep.state = locs,
                ChannelKind::Action => ep.action = locs,
                ChannelKind::Subtask => ep.subtask = locs,
                ChannelKind::ActionMask => ep.mask = locs,
                ChannelKind::Instruction => ep.instruction = locs,
                ChannelKind::Vqa => ep.vqa = locs,
            }
        }
        for ep in &episodes {
            let bad = |what: String| McapIoError::BadChannel {
                path: path.clone(),
                episode: ep.meta.episode_id.clone(),
                what,
            };
            let check = |name: &str, got: usize, want: usize| {
                if got == want {
                    Ok(())
                } else if got == 0 {
                    Err(bad(format!(
                        "missing channel {name:?} (want {want} messages)"
                    )))
                } else {
                    Err(bad(format!(
                        "channel {name:?} has {got} messages, want {want}"
                    )))
                }
            };
            check("state", ep.state.len(), ep.frames)?;
            check("action", ep.action.len(), ep.frames)?;
            check("subtask", ep.subtask.len(), ep.frames)?;
            check("instruction", ep.instruction.len(), 1)?;
            check("action_mask", ep.mask.len(), 1)?;
            if ep.vqa_pairs > 0 {
                check("vqa", ep.vqa.len(), ep.vqa_pairs)?;
            }
            for (cam, locs) in ep.meta.cameras.iter().zip(&ep.images) {
                check(&format!("camera/{}", cam.name), locs.len(), ep.frames)?;
            }
            if ep.frames == 0 {
                return Err(bad("episode has no frames".into()));
            }
        }
        Ok(EpisodeFile {
            path,
            map,
            chunks: summary.chunk_indexes,
            episodes,
            by_id,
            cache: Mutex::new(Vec::new()),
        })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Size of the file in bytes.
    pub fn len_bytes(&self) -> u64 {
        self.map.len() as u64
    }

    /// Number of episodes.
    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Metadata of episode `e` (in file order).
    pub fn meta(&self, e: usize) -> Option<&EpisodeMeta> {
        self.episodes.get(e).map(|c| &c.meta)
    }

    /// Number of frames of episode `e`.
    pub fn num_frames(&self, e: usize) -> Option<usize> {
        self.episodes.get(e).map(|c| c.frames)
    }

    /// Position of the episode with this id.
    pub fn episode_index(&self, id: &str) -> Option<usize> {
        self.by_id.get(id).copied()
    }

    fn corrupt(&self, what: String) -> McapIoError {
        McapIoError::Corrupt {
            path: self.path.clone(),
            what,
        }
    }

    fn not_found(&self, what: String) -> McapIoError {
        McapIoError::NotFound {
            path: self.path.clone(),
            what,
        }
    }

    /// Decompress chunk `ci`, checking its CRC.
    fn decompress(&self, ci: u32) -> Result<Arc<Vec<u8>>, McapIoError> {
        if let Ok(cache) = self.cache.lock() {
            if let Some((_, data)) = cache.iter().find(|(c, _)| *c == ci) {
                return Ok(data.clone());
            }
        }
        let index = self
            .chunks
            .get(ci as usize)
            .ok_or_else(|| self.corrupt(format!("chunk {ci} out of range")))?;
        let start = index.chunk_start_offset as usize;
        let end = start
            .checked_add(index.chunk_length as usize)
            .filter(|&e| e <= self.map.len() && start + 9 <= e);
        let end = end.ok_or_else(|| {
            self.corrupt(format!(
                "chunk {ci} at {start} runs past the end of the file"
            ))
        })?;
        if self.map[start] != op::CHUNK {
            return Err(self.corrupt(format!("chunk {ci}: record at {start} is not a chunk")));
        }
        let record = mcap::parse_record(op::CHUNK, &self.map[start + 9..end])
            .map_err(|e| self.corrupt(format!("chunk {ci} at {start}: {e}")))?;
        let Record::Chunk { header, data } = record else {
            return Err(self.corrupt(format!("chunk {ci}: record at {start} is not a chunk")));
        };
        let size = usize::try_from(header.uncompressed_size).unwrap_or(usize::MAX);
        if size > (1 << 32) {
            return Err(self.corrupt(format!(
                "chunk {ci}: uncompressed size {size} is implausible"
            )));
        }
        let raw = match header.compression.as_str() {
            "zstd" => zstd::bulk::decompress(&data, size)
                .map_err(|e| self.corrupt(format!("chunk {ci}: zstd: {e}")))?,
            "" => data.to_vec(),
            other => {
                return Err(self.corrupt(format!("chunk {ci}: unsupported compression {other:?}")))
            }
        };
        if raw.len() != size {
            return Err(self.corrupt(format!(
                "chunk {ci}: {} bytes after decompression, header says {size}",
                raw.len()
            )));
        }
        if header.uncompressed_crc != 0 && crc32fast::hash(&raw) != header.uncompressed_crc {
            return Err(self.corrupt(format!("chunk {ci}: CRC mismatch")));
        }
        let raw = Arc::new(raw);
        if let Ok(mut cache) = self.cache.lock() {
            if cache.len() >= CHUNK_CACHE {
                cache.remove(0);
            }
            cache.push((ci, raw.clone()));
        }
        Ok(raw)
    }

    /// Decompress and CRC-check every chunk and walk its records: finds corruption that
    /// [`EpisodeFile::open`] (which reads only the summary) cannot see.
    pub fn verify(&self) -> Result<(), McapIoError> {
        for ci in 0..self.chunks.len() as u32 {
            let raw = self.decompress(ci)?;
            let mut pos = 0usize;
            while pos < raw.len() {
                let (_, next) =
                    record_at(&raw, pos).map_err(|w| self.corrupt(format!("chunk {ci}: {w}")))?;
                pos = next;
            }
        }
        Ok(())
    }

    fn message(&self, loc: MsgLoc) -> Result<Vec<u8>, McapIoError> {
        let raw = self.decompress(loc.chunk)?;
        let (body, _) = record_at(&raw, loc.offset as usize)
            .map_err(|w| self.corrupt(format!("chunk {}: {w}", loc.chunk)))?;
        match mcap::parse_record(op::MESSAGE, body) {
            Ok(Record::Message { data, .. }) => Ok(data.into_owned()),
            Ok(_) => Err(self.corrupt(format!(
                "chunk {} offset {}: not a message",
                loc.chunk, loc.offset
            ))),
            Err(e) => Err(self.corrupt(format!("chunk {} offset {}: {e}", loc.chunk, loc.offset))),
        }
    }

    fn decode<T: serde::de::DeserializeOwned>(
        &self,
        loc: MsgLoc,
        what: &str,
    ) -> Result<T, McapIoError> {
        let data = self.message(loc)?;
        serde_json::from_slice(&data).map_err(|e| self.corrupt(format!("{what}: bad JSON: {e}")))
    }

    fn ep(&self, e: usize) -> Result<&EpisodeChannels, McapIoError> {
        self.episodes
            .get(e)
            .ok_or_else(|| self.not_found(format!("episode #{e}")))
    }

    /// State, action, subtask text and VQA pairs of episode `e` (no images).
    pub fn read_lowdim(&self, e: usize) -> Result<LowDim, McapIoError> {
        let ep = self.ep(e)?;
        let id = &ep.meta.episode_id;
        let mut state = Vec::with_capacity(ep.frames * VECTOR_LEN);
        let mut action = Vec::with_capacity(ep.frames * VECTOR_LEN);
        let mut subtask = Vec::with_capacity(ep.frames);
        for k in 0..ep.frames {
            for (locs, out, name) in [
                (&ep.state, &mut state, "state"),
                (&ep.action, &mut action, "action"),
            ] {
                let m: VectorMsg =
                    self.decode(locs[k], &format!("episode {id:?} {name} frame {k}"))?;
                if m.frame != k as u64 || m.values.len() != VECTOR_LEN {
                    return Err(self.corrupt(format!(
                        "episode {id:?} {name} message {k}: frame {} with {} values",
                        m.frame,
                        m.values.len()
                    )));
                }
                out.extend_from_slice(&m.values);
            }
            let s: SubtaskMsg =
                self.decode(ep.subtask[k], &format!("episode {id:?} subtask frame {k}"))?;
            subtask.push(s.text);
        }
        let mut vqa = Vec::with_capacity(ep.vqa.len());
        for (i, &loc) in ep.vqa.iter().enumerate() {
            let m: VqaMsg = self.decode(loc, &format!("episode {id:?} vqa {i}"))?;
            let frame = usize::try_from(m.frame).ok().filter(|&f| f < ep.frames);
            let frame = frame.ok_or_else(|| {
                self.corrupt(format!(
                    "episode {id:?} vqa {i}: frame {} out of range",
                    m.frame
                ))
            })?;
            vqa.push(VqaPair {
                frame,
                question: m.question,
                answer: m.answer,
            });
        }
        Ok(LowDim {
            state,
            action,
            subtask,
            vqa,
        })
    }

    /// The images of frame `k` of episode `e`, one per camera in the order of the cameras.
    pub fn read_images(&self, e: usize, k: usize) -> Result<Vec<Image>, McapIoError> {
        let ep = self.ep(e)?;
        if k >= ep.frames {
            return Err(self.not_found(format!(
                "frame {k} in episode {:?} ({} frames)",
                ep.meta.episode_id, ep.frames
            )));
        }
        let b64 = base64::engine::general_purpose::STANDARD;
        let mut out = Vec::with_capacity(ep.images.len());
        for (cam, locs) in ep.meta.cameras.iter().zip(&ep.images) {
            let what = format!(
                "episode {:?} camera {:?} frame {k}",
                ep.meta.episode_id, cam.name
            );
            let m: RawImageMsg = self.decode(locs[k], &what)?;
            if m.encoding != "rgb8" {
                return Err(self.corrupt(format!("{what}: encoding {:?}, want rgb8", m.encoding)));
            }
            let rgb = b64
                .decode(m.data.as_bytes())
                .map_err(|err| self.corrupt(format!("{what}: bad base64: {err}")))?;
            if rgb.len() != m.width as usize * m.height as usize * 3 {
                return Err(self.corrupt(format!(
                    "{what}: {} bytes for {}x{}",
                    rgb.len(),
                    m.width,
                    m.height
                )));
            }
            out.push(Image {
                camera: cam.name.clone(),
                width: m.width,
                height: m.height,
                rgb,
            });
        }
        Ok(out)
    }

    /// Read the whole episode `e` back.
    pub fn read_episode(&self, e: usize) -> Result<Episode, McapIoError> {
        let ep = self.ep(e)?;
        let low = self.read_lowdim(e)?;
        let mut meta = ep.meta.clone();
        let instr: TextMsg = self.decode(ep.instruction[0], "instruction")?;
        meta.instruction = instr.text;
        let mask: MaskMsg = self.decode(ep.mask[0], "action_mask")?;
        if mask.mask.len() != VECTOR_LEN {
            return Err(self.corrupt(format!(
                "episode {:?}: action_mask has {} entries",
                meta.episode_id,
                mask.mask.len()
            )));
        }
        meta.action_mask = mask.mask;
        let mut frames = Vec::with_capacity(ep.frames);
        for k in 0..ep.frames {
            let ts: VectorMsg = self.decode(ep.state[k], "state")?;
            frames.push(Frame {
                timestamp_ns: ts
                    .timestamp
                    .sec
                    .saturating_mul(1_000_000_000)
                    .saturating_add(ts.timestamp.nsec as u64),
                images: self.read_images(e, k)?,
                state: low.state[k * VECTOR_LEN..(k + 1) * VECTOR_LEN].to_vec(),
                action: low.action[k * VECTOR_LEN..(k + 1) * VECTOR_LEN].to_vec(),
                subtask: low.subtask[k].clone(),
            });
        }
        Ok(Episode {
            meta,
            frames,
            vqa: low.vqa,
        })
    }

    /// Read every episode of the file, in file order.
    pub fn read_all(&self) -> Result<Vec<Episode>, McapIoError> {
        (0..self.episodes.len())
            .map(|e| self.read_episode(e))
            .collect()
    }
}

/// The record at `pos` of an uncompressed chunk: its body and the position after it.
fn record_at(raw: &[u8], pos: usize) -> Result<(&[u8], usize), String> {
    let head = raw
        .get(pos..pos + 9)
        .ok_or_else(|| format!("record header at {pos} past the end ({})", raw.len()))?;
    let mut len_bytes = [0u8; 8];
    len_bytes.copy_from_slice(&head[1..9]);
    let len = u64::from_le_bytes(len_bytes);
    let end = usize::try_from(len)
        .ok()
        .and_then(|l| (pos + 9).checked_add(l))
        .filter(|&e| e <= raw.len());
    let end = end.ok_or_else(|| {
        format!(
            "record at {pos} of length {len} runs past the chunk end ({})",
            raw.len()
        )
    })?;
    Ok((&raw[pos + 9..end], end))
}

/// Map a file read-only.
#[allow(unsafe_code)]
fn mmap_file(file: &File, path: &Path) -> Result<memmap2::Mmap, McapIoError> {
    // SAFETY: the mapping is read-only and data files are written once (by `EpisodeWriter`,
    // which finishes before anyone reads them) and never modified in place; a file changed
    // under a running reader is outside the contract (the index notices changed size/mtime).
    // Every offset read through the map is bounds-checked against its length.
    unsafe { memmap2::Mmap::map(file) }.map_err(|source| McapIoError::Io {
        path: path.to_path_buf(),
        source,
    })
}
