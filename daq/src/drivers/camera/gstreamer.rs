//! GStreamer (placeholder).
