//! The protocol sections of modules/vectors/vectors.json: message headers (PROTOCOL.md
//! §3) and error payloads (§7), as tests/test_protocol_vectors.py runs them in Python.

use std::path::PathBuf;

use serde_json::Value;
use tca::protocol::Header;
use tca::TcaError;

fn load() -> Value {
    let dir = std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string());
    let path = PathBuf::from(dir).join("../vectors/vectors.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).expect("vectors.json is JSON")
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
}

fn entries<'a>(doc: &'a Value, section: &str) -> &'a Vec<Value> {
    doc[section].as_array().unwrap_or_else(|| panic!("vectors.json has no {section} section"))
}

#[test]
fn headers_decode_and_encode() {
    let doc = load();
    let vecs = entries(&doc, "headers");
    assert!(vecs.len() >= 6);
    for v in vecs {
        let name = v["name"].as_str().unwrap();
        let raw = unhex(v["hex"].as_str().unwrap());
        let f = &v["fields"];
        let h = Header::unpack(&raw).unwrap_or_else(|e| panic!("header {name}: {e}"));
        assert_eq!(h.version as u64, f["version"].as_u64().unwrap(), "{name}: version");
        assert_eq!(h.class as u64, f["class"].as_u64().unwrap(), "{name}: class");
        assert_eq!(h.flags as u64, f["flags"].as_u64().unwrap(), "{name}: flags");
        assert_eq!(h.id, f["id"].as_u64().unwrap(), "{name}: id");
        assert_eq!(h.parent, f["parent"].as_u64().unwrap(), "{name}: parent");
        assert_eq!(h.timeout_ms as u64, f["timeout_ms"].as_u64().unwrap(), "{name}: timeout_ms");
        assert_eq!(h.sender, f["sender"].as_str().unwrap(), "{name}: sender");
        assert_eq!(h.name, f["name"].as_str().unwrap(), "{name}: name");
        let ext = h.ext.clone().unwrap_or(Value::Null);
        assert_eq!(ext, f["ext"], "{name}: ext");
        let packed = h.pack();
        if f["ext"].is_null() {
            assert_eq!(packed, raw, "{name}: pack");
        } else {
            // the extension's JSON text may differ in spacing: compare what it decodes to
            assert_eq!(Header::unpack(&packed).unwrap(), h, "{name}: pack round trip");
        }
    }
}

#[test]
fn invalid_headers_are_refused() {
    let doc = load();
    for v in entries(&doc, "invalid_headers") {
        let name = v["name"].as_str().unwrap();
        let raw = unhex(v["hex"].as_str().unwrap());
        assert!(Header::unpack(&raw).is_err(), "invalid header {name} decoded");
    }
}

#[test]
fn error_payloads_parse() {
    let doc = load();
    for v in entries(&doc, "errors") {
        let name = v["name"].as_str().unwrap();
        let raw = unhex(v["payload_hex"].as_str().unwrap());
        let e = TcaError::from_error_reply(&raw);
        assert_eq!(e.kind(), v["kind"].as_str().unwrap(), "error {name}: kind");
        assert_eq!(e.message(), v["message"].as_str().unwrap(), "error {name}: message");
        for (k, want) in v["context"].as_object().unwrap() {
            match k.as_str() {
                "conflict" => assert_eq!(&Value::Array(e.conflict().to_vec()), want, "error {name}: conflict"),
                "data" => assert_eq!(e.data(), want, "error {name}: data"),
                "position" => match &e {
                    TcaError::ParseError { position, .. } => assert_eq!(*position, want.as_i64().unwrap()),
                    other => panic!("error {name}: {other:?} is not a parse error"),
                },
                "msg" | "module" => {
                    let (TcaError::HandlerFailed(r) | TcaError::NoHandler(r)) = &e else {
                        panic!("error {name}: {e:?} carries no msg/module")
                    };
                    let got = if k == "msg" { &r.msg } else { &r.module };
                    assert_eq!(got, want.as_str().unwrap(), "error {name}: {k}");
                }
                other => panic!("error {name}: no check for context key {other}"),
            }
        }
    }
}

#[test]
fn handler_kinds_are_message_errors() {
    let doc = load();
    for k in entries(&doc, "handler_kinds") {
        let kind = k.as_str().unwrap();
        let e = TcaError::from_payload(serde_json::json!({"kind": kind, "message": "m"}));
        assert!(e.is_message_error() || kind == "task_failed", "{kind}: a handler passes it on");
        assert_eq!(e.kind(), kind);
    }
    for k in entries(&doc, "not_handler_kinds") {
        let kind = k.as_str().unwrap();
        let e = TcaError::from_payload(serde_json::json!({"kind": kind, "message": "m"}));
        assert!(!e.is_message_error(), "{kind}: not a kind a handler sends on");
    }
}
