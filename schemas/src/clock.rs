//! Clock conventions.
//!
//! Every sample is stamped once, on arrival, with `CLOCK_MONOTONIC` nanoseconds
//! ([`mono_now_ns`]). That clock never jumps, and it is the same clock in every process
//! of the machine, so rings can be compared across processes. MCAP `log_time` is the
//! monotonic stamp plus one [`WallOffset`] taken at session start, so log time is close
//! to Unix time yet never runs backwards; the offset is written into the recording.

use serde::{Deserialize, Serialize};

/// Nanoseconds of `CLOCK_MONOTONIC` now.
#[inline]
pub fn mono_now_ns() -> u64 {
    read_clock(libc::CLOCK_MONOTONIC)
}

/// Nanoseconds of `CLOCK_REALTIME` (Unix time) now.
#[inline]
pub fn wall_now_ns() -> u64 {
    read_clock(libc::CLOCK_REALTIME)
}

#[inline]
fn read_clock(id: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; both clock ids exist on every Linux.
    let rc = unsafe { libc::clock_gettime(id, &mut ts) };
    debug_assert_eq!(rc, 0, "clock_gettime failed");
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// The one mapping from monotonic to wall time used for a whole session.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct WallOffset {
    /// `wall_ns - mono_ns` at the moment of measurement.
    pub offset_ns: i64,
    /// Half the width of the window the two clocks were read in: the offset's uncertainty.
    pub uncertainty_ns: u64,
}

impl WallOffset {
    /// Measures the offset, keeping the tightest of a few monotonic/realtime/monotonic
    /// brackets so a preemption between two reads does not skew it.
    pub fn measure() -> Self {
        let mut best: Option<WallOffset> = None;
        for _ in 0..16 {
            let a = mono_now_ns();
            let w = wall_now_ns();
            let b = mono_now_ns();
            let mid = a + (b - a) / 2;
            let cand = WallOffset {
                offset_ns: w as i64 - mid as i64,
                uncertainty_ns: (b - a).div_ceil(2),
            };
            if best.is_none_or(|x| cand.uncertainty_ns < x.uncertainty_ns) {
                best = Some(cand);
            }
        }
        best.expect("16 measurements were taken")
    }

    /// Wall-clock nanoseconds for a monotonic stamp (saturating at 0).
    #[inline]
    pub fn to_wall_ns(self, mono_ns: u64) -> u64 {
        (mono_ns as i64).saturating_add(self.offset_ns).max(0) as u64
    }
}

/// Splits nanoseconds into the ROS 2 `builtin_interfaces/Time` pair (sec, nanosec).
#[inline]
pub fn ros_time(ns: u64) -> (i32, u32) {
    ((ns / 1_000_000_000) as i32, (ns % 1_000_000_000) as u32)
}

/// Puts the calling thread under `SCHED_FIFO` at `priority` (clamped to 1–99), so that on a
/// loaded machine it preempts everything on the normal scheduler when it wakes. Only for
/// threads that block between events (a socket read, a timed sleep): a spinning FIFO thread
/// would own its core. Fails without `CAP_SYS_NICE` or an `RLIMIT_RTPRIO` allowing it.
pub fn set_thread_realtime(priority: i32) -> std::io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority.clamp(1, 99),
    };
    // SAFETY: plain syscall on the calling thread with a valid parameter struct.
    let r = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::from_raw_os_error(r))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_does_not_go_back() {
        let mut prev = mono_now_ns();
        for _ in 0..10_000 {
            let now = mono_now_ns();
            assert!(now >= prev);
            prev = now;
        }
    }

    #[test]
    fn offset_maps_to_current_wall_time() {
        let off = WallOffset::measure();
        let mapped = off.to_wall_ns(mono_now_ns());
        let wall = wall_now_ns();
        // Both are "now" to within scheduling noise; a wrong sign or unit would be off
        // by decades.
        assert!(mapped.abs_diff(wall) < 50_000_000, "{mapped} vs {wall}");
    }

    #[test]
    fn ros_time_splits() {
        assert_eq!(ros_time(1_500_000_001), (1, 500_000_001));
        assert_eq!(ros_time(0), (0, 0));
    }
}
