//! dVRK sawSocketStreamer emulator (dvrk.md §1).
//!
//! - One UDP socket per streamer for both directions; by default it is not bound to a
//!   fixed port (ephemeral source port), like `osaSocket`.
//! - Every period (10 ms) the socket is drained with zero timeout (1024-byte receive
//!   buffer: longer datagrams are truncated and then fail to parse, as on the real
//!   streamer), each datagram *sets the destination to its sender* (§1.3), and every
//!   top-level key of a JSON object is dispatched in key order (JsonCpp sorts members).
//! - Then one datagram per read command is sent, in alphabetical order of the command
//!   name (`std::map`): `jaw/measured_js`, `jaw/setpoint_js`, `measured_js`,
//!   `operating_state`, `setpoint_js`; compact JSON, keys sorted, `\n` terminated.
//! - Accepted: `servo_jp`, `jaw/servo_jp`, `move_jp`, `jaw/move_jp` (payload
//!   `{"Goal":[...]}`; other members such as `Velocity` are parsed and ignored) and
//!   `hold` (payload ignored). Unknown names are counted and ignored.
//!
//! GUESSES (not in the notes): `setpoint_js` carries `Velocity` and `Effort: null`;
//! `jaw/setpoint_js` carries `Effort: [0.0]` and `Velocity: null` (the latter per §1.4);
//! `SubState` is `TOOL_ENGAGED` when enabled; in FAULT `IsHomed` is false. `Timestamp`
//! of joint states is the time of the physics tick they come from, in seconds since the
//! emulator started; `operating_state` uses the same time.

use std::fmt::Write as _;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::config::StreamerConfig;
use crate::faults::{Injector, DEVICES};
use crate::pace::Ticker;
use crate::ports::StreamerPort;
use crate::shared::Shared;
use schemas::psm::{PSM_JAW, PSM_JOINT_NAMES};

use crate::error::SimError;
use crate::world::{ArmCommand, OpState};

/// Receive buffer size of the real streamer.
pub const RECV_BUFFER: usize = 1024;

/// Parses one command datagram into arm commands. Returns (commands, unknown names,
/// malformed payloads); `None` if the datagram is not a JSON object.
pub fn parse_commands(buf: &[u8]) -> Option<(Vec<ArmCommand>, u32, u32)> {
    let v: Value = serde_json::from_slice(buf).ok()?;
    let obj = v.as_object()?;
    let mut cmds = Vec::new();
    let mut unknown = 0;
    let mut bad = 0;
    // serde_json's Map is a BTreeMap: sorted like JsonCpp's members.
    for (k, payload) in obj {
        let goal = |n: usize| -> Option<Vec<f64>> {
            let g = payload.get("Goal")?.as_array()?;
            if g.len() < n {
                return None;
            }
            g.iter().take(n).map(Value::as_f64).collect()
        };
        let six = |g: Vec<f64>| [g[0], g[1], g[2], g[3], g[4], g[5]];
        let c = match k.as_str() {
            "servo_jp" => goal(6).map(|g| ArmCommand::ServoJp(six(g))),
            "move_jp" => goal(6).map(|g| ArmCommand::MoveJp(six(g))),
            "jaw/servo_jp" => goal(1).map(|g| ArmCommand::JawServoJp(g[0])),
            "jaw/move_jp" => goal(1).map(|g| ArmCommand::JawMoveJp(g[0])),
            "hold" => Some(ArmCommand::Hold),
            _ => {
                unknown += 1;
                continue;
            }
        };
        match c {
            Some(c) => cmds.push(c),
            None => bad += 1,
        }
    }
    Some((cmds, unknown, bad))
}

fn resolve(addr: &str) -> Result<SocketAddr, SimError> {
    addr.to_socket_addrs()
        .map_err(|e| SimError::io(format!("resolving {addr}"), e))?
        .next()
        .ok_or_else(|| SimError::Config(format!("no address for {addr}")))
}

/// An emulated arm's index (`PSM1` → 0) and its fault-injection key, checked.
pub(crate) fn arm_and_fault_key(arm: &str, key: &str) -> Result<(usize, &'static str), SimError> {
    let arm = match arm.to_ascii_uppercase().as_str() {
        "PSM1" => 0usize,
        "PSM2" => 1usize,
        other => return Err(SimError::Config(format!("unknown arm {other:?}"))),
    };
    let key = DEVICES
        .iter()
        .copied()
        .find(|d| *d == key)
        .ok_or_else(|| SimError::Config(format!("unknown fault key {key:?}")))?;
    Ok((arm, key))
}

pub(crate) fn spawn(
    shared: Arc<Shared>,
    sc: &StreamerConfig,
) -> Result<(JoinHandle<()>, StreamerPort), SimError> {
    let (arm, key) = arm_and_fault_key(&sc.arm, &sc.fault_key)?;
    let dest = resolve(&sc.dest)?;
    let sock = UdpSocket::bind(&sc.bind)
        .map_err(|e| SimError::io(format!("binding streamer {}", sc.bind), e))?;
    let local = sock
        .local_addr()
        .map_err(|e| SimError::io("local addr", e))?;
    sock.set_nonblocking(true)
        .map_err(|e| SimError::io("nonblocking", e))?;
    let port = StreamerPort {
        name: sc.name.clone(),
        arm: sc.arm.clone(),
        local,
        dest,
    };
    let name = sc.name.clone();
    let t = std::thread::Builder::new()
        .name(format!("dvrk-{name}"))
        .spawn(move || streamer_loop(shared, sock, arm, dest, key, name))
        .map_err(|e| SimError::io("spawn", e))?;
    Ok((t, port))
}

struct Snap {
    t: f64,
    measured: [f64; 6],
    velocity: [f64; 6],
    effort: [f64; 6],
    setpoint: [f64; 6],
    setpoint_velocity: [f64; 6],
    jaw: f64,
    jaw_velocity: f64,
    jaw_setpoint: f64,
    state: OpState,
    busy: bool,
}

impl Snap {
    /// Arm `arm`'s state now, `t` on the emulator's clock.
    fn take(shared: &Shared, arm: usize) -> Snap {
        let mut s = shared.slot();
        s.catch_up();
        let a = s.world.arm(arm);
        Snap {
            t: s.emulator_time(shared.start),
            measured: a.measured,
            velocity: a.velocity,
            effort: a.effort,
            setpoint: a.setpoint,
            setpoint_velocity: a.setpoint_velocity,
            jaw: a.jaw,
            jaw_velocity: a.jaw_velocity,
            jaw_setpoint: a.jaw_setpoint,
            state: a.state,
            busy: a.is_busy(),
        }
    }
}

fn streamer_loop(
    shared: Arc<Shared>,
    sock: UdpSocket,
    arm: usize,
    mut dest: SocketAddr,
    key: &'static str,
    name: String,
) {
    crate::pace::enter_device_thread(shared.scenario.rt_priority);
    let period = shared.scenario.dvrk.period_s.clamp(0.001, 1.0);
    let mut inj = Injector::new(key);
    let mut rx = [0u8; RECV_BUFFER];
    let mut out = String::with_capacity(512);
    let mut tick = Ticker::new(Duration::from_secs_f64(period));
    let mut last_t = f64::NAN;
    while !shared.shutdown.load(Ordering::Relaxed) {
        let now = Instant::now();
        inj.refresh(&shared.faults, now);
        if !inj.silent(now) {
            drain_commands(&shared, &sock, &mut rx, arm, &mut dest, &name);
            let snap = Snap::take(&shared, arm);
            // A late wake catches up with wakes in a burst; those within one physics
            // tick have nothing new, and the real streamer, paced by the arm's
            // periodic task, never sends one sample twice.
            if snap.t != last_t {
                last_t = snap.t;
                for cmd in 0..5 {
                    out.clear();
                    write_telemetry(&mut out, cmd, &snap);
                    inj.send_to(&sock, out.as_bytes(), dest);
                }
            }
        }
        tick.wait();
    }
}

/// Applies every command datagram waiting on `sock` (zero timeout) to arm `arm`; the last
/// sender becomes the telemetry destination, like the real streamer.
fn drain_commands(
    shared: &Shared,
    sock: &UdpSocket,
    rx: &mut [u8],
    arm: usize,
    dest: &mut SocketAddr,
    name: &str,
) {
    while let Ok((n, from)) = sock.recv_from(rx) {
        if from != *dest {
            tracing::debug!(streamer = %name, %from, "telemetry destination changed");
        }
        *dest = from;
        match parse_commands(&rx[..n]) {
            Some((cmds, unknown, bad)) => {
                shared
                    .stats
                    .dvrk_unknown
                    .fetch_add(unknown as u64, Ordering::Relaxed);
                shared
                    .stats
                    .dvrk_malformed
                    .fetch_add(bad as u64, Ordering::Relaxed);
                if !cmds.is_empty() {
                    shared
                        .stats
                        .dvrk_commands
                        .fetch_add(cmds.len() as u64, Ordering::Relaxed);
                    let mut s = shared.slot();
                    for c in cmds {
                        s.world.command(arm, c);
                    }
                }
            }
            None => {
                shared.stats.dvrk_malformed.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

fn write_f(out: &mut String, v: f64) {
    if v.is_finite() {
        // `{:?}` gives the shortest round-trip form with a decimal point ("0.0", "1e-7").
        let _ = write!(out, "{v:?}");
    } else {
        out.push_str("null");
    }
}

fn write_arr(out: &mut String, v: &[f64]) {
    out.push('[');
    for (i, x) in v.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        write_f(out, *x);
    }
    out.push(']');
}

fn write_joint_state(
    out: &mut String,
    cmd: &str,
    effort: Option<&[f64]>,
    names: &[&str],
    pos: &[f64],
    t: f64,
    vel: Option<&[f64]>,
) {
    out.push_str("{\"");
    out.push_str(cmd);
    out.push_str("\":{\"AutomaticTimestamp\":false,\"Effort\":");
    match effort {
        Some(e) => write_arr(out, e),
        None => out.push_str("null"),
    }
    out.push_str(",\"Name\":[");
    for (i, n) in names.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        out.push('"');
        out.push_str(n);
        out.push('"');
    }
    out.push_str("],\"Position\":");
    write_arr(out, pos);
    out.push_str(",\"Timestamp\":");
    write_f(out, t);
    out.push_str(",\"Valid\":true,\"Velocity\":");
    match vel {
        Some(v) => write_arr(out, v),
        None => out.push_str("null"),
    }
    out.push_str("}}\n");
}

fn write_telemetry(out: &mut String, which: usize, s: &Snap) {
    match which {
        0 => write_joint_state(
            out,
            "jaw/measured_js",
            Some(&[0.0]),
            &PSM_JOINT_NAMES[PSM_JAW..],
            &[s.jaw],
            s.t,
            Some(&[s.jaw_velocity]),
        ),
        1 => write_joint_state(
            out,
            "jaw/setpoint_js",
            Some(&[0.0]),
            &PSM_JOINT_NAMES[PSM_JAW..],
            &[s.jaw_setpoint],
            s.t,
            None,
        ),
        2 => write_joint_state(
            out,
            "measured_js",
            Some(&s.effort),
            &PSM_JOINT_NAMES[..PSM_JAW],
            &s.measured,
            s.t,
            Some(&s.velocity),
        ),
        3 => {
            let (state, sub, homed) = match s.state {
                OpState::Enabled => ("ENABLED", "TOOL_ENGAGED", true),
                OpState::Fault => ("FAULT", "FAULT", false),
            };
            let _ = write!(
                out,
                "{{\"operating_state\":{{\"AutomaticTimestamp\":true,\"IsBusy\":{},\"IsHomed\":{},\"State\":\"{}\",\"SubState\":\"{}\",\"Timestamp\":",
                s.busy, homed, state, sub
            );
            write_f(out, s.t);
            out.push_str(",\"Valid\":true}}\n");
        }
        _ => write_joint_state(
            out,
            "setpoint_js",
            None,
            &PSM_JOINT_NAMES[..PSM_JAW],
            &s.setpoint,
            s.t,
            Some(&s.setpoint_velocity),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_documented_layouts() {
        let (c, u, b) = parse_commands(
            br#"{"jaw/servo_jp":{"Goal":[0.45]},"servo_jp":{"Goal":[0.1,-0.2,0.12,0.0,0.0,0.0]}}"#,
        )
        .unwrap();
        assert_eq!(u, 0);
        assert_eq!(b, 0);
        assert_eq!(c[0], ArmCommand::JawServoJp(0.45));
        assert!(matches!(c[1], ArmCommand::ServoJp(_)));
        let (c, _, _) = parse_commands(br#"{"hold":""}"#).unwrap();
        assert_eq!(c, vec![ArmCommand::Hold]);
        let (c, u, _) = parse_commands(br#"{"free":"","servo_cp":{}}"#).unwrap();
        assert!(c.is_empty());
        assert_eq!(u, 2);
        let (_, _, b) = parse_commands(br#"{"servo_jp":{"Goal":[1,2]}}"#).unwrap();
        assert_eq!(b, 1);
        assert!(parse_commands(b"garbage").is_none());
        assert!(parse_commands(b"[1,2]").is_none());
    }

    #[test]
    fn telemetry_is_compact_sorted_json() {
        let s = Snap {
            t: 1.5,
            measured: [0.0; 6],
            velocity: [0.0; 6],
            effort: [0.0; 6],
            setpoint: [0.0, 0.0, 0.12, 0.0, 0.0, 0.0],
            setpoint_velocity: [0.0; 6],
            jaw: 0.3,
            jaw_velocity: 0.0,
            jaw_setpoint: 0.3,
            state: OpState::Enabled,
            busy: false,
        };
        for w in 0..5 {
            let mut o = String::new();
            write_telemetry(&mut o, w, &s);
            assert!(o.ends_with('\n'));
            assert!(!o.contains(' '));
            let v: Value = serde_json::from_str(o.trim_end()).unwrap();
            let inner = v
                .as_object()
                .unwrap()
                .values()
                .next()
                .unwrap()
                .as_object()
                .unwrap();
            // Members appear on the wire in sorted order (as JsonCpp writes them).
            let at: Vec<usize> = inner
                .keys()
                .map(|k| o.find(&format!("\"{k}\":")).unwrap())
                .collect();
            assert!(at.windows(2).all(|w| w[0] < w[1]), "{o}");
        }
    }
}
