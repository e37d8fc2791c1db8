//! A local process that knows daq's UDP ports cannot feed it forged sensor data, draw
//! the arm's commands to itself, or keep an arm's telemetry: the ATI and PSM drivers
//! pin their device's port, count everything else as `foreign`, and the PSM driver wins
//! its streamer back after a stray datagram diverted it. Against the simulator,
//! in-process, on loopback.
#![cfg(feature = "sim")]

use daq::drivers::ati::rdt::{AtiConfig, AtiRdt};
use daq::drivers::dvrk::{PsmCommands, PsmConfig, PsmDriver, PsmRings};
use daq::ring::{Producer, Reader, ShmAccess, Start};
use schemas::clock::mono_now_ns;
use schemas::{Arm, CommandKind, CommandSample, JointSample, WrenchSample};
use std::net::UdpSocket;
use std::sync::atomic::Ordering;
use std::sync::Mutex;
use std::time::Duration;

/// One simulator at a time on a 2-core machine.
static SERIAL: Mutex<()> = Mutex::new(());
const S: u64 = 1_000_000_000;

fn wait_until(what: &str, secs: u64, mut ok: impl FnMut() -> bool) {
    let end = mono_now_ns() + secs * S;
    while !ok() {
        assert!(mono_now_ns() < end, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn forged_rdt_records_from_another_local_port_never_reach_the_ring() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let mut sc = sim::config::Scenario::ephemeral();
    sc.dvrk.enabled = false;
    sc.camera.enabled = false;
    let sim = sim::rig::Sim::start(sc).unwrap();
    let ports = sim.ports().clone();
    let mut cfg = AtiConfig::new(ports.ati_rdt.unwrap());
    cfg.local = "127.0.0.1:0".parse().unwrap();
    cfg.http = ports.ati_http;
    let ring = Producer::<WrenchSample>::heap(1 << 14).unwrap();
    let mut r = ring.handle().reader(Start::Oldest);
    let drv = AtiRdt::start(cfg, ring).unwrap();
    let local = drv.local_addr();
    wait_until("the stream", 5, || drv.stats().snapshot().records > 100);

    // The forger: same IP as the sensor, its own port, well-formed records numbered
    // just ahead of the real stream (Fz = +51.5 N), faster than the sensor.
    let forger = UdpSocket::bind("127.0.0.1:0").unwrap();
    let seq0 = drv.stats().snapshot().records as u32 + 10;
    for i in 0..2_000u32 {
        let mut rec = [0u8; 36];
        rec[0..4].copy_from_slice(&(seq0 + i).to_be_bytes());
        rec[20..24].copy_from_slice(&51_500_000i32.to_be_bytes());
        forger.send_to(&rec, local).unwrap();
    }
    wait_until("the forged datagrams to be counted", 5, || {
        drv.stats().snapshot().foreign >= 2_000
    });
    let before = drv.stats().snapshot().records;
    wait_until("real data after the forgery", 5, || {
        drv.stats().snapshot().records > before + 400
    });
    let s = drv.stop().unwrap();
    let mut got = Vec::new();
    while let Some(x) = r.try_next() {
        got.push(x.sample);
    }
    assert!(got.len() > 500, "{} samples", got.len());
    let max_fz = got.iter().map(|w| w.force[2]).fold(f64::MIN, f64::max);
    assert!(max_fz < 20.0, "a forged record got in: Fz {max_fz} N");
    assert_eq!(s.foreign, 2_000, "{s:?}");
    assert_eq!(s.lost, 0, "{s:?}");
}

#[test]
fn telemetry_and_commands_stay_with_the_streamer_and_a_diverted_stream_is_won_back() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = std::env::temp_dir().join(format!("fa-pin-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ring_path = dir.join("commands");
    let mut runner =
        Producer::<CommandSample>::create(&ring_path, 256, ShmAccess::default()).unwrap();
    let rings = PsmRings {
        measured: Producer::heap(4096).unwrap(),
        setpoint: Producer::heap(4096).unwrap(),
        state: Producer::heap(1024).unwrap(),
    };
    let mut measured: Reader<JointSample> = rings.measured.handle().reader(Start::Oldest);
    let cmds = PsmCommands {
        input: Reader::open(&ring_path, Start::Next).unwrap(),
        sent: Producer::heap(256).unwrap(),
    };
    let cfg = PsmConfig::new(
        Arm::Psm1,
        "127.0.0.1:0".parse().unwrap(),
        "127.0.0.1".parse().unwrap(),
    );
    let drv = PsmDriver::start(cfg, rings, Some(cmds)).unwrap();
    let local = drv.local_addr();
    let mut sc = sim::config::Scenario::ephemeral();
    sc.camera.enabled = false;
    sc.dvrk.streamers.truncate(1);
    sc.dvrk.streamers[0].dest = local.to_string();
    sc.dvrk.streamers[0].bind = "127.0.0.1:0".into();
    let sim = sim::rig::Sim::start(sc).unwrap();
    let streamer = sim.ports().streamers[0].local;
    let stats = drv.stats().clone();
    wait_until("telemetry", 5, || stats.snapshot().measured > 50);
    assert_eq!(stats.snapshot().streamer_port, streamer.port() as u32);

    // 1. Forged telemetry from another local port: counted, dropped, no re-targeting.
    let forger = UdpSocket::bind("127.0.0.1:0").unwrap();
    forger
        .set_read_timeout(Some(Duration::from_millis(300)))
        .unwrap();
    let fake = br#"{"measured_js":{"Name":["a","b","c","d","e","f"],"Position":[9,9,9,9,9,9],"Velocity":[0,0,0,0,0,0],"Effort":[0,0,0,0,0,0],"Timestamp":1.0,"Valid":true}}"#;
    for _ in 0..200 {
        forger.send_to(fake, local).unwrap();
    }
    wait_until("the forged datagrams to be counted", 5, || {
        stats.snapshot().foreign >= 200
    });
    assert_eq!(stats.snapshot().streamer_port, streamer.port() as u32);
    // A command now goes to the streamer, not to the forger.
    let before = sim.shared().stats.dvrk_commands.load(Ordering::Relaxed);
    let mut latest = None;
    while let Some(x) = measured.try_next() {
        latest = Some(x.sample);
    }
    let goal = latest.expect("a joint sample").position;
    assert!(goal.iter().all(|p| p.abs() < 5.0), "a forged sample got in");
    runner.push(&CommandSample {
        t_mono_ns: mono_now_ns(),
        seq: 1,
        position: goal,
        arm: Arm::Psm1 as u32,
        kind: CommandKind::ServoJp as u32,
        ..Default::default()
    });
    wait_until("the command at the streamer", 5, || {
        sim.shared().stats.dvrk_commands.load(Ordering::Relaxed) > before
    });
    let mut buf = [0u8; 2048];
    match forger.recv_from(&mut buf) {
        Ok((n, _)) => panic!(
            "the forger received {:?}",
            String::from_utf8_lossy(&buf[..n])
        ),
        Err(e) => assert!(
            matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ),
            "{e}"
        ),
    }

    // 2. One stray datagram to the streamer diverts its telemetry to the stray sender
    // (§1.3); the driver notices the silence and wins the stream back with `{}`.
    let thief = UdpSocket::bind("127.0.0.1:0").unwrap();
    thief.send_to(b"{}", streamer).unwrap();
    let m0 = stats.snapshot().measured;
    wait_until("the stream won back", 5, || {
        let s = stats.snapshot();
        s.reclaims >= 1 && s.measured > m0 + 100
    });

    // 3. A streamer that stopped answering is not sent `{}` every 0.2 s: the interval
    // doubles after each unanswered one (0.2, 0.4, 0.8, 1.6 s: 4 in 3 s, not 15).
    let faults = |stopped: bool| sim::faults::FaultConfig {
        stopped,
        ..Default::default()
    };
    assert!(sim.shared().faults.set("psm1", faults(true)));
    let r0 = stats.snapshot().reclaims;
    std::thread::sleep(Duration::from_millis(3100));
    let sent = stats.snapshot().reclaims - r0;
    println!("{sent} reclaims in 3.1 s of silence");
    assert!((3..=6).contains(&sent), "{sent} reclaims in 3.1 s");
    assert!(sim.shared().faults.set("psm1", faults(false)));
    let m1 = stats.snapshot().measured;
    wait_until("telemetry again", 10, || {
        stats.snapshot().measured > m1 + 100
    });
    drop(drv);
    drop(sim);
    let _ = std::fs::remove_dir_all(&dir);
}
