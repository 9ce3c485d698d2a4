//! `module.bb()`: the blackboard as seen by a module, through central (PROTOCOL.md §9).
//!
//! Every call is a zenoh get on `tca/central/by/<module>/bb/<op>` with a JSON body
//! (carrying `"_token"` from a secured central), answered after central's commit. The
//! writer of a fact, and the owner of a constraint, is the module of the key.
//! A write outside the module's `bb_write` patterns is refused with [`TcaError::Denied`]. Rejections are [`TcaError`]s: `Inconsistent { conflict, .. }`,
//! `ParseError { position, .. }`, `NotFound`, `Blackboard`.

use std::time::Duration;

use serde_json::{json, Map, Value};
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;
use zenoh::Wait;

use crate::error::{Result, TcaError};
use crate::module::Module;
use crate::protocol::{key_bb, key_change};

/// Options of a constraint.
#[derive(Debug, Clone, Default)]
pub struct ConstraintOptions {
    /// A soft constraint with this weight (default: hard).
    pub soft: Option<f64>,
    /// The constraint's id (default: central chooses one).
    pub id: Option<String>,
    /// Unix time after which the constraint no longer holds.
    pub expiry: Option<f64>,
}

/// A stream of blackboard changes; dropping it or [`Watch::cancel`] stops it.
pub struct Watch {
    sub: Option<Subscriber<()>>,
}

impl Watch {
    pub fn cancel(mut self) {
        if let Some(s) = self.sub.take() {
            let _ = s.undeclare().wait();
        }
    }
}

/// The blackboard client of a module.
pub struct Blackboard<'m> {
    m: &'m Module,
}

impl<'m> Blackboard<'m> {
    pub(crate) fn new(m: &'m Module) -> Self {
        Blackboard { m }
    }

    /// Any blackboard operation: `op` with a JSON object body, on
    /// `tca/central/by/<module>/bb/<op>` (`_token` is filled in from a secured central).
    pub fn request(&self, op: &str, body: Value, timeout: Option<Duration>) -> Result<Value> {
        let mut body = match body {
            Value::Object(m) => m,
            _ => Map::new(),
        };
        self.m.identify(&mut body); // "_token" from a secured central (§14)
        let t = timeout.unwrap_or(self.m.inner.timeout);
        self.m.json_call(&key_bb(self.m.name(), op), &Value::Object(body), t).map_err(|e| match e {
            TcaError::NotConnected(m) => TcaError::NotConnected(format!("blackboard {op}: {m}")),
            other => other,
        })
    }

    // -- writes ---------------------------------------------------------------------------

    /// Write a fact; returns it (`{"key", "value", "version", "ts", "writer", "format"}`).
    pub fn set(&self, key: &str, value: &Value) -> Result<Value> {
        self.request("set", json!({"key": key, "value": value}), None)
    }

    /// Write a fact with a format name recorded beside it.
    pub fn set_with_format(&self, key: &str, value: &Value, format: &str) -> Result<Value> {
        self.request("set", json!({"key": key, "value": value, "format": format}), None)
    }

    pub fn delete(&self, key: &str) -> Result<()> {
        self.request("delete", json!({ "key": key }), None).map(|_| ())
    }

    /// Add a hard constraint; returns its id. `Inconsistent` when refused.
    pub fn constrain(&self, expr: &str) -> Result<String> {
        self.constrain_with(expr, &ConstraintOptions::default())
    }

    /// Add a constraint with options; returns its id.
    pub fn constrain_with(&self, expr: &str, o: &ConstraintOptions) -> Result<String> {
        let mut body = json!({ "expr": expr });
        if let Some(w) = o.soft {
            body["soft"] = json!(w);
        }
        if let Some(id) = &o.id {
            body["id"] = json!(id);
        }
        if let Some(x) = o.expiry {
            body["expiry"] = json!(x);
        }
        let r = self.request("constrain", body, None)?;
        Ok(r.get("id").and_then(Value::as_str).unwrap_or("").to_string())
    }

    pub fn retract(&self, id: &str) -> Result<()> {
        self.request("retract", json!({ "id": id }), None).map(|_| ())
    }

    // -- reads ----------------------------------------------------------------------------

    /// The fact of `key`.
    pub fn get(&self, key: &str) -> Result<Value> {
        self.request("get", json!({ "key": key }), None)
    }

    /// The fact of `key` as it was at unix time `as_of`.
    pub fn get_as_of(&self, key: &str, as_of: f64) -> Result<Value> {
        self.request("get", json!({"key": key, "as_of": as_of}), None)
    }

    /// The facts whose keys match `pattern` (`hero.cup.*`), optionally filtered by `where`.
    pub fn query(&self, pattern: &str, where_: Option<&str>) -> Result<Vec<Value>> {
        let mut body = json!({ "pattern": pattern });
        if let Some(w) = where_ {
            body["where"] = json!(w);
        }
        as_list(self.request("query", body, None)?)
    }

    /// The bounds the hard constraints put on `key` (None: unbounded).
    pub fn bounds(&self, key: &str) -> Result<(Option<f64>, Option<f64>)> {
        let r = self.request("bounds", json!({ "key": key }), None)?;
        Ok((r.get("lo").and_then(Value::as_f64), r.get("hi").and_then(Value::as_f64)))
    }

    pub fn history(&self, key: &str) -> Result<Vec<Value>> {
        as_list(self.request("history", json!({ "key": key }), None)?)
    }

    pub fn constraints(&self) -> Result<Vec<Value>> {
        as_list(self.request("constraints", json!({}), None)?)
    }

    pub fn solve(&self) -> Result<Value> {
        self.request("solve", json!({}), Some(Duration::from_secs(60)))
    }

    pub fn snapshot(&self) -> Result<Value> {
        self.request("snapshot", json!({}), None)
    }

    pub fn windows(&self) -> Result<Value> {
        self.request("windows", json!({}), None)
    }

    pub fn sql(&self, sql: &str) -> Result<Vec<Value>> {
        as_list(self.request("sql", json!({ "sql": sql }), None)?)
    }

    /// Call `callback(event)` for every committed change of a key matching `pattern`;
    /// the event is `{"op": "set"|"delete", "key", "fact"}`.
    pub fn watch<F>(&self, pattern: &str, callback: F) -> Result<Watch>
    where
        F: Fn(Value) + Send + Sync + 'static,
    {
        let s = self.m.session()?;
        let sub = s
            .declare_subscriber(key_change(pattern))
            .callback(move |sample: Sample| {
                if let Ok(v) = serde_json::from_slice::<Value>(&sample.payload().to_bytes()) {
                    callback(v);
                }
            })
            .wait()?;
        Ok(Watch { sub: Some(sub) })
    }
}

fn as_list(v: Value) -> Result<Vec<Value>> {
    match v {
        Value::Array(a) => Ok(a),
        other => Err(TcaError::Blackboard(format!("expected a list from the blackboard, got {other}"))),
    }
}
