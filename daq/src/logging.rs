//! daq's log: `tracing` to stderr, or into the session folder while the monitor owns the
//! terminal. A log that cannot be written (full disk, closed pipe, lost terminal) loses
//! lines, counted, and never stops the recording: `tracing-subscriber` reports a failed
//! write with `eprintln!`, which panics when stderr itself is the broken stream.

use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use tracing_subscriber::fmt::MakeWriter;

static DROPPED: AtomicU64 = AtomicU64::new(0);

/// Log writes lost so far (each a line or part of one), for the session's index.
pub fn dropped_lines() -> u64 {
    DROPPED.load(Ordering::Relaxed)
}

/// A writer that reports every write as done and counts the ones that failed.
pub struct Lossy<W>(W);

impl<W: Write> Write for Lossy<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.0.write_all(buf).is_err() {
            DROPPED.fetch_add(1, Ordering::Relaxed);
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        if self.0.flush().is_err() {
            DROPPED.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    }
}

/// Where the log goes: stderr, or a file shared by the driver threads.
pub enum Sink {
    Stderr,
    File(Mutex<std::fs::File>),
}

impl<'a> MakeWriter<'a> for Sink {
    type Writer = Lossy<SinkWriter<'a>>;

    fn make_writer(&'a self) -> Self::Writer {
        Lossy(match self {
            Sink::Stderr => SinkWriter::Stderr(std::io::stderr()),
            // A poisoned lock only means another thread panicked mid-line.
            Sink::File(f) => SinkWriter::File(f.lock().unwrap_or_else(|e| e.into_inner())),
        })
    }
}

pub enum SinkWriter<'a> {
    Stderr(std::io::Stderr),
    File(std::sync::MutexGuard<'a, std::fs::File>),
}

impl Write for SinkWriter<'_> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self {
            SinkWriter::Stderr(s) => s.write(buf),
            SinkWriter::File(f) => f.write(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self {
            SinkWriter::Stderr(s) => s.flush(),
            SinkWriter::File(f) => f.flush(),
        }
    }
}

/// Installs the global subscriber (`RUST_LOG`, default `info`). With the monitor on the
/// terminal the log is appended to `<dir>/daq.log` (appended: a refused restart of the
/// session must not wipe the log of the one that ran).
pub fn init(tui: bool, dir: &Path) -> anyhow::Result<()> {
    use anyhow::Context;
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let sink = if tui {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the session folder {}", dir.display()))?;
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(dir.join("daq.log"))
            .with_context(|| format!("cannot open {}/daq.log", dir.display()))?;
        Sink::File(Mutex::new(f))
    } else {
        Sink::Stderr
    };
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(!tui && std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .log_internal_errors(false)
        .with_writer(sink)
        .init();
    Ok(())
}

/// One line to stderr that is lost, not fatal, when stderr is gone.
pub fn stderr_line(text: &str) {
    let mut e = std::io::stderr().lock();
    if writeln!(e, "{text}").is_err() {
        DROPPED.fetch_add(1, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Broken;
    impl Write for Broken {
        fn write(&mut self, _: &[u8]) -> std::io::Result<usize> {
            Err(std::io::ErrorKind::BrokenPipe.into())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Err(std::io::ErrorKind::BrokenPipe.into())
        }
    }

    #[test]
    fn a_broken_writer_counts_instead_of_failing() {
        let before = dropped_lines();
        let mut w = Lossy(Broken);
        assert_eq!(w.write(b"line\n").unwrap(), 5);
        w.flush().unwrap();
        assert!(dropped_lines() >= before + 2);
    }
}
