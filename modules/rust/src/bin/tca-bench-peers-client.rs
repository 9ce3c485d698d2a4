//! tca-bench-peers-client: ../shared/peers/ipc/ipc_bench.c's client on the tca crate, for
//! `tca bench peers` (tools/bench_peers.py).
//!   tca-bench-peers-client ENDPOINT N WINDOW SECS WARMUP
//! WARMUP blocking `bench.echo` queries, N timed one by one, then queries/s with WINDOW
//! in flight for SECS seconds. One JSON line on stdout.
use std::collections::VecDeque;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use tca::{json, Module, Value};

fn pct(xs: &[f64], p: f64) -> f64 {
    let k = (p * xs.len() as f64) as usize;
    xs[k.min(xs.len() - 1)]
}

fn ok(r: &Value) -> bool {
    r[0].as_i64() == Some(7) && r[1][0].as_f64() == Some(1.0) && r[1][5].as_f64() == Some(6.0)
}

fn run(endpoint: &str, n: usize, window: usize, secs: f64, warmup: usize) -> tca::Result<String> {
    let m = Module::builder("bench-client").connect(endpoint).timeout(Duration::from_secs(5)).build()?;
    m.connect()?;
    let data = json!([7, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]]);
    let mut bad = 0u64;
    for _ in 0..warmup {
        if !ok(&m.query("bench.echo", &data, None)?) {
            bad += 1;
        }
    }
    let mut lat = Vec::with_capacity(n);
    for _ in 0..n {
        let t = Instant::now();
        let r = m.query("bench.echo", &data, None)?;
        lat.push(t.elapsed().as_secs_f64());
        if !ok(&r) {
            bad += 1;
        }
    }
    let mean = lat.iter().sum::<f64>() / n as f64;
    lat.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let mut inflight = VecDeque::new();
    let mut done = 0u64;
    let t0 = Instant::now();
    let end = t0 + Duration::from_secs_f64(secs);
    let wait = Some(Duration::from_secs(10));
    while Instant::now() < end {
        while inflight.len() < window {
            inflight.push_back(m.query_async("bench.echo", &data, None)?);
        }
        let p: tca::Pending = inflight.pop_front().unwrap();
        if !ok(&p.wait(wait)?) {
            bad += 1;
        }
        done += 1;
    }
    for p in inflight {
        if !ok(&p.wait(wait)?) {
            bad += 1;
        }
        done += 1;
    }
    let el = t0.elapsed().as_secs_f64();
    m.close();
    Ok(json!({"system": "tca", "client": "rust", "n": n, "p50_us": (pct(&lat, 0.5) * 1e7).round() / 10.0,
              "p99_us": (pct(&lat, 0.99) * 1e7).round() / 10.0, "mean_us": (mean * 1e7).round() / 10.0,
              "min_us": (lat[0] * 1e7).round() / 10.0, "qps": (done as f64 / el).round(),
              "in_flight": window, "bad_replies": bad}).to_string())
}

fn main() -> ExitCode {
    let a: Vec<String> = std::env::args().skip(1).collect();
    if a.len() != 5 {
        eprintln!("usage: tca-bench-peers-client ENDPOINT N WINDOW SECS WARMUP");
        return ExitCode::from(2);
    }
    let (n, window, secs, warmup) = match (a[1].parse(), a[2].parse(), a[3].parse(), a[4].parse()) {
        (Ok(n), Ok(w), Ok(s), Ok(u)) => (n, w, s, u),
        _ => {
            eprintln!("tca-bench-peers-client: N, WINDOW, WARMUP are integers, SECS a number");
            return ExitCode::from(2);
        }
    };
    match run(&a[0], n, window, secs, warmup) {
        Ok(line) => {
            println!("{line}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("tca-bench-peers-client: {e}");
            ExitCode::FAILURE
        }
    }
}
