//! The closed-loop test links libtorch (through `policy`); give the test binaries an
//! rpath to it, as policy/build.rs does for policy's own (this crate cannot see
//! torch-sys's DEP_TCH_LIBTORCH_LIB, so scripts/setup passes the folder).

fn main() {
    println!("cargo:rerun-if-env-changed=FORCEACT_LIBTORCH_LIB");
    if let Ok(lib) = std::env::var("FORCEACT_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg-tests=-Wl,-rpath={lib}");
    }
}
