//! `daq record` as a process (the `forceact-daq` bin of this crate is `daq::cli::main`),
//! with the built-in simulated rig (`--sim`: the simulator in daq's process on
//! ephemeral loopback ports, recorded through the real drivers), read back with the
//! `mcap` crate.

use daq::recorder::recover;
use schemas::msgs::forceact_msgs::{AtiStatus, CommandSent};
use schemas::msgs::geometry_msgs::WrenchStamped;
use schemas::recording::{self as rec, Label, SessionIndex};
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// One daq at a time: they measure rates on a 2-core machine.
static SERIAL: Mutex<()> = Mutex::new(());

const DAQ: &str = env!("CARGO_BIN_EXE_forceact-daq");

struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        let p = std::env::temp_dir().join(format!(
            "fa-daq-{tag}-{}-{}",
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

/// Removes the rings a killed daq left in this user's ring folder.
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

fn session_name(tag: &str) -> String {
    format!("t{}-{tag}", std::process::id())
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

fn decode<'a, T: serde::Deserialize<'a>>(data: &'a [u8]) -> T {
    schemas::cdr::decode(data).expect("a CDR message")
}

/// Per-topic checks shared by the tests: log time never goes back on a channel.
fn assert_monotonic(scan: &recover::Scan) {
    let mut last: BTreeMap<&str, u64> = BTreeMap::new();
    for m in &scan.messages {
        let prev = last.insert(&m.topic, m.log_time).unwrap_or(0);
        assert!(
            m.log_time >= prev,
            "{}: log_time went back {} -> {}",
            m.topic,
            prev,
            m.log_time
        );
    }
}

/// RDT sequence gaps seen on `/ati/status` and the driver's loss counter over them.
fn rdt_gaps(scan: &recover::Scan) -> (u64, u64, u32, u32) {
    let st: Vec<AtiStatus> = scan
        .messages
        .iter()
        .filter(|m| m.topic == "/ati/status")
        .map(|m| decode(&m.data))
        .collect();
    assert!(!st.is_empty(), "no /ati/status");
    let mut gaps = 0u64;
    for w in st.windows(2) {
        assert!(
            w[1].rdt_sequence > w[0].rdt_sequence,
            "rdt_sequence not increasing"
        );
        gaps += (w[1].rdt_sequence - w[0].rdt_sequence - 1) as u64;
    }
    let lost = st.last().unwrap().lost - st[0].lost;
    (
        gaps,
        lost,
        st[0].rdt_sequence,
        st.last().unwrap().rdt_sequence,
    )
}

#[test]
fn two_sim_episodes_with_the_scripted_expert() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = TempDir::new("two");
    let session = session_name("two");
    let o = daq(&[
        "record",
        "--sim",
        "--episodes",
        "2",
        "--duration",
        "10",
        "--out",
        out.0.to_str().unwrap(),
        "--session",
        &session,
        "--operator",
        "ci",
        "--tissue",
        "sim seen",
        "--dvrk-names",
    ])
    .output()
    .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "daq failed: {stderr}");
    let stdout = String::from_utf8_lossy(&o.stdout);
    let summaries: Vec<serde_json::Value> = stdout
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    assert_eq!(summaries.len(), 2, "one summary line per episode: {stdout}");
    let dir = out.0.join(&session);
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    assert_eq!(idx.episodes.len(), 2);
    assert_eq!(
        (idx.operator.as_str(), idx.tissue.as_str()),
        ("ci", "sim seen")
    );
    for (k, e) in idx.episodes.iter().enumerate() {
        assert_eq!(e.episode, k as u32);
        assert_eq!(e.file, rec::episode_file_name(&session, k as u32));
        assert_ne!(e.label, Label::Unlabelled, "the judge labels sim episodes");
        let bytes = std::fs::read(dir.join(&e.file)).unwrap();
        let scan = recover::scan(&bytes);
        assert!(!scan.truncated, "{}: {:?}", e.file, scan.stop_reason);
        assert!(
            mcap::Summary::read(&bytes).unwrap().is_some(),
            "indexed summary"
        );
        // Metadata.
        let s = scan.metadata(rec::META_SESSION).expect("session metadata");
        assert_eq!(s[rec::KEY_SESSION], session);
        assert_eq!(s[rec::KEY_EPISODE], k.to_string());
        assert_eq!(s[rec::KEY_OPERATOR], "ci");
        for key in [
            rec::KEY_CLOCK_OFFSET_NS,
            rec::KEY_CLOCK_UNCERTAINTY_NS,
            rec::KEY_SOFTWARE_VERSION,
            rec::KEY_CLOCK_SOURCE,
        ] {
            assert!(s.contains_key(key), "{key}");
        }
        let rig = &scan.metadata(rec::META_RIG).unwrap()[rec::KEY_RIG_TOML];
        assert!(rig.contains("sim"), "{rig}");
        // It says what the simulator served: the streamer transport and the camera.
        assert!(
            rig.contains("over sawSocketStreamer") && rig.contains("stereo MJPEG camera"),
            "{rig}"
        );
        // The built-in rig has no latency to take off; the record says so for every device.
        let lat = scan
            .metadata(schemas::latency::META_LATENCY)
            .expect("latency metadata");
        assert_eq!(
            schemas::latency::Latencies::from_metadata(lat),
            Ok(Default::default())
        );
        assert_eq!(lat.len(), 4, "{lat:?}");
        let cal = scan.metadata(rec::META_CALIBRATION).expect("calibration");
        assert_eq!(cal[rec::KEY_CALIBRATION_SOURCE], "netftapi2.xml");
        let em = scan.metadata(rec::META_EPISODE).expect("episode metadata");
        assert_eq!(em[rec::KEY_LABEL], e.label.as_str());
        let start: u64 = em[rec::KEY_START_NS].parse().unwrap();
        let stop: u64 = em[rec::KEY_STOP_NS].parse().unwrap();
        assert_eq!((start, stop), (e.start_ns, e.stop_ns));
        let dur = (stop - start) as f64 / 1e9;
        assert!(dur >= 10.0, "episode {k} lasted {dur} s");
        // Counts agree with the index.
        let counts = scan.counts();
        assert_eq!(counts, e.messages, "index vs file");
        // Wrench: rate × duration within 0.5 %, and every gap explained.
        let n = counts["/ati/wrench"] as f64;
        let expect = 800.0 * dur;
        let err = (n - expect).abs() / expect;
        let (gaps, lost, first, last) = rdt_gaps(&scan);
        println!(
            "episode {k}: {dur:.3} s, label {}, wrench {n} (expected {expect:.0}, error {:.3} %), \
             rdt_sequence {first}..{last}, gaps {gaps}, device lost {lost}, recorder dropped {}",
            e.label.as_str(),
            err * 100.0,
            e.dropped["/ati/wrench"]
        );
        assert!(err < 0.005, "wrench count {n} vs {expect}");
        assert_eq!(gaps, lost, "every rdt_sequence gap is a counted loss");
        assert_eq!(e.dropped["/ati/wrench"], 0);
        assert_eq!(gaps, 0, "a clean loopback loses nothing");
        // Joints at 100 Hz, both arms.
        for t in ["/psm1/measured_js", "/psm2/measured_js"] {
            let rate = counts[t] as f64 / dur;
            println!("episode {k}: {t} {} messages, {rate:.2} Hz", counts[t]);
            assert!((rate - 100.0).abs() < 1.0, "{t}: {rate} Hz");
        }
        // Both eyes, as JPEG CompressedImage. The simulator's JPEG encoder needs an
        // optimised build to keep 30 fps on a small machine: the rate is checked there.
        for t in [
            "/camera/left/image/compressed",
            "/camera/right/image/compressed",
        ] {
            let n = counts.get(t).copied().unwrap_or(0);
            let rate = n as f64 / dur;
            println!("episode {k}: {t} {n} frames, {rate:.2} fps");
            assert!(n > 0, "{t}: no frames");
            let first = scan.messages.iter().find(|m| m.topic == t).unwrap();
            let img: schemas::msgs::sensor_msgs::CompressedImage = decode(&first.data);
            assert_eq!(img.format, "jpeg");
            assert_eq!(&img.data[..2], &[0xFF, 0xD8], "{t}: not a JPEG");
            if !cfg!(debug_assertions) {
                assert!((rate - 30.0).abs() < 1.5, "{t}: {rate} fps");
            }
        }
        recorded_under_dvrk_names(&dir.join(&e.file), &counts);
        assert!(counts["/diagnostics"] >= dur as u64 - 1);
        assert!(counts["/episode"] >= 2, "start and stop events");
        // A real retraction: contact force, and the expert's commands went through daq.
        let fmax = scan
            .messages
            .iter()
            .filter(|m| m.topic == "/ati/wrench")
            .map(|m| {
                let w: WrenchStamped = decode(&m.data);
                let f = w.wrench.force;
                (f.x * f.x + f.y * f.y + f.z * f.z).sqrt()
            })
            .fold(0.0, f64::max);
        let cmds = counts.get("/psm1/servo_jp").copied().unwrap_or(0);
        let first_cmd = scan
            .messages
            .iter()
            .find(|m| m.topic == "/psm1/servo_jp")
            .map(|m| decode::<CommandSent>(&m.data));
        println!(
            "episode {k}: max |F| {fmax:.3} N, {cmds} servo_jp commands forwarded by daq \
             (first: {:?})",
            first_cmd.as_ref().map(|c| (&c.command, c.seq))
        );
        assert!(fmax > 0.3, "no contact force in episode {k}: {fmax}");
        assert!(cmds > 500, "expert commands not recorded: {cmds}");
        assert_monotonic(&scan);
        if k == 0 {
            setpoint_actions_are_commands_daq_sent(&dir.join(&e.file), &scan, &out.0);
        }
    }
    the_session_folder_is_a_rosbag2_bag(&dir, &idx);
    remove_rings(&session);
}

/// The session folder opens as one rosbag2 bag in `rosbags` (an independent reader from
/// PyPI, tests/python/check_rosbag.py): with the metadata.yaml daq wrote while recording,
/// and with the one `host rosbag` writes from the files. Both declare, per topic, the
/// messages session.json counts, and the reader finds exactly those in the files.
fn the_session_folder_is_a_rosbag2_bag(dir: &Path, idx: &SessionIndex) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let py = root.join(".venv/bin/python");
    if !py.exists() {
        println!(
            "SKIPPED the rosbags check: {} is absent (run scripts/setup)",
            py.display()
        );
        return;
    }
    let mut want: BTreeMap<String, u64> = BTreeMap::new();
    for e in &idx.episodes {
        for (t, n) in &e.messages {
            if *n > 0 {
                *want.entry(t.clone()).or_default() += n;
            }
        }
    }
    let files: Vec<String> = idx.episodes.iter().map(|e| e.file.clone()).collect();
    let meta = dir.join(schemas::rosbag2::METADATA_FILE);
    let check = |what: &str| {
        let got = rosbags_check(&py, dir, &[], what);
        let topics: BTreeMap<String, u64> = serde_json::from_value(got["topics"].clone()).unwrap();
        assert_eq!(topics, want, "{what}: declared vs session.json");
        let listed: Vec<String> = serde_json::from_value(got["files"].clone()).unwrap();
        assert_eq!(listed, files, "{what}: the episodes, in order");
        println!(
            "{what}: rosbags read {} messages on {} topics from {} files",
            topics.values().sum::<u64>(),
            topics.len(),
            listed.len()
        );
    };
    let by_daq = std::fs::read_to_string(&meta).expect("daq writes metadata.yaml");
    assert!(by_daq.starts_with(schemas::rosbag2::MARKER));
    check("daq's metadata.yaml");
    let s = host::rosbag::write_metadata(dir, false).unwrap();
    assert!(s.skipped.is_empty(), "{:?}", s.skipped);
    assert_eq!(s.messages, want.values().sum::<u64>());
    check("host rosbag's metadata.yaml");
    // A metadata.yaml that forceact did not write is kept.
    std::fs::write(&meta, "rosbag2_bagfile_information:\n  version: 9\n").unwrap();
    let e = host::rosbag::write_metadata(dir, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--force"), "{e}");
    assert!(std::fs::read_to_string(&meta)
        .unwrap()
        .contains("version: 9"));
    std::fs::remove_file(&meta).unwrap();
    host::rosbag::write_metadata(dir, false).unwrap();
    dvrk_names_copy(dir, &py, &want);
}

/// tests/python/check_rosbag.py on the bag `dir` (with `args`): its JSON summary; fails
/// the test, naming `what`, when rosbags refuses the bag.
fn rosbags_check(py: &Path, dir: &Path, args: &[&str], what: &str) -> serde_json::Value {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let o = Command::new(py)
        .arg(root.join("tests/python/check_rosbag.py"))
        .arg(dir)
        .args(args)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        o.status.success(),
        "{what}: rosbags refused the bag: {text}"
    );
    serde_json::from_str(text.lines().last().unwrap()).unwrap()
}

/// `host rosbag --dvrk-names`: the session as a bag under dvrk_ros2's names and types,
/// read by `rosbags` (check_rosbag.py --dvrk). Each recorded joint state is there as
/// the arm's 6 joints and the jaw, on the same log time, with the same values; each
/// operating state and servo_jp command once.
fn dvrk_names_copy(dir: &Path, py: &Path, recorded: &BTreeMap<String, u64>) {
    let out = dir.with_file_name(format!(
        "{}-dvrk",
        dir.file_name().unwrap().to_string_lossy()
    ));
    let r = host::dvrk_names::export(dir, &out).unwrap();
    assert!(r.skipped.is_empty() && r.undecodable == 0, "{r:?}");
    let got = rosbags_check(py, &out, &["--dvrk"], "the dvrk_ros2 copy");
    let topics: BTreeMap<String, u64> = serde_json::from_value(got["topics"].clone()).unwrap();
    println!("dvrk_ros2 names: {topics:?}");
    for (ours, theirs) in [
        ("/psm1/measured_js", "/PSM1/measured_js"),
        ("/psm1/measured_js", "/PSM1/jaw/measured_js"),
        ("/psm2/setpoint_js", "/PSM2/jaw/setpoint_js"),
        ("/psm1/operating_state", "/PSM1/operating_state"),
        ("/psm1/servo_jp", "/PSM1/servo_jp"),
        ("/psm1/servo_jp", "/PSM1/jaw/servo_jp"),
        ("/ati/wrench", "/ati/wrench"),
    ] {
        assert_eq!(
            topics.get(theirs),
            recorded.get(ours),
            "{theirs} against the recorded {ours}"
        );
    }
    // The values: the arm and jaw of each log time together are the recorded 7 joints.
    let joints = joint_positions;
    for f in &r.files {
        let ours = joints(&dir.join(f), &["/psm1/measured_js"]);
        let theirs = joints(
            &out.join(f),
            &["/PSM1/measured_js", "/PSM1/jaw/measured_js"],
        );
        assert!(!ours.is_empty());
        assert_eq!(ours, theirs, "{f}");
    }
    std::fs::remove_dir_all(&out).unwrap();
}

/// The joint positions on `topics` of the MCAP `path` by log time: the first topic's,
/// then the others' appended (an arm's 6 joints, then its jaw).
fn joint_positions(path: &Path, topics: &[&str]) -> BTreeMap<u64, Vec<f64>> {
    use schemas::msgs::sensor_msgs::JointState;
    let bytes = std::fs::read(path).unwrap();
    let mut by_time: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if let Some(k) = topics.iter().position(|t| *t == m.channel.topic) {
            let js: JointState = schemas::cdr::decode(&m.data).unwrap();
            let v = by_time.entry(m.log_time).or_default();
            if k == 0 {
                v.splice(0..0, js.position);
            } else {
                v.extend(js.position);
            }
        }
    }
    by_time
}

/// `daq record --dvrk-names`: beside each of forceact's arm messages the episode holds
/// dvrk_ros2's (the arm's 6 joints and the jaw on their own topics, CRTK's operating
/// state, the commands), as many, at the same log times, with the same values.
fn recorded_under_dvrk_names(file: &Path, counts: &BTreeMap<String, u64>) {
    for (ours, theirs) in [
        ("/psm1/measured_js", "/PSM1/measured_js"),
        ("/psm1/measured_js", "/PSM1/jaw/measured_js"),
        ("/psm2/measured_js", "/PSM2/measured_js"),
        ("/psm1/setpoint_js", "/PSM1/setpoint_js"),
        ("/psm2/setpoint_js", "/PSM2/jaw/setpoint_js"),
        ("/psm1/operating_state", "/PSM1/operating_state"),
        ("/psm2/operating_state", "/PSM2/operating_state"),
        ("/psm1/servo_jp", "/PSM1/servo_jp"),
        ("/psm1/servo_jp", "/PSM1/jaw/servo_jp"),
    ] {
        assert_eq!(
            counts.get(theirs),
            counts.get(ours),
            "{theirs} against {ours}"
        );
    }
    assert!(counts["/PSM1/servo_jp"] > 500, "{counts:?}");
    for (ours, arm, jaw) in [
        (
            "/psm1/measured_js",
            "/PSM1/measured_js",
            "/PSM1/jaw/measured_js",
        ),
        (
            "/psm2/setpoint_js",
            "/PSM2/setpoint_js",
            "/PSM2/jaw/setpoint_js",
        ),
    ] {
        let a = joint_positions(file, &[ours]);
        assert!(!a.is_empty());
        assert_eq!(a, joint_positions(file, &[arm, jaw]), "{ours}");
    }
}

/// `host build --action setpoint` of a recorded expert episode: every action row's PSM1
/// joints (1-6 and jaw) are, exactly, the goals of a `servo_jp` command daq sent (and
/// recorded) within half a second of the frame; the arm's setpoint_js that the
/// action is read from is the last command the arm accepted.
fn setpoint_actions_are_commands_daq_sent(file: &Path, scan: &recover::Scan, tmp: &Path) {
    use host::build::{build, BuildOpts, Format};
    let rows_matching = |action: schemas::preprocess::ActionConvention| -> (usize, usize) {
        let out = tmp.join(format!("ds-{}", action.as_str()));
        let o = BuildOpts {
            format: Format::Act,
            action,
            resize: Some((32, 24)),
            progress: false,
            ..BuildOpts::new(vec![file.to_owned()], out.clone())
        };
        let s = build(&o).unwrap();
        assert_eq!(s.converted, 1, "{:?}", s.outcomes);
        let f = hdf5::File::open(out.join("act/episode_0.hdf5")).unwrap();
        let action: Vec<f32> = f.dataset("action").unwrap().read_raw().unwrap();
        let t_ns: Vec<u64> = f.dataset("observations/t_ns").unwrap().read_raw().unwrap();
        let sent: Vec<(u64, Vec<f64>)> = scan
            .messages
            .iter()
            .filter(|m| m.topic == "/psm1/servo_jp")
            .map(|m| (m.log_time, decode::<CommandSent>(&m.data)))
            // The 7 goals (PSM1 1-6 + jaw) of each servo_jp.
            .filter(|(_, c)| c.command == "servo_jp" && c.position.len() == 7)
            .map(|(t, c)| (t, c.position))
            .collect();
        assert!(sent.len() > 100, "{} servo_jp commands", sent.len());
        let first_cmd = sent[0].0;
        let (mut rows, mut matched) = (0, 0);
        for (k, &t) in t_ns.iter().enumerate() {
            // Before the expert's first command the setpoint is the arm's own (homing).
            if t < first_cmd + 100_000_000 {
                continue;
            }
            rows += 1;
            let a = &action[k * 14..k * 14 + 7];
            let hit = sent
                .iter()
                // The recorder logs a command when it drains the command ring, which can be
                // after the arm's report of it: within half a second either way.
                .filter(|(ts, _)| ts.abs_diff(t) < 500_000_000)
                .any(|(_, p)| p.iter().zip(a).all(|(x, y)| *x as f32 == *y));
            matched += hit as usize;
        }
        (matched, rows)
    };
    use schemas::preprocess::ActionConvention::{NextMeasured, Setpoint};
    let (matched, rows) = rows_matching(Setpoint);
    println!("setpoint actions: {matched} of {rows} rows are exactly a servo_jp daq sent");
    assert!(rows > 20, "{rows} rows");
    assert_eq!(
        matched, rows,
        "setpoint actions that are no recorded command"
    );
    // The other convention of the same episode is not: the measured joints lag the
    // commands (so this check can tell the two apart).
    let (m2, r2) = rows_matching(NextMeasured);
    println!("next-measured actions: {m2} of {r2} rows are a servo_jp daq sent");
    assert!(m2 * 2 < r2, "{m2} of {r2}");
}

/// Sends one line on the control socket and returns the reply.
fn ask(sock: &Path, line: &str) -> String {
    let mut s = UnixStream::connect(sock).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    writeln!(s, "{line}").unwrap();
    let mut r = String::new();
    BufReader::new(s).read_line(&mut r).unwrap();
    r.trim().to_owned()
}

fn wait_for(path: &Path, secs: u64) {
    let end = Instant::now() + Duration::from_secs(secs);
    while !path.exists() {
        assert!(Instant::now() < end, "{} did not appear", path.display());
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Kills the child when dropped: a failed assertion must not leave a daq running (and
/// loading the machine) after the test.
struct Reap(Child);

impl Drop for Reap {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `daq record --sim --no-expert <extra> --out <out> --session <session>`, started and
/// reaped by the returned guard.
fn sim_daq(out: &Path, session: &str, extra: &[&str]) -> Reap {
    let mut args = vec!["record", "--sim", "--no-expert"];
    args.extend_from_slice(extra);
    args.extend(["--out", out.to_str().unwrap(), "--session", session]);
    Reap(daq(&args).spawn().unwrap())
}

/// [`sim_daq`] with an episode started through its control socket: the process, the
/// session folder and the socket.
fn sim_episode(out: &Path, session: &str, extra: &[&str]) -> (Reap, PathBuf, PathBuf) {
    let child = sim_daq(out, session, extra);
    let dir = out.join(session);
    let sock = dir.join("control.sock");
    wait_for(&sock, 20);
    assert!(ask(&sock, "start").starts_with("ok"));
    (child, dir, sock)
}

/// (name, scheduling policy, real-time priority) of every thread of process `pid`.
fn threads(pid: u32) -> Vec<(String, u32, u32)> {
    let mut v = Vec::new();
    for t in std::fs::read_dir(format!("/proc/{pid}/task")).unwrap() {
        // A thread that ended since the listing (a control connection's) is not counted.
        let Ok(stat) = std::fs::read_to_string(t.unwrap().path().join("stat")) else {
            continue;
        };
        let (name, rest) = stat.split_once(" (").unwrap().1.rsplit_once(") ").unwrap();
        // Fields from the 3rd on; rt_priority is the 40th, policy the 41st (proc(5)).
        let f: Vec<&str> = rest.split(' ').collect();
        v.push((
            name.to_owned(),
            f[41 - 3].parse().unwrap(),
            f[40 - 3].parse().unwrap(),
        ));
    }
    v
}

/// Whether this process may use SCHED_FIFO (CAP_SYS_NICE or RLIMIT_RTPRIO), tried on a
/// scratch thread.
fn may_use_fifo() -> bool {
    std::thread::spawn(|| schemas::clock::set_thread_realtime(1).is_ok())
        .join()
        .unwrap()
}

#[test]
fn control_socket_drives_and_labels_episodes() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = TempDir::new("sock");
    let session = session_name("sock");
    let mut child = sim_daq(&out.0, &session, &[]);
    let dir = out.0.join(&session);
    let sock = dir.join("control.sock");
    wait_for(&sock, 20);
    // Driver threads run under SCHED_FIFO 40 (session.rt_priority's default) where the
    // machine allows it, on the normal scheduler (with a warning) where it does not; the
    // recorder never does.
    let th = threads(child.0.id());
    let drivers: Vec<_> = th
        .iter()
        .filter(|t| t.0 == "ati-rdt" || t.0.starts_with("dvrk-psm") || t.0.starts_with("cam-"))
        .collect();
    assert_eq!(
        drivers.len(),
        7,
        "ATI, 2 x PSM (telemetry, commands), 2 cameras: {th:?}"
    );
    let want = if may_use_fifo() { (1, 40) } else { (0, 0) };
    for d in &drivers {
        assert_eq!((d.1, d.2), want, "{d:?} (policy, priority)");
    }
    let recorder = th
        .iter()
        .find(|t| t.0 == "recorder")
        .expect("a recorder thread");
    assert_eq!(recorder.1, 0, "{recorder:?}");
    let status: serde_json::Value = serde_json::from_str(&ask(&sock, "status")).unwrap();
    assert_eq!(status["state"], "idle");
    let r = ask(&sock, "start");
    assert!(r.starts_with("ok started episode 0"), "{r}");
    assert!(ask(&sock, "start").starts_with("error"));
    std::thread::sleep(Duration::from_millis(1500));
    let status: serde_json::Value = serde_json::from_str(&ask(&sock, "status")).unwrap();
    assert_eq!(status["state"], "recording");
    println!("status while recording: {status}");
    assert!(ask(&sock, "stop").starts_with("ok stopped episode 0"));
    // Labelling after the stop labels the last episode.
    std::thread::sleep(Duration::from_millis(300));
    let r = ask(&sock, "success");
    assert!(r.contains("labelled success"), "{r}");
    assert!(ask(&sock, "start").starts_with("ok started episode 1"));
    std::thread::sleep(Duration::from_millis(800));
    assert!(ask(&sock, "discard").starts_with("ok discarded episode 1"));
    let r = ask(&sock, "dance");
    assert!(r.starts_with("error: unknown command"), "{r}");
    assert_eq!(ask(&sock, "quit"), "ok quitting");
    let end = Instant::now() + Duration::from_secs(20);
    let st = loop {
        if let Some(st) = child.0.try_wait().unwrap() {
            break st;
        }
        if Instant::now() > end {
            panic!("daq did not quit");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(st.success());
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    let labels: Vec<_> = idx.episodes.iter().map(|e| e.label).collect();
    println!("labels {labels:?}");
    assert_eq!(labels, [Label::Success, Label::Discarded]);
    for e in &idx.episodes {
        let scan = recover::scan(&std::fs::read(dir.join(&e.file)).unwrap());
        assert!(!scan.truncated);
        assert!(scan.counts()["/ati/wrench"] > 500);
    }
    assert!(!sock.exists(), "the socket is removed on exit");
    remove_rings(&session);
}

#[test]
fn kill_9_mid_episode_loses_at_most_the_last_second() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = TempDir::new("kill");
    let session = session_name("kill");
    let mut child = sim_daq(&out.0, &session, &["--episodes", "1", "--duration", "60"]);
    let dir = out.0.join(&session);
    let sock = dir.join("control.sock");
    wait_for(&sock, 20);
    let end = Instant::now() + Duration::from_secs(30);
    loop {
        let s: serde_json::Value = serde_json::from_str(&ask(&sock, "status")).unwrap_or_default();
        if s["state"] == "recording" && s["elapsed_s"].as_f64().unwrap_or(0.0) >= 4.3 {
            break;
        }
        assert!(Instant::now() < end, "never recorded 4 s");
        std::thread::sleep(Duration::from_millis(100));
    }
    // SIGKILL: no destructor, no finish, no flush.
    let kill_wall = schemas::clock::wall_now_ns();
    let pid = child.0.id() as libc::pid_t;
    // SAFETY: plain syscall on our own child's pid.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    assert!(!child.0.wait().unwrap().success());

    let file = dir.join(rec::episode_file_name(&session, 0));
    let bytes = std::fs::read(&file).unwrap();
    let scan = recover::scan(&bytes);
    assert!(scan.truncated, "an unfinished file");
    assert!(
        scan.metadata(rec::META_SESSION).is_some(),
        "metadata survives"
    );
    assert_monotonic(&scan);
    let counts = scan.counts();
    let last = |topic: &str| {
        scan.messages
            .iter()
            .filter(|m| m.topic == topic)
            .map(|m| m.log_time)
            .max()
            .unwrap_or(0)
    };
    for t in [
        "/ati/wrench",
        "/ati/status",
        "/psm1/measured_js",
        "/psm2/measured_js",
    ] {
        let behind = kill_wall.saturating_sub(last(t)) as f64 / 1e9;
        println!(
            "{t}: {} messages readable, the last {behind:.3} s before the kill",
            counts.get(t).copied().unwrap_or(0)
        );
        assert!(behind <= 1.0, "{t}: {behind} s lost");
    }
    // And nothing before is missing: the RDT sequence is continuous from the start.
    let (gaps, lost, first, lastseq) = rdt_gaps(&scan);
    println!(
        "rdt_sequence {first}..{lastseq} continuous: gaps {gaps}, lost {lost}; {} bytes on disk",
        bytes.len()
    );
    assert_eq!(gaps, 0);
    // Recovery gives a complete file with the same messages.
    let fixed = dir.join("recovered.mcap");
    let r = recover::recover(&file, &fixed).unwrap();
    assert!(r.lossy);
    assert_eq!(r.messages as usize, scan.messages.len());
    let fb = std::fs::read(&fixed).unwrap();
    assert!(mcap::Summary::read(&fb).unwrap().is_some());
    let again = recover::scan(&fb);
    assert!(!again.truncated);
    assert_eq!(again.counts(), counts);
    assert!(again.metadata(rec::META_CALIBRATION).is_some());
    remove_rings(&session);
}

/// Runs daq with `args`, expects failure, returns the last stderr line.
fn fails(args: &[&str]) -> String {
    let o = daq(args).output().unwrap();
    assert!(!o.status.success(), "daq {args:?} succeeded");
    let err = String::from_utf8_lossy(&o.stderr);
    let last = err.lines().last().unwrap_or("").to_owned();
    assert!(last.starts_with("daq: error: "), "{err}");
    println!("{last}");
    last
}

#[test]
fn configuration_errors_name_the_cause_and_the_fix() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = TempDir::new("cfg");
    let rig = |name: &str, text: &str| {
        let p = out.0.join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_owned()
    };
    let o = out.0.to_str().unwrap().to_owned();

    let f = rig(
        "typo.toml",
        "[ati]\nsensor = \"127.0.0.1:49152\"\nrat_hz = 800\n",
    );
    let e = fails(&["check", "--rig", &f]);
    assert!(
        e.contains("line 3")
            && e.contains("unknown field `rat_hz`")
            && e.contains("fix the rig file")
    );

    let f = rig("addr.toml", "[ati]\nsensor = \"192.168.1.1\"\n");
    let e = fails(&["check", "--rig", &f]);
    assert!(e.contains("ati.sensor") && e.contains("192.168.1.1:49152"));

    let e = fails(&["check", "--rig", "/nonexistent/rig.toml"]);
    assert!(e.contains("cannot read the rig file"));

    // A port in use.
    let taken = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap();
    let f = rig(
        "port.toml",
        &format!("[[psm]]\narm = \"PSM1\"\nlocal = \"{port}\"\nstreamer_ip = \"127.0.0.1\"\n"),
    );
    let s = session_name("port");
    let e = fails(&[
        "record",
        "--rig",
        &f,
        "--out",
        &o,
        "--session",
        &s,
        "--episodes",
        "1",
    ]);
    assert!(e.contains(&format!("cannot bind UDP {port}")) && e.contains("uses the port"));
    remove_rings(&s);

    // An unreachable sensor (nothing answers there).
    let dead = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let dead_addr = dead.local_addr().unwrap();
    drop(dead);
    let f = rig(
        "dead.toml",
        &format!(
            "[ati]\nsensor = \"{dead_addr}\"\nlocal = \"127.0.0.1:0\"\nhttp = \"off\"\n\
             counts_per_force = 1000000.0\ncounts_per_torque = 1000000.0\n"
        ),
    );
    let s = session_name("dead");
    let e = fails(&[
        "record",
        "--rig",
        &f,
        "--out",
        &o,
        "--session",
        &s,
        "--episodes",
        "1",
    ]);
    assert!(e.contains("no data") && e.contains("check the address"));
    remove_rings(&s);

    // A bad session name.
    let e = fails(&["record", "--sim", "--out", &o, "--session", "a/b"]);
    assert!(e.contains("--session"));
}

/// Unmounts on drop.
struct Mount(PathBuf);

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

impl Mount {
    /// A tmpfs of `size` (e.g. "1500k") on `dir`; `None` (printed as skipped) where
    /// mounting needs a root this test does not have.
    fn tmpfs(dir: &Path, size: &str) -> Option<Mount> {
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            println!("SKIPPED: cannot mount a small tmpfs here (needs root)");
        }
        ok.then(|| Mount(dir.to_owned()))
    }
}

/// Free space under `--min-free-mib` ends the episode: kept, indexed, and marked as
/// ended by low disk (it was left "unlabelled" with nothing saying why it was short).
#[test]
fn a_low_disk_stop_says_what_ended_the_episode() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = TempDir::new("lowdisk");
    // 2.5 MB, and a stop below 1 MiB free: the second or third 6 s episode ends early.
    let Some(_m) = Mount::tmpfs(&out.0, "2500k") else {
        return;
    };
    let session = session_name("lowdisk");
    let o = daq(&[
        "record",
        "--sim",
        "--no-expert",
        "--no-camera",
        "--episodes",
        "3",
        "--duration",
        "6",
        "--pause",
        "0.2",
        "--min-free-mib",
        "1",
        "--out",
        out.0.to_str().unwrap(),
        "--session",
        &session,
    ])
    .output()
    .unwrap();
    let dir = out.0.join(&session);
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    let last = idx.episodes.last().expect("an episode was indexed");
    println!(
        "{} episodes; the last {:.2} s, ended by {:?}; daq exit {:?}",
        idx.episodes.len(),
        last.duration_s,
        last.ended_by,
        o.status.code()
    );
    assert_eq!(last.ended_by, rec::EndedBy::LowDisk, "{idx:?}");
    assert!(last.duration_s < 5.9, "cut short: {} s", last.duration_s);
    for e in &idx.episodes[..idx.episodes.len() - 1] {
        assert_eq!(e.ended_by, rec::EndedBy::Operator);
    }
    let scan = recover::scan(&std::fs::read(dir.join(&last.file)).unwrap());
    assert!(!scan.truncated, "the cut episode is a finished file");
    assert_eq!(
        scan.metadata(rec::META_EPISODE).unwrap()[rec::KEY_ENDED_BY],
        "low_disk"
    );
}

#[test]
fn full_disk_ends_the_episode_and_keeps_the_earlier_ones() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = TempDir::new("full");
    // A 1.5 MB disk: two 6 s episodes fit, the third does not.
    let Some(_m) = Mount::tmpfs(&out.0, "1500k") else {
        return;
    };
    let session = session_name("full");
    let o = daq(&[
        "record",
        "--sim",
        "--no-expert",
        "--no-camera",
        "--episodes",
        "3",
        "--duration",
        "6",
        "--pause",
        "0.2",
        "--min-free-mib",
        "0",
        "--out",
        out.0.to_str().unwrap(),
        "--session",
        &session,
    ])
    .output()
    .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "a full disk is an error");
    let last = err.lines().last().unwrap_or("");
    println!("{last}");
    assert!(
        last.starts_with("daq: error:") && last.contains("disk is full"),
        "{err}"
    );
    let dir = out.0.join(&session);
    // The index holds the episodes before (it could not be rewritten after the third).
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    assert_eq!(idx.episodes.len(), 2);
    assert!(!dir.join("session.json.tmp").exists());
    for e in &idx.episodes {
        let scan = recover::scan(&std::fs::read(dir.join(&e.file)).unwrap());
        assert!(!scan.truncated, "{} intact", e.file);
        assert_eq!(scan.counts(), e.messages);
    }
    // The third is kept up to its last closed chunk.
    let third =
        recover::scan(&std::fs::read(dir.join(rec::episode_file_name(&session, 2))).unwrap());
    let n = third.counts().get("/ati/wrench").copied().unwrap_or(0);
    println!("episode 2: {n} wrench messages readable before the disk filled");
    assert!(n > 800, "{n}");
    remove_rings(&session);
}

/// `POST` a JSON body over plain HTTP/1.1; returns the status code.
fn post(addr: &str, path: &str, body: &str) -> u16 {
    use std::io::Read;
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(
        s,
        "POST {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\n\
         Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut r = String::new();
    s.read_to_string(&mut r).unwrap();
    r.split_whitespace().nth(1).unwrap().parse().unwrap()
}

#[test]
fn injected_packet_loss_shows_in_the_recording() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = TempDir::new("loss");
    let session = session_name("loss");
    let mut child = sim_daq(&out.0, &session, &[]);
    let dir = out.0.join(&session);
    let sock = dir.join("control.sock");
    wait_for(&sock, 20);
    let rings: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("rings.json")).unwrap()).unwrap();
    let control = rings["sim_control"].as_str().unwrap().to_owned();
    assert!(rings["rings"]["wrench"]
        .as_str()
        .unwrap()
        .starts_with(&format!("{}/forceact.", daq::ring::default_dir().display())));
    assert_eq!(
        post(
            &control,
            "/faults",
            r#"{"device":"ati","loss":0.05,"seed":3}"#
        ),
        200
    );
    assert_eq!(
        post(
            &control,
            "/faults",
            r#"{"device":"psm1","loss":0.05,"seed":4}"#
        ),
        200
    );
    std::thread::sleep(Duration::from_millis(300));
    assert!(ask(&sock, "start").starts_with("ok"));
    std::thread::sleep(Duration::from_secs(6));
    assert!(ask(&sock, "stop").starts_with("ok"));
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(ask(&sock, "quit"), "ok quitting");
    assert!(child.0.wait().unwrap().success());
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    let e = &idx.episodes[0];
    let scan = recover::scan(&std::fs::read(dir.join(&e.file)).unwrap());
    let (gaps, lost, first, last) = rdt_gaps(&scan);
    let span = (last - first + 1) as u64;
    let got = scan.counts()["/ati/wrench"];
    let device_lost: u64 = scan.metadata(rec::META_EPISODE).unwrap()["device_lost:/ati/wrench"]
        .parse()
        .unwrap();
    println!(
        "5% loss injected: rdt_sequence {first}..{last} ({span}), {got} recorded, gaps {gaps} \
         ({:.2} %), /ati/status lost counter +{lost}, episode device_lost {device_lost}, \
         recorder dropped {}",
        gaps as f64 / span as f64 * 100.0,
        e.dropped["/ati/wrench"]
    );
    assert_eq!(got + gaps, span, "every missing sequence number is a gap");
    assert_eq!(
        e.dropped["/ati/wrench"], 0,
        "the recorder itself lost nothing"
    );
    let frac = gaps as f64 / span as f64;
    assert!((0.03..0.07).contains(&frac), "loss {frac}");
    // The driver's counter agrees with the gaps (up to losses detected at the episode's
    // edges, where the counter is read by the recorder a little after the sample).
    assert!(
        lost.abs_diff(gaps) <= 3,
        "status lost {lost} vs gaps {gaps}"
    );
    assert!(
        device_lost.abs_diff(gaps) <= 3,
        "device_lost {device_lost} vs gaps {gaps}"
    );

    // The arm: 5 % of the streamer's datagrams (arm and jaw alike) dropped. What was
    // recorded plus what daq counts as lost (Timestamp gaps) is what the streamer sent
    // at 100 Hz over the episode; session.json and the file's metadata agree.
    let psm_got = scan.counts()["/psm1/measured_js"];
    let psm_lost: u64 = scan.metadata(rec::META_EPISODE).unwrap()["device_lost:/psm1/measured_js"]
        .parse()
        .unwrap();
    assert_eq!(e.device_lost["/psm1/measured_js"], psm_lost);
    let sent = (e.duration_s * 100.0).round() as u64;
    let share = psm_lost as f64 / (psm_got + psm_lost) as f64;
    println!(
        "psm1: {psm_got} recorded + {psm_lost} lost ({:.2} %) against {sent} sent in {:.2} s",
        share * 100.0,
        e.duration_s
    );
    assert!(
        // Within 1 %: gaps at the episode's edges fall on one side or the other.
        (psm_got + psm_lost).abs_diff(sent) <= sent / 100,
        "{psm_got} + {psm_lost} vs {sent}"
    );
    assert!((0.02..0.09).contains(&share), "psm loss {share}");
    // The other arm had no fault; a simulator starved of CPU (tests run beside each
    // other) skips a tick now and then, which is a real gap in what it sent.
    let clean_lost = e.device_lost["/psm2/measured_js"];
    assert!(clean_lost <= sent / 100, "the clean arm lost {clean_lost}");
    remove_rings(&session);
}

/// A network that swaps neighbouring F/T datagrams: every record that arrives is kept
/// (9.1 % were thrown away when only in-order records were accepted), none is counted
/// lost, and the file's wrench count is the sequence span.
#[test]
fn reordered_ft_datagrams_are_all_kept() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = TempDir::new("reorder");
    let session = session_name("reorder");
    let mut child = sim_daq(&out.0, &session, &[]);
    let dir = out.0.join(&session);
    let sock = dir.join("control.sock");
    wait_for(&sock, 20);
    let rings: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("rings.json")).unwrap()).unwrap();
    let control = rings["sim_control"].as_str().unwrap().to_owned();
    assert_eq!(
        post(
            &control,
            "/faults",
            r#"{"device":"ati","reorder":0.1,"seed":5}"#
        ),
        200
    );
    std::thread::sleep(Duration::from_millis(300));
    assert!(ask(&sock, "start").starts_with("ok"));
    std::thread::sleep(Duration::from_secs(4));
    assert!(ask(&sock, "stop").starts_with("ok"));
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(ask(&sock, "quit"), "ok quitting");
    assert!(child.0.wait().unwrap().success());
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    let e = &idx.episodes[0];
    let scan = recover::scan(&std::fs::read(dir.join(&e.file)).unwrap());
    let st: Vec<AtiStatus> = scan
        .messages
        .iter()
        .filter(|m| m.topic == "/ati/status")
        .map(|m| decode(&m.data))
        .collect();
    let (first, last) = (st[0].clone(), st.last().unwrap().clone());
    let span = (last.rdt_sequence - first.rdt_sequence) as u64;
    let got = scan.counts()["/ati/wrench"];
    let dropped = last.out_of_order - first.out_of_order;
    println!(
        "10 % reordered: span {span}, {got} recorded, device_lost {}, out of order dropped \
         {dropped}",
        e.device_lost["/ati/wrench"]
    );
    // A record or two at the episode's edges falls on either side of it.
    assert!(got.abs_diff(span) <= 3, "{got} recorded vs span {span}");
    assert!(e.device_lost["/ati/wrench"] <= 2, "{:?}", e.device_lost);
    assert_eq!(dropped, 0, "records that arrived were thrown away");
    remove_rings(&session);
}

/// Per stream, `session.json` and the file's metadata say how much of the episode it
/// covered, how many duplicates daq dropped, and how many frames the camera skipped
/// (by its own clock: it has no sequence number for `device_lost`). A camera that stops mid-episode
/// shows it in its coverage and `host validate` refuses the episode.
#[test]
fn each_stream_reports_its_coverage_duplicates_and_lost_frames() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = TempDir::new("health");
    let session = session_name("health");
    let mut child = sim_daq(&out.0, &session, &[]);
    let dir = out.0.join(&session);
    let sock = dir.join("control.sock");
    wait_for(&sock, 20);
    let rings: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("rings.json")).unwrap()).unwrap();
    let control = rings["sim_control"].as_str().unwrap().to_owned();
    for (device, fault) in [
        ("ati", r#""duplicate":0.05,"seed":6"#),
        ("psm1", r#""duplicate":0.05,"seed":7"#),
        ("camera", r#""loss":0.1,"seed":8"#),
    ] {
        let body = format!(r#"{{"device":"{device}",{fault}}}"#);
        assert_eq!(post(&control, "/faults", &body), 200, "{body}");
    }
    std::thread::sleep(Duration::from_millis(300));
    assert!(ask(&sock, "start").starts_with("ok"));
    std::thread::sleep(Duration::from_secs(4));
    // The camera stops 4 s into a 6 s episode.
    let stop = r#"{"device":"camera","stopped":true,"seed":8}"#;
    assert_eq!(post(&control, "/faults", stop), 200);
    std::thread::sleep(Duration::from_secs(2));
    assert!(ask(&sock, "stop").starts_with("ok"));
    assert_eq!(ask(&sock, "quit"), "ok quitting");
    assert!(child.0.wait().unwrap().success());
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    let e = &idx.episodes[0];
    let scan = recover::scan(&std::fs::read(dir.join(&e.file)).unwrap());
    let meta = scan.metadata(rec::META_EPISODE).unwrap();
    println!("streams {:#?}\ndevice_lost {:?}", e.streams, e.device_lost);
    let h = |s: &str| {
        e.streams
            .get(s)
            .copied()
            .unwrap_or_else(|| panic!("no {s}"))
    };
    // Duplicates: 5 % of 800 F/T datagrams/s and of 100 arm datagrams/s over 6 s, and
    // none on the arm without a fault. The file says what session.json says.
    let (ati, psm1, psm2) = (
        h("/ati/wrench"),
        h("/psm1/measured_js"),
        h("/psm2/measured_js"),
    );
    assert!((120..=360).contains(&ati.duplicates), "{ati:?}");
    assert!((10..=60).contains(&psm1.duplicates), "{psm1:?}");
    assert_eq!(psm2.duplicates, 0);
    assert_eq!(meta["duplicates:/ati/wrench"], ati.duplicates.to_string());
    assert_eq!(meta["foreign:/psm1/measured_js"], "0");
    // Skipped frames: the 10 % dropped at the source, at least (a debug build's
    // renderer under a loaded machine also falls short of 30 Hz, which is skipping too).
    // Received and skipped together are what 30 Hz gives over the span of the frames.
    let cam = h("/camera/left");
    let got = scan.counts()["/camera/left/image/compressed"];
    let due = got + cam.skipped;
    println!("camera: {got} frames recorded, {} skipped", cam.skipped);
    assert!(cam.skipped * 100 >= due * 5, "{cam:?}: {got} received");
    let span = cam.last_s.unwrap() - cam.first_s.unwrap();
    assert!(
        (due as f64 - span * 30.0).abs() <= span * 30.0 * 0.1 + 2.0,
        "{due} in {span} s"
    );
    assert_eq!(meta["skipped:/camera/left"], cam.skipped.to_string());
    // Coverage: the F/T to the end; the camera stopped near 4 s of 6.
    let (first, last) = (ati.first_s.unwrap(), ati.last_s.unwrap());
    assert!(
        first < 0.05 && last > e.duration_s - 0.05,
        "{ati:?} of {}",
        e.duration_s
    );
    let cam_last = cam.last_s.unwrap();
    assert!((3.5..4.8).contains(&cam_last), "{cam:?}");
    assert!(meta["coverage:/camera/left"].ends_with(&format!("{cam_last:.3}")));
    // /diagnostics (once a second) carries every F/T counter, implausible and resyncs
    // included; its duplicates count reaches what the episode says.
    use schemas::msgs::diagnostic_msgs::DiagnosticArray;
    let diag: Vec<DiagnosticArray> = scan
        .messages
        .iter()
        .filter(|m| m.topic == "/diagnostics")
        .map(|m| decode(&m.data))
        .collect();
    let last = diag.last().expect("a /diagnostics message");
    let ft = last
        .status
        .iter()
        .find(|s| s.name.contains("/ati/wrench"))
        .unwrap_or_else(|| panic!("no F/T status in {last:?}"));
    let key = |k: &str| -> u64 {
        ft.values
            .iter()
            .find(|v| v.key == k)
            .unwrap_or_else(|| panic!("no {k} in {:?}", ft.values))
            .value
            .parse()
            .unwrap()
    };
    for k in ["implausible", "resyncs", "foreign", "late", "out_of_order"] {
        key(k);
    }
    let d = key("duplicates");
    assert!(
        d >= ati.duplicates * 8 / 10 && d <= ati.duplicates + 200,
        "{d} vs {ati:?}"
    );
    // host's validation names the camera's coverage and loss, and the duplicates.
    let found =
        host::check::validate_paths(std::slice::from_ref(&dir), &Default::default()).unwrap();
    let errors: Vec<&String> = found.iter().flat_map(|f| &f.errors).collect();
    let warnings: Vec<&String> = found.iter().flat_map(|f| &f.warnings).collect();
    let has = |v: &[&String], a: &str, b: &str| v.iter().any(|l| l.contains(a) && l.contains(b));
    assert!(has(&errors, "/camera/left", "covers"), "{errors:?}");
    assert!(has(&warnings, "/camera/left", "skipped"), "{warnings:?}");
    assert!(
        has(&warnings, "/ati/wrench", "duplicated samples dropped"),
        "{warnings:?}"
    );
    remove_rings(&session);
}

/// A rig whose process is not scheduled for a while (a busy CI machine stalled a whole
/// VM; here SIGSTOP) loses the arm samples of the stall, as a late dVRK would, and never
/// sends one twice: the simulated streamer's catch-up wakes once read the same physics
/// tick, and an arm with no fault counted 26 duplicates over eight 40 ms stalls.
#[test]
fn a_stalled_rig_loses_arm_samples_and_repeats_none() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = TempDir::new("stall");
    let session = session_name("stall");
    let (mut child, dir, sock) = sim_episode(&out.0, &session, &[]);
    let pid = child.0.id() as i32;
    for _ in 0..8 {
        std::thread::sleep(Duration::from_millis(400));
        assert_eq!(unsafe { libc::kill(pid, libc::SIGSTOP) }, 0);
        std::thread::sleep(Duration::from_millis(40));
        assert_eq!(unsafe { libc::kill(pid, libc::SIGCONT) }, 0);
    }
    std::thread::sleep(Duration::from_millis(400));
    assert!(ask(&sock, "stop").starts_with("ok"));
    assert_eq!(ask(&sock, "quit"), "ok quitting");
    assert!(child.0.wait().unwrap().success());
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    let e = &idx.episodes[0];
    println!("device_lost {:?}", e.device_lost);
    for arm in ["/psm1/measured_js", "/psm2/measured_js"] {
        let h = e.streams[arm];
        assert_eq!(h.duplicates, 0, "{arm}: {h:?}");
        // 8 stalls of 4 periods each, less what a late wake still catches.
        let lost = e.device_lost[arm];
        assert!((8..=48).contains(&lost), "{arm}: {lost} lost");
    }
    remove_rings(&session);
}

/// Ctrl-Z without the monitor (SIGTSTP) does not suspend daq. A stopped recorder loses
/// the devices' data, and a stop and continue ends RustDDS's event loops (their poll
/// returns EINTR; measured: the ROS 2 arms then stayed silent for the rest of the
/// session). The arms stream on through three of them, and the episode has their
/// samples to its end.
#[test]
fn ctrl_z_does_not_suspend_a_recording_over_ros2() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = TempDir::new("tstp");
    let session = session_name("tstp");
    let (mut child, dir, sock) =
        sim_episode(&out.0, &session, &["--sim-arms", "ros2", "--no-camera"]);
    let pid = child.0.id() as i32;
    for _ in 0..3 {
        std::thread::sleep(Duration::from_millis(300));
        assert_eq!(unsafe { libc::kill(pid, libc::SIGTSTP) }, 0);
    }
    // The process state (proc(5): the field after the name) is not T, stopped.
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let state = stat.rsplit_once(") ").unwrap().1.chars().next().unwrap();
    assert_ne!(state, 'T', "daq was suspended: {stat}");
    // Recording goes on after the signals.
    std::thread::sleep(Duration::from_millis(1500));
    assert!(ask(&sock, "stop").starts_with("ok"));
    assert_eq!(ask(&sock, "quit"), "ok quitting");
    assert!(child.0.wait().unwrap().success());
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    let e = &idx.episodes[0];
    for arm in ["/psm1/measured_js", "/psm2/measured_js"] {
        let n = e.messages[arm] as f64;
        let h = e.streams[arm];
        println!("{arm}: {n} in {:.2} s, {h:?}", e.duration_s);
        assert!(
            n >= 0.9 * 100.0 * e.duration_s,
            "{arm}: {n} in {} s",
            e.duration_s
        );
        // Samples to the episode's end, not up to the first Ctrl-Z.
        let last = h.last_s.unwrap();
        assert!(last >= e.duration_s - 0.1, "{arm}: last sample at {last} s");
    }
    remove_rings(&session);
}
