//! Ring push and read cost for a 64-byte sample, with 0, 1 and 2 readers attached and
//! draining on other threads, against `crossbeam_queue::ArrayQueue` and `rtrb` on the
//! same sample in the same run.
//!
//! `cargo bench -p daq --bench ring`

use criterion::{criterion_group, criterion_main, Criterion};
use crossbeam_queue::ArrayQueue;
use daq::ring::{Producer, Reader, Start};
use schemas::Sample;
use std::hint::black_box;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct S64([u64; 8]);

impl Sample for S64 {
    const TYPE_ID: u32 = 0xFFFD_0001;
    const NAME: &'static str = "S64";
}

const CAP: usize = 4096;

/// This thread's CPU time. With readers spinning on this 2-core machine the producer
/// thread is often descheduled; wall time then counts time it was not running at all,
/// so every push variant is measured both ways.
fn thread_cpu() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid timespec out-parameter.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// Benchmarks `push` under two clocks: `<name>/wall` and `<name>/thread_cpu`.
fn both_clocks(
    g: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    name: &str,
    mut push: impl FnMut(),
) {
    g.bench_function(format!("{name}/wall"), |b| b.iter(&mut push));
    g.bench_function(format!("{name}/thread_cpu"), |b| {
        b.iter_custom(|iters| {
            let t = thread_cpu();
            for _ in 0..iters {
                push();
            }
            thread_cpu() - t
        })
    });
}

fn sample(i: u64) -> S64 {
    S64([i; 8])
}

/// Reader threads that drain the ring as fast as they can until stopped.
fn spawn_readers(
    n: usize,
    p: &Producer<S64>,
    stop: &Arc<AtomicBool>,
) -> Vec<std::thread::JoinHandle<u64>> {
    (0..n)
        .map(|_| {
            let mut r: Reader<S64> = p.handle().reader(Start::Next);
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut sum = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    match r.try_next() {
                        Some(got) => sum = sum.wrapping_add(got.sample.0[0]),
                        None => std::hint::spin_loop(),
                    }
                }
                sum
            })
        })
        .collect()
}

fn ring_push(c: &mut Criterion) {
    let mut g = c.benchmark_group("push_64B");
    for readers in [0usize, 1, 2] {
        let mut p = Producer::<S64>::heap(CAP).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let threads = spawn_readers(readers, &p, &stop);
        let mut i = 0u64;
        both_clocks(&mut g, &format!("forceact_ring/{readers}_readers"), || {
            i += 1;
            p.push(black_box(&sample(i)));
        });
        stop.store(true, Ordering::Relaxed);
        for t in threads {
            black_box(t.join().unwrap());
        }
    }

    // Baselines: the same sample into a bounded queue that a consumer thread drains.
    // (Both are SPSC/MPMC queues, not broadcast: one consumer each.)
    {
        let q = Arc::new(ArrayQueue::<S64>::new(CAP));
        let stop = Arc::new(AtomicBool::new(false));
        let (q2, s2) = (q.clone(), stop.clone());
        let t = std::thread::spawn(move || {
            while !s2.load(Ordering::Relaxed) {
                if q2.pop().is_none() {
                    std::hint::spin_loop();
                }
            }
        });
        let mut i = 0u64;
        both_clocks(&mut g, "crossbeam_ArrayQueue_force_push/1_consumer", || {
            i += 1;
            black_box(q.force_push(black_box(sample(i))));
        });
        stop.store(true, Ordering::Relaxed);
        t.join().unwrap();
    }
    {
        let (mut tx, mut rx) = rtrb::RingBuffer::<S64>::new(CAP);
        let stop = Arc::new(AtomicBool::new(false));
        let s2 = stop.clone();
        let t = std::thread::spawn(move || {
            while !s2.load(Ordering::Relaxed) {
                if rx.pop().is_err() {
                    std::hint::spin_loop();
                }
            }
        });
        let mut i = 0u64;
        // rtrb rejects when full instead of overwriting; count that as a push.
        both_clocks(&mut g, "rtrb/1_consumer", || {
            i += 1;
            let _ = black_box(tx.push(black_box(sample(i))));
        });
        stop.store(true, Ordering::Relaxed);
        t.join().unwrap();
    }
    g.finish();
}

/// Read cost: fill, then time reading the filled samples back, on one thread.
fn ring_read(c: &mut Criterion) {
    let mut g = c.benchmark_group("read_64B");
    let batch = (CAP - 1) as u64;
    {
        let mut p = Producer::<S64>::heap(CAP).unwrap();
        let mut r = p.handle().reader(Start::Next);
        g.bench_function("forceact_ring", |b| {
            b.iter_custom(|iters| {
                timed_batches(
                    iters,
                    batch,
                    |n| {
                        for i in 0..n {
                            p.push(&sample(i));
                        }
                    },
                    |n| {
                        for _ in 0..n {
                            black_box(r.try_next());
                        }
                    },
                )
            })
        });
    }
    {
        let q = ArrayQueue::<S64>::new(CAP);
        g.bench_function("crossbeam_ArrayQueue", |b| {
            b.iter_custom(|iters| {
                timed_batches(
                    iters,
                    batch,
                    |n| {
                        for i in 0..n {
                            let _ = q.push(sample(i));
                        }
                    },
                    |n| {
                        for _ in 0..n {
                            black_box(q.pop());
                        }
                    },
                )
            })
        });
    }
    {
        let (mut tx, mut rx) = rtrb::RingBuffer::<S64>::new(CAP);
        g.bench_function("rtrb", |b| {
            b.iter_custom(|iters| {
                timed_batches(
                    iters,
                    batch,
                    |n| {
                        for i in 0..n {
                            let _ = tx.push(sample(i));
                        }
                    },
                    |n| {
                        for _ in 0..n {
                            let _ = black_box(rx.pop());
                        }
                    },
                )
            })
        });
    }
    g.finish();
}

/// Runs `iters` timed reads in batches of at most `batch`, refilling (untimed) first.
fn timed_batches(
    iters: u64,
    batch: u64,
    mut fill: impl FnMut(u64),
    mut read: impl FnMut(u64),
) -> Duration {
    let mut total = Duration::ZERO;
    let mut left = iters;
    while left > 0 {
        let n = left.min(batch);
        fill(n);
        let t = Instant::now();
        read(n);
        total += t.elapsed();
        left -= n;
    }
    total
}

criterion_group! {
    name = benches;
    config = Criterion::default().warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(3));
    targets = ring_push, ring_read
}
criterion_main!(benches);
