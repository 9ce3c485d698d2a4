//! Error codes and the caller's `tca_error` struct.

use std::os::raw::{c_char, c_int};

use tca::TcaError;

/// The error codes. TCA_OK is 0; every other code is an error. New codes are only ever
/// added at the end (values never change).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum tca_code {
    TCA_OK = 0,
    /// No answer within the deadline (`timeout`).
    TCA_E_TIMEOUT = 1,
    /// Blackboard: no such key or constraint (`not_found`).
    TCA_E_NOT_FOUND = 2,
    /// The handler module exited or was killed while the message was pending (`module_died`).
    TCA_E_MODULE_DIED = 3,
    /// Blackboard: the write would make the hard constraints unsatisfiable (`inconsistent`).
    TCA_E_INCONSISTENT = 4,
    /// Central refused a registration or control request (`refused`).
    TCA_E_REFUSED = 5,
    /// Central refused the data: it does not fit the message's format (`bad_data`).
    TCA_E_BAD_DATA = 6,
    /// Central cannot be reached, the link was lost mid-request, or not connected (`not_connected`).
    TCA_E_NOT_CONNECTED = 7,
    /// No module defined a message of that name (`unknown_message`).
    TCA_E_UNKNOWN_MESSAGE = 8,
    /// Defined, but no connected module handles it now (`no_handler`).
    TCA_E_NO_HANDLER = 9,
    /// A malformed header or JSON request (`bad_request`).
    TCA_E_BAD_REQUEST = 10,
    /// The handler failed, or its reply did not fit the reply format (`handler_failed`).
    TCA_E_HANDLER_FAILED = 11,
    /// The access policy forbids it (`denied`).
    TCA_E_DENIED = 12,
    /// Blackboard: a malformed expression (`parse_error`).
    TCA_E_PARSE_ERROR = 13,
    /// Blackboard: another refusal of the board (`blackboard`).
    TCA_E_BLACKBOARD = 14,
    /// A goal or command failed (`task_failed`); a goal/command handler returns it to fail its node.
    TCA_E_TASK_FAILED = 15,
    /// A format text is malformed or unresolvable (`format_error`).
    TCA_E_FORMAT = 16,
    /// A value or a byte stream does not fit its format (`data_error`).
    TCA_E_DATA = 17,
    /// zenoh itself failed (`zenoh`).
    TCA_E_ZENOH = 18,
    /// A NULL pointer, text that is not UTF-8, an unknown class, a wrong value type.
    TCA_E_INVALID_ARGUMENT = 19,
    /// An internal failure caught at the boundary (a bug: please report it).
    TCA_E_INTERNAL = 20,
    /// An error kind this library does not know (see `kind`).
    TCA_E_OTHER = 21,
}

use tca_code::*;

/// What went wrong. The caller allocates it (typically on the stack) and passes its
/// address; the library fills it on failure and sets `code` to TCA_OK on success.
/// All strings are NUL-terminated (truncated at a UTF-8 boundary if too long).
#[repr(C)]
pub struct tca_error {
    /// A tca_code (int, so that C code may store any value).
    pub code: c_int,
    /// The wire name of the kind: "module_died", "timeout", ... ("" when code is TCA_OK).
    pub kind: [c_char; 32],
    /// The message name involved ("" if none).
    pub msg: [c_char; 128],
    /// The module involved: the remote module when known, else this module ("" if none).
    pub module: [c_char; 128],
    /// The full sentence, naming the message and the module.
    pub message: [c_char; 768],
}

pub(crate) fn code_of_kind(kind: &str) -> tca_code {
    match kind {
        "timeout" => TCA_E_TIMEOUT,
        "not_found" => TCA_E_NOT_FOUND,
        "module_died" => TCA_E_MODULE_DIED,
        "inconsistent" => TCA_E_INCONSISTENT,
        "refused" => TCA_E_REFUSED,
        "bad_data" => TCA_E_BAD_DATA,
        "not_connected" => TCA_E_NOT_CONNECTED,
        "unknown_message" => TCA_E_UNKNOWN_MESSAGE,
        "no_handler" => TCA_E_NO_HANDLER,
        "bad_request" => TCA_E_BAD_REQUEST,
        "handler_failed" => TCA_E_HANDLER_FAILED,
        "denied" => TCA_E_DENIED,
        "parse_error" => TCA_E_PARSE_ERROR,
        "blackboard" => TCA_E_BLACKBOARD,
        "task_failed" => TCA_E_TASK_FAILED,
        "format_error" => TCA_E_FORMAT,
        "data_error" => TCA_E_DATA,
        "zenoh" => TCA_E_ZENOH,
        "invalid_argument" => TCA_E_INVALID_ARGUMENT,
        "internal" => TCA_E_INTERNAL,
        _ => TCA_E_OTHER,
    }
}

pub(crate) fn kind_of_code(code: c_int) -> &'static str {
    match code {
        0 => "ok",
        1 => "timeout",
        2 => "not_found",
        3 => "module_died",
        4 => "inconsistent",
        5 => "refused",
        6 => "bad_data",
        7 => "not_connected",
        8 => "unknown_message",
        9 => "no_handler",
        10 => "bad_request",
        11 => "handler_failed",
        12 => "denied",
        13 => "parse_error",
        14 => "blackboard",
        15 => "task_failed",
        16 => "format_error",
        17 => "data_error",
        18 => "zenoh",
        19 => "invalid_argument",
        20 => "internal",
        _ => "other",
    }
}

/// An error of this library before or beside the crate's own: the code, its texts.
#[derive(Debug, Clone)]
pub(crate) struct Fail {
    pub code: tca_code,
    pub kind: String,
    pub msg: String,
    pub module: String,
    pub message: String,
}

impl Fail {
    pub fn invalid(message: impl Into<String>) -> Fail {
        Fail {
            code: TCA_E_INVALID_ARGUMENT,
            kind: "invalid_argument".into(),
            msg: String::new(),
            module: String::new(),
            message: message.into(),
        }
    }

    pub fn internal(message: impl Into<String>) -> Fail {
        Fail { code: TCA_E_INTERNAL, kind: "internal".into(), msg: String::new(), module: String::new(), message: message.into() }
    }

    /// A crate error about message `msg` (may be "") sent or handled by module `own`.
    pub fn from_tca(e: &TcaError, msg: &str, own: &str) -> Fail {
        let (rmsg, rmod) = match e {
            TcaError::UnknownMessage(r)
            | TcaError::NoHandler(r)
            | TcaError::BadData(r)
            | TcaError::BadRequest(r)
            | TcaError::HandlerFailed(r)
            | TcaError::ModuleDied(r)
            | TcaError::Timeout(r)
            | TcaError::Refused(r)
            | TcaError::Denied(r)
            | TcaError::Other { remote: r, .. } => (r.msg.clone(), r.module.clone()),
            _ => (String::new(), String::new()),
        };
        let msg = if rmsg.is_empty() { msg.to_string() } else { rmsg };
        let module = if rmod.is_empty() { own.to_string() } else { rmod };
        let kind = e.kind().to_string();
        let mut message = format!("{kind}: {}", e.message());
        if let TcaError::Inconsistent { conflict, .. } = e {
            message.push_str(&format!(" (conflict: {})", serde_json::Value::Array(conflict.clone())));
        }
        if let TcaError::ParseError { position, .. } = e {
            message.push_str(&format!(" (position {position})"));
        }
        let mut about = Vec::new();
        if !msg.is_empty() {
            about.push(format!("message {msg:?}"));
        }
        if !module.is_empty() {
            about.push(format!("module {module:?}"));
        }
        if !about.is_empty() {
            message.push_str(&format!(" [{}]", about.join(", ")));
        }
        Fail { code: code_of_kind(&kind), kind, msg, module, message }
    }
}

fn copy_into(dst: &mut [c_char], s: &str) {
    let cap = dst.len().saturating_sub(1);
    let mut n = s.len().min(cap);
    while n > 0 && !s.is_char_boundary(n) {
        n -= 1;
    }
    // A NUL inside the text would cut it short: that is fine for a message.
    for (d, b) in dst.iter_mut().zip(s.as_bytes()[..n].iter()) {
        *d = *b as c_char;
    }
    if let Some(d) = dst.get_mut(n) {
        *d = 0;
    }
}

/// Fill the caller's error (if any) and return the code.
pub(crate) fn fill(err: *mut tca_error, f: &Fail) -> tca_code {
    if !err.is_null() {
        // SAFETY: the caller promises a writable tca_error (documented).
        let e = unsafe { &mut *err };
        e.code = f.code as c_int;
        copy_into(&mut e.kind, &f.kind);
        copy_into(&mut e.msg, &f.msg);
        copy_into(&mut e.module, &f.module);
        copy_into(&mut e.message, &f.message);
    }
    f.code
}

/// Mark the caller's error (if any) as success.
pub(crate) fn ok(err: *mut tca_error) -> tca_code {
    if !err.is_null() {
        let e = unsafe { &mut *err };
        e.code = 0;
        e.kind[0] = 0;
        e.msg[0] = 0;
        e.module[0] = 0;
        e.message[0] = 0;
    }
    TCA_OK
}

/// Read a tca_error a C callback filled: its code and message (bounded, lossy UTF-8).
pub(crate) fn read(err: &tca_error) -> (c_int, String) {
    let bytes: Vec<u8> = err.message.iter().take_while(|c| **c != 0).map(|c| *c as u8).collect();
    (err.code, String::from_utf8_lossy(&bytes).into_owned())
}

pub(crate) fn blank() -> tca_error {
    tca_error { code: 0, kind: [0; 32], msg: [0; 128], module: [0; 128], message: [0; 768] }
}
