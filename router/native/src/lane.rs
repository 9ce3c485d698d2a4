//! The fast lane: central's routing of the plain case, natively.
//!
//! A message on `tca/central/by/<module>/msg/<name>` is routed here when all of this
//! holds: its header parses and names the key's module as its sender and the key's
//! message (identity is the key, PROTOCOL.md §2); the routing table (kept by Python
//! from its registry, router/routes.py) has the message as a query, inform or
//! broadcast with a handler; its body fits the message's format; it is within the
//! payload limit; and the resource of each handler has a free slot with nobody queued
//! and no reservation. Then it goes to the handler's `tca/handle/<module>` at once, and
//! the handler's answer goes back to the sender on the query's own key, checked against
//! the reply format, with the same error texts and the same message-log rows as
//! router/central.py writes. Anything else is handed, untouched, to Python's
//! `Central._on_message`, which applies the full rules (queues, decisions,
//! reservations, the task layer, every error reply; a header whose sender is not the
//! key's module is Python's to deny).
//!
//! Routes: `set_routes` replaces the table, `update_routes` changes the named routes
//! only (a registration touches its own messages, not every message). Named formats
//! are defined once in the lane's format registry, which keeps every format it compiled
//! (a named format never changes once defined), so a text is compiled once.
//!
//! Slots: a [`Cell`] per resource counts the slots in use and how many messages wait
//! in Python's queue. The lane takes a slot only when nobody waits; when a fast message
//! frees a slot and someone waits, it asks Python to pump that queue. Lock order: no
//! lane lock is ever held while the GIL is taken.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, OnceLock, RwLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyTuple};
use serde_json::Value;
use tca::format::{Format, Registry};
use tca::protocol::{Header, FLAG_LOG_DATA};
use zenoh::bytes::ZBytes;
use zenoh::key_expr::KeyExpr;
use zenoh::qos::CongestionControl;
use zenoh::query::{ConsolidationMode, Query as ZQuery, Reply as ZReply};
use zenoh::Wait;

use crate::session::{call_py, Query};
use crate::text::{error_payload, g3, pyrepr};

pub const MSG_KEYS: &str = "tca/central/by/*/msg/*";
const BY_PREFIX: &str = "tca/central/by/";

/// `(module, name)` of `tca/central/by/<module>/msg/<name>`, or None.
fn parse_msg_key(key: &str) -> Option<(&str, &str)> {
    let (module, rest) = key.strip_prefix(BY_PREFIX)?.split_once('/')?;
    let name = rest.strip_prefix("msg/")?;
    if module.is_empty() || name.is_empty() || name.contains('/') {
        return None;
    }
    Some((module, name))
}

// -- slots ----------------------------------------------------------------------------

#[derive(Default)]
struct Slots {
    capacity: u32,
    in_use: u32,
    queued: u32,
    reserved: bool,
    handled: u64,
}

/// A resource's slots: capacity, in use, how many wait in Python's queue.
pub struct Cell {
    name: String,
    s: Mutex<Slots>,
}

impl Cell {
    /// The fast lane's claim: a slot when one is free, nobody waits and nobody reserved it.
    fn take_fast(&self) -> bool {
        let mut s = self.s.lock().unwrap();
        if !s.reserved && s.queued == 0 && s.in_use < s.capacity {
            s.in_use += 1;
            true
        } else {
            false
        }
    }

    /// Give a slot back; true if messages wait in Python's queue.
    fn release(&self, handled: bool) -> bool {
        let mut s = self.s.lock().unwrap();
        s.in_use = s.in_use.saturating_sub(1);
        if handled {
            s.handled += 1;
        }
        s.queued > 0
    }

    fn queued(&self) -> u32 {
        self.s.lock().unwrap().queued
    }
}

/// Python's handle on a [`Cell`] (router/registry.py `Resource.cell`).
#[pyclass(module = "router._native", frozen)]
pub struct ResourceCell(pub Arc<Cell>);

impl ResourceCell {
    pub fn new(name: String, capacity: u32) -> Self {
        ResourceCell(Arc::new(Cell { name, s: Mutex::new(Slots { capacity, ..Slots::default() }) }))
    }
}

#[pymethods]
impl ResourceCell {
    /// Take a slot if one is free and nobody waits (the reservation is Python's to check).
    fn take_if_free(&self) -> bool {
        let mut s = self.0.s.lock().unwrap();
        if s.queued == 0 && s.in_use < s.capacity {
            s.in_use += 1;
            true
        } else {
            false
        }
    }

    /// Take a slot if one is free (for a message leaving the queue).
    fn try_acquire(&self) -> bool {
        let mut s = self.0.s.lock().unwrap();
        if s.in_use < s.capacity {
            s.in_use += 1;
            true
        } else {
            false
        }
    }

    /// Give a slot back (`handled`: a message finished on it); true if any wait.
    #[pyo3(signature = (handled=true))]
    fn release(&self, handled: bool) -> bool {
        self.0.release(handled)
    }

    /// How many messages wait in Python's queue of this resource.
    fn set_queued(&self, n: u32) {
        self.0.s.lock().unwrap().queued = n;
    }

    /// Whether a module reserved the resource (the fast lane then stays off it).
    fn set_reserved(&self, on: bool) {
        self.0.s.lock().unwrap().reserved = on;
    }

    #[getter]
    fn name(&self) -> &str {
        &self.0.name
    }

    #[getter]
    fn in_use(&self) -> u32 {
        self.0.s.lock().unwrap().in_use
    }

    #[getter]
    fn queued(&self) -> u32 {
        self.0.queued()
    }

    #[getter]
    fn handled(&self) -> u64 {
        self.0.s.lock().unwrap().handled
    }

    #[getter]
    fn get_capacity(&self) -> u32 {
        self.0.s.lock().unwrap().capacity
    }

    #[setter]
    fn set_capacity(&self, n: u32) {
        self.0.s.lock().unwrap().capacity = n;
    }
}

// -- the routing table ------------------------------------------------------------------

struct Target {
    module: String,
    key: KeyExpr<'static>,
    cell: Arc<Cell>,
}

struct Route {
    name: String,
    cls: String,
    fmt: Option<Arc<Format>>,
    rfmt: Option<Arc<Format>>,
    rfmt_text: String,
    targets: Vec<Target>,
}

/// A route as Python gives it: `(name, class, format, reply_format, [(module, key, cell)])`.
pub type RouteSpec = (String, String, String, String, Vec<(String, String, Arc<Cell>)>);

// -- taps (PROTOCOL.md §16) ---------------------------------------------------------------

/// A module's tap, as Python gives it: `(id, key, pattern, replies)`.
pub type TapSpec = (u64, String, String, bool);

/// A tap: records of messages whose name matches `pattern` go to `key`.
pub struct LaneTap {
    key: KeyExpr<'static>,
    chunks: Vec<String>,
    replies: bool,
}

/// Whether one chunk of a name matches one chunk of a pattern: `*` inside a chunk stands
/// for any characters (the chunk has no dots), as blackboard/board.py compile_pattern.
fn chunk_matches(pat: &str, s: &str) -> bool {
    if !pat.contains('*') {
        return pat == s;
    }
    let pieces: Vec<&str> = pat.split('*').collect();
    let (first, last) = (pieces[0], pieces[pieces.len() - 1]);
    if s.len() < first.len() + last.len() || !s.starts_with(first) || !s.ends_with(last) {
        return false;
    }
    let mut at = first.len();
    let end = s.len() - last.len();
    for piece in &pieces[1..pieces.len() - 1] {
        match s[at..end].find(piece) {
            Some(i) => at += i + piece.len(),
            None => return false,
        }
    }
    true
}

/// A dotted name against a dotted pattern: `*` one chunk, `**` any number of chunks (none
/// too). Dynamic programming over (pattern chunk, name chunk): no backtracking blow-up.
fn name_matches(chunks: &[String], name: &str) -> bool {
    let parts: Vec<&str> = name.split('.').collect();
    let (n, m) = (chunks.len(), parts.len());
    // ok[j]: pattern chunks [..i] match name chunks [..j]
    let mut ok = vec![false; m + 1];
    ok[0] = true;
    for c in chunks {
        let mut next = vec![false; m + 1];
        if c == "**" {
            let mut any = false;
            for j in 0..=m {
                any |= ok[j];
                next[j] = any;
            }
        } else {
            for j in 1..=m {
                next[j] = ok[j - 1] && chunk_matches(c, parts[j - 1]);
            }
        }
        ok = next;
    }
    let _ = n;
    ok[m]
}

// -- jobs ---------------------------------------------------------------------------------

/// One delivery of a fast message to one handler.
struct Job {
    id: u64,
    route: Arc<Route>,
    target: usize,
    query: Mutex<Option<ZQuery>>,
    sender: String,
    parent: u64,
    keep_data: bool,
    payload: ZBytes,
    attachment: ZBytes,
    received: f64,
    t0: Instant,
    timeout: Duration,
    done: AtomicBool,
    taps: Vec<Arc<LaneTap>>, // the taps that match (empty unless someone taps)
    header_id: u64,
}

impl Job {
    fn target(&self) -> &Target {
        &self.route.targets[self.target]
    }
}

enum Work {
    NoReply(Arc<Job>),
    Repump(String),
}

/// How long after a delivery ended without a reply central waits for the handler's
/// liveliness token to go before it calls it the handler's failure (PROTOCOL.md §8): a
/// module that died is failed by `module_gone` (`module_died`) within this time.
pub const NO_REPLY_GRACE: Duration = Duration::from_millis(1000);

/// The kinds a handler may answer with (PROTOCOL.md §7, §12); any other becomes
/// `handler_failed`, as router/central.py HANDLER_KINDS.
const HANDLER_KINDS: &[&str] = &["handler_failed", "task_failed", "unknown_message", "no_handler", "bad_data",
                                  "bad_request", "module_died", "timeout", "refused", "denied"];

pub struct LaneConfig {
    pub fallback: PyObject,
    pub repump: PyObject,
    pub default_timeout: Duration,
    pub max_payload: usize,
    pub max_queue: usize,
    pub log_data: bool,
}

type Row = (f64, String, String, String, String, String, f64, usize, usize, u64, Option<String>, Option<Vec<u8>>);

#[derive(Default)]
struct Stats {
    received: AtomicU64,
    fast: AtomicU64,
    slow: AtomicU64,
    forwarded: AtomicU64,
    errors: AtomicU64,
    ns_in: AtomicU64,
    ns_out: AtomicU64,
}

pub struct Lane {
    pub open: Arc<AtomicBool>,
    session: zenoh::Session,
    cfg: OnceLock<LaneConfig>,
    routes: RwLock<HashMap<String, Arc<Route>>>,
    formats: Mutex<Registry>,
    inflight: Mutex<HashMap<String, HashMap<u64, Arc<Job>>>>,
    ids: AtomicU64,
    log: Mutex<Vec<Row>>,
    stats: Stats,
    work: Mutex<Option<mpsc::Sender<Work>>>,
    tapping: AtomicBool,
    taps: RwLock<Vec<Arc<LaneTap>>>,
}

fn now_unix() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

impl Lane {
    pub fn new(session: zenoh::Session) -> Arc<Lane> {
        Arc::new(Lane {
            open: Arc::new(AtomicBool::new(true)),
            session,
            cfg: OnceLock::new(),
            routes: RwLock::new(HashMap::new()),
            formats: Mutex::new(Registry::new()),
            inflight: Mutex::new(HashMap::new()),
            ids: AtomicU64::new(1),
            log: Mutex::new(Vec::new()),
            stats: Stats::default(),
            work: Mutex::new(None),
            tapping: AtomicBool::new(false),
            taps: RwLock::new(Vec::new()),
        })
    }

    pub fn configure(self: &Arc<Self>, cfg: LaneConfig) -> PyResult<()> {
        self.cfg.set(cfg).map_err(|_| PyRuntimeError::new_err("the fast lane is already started"))?;
        // The worker: finishing a message whose get ended without a reply (that may
        // happen inside zenoh's teardown of a dead link, where calling zenoh is unsafe),
        // and asking Python to pump a queue (never from zenoh's thread with a lock held).
        let (tx, rx) = mpsc::channel::<Work>();
        *self.work.lock().unwrap() = Some(tx);
        let lane = Arc::downgrade(self);
        std::thread::Builder::new()
            .name("tca-lane".into())
            .spawn(move || {
                // deliveries that ended without a reply, checked again after NO_REPLY_GRACE
                let mut late: std::collections::VecDeque<(Instant, Arc<Job>)> = Default::default();
                loop {
                    let got = match late.front() {
                        None => rx.recv().map_err(|_| mpsc::RecvTimeoutError::Disconnected),
                        Some((due, _)) => rx.recv_timeout(due.saturating_duration_since(Instant::now())),
                    };
                    let Some(lane) = lane.upgrade() else { break };
                    match got {
                        Ok(Work::NoReply(job)) => {
                            if lane.no_reply(&job) {
                                late.push_back((Instant::now() + NO_REPLY_GRACE, job));
                            }
                        }
                        Ok(Work::Repump(res)) => {
                            if let Some(cfg) = lane.cfg.get() {
                                call_py(&lane.open, |py| cfg.repump.call1(py, (res,)).map(|_| ()));
                            }
                        }
                        Err(mpsc::RecvTimeoutError::Timeout) => {}
                        Err(mpsc::RecvTimeoutError::Disconnected) => break,
                    }
                    let now = Instant::now();
                    while late.front().is_some_and(|(due, _)| *due <= now) {
                        let (_, job) = late.pop_front().unwrap();
                        lane.no_reply_late(&job);
                    }
                }
            })
            .map_err(|e| PyRuntimeError::new_err(format!("the fast lane could not start its thread: {e}")))?;
        Ok(())
    }

    pub fn close(&self) {
        self.open.store(false, Ordering::Release);
        self.work.lock().unwrap().take(); // ends the worker
    }

    fn post(&self, w: Work) {
        if let Some(tx) = self.work.lock().unwrap().as_ref() {
            let _ = tx.send(w);
        }
    }

    /// Replace the routing table (see [`RouteSpec`]); `formats`: named formats in
    /// definition order. Returns the names left to Python (a format that does not
    /// compile here, a handler key that does not parse). Callers serialize the calls
    /// that change the table (central makes them with its lock held).
    pub fn set_routes(&self, routes: Vec<RouteSpec>, formats: Vec<(String, String)>) -> Vec<String> {
        let (built, left) = self.build(routes, formats);
        let table: HashMap<String, Arc<Route>> = built.into_iter().filter_map(|(n, r)| Some((n, r?))).collect();
        *self.routes.write().unwrap() = table;
        left
    }

    /// Change the named routes only: each of `upserts` replaces (or adds) its route,
    /// `removed` go; `formats`: named formats new since the last call (defining one
    /// again with the same text is a no-op). Returns the names left to Python.
    pub fn update_routes(&self, upserts: Vec<RouteSpec>, removed: Vec<String>, formats: Vec<(String, String)>)
                         -> Vec<String> {
        let (built, left) = self.build(upserts, formats);
        let mut table = self.routes.write().unwrap();
        for name in &removed {
            table.remove(name);
        }
        for (name, route) in built {
            match route {
                Some(r) => table.insert(name, r),
                None => table.remove(&name),
            };
        }
        left
    }

    /// The routes of `specs` (None: not routable here), and the names left to Python.
    fn build(&self, specs: Vec<RouteSpec>, formats: Vec<(String, String)>)
             -> (Vec<(String, Option<Arc<Route>>)>, Vec<String>) {
        type Compiled = (Option<Arc<Format>>, Option<Arc<Format>>);
        let compiled: Vec<Option<Compiled>> = {
            let mut reg = self.formats.lock().unwrap();
            for (name, text) in &formats {
                let _ = reg.define(name, text); // one that fails leaves its users to Python
            }
            let mut compile = |t: &str| -> Result<Option<Arc<Format>>, ()> {
                if t.trim().is_empty() { Ok(None) } else { reg.compile(t).map(Some).map_err(|_| ()) }
            };
            specs.iter().map(|(_, _, f, r, _)| Some((compile(f).ok()?, compile(r).ok()?))).collect()
        };
        let mut out = Vec::with_capacity(specs.len());
        let mut left = Vec::new();
        for ((name, cls, _, rtext, targets), c) in specs.into_iter().zip(compiled) {
            let Some((fmt, rfmt)) = c else {
                left.push(name.clone());
                out.push((name, None));
                continue;
            };
            let ts: Result<Vec<Target>, ()> = targets
                .into_iter()
                .map(|(module, key, cell)| Ok(Target { module, key: Self::handler_key(key).ok_or(())?, cell }))
                .collect();
            let route = match ts {
                Err(()) => {
                    left.push(name.clone());
                    None
                }
                Ok(ts) if ts.is_empty() => None,
                Ok(ts) => Some(Arc::new(Route { name: name.clone(), cls, fmt, rfmt, rfmt_text: rtext, targets: ts })),
            };
            out.push((name, route));
        }
        (out, left)
    }

    /// How many messages the lane routes now.
    pub fn route_count(&self) -> usize {
        self.routes.read().unwrap().len()
    }

    /// The table, for tests and inspection: name -> (class, format, reply format,
    /// [(handler, resource)]).
    pub fn route_table(&self) -> HashMap<String, (String, String, String, Vec<(String, String)>)> {
        let table = self.routes.read().unwrap();
        table
            .values()
            .map(|r| {
                let text = |f: &Option<Arc<Format>>| f.as_ref().map_or(String::new(), |f| f.text().to_string());
                let modules = r.targets.iter().map(|t| (t.module.clone(), t.cell.name.clone())).collect();
                (r.name.clone(), (r.cls.clone(), text(&r.fmt), text(&r.rfmt), modules))
            })
            .collect()
    }

    /// A handler's key. Not declared on the session: zenoh 1.10's `declare_keyexpr`
    /// scans every key the session declared (measured: 4,900 declarations/s at 2k keys,
    /// 420/s at 8k), which made each registration cost more than the last, while a get
    /// on a declared key measured no cheaper than on its text (13.8 us CPU either way).
    fn handler_key(key: String) -> Option<KeyExpr<'static>> {
        KeyExpr::try_from(key).ok()
    }

    // -- the way in ---------------------------------------------------------------------

    pub fn on_msg(self: &Arc<Self>, q: ZQuery) {
        let t = Instant::now();
        self.stats.received.fetch_add(1, Ordering::Relaxed);
        if let Some(q) = self.route_fast(q) {
            self.stats.slow.fetch_add(1, Ordering::Relaxed);
            if let Some(cfg) = self.cfg.get() {
                call_py(&self.open, |py| {
                    let obj = Py::new(py, Query::new(py, q))?;
                    cfg.fallback.call1(py, (obj,)).map(|_| ())
                });
            }
        } else {
            self.stats.fast.fetch_add(1, Ordering::Relaxed);
            self.stats.ns_in.fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
        }
    }

    /// Route `q` natively; gives it back (Some) when Python must handle it.
    fn route_fast(self: &Arc<Self>, q: ZQuery) -> Option<ZQuery> {
        let Some(cfg) = self.cfg.get() else { return Some(q) };
        let Some(attachment) = q.attachment().cloned() else { return Some(q) };
        let payload = q.payload().cloned().unwrap_or_default();
        if attachment.len() > cfg.max_payload || payload.len() > cfg.max_payload {
            return Some(q);
        }
        let header = match Header::unpack(&attachment.to_bytes()) {
            Ok(h) => h,
            Err(_) => return Some(q),
        };
        // Identity is the key: a sender other than the key's module is Python's to deny.
        let names_match = parse_msg_key(q.key_expr().as_str())
            .is_some_and(|(module, name)| module == header.sender && name == header.name);
        if !names_match {
            return Some(q);
        }
        let route = {
            let table = self.routes.read().unwrap();
            match table.get(&header.name) {
                Some(r) => r.clone(),
                None => return Some(q),
            }
        };
        let fits = match &route.fmt {
            None => payload.is_empty(),
            Some(f) => f.validate(&payload.to_bytes()).is_ok(),
        };
        if !fits {
            return Some(q);
        }
        let broadcast = match route.cls.as_str() {
            "query" | "inform" => false,
            "broadcast" => true,
            _ => return Some(q),
        };
        let n = if broadcast { route.targets.len() } else { 1 };
        if route.cls != "query" && route.targets[..n].iter().any(|t| t.cell.queued() as usize >= cfg.max_queue) {
            return Some(q); // a full queue: Python refuses (or drops the full copies)
        }
        let mut taken = 0;
        while taken < n && route.targets[taken].cell.take_fast() {
            taken += 1;
        }
        if taken < n {
            for t in &route.targets[..taken] {
                if t.cell.release(false) {
                    self.post(Work::Repump(t.cell.name.clone()));
                }
            }
            return Some(q);
        }
        let timeout = if header.timeout_ms > 0 { Duration::from_millis(header.timeout_ms as u64) } else { cfg.default_timeout };
        let (received, t0) = (now_unix(), Instant::now());
        let keep_data = cfg.log_data || header.flags & FLAG_LOG_DATA != 0;
        let mut query = if route.cls == "query" {
            Some(q)
        } else {
            // inform, broadcast: accepted now
            let _ = q.reply(q.key_expr().clone(), ZBytes::new()).wait();
            drop(q);
            None
        };
        let taps = if self.tapping.load(Ordering::Acquire) { self.taps_for(&route.name) } else { Vec::new() };
        for target in 0..n {
            let job = Arc::new(Job {
                id: self.ids.fetch_add(1, Ordering::Relaxed),
                route: route.clone(),
                target,
                query: Mutex::new(query.take()),
                sender: header.sender.clone(),
                parent: header.parent,
                keep_data,
                payload: payload.clone(),
                attachment: attachment.clone(),
                received,
                t0,
                timeout,
                done: AtomicBool::new(false),
                taps: taps.clone(),
                header_id: header.id,
            });
            if !job.taps.is_empty() {
                self.tap_sent(&job);
            }
            self.forward(job);
        }
        None
    }

    fn forward(self: &Arc<Self>, job: Arc<Job>) {
        let t = job.target();
        self.inflight.lock().unwrap().entry(t.module.clone()).or_default().insert(job.id, job.clone());
        self.stats.forwarded.fetch_add(1, Ordering::Relaxed);
        struct Done(Arc<Lane>, Arc<Job>);
        impl Drop for Done {
            fn drop(&mut self) {
                if !self.1.done.load(Ordering::Acquire) {
                    self.0.post(Work::NoReply(self.1.clone()));
                }
            }
        }
        let done = Done(self.clone(), job.clone());
        let (lane, j) = (self.clone(), job.clone());
        let r = self
            .session
            .get(&t.key)
            .payload(job.payload.clone())
            .attachment(job.attachment.clone())
            .consolidation(ConsolidationMode::None)
            .timeout(job.timeout)
            .callback(move |r: ZReply| {
                let _keep = &done;
                lane.on_reply(&j, r);
            })
            .wait();
        if let Err(e) = r {
            let text = format!("message {}: central could not forward to {}: {e}", pyrepr(&job.route.name), pyrepr(&t.module));
            self.finish(&job, "error", Some(text), None, None);
        }
    }

    // -- the way back -------------------------------------------------------------------

    fn on_reply(self: &Arc<Self>, job: &Arc<Job>, r: ZReply) {
        if job.done.load(Ordering::Acquire) {
            return;
        }
        let t = Instant::now();
        self.on_reply_inner(job, r);
        self.stats.ns_out.fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
    }

    fn on_reply_inner(self: &Arc<Self>, job: &Arc<Job>, r: ZReply) {
        let Some(cfg) = self.cfg.get() else { return };
        let (name, module) = (pyrepr(&job.route.name), pyrepr(&job.target().module));
        match r.result() {
            Ok(sample) => {
                let body = sample.payload();
                if body.len() > cfg.max_payload {
                    let text = format!("message {name}: the reply of {module} is {} bytes, over the limit of {} bytes \
                                        (TCA_MAX_PAYLOAD)", body.len(), cfg.max_payload);
                    self.finish(job, "handler_failed", Some(text), None, None);
                    return;
                }
                let wants = job.query.lock().unwrap().is_some();
                if let (true, Some(rf)) = (wants, &job.route.rfmt) {
                    if let Err(e) = rf.validate(&body.to_bytes()) {
                        let text = format!("message {name}: the reply of {module} does not fit reply format {}: {e}",
                                           pyrepr(&job.route.rfmt_text));
                        self.finish(job, "handler_failed", Some(text), None, None);
                        return;
                    }
                }
                self.finish(job, "ok", None, Some(body.clone()), None);
            }
            Err(e) => {
                let raw = e.payload().to_bytes();
                let (mut kind, message, data, json) = parse_error(&raw);
                let text = if kind == "timeout" && !json {
                    // zenoh's own bare "Timeout", not the handler's answer
                    format!("message {name} to {module}: no answer within {} s", g3(job.timeout.as_secs_f64()))
                } else if kind == "timeout" {
                    format!("message {name}: handler {module} answered timeout: {message}")
                } else if HANDLER_KINDS.contains(&kind.as_str()) {
                    format!("message {name}: handler {module} failed: {message}")
                } else {
                    let said = if kind == "error" {
                        String::new()
                    } else {
                        format!(" (it answered kind {}, which a handler may not send: PROTOCOL.md §7)", pyrepr(&kind))
                    };
                    kind = "handler_failed".into();
                    format!("message {name}: handler {module} failed: {message}{said}")
                };
                self.finish(job, &kind, Some(text), None, data);
            }
        }
    }

    /// The get ended without a reply: the deadline passed (`timeout` now), or the handler
    /// went away or dropped the delivery: true to check again after [`NO_REPLY_GRACE`].
    fn no_reply(self: &Arc<Self>, job: &Arc<Job>) -> bool {
        if job.done.load(Ordering::Acquire) {
            return false;
        }
        if job.t0.elapsed() + Duration::from_millis(20) >= job.timeout {
            let (name, module) = (pyrepr(&job.route.name), pyrepr(&job.target().module));
            let text = format!("message {name} to {module}: no answer within {} s", g3(job.timeout.as_secs_f64()));
            self.finish(job, "timeout", Some(text), None, None);
            return false;
        }
        true
    }

    /// [`NO_REPLY_GRACE`] after a delivery ended without a reply: a handler module whose
    /// token went is failed by `module_gone` meanwhile (`module_died`); one still there
    /// ended the delivery itself (PROTOCOL.md §8): `handler_failed`, and it stays registered.
    fn no_reply_late(self: &Arc<Self>, job: &Arc<Job>) {
        if job.done.load(Ordering::Acquire) {
            return;
        }
        let (name, module) = (pyrepr(&job.route.name), pyrepr(&job.target().module));
        if job.t0.elapsed() >= job.timeout {
            let text = format!("message {name} to {module}: no answer within {} s", g3(job.timeout.as_secs_f64()));
            self.finish(job, "timeout", Some(text), None, None);
        } else {
            let text = format!("message {name} from {}: handler module {module} ended the delivery without a reply \
                                (its liveliness token is still there: it stays registered)", pyrepr(&job.sender));
            self.finish(job, "handler_failed", Some(text), None, None);
        }
    }

    /// Answer the sender, free the slot, log; once per job.
    fn finish(self: &Arc<Self>, job: &Arc<Job>, outcome: &str, error: Option<String>, body: Option<ZBytes>,
              data: Option<Value>) {
        if job.done.swap(true, Ordering::AcqRel) {
            return;
        }
        let t = job.target();
        if let Some(m) = self.inflight.lock().unwrap().get_mut(&t.module) {
            m.remove(&job.id);
        }
        let waiting = t.cell.release(true);
        let reply_size = body.as_ref().map_or(0, |b| b.len());
        if !job.taps.is_empty() {
            self.tap_done(job, outcome, error.as_deref(), body.as_ref());
        }
        if let Some(q) = job.query.lock().unwrap().take() {
            let _ = if outcome == "ok" {
                // On the query's own key: tca/central/by/<sender>/msg/<name> (checked on the way in).
                q.reply(q.key_expr().clone(), body.unwrap_or_default()).wait()
            } else {
                let text = error.as_deref().unwrap_or(outcome);
                q.reply_err(error_payload(outcome, text, &job.route.name, &t.module, data.as_ref())).wait()
            };
        }
        if outcome != "ok" {
            self.stats.errors.fetch_add(1, Ordering::Relaxed);
        }
        let data_bytes = if job.keep_data { Some(job.payload.to_bytes().into_owned()) } else { None };
        self.log.lock().unwrap().push((
            job.received,
            job.route.cls.clone(),
            job.route.name.clone(),
            job.sender.clone(),
            t.module.clone(),
            outcome.to_string(),
            job.t0.elapsed().as_secs_f64() * 1000.0,
            job.payload.len(),
            reply_size,
            job.parent,
            error,
            data_bytes,
        ));
        if waiting {
            self.post(Work::Repump(t.cell.name.clone()));
        }
    }

    // -- taps ----------------------------------------------------------------------------

    /// Replace the taps (Python keeps them, router/central.py); none: the hot path costs
    /// one atomic load.
    pub fn set_taps(&self, specs: Vec<TapSpec>) -> Result<(), String> {
        let mut taps = Vec::with_capacity(specs.len());
        for (_id, key, pattern, replies) in specs {
            let key = KeyExpr::try_from(key).map_err(|e| format!("bad tap key: {e}"))?;
            taps.push(Arc::new(LaneTap { key, chunks: pattern.split('.').map(str::to_string).collect(), replies }));
        }
        let on = !taps.is_empty();
        *self.taps.write().unwrap() = taps;
        self.tapping.store(on, Ordering::Release);
        Ok(())
    }

    fn taps_for(&self, name: &str) -> Vec<Arc<LaneTap>> {
        self.taps.read().unwrap().iter().filter(|t| name_matches(&t.chunks, name)).cloned().collect()
    }

    /// Publish a tap record: congestion control drop, so a slow or absent subscriber
    /// never holds routing up (the record is lost instead).
    fn tap_put(&self, key: &KeyExpr<'static>, payload: ZBytes, attachment: Vec<u8>) {
        let _ = self.session.put(key, payload).attachment(attachment).congestion_control(CongestionControl::Drop).wait();
    }

    /// The record's attachment: `u8 1 | u32 H | header | u32 J | JSON` (modules/tap.py).
    fn tap_attachment(job: &Job, meta: &Value) -> Vec<u8> {
        let header = job.attachment.to_bytes();
        let json = serde_json::to_vec(meta).unwrap_or_default();
        let mut att = Vec::with_capacity(9 + header.len() + json.len());
        att.push(1u8);
        att.extend_from_slice(&(header.len() as u32).to_le_bytes());
        att.extend_from_slice(&header);
        att.extend_from_slice(&(json.len() as u32).to_le_bytes());
        att.extend_from_slice(&json);
        att
    }

    fn tap_meta(job: &Job, event: &str) -> serde_json::Map<String, Value> {
        let mut m = serde_json::Map::new();
        m.insert("event".into(), event.into());
        m.insert("ts".into(), job.received.into());
        m.insert("class".into(), job.route.cls.clone().into());
        m.insert("name".into(), job.route.name.clone().into());
        m.insert("sender".into(), job.sender.clone().into());
        m.insert("handler".into(), job.target().module.clone().into());
        m.insert("id".into(), job.header_id.into());
        m.insert("parent".into(), job.parent.into());
        m.insert("size".into(), job.payload.len().into());
        m
    }

    fn tap_sent(&self, job: &Job) {
        let mut att = None;
        for t in job.taps.iter().filter(|t| !t.replies) {
            let a = att.get_or_insert_with(|| Self::tap_attachment(job, &Value::Object(Self::tap_meta(job, "sent"))));
            self.tap_put(&t.key, job.payload.clone(), a.clone());
        }
    }

    fn tap_done(&self, job: &Job, outcome: &str, error: Option<&str>, body: Option<&ZBytes>) {
        if !job.taps.iter().any(|t| t.replies) {
            return;
        }
        let mut m = Self::tap_meta(job, "done");
        m.insert("outcome".into(), outcome.into());
        m.insert("latency_ms".into(), (job.t0.elapsed().as_secs_f64() * 1000.0).into());
        m.insert("error".into(), error.map_or(Value::Null, |e| e.into()));
        let reply = if outcome == "ok" && job.route.cls == "query" { body } else { None };
        let payload = match reply {
            Some(r) => {
                m.insert("reply_size".into(), r.len().into());
                let mut v = job.payload.to_bytes().into_owned();
                v.extend_from_slice(&r.to_bytes());
                ZBytes::from(v)
            }
            None => job.payload.clone(),
        };
        let att = Self::tap_attachment(job, &Value::Object(m));
        for t in job.taps.iter().filter(|t| t.replies) {
            self.tap_put(&t.key, payload.clone(), att.clone());
        }
    }

    // -- for Python ----------------------------------------------------------------------

    pub fn module_gone(self: &Arc<Self>, module: &str, why: &str) -> usize {
        let jobs: Vec<Arc<Job>> = self.inflight.lock().unwrap().remove(module).map(|m| m.into_values().collect()).unwrap_or_default();
        for job in &jobs {
            let text = format!("message {} from {}: handler module {} died before answering ({why})",
                               pyrepr(&job.route.name), pyrepr(&job.sender), pyrepr(module));
            self.finish(job, "module_died", Some(text), None, None);
        }
        jobs.len()
    }

    pub fn inflight(&self, module: &str) -> usize {
        self.inflight.lock().unwrap().get(module).map_or(0, |m| m.len())
    }

    pub fn drain_log<'py>(&self, py: Python<'py>) -> PyResult<Vec<Bound<'py, PyTuple>>> {
        let rows = std::mem::take(&mut *self.log.lock().unwrap());
        rows.into_iter()
            .map(|(ts, cls, name, sender, module, outcome, ms, size, rsize, parent, error, data)| {
                let data = data.map(|d| PyBytes::new(py, &d)); // bytes, not a list of ints
                (ts, cls, name, sender, module, outcome, ms, size, rsize, parent, error, data).into_pyobject(py)
            })
            .collect()
    }

    pub fn stats(&self) -> HashMap<&'static str, u64> {
        let s = &self.stats;
        HashMap::from([
            ("received", s.received.load(Ordering::Relaxed)),
            ("fast", s.fast.load(Ordering::Relaxed)),
            ("slow", s.slow.load(Ordering::Relaxed)),
            ("forwarded", s.forwarded.load(Ordering::Relaxed)),
            ("errors", s.errors.load(Ordering::Relaxed)),
            ("ns_in", s.ns_in.load(Ordering::Relaxed)),
            ("ns_out", s.ns_out.load(Ordering::Relaxed)),
            ("routes", self.route_count() as u64),
        ])
    }
}

/// An error reply's kind, message and data, as modules.protocol.parse_error_payload, and
/// whether it was a JSON error payload (false: a bare text, such as zenoh's "Timeout").
fn parse_error(raw: &[u8]) -> (String, String, Option<Value>, bool) {
    if let Ok(Value::Object(doc)) = serde_json::from_slice::<Value>(raw) {
        if let Some(kind) = doc.get("kind") {
            let kind = kind.as_str().map(str::to_string).unwrap_or_else(|| kind.to_string());
            let message = match doc.get("message") {
                Some(Value::String(s)) => s.clone(),
                Some(v) => v.to_string(),
                None => String::new(),
            };
            return (kind, message, doc.get("data").cloned(), true);
        }
    }
    let text = String::from_utf8_lossy(raw).to_string();
    let kind = if text.trim().eq_ignore_ascii_case("timeout") { "timeout" } else { "error" };
    (kind.into(), text, None, false)
}

#[cfg(test)]
mod tests {
    use super::name_matches;

    fn m(p: &str, n: &str) -> bool {
        name_matches(&p.split('.').map(str::to_string).collect::<Vec<_>>(), n)
    }

    #[test]
    fn patterns_match_as_the_blackboards() {
        assert!(m("a.*", "a.b") && !m("a.*", "a.b.c") && !m("a.*", "a"));
        assert!(m("a.**", "a") && m("a.**", "a.b.c") && m("**", "x") && m("**.c", "a.b.c"));
        assert!(m("a*b", "axxb") && m("a*b", "ab") && !m("a*b", "axc") && m("*", "x") && !m("*", "x.y"));
        assert!(m("a.**.c.**.e", "a.b.c.d.e") && !m("a.**.c", "a.b.d"));
        assert!(m("exact", "exact") && !m("exact", "exactly"));
    }
}
