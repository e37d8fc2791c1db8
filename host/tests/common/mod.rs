//! Helpers shared by host's test binaries.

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
