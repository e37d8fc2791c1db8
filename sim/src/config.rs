//! The scenario file (TOML). Every field has a default, so an empty file (or none) is a
//! complete loopback rig: `sim run`.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::SimError;
use crate::faults::FaultConfig;
use crate::world::{EpisodeSpec, JudgeConfig, WorldConfig};

/// Whole scenario.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Scenario {
    /// ATI Net F/T emulator.
    pub ati: AtiConfig,
    /// dVRK sawSocketStreamer emulators.
    pub dvrk: DvrkConfig,
    /// Stereo MJPEG camera.
    pub camera: CameraConfig,
    /// Control / judge endpoint.
    pub control: ControlConfig,
    /// World physics and geometry.
    pub world: WorldConfig,
    /// First episode (started at launch).
    pub episode: EpisodeSpec,
    /// Judge thresholds.
    pub judge: JudgeConfig,
    /// Faults per device (`ati`, `psm1`, `psm2`, `psm1_teleop`, `psm2_teleop`, `camera`).
    pub faults: BTreeMap<String, FaultConfig>,
    /// `SCHED_FIFO` priority (1–99) of the threads that stand for hardware — physics,
    /// the F/T senders, the streamers — or 0 for the normal scheduler. In the lab those
    /// are boxes with their own CPUs, never late because the workstation is busy; on a
    /// shared machine the renderer, recorder and policy would otherwise delay them.
    pub rt_priority: i32,
}

impl Scenario {
    /// Reads a scenario from a TOML file.
    pub fn from_file(path: &Path) -> Result<Scenario, SimError> {
        let text = std::fs::read_to_string(path).map_err(|e| SimError::Io {
            what: format!("reading {}", path.display()),
            source: e,
        })?;
        Scenario::from_toml(&text)
    }

    /// Parses a scenario from TOML text.
    pub fn from_toml(text: &str) -> Result<Scenario, SimError> {
        toml::from_str(text).map_err(|e| SimError::Config(e.to_string()))
    }

    /// A scenario with every socket on an ephemeral loopback port (for tests).
    pub fn ephemeral() -> Scenario {
        let mut s = Scenario::default();
        s.ati.rdt_addr = "127.0.0.1:0".into();
        s.ati.http_addr = "127.0.0.1:0".into();
        s.camera.addr = "127.0.0.1:0".into();
        s.control.addr = "127.0.0.1:0".into();
        s
    }
}

/// ATI Net F/T emulator settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AtiConfig {
    /// Run it.
    pub enabled: bool,
    /// RDT UDP address (the real box: port 49152).
    pub rdt_addr: String,
    /// HTTP address of `netftapi2.xml` (the real box: port 80; here unprivileged).
    pub http_addr: String,
    /// RDT output rate, Hz (1..=7000; `comrdtrate`).
    pub rate_hz: f64,
    /// Quantise the output rate to 7000/N (N integer), as one third-party source says
    /// the real box does (ati_ft.md §1.5, unconfirmed).
    pub quantize: bool,
    /// RDT buffer size for buffered mode (`comrdtbsiz`, 1..=40).
    pub buffer_size: u32,
    /// Counts per force unit (`cfgcpf`).
    pub counts_per_force: u32,
    /// Counts per torque unit (`cfgcpt`).
    pub counts_per_torque: u32,
    /// Force noise standard deviation, N.
    pub force_noise_n: f64,
    /// Torque noise standard deviation, N·m.
    pub torque_noise_nm: f64,
    /// Standard deviation of the slow bias drift (stationary), N.
    pub drift_force_n: f64,
    /// Standard deviation of the torque drift, N·m.
    pub drift_torque_nm: f64,
    /// Correlation time of the drift, s.
    pub drift_tau_s: f64,
    /// Seed of the sensor noise.
    pub seed: u64,
    /// Also serve a NETCANOEM board over cannelloni UDP on this address (`""`: off);
    /// it answers whoever sends it requests.
    pub can_addr: String,
    /// The board's CAN base id (0..=0x7F).
    pub can_base_id: u8,
    /// Also serve an F/T controller (ASCII) on a pseudo-terminal, streaming at
    /// `rate_hz`.
    pub serial: bool,
}

impl Default for AtiConfig {
    fn default() -> Self {
        AtiConfig {
            enabled: true,
            rdt_addr: "127.0.0.1:49152".into(),
            http_addr: "127.0.0.1:8080".into(),
            rate_hz: 800.0,
            quantize: false,
            buffer_size: 10,
            counts_per_force: 1_000_000,
            counts_per_torque: 1_000_000,
            force_noise_n: 0.02,
            torque_noise_nm: 0.0005,
            drift_force_n: 0.03,
            drift_torque_nm: 0.0005,
            drift_tau_s: 60.0,
            seed: 7,
            can_addr: String::new(),
            can_base_id: 0x7F,
            serial: false,
        }
    }
}

/// dVRK streamers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DvrkConfig {
    /// Run them.
    pub enabled: bool,
    /// Streamer period, s (0.01 in every shipped example).
    pub period_s: f64,
    /// One entry per streamer.
    pub streamers: Vec<StreamerConfig>,
    /// Arms served over ROS 2 (dvrk_ros2's CRTK topics over DDS), one entry per arm.
    pub ros2: Vec<Ros2ArmConfig>,
}

/// One arm served as dvrk_ros2 serves it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Ros2ArmConfig {
    /// Arm: "PSM1" or "PSM2".
    pub arm: String,
    /// ROS namespace of its topics, without slashes (dvrk_ros2: the arm's name).
    pub namespace: String,
    /// DDS domain (`ROS_DOMAIN_ID`).
    pub domain_id: u16,
    /// Fault-injection device key (`silence` stops the arm's publishers).
    pub fault_key: String,
}

impl Default for Ros2ArmConfig {
    fn default() -> Self {
        Ros2ArmConfig {
            arm: "PSM1".into(),
            namespace: "PSM1".into(),
            domain_id: 0,
            fault_key: "psm1".into(),
        }
    }
}

impl Default for DvrkConfig {
    fn default() -> Self {
        DvrkConfig {
            enabled: true,
            period_s: 0.01,
            streamers: vec![
                StreamerConfig::new("streamerPSM1", "PSM1", "psm1", "127.0.0.1:48051"),
                StreamerConfig::new("streamerPSM2", "PSM2", "psm2", "127.0.0.1:48052"),
                StreamerConfig::new("teleopPSM1", "PSM1", "psm1_teleop", "127.0.0.1:48061"),
                StreamerConfig::new("teleopPSM2", "PSM2", "psm2_teleop", "127.0.0.1:48062"),
            ],
            ros2: Vec::new(),
        }
    }
}

/// One sawSocketStreamer instance connected to an arm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StreamerConfig {
    /// Component name.
    pub name: String,
    /// Arm: "PSM1" or "PSM2".
    pub arm: String,
    /// Fault-injection device key.
    pub fault_key: String,
    /// Initial telemetry destination (`ip`:`port` of the streamer JSON file).
    pub dest: String,
    /// Local address of the streamer's socket. The real one never binds (ephemeral
    /// port); `127.0.0.1:0` does the same.
    pub bind: String,
}

impl StreamerConfig {
    fn new(name: &str, arm: &str, key: &str, dest: &str) -> StreamerConfig {
        StreamerConfig {
            name: name.into(),
            arm: arm.into(),
            fault_key: key.into(),
            dest: dest.into(),
            bind: "127.0.0.1:0".into(),
        }
    }
}

impl Default for StreamerConfig {
    fn default() -> Self {
        StreamerConfig::new("streamerPSM1", "PSM1", "psm1", "127.0.0.1:48051")
    }
}

/// Stereo camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Run it.
    pub enabled: bool,
    /// HTTP address; streams at `/left` and `/right` (and single JPEGs at
    /// `/left.jpg`, `/right.jpg`).
    pub addr: String,
    /// Frame rate, Hz.
    pub fps: f64,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// JPEG quality 1..=100.
    pub quality: u8,
    /// Stereo baseline, mm.
    pub baseline_mm: f64,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            enabled: true,
            addr: "127.0.0.1:8090".into(),
            fps: 30.0,
            width: 640,
            height: 480,
            quality: 80,
            baseline_mm: 5.0,
            hfov_deg: 40.0,
        }
    }
}

/// Control endpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControlConfig {
    /// Run it.
    pub enabled: bool,
    /// HTTP address (loopback).
    pub addr: String,
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            enabled: true,
            addr: "127.0.0.1:8787".into(),
        }
    }
}
