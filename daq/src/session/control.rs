//! The line protocol that drives a session from a script, a foot pedal or another
//! program: one command per line — `start`, `stop`, `discard`, `success`, `failure`,
//! `status`, `quit` (also `toggle`) — and one reply line per command (`ok ...`,
//! `error: ...`, or for `status` a JSON object). Served on the Unix socket
//! `<session dir>/control.sock` and, when stdin is not a terminal, on stdin/stdout.

use super::Cmd;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::mpsc::Sender;
use std::time::Duration;

/// A command and where its reply goes.
pub type Request = (Cmd, Option<Sender<String>>);

/// Parses one protocol line.
pub fn parse(line: &str) -> Result<Cmd, String> {
    Ok(match line.trim() {
        "start" => Cmd::Start,
        "stop" => Cmd::Stop,
        "toggle" => Cmd::Toggle,
        "discard" => Cmd::Discard,
        "success" | "y" => Cmd::Success,
        "failure" | "n" => Cmd::Failure,
        "status" => Cmd::Status,
        "quit" | "q" => Cmd::Quit,
        other => {
            return Err(format!(
                "error: unknown command {other:?}; one of start, stop, toggle, discard, \
                 success, failure, status, quit"
            ))
        }
    })
}

fn answer(line: &str, tx: &Sender<Request>) -> String {
    match parse(line) {
        Ok(cmd) => {
            let (rtx, rrx) = std::sync::mpsc::channel();
            if tx.send((cmd, Some(rtx))).is_err() {
                return "error: the session has ended".into();
            }
            rrx.recv_timeout(Duration::from_secs(30))
                .unwrap_or_else(|_| "error: no answer from the session".into())
        }
        Err(e) => e,
    }
}

/// Serves the socket at `path` (replacing a stale one) until the process ends.
pub fn serve_socket(path: &Path, tx: Sender<Request>) -> std::io::Result<PathBuf> {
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
pub fn serve_stdin(tx: Sender<Request>) {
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
        assert_eq!(parse("start\n"), Ok(Cmd::Start));
        assert_eq!(parse(" quit "), Ok(Cmd::Quit));
        assert!(parse("begin").unwrap_err().contains("one of start"));
    }
}
