//! `joyra.SimG1`: the simulated AgiBot G1 as a gymnasium-style environment (one of the six
//! tasks, Easy or Hard), and `evaluate`: `joyra policy eval` in-process.

use std::path::PathBuf;
use std::sync::Mutex;

use joyra_deploy::datagen::rollout::{parse_setting, parse_task};
use joyra_deploy::runtime::control::mix_seed;
use joyra_deploy::sim::env::{Env, EnvConfig};
use joyra_deploy::sim::render::Renderer;
use joyra_deploy::sim::tasks::{Setting, Task};
use joyra_model::action_space::{self as space, ACTION_DIM};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::{rgb, vector};
use crate::embodiment::Embodiment;
use crate::{joyra_err, value_err};

struct State {
    config: EnvConfig,
    embodiment: Embodiment,
    max_ticks: u64,
    env: Option<Env>,
    renderer: Renderer,
}

/// The simulated G1: `reset(seed)` → `(obs, info)`; `step(action)` → `(obs, reward,
/// terminated, truncated, info)` with the rubric and its score in `info`; `render()` → RGB.
/// Observations: `{"images": {camera: uint8 (H, W, 3)}, "state": float32 (state_dim,),
/// "instruction": str}`; actions and states are the embodiment's own values (a built-in's
/// realised unified dimensions, in layout order).
#[pyclass(module = "joyra")]
pub struct SimG1 {
    state: Mutex<State>,
}

fn lock(m: &Mutex<State>) -> PyResult<std::sync::MutexGuard<'_, State>> {
    m.lock().map_err(|_| joyra_err("sim lock poisoned"))
}

fn obs_and_info<'py>(py: Python<'py>, s: &mut State) -> PyResult<(Py<PyAny>, Py<PyAny>)> {
    let State {
        env,
        renderer,
        embodiment,
        ..
    } = s;
    let env = env
        .as_ref()
        .ok_or_else(|| value_err("call reset() before step() or render()"))?;
    let o = env.observation();
    let images = PyDict::new(py);
    for cam in &o.cameras {
        let mut buf = Vec::new();
        renderer.render_into(&o.scene, cam, &mut buf);
        images.set_item(&cam.name, rgb(py, cam.width, cam.height, buf)?)?;
    }
    let obs = PyDict::new(py);
    obs.set_item("images", images)?;
    let own = Embodiment::from_unified(&embodiment.state, &o.state);
    obs.set_item("state", numpy::PyArray1::from_vec(py, own))?;
    obs.set_item("instruction", &o.instruction)?;
    let info = PyDict::new(py);
    let rubric = PyDict::new(py);
    for (item, done) in env.rubric() {
        rubric.set_item(item, done)?;
    }
    info.set_item("rubric", rubric)?;
    info.set_item("score", env.rubric_score())?;
    info.set_item("success", env.success())?;
    info.set_item("tick", env.tick())?;
    Ok((obs.into_any().unbind(), info.into_any().unbind()))
}

#[pymethods]
impl SimG1 {
    /// `SimG1(task="cup", setting="easy", image_size=64, wrist_cameras=False,
    /// embodiment="g1_gripper", max_ticks=None)`.
    #[new]
    #[pyo3(signature = (task="cup", setting="easy", image_size=64, wrist_cameras=false, embodiment="g1_gripper", max_ticks=None))]
    fn new(
        task: &str,
        setting: &str,
        image_size: u32,
        wrist_cameras: bool,
        embodiment: &str,
        max_ticks: Option<u64>,
    ) -> PyResult<SimG1> {
        let task = parse_task(task).map_err(|e| value_err(e.to_string()))?;
        let setting = parse_setting(setting).map_err(|e| value_err(e.to_string()))?;
        let e = space::Embodiment::ALL
            .into_iter()
            .find(|e| e.name() == embodiment)
            .ok_or_else(|| value_err(format!("embodiment {embodiment:?}: not simulated")))?;
        let mut config = EnvConfig::new(task, setting, 0, e);
        config.image_size = image_size;
        config.wrist_cameras = wrist_cameras;
        // Build once to validate (image size, arms the task needs).
        Env::new(config.clone()).map_err(|e| value_err(e.to_string()))?;
        let budget = task.max_ticks();
        Ok(SimG1 {
            state: Mutex::new(State {
                config,
                embodiment: Embodiment::builtin(e, joyra_deploy::sim::CONTROL_HZ),
                max_ticks: max_ticks.map_or(budget, |m| m.min(budget)),
                env: None,
                renderer: Renderer::new(),
            }),
        })
    }

    /// The env `joyra policy eval` runs `policy` in: its image size, wrist cameras when it
    /// takes more than one view.
    #[staticmethod]
    #[pyo3(signature = (policy, task="cup", setting="easy", max_ticks=None))]
    fn for_policy(
        policy: &crate::policy::Policy,
        task: &str,
        setting: &str,
        max_ticks: Option<u64>,
    ) -> PyResult<SimG1> {
        let (size, cams, emb) = policy.sim_shape()?;
        let size = (size as u32).clamp(
            joyra_deploy::sim::embodiment::MIN_IMAGE_SIZE,
            joyra_deploy::sim::embodiment::MAX_IMAGE_SIZE,
        );
        SimG1::new(task, setting, size, cams > 1, &emb, max_ticks)
    }

    /// Start an episode of the scene of `seed`; returns `(obs, info)`.
    #[pyo3(signature = (seed=None, options=None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seed: Option<u64>,
        options: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<(Py<PyAny>, Py<PyAny>)> {
        let _ = options;
        let mut s = lock(&self.state)?;
        s.config.seed = seed.unwrap_or(0);
        let cfg = s.config.clone();
        let env = py.detach(|| Env::new(cfg)).map_err(joyra_err)?;
        s.env = Some(env);
        obs_and_info(py, &mut s)
    }

    /// Apply one action (the embodiment's own values) for one tick of 1/20 s. `reward` is the
    /// rubric score gained this tick; `terminated` when every rubric item is done;
    /// `truncated` when the tick budget is spent.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<(Py<PyAny>, f64, bool, bool, Py<PyAny>)> {
        let mut s = lock(&self.state)?;
        let tick = s.env.as_ref().map(|e| e.tick());
        let Some(tick) = tick else {
            return Err(value_err("call reset() before step()"));
        };
        let a = vector(
            action,
            "action",
            Some(tick as usize),
            s.embodiment.action.len(),
        )?;
        let unified: [f32; ACTION_DIM] = Embodiment::to_unified(&s.embodiment.action, &a);
        let max_ticks = s.max_ticks;
        let env = s
            .env
            .as_mut()
            .ok_or_else(|| value_err("call reset() first"))?;
        if env.success() || env.tick() >= max_ticks {
            return Err(value_err("the episode has ended; call reset()"));
        }
        let before = env.rubric_score();
        let result = py.detach(|| env.step(&unified));
        let result = result.map_err(joyra_err)?;
        let _ = result.done;
        let (score, success, t) = (env.rubric_score(), env.success(), env.tick());
        let (obs, info) = obs_and_info(py, &mut s)?;
        Ok((
            obs,
            score - before,
            success,
            !success && t >= max_ticks,
            info,
        ))
    }

    /// The head camera's RGB image now, uint8 (H, W, 3).
    fn render<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, numpy::PyArray3<u8>>> {
        let mut s = lock(&self.state)?;
        let State { env, renderer, .. } = &mut *s;
        let env = env
            .as_ref()
            .ok_or_else(|| value_err("call reset() before render()"))?;
        let o = env.observation();
        let cam = o
            .cameras
            .first()
            .ok_or_else(|| joyra_err("the robot has no camera"))?;
        let mut buf = Vec::new();
        renderer.render_into(&o.scene, cam, &mut buf);
        rgb(py, cam.width, cam.height, buf)
    }

    /// The robot's embodiment (action and state layout).
    #[getter]
    fn embodiment(&self) -> PyResult<Embodiment> {
        Ok(lock(&self.state)?.embodiment.clone())
    }

    /// The task's name.
    #[getter]
    fn task(&self) -> PyResult<&'static str> {
        Ok(lock(&self.state)?.config.task.name())
    }

    /// The tick budget of an episode.
    #[getter]
    fn max_ticks(&self) -> PyResult<u64> {
        Ok(lock(&self.state)?.max_ticks)
    }

    /// Number of action values.
    #[getter]
    fn action_dim(&self) -> PyResult<usize> {
        Ok(lock(&self.state)?.embodiment.action.len())
    }

    /// Control rate, Hz.
    #[getter]
    fn control_hz(&self) -> f64 {
        joyra_deploy::sim::CONTROL_HZ
    }
}

fn task_of(name: &str) -> PyResult<Task> {
    parse_task(name).map_err(|e| value_err(e.to_string()))
}

/// The task names.
#[pyfunction]
pub fn tasks() -> Vec<&'static str> {
    Task::ALL.iter().map(|t| t.name()).collect()
}

/// The base noise seed `joyra policy eval --seed eval_seed` gives the trial of `task` on the
/// scene `trial_seed` (pass it to `Policy.reset(noise_seed=…)` to replay that trial).
#[pyfunction]
pub fn eval_noise_seed(task: &str, eval_seed: u64, trial_seed: u64) -> PyResult<u64> {
    let t = task_of(task)?;
    Ok(mix_seed(eval_seed ^ trial_seed, t as u64 + 1))
}

/// `joyra policy eval` in-process: the policy at `policy_dir` (verified against `key`) on
/// the sim G1; returns the report's results (`results.json`) as a dict.
#[pyfunction]
#[pyo3(signature = (policy_dir, key, tasks=vec!["cup".to_string()], setting="easy", trials=1, seed=0, max_ticks=None, jobs=1))]
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    py: Python<'_>,
    policy_dir: PathBuf,
    key: PathBuf,
    tasks: Vec<String>,
    setting: &str,
    trials: usize,
    seed: u64,
    max_ticks: Option<u64>,
    jobs: usize,
) -> PyResult<Py<PyAny>> {
    let vk = joyra_checkpoint::signing::load_verifying_key(&key)
        .map_err(|e| crate::VerificationError::new_err(format!("key {}: {e}", key.display())))?;
    let setting: Setting = parse_setting(setting).map_err(|e| value_err(e.to_string()))?;
    let mut opts = joyra_deploy::eval::EvalOptions::new(setting, seed);
    opts.tasks = tasks.iter().map(|t| task_of(t)).collect::<PyResult<_>>()?;
    opts.trials = trials;
    opts.max_ticks = max_ticks;
    opts.jobs = jobs;
    opts.progress = false;
    let (results, _) = py
        .detach(|| joyra_deploy::eval::evaluate(&policy_dir, &vk, &opts))
        .map_err(|e| match e {
            joyra_deploy::eval::EvalError::Policy(p) => crate::policy::policy_err(p),
            e => joyra_err(e),
        })?;
    let json = serde_json::to_string(&results).map_err(joyra_err)?;
    Ok(py.import("json")?.call_method1("loads", (json,))?.unbind())
}
