//! The `daq` program, built as a bin of the tests crate so that the end-to-end tests can
//! find it through `CARGO_BIN_EXE_forceact-daq`. Same code as `daq/src/main.rs`.

fn main() -> std::process::ExitCode {
    daq::cli::main()
}
