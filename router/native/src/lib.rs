//! `router._native`: central's zenoh router session, in Rust, as a Python extension.
//!
//! Central (router/central.py) is Python: registration, the blackboard, the task layer
//! and every decision live there. What this crate adds is the hot path. It owns the
//! router session (so nothing hops to another process) and offers Python the few zenoh
//! operations central uses ([`session::Session`]). It also routes the plain case of a
//! message natively, in the fast lane ([`lane`]): a query, inform or broadcast whose
//! handler's resource has a free slot and nobody waiting. Everything else — a busy
//! resource, a goal, an error of any kind on the way in — goes to Python's
//! `Central._on_message` unchanged, so the rules stay in one place.

mod lane;
mod session;
mod text;
mod zlog;

use pyo3::prelude::*;

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<session::Session>()?;
    m.add_class::<session::Query>()?;
    m.add_class::<session::Reply>()?;
    m.add_class::<session::Sample>()?;
    m.add_class::<session::Declared>()?;
    m.add_class::<lane::ResourceCell>()?;
    m.add_function(wrap_pyfunction!(session::python_exiting, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
