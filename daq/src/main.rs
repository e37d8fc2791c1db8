//! `daq`: the acquisition program. See `daq record --help`.

fn main() -> std::process::ExitCode {
    daq::cli::main()
}
