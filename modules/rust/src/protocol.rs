//! The wire contract in code (PROTOCOL.md): key expressions, the binary message
//! header, message classes and the zenoh client configuration.

use std::fmt;

use crate::error::{Result, TcaError};

pub const PROTOCOL_VERSION: u8 = 1;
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

/// Where a module sends message `name` to central.
pub fn key_msg(name: &str) -> String {
    format!("tca/central/msg/{name}")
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

/// Central's control operations (register, describe, modules, ping, unregister).
pub fn key_ctl(op: &str) -> String {
    format!("tca/central/ctl/{op}")
}

/// Central's blackboard operations.
pub fn key_bb(op: &str) -> String {
    format!("tca/central/bb/{op}")
}

/// Central's task-layer operations (`wait`, `tree`, `suspend`, `fail`, ...; §13).
pub fn key_task(op: &str) -> String {
    format!("tca/central/task/{op}")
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

/// A module's session config: a zenoh client of central's router, multicast scouting off.
pub fn client_config(address: &str) -> Result<zenoh::Config> {
    client_config_with(address, None, None)
}

/// [`client_config`] with credentials: with a `password`, the session logs in with
/// zenoh user/password authentication (`transport/auth/usrpwd/user` and `.../password`),
/// which a central with an access policy needs (§14). No password: no login.
pub fn client_config_with(address: &str, user: Option<&str>, password: Option<&str>) -> Result<zenoh::Config> {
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
    Ok(c)
}

/// The `auth` field of a register request (§14): HMAC-SHA256 of `"<module>/<instance>"`
/// keyed with the user's password, as lowercase hex.
pub fn register_proof(password: &str, module: &str, instance: &str) -> String {
    use hmac::{Hmac, Mac};
    let mut mac = <Hmac<sha2::Sha256> as Mac>::new_from_slice(password.as_bytes()).expect("HMAC takes any key length");
    mac.update(module.as_bytes());
    mac.update(b"/");
    mac.update(instance.as_bytes());
    mac.finalize().into_bytes().iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_round_trip() {
        let h = Header {
            version: 1,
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
        assert_eq!(&b[..4], &[1, 1, 1, 0]);
        assert_eq!(&b[4..12], &[8, 7, 6, 5, 4, 3, 2, 1]);
        assert_eq!(&b[20..24], &2500u32.to_le_bytes());
        assert_eq!(b[24], 6);
        assert_eq!(Header::unpack(&b).unwrap(), h);
        let mut longer = b.clone();
        longer.push(0);
        assert!(Header::unpack(&longer).is_err());
        assert!(Header::unpack(&b[..b.len() - 1]).is_err());
        let mut v2 = b.clone();
        v2[0] = 2;
        assert!(Header::unpack(&v2).is_err());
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
    fn register_proof_is_hmac_sha256_hex() {
        // the same as router/access.py register_proof("s3cret", "battery", "3fa2c1d09b7e")
        assert_eq!(register_proof("s3cret", "battery", "3fa2c1d09b7e"), "d814bfc3805a696e7f052ea06d221e049b10b6c8031a60ae22f1cd206d6fa239");
        // Python: hmac.new(b"", b"/", sha256).hexdigest()
        assert_eq!(register_proof("", "", ""), "cdd0468f8971be28a58b677c1779d25767def10a1ea4224e82b162071d15d0a2");
    }

    #[test]
    fn credentials_go_into_the_client_config() {
        let c = client_config_with("tcp/127.0.0.1:7447", Some("battery"), Some("pw")).unwrap();
        assert_eq!(c.get_json("transport/auth/usrpwd/user").unwrap(), "\"battery\"");
        assert_eq!(c.get_json("transport/auth/usrpwd/password").unwrap(), "\"pw\"");
        for (user, pw) in [(Some("battery"), None), (Some("battery"), Some(""))] {
            let open = client_config_with("tcp/127.0.0.1:7447", user, pw).unwrap();
            assert_eq!(open.get_json("transport/auth/usrpwd/user").unwrap(), "null");
        }
    }
}
