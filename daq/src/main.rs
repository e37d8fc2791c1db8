//! `daq`: the acquisition program. See `daq record --help`.

#[cfg(not(loom))]
fn main() -> std::process::ExitCode {
    daq::cli::main()
}

// The loom model check builds only the ring (see lib.rs); the binary is a stub there.
#[cfg(loom)]
fn main() {}
