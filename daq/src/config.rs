//! The rig file: one TOML file describing the sensors, their addresses and rates, the
//! cameras, where rings and recordings go, and who records what.
//!
//! Every section and key has a default except the device addresses; unknown keys are
//! refused (`deny_unknown_fields`) so a typo never silently falls back to a default.
//! Addresses are parsed here, so a bad one is reported with its key before anything
//! starts. See `daq/rigs/stanford-dvrk.toml` for a commented example.

use serde::{Deserialize, Serialize};
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};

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
    /// Folder of the shared-memory rings.
    pub ring_dir: PathBuf,
    pub operator: String,
    pub tissue: String,
    /// `SCHED_FIFO` priority of the driver threads (1–99; 0 = the normal scheduler).
    /// Below the policy runner's control thread (50): it must never wait for a driver.
    pub rt_priority: i32,
}

impl Default for SessionConfig {
    fn default() -> Self {
        SessionConfig {
            output_dir: PathBuf::from("recordings"),
            ring_dir: PathBuf::from(crate::ring::DEFAULT_DIR),
            operator: String::new(),
            tissue: String::new(),
            rt_priority: 40,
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
        }
    }
}

/// ATI Net F/T over RDT (UDP).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AtiSection {
    /// `rdt` (Net F/T). CAN and serial come with their drivers.
    pub transport: String,
    /// The sensor's RDT address, `ip:49152`.
    pub sensor: String,
    /// Local address to receive on (`0.0.0.0:0`: any interface, ephemeral port).
    pub local: String,
    /// The sensor's web server (calibration page); empty: `<sensor ip>:80`; `off`: offline.
    pub http: String,
    /// The rate the sensor is set to (`comrdtrate`), Hz: what the monitor expects.
    pub rate_hz: f64,
    /// `realtime` (one record per datagram) or `buffered`.
    pub mode: String,
    /// Offline calibration (used when the page cannot be read, or `http = "off"`).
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
}

impl Default for AtiSection {
    fn default() -> Self {
        AtiSection {
            transport: "rdt".into(),
            sensor: String::new(),
            local: "0.0.0.0:0".into(),
            http: String::new(),
            rate_hz: 800.0,
            mode: "realtime".into(),
            counts_per_force: None,
            counts_per_torque: None,
            force_units: "N".into(),
            torque_units: "Nm".into(),
            bias_at_start: false,
            bias_each_episode: false,
            bias_samples: 100,
            frame_id: "ati_ft".into(),
            ring_capacity: 1 << 16,
        }
    }
}

/// One dVRK PSM through sawSocketStreamer.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PsmSection {
    /// `PSM1` or `PSM2`.
    pub arm: String,
    /// Local address the streamer sends to (the streamer file's ip/port).
    pub local: String,
    /// The dVRK computer's IP (telemetry from elsewhere is dropped).
    pub streamer_ip: String,
    /// The streamer's source port when known (normally learned from telemetry).
    pub streamer_port: Option<u16>,
    /// Telemetry period of the streamer, Hz (what the monitor expects).
    pub rate_hz: f64,
    /// Forward commands from the runner's command ring to this arm.
    pub forward_commands: bool,
    pub ring_capacity: usize,
}

impl Default for PsmSection {
    fn default() -> Self {
        PsmSection {
            arm: String::new(),
            local: String::new(),
            streamer_ip: String::new(),
            streamer_port: None,
            rate_hz: 100.0,
            forward_commands: true,
            ring_capacity: 1 << 12,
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

/// An ATI section with its addresses parsed.
#[derive(Clone, Debug)]
pub struct AtiResolved {
    pub sensor: SocketAddr,
    pub local: SocketAddr,
    pub http: Option<SocketAddr>,
}

/// A PSM section with its addresses parsed.
#[derive(Clone, Debug)]
pub struct PsmResolved {
    pub arm: schemas::Arm,
    pub local: SocketAddr,
    pub streamer_ip: IpAddr,
}

impl RigConfig {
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
        if !(0..=99).contains(&self.session.rt_priority) {
            return Err(invalid(format!(
                "session.rt_priority = {} must be 0 (the normal scheduler) to 99",
                self.session.rt_priority
            )));
        }
        if let Some(a) = &self.ati {
            self.resolve_ati(a, path)?;
            if a.transport != "rdt" {
                return Err(invalid(format!(
                    "ati.transport = {:?}: only \"rdt\" (Net F/T over UDP) is driven by this \
                     version",
                    a.transport
                )));
            }
            if !(a.rate_hz > 0.0 && a.rate_hz <= 7000.0) {
                return Err(invalid(format!(
                    "ati.rate_hz = {} must be in (0, 7000]",
                    a.rate_hz
                )));
            }
            if a.mode != "realtime" && a.mode != "buffered" {
                return Err(invalid(format!(
                    "ati.mode = {:?} must be \"realtime\" or \"buffered\"",
                    a.mode
                )));
            }
            check_capacity("ati.ring_capacity", a.ring_capacity).map_err(invalid)?;
        }
        let mut arms = Vec::new();
        for (i, p) in self.psm.iter().enumerate() {
            let r = self.resolve_psm(p, i, path)?;
            if arms.contains(&r.arm) {
                return Err(invalid(format!("{} appears twice in [[psm]]", p.arm)));
            }
            arms.push(r.arm);
            check_capacity("psm.ring_capacity", p.ring_capacity).map_err(invalid)?;
            if p.rate_hz.is_nan() || p.rate_hz <= 0.0 {
                return Err(invalid(format!("psm.rate_hz = {} must be > 0", p.rate_hz)));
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
        }
        check_capacity("commands.ring_capacity", self.commands.ring_capacity).map_err(invalid)?;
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

    /// The ATI addresses, parsed.
    pub fn resolve_ati(&self, a: &AtiSection, path: &Path) -> Result<AtiResolved, ConfigError> {
        let sensor = parse_addr(path, "ati.sensor", &a.sensor, "192.168.1.1:49152")?;
        let local = parse_addr(path, "ati.local", &a.local, "0.0.0.0:0")?;
        let http = match a.http.as_str() {
            "off" => None,
            "" => Some(SocketAddr::new(sensor.ip(), 80)),
            s => Some(parse_addr(path, "ati.http", s, "192.168.1.1:80")?),
        };
        Ok(AtiResolved {
            sensor,
            local,
            http,
        })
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
            local,
            streamer_ip,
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

fn check_capacity(key: &str, c: usize) -> Result<(), String> {
    if c < 2 || !c.is_power_of_two() {
        return Err(format!("{key} = {c} must be a power of two, at least 2"));
    }
    Ok(())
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
}
