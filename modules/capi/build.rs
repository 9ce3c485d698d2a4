//! The build script of the C API.
//!
//! * Sets the shared library's soname (libtca_c.so.0) on Linux.
//! * With the `header` feature: generates include/tca.h from the crate's source with
//!   cbindgen (cbindgen.toml), stamped with a hash of its sources, written only when its
//!   text changes (it stays committed). tools/capi.py builds with the feature (into a
//!   target directory of its own) whenever the stamp is stale.
//! * Without it (the normal build, which reuses modules/rust's compiled zenoh): warns when
//!   include/tca.h's stamp does not match the sources.

use std::path::{Path, PathBuf};

/// FNV-1a 64 over cbindgen.toml and every src/**/*.rs (sorted by path): each input as
/// its relative path, NUL, its bytes, NUL. tools/capi.py computes the same.
fn source_hash(dir: &Path) -> String {
    fn walk(base: &Path, d: &Path, out: &mut Vec<(String, PathBuf)>) {
        if let Ok(rd) = std::fs::read_dir(d) {
            for e in rd.flatten() {
                let p = e.path();
                if p.is_dir() {
                    walk(base, &p, out);
                } else if p.extension().is_some_and(|x| x == "rs") {
                    let rel = p.strip_prefix(base).unwrap_or(&p).components()
                        .map(|c| c.as_os_str().to_string_lossy().into_owned()).collect::<Vec<_>>().join("/");
                    out.push((rel, p));
                }
            }
        }
    }
    let mut files = vec![("cbindgen.toml".to_string(), dir.join("cbindgen.toml"))];
    let mut rs = Vec::new();
    walk(dir, &dir.join("src"), &mut rs);
    rs.sort();
    files.extend(rs);
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut feed = |bytes: &[u8]| {
        for b in bytes {
            h ^= u64::from(*b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for (rel, p) in files {
        feed(rel.as_bytes());
        feed(&[0]);
        feed(&std::fs::read(&p).unwrap_or_default());
        feed(&[0]);
    }
    format!("{h:016x}")
}

const STAMP: &str = "// tca-source-hash: ";

fn main() {
    let dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("CARGO_MANIFEST_DIR"));
    println!("cargo:rerun-if-changed=src");
    println!("cargo:rerun-if-changed=cbindgen.toml");
    println!("cargo:rerun-if-changed=include/tca.h");
    // The shared library's soname (tools/capi.py installs libtca_c.so.0 + libtca_c.so -> it).
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libtca_c.so.0");
    }
    let hash = source_hash(&dir);
    let header = dir.join("include").join("tca.h");
    #[cfg(feature = "header")]
    generate(&dir, &header, &hash);
    #[cfg(not(feature = "header"))]
    {
        let text = std::fs::read_to_string(&header).unwrap_or_default();
        if !text.contains(&format!("{STAMP}{hash}")) {
            println!(
                "cargo:warning=include/tca.h is stale (its sources changed): regenerate it with \
                 `python -m tca.tools.capi --header` (cargo build --features header)"
            );
        }
    }
}

#[cfg(feature = "header")]
fn generate(dir: &Path, header: &Path, hash: &str) {
    let config = cbindgen::Config::from_file(dir.join("cbindgen.toml")).expect("cbindgen.toml");
    let bindings = match cbindgen::Builder::new().with_crate(dir).with_config(config).generate() {
        Ok(b) => b,
        Err(e) => panic!("cbindgen could not generate include/tca.h: {e}"),
    };
    let mut out = Vec::new();
    bindings.write(&mut out);
    let text = String::from_utf8(out).expect("cbindgen writes UTF-8");
    // the stamp goes right before the include guard
    let text = match text.find("#ifndef TCA_H") {
        Some(i) => format!("{}{STAMP}{hash}\n\n{}", &text[..i], &text[i..]),
        None => format!("{STAMP}{hash}\n{text}"),
    };
    if std::fs::read_to_string(header).ok().as_deref() != Some(text.as_str()) {
        std::fs::write(header, text).expect("write include/tca.h");
    }
}
