//! `macacc._core`: the Rust side of the `macacc` Python package.
//!
//! [`env`] exposes the CACC platoon to the PettingZoo wrapper in
//! `macacc/cacc_v0.py`, [`atsc`] the SUMO traffic grid to
//! `macacc/atsc_v0.py` (both through [`agents`]); [`api`] is the only file that names macacc's
//! run-directory, team, training and evaluation types (the parts of the
//! library that are being restructured), so adapting to a new library API
//! touches that file alone.
//!
//! Every entry point runs inside [`guard`]: a Rust panic becomes a Python
//! `RuntimeError` instead of crossing into the interpreter, and errors keep
//! the Rust message (`ValueError` for bad arguments, `RuntimeError` otherwise).

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use std::panic::{AssertUnwindSafe, catch_unwind};

mod agents;
mod api;
mod atsc;
mod env;
mod mirror;
mod policy;
mod vector;

/// A `ValueError` carrying `msg`.
pub(crate) fn value_err(msg: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(msg.to_string())
}

/// A `RuntimeError` carrying `msg`.
pub(crate) fn runtime_err(msg: impl std::fmt::Display) -> PyErr {
    PyRuntimeError::new_err(msg.to_string())
}

/// An anyhow error from the library as a Python exception: `ValueError`
/// when it comes from a bad configuration value, `RuntimeError` otherwise;
/// the message is the whole context chain, as the CLI prints it.
pub(crate) fn anyhow_err(e: anyhow::Error) -> PyErr {
    // The library's typed errors of a bad argument or configuration value.
    let bad_value = e.chain().any(|c| {
        c.is::<macacc::config::ConfigError>()
            || c.is::<macacc::eval::request::EvalError>()
            || c.is::<macacc::train::request::RequestError>()
            || c.is::<macacc::request::OutputError>()
    });
    let msg = format!("{e:#}");
    if bad_value {
        value_err(msg)
    } else {
        runtime_err(msg)
    }
}

/// Run `f`, turning a panic into a `RuntimeError` (a bug in macacc; the
/// interpreter keeps running).
pub(crate) fn guard<T>(f: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            Err(runtime_err(format!(
                "internal error in macacc (please report it): {what}"
            )))
        }
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<env::CaccCore>()?;
    m.add_class::<atsc::AtscCore>()?;
    m.add_class::<policy::PolicyCore>()?;
    m.add_class::<vector::CaccVecCore>()?;
    m.add_function(wrap_pyfunction!(api::train, m)?)?;
    m.add_function(wrap_pyfunction!(api::evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(api::evaluate_policy, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
