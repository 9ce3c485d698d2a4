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
//!   (a failure is also logged: `tca-battery: battery.relay of MSG failed: KIND: ...`)
//! * query  `battery.write`  Write                -> string  write any blackboard key (JSON
//!   `value`), to show a secured central's `bb_write`; reply JSON like `battery.set`'s
//!   (`{"ok": false, "kind": "denied", ...}` outside the module's patterns)
//! * query  `battery.slow`   double (seconds)     -> double  sleep, then answer
//! * query  `battery.status` ()                   -> string  JSON: level, writes, last rejection,
//!   `charging` (nodes of the charges running now), `charges` and `plans` (what the task
//!   handlers below did, with the task node each handled), `reconnects` (times it
//!   registered again after central came back), `user` and `has_token` (secured central)
//!
//! Task-layer handlers (PROTOCOL.md §13):
//! * command `battery.charge` double: charge for that many seconds of simulated time
//!   (`--charge-rate` per simulated second, capped at 1.0; one simulated second takes
//!   `--time-scale` real seconds), then write `hero.battery`. Pauses while its node is
//!   suspended, stops when it is killed. A negative duration fails the node on purpose
//!   (`task_failed`, data `{"seconds", "level"}`).
//! * goal `battery.recharge_plan` double: expands into two `battery.charge` commands of
//!   half the duration each (children of the goal's node, labelled `charge<node>a` and
//!   `charge<node>b`, achieved in sequence).
//! * query `battery.delegate` Relay -> string: post goal `msg` with JSON `data` (handled
//!   by whichever module, e.g. a Python one) as a new tree, wait for it, reply JSON
//!   `{"ok": true, "node", "state", "tree"}` or `{"ok": false, "kind", "message", "data"?}`.
//!
//! Named formats: `Relay = {msg: string, data: string}`, `Write = {key: string, value: string}`.
//!
//! Credentials for a secured central (PROTOCOL.md §14) come from `$TCA_USER` (default
//! the module name) and `$TCA_PASSWORD`.
//!
//! Options: `--name NAME` (default battery), `--connect ENDPOINT` (default
//! `$TCA_CENTRAL`), `--level X` (initial, default 1.0), `--period SECONDS` (also write
//! `hero.battery` periodically; default 0 = only on changes), `--key KEY` (default
//! hero.battery), `--charge-rate R` (level per simulated second, default 0.01),
//! `--time-scale S` (real seconds per simulated second, default 0.05), `--stdin-eof`
//! (also stop when stdin closes). Serves until SIGTERM/SIGINT.

use std::process::ExitCode;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tca::{json, Context, GoalOptions, Module, TcaError, Value};

struct Battery {
    level: f64,
    writes: u64,
    last_rejection: Value,
    /// Nodes of the `battery.charge` commands running now.
    charging: Vec<u64>,
    /// What each `battery.charge` did: `{"node", "seconds", "outcome", "level"}`.
    charges: Vec<Value>,
    /// What each `battery.recharge_plan` did: `{"node", "children"}`.
    plans: Vec<Value>,
}

struct Opts {
    name: String,
    connect: Option<String>,
    level: f64,
    period: f64,
    key: String,
    charge_rate: f64,
    time_scale: f64,
    stdin_eof: bool,
}

fn parse_args() -> Result<Opts, String> {
    let mut o = Opts {
        name: "battery".into(),
        connect: None,
        level: 1.0,
        period: 0.0,
        key: "hero.battery".into(),
        charge_rate: 0.01,
        time_scale: 0.05,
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
            "--charge-rate" => o.charge_rate = val()?.parse().map_err(|e| format!("--charge-rate: {e}"))?,
            "--time-scale" => o.time_scale = val()?.parse().map_err(|e| format!("--time-scale: {e}"))?,
            "--stdin-eof" => {
                o.stdin_eof = true;
                i += 1;
                continue;
            }
            "-h" | "--help" => {
                return Err("usage: tca-battery [--name N] [--connect EP] [--level X] [--period S] [--key K] \
                            [--charge-rate R] [--time-scale S] [--stdin-eof]"
                    .into())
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

/// `battery.charge`: charge for `secs` simulated seconds, honouring suspend and kill.
fn charge(ctx: &Context, key: &str, state: &Mutex<Battery>, secs: f64, rate: f64, scale: f64) -> Result<Value, TcaError> {
    if !secs.is_finite() || secs < 0.0 {
        let level = state.lock().unwrap().level;
        return Err(TcaError::task_failed(
            format!("battery.charge: cannot charge for a negative duration ({secs} s)"),
            json!({"seconds": secs, "level": level}),
        ));
    }
    state.lock().unwrap().charging.push(ctx.node);
    let step = Duration::from_millis(20);
    let mut done = 0.0; // simulated seconds charged so far
    let mut outcome = "done";
    let mut last = Instant::now();
    while done < secs {
        std::thread::sleep(step);
        if ctx.killed() {
            outcome = "killed";
            break;
        }
        let now = Instant::now();
        let dt = now.duration_since(last).as_secs_f64();
        last = now;
        if ctx.suspended() {
            continue; // simulated time stands still while the node is suspended
        }
        let sim = if scale > 0.0 { dt / scale } else { secs };
        let sim = sim.min(secs - done);
        done += sim;
        let mut s = state.lock().unwrap();
        s.level = (s.level + rate * sim).min(1.0);
    }
    let level = {
        let mut s = state.lock().unwrap();
        s.charging.retain(|n| *n != ctx.node);
        let level = s.level;
        s.charges.push(json!({"node": ctx.node, "seconds": secs, "charged": done, "outcome": outcome, "level": level}));
        level
    };
    if outcome == "killed" {
        return Ok(Value::Null); // central no longer waits for this answer
    }
    write_level(&ctx.module, key, state, level)?;
    Ok(Value::Null)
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
    let state = Arc::new(Mutex::new(Battery {
        level: o.level,
        writes: 0,
        last_rejection: Value::Null,
        charging: Vec::new(),
        charges: Vec::new(),
        plans: Vec::new(),
    }));
    let key = Arc::new(o.key.clone());
    m.define_format("Relay", "{msg: string, data: string}")?;
    m.define_format("Write", "{key: string, value: string}")?;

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
            Err(e) => {
                eprintln!("tca-battery: battery.relay of {msg} failed: {e}");
                report(&e)
            }
        };
        Ok(Value::String(r.to_string()))
    })?;

    m.handle_query("battery.write", "Write", "string", |req, ctx| {
        let key = req["key"].as_str().unwrap_or("");
        let value: Value = match serde_json::from_str(req["value"].as_str().unwrap_or("null")) {
            Ok(v) => v,
            Err(e) => return Err(format!("battery.write: value is not JSON: {e}").into()),
        };
        let r = match ctx.module.bb().set(key, &value) {
            Ok(fact) => json!({"ok": true, "fact": fact}),
            Err(e) => {
                eprintln!("tca-battery: the blackboard refused {key} = {value}: {e}");
                report(&e)
            }
        };
        Ok(Value::String(r.to_string()))
    })?;

    m.handle_query("battery.slow", "double", "double", |secs, _| {
        let s = secs.as_f64().unwrap_or(0.0).clamp(0.0, 3600.0);
        std::thread::sleep(Duration::from_secs_f64(s));
        Ok(json!(s))
    })?;

    let st = state.clone();
    m.handle_query("battery.status", "", "string", move |_, ctx| {
        let s = st.lock().unwrap();
        let m = &ctx.module;
        Ok(Value::String(
            json!({"level": s.level, "writes": s.writes, "last_rejection": s.last_rejection,
                   "charging": s.charging, "charges": s.charges, "plans": s.plans,
                   "reconnects": m.reconnects(), "user": m.user(), "has_token": m.token().is_some()})
            .to_string(),
        ))
    })?;

    // -- the task layer -----------------------------------------------------------------
    let (st, k, rate, scale) = (state.clone(), key.clone(), o.charge_rate, o.time_scale);
    m.handle_command("battery.charge", "double", move |secs, ctx| {
        charge(ctx, &k, &st, secs.as_f64().unwrap_or(f64::NAN), rate, scale)
    })?;

    let st = state.clone();
    m.handle_goal("battery.recharge_plan", "double", move |total, ctx| {
        let half = json!(total.as_f64().unwrap_or(0.0) / 2.0);
        // Posted from the handler's thread: both become children of ctx.node, and
        // achieve one after the other (the default for siblings; the constraint says it
        // again, to show labels and constraints travelling in the header extension).
        let (a, b) = (format!("charge{}a", ctx.node), format!("charge{}b", ctx.node));
        let first = ctx.module.execute_command("battery.charge", &half, &GoalOptions::new().label(&a))?;
        let then = format!("end({a}.achievement) <= start({b}.achievement)");
        let second =
            ctx.module.execute_command("battery.charge", &half, &GoalOptions::new().label(&b).constraint(&then))?;
        st.lock().unwrap().plans.push(json!({"node": ctx.node, "children": [first, second]}));
        Ok(Value::Null)
    })?;

    m.handle_query("battery.delegate", "Relay", "string", |req, ctx| {
        let msg = req["msg"].as_str().unwrap_or("").to_string();
        let data: Value = match serde_json::from_str(req["data"].as_str().unwrap_or("null")) {
            Ok(v) => v,
            Err(e) => return Err(format!("battery.delegate: data is not JSON: {e}").into()),
        };
        let remaining = ctx.deadline.saturating_duration_since(Instant::now());
        let t = remaining.checked_sub(Duration::from_millis(300)).unwrap_or(Duration::from_millis(100));
        let node = match ctx.module.expand_goal(&msg, &data, &GoalOptions::default()) {
            Ok(n) => n,
            Err(e) => return Ok(Value::String(report(&e).to_string())),
        };
        let r = match ctx.module.wait(node, Some(t)) {
            Ok(doc) => {
                let tree = ctx.module.tree(node).unwrap_or(Value::Null);
                json!({"ok": true, "node": node, "state": doc["state"], "tree": tree})
            }
            Err(e) => {
                let mut r = report(&e);
                r["node"] = json!(node);
                if let TcaError::TaskFailed { data, .. } = &e {
                    r["data"] = data.clone();
                }
                r
            }
        };
        Ok(Value::String(r.to_string()))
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
