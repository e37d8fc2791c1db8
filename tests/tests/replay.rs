//! The replay check end to end: `daq record --sim` records one demonstration by the
//! scripted expert, a second `daq record --sim --no-expert` session seeded like it
//! takes the replay, and `policy::replay` sends the demonstration's recorded actions
//! through the runner and daq's command path; the simulator judges the replay at the
//! stop. A replay session at the wrong seed is refused.
//!
//! Whether the replay *succeeds* is the release-build check (`scripts/experiment
//! --replay`, docs/experiment/replay.md): a debug build on a shared 2-core machine
//! renders the cameras too slowly for the runner's watchdogs, so this test relaxes them
//! (as closed_loop.rs does) and asserts the loop, not the verdict.

use policy::replay::{load_demos, replays, ReplayOptions};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::time::Duration;

const DAQ: &str = env!("CARGO_BIN_EXE_forceact-daq");

struct Reap(Child);

impl Drop for Reap {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn daq(args: &[&str], out: &Path, session: &str) -> Command {
    let mut c = Command::new(DAQ);
    c.arg("record")
        .args(args)
        .args([
            "--session",
            session,
            "--out",
            out.to_str().unwrap(),
            "--no-tui",
        ])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    c
}

/// Ends a daq session through its socket (its rings go with it) and waits for it.
fn quit(session_dir: &Path, daq: &mut Reap) {
    let ctl = policy::rollout::DaqControl::connect(session_dir, Duration::from_secs(5)).unwrap();
    assert!(ctl.send("quit").unwrap().starts_with("ok"));
    assert!(daq.0.wait().unwrap().success());
}

fn relaxed(session: &str) -> policy::runner::RunConfig {
    let mut cfg = policy::runner::default_config(session, &daq::ring::default_dir(), (64, 48));
    cfg.safety.stale_camera_ms = 2_000.0;
    cfg.safety.stale_joints_ms = 2_000.0;
    cfg.safety.stale_force_ms = 2_000.0;
    cfg.safety.stale_target_ms = 5_000.0;
    cfg.safety.force_limit_n = 10.0;
    cfg.deadline_grace = u32::MAX;
    cfg.warmup_timeout = Duration::from_secs(30);
    cfg
}

#[test]
fn a_demonstration_replays_through_the_runner_on_its_own_seed() {
    let out = tempfile::tempdir().unwrap();
    let pid = std::process::id();
    let demos = format!("rdemo{pid}");
    let o = daq(
        &[
            "--sim",
            "--episodes",
            "1",
            "--duration",
            "10",
            "--seed",
            "31",
        ],
        out.path(),
        &demos,
    )
    .output()
    .unwrap();
    assert!(
        o.status.success(),
        "daq: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let demo_dir: PathBuf = out.path().join(&demos);
    let loaded = load_demos(std::slice::from_ref(&demo_dir), None).unwrap();
    assert_eq!(loaded.len(), 1);
    let d = &loaded[0];
    assert_eq!((d.seed, d.episode), (31, 0), "the seed from forceact.world");
    assert_eq!(d.ranges, Some(schemas::sim_api::Ranges::default()));
    assert!(
        d.actions.len() > 10 && d.duration_s > 5.0,
        "{}",
        d.duration_s
    );

    // A replay session past the demonstration's seed is refused, naming the fix.
    let wrong = format!("rwrong{pid}");
    let mut wrong_daq = Reap(
        daq(
            &["--sim", "--no-expert", "--seed", "32"],
            out.path(),
            &wrong,
        )
        .spawn()
        .unwrap(),
    );
    let opts = ReplayOptions {
        session_dir: out.path().join(&wrong),
        margin_s: 0.5,
        chunk: 20,
    };
    let stop = AtomicBool::new(false);
    let e = replays(&loaded, &relaxed(&wrong), &opts, &stop, |_| {}).unwrap_err();
    let e = format!("{e:#}");
    assert!(e.contains("past the demonstration's seed 31"), "{e}");
    assert!(e.contains("--seed"), "{e}");
    quit(&opts.session_dir, &mut wrong_daq);

    // Seeded one below: the first episode (seed 30) is skipped, the second replayed.
    let rep = format!("rrep{pid}");
    let mut daq_rep = Reap(
        daq(&["--sim", "--no-expert", "--seed", "30"], out.path(), &rep)
            .spawn()
            .unwrap(),
    );
    let opts = ReplayOptions {
        session_dir: out.path().join(&rep),
        ..opts
    };
    let mut seen = Vec::new();
    let results = replays(&loaded, &relaxed(&rep), &opts, &stop, |r| {
        seen.push(r.replay)
    })
    .unwrap();
    assert_eq!(seen, [0]);
    let r = &results[0];
    eprintln!("replay: {}", serde_json::to_string(r).unwrap());
    assert_eq!((r.seed, r.episode), (31, Some(1)));
    let o = r
        .outcome
        .as_ref()
        .expect("the judge's outcome in the stop reply");
    // The recorded actions moved the arm (the expert travels well over 5 mm).
    assert!(o.max_travel_mm > 20.0, "{o:?}");
    assert!(r.runner.observations > 0 && r.runner.commands > 0, "{r:?}");
    quit(&opts.session_dir, &mut daq_rep);
    let idx: schemas::recording::SessionIndex =
        serde_json::from_slice(&std::fs::read(opts.session_dir.join("session.json")).unwrap())
            .unwrap();
    let labels: Vec<_> = idx.episodes.iter().map(|e| e.label).collect();
    assert_eq!(
        labels[0],
        schemas::recording::Label::Discarded,
        "{labels:?}"
    );
}
