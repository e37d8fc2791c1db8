//! Train/serve parity on a real recording: `daq record --sim` records an episode (the
//! simulator's bytes through the real drivers, camera included), `host build` turns it
//! into an ACT dataset, and the episode is replayed through `policy run`'s streaming
//! front end in stamp order with the runner's hold-back: every observation equals the
//! dataset's row for that frame (joints and wrench within 1e-6, images byte for byte).

use host::build::{build, BuildOpts, Format};
use host::read::FrameData;
use policy::runner::{obs_inputs, Frontend, Item, MERGE_HOLDBACK_NS};
use schemas::preprocess::{ArmSlot, FrameIn, PreprocessConfig};
use std::process::{Command, Stdio};
use std::sync::Arc;

const DAQ: &str = env!("CARGO_BIN_EXE_forceact-daq");

#[test]
fn a_daq_recording_streams_to_the_dataset_rows() {
    let out = tempfile::tempdir().unwrap();
    let session = format!("parity{}", std::process::id());
    let o = Command::new(DAQ)
        .args([
            "record",
            "--sim",
            "--episodes",
            "1",
            "--duration",
            "4",
            "--pause",
            "0",
        ])
        .args(["--session", &session, "--out", out.path().to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "daq: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let rec = out
        .path()
        .join(&session)
        .join(schemas::recording::episode_file_name(&session, 0));

    let hw = (64u32, 48u32);
    let pre = PreprocessConfig::default();
    let ds = out.path().join("ds");
    build(&BuildOpts {
        inputs: vec![rec.clone()],
        out: ds.clone(),
        format: Format::Act,
        preprocess: pre,
        resize: Some(hw),
        success_only: false,
        sessions: vec![],
        labels: vec![],
        shard: None,
        fps: 30,
        task: "retract".into(),
        act_sim: true,
        progress: false,
    })
    .unwrap();
    let f = hdf5::File::open(ds.join("act/episode_0.hdf5")).unwrap();
    let qpos = f
        .dataset("observations/qpos")
        .unwrap()
        .read_raw::<f32>()
        .unwrap();
    let force = f
        .dataset("observations/force")
        .unwrap()
        .read_raw::<f32>()
        .unwrap();
    let left = f
        .dataset("observations/images/left")
        .unwrap()
        .read_raw::<u8>()
        .unwrap();
    let right = f
        .dataset("observations/images/right")
        .unwrap()
        .read_raw::<u8>()
        .unwrap();
    let rows = qpos.len() / 14;
    assert!(rows >= 10, "only {rows} rows");

    let (_, streams) = host::read::load(&rec, false).unwrap();
    let input = streams.input;
    let jpeg = |f: &FrameIn<Arc<FrameData>>| FrameIn {
        t_ns: f.t_ns,
        image: match &*f.image {
            FrameData::Jpeg(b) => Arc::<[u8]>::from(b.as_slice()),
            FrameData::Raw { .. } => panic!("the simulated camera sends JPEG"),
        },
    };
    let mut items: Vec<(u64, Item)> = Vec::new();
    items.extend(input.wrench.iter().map(|w| (w.t_ns, Item::Wrench(*w))));
    items.extend(
        input
            .psm1
            .iter()
            .map(|j| (j.t_ns, Item::Joints(ArmSlot::Psm1, *j))),
    );
    items.extend(
        input
            .psm2
            .iter()
            .map(|j| (j.t_ns, Item::Joints(ArmSlot::Psm2, *j))),
    );
    items.extend(input.left.iter().map(|l| (l.t_ns, Item::Left(jpeg(l)))));
    items.extend(input.right.iter().map(|r| (r.t_ns, Item::Right(jpeg(r)))));
    items.sort_by_key(|(t, _)| *t);

    let mut front = Frontend::new(pre);
    let mut obs = Vec::new();
    let mut next_round = 0u64;
    for (t, item) in items {
        front.push(item);
        if t >= next_round {
            front.advance(t.saturating_sub(MERGE_HOLDBACK_NS));
            while let Some(o) = front.pop() {
                obs.push(o);
            }
            next_round = t + 5_000_000;
        }
    }
    front.advance(u64::MAX);
    while let Some(o) = front.pop() {
        obs.push(o);
    }
    assert_eq!(front.out_of_order(), 0);
    assert!(obs.len() >= rows, "{} streamed, {rows} rows", obs.len());
    let px = (hw.0 * hw.1 * 3) as usize;
    for (k, o) in obs.iter().take(rows).enumerate() {
        let inp = obs_inputs(o, hw).unwrap();
        for j in 0..14 {
            assert!(
                (inp.qpos[j] - qpos[k * 14 + j]).abs() <= 1e-6,
                "row {k} qpos[{j}]"
            );
        }
        for j in 0..6 {
            assert!(
                (inp.force[j] - force[k * 6 + j]).abs() <= 1e-6,
                "row {k} force[{j}]"
            );
        }
        assert!(
            inp.left.as_raw()[..] == left[k * px..(k + 1) * px],
            "row {k} left image"
        );
        assert!(
            inp.right.as_raw()[..] == right[k * px..(k + 1) * px],
            "row {k} right image"
        );
    }
    eprintln!("parity: {rows} dataset rows equal the streamed observations");
}
