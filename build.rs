//! Link and run against PyPI's libtorch without `LD_LIBRARY_PATH`.
//!
//! opencv's build script puts `-L/usr/lib/x86_64-linux-gnu` ahead of torch's
//! directory on the link line, so a system libtorch there would shadow the one
//! that tch-sys was built against. torch-sys is a direct dependency (feature
//! `nn`), so cargo hands us its `links = "tch"` metadata as
//! `DEP_TCH_LIBTORCH_LIB`: put that directory first and embed it as an rpath.
fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Some(lib) = std::env::var_os("DEP_TCH_LIBTORCH_LIB") {
        let lib = lib.to_string_lossy();
        println!("cargo:rustc-link-search=native={lib}");
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
}
