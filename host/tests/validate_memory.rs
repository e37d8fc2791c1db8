//! `host validate`, `host inspect` and `host build` read a recording record by record and
//! hold no more than a block of camera frames: their peak memory does not grow with the
//! recording. A 24 s 320×240 stereo episode of raw frames is 332 MB of pixels (the chunks
//! compress them); each command, run as a child process, must stay well under that.
//! Before, validation read the whole file into memory and kept every frame (a 1.6 GB
//! recording: 3.3 GB peak), and a build kept every frame's bytes. Alone in its test
//! binary, so the children's peak RSS is the commands'.

use host::synth::{self, SynthSpec};

mod common;
use common::children_peak_rss_mb;

#[test]
fn reading_memory_does_not_grow_with_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let (width, height) = (320, 240);
    let spec = SynthSpec {
        duration_s: 24.0,
        width,
        height,
        raw_encoding: Some("rgb8".into()),
        ..SynthSpec::default()
    };
    let sess = synth::write_session(dir.path(), "long", &[spec]).unwrap();
    let file = sess.join("long_ep0000.mcap");
    let size_mb = std::fs::metadata(&file).unwrap().len() as f64 / 1e6;
    let ds = dir.path().join("ds");
    for cmd in ["validate", "inspect", "build"] {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_host"));
        c.arg(cmd);
        if cmd == "build" {
            c.args(["--format", "act", "--quiet", "-o"]).arg(&ds);
        }
        let out = c.arg(&file).output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "host {cmd}: {text}");
        if cmd == "inspect" {
            // Every frame was read.
            assert!(text.contains("/camera/left"), "{text}");
        }
    }
    let frames = hdf5::File::open(ds.join("act/episode_0.hdf5"))
        .unwrap()
        .dataset("observations/images/left")
        .unwrap()
        .shape()[0];
    assert!(frames > 690, "{frames} frames built");
    let pixels_mb = (24.0 * 30.0 * 2.0 * (width * height * 3) as f64) / 1e6;
    let peak = children_peak_rss_mb();
    eprintln!("{size_mb:.0} MB file, {pixels_mb:.0} MB of pixels, peak RSS {peak:.0} MB");
    assert!(
        peak < pixels_mb / 3.0,
        "peak RSS {peak:.0} MB for {pixels_mb:.0} MB of frames: frames are held"
    );
}
