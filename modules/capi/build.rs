//! Generates include/tca.h from the crate's source with cbindgen (cbindgen.toml).
//! The header is written only when its text changes (so it stays committed and current).

use std::path::PathBuf;

fn main() {
    let dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("CARGO_MANIFEST_DIR"));
    println!("cargo:rerun-if-changed=src");
    println!("cargo:rerun-if-changed=cbindgen.toml");
    // The shared library's soname (tools/capi.py installs libtca_c.so.0 + libtca_c.so -> it).
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libtca_c.so.0");
    }
    let config = cbindgen::Config::from_file(dir.join("cbindgen.toml")).expect("cbindgen.toml");
    match cbindgen::Builder::new().with_crate(&dir).with_config(config).generate() {
        Ok(b) => {
            b.write_to_file(dir.join("include").join("tca.h"));
        }
        Err(e) => panic!("cbindgen could not generate include/tca.h: {e}"),
    }
}
