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
use schemas::preprocess::Arms;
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
    model_of(Arms::Both, [true, false], start, start2)
}

/// [`model`] for a dataset of `arms` (state and action 7 wide for one arm): arm k's goal
/// is 10 mm deeper in insertion where `lift[k]`, else where it starts.
fn model_of(arms: Arms, lift: [bool; 2], start: [f64; 7], start2: [f64; 7]) -> NativePolicy {
    tch::manual_seed(5);
    let cfg = ActConfig {
        image_height: 48,
        image_width: 64,
        chunk_size: 5,
        hidden_dim: 32,
        dim_feedforward: 64,
        backbone_width: 8,
        state_dim: arms.dim() as i64,
        ..ActConfig::tiny()
    };
    let vs = nn::VarStore::new(Device::Cpu);
    let act = Act::new(&vs.root(), &cfg).unwrap();
    let both = [start, start2].concat();
    let mut goal = both.clone();
    for k in 0..2 {
        if lift[k] {
            goal[7 * k + 2] += 0.01; // insertion +10 mm
        }
    }
    let ms = |m: &[f64]| MeanStd {
        mean: m[arms.columns()].iter().map(|v| *v as f32).collect(),
        std: vec![1e-3; arms.dim()],
    };
    NativePolicy {
        act,
        stats: NormStats {
            qpos: ms(&both),
            action: ms(&goal),
            force: MeanStd {
                mean: vec![0.0; 6],
                std: vec![1e-3; 6],
            },
            action_frame: policy::stats::ActionFrame::Absolute,
            convention: Default::default(),
            arms,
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
    commands_move_the_driven_arms(Arms::Both, [true, false]);
}

/// A policy trained on one arm's state and action (`host build --arms psm2`) moves that
/// arm, and daq records no command at all, not even a hold, for the other.
#[test]
fn a_one_arm_policy_commands_only_its_arm() {
    commands_move_the_driven_arms(Arms::Psm2, [false, true]);
}

/// The runner with [`model_of`]`(arms, lift)`: the lifted arms move, the others stay.
fn commands_move_the_driven_arms(arms: Arms, lift: [bool; 2]) {
    let _rig = ONE_RIG.lock().unwrap_or_else(|e| e.into_inner());
    let out = tempfile::tempdir().unwrap();
    let session = format!("loop{}{}", arms.as_str(), std::process::id());
    let daq = spawn_daq(
        &session,
        out.path(),
        &["--episodes", "1", "--duration", "20", "--pause", "0"],
    );
    let measured = [
        wait_reader(&session, "psm1.measured"),
        wait_reader(&session, "psm2.measured"),
    ];
    let (sp1, sp2) = start_pose(&session);
    let before = measured.each_ref().map(|m| m.latest().unwrap().position);

    let p = model_of(arms, lift, sp1, sp2);
    let mut cfg = loop_config(&session);
    cfg.max_steps = 30;
    let stop = AtomicBool::new(false);
    let summary = run(&p, 5, &cfg, &stop).expect("runner");
    assert!(summary.held.is_none(), "held: {:?}", summary.held);
    assert!(
        summary.observations >= 30 && summary.commands > 0,
        "{summary:?}"
    );

    // The lifted emulated arms followed: insertion moved towards +10 mm; the others
    // stayed.
    let insertion = |k: usize| measured[k].latest().unwrap().position[2] - before[k][2];
    let deadline = Instant::now() + Duration::from_secs(5);
    let lifted: Vec<usize> = (0..2).filter(|&k| lift[k]).collect();
    while lifted.iter().any(|&k| insertion(k) <= 0.005) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    for (k, lifted) in lift.into_iter().enumerate() {
        let d = insertion(k);
        if lifted {
            assert!(d > 0.005, "PSM{} insertion moved {d:.4} m", k + 1);
        } else {
            assert!(d.abs() < 1e-3, "PSM{} moved {d:.4} m", k + 1);
        }
    }

    let o = daq.wait_with_output().unwrap();
    assert!(
        o.status.success(),
        "daq: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    // daq recorded what it forwarded, and only to the driven arms.
    let file = out
        .path()
        .join(&session)
        .join(schemas::recording::episode_file_name(&session, 0));
    let bytes = std::fs::read(&file).unwrap();
    let count = |topic: &str| {
        mcap::MessageStream::new(&bytes)
            .unwrap()
            .filter_map(|m| m.ok())
            .filter(|m| m.channel.topic == topic)
            .count()
    };
    let servo = [count("/psm1/servo_jp"), count("/psm2/servo_jp")];
    for (k, sent) in servo.into_iter().enumerate() {
        if arms.has(k) {
            assert!(sent > 0, "no /psm{}/servo_jp in {}", k + 1, file.display());
        } else {
            assert_eq!(sent, 0, "/psm{}/servo_jp was sent", k + 1);
        }
    }
    eprintln!(
        "closed loop ({}): {summary:?}; insertion PSM1 +{:.1} mm, PSM2 +{:.1} mm; commands \
         recorded {servo:?}",
        arms.as_str(),
        insertion(0) * 1e3,
        insertion(1) * 1e3
    );
}

/// `policy rollout`'s loop: episodes started and stopped through daq's control socket,
/// each reset by the simulator on the chosen material and judged at the stop, with the
/// F/T tared at every start (the board's 1.47 N weight must not read as tool force).
#[test]
fn rollouts_are_daq_episodes_judged_by_the_simulator() {
    rollouts_judged("roll", "streamer", 2, tiny);
}

/// The same over ROS 2: the simulated dVRK serves dvrk_ros2's CRTK topics, daq's ROS 2
/// transport fills the rings the runner reads and publishes its servo_jp.
#[test]
fn a_rollout_over_ros2_is_a_judged_daq_episode() {
    rollouts_judged("rollros", "ros2", 1, tiny);
}

/// The policy of a rollout test, its chunk and its image size (width, height).
type Served = (NativePolicy, usize, (u32, u32));

/// The untrained tiny ACT of [`model`], placed at the arms' start.
fn tiny(sp1: [f64; 7], sp2: [f64; 7]) -> Served {
    (model(sp1, sp2), 5, (64, 48))
}

/// A policy trained by LeRobot serves a judged rollout through the loader `policy run
/// --checkpoint` and `policy rollout --checkpoint` use, given the `lerobot-train` output
/// folder: LeRobot's own ACT (PyPI `lerobot`, `.venv-lerobot`), 2 CPU steps on a LeRobot
/// v3.0 dataset that `host build` made from a `daq record --sim` episode (64x64 video).
/// Its parity with LeRobot's `select_action` is policy/tests/lerobot_checkpoint.rs's.
#[test]
fn a_lerobot_trained_act_serves_a_judged_rollout() {
    let py = repo().join(".venv-lerobot/bin/python");
    if !py.exists() {
        eprintln!(
            "SKIPPED: {} is absent (scripts/setup makes it with lerobot from PyPI)",
            py.display()
        );
        return;
    }
    let work = tempfile::tempdir().unwrap();
    let demo = format!("lrdemo{}", std::process::id());
    // The whole preparation holds the rig lock: LeRobot's training (two torch threads)
    // beside another test's debug-build rig starves it as the model load below did.
    let rig = ONE_RIG.lock().unwrap_or_else(|e| e.into_inner());
    {
        let daq = Command::new(DAQ)
            .args([
                "record",
                "--sim",
                "--no-tui",
                "--episodes",
                "1",
                "--duration",
                "3",
            ])
            .args(["--pause", "0", "--session", &demo, "--out"])
            .arg(work.path())
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        assert!(
            daq.status.success(),
            "daq: {}",
            String::from_utf8_lossy(&daq.stderr)
        );
    }
    let ds = work.path().join("ds");
    let built = host::build::build(&host::build::BuildOpts {
        format: host::build::Format::Lerobot,
        resize: Some((64, 64)),
        progress: false,
        ..host::build::BuildOpts::new(vec![work.path().join(&demo)], ds.clone())
    })
    .unwrap();
    assert_eq!(built.converted, 1, "{:#?}", built.outcomes);
    let train = work.path().join("lerobot-train");
    let o = Command::new(&py)
        .arg(repo().join("tests/python/lerobot_act_trains.py"))
        .arg(ds.join("lerobot"))
        .arg(&train)
        .arg("2")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && text.contains("lerobot_act_trains: ok"),
        "{text}"
    );
    // Loaded before the rig starts: reading and building 50 M parameters beside a
    // starting debug-build daq starved its simulated F/T web server past the driver's
    // 4 s calibration timeout on this 2-core machine.
    // One libtorch thread, as `policy rollout` runs (--threads 1): a second one fights
    // the debug-build rig for the two cores (a 40 ms query took 4 s with two).
    tch::set_num_threads(1);
    let started = Instant::now();
    let (dir, l) = policy::model::load_checkpoint(&train, false, Device::Cpu).unwrap();
    eprintln!(
        "LeRobot checkpoint loaded in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    assert_eq!(dir, train.join("pretrained_model"));
    assert!(l.config.use_force);
    let served = (
        NativePolicy {
            act: l.act,
            stats: l.stats,
            vs: l.vs,
        },
        l.config.chunk_size as usize,
        (l.config.image_width as u32, l.config.image_height as u32),
    );
    drop(rig);
    rollouts_judged("rolllr", "streamer", 1, move |_, _| served);
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn rollouts_judged(
    tag: &str,
    arms: &str,
    n: u32,
    serve: impl FnOnce([f64; 7], [f64; 7]) -> Served,
) {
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
    let (p, chunk, hw) = serve(sp1, sp2);
    let mut cfg = loop_config(&session);
    cfg.image_hw = hw;
    let dir = out.path().join(&session);
    let opts = policy::rollout::RolloutOptions {
        session_dir: dir.clone(),
        rollouts: n,
        seconds: 1.0,
    };
    let stop = AtomicBool::new(false);
    let mut seen = Vec::new();
    let results =
        match policy::rollout::rollouts(&p, chunk, &cfg, &opts, &stop, |r| seen.push(r.rollout)) {
            Ok(r) => r,
            Err(e) => {
                let mut daq = daq;
                let _ = daq.kill();
                let o = daq.wait_with_output().unwrap();
                panic!(
                    "rollouts: {e:#}\ndaq: {}",
                    String::from_utf8_lossy(&o.stderr)
                );
            }
        };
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
        eprintln!("{tag}: {r:?}");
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
        assert!(servo > 0, "no commands recorded in {}: {r:?}", e.file);
        // Skip the first 0.2 s: the tare averages the first samples after the start.
        let tail = &forces[forces.len().min(200)..];
        assert!(!tail.is_empty(), "no F/T after the tare in {}", e.file);
        let outcome = r.outcome.as_ref().expect("the simulator judged it");
        match outcome.first_contact_s {
            // Never touched the tissue: the tared wrench stays near zero.
            None => {
                let mean = tail.iter().sum::<f64>() / tail.len() as f64;
                assert!(mean < 0.3, "mean |F| {mean:.3} N in {}", e.file);
            }
            // A policy that reached the tissue (LeRobot's, trained on a demonstration)
            // pressed on it: the F/T saw it as the judge did.
            Some(_) => {
                let max = tail.iter().copied().fold(0.0, f64::max);
                assert!(
                    (max - outcome.max_force_n).abs() < 0.5 && max > 0.1,
                    "max |F| {max:.3} N recorded, {:.3} N judged",
                    outcome.max_force_n
                );
            }
        }
    }
}
