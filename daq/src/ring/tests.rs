//! In-process ring tests. Everything but the shared-memory file tests also runs under
//! Miri (`cargo +nightly miri test -p daq ring::`).

use super::*;
use bytemuck::{Pod, Zeroable};

/// A 64-byte sample whose words all derive from its sequence number, so a torn read
/// (words from two different samples) is detected.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
struct Seq64 {
    seq: u64,
    words: [u64; 6],
    check: u64,
}

impl Seq64 {
    fn new(seq: u64) -> Self {
        let mut words = [0; 6];
        let mut x = seq;
        for w in &mut words {
            x = x.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(1);
            *w = x;
        }
        let check = words.iter().fold(seq, |a, w| a.rotate_left(7) ^ w);
        Seq64 { seq, words, check }
    }

    fn is_whole(&self) -> bool {
        *self == Seq64::new(self.seq)
    }
}

impl Sample for Seq64 {
    const TYPE_ID: u32 = 0xFFFF_0001;
    const NAME: &'static str = "Seq64";
}

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
struct Other {
    a: u64,
}

impl Sample for Other {
    const TYPE_ID: u32 = 0xFFFF_0002;
    const NAME: &'static str = "Other";
}

#[test]
fn reads_in_order_without_loss() {
    let mut p = Producer::<Seq64>::heap(8).unwrap();
    let mut r = p.handle().reader(Start::Oldest);
    assert!(r.try_next().is_none());
    for round in 0..5u64 {
        for i in 0..6 {
            p.push(&Seq64::new(round * 6 + i));
        }
        for i in 0..6 {
            let got = r.try_next().unwrap();
            assert_eq!(got.sample, Seq64::new(round * 6 + i));
            assert_eq!(got.lost_before, 0);
        }
        assert!(r.try_next().is_none());
    }
    assert_eq!(r.lost_total(), 0);
}

#[test]
fn a_lapped_reader_counts_exactly_what_it_lost() {
    let mut p = Producer::<Seq64>::heap(4).unwrap();
    let mut r = p.handle().reader(Start::Oldest);
    for i in 0..10 {
        p.push(&Seq64::new(i));
    }
    // Capacity 4: samples 7, 8, 9 are intact (slot of a would-be 10 is not at risk, but
    // the reader keeps one slot of margin for the write in flight).
    let first = r.try_next().unwrap();
    assert_eq!(first.sample.seq, 7);
    assert_eq!(first.lost_before, 7);
    assert_eq!(r.try_next().unwrap().sample.seq, 8);
    assert_eq!(r.try_next().unwrap().lost_before, 0);
    assert!(r.try_next().is_none());
    assert_eq!(r.lost_total(), 7);
}

#[test]
fn readers_are_independent_and_start_where_asked() {
    let mut p = Producer::<Seq64>::heap(16).unwrap();
    for i in 0..3 {
        p.push(&Seq64::new(i));
    }
    let h = p.handle();
    let mut oldest = h.reader(Start::Oldest);
    let mut next = h.reader(Start::Next);
    assert!(next.try_next().is_none());
    p.push(&Seq64::new(3));
    assert_eq!(next.try_next().unwrap().sample.seq, 3);
    let seqs: Vec<u64> = std::iter::from_fn(|| oldest.try_next())
        .map(|r| r.sample.seq)
        .collect();
    assert_eq!(seqs, vec![0, 1, 2, 3]);
    assert_eq!(next.latest().unwrap().seq, 3);
}

#[test]
fn latest_is_the_newest_sample() {
    let mut p = Producer::<Seq64>::heap(4).unwrap();
    let r = p.handle().reader(Start::Next);
    assert!(r.latest().is_none());
    for i in 0..9 {
        p.push(&Seq64::new(i));
        assert_eq!(r.latest().unwrap().seq, i);
    }
}

#[test]
fn producer_status_reports_closed_live_and_stalled() {
    let p = Producer::<Seq64>::heap(4).unwrap();
    let r = p.handle().reader(Start::Next);
    p.beat(1_000);
    assert_eq!(r.producer_status(1_500, 1_000), ProducerStatus::Live);
    assert_eq!(
        r.producer_status(5_000, 1_000),
        ProducerStatus::Stalled { silent_ns: 4_000 }
    );
    drop(p);
    assert_eq!(r.producer_status(5_000, 1_000), ProducerStatus::Closed);
}

#[test]
fn bad_capacity_is_refused() {
    assert!(matches!(
        Producer::<Seq64>::heap(3),
        Err(RingError::Parameters(_))
    ));
    assert!(matches!(
        Producer::<Seq64>::heap(1),
        Err(RingError::Parameters(_))
    ));
}

#[test]
fn concurrent_reader_never_sees_a_torn_sample() {
    // Small ring, fast producer: the reader is lapped often, mid-copy too.
    let total: u64 = if cfg!(miri) { 300 } else { 200_000 };
    let mut p = Producer::<Seq64>::heap(4).unwrap();
    let h = p.handle();
    let mut readers: Vec<_> = (0..2).map(|_| h.reader(Start::Oldest)).collect();
    std::thread::scope(|s| {
        let checks: Vec<_> = readers
            .drain(..)
            .map(|mut r| {
                s.spawn(move || {
                    let mut expect = 0u64;
                    let mut received = 0u64;
                    loop {
                        match r.try_next() {
                            Some(got) => {
                                assert!(got.sample.is_whole(), "torn sample {:?}", got.sample);
                                assert_eq!(got.sample.seq, expect + got.lost_before);
                                expect = got.sample.seq + 1;
                                received += 1;
                            }
                            None if expect == total => break,
                            None if r.producer_status(0, u64::MAX) == ProducerStatus::Closed
                                && r.backlog() == 0 =>
                            {
                                break
                            }
                            None => std::hint::spin_loop(),
                        }
                    }
                    (received, r.lost_total(), expect)
                })
            })
            .collect();
        for i in 0..total {
            p.push(&Seq64::new(i));
        }
        drop(p);
        for c in checks {
            let (received, lost, end) = c.join().unwrap();
            assert_eq!(end, total);
            assert_eq!(received + lost, total);
        }
    });
}

#[test]
fn frames_round_trip_with_metadata() {
    let mut p = FrameProducer::<Other>::heap(4, 1000).unwrap();
    let mut r = p.reader(Start::Oldest);
    let mut buf = Vec::new();
    for (i, len) in [0usize, 1, 7, 8, 9, 1000].into_iter().enumerate() {
        let frame: Vec<u8> = (0..len).map(|b| (b * 31 + i) as u8).collect();
        p.push(&Other { a: i as u64 }, &frame).unwrap();
        let got = r.try_next(&mut buf).unwrap();
        assert_eq!(got.meta.a, i as u64);
        assert_eq!(got.len, len);
        assert_eq!(buf, frame);
    }
    assert_eq!(
        p.push(&Other { a: 0 }, &[0; 1001]),
        Err(frames::FrameTooLarge {
            len: 1001,
            max: 1000
        })
    );
}

#[test]
fn a_latency_is_taken_off_arrival_stamps_only() {
    let mut p = Producer::<schemas::WrenchSample>::heap(8).unwrap();
    let mut r = p.handle().reader(Start::Oldest);
    let w = |t| schemas::WrenchSample {
        t_mono_ns: t,
        rdt_sequence: 3,
        ..Default::default()
    };
    p.push(&w(1_000_000));
    p.set_latency(250_000);
    p.push(&w(1_000_000));
    p.push(&w(100)); // earlier than the latency: clamped at 0, not wrapped
    let got: Vec<_> = std::iter::from_fn(|| r.try_next().map(|x| x.sample)).collect();
    assert_eq!(got, vec![w(1_000_000), w(750_000), w(0)]);
    // A record stamped by its producer (an episode event) is left as it is.
    let mut e = Producer::<schemas::EpisodeEvent>::heap(8).unwrap();
    let mut re = e.handle().reader(Start::Oldest);
    e.set_latency(250_000);
    let ev = schemas::EpisodeEvent {
        t_mono_ns: 1_000_000,
        ..Default::default()
    };
    e.push(&ev);
    assert_eq!(re.try_next().unwrap().sample, ev);
    // Frames: the metadata's stamp moves, the pixels do not.
    let mut f = FrameProducer::<schemas::FrameMeta>::heap(4, 16).unwrap();
    let mut rf = f.reader(Start::Oldest);
    f.set_latency(40_000_000);
    let meta = schemas::FrameMeta {
        t_mono_ns: 100_000_000,
        device_time_ns: 7,
        ..Default::default()
    };
    f.push(&meta, &[1, 2, 3]).unwrap();
    let mut buf = Vec::new();
    let got = rf.try_next(&mut buf).unwrap();
    assert_eq!(
        (got.meta.t_mono_ns, got.meta.device_time_ns, buf),
        (60_000_000, 7, vec![1, 2, 3])
    );
}

#[test]
fn frames_lapped_are_counted() {
    let mut p = FrameProducer::<Other>::heap(2, 16).unwrap();
    let mut r = p.reader(Start::Oldest);
    for i in 0..5 {
        p.push(&Other { a: i }, &[i as u8; 16]).unwrap();
    }
    let mut buf = Vec::new();
    let got = r.try_next(&mut buf).unwrap();
    assert_eq!((got.meta.a, got.lost_before), (4, 4));
    assert_eq!(buf, [4u8; 16]);
    assert!(r.try_next(&mut buf).is_none());
}

#[cfg(not(miri))]
mod shm_files {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn tmp_path(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("forceact-ring-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    #[test]
    fn shared_ring_round_trip_and_cleanup() {
        let path = tmp_path("roundtrip");
        let mut p = Producer::<Seq64>::create(&path, 8, ShmAccess::default()).unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        let mut r = Reader::<Seq64>::open(&path, Start::Oldest).unwrap();
        p.push(&Seq64::new(0));
        p.push(&Seq64::new(1));
        assert_eq!(r.try_next().unwrap().sample, Seq64::new(0));
        assert_eq!(r.try_next().unwrap().sample, Seq64::new(1));
        drop(p);
        assert!(!path.exists(), "a clean shutdown removes the ring file");
        assert_eq!(r.producer_status(0, u64::MAX), ProducerStatus::Closed);
    }

    #[test]
    fn group_readable_when_asked() {
        let path = tmp_path("group");
        let gid = std::os::unix::fs::MetadataExt::gid(&std::fs::metadata("/proc/self").unwrap());
        let _p = Producer::<Seq64>::create(&path, 8, ShmAccess { group: Some(gid) }).unwrap();
        let meta = std::fs::metadata(&path).unwrap();
        assert_eq!(meta.permissions().mode() & 0o777, 0o640);
        assert_eq!(std::os::unix::fs::MetadataExt::gid(&meta), gid);
    }

    #[test]
    fn a_second_live_producer_is_refused() {
        let path = tmp_path("twice");
        let _p = Producer::<Seq64>::create(&path, 8, ShmAccess::default()).unwrap();
        let err = Producer::<Seq64>::create(&path, 8, ShmAccess::default())
            .err()
            .unwrap();
        assert!(
            matches!(err, RingError::InUse { pid, .. } if pid == std::process::id() as u64),
            "{err}"
        );
    }

    #[test]
    fn reader_refuses_the_wrong_type() {
        let path = tmp_path("wrongtype");
        let _p = Producer::<Seq64>::create(&path, 8, ShmAccess::default()).unwrap();
        let err = Reader::<Other>::open(&path, Start::Next).err().unwrap();
        assert!(matches!(err, RingError::Type { .. }), "{err}");
        let msg = err.to_string();
        assert!(
            msg.contains("Other") && msg.contains(path.to_str().unwrap()),
            "{msg}"
        );
        // A frame pool of the same type id is not a sample ring either.
        let err = FrameReader::<Seq64>::open(&path, Start::Next)
            .err()
            .unwrap();
        assert!(
            matches!(
                err,
                RingError::Type {
                    found_kind: "samples",
                    ..
                }
            ),
            "{err}"
        );
    }

    fn patch_word(path: &std::path::Path, word: usize, value: u64) {
        use std::io::{Seek, SeekFrom, Write};
        let mut f = std::fs::OpenOptions::new().write(true).open(path).unwrap();
        f.seek(SeekFrom::Start(word as u64 * 8)).unwrap();
        f.write_all(&value.to_ne_bytes()).unwrap();
    }

    #[test]
    fn reader_refuses_bad_headers() {
        let path = tmp_path("tampered");
        let _p = Producer::<Seq64>::create(&path, 8, ShmAccess::default()).unwrap();
        patch_word(&path, layout::W_VERSION, 99);
        let err = Reader::<Seq64>::open(&path, Start::Next).err().unwrap();
        assert!(matches!(err, RingError::Version { found: 99, .. }), "{err}");
        patch_word(&path, layout::W_VERSION, layout::LAYOUT_VERSION);
        patch_word(&path, layout::W_CAPACITY, 6);
        let err = Reader::<Seq64>::open(&path, Start::Next).err().unwrap();
        assert!(matches!(err, RingError::Geometry { .. }), "{err}");
        patch_word(&path, layout::W_CAPACITY, 1 << 20);
        let err = Reader::<Seq64>::open(&path, Start::Next).err().unwrap();
        assert!(matches!(err, RingError::Geometry { .. }), "{err}");
        patch_word(&path, layout::W_CAPACITY, 8);
        patch_word(&path, layout::W_MAGIC, 0);
        let err = Reader::<Seq64>::open(&path, Start::Next).err().unwrap();
        assert!(matches!(err, RingError::NotARing { .. }), "{err}");

        let short = tmp_path("short");
        std::fs::write(&short, [0u8; 10]).unwrap();
        let err = Reader::<Seq64>::open(&short, Start::Next).err().unwrap();
        assert!(matches!(err, RingError::NotARing { .. }), "{err}");
        let err = Reader::<Seq64>::open(tmp_path("absent"), Start::Next)
            .err()
            .unwrap();
        assert!(matches!(err, RingError::Open { .. }), "{err}");
        assert!(err.to_string().contains("is the producer (daq) running"));
    }

    #[test]
    fn shared_frame_pool_round_trip() {
        let path = tmp_path("frames");
        let mut p = FrameProducer::<Other>::create(&path, 4, 4096, ShmAccess::default()).unwrap();
        let mut r = FrameReader::<Other>::open(&path, Start::Oldest).unwrap();
        let frame: Vec<u8> = (0..3001u32).map(|i| (i % 251) as u8).collect();
        p.push(&Other { a: 42 }, &frame).unwrap();
        let mut buf = Vec::new();
        let got = r.try_next(&mut buf).unwrap();
        assert_eq!((got.meta.a, got.len), (42, 3001));
        assert_eq!(buf, frame);
        assert_eq!(r.max_frame_bytes(), 4096);
    }

    /// A ring file truncated under its mappings (another process of the owner, a stray
    /// `truncate`): touching it would raise SIGBUS and kill the process. The reader reports
    /// `Truncated` instead, and the producer's process goes on.
    #[test]
    fn a_ring_truncated_under_its_mappings_is_reported_not_fatal() {
        let path = tmp_path("truncated");
        let mut p = Producer::<Seq64>::create(&path, 1 << 10, ShmAccess::default()).unwrap();
        for i in 0..10 {
            p.push(&Seq64::new(i));
        }
        let mut r = Reader::<Seq64>::open(&path, Start::Oldest).unwrap();
        assert_eq!(r.try_next().unwrap().sample, Seq64::new(0));
        assert_eq!(r.producer_status(now_ns(), u64::MAX), ProducerStatus::Live);

        std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len(0)
            .unwrap();
        // Each of these touches pages past the file's new end.
        let rest: Vec<_> = std::iter::from_fn(|| r.try_next()).collect();
        assert!(
            rest.is_empty(),
            "read {} samples from a truncated file",
            rest.len()
        );
        assert_eq!(
            r.producer_status(now_ns(), u64::MAX),
            ProducerStatus::Truncated
        );
        for i in 10..2000 {
            p.push(&Seq64::new(i));
        }
        // The producer's process lives on; its own in-process readers still work.
        let mut own = p.handle().reader(Start::Oldest);
        assert!(own.try_next().is_some_and(|x| x.sample.is_whole()));
        assert_eq!(p.published(), 2000);
    }

    /// An in-process reader that was behind the producer when the file was truncated:
    /// the samples it had not read are gone with the file, and it goes on with the next
    /// one the producer publishes (counted as lost), not a whole lap later.
    #[test]
    fn a_reader_behind_the_producer_goes_on_after_a_truncation() {
        let path = tmp_path("truncated-behind");
        let mut p = Producer::<Seq64>::create(&path, 1 << 10, ShmAccess::default()).unwrap();
        let mut own = p.handle().reader(Start::Oldest);
        for i in 0..10 {
            p.push(&Seq64::new(i));
        }
        for i in 0..3 {
            assert_eq!(own.try_next().unwrap().sample, Seq64::new(i));
        }
        std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len(0)
            .unwrap();
        // The first push after the truncation faults and gets the private zeros.
        p.push(&Seq64::new(10));
        let x = own
            .try_next()
            .expect("the sample published after the truncation");
        assert_eq!(x.sample, Seq64::new(10));
        assert_eq!(x.lost_before, 7, "samples 3-9 went with the file");
        p.push(&Seq64::new(11));
        assert_eq!(own.try_next().unwrap().sample, Seq64::new(11));
        assert!(own.try_next().is_none());
        assert_eq!(own.lost_total(), 7);
    }
}
