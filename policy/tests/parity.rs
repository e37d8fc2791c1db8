//! Train/serve parity on a synthetic recording whose right frames are sometimes late
//! (stereo pairing exercised): `host build` rows equal the runner's streamed
//! observations (joints and wrench within 1e-6, images byte for byte).

use host::build::{build, BuildOpts, Format};
use host::synth::{write_episode, SynthSpec};
use schemas::preprocess::PreprocessConfig;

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
        format: Format::Act,
        preprocess: pre,
        resize: Some(hw),
        task: "retract".into(),
        progress: false,
        ..BuildOpts::new(vec![rec.clone()], out.clone())
    })
    .unwrap();
    let rep = policy::parity::check(&rec, &out.join("act/episode_0.hdf5"), pre, hw).unwrap();
    assert!(rep.rows > 60, "{rep:?}");
    assert!(rep.holds(1e-6), "{rep:?}");
}
