//! Helpers shared by host's test binaries (each binary uses some of them).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// Every file under `dir`, relative to it, with its bytes, sorted by path: two outputs
/// compared file by file.
pub fn tree(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().to_owned();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

/// The peak RSS (MB) of this process's waited-for children so far: alone in a test
/// binary, a child command's peak memory.
pub fn children_peak_rss_mb() -> f64 {
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: getrusage writes one rusage into the pointer we pass.
    assert_eq!(
        unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut ru) },
        0
    );
    ru.ru_maxrss as f64 / 1024.0 // kB on Linux
}
