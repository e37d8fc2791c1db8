//! Pacing of the periodic threads against absolute deadlines.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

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

/// A periodic deadline: `wait` sleeps until the next multiple of the period. Late by
/// more than ten periods (the process was suspended), it starts again from now instead
/// of running the missed periods back to back.
#[derive(Debug)]
pub struct Ticker {
    period: Duration,
    origin: Instant,
    k: u32,
}

impl Ticker {
    pub fn new(period: Duration) -> Self {
        Ticker {
            period,
            origin: Instant::now(),
            k: 0,
        }
    }

    pub fn wait(&mut self) {
        self.k += 1;
        let mut next = self.origin + self.period * self.k;
        let now = Instant::now();
        if next + self.period * 10 < now {
            self.origin = now;
            self.k = 0;
            next = now;
        }
        sleep_until(next);
    }
}
