//! The cross-language contract: every vector of modules/vectors/vectors.json.

use std::path::PathBuf;

use serde_json::Value;
use tca::format::Registry;

fn load() -> Value {
    // The crate's directory as cargo gives it when the test runs, not as it was at
    // compile time: one target dir serves several checkouts (tools/rust.py).
    let dir = std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string());
    let path = PathBuf::from(dir).join("../vectors/vectors.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).expect("vectors.json is JSON")
}

fn registry(doc: &Value) -> Registry {
    let mut reg = Registry::new();
    for (name, text) in doc["formats"].as_object().expect("formats") {
        reg.define(name, text.as_str().unwrap()).unwrap_or_else(|e| panic!("define {name}: {e}"));
    }
    reg
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
}

/// JSON equality where an integer and a float differ and -0.0 keeps its sign.
fn same(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            if x.is_f64() != y.is_f64() {
                return false;
            }
            if x.is_f64() {
                x.as_f64().unwrap().to_bits() == y.as_f64().unwrap().to_bits()
            } else {
                x == y
            }
        }
        (Value::Array(x), Value::Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(p, q)| same(p, q)),
        (Value::Object(x), Value::Object(y)) => {
            x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| same(v, w)))
        }
        _ => a == b,
    }
}

#[test]
fn vectors_version() {
    assert_eq!(load()["version"], 1);
}

#[test]
fn valid_vectors_encode_and_decode() {
    let doc = load();
    let mut reg = registry(&doc);
    let valid = doc["valid"].as_array().unwrap();
    assert!(valid.len() > 50);
    let mut failures = Vec::new();
    for v in valid {
        let name = v["name"].as_str().unwrap();
        let f = match reg.compile(v["format"].as_str().unwrap()) {
            Ok(f) => f,
            Err(e) => {
                failures.push(format!("{name}: compile: {e}"));
                continue;
            }
        };
        match f.encode(&v["value"]) {
            Ok(b) if hex(&b) == v["hex"].as_str().unwrap() => {}
            Ok(b) => failures.push(format!("{name}: encode gave {} want {}", hex(&b), v["hex"])),
            Err(e) => failures.push(format!("{name}: encode: {e}")),
        }
        match f.decode(&unhex(v["hex"].as_str().unwrap())) {
            Ok(x) if same(&x, &v["value"]) => {}
            Ok(x) => failures.push(format!("{name}: decode gave {x} want {}", v["value"])),
            Err(e) => failures.push(format!("{name}: decode: {e}")),
        }
    }
    assert!(failures.is_empty(), "{} failures:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn invalid_formats_fail_at_their_position() {
    let doc = load();
    let mut reg = registry(&doc);
    let mut failures = Vec::new();
    for v in doc["invalid_formats"].as_array().unwrap() {
        let text = v["format"].as_str().unwrap();
        let want = v["position"].as_u64().unwrap() as usize;
        match reg.compile(text) {
            Ok(_) => failures.push(format!("{text:?}: compiled")),
            Err(e) if e.position == Some(want) => {}
            Err(e) => failures.push(format!("{text:?}: position {:?} want {want}: {e}", e.position)),
        }
    }
    assert!(failures.is_empty(), "{} failures:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn invalid_bytes_fail_to_decode() {
    let doc = load();
    let mut reg = registry(&doc);
    let mut failures = Vec::new();
    for v in doc["invalid_bytes"].as_array().unwrap() {
        let text = v["format"].as_str().unwrap();
        let f = reg.compile(text).unwrap_or_else(|e| panic!("{text:?}: {e}"));
        if let Ok(x) = f.decode(&unhex(v["hex"].as_str().unwrap())) {
            failures.push(format!("{text:?} {}: decoded to {x}", v["hex"]));
        }
    }
    assert!(failures.is_empty(), "{} failures:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn invalid_values_fail_to_encode() {
    let doc = load();
    let mut reg = registry(&doc);
    let mut failures = Vec::new();
    for v in doc["invalid_values"].as_array().unwrap() {
        let text = v["format"].as_str().unwrap();
        let f = reg.compile(text).unwrap_or_else(|e| panic!("{text:?}: {e}"));
        if let Ok(b) = f.encode(&v["value"]) {
            failures.push(format!("{text:?} {}: encoded to {}", v["value"], hex(&b)));
        }
    }
    assert!(failures.is_empty(), "{} failures:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn canonical_text_matches_python() {
    // A sample of the canonical texts Python's modules.formats gives.
    let mut reg = registry(&load());
    for (text, canon) in [
        (" {\tint ,\n string } ", "{int, string}"),
        ("{ enum RED , GREEN , BLUE }", "{enum RED, GREEN, BLUE}"),
        ("[int:2,3]", "[int:2,3]"),
        ("{int, int, <int:1,2>}", "{int, int, <int:1,2>}"),
        ("Point", "Point"),
        ("", ""),
    ] {
        assert_eq!(reg.compile(text).unwrap().text(), canon);
    }
}
