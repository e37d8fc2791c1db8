//! The publication protocol, shared by sample rings and frame pools.
//!
//! Producer, for sample `n` in slot `n % capacity`:
//! stamp := 2n+1 (relaxed), release fence, payload words (relaxed), stamp := 2n+2
//! (release), head := n+1 (release).
//!
//! Reader, for sample `n`: s1 := stamp (acquire); payload words (relaxed); acquire
//! fence; s2 := stamp (relaxed). The copy is whole iff s1 == s2 == 2n+2: if any payload
//! load saw a store of a later write, the fences order that write's odd stamp before
//! the second stamp load, so s2 differs. This is the seqlock of Boehm, "Can seqlocks
//! get along with programming language memory models?" (MSPC 2012), one per slot.

use super::layout::{Geometry, HEADER_WORDS, STATE_CLOSED, W_HEAD, W_HEARTBEAT, W_STATE};
use super::region::Region;
use super::sync::{fence, AtomicU64, Ordering};
use std::sync::Arc;

/// What a slot held when a reader looked for sample `n`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Slot {
    /// Sample `n`, copied whole.
    Read,
    /// Sample `n` is not published yet.
    NotYet,
    /// Sample `n` was overwritten before or during the copy.
    Overwritten,
}

pub(crate) struct Core {
    pub(crate) region: Arc<Region>,
    pub(crate) geo: Geometry,
    mask: u64,
}

impl Core {
    pub(crate) fn new(region: Arc<Region>, geo: Geometry) -> Self {
        debug_assert!(geo.capacity.is_power_of_two());
        debug_assert!(region.words().len() >= geo.total_words());
        Core {
            region,
            geo,
            mask: geo.capacity - 1,
        }
    }

    #[inline]
    fn word(&self, i: usize) -> &AtomicU64 {
        &self.region.words()[i]
    }

    #[inline]
    fn slot(&self, n: u64) -> &[AtomicU64] {
        let start = HEADER_WORDS + ((n & self.mask) * self.geo.slot_words) as usize;
        &self.region.words()[start..start + self.geo.slot_words as usize]
    }

    #[inline]
    pub(crate) fn head(&self) -> u64 {
        self.word(W_HEAD).load(Ordering::Acquire)
    }

    /// Writes sample `n` through `fill` (given the slot's payload words) and publishes
    /// it. Only the single producer calls this, with `n` = the previous `n` + 1.
    #[inline]
    pub(crate) fn publish(&self, n: u64, fill: impl FnOnce(&[AtomicU64])) {
        let slot = self.slot(n);
        slot[0].store(2 * n + 1, Ordering::Relaxed);
        fence(Ordering::Release);
        fill(&slot[1..]);
        slot[0].store(2 * n + 2, Ordering::Release);
        self.word(W_HEAD).store(n + 1, Ordering::Release);
    }

    /// Copies sample `n` out through `copy`. Anything but [`Slot::Read`] means what
    /// `copy` produced must be thrown away.
    #[inline]
    pub(crate) fn read(&self, n: u64, copy: impl FnOnce(&[AtomicU64])) -> Slot {
        let slot = self.slot(n);
        let want = 2 * n + 2;
        let s1 = slot[0].load(Ordering::Acquire);
        if s1 != want {
            // Stamps only grow: below `want` the slot still holds an older sample (or
            // sample `n` is being written); above, a later lap overwrote it.
            return if s1 < want {
                Slot::NotYet
            } else {
                Slot::Overwritten
            };
        }
        copy(&slot[1..]);
        fence(Ordering::Acquire);
        if slot[0].load(Ordering::Relaxed) == want {
            Slot::Read
        } else {
            Slot::Overwritten
        }
    }

    pub(crate) fn beat(&self, now_ns: u64) {
        self.word(W_HEARTBEAT).store(now_ns, Ordering::Relaxed);
    }

    pub(crate) fn heartbeat(&self) -> u64 {
        self.word(W_HEARTBEAT).load(Ordering::Relaxed)
    }

    pub(crate) fn close(&self) {
        self.word(W_STATE).store(STATE_CLOSED, Ordering::Release);
    }

    /// A producer's shutdown: mark the ring closed and remove its file name, if it is a
    /// shared-memory ring and no newer producer has replaced the file. Readers that
    /// still map it keep reading and see the ring closed.
    pub(crate) fn shut_down(&self, path: Option<&std::path::Path>) {
        self.close();
        #[cfg(not(loom))]
        if let (Some(path), Some(file)) = (path, self.region.file()) {
            if super::shm::same_file(path, file) {
                let _ = std::fs::remove_file(path);
            }
        }
        #[cfg(loom)]
        let _ = path;
    }

    pub(crate) fn is_closed(&self) -> bool {
        self.word(W_STATE).load(Ordering::Acquire) == STATE_CLOSED
    }
}

/// A reader's position: the next sample it wants and what it has lost.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Cursor {
    pub(crate) next: u64,
    /// Lost since the last sample handed out; reported with the next one.
    pub(crate) pending_lost: u64,
    pub(crate) lost_total: u64,
}

impl Cursor {
    /// A cursor at the newest sample (`Next`) or the oldest still intact (`Oldest`).
    pub(crate) fn at(core: &Core, start: super::Start) -> Self {
        let head = core.head();
        let next = match start {
            super::Start::Next => head,
            super::Start::Oldest => head.saturating_sub(core.geo.capacity - 1),
        };
        Cursor {
            next,
            ..Cursor::default()
        }
    }

    /// Reads the next sample with `copy`, skipping (and counting) whatever the producer
    /// has overwritten. Returns the number of samples lost just before this one.
    ///
    /// The fast path reads only the slot's stamp, never the shared head, so a reader
    /// that has caught up does not pull the producer's head cache line on every push.
    #[inline]
    pub(crate) fn advance(
        &mut self,
        core: &Core,
        mut copy: impl FnMut(&[AtomicU64]),
    ) -> Option<u64> {
        let cap = core.geo.capacity;
        loop {
            match core.read(self.next, &mut copy) {
                Slot::Read => {
                    self.next += 1;
                    return Some(std::mem::take(&mut self.pending_lost));
                }
                Slot::NotYet => {
                    // A ring whose file was truncated is zeros from that instant
                    // (guard.rs): samples the producer had published past this reader
                    // are gone, and without this the reader would wait a whole lap for
                    // their slots. Off the fast path: only a replaced mapping looks.
                    if !core.region.truncated() || core.head() <= self.next {
                        return None;
                    }
                    // The head says sample `next` was published; a second look at its
                    // stamp (now ordered after the head) tells a late view from a wipe.
                    match core.read(self.next, &mut copy) {
                        Slot::Read => {
                            self.next += 1;
                            return Some(std::mem::take(&mut self.pending_lost));
                        }
                        Slot::NotYet => self.skip(1),
                        Slot::Overwritten => continue,
                    }
                }
                Slot::Overwritten => {
                    // Lapped. Samples head-cap+1 .. head-1 are intact at this instant
                    // (sample `head` may be overwriting the oldest slot right now). If
                    // our view of the head lags the stamp we saw, sample `next` is
                    // still gone: skip just it and look again.
                    let head = core.head();
                    if head.saturating_sub(self.next) >= cap {
                        self.skip(head - cap + 1 - self.next);
                    } else {
                        self.skip(1);
                    }
                }
            }
        }
    }

    #[inline]
    fn skip(&mut self, n: u64) {
        self.next += n;
        self.pending_lost += n;
        self.lost_total += n;
    }
}
