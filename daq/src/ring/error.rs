use std::path::PathBuf;

/// Why a ring could not be created or attached. Every message names the ring file and
/// what to do about it.
#[derive(Debug, thiserror::Error)]
pub enum RingError {
    #[error("ring {path}: cannot create it: {source}; check that the directory exists, is writable, and has space (for /dev/shm: `df -h /dev/shm`)")]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("ring {path}: another producer (pid {pid}) is running and owns it; stop that process or use another session name")]
    InUse { path: PathBuf, pid: u64 },
    #[error("ring {path}: cannot open it: {source}; is the producer (daq) running, with the same session name and ring directory?")]
    Open {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "ring {path}: not a forceact ring ({why}); the file is foreign or still being created"
    )]
    NotARing { path: PathBuf, why: String },
    #[error("ring {path}: layout version {found}, this program understands {expected}; run producer and reader from the same forceact release")]
    Version {
        path: PathBuf,
        found: u64,
        expected: u64,
    },
    #[error("ring {path}: holds {found_kind} with type id {found:#x} and element size {found_size} B, but this reader expects {expected_name} (id {expected:#x}, {expected_size} B); attach to the right stream, or rebuild both sides from one release")]
    Type {
        path: PathBuf,
        found_kind: &'static str,
        found: u64,
        found_size: u64,
        expected_name: &'static str,
        expected: u64,
        expected_size: u64,
    },
    #[error("ring {path}: inconsistent header ({why}); the file is damaged, remove it and restart the producer")]
    Geometry { path: PathBuf, why: String },
    #[error("invalid ring parameters: {0}")]
    Parameters(String),
    #[error("ring folder {path}: {why}; rings must live in a folder only their user can write (the default, /dev/shm/forceact-<uid>, is made so; if another user took that name, run from a login with $XDG_RUNTIME_DIR or set session.ring_dir)")]
    UnsafeDir { path: PathBuf, why: String },
    #[error("ring {path}: {why}; only rings of this user (or root) are attached, so no other local user can feed or command through one")]
    NotOwned { path: PathBuf, why: String },
}
