//! JPEG frames to packed RGB8 at the training size, one way for datasets (`host build`)
//! and live frames (`policy run`), so a policy sees the pixels its dataset holds: both
//! call [`decode_frame`] or [`with_decoder`] here, and nothing else decodes a frame.
//! Behind the `frames` feature (it links libjpeg-turbo).
//!
//! libjpeg-turbo (built from source at a pinned version, so every machine decodes the
//! same pixels). When the output is smaller than the frame, the decoder scales in the DCT
//! domain by the smallest factor k/8 that still leaves at least the output size, which
//! skips most of the inverse DCT and colour conversion; a bilinear (triangle) convolution
//! of that small image, SIMD in `fast_image_resize`, does the rest. Huffman decoding stays
//! the floor of the cost.

use fast_image_resize as fir;
use thiserror::Error;
use turbojpeg::{Decompressor, Image, PixelFormat, ScalingFactor};

#[derive(Debug, Error)]
pub enum JpegError {
    #[error("not a decodable JPEG ({0})")]
    Decode(String),
    #[error("is {}x{}, expected {}x{} (use --resize)", .got.0, .got.1, .want.0, .want.1)]
    Size { got: (u32, u32), want: (u32, u32) },
    #[error("cannot be resized ({0})")]
    Resize(String),
}

impl From<turbojpeg::Error> for JpegError {
    fn from(e: turbojpeg::Error) -> Self {
        JpegError::Decode(e.to_string())
    }
}

thread_local! {
    /// This thread's decoder, made on first use.
    static DECODER: std::cell::RefCell<Option<JpegDecoder>> = const { std::cell::RefCell::new(None) };
}

/// Runs `f` with this thread's decoder (libjpeg-turbo handles are not shared between
/// threads; one per thread is reused for every frame it decodes).
pub fn with_decoder<R>(
    f: impl FnOnce(&mut JpegDecoder) -> Result<R, JpegError>,
) -> Result<R, JpegError> {
    DECODER.with(|d| {
        let mut d = d.borrow_mut();
        if d.is_none() {
            *d = Some(JpegDecoder::new()?);
        }
        f(d.as_mut().expect("made above"))
    })
}

/// Decodes one recorded JPEG frame and resizes it exactly as `host build` does.
/// `policy run` calls this on live frames, so the policy sees the pixels the dataset
/// holds.
pub fn decode_frame(
    bytes: &[u8],
    resize: Option<(u32, u32)>,
) -> Result<image::RgbImage, JpegError> {
    with_decoder(|d| d.decode(bytes, resize))
}

/// A reusable decoder (one per thread: libjpeg-turbo handles are not shared).
pub struct JpegDecoder {
    tj: Decompressor,
    /// The DCT-scaled image before the final resize.
    scratch: Vec<u8>,
    resizer: fir::Resizer,
}

impl JpegDecoder {
    pub fn new() -> Result<Self, JpegError> {
        Ok(Self {
            tj: Decompressor::new()?,
            scratch: Vec::new(),
            resizer: fir::Resizer::new(),
        })
    }

    /// The frame's recorded size, from its header alone.
    pub fn dimensions(&mut self, jpeg: &[u8]) -> Result<(u32, u32), JpegError> {
        let h = self.tj.read_header(jpeg)?;
        Ok((h.width as u32, h.height as u32))
    }

    /// Decodes `jpeg` into `out` (packed RGB8 of `size`, `out.len()` = w·h·3). A frame of
    /// another size is resized when `resize` is set and is an error otherwise.
    pub fn decode_into(
        &mut self,
        jpeg: &[u8],
        size: (u32, u32),
        resize: bool,
        out: &mut [u8],
    ) -> Result<(), JpegError> {
        let header = self.tj.read_header(jpeg)?;
        let dims = (header.width as u32, header.height as u32);
        assert_eq!(out.len(), size.0 as usize * size.1 as usize * 3);
        if dims != size && !resize {
            return Err(JpegError::Size {
                got: dims,
                want: size,
            });
        }
        let factor = dct_factor(dims, size);
        self.tj.set_scaling_factor(factor)?;
        let scaled = header.scaled(factor);
        if (scaled.width as u32, scaled.height as u32) == size {
            return self.decompress(jpeg, size, out);
        }
        let mut buf = std::mem::take(&mut self.scratch);
        buf.resize(scaled.width * scaled.height * 3, 0);
        let sd = (scaled.width as u32, scaled.height as u32);
        let r = self
            .decompress(jpeg, sd, &mut buf)
            .and_then(|()| self.resize(&buf, sd, out, size));
        self.scratch = buf;
        r
    }

    /// Resizes packed RGB8 `src` of `src_size` into `out` of `size` (bilinear convolution:
    /// every source pixel under the kernel counts, so shrinking does not alias).
    pub fn resize(
        &mut self,
        src: &[u8],
        src_size: (u32, u32),
        out: &mut [u8],
        size: (u32, u32),
    ) -> Result<(), JpegError> {
        let bad = |e: &dyn std::fmt::Display| JpegError::Resize(e.to_string());
        let src = fir::images::ImageRef::new(src_size.0, src_size.1, src, fir::PixelType::U8x3)
            .map_err(|e| bad(&e))?;
        let mut dst = fir::images::Image::from_slice_u8(size.0, size.1, out, fir::PixelType::U8x3)
            .map_err(|e| bad(&e))?;
        let opts = fir::ResizeOptions::new()
            .resize_alg(fir::ResizeAlg::Convolution(fir::FilterType::Bilinear));
        self.resizer
            .resize(&src, &mut dst, &opts)
            .map_err(|e| bad(&e))
    }

    /// Decodes a frame, resized to `resize` if given and different.
    pub fn decode(
        &mut self,
        jpeg: &[u8],
        resize: Option<(u32, u32)>,
    ) -> Result<image::RgbImage, JpegError> {
        let size = match resize {
            Some(s) => s,
            None => self.dimensions(jpeg)?,
        };
        let mut out = vec![0u8; size.0 as usize * size.1 as usize * 3];
        self.decode_into(jpeg, size, true, &mut out)?;
        Ok(image::RgbImage::from_raw(size.0, size.1, out).expect("sized above"))
    }

    fn decompress(
        &mut self,
        jpeg: &[u8],
        size: (u32, u32),
        out: &mut [u8],
    ) -> Result<(), JpegError> {
        let (w, h) = (size.0 as usize, size.1 as usize);
        self.tj.decompress(
            jpeg,
            Image {
                pixels: out,
                width: w,
                pitch: w * 3,
                height: h,
                format: PixelFormat::RGB,
            },
        )?;
        Ok(())
    }
}

/// The smallest DCT scaling k/8 (k = 1..8) whose output is at least `want` in both
/// dimensions (libjpeg-turbo rounds scaled sizes up); 1 when `want` is not smaller.
fn dct_factor(frame: (u32, u32), want: (u32, u32)) -> ScalingFactor {
    let scaled = |d: u32, k: u32| (d * k).div_ceil(8);
    let k = (1..=8)
        .find(|&k| scaled(frame.0, k) >= want.0 && scaled(frame.1, k) >= want.1)
        .unwrap_or(8);
    let g = gcd(k, 8);
    ScalingFactor::new((k / g) as usize, (8 / g) as usize)
}

fn gcd(a: u32, b: u32) -> u32 {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dct_factor_is_the_smallest_that_covers_the_output() {
        let f = |fr, w| {
            let s = dct_factor(fr, w);
            (s.num(), s.denom())
        };
        assert_eq!(f((640, 480), (640, 480)), (1, 1));
        assert_eq!(f((640, 480), (320, 240)), (1, 2));
        assert_eq!(f((640, 480), (321, 240)), (5, 8));
        assert_eq!(f((640, 480), (128, 96)), (1, 4));
        assert_eq!(f((640, 480), (80, 60)), (1, 8));
        assert_eq!(f((640, 480), (224, 224)), (1, 2));
        // Upscaling never scales in the DCT domain.
        assert_eq!(f((320, 240), (640, 480)), (1, 1));
    }
}
