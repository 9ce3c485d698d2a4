//! A tca module: connect to central, handle messages, send messages.
//!
//! ```no_run
//! use serde_json::json;
//! use tca::Module;
//!
//! let m = Module::builder("ranger").capacity(2).build().unwrap();
//! m.define_format("Point", "{x: double, y: double}").unwrap();
//! m.handle_query("range", "Point", "double", |p, _ctx| {
//!     let (x, y) = (p["x"].as_f64().unwrap(), p["y"].as_f64().unwrap());
//!     Ok(json!((x * x + y * y).sqrt()))
//! }).unwrap();
//! m.connect().unwrap();
//! m.run().unwrap(); // serve until SIGINT/SIGTERM or stop()
//! ```
//!
//! Lifecycle: [`ModuleBuilder::build`] does no I/O; [`Module::connect`] opens the
//! zenoh client session, declares the liveliness token `tca/alive/<name>/<instance>`
//! and the queryable `tca/handle/<name>`, and registers the module's formats,
//! resources and messages; [`Module::close`] withdraws all of it. Handlers added after
//! `connect()` are registered with central at once. `connect()` waits for central (start
//! order does not matter), retrying with backoff until it answers, unless
//! [`ModuleBuilder::retry_for`] or `$TCA_CONNECT_TIMEOUT` bounds the wait; a central that
//! refuses the login fails at once. [`Module::every`] runs a callback at a fixed rate on a
//! thread of its own (a [`Timer`]); `close()` cancels the module's timers.
//!
//! Handlers run on the module's worker threads (as many as its largest resource
//! capacity), never on zenoh's threads, so a handler may itself send queries. A
//! handler registered with `inline: true` runs directly in zenoh's callback: the lowest
//! latency, for short handlers that never block and never send messages.
//!
//! Reconnection (PROTOCOL.md §8): zenoh reconnects a client session by itself when
//! central restarts or a link comes back, and re-declares the module's token and
//! queryable. The module watches central's liveliness token `tca/central/alive/<epoch>`;
//! when central comes back (a new epoch, or the same one after it was lost) it registers
//! everything again, on a background thread that retries with backoff (50 ms doubling
//! to 2 s); [`Module::reconnects`] counts the times. A query in flight when the
//! connection drops is not resent: it fails at once with [`TcaError::NotConnected`]
//! saying so (not with a timeout).
//!
//! Keys (PROTOCOL.md §2, protocol version 2): everything the module sends as itself goes
//! under `tca/central/by/<name>/`: messages on `msg/<message>`, control on `ctl/<op>`
//! (`challenge`, `register`, `unregister`, `describe`, ...), the blackboard on `bb/<op>`
//! and the task layer on `task/<op>`. Central takes the acting module from that key.
//!
//! Access (§14): a central with an access policy needs credentials:
//! [`ModuleBuilder::user`] and [`ModuleBuilder::password`] (else `$TCA_USER`, default the
//! module name, and `$TCA_PASSWORD`). They log the zenoh session in; every registration
//! (the first, each later addition, and the one after central restarts) first gets a
//! fresh nonce from `ctl/challenge` and proves the password on it (`"user"`, `"nonce"`,
//! `"auth"`: [`crate::protocol::register_proof`]), and the token central answers with is
//! sent as `"_token"` with every blackboard, task and unregister request. On a `tls/`
//! endpoint the session checks central's certificate against the CA file of
//! [`ModuleBuilder::tls_ca`] (else `$TCA_TLS_CA`).
//!
//! `Module` is a cheap handle (an `Arc`): clone it into threads. The session closes
//! when `close()` is called or the last handle is dropped.
//!
//! Goals and commands (PROTOCOL.md §13): [`Module::handle_goal`] and
//! [`Module::handle_command`] register their handlers; the senders and the task
//! operations are in [`crate::task`]. While a handler runs, the node it handles is the
//! *current node* of its thread ([`crate::current_node`]): goals and commands it posts
//! become children of that node unless told otherwise.

use std::collections::{BTreeMap, HashMap};
use std::hash::{BuildHasher, Hasher};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Condvar, Mutex, RwLock, Weak};
use std::time::{Duration, Instant};

use serde_json::{json, Map, Value};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::query::{ConsolidationMode, Query, Queryable, Reply};
use zenoh::sample::{Sample, SampleKind};
use zenoh::{Session, Wait};

use crate::blackboard::Blackboard;
use crate::error::{Remote, Result, TcaError};
use crate::format::{Format, Registry};
use crate::protocol::{
    central_address, check_name, client_config_with, header_tail, is_tls, key_alive, key_central_alive, key_central_ctl,
    key_control, key_ctl, key_handle, key_msg, pack_ext, pack_fixed_into, register_proof, tls_ca_file, Class, Header,
    FLAG_EXT, PROTOCOL_VERSION,
};
use crate::task::CurrentNode;

/// Seconds a sender waits for an answer when it gives no timeout.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(10);
/// How much longer the zenoh get lives than the tca timeout, so central's typed answer wins.
pub const GRACE: Duration = Duration::from_secs(1);

/// A handler: the decoded data and the delivery's context in, the reply value out
/// (`Value::Null` when the message has no reply format). `Err(..)` answers the sender
/// with `handler_failed` (or, for message errors such as a nested `timeout`, that kind).
pub type HandlerFn = dyn Fn(Value, &Context) -> Result<Value> + Send + Sync + 'static;

/// The suspend / kill state of a goal or command being handled, set by central's
/// notices on `tca/control/<module>` (§13).
#[derive(Debug, Default)]
pub struct NodeFlags {
    /// Central suspended the node's subtree (cleared on resume).
    pub suspended: AtomicBool,
    /// Central killed the node's subtree: the handler should stop soon.
    pub killed: AtomicBool,
}

/// What a handler may want to know about the message it handles.
pub struct Context {
    /// The message name.
    pub name: String,
    /// The sender's module name.
    pub sender: String,
    /// The sender's id of the message.
    pub id: u64,
    /// The header's `parent`: the task-tree node the message belongs to (0: none). For a
    /// goal or command it is the node being handled (= `node`).
    pub parent: u64,
    /// The message class.
    pub class: Option<Class>,
    /// By when the answer is due.
    pub deadline: Instant,
    /// The module handling it (send messages, use the blackboard).
    pub module: Module,
    /// For a goal or command: the task node being handled (the header's `parent`, §13);
    /// 0 for other classes.
    pub node: u64,
    /// Suspend / kill notices for `node` (never set for other classes).
    pub control: Arc<NodeFlags>,
}

impl Context {
    /// True while central holds the node suspended (a long handler should pause).
    pub fn suspended(&self) -> bool {
        self.control.suspended.load(Ordering::SeqCst)
    }

    /// True once central killed the node (a long handler should stop; its answer is
    /// ignored by central).
    pub fn killed(&self) -> bool {
        self.control.killed.load(Ordering::SeqCst)
    }

    /// Block while the node is suspended (at most `timeout`; `None`: as long as it
    /// takes); false if it was killed meanwhile.
    pub fn wait_while_suspended(&self, timeout: Option<Duration>) -> bool {
        let end = timeout.map(|t| Instant::now() + t);
        while self.suspended() && !self.killed() {
            if matches!(end, Some(e) if Instant::now() >= e) {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        !self.killed()
    }
}

/// How a handler is registered.
#[derive(Debug, Clone)]
pub struct HandlerSpec {
    pub name: String,
    pub class: Class,
    pub format: String,
    pub reply_format: String,
    /// The resource whose capacity limits concurrent handling (default: the module's own).
    pub resource: Option<String>,
    /// Run on zenoh's callback thread (never block, never send messages from it).
    pub inline: bool,
}

impl HandlerSpec {
    pub fn new(name: &str, class: Class, format: &str, reply_format: &str) -> Self {
        HandlerSpec {
            name: name.into(),
            class,
            format: format.into(),
            reply_format: reply_format.into(),
            resource: None,
            inline: false,
        }
    }

    pub fn resource(mut self, r: &str) -> Self {
        self.resource = Some(r.into());
        self
    }

    pub fn inline(mut self, inline: bool) -> Self {
        self.inline = inline;
        self
    }

    fn to_json(&self) -> Value {
        let mut spec = json!({"name": self.name, "class": self.class.name(), "format": self.format,
                              "reply_format": self.reply_format, "handle": true});
        if let Some(r) = &self.resource {
            spec["resource"] = Value::String(r.clone());
        }
        spec
    }
}

struct Handler {
    spec: HandlerSpec,
    fmt: Option<Arc<Format>>,
    rfmt: Option<Arc<Format>>,
    f: Box<HandlerFn>,
}

/// What a sender knows about a message (from `describe`, cached).
#[derive(Debug)]
pub struct MsgInfo {
    pub class: Class,
    pub format: Option<Arc<Format>>,
    pub reply_format: Option<Arc<Format>>,
    key: String,
    tail: Vec<u8>,
}

impl MsgInfo {
    /// The key expression the message is sent on (`tca/central/by/<sender>/msg/<name>`).
    pub fn key_expr(&self) -> &str {
        &self.key
    }
}

enum Job {
    Handle(Query, Header, Arc<Handler>),
    Stop,
}

#[derive(Default)]
struct Decls {
    token: Option<LivelinessToken>,
    queryables: Vec<Queryable<()>>,
    subscribers: Vec<Subscriber<()>>,
}

/// What the module saw of central's liveliness token `tca/central/alive/<epoch>` (§8).
#[derive(Default)]
struct CentralSeen {
    epoch: Option<String>,
    lost: bool,
}

/// The re-registration thread's mailbox: `pending` when central came back, `stop` on close.
#[derive(Default)]
struct ReReg {
    state: Mutex<(bool, bool)>, // (pending, stop)
    cv: Condvar,
}

impl ReReg {
    fn signal(&self) {
        self.state.lock().unwrap().0 = true;
        self.cv.notify_all();
    }

    fn stop(&self) {
        self.state.lock().unwrap().1 = true;
        self.cv.notify_all();
    }

    /// Sleep `d` unless stopped first; true if stopped.
    fn sleep(&self, d: Duration) -> bool {
        let end = Instant::now() + d;
        let mut st = self.state.lock().unwrap();
        while !st.1 {
            let now = Instant::now();
            if now >= end {
                break;
            }
            st = self.cv.wait_timeout(st, end - now).unwrap().0;
        }
        st.1
    }
}

struct State {
    named_formats: Vec<(String, String)>,
    defines: BTreeMap<String, Value>,
    resources: Vec<(String, u32)>,
}

pub(crate) struct Inner {
    pub(crate) name: String,
    pub(crate) instance: String,
    pub(crate) address: String,
    pub(crate) timeout: Duration,
    /// The zenoh login (and the `user` of registration) for a secured central (§14).
    pub(crate) user: String,
    password: Option<String>,
    /// The root CA file for a `tls/` endpoint (§14), an absolute path.
    tls_ca: Option<String>,
    /// Central's session token for this module instance (a secured central only).
    token: RwLock<Option<String>>,
    central: Mutex<CentralSeen>,
    reconnects: AtomicU64,
    rereg: Mutex<Option<Arc<ReReg>>>,
    lang: String,
    /// How long `connect()` waits for central; None: until it answers.
    retry_for: Option<Duration>,
    /// The module's timers ([`Module::every`]), cancelled by `close()`.
    timers: Mutex<Vec<Arc<TimerState>>>,
    formats: Mutex<Registry>,
    state: Mutex<State>,
    handlers: RwLock<HashMap<String, Arc<Handler>>>,
    info: RwLock<HashMap<String, Arc<MsgInfo>>>,
    session: RwLock<Option<Session>>,
    decls: Mutex<Decls>,
    ids: AtomicU64,
    work_tx: Mutex<mpsc::Sender<Job>>,
    work_rx: Arc<Mutex<mpsc::Receiver<Job>>>,
    workers: Mutex<usize>,
    stop: (Mutex<bool>, Condvar),
    closed: AtomicBool,
    /// The goal/command nodes whose handlers run now, for central's control notices.
    active: Mutex<HashMap<u64, Arc<NodeFlags>>>,
}

/// Builds a [`Module`]; no I/O until [`Module::connect`].
pub struct ModuleBuilder {
    name: String,
    connect: Option<String>,
    capacity: u32,
    timeout: Duration,
    lang: String,
    retry_for: Option<Duration>,
    user: Option<String>,
    password: Option<String>,
    tls_ca: Option<String>,
}

impl ModuleBuilder {
    /// The user to log in as at a secured central (default `$TCA_USER`, else the module
    /// name). Only used with a password.
    pub fn user(mut self, user: &str) -> Self {
        self.user = Some(user.into());
        self
    }

    /// The user's password at a secured central (default `$TCA_PASSWORD`; empty: none,
    /// for an open central).
    pub fn password(mut self, password: &str) -> Self {
        self.password = Some(password.into());
        self
    }

    /// The root CA (a PEM file) to check central's certificate against on a `tls/`
    /// endpoint (default `$TCA_TLS_CA`; §14). A relative path is taken from the current
    /// directory at `build()`. Ignored on other endpoints.
    pub fn tls_ca(mut self, path: &str) -> Self {
        self.tls_ca = Some(path.into());
        self
    }

    /// [`ModuleBuilder::user`] and [`ModuleBuilder::password`] at once.
    pub fn credentials(self, user: &str, password: &str) -> Self {
        self.user(user).password(password)
    }

    /// Central's endpoint (default: `$TCA_CENTRAL`, else `tcp/127.0.0.1:7447`).
    pub fn connect(mut self, endpoint: &str) -> Self {
        self.connect = Some(endpoint.into());
        self
    }

    /// Capacity of the module's own resource: how many messages it handles at once.
    pub fn capacity(mut self, n: u32) -> Self {
        self.capacity = n.max(1);
        self
    }

    /// Default timeout of the queries this module sends (default 10 s).
    pub fn timeout(mut self, t: Duration) -> Self {
        self.timeout = t;
        self
    }

    /// Bound how long `connect()` waits for central; past it, `NotConnected`. Default:
    /// `$TCA_CONNECT_TIMEOUT` (seconds; empty, `inf` or `forever`: no bound), else no
    /// bound (wait until central answers).
    pub fn retry_for(mut self, t: Duration) -> Self {
        self.retry_for = Some(t);
        self
    }

    /// The `lang` reported at registration (default `rust`).
    pub fn lang(mut self, lang: &str) -> Self {
        self.lang = lang.into();
        self
    }

    pub fn build(self) -> Result<Module> {
        check_name("module", &self.name)?;
        let (tx, rx) = mpsc::channel();
        let env = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        let user = self.user.filter(|u| !u.is_empty()).or_else(|| env("TCA_USER")).unwrap_or_else(|| self.name.clone());
        let password = match self.password {
            Some(p) => Some(p).filter(|p| !p.is_empty()),
            None => env("TCA_PASSWORD"),
        };
        let tls_ca = tls_ca_file(self.tls_ca.as_deref()).map(|p| {
            let p = match (p.strip_prefix("~/"), std::env::var_os("HOME")) {
                (Some(rest), Some(home)) => std::path::Path::new(&home).join(rest).to_string_lossy().into_owned(),
                _ => p,
            };
            let path = std::path::Path::new(&p);
            match std::env::current_dir() {
                Ok(cwd) if path.is_relative() => cwd.join(path).to_string_lossy().into_owned(),
                _ => p,
            }
        });
        let retry_for = match self.retry_for {
            Some(t) => Some(t),
            None => connect_timeout_env()?,
        };
        let inner = Inner {
            user,
            password,
            tls_ca,
            token: RwLock::new(None),
            central: Mutex::new(CentralSeen::default()),
            reconnects: AtomicU64::new(0),
            rereg: Mutex::new(None),
            address: central_address(self.connect.as_deref()),
            instance: new_instance(),
            timeout: self.timeout,
            lang: self.lang,
            retry_for,
            timers: Mutex::new(Vec::new()),
            formats: Mutex::new(Registry::new()),
            state: Mutex::new(State {
                named_formats: Vec::new(),
                defines: BTreeMap::new(),
                resources: vec![(self.name.clone(), self.capacity)],
            }),
            handlers: RwLock::new(HashMap::new()),
            info: RwLock::new(HashMap::new()),
            session: RwLock::new(None),
            decls: Mutex::new(Decls::default()),
            ids: AtomicU64::new(1),
            work_tx: Mutex::new(tx),
            work_rx: Arc::new(Mutex::new(rx)),
            workers: Mutex::new(0),
            stop: (Mutex::new(false), Condvar::new()),
            closed: AtomicBool::new(false),
            active: Mutex::new(HashMap::new()),
            name: self.name,
        };
        Ok(Module { inner: Arc::new(inner) })
    }
}

/// What a [`Timer`] and its thread share.
pub(crate) struct TimerState {
    cancelled: Mutex<bool>,
    cv: Condvar,
    ticks: AtomicU64,
    missed: AtomicU64,
}

impl TimerState {
    fn cancel(&self) {
        *self.cancelled.lock().unwrap() = true;
        self.cv.notify_all();
    }

    /// Wait until `t` unless cancelled first; true if cancelled.
    fn wait_until(&self, t: Instant) -> bool {
        let mut c = self.cancelled.lock().unwrap();
        while !*c {
            let now = Instant::now();
            if now >= t {
                return false;
            }
            c = self.cv.wait_timeout(c, t - now).unwrap().0;
        }
        true
    }
}

/// A periodic callback of a module ([`Module::every`]): runs until [`Timer::cancel`] or
/// the module's `close()`. Dropping the handle does not cancel it.
#[derive(Clone)]
pub struct Timer {
    state: Arc<TimerState>,
    name: String,
}

impl Timer {
    /// Stop the timer: no tick starts after this returns (one running now finishes).
    /// Safe to call twice, and from the callback itself.
    pub fn cancel(&self) {
        self.state.cancel();
    }

    /// True once cancelled (or the module closed).
    pub fn cancelled(&self) -> bool {
        *self.state.cancelled.lock().unwrap()
    }

    /// Ticks run so far.
    pub fn ticks(&self) -> u64 {
        self.state.ticks.load(Ordering::Relaxed)
    }

    /// Ticks skipped because the callback (or the machine) was late.
    pub fn missed(&self) -> u64 {
        self.state.missed.load(Ordering::Relaxed)
    }

    /// The timer's (thread's) name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

// connect(): waiting for central (see Module::connect)
const BACKOFF_START: Duration = Duration::from_millis(100);
const BACKOFF_CAP: Duration = Duration::from_secs(2);
const LOG_EVERY: Duration = Duration::from_secs(10);
/// The first "waiting" line only after this long: a short wait says nothing.
const LOG_FIRST: Duration = Duration::from_secs(2);
/// Refusals in a row (something listens, zenoh's handshake fails) before giving up.
const REFUSALS: u32 = 3;

/// `connect()`'s wait for central: exponential backoff with jitter up to a deadline, and
/// the "waiting" line on stderr at most every [`LOG_EVERY`]. Used on connect()'s thread.
struct Backoff {
    start: Instant,
    deadline: Option<Instant>,
    delay: Duration,
    next_log: Instant,
    logged: bool,
}

impl Backoff {
    fn new(start: Instant, deadline: Option<Instant>) -> Backoff {
        Backoff { start, deadline, delay: BACKOFF_START, next_log: start + LOG_FIRST, logged: false }
    }

    fn waited(&self) -> Duration {
        self.start.elapsed()
    }

    fn expired(&self) -> bool {
        self.deadline.is_some_and(|d| Instant::now() >= d)
    }

    fn log(&mut self, name: &str, address: &str, reason: &str) {
        let now = Instant::now();
        if now >= self.next_log {
            eprintln!("tca: module {name:?}: waiting for central at {address}: {reason}");
            self.next_log = now + LOG_EVERY;
            self.logged = true;
        }
    }

    /// Sleep the next backoff step (cut at the deadline); `NotConnected` at once on
    /// SIGINT/SIGTERM (after [`install_signal_handlers`]).
    fn pause(&mut self, name: &str, address: &str) -> Result<()> {
        let now = Instant::now();
        let mut pause = self.delay.mul_f64(0.9 + 0.2 * jitter());
        if let Some(d) = self.deadline {
            pause = pause.min(d.saturating_duration_since(now));
        }
        let until = now + pause;
        loop {
            if signalled() {
                return Err(TcaError::NotConnected(format!(
                    "module {name:?}: interrupted while waiting for central at {address}"
                )));
            }
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            std::thread::sleep(left.min(Duration::from_millis(50)));
        }
        self.delay = (self.delay * 2).min(BACKOFF_CAP);
        Ok(())
    }
}

/// `$TCA_CONNECT_TIMEOUT`: seconds `connect()` waits for central (unset, empty, `inf`
/// or `forever`: no bound).
fn connect_timeout_env() -> Result<Option<Duration>> {
    let text = std::env::var("TCA_CONNECT_TIMEOUT").unwrap_or_default().trim().to_lowercase();
    if matches!(text.as_str(), "" | "inf" | "forever" | "none") {
        return Ok(None);
    }
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(Some(Duration::from_secs_f64(v.max(0.0)))),
        Ok(_) => Ok(None),
        Err(_) => Err(TcaError::NotConnected(format!(
            "TCA_CONNECT_TIMEOUT={text:?} is not a number of seconds (or 'forever'); fix or unset it"
        ))),
    }
}

/// A zenoh error's text without the Rust source path zenoh appends
/// (` at /root/.cargo/git/checkouts/zenoh-…/orchestrator.rs:447.`).
pub(crate) fn strip_source_paths(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(i) = rest.find(" at /") {
        let tail = &rest[i + 5..];
        let end = tail.find(char::is_whitespace).unwrap_or(tail.len());
        let word = tail[..end].trim_end_matches('.');
        let is_src = word
            .rsplit_once(".rs:")
            .is_some_and(|(_, line)| !line.is_empty() && line.bytes().all(|b| b.is_ascii_digit()));
        if is_src {
            out.push_str(rest[..i].trim_end());
            rest = &tail[end..];
        } else {
            out.push_str(&rest[..i + 5]);
            rest = tail;
        }
    }
    out.push_str(rest);
    out.trim().to_string()
}

/// True if a TCP connection to a `tcp/` or `tls/` address is accepted: zenoh then refused
/// the session itself (credentials, TLS) rather than finding nothing there.
fn something_listens(address: &str) -> bool {
    use std::net::{TcpStream, ToSocketAddrs};
    let Some((scheme, rest)) = address.trim().split_once('/') else { return false };
    if !matches!(scheme.to_ascii_lowercase().as_str(), "tcp" | "tls") {
        return false;
    }
    let rest = rest.split(['?', '#']).next().unwrap_or("");
    let Some((host, port)) = rest.rsplit_once(':') else { return false };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let Ok(port) = port.parse::<u16>() else { return false };
    let Ok(addrs) = (host, port).to_socket_addrs() else { return false };
    addrs.into_iter().take(2).any(|a| TcpStream::connect_timeout(&a, Duration::from_millis(500)).is_ok())
}

/// A number in [0, 1) for backoff jitter.
fn jitter() -> f64 {
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0));
    (h.finish() >> 11) as f64 / (1u64 << 53) as f64
}

/// 12 random hex digits, unique per run.
fn new_instance() -> String {
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0),
    );
    h.write_u32(std::process::id());
    format!("{:012x}", h.finish() & 0xffff_ffff_ffff)
}

/// A message sent without waiting; [`Pending::wait`] gives the answer.
#[derive(Clone)]
pub struct Pending {
    slot: Arc<(Mutex<Option<Result<Value>>>, Condvar)>,
}

impl Pending {
    fn new() -> Self {
        Pending { slot: Arc::new((Mutex::new(None), Condvar::new())) }
    }

    fn set(&self, r: Result<Value>) {
        let mut g = self.slot.0.lock().unwrap();
        if g.is_none() {
            *g = Some(r);
            self.slot.1.notify_all();
        }
    }

    /// True once the answer is in.
    pub fn done(&self) -> bool {
        self.slot.0.lock().unwrap().is_some()
    }

    /// Wait for the answer (at most `timeout`; `None`: as long as it takes).
    pub fn wait(&self, timeout: Option<Duration>) -> Result<Value> {
        let mut g = self.slot.0.lock().unwrap();
        let end = timeout.map(|t| Instant::now() + t);
        while g.is_none() {
            match end {
                None => g = self.slot.1.wait(g).unwrap(),
                Some(end) => {
                    let now = Instant::now();
                    if now >= end {
                        return Err(TcaError::Timeout(Remote::new("no answer yet")));
                    }
                    g = self.slot.1.wait_timeout(g, end - now).unwrap().0;
                }
            }
        }
        g.clone().unwrap()
    }
}

/// A tca module (see the module documentation). Clone it freely: it is a handle.
#[derive(Clone)]
pub struct Module {
    pub(crate) inner: Arc<Inner>,
}

static SIGNALLED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_sig: libc::c_int) {
    SIGNALLED.store(true, Ordering::SeqCst);
}

/// Make SIGINT and SIGTERM set a flag that [`Module::run`] watches.
pub fn install_signal_handlers() {
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

/// True once SIGINT or SIGTERM arrived (after [`install_signal_handlers`]).
pub fn signalled() -> bool {
    SIGNALLED.load(Ordering::SeqCst)
}

fn decode_body(fmt: &Option<Arc<Format>>, raw: &[u8], what: &str) -> Result<Value> {
    match fmt {
        Some(f) => f.decode(raw).map_err(|e| TcaError::Data(crate::format::DataError(format!("{what}: {e}")))),
        None if raw.is_empty() => Ok(Value::Null),
        None => Err(TcaError::Data(crate::format::DataError(format!(
            "{what} carries no data (no format), got {} bytes",
            raw.len()
        )))),
    }
}

fn first_reply(rx: &zenoh::handlers::FifoChannelHandler<Reply>) -> Option<Reply> {
    rx.recv().ok()
}

impl Module {
    /// A builder for module `name`.
    pub fn builder(name: &str) -> ModuleBuilder {
        ModuleBuilder {
            name: name.into(),
            connect: None,
            capacity: 1,
            timeout: DEFAULT_TIMEOUT,
            lang: "rust".into(),
            retry_for: None,
            user: None,
            password: None,
            tls_ca: None,
        }
    }

    /// Module `name` with the defaults (central from `$TCA_CENTRAL`, capacity 1).
    pub fn new(name: &str) -> Result<Module> {
        Module::builder(name).build()
    }

    pub fn name(&self) -> &str {
        &self.inner.name
    }

    pub fn instance(&self) -> &str {
        &self.inner.instance
    }

    /// Central's endpoint.
    pub fn address(&self) -> &str {
        &self.inner.address
    }

    /// The user this module logs in as at a secured central (§14).
    pub fn user(&self) -> &str {
        &self.inner.user
    }

    /// Central's session token for this module (a secured central, §14; `None` when
    /// central is open or the module is not registered). It changes when central restarts.
    pub fn token(&self) -> Option<String> {
        self.inner.token.read().unwrap().clone()
    }

    /// The root CA file used on a `tls/` endpoint ([`ModuleBuilder::tls_ca`] or `$TCA_TLS_CA`).
    pub fn tls_ca(&self) -> Option<&str> {
        self.inner.tls_ca.as_deref()
    }

    /// How many times this module registered again after central came back (§8).
    pub fn reconnects(&self) -> u64 {
        self.inner.reconnects.load(Ordering::SeqCst)
    }

    /// Put the module's session token into a blackboard, task or unregister request:
    /// `"_token"`, from a secured central (§14). The acting module is the key's
    /// (`tca/central/by/<name>/...`), so no `"_module"` is needed.
    pub(crate) fn identify(&self, req: &mut Map<String, Value>) {
        if let Some(t) = self.token() {
            req.insert("_token".into(), Value::String(t));
        }
    }

    /// The open zenoh session (for raw zenoh use beside the module).
    pub fn session(&self) -> Result<Session> {
        self.inner.session.read().unwrap().clone().ok_or_else(|| {
            TcaError::NotConnected(format!(
                "module {:?} is not connected (call connect() first)",
                self.inner.name
            ))
        })
    }

    pub fn is_connected(&self) -> bool {
        self.inner.session.read().unwrap().is_some()
    }

    /// The blackboard, through central.
    pub fn bb(&self) -> Blackboard<'_> {
        Blackboard::new(self)
    }

    // -- declaring ------------------------------------------------------------------------

    /// A named format that this module's messages may refer to.
    pub fn define_format(&self, name: &str, text: &str) -> Result<()> {
        self.inner.formats.lock().unwrap().define(name, text)?;
        self.inner.state.lock().unwrap().named_formats.push((name.into(), text.into()));
        if self.is_connected() {
            let mut f = Map::new();
            f.insert(name.into(), Value::String(text.into()));
            self.register(json!({ "formats": f }))?;
        }
        Ok(())
    }

    /// Compile a format against the module's registry (its named formats, and those
    /// learnt from central).
    pub fn compile(&self, text: &str) -> Result<Arc<Format>> {
        Ok(self.inner.formats.lock().unwrap().compile(text)?)
    }

    /// Create (or resize) a resource of this module; handlers may be attached to it.
    pub fn resource(&self, name: &str, capacity: u32) -> Result<()> {
        {
            let mut st = self.inner.state.lock().unwrap();
            match st.resources.iter_mut().find(|(n, _)| n == name) {
                Some(r) => r.1 = capacity,
                None => st.resources.push((name.into(), capacity)),
            }
        }
        if self.is_connected() {
            self.register(json!({"resources": [{"name": name, "capacity": capacity}]}))?;
            self.ensure_workers();
        }
        Ok(())
    }

    /// Define a message this module sends but does not handle.
    pub fn define(&self, name: &str, class: Class, format: &str, reply_format: &str) -> Result<()> {
        check_name("message", name)?;
        let spec = json!({"name": name, "class": class.name(), "format": format,
                          "reply_format": reply_format, "handle": false});
        self.inner.state.lock().unwrap().defines.insert(name.into(), spec.clone());
        if self.is_connected() {
            self.register(json!({ "messages": [spec] }))?;
        }
        Ok(())
    }

    /// Handle message `spec.name` with `f`.
    pub fn handler<F>(&self, spec: HandlerSpec, f: F) -> Result<()>
    where
        F: Fn(Value, &Context) -> Result<Value> + Send + Sync + 'static,
    {
        check_name("message", &spec.name)?;
        let (fmt, rfmt) = {
            let mut reg = self.inner.formats.lock().unwrap();
            let fmt = if spec.format.trim().is_empty() { None } else { Some(reg.compile(&spec.format)?) };
            let rfmt = if spec.reply_format.trim().is_empty() { None } else { Some(reg.compile(&spec.reply_format)?) };
            (fmt, rfmt)
        };
        let json_spec = spec.to_json();
        let name = spec.name.clone();
        let h = Arc::new(Handler { spec, fmt, rfmt, f: Box::new(f) });
        self.inner.handlers.write().unwrap().insert(name, h);
        if self.is_connected() {
            self.register(json!({ "messages": [json_spec] }))?;
        }
        Ok(())
    }

    /// Handle query `name`: `f` returns the reply value (encoded by `reply_format`).
    pub fn handle_query<F>(&self, name: &str, format: &str, reply_format: &str, f: F) -> Result<()>
    where
        F: Fn(Value, &Context) -> Result<Value> + Send + Sync + 'static,
    {
        self.handler(HandlerSpec::new(name, Class::Query, format, reply_format), f)
    }

    /// Handle inform `name` (one-way; `f`'s value is ignored).
    pub fn handle_inform<F>(&self, name: &str, format: &str, f: F) -> Result<()>
    where
        F: Fn(Value, &Context) -> Result<Value> + Send + Sync + 'static,
    {
        self.handler(HandlerSpec::new(name, Class::Inform, format, ""), f)
    }

    /// Handle goal `name` (§13): `f` expands it, typically by posting sub-goals and
    /// commands with [`Module::expand_goal`] / [`Module::execute_command`] (or the same
    /// methods of the [`Context`]), which become children of `ctx.node`. `Ok(_)` means
    /// expanded (the value is ignored; return `Value::Null`); `Err(TcaError::task_failed(..))`
    /// fails the node on purpose, any other `Err` fails it too (`handler_failed`).
    pub fn handle_goal<F>(&self, name: &str, format: &str, f: F) -> Result<()>
    where
        F: Fn(Value, &Context) -> Result<Value> + Send + Sync + 'static,
    {
        self.handler(HandlerSpec::new(name, Class::Goal, format, ""), f)
    }

    /// Handle command `name` (§13): `f` executes the action; `Ok(_)` means done,
    /// `Err(..)` fails the node (see [`Module::handle_goal`]). Long commands should
    /// look at `ctx.suspended()` / `ctx.killed()`.
    pub fn handle_command<F>(&self, name: &str, format: &str, f: F) -> Result<()>
    where
        F: Fn(Value, &Context) -> Result<Value> + Send + Sync + 'static,
    {
        self.handler(HandlerSpec::new(name, Class::Command, format, ""), f)
    }

    /// Receive every broadcast of `name`.
    pub fn subscribe<F>(&self, name: &str, format: &str, f: F) -> Result<()>
    where
        F: Fn(Value, &Context) -> Result<Value> + Send + Sync + 'static,
    {
        self.handler(HandlerSpec::new(name, Class::Broadcast, format, ""), f)
    }

    // -- lifecycle ------------------------------------------------------------------------

    /// Open the session, declare presence, register.
    ///
    /// Waits for central: while nothing answers at the address it retries with
    /// exponential backoff (100 ms doubling to 2 s, with a little jitter), printing one
    /// line on stderr when the wait starts and then every ~10 s, and connects as soon as
    /// central is there. [`ModuleBuilder::retry_for`] (or `$TCA_CONNECT_TIMEOUT`) bounds
    /// the wait; past it, `NotConnected`. A refusal fails fast with `NotConnected`: when
    /// zenoh's handshake fails although something accepts TCP connections at a `tcp/` or
    /// `tls/` address (wrong or missing credentials, a certificate that does not check);
    /// zenoh's own error says "Unable to connect" for both cases.
    ///
    /// Blocks the calling thread. SIGINT/SIGTERM while waiting: the process ends (the
    /// default), or, after [`install_signal_handlers`], `connect()` returns
    /// `NotConnected` at once with nothing left open.
    pub fn connect(&self) -> Result<&Module> {
        if self.is_connected() {
            return Ok(self);
        }
        let inner = &self.inner;
        let start = Instant::now();
        let deadline = inner.retry_for.map(|t| start + t);
        let tls_ca = if is_tls(&inner.address) {
            // a tls/ endpoint: central's certificate is checked against this CA (§14)
            let ca = inner.tls_ca.as_deref().ok_or_else(|| {
                TcaError::NotConnected(format!(
                    "module {:?}: central at {} speaks TLS: give the CA certificate that signed its certificate \
                     (set TCA_TLS_CA=<ca.pem>, or the builder's .tls_ca(<ca.pem>))",
                    inner.name, inner.address
                ))
            })?;
            let why = match std::fs::File::open(ca).and_then(|f| f.metadata()) {
                Ok(md) if md.is_file() => None,
                Ok(_) => Some("it is not a file".to_string()),
                Err(e) => Some(e.to_string()),
            };
            if let Some(why) = why {
                return Err(TcaError::NotConnected(format!(
                    "module {:?}: central at {} speaks TLS, but the CA file {ca} (from TCA_TLS_CA or .tls_ca()) \
                     cannot be read: {why}",
                    inner.name, inner.address
                )));
            }
            Some(ca)
        } else {
            None
        };
        let config = client_config_with(&inner.address, Some(&inner.user), inner.password.as_deref(), tls_ca)?;
        let mut wait = Backoff::new(start, deadline);
        let mut refusals = 0u32;
        let session = loop {
            match crate::protocol::open_client(config.clone()) {
                Ok(s) => break s,
                Err(e) => {
                    let reason = strip_source_paths(&e.to_string());
                    let refused = something_listens(&inner.address);
                    refusals = if refused { refusals + 1 } else { 0 };
                    if refusals >= REFUSALS || wait.expired() {
                        return Err(TcaError::NotConnected(self.connect_failure(&reason, refused, tls_ca, wait.waited())));
                    }
                    if !refused {
                        wait.log(&inner.name, &inner.address, &reason);
                    }
                    wait.pause(&inner.name, &inner.address)?;
                }
            }
        };
        let token = session.liveliness().declare_token(key_alive(&inner.name, &inner.instance)).wait()?;
        let weak: Weak<Inner> = Arc::downgrade(&self.inner);
        let queryable = session
            .declare_queryable(key_handle(&inner.name))
            .callback(move |q: Query| {
                if let Some(inner) = weak.upgrade() {
                    Module { inner }.on_handle(q);
                }
            })
            .wait()?;
        let weak: Weak<Inner> = Arc::downgrade(&self.inner);
        let control = session
            .declare_subscriber(key_control(&inner.name))
            .callback(move |sample: Sample| {
                if let Some(inner) = weak.upgrade() {
                    on_control(&inner, &sample.payload().to_bytes());
                }
            })
            .wait()?;
        // Central's liveliness token: register again when central comes back (§8).
        *inner.central.lock().unwrap() = CentralSeen::default();
        let rereg = Arc::new(ReReg::default());
        let (weak, rr) = (Arc::downgrade(&self.inner), rereg.clone());
        let central = session
            .liveliness()
            .declare_subscriber(key_central_alive("*"))
            .history(true)
            .callback(move |sample: Sample| {
                if let Some(inner) = weak.upgrade() {
                    on_central(&inner, &rr, &sample);
                }
            })
            .wait()?;
        {
            let mut d = inner.decls.lock().unwrap();
            d.token = Some(token);
            d.queryables.push(queryable);
            d.subscribers.push(control);
            d.subscribers.push(central);
        }
        *inner.session.write().unwrap() = Some(session);
        inner.closed.store(false, Ordering::SeqCst);
        *inner.stop.0.lock().unwrap() = false;
        *inner.rereg.lock().unwrap() = Some(rereg.clone());
        loop {
            match self.register_all() {
                Ok(_) => break,
                // central's zenoh router takes sessions a moment before central answers on its
                // keys (it is starting): keep waiting, within the same bound
                Err(TcaError::NotConnected(_)) if !wait.expired() && !signalled() => {
                    wait.log(&inner.name, &inner.address, "its router is up, central does not answer yet");
                    if let Err(e) = wait.pause(&inner.name, &inner.address) {
                        self.close();
                        return Err(e);
                    }
                }
                Err(TcaError::NotConnected(m)) => {
                    self.close();
                    return Err(TcaError::NotConnected(format!(
                        "module {:?}: central's router at {} took the session but central did not answer the \
                         registration within {:.3} s (is it starting, or stuck?): {m}",
                        inner.name,
                        inner.address,
                        wait.waited().as_secs_f64()
                    )));
                }
                Err(e) => {
                    self.close();
                    return Err(e);
                }
            }
        }
        if wait.logged {
            eprintln!(
                "tca: module {:?}: reached central at {} after {:.1} s",
                inner.name,
                inner.address,
                wait.waited().as_secs_f64()
            );
        }
        self.ensure_workers();
        let weak = Arc::downgrade(&self.inner);
        let _ = std::thread::Builder::new()
            .name(format!("{}-reregister", inner.name))
            .spawn(move || reregister_loop(weak, rereg));
        Ok(self)
    }

    /// Run `f` every `period`, on a thread of its own, until [`Timer::cancel`] or
    /// [`Module::close`]; the first tick is one period from now.
    ///
    /// Ticks keep to the schedule `start + k * period` (no drift): when a tick runs late
    /// past the next ones, those are skipped (counted in [`Timer::missed`]), not run in a
    /// burst. A panic in `f` is printed on stderr and the timer goes on. Works before
    /// `connect()` too; `f` may send messages once the module is connected.
    pub fn every<F>(&self, period: Duration, f: F) -> Timer
    where
        F: FnMut() + Send + 'static,
    {
        let n = self.inner.timers.lock().unwrap().len();
        self.every_named(&format!("{}-timer-{n}", self.inner.name), period, f)
    }

    /// [`Module::every`] with a name for the timer's thread and its messages.
    pub fn every_named<F>(&self, name: &str, period: Duration, mut f: F) -> Timer
    where
        F: FnMut() + Send + 'static,
    {
        let period = period.max(Duration::from_micros(100));
        let state = Arc::new(TimerState {
            cancelled: Mutex::new(false),
            cv: Condvar::new(),
            ticks: AtomicU64::new(0),
            missed: AtomicU64::new(0),
        });
        {
            let mut timers = self.inner.timers.lock().unwrap();
            timers.retain(|t| !*t.cancelled.lock().unwrap());
            timers.push(state.clone());
        }
        let (st, tname) = (state.clone(), name.to_string());
        let _ = std::thread::Builder::new().name(name.chars().take(15).collect()).spawn(move || {
            let mut next = Instant::now() + period;
            loop {
                if st.wait_until(next) {
                    return;
                }
                if catch_unwind(AssertUnwindSafe(&mut f)).is_err() {
                    eprintln!("tca: timer {tname} panicked; it goes on");
                }
                st.ticks.fetch_add(1, Ordering::Relaxed);
                next += period;
                let now = Instant::now();
                if now >= next {
                    let behind = ((now - next).as_nanos() / period.as_nanos()) as u32 + 1;
                    st.missed.fetch_add(u64::from(behind), Ordering::Relaxed);
                    next += period * behind;
                }
            }
        });
        Timer { state, name: name.to_string() }
    }

    /// The `NotConnected` message of a `connect()` that gives up: what to check.
    fn connect_failure(&self, reason: &str, refused: bool, tls_ca: Option<&str>, waited: Duration) -> String {
        let inner = &self.inner;
        let mut who = match (refused, inner.password.is_some()) {
            (true, true) => format!(
                "central refused the credentials of user {:?}: check TCA_USER/TCA_PASSWORD (or the builder's \
                 .credentials()) against the [access] table of central's tca.toml",
                inner.user
            ),
            (true, false) => "central has an access policy and this module gave no login: set \
                              TCA_USER/TCA_PASSWORD (or the builder's .credentials())"
                .to_string(),
            (false, true) => format!("as user {:?}: central refused the credentials or is not there", inner.user),
            (false, false) => "is `tca central` running? set TCA_CENTRAL; a central with an access policy also \
                               needs TCA_USER/TCA_PASSWORD"
                .to_string(),
        };
        if let Some(ca) = tls_ca {
            who.push_str(&format!("; over TLS, central's certificate must be signed by the CA {ca} and name the host"));
        }
        if refused {
            format!(
                "module {:?}: cannot reach central at {}: something listens there but refused the zenoh session \
                 ({who}): {reason}",
                inner.name, inner.address
            )
        } else {
            format!(
                "module {:?}: cannot reach central at {} ({who}; waited {:.3} s, TCA_CONNECT_TIMEOUT or the \
                 builder's .retry_for() sets how long): {reason}",
                inner.name,
                inner.address,
                waited.as_secs_f64()
            )
        }
    }

    /// Register everything the module has: its formats, resources, handlers and defines.
    fn register_all(&self) -> Result<Value> {
        let inner = &self.inner;
        let full = {
            let st = inner.state.lock().unwrap();
            let mut formats = Map::new();
            for (n, t) in &st.named_formats {
                formats.insert(n.clone(), Value::String(t.clone()));
            }
            let resources: Vec<Value> =
                st.resources.iter().map(|(n, c)| json!({"name": n, "capacity": c})).collect();
            let mut messages: Vec<Value> =
                inner.handlers.read().unwrap().values().map(|h| h.spec.to_json()).collect();
            messages.extend(st.defines.values().cloned());
            json!({"formats": formats, "resources": resources, "messages": messages})
        };
        self.register(full)
    }

    fn ensure_workers(&self) {
        let want = self.inner.state.lock().unwrap().resources.iter().map(|r| r.1).max().unwrap_or(1) as usize;
        let mut have = self.inner.workers.lock().unwrap();
        while *have < want {
            let rx = self.inner.work_rx.clone();
            let weak = Arc::downgrade(&self.inner);
            let name = format!("{}-handler-{}", self.inner.name, *have);
            let spawned = std::thread::Builder::new().name(name).stack_size(8 << 20).spawn(move || loop {
                let job = match rx.lock().unwrap().recv() {
                    Ok(j) => j,
                    Err(_) => return,
                };
                match job {
                    Job::Stop => return,
                    Job::Handle(q, h, handler) => match weak.upgrade() {
                        Some(inner) => Module { inner }.dispatch(q, h, &handler),
                        None => return,
                    },
                }
            });
            if spawned.is_err() {
                break;
            }
            *have += 1;
        }
    }

    /// Withdraw from central and close the session. Safe to call twice.
    pub fn close(&self) {
        let inner = &self.inner;
        for t in std::mem::take(&mut *inner.timers.lock().unwrap()) {
            t.cancel();
        }
        if inner.closed.swap(true, Ordering::SeqCst) {
            return;
        }
        self.stop();
        if let Some(rr) = inner.rereg.lock().unwrap().take() {
            rr.stop();
        }
        let session = inner.session.read().unwrap().clone();
        if let Some(s) = session {
            let mut req = Map::new();
            req.insert("instance".into(), Value::String(inner.instance.clone()));
            self.identify(&mut req);
            req.insert("module".into(), Value::String(inner.name.clone()));
            let _ = self.ctl_timeout("unregister", Value::Object(req), Duration::from_secs(1));
            let decls = std::mem::take(&mut *inner.decls.lock().unwrap());
            for sub in decls.subscribers.into_iter().rev() {
                let _ = sub.undeclare().wait();
            }
            for q in decls.queryables.into_iter().rev() {
                let _ = q.undeclare().wait();
            }
            if let Some(t) = decls.token {
                let _ = t.undeclare().wait();
            }
            *inner.session.write().unwrap() = None;
            let _ = s.close().wait();
        }
        let mut n = inner.workers.lock().unwrap();
        let tx = inner.work_tx.lock().unwrap();
        for _ in 0..*n {
            let _ = tx.send(Job::Stop);
        }
        *n = 0;
        inner.info.write().unwrap().clear();
        *inner.token.write().unwrap() = None;
    }

    /// Serve until [`Module::stop`] or SIGINT/SIGTERM, then close. Connects first if needed.
    pub fn run(&self) -> Result<()> {
        self.connect()?;
        install_signal_handlers();
        let (lock, cv) = &self.inner.stop;
        let mut stopped = lock.lock().unwrap();
        while !*stopped && !signalled() {
            stopped = cv.wait_timeout(stopped, Duration::from_millis(100)).unwrap().0;
        }
        drop(stopped);
        self.close();
        Ok(())
    }

    /// Make [`Module::run`] return (from another thread or a handler).
    pub fn stop(&self) {
        let (lock, cv) = &self.inner.stop;
        *lock.lock().unwrap() = true;
        cv.notify_all();
    }

    /// Also stop when standard input reaches its end (the parent process is gone).
    pub fn stop_on_stdin_eof(&self) {
        let weak = Arc::downgrade(&self.inner);
        let _ = std::thread::Builder::new().name("stdin-watch".into()).spawn(move || {
            let mut buf = [0u8; 256];
            loop {
                match std::io::Read::read(&mut std::io::stdin(), &mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(_) => continue,
                }
            }
            if let Some(inner) = weak.upgrade() {
                Module { inner }.stop();
            }
        });
    }

    // -- talking to central ----------------------------------------------------------------

    pub(crate) fn call(&self, key: &str, body: Vec<u8>, timeout: Duration) -> Result<Vec<u8>> {
        let s = self.session()?;
        let started = Instant::now();
        let rx = s
            .get(key)
            .payload(body)
            .consolidation(ConsolidationMode::None)
            .timeout(timeout)
            .wait()?;
        match first_reply(&rx) {
            Some(r) => match r.result() {
                Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
                Err(e) => Err(TcaError::from_error_reply(&e.payload().to_bytes())),
            },
            None => {
                let waited = started.elapsed();
                Err(TcaError::NotConnected(if waited < timeout {
                    format!(
                        "module {:?}: the connection to central at {} was lost after {:.3} s while the request on {} \
                         was in flight (central restarted or the link failed, or central is not there); it was not resent",
                        self.inner.name,
                        self.inner.address,
                        waited.as_secs_f64(),
                        key
                    )
                } else {
                    format!(
                        "module {:?}: central at {} did not answer on {} within {:?}",
                        self.inner.name, self.inner.address, key, timeout
                    )
                }))
            }
        }
    }

    /// The error for a message that ended without any reply after `waited`, sent with
    /// the deadline `t`: zenoh ended it early because the connection to central dropped
    /// (`NotConnected`: it is not resent, §8), or the deadline passed (`Timeout`).
    pub(crate) fn no_answer(&self, what: &str, msg: &str, t: Duration, waited: Duration) -> TcaError {
        no_answer(&self.inner.address, what, msg, t, waited)
    }

    /// A control operation as this module (`challenge`, `register`, `describe`, `modules`,
    /// `ping`, ...) on `tca/central/by/<name>/ctl/<op>`: JSON in, JSON out.
    pub fn ctl(&self, op: &str, req: Value) -> Result<Value> {
        self.ctl_timeout(op, req, Duration::from_secs(5))
    }

    fn ctl_timeout(&self, op: &str, req: Value, timeout: Duration) -> Result<Value> {
        self.ctl_on(&key_ctl(&self.inner.name, op), op, req, timeout)
    }

    /// An anonymous, read-only control operation (`ping`, `describe`, `modules`) on
    /// `tca/central/ctl/<op>`, which any login may query.
    pub fn ctl_anonymous(&self, op: &str, req: Value) -> Result<Value> {
        self.ctl_on(&key_central_ctl(op), op, req, Duration::from_secs(5))
    }

    fn ctl_on(&self, key: &str, op: &str, req: Value, timeout: Duration) -> Result<Value> {
        let raw = self.call(key, serde_json::to_vec(&req).unwrap(), timeout)?;
        serde_json::from_slice(&raw).map_err(|e| TcaError::BadRequest(Remote::new(format!("central's {op} reply is not JSON: {e}"))))
    }

    pub(crate) fn json_call(&self, key: &str, req: &Value, timeout: Duration) -> Result<Value> {
        let raw = self.call(key, serde_json::to_vec(req).unwrap(), timeout)?;
        serde_json::from_slice(&raw).map_err(|e| TcaError::BadRequest(Remote::new(format!("reply on {key} is not JSON: {e}"))))
    }

    /// Send (part of) a registration; each call adds to what the module registered before.
    pub fn register(&self, part: Value) -> Result<Value> {
        let mut req = json!({"protocol": PROTOCOL_VERSION, "module": self.inner.name,
                             "instance": self.inner.instance, "pid": std::process::id(),
                             "lang": self.inner.lang});
        if let (Value::Object(r), Value::Object(p)) = (&mut req, part) {
            r.extend(p);
        }
        if let Some(pw) = &self.inner.password {
            // a secured central: prove the user's password on a fresh, single-use nonce (§14)
            let (nonce, epoch) = self.challenge()?;
            req["user"] = Value::String(self.inner.user.clone());
            req["auth"] = Value::String(register_proof(pw, &self.inner.name, &self.inner.instance, &nonce, &epoch));
            req["nonce"] = Value::String(nonce);
        }
        let out = self.ctl("register", req)?;
        if let Some(t) = out.get("token").and_then(Value::as_str).filter(|t| !t.is_empty()) {
            *self.inner.token.write().unwrap() = Some(t.to_string());
        }
        Ok(out)
    }

    /// Central's registration challenge (§14): `(nonce, epoch)` from
    /// `tca/central/by/<name>/ctl/challenge`, good once, for this module name only.
    fn challenge(&self) -> Result<(String, String)> {
        let ch = match self.ctl("challenge", json!({})) {
            Ok(ch) => ch,
            Err(TcaError::NotConnected(why)) => {
                // No answer on our own key while the anonymous ping answers: central's ACL
                // dropped the request, so this login may not run as this module name.
                if self.ctl_on(&key_central_ctl("ping"), "ping", json!({}), Duration::from_secs(2)).is_ok() {
                    return Err(TcaError::Denied(Remote {
                        message: format!(
                            "module {:?}: central's access policy does not let user {:?} run as {:?} (zenoh's ACL \
                             dropped the request on {}); check TCA_USER and the names of the user's entry in \
                             central's config",
                            self.inner.name,
                            self.inner.user,
                            self.inner.name,
                            key_ctl(&self.inner.name, "challenge")
                        ),
                        module: self.inner.name.clone(),
                        ..Default::default()
                    }));
                }
                return Err(TcaError::NotConnected(why));
            }
            Err(e) => return Err(e),
        };
        let text = |k: &str| match ch.get(k) {
            Some(Value::String(s)) => Some(s.clone()),
            Some(Value::Number(n)) => Some(n.to_string()),
            _ => None,
        };
        match (text("nonce"), text("epoch")) {
            (Some(n), Some(e)) if !n.is_empty() => Ok((n, e)),
            _ => Err(TcaError::BadRequest(Remote::new(format!(
                "central's challenge reply has no nonce and epoch: {ch}"
            )))),
        }
    }

    /// What this module knows about message `name` (asks central's `describe` once).
    pub fn msginfo(&self, name: &str) -> Result<Arc<MsgInfo>> {
        if let Some(i) = self.inner.info.read().unwrap().get(name) {
            return Ok(i.clone());
        }
        check_name("message", name)?;
        let desc = self.ctl("describe", json!({ "name": name })).map_err(|e| e.with_msg(name))?;
        let text = |k: &str| desc.get(k).and_then(Value::as_str).unwrap_or("").to_string();
        let class_name = text("class");
        let class = Class::from_name(&class_name).ok_or_else(|| {
            TcaError::BadRequest(Remote::new(format!("central describes {name:?} with unknown class {class_name:?}")))
        })?;
        let (format, reply_format) = {
            let mut reg = self.inner.formats.lock().unwrap();
            if let Some(Value::Object(fs)) = desc.get("formats") {
                for (fname, ftext) in fs {
                    if !reg.contains(fname) {
                        if let Some(t) = ftext.as_str() {
                            let _ = reg.define(fname, t);
                        }
                    }
                }
            }
            let (f, r) = (text("format"), text("reply_format"));
            let f = if f.trim().is_empty() { None } else { Some(reg.compile(&f)?) };
            let r = if r.trim().is_empty() { None } else { Some(reg.compile(&r)?) };
            (f, r)
        };
        let info = Arc::new(MsgInfo {
            class,
            format,
            reply_format,
            key: key_msg(&self.inner.name, name),
            tail: header_tail(&self.inner.name, name),
        });
        self.inner.info.write().unwrap().insert(name.into(), info.clone());
        Ok(info)
    }

    fn prepare(
        &self,
        name: &str,
        data: &Value,
        timeout: Duration,
        parent: u64,
        want: Class,
    ) -> Result<(Arc<MsgInfo>, Vec<u8>, Vec<u8>)> {
        let ms = timeout.as_millis().min(u32::MAX as u128) as u32;
        self.prepare_raw(name, data, ms, parent, want, 0, None)
    }

    /// The message info, the encoded body and the header of message `name`, checked to
    /// be of class `want`; `flags` and the JSON extension `ext` go into the header.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn prepare_raw(
        &self,
        name: &str,
        data: &Value,
        timeout_ms: u32,
        parent: u64,
        want: Class,
        flags: u16,
        ext: Option<&Value>,
    ) -> Result<(Arc<MsgInfo>, Vec<u8>, Vec<u8>)> {
        let info = self.msginfo(name)?;
        if info.class != want {
            let hint = match info.class {
                Class::Goal => ": send it with expand_goal (the task API)",
                Class::Command => ": send it with execute_command (the task API)",
                _ => "",
            };
            return Err(TcaError::Refused(Remote {
                message: format!("message {name:?} is {} message, not {}{hint}", a(info.class), a(want)),
                msg: name.into(),
                ..Default::default()
            }));
        }
        let body = match &info.format {
            Some(f) => f
                .encode(data)
                .map_err(|e| TcaError::Data(crate::format::DataError(format!("message {name:?}: {e}"))))?,
            None if data.is_null() => Vec::new(),
            None => {
                return Err(TcaError::Data(crate::format::DataError(format!(
                    "message {name:?} carries no data (no format), got {data}"
                ))))
            }
        };
        let flags = if ext.is_some() { flags | FLAG_EXT } else { flags & !FLAG_EXT };
        let mut att = Vec::with_capacity(24 + info.tail.len());
        let id = self.inner.ids.fetch_add(1, Ordering::Relaxed);
        pack_fixed_into(&mut att, info.class.code(), id, parent, timeout_ms, flags);
        att.extend_from_slice(&info.tail);
        if let Some(ext) = ext {
            att.extend_from_slice(&pack_ext(ext));
        }
        Ok((info, body, att))
    }

    /// Send query `name` and block until its reply (decoded by the reply format), an
    /// error reply, or the timeout (`None`: the module's default).
    pub fn query(&self, name: &str, data: &Value, timeout: Option<Duration>) -> Result<Value> {
        self.query_with_parent(name, data, timeout, 0)
    }

    /// [`Module::query`] with the task-tree node the message belongs to.
    pub fn query_with_parent(&self, name: &str, data: &Value, timeout: Option<Duration>, parent: u64) -> Result<Value> {
        let t = timeout.unwrap_or(self.inner.timeout);
        let (info, body, att) = self.prepare(name, data, t, parent, Class::Query)?;
        let s = self.session()?;
        let started = Instant::now();
        let rx = s
            .get(info.key.as_str())
            .payload(body)
            .attachment(att)
            .consolidation(ConsolidationMode::None)
            .timeout(t + GRACE)
            .wait()?;
        match first_reply(&rx) {
            Some(r) => Self::answer(name, &info, r),
            None => Err(self.no_answer(&format!("query {name:?}"), name, t, started.elapsed())),
        }
    }

    fn answer(name: &str, info: &MsgInfo, r: Reply) -> Result<Value> {
        match r.result() {
            Ok(sample) => {
                let raw = sample.payload().to_bytes();
                match &info.reply_format {
                    Some(f) => Ok(f.decode(&raw)?),
                    None => Ok(Value::Null),
                }
            }
            Err(e) => Err(TcaError::from_error_reply(&e.payload().to_bytes()).with_msg(name)),
        }
    }

    /// Send query `name` without blocking; [`Pending::wait`] gives the reply.
    pub fn query_async(&self, name: &str, data: &Value, timeout: Option<Duration>) -> Result<Pending> {
        let t = timeout.unwrap_or(self.inner.timeout);
        let (info, body, att) = self.prepare(name, data, t, 0, Class::Query)?;
        let s = self.session()?;
        let p = Pending::new();
        let (p1, p2) = (p.clone(), p.clone());
        let (n1, n2) = (name.to_string(), name.to_string());
        let info1 = info.clone();
        // The callback only fills the slot; the drop of the handler (query finished)
        // answers a query that got no reply.
        struct OnDone(Pending, String, String, Duration, Instant);
        impl Drop for OnDone {
            fn drop(&mut self) {
                if !self.0.done() {
                    let what = format!("query {:?}", self.1);
                    self.0.set(Err(no_answer(&self.2, &what, &self.1, self.3, self.4.elapsed())));
                }
            }
        }
        let done = OnDone(p2, n2, self.inner.address.clone(), t, Instant::now());
        s.get(info.key.as_str())
            .payload(body)
            .attachment(att)
            .consolidation(ConsolidationMode::None)
            .timeout(t + GRACE)
            .callback(move |r: Reply| {
                let _keep = &done;
                p1.set(Self::answer(&n1, &info1, r));
            })
            .wait()?;
        Ok(p)
    }

    /// Send inform `name` (one-way to its handler); returns once central accepted it.
    pub fn inform(&self, name: &str, data: &Value) -> Result<()> {
        self.one_way(name, data, Class::Inform, 0)
    }

    /// [`Module::inform`] with the task-tree node the message belongs to.
    pub fn inform_with_parent(&self, name: &str, data: &Value, parent: u64) -> Result<()> {
        self.one_way(name, data, Class::Inform, parent)
    }

    /// Send `name` to every module that registered a handler for it.
    pub fn broadcast(&self, name: &str, data: &Value) -> Result<()> {
        self.one_way(name, data, Class::Broadcast, 0)
    }

    fn one_way(&self, name: &str, data: &Value, class: Class, parent: u64) -> Result<()> {
        let (info, body, att) = self.prepare(name, data, self.inner.timeout, parent, class)?;
        let s = self.session()?;
        let (t, started) = (Duration::from_secs(5), Instant::now());
        let rx = s
            .get(info.key.as_str())
            .payload(body)
            .attachment(att)
            .consolidation(ConsolidationMode::None)
            .timeout(t)
            .wait()?;
        match first_reply(&rx) {
            Some(r) => match r.result() {
                Ok(_) => Ok(()),
                Err(e) => Err(TcaError::from_error_reply(&e.payload().to_bytes()).with_msg(name)),
            },
            None => Err(self.no_answer(&format!("{class} {name:?}"), name, t, started.elapsed())),
        }
    }

    // -- handling -----------------------------------------------------------------------------

    fn on_handle(&self, q: Query) {
        let att = q.attachment().map(|a| a.to_bytes().into_owned()).unwrap_or_default();
        let h = match Header::unpack(&att) {
            Ok(h) => h,
            Err(e) => {
                let p = json!({"kind": "bad_request", "message": format!("module {:?}: bad header: {e}", self.inner.name),
                               "module": self.inner.name});
                let _ = q.reply_err(serde_json::to_vec(&p).unwrap()).wait();
                return;
            }
        };
        let handler = self.inner.handlers.read().unwrap().get(&h.name).cloned();
        let handler = match handler {
            Some(x) => x,
            None => {
                let p = json!({"kind": "no_handler",
                               "message": format!("module {:?} has no handler for {:?}", self.inner.name, h.name),
                               "module": self.inner.name, "msg": h.name});
                let _ = q.reply_err(serde_json::to_vec(&p).unwrap()).wait();
                return;
            }
        };
        if handler.spec.inline {
            self.dispatch(q, h, &handler);
        } else {
            let tx = self.inner.work_tx.lock().unwrap();
            if let Err(mpsc::SendError(Job::Handle(q, _, _))) = tx.send(Job::Handle(q, h, handler)) {
                let p = json!({"kind": "handler_failed", "message": format!("module {:?} is closing", self.inner.name),
                               "module": self.inner.name});
                let _ = q.reply_err(serde_json::to_vec(&p).unwrap()).wait();
            }
        }
    }

    fn dispatch(&self, q: Query, h: Header, handler: &Handler) {
        let timeout = if h.timeout_ms == 0 { DEFAULT_TIMEOUT } else { Duration::from_millis(h.timeout_ms as u64) };
        let class = Class::from_code(h.class);
        let node = if matches!(class, Some(Class::Goal | Class::Command)) { h.parent } else { 0 };
        let control = Arc::new(NodeFlags::default());
        if node != 0 {
            self.inner.active.lock().unwrap().insert(node, control.clone());
        }
        // What this handler sends belongs to the node of the delivery (§13).
        let _current = CurrentNode::enter(h.parent);
        let result: Result<Vec<u8>> = (|| {
            let raw = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let data = decode_body(&handler.fmt, &raw, &format!("message {:?}", h.name))?;
            let ctx = Context {
                name: h.name.clone(),
                sender: h.sender.clone(),
                id: h.id,
                parent: h.parent,
                class,
                deadline: Instant::now() + timeout,
                module: self.clone(),
                node,
                control: control.clone(),
            };
            let out = match catch_unwind(AssertUnwindSafe(|| (handler.f)(data, &ctx))) {
                Ok(r) => r?,
                Err(panic) => {
                    let why = panic
                        .downcast_ref::<&str>()
                        .map(|s| s.to_string())
                        .or_else(|| panic.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "a panic".into());
                    return Err(TcaError::handler_failed(format!("handler {:?} panicked: {why}", h.name)));
                }
            };
            match &handler.rfmt {
                Some(f) => Ok(f.encode(&out).map_err(|e| {
                    TcaError::Data(crate::format::DataError(format!("the reply of {:?}: {e}", h.name)))
                })?),
                None => Ok(Vec::new()),
            }
        })();
        if node != 0 {
            let mut active = self.inner.active.lock().unwrap();
            if active.get(&node).is_some_and(|f| Arc::ptr_eq(f, &control)) {
                active.remove(&node);
            }
        }
        match result {
            Ok(body) => {
                let _ = q.reply(q.key_expr().clone(), body).wait();
            }
            Err(e) => {
                if !e.is_message_error() && !matches!(e, TcaError::TaskFailed { .. }) {
                    eprintln!("tca: handler {} of module {} failed: {e}", h.name, self.inner.name);
                }
                let _ = q.reply_err(e.to_payload(&self.inner.name)).wait();
            }
        }
    }
}

/// Central suspends, resumes or kills a node whose handler runs here (§13):
/// `{"op": "suspend"|"resume"|"kill", "node"}` on `tca/control/<module>`. Notices for
/// nodes not running here are ignored.
fn on_control(inner: &Inner, raw: &[u8]) {
    let doc: Value = match serde_json::from_slice(raw) {
        Ok(v) => v,
        Err(_) => return,
    };
    let node = match doc.get("node") {
        Some(Value::Number(n)) => n.as_u64().unwrap_or(0),
        Some(Value::String(s)) => s.parse().unwrap_or(0),
        _ => 0,
    };
    let flags = match inner.active.lock().unwrap().get(&node) {
        Some(f) => f.clone(),
        None => return,
    };
    match doc.get("op").and_then(Value::as_str) {
        Some("suspend") => flags.suspended.store(true, Ordering::SeqCst),
        Some("resume") => flags.suspended.store(false, Ordering::SeqCst),
        Some("kill") => flags.killed.store(true, Ordering::SeqCst),
        _ => {}
    }
}

/// "a query", "an inform": the class with its article.
fn a(class: Class) -> String {
    match class {
        Class::Inform => "an inform".into(),
        other => format!("a {other}"),
    }
}

/// The error for a request that ended with no reply after `waited`, sent with the
/// deadline `t` (see [`Module::no_answer`]).
fn no_answer(address: &str, what: &str, msg: &str, t: Duration, waited: Duration) -> TcaError {
    if waited < t {
        TcaError::NotConnected(format!(
            "{what}: the connection to central at {address} was lost after {:.3} s while it was in flight \
             (central restarted or the link failed, or central is not there); it was not resent",
            waited.as_secs_f64()
        ))
    } else {
        TcaError::Timeout(Remote {
            message: format!("{what}: no answer from central at {address} within {t:?}"),
            msg: msg.into(),
            ..Default::default()
        })
    }
}

/// Central's liveliness token `tca/central/alive/<epoch>` appeared or went (§8): a PUT
/// with a new epoch, or the same epoch after a DELETE, means central came back and the
/// module must register again (the first PUT seen is the central it connected to).
fn on_central(inner: &Inner, rereg: &ReReg, sample: &Sample) {
    let epoch = sample.key_expr().as_str().rsplit('/').next().unwrap_or("").to_string();
    central_seen(inner, rereg, sample.kind(), epoch);
}

fn central_seen(inner: &Inner, rereg: &ReReg, kind: SampleKind, epoch: String) {
    let mut seen = inner.central.lock().unwrap();
    if kind == SampleKind::Delete {
        if seen.epoch.as_deref() == Some(epoch.as_str()) {
            seen.lost = true;
            eprintln!(
                "tca: module {}: lost central at {} (epoch {epoch}); waiting for it to come back",
                inner.name, inner.address
            );
        }
        return;
    }
    let known = seen.epoch.replace(epoch.clone());
    let lost = std::mem::replace(&mut seen.lost, false);
    if let Some(known) = known {
        if known != epoch || lost {
            eprintln!(
                "tca: module {}: central at {} is back (epoch {epoch}); registering again",
                inner.name, inner.address
            );
            rereg.signal();
        }
    }
}

/// The background re-registration of a connected module: waits for [`on_central`]'s
/// signal, then registers everything again, retrying with backoff (50 ms doubling to
/// 2 s) until it works, the module closes, or the last handle is gone.
fn reregister_loop(weak: Weak<Inner>, rereg: Arc<ReReg>) {
    loop {
        {
            let mut st = rereg.state.lock().unwrap();
            while !st.0 && !st.1 {
                st = rereg.cv.wait_timeout(st, Duration::from_millis(500)).unwrap().0;
                if weak.strong_count() == 0 {
                    return;
                }
            }
            if st.1 {
                return;
            }
            st.0 = false;
        }
        let mut delay = Duration::from_millis(50);
        loop {
            let m = match weak.upgrade() {
                Some(inner) => Module { inner },
                None => return,
            };
            if rereg.state.lock().unwrap().1 {
                return;
            }
            match m.register_all() {
                Ok(_) => {
                    m.inner.reconnects.fetch_add(1, Ordering::SeqCst);
                    eprintln!("tca: module {} registered again with central at {}", m.inner.name, m.inner.address);
                    break;
                }
                Err(e) => eprintln!(
                    "tca: module {}: registering again failed ({e}); retrying in {:?}",
                    m.inner.name, delay
                ),
            }
            drop(m);
            if rereg.sleep(delay) {
                return;
            }
            delay = (delay * 2).min(Duration::from_secs(2));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_message(m: &Module, name: &str, class: Class) {
        let info = MsgInfo {
            class,
            format: None,
            reply_format: None,
            key: key_msg(&m.inner.name, name),
            tail: header_tail(&m.inner.name, name),
        };
        m.inner.info.write().unwrap().insert(name.into(), Arc::new(info));
    }

    #[test]
    fn goals_and_commands_are_not_sent_as_other_classes() {
        let m = Module::builder("sender").connect("tcp/127.0.0.1:9").build().unwrap();
        with_message(&m, "g", Class::Goal);
        with_message(&m, "c", Class::Command);
        with_message(&m, "q", Class::Query);
        let e = m.inform("g", &Value::Null).unwrap_err();
        assert!(matches!(&e, TcaError::Refused(r) if r.msg == "g"), "{e:?}");
        assert!(e.message().contains("is a goal message, not an inform") && e.message().contains("expand_goal"), "{e}");
        let e = m.inform_with_parent("c", &Value::Null, 3).unwrap_err();
        assert!(e.message().contains("is a command message") && e.message().contains("execute_command"), "{e}");
        let e = m.broadcast("g", &Value::Null).unwrap_err();
        assert_eq!(e.kind(), "refused");
        let e = m.query("c", &Value::Null, None).unwrap_err();
        assert!(e.message().contains("not a query"), "{e}");
        let e = m.inform("q", &Value::Null).unwrap_err();
        assert_eq!(e.message(), "message \"q\" is a query message, not an inform");
        // the class check passes: what fails next is the missing session, not the class
        assert_eq!(m.query("q", &Value::Null, None).unwrap_err().kind(), "not_connected");
    }

    #[test]
    fn credentials_from_the_builder() {
        let m = Module::builder("battery").credentials("power", "s3cret").build().unwrap();
        assert_eq!(m.user(), "power");
        assert_eq!(m.inner.password.as_deref(), Some("s3cret"));
        assert_eq!(m.token(), None);
        assert_eq!(m.reconnects(), 0);
        // an empty password means none (an open central), whatever $TCA_PASSWORD says
        let m = Module::builder("battery").password("").build().unwrap();
        assert_eq!(m.inner.password, None);
        if std::env::var_os("TCA_USER").is_none() {
            assert_eq!(m.user(), "battery"); // the default user is the module name
        }
        let mut req = Map::new();
        m.identify(&mut req);
        assert_eq!(Value::Object(req), json!({})); // the key names the module (§2)
        *m.inner.token.write().unwrap() = Some("t0k".into());
        let mut req = Map::new();
        m.identify(&mut req);
        assert_eq!(Value::Object(req), json!({"_token": "t0k"}));
    }

    #[test]
    fn messages_and_requests_go_under_the_modules_own_key() {
        let m = Module::builder("sender").connect("tcp/127.0.0.1:9").build().unwrap();
        with_message(&m, "q", Class::Query);
        let info = m.msginfo("q").unwrap();
        assert_eq!(info.key_expr(), "tca/central/by/sender/msg/q");
        // the header names the same sender as the key (else central answers denied)
        let (_, _, att) = m.prepare("q", &Value::Null, Duration::from_secs(1), 0, Class::Query).unwrap();
        let h = Header::unpack(&att).unwrap();
        assert_eq!((h.version, h.sender.as_str(), h.name.as_str()), (2, "sender", "q"));
    }

    #[test]
    fn tls_ca_from_the_builder_is_made_absolute() {
        let m = Module::builder("battery").connect("tls/localhost:7447").tls_ca("certs/ca.pem").build().unwrap();
        let ca = m.tls_ca().unwrap();
        assert!(std::path::Path::new(ca).is_absolute() && ca.ends_with("certs/ca.pem"), "{ca}");
        let m = Module::builder("battery").tls_ca("/etc/tca/ca.pem").build().unwrap();
        assert_eq!(m.tls_ca(), Some("/etc/tca/ca.pem"));
        // a CA that cannot be read is said at connect, before any zenoh session
        let m = Module::builder("battery").connect("tls/localhost:9").tls_ca("/nonexistent/ca.pem").build().unwrap();
        let e = m.connect().map(|_| ()).unwrap_err();
        assert!(e.kind() == "not_connected" && e.message().contains("/nonexistent/ca.pem"), "{e}");
        // and so is a tls/ endpoint without any CA
        if std::env::var_os("TCA_TLS_CA").is_none() {
            let m = Module::builder("battery").connect("tls/localhost:9").build().unwrap();
            let e = m.connect().map(|_| ()).unwrap_err();
            assert!(e.message().contains("speaks TLS") && e.message().contains("TCA_TLS_CA"), "{e}");
            assert!(e.message().contains(".tls_ca("), "{e}");
        }
    }

    #[test]
    fn no_answer_tells_a_lost_connection_from_a_timeout() {
        let t = Duration::from_secs(10);
        let lost = no_answer("tcp/x:1", "query \"a\"", "a", t, Duration::from_millis(30));
        assert_eq!(lost.kind(), "not_connected");
        assert!(lost.message().contains("connection to central at tcp/x:1 was lost"), "{lost}");
        assert!(lost.message().contains("not resent"), "{lost}");
        let late = no_answer("tcp/x:1", "query \"a\"", "a", t, Duration::from_secs(11));
        assert!(matches!(&late, TcaError::Timeout(r) if r.msg == "a"), "{late:?}");
    }

    #[test]
    fn central_epochs_trigger_registration_again() {
        // on_central's decisions, fed by hand: did it ask for registration again?
        let m = Module::builder("watcher").build().unwrap();
        let rr = ReReg::default();
        let feed = |kind: SampleKind, epoch: &str| -> bool {
            central_seen(&m.inner, &rr, kind, epoch.to_string());
            std::mem::replace(&mut rr.state.lock().unwrap().0, false)
        };
        assert!(!feed(SampleKind::Put, "e1")); // the central it connected to
        assert!(!feed(SampleKind::Put, "e1")); // the same again: nothing
        assert!(!feed(SampleKind::Delete, "e0")); // another epoch went: nothing
        assert!(!feed(SampleKind::Delete, "e1")); // lost
        assert!(feed(SampleKind::Put, "e1")); // the same epoch after it was lost
        assert!(feed(SampleKind::Put, "e2")); // a new epoch
        assert!(!feed(SampleKind::Put, "e2"));
    }

    #[test]
    fn zenoh_source_paths_are_stripped() {
        let e = "Unable to connect to any of [Single(tcp/127.0.0.1:1)]!  at \
                 /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/zenoh/src/net/runtime/orchestrator.rs:447.";
        assert_eq!(strip_source_paths(e), "Unable to connect to any of [Single(tcp/127.0.0.1:1)]!");
        assert_eq!(strip_source_paths("look at /tmp/x now"), "look at /tmp/x now");
        assert_eq!(strip_source_paths("a at /x/y.rs:3. b at /z.rs:9"), "a b");
    }

    #[test]
    fn connect_bounded_by_retry_for_says_why_without_zenoh_paths() {
        let m = Module::builder("waiter").connect("tcp/127.0.0.1:1").retry_for(Duration::from_millis(400)).build().unwrap();
        let t = Instant::now();
        let err = m.connect().err().expect("nothing listens on port 1");
        let text = err.to_string();
        assert!(t.elapsed() >= Duration::from_millis(350) && t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
        assert!(matches!(err, TcaError::NotConnected(_)), "{text}");
        assert!(text.contains("cannot reach central at tcp/127.0.0.1:1") && text.contains("waited"), "{text}");
        assert!(!text.contains(".rs:"), "{text}");
    }

    #[test]
    fn every_ticks_at_its_rate_survives_a_panic_and_stops_on_cancel_and_close() {
        let m = Module::builder("ticker").build().unwrap();
        let n = Arc::new(AtomicU64::new(0));
        let n2 = n.clone();
        let t = m.every(Duration::from_millis(20), move || {
            if n2.fetch_add(1, Ordering::SeqCst) == 2 {
                panic!("third tick fails on purpose");
            }
        });
        let t0 = Instant::now();
        while n.load(Ordering::SeqCst) < 8 && t0.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(5));
        }
        let took = t0.elapsed();
        assert!(n.load(Ordering::SeqCst) >= 8, "the panic on the third tick stopped the timer");
        assert!(took >= Duration::from_millis(150), "8 ticks at 20 ms in {took:?}: too fast");
        t.cancel();
        std::thread::sleep(Duration::from_millis(40));
        let after = n.load(Ordering::SeqCst);
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(n.load(Ordering::SeqCst), after, "ticks after cancel");
        // a slow callback skips the ticks it overran instead of bursting
        let k = Arc::new(AtomicU64::new(0));
        let k2 = k.clone();
        let slow = m.every(Duration::from_millis(10), move || {
            k2.fetch_add(1, Ordering::SeqCst);
            std::thread::sleep(Duration::from_millis(35));
        });
        std::thread::sleep(Duration::from_millis(300));
        m.close();
        assert!(slow.cancelled() && slow.missed() > 0, "missed {}", slow.missed());
        let ran = k.load(Ordering::SeqCst);
        assert!(ran <= 9, "{ran} slow ticks in 300 ms: a burst");
        std::thread::sleep(Duration::from_millis(80));
        assert!(k.load(Ordering::SeqCst) <= ran + 1, "ticks after close");
    }
}
