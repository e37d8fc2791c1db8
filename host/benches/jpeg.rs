//! JPEG decode per frame, on the benchmark's textured 640×480 frame and on a smooth one
//! (a real scene compresses more): `schemas::frames` (libjpeg-turbo, DCT scaling when the
//! output is smaller) against the `image` crate's decoder (zune-jpeg) with its triangle
//! resize, which `host build` used before, in the same run.
//!
//! `cargo bench -p host --bench jpeg`

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use schemas::frames::JpegDecoder;
use std::hint::black_box;
use std::time::Duration;

fn image_crate(jpeg: &[u8], size: (u32, u32)) -> image::RgbImage {
    let img = image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)
        .expect("synth JPEG")
        .to_rgb8();
    if img.dimensions() == size {
        img
    } else {
        image::imageops::resize(&img, size.0, size.1, image::imageops::FilterType::Triangle)
    }
}

fn smooth_jpeg(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            (x * 255 / w) as u8,
            (y * 255 / h) as u8,
            ((x + y) % 256) as u8,
        ])
    });
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
        .encode_image(&img)
        .expect("JPEG encoding of an in-memory image");
    out
}

fn decode(c: &mut Criterion) {
    let frames = [
        (
            "textured",
            host::synth::textured_jpeg(640, 480, [120, 60, 150], 3),
        ),
        ("smooth", smooth_jpeg(640, 480)),
    ];
    let mut g = c.benchmark_group("jpeg_decode");
    for (kind, jpeg) in &frames {
        for size in [(640, 480), (320, 240), (160, 120), (128, 96)] {
            let id = format!("{kind} {} kB -> {}x{}", jpeg.len() / 1000, size.0, size.1);
            let mut dec = JpegDecoder::new().expect("decoder");
            let mut out = vec![0u8; size.0 as usize * size.1 as usize * 3];
            g.bench_function(BenchmarkId::new("host::jpeg", &id), |b| {
                b.iter(|| {
                    dec.decode_into(black_box(jpeg), size, true, &mut out)
                        .unwrap()
                })
            });
            g.bench_function(BenchmarkId::new("image crate", &id), |b| {
                b.iter(|| image_crate(black_box(jpeg), size))
            });
        }
    }
    g.finish();
}

criterion_group! {
    name = benches;
    // No plots: criterion's PDF plot panics on this machine's fonts, and the figures that
    // matter are the printed times.
    config = Criterion::default()
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3))
        .without_plots();
    targets = decode
}
criterion_main!(benches);
