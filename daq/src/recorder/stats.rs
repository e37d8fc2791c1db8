//! Per-stream counters of the recorder: arrival rate, samples the recorder lost (it fell
//! behind the ring), and arrival jitter as a fixed histogram (no allocation after
//! construction).

/// Arrival-interval jitter, `|interval − nominal|`, in 1 µs buckets up to 20 ms.
pub struct Jitter {
    buckets: Vec<u32>,
    over: u64,
    n: u64,
    max_ns: u64,
}

const BUCKETS: usize = 20_000;

impl Default for Jitter {
    fn default() -> Self {
        Jitter {
            buckets: vec![0; BUCKETS],
            over: 0,
            n: 0,
            max_ns: 0,
        }
    }
}

impl Jitter {
    #[inline]
    pub fn add(&mut self, jitter_ns: u64) {
        let us = (jitter_ns / 1000) as usize;
        match self.buckets.get_mut(us) {
            Some(b) => *b = b.saturating_add(1),
            None => self.over += 1,
        }
        self.n += 1;
        self.max_ns = self.max_ns.max(jitter_ns);
    }

    pub fn count(&self) -> u64 {
        self.n
    }

    /// The `q` quantile (0..=1), µs (upper edge of its bucket); 0 when empty.
    pub fn quantile_us(&self, q: f64) -> f64 {
        if self.n == 0 {
            return 0.0;
        }
        let rank = ((q * self.n as f64).ceil() as u64).clamp(1, self.n);
        let mut seen = 0u64;
        for (i, b) in self.buckets.iter().enumerate() {
            seen += *b as u64;
            if seen >= rank {
                return (i + 1) as f64;
            }
        }
        self.max_ns as f64 / 1000.0
    }

    pub fn max_us(&self) -> f64 {
        self.max_ns as f64 / 1000.0
    }

    /// `(p50, p99, max)` in µs.
    pub fn summary(&self) -> [f64; 3] {
        [self.quantile_us(0.5), self.quantile_us(0.99), self.max_us()]
    }

    pub fn clear(&mut self) {
        if self.n > 0 {
            self.buckets.iter_mut().for_each(|b| *b = 0);
        }
        self.over = 0;
        self.n = 0;
        self.max_ns = 0;
    }
}

/// What the recorder knows about one stream.
pub struct StreamCounters {
    pub name: String,
    pub expected_hz: f64,
    nominal_ns: u64,
    /// Samples read from the ring since daq started.
    pub received: u64,
    /// Samples the recorder lost since daq started (`lost_before` sums).
    pub lost: u64,
    /// Samples read in the current 1 s window.
    pub window: u64,
    pub window_lost: u64,
    /// Rate measured over the last window, Hz.
    pub rate_hz: f64,
    pub last_t: u64,
    pub jitter_window: Jitter,
    pub jitter_episode: Jitter,
    /// Lost by the recorder during the current episode.
    pub episode_lost: u64,
    /// Arrival stamps of the current episode's first and last sample (0: none yet): how
    /// much of the episode the stream covered.
    pub episode_first_t: u64,
    pub episode_last_t: u64,
    /// The source's own stamps of the current episode's first and last sample, and how
    /// many samples carried one ([`StreamCounters::source_stamp`]).
    source_first_t: u64,
    source_last_t: u64,
    source_n: u64,
}

impl StreamCounters {
    pub fn new(name: &str, expected_hz: f64) -> Self {
        StreamCounters {
            name: name.to_owned(),
            expected_hz,
            nominal_ns: if expected_hz > 0.0 {
                (1e9 / expected_hz) as u64
            } else {
                0
            },
            received: 0,
            lost: 0,
            window: 0,
            window_lost: 0,
            rate_hz: 0.0,
            last_t: 0,
            jitter_window: Jitter::default(),
            jitter_episode: Jitter::default(),
            episode_lost: 0,
            episode_first_t: 0,
            episode_last_t: 0,
            source_first_t: 0,
            source_last_t: 0,
            source_n: 0,
        }
    }

    /// One sample arrived at `t` after `lost_before` lost ones. `jitter`: measure it
    /// (false for the later records of one datagram, which share the arrival stamp).
    #[inline]
    pub fn sample(&mut self, t: u64, lost_before: u64, recording: bool, jitter: bool) {
        self.received += 1;
        self.window += 1;
        if lost_before > 0 {
            self.lost += lost_before;
            self.window_lost += lost_before;
            if recording {
                self.episode_lost += lost_before;
            }
        }
        if jitter && self.last_t != 0 && self.nominal_ns > 0 && lost_before == 0 {
            let j = t.saturating_sub(self.last_t).abs_diff(self.nominal_ns);
            self.jitter_window.add(j);
            if recording {
                self.jitter_episode.add(j);
            }
        }
        if recording {
            if self.episode_first_t == 0 {
                self.episode_first_t = t;
            }
            self.episode_last_t = t;
        }
        self.last_t = t;
    }

    /// The source's own stamp of a sample of the episode (0: unknown; cameras: the
    /// capture time).
    #[inline]
    pub fn source_stamp(&mut self, source_t: u64, recording: bool) {
        if source_t == 0 || !recording {
            return;
        }
        if self.source_n == 0 {
            self.source_first_t = source_t;
        }
        self.source_last_t = self.source_last_t.max(source_t);
        self.source_n += 1;
    }

    /// Samples the source should have sent in the episode at its nominal rate, by its
    /// own clock, and did not: a camera has no sequence number to count them by. From
    /// the span of its stamps, so a late frame and the quick one after it lose nothing.
    pub fn episode_skipped(&self) -> u64 {
        let p = self.nominal_ns;
        if self.source_n < 2 || p == 0 {
            return 0;
        }
        let span = self.source_last_t.saturating_sub(self.source_first_t);
        ((span + p / 2) / p + 1).saturating_sub(self.source_n)
    }

    /// Closes the rate window of `secs` seconds.
    pub fn close_window(&mut self, secs: f64) {
        self.rate_hz = if secs > 0.0 {
            self.window as f64 / secs
        } else {
            0.0
        };
        self.window = 0;
        self.window_lost = 0;
        self.jitter_window.clear();
    }

    pub fn start_episode(&mut self) {
        self.episode_lost = 0;
        self.jitter_episode.clear();
        self.episode_first_t = 0;
        self.episode_last_t = 0;
        self.source_first_t = 0;
        self.source_last_t = 0;
        self.source_n = 0;
    }
}

/// Free bytes for an unprivileged writer on the filesystem holding `path`.
pub fn disk_free(path: &std::path::Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
    // SAFETY: `c` is a valid NUL-terminated path and `st` a writable statvfs.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut st) };
    (rc == 0).then(|| st.f_bavail as u64 * st.f_frsize as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles() {
        let mut j = Jitter::default();
        for i in 0..100u64 {
            j.add(i * 1000 + 500);
        }
        assert_eq!(j.quantile_us(0.5), 50.0);
        assert_eq!(j.quantile_us(0.99), 99.0);
        assert!((j.max_us() - 99.5).abs() < 1e-9);
        j.add(1_000_000_000);
        assert_eq!(j.max_us(), 1e6);
        j.clear();
        assert_eq!(j.summary(), [0.0, 0.0, 0.0]);
    }

    #[test]
    fn counters_count_losses_and_jitter() {
        let mut c = StreamCounters::new("w", 1000.0);
        c.start_episode();
        c.sample(1_000_000, 0, true, true);
        c.sample(2_000_100, 0, true, true);
        c.sample(3_000_000, 2, true, true);
        assert_eq!((c.received, c.lost, c.episode_lost), (3, 2, 2));
        assert_eq!(c.jitter_episode.count(), 1);
        c.close_window(1.0);
        assert_eq!(c.rate_hz, 3.0);
    }

    #[test]
    fn an_episode_knows_its_first_and_last_sample_and_the_frames_a_source_skipped() {
        // 30 Hz: a 33.3 ms period.
        let mut c = StreamCounters::new("cam", 30.0);
        let p = 33_333_333u64;
        // Before the episode: not counted.
        c.sample(5, 0, false, true);
        c.source_stamp(100, false);
        c.start_episode();
        // On time, then gaps of 2, 3 and 5 periods: 1 + 2 + 4 frames missing.
        let mut dev = 100 + p;
        let mut arrival = 1_000;
        for gap in [1, 1, 1, 2, 1, 3, 5, 1] {
            dev += gap * p;
            arrival += 10;
            c.sample(arrival, 0, true, true);
            c.source_stamp(dev, true);
        }
        assert_eq!(c.episode_skipped(), 7);
        assert_eq!((c.episode_first_t, c.episode_last_t), (1_010, 1_080));
        // A late frame and the quick one after it (1.6 then 0.4 periods) lose nothing.
        c.start_episode();
        let mut d = dev;
        for k in 0..10 {
            d += if k % 2 == 0 { p * 16 / 10 } else { p * 4 / 10 };
            c.source_stamp(d, true);
        }
        assert_eq!(c.episode_skipped(), 0);
        assert_eq!(
            c.episode_first_t, 0,
            "no sample counted in this episode yet"
        );
        // Unknown stamps (0) are ignored. Ten frames over 8.4 periods, then a silence of
        // ten: 11 frames where the clock says 19 (18.4 periods) were due.
        c.source_stamp(0, true);
        c.source_stamp(d + 10 * p, true);
        assert_eq!(c.episode_skipped(), 8);
    }
}
