//! An example tca module in Rust: a battery.
//!
//! Messages it handles:
//! * query  `battery.level`  ()                   -> double  the current level
//! * inform `battery.drain`  double                          level -= amount, written to `hero.battery`
//! * query  `battery.set`    double               -> string  set the level and write `hero.battery`;
//!   the reply is JSON: `{"ok": true, "fact": {...}}` or, when the blackboard refuses,
//!   `{"ok": false, "kind": "inconsistent", "message", "conflict": [...]}`
//! * query  `battery.relay`  Relay                -> string  send query `msg` with JSON `data` to
//!   whichever module handles it (e.g. a Python one); reply JSON `{"ok", "reply"}` or the error
//! * query  `battery.slow`   double (seconds)     -> double  sleep, then answer
//! * query  `battery.status` ()                   -> string  JSON: level, writes, last rejection
//!
//! Named format: `Relay = {msg: string, data: string}`.
//!
//! Options: `--name NAME` (default battery), `--connect ENDPOINT` (default
//! `$TCA_CENTRAL`), `--level X` (initial, default 1.0), `--period SECONDS` (also write
//! `hero.battery` periodically; default 0 = only on changes), `--key KEY` (default
//! hero.battery), `--stdin-eof` (also stop when stdin closes). Serves until SIGTERM/SIGINT.

use std::process::ExitCode;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tca::{json, Module, TcaError, Value};

struct Battery {
    level: f64,
    writes: u64,
    last_rejection: Value,
}

struct Opts {
    name: String,
    connect: Option<String>,
    level: f64,
    period: f64,
    key: String,
    stdin_eof: bool,
}

fn parse_args() -> Result<Opts, String> {
    let mut o = Opts {
        name: "battery".into(),
        connect: None,
        level: 1.0,
        period: 0.0,
        key: "hero.battery".into(),
        stdin_eof: false,
    };
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut i = 0;
    while i < args.len() {
        let a = args[i].as_str();
        let val = || args.get(i + 1).cloned().ok_or_else(|| format!("{a} needs a value"));
        match a {
            "--name" => o.name = val()?,
            "--connect" => o.connect = Some(val()?),
            "--level" => o.level = val()?.parse().map_err(|e| format!("--level: {e}"))?,
            "--period" => o.period = val()?.parse().map_err(|e| format!("--period: {e}"))?,
            "--key" => o.key = val()?,
            "--stdin-eof" => {
                o.stdin_eof = true;
                i += 1;
                continue;
            }
            "-h" | "--help" => {
                return Err("usage: tca-battery [--name N] [--connect EP] [--level X] [--period S] [--key K] [--stdin-eof]".into())
            }
            other => return Err(format!("unknown argument {other:?}")),
        }
        i += 2;
    }
    Ok(o)
}

/// The JSON report of an error (what `battery.set` and `battery.relay` reply on failure).
fn report(e: &TcaError) -> Value {
    let mut r = json!({"ok": false, "kind": e.kind(), "message": e.message()});
    if let TcaError::Inconsistent { conflict, .. } = e {
        r["conflict"] = Value::Array(conflict.clone());
    }
    if let TcaError::ParseError { position, .. } = e {
        r["position"] = json!(position);
    }
    r
}

/// Write the level to the blackboard; on a refusal keep the old level and remember why.
fn write_level(m: &Module, key: &str, state: &Mutex<Battery>, new_level: f64) -> Result<Value, TcaError> {
    match m.bb().set(key, &json!(new_level)) {
        Ok(fact) => {
            let mut s = state.lock().unwrap();
            s.level = new_level;
            s.writes += 1;
            Ok(fact)
        }
        Err(e) => {
            eprintln!("tca-battery: the blackboard refused {key} = {new_level}: {e}");
            state.lock().unwrap().last_rejection = report(&e);
            Err(e)
        }
    }
}

fn main() -> ExitCode {
    let o = match parse_args() {
        Ok(o) => o,
        Err(e) => {
            eprintln!("tca-battery: {e}");
            return ExitCode::from(2);
        }
    };
    match serve(o) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tca-battery: {e}");
            ExitCode::FAILURE
        }
    }
}

fn serve(o: Opts) -> tca::Result<()> {
    let mut b = Module::builder(&o.name).capacity(4);
    if let Some(c) = &o.connect {
        b = b.connect(c);
    }
    let m = b.build()?;
    let state = Arc::new(Mutex::new(Battery { level: o.level, writes: 0, last_rejection: Value::Null }));
    let key = Arc::new(o.key.clone());
    m.define_format("Relay", "{msg: string, data: string}")?;

    let st = state.clone();
    m.handle_query("battery.level", "", "double", move |_, _| Ok(json!(st.lock().unwrap().level)))?;

    let (st, k) = (state.clone(), key.clone());
    m.handle_inform("battery.drain", "double", move |amount, ctx| {
        let amount = amount.as_f64().unwrap_or(0.0);
        let new_level = st.lock().unwrap().level - amount;
        write_level(&ctx.module, &k, &st, new_level)?;
        Ok(Value::Null)
    })?;

    let (st, k) = (state.clone(), key.clone());
    m.handle_query("battery.set", "double", "string", move |level, ctx| {
        let level = level.as_f64().unwrap_or(f64::NAN);
        let r = match write_level(&ctx.module, &k, &st, level) {
            Ok(fact) => json!({"ok": true, "fact": fact}),
            Err(e) => report(&e),
        };
        Ok(Value::String(r.to_string()))
    })?;

    m.handle_query("battery.relay", "Relay", "string", |req, ctx| {
        let msg = req["msg"].as_str().unwrap_or("").to_string();
        let data: Value = match serde_json::from_str(req["data"].as_str().unwrap_or("null")) {
            Ok(v) => v,
            Err(e) => return Err(format!("battery.relay: data is not JSON: {e}").into()),
        };
        let remaining = ctx.deadline.saturating_duration_since(std::time::Instant::now());
        let t = remaining.checked_sub(Duration::from_millis(200)).unwrap_or(Duration::from_millis(100));
        let r = match ctx.module.query(&msg, &data, Some(t)) {
            Ok(v) => json!({"ok": true, "reply": v}),
            Err(e) => report(&e),
        };
        Ok(Value::String(r.to_string()))
    })?;

    m.handle_query("battery.slow", "double", "double", |secs, _| {
        let s = secs.as_f64().unwrap_or(0.0).clamp(0.0, 3600.0);
        std::thread::sleep(Duration::from_secs_f64(s));
        Ok(json!(s))
    })?;

    let st = state.clone();
    m.handle_query("battery.status", "", "string", move |_, _| {
        let s = st.lock().unwrap();
        Ok(Value::String(
            json!({"level": s.level, "writes": s.writes, "last_rejection": s.last_rejection}).to_string(),
        ))
    })?;

    tca::install_signal_handlers();
    m.connect()?;
    if o.stdin_eof {
        m.stop_on_stdin_eof();
    }
    let first = state.lock().unwrap().level;
    let _ = write_level(&m, &key, &state, first);
    if o.period > 0.0 {
        let (m2, st, k) = (m.clone(), state.clone(), key.clone());
        let period = Duration::from_secs_f64(o.period);
        std::thread::spawn(move || loop {
            std::thread::sleep(period);
            if !m2.is_connected() {
                return;
            }
            let level = st.lock().unwrap().level;
            let _ = write_level(&m2, &k, &st, level);
        });
    }
    eprintln!("tca-battery: {} serving at {} (instance {})", m.name(), m.address(), m.instance());
    m.run()
}
