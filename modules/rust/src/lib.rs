//! tca — native Rust module SDK for the Task Control Architecture.
//!
//! Written from `modules/PROTOCOL.md` (the wire contract) and
//! `modules/vectors/README.md` (the format language and byte stream):
//!
//! * [`format`]: the format language parser and codec over `serde_json::Value`, with typed
//!   arrays of numbers ([`Format::decode_typed`], [`Format::encode_typed`], [`NumArray`]) and
//!   [`Format::validate`], the check of a byte stream that builds nothing;
//! * [`Module`]: connect to central, register, handle and send queries, informs and
//!   broadcasts; log in to a secured central ([`ModuleBuilder::user`] /
//!   [`ModuleBuilder::password`], or `$TCA_USER` / `$TCA_PASSWORD`, PROTOCOL.md §14) and
//!   prove the password on central's challenge at every registration; connect over TLS
//!   (`tls/<host>:<port>` with [`ModuleBuilder::tls_ca`] or `$TCA_TLS_CA`); register again
//!   by itself when central restarts ([`Module::reconnects`], §8); `connect()` waits for
//!   central with backoff (bounded by [`ModuleBuilder::retry_for`] or `$TCA_CONNECT_TIMEOUT`);
//!   run a callback at a fixed rate ([`Module::every`], a [`Timer`]);
//! * [`Blackboard`]: the blackboard client (`module.bb()`);
//! * [`task`]: the task layer — goal and command handlers ([`Module::handle_goal`],
//!   [`Module::handle_command`]), [`Module::expand_goal`], [`Module::execute_command`],
//!   [`Module::wait`], [`Module::tree`], suspend / resume / kill, [`Module::fail_node`];
//! * [`TcaError`]: every error, with the wire kinds of PROTOCOL.md §7;
//! * [`protocol`]: key expressions, the binary header, classes, zenoh config.
//!
//! It speaks protocol version 2 ([`protocol::PROTOCOL_VERSION`]): everything a module
//! sends as itself goes under `tca/central/by/<module>/` (`msg/<name>`, `ctl/<op>`,
//! `bb/<op>`, `task/<op>`); the anonymous `tca/central/ctl/{ping,describe,modules}` stay.

pub mod blackboard;
pub mod error;
pub mod format;
pub mod module;
pub mod protocol;
pub mod task;

pub use blackboard::{Blackboard, ConstraintOptions, Watch};
pub use error::{Remote, Result, TcaError};
pub use format::{DataError, Format, FormatError, NumArray, Nums, Registry, Typed};
pub use module::{
    install_signal_handlers, signalled, Context, HandlerSpec, Module, ModuleBuilder, NodeFlags, Pending, Timer,
};
pub use protocol::{Class, Header};
pub use task::{current_node, CommandOptions, GoalOptions, NodeRef};
pub use serde_json::{json, Value};
