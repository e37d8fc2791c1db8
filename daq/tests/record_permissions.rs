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

/// Another local user cannot drive a session: the socket's mode stops them at
/// `connect`, and if a lab loosens the modes (a shared folder, a chmod), the peer's
/// credentials still do. Needs root (to run the client as `nobody`); skipped elsewhere.
#[test]
fn another_user_cannot_drive_the_session_even_through_a_loosened_socket() {
    // SAFETY: geteuid(2) cannot fail.
    if unsafe { libc::geteuid() } != 0 {
        println!("SKIPPED: needs root to run a client as another user");
        return;
    }
    let mut s = common::start_sim_session("perm-user", |_| {});
    let (dir, sock) = (s.dir.clone(), s.sock.clone());
    // A client as `nobody` (uid 65534).
    let as_nobody = |line: &str| common::ask_as(65534, 65534, &sock, line);
    // As daq made them: the folder (0750) is closed to others.
    let r = as_nobody("start");
    assert!(
        r.starts_with("oserror 13"),
        "nobody reached the socket: {r}"
    );
    // Loosened by hand: folder 0755, socket 0666. The credentials refuse the request.
    for p in [s.out.0.as_path(), dir.as_path()] {
        std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    std::fs::set_permissions(&sock, std::fs::Permissions::from_mode(0o666)).unwrap();
    let r = as_nobody("start");
    assert_eq!(r, "error: this session belongs to another user");
    // Nothing was started; the owner still drives it.
    assert!(ask(&sock, "start").starts_with("ok started episode 0"));
    assert!(ask(&sock, "stop").starts_with("ok stopped episode 0"));
    assert_eq!(ask(&sock, "quit"), "ok quitting");
    assert!(s.daq.0.wait().unwrap().success());
}
