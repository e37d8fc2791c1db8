//! Closed loop against the simulator: `daq record --sim` runs as its own process (the
//! simulator inside it, real drivers), `policy run`'s runner attaches to its rings with a
//! tiny ACT, and its commands reach the emulated arm through daq's dVRK socket: the arm
//! moves, and the episode's MCAP holds the commands.
//!
//! The model is an untrained tiny ACT whose action statistics place its output 10 mm of
//! insertion beyond the arm's start (σ = 1e-3, so the random network barely matters):
//! this test is about the loop, not about learning.

use daq::ring::{Reader, Start};
use policy::act::Act;
use policy::config::ActConfig;
use policy::model::NativePolicy;
use policy::runner::{default_config, run};
use policy::stats::{MeanStd, NormStats};
use schemas::JointSample;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};
use tch::{nn, Device};

const DAQ: &str = env!("CARGO_BIN_EXE_forceact-daq");

fn ring(session: &str, stream: &str) -> PathBuf {
    Path::new("/dev/shm").join(format!("forceact.{session}.{stream}"))
}

fn wait_reader(session: &str, stream: &str) -> Reader<JointSample> {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        if let Ok(r) = Reader::<JointSample>::open(ring(session, stream), Start::Oldest) {
            if r.latest().is_some() {
                return r;
            }
        }
        assert!(Instant::now() < deadline, "daq never published {stream}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn model(start: [f64; 7], start2: [f64; 7]) -> NativePolicy {
    tch::manual_seed(5);
    let cfg = ActConfig {
        image_height: 48,
        image_width: 64,
        chunk_size: 5,
        hidden_dim: 32,
        dim_feedforward: 64,
        backbone_width: 8,
        ..ActConfig::tiny()
    };
    let vs = nn::VarStore::new(Device::Cpu);
    let act = Act::new(&vs.root(), &cfg).unwrap();
    let mut goal = [start, start2].concat();
    goal[2] += 0.01; // PSM1 insertion +10 mm
    let ms = |m: &[f64]| MeanStd {
        mean: m.iter().map(|v| *v as f32).collect(),
        std: vec![1e-3; m.len()],
    };
    NativePolicy {
        act,
        stats: NormStats {
            qpos: ms(&[start, start2].concat()),
            action: ms(&goal),
            force: ms(&[0.0; 6]),
        },
        vs,
    }
}

#[test]
fn runner_commands_move_the_simulated_arm_and_are_recorded() {
    let out = tempfile::tempdir().unwrap();
    let session = format!("loop{}", std::process::id());
    let daq = Command::new(DAQ)
        .args([
            "record",
            "--sim",
            "--no-expert",
            "--episodes",
            "1",
            "--duration",
            "20",
            "--pause",
            "0",
        ])
        .args(["--session", &session, "--out", out.path().to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();

    let measured = wait_reader(&session, "psm1.measured");
    let sp1 = wait_reader(&session, "psm1.setpoint")
        .latest()
        .unwrap()
        .position;
    let sp2 = wait_reader(&session, "psm2.setpoint")
        .latest()
        .unwrap()
        .position;
    let before = measured.latest().unwrap().position;

    let p = model(sp1, sp2);
    let mut cfg = default_config(&session, Path::new("/dev/shm"), (64, 48));
    cfg.max_steps = 30;
    // A debug build renders and decodes the simulator's JPEGs slowly; the watchdogs are
    // the safety tests' subject, not this one's.
    cfg.safety.stale_camera_ms = 2_000.0;
    cfg.safety.stale_joints_ms = 2_000.0;
    cfg.safety.stale_force_ms = 2_000.0;
    cfg.safety.stale_target_ms = 5_000.0;
    cfg.safety.force_limit_n = 50.0;
    cfg.deadline_grace = u32::MAX;
    cfg.warmup_timeout = Duration::from_secs(30);
    let stop = AtomicBool::new(false);
    let summary = run(&p, 5, &cfg, &stop).expect("runner");
    assert!(summary.held.is_none(), "held: {:?}", summary.held);
    assert!(
        summary.observations >= 30 && summary.commands > 0,
        "{summary:?}"
    );

    // The emulated PSM1 followed: insertion moved towards +10 mm.
    let deadline = Instant::now() + Duration::from_secs(5);
    let moved = loop {
        let now = measured.latest().unwrap().position;
        let d = now[2] - before[2];
        if d > 0.005 || Instant::now() > deadline {
            break d;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(moved > 0.005, "PSM1 insertion moved {:.4} m", moved);

    let o = daq.wait_with_output().unwrap();
    assert!(
        o.status.success(),
        "daq: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    // daq recorded what it forwarded.
    let file = out
        .path()
        .join(&session)
        .join(schemas::recording::episode_file_name(&session, 0));
    let bytes = std::fs::read(&file).unwrap();
    let servo = mcap::MessageStream::new(&bytes)
        .unwrap()
        .filter_map(|m| m.ok())
        .filter(|m| m.channel.topic == "/psm1/servo_jp")
        .count();
    assert!(servo > 0, "no /psm1/servo_jp in {}", file.display());
    eprintln!(
        "closed loop: {summary:?}; PSM1 insertion +{:.1} mm; {servo} commands recorded",
        moved * 1e3
    );
}
