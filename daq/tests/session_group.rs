//! A session shared with a lab group (`session.group`, `--group`): the group's members
//! read the rings and recordings and drive the control socket; nobody else does, and
//! a user outside the group whose process carries the group's id (the case the file
//! modes alone would let through) is still refused by the peer check.
//!
//! Any user: the modes and groups of what daq makes, with this user's own group.
//! As root: `nogroup` (65534) is the group; `nobody` (65534, primary group nogroup) is a
//! member, uid 65533 (no account) is not. Elsewhere those cases are skipped, saying so.

mod common;

use common::{ask, ask_as, TempDir, DAQ};
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::Path;
use std::process::Command;

fn is_root() -> bool {
    // SAFETY: geteuid(2) cannot fail.
    unsafe { libc::geteuid() == 0 }
}

/// The group the test shares with: nogroup as root (a group root is not in by its
/// own id), else this user's primary group.
fn test_gid() -> u32 {
    if is_root() {
        65534
    } else {
        // SAFETY: getegid(2) cannot fail.
        unsafe { libc::getegid() }
    }
}

fn mode_gid(p: &Path) -> (u32, u32) {
    let m = std::fs::symlink_metadata(p).unwrap();
    (m.mode() & 0o7777, m.gid())
}

/// Reads a file's first 8 bytes as `uid`/`gid`: `ok` or `oserror <errno>`.
fn read_as(uid: u32, gid: u32, path: &Path) -> String {
    let code = format!(
        "try:\n open({:?},'rb').read(8); print('ok')\n\
         except OSError as e:\n print('oserror', e.errno)\n",
        path.to_str().unwrap()
    );
    common::python_as(uid, gid, &code)
}

#[test]
fn a_group_session_gives_the_group_its_files_and_socket_and_nothing_more() {
    let gid = test_gid();
    let rings = TempDir::new("grp-rings");
    let ring_dir = rings.0.join("r");
    let mut s = common::start_sim_session("grp", |cmd| {
        cmd.args(["--group", &gid.to_string()])
            .args(["--ring-dir", ring_dir.to_str().unwrap()]);
    });
    let (dir, sock) = (s.dir.clone(), s.sock.clone());
    assert_eq!(mode_gid(&sock), (0o660, gid), "control socket");
    assert_eq!(mode_gid(&dir), (0o2750, gid), "session folder");
    assert_eq!(mode_gid(&ring_dir), (0o750, gid), "ring folder");
    let ring_files: Vec<_> = std::fs::read_dir(&ring_dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    assert!(ring_files.len() >= 5, "{ring_files:?}");
    for r in &ring_files {
        assert_eq!(mode_gid(r), (0o640, gid), "{}", r.display());
    }
    assert!(ask(&sock, "start").starts_with("ok started episode 0"));
    assert!(ask(&sock, "stop").starts_with("ok stopped episode 0"));

    if is_root() {
        // The lab's parents are the lab's business: open them as a shared folder would be.
        for p in [s.out.0.as_path(), rings.0.as_path()] {
            std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755)).unwrap();
        }
        let (member, outsider) = (65534, 65533);
        // A member drives the session and reads rings and recordings.
        let r = ask_as(member, gid, &sock, "status");
        assert!(r.contains("\"state\""), "{r}");
        assert_eq!(read_as(member, gid, &ring_files[0]), "ok");
        assert_eq!(read_as(member, gid, &dir.join("session.json")), "ok");
        // An outsider is stopped by the modes...
        assert_eq!(ask_as(outsider, outsider, &sock, "status"), "oserror 13");
        assert_eq!(read_as(outsider, outsider, &ring_files[0]), "oserror 13");
        assert_eq!(
            read_as(outsider, outsider, &dir.join("session.json")),
            "oserror 13"
        );
        // ...and, carrying the group's id without being in it, by the credentials.
        assert_eq!(
            ask_as(outsider, gid, &sock, "start"),
            "error: this session belongs to another user"
        );
    } else {
        println!(
            "SKIPPED (member and outsider cases): running a client as another user needs root"
        );
    }
    assert_eq!(ask(&sock, "quit"), "ok quitting");
    assert!(s.daq.0.wait().unwrap().success());
    // Every file daq wrote in the session folder is the group's, and no one else's.
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let (m, g) = mode_gid(&e.path());
        assert_eq!(
            (m & 0o027, g),
            (0, gid),
            "{}: mode {m:o}",
            e.path().display()
        );
    }
}

#[test]
fn a_group_that_does_not_exist_or_does_not_have_this_user_is_refused_by_name() {
    let t = TempDir::new("grp-check");
    let rig = t.0.join("rig.toml");
    let check = |text: &str| {
        std::fs::write(&rig, text).unwrap();
        let o = Command::new(DAQ)
            .args(["check", "--rig", rig.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let e = check("[session]\ngroup = \"no-such-group-fa\"\n");
    // The parse error names the line of the key and the missing group.
    assert!(
        e.contains("line 2") && e.contains("no group") && e.contains("no-such-group-fa"),
        "{e}"
    );
    if is_root() {
        println!("SKIPPED (not a member): root is in every group");
        return;
    }
    // A group this user is not in: nogroup (65534) has no members but nobody.
    let e = check("[session]\ngroup = 65534\n");
    assert!(e.contains("is not a member"), "{e}");
    let o = Command::new(DAQ)
        .args(["record", "--sim", "--no-tui", "--group", "65534"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--group"));
}
