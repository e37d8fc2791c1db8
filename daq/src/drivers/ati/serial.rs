//! ATI F/T over serial: the stand-alone F/T controller's ASCII command set
//! (`ati_ft.md` §3.2), RS-232 through the `serialport` crate.
//!
//! **Why this protocol.** Of the three serial protocols in the notes, it is the one a
//! lab is likely to have on a bench and the one whose wire format is settled: four
//! independent public drivers agree on the commands (`CD A`, `CD R`, `CV 3F`, `QS`,
//! a bare CR to stop) and on the ASCII record `"<err>, Fx, Fy, Fz, Tx, Ty, Tz\r\n"`.
//! The controller's binary mode is not settled (two drivers disagree on 16- vs 24-bit
//! fields), the Digital F/T's Modbus stream has no sync byte and only a 7-bit checksum
//! (and needs RS-485 at 1.25 Mbit/s with even parity), and the Serial Axia's baud rate
//! and framing were not found (§3.1, §3.3).
//!
//! Session: stop any stream (CR), then `CD A` (ASCII), `CD R` (resolved F/T, not
//! gauges), `CV 3F` (all six axes), optionally `SA n` (average n samples), then `QS`;
//! the controller echoes `QS` and streams one record per line. Echoes, prompts (`>`)
//! and blank lines before the first record are not data; after it, any line that is
//! not a record (wrong field count, not numbers, longer than [`MAX_LINE`]) is counted in
//! [`AtiStats::malformed`] and skipped. Each record is stamped with
//! `CLOCK_MONOTONIC` right after the read that brought its line end, divided by counts
//! per force / torque and converted to N and N·m. The error field goes into
//! `WrenchSample::status`. A stream silent for `stall_timeout` is restarted (CR, `QS`).
//! On stop the driver sends a bare CR so the controller stops streaming.
//!
//! Rates: ASCII at 115200 baud carries about 11 500 characters per second, so a
//! 45-character record tops out near 250 Hz; the paper's 800 Hz needs Net F/T (RDT).
//!
//! The codec ([`codec`]: record parsing, line splitting, conversion) is sans-io; this
//! file holds the configuration and the transport (port, session, thread).

// The shared types, also from here.
pub use super::{AtiError, AtiStats, AtiStatsSnapshot};

pub mod codec;

pub use codec::{
    is_chatter, parse_record, AsciiRecord, Line, LineSplitter, SerialConverter, MAX_LINE,
};

use super::{inc, Calibration, CalibrationSource, Control, Lifecycle};
use crate::ring::Producer;
use schemas::clock::mono_now_ns;
use schemas::WrenchSample;
use std::io::{Read, Write};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Configuration of one serial F/T controller.
#[derive(Clone, Debug)]
pub struct AtiSerialConfig {
    /// Device path, e.g. `/dev/ttyUSB0`.
    pub port: String,
    /// 19200 is the controller's usual default; 38400 and 115200 are common.
    pub baud: u32,
    /// Counts per unit of force and torque of the active calibration (the ASCII values
    /// are counts); 1.0 when the controller already prints units.
    pub counts_per_force: f64,
    pub counts_per_torque: f64,
    /// N per force unit and N·m per torque unit of the calibration (1.0 for N, N·m;
    /// 4.448 for lbf, 0.113 for lbf·in).
    pub force_unit_newton: f64,
    pub torque_unit_newton_metre: f64,
    /// `SA n`: average n samples in the controller (None: leave it).
    pub sample_average: Option<u32>,
    /// Wait this long for the first record after `QS`.
    pub first_data_timeout: Duration,
    /// A stream silent this long is restarted.
    pub stall_timeout: Duration,
    /// Average this many records into a host bias at start (0 = no bias).
    pub bias_samples_at_start: u32,
    /// Records a bias request without a count averages ([`super::AtiDriver`]).
    pub bias_samples: u32,
}

impl AtiSerialConfig {
    pub fn new(port: impl Into<String>, baud: u32) -> Self {
        AtiSerialConfig {
            port: port.into(),
            baud,
            counts_per_force: 1.0,
            counts_per_torque: 1.0,
            force_unit_newton: 1.0,
            torque_unit_newton_metre: 1.0,
            sample_average: None,
            first_data_timeout: Duration::from_secs(2),
            stall_timeout: Duration::from_secs(1),
            bias_samples_at_start: 0,
            bias_samples: 100,
        }
    }
}

/// A running serial F/T driver. Dropping it stops the stream and joins the thread.
pub struct AtiSerial {
    core: Lifecycle,
    port: String,
}

type Port = Box<dyn serialport::SerialPort>;

fn send(port: &mut Port, name: &str, cmd: &[u8]) -> Result<(), AtiError> {
    port.write_all(cmd)
        .and_then(|_| port.flush())
        .map_err(|source| AtiError::SerialIo {
            port: name.to_string(),
            what: "write",
            source,
        })
}

impl AtiSerial {
    /// Opens the port, configures the controller, starts the stream and waits for the
    /// first record, then hands the port to the driver thread.
    pub fn start(cfg: AtiSerialConfig, out: Producer<WrenchSample>) -> Result<Self, AtiError> {
        let name = cfg.port.clone();
        let bad = |msg: String| AtiError::Config {
            device: format!("ATI serial on {name}"),
            msg,
        };
        let mut conv = SerialConverter::new(&cfg).map_err(bad)?;
        if cfg.baud == 0 || cfg.stall_timeout.is_zero() || cfg.first_data_timeout.is_zero() {
            return Err(bad(
                "baud, stall_timeout and first_data_timeout must be positive".into(),
            ));
        }
        if !std::path::Path::new(&cfg.port).exists() {
            return Err(AtiError::SerialOpen {
                port: name.clone(),
                reason: "no such device".into(),
            });
        }
        let mut port: Port = serialport::new(&cfg.port, cfg.baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(Duration::from_millis(50))
            .open()
            .map_err(|e| AtiError::SerialOpen {
                port: name.clone(),
                reason: e.to_string(),
            })?;
        // Stop a stream left running, configure, drain, start.
        send(&mut port, &name, b"\r")?;
        std::thread::sleep(Duration::from_millis(20));
        let _ = port.clear(serialport::ClearBuffer::Input);
        send(&mut port, &name, b"CD A\r")?;
        send(&mut port, &name, b"CD R\r")?;
        send(&mut port, &name, b"CV 3F\r")?;
        if let Some(n) = cfg.sample_average {
            send(&mut port, &name, format!("SA {n}\r").as_bytes())?;
        }
        std::thread::sleep(Duration::from_millis(20));
        let _ = port.clear(serialport::ClearBuffer::Input);
        if cfg.bias_samples_at_start > 0 {
            conv.start_bias(cfg.bias_samples_at_start);
        }
        send(&mut port, &name, b"QS\r")?;
        // Wait for the first record (echo and prompts are skipped). It and what came
        // after it in the same read go to the thread, stamped with that read's time.
        let mut lines = LineSplitter::default();
        let mut chunk = [0u8; 512];
        let deadline = Instant::now() + cfg.first_data_timeout;
        let mut leftover = [0u8; MAX_LINE + 1 + 512];
        let mut leftover_len = 0;
        let mut t_first = 0;
        while leftover_len == 0 {
            if Instant::now() > deadline {
                let _ = send(&mut port, &name, b"\r");
                return Err(AtiError::SerialNoData {
                    port: name,
                    after: cfg.first_data_timeout,
                });
            }
            let n = match port.read(&mut chunk) {
                Ok(n) => n,
                Err(e) if crate::drivers::net::is_timeout(&e) => 0,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => 0,
                Err(source) => {
                    return Err(AtiError::SerialIo {
                        port: name,
                        what: "read",
                        source,
                    })
                }
            };
            let t = mono_now_ns();
            for (i, &b) in chunk[..n].iter().enumerate() {
                let mut found = 0;
                lines.feed(&[b], |l| {
                    if let Line::Text(x) = l {
                        if parse_record(x).is_some() {
                            leftover[..x.len()].copy_from_slice(x);
                            leftover[x.len()] = b'\n';
                            found = x.len() + 1;
                        }
                    }
                });
                if found > 0 {
                    let rest = &chunk[i + 1..n];
                    leftover[found..found + rest.len()].copy_from_slice(rest);
                    leftover_len = found + rest.len();
                    t_first = t;
                    break;
                }
            }
        }
        // The summary of what the rig file gave (the ASCII values are counts).
        let calibration = Calibration {
            counts_per_force: cfg.counts_per_force,
            counts_per_torque: cfg.counts_per_torque,
            force_unit: super::calibration::force_unit_named(cfg.force_unit_newton),
            torque_unit: super::calibration::torque_unit_named(cfg.torque_unit_newton_metre),
            source: CalibrationSource::Config,
        };
        let core = Lifecycle::spawn(
            "ati-serial",
            format!("ATI serial on {name}"),
            Arc::new(AtiStats::default()),
            Arc::new(Control::new(cfg.bias_samples)),
            calibration,
            move |stats, control| {
                run(
                    port,
                    cfg,
                    conv,
                    out,
                    stats,
                    control,
                    &leftover[..leftover_len],
                    t_first,
                )
            },
        )?;
        Ok(AtiSerial { core, port: name })
    }

    pub fn stats(&self) -> &Arc<AtiStats> {
        self.core.stats()
    }

    /// Averages the next `samples` records into a host bias (tare); returns at once.
    pub fn request_bias(&self, samples: u32) {
        self.core.control().request_bias(Some(samples));
    }

    pub fn clear_bias(&self) {
        self.core.control().clear_bias();
    }

    /// True while the driver thread runs.
    pub fn is_running(&self) -> bool {
        self.core.is_running()
    }

    /// Stops the stream (bare CR) and the thread.
    pub fn stop(self) -> Result<AtiStatsSnapshot, AtiError> {
        self.core.stop()
    }

    /// The shared lifecycle and the port (for [`super::AtiDriver`]).
    pub(super) fn into_parts(self) -> (Lifecycle, String) {
        (self.core, self.port)
    }
}

/// Splits `data` into lines, parses and pushes every record (stamped `t`); returns
/// true if at least one record was pushed.
#[inline]
fn handle(
    data: &[u8],
    t: u64,
    conv: &mut SerialConverter,
    lines: &mut LineSplitter,
    out: &mut Producer<WrenchSample>,
    s: &AtiStats,
) -> bool {
    let mut got = false;
    lines.feed(data, |l| {
        let rec = match l {
            Line::Text(x) if is_chatter(x) => return,
            Line::Text(x) => parse_record(x),
            Line::Overlong => {
                inc(&s.overlong, 1);
                None
            }
        };
        inc(&s.lines, 1);
        let Some(r) = rec else {
            inc(&s.malformed, 1);
            return;
        };
        let (w, biased) = conv.convert(&r.values);
        if biased {
            s.set_bias(&conv.bias());
            inc(&s.biases, 1);
        }
        out.push(&WrenchSample {
            t_mono_ns: t,
            force: [w[0], w[1], w[2]],
            torque: [w[3], w[4], w[5]],
            rdt_sequence: 0,
            ft_sequence: 0,
            status: r.error,
            index_in_datagram: 0,
        });
        s.sample_pushed(r.error, t);
        if r.error != 0 {
            inc(&s.errors_reported, 1);
        }
        got = true;
    });
    got
}

#[allow(clippy::too_many_arguments)]
/// `leftover` is the first record line, read during start-up at `t_first`, and what
/// came after it in the same read.
fn run(
    mut port: Port,
    cfg: AtiSerialConfig,
    mut conv: SerialConverter,
    mut out: Producer<WrenchSample>,
    stats: Arc<AtiStats>,
    control: Arc<Control>,
    leftover: &[u8],
    t_first: u64,
) {
    let s = &*stats;
    let mut lines = LineSplitter::default();
    let mut chunk = [0u8; 1024];
    let stall_ns = crate::drivers::nanos(cfg.stall_timeout);
    let mut last_data = mono_now_ns();
    handle(leftover, t_first, &mut conv, &mut lines, &mut out, s);
    while !control.stopping() {
        let reqs = control.take();
        if reqs.unbias {
            conv.clear_bias();
            s.set_bias(&conv.bias());
        }
        if let Some(n) = reqs.bias {
            conv.start_bias(n);
        }
        out.beat(mono_now_ns());
        match port.read(&mut chunk) {
            Ok(0) => {}
            Ok(n) => {
                let t = mono_now_ns();
                inc(&s.bytes, n as u64);
                if handle(&chunk[..n], t, &mut conv, &mut lines, &mut out, s) {
                    last_data = t;
                }
            }
            Err(e) if crate::drivers::net::is_timeout(&e) => {}
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => {
                inc(&s.recv_errors, 1);
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        let now = mono_now_ns();
        if now.saturating_sub(last_data) > stall_ns {
            // Restart the stream: stop, then QS again (its echo is chatter, skipped).
            inc(&s.restarts, 1);
            let _ = port.write_all(b"\rQS\r");
            let _ = port.flush();
            lines.clear();
            last_data = now;
        }
    }
    let _ = port.write_all(b"\r");
    let _ = port.flush();
}
