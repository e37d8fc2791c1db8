//! The ATI's CAN and serial transports end to end, as separate processes: the simulator
//! (`sim run`) serves the NETCANOEM board over cannelloni UDP or the F/T controller on a
//! pseudo-terminal, a rig file with `ati.transport = "can"` / `"serial"` points at it,
//! and `daq record --rig <file> --episodes 1 --duration 2` records an episode, read back
//! with daq's recovery scanner: wrench messages at the configured rate, with the values
//! the simulator served (its noise is off, so the served wrench is its noise-free
//! ground truth, `GET /state`), and no device loss on loopback.
//!
//! The sim binary is taken from `$SIM_BIN`, or from this target directory, or built
//! here with `cargo build -p sim` (as in `drivers_sim.rs`).

use daq::recorder::recover;
use schemas::msgs::geometry_msgs::WrenchStamped;
use schemas::recording::{self as rec, SessionIndex};
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

/// One simulator and one daq at a time: they measure rates on a 2-core machine.
static SERIAL: Mutex<()> = Mutex::new(());

const DAQ: &str = env!("CARGO_BIN_EXE_forceact-daq");

fn sim_bin() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        if let Some(p) = std::env::var_os("SIM_BIN") {
            return PathBuf::from(p);
        }
        // target/<profile>/deps/ati_transports-… → target/<profile>/sim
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

struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        let p = std::env::temp_dir().join(format!(
            "fa-ati-{tag}-{}-{}",
            std::process::id(),
            schemas::clock::mono_now_ns() % 1_000_000_000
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

/// `sim run` with only the ATI (no arms, no camera), its noise and drift off, every
/// socket on an ephemeral loopback port, plus `extra` `[ati]` keys. Killed on drop.
struct Sim {
    child: Child,
    ports: serde_json::Value,
}

impl Sim {
    fn start(dir: &TempDir, extra_ati: &str) -> Sim {
        let toml = format!(
            "[ati]\nrdt_addr = \"127.0.0.1:0\"\nhttp_addr = \"127.0.0.1:0\"\n\
             force_noise_n = 0.0\ntorque_noise_nm = 0.0\ndrift_force_n = 0.0\n\
             drift_torque_nm = 0.0\n{extra_ati}\n\
             [dvrk]\nenabled = false\n[camera]\nenabled = false\n\
             [control]\naddr = \"127.0.0.1:0\"\n"
        );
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
        // It prints its bound ports as pretty JSON on stdout, then serves: reading them
        // is the wait for it to be ready.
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
        Sim { child, ports }
    }

    fn port(&self, key: &str) -> &str {
        self.ports[key]
            .as_str()
            .unwrap_or_else(|| panic!("no {key} in {}", self.ports))
    }

    /// The noise-free wrench the simulator serves (`GET /state`).
    fn served_wrench(&self) -> [f64; 6] {
        let control: SocketAddr = self.port("control").parse().unwrap();
        let (code, body) =
            daq::drivers::http::get(control, "/state", Duration::from_secs(2)).unwrap();
        assert_eq!(code, 200);
        let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
        let w = v["sensor_wrench"].as_array().expect("sensor_wrench");
        std::array::from_fn(|i| w[i].as_f64().unwrap())
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Removes the rings a failed daq left in this user's ring folder.
fn remove_rings(session: &str) {
    if let Ok(rd) = std::fs::read_dir(daq::ring::default_dir()) {
        for e in rd.flatten() {
            if e.file_name()
                .to_string_lossy()
                .starts_with(&format!("forceact.{session}."))
            {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

fn decode<'a, T: serde::Deserialize<'a>>(data: &'a [u8]) -> T {
    schemas::cdr::decode(data).expect("a CDR message")
}

/// Writes `rig` (an `[ati]` section), records one 2 s episode with it and checks the
/// recording against the simulator: `rate` within 5 %, every value within `tol` of the
/// served wrench (N, N·m), no device loss, the calibration `source` in the metadata.
fn record_and_check(
    tag: &str,
    sim: &Sim,
    dir: &TempDir,
    rig: &str,
    (rate, tol): (f64, f64),
    source: &str,
) {
    let session = format!("t{}-{tag}", std::process::id());
    let rig_path = dir.0.join(format!("{tag}.toml"));
    std::fs::write(&rig_path, format!("name = \"{tag}\"\n{rig}")).unwrap();
    let check = Command::new(DAQ)
        .args(["check", "--rig"])
        .arg(&rig_path)
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "daq check: {}",
        String::from_utf8_lossy(&check.stderr)
    );
    let printed = String::from_utf8_lossy(&check.stdout);
    assert!(
        printed.contains(&format!("transport = \"{tag}\"")),
        "{printed}"
    );
    let served = sim.served_wrench();
    let out = dir.0.join("out");
    let o = Command::new(DAQ)
        .args(["record", "--rig"])
        .arg(&rig_path)
        .args(["--episodes", "1", "--duration", "2", "--no-tui", "--out"])
        .arg(&out)
        .args(["--session", &session])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    remove_rings(&session);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "daq record failed: {stderr}");

    let sdir = out.join(&session);
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(sdir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    assert_eq!(idx.episodes.len(), 1);
    let e = &idx.episodes[0];
    let bytes = std::fs::read(sdir.join(&e.file)).unwrap();
    let scan = recover::scan(&bytes);
    assert!(!scan.truncated, "{}: {:?}", e.file, scan.stop_reason);
    let dur = (e.stop_ns - e.start_ns) as f64 / 1e9;
    let counts = scan.counts();
    let n = counts.get("/ati/wrench").copied().unwrap_or(0) as f64;
    let expect = rate * dur;
    println!("{tag}: {dur:.3} s, {n} wrench messages (expected {expect:.0}), served {served:?}");
    assert!(
        (n - expect).abs() / expect < 0.05,
        "{tag}: {n} wrench messages in {dur:.3} s, expected {expect:.0}"
    );
    let mut worst = 0f64;
    for m in scan.messages.iter().filter(|m| m.topic == "/ati/wrench") {
        let w: WrenchStamped = decode(&m.data);
        let (f, t) = (w.wrench.force, w.wrench.torque);
        let got = [f.x, f.y, f.z, t.x, t.y, t.z];
        for k in 0..6 {
            worst = worst.max((got[k] - served[k]).abs());
        }
    }
    println!("{tag}: worst deviation from the served wrench {worst:.2e}");
    assert!(
        worst <= tol,
        "{tag}: a value is {worst} off the served wrench"
    );
    let meta = scan.metadata(rec::META_EPISODE).expect("episode metadata");
    // Counted, and rare: a poll over the tunnel may miss its reply window now and then
    // on a loaded machine (seen once in CI: 1 of ~4,000), which is what the count is for.
    let lost: f64 = meta
        .get("device_lost:/ati/wrench")
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no device_lost:/ati/wrench count in {meta:?}"));
    assert!(
        lost <= 0.01 * n,
        "{tag}: {lost} samples lost of {n}: {meta:?}"
    );
    assert_eq!(e.dropped["/ati/wrench"], 0);
    let cal = scan.metadata(rec::META_CALIBRATION).expect("calibration");
    println!("{tag}: calibration {cal:?}");
    assert_eq!(cal[rec::KEY_CALIBRATION_SOURCE], source);
}

#[test]
fn can_over_cannelloni_records_an_episode() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = TempDir::new("can");
    let sim = Sim::start(&dir, "can_addr = \"127.0.0.1:0\"\ncan_base_id = 0x20\n");
    let peer = sim.port("ati_can").to_owned();
    // The calibration is read from the board over the tunnel; rounding each gauge to a
    // count costs at most ~1 mN / 0.5 mN·m through this matrix.
    let rig = format!(
        "[ati]\ntransport = \"can\"\ninterface = \"udp://{peer}\"\nlocal = \"127.0.0.1:0\"\n\
         base_id = 0x20\nrate_hz = 100.0\nreply_timeout_ms = 50\n"
    );
    record_and_check("can", &sim, &dir, &rig, (100.0, 2e-3), "board over CAN");
}

#[test]
fn serial_over_a_pty_records_an_episode() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = TempDir::new("serial");
    // The controller streams at the scenario's rate, values in counts of 1e-6 N / N·m.
    let sim = Sim::start(&dir, "serial = true\nrate_hz = 200.0\n");
    let port = sim.port("ati_serial").to_owned();
    let rig = format!(
        "[ati]\ntransport = \"serial\"\nport = \"{port}\"\nbaud = 115200\nrate_hz = 200.0\n\
         counts_per_force = 1000000.0\ncounts_per_torque = 1000000.0\n"
    );
    record_and_check("serial", &sim, &dir, &rig, (200.0, 1e-6), "rig file");
}
