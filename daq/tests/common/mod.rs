//! What the `daq record` process tests share: a temporary folder, a guard that kills
//! daq if an assertion fails first, a simulated session started with its control
//! socket waited for, and one request on that socket.
#![allow(dead_code)] // each test binary uses a part

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub const DAQ: &str = env!("CARGO_BIN_EXE_daq");

/// A folder under the temporary directory, removed when dropped.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> TempDir {
        let p = std::env::temp_dir().join(format!("fa-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Kills daq when dropped: a failed assertion must not leave it running.
pub struct Reap(pub Child);

impl Drop for Reap {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A simulated session without the expert, driven through its control socket.
pub struct SimSession {
    pub daq: Reap,
    pub out: TempDir,
    pub session: String,
    pub dir: PathBuf,
    pub sock: PathBuf,
}

/// `daq record --sim --no-expert --no-tui` in a fresh folder; returns once its control
/// socket exists. `setup` may change the command (e.g. its umask) before it starts.
pub fn start_sim_session(tag: &str, setup: impl FnOnce(&mut Command)) -> SimSession {
    let out = TempDir::new(tag);
    let session = format!("t{}-{tag}", std::process::id());
    let mut cmd = Command::new(DAQ);
    cmd.args(["record", "--sim", "--no-expert", "--no-tui"])
        .args(["--session", &session, "--out", out.0.to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    setup(&mut cmd);
    let mut daq = Reap(cmd.spawn().unwrap());
    let dir = out.0.join(&session);
    let sock = dir.join("control.sock");
    let end = Instant::now() + Duration::from_secs(30);
    while !sock.exists() {
        assert!(daq.0.try_wait().unwrap().is_none(), "daq exited early");
        assert!(Instant::now() < end, "no control socket");
        std::thread::sleep(Duration::from_millis(50));
    }
    SimSession {
        daq,
        out,
        session,
        dir,
        sock,
    }
}

/// One request on its own connection; the reply line.
pub fn ask(sock: &Path, line: &str) -> String {
    let mut s = UnixStream::connect(sock).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    writeln!(s, "{line}").unwrap();
    let mut r = String::new();
    BufReader::new(s).read_line(&mut r).unwrap();
    r.trim().to_owned()
}

/// Runs a Python snippet as `uid`/`gid` (the caller must be root); its stdout, trimmed,
/// then its stderr.
pub fn python_as(uid: u32, gid: u32, code: &str) -> String {
    use std::os::unix::process::CommandExt;
    let o = Command::new("python3")
        .arg("-c")
        .arg(code)
        .uid(uid)
        .gid(gid)
        .output()
        .unwrap();
    String::from_utf8_lossy(&o.stdout).trim().to_owned() + &String::from_utf8_lossy(&o.stderr)
}

/// One request on the control socket as `uid`/`gid`: the reply line, or
/// `oserror <errno>`. A refused peer is answered and closed at once, so the send may
/// meet a closed socket (EPIPE) while the answer is already there to read.
pub fn ask_as(uid: u32, gid: u32, sock: &Path, line: &str) -> String {
    let code = format!(
        "import socket,sys\n\
         s=socket.socket(socket.AF_UNIX)\n\
         try:\n s.connect({:?})\n\
         except OSError as e:\n print('oserror', e.errno); sys.exit()\n\
         try:\n s.sendall(b{:?})\n\
         except BrokenPipeError:\n pass\n\
         print(s.makefile().readline().strip())\n",
        sock.to_str().unwrap(),
        format!("{line}\n")
    );
    python_as(uid, gid, &code)
}
