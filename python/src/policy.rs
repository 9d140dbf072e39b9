//! `joyra.Policy`: a signed policy export, verified as the robot runtime verifies it, called
//! with the robot's own images and state; its chunks come back in the robot's own values.
//! Also the keys and the export that make one (`generate_keys`, `export_policy`).

use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Instant;

use joyra_deploy::runtime::control::mix_seed;
use joyra_deploy::runtime::episode::Observation;
use joyra_deploy::runtime::policy::{
    export_checkpoint_with, ExportOptions, Policy as RustPolicy, PolicyError, RunSettings,
};
use joyra_model::action_space::{self as space, ACTION_DIM};
use joyra_model::tokens::ImageInput;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

use crate::arrays::{image, matrix, vector};
use crate::embodiment::Embodiment;
use crate::{joyra_err, value_err, VerificationError};

/// A `PolicyError` as the Python exception that fits it.
pub(crate) fn policy_err(e: PolicyError) -> PyErr {
    match e {
        PolicyError::Verify { .. } => VerificationError::new_err(e.to_string()),
        PolicyError::Observation(_) => value_err(e.to_string()),
        e => joyra_err(e),
    }
}

struct State {
    policy: RustPolicy,
    embodiment: Embodiment,
    noise_seed: u64,
    replans: u64,
    last_subtask: String,
}

/// A verified policy. `Policy.load(dir, key)`; `reset()` at each episode's start; `act(images,
/// state, instruction)` → an (horizon, action_dim) float32 chunk in the embodiment's units.
#[pyclass(module = "joyra")]
pub struct Policy {
    state: Mutex<State>,
}

/// One owned image per camera, in the order the policy takes them.
type Images = Vec<(u32, u32, Vec<u8>)>;

fn lock(m: &Mutex<State>) -> PyResult<std::sync::MutexGuard<'_, State>> {
    m.lock()
        .map_err(|_| joyra_err("policy lock poisoned (an earlier call failed)"))
}

fn resolve(policy: &RustPolicy, asked: Option<&Bound<'_, PyAny>>) -> PyResult<Embodiment> {
    let spec = policy.action_space();
    let keys: Vec<String> = spec.embodiments.iter().map(|e| e.key()).collect();
    let hz = joyra_deploy::sim::CONTROL_HZ;
    let chosen = match asked {
        None => {
            let e = spec
                .embodiments
                .iter()
                .find(|e| matches!(e, space::Embodiment::Declared(_)))
                .or(spec.embodiments.first())
                .copied()
                .ok_or_else(|| joyra_err("the policy lists no embodiment"))?;
            Embodiment::builtin(e, hz)
        }
        Some(obj) => {
            if let Ok(e) = obj.extract::<Embodiment>() {
                e
            } else {
                let name: String = obj.extract().map_err(|_| {
                    value_err("embodiment: a joyra.Embodiment or an embodiment's name or key")
                })?;
                let e = spec
                    .embodiments
                    .iter()
                    .find(|e| e.key() == name || e.name() == name)
                    .copied()
                    .ok_or_else(|| {
                        value_err(format!(
                            "embodiment {name:?}: the policy was trained for {keys:?}"
                        ))
                    })?;
                Embodiment::builtin(e, hz)
            }
        }
    };
    if let Some(why) = spec.misfit(chosen.rust, spec.control_hz) {
        return Err(value_err(format!(
            "embodiment {:?} does not fit the policy: {why}",
            chosen.rust.key()
        )));
    }
    Ok(chosen)
}

impl Policy {
    /// What the sim needs to run this policy: image size, camera count, the G1 embodiment.
    pub(crate) fn sim_shape(&self) -> PyResult<(usize, usize, String)> {
        let s = lock(&self.state)?;
        let b = &s.policy.config().backbone;
        let emb = if s.embodiment.is_declared() {
            "g1_gripper".to_string()
        } else {
            s.embodiment.rust.name().to_string()
        };
        Ok((b.image_size, b.n_cameras, emb))
    }

    /// The observation's images, validated, one per camera the model takes.
    fn images(
        &self,
        emb: &Embodiment,
        n_cameras: usize,
        images: &Bound<'_, PyAny>,
    ) -> PyResult<Images> {
        let mut out: Images = Vec::new();
        if let Ok(d) = images.cast::<PyDict>() {
            if emb.cameras.is_empty() {
                for (k, v) in d.iter() {
                    let name: String = k.extract()?;
                    out.push(image(&v, &format!("images[{name:?}]"), None, None)?);
                }
            } else {
                for cam in &emb.cameras {
                    let field = format!("images[{:?}]", cam.name);
                    let v = d
                        .get_item(&cam.name)?
                        .ok_or_else(|| value_err(format!("{field} is missing")))?;
                    out.push(image(&v, &field, None, Some((cam.height, cam.width)))?);
                }
            }
        } else if images.is_instance_of::<PyList>() || images.is_instance_of::<PyTuple>() {
            for (i, v) in images.try_iter()?.enumerate() {
                out.push(image(&v?, &format!("images[{i}]"), None, None)?);
            }
        } else {
            out.push(image(images, "images", None, None)?);
        }
        if out.is_empty() {
            return Err(value_err("images: no image given"));
        }
        // As training does for an episode with fewer views: the last one repeats.
        while out.len() < n_cameras {
            let last = out[out.len() - 1].clone();
            out.push(last);
        }
        Ok(out)
    }
}

fn inputs(images: &Images) -> Vec<ImageInput<'_>> {
    images
        .iter()
        .map(|(w, h, rgb)| ImageInput {
            width: *w,
            height: *h,
            rgb,
        })
        .collect()
}

#[pymethods]
impl Policy {
    /// Load and verify the policy export at `dir` against the public key file `key` (size,
    /// sha256 digests, ed25519 signature, parts, action space), as the robot runtime does.
    /// `embodiment`: a `joyra.Embodiment` (its own value order) or a name/key the policy lists;
    /// default: the declared embodiment it lists, else its first.
    #[staticmethod]
    #[pyo3(signature = (dir, key, embodiment=None))]
    fn load(
        py: Python<'_>,
        dir: PathBuf,
        key: PathBuf,
        embodiment: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Policy> {
        let vk = joyra_checkpoint::signing::load_verifying_key(&key)
            .map_err(|e| VerificationError::new_err(format!("key {}: {e}", key.display())))?;
        let policy = py
            .detach(|| RustPolicy::load(&dir, &vk))
            .map_err(policy_err)?;
        let embodiment = resolve(&policy, embodiment)?;
        if !embodiment.is_declared() {
            policy.check_fits(embodiment.rust).map_err(policy_err)?;
        }
        Ok(Policy {
            state: Mutex::new(State {
                policy,
                embodiment,
                noise_seed: 0,
                replans: 0,
                last_subtask: String::new(),
            }),
        })
    }

    /// Start a new episode: forget the last one's first frame, states and gripper toggles;
    /// re-plan `r` of the episode draws its flow noise from `mix(noise_seed, r)`.
    #[pyo3(signature = (noise_seed=0))]
    fn reset(&self, noise_seed: u64) -> PyResult<()> {
        let mut s = lock(&self.state)?;
        s.policy.reset();
        s.noise_seed = noise_seed;
        s.replans = 0;
        s.last_subtask.clear();
        Ok(())
    }

    /// Plan a chunk: `images` ({camera: uint8 (H, W, 3)} or a list, head first), the robot's
    /// `state` (its own values), the `instruction`. Returns float32 (horizon, action_dim) in
    /// the embodiment's units. Releases the GIL while the model runs.
    #[pyo3(signature = (images, state, instruction, noise_seed=None))]
    fn act<'py>(
        &self,
        py: Python<'py>,
        images: &Bound<'py, PyAny>,
        state: &Bound<'py, PyAny>,
        instruction: &str,
        noise_seed: Option<u64>,
    ) -> PyResult<Bound<'py, numpy::PyArray2<f32>>> {
        let mut s = lock(&self.state)?;
        let emb = s.embodiment.clone();
        let n_cameras = s.policy.config().backbone.n_cameras;
        let imgs = self.images(&emb, n_cameras, images)?;
        let st = vector(state, "state", None, emb.state.len())?;
        let unified = Embodiment::to_unified(&emb.state, &st);
        let seed = noise_seed.unwrap_or_else(|| mix_seed(s.noise_seed, s.replans));
        s.replans += 1;
        let policy = &mut s.policy;
        let out = py
            .detach(|| {
                let ins = inputs(&imgs);
                let obs = Observation {
                    images: &ins,
                    state: &unified,
                    instruction,
                };
                policy.act(&obs, emb.rust, seed)
            })
            .map_err(policy_err)?;
        s.last_subtask = out.subtask;
        let rows = out.actions.len();
        let values: Vec<f32> = out
            .actions
            .iter()
            .flat_map(|a| Embodiment::from_unified(&emb.action, a))
            .collect();
        matrix(py, rows, emb.action.len(), values)
    }

    /// Report that `action` (the robot's own values) was executed from `state`, so the
    /// policy's episode (states, gripper toggles) is the robot's, as the control loop does.
    fn executed(&self, state: &Bound<'_, PyAny>, action: &Bound<'_, PyAny>) -> PyResult<()> {
        let mut s = lock(&self.state)?;
        let emb = s.embodiment.clone();
        let st = vector(state, "state", None, emb.state.len())?;
        let ac = vector(action, "action", None, emb.action.len())?;
        let (su, au) = (
            Embodiment::to_unified(&emb.state, &st),
            Embodiment::to_unified(&emb.action, &ac),
        );
        s.policy.executed(&su, &au);
        Ok(())
    }

    /// Mean µs of `n` Rust `Policy::act` calls on this observation (no Python in between):
    /// the reference `act`'s overhead is measured against.
    #[pyo3(signature = (images, state, instruction, n=20))]
    fn time_rust_act(
        &self,
        py: Python<'_>,
        images: &Bound<'_, PyAny>,
        state: &Bound<'_, PyAny>,
        instruction: &str,
        n: usize,
    ) -> PyResult<f64> {
        let mut s = lock(&self.state)?;
        let emb = s.embodiment.clone();
        let n_cameras = s.policy.config().backbone.n_cameras;
        let imgs = self.images(&emb, n_cameras, images)?;
        let st = vector(state, "state", None, emb.state.len())?;
        let unified: [f32; ACTION_DIM] = Embodiment::to_unified(&emb.state, &st);
        let policy = &mut s.policy;
        py.detach(|| {
            let ins = inputs(&imgs);
            let obs = Observation {
                images: &ins,
                state: &unified,
                instruction,
            };
            let t0 = Instant::now();
            for i in 0..n.max(1) {
                policy.reset();
                policy.act(&obs, emb.rust, i as u64)?;
            }
            Ok(t0.elapsed().as_secs_f64() * 1e6 / n.max(1) as f64)
        })
        .map_err(policy_err)
    }

    /// The embodiment the policy drives (its own value order).
    #[getter]
    fn embodiment(&self) -> PyResult<Embodiment> {
        Ok(lock(&self.state)?.embodiment.clone())
    }

    /// Keys of every embodiment the policy was trained for.
    #[getter]
    fn embodiments(&self) -> PyResult<Vec<String>> {
        let s = lock(&self.state)?;
        Ok(s.policy
            .action_space()
            .embodiments
            .iter()
            .map(|e| e.key())
            .collect())
    }

    /// Actions per chunk.
    #[getter]
    fn horizon(&self) -> PyResult<usize> {
        Ok(lock(&self.state)?.policy.config().flow.horizon)
    }

    /// Camera images the model takes (fewer given: the last repeats).
    #[getter]
    fn n_cameras(&self) -> PyResult<usize> {
        Ok(lock(&self.state)?.policy.config().backbone.n_cameras)
    }

    /// The declared cameras (a built-in embodiment: none; give images head first).
    #[getter]
    fn cameras(&self) -> PyResult<Vec<crate::embodiment::Camera>> {
        let s = lock(&self.state)?;
        Ok(s.embodiment
            .cameras
            .iter()
            .map(|c| crate::embodiment::Camera { info: c.clone() })
            .collect())
    }

    /// The square side images are resized to, pixels.
    #[getter]
    fn image_size(&self) -> PyResult<usize> {
        Ok(lock(&self.state)?.policy.config().backbone.image_size)
    }

    /// Actions of a chunk to execute before re-planning (as `joyra policy eval` runs it).
    #[getter]
    fn n_action_steps(&self) -> PyResult<usize> {
        Ok(lock(&self.state)?.policy.replan_every(None))
    }

    /// The manifest digest (sha256 hex) the signature covers.
    #[getter]
    fn digest(&self) -> PyResult<String> {
        Ok(lock(&self.state)?.policy.digest().to_string())
    }

    /// The subtask text the last `act` decoded.
    #[getter]
    fn last_subtask(&self) -> PyResult<String> {
        Ok(lock(&self.state)?.last_subtask.clone())
    }
}

/// Generate an ed25519 key pair in `dir`; returns `(secret_key_path, public_key_path)`.
#[pyfunction]
pub fn generate_keys(dir: PathBuf) -> PyResult<(PathBuf, PathBuf)> {
    let k = joyra_checkpoint::signing::generate_keypair(&dir).map_err(joyra_err)?;
    Ok((k.secret_path, k.public_path))
}

/// Export the training checkpoint `checkpoint` as a signed policy at `out` (which must not
/// exist), signed with the secret key file `signing_key`, as `joyra policy export` does.
/// `embodiments`: names/keys; default: those the checkpoint's statistics cover. Returns the
/// manifest digest.
#[pyfunction]
#[pyo3(signature = (checkpoint, out, signing_key, embodiments=None, n_action_steps=None, noise_scale=None))]
pub fn export_policy(
    py: Python<'_>,
    checkpoint: PathBuf,
    out: PathBuf,
    signing_key: PathBuf,
    embodiments: Option<Vec<String>>,
    n_action_steps: Option<usize>,
    noise_scale: Option<f32>,
) -> PyResult<String> {
    let sk = joyra_checkpoint::signing::load_signing_key(&signing_key).map_err(joyra_err)?;
    let embodiments: Vec<space::Embodiment> = match embodiments {
        Some(names) => names
            .iter()
            .map(|n| {
                space::Embodiment::from_name(n)
                    .ok_or_else(|| value_err(format!("embodiments: unknown {n:?}")))
            })
            .collect::<PyResult<_>>()?,
        None => checkpoint_embodiments(&checkpoint)?,
    };
    let opts = ExportOptions {
        run_settings: RunSettings {
            n_action_steps,
            noise_scale,
            ..RunSettings::default()
        },
        ..ExportOptions::default()
    };
    py.detach(|| export_checkpoint_with(&checkpoint, &out, &embodiments, &sk, &opts))
        .map(|(digest, _)| digest)
        .map_err(policy_err)
}

/// The embodiments a checkpoint's normalisation statistics cover.
fn checkpoint_embodiments(ckpt: &std::path::Path) -> PyResult<Vec<space::Embodiment>> {
    let (store, id) = match (ckpt.parent(), ckpt.file_name().and_then(|n| n.to_str())) {
        (Some(p), Some(id)) => (p, id),
        _ => {
            return Err(value_err(format!(
                "checkpoint {}: not a checkpoint path",
                ckpt.display()
            )))
        }
    };
    let loaded = joyra_checkpoint::Store::open(store)
        .and_then(|s| s.load(id))
        .map_err(|e| VerificationError::new_err(e.to_string()))?;
    let bytes = loaded.extra("norm_stats.json").map_err(|_| {
        value_err(format!(
            "checkpoint {}: no norm_stats.json; pass embodiments=[...]",
            ckpt.display()
        ))
    })?;
    let norm = joyra_model::normalize::NormStats::from_json(&String::from_utf8_lossy(&bytes))
        .map_err(joyra_err)?;
    Ok(norm.embodiments.keys().copied().collect())
}
