//! Serving the session control protocol (`schemas::control`: words for a foot pedal or
//! a person, JSON lines for programs; one reply line per request) on the Unix socket
//! `<session dir>/control.sock` and, when stdin is not a terminal, on stdin/stdout.

use crate::live::CommandTx;
use schemas::control::{parse_line, Command, Reply};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::mpsc::Sender;
use std::time::Duration;

/// A command and where its reply goes.
pub type Request = (Command, Option<Sender<Reply>>);

/// The command of one protocol line (words or JSON); the error is the reply text.
pub fn parse(line: &str) -> Result<Command, String> {
    parse_line(line).map(|p| p.cmd)
}

/// The reply line to one request line: text for words, JSON for JSON.
fn answer(line: &str, tx: &CommandTx) -> String {
    let p = match parse_line(line) {
        Ok(p) => p,
        Err(e) if line.trim_start().starts_with('{') => {
            let msg = e.trim_start_matches("error: ").to_owned();
            return serde_json::to_string(&Reply::error(msg)).unwrap_or_default();
        }
        Err(e) => return e,
    };
    let (rtx, rrx) = std::sync::mpsc::channel();
    let reply = if tx.send((p.cmd, Some(rtx))).is_err() {
        Reply::error("the session has ended")
    } else {
        rrx.recv_timeout(Duration::from_secs(30))
            .unwrap_or_else(|_| Reply::error("no answer from the session"))
    };
    if p.json {
        serde_json::to_string(&reply).unwrap_or_default()
    } else {
        reply.text()
    }
}

/// Serves the socket at `path` (replacing a stale one) until the process ends.
pub fn serve_socket(path: &Path, tx: CommandTx) -> std::io::Result<PathBuf> {
    if path.exists() {
        if UnixStream::connect(path).is_ok() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::AddrInUse,
                format!("{} is served by another daq", path.display()),
            ));
        }
        std::fs::remove_file(path)?;
    }
    let l = UnixListener::bind(path)?;
    std::thread::Builder::new()
        .name("control-sock".into())
        .spawn(move || {
            for conn in l.incoming() {
                let Ok(conn) = conn else { continue };
                let tx = tx.clone();
                let _ = std::thread::Builder::new()
                    .name("control-conn".into())
                    .spawn(move || {
                        let Ok(mut w) = conn.try_clone() else { return };
                        for line in BufReader::new(conn).lines() {
                            let Ok(line) = line else { break };
                            if line.trim().is_empty() {
                                continue;
                            }
                            let reply = answer(&line, &tx);
                            if writeln!(w, "{reply}").is_err() {
                                break;
                            }
                        }
                    });
            }
        })?;
    Ok(path.to_owned())
}

/// Reads commands from stdin, replies on stdout; returns at end of input (which does
/// not end the session: an unattended run or the socket may still drive it).
pub fn serve_stdin(tx: CommandTx) {
    let _ = std::thread::Builder::new()
        .name("control-stdin".into())
        .spawn(move || {
            let stdin = std::io::stdin();
            for line in stdin.lock().lines() {
                let Ok(line) = line else { break };
                if line.trim().is_empty() {
                    continue;
                }
                let reply = answer(&line, &tx);
                let mut out = std::io::stdout().lock();
                let _ = writeln!(out, "{reply}");
                let _ = out.flush();
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_protocol() {
        assert_eq!(parse("start\n"), Ok(Command::Start));
        assert_eq!(parse(" quit "), Ok(Command::Quit));
        assert!(parse("begin").unwrap_err().contains("one of start"));
    }
}
