//! `joyra.EpisodeWriter`: one episode of any embodiment, frame by frame, into an MCAP file of
//! joyra's schema (what `joyra data generate` writes and `joyra data index` reads).

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Mutex;

use joyra_sampler::episode::{Episode, EpisodeMeta, Frame, Image, Source};
use joyra_sampler::mcap_io::EpisodeWriter as McapWriter;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::{image, vector};
use crate::embodiment::Embodiment;
use crate::{joyra_err, value_err};

struct Open {
    meta: EpisodeMeta,
    frames: Vec<Frame>,
}

/// Writes one episode of `embodiment` to `path` (an `.mcap` file): `add_frame` per control
/// tick, then `close()` (or use it as a context manager; an exception inside discards it).
#[pyclass(module = "joyra")]
pub struct EpisodeWriter {
    path: PathBuf,
    embodiment: Embodiment,
    open: Mutex<Option<Open>>,
}

#[pymethods]
impl EpisodeWriter {
    /// `EpisodeWriter(path, embodiment, instruction, task="custom", source="real",
    /// episode_id=None, seed=0, setting="easy")`. `path`'s directory must exist.
    #[new]
    #[pyo3(signature = (path, embodiment, instruction, task="custom", source="real", episode_id=None, seed=0, setting="easy"))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        path: PathBuf,
        embodiment: Embodiment,
        instruction: String,
        task: &str,
        source: &str,
        episode_id: Option<String>,
        seed: u64,
        setting: &str,
    ) -> PyResult<EpisodeWriter> {
        let source = Source::from_name(source).ok_or_else(|| {
            value_err(format!(
                "source {source:?}: one of \"web\", \"human\", \"sim\", \"real\""
            ))
        })?;
        if path.extension().and_then(|e| e.to_str()) != Some("mcap") {
            return Err(value_err(format!(
                "path {}: an episode file must end in .mcap",
                path.display()
            )));
        }
        let dir = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(std::path::Path::new("."));
        if !dir.is_dir() {
            return Err(pyo3::exceptions::PyFileNotFoundError::new_err(format!(
                "path {}: directory {} does not exist",
                path.display(),
                dir.display()
            )));
        }
        if embodiment.cameras.is_empty() {
            return Err(value_err(format!(
                "embodiment {:?} declares no camera",
                embodiment.rust.name()
            )));
        }
        let stem = path
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("episode")
            .to_string();
        let meta = EpisodeMeta {
            episode_id: episode_id.unwrap_or_else(|| format!("{}-{stem}", embodiment.rust.name())),
            source,
            embodiment: embodiment.rust,
            task: task.to_string(),
            seed,
            setting: setting.to_string(),
            instruction,
            control_hz: embodiment.control_hz,
            action_mask: embodiment.rust.mask().to_vec(),
            cameras: embodiment.cameras.clone(),
            embodiment_spec: embodiment.spec(),
        };
        Ok(EpisodeWriter {
            path,
            embodiment,
            open: Mutex::new(Some(Open {
                meta,
                frames: Vec::new(),
            })),
        })
    }

    /// Append one control tick: `images` {camera name: uint8 (H, W, 3)}, the robot's `state`
    /// and commanded `action` (float arrays of its declared lengths, finite), and the subtask
    /// being done. A `ValueError` names the field and frame of bad input.
    #[pyo3(signature = (images, state, action, subtask=None))]
    fn add_frame(
        &self,
        images: &Bound<'_, PyDict>,
        state: &Bound<'_, PyAny>,
        action: &Bound<'_, PyAny>,
        subtask: Option<String>,
    ) -> PyResult<()> {
        let mut guard = self
            .open
            .lock()
            .map_err(|_| joyra_err("writer lock poisoned"))?;
        let open = guard
            .as_mut()
            .ok_or_else(|| value_err("add_frame after close()"))?;
        let k = open.frames.len();
        let emb = &self.embodiment;
        let state = vector(state, "state", Some(k), emb.state.len())?;
        let action = vector(action, "action", Some(k), emb.action.len())?;
        let mut given: HashMap<String, Bound<'_, PyAny>> = HashMap::new();
        for (key, value) in images.iter() {
            let name: String = key
                .extract()
                .map_err(|_| value_err(format!("frame {k}: images keys must be camera names")))?;
            if !emb.cameras.iter().any(|c| c.name == name) {
                let names: Vec<&str> = emb.cameras.iter().map(|c| c.name.as_str()).collect();
                return Err(value_err(format!(
                    "frame {k}: images[{name:?}]: no such camera (declared: {names:?})"
                )));
            }
            given.insert(name, value);
        }
        let mut out = Vec::with_capacity(emb.cameras.len());
        for cam in &emb.cameras {
            let field = format!("images[{:?}]", cam.name);
            let obj = given
                .get(&cam.name)
                .ok_or_else(|| value_err(format!("frame {k}: {field} is missing")))?;
            let (width, height, rgb) = image(obj, &field, Some(k), Some((cam.height, cam.width)))?;
            out.push(Image {
                camera: cam.name.clone(),
                width,
                height,
                rgb,
            });
        }
        let timestamp_ns = (k as f64 * 1e9 / emb.control_hz).round() as u64;
        open.frames.push(Frame {
            timestamp_ns,
            images: out,
            state: Embodiment::to_unified(&emb.state, &state).to_vec(),
            action: Embodiment::to_unified(&emb.action, &action).to_vec(),
            subtask: subtask.unwrap_or_default(),
        });
        Ok(())
    }

    /// Frames added so far.
    #[getter]
    fn frames(&self) -> PyResult<usize> {
        let g = self
            .open
            .lock()
            .map_err(|_| joyra_err("writer lock poisoned"))?;
        Ok(g.as_ref().map_or(0, |o| o.frames.len()))
    }

    /// The file.
    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }

    /// Write the episode and finish the file (an episode needs at least one frame). A second
    /// call does nothing.
    fn close(&self, py: Python<'_>) -> PyResult<()> {
        let open = {
            let mut g = self
                .open
                .lock()
                .map_err(|_| joyra_err("writer lock poisoned"))?;
            match g.take() {
                Some(o) => o,
                None => return Ok(()),
            }
        };
        if open.frames.is_empty() {
            return Err(value_err(format!(
                "{}: the episode has no frames; nothing written",
                self.path.display()
            )));
        }
        let path = self.path.clone();
        py.detach(move || -> Result<(), joyra_sampler::mcap_io::McapIoError> {
            let ep = Episode {
                meta: open.meta,
                frames: open.frames,
                vqa: Vec::new(),
            };
            let mut w = McapWriter::create(&path)?;
            w.write_episode(&ep)?;
            w.finish()
        })
        .map_err(|e| match e {
            joyra_sampler::mcap_io::McapIoError::InvalidEpisode { .. } => value_err(e.to_string()),
            e => joyra_err(e),
        })
    }

    fn __enter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    /// Closes the writer; after an exception in the block, discards the episode instead.
    #[pyo3(signature = (exc_type=None, _exc=None, _tb=None))]
    fn __exit__(
        &self,
        py: Python<'_>,
        exc_type: Option<&Bound<'_, PyAny>>,
        _exc: Option<&Bound<'_, PyAny>>,
        _tb: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<bool> {
        if exc_type.is_some_and(|t| !t.is_none()) {
            if let Ok(mut g) = self.open.lock() {
                g.take();
            }
            return Ok(false);
        }
        self.close(py)?;
        Ok(false)
    }
}

/// Index a data directory as `joyra data index` does (its `.mcap` files, else those of each
/// subdirectory); returns `{"episodes": n, "samples": n, "embodiments": [keys]}`.
#[pyfunction]
pub fn index_data(py: Python<'_>, dir: PathBuf) -> PyResult<Py<PyAny>> {
    let indices = py
        .detach(|| -> Result<Vec<_>, joyra_sampler::IndexError> {
            joyra_sampler::cli::data_dirs(&dir)?
                .iter()
                .map(|d| joyra_sampler::index::DatasetIndex::build(d, false))
                .collect()
        })
        .map_err(joyra_err)?;
    let mut embodiments: Vec<String> = Vec::new();
    let (mut episodes, mut samples) = (0usize, 0u64);
    for index in &indices {
        embodiments.extend(index.summary().keys().map(|(_, e, _)| e.key()));
        episodes += index.files.iter().map(|f| f.episodes.len()).sum::<usize>();
        samples += index.len();
    }
    embodiments.sort();
    embodiments.dedup();
    let d = PyDict::new(py);
    d.set_item("episodes", episodes)?;
    d.set_item("samples", samples)?;
    d.set_item("embodiments", embodiments)?;
    Ok(d.into_any().unbind())
}
