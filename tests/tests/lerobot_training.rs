//! `policy train --data` on a LeRobot v3.0 dataset, through the binaries a user runs:
//! `policy` has `host convert` (its own process) turn the dataset into ACT HDF5 inside
//! `--out`, trains on that, and a `--resume` reuses the conversion.

use std::path::{Path, PathBuf};
use std::process::Command;

/// A binary of the workspace: cargo puts them all beside this crate's own.
fn bin(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_BIN_EXE_forceact-daq"))
        .parent()
        .unwrap();
    let b = dir.join(name);
    assert!(
        b.is_file(),
        "{} is not built: `cargo build -p {name}` (scripts/test builds the workspace)",
        b.display()
    );
    b
}

fn run(cmd: &mut Command) -> String {
    let o = cmd.output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{cmd:?}: {text}");
    text
}

#[test]
fn policy_trains_on_a_lerobot_v3_dataset_converted_by_host() {
    let dir = tempfile::tempdir().unwrap();
    let specs: Vec<host::synth::SynthSpec> = (0..3)
        .map(|i| host::synth::SynthSpec {
            episode: i,
            t0_ns: 1_700_000_000_000_000_000 + i as u64 * 1_000_000_000_000,
            duration_s: 2.0,
            width: 64,
            height: 64,
            textured: true,
            ..Default::default()
        })
        .collect();
    let sess = host::synth::write_session(dir.path(), "s1", &specs).unwrap();
    let ds = dir.path().join("ds");
    let built = host::build::build(&host::build::BuildOpts {
        format: host::build::Format::Lerobot,
        progress: false,
        ..host::build::BuildOpts::new(vec![sess], ds.clone())
    })
    .unwrap();
    assert_eq!(built.converted, 3, "{:#?}", built.outcomes);
    let data = ds.join("lerobot");
    assert!(!data.join("act").exists());

    let out = dir.path().join("run");
    let small = dir.path().join("small.toml");
    std::fs::write(
        &small,
        "hidden_dim = 32\ndim_feedforward = 64\nchunk_size = 10\nbackbone_width = 8\n\
         image_height = 64\nimage_width = 64\nbatch_size = 2\n",
    )
    .unwrap();
    let train = |steps: &str, resume: bool| {
        let mut c = Command::new(bin("policy"));
        c.args(["train", "--data"])
            .arg(&data)
            .arg("--out")
            .arg(&out)
            .args(["--config"])
            .arg(&small)
            .args(["--steps", steps, "--eval-every", "2", "--val-batches", "1"])
            .args(["--device", "cpu", "--threads", "1"])
            .env("FORCEACT_HOST", bin("host"))
            .env("RUST_LOG", "info");
        if resume {
            c.arg("--resume");
        }
        run(&mut c)
    };
    let text = train("2", false);
    assert!(
        text.contains("converting the LeRobot v3.0 dataset"),
        "{text}"
    );
    let act = out.join("dataset-act/act");
    let episodes = std::fs::read_dir(&act)
        .unwrap()
        .filter(|e| {
            let n = e.as_ref().unwrap().file_name();
            let n = n.to_string_lossy();
            n.starts_with("episode_") && n.ends_with(".hdf5")
        })
        .count();
    assert_eq!(episodes, 3, "episodes converted into {}", act.display());
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("train_state.json")).unwrap()).unwrap();
    assert_eq!(state["step"], 2);
    assert_eq!(Path::new(state["dataset"].as_str().unwrap()), act);
    let loss = state["history"][0]["train_loss"].as_f64().unwrap();
    assert!(loss.is_finite(), "{state}");

    // The conversion is kept: a resumed run trains on it without converting again.
    let text = train("4", true);
    assert!(text.contains("already converted"), "{text}");
    assert!(!text.contains("converting the LeRobot"), "{text}");
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("train_state.json")).unwrap()).unwrap();
    assert_eq!(state["step"], 4);
}
