//! Camera streams as MP4 for LeRobot v3.0, through FFmpeg's libraries (the same encoders
//! LeRobot drives through PyAV): [`ClipEncoder`] encodes one episode's frames of one
//! camera into packets held in memory, [`Mp4File`] appends clips, in episode order, to
//! one MP4 that holds many episodes. Decoding them back to pixels (`host convert`) is
//! `video_decode`'s.
//!
//! Every clip comes from a fresh encoder, so it begins with a key frame and depends on no
//! other episode: clips are encoded in parallel, and a file of clips is the same whether
//! its episodes were encoded here or on the machines of a sharded build.

use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::{anyhow, Context, Result};
use ff::format::Pixel;
use ffmpeg_next as ff;

/// Which video codec LeRobot's cameras are written with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Vcodec {
    /// AV1 through SVT-AV1 (`libsvtav1`): LeRobot's default.
    Av1,
    /// H.264 through x264 (`libx264`): for players and decoders without AV1.
    H264,
}

impl Vcodec {
    fn encoder(self) -> &'static str {
        match self {
            Vcodec::Av1 => "libsvtav1",
            Vcodec::H264 => "libx264",
        }
    }

    /// The name LeRobot's `get_video_info` records (`codec.canonical_name`).
    pub fn canonical_name(self) -> &'static str {
        match self {
            Vcodec::Av1 => "av1",
            Vcodec::H264 => "h264",
        }
    }
}

/// x264's speed presets, fastest first (libx264's `preset` option). A faster preset
/// spends less search on each frame: it encodes faster and, at the same crf, writes
/// larger files; the stream is H.264 all the same, for any H.264 decoder.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum X264Preset {
    Ultrafast,
    Superfast,
    Veryfast,
    Faster,
    Fast,
    /// x264's default, and so LeRobot's (its `encode_video_frames` sets no preset for
    /// H.264).
    #[default]
    Medium,
    Slow,
    Slower,
    Veryslow,
}

impl X264Preset {
    /// The name libx264 takes (and `info.json` records).
    pub fn name(self) -> &'static str {
        match self {
            X264Preset::Ultrafast => "ultrafast",
            X264Preset::Superfast => "superfast",
            X264Preset::Veryfast => "veryfast",
            X264Preset::Faster => "faster",
            X264Preset::Fast => "fast",
            X264Preset::Medium => "medium",
            X264Preset::Slow => "slow",
            X264Preset::Slower => "slower",
            X264Preset::Veryslow => "veryslow",
        }
    }
}

/// Encoder settings; the defaults are LeRobot's (`encode_video_frames`: crf 30, GOP 2,
/// SVT-AV1 preset 12, and for H.264 x264's own preset, medium; yuv420p).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct VideoOpts {
    pub codec: Vcodec,
    /// Constant rate factor: lower is better quality and larger files.
    pub crf: u32,
    /// Key-frame interval in frames (2 makes any frame quick to seek to).
    pub gop: u32,
    /// SVT-AV1 speed preset (0 slowest .. 13 fastest); AV1 only.
    pub preset: u32,
    /// x264 speed preset; H.264 only.
    pub x264_preset: X264Preset,
}

impl Default for VideoOpts {
    fn default() -> Self {
        VideoOpts {
            codec: Vcodec::Av1,
            crf: 30,
            gop: 2,
            preset: 12,
            x264_preset: X264Preset::Medium,
        }
    }
}

impl VideoOpts {
    /// `info.json`'s `forceact.video`: the settings the cameras were encoded with.
    /// `preset` (SVT-AV1's) is written for every codec, as before `x264_preset` existed,
    /// so that the keys of older datasets keep their meaning; `x264_preset` only for
    /// H.264, so an AV1 dataset's block is unchanged (and merges with older shards).
    pub fn metadata(&self) -> serde_json::Value {
        let mut v = serde_json::json!({
            "codec": self.codec.canonical_name(),
            "crf": self.crf,
            "g": self.gop,
            "preset": self.preset,
            "pix_fmt": PIX_FMT,
        });
        if self.codec == Vcodec::H264 {
            v["x264_preset"] = self.x264_preset.name().into();
        }
        v
    }
}

/// The pixel format written (LeRobot's `video.pix_fmt`).
pub const PIX_FMT: &str = "yuv420p";

/// FFmpeg's global set-up, once per process (the decoder's too).
pub(super) fn init() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // FFmpeg's global state; an error here would reappear as an encoder error.
        let _ = ff::init();
        ff::log::set_level(ff::log::Level::Error);
    });
}

/// One episode of one camera, encoded: packets with time stamps in frames (time base
/// 1/fps, first frame 0), and the stream's parameters.
pub struct Clip {
    packets: Vec<ff::Packet>,
    params: ff::codec::Parameters,
    pub frames: usize,
    pub bytes: usize,
}

impl Clip {
    /// Whether each packet, in order, is a key frame (a sync sample in the MP4).
    pub fn key_frames(&self) -> Vec<bool> {
        self.packets.iter().map(|p| p.is_key()).collect()
    }
}

/// Encodes frames (packed RGB8) of one camera into a [`Clip`].
///
/// The FFmpeg encoder is opened on the first frame: SVT-AV1 1.4 (Debian 12) never
/// returns from closing an encoder that was given no frame, even after end of stream.
pub struct ClipEncoder {
    settings: VideoOpts,
    fps: u32,
    width: u32,
    height: u32,
    open: Option<Open>,
    sws: ff::software::scaling::Context,
    rgb: ff::frame::Video,
    yuv: ff::frame::Video,
    packets: Vec<ff::Packet>,
    frames: usize,
    bytes: usize,
}

/// An opened encoder and its stream parameters.
struct Open {
    enc: ff::encoder::Video,
    params: ff::codec::Parameters,
    /// End of stream sent: closing SVT-AV1 without it blocks forever.
    flushed: bool,
}

impl ClipEncoder {
    pub fn new(width: u32, height: u32, fps: u32, o: &VideoOpts) -> Result<Self> {
        init();
        codec(o.codec)?;
        let sws = ff::software::scaling::Context::get(
            Pixel::RGB24,
            width,
            height,
            Pixel::YUV420P,
            width,
            height,
            ff::software::scaling::Flags::BICUBIC,
        )?;
        Ok(ClipEncoder {
            settings: *o,
            fps,
            width,
            height,
            open: None,
            sws,
            rgb: ff::frame::Video::new(Pixel::RGB24, width, height),
            yuv: ff::frame::Video::empty(),
            packets: Vec::new(),
            frames: 0,
            bytes: 0,
        })
    }

    fn open(&self) -> Result<Open> {
        let o = &self.settings;
        let codec = codec(o.codec)?;
        let mut enc = ff::codec::context::Context::new_with_codec(codec)
            .encoder()
            .video()?;
        enc.set_width(self.width);
        enc.set_height(self.height);
        enc.set_format(Pixel::YUV420P);
        enc.set_time_base(ff::Rational(1, self.fps as i32));
        enc.set_frame_rate(Some(ff::Rational(self.fps as i32, 1)));
        // MP4 keeps the sequence header in the sample description (av1C / avcC). A
        // closed GOP makes every GOP start on a key frame (a sync sample, where a reader
        // can seek): FFmpeg 5.1's SVT-AV1 wrapper otherwise asks for open-GOP forward
        // key frames, and the file had one key frame per episode (LeRobot's own
        // encoder, on PyAV's newer FFmpeg, writes one every `g` frames).
        enc.set_flags(ff::codec::Flags::GLOBAL_HEADER | ff::codec::Flags::CLOSED_GOP);
        let mut d = ff::Dictionary::new();
        d.set("crf", &o.crf.to_string());
        d.set("g", &o.gop.to_string());
        // One thread per encoder: the build already encodes episodes and cameras in
        // parallel, and a single-threaded encoder's output does not depend on the
        // machine's core count (shards built elsewhere merge byte for byte).
        match o.codec {
            Vcodec::Av1 => {
                d.set("preset", &o.preset.to_string());
                d.set("svtav1-params", "lp=1");
            }
            Vcodec::H264 => {
                d.set("preset", o.x264_preset.name());
                d.set("threads", "1");
            }
        }
        let enc = enc.open_as_with(codec, d).with_context(|| {
            format!(
                "cannot open the {} encoder for {}x{} (SVT-AV1 needs at least 64x64)",
                o.codec.encoder(),
                self.width,
                self.height
            )
        })?;
        let params = ff::codec::Parameters::from(&*enc);
        Ok(Open {
            enc,
            params,
            flushed: false,
        })
    }

    /// Encodes the next frame (`width * height * 3` bytes, rows top to bottom).
    pub fn push(&mut self, rgb: &[u8]) -> Result<()> {
        let row = self.width as usize * 3;
        anyhow::ensure!(
            rgb.len() == row * self.height as usize,
            "frame of {} bytes, expected {}x{} RGB",
            rgb.len(),
            self.width,
            self.height
        );
        if self.open.is_none() {
            self.open = Some(self.open()?);
        }
        let stride = self.rgb.stride(0);
        let data = self.rgb.data_mut(0);
        for (y, src) in rgb.chunks_exact(row).enumerate() {
            data[y * stride..y * stride + row].copy_from_slice(src);
        }
        self.sws.run(&self.rgb, &mut self.yuv)?;
        self.yuv.set_pts(Some(self.frames as i64));
        let open = self.open.as_mut().expect("opened above");
        open.enc.send_frame(&self.yuv)?;
        self.frames += 1;
        drain(&mut open.enc, &mut self.packets, &mut self.bytes)
    }

    /// Flushes the encoder and returns the clip (of at least one frame).
    pub fn finish(mut self) -> Result<Clip> {
        let mut open = self
            .open
            .take()
            .ok_or_else(|| anyhow!("a video clip of no frames"))?;
        open.flushed = true;
        open.enc.send_eof()?;
        drain(&mut open.enc, &mut self.packets, &mut self.bytes)?;
        anyhow::ensure!(
            self.packets.len() == self.frames,
            "the encoder returned {} packets for {} frames",
            self.packets.len(),
            self.frames
        );
        Ok(Clip {
            packets: std::mem::take(&mut self.packets),
            params: open.params.clone(),
            frames: self.frames,
            bytes: self.bytes,
        })
    }
}

fn codec(c: Vcodec) -> Result<ff::Codec> {
    ff::encoder::find_by_name(c.encoder()).ok_or_else(|| {
        anyhow!(
            "FFmpeg has no {} encoder (Debian 12's libavcodec59 has it)",
            c.encoder()
        )
    })
}

/// Moves the packets the encoder has ready into `out`.
fn drain(enc: &mut ff::encoder::Video, out: &mut Vec<ff::Packet>, bytes: &mut usize) -> Result<()> {
    loop {
        let mut p = ff::Packet::empty();
        match enc.receive_packet(&mut p) {
            Ok(()) => {
                *bytes += p.size();
                out.push(p);
            }
            Err(ff::Error::Other { errno }) if errno == ff::util::error::EAGAIN => return Ok(()),
            Err(ff::Error::Eof) => return Ok(()),
            Err(e) => return Err(e.into()),
        }
    }
}

impl Drop for Open {
    /// An encoder dropped on an error path is flushed first, or closing it would hang.
    fn drop(&mut self) {
        if !self.flushed {
            let _ = self.enc.send_eof();
            let mut sink = Vec::new();
            let _ = drain(&mut self.enc, &mut sink, &mut 0);
        }
    }
}

/// The stream parameters an MP4 is written with: only codec, size, pixel format and
/// sequence header, so a file is the same whether its clips came from the encoder or
/// were read back from another file (a demuxer fills in more, e.g. profile and colour).
fn canonical(p: &ff::codec::Parameters) -> ff::codec::Parameters {
    let mut out = ff::codec::Parameters::new();
    // SAFETY: both point to valid AVCodecParameters; the extradata copy is allocated
    // with FFmpeg's allocator (padded as it requires) and owned by `out` afterwards.
    unsafe {
        let src = p.as_ptr();
        let dst = out.as_mut_ptr();
        (*dst).codec_type = (*src).codec_type;
        (*dst).codec_id = (*src).codec_id;
        (*dst).width = (*src).width;
        (*dst).height = (*src).height;
        (*dst).format = (*src).format;
        let n = (*src).extradata_size.max(0) as usize;
        if n > 0 && !(*src).extradata.is_null() {
            let buf =
                ff::ffi::av_mallocz(n + ff::ffi::AV_INPUT_BUFFER_PADDING_SIZE as usize) as *mut u8;
            if !buf.is_null() {
                std::ptr::copy_nonoverlapping((*src).extradata, buf, n);
                (*dst).extradata = buf;
                (*dst).extradata_size = n as i32;
            }
        }
    }
    out
}

/// Reads back the clips of an MP4 written by [`Mp4File`]: `spans` are (first frame,
/// frames) of each clip, as LeRobot's `from_timestamp` and length give them.
pub fn read_clips(path: &Path, fps: u32, spans: &[(usize, usize)]) -> Result<Vec<Clip>> {
    init();
    let mut input =
        ff::format::input(&path).with_context(|| format!("{}: cannot open", path.display()))?;
    let st = input
        .streams()
        .best(ff::media::Type::Video)
        .ok_or_else(|| anyhow!("{}: no video stream", path.display()))?;
    let (index, tb, params) = (st.index(), st.time_base(), st.parameters());
    let frame_tb = ff::Rational(1, fps as i32);
    let mut clips: Vec<Clip> = spans
        .iter()
        .map(|&(_, n)| Clip {
            packets: Vec::with_capacity(n),
            params: params.clone(),
            frames: n,
            bytes: 0,
        })
        .collect();
    // Spans sorted by their first frame: a packet goes to the span its pts falls in.
    let mut by_start: Vec<usize> = (0..spans.len()).collect();
    by_start.sort_by_key(|k| spans[*k].0);
    for (s, mut p) in input.packets() {
        if s.index() != index {
            continue;
        }
        p.rescale_ts(tb, frame_tb);
        let Some(t) = p.pts().filter(|t| *t >= 0).map(|t| t as usize) else {
            continue;
        };
        let at = by_start.partition_point(|k| spans[*k].0 <= t);
        let Some(&k) = at.checked_sub(1).and_then(|i| by_start.get(i)) else {
            continue;
        };
        let (from, n) = spans[k];
        if t >= from + n {
            continue;
        }
        p.set_pts(Some((t - from) as i64));
        p.set_dts(p.dts().map(|d| d - from as i64));
        clips[k].bytes += p.size();
        clips[k].packets.push(p);
    }
    for (c, &(from, n)) in clips.iter().zip(spans) {
        anyhow::ensure!(
            c.packets.len() == n && c.packets.first().is_some_and(|p| p.is_key()),
            "{}: frames {from}..{} are not one clip of {n} packets from a key frame",
            path.display(),
            from + n
        );
    }
    Ok(clips)
}

/// One MP4 file of consecutive clips, written to `<name>.part` and renamed when finished.
pub struct Mp4File {
    octx: ff::format::context::Output,
    path: PathBuf,
    tmp: PathBuf,
    fps: i32,
    stream_tb: ff::Rational,
    pub frames: usize,
    pub bytes: usize,
}

impl Mp4File {
    /// Creates `path` for clips like `first` (same size and encoder settings).
    pub fn create(path: &Path, first: &Clip, fps: u32) -> Result<Self> {
        init();
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d)
                .with_context(|| format!("{}: cannot create", d.display()))?;
        }
        let tmp = path.with_extension("mp4.part");
        let mut octx = ff::format::output_as(&tmp, "mp4")
            .with_context(|| format!("{}: cannot create", tmp.display()))?;
        {
            let mut st = octx.add_stream(ff::encoder::find(ff::codec::Id::None))?;
            st.set_parameters(canonical(&first.params));
            st.set_time_base(ff::Rational(1, fps as i32));
            // Let the muxer choose the MP4 tag for the codec (av01 / avc1).
            unsafe {
                (*st.parameters().as_mut_ptr()).codec_tag = 0;
            }
        }
        octx.write_header()
            .with_context(|| format!("{}: cannot write the MP4 header", tmp.display()))?;
        let stream_tb = octx.stream(0).expect("one stream").time_base();
        Ok(Mp4File {
            octx,
            path: path.to_path_buf(),
            tmp,
            fps: fps as i32,
            stream_tb,
            frames: 0,
            bytes: 0,
        })
    }

    /// Appends `clip` after the clips already written; returns the time of its first
    /// frame in this file (LeRobot's `from_timestamp`), in seconds.
    pub fn append(&mut self, clip: Clip) -> Result<f64> {
        let from = self.frames as i64;
        for mut p in clip.packets {
            p.set_pts(p.pts().map(|t| t + from));
            p.set_dts(p.dts().map(|t| t + from));
            p.set_stream(0);
            p.set_position(-1);
            // One frame each, and only the key-frame flag, whether the packet came from an
            // encoder or a demuxer (SVT-AV1 flags non-reference frames disposable, which
            // MP4 keeps in an optional `sdtp` box a demuxer does not give back).
            p.set_duration(1);
            let key = p.is_key();
            p.set_flags(if key {
                ff::codec::packet::Flags::KEY
            } else {
                ff::codec::packet::Flags::empty()
            });
            p.rescale_ts(ff::Rational(1, self.fps), self.stream_tb);
            p.write_interleaved(&mut self.octx)
                .with_context(|| format!("{}: cannot write", self.tmp.display()))?;
        }
        self.frames += clip.frames;
        self.bytes += clip.bytes;
        Ok(from as f64 / self.fps as f64)
    }

    /// Writes the index (`moov`) and renames the file into place.
    pub fn finish(mut self) -> Result<()> {
        self.octx
            .write_trailer()
            .with_context(|| format!("{}: cannot finish", self.tmp.display()))?;
        drop(self.octx);
        std::fs::rename(&self.tmp, &self.path)
            .with_context(|| format!("{}: cannot write", self.path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: u32, h: u32, k: usize) -> Vec<u8> {
        (0..w * h)
            .flat_map(|i| {
                let (x, y) = ((i % w) as usize, (i / w) as usize);
                [(x * 4 + k) as u8, (y * 4) as u8, 128]
            })
            .collect()
    }

    /// Two clips in one file: the second starts at the first's length, and both begin
    /// with a key frame (each clip decodes on its own) and have one every GOP.
    #[test]
    fn clips_append_in_order_each_from_a_key_frame() {
        let dir = std::env::temp_dir().join(format!("forceact-video-{}", std::process::id()));
        let path = dir.join("v.mp4");
        let mut clips = Vec::new();
        for n in [5, 4] {
            let mut e = ClipEncoder::new(64, 64, 30, &VideoOpts::default()).unwrap();
            for k in 0..n {
                e.push(&frame(64, 64, k)).unwrap();
            }
            let c = e.finish().unwrap();
            assert_eq!(c.frames, n);
            // A key frame every `gop` (2) frames, as LeRobot's encoder writes them.
            let keys: Vec<bool> = c.packets.iter().map(|p| p.is_key()).collect();
            let want: Vec<bool> = (0..n).map(|k| k % 2 == 0).collect();
            assert_eq!(keys, want, "key frames of a {n}-frame clip at GOP 2");
            clips.push(c);
        }
        let mut f = Mp4File::create(&path, &clips[0], 30).unwrap();
        let mut it = clips.into_iter();
        assert_eq!(f.append(it.next().unwrap()).unwrap(), 0.0);
        assert!((f.append(it.next().unwrap()).unwrap() - 5.0 / 30.0).abs() < 1e-12);
        f.finish().unwrap();
        let input = ff::format::input(&path).unwrap();
        let st = input.streams().best(ff::media::Type::Video).unwrap();
        assert_eq!(st.frames(), 9);
        // A wrong-sized frame is refused; an encoder given no frame, or one dropped
        // half-way, closes (SVT-AV1 would hang on either if handled naively).
        let mut e = ClipEncoder::new(64, 64, 30, &VideoOpts::default()).unwrap();
        assert!(e.push(&[0; 3]).is_err());
        assert!(e.finish().is_err());
        let mut e = ClipEncoder::new(64, 64, 30, &VideoOpts::default()).unwrap();
        e.push(&frame(64, 64, 0)).unwrap();
        drop(e);
        let _ = std::fs::remove_dir_all(dir);
    }

    fn h264_clip(x264_preset: X264Preset, n: usize) -> Clip {
        let o = VideoOpts {
            codec: Vcodec::H264,
            x264_preset,
            ..VideoOpts::default()
        };
        let mut e = ClipEncoder::new(64, 64, 30, &o).unwrap();
        for k in 0..n {
            e.push(&frame(64, 64, k * 7)).unwrap();
        }
        e.finish().unwrap()
    }

    /// The x264 preset reaches libx264: the same frames come out as other bytes at
    /// ultrafast than at medium (an option libx264 did not take would leave them
    /// equal), with a key frame every GOP either way.
    #[test]
    fn the_x264_preset_reaches_the_encoder() {
        let bytes = |c: &Clip| -> Vec<Vec<u8>> {
            c.packets
                .iter()
                .map(|p| p.data().unwrap_or_default().to_vec())
                .collect()
        };
        let (medium, fast) = (
            h264_clip(X264Preset::Medium, 6),
            h264_clip(X264Preset::Ultrafast, 6),
        );
        for c in [&medium, &fast] {
            assert_eq!(c.key_frames(), [true, false, true, false, true, false]);
        }
        assert_eq!(bytes(&medium), bytes(&h264_clip(X264Preset::Medium, 6)));
        assert_ne!(bytes(&medium), bytes(&fast), "ultrafast encoded as medium");
    }

    /// `forceact.video`: an AV1 build's block is what it was before x264 presets
    /// (merges with older shards), an H.264 one names its x264 preset.
    #[test]
    fn metadata_names_the_x264_preset_for_h264_only() {
        assert_eq!(
            VideoOpts::default().metadata(),
            serde_json::json!({"codec": "av1", "crf": 30, "g": 2, "preset": 12, "pix_fmt": "yuv420p"})
        );
        let o = VideoOpts {
            codec: Vcodec::H264,
            x264_preset: X264Preset::Ultrafast,
            ..VideoOpts::default()
        };
        assert_eq!(o.metadata()["x264_preset"], "ultrafast");
        assert_eq!(o.metadata()["codec"], "h264");
        // The names are clap's too (`--x264-preset veryfast`).
        use clap::ValueEnum;
        for p in X264Preset::value_variants() {
            assert_eq!(p.to_possible_value().unwrap().get_name(), p.name());
        }
    }
}
