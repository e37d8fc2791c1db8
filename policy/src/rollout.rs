//! `policy rollout`: a series of rollouts, each one episode of a running `daq record`
//! session, driven through daq's control socket.
//!
//! Per rollout: wait until daq is idle, `start` an episode (on the simulated rig daq also
//! resets the world with the episode's seed and material), run the policy for a fixed
//! number of camera frames from setpoints stamped after the start, `stop` the episode,
//! and read its label from `session.json` once daq has closed the file. On the simulated
//! rig daq's judge labels it; on the real rig the operator does (`daq`'s y/n keys or
//! the socket) and the label reads `unlabelled` until then.

use crate::model::ChunkPolicy;
use crate::runner::{run, RunConfig, RunSummary};
use anyhow::{bail, Context, Result};
use schemas::clock::mono_now_ns;
use schemas::control::{Command, Reply, Request, SessionState};
use schemas::recording::{Label, SessionIndex, SESSION_INDEX};
use schemas::sim_api::Outcome;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// A client of `<session dir>/control.sock` (`schemas::control`).
pub struct DaqControl {
    path: PathBuf,
}

impl DaqControl {
    /// Waits up to `timeout` for daq to serve the socket of `session_dir`.
    pub fn connect(session_dir: &Path, timeout: Duration) -> Result<DaqControl> {
        let path = session_dir.join("control.sock");
        let deadline = Instant::now() + timeout;
        loop {
            match UnixStream::connect(&path) {
                Ok(_) => return Ok(DaqControl { path }),
                Err(e) if Instant::now() >= deadline => {
                    return Err(e).with_context(|| {
                        format!(
                            "no daq serves {}; start `daq record --out <root> --session <name>` \
                             and give --session-dir <root>/<name>",
                            path.display()
                        )
                    })
                }
                Err(_) => std::thread::sleep(Duration::from_millis(50)),
            }
        }
    }

    /// Sends one request and returns daq's typed reply (the protocol's JSON form).
    pub fn request(&self, cmd: Command) -> Result<Reply> {
        let line = serde_json::to_string(&Request { cmd })?;
        let reply = self.send(&line)?;
        serde_json::from_str(&reply)
            .with_context(|| format!("daq's reply to {cmd:?} is not a reply: {reply}"))
    }

    /// Sends one protocol line and returns daq's one reply line.
    pub fn send(&self, cmd: &str) -> Result<String> {
        let mut s = UnixStream::connect(&self.path)
            .with_context(|| format!("connecting to {}", self.path.display()))?;
        s.set_read_timeout(Some(Duration::from_secs(40)))?;
        writeln!(s, "{cmd}")?;
        let mut line = String::new();
        BufReader::new(&s)
            .read_line(&mut line)
            .with_context(|| format!("no reply to {cmd:?} from {}", self.path.display()))?;
        Ok(line.trim_end().to_owned())
    }

    /// daq's state.
    pub fn state(&self) -> Result<SessionState> {
        let reply = self.request(Command::Status)?;
        match reply.status {
            Some(s) => Ok(s.state),
            None => bail!("daq answered status without one: {}", reply.text()),
        }
    }

    /// Polls the status until daq is idle (the last episode's file closed).
    pub fn wait_idle(&self, timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        loop {
            let st = self.state()?;
            if st == SessionState::Idle {
                return Ok(());
            }
            if Instant::now() >= deadline {
                bail!("daq still {} after {timeout:?}", st.as_str());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// How a series of rollouts runs.
#[derive(Clone, Debug)]
pub struct RolloutOptions {
    /// The daq session folder (`<out>/<session>`), holding control.sock and session.json.
    pub session_dir: PathBuf,
    pub rollouts: u32,
    /// Length of one rollout, seconds (camera frames = seconds × camera rate).
    pub seconds: f64,
}

/// One rollout's result.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RolloutResult {
    pub rollout: u32,
    pub episode: Option<u32>,
    pub file: Option<String>,
    pub label: String,
    /// daq's reply to `stop`, as text.
    pub daq: String,
    /// The simulated rig's judge at the stop (`None` on a real rig).
    pub outcome: Option<Outcome>,
    pub runner: RunSummary,
}

/// Runs the rollouts one after another; `on_result` sees each as it ends.
pub fn rollouts(
    policy: &dyn ChunkPolicy,
    chunk: usize,
    base: &RunConfig,
    opts: &RolloutOptions,
    stop: &AtomicBool,
    mut on_result: impl FnMut(&RolloutResult),
) -> Result<Vec<RolloutResult>> {
    if opts.seconds.is_nan() || opts.seconds <= 0.0 {
        bail!("--seconds must be > 0");
    }
    let ctl = DaqControl::connect(&opts.session_dir, Duration::from_secs(60))?;
    let mut out = Vec::new();
    for i in 0..opts.rollouts {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        ctl.wait_idle(Duration::from_secs(60))?;
        let before = read_index(&opts.session_dir)?.map_or(0, |x| x.episodes.len());
        let t0 = mono_now_ns();
        let started = ctl.request(Command::Start)?;
        if !started.ok {
            bail!("daq refused to start rollout {i}: {}", started.message);
        }
        let mut cfg = base.clone();
        cfg.not_before_ns = t0;
        cfg.max_steps = (opts.seconds * cfg.camera_hz).round().max(1.0) as u64;
        let summary = run(policy, chunk, &cfg, stop);
        // Whatever the runner did, the episode ends here and is judged.
        let stopped = ctl.request(Command::Stop)?;
        let summary = summary.with_context(|| format!("rollout {i}: the runner failed"))?;
        ctl.wait_idle(Duration::from_secs(60))?;
        let entry = read_index(&opts.session_dir)?.and_then(|x| x.episodes.get(before).cloned());
        let r = RolloutResult {
            rollout: i,
            episode: entry.as_ref().map(|e| e.episode),
            file: entry.as_ref().map(|e| e.file.clone()),
            label: entry
                .as_ref()
                .map_or(Label::Unlabelled, |e| e.label)
                .as_str()
                .to_owned(),
            daq: stopped.text(),
            outcome: stopped.outcome,
            runner: summary,
        };
        on_result(&r);
        out.push(r);
    }
    Ok(out)
}

fn read_index(dir: &Path) -> Result<Option<SessionIndex>> {
    let p = dir.join(SESSION_INDEX);
    match std::fs::read(&p) {
        Ok(b) => {
            Ok(Some(serde_json::from_slice(&b).with_context(|| {
                format!("{} is not valid", p.display())
            })?))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", p.display())),
    }
}
