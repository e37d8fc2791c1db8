//! Pacing of the periodic threads against absolute deadlines.

use std::time::Instant;

/// Sleeps until `deadline` (absolute), never accumulating drift.
pub fn sleep_until(deadline: Instant) {
    let now = Instant::now();
    if deadline > now {
        std::thread::sleep(deadline - now);
    }
}
