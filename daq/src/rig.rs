//! The running rig: one shared-memory ring per stream, named by session
//! (`<ring_dir>/forceact.<session>.<stream>`), and the driver threads that fill them.
//!
//! Another process (the policy runner, a second monitor) attaches to the same rings with
//! [`crate::ring::Reader::open`]; the list is written to `<session dir>/rings.json`.
//!
//! **Command path.** The runner creates and produces the command ring at
//! [`Rig::command_ring`] (`forceact.<session>.commands`, [`schemas::CommandSample`]).
//! A relay thread here watches for it, attaches when it appears (and again when the
//! runner restarts), and copies every command into an in-process ring that the dVRK
//! drivers read; each driver forwards the commands for its arm through its own
//! telemetry socket and publishes what it sent on `psmN.sent`, which the recorder
//! writes to `/psmN/servo_jp`.
//!
//! **Simulated rig.** `crate::simulated` (the `sim` feature) starts a simulator in this
//! process through [`Rig::assemble`] and hands it back as a [`SimulatedWorld`]: the same
//! drivers read it, so the data path is the real one, byte for byte. This file knows no
//! simulator.

use crate::config::{PsmEndpoint, RigConfig};
use crate::drivers::ati::{AtiDriver, AtiError, AtiStats, Calibration, TransportConfig};
use crate::drivers::dvrk::{PsmCommands, PsmConfig, PsmDriver, PsmRings, PsmStats};
use crate::drivers::DriverError;
use crate::ring::{Producer, ProducerStatus, Reader, RingError, RingHandle, ShmAccess, Start};
use schemas::latency::{Latencies, Source};
use schemas::rings::{ArmStream, Stream};
use schemas::{
    Arm, ArmStateSample, CommandSample, EpisodeEvent, JointSample, PoseSample, WrenchSample,
};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Why the rig could not start.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error(
        "cannot create the ring {path}: {source}; check that {dir} exists, is writable and \
         has space, and that no other daq runs the same session name",
        dir = path.parent().map(|p| p.display().to_string()).unwrap_or_default()
    )]
    Ring {
        path: PathBuf,
        #[source]
        source: RingError,
    },
    #[error(transparent)]
    Driver(#[from] DriverError),
    #[error(transparent)]
    Ati(#[from] AtiError),
    #[error(transparent)]
    Camera(#[from] crate::drivers::camera::CameraError),
    #[error("camera: {0}; fix the rig file")]
    CameraUrl(String),
    #[error("the simulator did not start: {0}; another program may use its ports")]
    Sim(String),
    #[error("{0}")]
    Config(#[from] crate::config::ConfigError),
}

/// The F/T stream.
pub struct WrenchStream {
    pub handle: RingHandle<WrenchSample>,
    pub stats: Arc<AtiStats>,
    pub calibration: Calibration,
    pub expected_hz: f64,
    pub frame_id: String,
    /// Where the sensor is: RDT address, CAN interface and base id, or serial port.
    pub sensor: String,
}

/// The streams of one arm.
pub struct ArmStreams {
    pub arm: Arm,
    pub measured: RingHandle<JointSample>,
    pub setpoint: RingHandle<JointSample>,
    pub state: RingHandle<ArmStateSample>,
    pub sent: RingHandle<CommandSample>,
    /// `measured_cp`, where the transport delivers it (ROS 2).
    pub pose: Option<RingHandle<PoseSample>>,
    pub stats: Arc<PsmStats>,
    pub expected_hz: f64,
    /// Where the arm is reached: the streamer socket's address, or the ROS 2 namespace
    /// and domain (the recording's hardware id).
    pub endpoint: String,
    /// The streamer transport's bound socket (where a streamer must send); `None` over
    /// ROS 2.
    pub local: Option<SocketAddr>,
}

/// One camera eye: its frame pool (a ring of frames) and what to expect of it. The
/// driver fills the pool; the recorder opens it by path.
pub struct CameraStream {
    pub eye: schemas::Eye,
    pub path: PathBuf,
    pub expected_fps: f64,
    pub frame_id: String,
    pub stats: Arc<crate::drivers::camera::CameraStats>,
    pub source: String,
}

/// The simulated world behind a simulated rig's devices (see `crate::simulated`): kept
/// alive until the drivers reading it have stopped. The rig knows only its control
/// endpoint; what it is stays with the adapter that started it.
pub struct SimulatedWorld {
    /// Its HTTP control endpoint (episodes, judge, faults).
    pub control: SocketAddr,
    /// The running simulator, dropped after the drivers.
    pub alive: Box<dyn Send>,
}

/// Counters of the command relay.
#[derive(Debug, Default)]
pub struct RelayStats {
    pub attached: AtomicBool,
    pub relayed: AtomicU64,
    pub lost: AtomicU64,
    pub attaches: AtomicU64,
}

/// A running rig. Dropping it stops the drivers (and then the simulator).
pub struct Rig {
    pub session: String,
    pub wrench: Option<WrenchStream>,
    pub arms: Vec<ArmStreams>,
    /// Camera eyes (empty until a camera driver is wired into the rig).
    pub cameras: Vec<CameraStream>,
    /// The episode-event ring (produced by the session controller).
    pub episode: Option<Producer<EpisodeEvent>>,
    pub episode_handle: RingHandle<EpisodeEvent>,
    /// Where the runner creates its command ring.
    pub command_ring: PathBuf,
    pub relay_stats: Arc<RelayStats>,
    /// Every ring this rig created: (stream, path).
    pub rings: Vec<(Stream, PathBuf)>,
    /// The latency offsets its rings take off the arrival stamps (the rig file's
    /// `latency_ms`), recorded in every episode.
    pub latency: Latencies,
    // Field order is drop order: drivers before the relay, the simulator last.
    cams: Vec<crate::drivers::camera::CameraThread>,
    ati: Option<AtiDriver>,
    psms: Vec<ArmDriver>,
    relay: Option<(Arc<AtomicBool>, JoinHandle<()>)>,
    world: Option<SimulatedWorld>,
    /// `ati.bias_each_episode`.
    bias_each_episode: bool,
    /// The F/T's ROS 2 publisher, when the rig file asks for one (`ati.ros2_topic`).
    #[cfg(feature = "ros2")]
    wrench_ros2: Option<crate::ros2_wrench::WrenchPublisher>,
}

struct Builder<'a> {
    dir: &'a Path,
    session: &'a str,
    access: ShmAccess,
    rings: Vec<(Stream, PathBuf)>,
    latency: Latencies,
}

impl Builder<'_> {
    fn create<T: schemas::Sample>(
        &mut self,
        stream: Stream,
        capacity: usize,
    ) -> Result<Producer<T>, RigError> {
        let path = stream.path(self.dir, self.session);
        let mut p =
            Producer::create(&path, capacity, self.access).map_err(|source| RigError::Ring {
                path: path.clone(),
                source,
            })?;
        p.set_latency(self.latency_of(stream));
        self.rings.push((stream, path));
        Ok(p)
    }

    /// The offset a stream's ring takes off: its device's; none for what daq or the
    /// runner stamps itself (commands sent, episode events).
    fn latency_of(&self, stream: Stream) -> u64 {
        let source = match stream {
            Stream::Wrench => Source::Ft,
            Stream::Arm(_, ArmStream::Sent) => return 0,
            Stream::Arm(schemas::Arm::Psm1, _) => Source::Psm1,
            Stream::Arm(schemas::Arm::Psm2, _) => Source::Psm2,
            Stream::Camera(_) => Source::Camera,
            _ => return 0,
        };
        self.latency.get(source)
    }

    /// One arm's rings and its driver, forwarding the relayed commands when `plan` says.
    fn arm(
        &mut self,
        cfg: &RigConfig,
        plan: ArmPlan,
        relay: &RingHandle<CommandSample>,
    ) -> Result<(ArmStreams, ArmDriver), RigError> {
        let arm = plan.transport.arm();
        let capacity = cfg
            .psm
            .iter()
            .find(|p| p.arm == arm.name())
            .map_or(1 << 12, |p| p.ring_capacity);
        let rings = PsmRings {
            measured: self.create(Stream::Arm(arm, ArmStream::Measured), capacity)?,
            setpoint: self.create(Stream::Arm(arm, ArmStream::Setpoint), capacity)?,
            state: self.create(Stream::Arm(arm, ArmStream::State), 256)?,
        };
        let sent = self.create::<CommandSample>(
            Stream::Arm(arm, ArmStream::Sent),
            cfg.commands.ring_capacity,
        )?;
        let (measured, setpoint, state, sent_h) = (
            rings.measured.handle(),
            rings.setpoint.handle(),
            rings.state.handle(),
            sent.handle(),
        );
        let commands = (plan.forward && cfg.commands.enabled).then(|| PsmCommands {
            input: relay.reader(Start::Next),
            sent,
        });
        let (drv, endpoint, pose) = match plan.transport {
            ArmTransport::Streamer(c) => {
                let d = PsmDriver::start(c, rings, commands)?;
                let e = d.local_addr().to_string();
                (ArmDriver::Streamer(d), e, None)
            }
            #[cfg(feature = "ros2")]
            ArmTransport::Ros2(c) => {
                let e = format!("ros2:/{} (domain {})", c.namespace, c.domain_id);
                // measured_cp: only this transport has it.
                let pose =
                    self.create::<PoseSample>(Stream::Arm(arm, ArmStream::Pose), capacity)?;
                let h = pose.handle();
                let d = crate::drivers::dvrk_ros2::Ros2PsmDriver::start(c, rings, pose, commands)?;
                (ArmDriver::Ros2(d), e, Some(h))
            }
        };
        let st = ArmStreams {
            arm,
            measured,
            setpoint,
            state,
            sent: sent_h,
            pose,
            stats: drv.stats().clone(),
            expected_hz: plan.expected_hz,
            endpoint,
            local: drv.local_addr(),
        };
        Ok((st, drv))
    }

    /// One camera eye's frame pool and the driver the rig file names for it.
    fn camera_eye(
        &mut self,
        c: &crate::config::CameraSection,
        eye: schemas::Eye,
        url: &str,
    ) -> Result<(CameraStream, crate::drivers::camera::CameraThread), RigError> {
        use crate::drivers::camera as cam;
        let path = Stream::Camera(eye).path(self.dir, self.session);
        let mut pool = crate::ring::FrameProducer::<schemas::FrameMeta>::create(
            &path,
            c.slots,
            c.max_frame_kib * 1024,
            self.access,
        )
        .map_err(|source| RigError::Ring {
            path: path.clone(),
            source,
        })?;
        pool.set_latency(self.latency_of(Stream::Camera(eye)));
        self.rings.push((Stream::Camera(eye), path.clone()));
        let t = match c.driver.as_str() {
            "v4l2" => {
                let mut vc = cam::v4l2::V4l2Config::new(eye, url, c.width, c.height);
                vc.fps = c.fps.round().max(1.0) as u32;
                cam::v4l2::start(vc, pool)?
            }
            #[cfg(feature = "gstreamer")]
            "gstreamer" => cam::gstreamer::start(cam::gstreamer::GstConfig::new(eye, url), pool)?,
            _ => {
                let (addr, http_path) =
                    crate::config::parse_http_url(url).map_err(RigError::CameraUrl)?;
                cam::mjpeg_http::start(
                    cam::mjpeg_http::MjpegHttpConfig::new(eye, addr, http_path),
                    pool,
                )?
            }
        };
        let st = CameraStream {
            eye,
            path,
            expected_fps: c.fps,
            frame_id: match eye {
                schemas::Eye::Left => "camera_left".into(),
                schemas::Eye::Right => "camera_right".into(),
            },
            stats: t.stats().clone(),
            source: url.to_owned(),
        };
        Ok((st, t))
    }

    /// The F/T ring and its driver (tared at start when the rig file asks).
    fn wrench(
        &mut self,
        tc: TransportConfig,
        sec: &crate::config::AtiSection,
    ) -> Result<(WrenchStream, AtiDriver), RigError> {
        let ring = self.create::<WrenchSample>(Stream::Wrench, sec.ring_capacity)?;
        let handle = ring.handle();
        let drv = AtiDriver::start(tc, ring)?;
        if sec.bias_at_start {
            drv.request_bias();
        }
        let st = WrenchStream {
            handle,
            stats: drv.stats().clone(),
            calibration: drv.calibration().clone(),
            expected_hz: sec.rate_hz,
            frame_id: sec.frame_id.clone(),
            sensor: drv.endpoint().to_owned(),
        };
        Ok((st, drv))
    }
}

/// The command relay's thread: the runner's ring at `path` into the drivers' ring.
fn start_relay(
    path: PathBuf,
    out: Producer<CommandSample>,
    st: Arc<RelayStats>,
) -> Result<(Arc<AtomicBool>, JoinHandle<()>), RigError> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    let t = std::thread::Builder::new()
        .name("cmd-relay".into())
        .spawn(move || relay_loop(&path, out, &s, &st))
        .map_err(|source| DriverError::Spawn {
            device: "command relay".into(),
            source,
        })?;
    Ok((stop, t))
}

/// One arm to start: its driver's configuration and what to expect of it.
pub(crate) struct ArmPlan {
    pub transport: ArmTransport,
    pub forward: bool,
    pub expected_hz: f64,
}

/// How an arm is reached.
pub(crate) enum ArmTransport {
    /// sawSocketStreamer: UDP JSON.
    Streamer(PsmConfig),
    /// dvrk_ros2's CRTK topics over DDS.
    #[cfg(feature = "ros2")]
    Ros2(crate::drivers::dvrk_ros2::Ros2PsmConfig),
}

impl ArmTransport {
    fn arm(&self) -> Arm {
        match self {
            ArmTransport::Streamer(c) => c.arm,
            #[cfg(feature = "ros2")]
            ArmTransport::Ros2(c) => c.arm,
        }
    }
}

/// A running arm driver, of either transport.
pub(crate) enum ArmDriver {
    Streamer(PsmDriver),
    #[cfg(feature = "ros2")]
    Ros2(crate::drivers::dvrk_ros2::Ros2PsmDriver),
}

impl ArmDriver {
    fn stats(&self) -> &Arc<PsmStats> {
        match self {
            ArmDriver::Streamer(d) => d.stats(),
            #[cfg(feature = "ros2")]
            ArmDriver::Ros2(d) => d.stats(),
        }
    }

    fn is_running(&self) -> bool {
        match self {
            ArmDriver::Streamer(d) => d.is_running(),
            #[cfg(feature = "ros2")]
            ArmDriver::Ros2(d) => d.is_running(),
        }
    }

    /// Where a simulated rig's streamer must send: the bound socket (none over ROS 2).
    fn local_addr(&self) -> Option<SocketAddr> {
        match self {
            ArmDriver::Streamer(d) => Some(d.local_addr()),
            #[cfg(feature = "ros2")]
            ArmDriver::Ros2(_) => None,
        }
    }

    fn stop(self) -> Result<(), DriverError> {
        match self {
            ArmDriver::Streamer(d) => d.stop().map(drop),
            #[cfg(feature = "ros2")]
            ArmDriver::Ros2(d) => d.stop().map(drop),
        }
    }
}

impl Rig {
    /// Starts the rig a rig file describes.
    pub fn start(cfg: &RigConfig, cfg_path: &Path, session: &str) -> Result<Rig, RigError> {
        let mut arms = Vec::new();
        for (i, p) in cfg.psm.iter().enumerate() {
            let r = cfg.resolve_psm(p, i, cfg_path)?;
            let silence = std::time::Duration::from_millis(p.silence_ms);
            let transport = match r.endpoint {
                PsmEndpoint::Streamer { local, streamer_ip } => {
                    let mut pc = PsmConfig::new(r.arm, local, streamer_ip);
                    pc.streamer_port = p.streamer_port;
                    pc.rate_hz = p.rate_hz;
                    pc.stale_after = silence;
                    ArmTransport::Streamer(pc)
                }
                #[cfg(feature = "ros2")]
                PsmEndpoint::Ros2 {
                    namespace,
                    domain_id,
                } => {
                    let mut rc = crate::drivers::dvrk_ros2::Ros2PsmConfig::new(r.arm);
                    rc.namespace = namespace;
                    rc.domain_id = domain_id;
                    rc.rate_hz = p.rate_hz;
                    rc.stale_after = silence;
                    ArmTransport::Ros2(rc)
                }
                #[cfg(not(feature = "ros2"))]
                PsmEndpoint::Ros2 { .. } => {
                    return Err(RigError::Config(crate::config::ConfigError::Invalid {
                        path: cfg_path.to_owned(),
                        msg: format!(
                            "psm[{i}].transport = \"ros2\": this daq was built without \
                             the ros2 feature"
                        ),
                    }))
                }
            };
            arms.push(ArmPlan {
                transport,
                forward: p.forward_commands,
                expected_hz: p.rate_hz,
            });
        }
        let ati = match &cfg.ati {
            Some(a) => Some((a.resolve(cfg_path)?, a.clone())),
            None => None,
        };
        let camera = cfg.camera.clone();
        Rig::assemble(cfg, session, arms, |_| Ok((ati, camera, None)))
    }

    /// Creates the rings and starts the drivers: the arms first, then (given their bound
    /// addresses, which a simulated rig's streamers send to) whatever `middle` returns.
    #[allow(clippy::type_complexity)]
    pub(crate) fn assemble(
        cfg: &RigConfig,
        session: &str,
        arms: Vec<ArmPlan>,
        // Given the bound PSM addresses: the ATI and camera to start, and the simulated
        // world serving them, if any.
        middle: impl FnOnce(
            &[Option<SocketAddr>],
        ) -> Result<
            (
                Option<(TransportConfig, crate::config::AtiSection)>,
                Option<crate::config::CameraSection>,
                Option<SimulatedWorld>,
            ),
            RigError,
        >,
    ) -> Result<Rig, RigError> {
        let dir = cfg.session.ring_dir.as_path();
        let latency = cfg.latencies().map_err(|msg| {
            RigError::Config(crate::config::ConfigError::Invalid {
                path: PathBuf::from(&cfg.name),
                msg,
            })
        })?;
        let mut b = Builder {
            dir,
            session,
            access: cfg.session.ring_access(),
            rings: Vec::new(),
            latency,
        };
        let cap = cfg.commands.ring_capacity;
        let episode = b.create::<EpisodeEvent>(Stream::Episode, 256)?;
        let episode_handle = episode.handle();
        let command_ring = Stream::Commands.path(dir, session);
        // The relay: runner's ring (attached when it appears) → one in-process ring.
        let relay_ring = Producer::<CommandSample>::heap(cap).map_err(|source| RigError::Ring {
            path: PathBuf::from("(heap) command relay"),
            source,
        })?;
        let relay_handle = relay_ring.handle();

        let mut streams = Vec::new();
        let mut psms = Vec::new();
        let mut locals = Vec::new();
        for plan in arms {
            let (st, drv) = b.arm(cfg, plan, &relay_handle)?;
            locals.push(drv.local_addr());
            streams.push(st);
            psms.push(drv);
        }

        let (ati_plan, camera, world) = middle(&locals)?;
        let mut cams = Vec::new();
        let mut cameras = Vec::new();
        if let Some(c) = camera {
            for (eye, url) in [
                (schemas::Eye::Left, &c.left),
                (schemas::Eye::Right, &c.right),
            ] {
                let (st, t) = b.camera_eye(&c, eye, url)?;
                cameras.push(st);
                cams.push(t);
            }
        }
        let mut wrench = None;
        let mut ati = None;
        let mut bias_each_episode = false;
        #[cfg(feature = "ros2")]
        let mut wrench_ros2 = None;
        if let Some((tc, sec)) = ati_plan {
            bias_each_episode = sec.bias_each_episode;
            let (st, drv) = b.wrench(tc, &sec)?;
            #[cfg(feature = "ros2")]
            if !sec.ros2_topic.is_empty() {
                let p = crate::ros2_wrench::WrenchPublisher::start(
                    &sec.ros2_topic,
                    sec.ros2_domain_id,
                    &sec.frame_id,
                    &st.handle,
                )
                .map_err(|msg| {
                    RigError::Driver(DriverError::Config {
                        device: format!("the F/T on ROS 2 topic {}", sec.ros2_topic),
                        msg,
                    })
                })?;
                tracing::info!(
                    "F/T published to ROS 2 as WrenchStamped on {} (domain {})",
                    sec.ros2_topic,
                    sec.ros2_domain_id
                );
                wrench_ros2 = Some(p);
            }
            wrench = Some(st);
            ati = Some(drv);
        }

        let relay_stats = Arc::new(RelayStats::default());
        let relay = if cfg.commands.enabled {
            Some(start_relay(
                command_ring.clone(),
                relay_ring,
                relay_stats.clone(),
            )?)
        } else {
            None
        };

        Ok(Rig {
            session: session.to_owned(),
            wrench,
            arms: streams,
            cameras,
            episode: Some(episode),
            episode_handle,
            command_ring,
            relay_stats,
            rings: b.rings,
            latency,
            cams,
            ati,
            psms,
            relay,
            world,
            bias_each_episode,
            #[cfg(feature = "ros2")]
            wrench_ros2,
        })
    }

    /// Tares the F/T sensor if the rig asks for it at every episode
    /// (`ati.bias_each_episode`) and waits until the tare is in place, so that nothing
    /// moves (and no contact enters the average) while it is taken. `Ok(false)`: not
    /// asked for.
    pub fn bias_for_episode(&self, timeout: std::time::Duration) -> Result<bool, String> {
        let (Some(a), true) = (&self.ati, self.bias_each_episode) else {
            return Ok(false);
        };
        let before = a.stats().biases.load(Ordering::Acquire);
        a.request_bias();
        let deadline = std::time::Instant::now() + timeout;
        while a.stats().biases.load(Ordering::Acquire) == before {
            if std::time::Instant::now() >= deadline {
                return Err(format!(
                    "the F/T tare did not complete within {timeout:?}; is the sensor streaming?"
                ));
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        Ok(true)
    }

    /// Waits until every stream has delivered a sample after this call began, at most
    /// `timeout`: an episode started before a device streams (a camera pipeline still
    /// starting, an arm not yet publishing), or before a camera has shown the world as
    /// it is after the reset, would begin with a hole that host's validation refuses.
    /// On timeout, the silent streams are named.
    pub fn wait_streaming(&self, timeout: std::time::Duration) -> Result<(), String> {
        let since = schemas::clock::mono_now_ns();
        // A camera's first frame after the call may have been rendered before it (in
        // flight): its second one shows the world after the reset.
        let frames_then: Vec<u64> = self
            .cameras
            .iter()
            .map(|c| c.stats.frames.load(Ordering::Acquire))
            .collect();
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let silent = |last: u64| last <= since;
            let mut quiet = Vec::new();
            if let Some(w) = &self.wrench {
                if silent(w.stats.last_arrival_ns.load(Ordering::Acquire)) {
                    quiet.push("the F/T sensor".to_string());
                }
            }
            for a in &self.arms {
                if silent(a.stats.last_arrival_ns.load(Ordering::Acquire)) {
                    quiet.push(a.arm.name().to_string());
                }
            }
            for (c, then) in self.cameras.iter().zip(&frames_then) {
                if c.stats.frames.load(Ordering::Acquire) < then + 2 {
                    quiet.push(format!("the {:?} camera", c.eye).to_lowercase());
                }
            }
            if quiet.is_empty() {
                return Ok(());
            }
            if std::time::Instant::now() >= deadline {
                return Err(format!(
                    "{} delivered nothing for {timeout:?}; is it connected and streaming?",
                    quiet.join(", ")
                ));
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
    }

    /// The simulated world's control endpoint, when the rig is simulated.
    pub fn sim_control(&self) -> Option<SocketAddr> {
        self.world.as_ref().map(|w| w.control)
    }

    /// Whether every driver thread still runs.
    pub fn drivers_running(&self) -> bool {
        self.ati.as_ref().is_none_or(|a| a.is_running())
            && self.psms.iter().all(|p| p.is_running())
            && self.cams.iter().all(|c| c.is_running())
    }

    /// `rings.json`: stream → ring path, plus the command ring the runner should create.
    pub fn rings_json(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        for (s, p) in &self.rings {
            m.insert(s.name(), p.display().to_string().into());
        }
        serde_json::json!({
            "session": self.session,
            "rings": m,
            "commands": self.command_ring.display().to_string(),
            // The simulator's control endpoint (faults, judge) when the rig is simulated.
            "sim_control": self.sim_control().map(|c| c.to_string()),
        })
    }

    /// Stops the drivers and the relay (the simulator goes when the rig is dropped).
    pub fn stop_drivers(&mut self) {
        if let Some((stop, t)) = self.relay.take() {
            stop.store(true, Ordering::Release);
            let _ = t.join();
        }
        #[cfg(feature = "ros2")]
        if let Some(p) = self.wrench_ros2.take() {
            tracing::info!(
                published = p.published.load(Ordering::Relaxed),
                lost = p.lost.load(Ordering::Relaxed),
                "F/T ROS 2 publisher stopped"
            );
        }
        if let Some(a) = self.ati.take() {
            if let Err(e) = a.stop() {
                tracing::warn!("{e}");
            }
        }
        for p in self.psms.drain(..) {
            if let Err(e) = p.stop() {
                tracing::warn!("{e}");
            }
        }
        for c in self.cams.drain(..) {
            if let Err(e) = c.stop() {
                tracing::warn!("{e}");
            }
        }
    }
}

impl Drop for Rig {
    fn drop(&mut self) {
        self.stop_drivers();
    }
}

/// Copies the runner's commands into the drivers' ring; re-attaches when the runner
/// restarts. No allocation or lock inside the copy loop.
fn relay_loop(path: &Path, mut out: Producer<CommandSample>, stop: &AtomicBool, st: &RelayStats) {
    let mut input: Option<Reader<CommandSample>> = None;
    let mut next_try = 0u64;
    let mut idle = 0u64;
    while !stop.load(Ordering::Acquire) {
        let now = schemas::clock::mono_now_ns();
        out.beat(now);
        match &mut input {
            None => {
                if now >= next_try {
                    next_try = now + 100_000_000;
                    if let Ok(r) = Reader::open(path, Start::Next) {
                        st.attached.store(true, Ordering::Relaxed);
                        st.attaches.fetch_add(1, Ordering::Relaxed);
                        input = Some(r);
                    }
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            Some(r) => {
                let mut n = 0;
                while let Some(c) = r.try_next() {
                    if c.lost_before > 0 {
                        st.lost.fetch_add(c.lost_before, Ordering::Relaxed);
                    }
                    out.push(&c.sample);
                    n += 1;
                }
                if n > 0 {
                    st.relayed.fetch_add(n, Ordering::Relaxed);
                    idle = 0;
                } else {
                    idle += 1;
                }
                // A closed runner ring is left for a new one, and so is one truncated
                // under us (its mapping is private zeros now) or replaced at its path
                // (a runner killed before it could close its ring, then restarted); a
                // stalled one is kept (the runner may just be idle between rollouts).
                if idle > 100 && idle % 50 == 1 {
                    let gone = match r.producer_status(now, u64::MAX) {
                        ProducerStatus::Closed | ProducerStatus::Truncated => true,
                        _ => !r.still_at(path),
                    };
                    if gone {
                        input = None;
                        st.attached.store(false, Ordering::Relaxed);
                    }
                }
                std::thread::sleep(Duration::from_micros(200));
            }
        }
    }
}
