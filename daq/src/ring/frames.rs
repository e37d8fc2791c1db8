//! A fixed pool of frame slots: camera images of up to a configured size, each with a
//! metadata record, published with the same seqlock protocol as sample rings. The
//! producer copies a frame into the oldest slot (no allocation); a reader copies it out
//! into its own buffer and is told when a frame was overwritten before it got there.

use super::core::{Core, Cursor};
use super::error::RingError;
use super::layout::{load_bytes, slot_words, store_bytes, words_for, Geometry, RingKind};
use super::region::Region;
use super::sync::Ordering;
use super::{check_capacity, ProducerStatus, Start};
use schemas::Sample;
use std::marker::PhantomData;
use std::sync::Arc;
#[cfg(not(loom))]
use {super::shm, std::path::Path, std::path::PathBuf};

fn frame_geometry<M: Sample>(slots: u64, max_frame_bytes: usize) -> Result<Geometry, RingError> {
    if max_frame_bytes == 0 {
        return Err(RingError::Parameters("max frame size must be > 0".into()));
    }
    let elem = size_of::<M>();
    Ok(Geometry {
        kind: RingKind::Frames,
        type_id: M::TYPE_ID,
        elem_size: elem as u32,
        capacity: slots,
        slot_words: slot_words(RingKind::Frames, elem, max_frame_bytes as u64),
        payload_bytes: max_frame_bytes as u64,
    })
}

/// A frame larger than the pool's slots; it was not published.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("frame of {len} bytes does not fit the frame pool's {max} byte slots; raise the camera's max_frame_bytes")]
pub struct FrameTooLarge {
    pub len: usize,
    pub max: usize,
}

/// The single writer of a frame pool.
pub struct FrameProducer<M: Sample> {
    core: Arc<Core>,
    next: u64,
    /// Taken off every frame's arrival stamp ([`FrameProducer::set_latency`]).
    latency_ns: u64,
    #[cfg(not(loom))]
    path: Option<PathBuf>,
    _m: PhantomData<fn(M)>,
}

impl<M: Sample> FrameProducer<M> {
    /// An in-process pool of `slots` slots (power of two) of `max_frame_bytes` each.
    pub fn heap(slots: usize, max_frame_bytes: usize) -> Result<Self, RingError> {
        let geo = frame_geometry::<M>(check_capacity(slots)?, max_frame_bytes)?;
        let region = Region::heap(geo.total_words());
        geo.write_header(region.words(), std::process::id() as u64, super::now_ns());
        Ok(Self::from_region(region, geo))
    }

    /// A pool in a shared-memory file, like [`super::Producer::create`].
    #[cfg(not(loom))]
    pub fn create(
        path: impl AsRef<Path>,
        slots: usize,
        max_frame_bytes: usize,
        access: super::ShmAccess,
    ) -> Result<Self, RingError> {
        let geo = frame_geometry::<M>(check_capacity(slots)?, max_frame_bytes)?;
        let region = shm::create(path.as_ref(), &geo, access)?;
        let mut p = Self::from_region(region, geo);
        p.path = Some(path.as_ref().to_owned());
        Ok(p)
    }

    fn from_region(region: Region, geo: Geometry) -> Self {
        FrameProducer {
            core: Arc::new(Core::new(Arc::new(region), geo)),
            next: 0,
            latency_ns: 0,
            #[cfg(not(loom))]
            path: None,
            _m: PhantomData,
        }
    }

    /// Largest frame a slot holds.
    pub fn max_frame_bytes(&self) -> usize {
        self.core.geo.payload_bytes as usize
    }

    /// Copies `frame` and its metadata into the oldest slot and publishes them.
    #[inline]
    pub fn push(&mut self, meta: &M, frame: &[u8]) -> Result<(), FrameTooLarge> {
        let max = self.max_frame_bytes();
        if frame.len() > max {
            return Err(FrameTooLarge {
                len: frame.len(),
                max,
            });
        }
        let meta_words = words_for(size_of::<M>());
        let mut meta = *meta;
        super::take_latency(&mut meta, self.latency_ns);
        let n = self.next;
        self.core.publish(n, |w| {
            w[0].store(frame.len() as u64, Ordering::Relaxed);
            store_bytes(&w[1..1 + meta_words], bytemuck::bytes_of(&meta));
            store_bytes(&w[1 + meta_words..], frame);
        });
        self.next = n + 1;
        Ok(())
    }

    pub fn beat(&self, now_ns: u64) {
        self.core.beat(now_ns);
    }

    /// The camera's latency, as [`super::Producer::set_latency`]: every frame's arrival
    /// stamp is published `ns` earlier.
    pub fn set_latency(&mut self, ns: u64) {
        self.latency_ns = ns;
    }

    pub fn published(&self) -> u64 {
        self.next
    }

    /// Attaches an in-process reader.
    pub fn reader(&self, start: Start) -> FrameReader<M> {
        FrameReader::new(self.core.clone(), start)
    }
}

impl<M: Sample> Drop for FrameProducer<M> {
    fn drop(&mut self) {
        #[cfg(not(loom))]
        self.core.shut_down(self.path.as_deref());
        #[cfg(loom)]
        self.core.shut_down(None);
    }
}

/// A frame's metadata and length; the bytes are in the buffer given to `try_next`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReceivedFrame<M> {
    pub meta: M,
    pub len: usize,
    /// Frames overwritten before this reader got to them.
    pub lost_before: u64,
}

/// One reader of a frame pool.
pub struct FrameReader<M: Sample> {
    core: Arc<Core>,
    cursor: Cursor,
    _m: PhantomData<fn() -> M>,
}

impl<M: Sample> FrameReader<M> {
    fn new(core: Arc<Core>, start: Start) -> Self {
        FrameReader {
            cursor: Cursor::at(&core, start),
            core,
            _m: PhantomData,
        }
    }

    /// Opens a shared-memory frame pool read-only, checking its header.
    #[cfg(not(loom))]
    pub fn open(path: impl AsRef<Path>, start: Start) -> Result<Self, RingError> {
        Self::open_trusting(path, start, super::ShmAccess::default())
    }

    /// [`FrameReader::open`], also trusting a pool that a member of `trust.group` made
    /// for the group (see [`super::Reader::open_trusting`]).
    #[cfg(not(loom))]
    pub fn open_trusting(
        path: impl AsRef<Path>,
        start: Start,
        trust: super::ShmAccess,
    ) -> Result<Self, RingError> {
        let expect = shm::Expect {
            kind: RingKind::Frames,
            type_id: M::TYPE_ID,
            type_name: M::NAME,
            elem_size: size_of::<M>() as u32,
        };
        let (region, geo) = shm::open(path.as_ref(), &expect, trust)?;
        Ok(Self::new(Arc::new(Core::new(Arc::new(region), geo)), start))
    }

    /// Copies the next frame into `buf` (resized to the frame's length).
    pub fn try_next(&mut self, buf: &mut Vec<u8>) -> Option<ReceivedFrame<M>> {
        let meta_words = words_for(size_of::<M>());
        let max = self.core.geo.payload_bytes as usize;
        let mut meta = M::zeroed();
        let mut len = 0;
        let lost_before = self.cursor.advance(&self.core, |w| {
            // A torn length is caught by the stamp check; clamping keeps it in bounds.
            len = (w[0].load(Ordering::Relaxed) as usize).min(max);
            load_bytes(&w[1..1 + meta_words], bytemuck::bytes_of_mut(&mut meta));
            buf.resize(len, 0);
            load_bytes(&w[1 + meta_words..], &mut buf[..len]);
        })?;
        Some(ReceivedFrame {
            meta,
            len,
            lost_before,
        })
    }

    pub fn lost_total(&self) -> u64 {
        self.cursor.lost_total
    }

    pub fn max_frame_bytes(&self) -> usize {
        self.core.geo.payload_bytes as usize
    }

    pub fn producer_status(&self, now_ns: u64, stall_after_ns: u64) -> ProducerStatus {
        super::producer_status(&self.core, now_ns, stall_after_ns)
    }
}
