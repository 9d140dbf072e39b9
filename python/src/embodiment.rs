//! `joyra.Embodiment` and `joyra.Camera`: a robot declared in data — its action and state
//! values (each mapped onto a unified dimension), cameras, control rate — or a built-in one.

use joyra_model::action_space::{self as space, ACTION_DIM};
use joyra_sampler::episode::{CameraInfo, DimSpec};
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::value_err;

/// A pinhole camera of a declared embodiment: name, image size, intrinsics (and its pose in
/// the robot's base frame, identity unless given).
#[pyclass(module = "joyra", frozen, from_py_object)]
#[derive(Debug, Clone)]
pub struct Camera {
    pub(crate) info: CameraInfo,
}

#[pymethods]
impl Camera {
    /// `Camera(name, width, height, fov_deg=60.0, translation=(0,0,0), rotation_xyzw=(0,0,0,1))`.
    #[new]
    #[pyo3(signature = (name, width, height, fov_deg=60.0, translation=(0.0, 0.0, 0.0), rotation_xyzw=(0.0, 0.0, 0.0, 1.0)))]
    fn new(
        name: String,
        width: u32,
        height: u32,
        fov_deg: f64,
        translation: (f64, f64, f64),
        rotation_xyzw: (f64, f64, f64, f64),
    ) -> PyResult<Camera> {
        if width == 0 || height == 0 || width > 4096 || height > 4096 {
            return Err(value_err(format!(
                "camera {name:?}: size {width}x{height} outside 1..=4096"
            )));
        }
        if !(fov_deg.is_finite() && fov_deg > 0.0 && fov_deg < 180.0) {
            return Err(value_err(format!(
                "camera {name:?}: fov_deg {fov_deg} outside (0, 180)"
            )));
        }
        let f = f64::from(width) / 2.0 / (fov_deg.to_radians() / 2.0).tan();
        Ok(Camera {
            info: CameraInfo {
                name,
                width,
                height,
                fx: f,
                fy: f,
                cx: f64::from(width) / 2.0,
                cy: f64::from(height) / 2.0,
                base_from_camera_translation: [translation.0, translation.1, translation.2],
                base_from_camera_rotation_xyzw: [
                    rotation_xyzw.0,
                    rotation_xyzw.1,
                    rotation_xyzw.2,
                    rotation_xyzw.3,
                ],
            },
        })
    }

    /// The camera's name.
    #[getter]
    fn name(&self) -> &str {
        &self.info.name
    }

    /// Image width, pixels.
    #[getter]
    fn width(&self) -> u32 {
        self.info.width
    }

    /// Image height, pixels.
    #[getter]
    fn height(&self) -> u32 {
        self.info.height
    }

    fn __repr__(&self) -> String {
        format!(
            "Camera({:?}, width={}, height={})",
            self.info.name, self.info.width, self.info.height
        )
    }
}

/// A robot: its action and state values in its own order, each on a unified dimension
/// (`joyra.slot_names()` lists them), its cameras and control rate.
#[pyclass(module = "joyra", frozen, from_py_object)]
#[derive(Debug, Clone)]
pub struct Embodiment {
    pub(crate) rust: space::Embodiment,
    pub(crate) action: Vec<DimSpec>,
    pub(crate) state: Vec<DimSpec>,
    pub(crate) cameras: Vec<CameraInfo>,
    pub(crate) control_hz: f64,
}

/// One declared value: `"right_arm_pose.x"`, `("x", "right_arm_pose.x")` or
/// `("x", "right_arm_pose.x", "m")`.
fn dim(item: &Bound<'_, PyAny>, what: &str, i: usize) -> PyResult<DimSpec> {
    let (name, slot, unit): (String, String, String) = if let Ok(s) = item.extract::<String>() {
        (s.clone(), s, String::new())
    } else if let Ok(t) = item.cast::<PyTuple>() {
        match t.len() {
            2 => {
                let (n, s): (String, String) = t.extract()?;
                (n, s, String::new())
            }
            3 => t.extract()?,
            n => {
                return Err(value_err(format!(
                    "{what}[{i}]: a tuple of (name, slot) or (name, slot, unit), got {n} items"
                )))
            }
        }
    } else {
        return Err(value_err(format!(
            "{what}[{i}]: a slot name or a (name, slot[, unit]) tuple"
        )));
    };
    let index = space::slot_index(&slot).ok_or_else(|| {
        value_err(format!(
            "{what}[{i}] {name:?}: unknown slot {slot:?} (joyra.slot_names() lists the {ACTION_DIM})"
        ))
    })?;
    Ok(DimSpec {
        name,
        slot: index,
        unit,
    })
}

fn dims(list: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<DimSpec>> {
    let mut out: Vec<DimSpec> = Vec::new();
    for (i, item) in list.try_iter()?.enumerate() {
        let d = dim(&item?, what, i)?;
        if let Some(prev) = out.iter().find(|p| p.slot == d.slot) {
            return Err(value_err(format!(
                "{what}: {:?} and {:?} both map to slot {:?}",
                prev.name,
                d.name,
                space::slot_name(d.slot).unwrap_or_default()
            )));
        }
        out.push(d);
    }
    if out.is_empty() {
        return Err(value_err(format!("{what}: no values declared")));
    }
    Ok(out)
}

impl Embodiment {
    /// A built-in embodiment: its realised unified dimensions, in layout order.
    pub(crate) fn builtin(e: space::Embodiment, control_hz: f64) -> Embodiment {
        let dims: Vec<DimSpec> = (0..ACTION_DIM)
            .filter(|&d| e.mask()[d])
            .map(|d| DimSpec {
                name: space::slot_name(d).unwrap_or_default(),
                slot: d,
                unit: unit_of(d).to_string(),
            })
            .collect();
        Embodiment {
            rust: e,
            action: dims.clone(),
            state: dims,
            cameras: Vec::new(),
            control_hz,
        }
    }

    /// The robot's own action (or state) values → the unified vector (other dims 0).
    pub(crate) fn to_unified(dims: &[DimSpec], values: &[f32]) -> [f32; ACTION_DIM] {
        let mut u = [0.0f32; ACTION_DIM];
        for (d, v) in dims.iter().zip(values) {
            u[d.slot] = *v;
        }
        u
    }

    /// The unified vector → the robot's own values.
    pub(crate) fn from_unified(dims: &[DimSpec], u: &[f32; ACTION_DIM]) -> Vec<f32> {
        dims.iter().map(|d| u[d.slot]).collect()
    }

    /// Whether it was declared in data.
    pub(crate) fn is_declared(&self) -> bool {
        matches!(self.rust, space::Embodiment::Declared(_))
    }

    /// The declaration as the episode metadata's `embodiment_spec` (built-ins: none).
    pub(crate) fn spec(&self) -> Option<joyra_sampler::episode::EmbodimentSpec> {
        matches!(self.rust, space::Embodiment::Declared(_)).then(|| {
            joyra_sampler::episode::EmbodimentSpec {
                action: self.action.clone(),
                state: self.state.clone(),
            }
        })
    }
}

fn unit_of(d: usize) -> &'static str {
    match space::slot_name(d).unwrap_or_default() {
        s if s.ends_with(".x") || s.ends_with(".y") || s.ends_with(".z") => "m",
        s if s.contains("_pose.r") => "rad",
        _ => "0..1",
    }
}

#[pymethods]
impl Embodiment {
    /// `Embodiment(name, action, state=None, cameras=(), control_hz=20.0)`: declare a robot.
    /// `action` and `state` list its values in its own order, each a slot name
    /// (`"right_gripper"`) or a `(name, slot[, unit])` tuple; `state` defaults to `action`.
    #[new]
    #[pyo3(signature = (name, action, state=None, cameras=Vec::new(), control_hz=20.0))]
    fn new(
        name: &str,
        action: &Bound<'_, PyAny>,
        state: Option<&Bound<'_, PyAny>>,
        cameras: Vec<Camera>,
        control_hz: f64,
    ) -> PyResult<Embodiment> {
        let action = dims(action, "action")?;
        let state = match state {
            Some(s) => dims(s, "state")?,
            None => action.clone(),
        };
        if !(control_hz.is_finite() && control_hz > 0.0 && control_hz <= 10_000.0) {
            return Err(value_err(format!(
                "control_hz {control_hz} outside (0, 10000]"
            )));
        }
        if cameras.is_empty() {
            return Err(value_err(format!(
                "embodiment {name:?}: declare at least one camera"
            )));
        }
        let mut seen = std::collections::HashSet::new();
        for c in &cameras {
            if !seen.insert(c.info.name.clone()) {
                return Err(value_err(format!(
                    "camera {:?} declared twice",
                    c.info.name
                )));
            }
        }
        let mut slots: Vec<usize> = action.iter().chain(&state).map(|d| d.slot).collect();
        slots.sort_unstable();
        slots.dedup();
        let rust =
            space::Embodiment::declare(name, &slots).map_err(|e| value_err(e.to_string()))?;
        Ok(Embodiment {
            rust,
            action,
            state,
            cameras: cameras.into_iter().map(|c| c.info).collect(),
            control_hz,
        })
    }

    /// A built-in embodiment by name (`g1_gripper`, `g1_dexterous`, `single_arm_gripper`,
    /// `human_hand`): its realised unified dimensions in layout order, the sim's 20 Hz.
    #[staticmethod]
    fn named(name: &str) -> PyResult<Embodiment> {
        let e = space::Embodiment::ALL
            .into_iter()
            .find(|e| e.name() == name)
            .ok_or_else(|| {
                let names: Vec<&str> = space::Embodiment::ALL.iter().map(|e| e.name()).collect();
                value_err(format!("unknown embodiment {name:?}: one of {names:?}"))
            })?;
        Ok(Embodiment::builtin(e, joyra_deploy::sim::CONTROL_HZ))
    }

    /// The name.
    #[getter]
    fn name(&self) -> &'static str {
        self.rust.name()
    }

    /// The key data and policies know it by (`toy_arm[6-8,13]`; a built-in's name).
    #[getter]
    fn key(&self) -> String {
        self.rust.key()
    }

    /// Whether it was declared in data (not a built-in).
    #[getter]
    fn declared(&self) -> bool {
        self.is_declared()
    }

    /// Names of the action values, in the robot's order.
    #[getter]
    fn action_names(&self) -> Vec<String> {
        self.action.iter().map(|d| d.name.clone()).collect()
    }

    /// Units of the action values.
    #[getter]
    fn action_units(&self) -> Vec<String> {
        self.action.iter().map(|d| d.unit.clone()).collect()
    }

    /// Unified slots of the action values (`right_arm_pose.x`, …).
    #[getter]
    fn action_slots(&self) -> Vec<String> {
        self.action
            .iter()
            .map(|d| space::slot_name(d.slot).unwrap_or_default())
            .collect()
    }

    /// Names of the state values, in the robot's order.
    #[getter]
    fn state_names(&self) -> Vec<String> {
        self.state.iter().map(|d| d.name.clone()).collect()
    }

    /// Number of action values.
    #[getter]
    fn action_dim(&self) -> usize {
        self.action.len()
    }

    /// Number of state values.
    #[getter]
    fn state_dim(&self) -> usize {
        self.state.len()
    }

    /// The declared cameras.
    #[getter]
    fn cameras(&self) -> Vec<Camera> {
        self.cameras
            .iter()
            .map(|c| Camera { info: c.clone() })
            .collect()
    }

    /// Control rate, Hz.
    #[getter]
    fn control_hz(&self) -> f64 {
        self.control_hz
    }

    fn __repr__(&self) -> String {
        format!(
            "Embodiment({:?}, action={:?}, state_dim={}, cameras={:?}, control_hz={})",
            self.rust.key(),
            self.action_names(),
            self.state.len(),
            self.cameras
                .iter()
                .map(|c| c.name.as_str())
                .collect::<Vec<_>>(),
            self.control_hz
        )
    }
}

/// The names of the unified layout's dimensions, index by index (the slots a declared
/// embodiment maps its values onto).
#[pyfunction]
pub fn slot_names() -> Vec<String> {
    (0..ACTION_DIM)
        .map(|d| space::slot_name(d).unwrap_or_default())
        .collect()
}
