//! `host build` streams images: its peak memory does not grow with the episode's length.
//! A 20 s 320×240 stereo episode is 276 MB of decoded pixels; the build, run as a child process,
//! must stay well under that (it holds 2 × 32 frames in flight, 15 MB). Alone in its test
//! binary, so the children's peak RSS is the build's.

use host::synth::{self, SynthSpec};
use schemas::recording::Label;

mod common;
use common::children_peak_rss_mb;

#[test]
fn peak_memory_does_not_grow_with_the_episode() {
    let dir = tempfile::tempdir().unwrap();
    let spec = SynthSpec {
        duration_s: 20.0,
        width: 320,
        height: 240,
        label: Label::Success,
        ..SynthSpec::default()
    };
    let sess = synth::write_session(dir.path(), "long", &[spec]).unwrap();
    let out = dir.path().join("ds");
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_host"))
        .args(["build", "--format", "act", "--quiet", "-o"])
        .arg(&out)
        .arg(&sess)
        .status()
        .unwrap();
    assert!(st.success());
    let frames = hdf5::File::open(out.join("act/episode_0.hdf5"))
        .unwrap()
        .dataset("observations/images/left")
        .unwrap()
        .shape()[0];
    let pixels_mb = (frames * 320 * 240 * 3 * 2) as f64 / 1e6;
    let peak = children_peak_rss_mb();
    eprintln!("{frames} frames, {pixels_mb:.0} MB of pixels, build peak RSS {peak:.0} MB");
    assert!(frames > 570, "{frames} frames");
    assert!(
        peak < pixels_mb / 3.0,
        "peak RSS {peak:.0} MB for {pixels_mb:.0} MB of pixels: images are held, not streamed"
    );
}
