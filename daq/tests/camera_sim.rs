//! The MJPEG-over-HTTP driver against the simulator's stereo camera, the simulator
//! running as a separate process.
//!
//! How the simulator is started: `sim` is a dev-dependency of `daq` (its library), and
//! this test binary re-executes itself as a child process with `FORCEACT_SIM_CHILD=1`,
//! running only the `sim_child` test, which starts `sim::Sim` with a scenario that puts
//! every socket on an ephemeral loopback port, prints the bound ports on one line and
//! serves until its stdin closes (so it also dies with the parent). That needs no sim
//! binary in any particular target directory and no nested cargo build.

use daq::drivers::camera::mjpeg_http::{self, MjpegHttpConfig};
use daq::drivers::camera::pairing::{PairEvent, StereoPairer};
use daq::ring::{FrameProducer, FrameReader, Start};
use schemas::{Eye, FrameEncoding, FrameMeta};
use std::io::{BufRead, BufReader, Read};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// One simulator at a time: the machine has two cores.
static SERIAL: Mutex<()> = Mutex::new(());

// Small frames: the simulator runs unoptimised in the test profile, on a shared
// 2-core machine, and must still render two eyes at 30 fps.
const W: u32 = 160;
const H: u32 = 120;

const CHILD_ENV: &str = "FORCEACT_SIM_CHILD";
const SCENARIO_ENV: &str = "FORCEACT_SIM_SCENARIO";

/// Runs only inside the child process: the simulator.
#[test]
fn sim_child() {
    if std::env::var_os(CHILD_ENV).is_none() {
        return;
    }
    let toml = std::env::var(SCENARIO_ENV).unwrap_or_default();
    let sc = sim::Scenario::from_toml(&toml).expect("scenario");
    let mut s = sim::Sim::start(sc).expect("starting the simulator");
    println!(
        "SIM_PORTS {}",
        serde_json::to_string(s.ports()).expect("ports as JSON")
    );
    // Serve until the parent closes our stdin (or dies).
    let mut sink = Vec::new();
    let _ = std::io::stdin().read_to_end(&mut sink);
    s.shutdown();
    std::process::exit(0);
}

struct SimProcess {
    child: Child,
    ports: serde_json::Value,
}

impl SimProcess {
    fn start(extra_toml: &str) -> SimProcess {
        let toml = format!(
            "[ati]\nenabled = false\n[dvrk]\nenabled = false\n[control]\naddr = \"127.0.0.1:0\"\n\
             [camera]\naddr = \"127.0.0.1:0\"\nfps = 30.0\nwidth = {W}\nheight = {H}\n{extra_toml}"
        );
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "sim_child", "--nocapture", "--test-threads", "1"])
            .env(CHILD_ENV, "1")
            .env(SCENARIO_ENV, toml)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawning the simulator child");
        // Read its stdout on a thread (which then keeps draining it), so a child that
        // never prints its ports fails the test instead of hanging it.
        let out = BufReader::new(child.stdout.take().unwrap());
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in out.lines() {
                let Ok(line) = line else { break };
                // libtest may print "test sim_child ... " before it on the same line.
                if let Some(k) = line.find("SIM_PORTS ") {
                    let _ = tx.send(line[k + 10..].to_string());
                }
            }
        });
        let json = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the simulator child did not print its ports");
        let ports = serde_json::from_str::<serde_json::Value>(&json).unwrap();
        SimProcess { child, ports }
    }

    fn addr(&self, key: &str) -> SocketAddr {
        self.ports[key].as_str().unwrap().parse().unwrap()
    }

    /// Frames the simulator has rendered (both eyes at once), from `GET /stats`.
    fn rendered(&self) -> u64 {
        let (code, b) = sim::http::request(
            self.addr("control"),
            "GET",
            "/stats",
            b"",
            Duration::from_secs(2),
        )
        .unwrap();
        assert_eq!(code, 200);
        let v: serde_json::Value = serde_json::from_slice(&b).unwrap();
        v["camera_frames"]
            .as_u64()
            .unwrap_or_else(|| panic!("no camera_frames in {v}"))
    }

    fn faults(&self, body: &str) {
        let (code, b) = sim::http::request(
            self.addr("control"),
            "POST",
            "/faults",
            body.as_bytes(),
            Duration::from_secs(2),
        )
        .unwrap();
        assert_eq!(code, 200, "{}", String::from_utf8_lossy(&b));
    }
}

impl Drop for SimProcess {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        let end = Instant::now() + Duration::from_secs(3);
        while Instant::now() < end {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn config(eye: Eye, addr: SocketAddr) -> MjpegHttpConfig {
    let path = match eye {
        Eye::Left => "/left",
        Eye::Right => "/right",
    };
    let mut c = MjpegHttpConfig::new(eye, addr, path);
    c.stall_timeout = Duration::from_millis(1500);
    c.backoff_min = Duration::from_millis(50);
    c.backoff_max = Duration::from_millis(200);
    c
}

struct Got {
    meta: FrameMeta,
    ok_jpeg: bool,
}

fn drain(r: &mut FrameReader<FrameMeta>, buf: &mut Vec<u8>, into: &mut Vec<Got>) -> u64 {
    let mut lost = 0;
    while let Some(f) = r.try_next(buf) {
        lost += f.lost_before;
        let j = &buf[..f.len];
        into.push(Got {
            meta: f.meta,
            ok_jpeg: j.starts_with(&[0xFF, 0xD8]) && j.ends_with(&[0xFF, 0xD9]),
        });
    }
    lost
}

#[test]
fn stereo_from_the_simulator_at_30_fps_paired_by_time() {
    if std::env::var_os(CHILD_ENV).is_some() {
        return;
    }
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let sim = SimProcess::start("");
    let cam = sim.addr("camera");
    let pl = FrameProducer::<FrameMeta>::heap(16, 512 * 1024).unwrap();
    let pr = FrameProducer::<FrameMeta>::heap(16, 512 * 1024).unwrap();
    let (mut rl, mut rr) = (pl.reader(Start::Oldest), pr.reader(Start::Oldest));
    let left = mjpeg_http::start(config(Eye::Left, cam), pl).unwrap();
    let right = mjpeg_http::start(config(Eye::Right, cam), pr).unwrap();
    let (mut gl, mut gr) = (Vec::new(), Vec::new());
    let mut buf = Vec::new();
    let mut lost = 0;
    // Warm-up: both streams delivering.
    let t0 = Instant::now();
    while (gl.is_empty() || gr.is_empty()) && t0.elapsed() < Duration::from_secs(10) {
        lost += drain(&mut rl, &mut buf, &mut gl) + drain(&mut rr, &mut buf, &mut gr);
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(
        !gl.is_empty() && !gr.is_empty(),
        "no frames from the simulator"
    );
    let (nl0, nr0) = (gl.len(), gr.len());
    let r0 = sim.rendered();
    let secs = 3.0;
    let t1 = Instant::now();
    while t1.elapsed() < Duration::from_secs_f64(secs) {
        lost += drain(&mut rl, &mut buf, &mut gl) + drain(&mut rr, &mut buf, &mut gr);
        std::thread::sleep(Duration::from_millis(5));
    }
    lost += drain(&mut rl, &mut buf, &mut gl) + drain(&mut rr, &mut buf, &mut gr);
    let (nl1, nr1) = (gl.len(), gr.len());
    let rendered = sim.rendered() - r0;
    let sl = left.stop().unwrap();
    let sr = right.stop().unwrap();
    lost += drain(&mut rl, &mut buf, &mut gl) + drain(&mut rr, &mut buf, &mut gr);
    assert_eq!(lost, 0, "the reader lost frames");
    let sim_fps = rendered as f64 / secs;
    for (name, g, n, s) in [("left", &gl, nl1 - nl0, sl), ("right", &gr, nr1 - nr0, sr)] {
        let fps = n as f64 / secs;
        eprintln!("{name}: {fps:.1} fps (simulator rendered {sim_fps:.1}), stats {s:?}");
        // 30 fps nominal. The simulator runs unoptimised on a shared 2-core machine and
        // may render fewer; the driver must get what it serves (the server skips a
        // frame only if its writer falls behind, hence the small margin).
        assert!(fps < 33.0, "{name}: {fps} fps");
        assert!(sim_fps > 10.0, "the simulator rendered only {sim_fps} fps");
        assert!(
            n as u64 + 3 >= rendered * 9 / 10,
            "{name}: {n} frames of {rendered} rendered"
        );
        assert_eq!(s.malformed, 0, "{name}");
        assert_eq!(s.oversized, 0, "{name}");
        assert_eq!(s.frames as usize, g.len(), "{name}");
        for w in g.windows(2) {
            assert!(w[1].meta.t_mono_ns > w[0].meta.t_mono_ns, "{name}: time");
            assert_eq!(w[1].meta.seq, w[0].meta.seq + 1, "{name}: seq");
            assert!(
                w[1].meta.device_time_ns >= w[0].meta.device_time_ns,
                "{name}: device time"
            );
        }
        for f in g.iter() {
            assert!(f.ok_jpeg, "{name}: not a whole JPEG");
            assert_eq!((f.meta.width, f.meta.height), (W, H));
            assert_eq!(f.meta.encoding(), Some(FrameEncoding::Jpeg));
        }
    }
    assert!(gl.iter().all(|f| f.meta.eye() == Some(Eye::Left)));
    assert!(gr.iter().all(|f| f.meta.eye() == Some(Eye::Right)));

    // Both eyes are rendered from one world snapshot: pairing by arrival time within
    // a third of a frame period pairs nearly all of them, and the pairs agree on the
    // simulator's own frame time.
    let mut p = StereoPairer::new(11_000_000, 64);
    let (mut i, mut j) = (0, 0);
    let mut pairs = Vec::new();
    while i < gl.len() || j < gr.len() {
        if j >= gr.len() || (i < gl.len() && gl[i].meta.t_mono_ns <= gr[j].meta.t_mono_ns) {
            p.push(Eye::Left, gl[i].meta.t_mono_ns, i).unwrap();
            i += 1;
        } else {
            p.push(Eye::Right, gr[j].meta.t_mono_ns, j).unwrap();
            j += 1;
        }
        while let Some(ev) = p.poll() {
            if let PairEvent::Pair { left, right, .. } = ev {
                pairs.push((left, right));
            }
        }
    }
    p.finish();
    while let Some(ev) = p.poll() {
        if let PairEvent::Pair { left, right, .. } = ev {
            pairs.push((left, right));
        }
    }
    let n = gl.len().min(gr.len());
    eprintln!("pairs {} of {n}, stats {:?}", pairs.len(), p.stats());
    assert!(pairs.len() * 100 >= n * 90, "{} pairs of {n}", pairs.len());
    let same_snapshot = pairs
        .iter()
        .filter(|&&(l, r)| gl[l].meta.device_time_ns == gr[r].meta.device_time_ns)
        .count();
    assert!(same_snapshot * 100 >= pairs.len() * 95);
}

#[test]
fn a_stopped_camera_is_a_stall_and_the_driver_reconnects() {
    if std::env::var_os(CHILD_ENV).is_some() {
        return;
    }
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let sim = SimProcess::start("");
    let p = FrameProducer::<FrameMeta>::heap(8, 512 * 1024).unwrap();
    let cam = mjpeg_http::start(config(Eye::Left, sim.addr("camera")), p).unwrap();
    let wait_for = |what: &str, f: &dyn Fn() -> bool| {
        let t = Instant::now();
        while !f() {
            assert!(t.elapsed() < Duration::from_secs(10), "timed out: {what}");
            std::thread::sleep(Duration::from_millis(10));
        }
    };
    let st = cam.stats().clone();
    wait_for("first frames", &|| st.snapshot().frames >= 10);
    sim.faults(r#"{"device":"camera","stopped":true}"#);
    wait_for("a stall", &|| st.snapshot().stalls >= 1);
    wait_for("a reconnection", &|| st.snapshot().reconnects >= 1);
    sim.faults(r#"{"device":"camera","stopped":false}"#);
    let n = st.snapshot().frames;
    wait_for("frames after the stall", &|| st.snapshot().frames >= n + 10);
    let s = cam.stop().unwrap();
    assert_eq!(s.malformed, 0);
    assert!(s.connects >= 2);
}

/// The simulator's camera faults (garbage parts, frames sent twice or after a later
/// one): garbage is counted malformed, a repeated or late frame is counted stale and
/// skipped, and the ring holds each frame once, in device-time order.
#[test]
fn garbage_duplicated_and_reordered_frames_are_counted_and_skipped() {
    if std::env::var_os(CHILD_ENV).is_some() {
        return;
    }
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let sim = SimProcess::start("");
    sim.faults(r#"{"device":"camera","garbage":0.2,"duplicate":0.2,"reorder":0.2,"seed":4}"#);
    let p = FrameProducer::<FrameMeta>::heap(256, 512 * 1024).unwrap();
    let mut r = p.reader(Start::Oldest);
    let cam = mjpeg_http::start(config(Eye::Left, sim.addr("camera")), p).unwrap();
    let st = cam.stats().clone();
    let t = Instant::now();
    while st.snapshot().frames < 60 {
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "timed out: {:?}",
            st.snapshot()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let s = cam.stop().unwrap();
    let (mut buf, mut got) = (Vec::new(), Vec::new());
    drain(&mut r, &mut buf, &mut got);
    println!(
        "{} frames, {} malformed, {} stale",
        s.frames, s.malformed, s.stale
    );
    assert!(s.malformed > 0 && s.stale > 0, "{s:?}");
    assert!(got.iter().all(|g| g.ok_jpeg));
    let times: Vec<u64> = got.iter().map(|g| g.meta.device_time_ns).collect();
    assert!(
        times.windows(2).all(|w| w[1] > w[0]),
        "frames out of device-time order or repeated"
    );
}
