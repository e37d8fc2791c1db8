//! Only the owner's processes read rings or command an arm. Rings live in a folder of
//! their user's that no one else can write (`/dev/shm/forceact-<uid>`, made 0700), and a
//! reader attaches only to a regular file of its own user (or root) that no one else can
//! write. Before, another local user could create a session's command ring in the
//! world-writable `/dev/shm` before the runner and have its commands sent to the arm.
//!
//! The cases with a second user need root (to chown, and to run a process as `nobody`);
//! elsewhere they are skipped with the reason printed.

use daq::ring::{check_private_dir, default_dir, Producer, Reader, RingError, ShmAccess, Start};
use schemas::CommandSample;
use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::Command;

const NOBODY: u32 = 65534;

fn is_root() -> bool {
    // SAFETY: geteuid(2) cannot fail.
    unsafe { libc::geteuid() == 0 }
}

struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        let p = std::env::temp_dir().join(format!("fa-own-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o700)).unwrap();
        TempDir(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[test]
fn the_default_ring_folder_is_private_and_shared_folders_are_refused() {
    let d = default_dir();
    // Creating a ring makes the folder if needed, 0700.
    let path = d.join(format!("forceact-own-test-{}", std::process::id()));
    let p = Producer::<CommandSample>::create(&path, 8, ShmAccess::default()).unwrap();
    let mode = std::fs::metadata(&d).unwrap().permissions().mode() & 0o7777;
    assert_eq!(mode & 0o022, 0, "{} has mode {mode:o}", d.display());
    drop(p);
    // /dev/shm and /tmp are writable by everyone: no place for rings.
    for shared in ["/dev/shm", "/tmp"] {
        let e = Producer::<CommandSample>::create(
            PathBuf::from(shared).join(format!("forceact.t{}.commands", std::process::id())),
            8,
            ShmAccess::default(),
        )
        .err()
        .unwrap_or_else(|| panic!("a ring was created in {shared}"));
        assert!(matches!(e, RingError::UnsafeDir { .. }), "{e}");
        assert!(
            e.to_string().contains("other users can create files"),
            "{e}"
        );
    }
    // A symbolic link in place of the folder is refused too.
    let t = TempDir::new("link");
    let link = t.0.join("rings");
    std::os::unix::fs::symlink("/tmp", &link).unwrap();
    assert!(check_private_dir(&link)
        .unwrap_err()
        .contains("symbolic link"));
}

#[test]
fn a_reader_attaches_only_to_rings_of_its_own_user() {
    let t = TempDir::new("reader");
    let path = t.0.join("commands");
    let _p = Producer::<CommandSample>::create(&path, 8, ShmAccess::default()).unwrap();
    Reader::<CommandSample>::open(&path, Start::Next).unwrap();
    // Writable by others: refused.
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o666)).unwrap();
    let e = Reader::<CommandSample>::open(&path, Start::Next)
        .err()
        .unwrap();
    assert!(matches!(e, RingError::NotOwned { .. }), "{e}");
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
    // Through a symbolic link: refused (the link could point anywhere).
    let link = t.0.join("link");
    std::os::unix::fs::symlink(&path, &link).unwrap();
    assert!(Reader::<CommandSample>::open(&link, Start::Next).is_err());
    if !is_root() {
        eprintln!("SKIPPED: a ring of another user needs root to chown (not root here)");
        return;
    }
    // Another user's ring (as the attacker would plant it): refused.
    std::os::unix::fs::chown(&path, Some(NOBODY), Some(NOBODY)).unwrap();
    let e = Reader::<CommandSample>::open(&path, Start::Next)
        .err()
        .unwrap();
    assert!(matches!(e, RingError::NotOwned { .. }), "{e}");
    assert!(e.to_string().contains("owned by uid 65534"), "{e}");
}

#[test]
fn another_user_cannot_plant_a_ring_in_the_ring_folder() {
    if !is_root() {
        eprintln!("SKIPPED: running a process as another user needs root (not root here)");
        return;
    }
    let d = default_dir();
    daq::ring::ensure_private_dir(&d).unwrap();
    let planted = d.join(format!("forceact.t{}.commands", std::process::id()));
    // `nobody` tries what the attack did: create the session's command ring.
    let mut c = Command::new("/bin/sh");
    c.arg("-c").arg(format!("echo x > '{}'", planted.display()));
    // SAFETY: setgid/setuid are async-signal-safe; nothing else runs before exec.
    unsafe {
        c.pre_exec(|| {
            if libc::setgid(NOBODY) != 0 || libc::setuid(NOBODY) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let st = c.status().unwrap();
    assert!(!st.success(), "nobody created {}", planted.display());
    assert!(!planted.exists());
}

/// With a session group, a reader also trusts a ring that a member made for the group,
/// and still nothing else: not a member's ring outside the group, not a ring given to
/// the group by someone outside it.
#[test]
fn a_reader_trusts_another_users_ring_only_through_the_session_group() {
    if !is_root() {
        eprintln!("SKIPPED: rings of other users need root to chown (not root here)");
        return;
    }
    let t = TempDir::new("trust");
    let path = t.0.join("wrench");
    let nogroup = ShmAccess {
        group: Some(NOBODY),
    };
    let _p = Producer::<CommandSample>::create(&path, 8, nogroup).unwrap();
    let open = |trust| Reader::<CommandSample>::open_trusting(&path, Start::Next, trust);
    // nobody's ring for nogroup (nobody's primary group).
    std::os::unix::fs::chown(&path, Some(NOBODY), Some(NOBODY)).unwrap();
    assert!(matches!(
        open(ShmAccess::default()),
        Err(RingError::NotOwned { .. })
    ));
    open(nogroup).unwrap();
    // Given to the group by a user outside it (uid 65533 has no account).
    std::os::unix::fs::chown(&path, Some(NOBODY - 1), Some(NOBODY)).unwrap();
    let e = open(nogroup).err().unwrap();
    assert!(e.to_string().contains("session's group 65534"), "{e}");
    // A member's ring that does not carry the group.
    std::os::unix::fs::chown(&path, Some(NOBODY), Some(0)).unwrap();
    assert!(open(nogroup).is_err());
}
