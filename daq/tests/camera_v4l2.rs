//! V4L2 without a device: opening one that does not exist, or a path that is not a
//! video device, fails with a message naming it and the fix. (The capture loop itself
//! is tested on a fake frame source in the library's unit tests.)

use daq::drivers::camera::v4l2::{self, PixelFormat, V4l2Config};
use daq::ring::FrameProducer;
use schemas::{Eye, FrameMeta};

#[test]
fn a_missing_device_is_a_clear_error() {
    let p = FrameProducer::<FrameMeta>::heap(4, 1 << 20).unwrap();
    let e = v4l2::start(V4l2Config::new(Eye::Left, "/dev/video99", 640, 480), p)
        .err()
        .expect("/dev/video99 should not exist here")
        .to_string();
    assert!(
        e.contains("/dev/video99") && e.contains("v4l2-ctl --list-devices"),
        "{e}"
    );
}

#[test]
fn a_file_that_is_not_a_video_device_is_a_clear_error() {
    let p = FrameProducer::<FrameMeta>::heap(4, 1 << 20).unwrap();
    let mut c = V4l2Config::new(Eye::Right, "/dev/null", 640, 480);
    c.format = PixelFormat::Yuyv;
    let e = v4l2::start(c, p).err().unwrap().to_string();
    assert!(e.contains("/dev/null") && e.contains("cannot open"), "{e}");
}

#[test]
fn a_bad_configuration_is_refused() {
    let p = FrameProducer::<FrameMeta>::heap(4, 1 << 20).unwrap();
    let e = v4l2::start(V4l2Config::new(Eye::Left, "/dev/video0", 0, 480), p)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("rig file"), "{e}");
}
