//! Model check of the ring's publication protocol with loom: every interleaving (up to
//! a preemption bound) of a producer and a reader, under the C11 memory model loom
//! simulates, must give whole samples in order and loss counts that equal the gaps.
//!
//! Run: `RUSTFLAGS="--cfg loom" cargo test -p daq --test ring_loom --release`
//! (`scripts/loom` does this in its own target dir). `LOOM_MAX_PREEMPTIONS` raises the
//! bound for the thorough run; CI uses the default of this file (3).
#![cfg(loom)]

use bytemuck::{Pod, Zeroable};
use daq::ring::{Producer, Reader, Start};
use schemas::Sample;

/// Two words that must agree: a torn copy pairs words of two different samples.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
struct Pair {
    seq: u64,
    neg: u64,
}

impl Pair {
    fn new(seq: u64) -> Self {
        Pair { seq, neg: !seq }
    }
}

impl Sample for Pair {
    const TYPE_ID: u32 = 0xFFFF_0101;
    const NAME: &'static str = "Pair";
}

fn builder() -> loom::model::Builder {
    let mut b = loom::model::Builder::new();
    if b.preemption_bound.is_none() {
        b.preemption_bound = Some(3);
    }
    b
}

/// Checks one received sample against the reader's expectation and advances it.
fn check(got: daq::ring::Received<Pair>, expect: &mut u64, received: &mut u64) {
    assert_eq!(got.sample, Pair::new(got.sample.seq), "torn sample");
    assert_eq!(
        got.sample.seq,
        *expect + got.lost_before,
        "gap not reported"
    );
    *expect = got.sample.seq + 1;
    *received += 1;
}

fn run(capacity: usize, pushes: u64, reads: usize) {
    builder().check(move || {
        let mut p = Producer::<Pair>::heap(capacity).unwrap();
        let mut r: Reader<Pair> = p.handle().reader(Start::Oldest);
        let t = loom::thread::spawn(move || {
            for i in 0..pushes {
                p.push(&Pair::new(i));
            }
            p
        });
        let (mut expect, mut received) = (0, 0);
        for _ in 0..reads {
            if let Some(got) = r.try_next() {
                check(got, &mut expect, &mut received);
            }
        }
        let p = t.join().unwrap();
        // Drain what is left once the producer is done: every sample is either
        // received or counted lost, none twice.
        while let Some(got) = r.try_next() {
            check(got, &mut expect, &mut received);
        }
        assert_eq!(expect, pushes);
        assert_eq!(received + r.lost_total(), pushes);
        drop(p);
    });
}

#[test]
fn reader_racing_a_producer_that_does_not_lap() {
    run(4, 2, 2);
}

#[test]
fn reader_racing_a_producer_that_laps_mid_copy() {
    run(2, 4, 2);
}
