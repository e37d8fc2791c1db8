//! Camera drivers: one thread per eye, each stamping a frame with `CLOCK_MONOTONIC`
//! when its last byte has arrived and pushing it, bytes unchanged, into a
//! [`FrameProducer<FrameMeta>`](crate::ring::FrameProducer).
//!
//! - [`mjpeg_http`]: MJPEG over HTTP (`multipart/x-mixed-replace`): IP cameras,
//!   mjpg-streamer, the simulator.
//! - [`v4l2`]: a V4L2 capture device (frame grabber, UVC camera), MJPEG kept as JPEG or
//!   raw YUYV.
//! - `gstreamer` (cargo feature `gstreamer`): any pipeline ending in an `appsink`
//!   (DeckLink SDI in the lab, `videotestsrc ! jpegenc ! appsink` in its tests).
//! - [`pairing`]: left and right frames paired by nearest arrival time.
//!
//! Every driver runs as a [`CameraThread`], whose [`CameraStats`] (atomics) any thread
//! can read. The hot loop reuses its buffers: after warm-up it does not allocate, lock
//! or log; reconnects and errors are logged from the slow path.

#[cfg(feature = "gstreamer")]
pub mod gstreamer;
pub mod mjpeg_http;
pub mod pairing;
pub mod v4l2;

use schemas::{Eye, FrameEncoding, FrameMeta};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Why a camera driver could not start.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// The configuration is inconsistent.
    #[error("camera {device}: invalid configuration: {msg}; fix the rig file")]
    Config { device: String, msg: String },
    /// The capture device could not be opened.
    #[error("camera {device}: cannot open: {reason}; {fix}")]
    Open {
        device: String,
        reason: String,
        fix: &'static str,
    },
    /// The device opened but refused the format or the streaming set-up.
    #[error("camera {device}: {what} failed: {reason}; {fix}")]
    Setup {
        device: String,
        what: &'static str,
        reason: String,
        fix: &'static str,
    },
    /// The driver thread could not be started.
    #[error(
        "camera {device}: cannot start the driver thread: {source}; the system is out of resources"
    )]
    Spawn {
        device: String,
        #[source]
        source: std::io::Error,
    },
    /// The driver thread panicked (a bug: please report it with the log).
    #[error("camera {device}: the driver thread panicked; this is a bug, report it with the log")]
    Panicked { device: String },
}

/// Live counters of one camera driver. Only the driver thread writes them.
#[derive(Debug, Default)]
pub struct CameraStats {
    /// Frames pushed into the ring.
    pub frames: AtomicU64,
    /// Bytes received from the device (HTTP: the whole stream, headers included).
    pub bytes: AtomicU64,
    /// Parts or buffers that were not a usable frame (garbage, truncated, no SOF).
    pub malformed: AtomicU64,
    /// Frames larger than the frame pool's slots; skipped.
    pub oversized: AtomicU64,
    /// Frames whose device time is not after the newest one pushed (sent twice, or
    /// after a later frame); skipped.
    pub stale: AtomicU64,
    /// Successful (re)connections or stream starts.
    pub connects: AtomicU64,
    /// Reconnections after a stream ended, stalled or failed.
    pub reconnects: AtomicU64,
    /// Connection or start attempts that failed.
    pub connect_failures: AtomicU64,
    /// Streams that went silent for longer than the stall timeout.
    pub stalls: AtomicU64,
    /// Read errors (socket errors, device errors).
    pub read_errors: AtomicU64,
    /// `CLOCK_MONOTONIC` stamp of the newest frame.
    pub last_frame_ns: AtomicU64,
    pub last_width: AtomicU32,
    pub last_height: AtomicU32,
}

/// A copy of [`CameraStats`] at one moment.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct CameraStatsSnapshot {
    pub frames: u64,
    pub bytes: u64,
    pub malformed: u64,
    pub oversized: u64,
    pub stale: u64,
    pub connects: u64,
    pub reconnects: u64,
    pub connect_failures: u64,
    pub stalls: u64,
    pub read_errors: u64,
    pub last_frame_ns: u64,
    pub last_width: u32,
    pub last_height: u32,
}

impl CameraStats {
    pub fn snapshot(&self) -> CameraStatsSnapshot {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        CameraStatsSnapshot {
            frames: g(&self.frames),
            bytes: g(&self.bytes),
            malformed: g(&self.malformed),
            oversized: g(&self.oversized),
            stale: g(&self.stale),
            connects: g(&self.connects),
            reconnects: g(&self.reconnects),
            connect_failures: g(&self.connect_failures),
            stalls: g(&self.stalls),
            read_errors: g(&self.read_errors),
            last_frame_ns: g(&self.last_frame_ns),
            last_width: self.last_width.load(Ordering::Relaxed),
            last_height: self.last_height.load(Ordering::Relaxed),
        }
    }

    /// Counts a pushed frame.
    #[inline]
    pub(crate) fn frame(&self, t_ns: u64, width: u32, height: u32) {
        inc(&self.frames, 1);
        self.last_frame_ns.store(t_ns, Ordering::Relaxed);
        self.last_width.store(width, Ordering::Relaxed);
        self.last_height.store(height, Ordering::Relaxed);
    }
}

/// Adds `n` to a counter only the driver thread writes (load + store: no RMW needed).
#[inline]
pub(crate) fn inc(a: &AtomicU64, n: u64) {
    a.store(a.load(Ordering::Relaxed).wrapping_add(n), Ordering::Relaxed);
}

/// The metadata record of one frame.
#[inline]
pub fn frame_meta(
    eye: Eye,
    seq: u64,
    t_mono_ns: u64,
    device_time_ns: u64,
    width: u32,
    height: u32,
    encoding: FrameEncoding,
) -> FrameMeta {
    FrameMeta {
        t_mono_ns,
        device_time_ns,
        seq,
        width,
        height,
        eye: eye as u32,
        encoding: encoding as u32,
    }
}

/// A running camera driver thread. Dropping it stops and joins the thread.
pub struct CameraThread {
    device: String,
    stop: Arc<AtomicBool>,
    stats: Arc<CameraStats>,
    thread: Option<JoinHandle<()>>,
}

impl CameraThread {
    /// Spawns `body(stop, stats)` on a thread named `name`.
    pub(crate) fn spawn(
        device: String,
        name: String,
        body: impl FnOnce(Arc<AtomicBool>, Arc<CameraStats>) + Send + 'static,
    ) -> Result<Self, CameraError> {
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(CameraStats::default());
        let thread = {
            let (stop, stats) = (stop.clone(), stats.clone());
            std::thread::Builder::new()
                .name(name)
                .spawn(move || {
                    super::enter_driver_thread();
                    body(stop, stats)
                })
                .map_err(|source| CameraError::Spawn {
                    device: device.clone(),
                    source,
                })?
        };
        Ok(CameraThread {
            device,
            stop,
            stats,
            thread: Some(thread),
        })
    }

    /// The device this thread reads (for messages and the monitor).
    pub fn device(&self) -> &str {
        &self.device
    }

    /// Live counters.
    pub fn stats(&self) -> &Arc<CameraStats> {
        &self.stats
    }

    /// True while the thread runs (it only ends on [`CameraThread::stop`] or a panic,
    /// or for a source that reached its end, such as a finite GStreamer pipeline).
    pub fn is_running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stops the thread and waits for it (at most one read timeout).
    pub fn stop(mut self) -> Result<CameraStatsSnapshot, CameraError> {
        self.join()?;
        Ok(self.stats.snapshot())
    }

    fn join(&mut self) -> Result<(), CameraError> {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            t.join().map_err(|_| CameraError::Panicked {
                device: self.device.clone(),
            })?;
        }
        Ok(())
    }
}

impl Drop for CameraThread {
    fn drop(&mut self) {
        let _ = self.join();
    }
}

/// Sleeps `d` in short steps, returning early (true) when `stop` is set.
pub(crate) fn sleep_unless_stopped(stop: &AtomicBool, d: Duration) -> bool {
    let step = Duration::from_millis(20);
    let end = std::time::Instant::now() + d;
    loop {
        if stop.load(Ordering::Acquire) {
            return true;
        }
        let now = std::time::Instant::now();
        if now >= end {
            return false;
        }
        std::thread::sleep(step.min(end - now));
    }
}

/// Width and height of a JPEG, read from its SOF marker without decoding.
/// `None` if `jpeg` is not a JPEG or has no frame header before its first scan.
pub fn jpeg_size(jpeg: &[u8]) -> Option<(u32, u32)> {
    if jpeg.len() < 4 || jpeg[0] != 0xFF || jpeg[1] != 0xD8 {
        return None;
    }
    let mut i = 2;
    loop {
        if *jpeg.get(i)? != 0xFF {
            return None;
        }
        while *jpeg.get(i + 1)? == 0xFF {
            i += 1;
        }
        let m = jpeg[i + 1];
        match m {
            0x01 | 0xD0..=0xD7 => {
                i += 2;
                continue;
            }
            0xD8 | 0xD9 | 0xDA | 0x00 => return None,
            _ => {}
        }
        let len = u16::from_be_bytes([*jpeg.get(i + 2)?, *jpeg.get(i + 3)?]) as usize;
        if len < 2 {
            return None;
        }
        let is_sof = matches!(m, 0xC0..=0xCF) && !matches!(m, 0xC4 | 0xC8 | 0xCC);
        if is_sof {
            if len < 7 {
                return None;
            }
            let h = u16::from_be_bytes([*jpeg.get(i + 5)?, *jpeg.get(i + 6)?]);
            let w = u16::from_be_bytes([*jpeg.get(i + 7)?, *jpeg.get(i + 8)?]);
            if w == 0 || h == 0 {
                return None;
            }
            return Some((w as u32, h as u32));
        }
        i += 2 + len;
    }
}

/// Where a JPEG ends, found incrementally on a growing buffer: segments are skipped by
/// their lengths (so an EXIF thumbnail's EOI is not mistaken for the end), entropy-coded
/// data is scanned for a marker (`FF 00` stuffing and `RSTn` are data).
#[derive(Clone, Copy, Debug, Default)]
pub struct JpegEnd {
    pos: usize,
    entropy: bool,
}

/// What [`JpegEnd::scan`] found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JpegScan {
    /// The buffer holds the beginning of a JPEG; give it more bytes.
    Need,
    /// The JPEG is the first `n` bytes (through EOI).
    End(usize),
    /// Not a JPEG (or a broken one).
    Invalid,
}

impl JpegEnd {
    pub fn new() -> Self {
        Self::default()
    }

    /// Scans `d` (the same buffer as last time, possibly longer) from where it stopped.
    pub fn scan(&mut self, d: &[u8]) -> JpegScan {
        if self.pos == 0 {
            if d.len() < 2 {
                return JpegScan::Need;
            }
            if d[0] != 0xFF || d[1] != 0xD8 {
                return JpegScan::Invalid;
            }
            self.pos = 2;
        }
        loop {
            let p = self.pos;
            if self.entropy {
                let Some(k) = d[p.min(d.len())..].iter().position(|&b| b == 0xFF) else {
                    self.pos = d.len();
                    return JpegScan::Need;
                };
                let p = p + k;
                let Some(&b) = d.get(p + 1) else {
                    self.pos = p;
                    return JpegScan::Need;
                };
                match b {
                    0x00 | 0xD0..=0xD7 => self.pos = p + 2,
                    0xFF => self.pos = p + 1,
                    0xD9 => return JpegScan::End(p + 2),
                    _ => {
                        self.entropy = false;
                        self.pos = p;
                    }
                }
            } else {
                let Some(&b0) = d.get(p) else {
                    return JpegScan::Need;
                };
                if b0 != 0xFF {
                    return JpegScan::Invalid;
                }
                let Some(&m) = d.get(p + 1) else {
                    return JpegScan::Need;
                };
                match m {
                    0xFF => self.pos = p + 1,
                    0xD8 | 0x00 => return JpegScan::Invalid,
                    0xD9 => return JpegScan::End(p + 2),
                    0x01 | 0xD0..=0xD7 => self.pos = p + 2,
                    _ => {
                        if d.len() < p + 4 {
                            return JpegScan::Need;
                        }
                        let len = u16::from_be_bytes([d[p + 2], d[p + 3]]) as usize;
                        if len < 2 {
                            return JpegScan::Invalid;
                        }
                        self.pos = p + 2 + len;
                        if m == 0xDA {
                            self.entropy = true;
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod test_jpeg {
    /// A minimal structurally valid baseline JPEG of `w`×`h` (not decodable image data,
    /// but every marker a parser looks at): SOI, APP0, DQT, SOF0, DHT, SOS, data, EOI.
    pub fn fake_jpeg(w: u16, h: u16, payload: usize) -> Vec<u8> {
        let mut j = vec![0xFF, 0xD8];
        j.extend_from_slice(&[0xFF, 0xE0, 0x00, 0x10]);
        j.extend_from_slice(b"JFIF\0\x01\x01\0\0\x01\0\x01\0\0");
        j.extend_from_slice(&[0xFF, 0xDB, 0x00, 0x43, 0x00]);
        j.extend(std::iter::repeat_n(1u8, 64));
        j.extend_from_slice(&[0xFF, 0xC0, 0x00, 0x0B, 0x08]);
        j.extend_from_slice(&h.to_be_bytes());
        j.extend_from_slice(&w.to_be_bytes());
        j.extend_from_slice(&[0x01, 0x01, 0x11, 0x00]);
        j.extend_from_slice(&[0xFF, 0xC4, 0x00, 0x14, 0x00]);
        j.extend(std::iter::repeat_n(0u8, 17));
        j.extend_from_slice(&[0xFF, 0xDA, 0x00, 0x08, 0x01, 0x01, 0x00, 0x00, 0x3F, 0x00]);
        for i in 0..payload {
            // Entropy data with stuffed FFs and a restart marker now and then.
            match i % 97 {
                0 => j.extend_from_slice(&[0xFF, 0x00]),
                50 => j.extend_from_slice(&[0xFF, 0xD3]),
                _ => j.push((i % 251) as u8),
            }
        }
        j.extend_from_slice(&[0xFF, 0xD9]);
        j
    }
}

#[cfg(test)]
mod tests {
    use super::test_jpeg::fake_jpeg;
    use super::*;

    #[test]
    fn size_from_sof() {
        assert_eq!(jpeg_size(&fake_jpeg(640, 480, 100)), Some((640, 480)));
        assert_eq!(jpeg_size(&fake_jpeg(1920, 1080, 0)), Some((1920, 1080)));
        assert_eq!(jpeg_size(b"not a jpeg"), None);
        assert_eq!(jpeg_size(&[0xFF, 0xD8, 0xFF]), None);
        // Truncated before the SOF.
        assert_eq!(jpeg_size(&fake_jpeg(640, 480, 0)[..30]), None);
    }

    #[test]
    fn end_found_incrementally_and_in_one_go() {
        let j = fake_jpeg(64, 48, 5000);
        let mut e = JpegEnd::new();
        assert_eq!(e.scan(&j), JpegScan::End(j.len()));
        // Byte by byte: Need until the last byte, then End.
        let mut e = JpegEnd::new();
        for n in 1..j.len() {
            assert_eq!(e.scan(&j[..n]), JpegScan::Need, "at {n}");
        }
        assert_eq!(e.scan(&j), JpegScan::End(j.len()));
        // Trailing bytes after EOI are not part of it.
        let mut k = j.clone();
        k.extend_from_slice(b"\r\n--frame\r\n");
        assert_eq!(JpegEnd::new().scan(&k), JpegScan::End(j.len()));
    }

    #[test]
    fn end_skips_an_eoi_inside_a_segment() {
        // APP1 holding an "EOI" (like an EXIF thumbnail) must not end the JPEG.
        let j = fake_jpeg(8, 8, 10);
        let mut k = vec![0xFF, 0xD8, 0xFF, 0xE1, 0x00, 0x06, 0xFF, 0xD9, 0xFF, 0xD9];
        k.extend_from_slice(&j[2..]);
        assert_eq!(JpegEnd::new().scan(&k), JpegScan::End(k.len()));
        assert_eq!(jpeg_size(&k), Some((8, 8)));
    }

    #[test]
    fn invalid_inputs() {
        assert_eq!(JpegEnd::new().scan(b"garbage!"), JpegScan::Invalid);
        // A new SOI in the middle (a truncated JPEG followed by the next one).
        let j = fake_jpeg(8, 8, 10);
        let mut k = j[..j.len() - 30].to_vec();
        k.extend_from_slice(&j);
        // Either it is noticed as invalid, or the scan ends at the second EOI; never
        // a wrong short frame. (Entropy data cannot hold a bare SOI marker.)
        assert_eq!(JpegEnd::new().scan(&k), JpegScan::Invalid);
        assert_eq!(JpegEnd::new().scan(&[0xFF]), JpegScan::Need);
    }
}
