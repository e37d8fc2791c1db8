//! Pacing of the periodic threads against absolute deadlines.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

static REFUSED: AtomicBool = AtomicBool::new(false);

/// First thing in a thread that stands for hardware: take `priority` (`SCHED_FIFO`,
/// 0 = stay on the normal scheduler). A refusal is logged once and the thread runs on.
pub fn enter_device_thread(priority: i32) {
    if priority <= 0 {
        return;
    }
    if let Err(e) = schemas::clock::set_thread_realtime(priority) {
        if !REFUSED.swap(true, Ordering::Relaxed) {
            tracing::warn!(
                "simulated devices stay on the normal scheduler: SCHED_FIFO {priority} \
                 refused ({e}); they may be late when the machine is busy"
            );
        }
    }
}

/// Sleeps until `deadline` (absolute), never accumulating drift.
pub fn sleep_until(deadline: Instant) {
    let now = Instant::now();
    if deadline > now {
        std::thread::sleep(deadline - now);
    }
}
