//! GStreamer (cargo feature `gstreamer`): any pipeline ending in an `appsink`, e.g.
//!
//! - the lab's DeckLink SDI grabber:
//!   `decklinkvideosrc device-number=0 ! videoconvert ! jpegenc ! appsink name=sink`
//! - the tests (`cargo test -p daq --features gstreamer`):
//!   `videotestsrc ! video/x-raw,width=320,height=240,framerate=30/1 ! jpegenc !
//!   appsink name=sink`
//!
//! One thread per pipeline (per eye) pulls samples from the appsink, stamps each with
//! `CLOCK_MONOTONIC` as soon as `try_pull_sample` returns it, and pushes its bytes:
//! `image/jpeg` as [`FrameEncoding::Jpeg`] (size from the SOF marker), `video/x-raw`
//! `RGB` as `Rgb8` and `YUY2` as `Yuyv` (size from the caps). The buffer's PTS goes into
//! `device_time_ns`. The appsink is set to `max-buffers=2 drop=true`, so a slow
//! consumer drops frames inside GStreamer (counted by nobody but visible as a lower
//! rate) rather than stalling the grabber. GStreamer's own buffer pools allocate as
//! GStreamer sees fit; the driver's loop itself does not allocate.
//!
//! The pipeline ends at end-of-stream (a finite test source) or on an error message
//! on its bus (logged, counted in `read_errors`); the thread then stops the pipeline
//! and ends ([`CameraThread::is_running`] turns false).

use super::{frame_meta, inc, jpeg_size, CameraError, CameraStats, CameraThread};
use crate::ring::FrameProducer;
use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;
use schemas::clock::mono_now_ns;
use schemas::{Eye, FrameEncoding, FrameMeta};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// One GStreamer pipeline.
#[derive(Clone, Debug)]
pub struct GstConfig {
    pub eye: Eye,
    /// `gst-launch-1.0` syntax, ending in an `appsink`.
    pub pipeline: String,
    /// Name of the appsink (`appsink name=sink`); `None`: the pipeline's only appsink.
    pub appsink: Option<String>,
    /// No sample for this long counts as a stall (the pipeline keeps running).
    pub stall_timeout: Duration,
}

impl GstConfig {
    pub fn new(eye: Eye, pipeline: impl Into<String>) -> Self {
        GstConfig {
            eye,
            pipeline: pipeline.into(),
            appsink: None,
            stall_timeout: Duration::from_secs(1),
        }
    }
}

/// What a sample's caps say about its bytes.
fn layout(caps: &gst::CapsRef) -> Option<(FrameEncoding, u32, u32)> {
    let s = caps.structure(0)?;
    let w = s.get::<i32>("width").ok().unwrap_or(0).max(0) as u32;
    let h = s.get::<i32>("height").ok().unwrap_or(0).max(0) as u32;
    match s.name().as_str() {
        "image/jpeg" => Some((FrameEncoding::Jpeg, w, h)),
        "video/x-raw" => match s.get::<&str>("format").ok()? {
            "RGB" => Some((FrameEncoding::Rgb8, w, h)),
            "YUY2" => Some((FrameEncoding::Yuyv, w, h)),
            _ => None,
        },
        _ => None,
    }
}

/// Builds the pipeline, finds its appsink, sets it playing and starts the thread.
pub fn start(cfg: GstConfig, out: FrameProducer<FrameMeta>) -> Result<CameraThread, CameraError> {
    let device = format!("{:?} GStreamer `{}`", cfg.eye, cfg.pipeline);
    let setup = |what, reason: String, fix| CameraError::Setup {
        device: device.clone(),
        what,
        reason,
        fix,
    };
    gst::init().map_err(|e| {
        setup(
            "initialising GStreamer",
            e.to_string(),
            "install GStreamer (scripts/setup) and check GST_PLUGIN_PATH",
        )
    })?;
    let element = gst::parse::launch(&cfg.pipeline).map_err(|e| {
        setup(
            "parsing the pipeline",
            e.to_string(),
            "check the pipeline with `gst-launch-1.0` and that its plugins are installed \
             (`gst-inspect-1.0 <element>`)",
        )
    })?;
    let pipeline = element.downcast::<gst::Pipeline>().map_err(|_| {
        setup(
            "building the pipeline",
            "the description is a single element, not a pipeline".into(),
            "end the pipeline in `! appsink name=sink`",
        )
    })?;
    let sink = match &cfg.appsink {
        Some(name) => pipeline.by_name(name),
        None => {
            let mut found = None;
            for e in pipeline.iterate_sinks() {
                let Ok(e) = e else { break };
                if e.is::<gst_app::AppSink>() {
                    found = Some(e);
                    break;
                }
            }
            found
        }
    }
    .and_then(|e| e.downcast::<gst_app::AppSink>().ok())
    .ok_or_else(|| {
        setup(
            "finding the appsink",
            format!(
                "no appsink{} in the pipeline",
                cfg.appsink
                    .as_ref()
                    .map(|n| format!(" named {n:?}"))
                    .unwrap_or_default()
            ),
            "end the pipeline in `! appsink name=sink`",
        )
    })?;
    sink.set_max_buffers(2);
    sink.set_drop(true);
    pipeline.set_state(gst::State::Playing).map_err(|e| {
        let _ = pipeline.set_state(gst::State::Null);
        setup(
            "starting the pipeline",
            format!("{e}{}", bus_error(&pipeline).unwrap_or_default()),
            "check that the source device exists and is free (run the pipeline with \
             `gst-launch-1.0 -v`)",
        )
    })?;
    let name = match cfg.eye {
        Eye::Left => "cam-gst-left",
        Eye::Right => "cam-gst-right",
    };
    let dev = device.clone();
    let mut out = out;
    CameraThread::spawn(device, name.into(), move |stop, stats| {
        inc(&stats.connects, 1);
        run(&cfg, &dev, &pipeline, &sink, &mut out, &stop, &stats);
        let _ = pipeline.set_state(gst::State::Null);
    })
}

/// The first error message on the pipeline's bus, if any.
fn bus_error(p: &gst::Pipeline) -> Option<String> {
    let bus = p.bus()?;
    while let Some(m) = bus.pop_filtered(&[gst::MessageType::Error]) {
        if let gst::MessageView::Error(e) = m.view() {
            return Some(format!(
                ": {} ({})",
                e.error(),
                e.debug().map(|d| d.to_string()).unwrap_or_default()
            ));
        }
    }
    None
}

fn run(
    cfg: &GstConfig,
    device: &str,
    pipeline: &gst::Pipeline,
    sink: &gst_app::AppSink,
    out: &mut FrameProducer<FrameMeta>,
    stop: &AtomicBool,
    stats: &CameraStats,
) {
    let poll = gst::ClockTime::from_mseconds(50);
    let stall_ns = super::super::nanos(cfg.stall_timeout);
    let max = out.max_frame_bytes();
    let mut seq = 0u64;
    let mut last = mono_now_ns();
    while !stop.load(Ordering::Acquire) {
        let now = mono_now_ns();
        out.beat(now);
        let Some(sample) = sink.try_pull_sample(poll) else {
            if sink.is_eos() {
                tracing::info!("camera {device}: end of stream");
                return;
            }
            if let Some(e) = bus_error(pipeline) {
                inc(&stats.read_errors, 1);
                tracing::error!("camera {device}: pipeline error{e}");
                return;
            }
            if now.saturating_sub(last) > stall_ns {
                inc(&stats.stalls, 1);
                last = now;
            }
            continue;
        };
        let t = mono_now_ns();
        last = t;
        let (Some(buffer), Some(caps)) = (sample.buffer(), sample.caps()) else {
            inc(&stats.malformed, 1);
            continue;
        };
        let Some((enc, cw, ch)) = layout(caps) else {
            inc(&stats.malformed, 1);
            continue;
        };
        let Ok(map) = buffer.map_readable() else {
            inc(&stats.malformed, 1);
            continue;
        };
        let data = map.as_slice();
        inc(&stats.bytes, data.len() as u64);
        if data.len() > max {
            inc(&stats.oversized, 1);
            continue;
        }
        let size = match enc {
            FrameEncoding::Jpeg => jpeg_size(data),
            FrameEncoding::Rgb8 => {
                (data.len() as u64 == cw as u64 * ch as u64 * 3).then_some((cw, ch))
            }
            FrameEncoding::Yuyv => {
                (data.len() as u64 == cw as u64 * ch as u64 * 2).then_some((cw, ch))
            }
        };
        let Some((w, h)) = size else {
            inc(&stats.malformed, 1);
            continue;
        };
        let pts = buffer.pts().map(|p| p.nseconds()).unwrap_or(0);
        let meta = frame_meta(cfg.eye, seq, t, pts, w, h, enc);
        if out.push(&meta, data).is_ok() {
            seq += 1;
            stats.frame(t, w, h);
        } else {
            inc(&stats.oversized, 1);
        }
    }
}
