//! ATI Net F/T emulator: RDT over UDP and the HTTP calibration page (ati_ft.md §1).
//! The same simulated wrench also feeds the NETCANOEM board over cannelloni UDP
//! ([`can`]) and the F/T controller on a pseudo-terminal ([`serial`]).
//!
//! RDT request (8 bytes, big-endian): `u16 0x1234`, `u16 command`, `u32 sample_count`
//! (0 = until stopped). Records (36 bytes, big-endian): `u32 rdt_sequence` (from 1 per
//! stream), `u32 ft_sequence` (internal 7 kHz sample counter since power-up, not reset
//! by a request), `u32 status`, six `i32` counts (= value × cfgcpf / cfgcpt).
//!
//! Behaviour choices where the notes leave room (GUESSES, also in the report):
//! - a stop (0x0000) from *any* address stops the stream; a start from a new address
//!   takes the stream over (most recent requester wins, §1.1) and restarts
//!   `rdt_sequence` at 1;
//! - 0x0001 (main-loop output) and 0x0004 (multi-unit) behave like 0x0002;
//! - 0x0042 (software bias) tares to the current noise-free value (signal + drift);
//!   0x0041 (reset latch) is accepted and does nothing;
//! - the status word is 0, or `0x80020000` (error summary + "transducer saturation",
//!   §1.9 Net F/T table) while a reading exceeds the rated range of `cfgmr`;
//! - in buffered mode a datagram is sent when `comrdtbsiz` records are collected; a
//!   limited stream flushes its last, partial datagram.

pub mod can;
pub mod serial;

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::AtiConfig;
use crate::error::SimError;
use crate::faults::Injector;
use crate::http::{self, Request};
use crate::pace::sleep_until;
use crate::shared::Shared;

/// RDT command header.
pub const RDT_HEADER: u16 = 0x1234;
/// Internal sample rate of the Net F/T, Hz (`ft_sequence` counts at this rate).
pub const INTERNAL_HZ: f64 = 7000.0;
/// Record size, bytes.
pub const RECORD_LEN: usize = 36;
/// Rated ranges (Fx, Fy, Fz, Tx, Ty, Tz) as in `cfgmr` (a Mini40-like calibration).
pub const RATED: [f64; 6] = [40.0, 40.0, 120.0, 2.0, 2.0, 2.0];
/// Status: error summary + transducer saturation.
pub const STATUS_SATURATED: u32 = 0x8002_0000;

/// RDT commands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RdtCommand {
    /// 0x0000.
    Stop,
    /// 0x0001 / 0x0002 / 0x0004: one record per datagram.
    StartRealTime,
    /// 0x0003: `comrdtbsiz` records per datagram.
    StartBuffered,
    /// 0x0041.
    ResetLatch,
    /// 0x0042.
    SetBias,
}

/// Parses an 8-byte RDT request.
pub fn parse_request(buf: &[u8]) -> Option<(RdtCommand, u32)> {
    if buf.len() != 8 || u16::from_be_bytes([buf[0], buf[1]]) != RDT_HEADER {
        return None;
    }
    let cmd = match u16::from_be_bytes([buf[2], buf[3]]) {
        0x0000 => RdtCommand::Stop,
        0x0001 | 0x0002 | 0x0004 => RdtCommand::StartRealTime,
        0x0003 => RdtCommand::StartBuffered,
        0x0041 => RdtCommand::ResetLatch,
        0x0042 => RdtCommand::SetBias,
        _ => return None,
    };
    Some((cmd, u32::from_be_bytes([buf[4], buf[5], buf[6], buf[7]])))
}

/// Encodes a request (client side).
pub fn encode_request(command: u16, count: u32) -> [u8; 8] {
    let mut b = [0u8; 8];
    b[0..2].copy_from_slice(&RDT_HEADER.to_be_bytes());
    b[2..4].copy_from_slice(&command.to_be_bytes());
    b[4..8].copy_from_slice(&count.to_be_bytes());
    b
}

/// One decoded record.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Record {
    /// Position in the stream, from 1.
    pub rdt_sequence: u32,
    /// Internal sample counter.
    pub ft_sequence: u32,
    /// Status word.
    pub status: u32,
    /// Fx, Fy, Fz, Tx, Ty, Tz counts.
    pub counts: [i32; 6],
}

impl Record {
    /// Writes the 36-byte big-endian record.
    pub fn encode(&self, out: &mut [u8]) {
        out[0..4].copy_from_slice(&self.rdt_sequence.to_be_bytes());
        out[4..8].copy_from_slice(&self.ft_sequence.to_be_bytes());
        out[8..12].copy_from_slice(&self.status.to_be_bytes());
        for i in 0..6 {
            out[12 + 4 * i..16 + 4 * i].copy_from_slice(&self.counts[i].to_be_bytes());
        }
    }

    /// Reads a 36-byte record.
    pub fn decode(b: &[u8]) -> Option<Record> {
        if b.len() < RECORD_LEN {
            return None;
        }
        let u = |o: usize| u32::from_be_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        let mut counts = [0i32; 6];
        for (i, c) in counts.iter_mut().enumerate() {
            *c = u(12 + 4 * i) as i32;
        }
        Some(Record {
            rdt_sequence: u(0),
            ft_sequence: u(4),
            status: u(8),
            counts,
        })
    }
}

/// Sensor noise and slow bias drift (Ornstein–Uhlenbeck), seeded.
#[derive(Debug, Clone)]
pub struct SensorModel {
    rng: ChaCha8Rng,
    drift: [f64; 6],
    noise: [f64; 6],
    drift_sd: [f64; 6],
    tau: f64,
}

impl SensorModel {
    /// From the ATI settings.
    pub fn new(cfg: &AtiConfig) -> SensorModel {
        let f = cfg.force_noise_n.max(0.0);
        let t = cfg.torque_noise_nm.max(0.0);
        let df = cfg.drift_force_n.max(0.0);
        let dt = cfg.drift_torque_nm.max(0.0);
        SensorModel {
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            drift: [0.0; 6],
            noise: [f, f, f, t, t, t],
            drift_sd: [df, df, df, dt, dt, dt],
            tau: cfg.drift_tau_s.max(1e-3),
        }
    }

    fn gauss(&mut self) -> f64 {
        // Box–Muller.
        let u1: f64 = self.rng.random::<f64>().max(1e-300);
        let u2: f64 = self.rng.random::<f64>();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Advances the drift by `dt` and returns a noisy measurement of `truth`.
    pub fn sample(&mut self, truth: &[f64; 6], dt: f64) -> [f64; 6] {
        let a = (-dt / self.tau).exp();
        let b = (1.0 - a * a).sqrt();
        let mut out = [0.0; 6];
        for i in 0..6 {
            let g = self.gauss();
            self.drift[i] = a * self.drift[i] + b * self.drift_sd[i] * g;
            let n = self.gauss();
            out[i] = truth[i] + self.drift[i] + self.noise[i] * n;
        }
        out
    }

    /// Current drift.
    pub fn drift(&self) -> [f64; 6] {
        self.drift
    }
}

/// Settings the HTTP side can change (`comm.cgi`) and the RDT side reads.
#[derive(Debug, Clone)]
struct Live {
    rate_hz: f64,
    buffer_size: u32,
    bias: [i32; 6],
}

/// Effective output rate and the `ft_sequence` step (`Some(N)` when quantised to 7000/N).
pub fn effective_rate(rate_hz: f64, quantize: bool) -> (f64, Option<u32>) {
    let r = if rate_hz.is_finite() {
        rate_hz.clamp(1.0, INTERNAL_HZ)
    } else {
        800.0
    };
    if quantize {
        // floor: the one data point (150 Hz requested → 152 Hz, ati_ft.md §1.5) says the
        // box rounds the divider down, i.e. the rate up (800 Hz → N = 8 → 875 Hz).
        let n = (INTERNAL_HZ / r + 1e-9).floor().max(1.0) as u32;
        (INTERNAL_HZ / n as f64, Some(n))
    } else {
        (r, None)
    }
}

/// Starts the RDT and HTTP threads; returns their addresses.
pub(crate) fn spawn(
    shared: Arc<Shared>,
) -> Result<(Vec<JoinHandle<()>>, SocketAddr, SocketAddr), SimError> {
    let cfg = shared.scenario.ati.clone();
    let sock = UdpSocket::bind(&cfg.rdt_addr)
        .map_err(|e| SimError::io(format!("binding RDT {}", cfg.rdt_addr), e))?;
    let rdt_addr = sock
        .local_addr()
        .map_err(|e| SimError::io("local addr", e))?;
    let listener = http::bind(&cfg.http_addr)?;
    let http_addr = listener
        .local_addr()
        .map_err(|e| SimError::io("local addr", e))?;
    let live = Arc::new(Mutex::new(Live {
        rate_hz: cfg.rate_hz,
        buffer_size: cfg.buffer_size.clamp(1, 40),
        bias: [0; 6],
    }));
    let mut threads = Vec::new();
    {
        let shared = shared.clone();
        let live = live.clone();
        threads.push(
            std::thread::Builder::new()
                .name("sim-ati-rdt".into())
                .spawn(move || rdt_loop(shared, sock, live))
                .map_err(|e| SimError::io("spawn", e))?,
        );
    }
    let handler_shared = shared.clone();
    let handler: http::Handler =
        Arc::new(move |req: Request, mut s| http_handler(&handler_shared, &live, req, &mut s));
    threads.push(http::serve(
        "ati",
        listener,
        shared.shutdown.clone(),
        shared.stats.http_malformed.clone(),
        handler,
    ));
    Ok((threads, rdt_addr, http_addr))
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Mode {
    Idle,
    RealTime,
    Buffered,
}

struct Stream {
    mode: Mode,
    client: Option<SocketAddr>,
    remaining: Option<u32>,
    rdt_seq: u32,
    k: u64,
    start: Instant,
    period: f64,
    step: Option<u32>,
    ft0: u64,
    bsize: usize,
    buf: Vec<u8>,
    nbuf: usize,
}

fn rdt_loop(shared: Arc<Shared>, sock: UdpSocket, live: Arc<Mutex<Live>>) {
    crate::pace::enter_device_thread(shared.scenario.rt_priority);
    let cfg = shared.scenario.ati.clone();
    let mut model = SensorModel::new(&cfg);
    let mut inj = Injector::new("ati");
    let cpf = cfg.counts_per_force as f64;
    let cpt = cfg.counts_per_torque as f64;
    let mut st = Stream {
        mode: Mode::Idle,
        client: None,
        remaining: None,
        rdt_seq: 0,
        k: 0,
        start: Instant::now(),
        period: 1.0 / 800.0,
        step: None,
        ft0: 0,
        bsize: 1,
        buf: vec![0u8; RECORD_LEN * 40],
        nbuf: 0,
    };
    let mut rx = [0u8; 1500];
    let mut blocking = true;
    let _ = sock.set_read_timeout(Some(Duration::from_millis(50)));
    let mut last_model_t = Instant::now();
    while !shared.shutdown.load(Ordering::Relaxed) {
        let now = Instant::now();
        inj.refresh(&shared.faults, now);
        if st.mode == Mode::Idle {
            if !blocking {
                let _ = sock.set_nonblocking(false);
                blocking = true;
            }
            if let Ok((n, from)) = sock.recv_from(&mut rx) {
                handle(
                    &shared,
                    &live,
                    &mut st,
                    &mut model,
                    &rx[..n],
                    from,
                    cpf,
                    cpt,
                    &cfg,
                );
            }
            continue;
        }
        if blocking {
            let _ = sock.set_nonblocking(true);
            blocking = false;
        }
        while let Ok((n, from)) = sock.recv_from(&mut rx) {
            handle(
                &shared,
                &live,
                &mut st,
                &mut model,
                &rx[..n],
                from,
                cpf,
                cpt,
                &cfg,
            );
        }
        if st.mode == Mode::Idle {
            continue;
        }
        let now = Instant::now();
        if inj.silent(now) {
            // A frozen box: nothing is produced; when it wakes, output resumes on a fresh
            // schedule (no burst), ft_sequence keeps counting real time.
            st.start = now;
            st.k = 0;
            if st.step.is_some() {
                st.ft0 = ((now - shared.start).as_secs_f64() * INTERNAL_HZ) as u64;
            }
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        let truth = shared.wrench();
        let bias = live.lock().map(|l| l.bias).unwrap_or([0; 6]);
        let mut burst = 0;
        while st.mode != Mode::Idle && burst < 2000 {
            let t_k = st.start + Duration::from_secs_f64(st.k as f64 * st.period);
            if t_k > now {
                break;
            }
            let dt = (t_k.saturating_duration_since(last_model_t)).as_secs_f64();
            last_model_t = t_k.max(last_model_t);
            let v = model.sample(&truth, dt);
            let mut counts = [0i32; 6];
            let mut status = 0u32;
            for i in 0..6 {
                if v[i].abs() > RATED[i] {
                    status = STATUS_SATURATED;
                }
                let scale = if i < 3 { cpf } else { cpt };
                let c = (v[i] * scale)
                    .round()
                    .clamp(i32::MIN as f64, i32::MAX as f64) as i64;
                counts[i] = (c - bias[i] as i64).clamp(i32::MIN as i64, i32::MAX as i64) as i32;
            }
            let ft_sequence = match st.step {
                Some(n) => (st.ft0 + st.k * n as u64) as u32,
                None => ((t_k - shared.start).as_secs_f64() * INTERNAL_HZ) as u64 as u32,
            };
            st.rdt_seq = st.rdt_seq.wrapping_add(1);
            let rec = Record {
                rdt_sequence: st.rdt_seq,
                ft_sequence,
                status,
                counts,
            };
            let o = st.nbuf * RECORD_LEN;
            rec.encode(&mut st.buf[o..o + RECORD_LEN]);
            st.nbuf += 1;
            st.k += 1;
            burst += 1;
            shared.stats.ati_records.fetch_add(1, Ordering::Relaxed);
            let mut last = false;
            if let Some(r) = st.remaining.as_mut() {
                *r -= 1;
                last = *r == 0;
            }
            if st.nbuf >= st.bsize || last {
                if let Some(dest) = st.client {
                    inj.send_to(&sock, &st.buf[..st.nbuf * RECORD_LEN], dest);
                }
                st.nbuf = 0;
            }
            if last {
                st.mode = Mode::Idle;
            }
        }
        if st.mode == Mode::Idle {
            continue;
        }
        let next = st.start + Duration::from_secs_f64(st.k as f64 * st.period);
        // Never sleep past a request for long: requests are handled between records.
        sleep_until(next.min(Instant::now() + Duration::from_millis(20)));
    }
}

#[allow(clippy::too_many_arguments)]
fn handle(
    shared: &Shared,
    live: &Mutex<Live>,
    st: &mut Stream,
    model: &mut SensorModel,
    buf: &[u8],
    from: SocketAddr,
    cpf: f64,
    cpt: f64,
    cfg: &AtiConfig,
) {
    let Some((cmd, count)) = parse_request(buf) else {
        shared.stats.ati_malformed.fetch_add(1, Ordering::Relaxed);
        tracing::debug!(len = buf.len(), %from, "malformed RDT request ignored");
        return;
    };
    shared.stats.ati_requests.fetch_add(1, Ordering::Relaxed);
    match cmd {
        RdtCommand::Stop => {
            st.mode = Mode::Idle;
            st.nbuf = 0;
        }
        RdtCommand::StartRealTime | RdtCommand::StartBuffered => {
            let (rate, bsize) = live
                .lock()
                .map(|l| (l.rate_hz, l.buffer_size))
                .unwrap_or((800.0, 1));
            let (r, step) = effective_rate(rate, cfg.quantize);
            let now = Instant::now();
            st.mode = if cmd == RdtCommand::StartBuffered {
                Mode::Buffered
            } else {
                Mode::RealTime
            };
            st.bsize = if st.mode == Mode::Buffered {
                bsize.clamp(1, 40) as usize
            } else {
                1
            };
            st.client = Some(from);
            st.remaining = (count > 0).then_some(count);
            st.rdt_seq = 0;
            st.k = 0;
            st.start = now;
            st.period = 1.0 / r;
            st.step = step;
            st.ft0 = ((now - shared.start).as_secs_f64() * INTERNAL_HZ) as u64;
            st.nbuf = 0;
            tracing::info!(%from, rate = r, buffered = st.bsize > 1, count, "RDT stream started");
        }
        RdtCommand::ResetLatch => {}
        RdtCommand::SetBias => {
            let truth = shared.wrench();
            let d = model.drift();
            if let Ok(mut l) = live.lock() {
                for i in 0..6 {
                    let scale = if i < 3 { cpf } else { cpt };
                    l.bias[i] = ((truth[i] + d[i]) * scale).round() as i32;
                }
            }
        }
    }
}

fn http_handler(shared: &Shared, live: &Mutex<Live>, req: Request, s: &mut std::net::TcpStream) {
    let cfg = &shared.scenario.ati;
    if req.method != "GET" {
        shared.stats.http_malformed.fetch_add(1, Ordering::Relaxed);
        http::respond(s, 405, "text/plain", b"GET only\n");
        return;
    }
    match req.path.as_str() {
        "/netftapi2.xml" => {
            let l = live.lock().map(|l| l.clone()).ok();
            let (rate, bsize, bias) = l.map(|l| (l.rate_hz, l.buffer_size, l.bias)).unwrap_or((
                cfg.rate_hz,
                cfg.buffer_size,
                [0; 6],
            ));
            let (eff, _) = effective_rate(rate, cfg.quantize);
            let xml = netftapi2_xml(cfg, eff, bsize, bias);
            http::respond(s, 200, "text/xml", xml.as_bytes());
        }
        "/netftcalapi.xml" => {
            let xml = format!(
                "<?xml version=\"1.0\" encoding=\"utf-8\"?>\r\n<netftCalibration><calsn>FT-SIM-0001</calsn><calpartnum>SI-40-2</calpartnum><calfamily>Mini40</calfamily><caltime>2024/01/01</caltime><calmr>{};{};{};{};{};{}</calmr><calcpf>{}</calcpf><calcpt>{}</calcpt><scalfu>N</scalfu><scaltu>Nm</scaltu></netftCalibration>\r\n",
                RATED[0], RATED[1], RATED[2], RATED[3], RATED[4], RATED[5],
                cfg.counts_per_force, cfg.counts_per_torque
            );
            http::respond(s, 200, "text/xml", xml.as_bytes());
        }
        "/comm.cgi" => {
            if let Ok(mut l) = live.lock() {
                if let Some(r) = req.param("comrdtrate").and_then(|v| v.parse::<f64>().ok()) {
                    l.rate_hz = r.clamp(1.0, INTERNAL_HZ);
                }
                if let Some(b) = req.param("comrdtbsiz").and_then(|v| v.parse::<u32>().ok()) {
                    l.buffer_size = b.clamp(1, 40);
                }
            }
            redirect(s);
        }
        "/setting.cgi" => {
            if let Ok(mut l) = live.lock() {
                for i in 0..6 {
                    if let Some(v) = req
                        .param(&format!("setbias{i}"))
                        .and_then(|v| v.parse::<i32>().ok())
                    {
                        l.bias[i] = v;
                    }
                }
            }
            redirect(s);
        }
        _ => http::respond(s, 404, "text/plain", b"not found\n"),
    }
}

fn redirect(s: &mut std::net::TcpStream) {
    use std::io::Write;
    // kuka-isir/ati_sensor expects "HTTP/1.0 302 Found" (ati_ft.md §1.7).
    let _ = s.write_all(b"HTTP/1.0 302 Found\r\nLocation: /\r\nContent-Length: 0\r\n\r\n");
}

/// The configuration page. Element names from ati_ft.md §1.6 (`cfgcpf`, `cfgcpt`,
/// `scfgfu`, `scfgtu`, `comrdtrate`, `comrdtbsiz`, `comrdte`, `runstat`, `setcfgsel`,
/// `cfgcalsel`, `cfgmr`, `setuserfilter`, `runrate`, `cfgtfx`, `setbias`) plus `prodname`
/// and `cfgnam` (netft-cpp / ATI demo). GUESS: the numeric `cfgfu` / `cfgtu` unit codes
/// use the 1-based codes of READCALINFO (2 = N, 3 = N·m); root element `<netft>` as the
/// public fixtures show.
pub fn netftapi2_xml(cfg: &AtiConfig, rate: f64, bsize: u32, bias: [i32; 6]) -> String {
    format!(
        "<?xml version=\"1.0\" encoding=\"utf-8\"?>\r\n<netft>\
<prodname>Net F/T (forceact sim)</prodname>\
<setserial>FT-SIM-0001</setserial>\
<setfwver>2.2.59</setfwver>\
<runstat>0</runstat>\
<runrate>{internal}</runrate>\
<setcfgsel>0</setcfgsel>\
<setuserfilter>0</setuserfilter>\
<setbias>{b0};{b1};{b2};{b3};{b4};{b5}</setbias>\
<cfgnam>forceact</cfgnam>\
<cfgcalsel>0</cfgcalsel>\
<cfgfu>2</cfgfu>\
<cfgtu>3</cfgtu>\
<scfgfu>N</scfgfu>\
<scfgtu>Nm</scfgtu>\
<cfgcpf>{cpf}</cfgcpf>\
<cfgcpt>{cpt}</cfgcpt>\
<cfgmr>{m0};{m1};{m2};{m3};{m4};{m5}</cfgmr>\
<cfgtfx>0;0;0;0;0;0</cfgtfx>\
<comrdte>1</comrdte>\
<comrdtrate>{rate}</comrdtrate>\
<comrdtbsiz>{bsize}</comrdtbsiz>\
</netft>\r\n",
        internal = INTERNAL_HZ as u32,
        b0 = bias[0],
        b1 = bias[1],
        b2 = bias[2],
        b3 = bias[3],
        b4 = bias[4],
        b5 = bias[5],
        cpf = cfg.counts_per_force,
        cpt = cfg.counts_per_torque,
        m0 = RATED[0],
        m1 = RATED[1],
        m2 = RATED[2],
        m3 = RATED[3],
        m4 = RATED[4],
        m5 = RATED[5],
        rate = rate.round() as u32,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantisation_matches_the_fixture() {
        assert_eq!(effective_rate(800.0, true).1, Some(8));
        assert!((effective_rate(150.0, true).0 - 152.17).abs() < 0.01);
        assert_eq!(effective_rate(7000.0, true), (7000.0, Some(1)));
        assert_eq!(effective_rate(9000.0, false).0, 7000.0);
    }

    #[test]
    fn request_round_trip() {
        assert_eq!(encode_request(0x0002, 0), [0x12, 0x34, 0, 2, 0, 0, 0, 0]);
        assert_eq!(
            parse_request(&encode_request(0x0042, 1)),
            Some((RdtCommand::SetBias, 1))
        );
        assert_eq!(parse_request(&[0x12, 0x34, 0, 2]), None);
    }
}
