//! The broadcast ring: one producer, any number of readers, in this process or others.
//!
//! The producer never waits and never allocates: it overwrites the oldest slot. A
//! reader never sees a torn sample (each slot is a seqlock, see `core`) and learns
//! exactly how many samples it lost when it fell behind. The header carries a magic,
//! layout version, sample type id, element size, capacity and the producer's
//! heartbeat, and a reader refuses a ring that does not match what it expects.
//!
//! Frames (camera images) use the same protocol over larger slots: see [`frames`].

mod core;
mod error;
pub mod frames;
#[cfg(not(loom))]
pub mod group;
#[cfg(not(loom))]
mod guard;
mod layout;
mod region;
#[cfg(not(loom))]
mod shm;
mod sync;

pub use error::RingError;
pub use frames::{FrameProducer, FrameReader, ReceivedFrame};
#[cfg(not(loom))]
pub use shm::{check_private_dir, default_dir, ensure_private_dir, ShmAccess};

use self::core::{Core, Cursor};
use layout::{load_bytes, slot_words, store_bytes, Geometry, RingKind};
use region::Region;
use schemas::Sample;
use std::marker::PhantomData;
#[cfg(not(loom))]
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Where a new reader starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Start {
    /// At the oldest sample still in the ring.
    Oldest,
    /// At the next sample the producer publishes.
    Next,
}

/// What a reader learns about the producer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProducerStatus {
    /// The heartbeat is recent.
    Live,
    /// The producer shut down cleanly; what is in the ring can still be read.
    Closed,
    /// No heartbeat for this long: the producer hangs or died.
    Stalled { silent_ns: u64 },
    /// The ring's file shrank under this mapping (someone truncated it); nothing more
    /// will arrive through it. Attach again to a ring the producer makes anew.
    Truncated,
}

fn check_capacity(capacity: usize) -> Result<u64, RingError> {
    if capacity < 2 || !capacity.is_power_of_two() {
        return Err(RingError::Parameters(format!(
            "capacity {capacity} must be a power of two, at least 2"
        )));
    }
    Ok(capacity as u64)
}

fn sample_geometry<T: Sample>(capacity: u64) -> Result<Geometry, RingError> {
    if align_of::<T>() > 8 {
        return Err(RingError::Parameters(format!(
            "{} is aligned to {} bytes; rings hold records aligned to at most 8",
            T::NAME,
            align_of::<T>()
        )));
    }
    let elem = size_of::<T>();
    Ok(Geometry {
        kind: RingKind::Samples,
        type_id: T::TYPE_ID,
        elem_size: elem as u32,
        capacity,
        slot_words: slot_words(RingKind::Samples, elem, 0),
        payload_bytes: elem as u64,
    })
}

/// The single writer of a ring. Not `Clone`, and `push` takes `&mut self`: the type
/// system keeps it single-producer.
pub struct Producer<T: Sample> {
    core: Arc<Core>,
    next: u64,
    /// Taken off every arrival stamp as it is published ([`Producer::set_latency`]).
    latency_ns: u64,
    #[cfg(not(loom))]
    path: Option<PathBuf>,
    _t: PhantomData<fn(T)>,
}

impl<T: Sample> Producer<T> {
    /// A ring on the heap, for readers in this process (see [`Producer::handle`]).
    pub fn heap(capacity: usize) -> Result<Self, RingError> {
        let geo = sample_geometry::<T>(check_capacity(capacity)?)?;
        let region = Region::heap(geo.total_words());
        geo.write_header(region.words(), std::process::id() as u64, now_ns());
        Ok(Self::from_region(region, geo))
    }

    /// A ring in a shared-memory file at `path` (normally under [`default_dir`]),
    /// readable by other processes through [`Reader::open`]. A file left by a producer
    /// that died is replaced; one whose producer still runs is refused.
    #[cfg(not(loom))]
    pub fn create(
        path: impl AsRef<Path>,
        capacity: usize,
        access: ShmAccess,
    ) -> Result<Self, RingError> {
        let geo = sample_geometry::<T>(check_capacity(capacity)?)?;
        let region = shm::create(path.as_ref(), &geo, access)?;
        let mut p = Self::from_region(region, geo);
        p.path = Some(path.as_ref().to_owned());
        Ok(p)
    }

    fn from_region(region: Region, geo: Geometry) -> Self {
        Producer {
            core: Arc::new(Core::new(Arc::new(region), geo)),
            next: 0,
            latency_ns: 0,
            #[cfg(not(loom))]
            path: None,
            _t: PhantomData,
        }
    }

    /// Publishes one sample, overwriting the oldest. Wait-free; no allocation.
    #[inline]
    pub fn push(&mut self, sample: &T) {
        if self.latency_ns != 0 {
            let mut s = *sample;
            take_latency(&mut s, self.latency_ns);
            return self.publish(&s);
        }
        self.publish(sample)
    }

    #[inline]
    fn publish(&mut self, sample: &T) {
        let n = self.next;
        self.core
            .publish(n, |words| store_bytes(words, bytemuck::bytes_of(sample)));
        self.next = n + 1;
    }

    /// The device's latency (the rig file's `latency_ms`): from now on every sample's
    /// arrival stamp is published `ns` earlier, as the time of what it shows, so every
    /// reader (recorder, runner, monitor) sees the same corrected stamp. Records without
    /// an arrival stamp ([`Sample::arrival_stamp_mut`]) are published unchanged.
    pub fn set_latency(&mut self, ns: u64) {
        self.latency_ns = ns;
    }

    /// Records that the producer is alive at `now_ns` (monotonic); call it on every
    /// loop iteration, including idle ones, so readers can tell silence from death.
    #[inline]
    pub fn beat(&self, now_ns: u64) {
        self.core.beat(now_ns);
    }

    /// Samples published so far.
    pub fn published(&self) -> u64 {
        self.next
    }

    pub fn capacity(&self) -> usize {
        self.core.geo.capacity as usize
    }

    /// A handle that attaches readers to this ring from any thread of this process.
    pub fn handle(&self) -> RingHandle<T> {
        RingHandle {
            core: self.core.clone(),
            _t: PhantomData,
        }
    }
}

/// Moves `s`'s arrival stamp `ns` earlier (not below 0).
#[inline]
pub(crate) fn take_latency<T: Sample>(s: &mut T, ns: u64) {
    if let Some(t) = s.arrival_stamp_mut() {
        *t = t.saturating_sub(ns);
    }
}

impl<T: Sample> Drop for Producer<T> {
    fn drop(&mut self) {
        #[cfg(not(loom))]
        self.core.shut_down(self.path.as_deref());
        #[cfg(loom)]
        self.core.shut_down(None);
    }
}

/// Attaches in-process readers to a ring; cheap to clone and `Send + Sync`.
pub struct RingHandle<T: Sample> {
    core: Arc<Core>,
    _t: PhantomData<fn() -> T>,
}

impl<T: Sample> Clone for RingHandle<T> {
    fn clone(&self) -> Self {
        RingHandle {
            core: self.core.clone(),
            _t: PhantomData,
        }
    }
}

impl<T: Sample> RingHandle<T> {
    pub fn reader(&self, start: Start) -> Reader<T> {
        Reader::new(self.core.clone(), start)
    }
}

/// A sample and how many samples the reader lost just before it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Received<T> {
    pub sample: T,
    pub lost_before: u64,
}

/// One reader of a ring. Readers are independent: each has its own position and its
/// own loss count, and none of them can slow the producer.
pub struct Reader<T: Sample> {
    core: Arc<Core>,
    cursor: Cursor,
    _t: PhantomData<fn() -> T>,
}

impl<T: Sample> Reader<T> {
    fn new(core: Arc<Core>, start: Start) -> Self {
        Reader {
            cursor: Cursor::at(&core, start),
            core,
            _t: PhantomData,
        }
    }

    /// Opens the shared-memory ring at `path` read-only, refusing it if its header does
    /// not describe a ring of `T`.
    #[cfg(not(loom))]
    pub fn open(path: impl AsRef<Path>, start: Start) -> Result<Self, RingError> {
        Self::open_trusting(path, start, ShmAccess::default())
    }

    /// [`Reader::open`], also trusting a ring that a member of `trust.group` made for
    /// the group (a session shared with a lab group, `session.group`).
    #[cfg(not(loom))]
    pub fn open_trusting(
        path: impl AsRef<Path>,
        start: Start,
        trust: ShmAccess,
    ) -> Result<Self, RingError> {
        let expect = shm::Expect {
            kind: RingKind::Samples,
            type_id: T::TYPE_ID,
            type_name: T::NAME,
            elem_size: size_of::<T>() as u32,
        };
        let (region, geo) = shm::open(path.as_ref(), &expect, trust)?;
        Ok(Self::new(Arc::new(Core::new(Arc::new(region), geo)), start))
    }

    /// False once `path` no longer names the file this reader maps (a new producer
    /// replaced it, or it was removed); always true for an in-process ring. A syscall:
    /// for idle moments, not the read loop.
    #[cfg(not(loom))]
    pub fn still_at(&self, path: impl AsRef<Path>) -> bool {
        match self.core.region.file() {
            Some(file) => shm::same_file(path.as_ref(), file),
            None => true,
        }
    }

    /// The next sample, or `None` if the reader has caught up.
    #[inline]
    pub fn try_next(&mut self) -> Option<Received<T>> {
        let mut value = T::zeroed();
        let lost_before = self.cursor.advance(&self.core, |words| {
            load_bytes(words, bytemuck::bytes_of_mut(&mut value))
        })?;
        Some(Received {
            sample: value,
            lost_before,
        })
    }

    /// The newest sample, without moving this reader. `None` if the ring is empty.
    pub fn latest(&self) -> Option<T> {
        for _ in 0..8 {
            let head = self.core.head();
            let n = head.checked_sub(1)?;
            let mut value = T::zeroed();
            if self.core.read(n, |words| {
                load_bytes(words, bytemuck::bytes_of_mut(&mut value))
            }) == self::core::Slot::Read
            {
                return Some(value);
            }
        }
        None
    }

    /// Samples published but not yet read (may exceed what is still in the ring).
    pub fn backlog(&self) -> u64 {
        self.core.head().saturating_sub(self.cursor.next)
    }

    /// Samples this reader lost since it attached.
    pub fn lost_total(&self) -> u64 {
        self.cursor.lost_total
    }

    /// Sequence number (0-based) of the next sample this reader will get.
    pub fn position(&self) -> u64 {
        self.cursor.next
    }

    pub fn capacity(&self) -> usize {
        self.core.geo.capacity as usize
    }

    /// Live, closed, or silent for longer than `stall_after_ns` at `now_ns`.
    pub fn producer_status(&self, now_ns: u64, stall_after_ns: u64) -> ProducerStatus {
        producer_status(&self.core, now_ns, stall_after_ns)
    }
}

fn producer_status(core: &Core, now_ns: u64, stall_after_ns: u64) -> ProducerStatus {
    if core.region.truncated() {
        return ProducerStatus::Truncated;
    }
    if core.is_closed() {
        return ProducerStatus::Closed;
    }
    let silent_ns = now_ns.saturating_sub(core.heartbeat());
    if silent_ns > stall_after_ns {
        ProducerStatus::Stalled { silent_ns }
    } else {
        ProducerStatus::Live
    }
}

#[cfg(not(loom))]
fn now_ns() -> u64 {
    schemas::clock::mono_now_ns()
}

// Loom models have no real clock; heartbeats there are explicit.
#[cfg(loom)]
fn now_ns() -> u64 {
    0
}

#[cfg(all(test, not(loom)))]
mod tests;
