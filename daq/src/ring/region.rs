//! The memory a ring lives in: a heap allocation for in-process use, or a file under
//! `/dev/shm` mapped by the producer (read-write) and by readers (read-only).

use super::sync::AtomicU64;

#[cfg(not(loom))]
use std::fs::File;

enum Backing {
    Heap(Box<[AtomicU64]>),
    #[cfg(not(loom))]
    Shm {
        /// Declared before `map`: unregistered before the mapping goes.
        watch: Option<super::guard::Watch>,
        map: memmap2::MmapRaw,
        /// Kept open: on the producer side its `flock` marks the ring as owned.
        file: File,
    },
}

pub(crate) struct Region {
    backing: Backing,
    len: usize,
}

impl Region {
    pub(crate) fn heap(words: usize) -> Self {
        let v: Vec<AtomicU64> = (0..words).map(|_| AtomicU64::new(0)).collect();
        Region {
            backing: Backing::Heap(v.into_boxed_slice()),
            len: words,
        }
    }

    #[cfg(not(loom))]
    pub(crate) fn shm(map: memmap2::MmapRaw, file: File) -> Self {
        let len = map.len() / 8;
        let watch = super::guard::Watch::new(map.as_ptr(), map.len());
        Region {
            backing: Backing::Shm { watch, map, file },
            len,
        }
    }

    #[cfg(not(loom))]
    pub(crate) fn file(&self) -> Option<&File> {
        match &self.backing {
            Backing::Shm { file, .. } => Some(file),
            Backing::Heap(_) => None,
        }
    }

    /// The file shrank under the mapping (see `guard`); it holds zeros now.
    #[inline]
    pub(crate) fn truncated(&self) -> bool {
        match &self.backing {
            Backing::Heap(_) => false,
            #[cfg(not(loom))]
            Backing::Shm { watch, .. } => watch.as_ref().is_some_and(|w| w.truncated()),
        }
    }

    #[inline]
    pub(crate) fn words(&self) -> &[AtomicU64] {
        match &self.backing {
            Backing::Heap(b) => &b[..self.len],
            #[cfg(not(loom))]
            Backing::Shm { map, .. } => {
                // SAFETY: the mapping is page-aligned (so 8-aligned), at least `len * 8`
                // bytes long, and lives as long as `self`. All access goes through
                // atomics, which is sound on memory shared with another process; on a
                // read-only mapping only loads are issued (std's atomic docs allow
                // atomic loads of this size on read-only memory).
                unsafe { std::slice::from_raw_parts(map.as_ptr() as *const AtomicU64, self.len) }
            }
        }
    }
}
