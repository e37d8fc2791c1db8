//! `push` must never allocate: a counting global allocator watches it.

use daq::ring::{FrameProducer, Producer, ShmAccess, Start};
use schemas::{FrameMeta, WrenchSample};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

struct Counting;

static ALLOCS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    // Only the test thread counts: the harness's own threads allocate whenever they
    // like, which made a global count flaky.
    static COUNTING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

fn count() {
    if COUNTING.try_with(|c| c.get()).unwrap_or(false) {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn push_does_not_allocate() {
    COUNTING.with(|c| c.set(true));
    let dir = std::env::temp_dir().join(format!("forceact-alloc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut heap = Producer::<WrenchSample>::heap(1024).unwrap();
    let mut shm =
        Producer::<WrenchSample>::create(dir.join("w"), 1024, ShmAccess::default()).unwrap();
    let mut frames = FrameProducer::<FrameMeta>::heap(4, 64 * 1024).unwrap();
    let frame = vec![7u8; 50_000];
    // A reader attached, so the ring is in its usual state.
    let mut reader = heap.handle().reader(Start::Next);
    let mut s = WrenchSample::default();

    let before = ALLOCS.load(Ordering::Relaxed);
    for i in 0..100_000u64 {
        s.t_mono_ns = i;
        s.force[0] = i as f64;
        heap.push(&s);
        shm.push(&s);
        heap.beat(i);
        if i % 100 == 0 {
            frames.push(&FrameMeta::default(), &frame).unwrap();
        }
    }
    let after = ALLOCS.load(Ordering::Relaxed);
    assert_eq!(after - before, 0, "push allocated {} times", after - before);

    // And the counter does count: a reader copying a frame into a fresh Vec allocates.
    let mut fr = frames.reader(Start::Oldest);
    let mut buf = Vec::new();
    let before = ALLOCS.load(Ordering::Relaxed);
    assert!(fr.try_next(&mut buf).is_some());
    assert!(ALLOCS.load(Ordering::Relaxed) > before);
    assert!(reader.try_next().is_some());
}
