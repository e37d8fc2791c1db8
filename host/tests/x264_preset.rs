//! `host build --vcodec h264 --x264-preset`: LeRobot v3.0 cameras through x264 at a
//! faster preset than x264's (and LeRobot's) medium. The same synthetic session is built
//! at medium and at ultrafast, as ACT and LeRobot v3.0 at once: the ultrafast videos
//! decode (through host's own decoder, `video_decode`) to the ACT file's raw frames
//! within the codec's error, have a key frame every GOP, are other bytes than medium's
//! (the preset reached the encoder) and everything but the videos and their metadata is
//! the same; `info.json` names the preset. The binary takes the flag, writes it (and
//! LeRobot itself reads the dataset, where `.venv-lerobot` exists), and refuses each
//! codec's preset flag with the other codec.

mod common;

use common::tree;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::RwLock;

use host::build::video::{read_clips, X264Preset};
use host::build::video_decode::ClipFrames;
use host::build::{build, BuildOpts, Format, Vcodec, VideoOpts};
use host::synth::{self, SynthSpec};
use schemas::recording::Label;

/// As in `build.rs`: HDF5 files are opened without close-on-exec and flock'ed, so a child
/// spawned while a test holds one open inherits the lock. Spawning tests take this for
/// writing, the others for reading.
static SPAWN: RwLock<()> = RwLock::new(());

const PX: usize = 64 * 64 * 3;

/// x264's error on these frames (64x64, per-pixel noise texture, crf 30, GOP 2), mean
/// absolute difference from the raw pixels, 0..255. Measured (x264 164, Debian 12):
/// medium 11.6 over all pixels, at most 12.6 for one frame; ultrafast 10.2 and 11.2 (in
/// three times the bytes). The bounds are about twice that (a colour, channel-order or
/// wrong-frame mistake is 40 and more).
const MEAN_BOUND: f64 = 24.0;
const FRAME_MEAN_BOUND: f64 = 27.0;

/// Two successes (their episode index is their input order) of 64x64 textured frames,
/// each of its own length and pictures.
fn session(dir: &Path) -> PathBuf {
    let specs: Vec<SynthSpec> = [2.0, 1.6]
        .iter()
        .enumerate()
        .map(|(i, &d)| SynthSpec {
            episode: i as u32,
            t0_ns: 1_700_000_000_000_000_000 + i as u64 * 10_000_000_000,
            duration_s: d,
            image_offset: i * 37,
            width: 64,
            height: 64,
            textured: true,
            label: Label::Success,
            ..SynthSpec::default()
        })
        .collect();
    synth::write_session(dir, "s1", &specs).unwrap()
}

fn h264(x264_preset: X264Preset) -> VideoOpts {
    VideoOpts {
        codec: Vcodec::H264,
        x264_preset,
        ..VideoOpts::default()
    }
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

fn mean_diff(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| x.abs_diff(*y) as f64)
        .sum::<f64>()
        / a.len() as f64
}

fn mp4(ds: &Path, cam: &str) -> PathBuf {
    ds.join(format!(
        "lerobot/videos/observation.images.{cam}/chunk-000/file-000.mp4"
    ))
}

/// (mean error, worst frame's mean error) of both cameras' decoded frames against the
/// ACT files' raw frames, after checking each clip's key frames.
fn decoded_error(ds: &Path, frames: &[usize]) -> (f64, f64) {
    let (mut sum, mut count, mut worst) = (0f64, 0usize, 0f64);
    for cam in ["left", "right"] {
        let path = mp4(ds, cam);
        // Each episode's clip, read back by its span: it starts on a key frame and has one
        // at least every GOP (2) frames, as LeRobot's random access expects. At least:
        // x264's scene-cut detection makes most frames of this noise key frames too.
        let mut spans = Vec::new();
        let mut at = 0;
        for &n in frames {
            spans.push((at, n));
            at += n;
        }
        for clip in read_clips(&path, 30, &spans).unwrap() {
            let keys = clip.key_frames();
            let mut at: Vec<usize> = (0..keys.len()).filter(|k| keys[*k]).collect();
            assert_eq!(at.first(), Some(&0), "{}: {keys:?}", path.display());
            at.push(keys.len());
            assert!(
                at.windows(2).all(|w| w[1] - w[0] <= 2),
                "{}: key frames more than a GOP apart: {keys:?}",
                path.display()
            );
        }
        // The whole file decoded from its start: the episodes' frames in episode order.
        let mut rd = ClipFrames::open(&path, 0.0, f64::INFINITY, (64, 64)).unwrap();
        let mut frame = vec![0u8; PX];
        for (i, &n) in frames.iter().enumerate() {
            let f = hdf5::File::open(ds.join(format!("act/episode_{i}.hdf5"))).unwrap();
            let raw: Vec<u8> = f
                .dataset(&format!("observations/images/{cam}"))
                .unwrap()
                .read_raw()
                .unwrap();
            assert_eq!(raw.len(), n * PX, "{cam}: episode {i}'s frames");
            for (k, want) in raw.chunks_exact(PX).enumerate() {
                assert!(rd.next_into(&mut frame).unwrap().is_some(), "{cam} {i}/{k}");
                let e = mean_diff(&frame, want);
                worst = worst.max(e);
                sum += e;
                count += 1;
            }
        }
        assert_eq!(
            rd.next_into(&mut frame).unwrap(),
            None,
            "{cam}: frames left"
        );
    }
    (sum / count as f64, worst)
}

#[test]
fn ultrafast_h264_decodes_within_the_codec_error_and_keeps_the_gop() {
    let _g = SPAWN.read().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let sess = session(dir.path());
    let mut built = Vec::new();
    for preset in [X264Preset::Medium, X264Preset::Ultrafast] {
        let out = dir.path().join(preset.name());
        let o = BuildOpts {
            format: Format::Both,
            video: h264(preset),
            progress: false,
            ..BuildOpts::new(vec![sess.clone()], out.clone())
        };
        let s = build(&o).unwrap();
        assert_eq!(s.converted, 2, "{:#?}", s.outcomes);
        let frames: Vec<usize> = s.outcomes.iter().map(|o| o.frames).collect();
        let info = json(&out.join("lerobot/meta/info.json"));
        let video = &info["forceact"]["video"];
        assert_eq!(video["codec"], "h264");
        assert_eq!(video["x264_preset"], preset.name());
        // The keys every dataset had before x264 presets, unchanged.
        assert_eq!((&video["crf"], &video["g"]), (&30.into(), &2.into()));
        assert_eq!(
            info["features"]["observation.images.left"]["info"]["video.codec"],
            "h264"
        );
        let (mean, worst) = decoded_error(&out, &frames);
        let bytes: u64 = ["left", "right"]
            .iter()
            .map(|c| std::fs::metadata(mp4(&out, c)).unwrap().len())
            .sum();
        println!(
            "x264 {}: {} frames, {bytes} bytes of MP4; error per pixel against the raw \
             frames: mean {mean:.2}, worst frame {worst:.2}",
            preset.name(),
            frames.iter().sum::<usize>()
        );
        assert!(mean <= MEAN_BOUND, "{}: mean error {mean}", preset.name());
        assert!(
            worst <= FRAME_MEAN_BOUND,
            "{}: a frame's mean error {worst}",
            preset.name()
        );
        built.push((mean, bytes, tree(&out)));
    }
    let ((medium_err, medium_bytes, medium), (fast_err, fast_bytes, fast)) = (&built[0], &built[1]);
    // The trade the help promises: larger files, at about the same quality.
    assert!(
        fast_bytes > medium_bytes,
        "ultrafast {fast_bytes} bytes, medium {medium_bytes}"
    );
    assert!(
        *fast_err <= medium_err * 1.25 + 0.5,
        "ultrafast loses much more than medium: {fast_err} vs {medium_err}"
    );
    // The preset reached the encoder: other video bytes. Nothing else changes but the
    // metadata that records it (info.json, and the card that quotes info.json).
    let names = |t: &[(PathBuf, Vec<u8>)]| t.iter().map(|(p, _)| p.clone()).collect::<Vec<_>>();
    assert_eq!(names(medium), names(fast));
    for ((p, a), (_, b)) in medium.iter().zip(fast) {
        let name = p.to_string_lossy();
        if name.ends_with(".mp4") {
            assert_ne!(a, b, "{name}: ultrafast wrote medium's bytes");
        } else if name.ends_with("info.json") || name.ends_with("README.md") {
            assert_ne!(a, b, "{name} does not say which preset");
        } else if !name.ends_with("build_report.json") {
            assert_eq!(a, b, "{name} depends on the x264 preset");
        }
    }
}

/// `host build` takes `--x264-preset` to the dataset (which LeRobot loads), lists the
/// presets in its help, and refuses `--x264-preset` with AV1 and `--svt-preset` with
/// H.264 as a clap conflict.
#[test]
fn the_cli_takes_the_preset_and_refuses_the_other_codecs() {
    let _g = SPAWN.write().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let specs = [SynthSpec {
        duration_s: 1.0,
        width: 64,
        height: 64,
        textured: true,
        label: Label::Success,
        ..SynthSpec::default()
    }];
    let sess = synth::write_session(dir.path(), "s1", &specs).unwrap();
    let host = |args: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_host"))
            .arg("build")
            .arg(&sess)
            .args(args)
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        (o.status.code(), text)
    };
    let out = dir.path().join("ds");
    let o = out.to_str().unwrap();
    let (code, text) = host(&[
        "--out",
        o,
        "--format",
        "both",
        "--quiet",
        "--vcodec",
        "h264",
        "--x264-preset",
        "superfast",
    ]);
    assert_eq!(code, Some(0), "{text}");
    let info = json(&out.join("lerobot/meta/info.json"));
    assert_eq!(info["forceact"]["video"]["x264_preset"], "superfast");
    // LeRobot itself (torchcodec) reads it: frames within its own codec's error of the
    // ACT file's raw frames, a key frame every GOP through PyAV.
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let py = root.join(".venv-lerobot/bin/python");
    if py.exists() {
        let o = Command::new(&py)
            .arg(root.join("tests/python/check_lerobot_v3.py"))
            .arg(out.join("lerobot"))
            .arg(out.join("act"))
            .arg("1")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&o.stdout);
        assert!(
            o.status.success() && text.contains("check_lerobot_v3: ok"),
            "{text}{}",
            String::from_utf8_lossy(&o.stderr)
        );
    } else {
        eprintln!("SKIPPED the LeRobot check: {} is absent", py.display());
    }

    for (args, flag) in [
        (vec!["--x264-preset", "ultrafast"], "--x264-preset"),
        (
            vec!["--vcodec", "av1", "--x264-preset", "medium"],
            "--x264-preset",
        ),
        (
            vec!["--vcodec", "h264", "--svt-preset", "8"],
            "--svt-preset",
        ),
    ] {
        let mut a = vec!["--out", o];
        a.extend(&args);
        let (code, text) = host(&a);
        assert_eq!(code, Some(2), "{args:?}: {text}");
        assert!(
            text.contains(&format!("error: {flag} is")) && text.contains("Usage: host build"),
            "{args:?}: {text}"
        );
    }
    let (code, text) = host(&["--out", o, "--vcodec", "h264", "--x264-preset", "turbo"]);
    assert_eq!(code, Some(2), "{text}");
    assert!(
        text.contains("ultrafast") && text.contains("veryslow"),
        "{text}"
    );

    let o = Command::new(env!("CARGO_BIN_EXE_host"))
        .args(["build", "--help"])
        .output()
        .unwrap();
    let help = String::from_utf8_lossy(&o.stdout);
    assert!(
        help.contains("--x264-preset") && help.contains("larger files"),
        "{help}"
    );
    assert!(help.contains("[default: medium]"), "{help}");
}
