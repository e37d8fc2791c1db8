//! One episode's frames back out of a camera's MP4, as packed RGB8, through FFmpeg's
//! decoders (`libdav1d` for AV1, FFmpeg's own for H.264): the reading side of `video`,
//! for `host convert`.
//!
//! A LeRobot v3.0 video file holds many episodes one after another; an episode is the
//! span `[from_timestamp, to_timestamp)` of it. [`ClipFrames`] seeks to the key frame at
//! or before the span's start, decodes from there, and hands out the frames whose
//! presentation time lies in the span, each with that time: frames are found by their
//! time stamps, never by counting from the start of the file.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use ff::format::Pixel;
use ffmpeg_next as ff;

use super::video::init;

/// How far a frame's presentation time may be from where it is expected, seconds
/// (LeRobot's own `tolerance_s` when it decodes a frame for a row).
pub const TIME_TOLERANCE_S: f64 = 1e-4;

/// The frames of one span of one MP4 file, decoded in presentation order.
pub struct ClipFrames {
    path: PathBuf,
    input: ff::format::context::Input,
    stream: usize,
    time_base: ff::Rational,
    dec: ff::decoder::Video,
    size: (u32, u32),
    from: f64,
    to: f64,
    sws: Option<ff::software::scaling::Context>,
    frame: ff::frame::Video,
    rgb: ff::frame::Video,
    eof_sent: bool,
    done: bool,
}

/// The decoder for a stream: `libdav1d` for AV1 when FFmpeg has it (its native AV1
/// decoder needs a hardware accelerator), else FFmpeg's default for the codec.
fn open_decoder(params: ff::codec::Parameters) -> Result<ff::decoder::Video> {
    let id = params.id();
    let ctx = ff::codec::context::Context::from_parameters(params)?;
    let preferred = match id {
        ff::codec::Id::AV1 => ff::decoder::find_by_name("libdav1d"),
        _ => None,
    };
    let dec = match preferred {
        Some(codec) => ctx.decoder().open_as(codec).and_then(|o| o.video()),
        None => ctx.decoder().video(),
    };
    dec.map_err(|e| anyhow!("no working {id:?} decoder in this FFmpeg: {e}"))
}

impl ClipFrames {
    /// Opens `path` for the frames presented in `[from, to)` seconds (less
    /// [`TIME_TOLERANCE_S`] at both ends), which must be `size` (width, height).
    pub fn open(path: &Path, from: f64, to: f64, size: (u32, u32)) -> Result<Self> {
        init();
        let mut input =
            ff::format::input(&path).with_context(|| format!("{}: cannot open", path.display()))?;
        let st = input
            .streams()
            .best(ff::media::Type::Video)
            .ok_or_else(|| anyhow!("{}: no video stream", path.display()))?;
        let (stream, time_base) = (st.index(), st.time_base());
        let dec = open_decoder(st.parameters()).with_context(|| format!("{}", path.display()))?;
        if from > 0.0 {
            // The key frame at or before the span's start (AV_TIME_BASE units: µs). A
            // file that cannot seek is read from its start: frames are picked by time.
            let ts = ((from - TIME_TOLERANCE_S).max(0.0) * 1e6).floor() as i64;
            let _ = input.seek(ts, ..ts); // max_ts = ts (FFmpeg takes it as inclusive)
        }
        Ok(ClipFrames {
            path: path.to_path_buf(),
            input,
            stream,
            time_base,
            dec,
            size,
            from,
            to,
            sws: None,
            frame: ff::frame::Video::empty(),
            rgb: ff::frame::Video::empty(),
            eof_sent: false,
            done: false,
        })
    }

    /// Decodes the next frame of the span into `out` (`width * height * 3` bytes, rows
    /// top to bottom) and returns its presentation time from the span's start, seconds;
    /// `None` after the span's last frame.
    pub fn next_into(&mut self, out: &mut [u8]) -> Result<Option<f64>> {
        while !self.done {
            match self.dec.receive_frame(&mut self.frame) {
                Ok(()) => {
                    let Some(ts) = self.frame.timestamp().or(self.frame.pts()) else {
                        bail!(
                            "{}: a decoded frame without a time stamp",
                            self.path.display()
                        );
                    };
                    let t = ts as f64 * self.time_base.numerator() as f64
                        / self.time_base.denominator() as f64;
                    if t < self.from - TIME_TOLERANCE_S {
                        continue; // from the key frame before the span
                    }
                    if t >= self.to - TIME_TOLERANCE_S {
                        self.done = true; // the next episode's
                        break;
                    }
                    self.convert_frame(out)?;
                    return Ok(Some(t - self.from));
                }
                Err(ff::Error::Other { errno }) if errno == ff::util::error::EAGAIN => {
                    self.feed()?
                }
                Err(ff::Error::Eof) => self.done = true,
                Err(e) => return Err(anyhow!("{}: cannot decode: {e}", self.path.display())),
            }
        }
        Ok(None)
    }

    /// Sends the decoder the stream's next packet, or the end of the stream.
    fn feed(&mut self) -> Result<()> {
        loop {
            if self.eof_sent {
                // Nothing more to give: the decoder wants input it will never get.
                self.done = true;
                return Ok(());
            }
            let mut p = ff::Packet::empty();
            match p.read(&mut self.input) {
                Ok(()) if p.stream() == self.stream => {
                    return self
                        .dec
                        .send_packet(&p)
                        .with_context(|| format!("{}: cannot decode", self.path.display()));
                }
                Ok(()) => {}
                Err(ff::Error::Eof) => {
                    self.eof_sent = true;
                    return Ok(self.dec.send_eof()?);
                }
                Err(e) => return Err(anyhow!("{}: cannot read: {e}", self.path.display())),
            }
        }
    }

    /// The decoded frame as packed RGB8 in `out`.
    fn convert_frame(&mut self, out: &mut [u8]) -> Result<()> {
        let (w, h) = self.size;
        let (fw, fh) = (self.frame.width(), self.frame.height());
        if (fw, fh) != (w, h) {
            bail!(
                "{}: frames are {fw}x{fh}, the dataset says {w}x{h}",
                self.path.display()
            );
        }
        let row = w as usize * 3;
        anyhow::ensure!(
            out.len() == row * h as usize,
            "a frame buffer of the wrong size"
        );
        let sws = match &mut self.sws {
            Some(s) => s,
            None => self.sws.insert(ff::software::scaling::Context::get(
                self.frame.format(),
                fw,
                fh,
                Pixel::RGB24,
                w,
                h,
                // Same size, so only the chroma is interpolated: as the encoder's
                // RGB -> YUV 4:2:0 conversion (`video::ClipEncoder`).
                ff::software::scaling::Flags::BICUBIC,
            )?),
        };
        sws.run(&self.frame, &mut self.rgb)?;
        let stride = self.rgb.stride(0);
        let data = self.rgb.data(0);
        for (y, dst) in out.chunks_exact_mut(row).enumerate() {
            dst.copy_from_slice(&data[y * stride..y * stride + row]);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::video::{ClipEncoder, Mp4File, VideoOpts};
    use super::*;

    fn frame(w: u32, h: u32, k: usize) -> Vec<u8> {
        (0..w * h)
            .flat_map(|i| {
                let (x, y) = ((i % w) as usize, (i / w) as usize);
                [(x * 4 + k * 20) as u8, (y * 4) as u8, (128 + k * 10) as u8]
            })
            .collect()
    }

    /// Two clips in one file: each span gives back its own frames, with their times,
    /// and not its neighbour's. Encoded at a high quality (crf 4), so that what is
    /// checked is the spans and not the codec: each frame is nearer its own picture
    /// than any other of the file.
    #[test]
    fn spans_give_back_their_own_frames() {
        let opts = VideoOpts {
            crf: 4,
            ..VideoOpts::default()
        };
        let dir = std::env::temp_dir().join(format!("forceact-vdec-{}", std::process::id()));
        let path = dir.join("v.mp4");
        let mut clips = Vec::new();
        for (n, base) in [(5, 0), (4, 5)] {
            let mut e = ClipEncoder::new(64, 64, 30, &opts).unwrap();
            for k in 0..n {
                e.push(&frame(64, 64, base + k)).unwrap();
            }
            clips.push(e.finish().unwrap());
        }
        let mut f = Mp4File::create(&path, &clips[0], 30).unwrap();
        for c in clips {
            f.append(c).unwrap();
        }
        f.finish().unwrap();
        let mut out = vec![0u8; 64 * 64 * 3];
        for (from, n, base) in [(0.0, 5, 0), (5.0 / 30.0, 4, 5)] {
            let to = from + n as f64 / 30.0;
            let mut r = ClipFrames::open(&path, from, to, (64, 64)).unwrap();
            for k in 0..n {
                let t = r.next_into(&mut out).unwrap().expect("a frame");
                assert!((t - k as f64 / 30.0).abs() < TIME_TOLERANCE_S, "{t}");
                // Nearer its own picture than any other frame of the file.
                let err = |j: usize| {
                    let want = frame(64, 64, j);
                    out.iter()
                        .zip(&want)
                        .map(|(a, b)| a.abs_diff(*b) as f64)
                        .sum::<f64>()
                        / want.len() as f64
                };
                let own = err(base + k);
                let other = (0..9)
                    .filter(|j| *j != base + k)
                    .map(err)
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    own < 4.0 && own * 2.0 < other,
                    "span at {from}, frame {k}: error {own}, {other} to another frame"
                );
            }
            assert_eq!(r.next_into(&mut out).unwrap(), None, "the span's end");
        }
        assert!(ClipFrames::open(&path, 0.0, 1.0, (32, 32))
            .unwrap()
            .next_into(&mut out)
            .is_err());
        let _ = std::fs::remove_dir_all(dir);
    }
}
