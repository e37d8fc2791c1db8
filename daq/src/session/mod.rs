//! A recording session: episodes started, stopped, discarded and labelled from the
//! keyboard (the monitor), the control socket or stdin ([`control`]), or on a schedule
//! (`--episodes N --duration S`). Files: `<out>/<session>/<session>_epNNNN.mcap`, the
//! index `session.json` ([`index`]), `rings.json` (ring paths for other processes),
//! `control.sock`.
//!
//! Labels: `success`/`failure` while recording label the running episode (also written
//! into its file); after a stop they label the last episode (in `session.json`, which
//! is the authority for labels). `discard` while recording stops the episode and marks
//! it discarded; after a stop it marks the last one. Files are never deleted.
//!
//! With the simulated rig, every start also starts a simulator episode (seeded by the
//! episode number, on the chosen material) and, unless `--no-expert`, runs the scripted
//! expert in a thread; at the stop the simulator's judge labels the episode (the
//! operator can still relabel it). Without the expert something else drives the arms
//! through the command ring: a policy rollout is judged like a demonstration.

pub mod control;
pub mod hooks;
pub mod index;

use crate::config::RigConfig;
use crate::live::Live;
use crate::recorder::{Event, Recorder};
use crate::rig::Rig;
use anyhow::Context;
use hooks::EpisodeHooks;
use mcap::records::Metadata;
use schemas::clock::{mono_now_ns, wall_now_ns, WallOffset};
use schemas::control::{Command, Reply, SessionState, Status, StreamStatus};
use schemas::recording::{self as rec, EpisodeEntry, Label, SessionIndex};
use schemas::sim_api::{EpisodeSpec, Outcome};
use schemas::{EpisodeEvent, EpisodeEventKind};
use std::collections::BTreeMap;
use std::io::Write;
use std::os::unix::fs::PermissionsExt;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// How the session runs.
#[derive(Clone, Debug)]
pub struct SessionOptions {
    pub session: String,
    pub dir: PathBuf,
    pub operator: String,
    pub tissue: String,
    pub rig_name: String,
    pub rig_toml: String,
    /// Unattended: this many episodes, then quit.
    pub episodes: Option<u32>,
    pub duration_s: f64,
    pub pause_s: f64,
    /// With a simulated world: episode k is `world_spec` with seed `world_spec.seed + k`.
    pub world_spec: EpisodeSpec,
    pub tui: bool,
    pub stdin_commands: bool,
}

/// The software version written into recordings.
pub fn software_version() -> String {
    format!("forceact-daq {}", env!("CARGO_PKG_VERSION"))
}

enum State {
    Idle,
    Recording {
        episode: u32,
        start: u64,
        label: Label,
    },
    /// Stopped; waiting for the recorder to close the file.
    Closing {
        episode: u32,
        discard: bool,
        label: Label,
        /// The simulated world's verdict at the stop.
        outcome: Option<Box<Outcome>>,
    },
}

/// Runs the session until quit (or the schedule ends). Returns the final index. `world`:
/// the simulated world's episode hooks, when the rig is simulated.
pub fn run(
    cfg: &RigConfig,
    mut rig: Rig,
    opts: SessionOptions,
    world: Option<Box<dyn EpisodeHooks>>,
    live: Arc<Mutex<Live>>,
) -> anyhow::Result<SessionIndex> {
    let dir = opts.dir.clone();
    std::fs::create_dir_all(&dir).with_context(|| {
        format!(
            "cannot create the session folder {}; check session.output_dir / --out",
            dir.display()
        )
    })?;
    if dir.join(rec::SESSION_INDEX).exists() {
        anyhow::bail!(
            "session {} already exists in {}; choose another --session name",
            opts.session,
            dir.display()
        );
    }
    // A folder made earlier (by the monitor's log, or by hand) gets the mode daq gives
    // its own: the owner's and the group's, nobody else's.
    // With a lab group the folder is the group's and setgid, so every file daq writes in
    // it (0640 by the umask) is readable by the group and nobody else.
    let mode = match &cfg.session.group {
        Some(g) => {
            std::os::unix::fs::chown(&dir, None, Some(g.gid)).with_context(|| {
                format!(
                    "cannot give the session folder {} to group {}",
                    dir.display(),
                    g.name
                )
            })?;
            0o2750
        }
        None => 0o750,
    };
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(mode))
        .with_context(|| format!("cannot restrict the session folder {}", dir.display()))?;
    let wall = WallOffset::measure();
    let mut idx = SessionIndex {
        session: opts.session.clone(),
        operator: opts.operator.clone(),
        tissue: opts.tissue.clone(),
        software_version: software_version(),
        created_ns: wall_now_ns(),
        episodes: Vec::new(),
        log_lines_dropped: crate::logging::dropped_lines(),
    };
    index::write_atomic(&dir, &idx).with_context(|| format!("writing {}", dir.display()))?;
    std::fs::write(
        dir.join("rings.json"),
        serde_json::to_string_pretty(&rig.rings_json())? + "\n",
    )
    .context("writing rings.json")?;

    let (ev_tx, ev_rx) = std::sync::mpsc::channel::<Event>();
    let mut recorder = Recorder::start(
        &rig,
        cfg.recorder.clone(),
        wall,
        dir.clone(),
        live.clone(),
        ev_tx,
    )
    .context("cannot start the recorder thread")?;

    let (tx, rx) = std::sync::mpsc::channel::<control::Request>();
    let sock = dir.join("control.sock");
    control::serve_socket(&sock, tx.clone(), cfg.session.group.clone()).with_context(|| {
        format!(
            "cannot serve the control socket {}; is another daq using this session folder?",
            sock.display()
        )
    })?;
    if opts.stdin_commands {
        control::serve_stdin(tx.clone());
    }
    control::serve_signals(tx.clone()).context("cannot install the signal handlers")?;
    let done = Arc::new(AtomicBool::new(false));
    let tui = if opts.tui {
        let (l, t, d) = (live.clone(), tx.clone(), done.clone());
        Some(std::thread::spawn(move || crate::monitor::run_tui(l, t, d)))
    } else {
        None
    };
    {
        let mut l = live.lock().unwrap_or_else(|e| e.into_inner());
        l.session = opts.session.clone();
        l.session_dir = dir.display().to_string();
        l.state = SessionState::Idle;
        l.command_ring = rig.command_ring.display().to_string();
        l.unattended = opts.episodes.is_some();
    }
    tracing::info!(
        "session {} in {}; control socket {}; runner command ring {}",
        opts.session,
        dir.display(),
        sock.display(),
        rig.command_ring.display()
    );

    let mut ctl = Controller {
        world,
        opts,
        cfg,
        wall,
        state: State::Idle,
        idx: &mut idx,
        episode_ring: rig.episode.take(),
        next_episode: 0,
        live: live.clone(),
        recorder: &recorder,
        rig: &rig,
        next_auto: mono_now_ns() + 500_000_000,
        quit: false,
        errors: Vec::new(),
    };
    let r = ctl.main_loop(&rx, &ev_rx);
    let errors = std::mem::take(&mut ctl.errors);
    drop(ctl);
    done.store(true, Ordering::Relaxed);
    if let Some(t) = tui {
        join_monitor(t);
    }
    recorder.shutdown();
    let _ = std::fs::remove_file(&sock);
    rig.stop_drivers();
    r?;
    if let Some(first) = errors.first() {
        anyhow::bail!(
            "{} error(s) during the session, the first: {first}",
            errors.len()
        );
    }
    Ok(idx)
}

/// Waits for the monitor thread, at most half a second (it sees `done` within one
/// 100 ms poll and a draw). When the terminal has gone away (the SIGHUP that ended the
/// session), crossterm 0.28's reader loops on the dead tty inside `event::poll` and
/// never returns; joining it would leave daq spinning a core with the recorder and the
/// drivers never shut down. It is left to end with the process instead.
fn join_monitor(t: std::thread::JoinHandle<std::io::Result<()>>) {
    let until = std::time::Instant::now() + std::time::Duration::from_millis(500);
    while !t.is_finished() && std::time::Instant::now() < until {
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    if t.is_finished() {
        let _ = t.join();
    } else {
        tracing::warn!("the monitor did not stop (its terminal is gone?); closing without it");
    }
}

struct Controller<'a> {
    opts: SessionOptions,
    cfg: &'a RigConfig,
    wall: WallOffset,
    state: State,
    idx: &'a mut SessionIndex,
    episode_ring: Option<crate::ring::Producer<EpisodeEvent>>,
    next_episode: u32,
    world: Option<Box<dyn EpisodeHooks>>,
    live: Arc<Mutex<Live>>,
    recorder: &'a Recorder,
    rig: &'a Rig,
    next_auto: u64,
    quit: bool,
    /// Errors to report when the session ends (the session itself goes on).
    errors: Vec<String>,
}

impl Controller<'_> {
    fn main_loop(
        &mut self,
        rx: &Receiver<control::Request>,
        ev: &Receiver<Event>,
    ) -> anyhow::Result<()> {
        let mut next_line = mono_now_ns() + 1_000_000_000;
        loop {
            match rx.recv_timeout(Duration::from_millis(20)) {
                Ok((cmd, reply)) => {
                    let answer = self.handle(cmd);
                    match reply {
                        Some(r) => {
                            let _ = r.send(answer);
                        }
                        None => self.message(&answer.text()),
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => self.quit = true,
            }
            while let Ok(e) = ev.try_recv() {
                self.closed(e)?;
            }
            let now = mono_now_ns();
            self.schedule(now);
            self.update_live(now);
            if !self.opts.tui && now >= next_line {
                next_line = now + 1_000_000_000;
                let line = self
                    .live
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .status_line();
                tracing::info!("{line}");
            }
            if !self.rig.drivers_running() && matches!(self.state, State::Recording { .. }) {
                self.message("a driver thread stopped (see the log); stopping the episode");
                self.handle(Command::Stop);
            }
            if self.quit && matches!(self.state, State::Idle) {
                self.finish_world();
                return Ok(());
            }
        }
    }

    fn schedule(&mut self, now: u64) {
        let Some(n) = self.opts.episodes else { return };
        match self.state {
            State::Idle if !self.quit => {
                if self.next_episode >= n {
                    self.quit = true;
                } else if now >= self.next_auto {
                    let a = self.handle(Command::Start);
                    self.message(&a.text());
                    if !a.ok {
                        self.quit = true;
                    }
                }
            }
            State::Recording { start, .. } => {
                let due = start + (self.opts.duration_s * 1e9) as u64;
                // With the expert, an episode holds the whole retraction: it runs past
                // --duration until the script ends (at most EXPERT_GRACE_S more).
                let expert_busy = self.world.as_ref().is_some_and(|w| w.busy())
                    && now < due + (EXPERT_GRACE_S * 1e9) as u64;
                if now >= due && !expert_busy {
                    let a = self.handle(Command::Stop);
                    self.message(&a.text());
                    self.next_auto = now + (self.opts.pause_s * 1e9) as u64;
                }
            }
            _ => {}
        }
    }

    fn message(&self, m: &str) {
        if m.starts_with("error") {
            tracing::error!("{m}");
        } else {
            tracing::info!("{m}");
        }
        self.live.lock().unwrap_or_else(|e| e.into_inner()).message = m.to_owned();
    }

    fn update_live(&self, now: u64) {
        let mut l = self.live.lock().unwrap_or_else(|e| e.into_inner());
        l.episodes_done = self.idx.episodes.len() as u32;
        match self.state {
            State::Idle => {
                l.state = SessionState::Idle;
            }
            State::Recording { episode, start, .. } => {
                l.state = SessionState::Recording;
                l.episode = Some(episode);
                l.episode_since_s = now.saturating_sub(start) as f64 / 1e9;
            }
            State::Closing { .. } => l.state = SessionState::Closing,
        }
        if let Some(e) = self.idx.episodes.last() {
            l.last_label = format!("ep {} {}", e.episode, e.label.as_str());
        }
    }

    fn event(&mut self, episode: u32, kind: EpisodeEventKind) {
        if let Some(r) = &mut self.episode_ring {
            r.push(&EpisodeEvent {
                t_mono_ns: mono_now_ns(),
                episode,
                kind: kind as u32,
            });
        }
    }

    fn handle(&mut self, cmd: Command) -> Reply {
        match (cmd, &self.state) {
            (Command::Toggle, State::Idle) => self.handle(Command::Start),
            (Command::Toggle, State::Recording { .. }) => self.handle(Command::Stop),
            (Command::Toggle, State::Closing { .. }) => {
                Reply::error("the last episode is still closing")
            }
            (Command::Start, State::Idle) => {
                if self.quit {
                    return Reply::error("the session is ending");
                }
                self.start()
            }
            (Command::Start, _) => Reply::error("an episode is already running; stop it first"),
            (Command::Stop, State::Recording { .. }) => self.stop(false),
            (Command::Stop, _) => Reply::error("no episode is running"),
            (Command::Discard, State::Recording { .. }) => self.stop(true),
            (Command::Success | Command::Failure | Command::Discard, State::Closing { .. }) => {
                let l = label_of(cmd);
                let mut ep = None;
                if let State::Closing {
                    label,
                    discard,
                    episode,
                    ..
                } = &mut self.state
                {
                    if l == Label::Discarded {
                        *discard = true;
                    } else {
                        *label = l;
                    }
                    ep = Some(*episode);
                }
                Reply {
                    episode: ep,
                    label: Some(l),
                    ..Reply::ok(format!("label {} (episode closing)", l.as_str()))
                }
            }
            (Command::Success | Command::Failure, State::Recording { episode, .. }) => {
                let ep = *episode;
                let l = label_of(cmd);
                if let State::Recording { label, .. } = &mut self.state {
                    *label = l;
                }
                self.event(ep, kind_of(cmd));
                Reply {
                    label: Some(l),
                    ..Reply::ok(format!("episode {ep} labelled {}", l.as_str())).episode(ep)
                }
            }
            (Command::Success | Command::Failure | Command::Discard, State::Idle) => {
                self.relabel_last(label_of(cmd))
            }
            (Command::Status, _) => self.status(),
            (Command::Quit, State::Recording { .. }) => {
                self.quit = true;
                let a = self.stop(false);
                Reply {
                    message: format!("quitting after this episode ({})", a.text()),
                    ..a
                }
            }
            (Command::Quit, _) => {
                self.quit = true;
                Reply::ok("quitting")
            }
        }
    }

    /// Labels the last episode after its stop (`session.json` is the authority).
    fn relabel_last(&mut self, l: Label) -> Reply {
        let Some(e) = self.idx.episodes.last_mut() else {
            return Reply::error("no episode recorded yet");
        };
        e.label = l;
        let ep = e.episode;
        self.idx.log_lines_dropped = crate::logging::dropped_lines();
        if let Err(err) = index::write_atomic(&self.opts.dir, self.idx) {
            return Reply::error(format!("cannot rewrite the session index: {err}"));
        }
        Reply {
            label: Some(l),
            ..Reply::ok(format!("episode {ep} labelled {}", l.as_str())).episode(ep)
        }
    }

    fn status(&self) -> Reply {
        let l = self.live.lock().unwrap_or_else(|e| e.into_inner()).clone();
        let streams = l
            .streams
            .iter()
            .map(|s| StreamStatus {
                name: s.name.clone(),
                rate_hz: s.rate_hz,
                expected_hz: s.expected_hz,
                recorder_lost: s.recorder_lost,
                device_lost: s.device_lost,
                rejected: s.rejected,
            })
            .collect();
        let (state, episode) = match self.state {
            State::Idle => (SessionState::Idle, None),
            State::Recording { episode, .. } => (SessionState::Recording, Some(episode)),
            State::Closing { episode, .. } => (SessionState::Closing, Some(episode)),
        };
        Reply {
            episode,
            status: Some(Status {
                state,
                episode,
                elapsed_s: l.episode_since_s,
                episodes: self.idx.episodes.len(),
                bytes_written: l.bytes_written,
                disk_free: l.disk_free,
                streams,
            }),
            ..Reply::ok(state.as_str())
        }
    }

    fn metadata(&self, episode: u32) -> Vec<Metadata> {
        let mut v = vec![
            Metadata {
                name: rec::META_SESSION.into(),
                metadata: BTreeMap::from([
                    (rec::KEY_SESSION.into(), self.opts.session.clone()),
                    (rec::KEY_EPISODE.into(), episode.to_string()),
                    (rec::KEY_OPERATOR.into(), self.opts.operator.clone()),
                    (rec::KEY_TISSUE.into(), self.opts.tissue.clone()),
                    (rec::KEY_SOFTWARE_VERSION.into(), software_version()),
                    (
                        rec::KEY_CLOCK_OFFSET_NS.into(),
                        self.wall.offset_ns.to_string(),
                    ),
                    (
                        rec::KEY_CLOCK_UNCERTAINTY_NS.into(),
                        self.wall.uncertainty_ns.to_string(),
                    ),
                    (
                        rec::KEY_CLOCK_SOURCE.into(),
                        "CLOCK_MONOTONIC+offset".into(),
                    ),
                    ("rig".into(), self.opts.rig_name.clone()),
                ]),
            },
            Metadata {
                name: rec::META_RIG.into(),
                metadata: BTreeMap::from([(rec::KEY_RIG_TOML.into(), self.opts.rig_toml.clone())]),
            },
            // The offsets already taken off this file's stamps, so that host can replace
            // them with better-measured ones (`host build --latency`).
            Metadata {
                name: schemas::latency::META_LATENCY.into(),
                metadata: self.rig.latency.to_metadata(),
            },
        ];
        if self.world.is_some() {
            // The simulated world this episode is recorded in, so that a replay or a
            // dataset can tell its seed and ranges.
            let spec = self.world_spec(episode);
            v.push(Metadata {
                name: rec::META_WORLD.into(),
                metadata: BTreeMap::from([
                    (rec::KEY_SEED.into(), spec.seed.to_string()),
                    (rec::KEY_MATERIAL.into(), spec.material.to_string()),
                    (
                        rec::KEY_RANGES.into(),
                        serde_json::to_string(&spec.ranges).unwrap_or_default(),
                    ),
                ]),
            });
        }
        if let Some(w) = &self.rig.wrench {
            let c = &w.calibration;
            v.push(Metadata {
                name: rec::META_CALIBRATION.into(),
                metadata: BTreeMap::from([
                    (rec::KEY_CPF.into(), c.counts_per_force.to_string()),
                    (rec::KEY_CPT.into(), c.counts_per_torque.to_string()),
                    (rec::KEY_FORCE_UNITS.into(), c.force_unit.clone()),
                    (rec::KEY_TORQUE_UNITS.into(), c.torque_unit.clone()),
                    (rec::KEY_CALIBRATION_SOURCE.into(), c.source.label().into()),
                ]),
            });
        }
        v
    }

    fn start(&mut self) -> Reply {
        if let Some(free) = crate::recorder::stats::disk_free(&self.opts.dir) {
            if free < self.cfg.recorder.min_free_mib.saturating_mul(1 << 20) {
                return Reply::error(format!(
                    "only {} MiB free in {} (recorder.min_free_mib = {}); free space \
                     or record elsewhere (--out)",
                    free >> 20,
                    self.opts.dir.display(),
                    self.cfg.recorder.min_free_mib
                ));
            }
        }
        self.finish_world();
        let episode = self.next_episode;
        let spec = self.world_spec(episode);
        if let Some(w) = &mut self.world {
            if let Err(e) = w.reset(&spec) {
                return Reply::error(format!("episode not started: {e}"));
            }
        }
        // Every device has delivered since the reset before the episode starts: a camera
        // pipeline can take a moment after daq starts, and a slow renderer's frame (3 fps
        // in a debug build) may still show the scene before the reset.
        if let Err(e) = self.rig.wait_streaming(STREAMING_TIMEOUT) {
            return Reply::error(format!("episode not started: {e}"));
        }
        // After the world's reset (the tool is off the tissue) and before the episode
        // starts: whoever drives the arms starts on our reply, after the tare.
        if let Err(e) = self.rig.bias_for_episode(Duration::from_secs(2)) {
            return Reply::error(format!("episode not started: {e}"));
        }
        let file = rec::episode_file_name(&self.opts.session, episode);
        let path = self.opts.dir.join(&file);
        let start = mono_now_ns();
        if let Err(e) = self
            .recorder
            .start_episode(episode, path, start, self.metadata(episode))
        {
            return Reply::error(format!("episode {episode} not started: {e}"));
        }
        self.next_episode += 1;
        self.event(episode, EpisodeEventKind::Start);
        self.state = State::Recording {
            episode,
            start,
            label: Label::Unlabelled,
        };
        if let Some(w) = &mut self.world {
            w.started(&spec);
        }
        Reply {
            file: Some(file.clone()),
            ..Reply::ok(format!("started episode {episode} -> {file}")).episode(episode)
        }
    }

    /// The simulated world's spec of `episode`: the session's, seeded per episode.
    fn world_spec(&self, episode: u32) -> EpisodeSpec {
        EpisodeSpec {
            seed: self.opts.world_spec.seed + u64::from(episode),
            ..self.opts.world_spec.clone()
        }
    }

    fn stop(&mut self, discard: bool) -> Reply {
        let State::Recording { episode, label, .. } = self.state else {
            return Reply::error("no episode is running");
        };
        let stop = mono_now_ns();
        let mut label = label;
        let mut outcome = None;
        if let (Some(w), Label::Unlabelled) = (&mut self.world, label) {
            match w.judge() {
                Ok(o) => {
                    label = if o.success {
                        Label::Success
                    } else {
                        Label::Failure
                    };
                    outcome = Some(o);
                }
                Err(e) => tracing::warn!("the simulator's judge did not answer: {e}"),
            }
        }
        if let Some(o) = &outcome {
            self.event(
                episode,
                if o.success {
                    EpisodeEventKind::LabelSuccess
                } else {
                    EpisodeEventKind::LabelFailure
                },
            );
        }
        if discard {
            self.event(episode, EpisodeEventKind::Discard);
        }
        self.event(episode, EpisodeEventKind::Stop);
        let mut extra = BTreeMap::new();
        if let Some(o) = &outcome {
            extra.insert(
                rec::KEY_OUTCOME.to_owned(),
                serde_json::to_string(o).unwrap_or_default(),
            );
        }
        self.recorder
            .stop_episode(stop, if discard { Label::Discarded } else { label }, extra);
        self.state = State::Closing {
            episode,
            discard,
            label,
            outcome: outcome.clone().map(Box::new),
        };
        let judged = outcome
            .as_ref()
            .map_or(String::new(), |o| format!(" (judge: {})", o.summary()));
        Reply {
            label: Some(if discard { Label::Discarded } else { label }),
            outcome,
            ..Reply::ok(format!(
                "{} episode {episode}{judged}",
                if discard { "discarded" } else { "stopped" }
            ))
            .episode(episode)
        }
    }

    fn closed(&mut self, e: Event) -> anyhow::Result<()> {
        let Event::Closed {
            episode,
            file,
            start_mono_ns,
            stop_mono_ns,
            messages,
            log_span_ns,
            dropped,
            jitter_us,
            device_lost,
            streams,
            error,
            ended_by,
        } = e;
        let forced = ended_by != rec::EndedBy::Operator;
        let (label, discard, outcome) = match std::mem::replace(&mut self.state, State::Idle) {
            State::Closing {
                label,
                discard,
                outcome,
                ..
            } => (label, discard, outcome.map(|o| *o)),
            State::Recording { label, .. } => (label, false, None),
            State::Idle => (Label::Unlabelled, false, None),
        };
        let entry = EpisodeEntry {
            episode,
            file: file.clone(),
            label: if discard { Label::Discarded } else { label },
            start_ns: self.wall.to_wall_ns(start_mono_ns),
            stop_ns: self.wall.to_wall_ns(stop_mono_ns),
            duration_s: stop_mono_ns.saturating_sub(start_mono_ns) as f64 / 1e9,
            messages: messages.clone(),
            log_span_ns,
            dropped: dropped.clone(),
            device_lost: device_lost.clone(),
            streams,
            ended_by,
            outcome,
        };
        self.idx.episodes.push(entry);
        let summary = serde_json::json!({
            "episode": episode, "file": file, "label": label.as_str(), "discarded": discard,
            "duration_s": stop_mono_ns.saturating_sub(start_mono_ns) as f64 / 1e9,
            "messages": messages, "dropped": dropped, "device_lost": device_lost,
            "jitter_us": jitter_us, "error": error, "forced": forced,
            "ended_by": ended_by.as_str(),
        });
        if !self.opts.tui {
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "{summary}");
            let _ = out.flush();
        }
        match &error {
            Some(err) => {
                self.message(&format!("error: episode {episode}: {err}"));
                self.errors.push(format!("episode {episode}: {err}"));
            }
            None => self.message(&format!(
                "ok episode {episode} closed: {file} ({})",
                if discard { "discarded" } else { label.as_str() }
            )),
        }
        self.idx.log_lines_dropped = crate::logging::dropped_lines();
        if let Err(err) = index::write_atomic(&self.opts.dir, self.idx) {
            let m = format!(
                "cannot rewrite the index of {}: {err}{}; the previous index and every \
                 episode file are kept, and the index is rewritten at the next change",
                self.opts.dir.display(),
                crate::recorder::episode::io_hint(&err)
            );
            self.message(&format!("error: {m}"));
            self.errors.push(m);
        }
        if forced && self.opts.episodes.is_some() {
            // The recorder ended the episode itself (disk): do not start another.
            self.quit = true;
        }
        Ok(())
    }

    /// Waits for whatever drives the simulated world (the expert) to finish.
    fn finish_world(&mut self) {
        if let Some(w) = &mut self.world {
            w.finish();
        }
    }
}

/// How long an unattended episode may run past `--duration` while the expert works.
pub const EXPERT_GRACE_S: f64 = 20.0;

/// How long an episode's start waits for every stream.
const STREAMING_TIMEOUT: Duration = Duration::from_secs(5);

fn label_of(cmd: Command) -> Label {
    match cmd {
        Command::Success => Label::Success,
        Command::Failure => Label::Failure,
        _ => Label::Discarded,
    }
}

fn kind_of(cmd: Command) -> EpisodeEventKind {
    match cmd {
        Command::Success => EpisodeEventKind::LabelSuccess,
        Command::Failure => EpisodeEventKind::LabelFailure,
        _ => EpisodeEventKind::Discard,
    }
}
