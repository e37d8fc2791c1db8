//! Train/serve parity: a recording is built into an ACT dataset by `host build`, and
//! replayed sample by sample, in stamp order with the runner's hold-back, through the
//! runner's streaming front end; every observation must equal the dataset's row for
//! that frame (joints and wrench within 1e-6, images byte for byte).

use host::build::{build, BuildOpts, Format};
use host::read::FrameData;
use host::synth::{write_episode, SynthSpec};
use policy::runner::{obs_inputs, Frontend, Item, MERGE_HOLDBACK_NS};
use schemas::preprocess::{ArmSlot, FrameIn, PreprocessConfig};
use std::sync::Arc;

fn read2(f: &hdf5::File, name: &str) -> (Vec<f32>, Vec<usize>) {
    let ds = f.dataset(name).unwrap();
    (ds.read_raw::<f32>().unwrap(), ds.shape())
}

#[test]
fn streamed_observations_equal_the_dataset_rows() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("synth_ep0000.mcap");
    let spec = SynthSpec {
        duration_s: 3.0,
        width: 64,
        height: 48,
        late_right_every: 7,
        late_right_ns: 4_000_000,
        ..SynthSpec::default()
    };
    write_episode(&rec, &spec).unwrap();
    let hw = (32u32, 24u32);
    let out = tmp.path().join("ds");
    let pre = PreprocessConfig::default();
    build(&BuildOpts {
        inputs: vec![rec.clone()],
        out: out.clone(),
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
    let f = hdf5::File::open(out.join("act/episode_0.hdf5")).unwrap();
    let (qpos, qshape) = read2(&f, "observations/qpos");
    let (force, _) = read2(&f, "observations/force");
    let rows = qshape[0];
    assert!(rows > 60, "{rows} rows");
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

    // Replay the recording as the rings would deliver it.
    let (_, streams) = host::read::load(&rec, false).unwrap();
    let input = streams.input;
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
    // Live frames are JPEG as recorded (the sim and MJPEG cameras send JPEG).
    let jpeg = |f: &FrameIn<Arc<FrameData>>| FrameIn {
        t_ns: f.t_ns,
        image: match &*f.image {
            FrameData::Jpeg(b) => Arc::<[u8]>::from(b.as_slice()),
            FrameData::Raw { .. } => panic!("the synthetic recording is JPEG"),
        },
    };
    items.extend(input.left.iter().map(|l| (l.t_ns, Item::Left(jpeg(l)))));
    items.extend(input.right.iter().map(|r| (r.t_ns, Item::Right(jpeg(r)))));
    items.sort_by_key(|(t, _)| *t);
    let mut front = Frontend::new(pre);
    let mut obs = Vec::new();
    let mut next_round = 0u64;
    for (t, item) in items {
        front.push(item);
        // A control round every 5 ms of recording time, as the runner polls.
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
    // The dataset drops the last observation (it has no next-frame action).
    assert!(obs.len() >= rows, "{} streamed vs {rows} rows", obs.len());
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
}
