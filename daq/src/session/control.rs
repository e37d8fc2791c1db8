//! Serving the session control protocol (`schemas::control`: words for a foot pedal or
//! a person, JSON lines for programs; one reply line per request) on the Unix socket
//! `<session dir>/control.sock` and, when stdin is not a terminal, on stdin/stdout.

use crate::live::CommandTx;
use crate::ring::group::LabGroup;
use schemas::control::{parse_line, Command, Reply};
use std::io::{BufRead, BufReader, Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::Sender;
use std::sync::Arc;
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

/// Serves the socket at `path` (replacing a stale one) until the process ends, to this
/// user, root, and the members of `group`.
pub fn serve_socket(
    path: &Path,
    tx: CommandTx,
    group: Option<LabGroup>,
) -> std::io::Result<PathBuf> {
    if path.exists() {
        if UnixStream::connect(path).is_ok() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::AddrInUse,
                format!("{} is served by another daq", path.display()),
            ));
        }
        std::fs::remove_file(path)?;
    }
    // Only the owner (and the group) drive a session: the socket is born 0600 (0660),
    // whatever the umask, with no moment at which it has a wider mode. Until the chown
    // below it carries this user's primary group; the peer check turns those away.
    let mask = if group.is_some() { 0o117 } else { 0o177 };
    // SAFETY: umask(2) only swaps the process's file-mode mask.
    let old = unsafe { libc::umask(mask) };
    let bound = UnixListener::bind(path);
    unsafe { libc::umask(old) };
    let l = bound?;
    if let Some(g) = &group {
        std::os::unix::fs::chown(path, None, Some(g.gid))?;
    }
    let active = Arc::new(AtomicUsize::new(0));
    std::thread::Builder::new()
        .name("control-sock".into())
        .spawn(move || {
            for conn in l.incoming() {
                let Ok(mut conn) = conn else { continue };
                // The mode keeps others out; the peer's credentials say so again (root
                // may always connect, as it may always read the rings).
                if !peer_may_drive(&conn, group.as_ref()) {
                    let _ = writeln!(conn, "error: this session belongs to another user");
                    continue;
                }
                // Each connection is a thread: a bounded number of them.
                if active.fetch_add(1, Ordering::SeqCst) >= MAX_CONNECTIONS {
                    active.fetch_sub(1, Ordering::SeqCst);
                    let _ = writeln!(
                        conn,
                        "error: {MAX_CONNECTIONS} control connections are open; close one"
                    );
                    continue;
                }
                let (tx, place) = (tx.clone(), active.clone());
                let spawned = std::thread::Builder::new()
                    .name("control-conn".into())
                    .spawn(move || serve_connection(conn, &tx, &place));
                if spawned.is_err() {
                    active.fetch_sub(1, Ordering::SeqCst);
                }
            }
        })?;
    Ok(path.to_owned())
}

/// Longest request line accepted, bytes (a request is a word or a short JSON object).
pub const MAX_LINE: usize = 4096;
/// Control connections served at once; more are answered with an error and closed.
pub const MAX_CONNECTIONS: usize = 16;

/// What one bounded read of a request line gave.
enum LineRead {
    /// End of input, or a read error.
    End,
    /// More than [`MAX_LINE`] bytes without a newline (the first `MAX_LINE + 1` read).
    TooLong,
    /// A whole line in the buffer.
    Line,
}

/// Reads one request line into `buf`, never more than `MAX_LINE + 1` bytes.
fn read_request(r: &mut impl BufRead, buf: &mut Vec<u8>) -> LineRead {
    buf.clear();
    match r.take(MAX_LINE as u64 + 1).read_until(b'\n', buf) {
        Ok(0) | Err(_) => LineRead::End,
        Ok(_) if buf.len() > MAX_LINE => LineRead::TooLong,
        Ok(_) => LineRead::Line,
    }
}

/// Skips the rest of an over-long line, `MAX_LINE` bytes at a time; true at end of input.
fn skip_line(r: &mut impl BufRead, buf: &mut Vec<u8>) -> bool {
    while buf.last() != Some(&b'\n') {
        buf.clear();
        match r.take(MAX_LINE as u64).read_until(b'\n', buf) {
            Ok(0) | Err(_) => return true,
            Ok(_) => {}
        }
    }
    false
}

/// The reply to a request line; `None` for a blank one.
fn reply_to(line: &[u8], tx: &CommandTx) -> Option<String> {
    match std::str::from_utf8(line) {
        Ok(l) if l.trim().is_empty() => None,
        Ok(l) => Some(answer(l.trim_end_matches(['\n', '\r']), tx)),
        Err(_) => Some("error: the request is not UTF-8".to_owned()),
    }
}

/// One connection: a reply line per request line, until it closes or sends a line
/// longer than [`MAX_LINE`] (refused without being held in memory).
fn serve_connection(conn: UnixStream, tx: &CommandTx, active: &AtomicUsize) {
    /// Frees the connection's place when dropped: declared after the streams, so it is
    /// dropped before them and the place is free by the time the client sees EOF.
    struct Place<'a>(&'a AtomicUsize);
    impl Drop for Place<'_> {
        fn drop(&mut self) {
            self.0.fetch_sub(1, Ordering::SeqCst);
        }
    }
    let w = conn.try_clone();
    let mut r = BufReader::new(conn);
    let _place = Place(active);
    let Ok(mut w) = w else { return };
    let mut buf = Vec::with_capacity(256);
    loop {
        let reply = match read_request(&mut r, &mut buf) {
            LineRead::End => return,
            LineRead::TooLong => {
                let _ = writeln!(w, "error: request longer than {MAX_LINE} bytes; closing");
                return;
            }
            LineRead::Line => match reply_to(&buf, tx) {
                Some(reply) => reply,
                None => continue,
            },
        };
        if writeln!(w, "{reply}").is_err() {
            return;
        }
    }
}

/// Whether the connected process runs as this process's user, as root, or as a member
/// of the session's group.
fn peer_may_drive(conn: &UnixStream, group: Option<&LabGroup>) -> bool {
    let mut cred = libc::ucred {
        pid: 0,
        uid: u32::MAX,
        gid: u32::MAX,
    };
    let mut len = size_of::<libc::ucred>() as libc::socklen_t;
    // SAFETY: a connected socket's fd and a ucred of the stated size to fill.
    let r = unsafe {
        libc::getsockopt(
            conn.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_PEERCRED,
            (&mut cred as *mut libc::ucred).cast(),
            &mut len,
        )
    };
    // SAFETY: geteuid(2) cannot fail.
    r == 0
        && (cred.uid == unsafe { libc::geteuid() }
            || cred.uid == 0
            || group.is_some_and(|g| g.has_member(cred.uid)))
}

/// Turns SIGTERM, SIGINT and SIGHUP (`systemctl stop`, Ctrl-C without the monitor, a
/// lost terminal) into `quit`: the open episode is closed as `stop` closes it, its index
/// entry written, the rings and the socket removed, and daq exits 0. A signal while
/// quitting asks again, which changes nothing.
///
/// SIGTSTP (Ctrl-Z without the monitor) does not suspend daq: a stopped recorder loses
/// the devices' data (their UDP buffers overflow), and RustDDS's event loops end on the
/// EINTR a stop-and-continue gives their poll (measured: the ROS 2 arms stayed silent
/// for the rest of the session), so it is refused with a warning. SIGSTOP cannot be
/// refused; the arms' silence is then logged and in the episode's health.
pub fn serve_signals(tx: CommandTx) -> std::io::Result<()> {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM, SIGTSTP};
    let mut signals = signal_hook::iterator::Signals::new([SIGTERM, SIGINT, SIGHUP, SIGTSTP])?;
    std::thread::Builder::new()
        .name("control-signals".into())
        .spawn(move || {
            for sig in signals.forever() {
                if sig == SIGTSTP {
                    tracing::warn!(
                        "Ctrl-Z (SIGTSTP) ignored: daq does not suspend while recording \
                         (devices' data would be lost); Ctrl-C or `quit` ends the session"
                    );
                    continue;
                }
                tracing::warn!("signal {sig}: closing the session as `quit` does");
                if tx.send((Command::Quit, None)).is_err() {
                    break;
                }
            }
        })?;
    Ok(())
}

/// Reads commands from stdin, replies on stdout; returns at end of input (which does
/// not end the session: an unattended run or the socket may still drive it).
pub fn serve_stdin(tx: CommandTx) {
    let _ = std::thread::Builder::new()
        .name("control-stdin".into())
        .spawn(move || {
            let stdin = std::io::stdin();
            let mut r = stdin.lock();
            let mut buf = Vec::with_capacity(256);
            loop {
                // Bounded as a socket connection is; an over-long line is refused and
                // skipped to its end, and the operator's terminal stays open.
                let reply = match read_request(&mut r, &mut buf) {
                    LineRead::End => break,
                    LineRead::TooLong => {
                        if skip_line(&mut r, &mut buf) {
                            break;
                        }
                        format!("error: request longer than {MAX_LINE} bytes; ignored")
                    }
                    LineRead::Line => match reply_to(&buf, &tx) {
                        Some(reply) => reply,
                        None => continue,
                    },
                };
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
