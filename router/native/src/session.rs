//! The zenoh operations central's Python code uses, on the one router session.
//!
//! The names follow zenoh-python (`declare_queryable`, `get`, `put`, `reply`,
//! `reply_err`, `drop`, `undeclare`) so that router/transport.py can offer either this
//! session or a zenoh-python one behind the same methods. Calls that wait on zenoh's
//! runtime (open, declare, undeclare, close) release the GIL; those that only queue a
//! message for the transmitting thread (reply, get, put) keep it. Every callback into
//! Python checks first that the session is still open (a callback into a finalizing
//! interpreter aborts the process).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::query::{ConsolidationMode, Query as ZQuery, Queryable, Reply as ZReply};
use zenoh::sample::{Sample as ZSample, SampleKind};
use zenoh::Wait;

use crate::lane::{Lane, LaneConfig, ResourceCell, RouteSpec};

/// A route as Python passes it (see `Session.set_routes`).
type PyRouteSpec = (String, String, String, String, Vec<(String, String, Py<ResourceCell>)>);

fn unwrap_cells(routes: Vec<PyRouteSpec>) -> Vec<RouteSpec> {
    routes
        .into_iter()
        .map(|(n, c, f, r, ts)| (n, c, f, r, ts.into_iter().map(|(m, k, cell)| (m, k, cell.get().0.clone())).collect()))
        .collect()
}

const RUNTIME_ENV: &str = "ZENOH_RUNTIME";

pub(crate) fn zerr(what: &str, e: impl std::fmt::Display) -> PyErr {
    PyRuntimeError::new_err(format!("central's native zenoh session: {what}: {e}"))
}

/// Set once the interpreter is exiting (router/transport.py calls `python_exiting()` at
/// exit): from then on no zenoh thread calls into Python. A thread that takes the GIL
/// while the interpreter finalizes is ended by Python from under Rust, which aborts the
/// process ("FATAL: exception not rethrown").
static PYTHON_EXITING: AtomicBool = AtomicBool::new(false);

/// Tell the extension that the interpreter is exiting (see [`PYTHON_EXITING`]).
#[pyfunction]
pub fn python_exiting() {
    PYTHON_EXITING.store(true, Ordering::Release);
}

/// Run `f` with the GIL from a zenoh thread, unless the session is closed (or Python is
/// exiting). An exception in `f` is printed, never propagated into zenoh.
pub(crate) fn call_py(open: &AtomicBool, f: impl FnOnce(Python<'_>) -> PyResult<()>) {
    if !open.load(Ordering::Acquire) || PYTHON_EXITING.load(Ordering::Acquire)
        || unsafe { pyo3::ffi::Py_IsInitialized() } == 0 {
        return;
    }
    Python::with_gil(|py| {
        if let Err(e) = f(py) {
            e.print(py);
        }
    });
}

/// A query that arrived at one of central's queryables (zenoh-python's `Query`).
#[pyclass(module = "router._native", frozen)]
pub struct Query {
    q: Mutex<Option<ZQuery>>,
    key: String,
    // made once (central reads a request's body more than once: the size gate, the handler)
    payload: Option<Py<PyBytes>>,
    attachment: Option<Py<PyBytes>>,
}

impl Query {
    pub(crate) fn new(py: Python<'_>, q: ZQuery) -> Self {
        let key = q.key_expr().as_str().to_string();
        let payload = q.payload().map(|p| PyBytes::new(py, &p.to_bytes()).unbind());
        let attachment = q.attachment().map(|a| PyBytes::new(py, &a.to_bytes()).unbind());
        Query { q: Mutex::new(Some(q)), key, payload, attachment }
    }
}

#[pymethods]
impl Query {
    #[getter]
    fn key_expr(&self) -> &str {
        &self.key
    }

    #[getter]
    fn payload(&self, py: Python<'_>) -> Option<Py<PyBytes>> {
        self.payload.as_ref().map(|p| p.clone_ref(py))
    }

    #[getter]
    fn attachment(&self, py: Python<'_>) -> Option<Py<PyBytes>> {
        self.attachment.as_ref().map(|a| a.clone_ref(py))
    }

    /// Answer with `payload` on `key`.
    fn reply(&self, py: Python<'_>, key: &str, payload: &[u8]) -> PyResult<()> {
        // With the GIL held: a reply only queues the message for the transmitting thread,
        // which never needs Python; releasing the GIL here would hand it to a waiting
        // callback thread at every answer (measured: the task layer's commands ~15% slower).
        let _ = py;
        match self.q.lock().unwrap().as_ref() {
            Some(q) => q.reply(key, payload.to_vec()).wait().map_err(|e| zerr("reply", e)),
            None => Err(PyRuntimeError::new_err("the query was already finished (drop() was called)")),
        }
    }

    /// Answer with an error whose body is `payload`.
    fn reply_err(&self, py: Python<'_>, payload: &[u8]) -> PyResult<()> {
        let _ = py; // with the GIL held, as reply()
        match self.q.lock().unwrap().as_ref() {
            Some(q) => q.reply_err(payload.to_vec()).wait().map_err(|e| zerr("reply_err", e)),
            None => Err(PyRuntimeError::new_err("the query was already finished (drop() was called)")),
        }
    }

    /// Finish the query: the sender sees no further replies.
    fn drop(&self, py: Python<'_>) {
        let _ = py; // with the GIL held, as reply()
        drop(self.q.lock().unwrap().take());
    }
}

/// One reply to a `get` (zenoh-python's `Reply`): `ok` or `err`, each with `payload`.
/// Its objects are made once (central reads a reply's payload more than once).
#[pyclass(module = "router._native", frozen)]
pub struct Reply {
    #[pyo3(get)]
    ok: Option<Py<Sample>>,
    #[pyo3(get)]
    err: Option<Py<Sample>>,
}

/// A sample: `payload` bytes and its `key_expr`.
#[pyclass(module = "router._native", frozen)]
pub struct Sample {
    #[pyo3(get)]
    key_expr: String,
    #[pyo3(get)]
    payload: Py<PyBytes>,
}

impl Reply {
    fn new(py: Python<'_>, r: ZReply) -> PyResult<Self> {
        let sample = |key: &str, body: &[u8]| {
            Py::new(py, Sample { key_expr: key.to_string(), payload: PyBytes::new(py, body).unbind() })
        };
        Ok(match r.result() {
            Ok(s) => Reply { ok: Some(sample(s.key_expr().as_str(), &s.payload().to_bytes())?), err: None },
            Err(e) => Reply { ok: None, err: Some(sample("", &e.payload().to_bytes())?) },
        })
    }
}

enum Decl {
    Queryable(Queryable<()>),
    Token(LivelinessToken),
    Subscriber(Subscriber<()>),
}

/// Something declared on the session; `undeclare()` withdraws it.
#[pyclass(module = "router._native", frozen)]
pub struct Declared(Mutex<Option<Decl>>);

#[pymethods]
impl Declared {
    fn undeclare(&self, py: Python<'_>) -> PyResult<()> {
        let d = self.0.lock().unwrap().take();
        py.allow_threads(move || match d {
            Some(Decl::Queryable(q)) => q.undeclare().wait(),
            Some(Decl::Token(t)) => t.undeclare().wait(),
            Some(Decl::Subscriber(s)) => s.undeclare().wait(),
            None => Ok(()),
        })
        .map_err(|e| zerr("undeclare", e))
    }
}

/// Central's router session (see the module docs).
#[pyclass(module = "router._native", frozen)]
pub struct Session {
    s: zenoh::Session,
    lane: Arc<Lane>,
}

#[pymethods]
impl Session {
    /// Open a session from zenoh config `(path, json5 value)` pairs, as
    /// `zenoh.Config.insert_json5` takes them.
    #[staticmethod]
    #[pyo3(signature = (pairs, workers=2))]
    fn open(py: Python<'_>, pairs: Vec<(String, String)>, workers: usize) -> PyResult<Session> {
        let mut conf = zenoh::Config::default();
        for (k, v) in &pairs {
            conf.insert_json5(k, v).map_err(|e| zerr(&format!("config {k} = {v}"), e))?;
        }
        // zenoh's runtimes start with the first session and read $ZENOH_RUNTIME then. Unless
        // that is set, central runs receiving, timers and accepting on one pool of `workers`
        // threads, and transmitting on a thread of its own. Fewer threads hand each message
        // over: measured on 2 cores, zenoh's default pools cost ~140 us of CPU per routed
        // message, this ~50-80. Transmitting stays apart because a callback that sends a
        // large reply waits for the transmitter to drain the link's queue: on the same
        // single thread that wait never ends (zenoh closes the link after 5 s). And more
        // than one worker (router/transport.py): closing a dead link blocks its task for
        // the socket's linger time. The
        // variable is set only while this session opens, so that a zenoh-python session
        // in the same process keeps zenoh's defaults.
        let ours = std::env::var_os(RUNTIME_ENV).is_none_or(|v| v.is_empty());
        if ours {
            let spec = format!("(rx: (handover: app), net: (handover: app), acc: (handover: app), \
                                app: (worker_threads: {}), tx: (worker_threads: 1))", workers.clamp(1, 64));
            std::env::set_var(RUNTIME_ENV, spec);
        }
        crate::zlog::install(); // zenoh's own refusals (logins, TLS, ACL) into central's log
        let s = py.allow_threads(|| zenoh::open(conf).wait());
        if ours {
            std::env::remove_var(RUNTIME_ENV);
        }
        let s = s.map_err(|e| zerr("open", e))?;
        let lane = Lane::new(s.clone());
        Ok(Session { s, lane })
    }

    /// Declare a queryable on `key`; `callback(query)` runs on zenoh's thread.
    fn declare_queryable(&self, py: Python<'_>, key: String, callback: PyObject) -> PyResult<Declared> {
        let open = self.lane.open.clone();
        let q = py
            .allow_threads(|| {
                self.s
                    .declare_queryable(key)
                    .callback(move |q: ZQuery| {
                        call_py(&open, |py| {
                            let obj = Py::new(py, Query::new(py, q))?;
                            callback.call1(py, (obj,))?;
                            Ok(())
                        })
                    })
                    .wait()
            })
            .map_err(|e| zerr("declare_queryable", e))?;
        Ok(Declared(Mutex::new(Some(Decl::Queryable(q)))))
    }

    /// Send a query: `on_reply(reply)` for each reply, then `on_done()` when it ends.
    #[pyo3(signature = (key, on_reply, on_done=None, payload=None, attachment=None, timeout=10.0))]
    #[allow(clippy::too_many_arguments)]
    fn get(&self, py: Python<'_>, key: String, on_reply: PyObject, on_done: Option<PyObject>,
           payload: Option<&[u8]>, attachment: Option<&[u8]>, timeout: f64) -> PyResult<()> {
        struct Done(Option<PyObject>, Arc<AtomicBool>);
        impl Drop for Done {
            fn drop(&mut self) {
                if let Some(cb) = self.0.take() {
                    call_py(&self.1, |py| cb.call0(py).map(|_| ()));
                }
            }
        }
        let open = self.lane.open.clone();
        let done = Done(on_done, open.clone());
        let body = payload.map(|p| p.to_vec());
        let att = attachment.map(|a| a.to_vec());
        let timeout = Duration::from_secs_f64(timeout.clamp(0.001, 86_400.0));
        // With the GIL held, as Query.reply(): a get queues the request (and a queryable of
        // this session that matches runs in this thread, which holds the GIL already).
        let _ = py;
        {
            let mut g = self.s.get(key).consolidation(ConsolidationMode::None).timeout(timeout);
            if let Some(b) = body {
                g = g.payload(b);
            }
            if let Some(a) = att {
                g = g.attachment(a);
            }
            g.callback(move |r: ZReply| {
                let _keep = &done;
                call_py(&open, |py| {
                    let obj = Py::new(py, Reply::new(py, r)?)?;
                    on_reply.call1(py, (obj,))?;
                    Ok(())
                })
            })
            .wait()
        }
        .map_err(|e| zerr("get", e))
    }

    /// Publish `payload` on `key`.
    fn put(&self, py: Python<'_>, key: String, payload: &[u8]) -> PyResult<()> {
        let body = payload.to_vec();
        let _ = py; // with the GIL held, as Query.reply()
        self.s.put(key, body).wait().map_err(|e| zerr("put", e))
    }

    /// Watch liveliness tokens under `key`: `callback(key_expr, gone)`.
    #[pyo3(signature = (key, callback, history=true))]
    fn liveliness_subscriber(&self, py: Python<'_>, key: String, callback: PyObject, history: bool) -> PyResult<Declared> {
        let open = self.lane.open.clone();
        let sub = py
            .allow_threads(|| {
                self.s
                    .liveliness()
                    .declare_subscriber(key)
                    .history(history)
                    .callback(move |s: ZSample| {
                        let gone = s.kind() == SampleKind::Delete;
                        let key = s.key_expr().as_str().to_string();
                        call_py(&open, |py| callback.call1(py, (key, gone)).map(|_| ()))
                    })
                    .wait()
            })
            .map_err(|e| zerr("liveliness subscriber", e))?;
        Ok(Declared(Mutex::new(Some(Decl::Subscriber(sub)))))
    }

    /// Declare liveliness token `key`.
    fn liveliness_token(&self, py: Python<'_>, key: String) -> PyResult<Declared> {
        let t = py
            .allow_threads(|| self.s.liveliness().declare_token(key).wait())
            .map_err(|e| zerr("liveliness token", e))?;
        Ok(Declared(Mutex::new(Some(Decl::Token(t)))))
    }

    /// Close the session; no callback reaches Python after this returns.
    fn close(&self, py: Python<'_>) -> PyResult<()> {
        self.lane.close();
        py.allow_threads(|| self.s.close().wait()).map_err(|e| zerr("close", e))
    }

    // -- the fast lane ---------------------------------------------------------------

    /// Route `tca/central/by/*/msg/*` natively where that is the plain case; `fallback(query)`
    /// gets every other message, `repump(resource)` is called when a fast message freed
    /// a slot that Python-queued messages wait for.
    #[pyo3(signature = (fallback, repump, default_timeout, max_payload, max_queue, log_data=false))]
    fn lane_start(&self, py: Python<'_>, fallback: PyObject, repump: PyObject, default_timeout: f64,
                  max_payload: usize, max_queue: usize, log_data: bool) -> PyResult<Declared> {
        self.lane.configure(LaneConfig {
            fallback,
            repump,
            default_timeout: Duration::from_secs_f64(default_timeout.max(0.001)),
            max_payload,
            max_queue,
            log_data,
        })?;
        let lane = self.lane.clone();
        let q = py
            .allow_threads(|| {
                self.s
                    .declare_queryable(crate::lane::MSG_KEYS)
                    .callback(move |q: ZQuery| lane.on_msg(q))
                    .wait()
            })
            .map_err(|e| zerr("declare the message queryable", e))?;
        Ok(Declared(Mutex::new(Some(Decl::Queryable(q)))))
    }

    /// Replace the routing table: `(name, class, format, reply_format, [(module, key, cell)])`
    /// per routable message, `formats` the named formats in definition order. Returns
    /// the names left to Python (their formats did not compile here).
    fn set_routes(&self, py: Python<'_>, routes: Vec<PyRouteSpec>, formats: Vec<(String, String)>) -> Vec<String> {
        let routes = unwrap_cells(routes);
        // Compiling formats of a large table takes a while: other threads may run.
        py.allow_threads(|| self.lane.set_routes(routes, formats))
    }

    /// Change only the named routes: each of `upserts` (tuples as `set_routes` takes)
    /// replaces or adds its message's route, the messages in `removed` are no longer
    /// routed here, `formats` are the named formats defined since the last call (in
    /// definition order; one already known with the same text is a no-op). Compiled
    /// formats are kept, so an unchanged format is not compiled again. Returns the names
    /// left to Python (their formats did not compile here).
    #[pyo3(signature = (upserts, removed=Vec::new(), formats=Vec::new()))]
    fn update_routes(&self, py: Python<'_>, upserts: Vec<PyRouteSpec>, removed: Vec<String>,
                     formats: Vec<(String, String)>) -> Vec<String> {
        let upserts = unwrap_cells(upserts);
        py.allow_threads(|| self.lane.update_routes(upserts, removed, formats))
    }

    /// A resource's slot counter, shared by Python's queue and the fast lane.
    fn new_cell(&self, name: String, capacity: u32) -> ResourceCell {
        ResourceCell::new(name, capacity)
    }

    /// Fail the fast messages in flight to `module` (it is gone); returns how many.
    fn module_gone(&self, py: Python<'_>, module: String, why: String) -> usize {
        py.allow_threads(|| self.lane.module_gone(&module, &why))
    }

    /// How many fast messages are in flight to `module`.
    fn inflight(&self, module: &str) -> usize {
        self.lane.inflight(module)
    }

    /// Take the message-log rows the fast lane wrote since the last call, as the tuples
    /// router.msglog.MessageLog.append takes.
    fn drain_log<'py>(&self, py: Python<'py>) -> PyResult<Vec<Bound<'py, pyo3::types::PyTuple>>> {
        self.lane.drain_log(py)
    }

    /// The fast lane's routing table: `{name: (class, format, reply_format, [(handler,
    /// resource)])}` (formats in canonical text).
    #[allow(clippy::type_complexity)]
    fn lane_routes(&self) -> std::collections::HashMap<String, (String, String, String, Vec<(String, String)>)> {
        self.lane.route_table()
    }

    /// zenoh's refusals (failed logins and TLS handshakes, ACL denials) since the last
    /// call: `([(unix time, kind, text, repeats)], rows not kept)`; see router/native/src/zlog.rs.
    #[allow(clippy::type_complexity)]
    fn drain_zenoh_denials(&self) -> (Vec<(f64, String, String, u64)>, u64) {
        let (rows, dropped) = crate::zlog::drain();
        (rows.into_iter().map(|(t, k, s, n)| (t, k.to_owned(), s, n)).collect(), dropped)
    }

    /// Replace the taps (PROTOCOL.md §16): `[(id, key, pattern, replies)]`; the fast lane
    /// puts a record of each message it routes whose name matches on the tap's key.
    fn set_taps(&self, taps: Vec<crate::lane::TapSpec>) -> PyResult<()> {
        self.lane.set_taps(taps).map_err(PyRuntimeError::new_err)
    }

    /// Publish a tap record (Python's path): `payload` with `attachment` on `key`, with
    /// congestion control drop, so that a slow subscriber never holds central up.
    fn tap_put(&self, py: Python<'_>, key: String, payload: &[u8], attachment: &[u8]) -> PyResult<()> {
        let _ = py; // with the GIL held, as put()
        self.s
            .put(key, payload.to_vec())
            .attachment(attachment.to_vec())
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .wait()
            .map_err(|e| zerr("tap put", e))
    }

    /// The fast lane's counters.
    fn lane_stats(&self) -> std::collections::HashMap<&'static str, u64> {
        self.lane.stats()
    }
}
