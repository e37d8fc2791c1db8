//! The runner against a fake daq (rings in /dev/shm written by this test at the real
//! rates): commands flow, and the safety gate holds on a force spike within one control
//! period, on a camera that stops, and on a non-finite output; out-of-limit actions are
//! clamped.

use daq::ring::{FrameProducer, Producer, Reader, ShmAccess, Start};
use policy::act::Act;
use policy::config::ActConfig;
use policy::model::NativePolicy;
use policy::runner::{default_config, run, RunSummary};
use policy::stats::{MeanStd, NormStats};
use schemas::clock::mono_now_ns;
use schemas::{CommandKind, CommandSample, FrameMeta, JointKind, JointSample, WrenchSample};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tch::{nn, Device};

const HOME: [f64; 7] = [0.0, 0.0, 0.12, 0.0, 0.0, 0.0, 0.3];

fn ring(dir: &Path, session: &str, stream: &str) -> PathBuf {
    dir.join(format!("forceact.{session}.{stream}"))
}

/// What the fake rig should do.
#[derive(Default)]
struct Faults {
    /// Newtons added to fz from now on (0 = none).
    spike_n: AtomicU64,
    /// Stamp of the first spiked sample.
    spike_at_ns: AtomicU64,
    camera_stopped: AtomicBool,
}

fn fake_daq(
    dir: PathBuf,
    session: String,
    faults: Arc<Faults>,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<()> {
    let mk = |s: &str| ring(&dir, &session, s);
    let mut wrench =
        Producer::<WrenchSample>::create(mk("wrench"), 4096, ShmAccess::default()).unwrap();
    let mut joints: Vec<Producer<JointSample>> = [
        "psm1.measured",
        "psm2.measured",
        "psm1.setpoint",
        "psm2.setpoint",
    ]
    .iter()
    .map(|s| Producer::create(mk(s), 1024, ShmAccess::default()).unwrap())
    .collect();
    let mut left =
        FrameProducer::<FrameMeta>::create(mk("camera.left"), 8, 1 << 16, ShmAccess::default())
            .unwrap();
    let mut right =
        FrameProducer::<FrameMeta>::create(mk("camera.right"), 8, 1 << 16, ShmAccess::default())
            .unwrap();
    let jpeg = host::synth::jpeg(32, 24, [90, 40, 40]);
    std::thread::spawn(move || {
        let t0 = mono_now_ns();
        let (mut k_ft, mut k_j, mut k_cam) = (0u64, 0u64, 0u64);
        while !stop.load(Ordering::Relaxed) {
            let now = mono_now_ns();
            while t0 + k_ft * 1_250_000 <= now {
                let spike = f64::from_bits(faults.spike_n.load(Ordering::Acquire));
                let t = mono_now_ns();
                if spike > 0.0 && faults.spike_at_ns.load(Ordering::Relaxed) == 0 {
                    faults.spike_at_ns.store(t, Ordering::Release);
                }
                wrench.push(&WrenchSample {
                    t_mono_ns: t,
                    force: [0.05, 0.0, 0.2 + spike],
                    ..Default::default()
                });
                wrench.beat(t);
                k_ft += 1;
            }
            while t0 + k_j * 10_000_000 <= now {
                for (i, p) in joints.iter_mut().enumerate() {
                    p.push(&JointSample {
                        t_mono_ns: mono_now_ns(),
                        position: HOME,
                        kind: if i < 2 {
                            JointKind::Measured
                        } else {
                            JointKind::Setpoint
                        } as u32,
                        valid: 1,
                        ..Default::default()
                    });
                }
                k_j += 1;
            }
            while t0 + k_cam * 33_333_333 <= now {
                if !faults.camera_stopped.load(Ordering::Relaxed) {
                    for (eye, p) in [&mut left, &mut right].into_iter().enumerate() {
                        let meta = FrameMeta {
                            t_mono_ns: mono_now_ns(),
                            seq: k_cam,
                            width: 32,
                            height: 24,
                            eye: eye as u32,
                            encoding: 1,
                            ..Default::default()
                        };
                        p.push(&meta, &jpeg).unwrap();
                    }
                }
                k_cam += 1;
            }
            std::thread::sleep(Duration::from_micros(300));
        }
    })
}

fn policy(action_mean_insertion: f64, poison: bool) -> NativePolicy {
    tch::manual_seed(3);
    let cfg = ActConfig {
        image_height: 32,
        image_width: 32,
        chunk_size: 5,
        hidden_dim: 32,
        dim_feedforward: 64,
        backbone_width: 8,
        ..ActConfig::tiny()
    };
    let vs = nn::VarStore::new(Device::Cpu);
    let act = Act::new(&vs.root(), &cfg).unwrap();
    if poison {
        tch::no_grad(|| {
            let mut vars = vs.variables();
            let _ = vars.get_mut("action_head.bias").unwrap().fill_(f64::NAN);
        });
    }
    let mut mean = [HOME, HOME].concat();
    mean[2] = action_mean_insertion;
    let ms = |m: Vec<f64>| MeanStd {
        mean: m.iter().map(|v| *v as f32).collect(),
        std: vec![1e-3; m.len()],
    };
    NativePolicy {
        act,
        stats: NormStats {
            qpos: ms([HOME, HOME].concat()),
            action: ms(mean),
            force: ms(vec![0.0; 6]),
            action_frame: policy::stats::ActionFrame::Absolute,
            convention: Default::default(),
            arms: Default::default(),
        },
        vs,
    }
}

struct Case {
    summary: RunSummary,
    commands: Vec<CommandSample>,
    spike_at_ns: u64,
}

/// Runs the runner against the fake daq; `during` injects faults once commands flow.
fn run_case(name: &str, p: NativePolicy, during: impl FnOnce(&Faults) + Send) -> Case {
    let dir = std::env::temp_dir().join(format!("forceact-runner-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let session = format!("t{}", mono_now_ns());
    let faults = Arc::new(Faults::default());
    let stop_daq = Arc::new(AtomicBool::new(false));
    let daq = fake_daq(
        dir.clone(),
        session.clone(),
        faults.clone(),
        stop_daq.clone(),
    );
    let mut cfg = default_config(&session, &dir, (32, 32));
    cfg.max_steps = 150; // 5 s at 30 Hz, unless a hold ends it first
                         // Only the fault under test may hold: a loaded 2-core machine delays threads by tens
                         // of milliseconds, which the production thresholds would (rightly) treat as stale.
    cfg.safety.stale_camera_ms = 150.0;
    cfg.safety.stale_joints_ms = 2_000.0;
    cfg.safety.stale_force_ms = 2_000.0;
    cfg.safety.stale_target_ms = 2_000.0;
    cfg.deadline_grace = u32::MAX;
    let stop = AtomicBool::new(false);
    let finished = AtomicBool::new(false);
    // Tensors are not Sync: the runner runs on this thread, the observer beside it.
    let (summary, commands) = std::thread::scope(|s| {
        let observer = s.spawn(|| {
            let mut commands = Vec::new();
            let path = ring(&dir, &session, "commands");
            let deadline = std::time::Instant::now() + Duration::from_secs(20);
            let mut reader = loop {
                if let Ok(r) = Reader::<CommandSample>::open(&path, Start::Oldest) {
                    break r;
                }
                if finished.load(Ordering::Acquire) || std::time::Instant::now() > deadline {
                    return commands;
                }
                std::thread::sleep(Duration::from_millis(2));
            };
            let mut injected = Some(during);
            loop {
                let done = finished.load(Ordering::Acquire);
                while let Some(c) = reader.try_next() {
                    commands.push(c.sample);
                }
                if done {
                    return commands;
                }
                if commands.len() >= 20 {
                    if let Some(f) = injected.take() {
                        f(&faults);
                    }
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        });
        let summary = run(&p, 5, &cfg, &stop);
        finished.store(true, Ordering::Release);
        (summary.unwrap(), observer.join().unwrap())
    });
    stop_daq.store(true, Ordering::Relaxed);
    daq.join().unwrap();
    Case {
        summary,
        commands,
        spike_at_ns: faults.spike_at_ns.load(Ordering::Acquire),
    }
}

fn is_hold(c: &CommandSample) -> bool {
    c.kind() == Some(CommandKind::Hold)
}

#[test]
fn a_force_spike_holds_within_one_control_period() {
    let case = run_case("spike", policy(0.12, false), |f| {
        f.spike_n.store(9.0f64.to_bits(), Ordering::Release);
    });
    assert!(
        case.summary.held.as_deref().unwrap_or("").contains("force"),
        "{:?}",
        case.summary
    );
    let first_hold = case
        .commands
        .iter()
        .find(|c| is_hold(c))
        .expect("a hold was sent");
    let period_ns = 10_000_000;
    let delay = first_hold.t_mono_ns.saturating_sub(case.spike_at_ns);
    assert!(case.spike_at_ns > 0);
    // One control period, plus scheduling slack on a shared 2-core machine.
    assert!(
        delay <= period_ns + 5_000_000,
        "hold {:.1} ms after the spike",
        delay as f64 / 1e6
    );
    // After the hold nothing moves the arms.
    let after: Vec<_> = case.commands.iter().skip_while(|c| !is_hold(c)).collect();
    assert!(after.iter().all(|c| is_hold(c)), "servo_jp after the hold");
    // And before it, commands did flow for both arms.
    assert!(
        case.commands
            .iter()
            .filter(|c| c.kind() == Some(CommandKind::ServoJp))
            .count()
            >= 20
    );
}

#[test]
fn a_camera_that_stops_leads_to_hold() {
    let case = run_case("camera", policy(0.12, false), |f| {
        f.camera_stopped.store(true, Ordering::Relaxed)
    });
    let why = case.summary.held.clone().unwrap_or_default();
    assert!(
        why.contains("camera") || why.contains("policy output"),
        "{why}"
    );
    assert!(case.commands.iter().any(is_hold));
}

#[test]
fn a_non_finite_output_holds() {
    let case = run_case("nan", policy(0.12, true), |_| {});
    assert!(
        case.summary
            .held
            .as_deref()
            .unwrap_or("")
            .contains("not finite"),
        "{:?}",
        case.summary
    );
    assert!(
        case.commands.iter().all(is_hold),
        "a NaN policy must never move the arm"
    );
}

#[test]
fn out_of_limit_actions_are_clamped() {
    // The policy asks for 0.5 m of insertion; the Classic PSM allows 0.24.
    let case = run_case("clamp", policy(0.5, false), |_| {});
    assert!(case.summary.clamped > 0);
    let servo: Vec<_> = case
        .commands
        .iter()
        .filter(|c| c.kind() == Some(CommandKind::ServoJp))
        .collect();
    assert!(!servo.is_empty());
    for c in &servo {
        assert!(c.position[2] <= 0.24 + 1e-12, "insertion {}", c.position[2]);
        assert!(c.position.iter().all(|v| v.is_finite()));
    }
    // Rate-limited: consecutive commands of one arm step at most 0.5 mm in insertion.
    let psm1: Vec<_> = servo.iter().filter(|c| c.arm == 1).collect();
    for w in psm1.windows(2) {
        assert!((w[1].position[2] - w[0].position[2]).abs() <= 0.0005 + 1e-12);
    }
    assert!(
        psm1.last().unwrap().position[2] > HOME[2],
        "the arm was moved towards the goal"
    );
}
