//! `joyra.train_local`: `joyra train --local` in this process, with a progress callback.

use std::path::PathBuf;

use joyra_coordinator::local::{train_local as run_local, LocalOptions};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::{joyra_err, value_err};

/// Train the job at `spec_path` to its end in this process (coordinator + one worker, as
/// `joyra train --local`), without its `[evaluation]`. `progress`: `True` draws a bar on
/// stderr; a callable is called with `(step, total_steps)` every second or so (with the GIL;
/// training runs without it). Returns the final status (`last_checkpoint`, `state`, …).
#[pyfunction]
#[pyo3(signature = (spec_path, progress=None, state_dir=None))]
pub fn train_local(
    py: Python<'_>,
    spec_path: PathBuf,
    progress: Option<&Bound<'_, PyAny>>,
    state_dir: Option<PathBuf>,
) -> PyResult<Py<PyAny>> {
    let job =
        joyra_coordinator::spec::Job::load(&spec_path).map_err(|e| value_err(e.to_string()))?;
    let bar = progress.is_some_and(|p| p.extract::<bool>().unwrap_or(false));
    let callback = progress
        .filter(|p| p.is_callable())
        .map(|p| p.clone().unbind());
    let total = job.total_steps();
    let opts = LocalOptions {
        state_dir,
        runner: joyra_coordinator::quickstart::local_runner(),
        progress: bar,
    };
    let status = match callback {
        None => py.detach(|| run_local(&spec_path, opts)),
        Some(cb) => {
            // Training runs in a thread of its own; this one reports its progress from the
            // job's metrics file (the coordinator writes each step there).
            let metrics = job.run_dir.join("metrics.jsonl");
            let handle = std::thread::Builder::new()
                .name("joyra-train-local".into())
                .spawn(move || run_local(&spec_path, opts))
                .map_err(joyra_err)?;
            let mut last = u64::MAX;
            while !handle.is_finished() {
                py.detach(|| std::thread::sleep(std::time::Duration::from_millis(250)));
                py.check_signals()?;
                let step = std::fs::read_to_string(&metrics)
                    .map(|t| t.lines().filter(|l| l.contains("\"step\"")).count() as u64)
                    .unwrap_or(0)
                    .min(total);
                if step != last {
                    cb.call1(py, (step, total))?;
                    last = step;
                }
            }
            let r = py
                .detach(|| handle.join())
                .map_err(|_| joyra_err("the training thread panicked"))?;
            if r.is_ok() {
                cb.call1(py, (total, total))?;
            }
            r
        }
    };
    let status = status.map_err(|e| match e {
        joyra_coordinator::local::LocalError::Spec(s) => value_err(s.to_string()),
        e => joyra_err(e),
    })?;
    let json = serde_json::to_string(&status).map_err(joyra_err)?;
    let d = py.import("json")?.call_method1("loads", (json,))?;
    let d = d.cast_into::<PyDict>()?;
    d.set_item("run_dir", job.run_dir)?;
    Ok(d.into_any().unbind())
}
