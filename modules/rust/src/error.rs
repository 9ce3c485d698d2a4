//! The one error type of the crate: [`TcaError`]. Every wire error kind of
//! PROTOCOL.md §7 has a variant; `kind()` gives the wire name back.

use std::fmt;

use serde_json::{json, Map, Value};

use crate::format::{DataError, FormatError};

/// What a remote error reply said, beside its kind.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Remote {
    /// The plain sentence of the error (`message` of the JSON payload).
    pub message: String,
    /// The message name involved (`msg`), if any.
    pub msg: String,
    /// The module involved (`module`), if any.
    pub module: String,
    /// The whole JSON error payload (`{"kind", "message", ...context}`).
    pub detail: Value,
}

impl Remote {
    pub fn new(message: impl Into<String>) -> Self {
        Remote { message: message.into(), ..Default::default() }
    }
}

/// Everything that can go wrong in a tca module.
#[derive(Debug, Clone, PartialEq)]
pub enum TcaError {
    /// No module defined a message of that name.
    UnknownMessage(Remote),
    /// Defined, but no connected module handles it now.
    NoHandler(Remote),
    /// Central refused the data: it does not fit the message's format.
    BadData(Remote),
    /// A malformed header or JSON request.
    BadRequest(Remote),
    /// The handler failed, or its reply did not fit the reply format.
    HandlerFailed(Remote),
    /// The handler module exited or was killed while the message was pending.
    ModuleDied(Remote),
    /// No answer within the deadline.
    Timeout(Remote),
    /// Central refused a registration or control request.
    Refused(Remote),
    /// The access policy forbids it (§14): the login name, a blackboard write outside
    /// the module's `bb_write`, a request without (or beyond) the module's token.
    Denied(Remote),
    /// Blackboard: the write would make the hard constraints unsatisfiable.
    /// `conflict` is the minimal conflicting set (constraints and facts; the refused
    /// item has `"proposed": true`).
    Inconsistent { message: String, conflict: Vec<Value> },
    /// Blackboard: a malformed expression; `position` is the 0-based offset.
    ParseError { message: String, position: i64 },
    /// Blackboard: no such key or constraint.
    NotFound(String),
    /// Blackboard: another refusal of the board (e.g. a bad key).
    Blackboard(String),
    /// A goal or command failed (§13). A goal or command handler returns it to fail its
    /// node on purpose (answered as `{"kind": "task_failed", "message": reason, "data": data}`);
    /// [`crate::Module::wait`] returns it when the node it waits for failed (`reason` and
    /// `data` are then the node's `failure`).
    TaskFailed { reason: String, data: Value },
    /// An error reply of a kind this crate does not know (kept as is).
    Other { kind: String, remote: Remote },
    /// Central cannot be reached (no answer at all), the connection to it was lost while
    /// a request was in flight (it is not resent, §8), or the module is not connected.
    NotConnected(String),
    /// A format text is malformed or unresolvable.
    Format(FormatError),
    /// A value or a byte stream does not fit its format.
    Data(DataError),
    /// zenoh itself failed (opening the session, declaring, sending).
    Zenoh(String),
}

pub type Result<T, E = TcaError> = std::result::Result<T, E>;

impl TcaError {
    /// The wire name of the error kind (`"module_died"`, `"inconsistent"`, ...).
    pub fn kind(&self) -> &str {
        match self {
            TcaError::UnknownMessage(_) => "unknown_message",
            TcaError::NoHandler(_) => "no_handler",
            TcaError::BadData(_) => "bad_data",
            TcaError::BadRequest(_) => "bad_request",
            TcaError::HandlerFailed(_) => "handler_failed",
            TcaError::ModuleDied(_) => "module_died",
            TcaError::Timeout(_) => "timeout",
            TcaError::Refused(_) => "refused",
            TcaError::Denied(_) => "denied",
            TcaError::Inconsistent { .. } => "inconsistent",
            TcaError::ParseError { .. } => "parse_error",
            TcaError::NotFound(_) => "not_found",
            TcaError::Blackboard(_) => "blackboard",
            TcaError::TaskFailed { .. } => "task_failed",
            TcaError::Other { kind, .. } => kind,
            TcaError::NotConnected(_) => "not_connected",
            TcaError::Format(_) => "format_error",
            TcaError::Data(_) => "data_error",
            TcaError::Zenoh(_) => "zenoh",
        }
    }

    /// The plain sentence of the error.
    pub fn message(&self) -> String {
        match self {
            TcaError::UnknownMessage(r)
            | TcaError::NoHandler(r)
            | TcaError::BadData(r)
            | TcaError::BadRequest(r)
            | TcaError::HandlerFailed(r)
            | TcaError::ModuleDied(r)
            | TcaError::Timeout(r)
            | TcaError::Refused(r)
            | TcaError::Denied(r)
            | TcaError::Other { remote: r, .. } => r.message.clone(),
            TcaError::Inconsistent { message, .. } | TcaError::ParseError { message, .. } => message.clone(),
            TcaError::TaskFailed { reason, .. } => reason.clone(),
            TcaError::NotFound(m) | TcaError::Blackboard(m) | TcaError::NotConnected(m) | TcaError::Zenoh(m) => {
                m.clone()
            }
            TcaError::Format(e) => e.to_string(),
            TcaError::Data(e) => e.to_string(),
        }
    }

    /// The conflicting set of an `Inconsistent` rejection (empty otherwise).
    pub fn conflict(&self) -> &[Value] {
        match self {
            TcaError::Inconsistent { conflict, .. } => conflict,
            _ => &[],
        }
    }

    /// A handler failure with this text (what a handler returns to fail).
    pub fn handler_failed(message: impl Into<String>) -> Self {
        TcaError::HandlerFailed(Remote::new(message))
    }

    /// A deliberate failure of a goal or command: return it from the handler.
    pub fn task_failed(reason: impl Into<String>, data: Value) -> Self {
        TcaError::TaskFailed { reason: reason.into(), data }
    }

    /// The data of a `TaskFailed` (`Value::Null` otherwise).
    pub fn data(&self) -> &Value {
        match self {
            TcaError::TaskFailed { data, .. } => data,
            _ => &Value::Null,
        }
    }

    /// True for the kinds of a message that could not be handled (§7), which a
    /// handler passes on unchanged when it fails because of one.
    pub fn is_message_error(&self) -> bool {
        matches!(
            self,
            TcaError::UnknownMessage(_)
                | TcaError::NoHandler(_)
                | TcaError::BadData(_)
                | TcaError::BadRequest(_)
                | TcaError::HandlerFailed(_)
                | TcaError::ModuleDied(_)
                | TcaError::Timeout(_)
                | TcaError::Refused(_)
                | TcaError::Denied(_)
        )
    }

    /// Build the error for a JSON error payload `{"kind", "message", ...}`.
    pub fn from_payload(doc: Value) -> Self {
        let kind = doc.get("kind").and_then(Value::as_str).unwrap_or("error").to_string();
        let message = doc.get("message").and_then(Value::as_str).unwrap_or("").to_string();
        let s = |k: &str| doc.get(k).and_then(Value::as_str).unwrap_or("").to_string();
        match kind.as_str() {
            "inconsistent" => {
                let conflict = doc.get("conflict").and_then(Value::as_array).cloned().unwrap_or_default();
                return TcaError::Inconsistent { message, conflict };
            }
            "parse_error" => {
                let position = doc.get("position").and_then(Value::as_i64).unwrap_or(-1);
                return TcaError::ParseError { message, position };
            }
            "not_found" => return TcaError::NotFound(message),
            "blackboard" => return TcaError::Blackboard(message),
            "task_failed" => {
                let data = doc.get("data").cloned().unwrap_or(Value::Null);
                return TcaError::TaskFailed { reason: message, data };
            }
            _ => {}
        }
        let r = Remote { message, msg: s("msg"), module: s("module"), detail: doc };
        match kind.as_str() {
            "unknown_message" => TcaError::UnknownMessage(r),
            "no_handler" => TcaError::NoHandler(r),
            "bad_data" => TcaError::BadData(r),
            "bad_request" => TcaError::BadRequest(r),
            "handler_failed" => TcaError::HandlerFailed(r),
            "module_died" => TcaError::ModuleDied(r),
            "timeout" => TcaError::Timeout(r),
            "refused" => TcaError::Refused(r),
            "denied" => TcaError::Denied(r),
            _ => TcaError::Other { kind, remote: r },
        }
    }

    /// Parse the payload of a zenoh error reply. A JSON object with `kind` is a tca
    /// error; zenoh's own bare text (`Timeout`) becomes kind `timeout`.
    pub fn from_error_reply(raw: &[u8]) -> Self {
        if let Ok(doc @ Value::Object(_)) = serde_json::from_slice::<Value>(raw) {
            if doc.get("kind").is_some() {
                return TcaError::from_payload(doc);
            }
        }
        let text = String::from_utf8_lossy(raw).to_string();
        let kind = if text.trim().eq_ignore_ascii_case("timeout") { "timeout" } else { "error" };
        TcaError::from_payload(json!({"kind": kind, "message": text}))
    }

    /// The JSON error payload a handler replies with (`reply_err`, §7): message
    /// errors keep their kind, `TaskFailed` is `{"kind": "task_failed", "message":
    /// reason, "data": data}` (§13), anything else is `handler_failed`.
    pub fn to_payload(&self, module: &str) -> Vec<u8> {
        if let TcaError::TaskFailed { reason, data } = self {
            let p = json!({"kind": "task_failed", "message": reason, "data": data, "module": module});
            return serde_json::to_vec(&p).unwrap_or_default();
        }
        let kind = if self.is_message_error() { self.kind() } else { "handler_failed" };
        let text = if self.is_message_error() {
            self.message()
        } else {
            format!("{}: {}", self.kind(), self.message())
        };
        let mut m = Map::new();
        m.insert("kind".into(), Value::String(kind.into()));
        m.insert("message".into(), Value::String(text));
        m.insert("module".into(), Value::String(module.into()));
        serde_json::to_vec(&Value::Object(m)).unwrap_or_default()
    }

    /// Add the message name to a remote error that lacks one.
    pub(crate) fn with_msg(mut self, name: &str) -> Self {
        match &mut self {
            TcaError::UnknownMessage(r)
            | TcaError::NoHandler(r)
            | TcaError::BadData(r)
            | TcaError::BadRequest(r)
            | TcaError::HandlerFailed(r)
            | TcaError::ModuleDied(r)
            | TcaError::Timeout(r)
            | TcaError::Refused(r)
            | TcaError::Denied(r)
            | TcaError::Other { remote: r, .. } => {
                if r.msg.is_empty() {
                    r.msg = name.to_string();
                }
            }
            _ => {}
        }
        self
    }
}

impl fmt::Display for TcaError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TcaError::Inconsistent { message, conflict } => {
                write!(f, "inconsistent: {} (conflict: {})", message, Value::Array(conflict.clone()))
            }
            TcaError::ParseError { message, position } => write!(f, "parse_error: {} (position {})", message, position),
            other => write!(f, "{}: {}", other.kind(), other.message()),
        }
    }
}

impl std::error::Error for TcaError {}

impl From<FormatError> for TcaError {
    fn from(e: FormatError) -> Self {
        TcaError::Format(e)
    }
}

impl From<DataError> for TcaError {
    fn from(e: DataError) -> Self {
        TcaError::Data(e)
    }
}

impl From<zenoh::Error> for TcaError {
    fn from(e: zenoh::Error) -> Self {
        TcaError::Zenoh(e.to_string())
    }
}

/// A handler fails with a plain text: `Err("battery empty".into())`.
impl From<String> for TcaError {
    fn from(s: String) -> Self {
        TcaError::handler_failed(s)
    }
}

impl From<&str> for TcaError {
    fn from(s: &str) -> Self {
        TcaError::handler_failed(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_round_trip() {
        let e = TcaError::from_error_reply(br#"{"kind": "module_died", "message": "gone", "msg": "slow", "module": "m"}"#);
        assert_eq!(e.kind(), "module_died");
        match &e {
            TcaError::ModuleDied(r) => {
                assert_eq!(r.msg, "slow");
                assert_eq!(r.module, "m");
            }
            _ => panic!("{e:?}"),
        }
        assert_eq!(TcaError::from_error_reply(b"Timeout").kind(), "timeout");
        let d = TcaError::from_error_reply(br#"{"kind": "denied", "message": "may not write", "module": "battery"}"#);
        assert!(matches!(&d, TcaError::Denied(r) if r.module == "battery"), "{d:?}");
        assert_eq!((d.kind(), d.message().as_str()), ("denied", "may not write"));
        let e = TcaError::from_error_reply(br#"{"kind": "inconsistent", "message": "no", "conflict": [{"type": "fact"}]}"#);
        assert_eq!(e.conflict().len(), 1);
        let p: Value = serde_json::from_slice(&TcaError::from("boom").to_payload("m")).unwrap();
        assert_eq!(p["kind"], "handler_failed");
        assert_eq!(p["message"], "boom");
        let p: Value = serde_json::from_slice(&e.to_payload("m")).unwrap();
        assert_eq!(p["kind"], "handler_failed");
        let t = TcaError::task_failed("blocked", json!({"segment": "s1"}));
        let p: Value = serde_json::from_slice(&t.to_payload("m")).unwrap();
        assert_eq!(p, json!({"kind": "task_failed", "message": "blocked", "data": {"segment": "s1"}, "module": "m"}));
        let back = TcaError::from_payload(p);
        assert_eq!(back, t);
        assert_eq!(back.kind(), "task_failed");
        assert_eq!(back.data()["segment"], "s1");
    }
}
