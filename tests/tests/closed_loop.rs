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

/// One simulated rig at a time: each renders and encodes stereo 640×480 at 30 Hz (slow
/// in a debug build), and two at once on a 2-core machine starve both cameras.
static ONE_RIG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn ring(session: &str, stream: &str) -> PathBuf {
    daq::ring::default_dir().join(format!("forceact.{session}.{stream}"))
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
            action_frame: policy::stats::ActionFrame::Absolute,
            convention: Default::default(),
        },
        vs,
    }
}

/// `daq record --sim --no-expert <extra>` for `session` into `out`, quiet.
fn spawn_daq(session: &str, out: &Path, extra: &[&str]) -> std::process::Child {
    Command::new(DAQ)
        .args(["record", "--sim", "--no-expert"])
        .args(extra)
        .args(["--session", session, "--out", out.to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Both arms' setpoints once daq publishes them.
fn start_pose(session: &str) -> ([f64; 7], [f64; 7]) {
    let sp = |s| wait_reader(session, s).latest().unwrap().position;
    (sp("psm1.setpoint"), sp("psm2.setpoint"))
}

/// The runner's config for these tests. A debug build renders and decodes the
/// simulator's JPEGs slowly; the watchdogs are the safety tests' subject, not these.
fn loop_config(session: &str) -> policy::runner::RunConfig {
    let mut cfg = default_config(session, &daq::ring::default_dir(), (64, 48));
    cfg.safety.stale_camera_ms = 2_000.0;
    cfg.safety.stale_joints_ms = 2_000.0;
    cfg.safety.stale_force_ms = 2_000.0;
    cfg.safety.stale_target_ms = 5_000.0;
    cfg.safety.force_limit_n = 50.0;
    cfg.deadline_grace = u32::MAX;
    cfg.warmup_timeout = Duration::from_secs(30);
    cfg
}

#[test]
fn runner_commands_move_the_simulated_arm_and_are_recorded() {
    let _rig = ONE_RIG.lock().unwrap_or_else(|e| e.into_inner());
    let out = tempfile::tempdir().unwrap();
    let session = format!("loop{}", std::process::id());
    let daq = spawn_daq(
        &session,
        out.path(),
        &["--episodes", "1", "--duration", "20", "--pause", "0"],
    );
    let measured = wait_reader(&session, "psm1.measured");
    let (sp1, sp2) = start_pose(&session);
    let before = measured.latest().unwrap().position;

    let p = model(sp1, sp2);
    let mut cfg = loop_config(&session);
    cfg.max_steps = 30;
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

/// `policy rollout`'s loop: episodes started and stopped through daq's control socket,
/// each reset by the simulator on the chosen material and judged at the stop, with the
/// F/T tared at every start (the board's 1.47 N weight must not read as tool force).
#[test]
fn rollouts_are_daq_episodes_judged_by_the_simulator() {
    rollouts_judged("roll", "streamer", 2);
}

/// The same over ROS 2: the simulated dVRK serves dvrk_ros2's CRTK topics, daq's ROS 2
/// transport fills the rings the runner reads and publishes its servo_jp.
#[test]
fn a_rollout_over_ros2_is_a_judged_daq_episode() {
    rollouts_judged("rollros", "ros2", 1);
}

fn rollouts_judged(tag: &str, arms: &str, n: u32) {
    let _rig = ONE_RIG.lock().unwrap_or_else(|e| e.into_inner());
    let out = tempfile::tempdir().unwrap();
    let session = format!("{tag}{}", std::process::id());
    let daq = spawn_daq(
        &session,
        out.path(),
        &[
            "--sim-material",
            "unseen",
            "--tissue",
            "unseen",
            "--no-tui",
            "--seed",
            "40",
            "--sim-arms",
            arms,
        ],
    );
    let (sp1, sp2) = start_pose(&session);
    let p = model(sp1, sp2);
    let cfg = loop_config(&session);
    let dir = out.path().join(&session);
    let opts = policy::rollout::RolloutOptions {
        session_dir: dir.clone(),
        rollouts: n,
        seconds: 1.0,
    };
    let stop = AtomicBool::new(false);
    let mut seen = Vec::new();
    let results =
        policy::rollout::rollouts(&p, 5, &cfg, &opts, &stop, |r| seen.push(r.rollout)).unwrap();
    assert_eq!(seen, (0..n).collect::<Vec<_>>());
    let ctl = policy::rollout::DaqControl::connect(&dir, Duration::from_secs(5)).unwrap();
    assert!(ctl.send("quit").unwrap().starts_with("ok"));
    let o = daq.wait_with_output().unwrap();
    assert!(
        o.status.success(),
        "daq: {}",
        String::from_utf8_lossy(&o.stderr)
    );

    let idx: schemas::recording::SessionIndex =
        serde_json::from_slice(&std::fs::read(dir.join("session.json")).unwrap()).unwrap();
    assert_eq!(idx.episodes.len(), n as usize);
    assert_eq!(idx.tissue, "unseen");
    for (r, e) in results.iter().zip(&idx.episodes) {
        assert_eq!(r.episode, Some(e.episode));
        // The judge labelled it (an untrained model lifts nothing: a failure).
        assert_eq!(e.label, schemas::recording::Label::Failure, "{r:?}");
        assert_eq!(r.label, "failure");
        assert!(r.daq.contains("judge: success=false"), "{}", r.daq);
        assert!(r.runner.observations > 0 && r.runner.commands > 0, "{r:?}");
        // Commands recorded, and the tared wrench is near zero away from the tissue.
        let bytes = std::fs::read(dir.join(&e.file)).unwrap();
        let mut forces = Vec::new();
        let mut servo = 0;
        for m in mcap::MessageStream::new(&bytes)
            .unwrap()
            .filter_map(|m| m.ok())
        {
            match m.channel.topic.as_str() {
                "/psm1/servo_jp" => servo += 1,
                "/ati/wrench" => {
                    let w: schemas::msgs::geometry_msgs::WrenchStamped =
                        schemas::cdr::decode(&m.data).unwrap();
                    let f = w.wrench.force;
                    forces.push((f.x * f.x + f.y * f.y + f.z * f.z).sqrt());
                }
                _ => {}
            }
        }
        assert!(servo > 0, "no commands recorded in {}", e.file);
        // Skip the first 0.2 s: the tare averages the first samples after the start.
        let tail = &forces[forces.len().min(200)..];
        let mean = tail.iter().sum::<f64>() / tail.len().max(1) as f64;
        assert!(
            !tail.is_empty() && mean < 0.3,
            "mean |F| {mean:.3} N in {}",
            e.file
        );
    }
}
