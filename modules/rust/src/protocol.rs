//! The wire contract in code (PROTOCOL.md): key expressions, the binary message
//! header, message classes and the zenoh client configuration.

use std::fmt;

use crate::error::{Result, TcaError};

pub const PROTOCOL_VERSION: u8 = 2;
pub const DEFAULT_CENTRAL: &str = "tcp/127.0.0.1:7447";
/// Header flag bit 0: ask central to keep the body in the message log.
pub const FLAG_LOG_DATA: u16 = 0x0001;
/// Header flag bit 1: a JSON extension (u32 length + JSON object) follows the name (§3).
pub const FLAG_EXT: u16 = 0x0002;
/// Goal/command flag: plan the whole subtree before any of its commands run.
pub const FLAG_PLAN_FIRST: u16 = 0x0010;
/// Goal/command flag: expand only after the previous siblings are achieved.
pub const FLAG_DELAY_PLANNING: u16 = 0x0020;
/// Goal/command flag (on a parent): its children are planned one after another.
pub const FLAG_SEQUENTIAL_PLANNING: u16 = 0x0040;
/// Goal/command flag (on a parent): its children achieve in parallel, not in sequence.
pub const FLAG_PARALLEL: u16 = 0x0080;
/// Size of the fixed part of a header (before the sender and name).
pub const FIXED_HEADER: usize = 24;

/// Message classes and their one-byte codes (§4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Class {
    Query = 1,
    Inform = 2,
    Broadcast = 3,
    Goal = 4,
    Command = 5,
    Monitor = 6,
    Failure = 7,
    Decision = 8,
}

impl Class {
    pub const ALL: [Class; 8] = [
        Class::Query,
        Class::Inform,
        Class::Broadcast,
        Class::Goal,
        Class::Command,
        Class::Monitor,
        Class::Failure,
        Class::Decision,
    ];

    pub fn code(self) -> u8 {
        self as u8
    }

    pub fn from_code(c: u8) -> Option<Class> {
        Class::ALL.iter().copied().find(|k| k.code() == c)
    }

    pub fn name(self) -> &'static str {
        match self {
            Class::Query => "query",
            Class::Inform => "inform",
            Class::Broadcast => "broadcast",
            Class::Goal => "goal",
            Class::Command => "command",
            Class::Monitor => "monitor",
            Class::Failure => "failure",
            Class::Decision => "decision",
        }
    }

    pub fn from_name(s: &str) -> Option<Class> {
        Class::ALL.iter().copied().find(|k| k.name() == s)
    }
}

impl fmt::Display for Class {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The header that travels as the zenoh attachment of every message (§3).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    pub version: u8,
    /// The class code (see [`Class`]).
    pub class: u8,
    pub flags: u16,
    pub id: u64,
    pub parent: u64,
    pub timeout_ms: u32,
    pub sender: String,
    pub name: String,
    /// The JSON extension (flag `0x2`), e.g. `{"label", "constraints"}` of a goal.
    /// `pack` sets or clears `FLAG_EXT` according to it.
    pub ext: Option<serde_json::Value>,
}

impl Header {
    /// The header bytes: 24 fixed bytes, then sender and name, each a u8 length + UTF-8.
    pub fn pack(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(FIXED_HEADER + 2 + self.sender.len() + self.name.len());
        let flags = if self.ext.is_some() { self.flags | FLAG_EXT } else { self.flags & !FLAG_EXT };
        pack_fixed_into(&mut out, self.class, self.id, self.parent, self.timeout_ms, flags);
        out.extend_from_slice(&header_tail(&self.sender, &self.name));
        if let Some(ext) = &self.ext {
            out.extend_from_slice(&pack_ext(ext));
        }
        out
    }

    /// Decode header bytes; an error saying why if they are malformed (anything but
    /// exactly `26 + S + N` bytes, or, with flag `0x2`, `26 + S + N + 4 + E` bytes whose
    /// last `E` are a JSON object; or another protocol version).
    pub fn unpack(buf: &[u8]) -> std::result::Result<Header, String> {
        if buf.len() < FIXED_HEADER + 2 {
            return Err(format!("header too short ({} bytes, need at least {})", buf.len(), FIXED_HEADER + 2));
        }
        let version = buf[0];
        if version != PROTOCOL_VERSION {
            return Err(format!("protocol version {} not supported (this module speaks {})", version, PROTOCOL_VERSION));
        }
        let class = buf[1];
        let flags = u16::from_le_bytes([buf[2], buf[3]]);
        let id = u64::from_le_bytes(buf[4..12].try_into().unwrap());
        let parent = u64::from_le_bytes(buf[12..20].try_into().unwrap());
        let timeout_ms = u32::from_le_bytes(buf[20..24].try_into().unwrap());
        let s = buf[24] as usize;
        if 25 + s >= buf.len() {
            return Err("header truncated in the sender name".into());
        }
        let n = buf[25 + s] as usize;
        let end = 26 + s + n;
        let ext = if flags & FLAG_EXT != 0 {
            if end + 4 > buf.len() {
                return Err("header flag 0x2 is set but the extension length is missing".into());
            }
            let e = u32::from_le_bytes(buf[end..end + 4].try_into().unwrap()) as usize;
            if end + 4 + e != buf.len() {
                return Err("header length fields do not match its size".into());
            }
            match serde_json::from_slice::<serde_json::Value>(&buf[end + 4..]) {
                Ok(v @ serde_json::Value::Object(_)) => Some(v),
                Ok(_) => return Err("the header extension is not a JSON object".into()),
                Err(e) => return Err(format!("the header extension is not JSON: {e}")),
            }
        } else {
            if end != buf.len() {
                return Err("header length fields do not match its size".into());
            }
            None
        };
        let sender = std::str::from_utf8(&buf[25..25 + s]).map_err(|e| format!("sender name is not UTF-8: {e}"))?;
        let name = std::str::from_utf8(&buf[26 + s..end]).map_err(|e| format!("message name is not UTF-8: {e}"))?;
        Ok(Header { version, class, flags, id, parent, timeout_ms, sender: sender.into(), name: name.into(), ext })
    }
}

/// Append the 24 fixed bytes of a header to `out`.
pub fn pack_fixed_into(out: &mut Vec<u8>, class: u8, id: u64, parent: u64, timeout_ms: u32, flags: u16) {
    out.push(PROTOCOL_VERSION);
    out.push(class);
    out.extend_from_slice(&flags.to_le_bytes());
    out.extend_from_slice(&id.to_le_bytes());
    out.extend_from_slice(&parent.to_le_bytes());
    out.extend_from_slice(&timeout_ms.to_le_bytes());
}

/// The JSON extension that follows a header with `FLAG_EXT`: u32 length + JSON bytes.
pub fn pack_ext(doc: &serde_json::Value) -> Vec<u8> {
    let raw = serde_json::to_vec(doc).unwrap_or_default();
    let mut out = Vec::with_capacity(4 + raw.len());
    out.extend_from_slice(&(raw.len() as u32).to_le_bytes());
    out.extend_from_slice(&raw);
    out
}

/// The variable part of a header (sender, name), constant per (module, message).
/// Names longer than 255 bytes cannot be carried; [`check_name`] refuses them.
pub fn header_tail(sender: &str, name: &str) -> Vec<u8> {
    let (s, n) = (sender.as_bytes(), name.as_bytes());
    let mut out = Vec::with_capacity(2 + s.len() + n.len());
    out.push(s.len().min(255) as u8);
    out.extend_from_slice(&s[..s.len().min(255)]);
    out.push(n.len().min(255) as u8);
    out.extend_from_slice(&n[..n.len().min(255)]);
    out
}

/// Check a module or message name: `[A-Za-z_][A-Za-z0-9_.-]{0,127}` (§1).
pub fn check_name(what: &str, name: &str) -> Result<()> {
    let mut cs = name.chars();
    let ok = match cs.next() {
        Some(c) if c.is_ascii_alphabetic() || c == '_' => {
            name.len() <= 128 && cs.all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-'))
        }
        _ => false,
    };
    if ok {
        Ok(())
    } else {
        Err(TcaError::Refused(crate::error::Remote::new(format!(
            "invalid {} name {:?}: names are [A-Za-z_][A-Za-z0-9_.-]{{0,127}}",
            what, name
        ))))
    }
}

// -- key expressions ---------------------------------------------------------------
//
// Everything a module sends as itself goes under `tca/central/by/<module>/` (§2): central
// takes the acting module from that key chunk, and a secured central's zenoh ACL lets a
// login use only the chunks of the names it may run as.

/// The prefix under which module `module` talks to central as itself:
/// `tca/central/by/<module>`.
pub fn key_by(module: &str) -> String {
    format!("tca/central/by/{module}")
}

/// Where module `sender` sends message `name` to central:
/// `tca/central/by/<sender>/msg/<name>`.
pub fn key_msg(sender: &str, name: &str) -> String {
    format!("tca/central/by/{sender}/msg/{name}")
}

/// The queryable a module declares to receive the messages central routes to it.
pub fn key_handle(module: &str) -> String {
    format!("tca/handle/{module}")
}

/// A module's liveliness token.
pub fn key_alive(module: &str, instance: &str) -> String {
    format!("tca/alive/{module}/{instance}")
}

/// Central's liveliness token; a new `epoch` each time central starts (§8), so modules
/// see it restart and register again. `key_central_alive("*")` is what they watch.
pub fn key_central_alive(epoch: &str) -> String {
    format!("tca/central/alive/{epoch}")
}

/// Central's control operations as `module`: `challenge`, `register`, `unregister`, and
/// the read-only ones (`describe`, `modules`, `ping`): `tca/central/by/<module>/ctl/<op>`.
pub fn key_ctl(module: &str, op: &str) -> String {
    format!("tca/central/by/{module}/ctl/{op}")
}

/// Central's anonymous, read-only control operations (`ping`, `describe`, `modules`):
/// `tca/central/ctl/<op>`.
pub fn key_central_ctl(op: &str) -> String {
    format!("tca/central/ctl/{op}")
}

/// Central's blackboard operations as `module`: `tca/central/by/<module>/bb/<op>`.
pub fn key_bb(module: &str, op: &str) -> String {
    format!("tca/central/by/{module}/bb/{op}")
}

/// Central's task-layer operations as `module` (`wait`, `tree`, `suspend`, `fail`, ...;
/// §13): `tca/central/by/<module>/task/<op>`.
pub fn key_task(module: &str, op: &str) -> String {
    format!("tca/central/by/{module}/task/{op}")
}

/// Where central tells a module's running goal/command handlers to suspend, resume or stop.
pub fn key_control(module: &str) -> String {
    format!("tca/control/{module}")
}

/// Where central publishes a change of blackboard key `a.b.c`: `tca/bb/change/a/b/c`;
/// also turns a pattern (`hero.cup.*`, `rover.**`) into the key expression to watch.
pub fn key_change(key: &str) -> String {
    format!("tca/bb/change/{}", key.replace('.', "/"))
}

// -- configuration -------------------------------------------------------------------

/// `connect`, else `$TCA_CENTRAL`, else `tcp/127.0.0.1:7447`.
pub fn central_address(connect: Option<&str>) -> String {
    if let Some(c) = connect {
        if !c.is_empty() {
            return c.to_string();
        }
    }
    match std::env::var("TCA_CENTRAL") {
        Ok(v) if !v.is_empty() => v,
        _ => DEFAULT_CENTRAL.to_string(),
    }
}

/// `tls_ca`, else `$TCA_TLS_CA`: the root CA (a PEM file) a module trusts for central's
/// certificate on a `tls/` endpoint (§14). `None` when neither is set.
pub fn tls_ca_file(tls_ca: Option<&str>) -> Option<String> {
    if let Some(c) = tls_ca.filter(|c| !c.is_empty()) {
        return Some(c.to_string());
    }
    std::env::var("TCA_TLS_CA").ok().filter(|v| !v.is_empty())
}

/// True for a TLS endpoint (`tls/<host>:<port>`).
pub fn is_tls(address: &str) -> bool {
    address.trim().get(..4).is_some_and(|p| p.eq_ignore_ascii_case("tls/"))
}

/// A module's session config: a zenoh client of central's router, multicast scouting off.
pub fn client_config(address: &str) -> Result<zenoh::Config> {
    client_config_with(address, None, None, None)
}

/// [`client_config`] with credentials and TLS: with a `password`, the session logs in
/// with zenoh user/password authentication (`transport/auth/usrpwd/user` and
/// `.../password`), which a central with an access policy needs (§14); no password: no
/// login. On a `tls/` endpoint, `tls_ca` (a PEM file) becomes the root CA the session
/// checks central's certificate against (`transport/link/tls/root_ca_certificate`); the
/// certificate's name must match the host. Resolve `$TCA_TLS_CA` with [`tls_ca_file`];
/// [`crate::Module::connect`] refuses a `tls/` endpoint without a readable CA file.
pub fn client_config_with(
    address: &str,
    user: Option<&str>,
    password: Option<&str>,
    tls_ca: Option<&str>,
) -> Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v).map_err(|e| TcaError::Zenoh(format!("config {k}: {e}")))
    };
    set(&mut c, "mode", "\"client\"".into())?;
    set(&mut c, "connect/endpoints", serde_json::to_string(&[address]).unwrap())?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    if let Some(pw) = password.filter(|p| !p.is_empty()) {
        set(&mut c, "transport/auth/usrpwd/user", serde_json::to_string(user.unwrap_or("")).unwrap())?;
        set(&mut c, "transport/auth/usrpwd/password", serde_json::to_string(pw).unwrap())?;
    }
    if let (true, Some(ca)) = (is_tls(address), tls_ca.filter(|c| !c.is_empty())) {
        set(&mut c, "transport/link/tls/root_ca_certificate", serde_json::to_string(ca).unwrap())?;
    }
    Ok(c)
}

/// The low-latency layout of zenoh's threads for a module's process (zenoh's
/// `$ZENOH_RUNTIME` syntax), used when `$TCA_LOW_LATENCY=1`: receiving, timers and
/// accepting on one worker, transmitting on a thread of its own. zenoh's default pools
/// hand each message between several threads, and on a VM that halts idle vCPUs every
/// hand-off is a wake-up through the host (measured with `tca bench peers`: a routed
/// query's p99 roughly halves). Not the default: every zenoh session of the process then
/// receives on that one thread, so a callback that blocks on zenoh's thread stalls every
/// other session of the process. The same layout as the Python SDK's
/// `modules.protocol.MODULE_RUNTIME`.
pub const MODULE_RUNTIME: &str = "(rx: (handover: app), net: (handover: app), acc: (handover: app), \
                                  app: (worker_threads: 1), tx: (worker_threads: 1))";

/// True when `$TCA_LOW_LATENCY` asks for [`MODULE_RUNTIME`] (1, true, yes, on).
pub fn low_latency() -> bool {
    std::env::var("TCA_LOW_LATENCY")
        .map(|v| matches!(v.trim().to_ascii_lowercase().as_str(), "1" | "true" | "yes" | "on"))
        .unwrap_or(false)
}

/// `zenoh::open(config)`; with `$TCA_LOW_LATENCY=1` (and no `$ZENOH_RUNTIME` of the
/// user's), on [`MODULE_RUNTIME`]. zenoh reads `$ZENOH_RUNTIME` when its runtimes start,
/// at the process's first session, so the variable is set only for that moment. Setting
/// the environment races with other threads reading it; it happens before the session's
/// threads exist, when the process opens its first session.
pub fn open_client(config: zenoh::Config) -> zenoh::Result<zenoh::Session> {
    use zenoh::Wait;
    const VAR: &str = "ZENOH_RUNTIME";
    let ours = low_latency() && std::env::var_os(VAR).is_none_or(|v| v.is_empty());
    if ours {
        std::env::set_var(VAR, MODULE_RUNTIME);
    }
    let s = zenoh::open(config).wait();
    if ours {
        std::env::remove_var(VAR);
    }
    s
}

/// The `auth` field of a register request to a secured central (§14): HMAC-SHA256 of
/// `"<module>/<instance>/<nonce>/<epoch>"` keyed with the user's password, as lowercase
/// hex. `nonce` and `epoch` come from central's `challenge` reply, so a proof is good once.
pub fn register_proof(password: &str, module: &str, instance: &str, nonce: &str, epoch: &str) -> String {
    use hmac::{Hmac, Mac};
    let mut mac = <Hmac<sha2::Sha256> as Mac>::new_from_slice(password.as_bytes()).expect("HMAC takes any key length");
    for (i, part) in [module, instance, nonce, epoch].iter().enumerate() {
        if i > 0 {
            mac.update(b"/");
        }
        mac.update(part.as_bytes());
    }
    mac.finalize().into_bytes().iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_round_trip() {
        let h = Header {
            version: 2,
            class: 1,
            flags: 1,
            id: 0x0102030405060708,
            parent: 9,
            timeout_ms: 2500,
            sender: "ranger".into(),
            name: "range".into(),
            ext: None,
        };
        let b = h.pack();
        assert_eq!(b.len(), 26 + 6 + 5);
        assert_eq!(&b[..4], &[2, 1, 1, 0]);
        assert_eq!(&b[4..12], &[8, 7, 6, 5, 4, 3, 2, 1]);
        assert_eq!(&b[20..24], &2500u32.to_le_bytes());
        assert_eq!(b[24], 6);
        assert_eq!(Header::unpack(&b).unwrap(), h);
        let mut longer = b.clone();
        longer.push(0);
        assert!(Header::unpack(&longer).is_err());
        assert!(Header::unpack(&b[..b.len() - 1]).is_err());
        let mut v1 = b.clone();
        v1[0] = 1; // protocol 1 is no longer spoken
        let e = Header::unpack(&v1).unwrap_err();
        assert!(e.contains("version 1 not supported") && e.contains("speaks 2"), "{e}");
        // with the JSON extension (flag 0x2)
        let g = Header {
            class: Class::Goal.code(),
            flags: FLAG_PLAN_FIRST,
            ext: Some(serde_json::json!({"label": "g1", "constraints": ["end(g1.achievement) <= start(g2.achievement)"]})),
            ..h.clone()
        };
        let b = g.pack();
        let ext_len = serde_json::to_vec(g.ext.as_ref().unwrap()).unwrap().len();
        assert_eq!(b.len(), 26 + 6 + 5 + 4 + ext_len);
        assert_eq!(u16::from_le_bytes([b[2], b[3]]), FLAG_PLAN_FIRST | FLAG_EXT);
        let back = Header::unpack(&b).unwrap();
        assert_eq!(back.ext, g.ext);
        assert_eq!(back.flags, FLAG_PLAN_FIRST | FLAG_EXT);
        assert!(Header::unpack(&b[..b.len() - 1]).is_err());
        let mut extra = b.clone();
        extra.push(b' ');
        assert!(Header::unpack(&extra).is_err());
        // flag 0x2 without an extension is refused
        let mut bad = h.pack();
        bad[2] |= 0x2;
        assert!(Header::unpack(&bad).is_err());
    }

    #[test]
    fn names() {
        assert!(check_name("module", "battery").is_ok());
        assert!(check_name("message", "battery.level-2_x").is_ok());
        assert!(check_name("message", "a/b").is_err());
        assert!(check_name("message", "1abc").is_err());
        assert!(check_name("message", &"a".repeat(129)).is_err());
        assert_eq!(key_change("hero.cup.1"), "tca/bb/change/hero/cup/1");
        assert_eq!(key_central_alive("*"), "tca/central/alive/*");
    }

    #[test]
    fn keys_of_version_2() {
        assert_eq!(PROTOCOL_VERSION, 2);
        assert_eq!(key_by("ranger"), "tca/central/by/ranger");
        assert_eq!(key_msg("ranger", "range"), "tca/central/by/ranger/msg/range");
        assert_eq!(key_ctl("ranger", "challenge"), "tca/central/by/ranger/ctl/challenge");
        assert_eq!(key_ctl("ranger", "register"), "tca/central/by/ranger/ctl/register");
        assert_eq!(key_central_ctl("ping"), "tca/central/ctl/ping");
        assert_eq!(key_bb("ranger", "set"), "tca/central/by/ranger/bb/set");
        assert_eq!(key_task("ranger", "wait"), "tca/central/by/ranger/task/wait");
        assert_eq!(key_handle("ranger"), "tca/handle/ranger");
        assert_eq!(key_alive("ranger", "3fa2c1d09b7e"), "tca/alive/ranger/3fa2c1d09b7e");
        assert_eq!(key_control("ranger"), "tca/control/ranger");
    }

    #[test]
    fn register_proof_is_hmac_sha256_hex() {
        // Python: hmac.new(b"s3cret", b"battery/3fa2c1d09b7e/00112233445566778899aabbccddeeff/5f3c9a1b2d4e",
        //                  hashlib.sha256).hexdigest()  (modules/protocol.py register_proof)
        assert_eq!(
            register_proof("s3cret", "battery", "3fa2c1d09b7e", "00112233445566778899aabbccddeeff", "5f3c9a1b2d4e"),
            "69d759cee0c04828b36e0871a7ca95b957f17bffb3037890e9e95cb871ae8736"
        );
        // Python: hmac.new(b"", b"///", hashlib.sha256).hexdigest()
        assert_eq!(register_proof("", "", "", "", ""), "e15e05137bd1e6022f991ae02d542bebd123acebc5c0a45bde4b8f4b98fd85b5");
        // another nonce or epoch: another proof (a recorded one cannot be replayed)
        let p = register_proof("s3cret", "battery", "3fa2c1d09b7e", "00112233445566778899aabbccddeeff", "e2");
        assert_ne!(p, "69d759cee0c04828b36e0871a7ca95b957f17bffb3037890e9e95cb871ae8736");
    }

    #[test]
    fn credentials_go_into_the_client_config() {
        let c = client_config_with("tcp/127.0.0.1:7447", Some("battery"), Some("pw"), None).unwrap();
        assert_eq!(c.get_json("transport/auth/usrpwd/user").unwrap(), "\"battery\"");
        assert_eq!(c.get_json("transport/auth/usrpwd/password").unwrap(), "\"pw\"");
        for (user, pw) in [(Some("battery"), None), (Some("battery"), Some(""))] {
            let open = client_config_with("tcp/127.0.0.1:7447", user, pw, None).unwrap();
            assert_eq!(open.get_json("transport/auth/usrpwd/user").unwrap(), "null");
        }
    }

    #[test]
    fn a_tls_endpoint_gets_the_root_ca() {
        let c = client_config_with("tls/localhost:7447", None, None, Some("/etc/tca/ca.pem")).unwrap();
        assert_eq!(c.get_json("transport/link/tls/root_ca_certificate").unwrap(), "\"/etc/tca/ca.pem\"");
        assert_eq!(c.get_json("connect/endpoints").unwrap(), "[\"tls/localhost:7447\"]");
        // a tcp/ endpoint ignores the CA; a tls/ one without a CA leaves zenoh's default
        let c = client_config_with("tcp/127.0.0.1:7447", None, None, Some("/etc/tca/ca.pem")).unwrap();
        assert_eq!(c.get_json("transport/link/tls/root_ca_certificate").unwrap(), "null");
        let c = client_config_with("tls/localhost:7447", None, None, None).unwrap();
        assert_eq!(c.get_json("transport/link/tls/root_ca_certificate").unwrap(), "null");
        assert!(is_tls("tls/localhost:7447") && is_tls(" TLS/localhost:7447") && !is_tls("tcp/127.0.0.1:7447"));
        assert!(!is_tls("tls") && !is_tls(""));
        assert_eq!(tls_ca_file(Some("ca.pem")).as_deref(), Some("ca.pem"));
    }
}
