//! The task layer (PROTOCOL.md §13): post goals and commands, wait for task nodes,
//! look at and control task trees.
//!
//! ```no_run
//! use serde_json::json;
//! use tca::{GoalOptions, Module, TcaError, Value};
//!
//! let m = Module::new("planner").unwrap();
//! // A goal handler expands its goal into two commands: they become children of the
//! // node being handled (ctx.node), because they are posted from its thread.
//! m.handle_goal("deliver", "string", |what, ctx| {
//!     ctx.module.execute_command("move", &json!(format!("{}1", what.as_str().unwrap())), &GoalOptions::default())?;
//!     ctx.module.execute_command("move", &json!(format!("{}2", what.as_str().unwrap())), &GoalOptions::default())?;
//!     Ok(Value::Null)
//! }).unwrap();
//! m.handle_command("move", "string", |_where, ctx| {
//!     if ctx.killed() { return Ok(Value::Null); }
//!     Err(TcaError::task_failed("the door is closed", json!({"door": 3})))
//! }).unwrap();
//! m.connect().unwrap();
//! let root = m.expand_goal("deliver", &json!("A"), &GoalOptions::new().label("d1")).unwrap();
//! match m.wait(root, None) {
//!     Ok(doc) => println!("{} is {}", doc["label"], doc["state"]),
//!     Err(TcaError::TaskFailed { reason, data }) => println!("failed: {reason} ({data})"),
//!     Err(e) => println!("{e}"),
//! }
//! ```
//!
//! **Which node a goal or command belongs to.** [`GoalOptions::parent`] `None` (the
//! default) means the *current node* of the calling thread ([`current_node`]): while a
//! handler runs on a module's worker thread, that is the header's `parent` of its
//! delivery — for a goal or command the node being handled, so what the handler posts
//! becomes that node's child; outside handlers it is 0 (a new top-level tree).
//! `Some(n)` names the parent explicitly (`Some(0)`: a new tree), e.g. from a thread the
//! handler spawned; [`Context::expand_goal`] / [`Context::execute_command`] default to
//! `ctx.node` whatever thread they run on. Queries and informs are not affected: they
//! carry parent 0 unless sent with `query_with_parent` / `inform_with_parent`, as in the
//! Python SDK.

use std::cell::Cell;
use std::time::{Duration, Instant};

use serde_json::{json, Map, Value};
use zenoh::query::ConsolidationMode;
use zenoh::Wait;

use crate::error::{Remote, Result, TcaError};
use crate::module::{Context, Module, GRACE};
use crate::protocol::{
    key_task, Class, FLAG_DELAY_PLANNING, FLAG_PARALLEL, FLAG_PLAN_FIRST, FLAG_SEQUENTIAL_PLANNING,
};

/// How long [`Module::wait`] waits when given no timeout.
pub const DEFAULT_WAIT: Duration = Duration::from_secs(3600);

thread_local! {
    static CURRENT: Cell<u64> = const { Cell::new(0) };
}

/// The task node whose handler runs on this thread (0 outside handlers): the default
/// parent of the goals and commands posted from it.
pub fn current_node() -> u64 {
    CURRENT.with(|c| c.get())
}

/// Sets the current node of this thread for a handler's run; restores the previous one
/// when dropped (also on a panic).
pub(crate) struct CurrentNode(u64);

impl CurrentNode {
    pub(crate) fn enter(node: u64) -> CurrentNode {
        CurrentNode(CURRENT.with(|c| c.replace(node)))
    }
}

impl Drop for CurrentNode {
    fn drop(&mut self) {
        CURRENT.with(|c| c.set(self.0));
    }
}

/// A task node, by id or by label (task operations take either).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NodeRef {
    Id(u64),
    Label(String),
}

impl NodeRef {
    fn to_json(&self) -> Value {
        match self {
            NodeRef::Id(n) => json!(n),
            NodeRef::Label(l) => json!(l),
        }
    }
}

impl From<u64> for NodeRef {
    fn from(n: u64) -> Self {
        NodeRef::Id(n)
    }
}

impl From<&u64> for NodeRef {
    fn from(n: &u64) -> Self {
        NodeRef::Id(*n)
    }
}

impl From<&str> for NodeRef {
    fn from(s: &str) -> Self {
        NodeRef::Label(s.into())
    }
}

impl From<String> for NodeRef {
    fn from(s: String) -> Self {
        NodeRef::Label(s)
    }
}

impl From<&String> for NodeRef {
    fn from(s: &String) -> Self {
        NodeRef::Label(s.clone())
    }
}

/// How a goal or command is posted (§3 flags and JSON extension, §13).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GoalOptions {
    /// The node's label (default `n<id>`); its time points are `start(<label>.<interval>)`.
    pub label: Option<String>,
    /// Blackboard constraints over nodes' time points, e.g.
    /// `"end(a.achievement) + 5 <= start(b.achievement)"`.
    pub constraints: Vec<String>,
    /// Flag 0x10: plan the whole subtree before any of its commands run.
    pub plan_first: bool,
    /// Flag 0x20: expand only after the previous siblings are achieved.
    pub delay_planning: bool,
    /// Flag 0x40: its children are planned one after another.
    pub sequential_planning: bool,
    /// Flag 0x80: its children achieve in parallel, not in sequence.
    pub parallel: bool,
    /// The parent node: `None` = the current node of this thread ([`current_node`]; 0
    /// outside handlers), `Some(0)` = a new top-level tree.
    pub parent: Option<u64>,
    /// How long its handler may run (the header's `timeout_ms`); `None`: central's
    /// default for tasks.
    pub timeout: Option<Duration>,
    /// A clean-up message `(inform message name, data)` central sends if the node is
    /// killed (extension `"cleanup": {"name", "data"}`, §3).
    pub cleanup: Option<(String, Value)>,
}

impl GoalOptions {
    pub fn new() -> Self {
        GoalOptions::default()
    }

    pub fn label(mut self, label: &str) -> Self {
        self.label = Some(label.into());
        self
    }

    pub fn constraint(mut self, expr: &str) -> Self {
        self.constraints.push(expr.into());
        self
    }

    pub fn plan_first(mut self) -> Self {
        self.plan_first = true;
        self
    }

    pub fn delay_planning(mut self) -> Self {
        self.delay_planning = true;
        self
    }

    pub fn sequential_planning(mut self) -> Self {
        self.sequential_planning = true;
        self
    }

    pub fn parallel(mut self) -> Self {
        self.parallel = true;
        self
    }

    pub fn parent(mut self, node: u64) -> Self {
        self.parent = Some(node);
        self
    }

    pub fn timeout(mut self, t: Duration) -> Self {
        self.timeout = Some(t);
        self
    }

    pub fn cleanup(mut self, inform: &str, data: Value) -> Self {
        self.cleanup = Some((inform.into(), data));
        self
    }

    /// The header flags (bits 4–7).
    pub fn flags(&self) -> u16 {
        let mut f = 0;
        if self.plan_first {
            f |= FLAG_PLAN_FIRST;
        }
        if self.delay_planning {
            f |= FLAG_DELAY_PLANNING;
        }
        if self.sequential_planning {
            f |= FLAG_SEQUENTIAL_PLANNING;
        }
        if self.parallel {
            f |= FLAG_PARALLEL;
        }
        f
    }

    /// The JSON extension (`{"label", "constraints", "cleanup"}`), if there is anything to say.
    pub fn ext(&self) -> Option<Value> {
        let mut m = Map::new();
        if let Some(l) = self.label.as_deref().filter(|l| !l.is_empty()) {
            m.insert("label".into(), json!(l));
        }
        if !self.constraints.is_empty() {
            m.insert("constraints".into(), json!(self.constraints));
        }
        if let Some((name, data)) = &self.cleanup {
            m.insert("cleanup".into(), json!({"name": name, "data": data}));
        }
        if m.is_empty() {
            None
        } else {
            Some(Value::Object(m))
        }
    }
}

/// Options of a command: the same as a goal's (only `parallel` of the flags means
/// anything for a command, which has no children of its own).
pub type CommandOptions = GoalOptions;

fn bad_reply(what: &str, detail: impl std::fmt::Display) -> TcaError {
    TcaError::BadRequest(Remote::new(format!("{what}: unexpected reply from central: {detail}")))
}

impl Module {
    fn post_task(&self, class: Class, name: &str, data: &Value, o: &GoalOptions) -> Result<u64> {
        let parent = o.parent.unwrap_or_else(current_node);
        let ms = o.timeout.map(|t| t.as_millis().clamp(1, u32::MAX as u128) as u32).unwrap_or(0);
        let ext = o.ext();
        let (info, body, att) = self.prepare_raw(name, data, ms, parent, class, o.flags(), ext.as_ref())?;
        let s = self.session()?;
        let (t, started) = (self.inner.timeout + GRACE, Instant::now());
        let rx = s
            .get(info.key_expr())
            .payload(body)
            .attachment(att)
            .consolidation(ConsolidationMode::None)
            .timeout(t)
            .wait()?;
        let reply = match rx.recv() {
            Ok(r) => r,
            Err(_) => return Err(self.no_answer(&format!("{class} {name:?}"), name, t, started.elapsed())),
        };
        match reply.result() {
            Ok(sample) => {
                let raw = sample.payload().to_bytes();
                let doc: Value = serde_json::from_slice(&raw).map_err(|e| bad_reply(name, e))?;
                doc.get("node").and_then(Value::as_u64).ok_or_else(|| bad_reply(name, &doc))
            }
            Err(e) => Err(TcaError::from_error_reply(&e.payload().to_bytes()).with_msg(name)),
        }
    }

    /// Post goal `name` (non-blocking, §13); returns its task node id once central made
    /// the node. Central dispatches it to its handler when the tree's constraints allow.
    /// Errors: `Refused` (unknown or finished parent, taken label, no handler),
    /// `Inconsistent` (its constraints conflict), `UnknownMessage`, `Data`, ...
    pub fn expand_goal(&self, name: &str, data: &Value, opts: &GoalOptions) -> Result<u64> {
        self.post_task(Class::Goal, name, data, opts)
    }

    /// Post command `name` (non-blocking); returns its task node id. Siblings achieve in
    /// sequence unless the parent is parallel.
    pub fn execute_command(&self, name: &str, data: &Value, opts: &CommandOptions) -> Result<u64> {
        self.post_task(Class::Command, name, data, opts)
    }

    /// Any task operation (`tca/central/by/<module>/task/<op>`, JSON in and out; `_token`
    /// from a secured central is added).
    pub fn task(&self, op: &str, req: Value, timeout: Option<Duration>) -> Result<Value> {
        let mut req = match req {
            Value::Object(m) => m,
            _ => Map::new(),
        };
        self.identify(&mut req); // "_token" from a secured central (§14)
        let t = timeout.unwrap_or(self.inner.timeout);
        let started = Instant::now();
        self.json_call(&key_task(self.name(), op), &Value::Object(req), t).map_err(|e| match e {
            TcaError::NotConnected(_) if started.elapsed() >= t => {
                TcaError::Timeout(Remote::new(format!("task {op}: no answer from central within {t:?}")))
            }
            other => other,
        })
    }

    /// Block until `node` is final (at most `timeout`; `None`: an hour) and return its
    /// node document (`{"id", "label", "name", "state", "intervals", ...}`: state
    /// `achieved` or `killed`). A failed node is `Err(TaskFailed { reason, data })` with
    /// the node's failure; no answer in time is `Err(Timeout)`.
    pub fn wait(&self, node: impl Into<NodeRef>, timeout: Option<Duration>) -> Result<Value> {
        let node = node.into();
        let t = timeout.unwrap_or(DEFAULT_WAIT);
        let doc = self.task("wait", json!({"node": node.to_json()}), Some(t))?;
        if doc.get("state").and_then(Value::as_str) == Some("failed") {
            let f = doc.get("failure").cloned().unwrap_or(Value::Null);
            let reason = f.get("reason").and_then(Value::as_str).unwrap_or("failed").to_string();
            let data = f.get("data").cloned().unwrap_or(Value::Null);
            return Err(TcaError::TaskFailed { reason, data });
        }
        Ok(doc)
    }

    /// The tree of `node`: its node document with nested `children` documents.
    pub fn tree(&self, node: impl Into<NodeRef>) -> Result<Value> {
        let node = node.into();
        let out = self.task("tree", json!({"node": node.to_json()}), None)?;
        match out {
            Value::Array(mut a) if !a.is_empty() => Ok(a.swap_remove(0)),
            other => Err(bad_reply("task tree", other)),
        }
    }

    /// The live task trees, and those ended in the last 10 minutes (every tree if `all`).
    pub fn trees(&self, all: bool) -> Result<Vec<Value>> {
        match self.task("tree", json!({"all": all}), None)? {
            Value::Array(a) => Ok(a),
            other => Err(bad_reply("task tree", other)),
        }
    }

    /// The node document of `node` (children as ids).
    pub fn node(&self, node: impl Into<NodeRef>) -> Result<Value> {
        self.task("node", json!({"node": node.into().to_json()}), None)
    }

    /// Why `node` is where it is: `{"node", "explanation": [sentences], "history"}`.
    pub fn explain(&self, node: impl Into<NodeRef>) -> Result<Value> {
        self.task("explain", json!({"node": node.into().to_json()}), None)
    }

    /// Suspend the subtree of `node` (no dispatch; running handlers see `ctx.suspended()`).
    pub fn suspend(&self, node: impl Into<NodeRef>) -> Result<Value> {
        self.task("suspend", json!({"node": node.into().to_json()}), None)
    }

    /// Resume a suspended subtree.
    pub fn resume(&self, node: impl Into<NodeRef>) -> Result<Value> {
        self.task("resume", json!({"node": node.into().to_json()}), None)
    }

    /// Kill the subtree of `node` (running handlers see `ctx.killed()`).
    pub fn kill(&self, node: impl Into<NodeRef>) -> Result<Value> {
        self.task("kill", json!({"node": node.into().to_json()}), None)
    }

    /// Report that `node` failed (e.g. a reflex acted alone); returns the node.
    pub fn fail_node(&self, node: impl Into<NodeRef>, reason: &str, data: &Value) -> Result<Value> {
        self.task("fail", json!({"node": node.into().to_json(), "reason": reason, "data": data}), None)
    }

    /// Add a point constraint owned by `node` between nodes' time points; its id.
    pub fn constrain_nodes(&self, node: impl Into<NodeRef>, expr: &str) -> Result<String> {
        let r = self.task("constrain", json!({"node": node.into().to_json(), "expr": expr}), None)?;
        Ok(r.get("id").and_then(Value::as_str).unwrap_or("").to_string())
    }
}

impl Context {
    fn with_parent(&self, opts: &GoalOptions) -> GoalOptions {
        let mut o = opts.clone();
        if o.parent.is_none() {
            o.parent = Some(if self.node != 0 { self.node } else { self.parent });
        }
        o
    }

    /// Post goal `name` as a child of the node being handled (`opts.parent` overrides),
    /// from any thread.
    pub fn expand_goal(&self, name: &str, data: &Value, opts: &GoalOptions) -> Result<u64> {
        self.module.expand_goal(name, data, &self.with_parent(opts))
    }

    /// Post command `name` as a child of the node being handled (`opts.parent` overrides).
    pub fn execute_command(&self, name: &str, data: &Value, opts: &CommandOptions) -> Result<u64> {
        self.module.execute_command(name, data, &self.with_parent(opts))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_make_flags_and_extension() {
        let o = GoalOptions::default();
        assert_eq!(o.flags(), 0);
        assert_eq!(o.ext(), None);
        let o = GoalOptions::new().label("g1").constraint("end(g0.achievement) <= start(g1.achievement)").plan_first().parallel();
        assert_eq!(o.flags(), 0x10 | 0x80);
        assert_eq!(
            o.ext(),
            Some(json!({"label": "g1", "constraints": ["end(g0.achievement) <= start(g1.achievement)"]}))
        );
        assert_eq!(GoalOptions::new().delay_planning().sequential_planning().flags(), 0x20 | 0x40);
        assert_eq!(
            GoalOptions::new().cleanup("arm.stow", json!("fast")).ext(),
            Some(json!({"cleanup": {"name": "arm.stow", "data": "fast"}}))
        );
        assert_eq!(NodeRef::from(7u64).to_json(), json!(7));
        assert_eq!(NodeRef::from("g1").to_json(), json!("g1"));
    }

    #[test]
    fn current_node_is_scoped() {
        assert_eq!(current_node(), 0);
        {
            let _a = CurrentNode::enter(5);
            assert_eq!(current_node(), 5);
            {
                let _b = CurrentNode::enter(9);
                assert_eq!(current_node(), 9);
            }
            assert_eq!(current_node(), 5);
            std::thread::spawn(|| assert_eq!(current_node(), 0)).join().unwrap();
        }
        assert_eq!(current_node(), 0);
    }
}
