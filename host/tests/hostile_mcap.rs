//! Crafted MCAPs cost bounded memory: a 64 KB file whose chunk declares 2 GiB of
//! decompressed data drove `host recover` to 23.6 GB (the OOM killer); now every reader
//! stops where that chunk begins and says why. Alone in its test binary, so the
//! children's peak RSS is the host commands'.

use std::path::Path;
use std::process::Command;

fn children_peak_rss_mb() -> f64 {
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: getrusage writes one rusage into the pointer we pass.
    assert_eq!(
        unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut ru) },
        0
    );
    ru.ru_maxrss as f64 / 1024.0 // kB on Linux
}

fn record(op: u8, body: &[u8]) -> Vec<u8> {
    let mut r = vec![op];
    r.extend((body.len() as u64).to_le_bytes());
    r.extend(body);
    r
}

fn string(s: &str) -> Vec<u8> {
    let mut v = (s.len() as u32).to_le_bytes().to_vec();
    v.extend(s.as_bytes());
    v
}

/// Magic, a header, and one zstd chunk of `compressed` noise declaring `declared` bytes.
fn lying_mcap(declared: u64, compressed: usize) -> Vec<u8> {
    let mut f = b"\x89MCAP0\r\n".to_vec();
    let mut h = string("ros2");
    h.extend(string("crafted"));
    f.extend(record(0x01, &h));
    let mut c = Vec::new();
    c.extend(0u64.to_le_bytes());
    c.extend(1u64.to_le_bytes());
    c.extend(declared.to_le_bytes());
    c.extend(0u32.to_le_bytes());
    c.extend(string("zstd"));
    c.extend((compressed as u64).to_le_bytes());
    let mut x = 0x2545_f491_4f6c_dd1du64;
    for _ in 0..compressed {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        c.push(x as u8);
    }
    f.extend(record(0x06, &c));
    f
}

fn host(args: &[&str]) -> (i32, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_host"))
        .args(args)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    (o.status.code().unwrap_or(-1), text)
}

fn p(x: &Path) -> &str {
    x.to_str().unwrap()
}

#[test]
fn a_chunk_that_lies_about_its_size_costs_no_memory() {
    let dir = tempfile::tempdir().unwrap();
    for (name, declared, compressed) in [("64k", 2u64 << 30, 64 << 10), ("2k", 750 << 20, 2 << 10)]
    {
        let input = dir.path().join(format!("{name}.mcap"));
        std::fs::write(&input, lying_mcap(declared, compressed)).unwrap();
        let out = dir.path().join(format!("{name}-recovered.mcap"));
        let (code, text) = host(&["recover", p(&input), "-o", p(&out)]);
        assert_ne!(
            code, 0,
            "nothing was recovered, which is not a success: {text}"
        );
        assert!(text.contains("declares"), "{text}");
        let (code, text) = host(&["validate", p(&input)]);
        assert_eq!(code, 1, "{text}");
        assert!(text.contains("declares"), "{text}");
        let (code, text) = host(&["inspect", p(&input)]);
        assert!(code == 0 || code == 1, "{code}: {text}");
    }
    let peak = children_peak_rss_mb();
    eprintln!("peak RSS of the host commands: {peak:.0} MB");
    assert!(peak < 200.0, "peak RSS {peak:.0} MB");
}
