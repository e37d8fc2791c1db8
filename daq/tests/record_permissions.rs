//! What `daq record` creates belongs to its owner (and the lab's group), whatever the
//! umask: started at umask 000, the session folder is 0750, its files 0640 and the
//! control socket 0600, so no other local user can read a recording or drive a session.

mod common;

use common::ask;
use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::CommandExt;
use std::path::Path;

fn mode(p: &Path) -> u32 {
    std::fs::metadata(p).unwrap().permissions().mode() & 0o7777
}

#[test]
fn a_session_started_at_umask_000_is_private_to_owner_and_group() {
    let mut s = common::start_sim_session("perm", |cmd| {
        // SAFETY: umask(2) is async-signal-safe; nothing else runs between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                libc::umask(0);
                Ok(())
            });
        }
    });
    let (dir, sock) = (s.dir.clone(), s.sock.clone());
    assert_eq!(mode(&sock), 0o600, "control socket");
    assert_eq!(mode(&dir), 0o750, "session folder");
    assert!(ask(&sock, "start").starts_with("ok started episode 0"));
    assert!(ask(&sock, "stop").starts_with("ok stopped episode 0"));
    assert_eq!(ask(&sock, "quit"), "ok quitting");
    assert!(s.daq.0.wait().unwrap().success());
    let mut files = 0;
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let m = mode(&e.path());
        assert_eq!(m & 0o027, 0, "{}: mode {m:o}", e.path().display());
        files += 1;
    }
    assert!(files >= 3, "session.json, rings.json and the episode");
    assert_eq!(mode(&dir.join("session.json")), 0o640);
}
