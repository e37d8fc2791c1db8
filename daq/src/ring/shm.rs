//! Ring files under `/dev/shm/forceact-<uid>`: created by the producer with owner-only
//! write access in a folder only its user can write, opened read-only by readers, who
//! check the file's owner and mode, then its header against what they expect.

use super::error::RingError;
use super::layout::*;
use super::region::Region;
use super::sync::Ordering;
use std::fs::{File, OpenOptions, Permissions};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// Who may read a ring file. Only the producer ever writes it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ShmAccess {
    /// Also let this group read the ring (mode 0640 instead of 0600).
    pub group: Option<u32>,
}

impl ShmAccess {
    fn mode(&self) -> u32 {
        if self.group.is_some() {
            0o640
        } else {
            0o600
        }
    }
}

pub use schemas::rings::default_dir;

fn euid() -> u32 {
    // SAFETY: geteuid(2) cannot fail and touches no memory.
    unsafe { libc::geteuid() }
}

/// Makes `dir` (mode 0700) if it is missing, and checks that it is a real folder of
/// this user that no one else can write: else another user could plant or lock files
/// under the predictable ring names.
pub fn ensure_private_dir(dir: &Path) -> Result<(), RingError> {
    let unsafe_dir = |why: String| RingError::UnsafeDir {
        path: dir.to_owned(),
        why,
    };
    match std::fs::DirBuilder::new().mode(0o700).create(dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(unsafe_dir(format!("cannot create it: {e}"))),
    }
    check_private_dir(dir).map_err(unsafe_dir)
}

/// Why an existing `dir` is no place for rings, if it is not (see [`ensure_private_dir`]).
pub fn check_private_dir(dir: &Path) -> Result<(), String> {
    let m = std::fs::symlink_metadata(dir).map_err(|e| e.to_string())?;
    if !m.file_type().is_dir() {
        return Err("not a folder (a symbolic link or a file)".into());
    }
    if m.uid() != euid() {
        return Err(format!(
            "owned by uid {}, not by this user (uid {})",
            m.uid(),
            euid()
        ));
    }
    if m.mode() & 0o022 != 0 {
        return Err(format!(
            "mode {:o}: other users can create files in it",
            m.mode() & 0o7777
        ));
    }
    Ok(())
}

/// Tries to take the producer's exclusive lock; false if another process holds it.
fn try_lock(file: &File) -> std::io::Result<bool> {
    // SAFETY: a valid open descriptor; flock has no memory effects.
    let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if rc == 0 {
        return Ok(true);
    }
    let err = std::io::Error::last_os_error();
    if err.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(false)
    } else {
        Err(err)
    }
}

/// Creates (or replaces a dead producer's) ring file and maps it read-write.
///
/// The file is built under a temporary name and renamed into place, so a reader that
/// opens `path` always finds a complete header.
pub(crate) fn create(path: &Path, geo: &Geometry, access: ShmAccess) -> Result<Region, RingError> {
    let create_err = |source| RingError::Create {
        path: path.to_owned(),
        source,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        ensure_private_dir(dir)?;
    }
    if let Ok(old) = File::open(path) {
        if !try_lock(&old).map_err(create_err)? {
            let pid = pid_of(&old).unwrap_or(0);
            return Err(RingError::InUse {
                path: path.to_owned(),
                pid,
            });
        }
        // Unlocked: its producer is gone. The rename below replaces it; readers still
        // mapping the old file see its heartbeat stop.
    }
    let tmp = tmp_name(path);
    let file = OpenOptions::new()
        .read(true)
        .write(true)
        .create_new(true)
        .mode(access.mode())
        .open(&tmp)
        .map_err(create_err)?;
    let cleanup = |e: std::io::Error| {
        let _ = std::fs::remove_file(&tmp);
        create_err(e)
    };
    // The umask may have narrowed the mode; set it exactly.
    file.set_permissions(Permissions::from_mode(access.mode()))
        .map_err(cleanup)?;
    if let Some(gid) = access.group {
        std::os::unix::fs::fchown(&file, None, Some(gid)).map_err(cleanup)?;
    }
    if !try_lock(&file).map_err(cleanup)? {
        return Err(cleanup(std::io::Error::other("lock taken on a fresh file")));
    }
    let bytes = geo.total_words() as u64 * 8;
    file.set_len(bytes).map_err(cleanup)?;
    // Touch every page now so a full /dev/shm fails here, not with SIGBUS in a driver.
    prefault(&file, bytes).map_err(cleanup)?;
    let map = memmap2::MmapOptions::new()
        .len(bytes as usize)
        .map_raw(&file)
        .map_err(cleanup)?;
    let region = Region::shm(map, file);
    geo.write_header(
        region.words(),
        std::process::id() as u64,
        schemas::clock::mono_now_ns(),
    );
    std::fs::rename(&tmp, path).map_err(cleanup)?;
    Ok(region)
}

fn tmp_name(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_owned();
    name.push(format!(".tmp{}", std::process::id()));
    path.with_file_name(name)
}

/// Reserves the file's blocks (tmpfs allocates on first write).
fn prefault(file: &File, bytes: u64) -> std::io::Result<()> {
    // SAFETY: a valid descriptor; posix_fallocate only reads its arguments.
    let rc = unsafe { libc::posix_fallocate(file.as_raw_fd(), 0, bytes as libc::off_t) };
    if rc == 0 || rc == libc::EOPNOTSUPP || rc == libc::EINVAL {
        Ok(())
    } else {
        Err(std::io::Error::from_raw_os_error(rc))
    }
}

fn pid_of(file: &File) -> Option<u64> {
    let map = unsafe { memmap2::MmapOptions::new().map(file) }.ok()?;
    let w = map.get(W_PID * 8..W_PID * 8 + 8)?;
    Some(u64::from_ne_bytes(w.try_into().ok()?))
}

/// What a reader expects to find in a header.
pub(crate) struct Expect {
    pub kind: RingKind,
    pub type_id: u32,
    pub type_name: &'static str,
    pub elem_size: u32,
}

/// Opens a ring file read-only and checks its header against `expect`.
pub(crate) fn open(path: &Path, expect: &Expect) -> Result<(Region, Geometry), RingError> {
    // Not through a symbolic link: the file itself is checked below.
    let file = OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW)
        .open(path)
        .map_err(|source| RingError::Open {
            path: path.to_owned(),
            source,
        })?;
    let meta = file.metadata().map_err(|source| RingError::Open {
        path: path.to_owned(),
        source,
    })?;
    let not_owned = |why: String| RingError::NotOwned {
        path: path.to_owned(),
        why,
    };
    if meta.uid() != euid() && meta.uid() != 0 {
        return Err(not_owned(format!(
            "owned by uid {}, not by this user (uid {})",
            meta.uid(),
            euid()
        )));
    }
    if meta.mode() & 0o022 != 0 {
        return Err(not_owned(format!(
            "mode {:o}: other users could write it",
            meta.mode() & 0o7777
        )));
    }
    if !meta.file_type().is_file() {
        return Err(not_owned("not a regular file".into()));
    }
    let len = meta.len();
    let not_a_ring = |why: String| RingError::NotARing {
        path: path.to_owned(),
        why,
    };
    if len < (HEADER_WORDS * 8) as u64 {
        return Err(not_a_ring(format!("{len} bytes, shorter than a header")));
    }
    let map = memmap2::MmapOptions::new()
        .map_raw_read_only(&file)
        .map_err(|source| RingError::Open {
            path: path.to_owned(),
            source,
        })?;
    let region = Region::shm(map, file);
    let geo = check_header(path, &region, expect, len)?;
    Ok((region, geo))
}

fn check_header(
    path: &Path,
    region: &Region,
    expect: &Expect,
    file_len: u64,
) -> Result<Geometry, RingError> {
    let w = region.words();
    let r = |i: usize| w[i].load(Ordering::Relaxed);
    if w[W_MAGIC].load(Ordering::Acquire) != MAGIC {
        return Err(RingError::NotARing {
            path: path.to_owned(),
            why: "bad magic".into(),
        });
    }
    if r(W_VERSION) != LAYOUT_VERSION {
        return Err(RingError::Version {
            path: path.to_owned(),
            found: r(W_VERSION),
            expected: LAYOUT_VERSION,
        });
    }
    let kind = r(W_KIND);
    if kind != expect.kind as u64
        || r(W_TYPE_ID) != expect.type_id as u64
        || r(W_ELEM_SIZE) != expect.elem_size as u64
    {
        return Err(RingError::Type {
            path: path.to_owned(),
            found_kind: match kind {
                1 => "samples",
                2 => "frames",
                _ => "an unknown kind of ring",
            },
            found: r(W_TYPE_ID),
            found_size: r(W_ELEM_SIZE),
            expected_name: expect.type_name,
            expected: expect.type_id as u64,
            expected_size: expect.elem_size as u64,
        });
    }
    let geo = Geometry {
        kind: expect.kind,
        type_id: expect.type_id,
        elem_size: expect.elem_size,
        capacity: r(W_CAPACITY),
        slot_words: r(W_SLOT_WORDS),
        payload_bytes: r(W_PAYLOAD_BYTES),
    };
    let bad = |why: String| RingError::Geometry {
        path: path.to_owned(),
        why,
    };
    if geo.capacity < 2 || !geo.capacity.is_power_of_two() || geo.capacity > 1 << 32 {
        return Err(bad(format!("capacity {}", geo.capacity)));
    }
    if geo.slot_words != slot_words(expect.kind, expect.elem_size as usize, geo.payload_bytes) {
        return Err(bad(format!(
            "{} words per slot for {} payload bytes",
            geo.slot_words, geo.payload_bytes
        )));
    }
    let need = geo
        .capacity
        .checked_mul(geo.slot_words)
        .and_then(|s| s.checked_add(HEADER_WORDS as u64))
        .and_then(|s| s.checked_mul(8));
    match need {
        Some(need) if need <= file_len && need as usize <= region.words().len() * 8 => Ok(geo),
        _ => Err(bad(format!("file is {file_len} bytes, header needs more"))),
    }
}

/// True if `path` still names the same file as `file` (no newer producer replaced it).
pub(crate) fn same_file(path: &Path, file: &File) -> bool {
    match (std::fs::metadata(path), file.metadata()) {
        (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
        _ => false,
    }
}
