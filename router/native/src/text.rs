//! The texts the fast lane writes: Python-compatible reprs and numbers, error payloads.
//! They match what router/central.py writes for the same outcome.

/// Python's `repr()` of a str, for the names and format texts central quotes.
pub fn pyrepr(s: &str) -> String {
    let quote = if s.contains('\'') && !s.contains('"') { '"' } else { '\'' };
    let mut out = String::with_capacity(s.len() + 2);
    out.push(quote);
    for c in s.chars() {
        match c {
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            c if c == quote => {
                out.push('\\');
                out.push(c);
            }
            c => out.push(c),
        }
    }
    out.push(quote);
    out
}

/// Python's `f"{x:.3g}"`.
pub fn g3(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return if x == 0.0 { "0".into() } else { format!("{x}") };
    }
    let exp = x.abs().log10().floor() as i32;
    if !(-4..3).contains(&exp) {
        let s = format!("{:.2e}", x); // "3.60e3"
        let (mant, e) = s.split_once('e').unwrap_or((&s, "0"));
        let mant = trim_zeros(mant);
        let e: i32 = e.parse().unwrap_or(0);
        return format!("{mant}e{}{:02}", if e < 0 { '-' } else { '+' }, e.abs());
    }
    let decimals = (2 - exp).max(0) as usize;
    trim_zeros(&format!("{:.*}", decimals, x)).to_string()
}

fn trim_zeros(s: &str) -> &str {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.')
    } else {
        s
    }
}

/// The JSON body of an error reply (PROTOCOL.md §7), as modules.protocol.error_payload.
pub fn error_payload(kind: &str, message: &str, msg: &str, module: &str, data: Option<&serde_json::Value>) -> Vec<u8> {
    let mut doc = serde_json::Map::new();
    doc.insert("kind".into(), kind.into());
    doc.insert("message".into(), message.into());
    doc.insert("msg".into(), msg.into());
    doc.insert("module".into(), module.into());
    if let Some(d) = data {
        doc.insert("data".into(), d.clone());
    }
    serde_json::to_vec(&serde_json::Value::Object(doc)).unwrap_or_default()
}
