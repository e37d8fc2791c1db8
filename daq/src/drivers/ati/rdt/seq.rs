//! `rdt_sequence` bookkeeping (`ati_ft.md` §1.10): accepts, counts lost, takes back a
//! record that arrives after a later one (within [`LATE_WINDOW`]), drops duplicates,
//! older and implausible records, and re-synchronises after a restart.

use super::codec::MAX_RATE_HZ;

/// Consecutive, mutually consistent rejected records after which the tracker re-syncs.
pub const RESYNC_RUN: u32 = 4;

/// How far behind the newest record a missing one may still arrive and be accepted,
/// records (a network that swaps neighbouring datagrams threw away 9.1 % of what did
/// arrive when only in-order records were kept). 64 records are 9 ms at 7 kHz.
pub const LATE_WINDOW: u32 = 64;

/// What the sequence tracker made of one record.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SeqVerdict {
    /// Accept it; `lost` records are missing before it.
    Accept {
        lost: u32,
    },
    /// Accept it: a record counted lost when a later one came first has arrived (one
    /// fewer lost).
    Late,
    Duplicate,
    OutOfOrder,
    /// A forward jump larger than the elapsed time allows.
    Implausible,
    /// Accept it as the start of a new sequence (after [`RESYNC_RUN`] rejects).
    Resync,
}

/// `rdt_sequence` bookkeeping (`ati_ft.md` §1.10).
#[derive(Clone, Copy, Debug)]
pub struct SeqTracker {
    last: u32,
    last_t_ns: u64,
    /// Bit `i`: record `last − i` has arrived.
    seen: u64,
    run_seq: u32,
    run: u32,
}

impl SeqTracker {
    /// A tracker for a stream that starts now: the sensor numbers it from 1, so records
    /// missing at its start are counted lost too.
    pub fn new_stream(t_ns: u64) -> Self {
        SeqTracker {
            last: 0,
            last_t_ns: t_ns,
            seen: 1,
            run_seq: 0,
            run: 0,
        }
    }

    /// Judges `seq` arriving at `t_ns`.
    #[inline]
    pub fn check(&mut self, seq: u32, t_ns: u64) -> SeqVerdict {
        let d = seq.wrapping_sub(self.last) as i32;
        let elapsed = t_ns.saturating_sub(self.last_t_ns);
        // Twice the fastest rate, plus slack for a burst from the socket buffer.
        let plausible = 64 + elapsed / (1_000_000_000 / (2 * MAX_RATE_HZ));
        if d >= 1 && (d as u64) <= plausible {
            self.last = seq;
            self.last_t_ns = t_ns;
            self.seen = self.seen.checked_shl(d as u32).unwrap_or(0) | 1;
            self.run = 0;
            return SeqVerdict::Accept {
                lost: (d - 1) as u32,
            };
        }
        if d < 0 && d.unsigned_abs() < LATE_WINDOW {
            let bit = 1u64 << d.unsigned_abs();
            if self.seen & bit == 0 {
                self.seen |= bit;
                self.run = 0;
                return SeqVerdict::Late;
            }
            return SeqVerdict::Duplicate;
        }
        // Rejected: is it part of a consistent run (a restarted stream)?
        if self.run > 0 && seq == self.run_seq.wrapping_add(1) {
            self.run += 1;
        } else {
            self.run = 1;
        }
        self.run_seq = seq;
        if self.run >= RESYNC_RUN {
            self.last = seq;
            self.last_t_ns = t_ns;
            self.seen = 1;
            self.run = 0;
            return SeqVerdict::Resync;
        }
        match d {
            0 => SeqVerdict::Duplicate,
            d if d < 0 => SeqVerdict::OutOfOrder,
            _ => SeqVerdict::Implausible,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_accounting() {
        let t0 = 1_000_000_000;
        let ms = 1_000_000;
        let mut t = SeqTracker::new_stream(t0);
        assert_eq!(t.check(1, t0 + ms), SeqVerdict::Accept { lost: 0 });
        assert_eq!(t.check(2, t0 + 2 * ms), SeqVerdict::Accept { lost: 0 });
        assert_eq!(t.check(5, t0 + 3 * ms), SeqVerdict::Accept { lost: 2 });
        assert_eq!(t.check(5, t0 + 3 * ms), SeqVerdict::Duplicate);
        // 4 was counted lost; it arrives after 5 and is taken, once.
        assert_eq!(t.check(4, t0 + 3 * ms), SeqVerdict::Late);
        assert_eq!(t.check(4, t0 + 3 * ms), SeqVerdict::Duplicate);
        assert_eq!(t.check(2, t0 + 3 * ms), SeqVerdict::Duplicate);
        assert_eq!(t.check(6, t0 + 4 * ms), SeqVerdict::Accept { lost: 0 });
        // Older than the window: out of order, dropped.
        assert_eq!(t.check(70, t0 + 5 * ms), SeqVerdict::Accept { lost: 63 });
        assert_eq!(t.check(6, t0 + 5 * ms), SeqVerdict::OutOfOrder);
        assert_eq!(t.check(7, t0 + 5 * ms), SeqVerdict::Late);
        assert_eq!(t.check(71, t0 + 5 * ms), SeqVerdict::Accept { lost: 0 });
        // Random garbage far ahead within a millisecond: not loss.
        assert_eq!(t.check(6 + 1_000_000, t0 + 5 * ms), SeqVerdict::Implausible);
        assert_eq!(t.check(72, t0 + 5 * ms), SeqVerdict::Accept { lost: 0 });
        // A long silence makes a long gap plausible: 10 s at 7 kHz.
        assert_eq!(
            t.check(72 + 70_001, t0 + 10_005 * ms),
            SeqVerdict::Accept { lost: 70_000 }
        );
    }

    #[test]
    fn sequence_wraps_and_resyncs() {
        let mut t = SeqTracker::new_stream(0);
        t.last = u32::MAX - 1;
        assert_eq!(t.check(u32::MAX, 1000), SeqVerdict::Accept { lost: 0 });
        assert_eq!(t.check(0, 2000), SeqVerdict::Accept { lost: 0 });
        assert_eq!(t.check(10, 3000), SeqVerdict::Accept { lost: 9 });
        // The sensor restarts its stream (someone sent start): 1, 2, 3, 4 are "old"
        // (further back than the late window).
        assert_eq!(t.check(100, 3_500_000), SeqVerdict::Accept { lost: 89 });
        for s in 1..RESYNC_RUN {
            assert_eq!(t.check(s, 4000), SeqVerdict::OutOfOrder);
        }
        assert_eq!(t.check(RESYNC_RUN, 4000), SeqVerdict::Resync);
        assert_eq!(
            t.check(RESYNC_RUN + 1, 5000),
            SeqVerdict::Accept { lost: 0 }
        );
    }
}
