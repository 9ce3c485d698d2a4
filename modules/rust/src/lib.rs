//! tca — native Rust module SDK for the Task Control Architecture.
//!
//! Written from `modules/PROTOCOL.md` (the wire contract) and
//! `modules/vectors/README.md` (the format language and byte stream):
//!
//! * [`format`]: the format language parser and codec over `serde_json::Value`;
//! * [`Module`]: connect to central, register, handle and send queries, informs and
//!   broadcasts;
//! * [`Blackboard`]: the blackboard client (`module.bb()`);
//! * [`TcaError`]: every error, with the wire kinds of PROTOCOL.md §7;
//! * [`protocol`]: key expressions, the binary header, classes, zenoh config.

pub mod blackboard;
pub mod error;
pub mod format;
pub mod module;
pub mod protocol;

pub use blackboard::{Blackboard, ConstraintOptions, Watch};
pub use error::{Remote, Result, TcaError};
pub use format::{DataError, Format, FormatError, Registry};
pub use module::{install_signal_handlers, signalled, Context, HandlerSpec, Module, ModuleBuilder, Pending};
pub use protocol::{Class, Header};
pub use serde_json::{json, Value};
