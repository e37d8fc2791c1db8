//! `host convert`: a LeRobot v3.0 dataset back into ACT HDF5. The same synthetic session
//! is built as both formats at once (`--format both`); the v3.0 output converted back
//! must give, episode by episode, the ACT files the build wrote directly: the same
//! rows, dtypes, shapes and attributes, and images within the AV1 codec's measured
//! error. Which frame each row gets is checked exactly, against an independent decode
//! of the whole MP4 from its start (the episodes differ in their pictures, so a frame
//! of the wrong row or episode cannot pass). A dataset without `observation.state` is
//! refused by the binary, naming the key; the help renders.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{RwLock, RwLockReadGuard};

use host::build::video_decode::ClipFrames;
use host::build::{build, lerobot_to_act, BuildOpts, ConvertOpts, Format};
use host::synth::{self, SynthSpec};
use schemas::preprocess::{ActionConvention, Arms};
use schemas::recording::Label;

/// As in `build.rs`: HDF5 files are opened without close-on-exec and flock'ed, so a child
/// spawned while a test holds one open inherits the lock. Spawning tests take this for
/// writing, the others for reading.
static SPAWN: RwLock<()> = RwLock::new(());

fn no_spawn() -> RwLockReadGuard<'static, ()> {
    SPAWN.read().unwrap_or_else(|e| e.into_inner())
}

/// The AV1 codec's error on these frames (64x64, per-pixel noise texture, host's default
/// crf 30, GOP 2, preset 12), mean absolute difference from the raw pixels, 0..255:
/// measured 9.5 over all pixels of the episodes, at most 13.9 for one frame, 91 for one
/// pixel. The bounds are about twice that (a colour or channel-order mistake is 40 and
/// more).
///
/// They cannot tell the next row's frame apart on these frames (it is 13 away): the
/// noise differs in every frame and the codec keeps none of it, and SVT-AV1 1.4.1 codes
/// every second frame in 19 to 33 bytes, close to a repeat of the one before (PyAV's
/// own dav1d decodes the same). Which frame a row gets is therefore checked exactly,
/// against the sequential decode.
const MEAN_BOUND: f64 = 20.0;
const FRAME_MEAN_BOUND: f64 = 27.0;
const MAX_BOUND: u8 = 176;

/// A session of three episodes (success, failure, success) of 64x64 textured frames
/// (SVT-AV1 needs 64x64), each of its own length and with its own pictures, built as
/// ACT and LeRobot v3.0 (AV1, host's defaults) at once.
fn built(dir: &Path) -> PathBuf {
    built_for(dir, [2.0, 1.6, 2.4])
}

fn built_for(dir: &Path, durations: [f64; 3]) -> PathBuf {
    built_with(dir, durations, Arms::Both)
}

/// [`built_for`] with `--arms arms`.
fn built_with(dir: &Path, durations: [f64; 3], arms: Arms) -> PathBuf {
    let specs: Vec<SynthSpec> = (0..3)
        .map(|i| SynthSpec {
            episode: i,
            t0_ns: 1_700_000_000_000_000_000 + i as u64 * 10_000_000_000,
            duration_s: durations[i as usize],
            image_offset: i as usize * 37,
            width: 64,
            height: 64,
            textured: true,
            label: if i == 1 {
                Label::Failure
            } else {
                Label::Success
            },
            ..SynthSpec::default()
        })
        .collect();
    let sess = synth::write_session(dir, "s1", &specs).unwrap();
    let out = dir.join("ds");
    let mut o = BuildOpts {
        format: Format::Both,
        progress: false,
        ..BuildOpts::new(vec![sess], out.clone())
    };
    o.preprocess.arms = arms;
    let s = build(&o).unwrap();
    assert_eq!(s.converted, 3, "{:#?}", s.outcomes);
    out
}

fn str_attr(f: &hdf5::File, name: &str) -> String {
    let v: hdf5::types::VarLenUnicode = f
        .attr(name)
        .unwrap_or_else(|e| panic!("attribute {name}: {e}"))
        .read_scalar()
        .unwrap();
    v.as_str().to_owned()
}

fn f32s(f: &hdf5::File, name: &str) -> (Vec<usize>, Vec<f32>) {
    let ds = f.dataset(name).unwrap();
    assert!(ds.dtype().unwrap().is::<f32>(), "{name} is not float32");
    (ds.shape(), ds.read_raw::<f32>().unwrap())
}

/// The ACT files of `dir` by their `source` attribute (the recording's file name).
fn by_source(dir: &Path) -> BTreeMap<String, PathBuf> {
    let mut m = BTreeMap::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "hdf5") {
            let f = hdf5::File::open(&p).unwrap();
            m.insert(str_attr(&f, "source"), p.clone());
        }
    }
    m
}

/// Every dataset of an ACT file: (path, shape, is u8 (else f32 or u64)).
fn layout(f: &hdf5::File) -> Vec<(String, Vec<usize>, String)> {
    let mut out = Vec::new();
    for name in [
        "observations/qpos",
        "observations/qvel",
        "observations/force",
        "observations/t_ns",
        "observations/images/left",
        "observations/images/right",
        "action",
    ] {
        let ds = f.dataset(name).unwrap();
        let t = ds.dtype().unwrap();
        let ty = if t.is::<u8>() {
            "u8"
        } else if t.is::<f32>() {
            "f32"
        } else if t.is::<u64>() {
            "u64"
        } else {
            "other"
        };
        out.push((name.to_owned(), ds.shape(), ty.to_owned()));
    }
    out
}

const PX: usize = 64 * 64 * 3;

fn mean_diff(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| x.abs_diff(*y) as f64)
        .sum::<f64>()
        / a.len() as f64
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}

fn edit_info(ds: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = ds.join("meta/info.json");
    let mut info: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
    f(&mut info);
    std::fs::write(&p, serde_json::to_vec_pretty(&info).unwrap()).unwrap();
}

fn quiet(input: PathBuf, out: PathBuf) -> ConvertOpts {
    ConvertOpts {
        progress: false,
        ..ConvertOpts::new(input, out)
    }
}

#[test]
fn converted_v3_equals_the_direct_act_build() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let ds = built(dir.path());
    let out = dir.path().join("conv");
    let t0 = std::time::Instant::now();
    let s = lerobot_to_act(&quiet(ds.join("lerobot"), out.clone())).unwrap();
    let took = t0.elapsed().as_secs_f64();
    assert_eq!(s.episodes, vec![0, 1, 2]);
    assert!(s.forceact);
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);

    let direct = by_source(&ds.join("act"));
    let conv = by_source(&out.join("act"));
    assert_eq!(
        direct.keys().collect::<Vec<_>>(),
        conv.keys().collect::<Vec<_>>()
    );
    let (mut worst_frame, mut worst_mean, mut max_px) = (0f64, 0f64, 0u8);
    let (mut sum, mut count) = (0f64, 0usize);
    for (source, dp) in &direct {
        let d = hdf5::File::open(dp).unwrap();
        let c = hdf5::File::open(&conv[source]).unwrap();
        // Same datasets, shapes and dtypes: what `policy train` reads.
        assert_eq!(layout(&d), layout(&c), "{source}");
        // The rows went through float32 parquet columns: they come back bit for bit.
        for name in [
            "observations/qpos",
            "observations/qvel",
            "observations/force",
            "action",
        ] {
            assert_eq!(f32s(&d, name), f32s(&c, name), "{source}: {name}");
        }
        // Every attribute the build writes, with its value; and what t_ns now are.
        assert!(d.attr("sim").unwrap().read_scalar::<bool>().unwrap());
        assert!(c.attr("sim").unwrap().read_scalar::<bool>().unwrap());
        for a in [
            "action_convention",
            "action",
            "arms",
            "observation_convention",
            "ft_window",
            "source",
            "latency_ns",
        ] {
            assert_eq!(str_attr(&d, a), str_attr(&c, a), "{source}: attribute {a}");
        }
        assert_eq!(str_attr(&c, "arms"), "both");
        assert!(str_attr(&c, "t_ns_convention").contains("first frame"));
        // t_ns: the left frames' log_time in the build; ns from the first frame at
        // 1/fps here (LeRobot keeps only frame_index / fps). The synthetic camera runs
        // at 33.333333 ms, so the two agree to well under a millisecond.
        let dt: Vec<u64> = d.dataset("observations/t_ns").unwrap().read_raw().unwrap();
        let ct: Vec<u64> = c.dataset("observations/t_ns").unwrap().read_raw().unwrap();
        for (k, (a, b)) in dt.iter().zip(&ct).enumerate() {
            assert_eq!(*b, ((k as f32 / 30.0) as f64 * 1e9).round() as u64);
            assert!((a - dt[0]).abs_diff(*b) < 1_000_000, "row {k}: {a} vs {b}");
        }
        for cam in ["left", "right"] {
            let name = format!("observations/images/{cam}");
            let raw: Vec<u8> = d.dataset(&name).unwrap().read_raw().unwrap();
            let got: Vec<u8> = c.dataset(&name).unwrap().read_raw().unwrap();
            assert_eq!(raw.len(), got.len());
            for k in 0..raw.len() / PX {
                let e = mean_diff(&got[k * PX..(k + 1) * PX], &raw[k * PX..(k + 1) * PX]);
                worst_frame = worst_frame.max(e);
            }
            let m = mean_diff(&got, &raw);
            worst_mean = worst_mean.max(m);
            sum += m * raw.len() as f64;
            count += raw.len();
            let mx = raw.iter().zip(&got).map(|(a, b)| a.abs_diff(*b)).max();
            max_px = max_px.max(mx.unwrap());
        }
    }
    // Each row's frame is the one a decode of the whole file from its start gives at
    // that row's place (the file holds the episodes in episode_index order), bit for
    // bit; consecutive decoded frames all differ, so a frame of the wrong row fails.
    let mut nearest_other = f64::INFINITY;
    for cam in ["left", "right"] {
        let mp4 = ds.join(format!(
            "lerobot/videos/observation.images.{cam}/chunk-000/file-000.mp4"
        ));
        let mut rd = ClipFrames::open(&mp4, 0.0, f64::INFINITY, (64, 64)).unwrap();
        let mut seq = Vec::new();
        let mut frame = vec![0u8; PX];
        while rd.next_into(&mut frame).unwrap().is_some() {
            seq.push(frame.clone());
        }
        assert_eq!(seq.len(), s.frames, "{cam}: frames in the file");
        for w in seq.windows(2) {
            nearest_other = nearest_other.min(mean_diff(&w[0], &w[1]));
        }
        let mut at = 0;
        for i in &s.episodes {
            let f = hdf5::File::open(out.join(format!("act/episode_{i}.hdf5"))).unwrap();
            let got: Vec<u8> = f
                .dataset(&format!("observations/images/{cam}"))
                .unwrap()
                .read_raw()
                .unwrap();
            for (k, g) in got.chunks_exact(PX).enumerate() {
                assert!(
                    g == seq[at + k],
                    "{cam}: episode {i} row {k} is not frame {}",
                    at + k
                );
            }
            at += got.len() / PX;
        }
    }
    assert!(
        nearest_other > 0.0,
        "two consecutive frames decode the same"
    );
    println!(
        "convert: {} episodes, {} frames in {took:.2} s; AV1 error per pixel against the \
         raw frames: mean {:.2}, worst frame mean {worst_frame:.2}, max {max_px}; \
         consecutive decoded frames at least {nearest_other:.2} apart",
        s.episodes.len(),
        s.frames,
        sum / count as f64
    );
    assert!(worst_mean <= MEAN_BOUND, "mean error {worst_mean}");
    assert!(
        worst_frame <= FRAME_MEAN_BOUND,
        "a frame's mean error {worst_frame}"
    );
    assert!(max_px <= MAX_BOUND, "a pixel's error {max_px}");

    // dataset_stats.json: the same rows, combined in the dataset's episode order (train,
    // then failure) rather than the build's input order: equal to rounding.
    let read = |p: PathBuf| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let a = read(ds.join("act/dataset_stats.json"));
    let b = read(out.join("act/dataset_stats.json"));
    for k in ["episodes", "frames", "note", "example_qpos"] {
        assert_eq!(a[k], b[k], "{k}");
    }
    for k in [
        "qpos_mean",
        "qpos_std",
        "action_mean",
        "action_std",
        "force_mean",
        "force_std",
    ] {
        let (x, y) = (a[k].as_array().unwrap(), b[k].as_array().unwrap());
        assert_eq!(x.len(), y.len());
        for (x, y) in x.iter().zip(y) {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() <= 1e-12 * x.abs().max(1.0), "{k}: {x} vs {y}");
        }
    }

    // --success-only keeps the two successes (episode_index 0 and 1: train comes first).
    let o = ConvertOpts {
        success_only: true,
        ..quiet(ds.join("lerobot"), dir.path().join("ok"))
    };
    let s = lerobot_to_act(&o).unwrap();
    assert_eq!((s.episodes.clone(), s.skipped), (vec![0, 1], 1));
    // An output that holds files already is refused, not mixed into.
    let e = lerobot_to_act(&quiet(ds.join("lerobot"), out.clone())).unwrap_err();
    assert!(format!("{e:#}").contains("not empty"), "{e:#}");
}

/// A dataset with forceact's keys but not its metadata (no `forceact` block, no
/// velocity, the F/T only as `observation.force`): converted, with what is unknown
/// written as `unknown`, zeros for qvel, and a warning for each.
#[test]
fn a_foreign_dataset_converts_with_unknowns_marked() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let ds = built(dir.path());
    let foreign = dir.path().join("foreign");
    copy_dir(&ds.join("lerobot"), &foreign);
    edit_info(&foreign, |info| {
        let o = info.as_object_mut().unwrap();
        o.remove("forceact");
        let f = o["features"].as_object_mut().unwrap();
        f.remove("observation.velocity");
        f.remove("observation.environment_state");
        // A third camera (never read: ACT's files hold left and right).
        f.insert(
            "observation.images.top".into(),
            serde_json::json!({"dtype": "video", "shape": [64, 64, 3]}),
        );
    });
    let out = dir.path().join("conv");
    let s = lerobot_to_act(&quiet(foreign.clone(), out.clone())).unwrap();
    assert!(!s.forceact);
    let w = s.warnings.join("\n");
    for want in [
        "no forceact block",
        "qvel is all zeros",
        "observation.force",
        "--action",
    ] {
        assert!(w.contains(want), "{want:?} not in {w}");
    }
    let direct = by_source(&ds.join("act"));
    for (source, p) in by_source(&out.join("act")) {
        let c = hdf5::File::open(&p).unwrap();
        let d = hdf5::File::open(&direct[&source]).unwrap();
        for a in [
            "action",
            "action_convention",
            "observation_convention",
            "ft_window",
        ] {
            assert_eq!(str_attr(&c, a), "unknown", "{a}");
        }
        let (shape, qvel) = f32s(&c, "observations/qvel");
        assert_eq!(shape[1], 14);
        // 14 wide and no forceact.arms: both arms.
        assert_eq!(str_attr(&c, "arms"), "both");
        assert!(qvel.iter().all(|v| *v == 0.0));
        assert_eq!(
            f32s(&c, "observations/force"),
            f32s(&d, "observations/force")
        );
    }
    // Said by the engineer: written as given.
    let o = ConvertOpts {
        action: Some(ActionConvention::Setpoint),
        ..quiet(foreign, dir.path().join("declared"))
    };
    lerobot_to_act(&o).unwrap();
    let p = dir.path().join("declared/act/episode_0.hdf5");
    assert_eq!(
        str_attr(&hdf5::File::open(p).unwrap(), "action"),
        "setpoint"
    );
    // A forceact dataset's own action cannot be overridden.
    let o = ConvertOpts {
        action: Some(ActionConvention::Setpoint),
        ..quiet(ds.join("lerobot"), dir.path().join("contradicts"))
    };
    let e = lerobot_to_act(&o).unwrap_err();
    assert!(format!("{e:#}").contains("next-measured"), "{e:#}");
}

/// A one-arm build (`--arms psm2`) converts back to its own ACT files: the same layout
/// (7-wide qpos, qvel, action), rows bit for bit, `arms` = psm2, 7-wide statistics.
/// Without forceact.arms the 7-wide dataset is refused, naming the widths and `--arms`,
/// until `--arms` says which arm; `--arms` cannot contradict forceact.arms.
#[test]
fn a_one_arm_dataset_converts_to_one_arm_act_files() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let ds = built_with(dir.path(), [1.2, 1.0, 1.4], Arms::Psm2);
    let out = dir.path().join("conv");
    let s = lerobot_to_act(&quiet(ds.join("lerobot"), out.clone())).unwrap();
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    let direct = by_source(&ds.join("act"));
    let conv = by_source(&out.join("act"));
    assert_eq!(direct.len(), 3);
    assert_eq!(
        direct.keys().collect::<Vec<_>>(),
        conv.keys().collect::<Vec<_>>()
    );
    for (source, dp) in &direct {
        let d = hdf5::File::open(dp).unwrap();
        let c = hdf5::File::open(&conv[source]).unwrap();
        assert_eq!(layout(&d), layout(&c), "{source}");
        for name in ["observations/qpos", "observations/qvel", "action"] {
            let (shape, v) = f32s(&c, name);
            assert_eq!(shape[1], 7, "{source}: {name}");
            assert_eq!((shape, v), f32s(&d, name), "{source}: {name}");
        }
        assert_eq!(str_attr(&d, "arms"), "psm2");
        assert_eq!(str_attr(&c, "arms"), "psm2");
    }
    let st: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("act/dataset_stats.json")).unwrap())
            .unwrap();
    for k in ["qpos_mean", "qpos_std", "action_mean", "action_std"] {
        assert_eq!(st[k].as_array().unwrap().len(), 7, "{k}");
    }

    // A foreign one-arm dataset (no forceact.arms): which arm is unknown.
    let foreign = dir.path().join("foreign");
    copy_dir(&ds.join("lerobot"), &foreign);
    edit_info(&foreign, |info| {
        info["forceact"].as_object_mut().unwrap().remove("arms");
    });
    let e = lerobot_to_act(&quiet(foreign.clone(), dir.path().join("unknown"))).unwrap_err();
    let e = format!("{e:#}");
    for want in [
        "observation.state has shape [7] and action [7]",
        "does not say which arm",
        "--arms psm1 or --arms psm2",
    ] {
        assert!(e.contains(want), "{want:?} not in {e}");
    }
    assert!(!dir.path().join("unknown/act").exists());
    let o = ConvertOpts {
        arms: Some(Arms::Psm2),
        ..quiet(foreign, dir.path().join("declared"))
    };
    lerobot_to_act(&o).unwrap();
    let f = hdf5::File::open(dir.path().join("declared/act/episode_0.hdf5")).unwrap();
    assert_eq!(str_attr(&f, "arms"), "psm2");
    // --arms against the dataset's own forceact.arms.
    let o = ConvertOpts {
        arms: Some(Arms::Psm1),
        ..quiet(ds.join("lerobot"), dir.path().join("contradicts"))
    };
    let e = format!("{:#}", lerobot_to_act(&o).unwrap_err());
    assert!(e.contains("--arms psm1") && e.contains("hold psm2"), "{e}");
}

/// Through the binary: a dataset without `observation.state`, and one with a misshaped
/// action, exit non-zero naming the key and listing what the dataset has; nothing is
/// written.
#[test]
fn a_dataset_without_state_is_refused_by_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let ds = {
        let _g = no_spawn();
        built(dir.path())
    };
    let _spawning = SPAWN.write().unwrap_or_else(|e| e.into_inner());
    let bad = dir.path().join("no-state");
    copy_dir(&ds.join("lerobot"), &bad);
    edit_info(&bad, |info| {
        info["features"]
            .as_object_mut()
            .unwrap()
            .remove("observation.state");
        info["features"]["action"]["shape"] = serde_json::json!([7]);
    });
    let out = dir.path().join("conv");
    let o = Command::new(env!("CARGO_BIN_EXE_host"))
        .args(["convert", "--quiet"])
        .arg(&bad)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    for want in [
        "observation.state (14 joints) is missing",
        "action has shape [7], expected [14]",
        "observation.force (float32, [6])",
    ] {
        assert!(err.contains(want), "{want:?} not in: {err}");
    }
    assert!(!err.contains("panicked"), "{err}");
    assert!(!out.join("act").exists());
    // Not a dataset at all: said so, also non-zero.
    let o = Command::new(env!("CARGO_BIN_EXE_host"))
        .args(["convert", "--quiet"])
        .arg(dir.path())
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("no meta/info.json"), "{err}");
}

/// An MP4 that holds fewer frames than the episodes' rows (another build's, of shorter
/// episodes, in its place): the episode whose span runs past its end is refused, saying
/// how many frames it found for how many rows, and nothing is left in OUT/act (no
/// partial dataset that `policy train` would take for a whole one).
#[test]
fn a_video_short_of_frames_is_refused() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let ds = built(&dir.path().join("a"));
    let short = built_for(&dir.path().join("b"), [1.0, 1.0, 1.0]);
    let bad = dir.path().join("bad");
    copy_dir(&ds.join("lerobot"), &bad);
    let mp4 = "videos/observation.images.left/chunk-000/file-000.mp4";
    std::fs::copy(short.join("lerobot").join(mp4), bad.join(mp4)).unwrap();
    let out = dir.path().join("conv");
    let e = format!(
        "{:#}",
        lerobot_to_act(&quiet(bad, out.clone())).unwrap_err()
    );
    assert!(e.contains("observation.images.left"), "{e}");
    assert!(e.contains("frames in the episode's span, it has"), "{e}");
    assert!(!out.join("act").exists());
}

#[test]
fn convert_help_renders() {
    let _spawning = SPAWN.write().unwrap_or_else(|e| e.into_inner());
    let o = Command::new(env!("CARGO_BIN_EXE_host"))
        .args(["convert", "--help"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let help = String::from_utf8(o.stdout).unwrap();
    for want in [
        "Usage: host convert [OPTIONS] --out <OUT> <LEROBOT_DIR>",
        "OUT/act/episode_N.hdf5",
        "policy train --data ds2/act",
        "observation.state (14)",
        "--success-only",
        "--action <ACTION>",
    ] {
        assert!(help.contains(want), "{want:?} not in:\n{help}");
    }
    // The short help (`-h`) and the command list mention it too.
    let o = Command::new(env!("CARGO_BIN_EXE_host"))
        .arg("--help")
        .output()
        .unwrap();
    assert!(String::from_utf8(o.stdout).unwrap().contains("convert"));
}
