//! Train/serve parity on a real recording: `daq record --sim` records an episode (the
//! simulator's bytes through the real drivers, camera included), `host build` turns it
//! into an ACT dataset, and the episode is replayed through `policy run`'s streaming
//! front end in stamp order with the runner's hold-back: every observation equals the
//! dataset's row for that frame (joints and wrench within 1e-6, images byte for byte).

use host::build::{build, BuildOpts, Format};
use schemas::preprocess::PreprocessConfig;
use std::process::{Command, Stdio};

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
    let built = build(&BuildOpts {
        format: Format::Act,
        preprocess: pre,
        resize: Some(hw),
        task: "retract".into(),
        progress: false,
        ..BuildOpts::new(vec![rec.clone()], ds.clone())
    })
    .unwrap();
    // A refused recording (on a loaded machine: a device lost too much) says why.
    assert_eq!(
        built.converted, 1,
        "the recording was not converted: {:?}",
        built.outcomes
    );
    let rep = policy::parity::check(&rec, &ds.join("act/episode_0.hdf5"), pre, hw).unwrap();
    assert!(rep.rows >= 10, "{rep:?}");
    assert!(rep.holds(1e-6), "{rep:?}");
    eprintln!("parity: {rep:?}");
}
