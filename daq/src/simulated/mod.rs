//! The built-in simulated rig (`daq record --sim`), behind the `sim` cargo feature: the
//! only part of daq that knows the simulator.
//!
//! [`start`] runs `sim::rig::Sim` in this process on ephemeral loopback ports, wires its
//! streamers to the drivers' sockets and starts the real drivers against it through
//! [`Rig::assemble`]; [`SimEpisodes`] gives the session its episode hooks (reset the
//! world with the episode's seed, material and ranges; drive it with the scripted expert;
//! judge it at the stop). Without the feature daq builds for a lab's rig alone.

mod episodes;
pub mod expert;

pub use episodes::SimEpisodes;

use crate::config::{PsmTransport, RigConfig};
use crate::drivers::dvrk::PsmConfig;
use crate::rig::{ArmPlan, ArmTransport, Rig, RigError, SimulatedWorld};
use schemas::Arm;
use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;

/// Options of the built-in simulated rig.
#[derive(Clone, Debug)]
pub struct SimOptions {
    /// RDT rate of the simulated Net F/T, Hz.
    pub ati_rate_hz: f64,
    /// Serve and record the simulated stereo camera (MJPEG over HTTP).
    pub camera: bool,
    /// How the arms are reached: sawSocketStreamer or ROS 2.
    pub arms: crate::config::PsmTransport,
    /// ROS 2 topic to publish the F/T on (`ati.ros2_topic`; empty: none), in the
    /// simulated arms' domain.
    pub ft_topic: String,
}

/// The simulated arms' ROS 2 namespace prefix: this process's own, so that simulators
/// of other processes (tests run side by side) in the same domain are not heard.
fn sim_namespace(arm: Arm) -> String {
    format!("forceact_sim_{}/{}", std::process::id(), arm.name())
}

/// The ROS domain of the simulated arms: the environment's, as ROS 2 tools take it.
fn sim_domain() -> u16 {
    std::env::var("ROS_DOMAIN_ID")
        .ok()
        .and_then(|d| d.trim().parse().ok())
        .filter(|d| *d <= 232)
        .unwrap_or(0)
}

/// Starts the simulator in this process and the drivers against it.
pub fn start(cfg: &RigConfig, session: &str, opts: &SimOptions) -> Result<Rig, RigError> {
    let lo = |p: u16| SocketAddr::from(([127, 0, 0, 1], p));
    let arms = [Arm::Psm1, Arm::Psm2]
        .into_iter()
        .map(|arm| {
            let transport = match opts.arms {
                PsmTransport::Streamer => {
                    let mut pc = PsmConfig::new(arm, lo(0), lo(0).ip());
                    pc.max_command_age = Some(Duration::from_millis(100));
                    ArmTransport::Streamer(pc)
                }
                PsmTransport::Ros2 => ros2_arm(arm)?,
            };
            Ok(ArmPlan {
                transport,
                forward: true,
                expected_hz: 100.0,
            })
        })
        .collect::<Result<Vec<_>, RigError>>()?;
    let opts = opts.clone();
    let rt_priority = cfg.session.rt_priority;
    Rig::assemble(cfg, session, arms, move |psm_locals| {
        let sim = start_simulator(&opts, rt_priority, psm_locals)?;
        let ports = sim.ports().clone();
        let missing = || RigError::Sim("a device did not report its port".into());
        // Tared before every episode, as the lab biases the sensor before each trial:
        // force is then the tool's load, without the board's weight or drift.
        let sec = crate::config::AtiSection {
            transport: crate::config::AtiTransport::Rdt(crate::config::RdtSection {
                sensor: ports.ati_rdt.ok_or_else(missing)?.to_string(),
                local: lo(0).to_string(),
                http: ports.ati_http.ok_or_else(missing)?.to_string(),
                // The emulator sends from the port it listens on, so the stream is
                // pinned to that port from the first record: on loopback any local
                // user's socket has the sensor's address.
                check_source_port: true,
                ..Default::default()
            }),
            rate_hz: opts.ati_rate_hz,
            bias_at_start: true,
            bias_each_episode: true,
            ros2_topic: opts.ft_topic.clone(),
            ros2_domain_id: sim_domain(),
            ..Default::default()
        };
        let resolved = sec.resolve(Path::new("(simulated rig)"))?;
        let control = ports.control.ok_or_else(missing)?;
        let camera = ports.camera.map(|c| crate::config::CameraSection {
            left: format!("http://{c}/left"),
            right: format!("http://{c}/right"),
            ..Default::default()
        });
        let world = SimulatedWorld {
            control,
            alive: Box::new(sim),
        };
        Ok((Some((resolved, sec)), camera, Some(world)))
    })
}

/// The ROS 2 driver of a simulated arm.
#[cfg(feature = "ros2")]
fn ros2_arm(arm: Arm) -> Result<ArmTransport, RigError> {
    let mut rc = crate::drivers::dvrk_ros2::Ros2PsmConfig::new(arm);
    rc.namespace = sim_namespace(arm);
    rc.domain_id = sim_domain();
    Ok(ArmTransport::Ros2(rc))
}

#[cfg(not(feature = "ros2"))]
fn ros2_arm(_: Arm) -> Result<ArmTransport, RigError> {
    Err(RigError::Sim(
        "--sim-arms ros2: this daq was built without the ros2 feature".into(),
    ))
}

/// The simulator with one streamer per arm, sending to that arm's driver; its device
/// threads at daq's driver priority (`session.rt_priority`), as hardware would not wait
/// for the recorder or the policy.
fn start_simulator(
    opts: &SimOptions,
    rt_priority: i32,
    psm_locals: &[Option<SocketAddr>],
) -> Result<sim::Sim, RigError> {
    let mut sc = sim::config::Scenario::ephemeral();
    sc.rt_priority = rt_priority;
    sc.ati.rate_hz = opts.ati_rate_hz;
    sc.camera.enabled = opts.camera;
    sc.dvrk.streamers.clear();
    for (i, local) in psm_locals.iter().enumerate() {
        let n = i + 1;
        let Some(local) = local else {
            // Not a streamer: the arm is served over ROS 2.
            let arm = if i == 0 { Arm::Psm1 } else { Arm::Psm2 };
            sc.dvrk.ros2.push(sim::config::Ros2ArmConfig {
                arm: arm.name().into(),
                namespace: sim_namespace(arm),
                domain_id: sim_domain(),
                fault_key: format!("psm{n}"),
            });
            continue;
        };
        // The expert commands through daq's command path, so no teleop streamer.
        sc.dvrk.streamers.push(sim::config::StreamerConfig {
            name: format!("streamerPSM{n}"),
            arm: format!("PSM{n}"),
            fault_key: format!("psm{n}"),
            dest: local.to_string(),
            bind: "127.0.0.1:0".into(),
        });
    }
    sim::Sim::start(sc).map_err(|e| RigError::Sim(e.to_string()))
}
