//! V4L2 (stub, filled below).
