//! The daq drivers against the simulator running as a separate process (`sim run`),
//! every socket on an ephemeral loopback port.
//!
//! The sim binary is taken from `$SIM_BIN`, or from this target directory
//! (`cargo test --workspace` builds it), or built here with `cargo build -p sim`.

use daq::drivers::ati::rdt::{AtiConfig, AtiRdt, CalibrationSource, StreamMode};
use daq::drivers::dvrk::{PsmCommands, PsmConfig, PsmDriver, PsmRings};
use daq::drivers::http;
use daq::ring::{Producer, Reader, ShmAccess, Start};
use schemas::clock::mono_now_ns;
use schemas::{Arm, CommandKind, CommandSample, JointKind, JointSample, WrenchSample};
use std::io::{BufRead, BufReader};
use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

/// One simulator at a time: the tests measure rates on a 2-core machine.
static SERIAL: Mutex<()> = Mutex::new(());

const S: u64 = 1_000_000_000;

fn sim_bin() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        if let Some(p) = std::env::var_os("SIM_BIN") {
            return PathBuf::from(p);
        }
        // target/<profile>/deps/drivers_sim-… → target/<profile>/sim
        let exe = std::env::current_exe().unwrap();
        let profile_dir = exe.parent().unwrap().parent().unwrap().to_path_buf();
        let bin = profile_dir.join("sim");
        if !bin.exists() {
            let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
            let target = profile_dir.parent().unwrap();
            let mut cmd = Command::new(cargo);
            cmd.args(["build", "-p", "sim", "--bin", "sim"])
                .env("CARGO_TARGET_DIR", target);
            if profile_dir.file_name().unwrap() == "release" {
                cmd.arg("--release");
            }
            let st = cmd.status().expect("running cargo build -p sim");
            assert!(
                st.success(),
                "cargo build -p sim failed; build it by hand or set SIM_BIN"
            );
        }
        bin
    })
    .clone()
}

struct Sim {
    child: Child,
    ports: serde_json::Value,
    _dir: TempDir,
}

impl Sim {
    /// Starts `sim run` with a scenario: ATI, control on ephemeral ports, no camera,
    /// one streamer per PSM sending to `psm_dest` (if given), plus `extra` TOML.
    fn start(psm_dest: Option<[SocketAddr; 2]>, extra: &str) -> Sim {
        let dir = TempDir::new("sim");
        let mut toml = String::from(
            "[ati]\nrdt_addr = \"127.0.0.1:0\"\nhttp_addr = \"127.0.0.1:0\"\nrate_hz = 800.0\n\
             [camera]\nenabled = false\n[control]\naddr = \"127.0.0.1:0\"\n",
        );
        match psm_dest {
            Some([a, b]) => {
                toml.push_str("[dvrk]\n");
                for (i, d) in [a, b].iter().enumerate() {
                    toml.push_str(&format!(
                        "[[dvrk.streamers]]\nname = \"streamerPSM{n}\"\narm = \"PSM{n}\"\n\
                         fault_key = \"psm{n}\"\ndest = \"{d}\"\nbind = \"127.0.0.1:0\"\n",
                        n = i + 1
                    ));
                }
            }
            None => toml.push_str("[dvrk]\nenabled = false\n"),
        }
        toml.push_str(extra);
        let path = dir.0.join("scenario.toml");
        std::fs::write(&path, toml).unwrap();
        let mut child = Command::new(sim_bin())
            .args(["run", "--scenario"])
            .arg(&path)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawning the simulator");
        // It prints its bound ports as pretty JSON on stdout, then serves.
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let mut text = String::new();
        let ports = loop {
            let mut line = String::new();
            let n = out.read_line(&mut line).unwrap();
            assert!(n > 0, "the simulator exited before printing its ports");
            text.push_str(&line);
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) {
                break v;
            }
        };
        Sim {
            child,
            ports,
            _dir: dir,
        }
    }

    fn addr(&self, key: &str) -> SocketAddr {
        self.ports[key].as_str().unwrap().parse().unwrap()
    }

    /// `GET /stats` of the control endpoint.
    fn stats(&self) -> serde_json::Value {
        let (code, body) =
            http::get(self.addr("control"), "/stats", Duration::from_secs(2)).unwrap();
        assert_eq!(code, 200);
        serde_json::from_slice(&body).unwrap()
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        use std::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        let p = std::env::temp_dir().join(format!(
            "forceact-drivers-{tag}-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn ati_config(sim: &Sim) -> AtiConfig {
    let mut c = AtiConfig::new(sim.addr("ati_rdt"));
    c.local = "127.0.0.1:0".parse().unwrap();
    c.http = Some(sim.addr("ati_http"));
    c
}

/// Reads samples until `until` says stop or `deadline_s` passes (then panics).
fn collect<T: schemas::Sample>(
    r: &mut Reader<T>,
    deadline_s: u64,
    mut until: impl FnMut(&[T]) -> bool,
) -> Vec<T> {
    let deadline = mono_now_ns() + deadline_s * S;
    let mut v = Vec::new();
    loop {
        while let Some(x) = r.try_next() {
            assert_eq!(x.lost_before, 0, "the test reader fell behind the ring");
            v.push(x.sample);
        }
        if until(&v) {
            return v;
        }
        assert!(
            mono_now_ns() < deadline,
            "deadline passed with {} samples",
            v.len()
        );
        std::thread::sleep(Duration::from_millis(2)); // poll interval of the ring
    }
}

/// Gaps in `rdt_sequence` of what reached the ring (a stream numbers from 1).
fn gaps(s: &[WrenchSample]) -> u64 {
    let mut prev = 0u32;
    let mut g = 0u64;
    for w in s {
        assert!(
            w.rdt_sequence > prev,
            "rdt_sequence not increasing in the ring"
        );
        g += (w.rdt_sequence - prev - 1) as u64;
        prev = w.rdt_sequence;
    }
    g
}

#[test]
fn ati_rate_calibration_bias_and_stop() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let sim = Sim::start(None, "");
    let ring = Producer::<WrenchSample>::heap(1 << 14).unwrap();
    let mut r = ring.handle().reader(Start::Oldest);
    let drv = AtiRdt::start(ati_config(&sim), ring).unwrap();
    let cal = drv.calibration().clone();
    assert_eq!(cal.source, CalibrationSource::Sensor);
    assert_eq!((cal.counts_per_force, cal.counts_per_torque), (1e6, 1e6));
    assert_eq!(
        (cal.force_unit.as_str(), cal.torque_unit.as_str()),
        ("N", "Nm")
    );

    // Count over 4 s of arrival time, after a 0.5 s settling window.
    let v = collect(&mut r, 10, |v| {
        v.last()
            .is_some_and(|l| l.t_mono_ns > v[0].t_mono_ns + 4_600_000_000)
    });
    let t0 = v[0].t_mono_ns + S / 2;
    let n = v
        .iter()
        .filter(|w| w.t_mono_ns >= t0 && w.t_mono_ns < t0 + 4 * S)
        .count();
    let expect = 800.0 * 4.0;
    let err = (n as f64 - expect).abs() / expect;
    println!(
        "ATI: {n} wrenches in 4 s at 800 Hz (expected {expect}), error {:.3}%",
        err * 100.0
    );
    assert!(err < 0.005, "{n} wrenches in 4 s");
    let s = drv.stats().snapshot();
    println!("ATI stats: {s:?}");
    assert_eq!(
        (s.lost, s.malformed, s.foreign, s.out_of_order),
        (0, 0, 0, 0)
    );
    assert_eq!(gaps(&v), 0);
    // ft_sequence steps at 7000/800 per record on average.
    let step = (v.last().unwrap().ft_sequence - v[0].ft_sequence) as f64 / (v.len() - 1) as f64;
    assert!((step - 8.75).abs() < 0.1, "ft_sequence step {step}");
    let mean_fz = v.iter().map(|w| w.force[2]).sum::<f64>() / v.len() as f64;

    // Bias: the next 100 records are averaged and subtracted from then on.
    drv.request_bias();
    let v = collect(&mut r, 5, |_| drv.stats().snapshot().biases == 1);
    let later = collect(&mut r, 5, |v| v.len() >= 400);
    let mean = |k: usize| later.iter().map(|w| w.force[k]).sum::<f64>() / later.len() as f64;
    let bias = drv.stats().snapshot().bias;
    println!(
        "ATI bias: Fz before {mean_fz:.4} N, bias {bias:.4?}, Fz after {:.4} N ({} samples read while biasing)",
        mean(2),
        v.len()
    );
    for k in 0..3 {
        assert!(
            mean(k).abs() < 0.02,
            "mean force {k} after bias: {}",
            mean(k)
        );
    }

    // Stop: the sim gets a stop request and its record counter stops growing.
    let req_before = sim.stats()["ati_requests"].as_u64().unwrap();
    let fin = drv.stop().unwrap();
    let deadline = mono_now_ns() + 2 * S;
    while sim.stats()["ati_requests"].as_u64().unwrap() <= req_before {
        assert!(
            mono_now_ns() < deadline,
            "the simulator never saw the stop request"
        );
    }
    let a = sim.stats()["ati_records"].as_u64().unwrap();
    std::thread::sleep(Duration::from_millis(100)); // an absence needs a window
    let b = sim.stats()["ati_records"].as_u64().unwrap();
    assert_eq!(a, b, "the simulator still streams after stop");
    println!("ATI final stats: {fin:?}; sim sent {b} records");
}

#[test]
fn ati_loss_is_counted_exactly() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let sim = Sim::start(None, "[faults.ati]\nloss = 0.05\nseed = 11\n");
    let ring = Producer::<WrenchSample>::heap(1 << 14).unwrap();
    let mut r = ring.handle().reader(Start::Oldest);
    let drv = AtiRdt::start(ati_config(&sim), ring).unwrap();
    let v = collect(&mut r, 10, |v| v.len() >= 3000);
    let fin = drv.stop().unwrap();
    let rest: Vec<_> = std::iter::from_fn(|| r.try_next().map(|x| x.sample)).collect();
    let all: Vec<_> = v.into_iter().chain(rest).collect();
    let g = gaps(&all);
    let sent = sim.stats()["ati_records"].as_u64().unwrap();
    let frac = fin.lost as f64 / (fin.lost + fin.records) as f64;
    println!(
        "ATI 5% loss: received {}, lost counter {}, gaps in the ring {g}, loss {:.2}%, sim sent {sent} \
         (received + lost = {}, the rest is the tail after the last received record)",
        fin.records,
        fin.lost,
        frac * 100.0,
        fin.records + fin.lost
    );
    assert_eq!(fin.records, all.len() as u64);
    assert_eq!(fin.lost, g, "lost counter = gaps in rdt_sequence");
    assert!((0.035..0.065).contains(&frac), "loss fraction {frac}");
    assert!(sent >= fin.records + fin.lost && sent - (fin.records + fin.lost) < 50);
    assert_eq!((fin.duplicates, fin.out_of_order, fin.malformed), (0, 0, 0));
}

#[test]
fn ati_garbage_flood_and_foreign_sender() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // The sim sends a random 1..63-byte datagram before every real one.
    let sim = Sim::start(None, "[faults.ati]\ngarbage = 1.0\nseed = 5\n");
    let ring = Producer::<WrenchSample>::heap(1 << 14).unwrap();
    let mut r = ring.handle().reader(Start::Oldest);
    let drv = AtiRdt::start(ati_config(&sim), ring).unwrap();
    let local = drv.local_addr();

    // Our own flood from the sensor's IP but another port: 20 000 datagrams of 0..1499
    // random bytes. The sensor's port is pinned, so they are foreign, never parsed (the
    // simulator's garbage, from the sensor's port, goes through the parser).
    let flood = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut x: u64 = 0x2545_f491_4f6c_dd1d;
    let mut buf = [0u8; 1500];
    for i in 0..20_000usize {
        let n = (i * 7919) % 1500;
        for b in &mut buf[..n] {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            *b = x as u8;
        }
        let _ = flood.send_to(&buf[..n], local);
    }
    // A foreign sender (127.0.0.2) sends well-formed records; none may get in.
    let foreign = UdpSocket::bind("127.0.0.2:0").unwrap();
    for i in 0..100u32 {
        let mut rec = [0u8; 36];
        rec[0..4].copy_from_slice(&(i + 2).to_be_bytes());
        rec[12..16].copy_from_slice(&777_777_777i32.to_be_bytes());
        foreign.send_to(&rec, local).unwrap();
    }
    let deadline = mono_now_ns() + 5 * S;
    while drv.stats().snapshot().foreign < 100 {
        assert!(mono_now_ns() < deadline, "foreign datagrams not all seen");
        std::thread::sleep(Duration::from_millis(2));
    }
    // Data keeps flowing after the flood.
    let before = drv.stats().snapshot().records;
    let v = collect(&mut r, 10, |_| {
        drv.stats().snapshot().records >= before + 800
    });
    assert!(drv.is_running());
    let s = drv.stop().unwrap();
    println!("ATI garbage flood: {s:?}");
    // The 100 from 127.0.0.2 and what of the flood the socket buffer held.
    assert!((100..=20_100).contains(&s.foreign), "foreign {}", s.foreign);
    assert!(
        v.iter().all(|w| w.force[0] != 777.777777),
        "a foreign record got in"
    );
    assert!(s.malformed > 500, "malformed {}", s.malformed);
    // Random 36-byte garbage is judged by its sequence number, never counted as loss.
    assert_eq!(s.lost, 0);
    let _ = sim.stats();
}

#[test]
fn ati_buffered_mode_unpacks_every_record() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let sim = Sim::start(None, "");
    let ring = Producer::<WrenchSample>::heap(1 << 14).unwrap();
    let mut r = ring.handle().reader(Start::Oldest);
    let mut cfg = ati_config(&sim);
    cfg.mode = StreamMode::Buffered;
    let drv = AtiRdt::start(cfg, ring).unwrap();
    let v = collect(&mut r, 10, |v| v.len() >= 1600);
    let s = drv.stop().unwrap();
    let max_index = v.iter().map(|w| w.index_in_datagram).max().unwrap();
    println!(
        "ATI buffered: {} records in {} datagrams, index_in_datagram up to {max_index}",
        s.records, s.datagrams
    );
    assert_eq!(max_index, 9, "comrdtbsiz = 10 records per datagram");
    assert_eq!(s.records, 10 * s.datagrams);
    assert_eq!((gaps(&v), s.lost, s.malformed), (0, 0, 0));
    // Every record of a datagram carries that datagram's arrival stamp.
    for c in v.chunks(10) {
        assert!(c.iter().all(|w| w.t_mono_ns == c[0].t_mono_ns));
    }
}

#[test]
fn ati_restarts_after_a_stall() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let sim = Sim::start(
        None,
        "[faults.ati]\nstall_ms = 1500\nstall_at_s = 0.5\nseed = 1\n",
    );
    let ring = Producer::<WrenchSample>::heap(1 << 14).unwrap();
    let mut r = ring.handle().reader(Start::Oldest);
    let mut cfg = ati_config(&sim);
    cfg.stall_timeout = Duration::from_millis(300);
    let drv = AtiRdt::start(cfg, ring).unwrap();
    let v = collect(&mut r, 10, |v| {
        v.windows(2)
            .position(|w| w[1].t_mono_ns - w[0].t_mono_ns > S)
            .is_some_and(|i| v.len() > i + 400)
    });
    let s = drv.stop().unwrap();
    let i = v
        .windows(2)
        .position(|w| w[1].t_mono_ns - w[0].t_mono_ns > S)
        .unwrap();
    println!(
        "ATI stall: silence of {} ms, restarts {}, starts {}, after it rdt_sequence {} (stream restarted)",
        (v[i + 1].t_mono_ns - v[i].t_mono_ns) / 1_000_000,
        s.restarts,
        s.starts,
        v[i + 1].rdt_sequence
    );
    assert!(s.restarts >= 1);
    assert!(v[i + 1].rdt_sequence < 10, "a new stream numbers from 1");
}

#[test]
fn dvrk_joints_at_100_hz_and_commands_move_the_arms() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = TempDir::new("cmd");
    // The runner's command ring, in shared memory as another process would make it.
    let mut runner =
        Producer::<CommandSample>::create(dir.0.join("commands"), 256, ShmAccess::default())
            .unwrap();
    let mut drivers = Vec::new();
    let mut measured = Vec::new();
    let mut sent = Vec::new();
    for arm in [Arm::Psm1, Arm::Psm2] {
        let rings = PsmRings {
            measured: Producer::heap(1024).unwrap(),
            setpoint: Producer::heap(1024).unwrap(),
            state: Producer::heap(1024).unwrap(),
        };
        measured.push((
            rings.measured.handle().reader(Start::Oldest),
            rings.setpoint.handle().reader(Start::Oldest),
            rings.state.handle().reader(Start::Oldest),
        ));
        let sent_ring = Producer::<CommandSample>::heap(256).unwrap();
        sent.push(sent_ring.handle().reader(Start::Oldest));
        let cmds = PsmCommands {
            input: Reader::open(dir.0.join("commands"), Start::Next).unwrap(),
            sent: sent_ring,
        };
        let cfg = PsmConfig::new(
            arm,
            "127.0.0.1:0".parse().unwrap(),
            "127.0.0.1".parse().unwrap(),
        );
        drivers.push(PsmDriver::start(cfg, rings, Some(cmds)).unwrap());
    }
    let sim = Sim::start(Some([drivers[0].local_addr(), drivers[1].local_addr()]), "");

    // 100 Hz on both arms, counted over 3 s of arrival time after 0.3 s.
    for (k, (m, sp, st)) in measured.iter_mut().enumerate() {
        let v = collect(m, 10, |v| {
            v.last()
                .is_some_and(|l| l.t_mono_ns > v[0].t_mono_ns + 3_400_000_000)
        });
        let t0 = v[0].t_mono_ns + 300_000_000;
        let n = v
            .iter()
            .filter(|j| j.t_mono_ns >= t0 && j.t_mono_ns < t0 + 3 * S)
            .count();
        let s = drivers[k].stats().snapshot();
        let nsp = std::iter::from_fn(|| sp.try_next()).count();
        let nst = std::iter::from_fn(|| st.try_next()).count();
        println!(
            "PSM{}: {n} measured_js in 3 s (expected 300); setpoint {nsp}, state {nst}; clock offset {} ns; stats {s:?}",
            k + 1,
            s.clock_offset_ns
        );
        assert!(
            (297..=303).contains(&n),
            "PSM{} {n} joint samples in 3 s",
            k + 1
        );
        let last = v.last().unwrap();
        assert_eq!((last.kind(), last.valid), (Some(JointKind::Measured), 1));
        assert!(last.position.iter().all(|p| p.is_finite()));
        assert_eq!(
            (
                s.malformed,
                s.unknown,
                s.wrong_shape,
                s.foreign,
                s.jaw_mismatch
            ),
            (0, 0, 0, 0, 0)
        );
        // The dVRK Timestamp maps onto the monotonic clock: at most a few ms before arrival.
        let mapped = drivers[k]
            .stats()
            .device_to_mono_ns(last.device_time_s)
            .unwrap();
        assert!(mapped <= last.t_mono_ns && last.t_mono_ns - mapped < 20_000_000);
        assert!(nsp > 300 && nst > 300);
    }

    // Commands: servo_jp for PSM1 and move_jp for PSM2, through one ring.
    let now = |r: &mut Reader<JointSample>| {
        while r.try_next().is_some() {}
        r.latest().unwrap()
    };
    let p1 = now(&mut measured[0].0).position;
    let p2 = now(&mut measured[1].0).position;
    let mut g1 = p1;
    g1[0] += 0.05;
    g1[6] = 0.3;
    let mut g2 = p2;
    g2[3] += 0.2;
    let cmd1 = CommandSample {
        t_mono_ns: mono_now_ns(),
        seq: 1,
        position: g1,
        arm: Arm::Psm1 as u32,
        kind: CommandKind::ServoJp as u32,
        ..Default::default()
    };
    let cmd2 = CommandSample {
        seq: 2,
        position: g2,
        arm: Arm::Psm2 as u32,
        kind: CommandKind::MoveJp as u32,
        ..cmd1
    };
    let t_cmd = mono_now_ns();
    runner.push(&cmd1);
    runner.push(&cmd2);
    for (k, goal, joint) in [(0usize, g1, 0usize), (1, g2, 3)] {
        let v = collect(&mut measured[k].0, 5, |v| {
            v.last()
                .is_some_and(|j| (j.position[joint] - goal[joint]).abs() < 1e-3)
        });
        let last = v.last().unwrap();
        println!(
            "PSM{}: joint {joint} reached {:.4} (goal {:.4}, from {:.4}) {} ms after the command",
            k + 1,
            last.position[joint],
            goal[joint],
            [p1, p2][k][joint],
            (last.t_mono_ns - t_cmd) / 1_000_000
        );
        let rec = sent[k].try_next().unwrap().sample;
        assert_eq!(
            rec,
            [cmd1, cmd2][k],
            "the sent ring records the command unchanged"
        );
        let s = drivers[k].stats().snapshot();
        assert_eq!(
            (s.commands_read, s.commands_sent, s.commands_other_arm),
            (2, 1, 1)
        );
    }
    // jaw/servo_jp went with servo_jp.
    collect(&mut measured[0].0, 5, |v| {
        v.last().is_some_and(|j| (j.position[6] - 0.3).abs() < 1e-3)
    });
    let st = sim.stats();
    println!("sim stats: {st}");
    assert_eq!(
        st["dvrk_commands"].as_u64().unwrap(),
        4,
        "servo_jp + jaw/servo_jp + move_jp + jaw/move_jp"
    );
    assert_eq!(st["dvrk_malformed"].as_u64().unwrap(), 0);
    // One sequence for both arms: PSM1's 1 then 3 is no gap (2 was PSM2's); a real hole
    // in the ring's numbering (5 after 3) is one, for each arm's driver.
    for (seq, arm) in [(3, Arm::Psm1), (5, Arm::Psm2)] {
        runner.push(&CommandSample {
            seq,
            arm: arm as u32,
            t_mono_ns: mono_now_ns(),
            ..if arm == Arm::Psm1 { cmd1 } else { cmd2 }
        });
    }
    let deadline = Instant::now() + Duration::from_secs(5);
    for d in &drivers {
        while d.stats().snapshot().commands_read < 4 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(2));
        }
        let s = d.stats().snapshot();
        assert_eq!((s.commands_read, s.command_seq_gaps), (4, 1), "{s:?}");
    }
    for d in drivers {
        d.stop().unwrap();
    }
}

/// A rig file's `latency_ms` through `Rig::start`, the way `daq record --rig` starts the
/// drivers: PSM1's ring stamps are its arrival stamps less 25 ms, PSM2's (no offset) are
/// not. Both streamers stamp their telemetry with one simulator clock, so the arrival
/// stamp minus that device time is the same for both arms but for the offset.
#[test]
fn a_rig_files_latency_moves_the_arms_ring_stamps_by_exactly_that() {
    use daq::config::RigConfig;
    use daq::rig::Rig;
    use schemas::latency::Source;
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = TempDir::new("latency");
    let rig_path = dir.0.join("latency.toml");
    // A rig file names each arm's port (it refuses two arms on port 0): two free ones.
    let free: Vec<u16> = (0..2)
        .map(|_| UdpSocket::bind("127.0.0.1:0").unwrap())
        .collect::<Vec<_>>()
        .iter()
        .map(|s| s.local_addr().unwrap().port())
        .collect();
    let psm = |n: u32, extra: &str| {
        format!(
            "[[psm]]\narm = \"PSM{n}\"\nlocal = \"127.0.0.1:{}\"\nstreamer_ip = \"127.0.0.1\"\n{extra}",
            free[n as usize - 1]
        )
    };
    std::fs::write(
        &rig_path,
        format!(
            "name = \"latency\"\n{}{}[commands]\nenabled = false\n",
            psm(1, "latency_ms = 25.0\n"),
            psm(2, "")
        ),
    )
    .unwrap();
    let (cfg, _) = RigConfig::load(&rig_path).unwrap();
    let session = format!("latency-{}", std::process::id());
    let rig = Rig::start(&cfg, &rig_path, &session).unwrap();
    assert_eq!(rig.latency.get(Source::Psm1), 25_000_000);
    assert_eq!(rig.latency.get(Source::Psm2), 0);
    let local = |i: usize| rig.arms[i].local.expect("a streamer arm");
    let _sim = Sim::start(Some([local(0), local(1)]), "");
    let mut offsets = Vec::new();
    for a in &rig.arms {
        let mut r = a.measured.reader(Start::Next);
        let v = collect(&mut r, 10, |v| v.len() >= 200);
        let mut d: Vec<i64> = v
            .iter()
            .map(|j| j.t_mono_ns as i64 - (j.device_time_s * 1e9).round() as i64)
            .collect();
        d.sort_unstable();
        offsets.push(d[d.len() / 2]);
    }
    let moved = offsets[1] - offsets[0];
    println!(
        "PSM2 - PSM1 median (ring stamp - device time): {:.3} ms",
        moved as f64 / 1e6
    );
    assert!(
        (moved - 25_000_000).abs() < 2_000_000,
        "PSM1's stamps moved {moved} ns against PSM2's, not 25 ms"
    );
}
