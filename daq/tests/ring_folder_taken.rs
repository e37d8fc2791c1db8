//! Another local user who creates `/dev/shm/forceact-<uid>` before a user's first
//! session no longer stops that user's daq from starting: the rings go to the private
//! `$XDG_RUNTIME_DIR/forceact`, and the planted folder is left alone. Needs root (to
//! plant a folder for another uid and run daq as it); skipped elsewhere, saying so.

mod common;

use common::{ask, Reap, DAQ};
use std::os::unix::fs::{chown, MetadataExt, PermissionsExt};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// A uid with no account, so no other test or process uses its ring folder.
const USER: u32 = 65531;

struct Cleanup(Vec<PathBuf>);

impl Drop for Cleanup {
    fn drop(&mut self) {
        for p in &self.0 {
            let _ = std::fs::remove_dir_all(p);
        }
    }
}

#[test]
fn a_planted_default_ring_folder_sends_the_rings_to_the_runtime_folder() {
    // SAFETY: geteuid(2) cannot fail.
    if unsafe { libc::geteuid() } != 0 {
        println!("SKIPPED: planting a folder for another user and running daq as it needs root");
        return;
    }
    let planted = PathBuf::from(format!("/dev/shm/forceact-{USER}"));
    let home = std::env::temp_dir().join(format!("fa-taken-{}", std::process::id()));
    let _c = Cleanup(vec![planted.clone(), home.clone()]);
    let _ = std::fs::remove_dir_all(&planted);
    // The attacker's folder: root's, open to all, under the user's default name.
    std::fs::create_dir(&planted).unwrap();
    std::fs::set_permissions(&planted, std::fs::Permissions::from_mode(0o777)).unwrap();
    let (run, out) = (home.join("run"), home.join("out"));
    for d in [&home, &run, &out] {
        std::fs::create_dir_all(d).unwrap();
        chown(d, Some(USER), Some(USER)).unwrap();
        std::fs::set_permissions(d, std::fs::Permissions::from_mode(0o700)).unwrap();
    }
    // The build folder may be closed to other users (a CI clone under a 0700 folder):
    // the user runs its own copy of daq.
    let daq_bin = home.join("daq");
    std::fs::copy(DAQ, &daq_bin).unwrap();
    chown(&daq_bin, Some(USER), Some(USER)).unwrap();
    let mut daq = Reap(
        Command::new(&daq_bin)
            .args([
                "record",
                "--sim",
                "--no-expert",
                "--no-tui",
                "--session",
                "taken",
            ])
            .args(["--out", out.to_str().unwrap()])
            .env("XDG_RUNTIME_DIR", &run)
            .env("RUST_LOG", "warn")
            .uid(USER)
            .gid(USER)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let sock = out.join("taken/control.sock");
    let end = Instant::now() + Duration::from_secs(30);
    while !sock.exists() {
        if let Some(st) = daq.0.try_wait().unwrap() {
            let mut e = String::new();
            std::io::Read::read_to_string(daq.0.stderr.as_mut().unwrap(), &mut e).unwrap();
            panic!("daq exited ({st}) instead of using the runtime folder: {e}");
        }
        assert!(Instant::now() < end, "no control socket");
        std::thread::sleep(Duration::from_millis(50));
    }
    let rings = run.join("forceact");
    let m = std::fs::metadata(&rings).unwrap();
    assert_eq!((m.uid(), m.mode() & 0o777), (USER, 0o700));
    let n = std::fs::read_dir(&rings).unwrap().count();
    assert!(n >= 5, "{n} rings in {}", rings.display());
    // Nothing went into the planted folder, and rings.json names the real paths.
    assert_eq!(std::fs::read_dir(&planted).unwrap().count(), 0);
    let listed = std::fs::read_to_string(out.join("taken/rings.json")).unwrap();
    assert!(listed.contains(rings.to_str().unwrap()), "{listed}");
    assert_eq!(ask(&sock, "quit"), "ok quitting");
    assert!(daq.0.wait().unwrap().success());
}
