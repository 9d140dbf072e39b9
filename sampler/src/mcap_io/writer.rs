//! [`EpisodeWriter`]: many episodes into one MCAP file, small channels first, then images.

use super::*;

/// Writes many episodes into one MCAP file: `create` → `write_episode` (many times) → `finish`.
pub struct EpisodeWriter {
    path: PathBuf,
    inner: mcap::Writer<BufWriter<File>>,
    schemas: HashMap<ChannelKind, u16>,
    episodes: HashSet<String>,
}

impl EpisodeWriter {
    /// Create (truncate) `path` with default options.
    pub fn create(path: impl AsRef<Path>) -> Result<EpisodeWriter, McapIoError> {
        EpisodeWriter::create_with(path, WriterOptions::default())
    }

    /// Create (truncate) `path` with explicit options.
    pub fn create_with(
        path: impl AsRef<Path>,
        options: WriterOptions,
    ) -> Result<EpisodeWriter, McapIoError> {
        let path = path.as_ref().to_path_buf();
        let file = File::create(&path).map_err(|source| McapIoError::Io {
            path: path.clone(),
            source,
        })?;
        let mut opts = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(options.chunk_bytes))
            .profile("")
            .library("joyra-sampler");
        if let Some(level) = options.zstd_level {
            opts = opts.compression_level(level);
        }
        let mut inner = opts.create(BufWriter::new(file)).map_err(mcap_err(&path))?;
        let mut schemas = HashMap::new();
        for kind in ChannelKind::ALL {
            let id = inner
                .add_schema(
                    kind.schema_name(),
                    "jsonschema",
                    schema_json(kind).as_bytes(),
                )
                .map_err(mcap_err(&path))?;
            schemas.insert(kind, id);
        }
        Ok(EpisodeWriter {
            path,
            inner,
            schemas,
            episodes: HashSet::new(),
        })
    }

    fn invalid(&self, episode: &str, what: impl Into<String>) -> McapIoError {
        McapIoError::InvalidEpisode {
            path: self.path.clone(),
            episode: episode.to_string(),
            what: what.into(),
        }
    }

    fn validate(&self, ep: &Episode) -> Result<(), McapIoError> {
        let id = &ep.meta.episode_id;
        check_topic_safe(id).map_err(|w| self.invalid(id, w))?;
        if self.episodes.contains(id) {
            return Err(self.invalid(id, "episode_id already written to this file"));
        }
        if ep.frames.is_empty() {
            return Err(self.invalid(id, "episode has no frames"));
        }
        if ep.meta.action_mask.len() != VECTOR_LEN {
            return Err(self.invalid(
                id,
                format!(
                    "action_mask has {} entries, want {VECTOR_LEN}",
                    ep.meta.action_mask.len()
                ),
            ));
        }
        let mut names = HashSet::new();
        for cam in &ep.meta.cameras {
            check_topic_safe(&cam.name)
                .map_err(|w| self.invalid(id, format!("camera name: {w}")))?;
            if !names.insert(cam.name.as_str()) {
                return Err(self.invalid(id, format!("camera {:?} listed twice", cam.name)));
            }
        }
        let mut last_ts = None;
        for (k, f) in ep.frames.iter().enumerate() {
            if f.state.len() != VECTOR_LEN || f.action.len() != VECTOR_LEN {
                return Err(self.invalid(
                    id,
                    format!(
                        "frame {k}: state has {} and action {} values, want {VECTOR_LEN}",
                        f.state.len(),
                        f.action.len()
                    ),
                ));
            }
            if let Some(prev) = last_ts {
                if f.timestamp_ns <= prev {
                    return Err(self.invalid(
                        id,
                        format!("frame {k}: timestamp {} not after {prev}", f.timestamp_ns),
                    ));
                }
            }
            last_ts = Some(f.timestamp_ns);
            if f.images.len() != ep.meta.cameras.len() {
                return Err(self.invalid(
                    id,
                    format!(
                        "frame {k}: {} images for {} cameras",
                        f.images.len(),
                        ep.meta.cameras.len()
                    ),
                ));
            }
            for (img, cam) in f.images.iter().zip(&ep.meta.cameras) {
                if img.camera != cam.name {
                    return Err(self.invalid(
                        id,
                        format!(
                            "frame {k}: image of camera {:?} where {:?} was expected",
                            img.camera, cam.name
                        ),
                    ));
                }
                let want = img.width as usize * img.height as usize * 3;
                if img.rgb.len() != want {
                    return Err(self.invalid(
                        id,
                        format!(
                            "frame {k}: camera {:?}: {} bytes for {}x{} RGB8 (want {want})",
                            img.camera,
                            img.rgb.len(),
                            img.width,
                            img.height
                        ),
                    ));
                }
            }
        }
        for (i, q) in ep.vqa.iter().enumerate() {
            if q.frame >= ep.frames.len() {
                return Err(self.invalid(
                    id,
                    format!("vqa pair {i}: frame {} of {}", q.frame, ep.frames.len()),
                ));
            }
        }
        Ok(())
    }

    fn channel(
        &mut self,
        ep: &str,
        kind: ChannelKind,
        suffix: &str,
        camera: Option<&str>,
    ) -> Result<u16, McapIoError> {
        let mut meta = BTreeMap::new();
        meta.insert("episode_id".to_string(), ep.to_string());
        meta.insert("kind".to_string(), kind.name().to_string());
        if let Some(c) = camera {
            meta.insert("camera".to_string(), c.to_string());
        }
        let topic = format!("{TOPIC_PREFIX}{ep}/{suffix}");
        let schema = self.schemas[&kind];
        self.inner
            .add_channel(schema, &topic, "json", &meta)
            .map_err(mcap_err(&self.path))
    }

    fn put(
        &mut self,
        channel: u16,
        sequence: u64,
        log_time: u64,
        data: &[u8],
    ) -> Result<(), McapIoError> {
        let sequence = u32::try_from(sequence).map_err(|_| McapIoError::Corrupt {
            path: self.path.clone(),
            what: format!("sequence {sequence} does not fit MCAP's u32"),
        })?;
        let header = MessageHeader {
            channel_id: channel,
            sequence,
            log_time,
            publish_time: log_time,
        };
        self.inner
            .write_to_known_channel(&header, data)
            .map_err(mcap_err(&self.path))
    }

    /// Append one episode. Errors if it is inconsistent (vector lengths, image sizes,
    /// non-increasing timestamps, duplicate id, VQA frame out of range); nothing is written then.
    pub fn write_episode(&mut self, ep: &Episode) -> Result<(), McapIoError> {
        self.validate(ep)?;
        let id = ep.meta.episode_id.clone();
        let meta = &ep.meta;
        let mut md = BTreeMap::new();
        md.insert(
            "meta".to_string(),
            String::from_utf8(json_bytes(meta)).unwrap_or_default(),
        );
        md.insert("episode_id".to_string(), id.clone());
        md.insert("source".to_string(), meta.source.name().to_string());
        md.insert("embodiment".to_string(), meta.embodiment.name().to_string());
        md.insert("task".to_string(), meta.task.clone());
        md.insert("seed".to_string(), meta.seed.to_string());
        md.insert("setting".to_string(), meta.setting.clone());
        md.insert("control_hz".to_string(), meta.control_hz.to_string());
        md.insert("frames".to_string(), ep.frames.len().to_string());
        md.insert("vqa_pairs".to_string(), ep.vqa.len().to_string());
        md.insert(
            "cameras".to_string(),
            String::from_utf8(json_bytes(&meta.cameras)).unwrap_or_default(),
        );
        self.inner
            .write_metadata(&Metadata {
                name: EPISODE_METADATA_NAME.to_string(),
                metadata: md,
            })
            .map_err(mcap_err(&self.path))?;

        let t0 = ep.frames[0].timestamp_ns;
        let ch_instr = self.channel(&id, ChannelKind::Instruction, "instruction", None)?;
        let ch_mask = self.channel(&id, ChannelKind::ActionMask, "action_mask", None)?;
        let ch_state = self.channel(&id, ChannelKind::State, "state", None)?;
        let ch_action = self.channel(&id, ChannelKind::Action, "action", None)?;
        let ch_subtask = self.channel(&id, ChannelKind::Subtask, "subtask", None)?;
        let ch_vqa = if ep.vqa.is_empty() {
            None
        } else {
            Some(self.channel(&id, ChannelKind::Vqa, "vqa", None)?)
        };
        let mut ch_cams = Vec::with_capacity(meta.cameras.len());
        for cam in &meta.cameras {
            ch_cams.push(self.channel(
                &id,
                ChannelKind::Image,
                &format!("camera/{}", cam.name),
                Some(&cam.name),
            )?);
        }

        self.put(
            ch_instr,
            0,
            t0,
            &json_bytes(&TextMsg {
                timestamp: Time::from_ns(t0),
                text: meta.instruction.clone(),
            }),
        )?;
        self.put(
            ch_mask,
            0,
            t0,
            &json_bytes(&MaskMsg {
                timestamp: Time::from_ns(t0),
                mask: meta.action_mask.clone(),
            }),
        )?;
        for (k, f) in ep.frames.iter().enumerate() {
            let ts = Time::from_ns(f.timestamp_ns);
            self.put(
                ch_state,
                k as u64,
                f.timestamp_ns,
                &json_bytes(&VectorMsg {
                    timestamp: ts,
                    frame: k as u64,
                    values: f.state.clone(),
                }),
            )?;
        }
        for (k, f) in ep.frames.iter().enumerate() {
            let ts = Time::from_ns(f.timestamp_ns);
            self.put(
                ch_action,
                k as u64,
                f.timestamp_ns,
                &json_bytes(&VectorMsg {
                    timestamp: ts,
                    frame: k as u64,
                    values: f.action.clone(),
                }),
            )?;
        }
        for (k, f) in ep.frames.iter().enumerate() {
            let ts = Time::from_ns(f.timestamp_ns);
            self.put(
                ch_subtask,
                k as u64,
                f.timestamp_ns,
                &json_bytes(&SubtaskMsg {
                    timestamp: ts,
                    frame: k as u64,
                    text: f.subtask.clone(),
                }),
            )?;
        }
        if let Some(ch) = ch_vqa {
            for (i, q) in ep.vqa.iter().enumerate() {
                let t = ep.frames[q.frame].timestamp_ns;
                let msg = VqaMsg {
                    timestamp: Time::from_ns(t),
                    frame: q.frame as u64,
                    question: q.question.clone(),
                    answer: q.answer.clone(),
                };
                self.put(ch, i as u64, t, &json_bytes(&msg))?;
            }
        }
        let b64 = base64::engine::general_purpose::STANDARD;
        for (k, f) in ep.frames.iter().enumerate() {
            for (img, &ch) in f.images.iter().zip(&ch_cams) {
                let msg = RawImageMsg {
                    timestamp: Time::from_ns(f.timestamp_ns),
                    frame_id: img.camera.clone(),
                    width: img.width,
                    height: img.height,
                    encoding: "rgb8".to_string(),
                    step: img.width * 3,
                    data: b64.encode(&img.rgb),
                };
                self.put(ch, k as u64, f.timestamp_ns, &json_bytes(&msg))?;
            }
        }
        self.episodes.insert(id);
        Ok(())
    }

    /// Write the summary section and flush. The file is complete only after this.
    pub fn finish(mut self) -> Result<(), McapIoError> {
        self.inner.finish().map_err(mcap_err(&self.path))?;
        let buf = self.inner.into_inner();
        let file = buf.into_inner().map_err(|e| McapIoError::Io {
            path: self.path.clone(),
            source: e.into_error(),
        })?;
        file.sync_all().map_err(|source| McapIoError::Io {
            path: self.path.clone(),
            source,
        })
    }
}
