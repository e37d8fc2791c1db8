//! The rings a running rig publishes, as a contract between their producer (`daq`) and
//! every other process that attaches (the policy runner, a second monitor, tests): the
//! stream names and the path of each ring, `<ring dir>/forceact.<session>.<stream>`.
//!
//! A name is built and parsed in one place ([`Stream::name`], [`Stream::parse`]), so a
//! reader cannot spell a stream differently from the rig that creates it.

use crate::samples::{Arm, Eye};
use std::path::{Path, PathBuf};

/// Where rings live unless a rig says otherwise: `/dev/shm/forceact-<uid>`, a folder of
/// this user's that no one else may write. `/dev/shm` itself is writable by every local
/// user, and ring names are predictable: another user could create a session's command
/// ring before the runner (and have its commands sent to the arm) or lock a ring path
/// so that daq cannot start. The same for every process of one user, so daq and the
/// runner agree on it without being told.
///
/// That name can itself be taken first by another user (a file, a link, or a folder
/// that is not this user's). Then, where the login provides one, the private
/// `$XDG_RUNTIME_DIR/forceact` (`/run/user/<uid>`, which no one else can enter) is used
/// instead; every process of the user makes the same choice from the same facts.
/// Without it, the taken name is returned and daq refuses it, saying why.
pub fn default_dir() -> PathBuf {
    // SAFETY: geteuid(2) cannot fail and touches no memory.
    let uid = unsafe { libc::geteuid() };
    let shm = PathBuf::from(format!("/dev/shm/forceact-{uid}"));
    let found = std::fs::symlink_metadata(&shm).ok().map(|m| {
        use std::os::unix::fs::MetadataExt;
        (m.file_type().is_dir(), m.uid(), m.mode())
    });
    choose_dir(shm, found, uid, std::env::var_os("XDG_RUNTIME_DIR"))
}

/// [`default_dir`]'s choice, from what is at the `/dev/shm` name (is a folder, owner,
/// mode) and the runtime folder.
fn choose_dir(
    shm: PathBuf,
    found: Option<(bool, u32, u32)>,
    uid: u32,
    runtime: Option<std::ffi::OsString>,
) -> PathBuf {
    let taken = found.is_some_and(|(dir, owner, mode)| !dir || owner != uid || mode & 0o022 != 0);
    match runtime.filter(|r| taken && Path::new(r).is_absolute()) {
        Some(r) => PathBuf::from(r).join("forceact"),
        None => shm,
    }
}

/// What an arm publishes (one ring each).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ArmStream {
    /// `measured_js`: joint positions, velocities and efforts (with the jaw).
    Measured,
    /// `setpoint_js`: where the arm's controller is going.
    Setpoint,
    /// Operating state (enabled, homed, busy, fault).
    State,
    /// The commands this driver forwarded to the arm (`servo_jp` as sent).
    Sent,
    /// `measured_cp`: the tool tip's pose (ROS 2 transport).
    Pose,
}

impl ArmStream {
    pub const ALL: [ArmStream; 5] = [
        ArmStream::Measured,
        ArmStream::Setpoint,
        ArmStream::State,
        ArmStream::Sent,
        ArmStream::Pose,
    ];

    fn suffix(self) -> &'static str {
        match self {
            ArmStream::Measured => "measured",
            ArmStream::Setpoint => "setpoint",
            ArmStream::State => "state",
            ArmStream::Sent => "sent",
            ArmStream::Pose => "pose",
        }
    }
}

/// One ring of a rig.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Stream {
    /// Episode start/stop/label events (produced by daq's session controller).
    Episode,
    /// The F/T sensor's wrenches.
    Wrench,
    /// One of an arm's streams.
    Arm(Arm, ArmStream),
    /// A camera eye's frame pool.
    Camera(Eye),
    /// The command ring a runner creates and daq relays to the arms.
    Commands,
}

impl Stream {
    /// The name in ring paths and `rings.json`: `wrench`, `psm1.measured`,
    /// `camera.left`, ...
    pub fn name(self) -> String {
        match self {
            Stream::Episode => "episode".into(),
            Stream::Wrench => "wrench".into(),
            Stream::Arm(arm, s) => format!("{}.{}", arm_prefix(arm), s.suffix()),
            Stream::Camera(Eye::Left) => "camera.left".into(),
            Stream::Camera(Eye::Right) => "camera.right".into(),
            Stream::Commands => "commands".into(),
        }
    }

    /// The stream a name stands for.
    pub fn parse(name: &str) -> Option<Stream> {
        Some(match name {
            "episode" => Stream::Episode,
            "wrench" => Stream::Wrench,
            "camera.left" => Stream::Camera(Eye::Left),
            "camera.right" => Stream::Camera(Eye::Right),
            "commands" => Stream::Commands,
            other => {
                let (arm, s) = other.split_once('.')?;
                let arm = [Arm::Psm1, Arm::Psm2]
                    .into_iter()
                    .find(|a| arm_prefix(*a) == arm)?;
                let s = ArmStream::ALL.into_iter().find(|k| k.suffix() == s)?;
                Stream::Arm(arm, s)
            }
        })
    }

    /// `<dir>/forceact.<session>.<stream>`.
    pub fn path(self, dir: &Path, session: &str) -> PathBuf {
        dir.join(format!("forceact.{session}.{}", self.name()))
    }
}

fn arm_prefix(arm: Arm) -> &'static str {
    match arm {
        Arm::Psm1 => "psm1",
        Arm::Psm2 => "psm2",
    }
}

impl std::fmt::Display for Stream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_taken_shm_folder_sends_the_rings_to_the_runtime_folder() {
        let shm = || PathBuf::from("/dev/shm/forceact-1000");
        let run = || Some(std::ffi::OsString::from("/run/user/1000"));
        let ours = Some((true, 1000, 0o40700));
        // Missing, or ours and private: the /dev/shm name.
        assert_eq!(choose_dir(shm(), None, 1000, run()), shm());
        assert_eq!(choose_dir(shm(), ours, 1000, run()), shm());
        // Another user's folder, one others may write, or a file/link: the runtime one.
        let fallback = PathBuf::from("/run/user/1000/forceact");
        for taken in [
            (true, 1001, 0o40700),
            (true, 1000, 0o41777),
            (false, 1000, 0o120777),
        ] {
            assert_eq!(choose_dir(shm(), Some(taken), 1000, run()), fallback);
            // No runtime folder (or a relative one): the taken name, which daq refuses.
            assert_eq!(choose_dir(shm(), Some(taken), 1000, None), shm());
            let rel = Some(std::ffi::OsString::from("run"));
            assert_eq!(choose_dir(shm(), Some(taken), 1000, rel), shm());
        }
    }

    #[test]
    fn names_round_trip_and_match_the_ring_paths() {
        let mut all = vec![
            Stream::Episode,
            Stream::Wrench,
            Stream::Commands,
            Stream::Camera(Eye::Left),
            Stream::Camera(Eye::Right),
        ];
        for arm in [Arm::Psm1, Arm::Psm2] {
            all.extend(ArmStream::ALL.map(|s| Stream::Arm(arm, s)));
        }
        for s in all {
            assert_eq!(Stream::parse(&s.name()), Some(s), "{s}");
        }
        assert_eq!(
            Stream::Arm(Arm::Psm2, ArmStream::Setpoint).path(Path::new("/dev/shm"), "s1"),
            PathBuf::from("/dev/shm/forceact.s1.psm2.setpoint")
        );
        assert_eq!(Stream::parse("psm3.measured"), None);
        assert_eq!(Stream::parse("psm1.other"), None);
        assert_eq!(Stream::parse("psm1"), None);
    }
}
