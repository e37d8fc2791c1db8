//! V4L2 capture (`v4l` crate): a frame grabber or UVC camera at `/dev/videoN`, one
//! thread per device (per eye), mmap streaming with a few kernel buffers.
//!
//! Two pixel formats: `MJPG` (each buffer is a JPEG, kept as it is; its size is read
//! from the SOF marker and checked against the negotiated format) and `YUYV` (raw
//! 4:2:2, pushed as [`FrameEncoding::Yuyv`], `width × height × 2` bytes). Each buffer is
//! stamped with `CLOCK_MONOTONIC` right after `VIDIOC_DQBUF` returns; the driver's own
//! buffer timestamp (normally monotonic too) goes into `device_time_ns`.
//!
//! Opening checks, each with its own message: the path exists, it opens, it is a
//! video capture device that streams, it accepts the requested format (the driver may
//! change width/height/fourcc; a different fourcc is refused), and the buffers map.
//! The per-buffer handling ([`check_buffer`]) is a pure function, and the capture loop
//! ([`capture_loop`]) runs over any [`FrameSource`], so both are tested without a
//! device.

use super::{frame_meta, inc, jpeg_size, CameraError, CameraStats, CameraThread, FrameEncoding};
use crate::ring::FrameProducer;
use schemas::clock::mono_now_ns;
use schemas::{Eye, FrameMeta};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// The pixel formats the driver takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum PixelFormat {
    /// Motion JPEG: every buffer a JPEG, kept as is.
    Mjpeg,
    /// YUYV 4:2:2, raw.
    Yuyv,
}

impl PixelFormat {
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            PixelFormat::Mjpeg => *b"MJPG",
            PixelFormat::Yuyv => *b"YUYV",
        }
    }

    pub fn encoding(self) -> FrameEncoding {
        match self {
            PixelFormat::Mjpeg => FrameEncoding::Jpeg,
            PixelFormat::Yuyv => FrameEncoding::Yuyv,
        }
    }
}

/// One V4L2 capture device.
#[derive(Clone, Debug)]
pub struct V4l2Config {
    pub eye: Eye,
    /// `/dev/video0`, or a stable `/dev/v4l/by-id/...` link.
    pub device: String,
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    /// Frames per second asked of the driver (it may pick another).
    pub fps: u32,
    /// Kernel buffers (mmap); 4 is usual.
    pub buffers: u32,
    /// A dequeue that waits longer than this counts as a stall.
    pub stall_timeout: Duration,
}

impl V4l2Config {
    pub fn new(eye: Eye, device: impl Into<String>, width: u32, height: u32) -> Self {
        V4l2Config {
            eye,
            device: device.into(),
            width,
            height,
            format: PixelFormat::Mjpeg,
            fps: 30,
            buffers: 4,
            stall_timeout: Duration::from_secs(1),
        }
    }
}

/// Why a buffer is not a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BadBuffer {
    /// Not a JPEG, or its SOF says another size than the format.
    Malformed,
    /// Larger than the frame pool's slots.
    Oversized,
}

/// Checks one dequeued buffer (`data` = its first `bytesused` bytes) against the
/// negotiated format; returns the frame's width and height.
pub fn check_buffer(
    format: PixelFormat,
    width: u32,
    height: u32,
    data: &[u8],
    max_frame: usize,
) -> Result<(u32, u32), BadBuffer> {
    if data.len() > max_frame {
        return Err(BadBuffer::Oversized);
    }
    match format {
        PixelFormat::Mjpeg => {
            // Some UVC cameras pad the buffer after EOI; the SOF is what counts.
            let (w, h) = jpeg_size(data).ok_or(BadBuffer::Malformed)?;
            if (w, h) != (width, height) {
                return Err(BadBuffer::Malformed);
            }
            Ok((w, h))
        }
        PixelFormat::Yuyv => {
            if data.len() as u64 != width as u64 * height as u64 * 2 {
                return Err(BadBuffer::Malformed);
            }
            Ok((width, height))
        }
    }
}

/// Metadata of one dequeued buffer.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BufferInfo {
    /// The driver's timestamp, nanoseconds (0 if none).
    pub device_time_ns: u64,
    /// The driver's frame sequence number.
    pub sequence: u32,
}

/// Where the capture loop gets buffers: the V4L2 mmap stream, or a test source.
pub trait FrameSource {
    /// The next filled buffer; `Ok(None)` after the source's timeout without one.
    fn next_frame(&mut self) -> std::io::Result<Option<(&[u8], BufferInfo)>>;
}

#[allow(clippy::too_many_arguments)]
/// The capture loop: dequeue, stamp, check, push, until `stop`. Returns when the
/// source fails (after counting it) or `stop` is set.
pub fn capture_loop<S: FrameSource>(
    src: &mut S,
    eye: Eye,
    format: PixelFormat,
    width: u32,
    height: u32,
    out: &mut FrameProducer<FrameMeta>,
    stop: &AtomicBool,
    stats: &CameraStats,
) -> std::io::Result<()> {
    let max = out.max_frame_bytes();
    let mut seq = 0u64;
    while !stop.load(Ordering::Acquire) {
        out.beat(mono_now_ns());
        let (data, info) = match src.next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => {
                inc(&stats.stalls, 1);
                continue;
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => {
                inc(&stats.read_errors, 1);
                return Err(e);
            }
        };
        let t = mono_now_ns();
        inc(&stats.bytes, data.len() as u64);
        match check_buffer(format, width, height, data, max) {
            Ok((w, h)) => {
                let meta = frame_meta(eye, seq, t, info.device_time_ns, w, h, format.encoding());
                if out.push(&meta, data).is_ok() {
                    seq += 1;
                    stats.frame(t, w, h);
                } else {
                    inc(&stats.oversized, 1);
                }
            }
            Err(BadBuffer::Malformed) => inc(&stats.malformed, 1),
            Err(BadBuffer::Oversized) => inc(&stats.oversized, 1),
        }
    }
    Ok(())
}

/// The mmap stream of an opened device as a [`FrameSource`].
struct V4lSource {
    stream: v4l::io::mmap::Stream<'static>,
    // Keeps the device open as long as the stream (the stream holds its own handle
    // too; this is for clarity and for the device's lifetime in messages).
    _dev: v4l::Device,
}

impl FrameSource for V4lSource {
    fn next_frame(&mut self) -> std::io::Result<Option<(&[u8], BufferInfo)>> {
        use v4l::io::traits::CaptureStream;
        match self.stream.next() {
            Ok((buf, meta)) => {
                let n = (meta.bytesused as usize).min(buf.len());
                let ts = meta.timestamp;
                // time_t is i64 here but not on every target.
                #[allow(clippy::useless_conversion)]
                let ns = i64::from(ts.sec)
                    .saturating_mul(1_000_000_000)
                    .saturating_add(i64::from(ts.usec) * 1000);
                Ok(Some((
                    &buf[..n],
                    BufferInfo {
                        device_time_ns: ns.max(0) as u64,
                        sequence: meta.sequence,
                    },
                )))
            }
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => Ok(None),
            Err(e) => Err(e),
        }
    }
}

/// Opens and configures the device (every failure a [`CameraError`] naming the
/// device and the fix), then starts its capture thread.
pub fn start(cfg: V4l2Config, out: FrameProducer<FrameMeta>) -> Result<CameraThread, CameraError> {
    use v4l::video::Capture;
    let device = format!("{:?} V4L2 {}", cfg.eye, cfg.device);
    if cfg.width == 0 || cfg.height == 0 || cfg.fps == 0 || cfg.buffers == 0 {
        return Err(CameraError::Config {
            device,
            msg: "width, height, fps and buffers must be positive".into(),
        });
    }
    let open_fix = "check the device path (`v4l2-ctl --list-devices`), that the camera or \
                    grabber is plugged in, and that this user is in the video group";
    if !std::path::Path::new(&cfg.device).exists() {
        return Err(CameraError::Open {
            device,
            reason: "no such device".into(),
            fix: open_fix,
        });
    }
    let dev = v4l::Device::with_path(&cfg.device).map_err(|e| CameraError::Open {
        device: device.clone(),
        reason: e.to_string(),
        fix: open_fix,
    })?;
    let caps = dev.query_caps().map_err(|e| CameraError::Open {
        device: device.clone(),
        reason: format!("not a V4L2 device ({e})"),
        fix: open_fix,
    })?;
    let need = v4l::capability::Flags::VIDEO_CAPTURE | v4l::capability::Flags::STREAMING;
    if !caps.capabilities.contains(need) {
        return Err(CameraError::Open {
            device,
            reason: format!(
                "{} ({}) is not a streaming video capture device",
                caps.card, caps.driver
            ),
            fix: "pick the capture node of the device (a camera often has a second, \
                  metadata-only node)",
        });
    }
    let want = v4l::Format::new(
        cfg.width,
        cfg.height,
        v4l::FourCC::new(&cfg.format.fourcc()),
    );
    let fmt = dev.set_format(&want).map_err(|e| CameraError::Setup {
        device: device.clone(),
        what: "setting the format",
        reason: e.to_string(),
        fix: "list the formats with `v4l2-ctl --list-formats-ext` and configure one of them",
    })?;
    if fmt.fourcc.repr != cfg.format.fourcc() {
        return Err(CameraError::Setup {
            device,
            what: "setting the format",
            reason: format!(
                "the driver offers {} instead of {}",
                String::from_utf8_lossy(&fmt.fourcc.repr),
                String::from_utf8_lossy(&cfg.format.fourcc())
            ),
            fix: "choose a pixel format the device supports (MJPEG or YUYV)",
        });
    }
    if (fmt.width, fmt.height) != (cfg.width, cfg.height) {
        tracing::warn!(
            "camera {device}: asked for {}x{}, the driver chose {}x{}",
            cfg.width,
            cfg.height,
            fmt.width,
            fmt.height
        );
    }
    let _ = dev.set_params(&v4l::video::capture::Parameters::with_fps(cfg.fps));
    let mut stream =
        v4l::io::mmap::Stream::with_buffers(&dev, v4l::buffer::Type::VideoCapture, cfg.buffers)
            .map_err(|e| CameraError::Setup {
                device: device.clone(),
                what: "mapping the capture buffers",
                reason: e.to_string(),
                fix: "another program may hold the device (close it) or memory is short",
            })?;
    stream.set_timeout(cfg.stall_timeout);
    let mut src = V4lSource { stream, _dev: dev };
    let (w, h) = (fmt.width, fmt.height);
    let name = match cfg.eye {
        Eye::Left => "cam-v4l2-left",
        Eye::Right => "cam-v4l2-right",
    };
    let dev_name = device.clone();
    let mut out = out;
    CameraThread::spawn(device, name.into(), move |stop, stats| {
        inc(&stats.connects, 1);
        if let Err(e) = capture_loop(&mut src, cfg.eye, cfg.format, w, h, &mut out, &stop, &stats) {
            tracing::error!("camera {dev_name}: capture stopped: {e}; check the device");
        }
    })
}

#[cfg(test)]
mod tests {
    use super::super::test_jpeg::fake_jpeg;
    use super::*;
    use crate::ring::Start;

    #[test]
    fn buffers_are_checked_against_the_format() {
        let j = fake_jpeg(640, 480, 100);
        assert_eq!(
            check_buffer(PixelFormat::Mjpeg, 640, 480, &j, 1 << 20),
            Ok((640, 480))
        );
        // Padding after EOI is fine; another size or garbage is not.
        let mut padded = j.clone();
        padded.extend_from_slice(&[0; 100]);
        assert!(check_buffer(PixelFormat::Mjpeg, 640, 480, &padded, 1 << 20).is_ok());
        assert_eq!(
            check_buffer(PixelFormat::Mjpeg, 320, 240, &j, 1 << 20),
            Err(BadBuffer::Malformed)
        );
        assert_eq!(
            check_buffer(PixelFormat::Mjpeg, 640, 480, &[0; 64], 1 << 20),
            Err(BadBuffer::Malformed)
        );
        assert_eq!(
            check_buffer(PixelFormat::Mjpeg, 640, 480, &j, 100),
            Err(BadBuffer::Oversized)
        );
        let yuyv = vec![0x80u8; 64 * 48 * 2];
        assert_eq!(
            check_buffer(PixelFormat::Yuyv, 64, 48, &yuyv, 1 << 20),
            Ok((64, 48))
        );
        assert_eq!(
            check_buffer(PixelFormat::Yuyv, 64, 48, &yuyv[1..], 1 << 20),
            Err(BadBuffer::Malformed)
        );
    }

    struct Fake {
        frames: Vec<Vec<u8>>,
        k: usize,
    }

    impl FrameSource for Fake {
        fn next_frame(&mut self) -> std::io::Result<Option<(&[u8], BufferInfo)>> {
            let k = self.k;
            self.k += 1;
            match k {
                k if k < self.frames.len() => Ok(Some((
                    &self.frames[k],
                    BufferInfo {
                        device_time_ns: 1000 * k as u64,
                        sequence: k as u32,
                    },
                ))),
                k if k == self.frames.len() => Ok(None),
                _ => Err(std::io::Error::other("device unplugged")),
            }
        }
    }

    #[test]
    fn the_capture_loop_pushes_good_buffers_and_counts_the_rest() {
        let good = fake_jpeg(64, 48, 50);
        let frames = vec![
            good.clone(),
            b"garbage".to_vec(),
            good.clone(),
            fake_jpeg(64, 48, 5000),
            fake_jpeg(32, 32, 10),
            good.clone(),
        ];
        let mut src = Fake { frames, k: 0 };
        let mut out = FrameProducer::<FrameMeta>::heap(8, 2048).unwrap();
        let mut r = out.reader(Start::Oldest);
        let stats = CameraStats::default();
        let stop = AtomicBool::new(false);
        let e = capture_loop(
            &mut src,
            Eye::Right,
            PixelFormat::Mjpeg,
            64,
            48,
            &mut out,
            &stop,
            &stats,
        )
        .unwrap_err();
        assert!(e.to_string().contains("unplugged"));
        let s = stats.snapshot();
        assert_eq!((s.frames, s.malformed, s.oversized, s.stalls), (3, 2, 1, 1));
        assert_eq!(s.read_errors, 1);
        let mut buf = Vec::new();
        let mut seqs = Vec::new();
        while let Some(f) = r.try_next(&mut buf) {
            assert_eq!(&buf[..f.len], &good[..]);
            assert_eq!(f.meta.eye(), Some(Eye::Right));
            assert_eq!(f.meta.encoding(), Some(FrameEncoding::Jpeg));
            seqs.push((f.meta.seq, f.meta.device_time_ns));
        }
        assert_eq!(seqs, vec![(0, 0), (1, 2000), (2, 5000)]);
    }
}
