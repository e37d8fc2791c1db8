//! A bounded, deterministic fuzz of every reader of untrusted bytes in daq: the RDT
//! decoder, the streamer JSON decoder, the MJPEG multipart parser and the MCAP recovery
//! scanner (with `schemas::mcap_bounds`). Inputs are random bytes and mutations (bit
//! flips, byte overwrites, cuts, splices, inserted length fields) of valid inputs, from
//! fixed seeds, so a failure reproduces. Nothing may panic, every step must make
//! progress, and memory stays bounded (peak RSS of this test binary). Run in CI with
//! the other tests; `FUZZ_ROUNDS` raises the count for a longer run.

use daq::drivers::ati::rdt::{Calibration, RdtDecoder};
use daq::drivers::ati::AtiStats;
use daq::drivers::camera::mjpeg_http::{Boundary, MultipartParser, Step};
use daq::drivers::dvrk::{PsmDecoder, PsmRings, PsmStats};
use daq::ring::Producer;
use std::sync::Arc;
use std::time::Duration;

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn bytes(&mut self, n: usize) -> Vec<u8> {
        // (callers pick n first: `let n = r.below(k); r.bytes(n)`)
        (0..n).map(|_| self.next() as u8).collect()
    }
}

/// One random mutation of `seed`.
fn mutate(r: &mut Rng, seed: &[u8]) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..1 + r.below(4) {
        match r.below(6) {
            0 if !v.is_empty() => {
                let i = r.below(v.len());
                v[i] ^= 1 << r.below(8);
            }
            1 if !v.is_empty() => {
                let i = r.below(v.len());
                v[i] = r.next() as u8;
            }
            2 => v.truncate(r.below(v.len() + 1)),
            3 => {
                let i = r.below(v.len() + 1);
                let extra = {
                    let n = r.below(64);
                    r.bytes(n)
                };
                v.splice(i..i, extra);
            }
            4 => {
                // A length field claiming something huge.
                let i = r.below(v.len() + 1);
                let big = [u64::MAX, 1 << 40, u32::MAX as u64][r.below(3)];
                v.splice(i..i, big.to_le_bytes());
            }
            _ => {
                let i = r.below(v.len() + 1);
                let j = r.below(seed.len() + 1);
                v.splice(i..i, seed[j..].iter().copied().take(200));
            }
        }
    }
    v
}

fn rounds() -> usize {
    std::env::var("FUZZ_ROUNDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20_000)
}

fn peak_rss_mb() -> f64 {
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: getrusage writes one rusage into the pointer we pass.
    assert_eq!(unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) }, 0);
    ru.ru_maxrss as f64 / 1024.0
}

#[test]
fn rdt_decoder_survives_anything() {
    let mut r = Rng(0x5eed_0001);
    let stats = Arc::new(AtiStats::default());
    let cal = Calibration::offline(1_000_000.0, 1_000_000.0);
    let mut dec = RdtDecoder::new(&cal, stats.clone(), 0).unwrap();
    let mut out = Producer::heap(1 << 10).unwrap();
    let mut valid = Vec::new();
    for seq in 1..=4u32 {
        valid.extend(seq.to_be_bytes());
        valid.extend(seq.to_be_bytes());
        valid.extend(0u32.to_be_bytes());
        for a in 0..6 {
            valid.extend((1000i32 * a).to_be_bytes());
        }
    }
    for i in 0..rounds() {
        let d = if i % 3 == 0 {
            {
                let n = r.below(1500);
                r.bytes(n)
            }
        } else {
            mutate(&mut r, &valid)
        };
        let pushed = dec.datagram(&d, i as u64 * 1_250_000, &mut out);
        assert!(
            pushed as usize <= d.len() / 36,
            "{pushed} samples from {} bytes",
            d.len()
        );
    }
    assert!(peak_rss_mb() < 400.0);
}

#[test]
fn streamer_json_decoder_survives_anything() {
    let mut r = Rng(0x5eed_0002);
    let mut dec = PsmDecoder::new(Arc::new(PsmStats::default()), Duration::from_secs(1));
    let mut rings = PsmRings {
        measured: Producer::heap(1 << 10).unwrap(),
        setpoint: Producer::heap(1 << 10).unwrap(),
        state: Producer::heap(1 << 10).unwrap(),
    };
    let seeds: [&[u8]; 4] = [
        br#"{"measured_js":{"Name":["outer_yaw","outer_pitch","outer_insertion","outer_roll","outer_wrist_pitch","outer_wrist_yaw"],"Position":[0.1,-0.2,0.12,0.01,0.04,-0.05],"Velocity":[0,0,0,0,0,0],"Effort":[0,0,0,0,0,0],"Timestamp":1834.55,"AutomaticTimestamp":false,"Valid":true}}"#,
        br#"{"jaw/measured_js":{"Name":["jaw"],"Position":[0.52],"Velocity":[0.0],"Effort":[0.02],"Timestamp":1834.55,"Valid":true}}"#,
        br#"{"operating_state":{"State":"ENABLED","IsHomed":true,"IsBusy":false,"Timestamp":1834.55,"Valid":true}}"#,
        br#"{"setpoint_js":{"Position":[null,1e308,-1e308,0,0,0],"Timestamp":1,"Valid":false}}"#,
    ];
    for i in 0..rounds() {
        let d = if i % 5 == 0 {
            {
                let n = r.below(4096);
                r.bytes(n)
            }
        } else {
            mutate(&mut r, seeds[i % seeds.len()])
        };
        dec.datagram(&d, i as u64 * 10_000_000, &mut rings);
    }
    assert!(peak_rss_mb() < 400.0);
}

#[test]
fn mjpeg_parser_survives_anything_and_always_progresses() {
    let mut r = Rng(0x5eed_0003);
    let max_frame = 64 << 10;
    let part = |jpeg: &[u8]| {
        let mut p = b"--frame\r\nContent-Type: image/jpeg\r\n".to_vec();
        p.extend(
            format!(
                "Content-Length: {}\r\nX-Timestamp: 12.5\r\n\r\n",
                jpeg.len()
            )
            .bytes(),
        );
        p.extend(jpeg);
        p.extend(b"\r\n");
        p
    };
    let mut jpeg = vec![0xFF, 0xD8, 0xFF, 0xE0];
    jpeg.extend(r.bytes(300));
    jpeg.extend([0xFF, 0xD9]);
    let valid: Vec<u8> = [part(&jpeg), part(&jpeg), part(&jpeg)].concat();
    let mut frames = 0;
    for i in 0..rounds() / 4 {
        let stream = if i % 4 == 0 {
            {
                let n = r.below(8192);
                r.bytes(n)
            }
        } else {
            mutate(&mut r, &valid)
        };
        let mut p = MultipartParser::new(Boundary::new(b"frame").unwrap(), max_frame);
        // Feed in random-sized reads, as a socket would.
        let mut buf: Vec<u8> = Vec::new();
        let mut fed = 0;
        let mut steps = 0;
        loop {
            steps += 1;
            assert!(steps < 100_000, "no progress on input {i}");
            match p.step(&buf) {
                Step::Need => {
                    if fed == stream.len() {
                        break;
                    }
                    let n = (1 + r.below(700)).min(stream.len() - fed);
                    buf.extend_from_slice(&stream[fed..fed + n]);
                    fed += n;
                }
                Step::Consumed(n) | Step::Malformed(n) | Step::Oversized(n) => {
                    assert!(n <= buf.len(), "consumed {n} of {}", buf.len());
                    if n == 0 && fed == stream.len() {
                        break;
                    }
                    buf.drain(..n);
                }
                Step::Frame { off, len, .. } => {
                    assert!(off + len <= buf.len() && len <= max_frame);
                    frames += 1;
                    buf.drain(..off + len);
                }
            }
            assert!(
                buf.len() <= max_frame + 64 * 1024,
                "the parser held {} bytes",
                buf.len()
            );
        }
    }
    assert!(
        frames > 0,
        "no valid frame was ever found: the fuzz would test nothing"
    );
    assert!(peak_rss_mb() < 400.0);
}

#[test]
fn mcap_scanner_survives_anything_with_bounded_memory() {
    let mut r = Rng(0x5eed_0004);
    let mut file = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .chunk_size(Some(2048))
            .create(&mut file)
            .unwrap();
        let ch = w.add_channel(0, "/x", "raw", &Default::default()).unwrap();
        for i in 0..300u64 {
            let h = mcap::records::MessageHeader {
                channel_id: ch,
                sequence: i as u32,
                log_time: i,
                publish_time: i,
            };
            w.write_to_known_channel(&h, &r.bytes(40)).unwrap();
        }
        w.finish().unwrap();
    }
    let valid = file.into_inner();
    for i in 0..rounds() / 20 {
        let d = if i % 10 == 0 {
            let mut d = b"\x89MCAP0\r\n".to_vec();
            d.extend({
                let n = r.below(4096);
                r.bytes(n)
            });
            d
        } else {
            mutate(&mut r, &valid)
        };
        if std::env::var_os("FUZZ_DUMP").is_some() {
            std::fs::write("/tmp/fuzz_last.mcap", &d).unwrap();
        }
        let (n, _) = schemas::mcap_bounds::trusted_len(&d);
        assert!(n <= d.len());
        let s = daq::recorder::recover::scan(&d);
        assert!(s.messages.len() <= 300 + d.len() / 8);
    }
    let peak = peak_rss_mb();
    eprintln!("peak RSS {peak:.0} MB");
    assert!(peak < 400.0, "peak RSS {peak:.0} MB");
}
