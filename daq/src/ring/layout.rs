//! Header and slot layout shared by every ring, in 64-bit words.
//!
//! ```text
//! word  0        magic "FACTRNG1" (written last, so a half-made header never matches)
//! word  1        layout version
//! word  2        kind (1 = sample ring, 2 = frame pool)
//! word  3        sample type id
//! word  4        element size in bytes (the sample, or a frame pool's metadata record)
//! word  5        capacity (slots, a power of two)
//! word  6        words per slot
//! word  7        payload bytes per slot (frame pool: maximum frame size)
//! word  8        producer pid
//! word  9        creation time, CLOCK_MONOTONIC ns
//! words 16..24   head: samples published so far (its own cache line pair)
//! words 24..32   heartbeat ns, producer state (live / closed)
//! words 32..     slots: [stamp, payload words...] * capacity
//! ```
//!
//! A slot's stamp is `2n+1` while sample `n` is being written into it and `2n+2` once
//! it is complete, so a stamp names exactly which sample a slot holds.

use super::sync::{AtomicU64, Ordering};

pub const MAGIC: u64 = u64::from_le_bytes(*b"FACTRNG1");
pub const LAYOUT_VERSION: u64 = 1;
pub const HEADER_WORDS: usize = 32;

pub const W_MAGIC: usize = 0;
pub const W_VERSION: usize = 1;
pub const W_KIND: usize = 2;
pub const W_TYPE_ID: usize = 3;
pub const W_ELEM_SIZE: usize = 4;
pub const W_CAPACITY: usize = 5;
pub const W_SLOT_WORDS: usize = 6;
pub const W_PAYLOAD_BYTES: usize = 7;
pub const W_PID: usize = 8;
pub const W_CREATED: usize = 9;
pub const W_HEAD: usize = 16;
pub const W_HEARTBEAT: usize = 24;
pub const W_STATE: usize = 25;

pub const STATE_LIVE: u64 = 1;
pub const STATE_CLOSED: u64 = 2;

/// What kind of ring a header describes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RingKind {
    Samples = 1,
    Frames = 2,
}

/// The fixed description of a ring, as written into and checked against its header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Geometry {
    pub kind: RingKind,
    pub type_id: u32,
    pub elem_size: u32,
    pub capacity: u64,
    pub slot_words: u64,
    pub payload_bytes: u64,
}

impl Geometry {
    pub fn total_words(&self) -> usize {
        HEADER_WORDS + (self.capacity * self.slot_words) as usize
    }

    /// Writes every header word but the magic and marks the producer live.
    pub fn write_header(&self, words: &[AtomicU64], pid: u64, now_ns: u64) {
        let r = Ordering::Relaxed;
        words[W_VERSION].store(LAYOUT_VERSION, r);
        words[W_KIND].store(self.kind as u64, r);
        words[W_TYPE_ID].store(self.type_id as u64, r);
        words[W_ELEM_SIZE].store(self.elem_size as u64, r);
        words[W_CAPACITY].store(self.capacity, r);
        words[W_SLOT_WORDS].store(self.slot_words, r);
        words[W_PAYLOAD_BYTES].store(self.payload_bytes, r);
        words[W_PID].store(pid, r);
        words[W_CREATED].store(now_ns, r);
        words[W_HEARTBEAT].store(now_ns, r);
        words[W_STATE].store(STATE_LIVE, r);
        // Release: whoever sees the magic sees the rest of the header.
        words[W_MAGIC].store(MAGIC, Ordering::Release);
    }
}

/// Copies `src` into `dst` as 64-bit words (the tail zero-padded), with relaxed atomic
/// stores: concurrent readers may race with these stores, and the seqlock stamps tell
/// them when they did.
#[inline]
pub fn store_bytes(dst: &[AtomicU64], src: &[u8]) {
    let mut chunks = src.chunks_exact(8);
    for (w, c) in dst.iter().zip(&mut chunks) {
        w.store(
            u64::from_ne_bytes(c.try_into().expect("chunks_exact gives 8 bytes")),
            Ordering::Relaxed,
        );
    }
    let rest = chunks.remainder();
    if !rest.is_empty() {
        let mut last = [0u8; 8];
        last[..rest.len()].copy_from_slice(rest);
        dst[src.len() / 8].store(u64::from_ne_bytes(last), Ordering::Relaxed);
    }
}

/// The reverse of [`store_bytes`]: fills `dst` from the words with relaxed loads.
#[inline]
pub fn load_bytes(src: &[AtomicU64], dst: &mut [u8]) {
    let n = dst.len();
    let mut chunks = dst.chunks_exact_mut(8);
    for (w, c) in src.iter().zip(&mut chunks) {
        c.copy_from_slice(&w.load(Ordering::Relaxed).to_ne_bytes());
    }
    let rest = chunks.into_remainder();
    if !rest.is_empty() {
        let last = src[n / 8].load(Ordering::Relaxed).to_ne_bytes();
        let k = rest.len();
        rest.copy_from_slice(&last[..k]);
    }
}

/// Words needed to hold `bytes` bytes.
pub const fn words_for(bytes: usize) -> usize {
    bytes.div_ceil(8)
}

/// Words per slot: the stamp, then for frames a length word and the metadata, then the
/// payload.
pub fn slot_words(kind: RingKind, elem_size: usize, payload_bytes: u64) -> u64 {
    match kind {
        RingKind::Samples => 1 + words_for(elem_size) as u64,
        RingKind::Frames => 2 + words_for(elem_size) as u64 + (payload_bytes.div_ceil(8)),
    }
}
