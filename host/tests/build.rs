//! `host build` on synthetic recordings whose values are known functions of time: every
//! dataset row is compared with the formula (smoothing, sampling at the frame, stereo
//! pairing, next-frame action), outputs are byte-identical across runs and thread counts,
//! a corrupt and a foreign file are reported by name while the others convert, and the
//! Python check opens the ACT and LeRobot outputs.

mod common;

use common::tree;
use std::path::{Path, PathBuf};
use std::sync::{RwLock, RwLockReadGuard};

use host::build::{build, BuildOpts, Format};
use host::synth::{self, SynthSpec};
use schemas::preprocess::{
    observations_batch, observations_streamed, Arms, FtWindow, PreprocessConfig,
};
use schemas::recording::Label;
use schemas::Topic;

/// HDF5 opens its files without close-on-exec and locks them with flock, so a child
/// spawned while another test has a file open inherits the descriptor and its lock, and
/// that test's next open of the file fails with EAGAIN (seen in CI). The test that spawns
/// takes this for writing, the others for reading.
static SPAWN: RwLock<()> = RwLock::new(());

fn no_spawn() -> RwLockReadGuard<'static, ()> {
    SPAWN.read().unwrap_or_else(|e| e.into_inner())
}

fn spec(ep: u32, label: Label) -> SynthSpec {
    SynthSpec {
        episode: ep,
        t0_ns: 1_700_000_000_000_000_000 + ep as u64 * 10_000_000_000,
        duration_s: 2.0,
        // every 7th right frame 15 ms late: beyond the 10 ms tolerance -> unpaired
        late_right_every: 7,
        late_right_ns: 15_000_000,
        label,
        ..SynthSpec::default()
    }
}

fn opts(inputs: Vec<PathBuf>, out: &Path, w: FtWindow) -> BuildOpts {
    BuildOpts {
        preprocess: PreprocessConfig {
            ft_window: w,
            stereo_tolerance_ns: 10_000_000,
            ..PreprocessConfig::default()
        },
        // The synthetic frames are 32x24, under SVT-AV1's 64x64 minimum: H.264 here, AV1
        // in the LeRobot load test (64x64 frames).
        video: host::build::VideoOpts {
            codec: host::build::Vcodec::H264,
            ..Default::default()
        },
        progress: false,
        ..BuildOpts::new(inputs, out.to_owned())
    }
}

/// Expected rows, computed from the spec's formulas and sample times only.
struct Row {
    t: u64,
    left_index: usize,
    right_index: usize,
    qpos: [f64; 14],
    qvel: [f64; 14],
    force: [f64; 6],
    action: [f64; 14],
}

/// How far each device's stamps move before alignment (ns, + later): what a latency
/// different from the recorded one does.
#[derive(Clone, Copy, Default)]
struct Moves {
    ft: i64,
    psm1: i64,
    psm2: i64,
    camera: i64,
}

fn expected(s: &SynthSpec, w: FtWindow, tol: u64) -> Vec<Row> {
    expected_moved(s, w, tol, Moves::default())
}

/// [`expected`] with the streams' stamps moved by `m`: samples are picked by their
/// moved stamps, and carry the values of their original times.
fn expected_moved(s: &SynthSpec, w: FtWindow, tol: u64, m: Moves) -> Vec<Row> {
    let tm = s.times();
    let mv = |v: &[u64], d: i64| -> Vec<u64> { v.iter().map(|t| (*t as i64 + d) as u64).collect() };
    let (ft, psm1, psm2) = (mv(&tm.ft, m.ft), mv(&tm.psm1, m.psm1), mv(&tm.psm2, m.psm2));
    let (left, right) = (mv(&tm.left, m.camera), mv(&tm.right, m.camera));
    let last_le = |v: &[u64], t: u64| v.iter().rposition(|x| *x <= t);
    let joints = |t: u64| -> Option<([f64; 14], [f64; 14])> {
        let mut q = [0.0; 14];
        let mut v = [0.0; 14];
        for (arm, (ts, orig)) in [(&psm1, &tm.psm1), (&psm2, &tm.psm2)]
            .into_iter()
            .enumerate()
        {
            let i = last_le(ts, t)?;
            let tau = s.tau(orig[i]);
            for j in 0..7 {
                q[arm * 7 + j] = synth::joint_at(arm, j, tau);
                v[arm * 7 + j] = synth::joint_vel_at(arm, j, tau);
            }
        }
        Some((q, v))
    };
    let mut rows = Vec::new();
    for (li, &t) in left.iter().enumerate() {
        let Some(fi) = last_le(&ft, t) else {
            continue;
        };
        let Some((qpos, qvel)) = joints(t) else {
            continue;
        };
        // window of raw samples ending at ft[fi]
        let idx: Vec<usize> = (0..=fi)
            .filter(|&i| match w {
                FtWindow::Samples(n) => fi - i < n,
                FtWindow::Seconds(sec) => ft[fi] - ft[i] < (sec * 1e9).round() as u64,
            })
            .collect();
        let mut force = [0.0; 6];
        for &i in &idx {
            let v = synth::wrench_at(s.tau(tm.ft[i]));
            for k in 0..6 {
                force[k] += v[k] / idx.len() as f64;
            }
        }
        // nearest right frame
        let (ri, d) = right
            .iter()
            .enumerate()
            .map(|(i, r)| (i, r.abs_diff(t)))
            .min_by_key(|x| x.1)
            .unwrap();
        if d > tol {
            continue;
        }
        let Some(&tn) = left.get(li + 1) else {
            continue;
        };
        let (action, _) = joints(tn).unwrap();
        rows.push(Row {
            t,
            left_index: li,
            right_index: ri,
            qpos,
            qvel,
            force,
            action,
        });
    }
    rows
}

fn close(a: f32, b: f64, what: &str, k: usize) {
    let tol = 1e-5 * (1.0 + b.abs());
    assert!(
        (a as f64 - b).abs() <= tol,
        "row {k} {what}: dataset {a}, formula {b}"
    );
}

fn read2(f: &hdf5::File, name: &str) -> ndarray::Array2<f32> {
    f.dataset(name).unwrap().read_2d::<f32>().unwrap()
}

/// Checks every row of an ACT episode file against `rows` (times, joints, forces,
/// actions and which frames); returns its qpos.
fn assert_rows(file: &Path, rows: &[Row]) -> ndarray::Array2<f32> {
    let f = hdf5::File::open(file).unwrap();
    let qpos = read2(&f, "observations/qpos");
    let qvel = read2(&f, "observations/qvel");
    let force = read2(&f, "observations/force");
    let action = read2(&f, "action");
    let t_ns = f
        .dataset("observations/t_ns")
        .unwrap()
        .read_1d::<u64>()
        .unwrap();
    let left = f
        .dataset("observations/images/left")
        .unwrap()
        .read_dyn::<u8>()
        .unwrap();
    let right = f
        .dataset("observations/images/right")
        .unwrap()
        .read_dyn::<u8>()
        .unwrap();
    assert!(rows.len() > 40, "{}", rows.len());
    assert_eq!(qpos.nrows(), rows.len());
    assert_eq!(left.shape(), &[rows.len(), 24, 32, 3]);
    for (k, r) in rows.iter().enumerate() {
        assert_eq!(t_ns[k], r.t, "row {k} time");
        for i in 0..14 {
            close(qpos[[k, i]], r.qpos[i], "qpos", k);
            close(qvel[[k, i]], r.qvel[i], "qvel", k);
            close(action[[k, i]], r.action[i], "action", k);
        }
        for i in 0..6 {
            close(force[[k, i]], r.force[i], "force", k);
        }
        let lc = synth::frame_colour(0, r.left_index);
        let rc = synth::frame_colour(1, r.right_index);
        for c in 0..3 {
            let lp = left[[k, 12, 16, c]] as i32;
            let rp = right[[k, 12, 16, c]] as i32;
            assert!(
                (lp - lc[c] as i32).abs() <= 4,
                "row {k} left colour {lp} vs {}",
                lc[c]
            );
            assert!(
                (rp - rc[c] as i32).abs() <= 4,
                "row {k} right colour {rp} vs {}",
                rc[c]
            );
        }
    }
    qpos
}

#[test]
fn every_row_matches_the_formula() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    for w in [FtWindow::Seconds(0.05), FtWindow::Samples(7)] {
        let s = spec(0, Label::Success);
        let file = dir.path().join("ep.mcap");
        synth::write_episode(&file, &s).unwrap();
        let out = dir
            .path()
            .join(format!("out-{}", w.describe().replace(' ', "")));
        let sum = build(&opts(vec![file.clone()], &out, w)).unwrap();
        assert_eq!(sum.converted, 1, "{:?}", sum.outcomes);
        let rows = expected(&s, w, 10_000_000);
        let qpos = assert_rows(&out.join("act/episode_0.hdf5"), &rows);
        let stats = sum.outcomes[0].align.unwrap();
        assert!(stats.unpaired >= 7, "{stats:?}");
        assert_eq!(stats.no_action, 1);
        // LeRobot stats sanity: state mean equals the HDF5 mean.
        let st: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("lerobot/meta/stats.json")).unwrap())
                .unwrap();
        let m0 = st["observation.state"]["mean"][0].as_f64().unwrap();
        let col: f64 = qpos.column(0).iter().map(|v| *v as f64).sum::<f64>() / qpos.nrows() as f64;
        assert!((m0 - col).abs() < 1e-9, "{m0} vs {col}");
    }
}

/// The recording says daq took 20 ms off PSM1's stamps and 5 ms off the camera's (the
/// rig file's `latency_ms`). Built as recorded, nothing moves; built with latencies
/// measured later (`--latency psm1=0 camera=12.5 ft=7.5`), each device's samples move by
/// exactly the difference, and every row is the formula's at the moved stamps.
#[test]
fn a_latency_offset_moves_the_alignment_by_exactly_that() {
    use schemas::latency::Source;
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let mut s = spec(0, Label::Success);
    s.latency.set(Source::Psm1, 20_000_000);
    s.latency.set(Source::Camera, 5_000_000);
    let file = dir.path().join("ep.mcap");
    synth::write_episode(&file, &s).unwrap();
    let w = FtWindow::Seconds(0.05);
    let attr = |out: &Path| -> serde_json::Value {
        let f = hdf5::File::open(out.join("act/episode_0.hdf5")).unwrap();
        let a = f.attr("latency_ns").unwrap();
        let v: hdf5::types::VarLenUnicode = a.read_scalar().unwrap();
        serde_json::from_str(v.as_str()).unwrap()
    };

    let as_recorded = dir.path().join("as-recorded");
    let sum = build(&BuildOpts {
        format: Format::Act,
        ..opts(vec![file.clone()], &as_recorded, w)
    })
    .unwrap();
    assert_eq!(sum.converted, 1, "{:?}", sum.outcomes);
    let unmoved = expected(&s, w, 10_000_000);
    let q0 = assert_rows(&as_recorded.join("act/episode_0.hdf5"), &unmoved);
    assert_eq!(
        attr(&as_recorded),
        serde_json::json!({"ft": 0, "psm1": 20_000_000, "psm2": 0, "camera": 5_000_000})
    );

    let remeasured = dir.path().join("remeasured");
    let sum = build(&BuildOpts {
        format: Format::Act,
        latency: vec![
            (Source::Psm1, 0),
            (Source::Camera, 12_500_000),
            (Source::Ft, 7_500_000),
        ],
        ..opts(vec![file.clone()], &remeasured, w)
    })
    .unwrap();
    assert_eq!(sum.converted, 1, "{:?}", sum.outcomes);
    let moved = expected_moved(
        &s,
        w,
        10_000_000,
        Moves {
            ft: -7_500_000,
            psm1: 20_000_000,
            psm2: 0,
            camera: 5_000_000 - 12_500_000,
        },
    );
    let q1 = assert_rows(&remeasured.join("act/episode_0.hdf5"), &moved);
    let want = serde_json::json!({"ft": 7_500_000, "psm1": 0, "psm2": 0, "camera": 12_500_000});
    assert_eq!(attr(&remeasured), want);
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(remeasured.join("build_report.json")).unwrap())
            .unwrap();
    assert_eq!(report["outcomes"][0]["latency_ns"], want, "{report}");
    // The move is visible in the data: PSM1's joints differ in (nearly) every row.
    let n = q0.nrows().min(q1.nrows());
    let differ = (0..n).filter(|&k| q0[[k, 0]] != q1[[k, 0]]).count();
    assert!(differ * 10 >= n * 9, "{differ} of {n} rows differ");
}

#[test]
fn streaming_equals_batch_on_a_recording() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("ep.mcap");
    let s = SynthSpec {
        late_right_every: 5,
        late_right_ns: 12_000_000,
        ..spec(0, Label::Success)
    };
    synth::write_episode(&file, &s).unwrap();
    let (_, st) = host::read::load(&file, false).unwrap();
    for w in [
        FtWindow::Seconds(0.05),
        FtWindow::Samples(40),
        FtWindow::Samples(1),
    ] {
        let cfg = PreprocessConfig {
            ft_window: w,
            ..PreprocessConfig::default()
        };
        let (b, bs) = observations_batch(&st.input, &cfg);
        let (r, rs) = observations_streamed(&st.input, &cfg);
        assert!(!b.is_empty());
        assert_eq!(b, r);
        assert_eq!(bs, rs);
    }
}

/// Runs a Python check; its stdout and stderr, after asserting that it exited 0.
fn run_python(cmd: &mut std::process::Command) -> String {
    let o = cmd.output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{text}");
    text
}

fn session(root: &Path) -> PathBuf {
    let specs: Vec<SynthSpec> = (0..4)
        .map(|i| {
            spec(
                i,
                if i % 2 == 0 {
                    Label::Success
                } else {
                    Label::Failure
                },
            )
        })
        .collect();
    synth::write_session(root, "s1", &specs).unwrap()
}

#[test]
fn byte_identical_filters_shards_and_bad_inputs() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let sess = session(dir.path());
    // A foreign file and a truncated recording among the inputs.
    std::fs::write(
        sess.join("foreign.mcap"),
        b"this is not an mcap file at all",
    )
    .unwrap();
    let good = std::fs::read(sess.join("s1_ep0000.mcap")).unwrap();
    std::fs::write(sess.join("zz_cut.mcap"), &good[..good.len() / 2]).unwrap();

    let a = dir.path().join("a");
    let b = dir.path().join("b");
    let sa = build(&opts(vec![sess.clone()], &a, FtWindow::Seconds(0.05))).unwrap();
    assert_eq!(sa.converted, 4, "{:#?}", sa.outcomes);
    assert_eq!(sa.failed, 2);
    let errs: Vec<String> = sa.outcomes.iter().filter_map(|o| o.error.clone()).collect();
    assert!(
        errs.iter()
            .any(|e| e.contains("foreign.mcap") && e.contains("not an MCAP")),
        "{errs:?}"
    );
    assert!(errs.iter().any(|e| e.contains("zz_cut.mcap")), "{errs:?}");
    // Another run, on one thread: the same bytes.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    pool.install(|| build(&opts(vec![sess.clone()], &b, FtWindow::Seconds(0.05))).unwrap());
    let (ta, tb) = (tree(&a), tree(&b));
    assert_eq!(ta.len(), tb.len());
    for (x, y) in ta.iter().zip(&tb) {
        assert_eq!(x.0, y.0);
        assert!(x.1 == y.1, "{} differs between runs", x.0.display());
    }

    // Filters: success only -> episodes 0 and 2 (session.json labels).
    let c = dir.path().join("c");
    let mut o = opts(vec![sess.clone()], &c, FtWindow::Seconds(0.05));
    o.success_only = true;
    let sc = build(&o).unwrap();
    assert_eq!(sc.converted, 2);
    assert_eq!(sc.skipped_by_filter, 4, "{:#?}", sc.outcomes);
    // Shards 0/2 and 1/2 of the unfiltered set partition it.
    let mut names = Vec::new();
    for k in 0..2 {
        let d = dir.path().join(format!("shard{k}"));
        let mut o = opts(vec![sess.clone()], &d, FtWindow::Seconds(0.05));
        o.format = Format::Act;
        o.shard = Some((k, 2));
        build(&o).unwrap();
        for e in std::fs::read_dir(d.join("act")).unwrap() {
            let n = e.unwrap().file_name().to_string_lossy().into_owned();
            if n.starts_with("episode_") {
                names.push(n);
            }
        }
    }
    names.sort();
    let mut all: Vec<String> = std::fs::read_dir(a.join("act"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("episode_"))
        .collect();
    all.sort();
    assert_eq!(names, all);
}

#[test]
fn python_opens_act_and_lerobot_v21() {
    let _spawning = SPAWN.write().unwrap_or_else(|e| e.into_inner());
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let py = root.join(".venv/bin/python");
    if !py.exists() {
        eprintln!(
            "SKIPPED: {} is absent (run scripts/setup to create the .venv with h5py and pyarrow)",
            py.display()
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let sess = session(dir.path());
    let out = dir.path().join("ds");
    let mut o = opts(vec![sess], &out, FtWindow::Seconds(0.05));
    o.format = Format::LerobotV21;
    let s = build(&o).unwrap();
    assert_eq!(s.converted, 4);
    // ACT files too (v2.1 is written alone by its format).
    o.format = Format::Act;
    build(&o).unwrap();
    let text = run_python(
        std::process::Command::new(&py)
            .arg(root.join("tests/python/check_datasets.py"))
            .arg(out.join("act"))
            .arg(out.join("lerobot"))
            .arg("4"),
    );
    assert!(text.contains("check_datasets: ok"), "{text}");
}

/// LeRobot v3.0 with AV1 video, opened by the real `lerobot` package (PyPI, in the
/// `.venv-lerobot` that scripts/setup makes): item 0, a 100-action chunk, decoded frames
/// against the ACT file's raw frames, statistics, and failures kept in their own split;
/// and a `--arms psm1` build of the same recordings, 7 wide.
#[test]
fn lerobot_itself_loads_v3_with_video() {
    let _spawning = SPAWN.write().unwrap_or_else(|e| e.into_inner());
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let py = root.join(".venv-lerobot/bin/python");
    if !py.exists() {
        eprintln!(
            "SKIPPED: {} is absent (scripts/setup makes it with lerobot from PyPI)",
            py.display()
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let specs: Vec<SynthSpec> = (0..5)
        .map(|i| SynthSpec {
            width: 64,
            height: 64,
            textured: true,
            ..spec(
                i,
                if i == 1 {
                    Label::Failure
                } else {
                    Label::Success
                },
            )
        })
        .collect();
    let sess = synth::write_session(dir.path(), "s1", &specs).unwrap();
    let out = dir.path().join("ds");
    let mut o = opts(vec![sess], &out, FtWindow::Seconds(0.05));
    o.video = host::build::VideoOpts::default();
    o.validation = 0.34;
    let s = build(&o).unwrap();
    assert_eq!(s.converted, 5, "{:#?}", s.outcomes);
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("lerobot/meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    // 4 successes: 3 train, 1 validation; the failure last.
    assert_eq!(
        info["splits"],
        serde_json::json!({"train": "0:3", "validation": "3:4", "failure": "4:5"})
    );
    assert_eq!(
        info["features"]["observation.images.left"]["info"]["video.codec"],
        "av1"
    );
    let card = std::fs::read_to_string(out.join("lerobot/README.md")).unwrap();
    assert!(card.starts_with("---\nlicense: other\n"), "{card}");
    assert!(card.contains("3 train, 1 validation, 1 failure"), "{card}");
    assert!(
        card.contains("Cameras: av1 (SVT-AV1 preset 12) video, crf 30, GOP 2"),
        "{card}"
    );
    let text = run_python(
        std::process::Command::new(&py)
            .arg(root.join("tests/python/check_lerobot_v3.py"))
            .arg(out.join("lerobot"))
            .arg(out.join("act"))
            .arg("5")
            .env("SVT_LOG", "2"),
    );
    assert!(text.contains("check_lerobot_v3: ok"), "{text}");
    for l in text.lines().filter(|l| l.starts_with("lerobot ")) {
        println!("{l}");
    }
    // LeRobot's own ACT, built from the dataset's features as lerobot-train builds it,
    // takes the F/T as its env-state token and trains (a few CPU steps).
    let text = run_python(
        std::process::Command::new(&py)
            .arg(root.join("tests/python/lerobot_act_trains.py"))
            .arg(out.join("lerobot"))
            .arg(dir.path().join("lerobot-act"))
            .arg("2"),
    );
    assert!(text.contains("lerobot_act_trains: ok"), "{text}");
    for l in text.lines().filter(|l| l.starts_with("lerobot ACT")) {
        println!("{l}");
    }
    // A one-arm build of the same session (`--arms psm1`): 7-wide state and action.
    let one = dir.path().join("ds-psm1");
    o.out = one.clone();
    o.preprocess.arms = Arms::Psm1;
    assert_eq!(build(&o).unwrap().converted, 5);
    let text = run_python(
        std::process::Command::new(&py)
            .arg(root.join("tests/python/check_lerobot_v3.py"))
            .arg(one.join("lerobot"))
            .arg(one.join("act"))
            .arg("5")
            .env("SVT_LOG", "2"),
    );
    assert!(
        text.contains("arms psm1") && text.contains("check_lerobot_v3: ok"),
        "{text}"
    );
}

/// `host merge` of `--shard i/n` builds writes the very bytes of one build of the whole
/// input (LeRobot v3.0: data, videos, episodes, stats, info, card), whatever the order
/// the shards are given in; a shard given twice is refused.
#[test]
fn merged_shards_equal_a_single_build() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let specs: Vec<SynthSpec> = (0..5)
        .map(|i| SynthSpec {
            textured: true,
            ..spec(
                i,
                if i == 1 {
                    Label::Failure
                } else {
                    Label::Success
                },
            )
        })
        .collect();
    let sess = synth::write_session(dir.path(), "s1", &specs).unwrap();
    let mk = |name: &str, shard: Option<(usize, usize)>| {
        let out = dir.path().join(name);
        let mut o = opts(vec![sess.clone()], &out, FtWindow::Seconds(0.05));
        o.format = Format::Lerobot;
        o.validation = 0.25;
        o.shard = shard;
        build(&o).unwrap();
        out
    };
    let single = mk("single", None);
    let shards: Vec<PathBuf> = (0..3).map(|k| mk(&format!("s{k}"), Some((k, 3)))).collect();
    // A shard in which nothing converted (here: nothing passed its filter) is no obstacle.
    let empty = dir.path().join("empty");
    let mut o = opts(vec![sess.clone()], &empty, FtWindow::Seconds(0.05));
    o.format = Format::Lerobot;
    o.labels = vec![Label::Discarded];
    assert_eq!(build(&o).unwrap().converted, 0);
    let merged = dir.path().join("merged");
    let mut rev: Vec<PathBuf> = shards.iter().rev().cloned().collect();
    rev.insert(1, empty);
    let m = host::build::merge(&rev, &merged).unwrap();
    assert_eq!((m.shards, m.episodes), (4, 5));
    let (a, b) = (tree(&single.join("lerobot")), tree(&merged.join("lerobot")));
    assert_eq!(
        a.iter().map(|x| &x.0).collect::<Vec<_>>(),
        b.iter().map(|x| &x.0).collect::<Vec<_>>()
    );
    let differ: Vec<String> = a
        .iter()
        .zip(&b)
        .filter(|(x, y)| x.1 != y.1)
        .map(|(x, _)| x.0.display().to_string())
        .collect();
    assert!(differ.is_empty(), "{differ:?} differ from the single build");
    let twice = vec![shards[0].clone(), shards[0].clone()];
    let e = host::build::merge(&twice, &dir.path().join("twice")).unwrap_err();
    assert!(format!("{e:#}").contains("the same shard twice"), "{e:#}");
}

/// `--action setpoint`: the action column is the arms' recorded setpoint_js at each
/// frame (not the next frame's measured joints), the convention is in the ACT and LeRobot
/// metadata, and a recording without setpoints is refused by name.
#[test]
fn setpoint_actions_are_the_recorded_setpoints() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("ep.mcap");
    let sp = spec(0, Label::Success);
    synth::write_episode(&file, &sp).unwrap();
    let out = dir.path().join("out");
    let mut o = opts(vec![file.clone()], &out, FtWindow::Seconds(0.05));
    o.action = schemas::preprocess::ActionConvention::Setpoint;
    let s = build(&o).unwrap();
    assert_eq!(s.converted, 1, "{:?}", s.outcomes);
    let f = hdf5::File::open(out.join("act/episode_0.hdf5")).unwrap();
    let action = read2(&f, "action");
    let t_ns: Vec<u64> = f.dataset("observations/t_ns").unwrap().read_raw().unwrap();
    assert_eq!(action.nrows(), t_ns.len());
    let tm = sp.times();
    let mut moved = 0.0f64;
    for (k, &t) in t_ns.iter().enumerate() {
        for (arm, ts) in [&tm.psm1, &tm.psm2].into_iter().enumerate() {
            let i = ts.iter().rposition(|x| *x <= t).unwrap();
            let tau = sp.tau(ts[i]);
            for j in 0..7 {
                let want = synth::setpoint_at(arm, j, tau);
                close(action[[k, arm * 7 + j]], want, "setpoint action", k);
                moved = moved.max((want - synth::joint_at(arm, j, tau)).abs());
            }
        }
    }
    // The setpoint is not the measured position (so the test tells them apart).
    assert!(moved > 0.01, "{moved}");
    let attr: hdf5::types::VarLenUnicode = f.attr("action").unwrap().read_scalar().unwrap();
    assert_eq!(attr.as_str(), "setpoint");
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("lerobot/meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["forceact"]["action"], "setpoint");

    let bare = dir.path().join("bare.mcap");
    let no_sp = SynthSpec {
        omit: vec![Topic::Psm2SetpointJs],
        ..spec(1, Label::Success)
    };
    synth::write_episode(&bare, &no_sp).unwrap();
    let mut o = opts(
        vec![bare],
        &dir.path().join("bare"),
        FtWindow::Seconds(0.05),
    );
    o.action = schemas::preprocess::ActionConvention::Setpoint;
    let s = build(&o).unwrap();
    assert_eq!(s.converted, 0);
    let e = s.outcomes[0].error.clone().unwrap();
    assert!(
        e.contains("/psm2/setpoint_js") && e.contains("bare.mcap"),
        "{e}"
    );
}

#[test]
fn resize_is_applied() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("ep.mcap");
    synth::write_episode(&file, &spec(0, Label::Success)).unwrap();
    let out = dir.path().join("out");
    let mut o = opts(vec![file], &out, FtWindow::Seconds(0.05));
    o.resize = Some((16, 12));
    let s = build(&o).unwrap();
    assert_eq!(s.converted, 1, "{:?}", s.outcomes);
    let f = hdf5::File::open(out.join("act/episode_0.hdf5")).unwrap();
    let left = f.dataset("observations/images/left").unwrap();
    assert_eq!(left.shape(), vec![s.frames, 12, 16, 3]);
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("lerobot/meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(
        info["features"]["observation.images.left"]["shape"],
        serde_json::json!([12, 16, 3])
    );
}

#[test]
fn raw_camera_frames_convert() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    for (enc, tol) in [("rgb8", 0), ("bgr8", 0), ("yuv422_yuy2", 3)] {
        let file = dir.path().join(format!("{enc}.mcap"));
        let s = SynthSpec {
            raw_encoding: Some(enc.into()),
            ..spec(0, Label::Success)
        };
        synth::write_episode(&file, &s).unwrap();
        let out = dir.path().join(enc);
        let sum = build(&opts(vec![file], &out, FtWindow::Seconds(0.05))).unwrap();
        assert_eq!(sum.converted, 1, "{enc}: {:?}", sum.outcomes);
        let rows = expected(&s, FtWindow::Seconds(0.05), 10_000_000);
        let f = hdf5::File::open(out.join("act/episode_0.hdf5")).unwrap();
        let left = f
            .dataset("observations/images/left")
            .unwrap()
            .read_dyn::<u8>()
            .unwrap();
        let right = f
            .dataset("observations/images/right")
            .unwrap()
            .read_dyn::<u8>()
            .unwrap();
        assert_eq!(left.shape(), &[rows.len(), 24, 32, 3]);
        for (k, r) in rows.iter().enumerate() {
            let (lc, rc) = (
                synth::frame_colour(0, r.left_index),
                synth::frame_colour(1, r.right_index),
            );
            for (y, x) in [(0, 0), (23, 31), (11, 17)] {
                for c in 0..3 {
                    let d = (left[[k, y, x, c]] as i32 - lc[c] as i32).abs();
                    let e = (right[[k, y, x, c]] as i32 - rc[c] as i32).abs();
                    assert!(
                        d <= tol && e <= tol,
                        "{enc} row {k} ({y},{x}) channel {c}: {d} {e}"
                    );
                }
            }
        }
    }
}

#[test]
fn an_episode_whose_camera_stopped_is_refused() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("ep.mcap");
    // The left camera stops at 1 s of 4 s: before, 120 "success" frames were written.
    synth::write_episode(
        &file,
        &SynthSpec {
            duration_s: 4.0,
            stop_at_s: vec![(Topic::CameraLeftCompressed, 1.0)],
            ..spec(0, Label::Success)
        },
    )
    .unwrap();
    let out = dir.path().join("out");
    let s = build(&opts(vec![file], &out, FtWindow::Seconds(0.05))).unwrap();
    assert_eq!((s.converted, s.failed), (0, 1), "{:?}", s.outcomes);
    let e = s.outcomes[0].error.clone().unwrap();
    assert!(
        e.contains("/camera/left/image/compressed: covers 0.02-0.99 s of the 4.00 s episode")
            && e.contains("not converted"),
        "{e}"
    );
}

#[test]
fn an_episode_whose_device_lost_too_much_is_refused() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    // 4 s of F/T at the synthetic rate; 10 % of what the sensor sent never arrived in
    // one file, 1 % in the other: the first is refused, the second converts.
    let mut files = Vec::new();
    for (ep, share) in [(0u32, 0.10), (1, 0.01)] {
        let file = dir.path().join(format!("ep{ep}.mcap"));
        let base = SynthSpec {
            duration_s: 4.0,
            ..spec(ep, Label::Success)
        };
        let got = base.duration_s * 1e9 / base.ft_period_ns as f64;
        let lost = (got * share / (1.0 - share)).round() as u64;
        synth::write_episode(
            &file,
            &SynthSpec {
                device_lost: vec![(Topic::AtiWrench, lost)],
                ..base
            },
        )
        .unwrap();
        files.push(file);
    }
    let out = dir.path().join("out");
    let s = build(&opts(files, &out, FtWindow::Seconds(0.05))).unwrap();
    assert_eq!((s.converted, s.failed), (1, 1), "{:?}", s.outcomes);
    let e = s
        .outcomes
        .iter()
        .find_map(|o| o.error.clone())
        .expect("the refusal");
    assert!(
        e.contains("ep0.mcap")
            && e.contains("/ati/wrench: the device lost")
            && e.contains("more than 2.0 %")
            && e.contains("not converted"),
        "{e}"
    );
}

#[test]
fn a_damaged_session_json_does_not_stop_the_build() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let sess = session(dir.path());
    std::fs::write(sess.join("session.json"), b"{\"session\": \"s1\", \"episo").unwrap();
    let out = dir.path().join("out");
    let mut o = opts(vec![dir.path().to_owned()], &out, FtWindow::Seconds(0.05));
    o.success_only = true;
    let s = build(&o).unwrap();
    // Labels from the files' own metadata: episodes 0 and 2 are the successes.
    assert_eq!((s.converted, s.failed), (2, 0), "{:?}", s.outcomes);
    assert_eq!(s.skipped_by_filter, 2);
}

/// Loose files (no session.json): the label filter reads each file's label from its
/// summary's metadata (`forceact.episode`), without reading the file through.
#[test]
fn loose_files_are_filtered_by_the_label_in_their_summary() {
    let dir = tempfile::tempdir().unwrap();
    let mut files = Vec::new();
    for (ep, label) in [
        (0, Label::Success),
        (1, Label::Failure),
        (2, Label::Success),
    ] {
        let f = dir.path().join(format!("loose_{ep}.mcap"));
        synth::write_episode(&f, &spec(ep, label)).unwrap();
        files.push(f);
    }
    let out = dir.path().join("ds");
    let mut o = opts(files, &out, FtWindow::Seconds(0.05));
    o.format = Format::Act;
    o.success_only = true;
    let s = build(&o).unwrap();
    assert_eq!(
        (s.converted, s.skipped_by_filter),
        (2, 1),
        "{:#?}",
        s.outcomes
    );
}

fn str_attr(f: &hdf5::File, name: &str) -> String {
    let v: hdf5::types::VarLenUnicode = f
        .attr(name)
        .unwrap_or_else(|e| panic!("attribute {name}: {e}"))
        .read_scalar()
        .unwrap();
    v.as_str().to_owned()
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap()
}

/// Each row's `cols` of `v`'s rows of `d` values.
fn columns(v: &[f32], d: usize, cols: std::ops::Range<usize>) -> Vec<f32> {
    v.chunks_exact(d)
        .flat_map(|r| r[cols.clone()].iter().copied())
        .collect()
}

/// A JSON array's `cols` (per-dimension statistics).
fn json_cols(v: &serde_json::Value, cols: std::ops::Range<usize>) -> serde_json::Value {
    serde_json::Value::Array(v.as_array().expect("an array")[cols].to_vec())
}

/// A vector column of a parquet file: (values per row, every value in row order).
fn parquet_vectors(path: &Path, name: &str) -> (usize, Vec<f32>) {
    use arrow_array::cast::AsArray;
    use arrow_array::types::Float32Type;
    let f = std::fs::File::open(path).unwrap();
    let r = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .build()
        .unwrap();
    let (mut width, mut out) = (0, Vec::new());
    for b in r {
        let b = b.unwrap();
        let l = b
            .column_by_name(name)
            .unwrap_or_else(|| panic!("{}: no {name}", path.display()))
            .as_fixed_size_list();
        width = l.value_length() as usize;
        out.extend(l.values().as_primitive::<Float32Type>().values().iter());
    }
    (width, out)
}

/// An ACT file's rows and attribute: qpos, qvel, action (width, values), force, t_ns,
/// both cameras' pixels, `arms`.
struct ActFile {
    width: usize,
    qpos: Vec<f32>,
    qvel: Vec<f32>,
    action: Vec<f32>,
    rest: (Vec<f32>, Vec<u64>, Vec<u8>, Vec<u8>),
    arms: String,
}

fn act_file(p: &Path) -> ActFile {
    let f = hdf5::File::open(p).unwrap();
    let q = f.dataset("observations/qpos").unwrap();
    let width = q.shape()[1];
    for name in ["observations/qvel", "action"] {
        assert_eq!(f.dataset(name).unwrap().shape()[1], width, "{name}");
    }
    ActFile {
        width,
        qpos: q.read_raw().unwrap(),
        qvel: f.dataset("observations/qvel").unwrap().read_raw().unwrap(),
        action: f.dataset("action").unwrap().read_raw().unwrap(),
        rest: (
            f.dataset("observations/force").unwrap().read_raw().unwrap(),
            f.dataset("observations/t_ns").unwrap().read_raw().unwrap(),
            f.dataset("observations/images/left")
                .unwrap()
                .read_raw()
                .unwrap(),
            f.dataset("observations/images/right")
                .unwrap()
                .read_raw()
                .unwrap(),
        ),
        arms: str_attr(&f, "arms"),
    }
}

/// `--arms psm1` and `--arms psm2` on the recordings of a `--arms both` build: every
/// output (ACT files, dataset_stats.json, LeRobot v3.0 data and statistics, v2.1 data)
/// holds exactly that arm's columns of the both build's state, velocity and action, 7
/// wide, with the same rows, F/T and images; the metadata says which arm. Shards of a
/// one-arm build merge into the single build's bytes; shards of different arms do not
/// merge.
#[test]
fn one_arm_builds_hold_that_arms_columns_of_the_both_build() {
    let _g = no_spawn();
    let dir = tempfile::tempdir().unwrap();
    let specs: Vec<SynthSpec> = (0..2).map(|i| spec(i, Label::Success)).collect();
    let sess = synth::write_session(dir.path(), "s1", &specs).unwrap();
    let mk = |name: &str, arms: Arms, format: Format, shard: Option<(usize, usize)>| {
        let out = dir.path().join(name);
        let mut o = opts(vec![sess.clone()], &out, FtWindow::Seconds(0.05));
        o.preprocess.arms = arms;
        o.format = format;
        o.shard = shard;
        let s = build(&o).unwrap();
        assert_eq!(s.failed, 0, "{:#?}", s.outcomes);
        out
    };
    let both = mk("both", Arms::Both, Format::Both, None);
    let info_both = json(&both.join("lerobot/meta/info.json"));
    assert_eq!(info_both["forceact"]["arms"], "both");
    let stats_both = json(&both.join("lerobot/meta/stats.json"));
    let act_stats_both = json(&both.join("act/dataset_stats.json"));
    let data = "lerobot/data/chunk-000/file-000.parquet";
    for arms in [Arms::Psm1, Arms::Psm2] {
        let name = arms.as_str();
        let cols = arms.columns();
        let one = mk(name, arms, Format::Both, None);
        // ACT: each file's rows are the both file's columns.
        for ep in 0..2 {
            let f = format!("act/episode_{ep}.hdf5");
            let (a, b) = (act_file(&both.join(&f)), act_file(&one.join(&f)));
            assert_eq!((a.width, a.arms.as_str()), (14, "both"), "{f}");
            assert_eq!((b.width, b.arms.as_str()), (7, name), "{name} {f}");
            // The arms differ, so the wrong columns would not pass.
            assert_ne!(columns(&a.qpos, 14, 0..7), columns(&a.qpos, 14, 7..14));
            for (what, x, y) in [
                ("qpos", &a.qpos, &b.qpos),
                ("qvel", &a.qvel, &b.qvel),
                ("action", &a.action, &b.action),
            ] {
                assert!(!y.is_empty());
                assert!(
                    columns(x, 14, cols.clone()) == *y,
                    "{name} {f}: {what} is not columns {cols:?} of the both build's"
                );
            }
            assert!(a.rest == b.rest, "{name} {f}: force, t_ns or images differ");
        }
        // dataset_stats.json: per-dimension, so the both build's entries of the arm.
        let st = json(&one.join("act/dataset_stats.json"));
        for k in [
            "qpos_mean",
            "qpos_std",
            "action_mean",
            "action_std",
            "example_qpos",
        ] {
            assert_eq!(st[k].as_array().unwrap().len(), 7, "{name} {k}");
            assert_eq!(st[k], json_cols(&act_stats_both[k], cols.clone()), "{k}");
        }
        for k in ["force_mean", "force_std", "frames", "episodes"] {
            assert_eq!(st[k], act_stats_both[k], "{name} {k}");
        }
        // LeRobot v3.0 data: the same columns, 7 wide.
        for feat in ["observation.state", "observation.velocity", "action"] {
            let (wa, va) = parquet_vectors(&both.join(data), feat);
            let (wb, vb) = parquet_vectors(&one.join(data), feat);
            assert_eq!((wa, wb), (14, 7), "{name} {feat}");
            assert!(
                columns(&va, 14, cols.clone()) == vb,
                "{name}: {feat} is not columns {cols:?} of the both build's"
            );
        }
        assert_eq!(
            parquet_vectors(&both.join(data), "observation.force"),
            parquet_vectors(&one.join(data), "observation.force")
        );
        // info.json: shapes, names, forceact.arms; nothing else of forceact differs.
        let info = json(&one.join("lerobot/meta/info.json"));
        assert_eq!(info["forceact"]["arms"], name);
        let mut fa = info["forceact"].clone();
        fa["arms"] = "both".into();
        assert_eq!(fa, info_both["forceact"]);
        let stats = json(&one.join("lerobot/meta/stats.json"));
        for feat in ["observation.state", "observation.velocity", "action"] {
            let (fb, fo) = (&info_both["features"][feat], &info["features"][feat]);
            assert_eq!(fo["shape"], serde_json::json!([7]), "{name} {feat}");
            assert_eq!(fo["names"], json_cols(&fb["names"], cols.clone()), "{feat}");
            assert!(fo["names"][0].as_str().unwrap().starts_with(name));
            for s in ["mean", "std", "min", "max", "q01", "q50", "q99"] {
                assert_eq!(
                    stats[feat][s],
                    json_cols(&stats_both[feat][s], cols.clone()),
                    "{name} stats {feat} {s}"
                );
            }
        }
        let card = std::fs::read_to_string(one.join("lerobot/README.md")).unwrap();
        assert!(
            card.contains(&format!("(`forceact.arms`: `{name}`), 7 values")),
            "{card}"
        );
    }
    let card = std::fs::read_to_string(both.join("lerobot/README.md")).unwrap();
    assert!(
        card.contains("(`forceact.arms`: `both`), 14 values"),
        "{card}"
    );

    // LeRobot v2.1 (`--format lerobot-v2.1 --arms psm2`): the same columns.
    let v21 = mk("v21", Arms::Psm2, Format::LerobotV21, None);
    let info = json(&v21.join("lerobot/meta/info.json"));
    assert_eq!(info["forceact"]["arms"], "psm2");
    assert_eq!(info["features"]["action"]["shape"], serde_json::json!([7]));
    for ep in 0..2 {
        let a = act_file(&both.join(format!("act/episode_{ep}.hdf5")));
        let p = v21.join(format!("lerobot/data/chunk-000/episode_{ep:06}.parquet"));
        for (feat, x) in [("observation.state", &a.qpos), ("action", &a.action)] {
            let (w, v) = parquet_vectors(&p, feat);
            assert_eq!(w, 7);
            assert!(columns(x, 14, 7..14) == v, "v2.1 episode {ep}: {feat}");
        }
    }
    let ep_stats = std::fs::read_to_string(v21.join("lerobot/meta/episodes_stats.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(ep_stats.lines().next().unwrap()).unwrap();
    assert_eq!(
        first["stats"]["observation.state"]["mean"]
            .as_array()
            .unwrap()
            .len(),
        7
    );

    // host merge: one-arm shards give the one-arm build's bytes; mixed arms are refused.
    let lr = |name: &str, arms, k| mk(name, arms, Format::Lerobot, Some((k, 2)));
    let (p0, p1) = (lr("p0", Arms::Psm1, 0), lr("p1", Arms::Psm1, 1));
    let merged = dir.path().join("merged");
    host::build::merge(&[p1.clone(), p0.clone()], &merged).unwrap();
    let (a, b) = (
        tree(&dir.path().join("psm1/lerobot")),
        tree(&merged.join("lerobot")),
    );
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert!(
            x == y,
            "{}: merged differs from the single build",
            x.0.display()
        );
    }
    let b1 = lr("b1", Arms::Both, 1);
    let e = host::build::merge(&[p0, b1], &dir.path().join("mixed")).unwrap_err();
    let e = format!("{e:#}");
    assert!(
        e.contains("--arms both") && e.contains("--arms psm1") && e.contains("b1"),
        "{e}"
    );
}

/// A recording without PSM2's joints (a rig with one PSM): `--arms both` (the default)
/// and `--arms psm2` refuse it naming the missing arm's topic and `--arms psm1`, which
/// builds it, each row the formula's PSM1 joints. Through the binary too. A PSM2 stream
/// that stopped refuses a both build only.
#[test]
fn a_missing_arm_is_named_with_the_arms_that_build() {
    let _spawning = SPAWN.write().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("one_psm.mcap");
    let s = SynthSpec {
        omit: vec![Topic::Psm2MeasuredJs],
        ..spec(0, Label::Success)
    };
    synth::write_episode(&file, &s).unwrap();
    let w = FtWindow::Seconds(0.05);
    for arms in [Arms::Both, Arms::Psm2] {
        let mut o = opts(vec![file.clone()], &dir.path().join(arms.as_str()), w);
        o.preprocess.arms = arms;
        let sum = build(&o).unwrap();
        assert_eq!((sum.converted, sum.failed), (0, 1));
        let e = sum.outcomes[0].error.clone().unwrap();
        for want in [
            "one_psm.mcap",
            "no PSM2 joints (/psm2/measured_js)",
            &format!("--arms {} needs", arms.as_str()),
            "build it with --arms psm1",
        ] {
            assert!(e.contains(want), "{want:?} not in {e}");
        }
    }
    let out = dir.path().join("psm1");
    let mut o = opts(vec![file.clone()], &out, w);
    o.preprocess.arms = Arms::Psm1;
    let sum = build(&o).unwrap();
    assert_eq!(sum.converted, 1, "{:?}", sum.outcomes);
    // The times are the full recording's: the formula's rows, PSM1's columns.
    let rows = expected(&s, w, 10_000_000);
    let a = act_file(&out.join("act/episode_0.hdf5"));
    assert_eq!(
        (a.width, a.arms.as_str(), a.rest.1.len()),
        (7, "psm1", rows.len())
    );
    for (k, r) in rows.iter().enumerate() {
        assert_eq!(a.rest.1[k], r.t, "row {k} time");
        for i in 0..7 {
            close(a.qpos[k * 7 + i], r.qpos[i], "qpos", k);
            close(a.qvel[k * 7 + i], r.qvel[i], "qvel", k);
            close(a.action[k * 7 + i], r.action[i], "action", k);
        }
    }

    // PSM2 stopped mid-episode: its stale joints refuse a both build, not a PSM1 one.
    let stopped = dir.path().join("psm2_stopped.mcap");
    synth::write_episode(
        &stopped,
        &SynthSpec {
            stop_at_s: vec![(Topic::Psm2MeasuredJs, 1.0)],
            ..spec(1, Label::Success)
        },
    )
    .unwrap();
    for (arms, converted) in [(Arms::Both, 0), (Arms::Psm1, 1)] {
        let out = dir.path().join(format!("stopped-{}", arms.as_str()));
        let mut o = opts(vec![stopped.clone()], &out, w);
        o.preprocess.arms = arms;
        let sum = build(&o).unwrap();
        assert_eq!(sum.converted, converted, "{arms:?}: {:?}", sum.outcomes);
        if converted == 0 {
            let e = sum.outcomes[0].error.clone().unwrap();
            assert!(e.contains("/psm2/measured_js: covers"), "{e}");
        }
    }

    // The binary: refused (exit 1) by default, built with --arms psm1.
    let host = |args: &[&str], out: &Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_host"))
            .arg("build")
            .arg(&file)
            .arg("--out")
            .arg(out)
            .args(["--format", "act", "--quiet"])
            .args(args)
            .output()
            .unwrap()
    };
    let o = host(&[], &dir.path().join("cli-both"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("build it with --arms psm1"), "{err}");
    let cli = dir.path().join("cli-psm1");
    let o = host(&["--arms", "psm1"], &cli);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let f = hdf5::File::open(cli.join("act/episode_0.hdf5")).unwrap();
    assert_eq!(str_attr(&f, "arms"), "psm1");
    drop(f);
    let o = host(&["--arms", "psm3"], &dir.path().join("cli-bad"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("[possible values: both, psm1, psm2]"), "{err}");
}
