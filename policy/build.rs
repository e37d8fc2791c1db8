//! Links libtorch so that binaries and tests of this crate run without LD_LIBRARY_PATH,
//! and so that a CUDA build of libtorch is really linked (tch-rs issues #907, #980:
//! without --no-as-needed the linker drops libtorch_cuda and CUDA reads as absent).

fn main() {
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        match std::env::var("DEP_TCH_LIBTORCH_LIB") {
            Ok(lib) => println!("cargo:rustc-link-arg=-Wl,-rpath={lib}"),
            Err(_) => println!(
                "cargo:warning=torch-sys did not report its libtorch directory; binaries will need LD_LIBRARY_PATH (run scripts/setup)"
            ),
        }
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch");
    }
}
