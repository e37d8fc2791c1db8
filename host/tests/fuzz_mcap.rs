//! A bounded, deterministic fuzz of the MCAP readers that `host inspect`, `validate`,
//! `build` (`schemas::read::scan`, streams decoded) and `host recover`
//! (`recover_bytes`) run on untrusted files: a real synthetic recording, then random
//! bytes behind the magic and mutations of it (bit flips, overwrites, cuts, splices,
//! huge length fields) from a fixed seed, so a failure reproduces. Nothing may panic and
//! memory stays bounded (peak RSS of this test binary). `FUZZ_ROUNDS` (default 20,000)
//! scales the count as in daq's `fuzz_readers`: a twentieth of it here.

use host::synth::{self, SynthSpec};
use std::io::Cursor;
use std::path::Path;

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
        (0..n).map(|_| self.next() as u8).collect()
    }
}

/// One to four random mutations of `seed`.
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
                let n = r.below(64);
                let extra = r.bytes(n);
                v.splice(i..i, extra);
            }
            4 => {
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

/// Peak resident memory of this process, MB (VmHWM).
fn peak_rss_mb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let kb: f64 = s
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap();
    kb / 1024.0
}

#[test]
fn host_mcap_readers_survive_anything_with_bounded_memory() {
    let mut r = Rng(0x5eed_0105);
    let mut file = Cursor::new(Vec::new());
    synth::write_episode_to(
        &mut file,
        &SynthSpec {
            duration_s: 0.5,
            width: 16,
            height: 12,
            chunk_size: 4096,
            ..SynthSpec::default()
        },
    )
    .unwrap();
    let valid = file.into_inner();
    let path = Path::new("fuzz.mcap");
    let dir = tempfile::tempdir().unwrap();
    let on_disk = dir.path().join("fuzz.mcap");
    let (mut messages, mut recovered) = (0usize, 0usize);
    for i in 0..rounds() / 20 {
        let d = if i % 10 == 0 {
            let mut d = b"\x89MCAP0\r\n".to_vec();
            let n = r.below(4096);
            d.extend(r.bytes(n));
            d
        } else {
            mutate(&mut r, &valid)
        };
        if std::env::var_os("FUZZ_DUMP").is_some() {
            std::fs::write("/tmp/fuzz_host_last.mcap", &d).unwrap();
        }
        let mut streams = schemas::read::Streams::default();
        let s = schemas::read::scan(path, &d, Some(&mut streams));
        // The reader that streams the file record by record finds the same.
        std::fs::write(&on_disk, &d).unwrap();
        let mut from_file = schemas::read::Streams::default();
        let sf = schemas::read::scan_file(&on_disk, Some(&mut from_file)).unwrap();
        same_scan(&s, &sf, &streams, &from_file);
        let n: u64 = s.channels.values().map(|c| c.count).sum();
        assert!(
            n as usize <= d.len() / 8,
            "{n} messages in {} bytes",
            d.len()
        );
        messages += n as usize;
        let mut out = Cursor::new(Vec::new());
        if host::recover::recover_bytes(&d, &mut out).is_ok() {
            recovered += 1;
            // At most what the input's chunks may decompress to (mcap_bounds refuses
            // a ratio above 1024), plus the schemas and summary a new file carries.
            let len = out.get_ref().len();
            assert!(
                len <= 64 * 1024 + 1024 * d.len(),
                "{len} bytes recovered from {}",
                d.len()
            );
        }
    }
    let peak = peak_rss_mb();
    eprintln!(
        "{} inputs: {messages} messages read, {recovered} recovered; peak RSS {peak:.0} MB",
        rounds() / 20
    );
    // Some mutations leave most of the file readable: the readers were exercised.
    assert!(messages > 0 && recovered > 0);
    assert!(peak < 400.0, "peak RSS {peak:.0} MB");
}

/// What `scan` of a buffer and `scan_file` of the same bytes found must agree.
fn same_scan(
    a: &schemas::read::Scan,
    b: &schemas::read::Scan,
    sa: &schemas::read::Streams,
    sb: &schemas::read::Streams,
) {
    let counts = |s: &schemas::read::Scan| {
        s.channels
            .values()
            .map(|c| (c.id, c.count, c.bytes, c.decode_errors))
            .collect::<Vec<_>>()
    };
    assert_eq!(
        (a.finished, a.chunks, a.attachments, &a.error, &a.metadata),
        (b.finished, b.chunks, b.attachments, &b.error, &b.metadata)
    );
    assert_eq!(counts(a), counts(b));
    assert_eq!(sa.input.wrench.len(), sb.input.wrench.len());
    assert_eq!(sa.input.left.len(), sb.input.left.len());
    assert_eq!(sa.events, sb.events);
}
