//! Atomics used by the ring: std's normally, loom's under `--cfg loom` so the model
//! checker can explore every interleaving of the publication protocol.

#[cfg(loom)]
pub(crate) use loom::sync::atomic::{fence, AtomicU64, Ordering};
#[cfg(not(loom))]
pub(crate) use std::sync::atomic::{fence, AtomicU64, Ordering};
