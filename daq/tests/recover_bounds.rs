//! `daq recover` on a crafted MCAP whose chunk declares 2 GiB of decompressed data from
//! 64 KB: it reads up to that chunk, says so, and its peak memory stays small. Alone in
//! its test binary, so the children's peak RSS is daq's.

use std::process::Command;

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

#[test]
fn a_chunk_that_lies_about_its_size_costs_no_memory() {
    let dir = std::env::temp_dir().join(format!("fa-recover-bounds-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut f = b"\x89MCAP0\r\n".to_vec();
    let mut h = string("ros2");
    h.extend(string("crafted"));
    f.extend(record(0x01, &h));
    let mut c = Vec::new();
    c.extend(0u64.to_le_bytes());
    c.extend(1u64.to_le_bytes());
    c.extend((2u64 << 30).to_le_bytes());
    c.extend(0u32.to_le_bytes());
    c.extend(string("zstd"));
    c.extend((64u64 << 10).to_le_bytes());
    c.extend((0..64 << 10).map(|i: u32| (i.wrapping_mul(2_654_435_761) >> 24) as u8));
    f.extend(record(0x06, &c));
    let input = dir.join("lying.mcap");
    std::fs::write(&input, &f).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_daq"))
        .arg("recover")
        .arg(&input)
        .arg(dir.join("out.mcap"))
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: getrusage writes one rusage into the pointer we pass.
    assert_eq!(
        unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut ru) },
        0
    );
    let peak_mb = ru.ru_maxrss as f64 / 1024.0;
    eprintln!("daq recover: {text}; peak RSS {peak_mb:.0} MB");
    assert!(
        text.contains("declares 2147483648 decompressed bytes"),
        "{text}"
    );
    assert!(peak_mb < 100.0, "peak RSS {peak_mb:.0} MB");
    let _ = std::fs::remove_dir_all(&dir);
}
