//! Survives a ring file that shrinks under its mapping. Touching a mapped page past the
//! end of a truncated file raises SIGBUS, which kills the process: a process of the
//! owner (a bug, a stray `truncate`) could stop daq mid-episode or the runner mid-
//! rollout. Every shared-memory mapping is registered here; on SIGBUS inside one, the
//! handler maps private zero pages over the whole mapping (the faulting access then
//! completes and reads zeros, which a ring takes as "nothing written") and marks it
//! truncated: readers report [`super::ProducerStatus::Truncated`], the producer's own
//! process goes on with its in-memory copy, and nothing dies. A SIGBUS anywhere else
//! gets the previous disposition back and recurs as before.
//!
//! The handler does only what is async-signal-safe: atomic loads and stores, `mmap`,
//! and `sigaction`.

use std::sync::atomic::{AtomicU8, AtomicUsize, Ordering};
use std::sync::Once;

/// Mappings watched at once (daq maps about a dozen rings; a runner fewer).
const SLOTS: usize = 256;

static START: [AtomicUsize; SLOTS] = [const { AtomicUsize::new(0) }; SLOTS];
static LEN: [AtomicUsize; SLOTS] = [const { AtomicUsize::new(0) }; SLOTS];
/// Per slot: [`MAPPED`], [`REMAPPING`] (one thread is replacing it), [`REPLACED`].
static STATE: [AtomicU8; SLOTS] = [const { AtomicU8::new(MAPPED) }; SLOTS];
const MAPPED: u8 = 0;
const REMAPPING: u8 = 1;
const REPLACED: u8 = 2;
static INSTALL: Once = Once::new();
/// The disposition before ours, restored for a SIGBUS that is not ours.
static mut PREVIOUS: std::mem::MaybeUninit<libc::sigaction> = std::mem::MaybeUninit::zeroed();

/// One registered mapping; unregistered on drop (before the mapping is unmapped).
#[derive(Debug)]
pub(crate) struct Watch {
    slot: usize,
}

impl Watch {
    /// Watches `len` bytes at `ptr`; `None` when every slot is taken (the mapping then
    /// works as before, unprotected).
    pub(crate) fn new(ptr: *const u8, len: usize) -> Option<Watch> {
        if ptr.is_null() || len == 0 {
            return None;
        }
        INSTALL.call_once(install);
        for slot in 0..SLOTS {
            if START[slot]
                .compare_exchange(0, usize::MAX, Ordering::AcqRel, Ordering::Relaxed)
                .is_ok()
            {
                STATE[slot].store(MAPPED, Ordering::Relaxed);
                LEN[slot].store(len, Ordering::Relaxed);
                // Published last: the handler matches only complete entries.
                START[slot].store(ptr as usize, Ordering::Release);
                return Some(Watch { slot });
            }
        }
        None
    }

    /// The file shrank under this mapping; it now holds private zeros.
    #[inline]
    pub(crate) fn truncated(&self) -> bool {
        STATE[self.slot].load(Ordering::Relaxed) == REPLACED
    }
}

impl Drop for Watch {
    fn drop(&mut self) {
        START[self.slot].store(0, Ordering::Release);
    }
}

fn install() {
    // SAFETY: a zeroed sigaction with a valid handler and SA_SIGINFO; PREVIOUS is
    // written here once, before the handler can run, and only read by the handler.
    unsafe {
        let mut sa: libc::sigaction = std::mem::zeroed();
        sa.sa_sigaction = on_sigbus as *const () as usize;
        sa.sa_flags = libc::SA_SIGINFO | libc::SA_ONSTACK;
        libc::sigemptyset(&mut sa.sa_mask);
        let prev = &raw mut PREVIOUS;
        libc::sigaction(libc::SIGBUS, &sa, (*prev).as_mut_ptr());
    }
}

extern "C" fn on_sigbus(_sig: libc::c_int, info: *mut libc::siginfo_t, _ctx: *mut libc::c_void) {
    // SAFETY: the kernel passes a valid siginfo for SA_SIGINFO handlers.
    let addr = unsafe { (*info).si_addr() } as usize;
    for slot in 0..SLOTS {
        let start = START[slot].load(Ordering::Acquire);
        if start == 0 || start == usize::MAX {
            continue;
        }
        let len = LEN[slot].load(Ordering::Relaxed);
        if addr >= start && addr < start.saturating_add(len) {
            // Once: threads that faulted on the old mapping while it was being replaced
            // wait for it and retry on the new one. A second replacement would wipe
            // what the producer wrote into the first.
            match STATE[slot].compare_exchange(
                MAPPED,
                REMAPPING,
                Ordering::AcqRel,
                Ordering::Acquire,
            ) {
                Ok(_) => {}
                Err(_) => {
                    while STATE[slot].load(Ordering::Acquire) == REMAPPING {
                        std::hint::spin_loop();
                    }
                    return;
                }
            }
            // SAFETY: replaces exactly the registered mapping (page-aligned, owned by
            // a live Region) with anonymous memory of the same size.
            let p = unsafe {
                libc::mmap(
                    start as *mut libc::c_void,
                    len,
                    libc::PROT_READ | libc::PROT_WRITE,
                    libc::MAP_FIXED | libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                    -1,
                    0,
                )
            };
            if p != libc::MAP_FAILED {
                STATE[slot].store(REPLACED, Ordering::Release);
                return;
            }
            STATE[slot].store(MAPPED, Ordering::Release);
        }
    }
    // Not a ring: put the previous disposition back; the access faults again under it.
    // SAFETY: PREVIOUS was filled by `install` before this handler was installed.
    unsafe {
        let prev = &raw const PREVIOUS;
        libc::sigaction(libc::SIGBUS, (*prev).as_ptr(), std::ptr::null_mut());
    }
}
