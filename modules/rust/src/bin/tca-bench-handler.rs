//! The Rust twin of tools/bench_handler.py: module "bench-handler" (capacity 64)
//! handling `bench.echo` (inline, on zenoh's thread) and `bench.echo_threaded` (on a
//! worker), both with format and reply format `{int, [double:6]}`, plus a raw zenoh
//! queryable on `bench/raw` that replies with the query's payload.
//!
//! Central from `--connect ENDPOINT` or `$TCA_CENTRAL`. Serves until SIGTERM/SIGINT,
//! or until stdin closes when started with `--stdin-eof`.

use std::process::ExitCode;

use tca::{Class, HandlerSpec, Module};
use zenoh::query::Query;
use zenoh::Wait;

const FORMAT: &str = "{int, [double:6]}"; // 52 bytes of body

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut b = Module::builder("bench-handler").capacity(64);
    let mut stdin_eof = false;
    let mut i = 0;
    while i < args.len() {
        match args[i].as_str() {
            "--connect" if i + 1 < args.len() => {
                b = b.connect(&args[i + 1]);
                i += 1;
            }
            "--stdin-eof" => stdin_eof = true,
            other => {
                eprintln!("tca-bench-handler: unknown argument {other:?} (use --connect ENDPOINT, --stdin-eof)");
                return ExitCode::from(2);
            }
        }
        i += 1;
    }
    match serve(b, stdin_eof) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tca-bench-handler: {e}");
            ExitCode::FAILURE
        }
    }
}

fn serve(b: tca::ModuleBuilder, stdin_eof: bool) -> tca::Result<()> {
    let m = b.build()?;
    m.handler(HandlerSpec::new("bench.echo", Class::Query, FORMAT, FORMAT).inline(true), |data, _| Ok(data))?;
    m.handler(HandlerSpec::new("bench.echo_threaded", Class::Query, FORMAT, FORMAT), |data, _| Ok(data))?;
    tca::install_signal_handlers();
    m.connect()?;
    // The baseline replies on zenoh's own thread, like the module's inline handler.
    let raw = m
        .session()?
        .declare_queryable("bench/raw")
        .callback(|q: Query| {
            let body = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let _ = q.reply(q.key_expr().clone(), body).wait();
        })
        .wait()?;
    if stdin_eof {
        m.stop_on_stdin_eof();
    }
    eprintln!("tca-bench-handler: serving at {} as {}/{}", m.address(), m.name(), m.instance());
    m.run()?;
    drop(raw);
    Ok(())
}
