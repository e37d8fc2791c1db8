//! `daq record --sim`'s randomisation ranges through the command line: a fixed pose
//! reaches the simulator (its `GET /state` reports exactly that pose), the episode's
//! `forceact.world` metadata and the rig text say which ranges and seed it has, and
//! invalid ranges are refused before anything starts.

use schemas::recording as rec;
use schemas::sim_api::Ranges;
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const DAQ: &str = env!("CARGO_BIN_EXE_forceact-daq");

struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Kills the child when dropped: a failed assertion must not leave a daq running.
struct Reap(Child);

impl Drop for Reap {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn daq(args: &[&str]) -> Command {
    let mut c = Command::new(DAQ);
    c.args(args)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

fn ask(sock: &Path, line: &str) -> String {
    let mut s = UnixStream::connect(sock).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    writeln!(s, "{line}").unwrap();
    let mut r = String::new();
    BufReader::new(s).read_line(&mut r).unwrap();
    r.trim().to_owned()
}

fn get(addr: &str, path: &str) -> serde_json::Value {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut r = String::new();
    s.read_to_string(&mut r).unwrap();
    serde_json::from_str(r.split_once("\r\n\r\n").unwrap().1).unwrap()
}

#[test]
fn a_fixed_pose_reaches_the_simulator_and_the_metadata() {
    let out = TempDir(std::env::temp_dir().join(format!("fa-ranges-{}", std::process::id())));
    std::fs::create_dir_all(&out.0).unwrap();
    let session = format!("t{}-ranges", std::process::id());
    let mut child = Reap(
        daq(&[
            "record",
            "--sim",
            "--no-expert",
            "--no-camera",
            "--seed",
            "21",
            "--sim-ranges",
            "fixed",
            "--sim-x-mm",
            "4",
            "--sim-y-mm",
            "-2.5,-2.5",
            "--sim-yaw-deg=10",
            "--out",
            out.0.to_str().unwrap(),
            "--session",
            &session,
        ])
        .spawn()
        .unwrap(),
    );
    let dir = out.0.join(&session);
    let sock = dir.join("control.sock");
    let end = Instant::now() + Duration::from_secs(30);
    while !sock.exists() {
        assert!(Instant::now() < end, "daq never served {}", sock.display());
        std::thread::sleep(Duration::from_millis(50));
    }
    let rings: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("rings.json")).unwrap()).unwrap();
    let control = rings["sim_control"].as_str().unwrap().to_owned();
    assert!(ask(&sock, "start").starts_with("ok started episode 0"));
    let state = get(&control, "/state");
    let pose = &state["pose"];
    let near = |v: &serde_json::Value, want: f64| (v.as_f64().unwrap() - want).abs() < 1e-12;
    assert!(near(&pose["x"], 0.004), "{pose}");
    assert!(near(&pose["y"], -0.0025), "{pose}");
    assert!(near(&pose["yaw"], 10f64.to_radians()), "{pose}");
    assert!(near(&pose["height"], 0.0), "{pose}");
    assert_eq!(state["episode"]["seed"], 21);
    std::thread::sleep(Duration::from_millis(500));
    assert!(ask(&sock, "stop").starts_with("ok stopped episode 0"));
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(ask(&sock, "quit"), "ok quitting");
    let end = Instant::now() + Duration::from_secs(20);
    while child.0.try_wait().unwrap().is_none() {
        assert!(Instant::now() < end, "daq did not quit");
        std::thread::sleep(Duration::from_millis(50));
    }

    // The episode says which world it was recorded in.
    let file = dir.join(rec::episode_file_name(&session, 0));
    let (scan, _) = schemas::read::load_with(&file, false, schemas::read::Images::Skip).unwrap();
    let world = &scan.metadata[rec::META_WORLD];
    assert_eq!(world[rec::KEY_SEED], "21");
    assert_eq!(world[rec::KEY_MATERIAL], "seen");
    let ranges: Ranges = serde_json::from_str(&world[rec::KEY_RANGES]).unwrap();
    assert_eq!(
        ranges,
        Ranges {
            x_mm: [4.0, 4.0],
            y_mm: [-2.5, -2.5],
            yaw_deg: [10.0, 10.0],
            height_mm: [0.0, 0.0],
        }
    );
    let rig = &scan.metadata[rec::META_RIG][rec::KEY_RIG_TOML];
    assert!(
        rig.contains("tissue pose ranges: x [4.0, 4.0] mm, y [-2.5, -2.5] mm"),
        "{rig}"
    );
}

#[test]
fn invalid_ranges_are_refused_with_the_option_named() {
    for (args, want) in [
        (
            &["--sim-x-mm", "3,-3"][..],
            "--sim-x-mm \"3,-3\": MIN 3 is above MAX -3",
        ),
        (&["--sim-yaw-deg", "NaN,1"][..], "--sim-yaw-deg \"NaN,1\""),
        (&["--sim-height-mm", "a,b"][..], "is not a number"),
        (&["--sim-ranges", "huge"][..], "invalid value 'huge'"),
    ] {
        let mut a = vec!["record", "--sim", "--no-camera", "--session", "never"];
        a.extend_from_slice(args);
        let o = daq(&a).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} accepted");
        assert!(err.contains(want), "{args:?}: {err}");
    }
    // The ranges go with the simulated rig only.
    let o = daq(&["record", "--rig", "x.toml", "--sim-ranges", "small"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--sim"));
    // The help names every preset.
    let o = daq(&["record", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&o.stdout);
    for w in [
        "--sim-ranges",
        "paper",
        "small",
        "height",
        "fixed",
        "--sim-x-mm",
    ] {
        assert!(help.contains(w), "{w} not in --help");
    }
}
