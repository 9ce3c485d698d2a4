//! zenoh's own refusals, surfaced in central's log.
//!
//! zenoh refuses some things before central sees them: a login with an unknown user or a
//! wrong password (the user-password handshake), a TLS handshake that fails, and a put,
//! query or declaration its ACL denies. zenoh reports these only through `tracing`, at
//! levels nobody runs in production (the ACL's denials are TRACE events). This module
//! installs a `tracing` layer that listens to exactly those call sites (by target and
//! level) and keeps the refusals in a bounded queue that central drains into its message
//! log (`Session.drain_zenoh_denials`, router/central.py), with outcome `denied`.
//!
//! Bounded work: an event is formatted only for the targets below; an ACL trace that is
//! not a refusal (zenoh traces every decision, allowed ones too, while the ACL is on) is
//! dropped after a few substring tests (so is the ACL's evaluation of every action on a
//! key it caches); the same refusal makes at most one row per [`REPEAT_WINDOW`] (a flood
//! of denied puts is one row, and the next row counts the repeats in between); the queue holds at
//! most [`MAX_QUEUED`] rows (more are counted, not kept).

use std::collections::{HashMap, VecDeque};
use std::fmt::Write as _;
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tracing::field::{Field, Visit};
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::filter::Targets;
use tracing_subscriber::layer::{Context, Layer, SubscriberExt};

const ACL_TARGET: &str = "zenoh::net::routing::interceptor::access_control";
const ACCEPT_TARGET: &str = "zenoh_transport::unicast::establishment";
const TLS_TARGET: &str = "zenoh_link_tls";
/// The same refusal (kind and text) is kept once per window.
pub const REPEAT_WINDOW: Duration = Duration::from_secs(10);
/// Rows waiting for central to drain them.
pub const MAX_QUEUED: usize = 1000;
/// Distinct refusals remembered for the repeat window.
const MAX_SEEN: usize = 4096;

/// One refusal: `(unix time, kind, "<zenoh user or empty>\x1f<text>", the same refusal's
/// repeats since its previous row, not kept as rows)`; kind is `acl`, `login` or `tls`.
pub type Denial = (f64, &'static str, String, u64);

#[derive(Default)]
struct State {
    queue: VecDeque<Denial>,
    seen: HashMap<(&'static str, String), (Instant, u64)>, // -> (its last row, repeats since)
    dropped: u64,
}

static STATE: OnceLock<Mutex<State>> = OnceLock::new();

fn state() -> &'static Mutex<State> {
    STATE.get_or_init(|| Mutex::new(State::default()))
}

/// Install the layer as the process's `tracing` subscriber, once. Does nothing if
/// another subscriber is already installed (then zenoh's refusals go wherever it says).
pub fn install() {
    static DONE: OnceLock<bool> = OnceLock::new();
    DONE.get_or_init(|| {
        let filter = Targets::new()
            .with_target(ACL_TARGET, Level::TRACE)
            .with_target(ACCEPT_TARGET, Level::DEBUG)
            .with_target(TLS_TARGET, Level::WARN);
        let sub = tracing_subscriber::registry().with(Capture.with_filter(filter));
        tracing::subscriber::set_global_default(sub).is_ok()
    });
}

/// Take the refusals kept since the last call, and how many were not kept (queue full).
pub fn drain() -> (Vec<Denial>, u64) {
    let mut st = state().lock().unwrap_or_else(|p| p.into_inner());
    let out: Vec<Denial> = st.queue.drain(..).collect();
    let dropped = std::mem::take(&mut st.dropped);
    (out, dropped)
}

struct Capture;

/// The event's `message`, formatted.
#[derive(Default)]
struct Message(String);

impl Visit for Message {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            let _ = write!(self.0, "{value:?}");
        }
    }
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.0.push_str(value);
        }
    }
}

thread_local! {
    /// The key whose ACL permissions this thread is computing for zenoh's cache: zenoh then
    /// evaluates every action on it (the refusals among them are not refusals of anything
    /// sent), right after its "caching permissions for `<key>`" trace.
    static CACHING: std::cell::RefCell<Option<String>> = const { std::cell::RefCell::new(None) };
}

/// zenoh ids to the zenoh user of their session, learnt from the ACL's traces (its cached
/// decisions name only the id).
static USERS: OnceLock<Mutex<HashMap<String, String>>> = OnceLock::new();

fn user_of_subject(subject: &str) -> Option<&str> {
    let i = subject.find("Username(")? + "Username(".len();
    let j = subject[i..].find(')')? + i;
    Some(&subject[i..j])
}

/// What kind of refusal an event is, who it names (the zenoh user, or empty) and its
/// text, or None for every other event.
fn classify(target: &str, msg: &str) -> Option<(&'static str, String, String)> {
    if target.starts_with(ACL_TARGET) {
        return classify_acl(msg);
    }
    if target.starts_with(ACCEPT_TARGET) {
        if msg.contains("Invalid user") || msg.contains("Invalid password") {
            return Some(("login", String::new(), msg.to_owned()));
        }
        return None;
    }
    if target.starts_with(TLS_TARGET) {
        // a failed TLS accept (the handshake is part of it) is logged with this hint
        if let Some(i) = msg.find(". Hint: increase the system open file limit") {
            return Some(("tls", String::new(), msg[..i].to_owned()));
        }
    }
    None
}

fn classify_acl(msg: &str) -> Option<(&'static str, String, String)> {
    if let Some(rest) = msg.split_once("caching permissions for `").map(|x| x.1) {
        let key = rest.split('`').next().unwrap_or("").to_owned();
        CACHING.with(|c| *c.borrow_mut() = Some(key));
        return None;
    }
    let denied = msg.contains(" is unauthorized to ");
    if !denied && !msg.contains(" is authorized to ") {
        return None;
    }
    let users = USERS.get_or_init(|| Mutex::new(HashMap::new()));
    if let Some(rest) = msg.strip_prefix("Using cached result: ") {
        // "<zid> is unauthorized to <action> on <key>"
        CACHING.with(|c| *c.borrow_mut() = None);
        if !denied {
            return None;
        }
        let (zid, what) = rest.split_once(" is unauthorized to ")?;
        let user = users.lock().unwrap_or_else(|p| p.into_inner()).get(zid).cloned().unwrap_or_default();
        return Some(("acl", user, what.to_owned()));
    }
    // "<zid> on <subject> is (un)authorized to <action> on <key>"
    let (head, what) = msg.split_once(if denied { " is unauthorized to " } else { " is authorized to " })?;
    let (zid, subject) = head.split_once(" on ").unwrap_or((head, ""));
    let user = user_of_subject(subject).unwrap_or("").to_owned();
    {
        let mut u = users.lock().unwrap_or_else(|p| p.into_inner());
        if !u.contains_key(zid) {
            if u.len() >= MAX_SEEN {
                u.clear();
            }
            u.insert(zid.to_owned(), user.clone());
        }
    }
    let caching = CACHING.with(|c| {
        let mut c = c.borrow_mut();
        match c.as_deref() {
            Some(k) if what.ends_with(&format!(" on {k}")) => true,
            _ => {
                *c = None;
                false
            }
        }
    });
    if !denied || caching {
        return None;
    }
    Some(("acl", user, what.to_owned()))
}

impl<S: Subscriber> Layer<S> for Capture {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        let target = event.metadata().target();
        let mut m = Message::default();
        event.record(&mut m);
        let Some((kind, who, mut text)) = classify(target, &m.0) else { return };
        if text.len() > 500 {
            let mut cut = 500;
            while !text.is_char_boundary(cut) {
                cut -= 1;
            }
            text.truncate(cut);
        }
        let now = Instant::now();
        let mut guard = state().lock().unwrap_or_else(|p| p.into_inner());
        let st = &mut *guard;
        let key = (kind, format!("{who}\u{1f}{text}"));
        let mut repeats = 0;
        if let Some((last_row, n)) = st.seen.get_mut(&key) {
            if now.duration_since(*last_row) < REPEAT_WINDOW {
                // fold into the row if it still waits, else count it into the next row
                if let Some(row) = st.queue.iter_mut().rev().find(|r| r.1 == key.0 && r.2 == key.1) {
                    row.3 += 1;
                } else {
                    *n += 1;
                }
                return;
            }
            repeats = *n;
        }
        if st.seen.len() >= MAX_SEEN {
            st.seen.retain(|_, (last_row, _)| now.duration_since(*last_row) < REPEAT_WINDOW);
            if st.seen.len() >= MAX_SEEN {
                st.seen.clear();
            }
        }
        if st.queue.len() >= MAX_QUEUED {
            st.dropped += 1;
            return;
        }
        let t = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0);
        st.queue.push_back((t, key.0, key.1.clone(), repeats));
        st.seen.insert(key, (now, 0));
    }
}
