//! The scripted expert: retracts the flap gently by feeling for contact.
//!
//! It is written against [`RigIo`], so the same script runs in-process against a
//! [`World`] (time stepped faster than real time: [`LocalRig`]) and over the real
//! sockets against a running simulator ([`NetRig`]): `servo_jp` + `jaw/servo_jp` to a
//! sawSocketStreamer at 100–200 Hz, the wrench over RDT.
//!
//! Where the flap is comes from the ground truth (`GET /state`): it stands in for the
//! surgeon's eyes on the endoscope image. Everything else is felt: contact is detected
//! on the F/T signal, not on the geometry.

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::ati::{self, Record, SensorModel, RECORD_LEN};
use crate::config::AtiConfig;
use crate::error::SimError;
use crate::http;
use crate::vec3::{cross, dot, norm, sub};
use crate::world::{
    forward_kinematics, inverse_kinematics, ArmCommand, GroundTruth, OpState, World,
};

/// What the expert needs to know about the scene (from its "eyes").
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// Flap tip in W.
    pub flap_tip: [f64; 3],
    /// Hinge midpoint in W.
    pub hinge_mid: [f64; 3],
    /// Flat direction hinge → tip in W.
    pub flap_dir: [f64; 3],
    /// RCM of each arm.
    pub rcm: [[f64; 3]; 2],
    /// Current setpoint of each arm (seeds the first goal, as the dVRK examples do).
    pub setpoint: [[f64; 6]; 2],
    /// Jaw position of each arm.
    pub jaw: [f64; 2],
}

impl Scene {
    /// From a ground-truth snapshot.
    pub fn from_truth(gt: &GroundTruth) -> Scene {
        Scene {
            flap_tip: gt.flap_tip,
            hinge_mid: gt.hinge_mid,
            flap_dir: gt.flap_dir,
            rcm: [gt.arms[0].rcm, gt.arms[1].rcm],
            setpoint: [gt.arms[0].setpoint, gt.arms[1].setpoint],
            jaw: [gt.arms[0].jaw, gt.arms[1].jaw],
        }
    }
}

/// The expert's connection to a rig.
pub trait RigIo {
    /// Seconds on the rig's clock.
    fn now(&mut self) -> f64;
    /// Lets time pass until `t`.
    fn wait_until(&mut self, t: f64) -> Result<(), SimError>;
    /// Recent force (N, sensor frame), averaged over a few samples; `None` if no data.
    fn force(&mut self) -> Option<[f64; 3]>;
    /// Whether the arm reports FAULT.
    fn arm_fault(&mut self, arm: usize) -> bool;
    /// Sends one servo goal for the arm and its jaw.
    fn servo(&mut self, arm: usize, q: [f64; 6], jaw: f64) -> Result<(), SimError>;
    /// Looks at the scene.
    fn scene(&mut self) -> Result<Scene, SimError>;
}

/// Randomisation ranges of the expert's behaviour.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExpertConfig {
    /// Arm used (0 = PSM1, 1 = PSM2).
    pub arm: usize,
    /// Command rate range, Hz.
    pub rate_hz: [f64; 2],
    /// Approach speed, mm/s.
    pub approach_mm_s: [f64; 2],
    /// Hover height above the flap tip, mm.
    pub hover_mm: [f64; 2],
    /// Descent speed, mm/s.
    pub descend_mm_s: [f64; 2],
    /// Force change that counts as contact, N.
    pub contact_n: f64,
    /// Jaw opening while approaching, rad.
    pub jaw_open: [f64; 2],
    /// Jaw closing time, s.
    pub close_s: [f64; 2],
    /// Lift angular speed, deg/s.
    pub lift_deg_s: [f64; 2],
    /// Final flap angle, deg.
    pub lift_deg: [f64; 2],
    /// Holding time at the end, s.
    pub hold_s: [f64; 2],
    /// Pauses between phases, s.
    pub pause_s: [f64; 2],
    /// Fraction of episodes (0–1) in which the expert shows a recovery: it closes the
    /// jaws on air above the flap, opens them again and goes on down to the contact. A
    /// policy trained only on clean grasps has never seen what to do after a missed one.
    pub recoveries: f64,
    /// Height above the flap tip of that closing on air, mm.
    pub air_close_mm: [f64; 2],
    /// How far the expert goes on pressing after it feels the contact, before it closes
    /// the jaws, mm (0: it closes at the first felt contact). A surgeon presses the
    /// tissue a little before grasping; the margin keeps a policy's small height error
    /// on the tissue instead of just above it.
    pub press_mm: [f64; 2],
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig {
            arm: 0,
            rate_hz: [100.0, 200.0],
            approach_mm_s: [12.0, 25.0],
            hover_mm: [8.0, 15.0],
            descend_mm_s: [2.0, 4.0],
            contact_n: 0.12,
            jaw_open: [0.6, 0.9],
            close_s: [0.3, 0.6],
            lift_deg_s: [20.0, 40.0],
            lift_deg: [60.0, 80.0],
            hold_s: [2.5, 4.0],
            pause_s: [0.2, 0.8],
            recoveries: 0.0,
            air_close_mm: [2.0, 6.0],
            press_mm: [0.0, 0.0],
        }
    }
}

/// What happened.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExpertReport {
    /// Whether the script ran to its end (not the judge's verdict).
    pub completed: bool,
    /// Why it stopped early.
    pub error: Option<String>,
    /// Time at which contact was felt, s.
    pub contact_t: Option<f64>,
    /// Force change when contact was felt, N.
    pub contact_force_n: Option<f64>,
    /// Duration of the whole script, s.
    pub duration_s: f64,
    /// The episode showed a recovery (a closing on air, then the grasp).
    #[serde(default)]
    pub recovered: bool,
}

fn minjerk(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
}

fn lerp(a: f64, b: f64, s: f64) -> f64 {
    a + (b - a) * s
}

struct Driver<'a, R: RigIo> {
    io: &'a mut R,
    arm: usize,
    rcm: [f64; 3],
    wrist: [f64; 3],
    period: f64,
    t: f64,
    p: [f64; 3],
    jaw: f64,
}

impl<R: RigIo> Driver<'_, R> {
    fn send(&mut self) -> Result<(), SimError> {
        let (y, pi, ins) = inverse_kinematics(self.rcm, self.p);
        let q = [y, pi, ins, self.wrist[0], self.wrist[1], self.wrist[2]];
        self.io.servo(self.arm, q, self.jaw)?;
        self.t += self.period;
        self.io.wait_until(self.t)?;
        if self.io.arm_fault(self.arm) {
            return Err(SimError::Protocol("arm went to FAULT".into()));
        }
        Ok(())
    }

    /// Moves along `path(s)` for `dur` seconds with a minimum-jerk time law.
    fn go(
        &mut self,
        dur: f64,
        mut path: impl FnMut(f64) -> ([f64; 3], f64),
    ) -> Result<(), SimError> {
        let n = (dur / self.period).ceil().max(1.0) as usize;
        for i in 1..=n {
            let s = minjerk(i as f64 / n as f64);
            let (p, j) = path(s);
            self.p = p;
            self.jaw = j;
            self.send()?;
        }
        Ok(())
    }

    fn stay(&mut self, dur: f64) -> Result<(), SimError> {
        let n = (dur / self.period).ceil() as usize;
        for _ in 0..n {
            self.send()?;
        }
        Ok(())
    }
}

/// The expert's pace for one episode, drawn from the config's ranges.
struct Plan {
    rate: f64,
    v_app: f64,
    hover: f64,
    v_down: f64,
    jaw_open: f64,
    t_close: f64,
    w_lift: f64,
    lift: f64,
    t_hold: f64,
    pauses: [f64; 3],
    /// Height above the flap tip at which to close on air first, m (a recovery shown).
    air_close: Option<f64>,
    /// Press past the felt contact before closing, m.
    press: f64,
}

impl Plan {
    /// Draws the plan from `seed` (the draw order is part of the seed's meaning).
    fn draw(cfg: &ExpertConfig, seed: u64) -> Plan {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_e8e7);
        let mut u = |r: [f64; 2]| {
            if r[1] > r[0] {
                rng.random_range(r[0]..r[1])
            } else {
                r[0]
            }
        };
        let rate = u(cfg.rate_hz).clamp(10.0, 1000.0);
        let v_app = u(cfg.approach_mm_s) * 1e-3;
        let hover = u(cfg.hover_mm) * 1e-3;
        let v_down = u(cfg.descend_mm_s) * 1e-3;
        let jaw_open = u(cfg.jaw_open);
        let t_close = u(cfg.close_s);
        let w_lift = u(cfg.lift_deg_s).to_radians();
        let lift = u(cfg.lift_deg).to_radians();
        // A fixed hold still takes its draw, so that the draws after it keep their
        // meaning for a seed whatever hold is asked for.
        let t_hold = match cfg.hold_s {
            [lo, hi] if hi > lo => u([lo, hi]),
            [lo, _] => {
                u([0.0, 1.0]);
                lo
            }
        };
        let pauses = [u(cfg.pause_s), u(cfg.pause_s), u(cfg.pause_s)];
        // Drawn last and always, so the draws above keep their meaning for a seed.
        let air_close = u(cfg.air_close_mm) * 1e-3;
        let coin = rng.random::<f64>();
        let air_close = (coin < cfg.recoveries).then_some(air_close);
        // A fixed range ([0, 0] by default) draws nothing: older seeds are unchanged.
        let [lo, hi] = cfg.press_mm;
        let press = if hi > lo {
            rng.random_range(lo..hi)
        } else {
            lo
        };
        let press = press.clamp(0.0, 3.0) * 1e-3;
        Plan {
            rate,
            v_app,
            hover,
            v_down,
            jaw_open,
            t_close,
            w_lift,
            lift,
            t_hold,
            pauses,
            air_close,
            press,
        }
    }
}

/// Runs one retraction. The episode must already be started.
pub fn run_expert<R: RigIo>(
    io: &mut R,
    seed: u64,
    cfg: &ExpertConfig,
) -> Result<ExpertReport, SimError> {
    let plan = Plan::draw(cfg, seed);
    let arm = cfg.arm.min(1);
    let scene = io.scene()?;
    let q0 = scene.setpoint[arm];
    let rcm = scene.rcm[arm];
    let t_start = io.now();
    let mut d = Driver {
        io,
        arm,
        rcm,
        wrist: [q0[3], q0[4], q0[5]],
        period: 1.0 / plan.rate,
        t: t_start,
        p: forward_kinematics(rcm, &q0),
        jaw: scene.jaw[arm],
    };
    let mut report = ExpertReport {
        completed: false,
        error: None,
        contact_t: None,
        contact_force_n: None,
        duration_s: 0.0,
        recovered: false,
    };
    let result = d.retract(&scene, &plan, cfg.contact_n, t_start, &mut report);
    report.duration_s = d.t - t_start;
    match result {
        Ok(()) => report.completed = true,
        Err(e) => report.error = Some(e.to_string()),
    }
    Ok(report)
}

impl<R: RigIo> Driver<'_, R> {
    /// The script, phase by phase; the contact felt goes into `report` as soon as it is.
    fn retract(
        &mut self,
        scene: &Scene,
        plan: &Plan,
        contact_n: f64,
        t_start: f64,
        report: &mut ExpertReport,
    ) -> Result<(), SimError> {
        // 1. Approach above the flap tip, opening the jaws.
        let target = [
            scene.flap_tip[0],
            scene.flap_tip[1],
            scene.flap_tip[2] + plan.hover,
        ];
        self.approach(target, plan.v_app, plan.jaw_open)?;
        // 2. Pause and note the resting force.
        let base = self.resting_force(plan.pauses[0] + 0.2)?;
        let floor = scene.flap_tip[2] - 0.004;
        // 2b. A recovery shown: down to just above the flap, close on air, open again.
        if let Some(h) = plan.air_close {
            let stop = Some(scene.flap_tip[2] + h);
            if self
                .descend(floor, stop, plan.v_down, base, contact_n)?
                .is_none()
            {
                let (pa, jo) = (self.p, self.jaw);
                self.go(plan.t_close, |s| (pa, lerp(jo, -0.1, s)))?;
                self.stay(plan.pauses[1])?;
                self.go(plan.t_close, |s| (pa, lerp(-0.1, jo, s)))?;
                self.stay(plan.pauses[2])?;
                report.recovered = true;
            }
        }
        // 3. Descend until the force says contact.
        let df = self
            .descend(floor, None, plan.v_down, base, contact_n)?
            .ok_or_else(|| SimError::Protocol("the descent stopped short of contact".into()))?;
        report.contact_t = Some(self.t - t_start);
        report.contact_force_n = Some(df);
        // 3b. Press a little further into the tissue.
        if plan.press > 0.0 {
            let (p0, j) = (self.p, self.jaw);
            self.go((plan.press / plan.v_down).max(0.1), |s| {
                ([p0[0], p0[1], p0[2] - plan.press * s], j)
            })?;
        }
        // 4. Close the jaws in place.
        let pc = self.p;
        let jo = self.jaw;
        self.go(plan.t_close, |s| (pc, lerp(jo, -0.1, s)))?;
        self.stay(plan.pauses[1])?;
        // 5. Lift: turn the flap about its hinge.
        self.lift_flap(scene, pc, plan.lift, plan.w_lift)?;
        // 6. Hold.
        self.stay(plan.t_hold)?;
        Ok(())
    }

    /// Straight to `target` at about `v_app`, the jaws opening to `jaw_open` on the way.
    fn approach(&mut self, target: [f64; 3], v_app: f64, jaw_open: f64) -> Result<(), SimError> {
        let p0 = self.p;
        let j0 = self.jaw;
        let dist = norm(sub(target, p0));
        self.go((dist / v_app).max(0.5), |s| {
            (
                [
                    lerp(p0[0], target[0], s),
                    lerp(p0[1], target[1], s),
                    lerp(p0[2], target[2], s),
                ],
                lerp(j0, jaw_open, s),
            )
        })
    }

    /// Stays `dur` seconds and returns the mean force felt.
    fn resting_force(&mut self, dur: f64) -> Result<[f64; 3], SimError> {
        let n = (dur / self.period).ceil() as usize;
        let mut base = [0.0f64; 3];
        let mut m = 0.0;
        for _ in 0..n {
            self.send()?;
            if let Some(f) = self.io.force() {
                for k in 0..3 {
                    base[k] += f[k];
                }
                m += 1.0;
            }
        }
        if m == 0.0 {
            return Err(SimError::Protocol("no force data".into()));
        }
        for b in &mut base {
            *b /= m;
        }
        Ok(base)
    }

    /// Descends at `v_down` until the force departs from `base` by more than `contact_n`
    /// three readings in a row, and returns that departure; or, with `stop`, returns
    /// `None` on reaching that height first. An error below `floor`.
    fn descend(
        &mut self,
        floor: f64,
        stop: Option<f64>,
        v_down: f64,
        base: [f64; 3],
        contact_n: f64,
    ) -> Result<Option<f64>, SimError> {
        let mut hits = 0;
        loop {
            if stop.is_some_and(|z| self.p[2] - v_down * self.period < z) {
                return Ok(None);
            }
            self.p[2] -= v_down * self.period;
            if self.p[2] < floor {
                return Err(SimError::Protocol("no contact felt".into()));
            }
            self.send()?;
            let Some(f) = self.io.force() else { continue };
            let df = norm([f[0] - base[0], f[1] - base[1], f[2] - base[2]]);
            if df > contact_n {
                hits += 1;
                if hits >= 3 {
                    return Ok(Some(df));
                }
            } else {
                hits = 0;
            }
        }
    }

    /// Turns the grasped flap about its hinge from the grasp point `pc` up to `lift`
    /// (rad) at about `w_lift` (rad/s), the jaws kept as they are.
    fn lift_flap(
        &mut self,
        scene: &Scene,
        pc: [f64; 3],
        lift: f64,
        w_lift: f64,
    ) -> Result<(), SimError> {
        let h = scene.hinge_mid;
        let uvec = scene.flap_dir;
        let axis = cross(uvec, [0.0, 0.0, 1.0]);
        let r = sub(pc, h);
        let ra = dot(r, axis);
        let ru = dot(r, uvec);
        let rz = r[2];
        let rho = (ru * ru + rz * rz).sqrt();
        let th0 = rz.atan2(ru);
        let jc = self.jaw;
        self.go(((lift - th0) / w_lift).max(0.5), |s| {
            let th = lerp(th0, lift, s);
            let (sn, cs) = th.sin_cos();
            (
                [
                    h[0] + ra * axis[0] + rho * cs * uvec[0],
                    h[1] + ra * axis[1] + rho * cs * uvec[1],
                    h[2] + ra * axis[2] + rho * sn,
                ],
                jc,
            )
        })
    }
}

/// In-process rig: the world stepped as fast as the CPU allows, the F/T sampled at
/// 800 Hz through the same noise model as the emulator.
pub struct LocalRig {
    /// The world.
    pub world: World,
    sensor: SensorModel,
    ring: [[f64; 3]; 8],
    n: usize,
    next_sample: f64,
    ft_period: f64,
}

impl LocalRig {
    /// Wraps a world; `ati` gives the noise model.
    pub fn new(world: World, ati: &AtiConfig) -> LocalRig {
        LocalRig {
            world,
            sensor: SensorModel::new(ati),
            ring: [[0.0; 3]; 8],
            n: 0,
            next_sample: 0.0,
            ft_period: 1.0 / ati.rate_hz.clamp(1.0, 7000.0),
        }
    }
}

impl RigIo for LocalRig {
    fn now(&mut self) -> f64 {
        self.world.time()
    }
    fn wait_until(&mut self, t: f64) -> Result<(), SimError> {
        while self.world.time() < t {
            self.world.step();
            while self.world.time() >= self.next_sample {
                let w = self.sensor.sample(&self.world.wrench(), self.ft_period);
                self.ring[self.n % 8] = [w[0], w[1], w[2]];
                self.n += 1;
                self.next_sample += self.ft_period;
            }
        }
        Ok(())
    }
    fn force(&mut self) -> Option<[f64; 3]> {
        average(&self.ring, self.n)
    }
    fn arm_fault(&mut self, arm: usize) -> bool {
        self.world.arm(arm).state == OpState::Fault
    }
    fn servo(&mut self, arm: usize, q: [f64; 6], jaw: f64) -> Result<(), SimError> {
        self.world.command(arm, ArmCommand::JawServoJp(jaw));
        self.world.command(arm, ArmCommand::ServoJp(q));
        Ok(())
    }
    fn scene(&mut self) -> Result<Scene, SimError> {
        Ok(Scene::from_truth(&self.world.ground_truth()))
    }
}

fn average(ring: &[[f64; 3]; 8], n: usize) -> Option<[f64; 3]> {
    if n == 0 {
        return None;
    }
    let k = n.min(8);
    let mut s = [0.0; 3];
    for r in ring.iter().take(k) {
        for i in 0..3 {
            s[i] += r[i];
        }
    }
    Some([s[0] / k as f64, s[1] / k as f64, s[2] / k as f64])
}

/// Where the expert feels force from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Feel {
    /// RDT over UDP (takes the stream: the Net F/T serves one client at a time).
    Rdt,
    /// Noise-free wrench from `GET /state` (leaves the RDT stream to a recorder).
    Control,
}

/// The last 8 forces felt (N) and how many were written.
type ForceRing = Arc<Mutex<([[f64; 3]; 8], usize)>>;

/// Socket, streamer address and telemetry of one arm.
type ArmLink = (UdpSocket, SocketAddr, Arc<Mutex<Tele>>);

#[derive(Default)]
struct Tele {
    fault: bool,
    have: bool,
}

/// Over the sockets of a running simulator.
pub struct NetRig {
    control: SocketAddr,
    t0: Instant,
    feel: Feel,
    rdt: Option<(UdpSocket, SocketAddr)>,
    ring: ForceRing,
    arms: [Option<ArmLink>; 2],
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    buf: String,
}

impl NetRig {
    /// Connects to the simulator whose control endpoint is `control`. `streamers` names
    /// the streamer used for PSM1 and PSM2 (e.g. `teleopPSM1`).
    pub fn connect(
        control: SocketAddr,
        feel: Feel,
        streamers: [&str; 2],
    ) -> Result<NetRig, SimError> {
        let timeout = Duration::from_secs(2);
        let (st, body) = http::request(control, "GET", "/ports", b"", timeout)?;
        if st != 200 {
            return Err(SimError::Protocol(format!("/ports answered {st}")));
        }
        let ports: Value =
            serde_json::from_slice(&body).map_err(|e| SimError::Protocol(e.to_string()))?;
        let addr = |v: &Value| -> Option<SocketAddr> { v.as_str()?.parse().ok() };
        let stop = Arc::new(AtomicBool::new(false));
        let ring = Arc::new(Mutex::new(([[0.0; 3]; 8], 0usize)));
        let mut threads = Vec::new();
        let mut rdt = None;
        if feel == Feel::Rdt {
            let rdt_addr = addr(&ports["ati_rdt"])
                .ok_or_else(|| SimError::Protocol("no ATI in /ports".into()))?;
            let http_addr = addr(&ports["ati_http"])
                .ok_or_else(|| SimError::Protocol("no ATI HTTP in /ports".into()))?;
            let (sock, reader) = listen_rdt(rdt_addr, http_addr, timeout, &ring, &stop)?;
            threads.push(reader);
            rdt = Some((sock, rdt_addr));
        }
        let mut arms: [Option<ArmLink>; 2] = [None, None];
        let list = ports["streamers"].as_array().cloned().unwrap_or_default();
        for (i, want) in streamers.iter().enumerate() {
            let Some(sp) = list.iter().find(|s| s["name"] == *want) else {
                continue;
            };
            let local = addr(&sp["local"])
                .ok_or_else(|| SimError::Protocol("bad streamer address".into()))?;
            let (link, reader) = listen_streamer(local, &stop)?;
            threads.push(reader);
            arms[i] = Some(link);
        }
        Ok(NetRig {
            control,
            t0: Instant::now(),
            feel,
            rdt,
            ring,
            arms,
            stop,
            threads,
            buf: String::with_capacity(256),
        })
    }

    /// Waits (bounded) until telemetry from `arm` arrived.
    pub fn wait_telemetry(&self, arm: usize, timeout: Duration) -> bool {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Some((_, _, t)) = &self.arms[arm.min(1)] {
                if t.lock().map(|t| t.have).unwrap_or(false) {
                    return true;
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        false
    }
}

/// Reads the calibration from `http_addr`, starts the RDT stream at `rdt_addr` and a
/// thread that puts each record's force (N) into `ring`. Returns the socket and the thread.
fn listen_rdt(
    rdt_addr: SocketAddr,
    http_addr: SocketAddr,
    timeout: Duration,
    ring: &ForceRing,
    stop: &Arc<AtomicBool>,
) -> Result<(UdpSocket, JoinHandle<()>), SimError> {
    let (_, xml) = http::request(http_addr, "GET", "/netftapi2.xml", b"", timeout)?;
    let xml = String::from_utf8_lossy(&xml).to_string();
    let cpf = xml_field(&xml, "cfgcpf").ok_or_else(|| SimError::Protocol("no cfgcpf".into()))?;
    let sock = UdpSocket::bind("127.0.0.1:0").map_err(|e| SimError::io("bind", e))?;
    sock.set_read_timeout(Some(Duration::from_millis(100)))
        .map_err(|e| SimError::io("timeout", e))?;
    sock.send_to(&ati::encode_request(0x0002, 0), rdt_addr)
        .map_err(|e| SimError::io("RDT start", e))?;
    let rx = sock.try_clone().map_err(|e| SimError::io("clone", e))?;
    let (ring2, stop2) = (ring.clone(), stop.clone());
    let reader = std::thread::spawn(move || {
        let mut b = [0u8; RECORD_LEN * 40];
        while !stop2.load(Ordering::Relaxed) {
            let Ok(n) = rx.recv(&mut b) else { continue };
            if n % RECORD_LEN != 0 {
                continue;
            }
            for c in b[..n].chunks_exact(RECORD_LEN) {
                if let Some(r) = Record::decode(c) {
                    let f = [
                        r.counts[0] as f64 / cpf,
                        r.counts[1] as f64 / cpf,
                        r.counts[2] as f64 / cpf,
                    ];
                    let mut g = ring2.lock().unwrap_or_else(|e| e.into_inner());
                    let i = g.1 % 8;
                    g.0[i] = f;
                    g.1 += 1;
                }
            }
        }
    });
    Ok((sock, reader))
}

/// Redirects the streamer at `local` to a fresh socket and starts a thread that tracks
/// its operating state. Returns the arm's link and the thread.
fn listen_streamer(
    local: SocketAddr,
    stop: &Arc<AtomicBool>,
) -> Result<(ArmLink, JoinHandle<()>), SimError> {
    let sock = UdpSocket::bind("127.0.0.1:0").map_err(|e| SimError::io("bind", e))?;
    sock.set_read_timeout(Some(Duration::from_millis(100)))
        .map_err(|e| SimError::io("timeout", e))?;
    // Any datagram redirects the streamer's telemetry to us; `{}` commands nothing.
    sock.send_to(b"{}", local)
        .map_err(|e| SimError::io("streamer hello", e))?;
    let tele = Arc::new(Mutex::new(Tele::default()));
    let rx = sock.try_clone().map_err(|e| SimError::io("clone", e))?;
    let (tele2, stop2) = (tele.clone(), stop.clone());
    let reader = std::thread::spawn(move || {
        let mut b = [0u8; 2048];
        while !stop2.load(Ordering::Relaxed) {
            let Ok(n) = rx.recv(&mut b) else { continue };
            let Ok(v) = serde_json::from_slice::<Value>(&b[..n]) else {
                continue;
            };
            if let Some(os) = v.get("operating_state") {
                let mut t = tele2.lock().unwrap_or_else(|e| e.into_inner());
                t.fault = os["State"] == "FAULT";
                t.have = true;
            }
        }
    });
    Ok(((sock, local, tele), reader))
}

impl Drop for NetRig {
    fn drop(&mut self) {
        if let Some((s, a)) = &self.rdt {
            let _ = s.send_to(&ati::encode_request(0x0000, 0), *a);
        }
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Text of `<name>…</name>` parsed as f64.
pub fn xml_field(xml: &str, name: &str) -> Option<f64> {
    let open = format!("<{name}>");
    let i = xml.find(&open)? + open.len();
    let j = xml[i..].find('<')? + i;
    xml[i..j].trim().parse().ok()
}

impl RigIo for NetRig {
    fn now(&mut self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }
    fn wait_until(&mut self, t: f64) -> Result<(), SimError> {
        crate::pace::sleep_until(self.t0 + Duration::from_secs_f64(t.max(0.0)));
        Ok(())
    }
    fn force(&mut self) -> Option<[f64; 3]> {
        match self.feel {
            Feel::Rdt => {
                let g = self.ring.lock().unwrap_or_else(|e| e.into_inner());
                average(&g.0, g.1)
            }
            Feel::Control => {
                let (_, b) =
                    http::request(self.control, "GET", "/state", b"", Duration::from_secs(1))
                        .ok()?;
                let v: Value = serde_json::from_slice(&b).ok()?;
                let w = v["sensor_wrench"].as_array()?;
                Some([w[0].as_f64()?, w[1].as_f64()?, w[2].as_f64()?])
            }
        }
    }
    fn arm_fault(&mut self, arm: usize) -> bool {
        match &self.arms[arm.min(1)] {
            Some((_, _, t)) => t.lock().map(|t| t.fault).unwrap_or(false),
            None => false,
        }
    }
    fn servo(&mut self, arm: usize, q: [f64; 6], jaw: f64) -> Result<(), SimError> {
        use std::fmt::Write;
        let Some((sock, dest, _)) = &self.arms[arm.min(1)] else {
            return Err(SimError::Protocol("no streamer for arm".into()));
        };
        self.buf.clear();
        let _ = write!(
            self.buf,
            "{{\"jaw/servo_jp\":{{\"Goal\":[{jaw:?}]}},\"servo_jp\":{{\"Goal\":[{:?},{:?},{:?},{:?},{:?},{:?}]}}}}",
            q[0], q[1], q[2], q[3], q[4], q[5]
        );
        sock.send_to(self.buf.as_bytes(), *dest)
            .map_err(|e| SimError::io("servo_jp", e))?;
        Ok(())
    }
    fn scene(&mut self) -> Result<Scene, SimError> {
        let (st, b) = http::request(self.control, "GET", "/state", b"", Duration::from_secs(2))?;
        if st != 200 {
            return Err(SimError::Protocol(format!("/state answered {st}")));
        }
        let v: Value = serde_json::from_slice(&b).map_err(|e| SimError::Protocol(e.to_string()))?;
        let v3 = |x: &Value| -> Option<[f64; 3]> {
            Some([x[0].as_f64()?, x[1].as_f64()?, x[2].as_f64()?])
        };
        let v6 = |x: &Value| -> Option<[f64; 6]> {
            let mut o = [0.0; 6];
            for (i, e) in o.iter_mut().enumerate() {
                *e = x[i].as_f64()?;
            }
            Some(o)
        };
        let bad = || SimError::Protocol("bad /state".into());
        let arm = |i: usize| &v["arms"][i];
        Ok(Scene {
            flap_tip: v3(&v["flap_tip"]).ok_or_else(bad)?,
            hinge_mid: v3(&v["hinge_mid"]).ok_or_else(bad)?,
            flap_dir: v3(&v["flap_dir"]).ok_or_else(bad)?,
            rcm: [
                v3(&arm(0)["rcm"]).ok_or_else(bad)?,
                v3(&arm(1)["rcm"]).ok_or_else(bad)?,
            ],
            setpoint: [
                v6(&arm(0)["setpoint"]).ok_or_else(bad)?,
                v6(&arm(1)["setpoint"]).ok_or_else(bad)?,
            ],
            jaw: [
                arm(0)["jaw"].as_f64().ok_or_else(bad)?,
                arm(1)["jaw"].as_f64().ok_or_else(bad)?,
            ],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The draws a plan makes besides its hold, to compare two plans of one seed.
    fn others(p: &Plan) -> Vec<f64> {
        let mut v = vec![
            p.rate, p.v_app, p.hover, p.v_down, p.jaw_open, p.t_close, p.w_lift, p.lift,
        ];
        v.extend(p.pauses);
        v.push(p.air_close.unwrap_or(-1.0));
        v.push(p.press);
        v
    }

    #[test]
    fn the_hold_asked_for_leaves_a_seeds_other_draws_as_they_were() {
        let base = ExpertConfig {
            recoveries: 0.5,
            press_mm: [1.0, 2.0],
            ..Default::default()
        };
        for seed in 0..20 {
            let a = Plan::draw(&base, seed);
            for hold in [[6.0, 6.0], [6.0, 9.0]] {
                let b = Plan::draw(
                    &ExpertConfig {
                        hold_s: hold,
                        ..base.clone()
                    },
                    seed,
                );
                assert_eq!(others(&a), others(&b), "seed {seed}, hold {hold:?}");
                assert!(b.t_hold >= hold[0] && b.t_hold <= hold[1], "{}", b.t_hold);
            }
        }
    }
}
