//! `joyra._joyra`: the Rust half of the `joyra` Python package (python/joyra/ is the other).
//!
//! Every Rust error reaches Python as an exception carrying its message: bad input as
//! `ValueError` (naming the field and frame), a policy that does not verify as
//! `joyra.VerificationError`, anything else as `joyra.JoyraError`. Inputs are validated before
//! they reach code that could panic; long calls (`Policy.act`, `SimG1.step`, `train_local`,
//! `evaluate`) release the GIL.

use pyo3::prelude::*;

mod arrays;
mod client;
mod embodiment;
mod policy;
mod sim;
mod train;
mod writer;

pyo3::create_exception!(
    _joyra,
    JoyraError,
    pyo3::exceptions::PyException,
    "An error of joyra's Rust code; the message names what and where."
);
pyo3::create_exception!(
    _joyra,
    VerificationError,
    JoyraError,
    "A policy export that did not verify: unsigned, tampered, wrong key, missing part."
);

/// A `JoyraError` with `e`'s message (and its causes').
pub(crate) fn joyra_err(e: impl std::fmt::Display) -> PyErr {
    JoyraError::new_err(e.to_string())
}

/// A `ValueError` with `msg`.
pub(crate) fn value_err(msg: impl Into<String>) -> PyErr {
    pyo3::exceptions::PyValueError::new_err(msg.into())
}

/// The Rust extension module.
#[pymodule]
fn _joyra(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("JoyraError", py.get_type::<JoyraError>())?;
    m.add("VerificationError", py.get_type::<VerificationError>())?;
    m.add("ACTION_DIM", joyra_model::action_space::ACTION_DIM)?;
    m.add_class::<embodiment::Camera>()?;
    m.add_class::<embodiment::Embodiment>()?;
    m.add_class::<writer::EpisodeWriter>()?;
    m.add_class::<policy::Policy>()?;
    m.add_class::<sim::SimG1>()?;
    m.add_class::<client::Client>()?;
    m.add_function(wrap_pyfunction!(embodiment::slot_names, m)?)?;
    m.add_function(wrap_pyfunction!(policy::generate_keys, m)?)?;
    m.add_function(wrap_pyfunction!(policy::export_policy, m)?)?;
    m.add_function(wrap_pyfunction!(sim::evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(sim::eval_noise_seed, m)?)?;
    m.add_function(wrap_pyfunction!(sim::tasks, m)?)?;
    m.add_function(wrap_pyfunction!(train::train_local, m)?)?;
    m.add_function(wrap_pyfunction!(writer::index_data, m)?)?;
    Ok(())
}
