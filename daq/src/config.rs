//! The rig file: one TOML file describing the sensors, their addresses and rates, the
//! cameras, where rings and recordings go, and who records what.
//!
//! Every section and key has a default except the device addresses; unknown keys are
//! refused (`deny_unknown_fields`) so a typo never silently falls back to a default.
//! Addresses are parsed here, so a bad one is reported with its key before anything
//! starts. See `daq/rigs/stanford-dvrk.toml` for a commented example.

use crate::drivers::ati::can::{self, cannelloni, AtiCanConfig, CanCalibration};
use crate::drivers::ati::rdt::{AtiConfig as RdtConfig, BiasMode, StreamMode};
use crate::drivers::ati::serial::AtiSerialConfig;
use crate::drivers::ati::{
    force_unit_to_newton, torque_unit_to_newton_metre, Calibration, TransportConfig,
};
use schemas::latency::{Latencies, Source};
use serde::{Deserialize, Serialize};
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Why a rig file was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read the rig file {path}: {source}; check the path given to --rig")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("rig file {path}, {location}: {message}; fix the rig file (daq/rigs/stanford-dvrk.toml is an annotated example)")]
    Parse {
        path: PathBuf,
        location: String,
        message: String,
    },
    #[error("rig file {path}: {key} = {value:?} is not a valid {what}; write it as {example}")]
    Address {
        path: PathBuf,
        key: String,
        value: String,
        what: &'static str,
        example: &'static str,
    },
    #[error("rig file {path}: {msg}; fix the rig file")]
    Invalid { path: PathBuf, msg: String },
}

/// The whole rig file.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigConfig {
    /// The rig's name (written into every recording).
    pub name: String,
    pub session: SessionConfig,
    pub recorder: RecorderConfig,
    /// The F/T sensor; absent: no wrench stream.
    pub ati: Option<AtiSection>,
    /// The dVRK arms (`[[psm]]`, one per arm).
    pub psm: Vec<PsmSection>,
    /// The stereo camera; absent: no images.
    pub camera: Option<CameraSection>,
    pub commands: CommandsSection,
}

/// Where things go and who records.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SessionConfig {
    /// Root folder of the recordings; a session is `<output_dir>/<session>/`.
    pub output_dir: PathBuf,
    /// Folder of the shared-memory rings (default `/dev/shm/forceact-<uid>`); it must be
    /// a folder of this user that no one else can write.
    pub ring_dir: PathBuf,
    pub operator: String,
    pub tissue: String,
    /// `SCHED_FIFO` priority of the driver threads (1–99; 0 = the normal scheduler).
    /// Below the policy runner's control thread (50): it must never wait for a driver.
    pub rt_priority: i32,
    /// A lab group to share the session with (a name or a number; this user must be in
    /// it): its members may read the rings and the recordings and drive the control
    /// socket (rings 0640, their folder 0750, socket 0660, session folder setgid 2750).
    /// Commanding the arm stays with this user: the command relay attaches only a
    /// command ring of this user's. Unset: nobody but this user (and root).
    pub group: Option<crate::ring::group::LabGroup>,
}

impl SessionConfig {
    /// This user must be in `group`, or daq cannot give its files to it.
    pub fn check_group(&self) -> Result<(), String> {
        let Some(g) = &self.group else { return Ok(()) };
        // SAFETY: geteuid(2) cannot fail.
        let uid = unsafe { libc::geteuid() };
        if g.has_member(uid) {
            return Ok(());
        }
        Err(format!(
            "session.group = {:?}: this user (uid {uid}) is not a member, so daq cannot \
             give its files to it; `id` shows your groups (`sudo usermod -aG {} $USER`, \
             then log in again)",
            g.name, g.name
        ))
    }

    /// The ring access the group gives (none without one).
    pub fn ring_access(&self) -> crate::ring::ShmAccess {
        crate::ring::ShmAccess {
            group: self.group.as_ref().map(|g| g.gid),
        }
    }
}

impl Default for SessionConfig {
    fn default() -> Self {
        SessionConfig {
            output_dir: PathBuf::from("recordings"),
            ring_dir: crate::ring::default_dir(),
            operator: String::new(),
            tissue: String::new(),
            rt_priority: 40,
            group: None,
        }
    }
}

/// How episodes are written.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecorderConfig {
    /// Close the open MCAP chunk this often (what a crash can lose), ms.
    pub flush_interval_ms: u64,
    /// `zstd` or `none`.
    pub compression: String,
    /// zstd level (0: the library default, 3).
    pub compression_level: u32,
    /// zstd worker threads (0: compress on the writer thread itself).
    pub compression_threads: u32,
    /// Target uncompressed chunk size, KiB.
    pub chunk_size_kib: u64,
    /// Refuse to start, and end, an episode when the output disk has less free, MiB.
    pub min_free_mib: u64,
    /// Also record the arms' streams under dvrk_ros2's own topic names and types
    /// (`/PSM1/measured_js` + `/PSM1/jaw/measured_js`, `/PSM1/operating_state` as
    /// `crtk_msgs/OperatingState`, `/PSM1/servo_jp`, …; `schemas::dvrk_names`) beside
    /// forceact's, so a lab's tools written for dVRK bags find them. About 2× the arms'
    /// bytes, small beside the cameras'. `daq record --dvrk-names` sets it too.
    pub dvrk_names: bool,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        RecorderConfig {
            flush_interval_ms: 500,
            compression: "zstd".into(),
            compression_level: 0,
            compression_threads: 0,
            chunk_size_kib: 1024,
            min_free_mib: 100,
            dvrk_names: false,
        }
    }
}

/// The F/T sensor: the keys every transport has, and those of its transport
/// (`transport = "rdt" | "can" | "serial"`, default `rdt`, so rig files written before
/// CAN and serial existed parse unchanged).
///
/// Read through [`RawAtiSection`] (one flat table, so that an unknown key is refused
/// with its line) and written back the same way (`daq check` prints only the keys of
/// the chosen transport, defaults filled in).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawAtiSection", into = "RawAtiSection")]
pub struct AtiSection {
    /// The transport and its keys.
    pub transport: AtiTransport,
    /// The rate the sensor is set to (`comrdtrate`; CAN: the poll rate; serial: what the
    /// controller streams), Hz: what the monitor expects.
    pub rate_hz: f64,
    /// Offline calibration (RDT: used when the page cannot be read, or `http = "off"`;
    /// CAN: with `matrix`, instead of reading the board; serial: the counts the ASCII
    /// values are in, 1 when the controller prints units).
    pub counts_per_force: Option<f64>,
    pub counts_per_torque: Option<f64>,
    /// Units of the offline calibration (`N`, `Nm`, ...).
    pub force_units: String,
    pub torque_units: String,
    /// Tare (host-side, averaging `bias_samples`) when daq starts.
    pub bias_at_start: bool,
    /// Tare again at the start of every episode (the tool must be off the tissue then,
    /// as a technician biases the sensor before each trial).
    pub bias_each_episode: bool,
    pub bias_samples: u32,
    /// `frame_id` of the wrench messages.
    pub frame_id: String,
    /// Ring capacity, samples (power of two).
    pub ring_capacity: usize,
    /// How long after the force acts its sample reaches daq, ms (measured by the lab;
    /// 0: none known). Taken off every arrival stamp; see `schemas::latency`.
    pub latency_ms: f64,
    /// Publish every sample to ROS 2 as `geometry_msgs/WrenchStamped` on this topic
    /// (netft_rdt_driver's is `/netft_data`); empty: not published.
    pub ros2_topic: String,
    /// The DDS domain of that topic.
    pub ros2_domain_id: u16,
}

/// `ati.transport` and the keys that belong to it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "transport", rename_all = "lowercase")]
pub enum AtiTransport {
    /// Net F/T over UDP (RDT).
    Rdt(RdtSection),
    /// The NETCANOEM board over CAN.
    Can(CanSection),
    /// The F/T controller over RS-232 (ASCII).
    Serial(SerialSection),
}

impl AtiTransport {
    /// Its `transport` value.
    pub fn name(&self) -> &'static str {
        match self {
            AtiTransport::Rdt(_) => "rdt",
            AtiTransport::Can(_) => "can",
            AtiTransport::Serial(_) => "serial",
        }
    }
}

/// `transport = "rdt"`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RdtSection {
    /// The sensor's RDT address, `ip:49152`.
    pub sensor: String,
    /// Local address to receive on (`0.0.0.0:0`: any interface, ephemeral port).
    pub local: String,
    /// The sensor's web server (calibration page); empty: `<sensor ip>:80`; `off`: offline.
    pub http: String,
    /// `realtime` (one record per datagram) or `buffered`.
    pub mode: StreamMode,
    /// Accept RDT only from the sensor's port in `sensor`; off (default), the first
    /// port the sensor's IP sends from is pinned until it has been silent for
    /// `stall_timeout_ms`.
    pub check_source_port: bool,
    /// Silence after which the stream is started again and another source port of the
    /// sensor's IP may be pinned, ms.
    pub stall_timeout_ms: u64,
}

impl Default for RdtSection {
    fn default() -> Self {
        RdtSection {
            sensor: String::new(),
            local: "0.0.0.0:0".into(),
            http: String::new(),
            mode: StreamMode::RealTime,
            check_source_port: false,
            stall_timeout_ms: 500,
        }
    }
}

/// `transport = "can"`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CanSection {
    /// SocketCAN interface (`can0`), or `udp://ip:port`: the far end of a cannelloni
    /// CAN-over-UDP tunnel.
    pub interface: String,
    /// Local address of the cannelloni tunnel (its `-l` port); unused for SocketCAN.
    pub local: String,
    /// The board's base id (0..=0x7F).
    pub base_id: u8,
    /// Select this calibration slot (0..=15) first; absent: the active one.
    pub calibration_index: Option<u8>,
    /// How long a reply may take, ms.
    pub reply_timeout_ms: u64,
    /// Offline 6×6 calibration matrix (rows Fx..Tz, columns gauges 0..5), with
    /// `counts_per_force`/`counts_per_torque` and the units; absent: read over CAN.
    pub matrix: Option<[[f32; 6]; 6]>,
}

impl Default for CanSection {
    fn default() -> Self {
        CanSection {
            interface: String::new(),
            local: "0.0.0.0:0".into(),
            base_id: 0x7F,
            calibration_index: None,
            reply_timeout_ms: 20,
            matrix: None,
        }
    }
}

/// `transport = "serial"`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SerialSection {
    /// Device path, e.g. `/dev/ttyUSB0`.
    pub port: String,
    /// The controller's baud rate (its `CB` setting).
    pub baud: u32,
    /// `SA n`: average n samples in the controller; absent: leave it.
    pub sample_average: Option<u32>,
    /// A stream silent this long is restarted, ms.
    pub stall_timeout_ms: u64,
}

impl Default for SerialSection {
    fn default() -> Self {
        SerialSection {
            port: String::new(),
            baud: 115_200,
            sample_average: None,
            stall_timeout_ms: 1000,
        }
    }
}

impl Default for AtiSection {
    fn default() -> Self {
        AtiSection {
            transport: AtiTransport::Rdt(RdtSection::default()),
            rate_hz: 800.0,
            counts_per_force: None,
            counts_per_torque: None,
            force_units: "N".into(),
            torque_units: "Nm".into(),
            bias_at_start: false,
            bias_each_episode: false,
            bias_samples: 100,
            frame_id: "ati_ft".into(),
            ring_capacity: 1 << 16,
            latency_ms: 0.0,
            ros2_topic: String::new(),
            ros2_domain_id: 0,
        }
    }
}

/// `[ati]` as written: every key of every transport, all optional. Keys that do not
/// belong to the chosen transport are refused by [`AtiSection`]'s conversion.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawAtiSection {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub transport: Option<String>,
    // rdt
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sensor: Option<String>,
    /// rdt and can.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub local: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub http: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mode: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub check_source_port: Option<bool>,
    // can
    #[serde(skip_serializing_if = "Option::is_none")]
    pub interface: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub base_id: Option<u8>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration_index: Option<u8>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reply_timeout_ms: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub matrix: Option<[[f32; 6]; 6]>,
    // serial
    #[serde(skip_serializing_if = "Option::is_none")]
    pub port: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baud: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sample_average: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stall_timeout_ms: Option<u64>,
    // every transport
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rate_hz: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub counts_per_force: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub counts_per_torque: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub force_units: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub torque_units: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bias_at_start: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bias_each_episode: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bias_samples: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frame_id: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ring_capacity: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latency_ms: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ros2_topic: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ros2_domain_id: Option<u16>,
}

impl TryFrom<RawAtiSection> for AtiSection {
    type Error = String;

    fn try_from(r: RawAtiSection) -> Result<Self, String> {
        let transport = r.transport.as_deref().unwrap_or("rdt");
        // Keys set for another transport than the chosen one: refused, naming both.
        let given: [(&str, bool, &[&str]); 11] = [
            ("sensor", r.sensor.is_some(), &["rdt"]),
            ("local", r.local.is_some(), &["rdt", "can"]),
            ("http", r.http.is_some(), &["rdt"]),
            ("mode", r.mode.is_some(), &["rdt"]),
            ("interface", r.interface.is_some(), &["can"]),
            ("base_id", r.base_id.is_some(), &["can"]),
            ("calibration_index", r.calibration_index.is_some(), &["can"]),
            ("reply_timeout_ms", r.reply_timeout_ms.is_some(), &["can"]),
            ("matrix", r.matrix.is_some(), &["can"]),
            ("port", r.port.is_some(), &["serial"]),
            ("baud", r.baud.is_some(), &["serial"]),
        ];
        let more: [(&str, bool, &[&str]); 3] = [
            ("check_source_port", r.check_source_port.is_some(), &["rdt"]),
            ("sample_average", r.sample_average.is_some(), &["serial"]),
            (
                "stall_timeout_ms",
                r.stall_timeout_ms.is_some(),
                &["rdt", "serial"],
            ),
        ];
        if !matches!(transport, "rdt" | "can" | "serial") {
            return Err(format!(
                "ati.transport = {transport:?} must be \"rdt\" (Net F/T over UDP), \"can\" \
                 (NETCANOEM over SocketCAN or cannelloni) or \"serial\" (F/T controller, ASCII)"
            ));
        }
        for (key, set, owners) in given.iter().chain(&more) {
            if *set && !owners.contains(&transport) {
                return Err(format!(
                    "ati.{key} belongs to transport = {:?}, but this [ati] has transport = \
                     {transport:?}",
                    owners[0]
                ));
            }
        }
        let t = match transport {
            "rdt" => {
                let d = RdtSection::default();
                let mode = match r.mode.as_deref() {
                    None | Some("realtime") => StreamMode::RealTime,
                    Some("buffered") => StreamMode::Buffered,
                    Some(other) => {
                        return Err(format!(
                            "ati.mode = {other:?} must be \"realtime\" or \"buffered\""
                        ))
                    }
                };
                AtiTransport::Rdt(RdtSection {
                    sensor: r.sensor.unwrap_or(d.sensor),
                    local: r.local.unwrap_or(d.local),
                    http: r.http.unwrap_or(d.http),
                    mode,
                    check_source_port: r.check_source_port.unwrap_or(d.check_source_port),
                    stall_timeout_ms: r.stall_timeout_ms.unwrap_or(d.stall_timeout_ms),
                })
            }
            "can" => {
                let d = CanSection::default();
                AtiTransport::Can(CanSection {
                    interface: r.interface.unwrap_or(d.interface),
                    local: r.local.unwrap_or(d.local),
                    base_id: r.base_id.unwrap_or(d.base_id),
                    calibration_index: r.calibration_index,
                    reply_timeout_ms: r.reply_timeout_ms.unwrap_or(d.reply_timeout_ms),
                    matrix: r.matrix,
                })
            }
            _ => {
                let d = SerialSection::default();
                AtiTransport::Serial(SerialSection {
                    port: r.port.unwrap_or(d.port),
                    baud: r.baud.unwrap_or(d.baud),
                    sample_average: r.sample_average,
                    stall_timeout_ms: r.stall_timeout_ms.unwrap_or(d.stall_timeout_ms),
                })
            }
        };
        let d = AtiSection::default();
        Ok(AtiSection {
            transport: t,
            rate_hz: r.rate_hz.unwrap_or(d.rate_hz),
            counts_per_force: r.counts_per_force,
            counts_per_torque: r.counts_per_torque,
            force_units: r.force_units.unwrap_or(d.force_units),
            torque_units: r.torque_units.unwrap_or(d.torque_units),
            bias_at_start: r.bias_at_start.unwrap_or(d.bias_at_start),
            bias_each_episode: r.bias_each_episode.unwrap_or(d.bias_each_episode),
            bias_samples: r.bias_samples.unwrap_or(d.bias_samples),
            frame_id: r.frame_id.unwrap_or(d.frame_id),
            ring_capacity: r.ring_capacity.unwrap_or(d.ring_capacity),
            latency_ms: r.latency_ms.unwrap_or(d.latency_ms),
            ros2_topic: r.ros2_topic.unwrap_or(d.ros2_topic),
            ros2_domain_id: r.ros2_domain_id.unwrap_or(d.ros2_domain_id),
        })
    }
}

impl From<AtiSection> for RawAtiSection {
    fn from(a: AtiSection) -> Self {
        let mut r = RawAtiSection {
            transport: Some(a.transport.name().into()),
            rate_hz: Some(a.rate_hz),
            counts_per_force: a.counts_per_force,
            counts_per_torque: a.counts_per_torque,
            force_units: Some(a.force_units),
            torque_units: Some(a.torque_units),
            bias_at_start: Some(a.bias_at_start),
            bias_each_episode: Some(a.bias_each_episode),
            bias_samples: Some(a.bias_samples),
            frame_id: Some(a.frame_id),
            ring_capacity: Some(a.ring_capacity),
            latency_ms: Some(a.latency_ms),
            ros2_topic: (!a.ros2_topic.is_empty()).then_some(a.ros2_topic),
            ros2_domain_id: Some(a.ros2_domain_id),
            ..Default::default()
        };
        match a.transport {
            AtiTransport::Rdt(t) => {
                r.sensor = Some(t.sensor);
                r.local = Some(t.local);
                r.http = Some(t.http);
                r.check_source_port = Some(t.check_source_port);
                r.stall_timeout_ms = Some(t.stall_timeout_ms);
                r.mode = Some(
                    match t.mode {
                        StreamMode::RealTime => "realtime",
                        StreamMode::Buffered => "buffered",
                    }
                    .into(),
                );
            }
            AtiTransport::Can(t) => {
                r.interface = Some(t.interface);
                r.local = Some(t.local);
                r.base_id = Some(t.base_id);
                r.calibration_index = t.calibration_index;
                r.reply_timeout_ms = Some(t.reply_timeout_ms);
                r.matrix = t.matrix;
            }
            AtiTransport::Serial(t) => {
                r.port = Some(t.port);
                r.baud = Some(t.baud);
                r.sample_average = t.sample_average;
                r.stall_timeout_ms = Some(t.stall_timeout_ms);
            }
        }
        r
    }
}

impl AtiSection {
    /// The driver configuration this section describes, addresses parsed and values
    /// checked (`path` only names the file in errors).
    pub fn resolve(&self, path: &Path) -> Result<TransportConfig, ConfigError> {
        let invalid = |msg: String| ConfigError::Invalid {
            path: path.to_owned(),
            msg,
        };
        let positive = |key: &str, v: Option<f64>| match v {
            Some(x) if !(x.is_finite() && x > 0.0) => Err(invalid(format!(
                "ati.{key} = {x} must be a positive number"
            ))),
            _ => Ok(()),
        };
        positive("counts_per_force", self.counts_per_force)?;
        positive("counts_per_torque", self.counts_per_torque)?;
        // Checked where a transport uses them (RDT reads its units from the sensor).
        let force_n = || {
            force_unit_to_newton(&self.force_units).ok_or_else(|| {
                invalid(format!(
                    "ati.force_units = {:?}: use N, kN, lbf, klbf, kgf or gf",
                    self.force_units
                ))
            })
        };
        let torque_nm = || {
            torque_unit_to_newton_metre(&self.torque_units).ok_or_else(|| {
                invalid(format!(
                    "ati.torque_units = {:?}: use Nm, Nmm, kNm, lbf-in, lbf-ft, kgf-cm or \
                     gf-cm",
                    self.torque_units
                ))
            })
        };
        let samples = self.bias_samples.max(1);
        Ok(match &self.transport {
            AtiTransport::Rdt(t) => {
                let sensor = parse_addr(path, "ati.sensor", &t.sensor, "192.168.1.1:49152")?;
                let local = parse_addr(path, "ati.local", &t.local, "0.0.0.0:0")?;
                let http = match t.http.as_str() {
                    "off" => None,
                    "" => Some(SocketAddr::new(sensor.ip(), 80)),
                    s => Some(parse_addr(path, "ati.http", s, "192.168.1.1:80")?),
                };
                let mut c = RdtConfig::new(sensor);
                c.local = local;
                c.http = http;
                if let (Some(f), Some(t)) = (self.counts_per_force, self.counts_per_torque) {
                    let mut cal = Calibration::offline(f, t);
                    cal.force_unit = self.force_units.clone();
                    cal.torque_unit = self.torque_units.clone();
                    c.calibration = Some(cal);
                }
                c.mode = t.mode;
                c.check_source_port = t.check_source_port;
                c.stall_timeout = Duration::from_millis(t.stall_timeout_ms);
                c.bias = BiasMode::Host { samples };
                TransportConfig::Rdt(c)
            }
            AtiTransport::Can(t) => {
                if t.base_id > 0x7F {
                    return Err(invalid(format!(
                        "ati.base_id = {:#X} must be at most 0x7F (11-bit ids)",
                        t.base_id
                    )));
                }
                match t.interface.strip_prefix(cannelloni::SCHEME) {
                    Some(peer) => {
                        parse_addr(path, "ati.interface", peer, "udp://192.168.1.50:20000")?;
                    }
                    None if t.interface.is_empty() || t.interface.len() > 15 => {
                        return Err(invalid(format!(
                            "ati.interface = {:?}: give the SocketCAN interface (can0) or \
                             a cannelloni peer (udp://ip:port)",
                            t.interface
                        )))
                    }
                    None => {}
                }
                if t.calibration_index.is_some_and(|i| i > 15) {
                    return Err(invalid(
                        "ati.calibration_index must be in 0..=15".to_string(),
                    ));
                }
                if t.reply_timeout_ms == 0 {
                    return Err(invalid("ati.reply_timeout_ms must be positive".into()));
                }
                let mut c = AtiCanConfig::new(t.interface.clone(), t.base_id);
                c.local = parse_addr(path, "ati.local", &t.local, "0.0.0.0:20000")?;
                c.poll_hz = self.rate_hz;
                c.calibration_index = t.calibration_index;
                c.reply_timeout = Duration::from_millis(t.reply_timeout_ms);
                c.bias_samples = samples;
                if let Some(matrix) = t.matrix {
                    force_n()?;
                    torque_nm()?;
                    let whole = |key: &str, v: Option<f64>| match v {
                        Some(x) if x.fract() == 0.0 && x >= 1.0 && x <= u32::MAX as f64 => {
                            Ok(x as u32)
                        }
                        _ => Err(invalid(format!(
                            "ati.matrix needs ati.{key}, a whole number of counts"
                        ))),
                    };
                    let code_err = |key: &str, v: &str| {
                        invalid(format!("ati.{key} = {v:?} has no ATI unit code"))
                    };
                    c.calibration = Some(CanCalibration {
                        matrix,
                        counts_per_force: whole("counts_per_force", self.counts_per_force)?,
                        counts_per_torque: whole("counts_per_torque", self.counts_per_torque)?,
                        force_unit: can::force_unit_code(&self.force_units)
                            .ok_or_else(|| code_err("force_units", &self.force_units))?,
                        torque_unit: can::torque_unit_code(&self.torque_units)
                            .ok_or_else(|| code_err("torque_units", &self.torque_units))?,
                        serial: String::new(),
                        firmware: (0, 0, 0),
                    });
                }
                TransportConfig::Can(c)
            }
            AtiTransport::Serial(t) => {
                if t.port.trim().is_empty() {
                    return Err(invalid(
                        "ati.port is empty: give the serial device, e.g. /dev/ttyUSB0".into(),
                    ));
                }
                if t.baud == 0 || t.stall_timeout_ms == 0 {
                    return Err(invalid(
                        "ati.baud and ati.stall_timeout_ms must be positive".into(),
                    ));
                }
                let mut c = AtiSerialConfig::new(t.port.clone(), t.baud);
                c.counts_per_force = self.counts_per_force.unwrap_or(1.0);
                c.counts_per_torque = self.counts_per_torque.unwrap_or(1.0);
                c.force_unit_newton = force_n()?;
                c.torque_unit_newton_metre = torque_nm()?;
                c.sample_average = t.sample_average;
                c.stall_timeout = Duration::from_millis(t.stall_timeout_ms);
                c.bias_samples = samples;
                TransportConfig::Serial(c)
            }
        })
    }
}

/// How daq reaches a dVRK arm.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum PsmTransport {
    /// sawSocketStreamer: UDP JSON (`local`, `streamer_ip`).
    #[default]
    Streamer,
    /// dvrk_ros2's CRTK topics over DDS (`namespace`, `domain_id`); no ROS installation
    /// needed.
    Ros2,
}

/// One dVRK PSM, through sawSocketStreamer or ROS 2.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PsmSection {
    /// `PSM1` or `PSM2`.
    pub arm: String,
    /// `streamer` (default) or `ros2`.
    pub transport: PsmTransport,
    /// Streamer: local address the streamer sends to (the streamer file's ip/port).
    pub local: String,
    /// Streamer: the dVRK computer's IP (telemetry from elsewhere is dropped).
    pub streamer_ip: String,
    /// ROS 2: the arm's namespace (default: the arm's name, `PSM1`, as dvrk_ros2 uses).
    pub namespace: String,
    /// ROS 2: the DDS domain (`ROS_DOMAIN_ID` of the dVRK computer), 0 to 232.
    pub domain_id: u16,
    /// The streamer's source port when known (normally learned from telemetry).
    pub streamer_port: Option<u16>,
    /// Telemetry period of the streamer, Hz (what the monitor expects, and what a gap
    /// in the dVRK `Timestamp` is counted against).
    pub rate_hz: f64,
    /// Telemetry silence after which a warning is logged and the driver may take the
    /// stream from another port of the streamer's IP (and sends `{}` to win it back), ms.
    pub silence_ms: u64,
    /// Forward commands from the runner's command ring to this arm.
    pub forward_commands: bool,
    pub ring_capacity: usize,
    /// How long after the arm is where its telemetry says that telemetry reaches daq,
    /// ms (0: none known). Taken off the arrival stamps of its joints, setpoints and
    /// operating state; see `schemas::latency`.
    pub latency_ms: f64,
}

impl Default for PsmSection {
    fn default() -> Self {
        PsmSection {
            arm: String::new(),
            transport: PsmTransport::Streamer,
            local: String::new(),
            streamer_ip: String::new(),
            namespace: String::new(),
            domain_id: 0,
            streamer_port: None,
            rate_hz: 100.0,
            silence_ms: 200,
            forward_commands: true,
            ring_capacity: 1 << 12,
            latency_ms: 0.0,
        }
    }
}

/// The stereo camera.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraSection {
    /// `mjpeg_http`, `v4l2` or `gstreamer`.
    pub driver: String,
    /// Source of each eye: a URL (`http://host:port/left`), a device or a pipeline.
    pub left: String,
    pub right: String,
    pub fps: f64,
    pub width: u32,
    pub height: u32,
    /// Largest frame accepted, KiB (frame pool slot size).
    pub max_frame_kib: usize,
    /// Frame pool slots per eye.
    pub slots: usize,
    /// How long after the scene is as a frame shows it that the whole frame reaches
    /// daq (exposure, encoding, the capture card), ms (0: none known). Taken off both
    /// eyes' arrival stamps; see `schemas::latency`.
    pub latency_ms: f64,
}

impl Default for CameraSection {
    fn default() -> Self {
        CameraSection {
            driver: "mjpeg_http".into(),
            left: String::new(),
            right: String::new(),
            fps: 30.0,
            width: 640,
            height: 480,
            max_frame_kib: 1024,
            slots: 64,
            latency_ms: 0.0,
        }
    }
}

/// The command path from a policy runner.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CommandsSection {
    /// Watch for the runner's command ring and forward what it sends.
    pub enabled: bool,
    /// Capacity of the relay and "commands sent" rings.
    pub ring_capacity: usize,
}

impl Default for CommandsSection {
    fn default() -> Self {
        CommandsSection {
            enabled: true,
            ring_capacity: 1 << 12,
        }
    }
}

/// A PSM section with its addresses parsed.
#[derive(Clone, Debug)]
pub struct PsmResolved {
    pub arm: schemas::Arm,
    pub endpoint: PsmEndpoint,
}

/// Where one arm is reached, parsed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PsmEndpoint {
    Streamer {
        local: SocketAddr,
        streamer_ip: IpAddr,
    },
    Ros2 {
        namespace: String,
        domain_id: u16,
    },
}

impl RigConfig {
    /// Each device's latency offset (`latency_ms` of `[ati]`, each `[[psm]]` and
    /// `[camera]`), checked: what the rig's rings take off the arrival stamps and what
    /// every episode records.
    pub fn latencies(&self) -> Result<Latencies, String> {
        let mut l = Latencies::default();
        let mut put = |key: &str, s: Source, ms: f64| {
            let ns = schemas::latency::ms_to_ns(s, ms).map_err(|_| {
                format!(
                    "{key} = {ms} must be a number of milliseconds from 0 to {}",
                    schemas::latency::MAX_LATENCY_MS
                )
            })?;
            l.set(s, ns);
            Ok::<(), String>(())
        };
        if let Some(a) = &self.ati {
            put("ati.latency_ms", Source::Ft, a.latency_ms)?;
        }
        for p in &self.psm {
            let s = match p.arm.as_str() {
                "PSM1" => Source::Psm1,
                "PSM2" => Source::Psm2,
                _ => continue, // refused by name in `check`
            };
            put(&format!("psm.latency_ms ({})", p.arm), s, p.latency_ms)?;
        }
        if let Some(c) = &self.camera {
            put("camera.latency_ms", Source::Camera, c.latency_ms)?;
        }
        Ok(l)
    }

    /// Reads and checks a rig file.
    pub fn load(path: &Path) -> Result<(RigConfig, String), ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        let cfg = RigConfig::parse(&text, path)?;
        Ok((cfg, text))
    }

    /// Parses and checks rig-file text (`path` only names it in errors).
    pub fn parse(text: &str, path: &Path) -> Result<RigConfig, ConfigError> {
        let cfg: RigConfig = toml::from_str(text).map_err(|e| {
            let location = match e.span() {
                Some(span) => {
                    let line = text[..span.start.min(text.len())].matches('\n').count() + 1;
                    format!("line {line}")
                }
                None => "top level".into(),
            };
            ConfigError::Parse {
                path: path.to_owned(),
                location,
                message: e.message().trim().replace('\n', " "),
            }
        })?;
        cfg.check(path)?;
        Ok(cfg)
    }

    fn check(&self, path: &Path) -> Result<(), ConfigError> {
        let invalid = |msg: String| ConfigError::Invalid {
            path: path.to_owned(),
            msg,
        };
        // An existing ring folder must be private now; a missing one is made so.
        let rd = &self.session.ring_dir;
        if rd.exists() {
            crate::ring::check_private_dir(rd).map_err(|why| {
                invalid(format!(
                    "session.ring_dir = {:?}: {why}; remove the key (the default {:?} is \
                     private) or name a folder only you can write",
                    rd.display().to_string(),
                    crate::ring::default_dir().display().to_string()
                ))
            })?;
        }
        self.session.check_group().map_err(invalid)?;
        if !(0..=99).contains(&self.session.rt_priority) {
            return Err(invalid(format!(
                "session.rt_priority = {} must be 0 (the normal scheduler) to 99",
                self.session.rt_priority
            )));
        }
        if let Some(a) = &self.ati {
            a.resolve(path)?;
            if !a.ros2_topic.is_empty() {
                #[cfg(feature = "ros2")]
                crate::ros2_wrench::check_topic(&a.ros2_topic)
                    .map_err(|m| invalid(format!("ati.ros2_topic: {m}")))?;
                #[cfg(not(feature = "ros2"))]
                return Err(invalid(
                    "ati.ros2_topic: this daq was built without the ros2 feature".into(),
                ));
            }
            if a.ros2_domain_id > 232 {
                return Err(invalid(format!(
                    "ati.ros2_domain_id = {}: ROS 2 domains are 0 to 232",
                    a.ros2_domain_id
                )));
            }
            if !(a.rate_hz > 0.0 && a.rate_hz <= 7000.0) {
                return Err(invalid(format!(
                    "ati.rate_hz = {} must be in (0, 7000]",
                    a.rate_hz
                )));
            }
            check_capacity("ati.ring_capacity", a.ring_capacity).map_err(invalid)?;
            if let AtiTransport::Rdt(t) = &a.transport {
                if !(1..=60_000).contains(&t.stall_timeout_ms) {
                    return Err(invalid(format!(
                        "ati.stall_timeout_ms = {} must be 1 to 60000",
                        t.stall_timeout_ms
                    )));
                }
            }
        }
        let mut arms: Vec<PsmResolved> = Vec::new();
        for (i, p) in self.psm.iter().enumerate() {
            let r = self.resolve_psm(p, i, path)?;
            if arms.iter().any(|a| a.arm == r.arm) {
                return Err(invalid(format!("{} appears twice in [[psm]]", p.arm)));
            }
            // Two arms on one UDP port would read each other's telemetry; two on one
            // namespace would read the same topics.
            for a in &arms {
                match (&a.endpoint, &r.endpoint) {
                    (
                        PsmEndpoint::Streamer { local: x, .. },
                        PsmEndpoint::Streamer { local: y, .. },
                    ) if same_port(*x, *y) => {
                        return Err(invalid(format!(
                            "psm[{i}].local = {:?}: {:?} already listens on port {}; give \
                             each arm its own port",
                            p.local,
                            a.arm,
                            y.port()
                        )));
                    }
                    (PsmEndpoint::Ros2 { .. }, PsmEndpoint::Ros2 { .. })
                        if a.endpoint == r.endpoint =>
                    {
                        return Err(invalid(format!(
                            "psm[{i}].namespace: {:?} already uses that namespace in that \
                             domain; give each arm its own",
                            a.arm
                        )));
                    }
                    _ => {}
                }
            }
            arms.push(r);
            check_capacity("psm.ring_capacity", p.ring_capacity).map_err(invalid)?;
            // The loss grid has a slot per expected sample: an infinite rate has none.
            if !(p.rate_hz > 0.0 && p.rate_hz <= 10_000.0) {
                return Err(invalid(format!(
                    "psm.rate_hz = {} must be in (0, 10000]",
                    p.rate_hz
                )));
            }
            if !(1..=60_000).contains(&p.silence_ms) {
                return Err(invalid(format!(
                    "psm.silence_ms = {} must be 1 to 60000",
                    p.silence_ms
                )));
            }
        }
        if let Some(c) = &self.camera {
            match c.driver.as_str() {
                "mjpeg_http" => {
                    for (k, u) in [("camera.left", &c.left), ("camera.right", &c.right)] {
                        parse_http_url(u).map_err(|m| invalid(format!("{k}: {m}")))?;
                    }
                }
                "v4l2" | "gstreamer" => {
                    for (k, u) in [("camera.left", &c.left), ("camera.right", &c.right)] {
                        if u.trim().is_empty() {
                            return Err(invalid(format!(
                                "{k} is empty: give the device (v4l2, e.g. /dev/video0) or the pipeline ending in appsink (gstreamer)"
                            )));
                        }
                    }
                    if c.driver == "gstreamer" && !cfg!(feature = "gstreamer") {
                        return Err(invalid(
                            "camera.driver = \"gstreamer\": this daq was built without GStreamer; rebuild with `cargo build --release -p daq --features gstreamer`".into(),
                        ));
                    }
                }
                other => {
                    return Err(invalid(format!(
                        "camera.driver = {other:?}: use \"mjpeg_http\", \"v4l2\" or \"gstreamer\""
                    )))
                }
            }
            check_capacity("camera.slots", c.slots).map_err(invalid)?;
            if !(c.fps.is_finite() && c.fps > 0.0 && c.fps <= 240.0) {
                return Err(invalid(format!(
                    "camera.fps = {} must be in (0, 240]",
                    c.fps
                )));
            }
            for (k, v) in [("camera.width", c.width), ("camera.height", c.height)] {
                if !(16..=8192).contains(&v) {
                    return Err(invalid(format!("{k} = {v} must be 16 to 8192 pixels")));
                }
            }
            // A slot smaller than a frame drops every frame; 64 KiB holds a 640x480
            // MJPEG frame at ordinary quality.
            if !(64..=65_536).contains(&c.max_frame_kib) {
                return Err(invalid(format!(
                    "camera.max_frame_kib = {} must be 64 to 65536 (a frame larger than \
                     this is dropped)",
                    c.max_frame_kib
                )));
            }
            let pool = 2 * c.slots as u128 * c.max_frame_kib as u128 * 1024;
            if pool > MAX_SHARED_BYTES {
                return Err(invalid(format!(
                    "camera.slots x camera.max_frame_kib = {} MiB for the two eyes, more \
                     than the {} MiB daq maps; lower one of them",
                    pool >> 20,
                    MAX_SHARED_BYTES >> 20
                )));
            }
        }
        self.latencies().map_err(invalid)?;
        check_capacity("commands.ring_capacity", self.commands.ring_capacity).map_err(invalid)?;
        let r = &self.recorder;
        if r.compression_level > 22 {
            return Err(invalid(format!(
                "recorder.compression_level = {} must be 0 (zstd's default) to 22",
                r.compression_level
            )));
        }
        if r.compression_threads > 64 {
            return Err(invalid(format!(
                "recorder.compression_threads = {} must be 0 to 64",
                r.compression_threads
            )));
        }
        if !(1..=1 << 20).contains(&r.chunk_size_kib) {
            return Err(invalid(format!(
                "recorder.chunk_size_kib = {} must be 1 to 1048576 (1 GiB)",
                r.chunk_size_kib
            )));
        }
        // In bytes it must not wrap: 2^44 MiB would wrap to 0 and disable the check.
        if r.min_free_mib > MAX_MIN_FREE_MIB {
            return Err(invalid(format!(
                "recorder.min_free_mib = {} must be at most {MAX_MIN_FREE_MIB} (1 EiB)",
                r.min_free_mib
            )));
        }
        if self.recorder.compression != "zstd" && self.recorder.compression != "none" {
            return Err(invalid(format!(
                "recorder.compression = {:?} must be \"zstd\" or \"none\"",
                self.recorder.compression
            )));
        }
        if self.recorder.flush_interval_ms == 0 || self.recorder.flush_interval_ms > 1000 {
            return Err(invalid(format!(
                "recorder.flush_interval_ms = {} must be in 1..=1000 (a crash loses at most \
                 this much)",
                self.recorder.flush_interval_ms
            )));
        }
        Ok(())
    }

    /// The `i`th PSM's addresses, parsed.
    pub fn resolve_psm(
        &self,
        p: &PsmSection,
        i: usize,
        path: &Path,
    ) -> Result<PsmResolved, ConfigError> {
        let arm = match p.arm.as_str() {
            "PSM1" => schemas::Arm::Psm1,
            "PSM2" => schemas::Arm::Psm2,
            other => {
                return Err(ConfigError::Invalid {
                    path: path.to_owned(),
                    msg: format!("psm[{i}].arm = {other:?} must be \"PSM1\" or \"PSM2\""),
                })
            }
        };
        let invalid = |msg: String| ConfigError::Invalid {
            path: path.to_owned(),
            msg,
        };
        if p.transport == PsmTransport::Ros2 {
            if !p.local.is_empty() || !p.streamer_ip.is_empty() || p.streamer_port.is_some() {
                return Err(invalid(format!(
                    "psm[{i}]: local, streamer_ip and streamer_port are for transport = \
                     \"streamer\"; over ROS 2 give namespace and domain_id"
                )));
            }
            if p.domain_id > 232 {
                return Err(invalid(format!(
                    "psm[{i}].domain_id = {}: ROS 2 domains are 0 to 232",
                    p.domain_id
                )));
            }
            let namespace = if p.namespace.is_empty() {
                arm.name().to_owned()
            } else {
                p.namespace.trim_matches('/').to_owned()
            };
            let ok = |c: char| c.is_ascii_alphanumeric() || c == '_' || c == '/';
            if namespace.is_empty()
                || !namespace.chars().all(ok)
                || namespace.contains("//")
                || namespace.starts_with(|c: char| c.is_ascii_digit())
            {
                return Err(invalid(format!(
                    "psm[{i}].namespace = {:?} is not a ROS namespace (letters, digits, _ \
                     and /, e.g. \"PSM1\")",
                    p.namespace
                )));
            }
            return Ok(PsmResolved {
                arm,
                endpoint: PsmEndpoint::Ros2 {
                    namespace,
                    domain_id: p.domain_id,
                },
            });
        }
        if !p.namespace.is_empty() || p.domain_id != 0 {
            return Err(invalid(format!(
                "psm[{i}]: namespace and domain_id are for transport = \"ros2\""
            )));
        }
        let local = parse_addr(path, "psm.local", &p.local, "0.0.0.0:48051")?;
        let streamer_ip = p
            .streamer_ip
            .parse::<IpAddr>()
            .map_err(|_| ConfigError::Address {
                path: path.to_owned(),
                key: format!("psm[{i}].streamer_ip"),
                value: p.streamer_ip.clone(),
                what: "IP address",
                example: "\"192.168.0.10\"",
            })?;
        Ok(PsmResolved {
            arm,
            endpoint: PsmEndpoint::Streamer { local, streamer_ip },
        })
    }
}

/// `http://host:port/path` → (address, `/path`); the host must be an IP or resolve.
pub fn parse_http_url(url: &str) -> Result<(SocketAddr, String), String> {
    use std::net::ToSocketAddrs;
    let rest = url.strip_prefix("http://").ok_or_else(|| {
        format!("{url:?} must start with http:// (e.g. \"http://192.168.0.20:8080/left\")")
    })?;
    let (hostport, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/"),
    };
    let hp = if hostport.contains(':') {
        hostport.to_owned()
    } else {
        format!("{hostport}:80")
    };
    let addr = hp
        .to_socket_addrs()
        .ok()
        .and_then(|mut a| a.next())
        .ok_or_else(|| format!("{url:?}: cannot resolve {hostport:?}"))?;
    Ok((addr, path.to_owned()))
}

/// The most slots a ring may have: 2^20 is 150 s of F/T at 7 kHz; more would map
/// gigabytes of shared memory (2^40 aborted at allocation).
pub const MAX_RING_CAPACITY: usize = 1 << 20;
/// The most a camera's frame pools may map, both eyes together.
const MAX_SHARED_BYTES: u128 = 4 << 30;
/// `recorder.min_free_mib`'s largest value, so that it times 2^20 fits a u64.
pub const MAX_MIN_FREE_MIB: u64 = 1 << 40;

fn check_capacity(key: &str, c: usize) -> Result<(), String> {
    if !(2..=MAX_RING_CAPACITY).contains(&c) || !c.is_power_of_two() {
        return Err(format!(
            "{key} = {c} must be a power of two, 2 to {MAX_RING_CAPACITY}"
        ));
    }
    Ok(())
}

/// Whether two listening addresses would share a UDP port (same port, and the same
/// IP or either one the wildcard).
fn same_port(a: SocketAddr, b: SocketAddr) -> bool {
    a.port() == b.port() && (a.ip() == b.ip() || a.ip().is_unspecified() || b.ip().is_unspecified())
}

fn parse_addr(
    path: &Path,
    key: &str,
    value: &str,
    example: &'static str,
) -> Result<SocketAddr, ConfigError> {
    value.parse().map_err(|_| ConfigError::Address {
        path: path.to_owned(),
        key: key.into(),
        value: value.into(),
        what: "socket address (ip:port)",
        example,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const EXAMPLE: &str = include_str!("../rigs/stanford-dvrk.toml");

    #[test]
    fn the_example_rig_parses() {
        let cfg = RigConfig::parse(EXAMPLE, Path::new("stanford-dvrk.toml")).unwrap();
        assert_eq!(cfg.psm.len(), 2);
        assert!(cfg.ati.is_some() && cfg.camera.is_some());
        let sim = include_str!("../rigs/sim-loopback.toml");
        RigConfig::parse(sim, Path::new("sim-loopback.toml")).unwrap();
    }

    #[test]
    fn a_ros2_arm_is_reached_by_namespace_and_domain_and_nothing_else() {
        let f = include_str!("../rigs/stanford-dvrk-ros2.toml");
        let cfg = RigConfig::parse(f, Path::new("stanford-dvrk-ros2.toml")).unwrap();
        let p = Path::new("r.toml");
        let r = cfg.resolve_psm(&cfg.psm[1], 1, p).unwrap();
        assert_eq!(
            r.endpoint,
            PsmEndpoint::Ros2 {
                namespace: "PSM2".into(),
                domain_id: 0
            }
        );
        // The namespace defaults to the arm's name, slashes trimmed.
        let one = |extra: &str| {
            RigConfig::parse(
                &format!("[[psm]]\narm = \"PSM1\"\ntransport = \"ros2\"\n{extra}"),
                p,
            )
        };
        let c = one("").unwrap();
        let r = c.resolve_psm(&c.psm[0], 0, p).unwrap();
        assert!(
            matches!(r.endpoint, PsmEndpoint::Ros2 { ref namespace, .. } if namespace == "PSM1")
        );
        let c = one("namespace = \"/lab/PSM1/\"\ndomain_id = 7\n").unwrap();
        let r = c.resolve_psm(&c.psm[0], 0, p).unwrap();
        assert_eq!(
            r.endpoint,
            PsmEndpoint::Ros2 {
                namespace: "lab/PSM1".into(),
                domain_id: 7
            }
        );
        for (extra, says) in [
            (
                "streamer_ip = \"1.2.3.4\"\n",
                "are for transport = \"streamer\"",
            ),
            ("domain_id = 233\n", "0 to 232"),
            ("namespace = \"PSM 1\"\n", "not a ROS namespace"),
        ] {
            let e = one(extra).unwrap_err().to_string();
            assert!(e.contains(says), "{extra}: {e}");
        }
        // And the streamer's arms do not take ROS keys.
        let e = RigConfig::parse(
            "[[psm]]\narm = \"PSM1\"\nlocal = \"0.0.0.0:48051\"\nstreamer_ip = \"1.2.3.4\"\n\
             domain_id = 3\n",
            p,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("are for transport = \"ros2\""), "{e}");
        // Two arms on one namespace of one domain would read each other's topics.
        let e = RigConfig::parse(
            "[[psm]]\narm = \"PSM1\"\ntransport = \"ros2\"\nnamespace = \"X\"\n\
             [[psm]]\narm = \"PSM2\"\ntransport = \"ros2\"\nnamespace = \"X\"\n",
            p,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("already uses that namespace"), "{e}");
    }

    #[test]
    fn rt_priority_out_of_range_is_named() {
        let cfg = RigConfig::parse("[session]\nrt_priority = 120\n", Path::new("r.toml"));
        let e = cfg.unwrap_err().to_string();
        assert!(e.contains("session.rt_priority = 120"), "{e}");
        let ok = RigConfig::parse("[session]\nrt_priority = 0\n", Path::new("r.toml")).unwrap();
        assert_eq!(ok.session.rt_priority, 0);
        assert_eq!(RigConfig::default().session.rt_priority, 40);
    }

    #[test]
    fn unknown_key_names_line_and_key() {
        let e = RigConfig::parse(
            "[ati]\nsensor = \"1.2.3.4:49152\"\nrate = 800\n",
            Path::new("r.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("line 3") && e.contains("unknown field `rate`"),
            "{e}"
        );
        assert!(!e.contains('\n'), "{e}");
    }

    #[test]
    fn camera_drivers_are_checked() {
        let rig = |driver: &str, left: &str| {
            RigConfig::parse(
                &format!(
                    "[camera]\ndriver = \"{driver}\"\nleft = \"{left}\"\nright = \"{left}\"\n"
                ),
                Path::new("r.toml"),
            )
        };
        assert!(rig("v4l2", "/dev/video0").is_ok());
        assert!(rig("mjpeg_http", "http://127.0.0.1:8090/left").is_ok());
        let e = rig("v4l2", "").unwrap_err().to_string();
        assert!(e.contains("camera.left is empty"), "{e}");
        let e = rig("webcam", "x").unwrap_err().to_string();
        assert!(
            e.contains("\"mjpeg_http\", \"v4l2\" or \"gstreamer\""),
            "{e}"
        );
        let g = rig("gstreamer", "videotestsrc ! jpegenc ! appsink");
        assert_eq!(g.is_ok(), cfg!(feature = "gstreamer"), "{g:?}");
    }

    #[test]
    fn bad_address_names_the_key() {
        let e = RigConfig::parse("[ati]\nsensor = \"192.168.1.1\"\n", Path::new("r.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("ati.sensor") && e.contains("192.168.1.1:49152"),
            "{e}"
        );
        let e = RigConfig::parse(
            "[[psm]]\narm = \"PSM3\"\nlocal = \"0.0.0.0:1\"\nstreamer_ip = \"1.2.3.4\"\n",
            Path::new("r.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("PSM3"), "{e}");
    }

    #[test]
    fn ati_transports_are_a_tagged_enum() {
        let p = Path::new("r.toml");
        // No transport key: RDT, as every rig file written before CAN and serial.
        let rdt = RigConfig::parse("[ati]\nsensor = \"1.2.3.4:49152\"\n", p).unwrap();
        let a = rdt.ati.unwrap();
        assert!(matches!(&a.transport, AtiTransport::Rdt(r) if r.mode == StreamMode::RealTime));
        let can = RigConfig::parse(
            "[ati]\ntransport = \"can\"\ninterface = \"udp://127.0.0.1:20000\"\n\
             local = \"127.0.0.1:20001\"\nbase_id = 0x20\nrate_hz = 500.0\n",
            p,
        )
        .unwrap();
        let a = can.ati.unwrap();
        match a.resolve(p).unwrap() {
            TransportConfig::Can(c) => {
                assert_eq!((c.base_id, c.poll_hz), (0x20, 500.0));
                assert_eq!(c.local, "127.0.0.1:20001".parse().unwrap());
                assert!(c.calibration.is_none());
            }
            other => panic!("{other:?}"),
        }
        let serial = RigConfig::parse(
            "[ati]\ntransport = \"serial\"\nport = \"/dev/ttyUSB0\"\nbaud = 19200\n\
             counts_per_force = 100.0\nforce_units = \"lbf\"\n",
            p,
        )
        .unwrap();
        match serial.ati.unwrap().resolve(p).unwrap() {
            TransportConfig::Serial(c) => {
                assert_eq!(
                    (c.baud, c.counts_per_force, c.counts_per_torque),
                    (19200, 100.0, 1.0)
                );
                assert!((c.force_unit_newton - 4.448_221_615_260_5).abs() < 1e-12);
            }
            other => panic!("{other:?}"),
        }
        // An offline CAN calibration: matrix, whole counts and unit codes.
        let mut m = String::from("matrix = [");
        for i in 0..6 {
            let row: Vec<String> = (0..6)
                .map(|j| if i == j { "1.0".into() } else { "0.0".into() })
                .collect();
            m.push_str(&format!("[{}],", row.join(", ")));
        }
        m.push(']');
        let text = format!(
            "[ati]\ntransport = \"can\"\ninterface = \"can0\"\n{m}\n\
             counts_per_force = 1000.0\ncounts_per_torque = 2000.0\n"
        );
        let c = RigConfig::parse(&text, p).unwrap();
        match c.ati.unwrap().resolve(p).unwrap() {
            TransportConfig::Can(c) => {
                let cal = c.calibration.unwrap();
                assert_eq!(
                    (cal.counts_per_force, cal.force_unit, cal.torque_unit),
                    (1000, 2, 3)
                );
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn bad_ati_values_name_the_key() {
        let e = |text: &str| {
            RigConfig::parse(text, Path::new("r.toml"))
                .unwrap_err()
                .to_string()
        };
        let m = e("[ati]\ntransport = \"usb\"\n");
        assert!(m.contains("ati.transport = \"usb\""), "{m}");
        let m = e("[ati]\nsensor = \"1.2.3.4:49152\"\nmode = \"fast\"\n");
        assert!(m.contains("ati.mode = \"fast\""), "{m}");
        let m = e("[ati]\ntransport = \"serial\"\nport = \"/dev/ttyS0\"\nsensor = \"1.2.3.4:1\"\n");
        assert!(
            m.contains("ati.sensor belongs to transport = \"rdt\""),
            "{m}"
        );
        let m = e("[ati]\ntransport = \"can\"\ninterface = \"can0\"\nbase_id = 0x80\n");
        assert!(m.contains("ati.base_id"), "{m}");
        let m = e("[ati]\ntransport = \"can\"\ninterface = \"udp://nowhere\"\n");
        assert!(m.contains("ati.interface"), "{m}");
        let m = e("[ati]\ntransport = \"can\"\n");
        assert!(m.contains("ati.interface"), "{m}");
        let m = e("[ati]\ntransport = \"serial\"\n");
        assert!(m.contains("ati.port"), "{m}");
        let m = e("[ati]\ntransport = \"serial\"\nport = \"/dev/x\"\nforce_units = \"furlong\"\n");
        assert!(m.contains("ati.force_units"), "{m}");
        let m = e("[ati]\ntransport = \"can\"\ninterface = \"can0\"\nmatrix = [[1.0,0.0,0.0,0.0,0.0,0.0],[0.0,1.0,0.0,0.0,0.0,0.0],[0.0,0.0,1.0,0.0,0.0,0.0],[0.0,0.0,0.0,1.0,0.0,0.0],[0.0,0.0,0.0,0.0,1.0,0.0],[0.0,0.0,0.0,0.0,0.0,1.0]]\n");
        assert!(m.contains("ati.counts_per_force"), "{m}");
    }

    #[test]
    fn rdt_silence_before_a_repin_comes_from_the_rig_file() {
        let cfg = RigConfig::parse(
            "[ati]\nsensor = \"1.2.3.4:49152\"\nhttp = \"off\"\ncounts_per_force = 1e6\n\
             counts_per_torque = 1e6\nstall_timeout_ms = 150\n",
            Path::new("r.toml"),
        )
        .unwrap();
        let a = cfg.ati.as_ref().unwrap();
        match a.resolve(Path::new("r.toml")).unwrap() {
            crate::drivers::ati::TransportConfig::Rdt(c) => {
                assert_eq!(c.stall_timeout, Duration::from_millis(150))
            }
            _ => panic!("not rdt"),
        }
        let shown = toml::to_string(&cfg).unwrap();
        assert!(shown.contains("stall_timeout_ms = 150"), "{shown}");
    }

    #[test]
    fn values_that_cannot_work_are_refused_by_key() {
        let e = |text: &str| match RigConfig::parse(text, Path::new("r.toml")) {
            Ok(_) => panic!("accepted: {text}"),
            Err(e) => e.to_string(),
        };
        let cam = "[camera]\ndriver = \"v4l2\"\nleft = \"/dev/video0\"\nright = \"/dev/video1\"\n";
        for (text, key) in [
            (
                "[commands]\nring_capacity = 1099511627776\n",
                "commands.ring_capacity",
            ),
            (
                "[recorder]\nmin_free_mib = 17592186044416\n",
                "recorder.min_free_mib",
            ),
            (
                "[recorder]\nchunk_size_kib = 0\n",
                "recorder.chunk_size_kib",
            ),
            (
                "[recorder]\ncompression_level = 30\n",
                "recorder.compression_level",
            ),
            (&format!("{cam}max_frame_kib = 8\n"), "camera.max_frame_kib"),
            (&format!("{cam}fps = nan\n"), "camera.fps"),
            (&format!("{cam}fps = -30.0\n"), "camera.fps"),
            (&format!("{cam}width = 0\n"), "camera.width"),
            (
                &format!("{cam}slots = 1048576\nmax_frame_kib = 4096\n"),
                "camera.slots",
            ),
            (
                "[ati]\nsensor = \"1.2.3.4:49152\"\ncounts_per_force = 0.0\n",
                "ati.counts_per_force",
            ),
            (
                "[[psm]]\narm = \"PSM1\"\nlocal = \"0.0.0.0:48051\"\nstreamer_ip = \"1.2.3.4\"\n\
                 [[psm]]\narm = \"PSM2\"\nlocal = \"127.0.0.1:48051\"\nstreamer_ip = \"1.2.3.4\"\n",
                "psm[1].local",
            ),
            (
                "[[psm]]\narm = \"PSM1\"\nlocal = \"0.0.0.0:48051\"\nstreamer_ip = \"1.2.3.4\"\n\
                 rate_hz = inf\n",
                "psm.rate_hz",
            ),
            (
                "[ati]\nsensor = \"1.2.3.4:49152\"\nstall_timeout_ms = 0\n",
                "ati.stall_timeout_ms",
            ),
            (
                "[[psm]]\narm = \"PSM1\"\nlocal = \"0.0.0.0:48051\"\nstreamer_ip = \"1.2.3.4\"\n\
                 silence_ms = 0\n",
                "psm.silence_ms",
            ),
        ] {
            let m = e(text);
            assert!(m.contains(key), "{key}: {m}");
        }
        // The defaults and the edges of the ranges still pass.
        RigConfig::parse(
            &format!(
                "{cam}max_frame_kib = 64\nfps = 240.0\n[recorder]\nmin_free_mib = 1099511627776\n"
            ),
            Path::new("r.toml"),
        )
        .unwrap();
    }

    #[test]
    fn printed_rigs_parse_back_the_same() {
        let p = Path::new("r.toml");
        for text in [
            EXAMPLE,
            include_str!("../rigs/sim-loopback.toml"),
            "[ati]\ntransport = \"can\"\ninterface = \"udp://10.0.0.2:20000\"\n",
            "[ati]\ntransport = \"serial\"\nport = \"/dev/ttyUSB0\"\nsample_average = 4\n",
        ] {
            let cfg = RigConfig::parse(text, p).unwrap();
            let printed = toml::to_string_pretty(&cfg).unwrap();
            let again = RigConfig::parse(&printed, p).unwrap();
            assert_eq!(again.ati, cfg.ati, "{printed}");
            let t = cfg.ati.as_ref().map_or("rdt", |a| a.transport.name());
            assert!(
                printed.contains(&format!("transport = \"{t}\"")),
                "{printed}"
            );
        }
    }
}
