//! Recorded frames to pixels: JPEG through `schemas::frames` (the decoding `policy run`
//! uses on live frames, so a dataset holds the pixels the policy will see), raw `Image`
//! frames (rgb8, bgr8, YUYV) converted here, and an episode's frames decoded block by
//! block so memory does not grow with its length.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use schemas::frames::{with_decoder, JpegError};
use schemas::preprocess::Observation;
use schemas::read::{FrameData, FrameSource};

/// Frames decoded per block. Memory stays at 2 × BLOCK frames per episode in flight
/// whatever the episode's length (a 10-minute 640×480 episode is 33 GB of pixels), and a
/// block is enough work to spread over the cores.
const BLOCK: usize = 32;

/// The frame's recorded size (a JPEG's from its header alone).
pub(super) fn frame_size(path: &Path, what: &str, f: &Arc<FrameData>) -> Result<(u32, u32)> {
    let f = FrameSource::open(path)?.get(f)?;
    Ok(match &*f {
        FrameData::Jpeg(b) => with_decoder(|d| d.dimensions(b))
            .with_context(|| format!("{}: {what}", path.display()))?,
        FrameData::Raw { width, height, .. } => (*width, *height),
        FrameData::InFile { .. } => bail!(
            "{}: {what} was not read from the file (a bug: FrameSource::get first)",
            path.display()
        ),
    })
}

/// A raw frame as packed RGB8.
fn raw_to_rgb(
    path: &Path,
    what: &str,
    (w, h, enc, step, data): (u32, u32, &str, u32, &[u8]),
) -> Result<image::RgbImage> {
    let (w, h, step) = (w as usize, h as usize, step as usize);
    let bpp = match enc {
        "rgb8" | "bgr8" => 3,
        "yuv422_yuy2" | "yuyv" => 2,
        _ => bail!(
            "{}: {what} has encoding {enc:?}; rgb8, bgr8 and yuv422_yuy2 are supported",
            path.display()
        ),
    };
    if step < w * bpp || data.len() < step * h.saturating_sub(1) + w * bpp {
        bail!(
            "{}: {what} is {w}x{h} {enc} with step {step} but holds {} bytes",
            path.display(),
            data.len()
        );
    }
    let mut out = vec![0u8; w * h * 3];
    for y in 0..h {
        let row = &data[y * step..y * step + w * bpp];
        let dst = &mut out[y * w * 3..(y + 1) * w * 3];
        match enc {
            "rgb8" => dst.copy_from_slice(row),
            "bgr8" => {
                for (d, s) in dst.chunks_exact_mut(3).zip(row.chunks_exact(3)) {
                    d.copy_from_slice(&[s[2], s[1], s[0]]);
                }
            }
            _ => {
                // YUYV (BT.601, limited range): Y0 U Y1 V per two pixels.
                for (x, d) in dst.chunks_exact_mut(3).enumerate() {
                    let p = &row[(x / 2) * 4..(x / 2) * 4 + 4];
                    let yv = if x % 2 == 0 { p[0] } else { p[2] } as f32 - 16.0;
                    let (u, v) = (p[1] as f32 - 128.0, p[3] as f32 - 128.0);
                    let c = |x: f32| x.round().clamp(0.0, 255.0) as u8;
                    d[0] = c(1.164 * yv + 1.596 * v);
                    d[1] = c(1.164 * yv - 0.392 * u - 0.813 * v);
                    d[2] = c(1.164 * yv + 2.017 * u);
                }
            }
        }
    }
    image::RgbImage::from_raw(w as u32, h as u32, out).context("raw frame buffer")
}

/// Decodes a frame into `out` (RGB8, `size`), resizing if `resize` and the size differs;
/// without `resize` a frame of another size is an error.
fn decode_into(
    path: &Path,
    what: &str,
    frame: &FrameData,
    size: (u32, u32),
    resize: bool,
    out: &mut [u8],
) -> Result<()> {
    match frame {
        FrameData::Jpeg(bytes) => with_decoder(|d| d.decode_into(bytes, size, resize, out))
            .with_context(|| format!("{}: {what}", path.display())),
        FrameData::Raw {
            width,
            height,
            encoding,
            step,
            data,
        } => {
            let dims = (*width, *height);
            if dims != size && !resize {
                return Err(JpegError::Size {
                    got: dims,
                    want: size,
                })
                .with_context(|| format!("{}: {what}", path.display()));
            }
            let img = raw_to_rgb(path, what, (*width, *height, encoding, *step, data))?;
            if dims == size {
                out.copy_from_slice(img.as_raw());
                Ok(())
            } else {
                with_decoder(|d| d.resize(img.as_raw(), dims, out, size))
                    .with_context(|| format!("{}: {what}", path.display()))
            }
        }
        FrameData::InFile { .. } => bail!(
            "{}: {what} was not read from the file (a bug: FrameSource::get first)",
            path.display()
        ),
    }
}

/// Decodes the frames of `obs` (read from `path`) at `size` block by block (in parallel
/// within a block) into reused buffers and hands each block to `sink` in order: (first
/// row, left pixels, right pixels).
pub(super) fn for_each_block(
    path: &Path,
    obs: &[Observation<Arc<FrameData>>],
    size: (u32, u32),
    resize: bool,
    mut sink: impl FnMut(usize, &[u8], &[u8]) -> Result<()>,
) -> Result<()> {
    let px = size.0 as usize * size.1 as usize * 3;
    let mut left = vec![0u8; BLOCK.min(obs.len()) * px];
    let mut right = left.clone();
    // Frames left in the recording are read a block at a time, in order (one chunk
    // holds many), then decoded in parallel.
    let mut source = FrameSource::open(path)?;
    let mut frames = Vec::with_capacity(BLOCK);
    for (b, block) in obs.chunks(BLOCK).enumerate() {
        frames.clear();
        for o in block {
            frames.push((source.get(&o.left)?, source.get(&o.right)?));
        }
        let (l, r) = (
            &mut left[..block.len() * px],
            &mut right[..block.len() * px],
        );
        l.par_chunks_mut(px)
            .zip(r.par_chunks_mut(px))
            .zip(block.par_iter().zip(frames.par_iter()))
            .try_for_each(|((l, r), (o, (fl, fr)))| -> Result<()> {
                let left = format!("left frame {}", o.left_index);
                decode_into(path, &left, fl, size, resize, l)?;
                let right = format!("right frame at {} ns", o.t_right_ns);
                decode_into(path, &right, fr, size, resize, r)
            })?;
        sink(b * BLOCK, l, r)?;
    }
    Ok(())
}
