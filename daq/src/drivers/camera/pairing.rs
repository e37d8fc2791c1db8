//! Stereo pairing: each left frame is paired with the right frame nearest in time, when
//! the two are within a tolerance and each is the other's nearest among the frames not
//! yet paired (mutual nearest neighbours, decided in time order on two time-ordered
//! streams). Frames without such a partner are reported unpaired; no frame is paired
//! twice. For cameras whose jitter is below half a frame period this is exactly the
//! mutual-nearest matching (a test checks it against a brute-force reference).
//!
//! [`StereoPairer`] works online (the recorder: frames come in as the rings deliver
//! them, a decision is made as soon as no later frame can change it); [`pair_by_time`]
//! runs it over two whole, sorted lists of stamps (the dataset builder).

use schemas::Eye;
use std::collections::VecDeque;

/// What the pairer decided about the oldest pending frames.
#[derive(Clone, Debug, PartialEq)]
pub enum PairEvent<T> {
    /// A left and a right frame taken as one stereo pair; `dt_ns` = right − left.
    Pair { left: T, right: T, dt_ns: i64 },
    /// A frame with no partner within the tolerance (or whose nearest partner was
    /// nearer to another frame).
    Unpaired { eye: Eye, item: T },
}

/// Counters of a [`StereoPairer`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct PairStats {
    pub pairs: u64,
    pub unpaired_left: u64,
    pub unpaired_right: u64,
    /// Frames that came out of order for their eye (earlier than the previous one).
    pub out_of_order: u64,
    /// Largest |right − left| of any pair.
    pub max_abs_dt_ns: u64,
}

/// Online nearest-time pairing of two streams of stamped items.
///
/// Push frames of each eye in time order with [`push`](Self::push) and take decisions
/// with [`poll`](Self::poll); at the end, [`finish`](Self::finish) lets `poll` decide
/// the rest. A pending frame is held until a later frame of the other eye (or the next
/// frame of its own eye) settles it, so the latency is at most about one frame period.
/// Queues hold at most `max_pending` frames per eye (the oldest is released unpaired
/// when a queue is full), so a dead eye cannot grow memory: after warm-up nothing
/// allocates.
pub struct StereoPairer<T> {
    tolerance_ns: u64,
    max_pending: usize,
    q: [VecDeque<(u64, T)>; 2],
    last_t: [Option<u64>; 2],
    finished: bool,
    stats: PairStats,
}

impl<T> StereoPairer<T> {
    /// Pairs frames whose stamps differ by at most `tolerance_ns` (for 30 fps cameras a
    /// third to a half of the frame period, 10–15 ms, is usual).
    pub fn new(tolerance_ns: u64, max_pending: usize) -> Self {
        let max_pending = max_pending.max(2);
        StereoPairer {
            tolerance_ns,
            max_pending,
            q: [
                VecDeque::with_capacity(max_pending.saturating_add(1).min(4096)),
                VecDeque::with_capacity(max_pending.saturating_add(1).min(4096)),
            ],
            last_t: [None, None],
            finished: false,
            stats: PairStats::default(),
        }
    }

    pub fn tolerance_ns(&self) -> u64 {
        self.tolerance_ns
    }

    pub fn stats(&self) -> PairStats {
        self.stats
    }

    /// Frames waiting for a decision, per eye (left, right).
    pub fn pending(&self) -> (usize, usize) {
        (self.q[0].len(), self.q[1].len())
    }

    /// Adds a frame of `eye` stamped `t_ns`. A frame earlier than the previous one of
    /// the same eye is counted out of order and handed back as `Err`.
    pub fn push(&mut self, eye: Eye, t_ns: u64, item: T) -> Result<(), T> {
        let e = eye as usize;
        if self.last_t[e].is_some_and(|l| t_ns < l) {
            self.stats.out_of_order += 1;
            return Err(item);
        }
        self.last_t[e] = Some(t_ns);
        self.q[e].push_back((t_ns, item));
        Ok(())
    }

    /// No more frames will come: `poll` decides everything still pending.
    pub fn finish(&mut self) {
        self.finished = true;
    }

    /// The next decision, oldest first, or `None` until more frames arrive.
    pub fn poll(&mut self) -> Option<PairEvent<T>> {
        // A full queue releases its oldest frame: its partner is not coming.
        for e in 0..2 {
            if self.q[e].len() > self.max_pending && self.q[1 - e].is_empty() {
                return Some(self.release(e));
            }
        }
        let (lt, rt) = match (self.q[0].front(), self.q[1].front()) {
            (Some(l), Some(r)) => (l.0, r.0),
            (Some(_), None) => {
                return if self.finished {
                    Some(self.release(0))
                } else {
                    None
                };
            }
            (None, Some(_)) => {
                return if self.finished {
                    Some(self.release(1))
                } else {
                    None
                };
            }
            (None, None) => return None,
        };
        let tol = self.tolerance_ns;
        // The earliest frame of the other eye is already too late: no partner.
        if lt.saturating_add(tol) < rt {
            return Some(self.release(0));
        }
        if rt.saturating_add(tol) < lt {
            return Some(self.release(1));
        }
        // Within tolerance. The earlier frame (a) has the later one (b) as its nearest
        // partner (b is the first of its stream after a). b's nearest is a unless the
        // next frame of a's eye is nearer to b.
        let (a, ta, tb) = if lt <= rt { (0, lt, rt) } else { (1, rt, lt) };
        let d = tb - ta;
        match self.q[a].get(1) {
            Some(&(ta2, _)) => {
                if ta2.abs_diff(tb) < d {
                    return Some(self.release(a));
                }
            }
            None => {
                // A later frame of a's eye could still be nearer to b, unless one that
                // near cannot come any more (the other eye is past it, or the end).
                let settled = self.finished
                    || self.last_t[1 - a].is_some_and(|t| t > tb.saturating_add(d))
                    || self.q[1 - a].len() > self.max_pending;
                if !settled {
                    return None;
                }
            }
        }
        let (_, l) = self.q[0].pop_front()?;
        let (_, r) = self.q[1].pop_front()?;
        let dt = rt as i64 - lt as i64;
        self.stats.pairs += 1;
        self.stats.max_abs_dt_ns = self.stats.max_abs_dt_ns.max(dt.unsigned_abs());
        Some(PairEvent::Pair {
            left: l,
            right: r,
            dt_ns: dt,
        })
    }

    fn release(&mut self, e: usize) -> PairEvent<T> {
        let (_, item) = self.q[e].pop_front().expect("release of a non-empty queue");
        if e == 0 {
            self.stats.unpaired_left += 1;
        } else {
            self.stats.unpaired_right += 1;
        }
        PairEvent::Unpaired {
            eye: if e == 0 { Eye::Left } else { Eye::Right },
            item,
        }
    }
}

/// One pair found by [`pair_by_time`]: indexes into the left and right lists.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PairIndex {
    pub left: usize,
    pub right: usize,
    /// right − left, nanoseconds.
    pub dt_ns: i64,
}

/// Pairs two sorted lists of stamps (nanoseconds) by mutual nearest time within
/// `tolerance_ns`; returns the pairs in time order. Unsorted input is an error naming
/// the first offending index.
pub fn pair_by_time(
    left: &[u64],
    right: &[u64],
    tolerance_ns: u64,
) -> Result<Vec<PairIndex>, String> {
    for (name, s) in [("left", left), ("right", right)] {
        if let Some(i) = s.windows(2).position(|w| w[1] < w[0]) {
            return Err(format!(
                "{name} stamps are not sorted: index {} ({}) is before index {} ({})",
                i + 1,
                s[i + 1],
                i,
                s[i]
            ));
        }
    }
    let mut p = StereoPairer::new(tolerance_ns, usize::MAX / 4);
    let mut out = Vec::with_capacity(left.len().min(right.len()));
    let (mut i, mut j) = (0, 0);
    let drain = |p: &mut StereoPairer<usize>, out: &mut Vec<PairIndex>| {
        while let Some(ev) = p.poll() {
            if let PairEvent::Pair { left, right, dt_ns } = ev {
                out.push(PairIndex { left, right, dt_ns });
            }
        }
    };
    // Feed in global time order so the pairer sees both streams advance together.
    while i < left.len() || j < right.len() {
        let take_left = j >= right.len() || (i < left.len() && left[i] <= right[j]);
        if take_left {
            let _ = p.push(Eye::Left, left[i], i);
            i += 1;
        } else {
            let _ = p.push(Eye::Right, right[j], j);
            j += 1;
        }
        drain(&mut p, &mut out);
    }
    p.finish();
    drain(&mut p, &mut out);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn pairs(l: &[u64], r: &[u64], tol: u64) -> Vec<(usize, usize)> {
        pair_by_time(l, r, tol)
            .unwrap()
            .into_iter()
            .map(|p| (p.left, p.right))
            .collect()
    }

    #[test]
    fn synchronous_streams_pair_one_to_one() {
        let l: Vec<u64> = (0..100).map(|i| 1000 * MS + i * 33 * MS).collect();
        let r: Vec<u64> = l.iter().map(|t| t + 2 * MS).collect();
        let p = pair_by_time(&l, &r, 10 * MS).unwrap();
        assert_eq!(p.len(), 100);
        for (k, x) in p.iter().enumerate() {
            assert_eq!((x.left, x.right, x.dt_ns), (k, k, 2 * MS as i64));
        }
    }

    #[test]
    fn a_dropped_frame_leaves_its_partner_unpaired() {
        let l: Vec<u64> = (0..10).map(|i| i * 33 * MS).collect();
        let mut r: Vec<u64> = l.iter().map(|t| t + MS).collect();
        r.remove(4);
        let p = pairs(&l, &r, 10 * MS);
        assert_eq!(p.len(), 9);
        assert!(p.iter().all(|&(a, _)| a != 4));
        assert!(p.contains(&(5, 4)));
    }

    #[test]
    fn nearest_wins_and_nothing_pairs_twice() {
        // Left 0, 10, 20 ms; right 12 ms: its nearest left is 10, not 20 or 0.
        let p = pairs(&[0, 10 * MS, 20 * MS], &[12 * MS], 15 * MS);
        assert_eq!(p, vec![(1, 0)]);
        // Two rights near one left: only the nearer pairs.
        let p = pairs(&[10 * MS], &[4 * MS, 11 * MS], 15 * MS);
        assert_eq!(p, vec![(0, 1)]);
        // Outside the tolerance: nothing.
        assert!(pairs(&[0], &[20 * MS], 15 * MS).is_empty());
        // Exactly at the tolerance: paired.
        assert_eq!(pairs(&[0], &[15 * MS], 15 * MS), vec![(0, 0)]);
    }

    #[test]
    fn right_before_left_and_empty_inputs() {
        let p = pair_by_time(&[10 * MS, 43 * MS], &[7 * MS, 40 * MS], 5 * MS).unwrap();
        assert_eq!(p.len(), 2);
        assert_eq!(p[0].dt_ns, -3 * MS as i64);
        assert!(pairs(&[], &[1, 2], 5).is_empty());
        assert!(pairs(&[1, 2], &[], 5).is_empty());
        assert!(pair_by_time(&[2, 1], &[], 5).unwrap_err().contains("left"));
    }

    #[test]
    fn online_decisions_wait_for_enough_evidence() {
        let mut p = StereoPairer::new(10 * MS, 8);
        p.push(Eye::Left, 100 * MS, "L0").unwrap();
        p.push(Eye::Right, 102 * MS, "R0").unwrap();
        // A later left could still be nearer to R0 (e.g. at 103 ms): wait.
        assert_eq!(p.poll(), None);
        p.push(Eye::Left, 133 * MS, "L1").unwrap();
        assert_eq!(
            p.poll(),
            Some(PairEvent::Pair {
                left: "L0",
                right: "R0",
                dt_ns: 2 * MS as i64
            })
        );
        assert_eq!(p.poll(), None);
        p.push(Eye::Right, 135 * MS, "R1").unwrap();
        p.finish();
        assert!(matches!(p.poll(), Some(PairEvent::Pair { left: "L1", .. })));
        assert_eq!(p.poll(), None);
        assert_eq!(p.stats().pairs, 2);
        // Out of order is refused and counted.
        let mut p = StereoPairer::new(MS, 4);
        p.push(Eye::Left, 10, 1).unwrap();
        assert_eq!(p.push(Eye::Left, 5, 2), Err(2));
        assert_eq!(p.stats().out_of_order, 1);
    }

    #[test]
    fn a_dead_eye_does_not_grow_the_queue() {
        let mut p = StereoPairer::new(10 * MS, 4);
        let mut released = 0;
        for i in 0..100u64 {
            p.push(Eye::Left, i * 33 * MS, i).unwrap();
            while let Some(ev) = p.poll() {
                assert!(matches!(ev, PairEvent::Unpaired { eye: Eye::Left, .. }));
                released += 1;
            }
            assert!(p.pending().0 <= 5);
        }
        assert!(released >= 95);
        assert_eq!(p.stats().unpaired_left, released);
    }

    #[test]
    fn jittery_streams_match_brute_force_mutual_nearest() {
        // Pseudo-random jitter and drops; compare with an O(n·m) reference.
        let mut s = 0x2545F4914F6CDD1Du64;
        let mut rnd = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        for _ in 0..50 {
            let mut l = Vec::new();
            let mut r = Vec::new();
            for i in 0..60u64 {
                let base = i * 33 * MS;
                if rnd() % 10 != 0 {
                    l.push(base + rnd() % (8 * MS));
                }
                if rnd() % 10 != 0 {
                    r.push(base + rnd() % (8 * MS));
                }
            }
            let tol = 12 * MS;
            let nearest = |t: u64, s: &[u64]| -> Option<usize> {
                (0..s.len()).min_by_key(|&k| (s[k].abs_diff(t), k))
            };
            let mut expect = Vec::new();
            for (i, &t) in l.iter().enumerate() {
                if let Some(j) = nearest(t, &r) {
                    if r[j].abs_diff(t) <= tol && nearest(r[j], &l) == Some(i) {
                        expect.push((i, j));
                    }
                }
            }
            assert_eq!(pairs(&l, &r, tol), expect);
        }
    }
}
