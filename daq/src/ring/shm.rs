//! Ring files under `/dev/shm/forceact-<uid>`: created by the producer with owner-only
//! write access in a folder only its user can write, opened read-only by readers, who
//! check the file's owner and mode, then its header against what they expect.

use super::error::RingError;
use super::layout::*;
use super::region::Region;
use super::sync::Ordering;
use std::ffi::{CStr, CString};
use std::fs::{File, OpenOptions, Permissions};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::Path;

/// Who may read a ring file (for a producer), or whose rings to trust (for a reader).
/// Only the producer ever writes it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ShmAccess {
    /// Also let this group read the ring (mode 0640 instead of 0600, the folder 0750);
    /// a reader trusts rings of this group's members.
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

/// Makes `dir` (mode 0700, or 0750 for a group) if it is missing, and checks that it is
/// a real folder of this user that no one else can write: else another user could plant
/// or lock files under the predictable ring names. With a group, the folder is given to
/// it so its members can reach the rings (they still cannot write there).
pub fn ensure_private_dir(dir: &Path) -> Result<(), RingError> {
    open_private_dir(dir, ShmAccess::default()).map(drop)
}

/// Why an existing `dir` is no place for rings, if it is not (see [`ensure_private_dir`]).
pub fn check_private_dir(dir: &Path) -> Result<(), String> {
    let fd = open_dir(dir).map_err(|e| dir_open_why(&e))?;
    check_dir_fd(&fd).map(drop)
}

/// The folder itself, never a symbolic link planted in its place; every check and every
/// file made afterwards goes through this descriptor, so a swap after the check changes
/// nothing.
fn open_dir(dir: &Path) -> std::io::Result<OwnedFd> {
    let c = CString::new(dir.as_os_str().as_bytes())
        .map_err(|_| std::io::Error::from(std::io::ErrorKind::InvalidInput))?;
    // SAFETY: a valid C string; open(2) only reads it.
    let fd = unsafe {
        libc::open(
            c.as_ptr(),
            libc::O_RDONLY | libc::O_DIRECTORY | libc::O_NOFOLLOW | libc::O_CLOEXEC,
        )
    };
    if fd < 0 {
        return Err(std::io::Error::last_os_error());
    }
    // SAFETY: a descriptor open(2) just returned, owned by nobody else.
    Ok(unsafe { OwnedFd::from_raw_fd(fd) })
}

fn dir_open_why(e: &std::io::Error) -> String {
    match e.raw_os_error() {
        Some(libc::ELOOP) | Some(libc::ENOTDIR) => {
            "not a folder (a symbolic link or a file)".into()
        }
        _ => e.to_string(),
    }
}

fn fstat(fd: &impl AsRawFd) -> std::io::Result<libc::stat> {
    // SAFETY: an all-zero stat is a valid out-parameter; the descriptor is open.
    let mut st: libc::stat = unsafe { std::mem::zeroed() };
    if unsafe { libc::fstat(fd.as_raw_fd(), &mut st) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(st)
}

fn check_dir_fd(fd: &OwnedFd) -> Result<libc::stat, String> {
    let st = fstat(fd).map_err(|e| e.to_string())?;
    if st.st_uid != euid() {
        return Err(format!(
            "owned by uid {}, not by this user (uid {})",
            st.st_uid,
            euid()
        ));
    }
    if st.st_mode & 0o022 != 0 {
        return Err(format!(
            "mode {:o}: other users can create files in it",
            st.st_mode & 0o7777
        ));
    }
    Ok(st)
}

/// [`ensure_private_dir`], keeping the folder's descriptor for the files made in it.
fn open_private_dir(dir: &Path, access: ShmAccess) -> Result<OwnedFd, RingError> {
    let unsafe_dir = |why: String| RingError::UnsafeDir {
        path: dir.to_owned(),
        why,
    };
    let mode = if access.group.is_some() { 0o750 } else { 0o700 };
    match std::fs::DirBuilder::new().mode(mode).create(dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(unsafe_dir(format!("cannot create it: {e}"))),
    }
    let fd = open_dir(dir).map_err(|e| unsafe_dir(dir_open_why(&e)))?;
    let st = check_dir_fd(&fd).map_err(unsafe_dir)?;
    if let Some(gid) = access.group {
        // The group may enter (to open the rings it may read) but never write.
        let want = (st.st_mode & 0o7777 & !0o022) | 0o050;
        // SAFETY: an open descriptor of a folder this user owns (checked above).
        let ok = (st.st_gid == gid || unsafe { libc::fchown(fd.as_raw_fd(), u32::MAX, gid) } == 0)
            && (st.st_mode & 0o7777 == want
                || unsafe { libc::fchmod(fd.as_raw_fd(), want as libc::mode_t) } == 0);
        if !ok {
            return Err(unsafe_dir(format!(
                "cannot give it to group {gid}: {}",
                std::io::Error::last_os_error()
            )));
        }
    }
    Ok(fd)
}

/// Opens `name` inside the folder `dir` without following a symbolic link.
fn open_at(dir: &OwnedFd, name: &CStr, flags: libc::c_int, mode: u32) -> std::io::Result<File> {
    // SAFETY: an open folder descriptor and a valid C string.
    let fd = unsafe {
        libc::openat(
            dir.as_raw_fd(),
            name.as_ptr(),
            flags | libc::O_NOFOLLOW | libc::O_CLOEXEC,
            mode as libc::c_uint,
        )
    };
    if fd < 0 {
        return Err(std::io::Error::last_os_error());
    }
    // SAFETY: a descriptor openat(2) just returned, owned by nobody else.
    Ok(File::from(unsafe { OwnedFd::from_raw_fd(fd) }))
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
/// opens `path` always finds a complete header. Both names are reached through the
/// checked folder's descriptor ([`open_private_dir`]).
pub(crate) fn create(path: &Path, geo: &Geometry, access: ShmAccess) -> Result<Region, RingError> {
    let create_err = |source| RingError::Create {
        path: path.to_owned(),
        source,
    };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let dirfd = open_private_dir(dir, access)?;
    let name = path
        .file_name()
        .and_then(|n| CString::new(n.as_bytes()).ok())
        .ok_or_else(|| create_err(std::io::Error::from(std::io::ErrorKind::InvalidInput)))?;
    if let Ok(old) = open_at(&dirfd, &name, libc::O_RDONLY, 0) {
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
    let tmp = tmp_name(&name);
    let file = open_at(
        &dirfd,
        &tmp,
        libc::O_RDWR | libc::O_CREAT | libc::O_EXCL,
        access.mode(),
    )
    .map_err(create_err)?;
    let cleanup = |e: std::io::Error| {
        // SAFETY: an open folder descriptor and a valid C string.
        unsafe { libc::unlinkat(dirfd.as_raw_fd(), tmp.as_ptr(), 0) };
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
    // SAFETY: an open folder descriptor (both ends) and valid C strings.
    let rc = unsafe {
        libc::renameat(
            dirfd.as_raw_fd(),
            tmp.as_ptr(),
            dirfd.as_raw_fd(),
            name.as_ptr(),
        )
    };
    if rc != 0 {
        return Err(cleanup(std::io::Error::last_os_error()));
    }
    Ok(region)
}

fn tmp_name(name: &CStr) -> CString {
    let mut t = name.to_bytes().to_vec();
    t.extend_from_slice(format!(".tmp{}", std::process::id()).as_bytes());
    CString::new(t).expect("a file name has no NUL")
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
///
/// A ring is trusted if this user or root made it, or, with `trust.group`, a member of
/// that group whose file carries the group (only members can give a file to a group).
pub(crate) fn open(
    path: &Path,
    expect: &Expect,
    trust: ShmAccess,
) -> Result<(Region, Geometry), RingError> {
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
    let by_group = |gid: u32| meta.gid() == gid && super::group::in_group(meta.uid(), gid);
    if meta.uid() != euid() && meta.uid() != 0 && !trust.group.is_some_and(by_group) {
        return Err(not_owned(match trust.group {
            None => format!(
                "owned by uid {}, not by this user (uid {})",
                meta.uid(),
                euid()
            ),
            Some(g) => format!(
                "owned by uid {} (group {}), neither this user (uid {}) nor a member of \
                 the session's group {g} whose file carries it",
                meta.uid(),
                meta.gid(),
                euid()
            ),
        }));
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
