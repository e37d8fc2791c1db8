//! The control socket bounds what a client can make daq hold: a request line longer
//! than 4 KiB is refused and its connection closed without the line being kept
//! (a 512 MB line cost 1 GB before), and at most 16 connections are served at once
//! (2,000 idle ones made 2,016 threads).

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixStream;
use std::path::Path;
use std::time::{Duration, Instant};

fn connect(sock: &Path) -> UnixStream {
    let s = UnixStream::connect(sock).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    s
}

fn ask_on(s: &mut UnixStream, line: &str) -> String {
    writeln!(s, "{line}").unwrap();
    let mut r = String::new();
    BufReader::new(s.try_clone().unwrap())
        .read_line(&mut r)
        .unwrap();
    r.trim().to_owned()
}

/// Resident memory of `pid`, KiB.
fn rss_kib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap()
}

/// Threads of `pid`.
fn threads(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .count()
}

#[test]
fn long_lines_and_many_connections_are_bounded() {
    let mut sim = common::start_sim_session("ctl", |_| {});
    let pid = sim.daq.0.id();
    let sock = sim.sock.clone();
    let mut first = connect(&sock);
    assert!(ask_on(&mut first, "status").contains("\"state\":\"idle\""));
    let rss0 = rss_kib(pid);

    // 64 MiB without a newline: refused at 4 KiB, the connection closed.
    let mut long = connect(&sock);
    let chunk = vec![b'x'; 1 << 20];
    for _ in 0..64 {
        if long.write_all(&chunk).is_err() {
            break; // daq closed it: the rest is not read at all
        }
    }
    let mut reply = String::new();
    let _ = long.read_to_string(&mut reply);
    assert!(
        reply.starts_with("error: request longer than 4096 bytes"),
        "{reply:?}"
    );
    let rss1 = rss_kib(pid);
    assert!(rss1 < rss0 + 16 * 1024, "RSS {rss0} -> {rss1} KiB");

    // 16 connections at once (the first one included); the 17th is refused at once.
    let base = threads(pid);
    let mut open: Vec<UnixStream> = (0..15).map(|_| connect(&sock)).collect();
    for s in &mut open {
        assert!(ask_on(s, "status").contains("\"state\""));
    }
    let mut extra = connect(&sock);
    let mut refused = String::new();
    extra.read_to_string(&mut refused).unwrap();
    assert!(
        refused.contains("16 control connections are open"),
        "{refused:?}"
    );
    assert!(threads(pid) <= base + 15, "{} threads", threads(pid));
    // One closed, a new one is served.
    drop(open.pop());
    let end = Instant::now() + Duration::from_secs(10);
    let mut again = loop {
        let mut s = connect(&sock);
        // While the closed connection's thread has not ended, this one is refused and
        // closed at once: the write may meet a closed socket (EPIPE), the read the
        // refusal or nothing.
        let _ = writeln!(s, "status");
        let mut r = String::new();
        let _ = BufReader::new(s.try_clone().unwrap()).read_line(&mut r);
        if r.contains("\"state\"") {
            break s;
        }
        // The closed connection's thread may not have ended yet.
        assert!(
            Instant::now() < end,
            "no connection served after one closed: {r}"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(ask_on(&mut again, "quit"), "ok quitting");
    drop(open);
    drop(first);
    assert!(sim.daq.0.wait().unwrap().success());
}

/// The operator's stdin (`--no-tui`) is bounded the same way: a 64 MiB line is refused
/// without being held, skipped to its end, and the next command is answered.
#[test]
fn a_long_stdin_line_is_refused_and_the_next_one_answered() {
    let mut sim = common::start_sim_session("ctl-stdin", |c| {
        c.stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped());
    });
    let pid = sim.daq.0.id();
    let mut stdin = sim.daq.0.stdin.take().unwrap();
    let mut out = BufReader::new(sim.daq.0.stdout.take().unwrap());
    let mut line = String::new();
    writeln!(stdin, "status").unwrap();
    out.read_line(&mut line).unwrap();
    assert!(line.contains("\"state\":\"idle\""), "{line}");
    let rss0 = rss_kib(pid);
    let chunk = vec![b'x'; 1 << 20];
    for _ in 0..64 {
        stdin.write_all(&chunk).unwrap();
    }
    writeln!(stdin).unwrap();
    writeln!(stdin, "status").unwrap();
    line.clear();
    out.read_line(&mut line).unwrap();
    assert!(
        line.starts_with("error: request longer than 4096 bytes; ignored"),
        "{line:?}"
    );
    line.clear();
    out.read_line(&mut line).unwrap();
    assert!(line.contains("\"state\":\"idle\""), "{line}");
    let rss1 = rss_kib(pid);
    assert!(rss1 < rss0 + 16 * 1024, "RSS {rss0} -> {rss1} KiB");
    writeln!(stdin, "quit").unwrap();
    line.clear();
    out.read_line(&mut line).unwrap();
    assert_eq!(line.trim(), "ok quitting");
    assert!(sim.daq.0.wait().unwrap().success());
}
