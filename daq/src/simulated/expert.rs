//! The scripted expert (`sim::expert::run_expert`) driving the simulated rig *through
//! daq*, exactly like a policy runner: it feels force from the wrench ring, watches the
//! arm state ring for FAULT, and sends `servo_jp` by producing the session's command
//! ring (`forceact.<session>.commands`), which daq relays to the dVRK driver and
//! records on `/psmN/servo_jp`. Only the scene (where the flap is) comes from the
//! simulator's control endpoint, once per episode.

use crate::ring::{Producer, Reader, ShmAccess, Start};
use schemas::clock::mono_now_ns;
use schemas::{Arm, ArmStateSample, CommandKind, CommandSample, OperatingState, WrenchSample};
use sim::expert::{RigIo, Scene};
use sim::SimError;
use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};

/// The expert's side of the rig: rings in, command ring out.
pub struct RingIo {
    control: sim::expert::NetRig,
    t0: Instant,
    wrench: Reader<WrenchSample>,
    recent: [[f64; 3]; 8],
    n: usize,
    states: Vec<(Arm, Reader<ArmStateSample>)>,
    commands: Producer<CommandSample>,
    seq: u64,
}

impl RingIo {
    /// Creates the command ring at `command_ring` (as a runner would) and attaches to
    /// the wrench and arm-state rings.
    pub fn new(
        control: SocketAddr,
        command_ring: &Path,
        wrench: Reader<WrenchSample>,
        states: Vec<(Arm, Reader<ArmStateSample>)>,
    ) -> Result<RingIo, String> {
        let commands = Producer::create(command_ring, 1 << 12, ShmAccess::default())
            .map_err(|e| format!("creating the command ring {}: {e}", command_ring.display()))?;
        // Only the control endpoint is used (for the scene): no streamer named "-".
        let control = sim::expert::NetRig::connect(control, sim::expert::Feel::Control, ["-", "-"])
            .map_err(|e| e.to_string())?;
        Ok(RingIo {
            control,
            t0: Instant::now(),
            wrench,
            recent: [[0.0; 3]; 8],
            n: 0,
            states,
            commands,
            seq: 0,
        })
    }

    /// Restarts the script clock (call before each episode).
    pub fn reset_clock(&mut self) {
        self.t0 = Instant::now();
    }
}

fn arm_of(i: usize) -> Arm {
    if i == 0 {
        Arm::Psm1
    } else {
        Arm::Psm2
    }
}

impl RigIo for RingIo {
    fn now(&mut self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    fn wait_until(&mut self, t: f64) -> Result<(), SimError> {
        self.commands.beat(mono_now_ns());
        sim::pace::sleep_until(self.t0 + Duration::from_secs_f64(t.max(0.0)));
        Ok(())
    }

    fn force(&mut self) -> Option<[f64; 3]> {
        while let Some(x) = self.wrench.try_next() {
            self.recent[self.n % 8] = x.sample.force;
            self.n += 1;
        }
        if self.n == 0 {
            return None;
        }
        let k = self.n.min(8);
        let mut f = [0.0; 3];
        for r in &self.recent[..k] {
            for (a, b) in f.iter_mut().zip(r) {
                *a += b / k as f64;
            }
        }
        Some(f)
    }

    fn arm_fault(&mut self, arm: usize) -> bool {
        let want = arm_of(arm);
        self.states
            .iter()
            .find(|(a, _)| *a == want)
            .and_then(|(_, r)| r.latest())
            .is_some_and(|s| s.state() == Some(OperatingState::Fault))
    }

    fn servo(&mut self, arm: usize, q: [f64; 6], jaw: f64) -> Result<(), SimError> {
        self.seq += 1;
        let mut position = [0.0; schemas::PSM_JOINTS];
        position[..6].copy_from_slice(&q);
        position[6] = jaw;
        self.commands.push(&CommandSample {
            t_mono_ns: mono_now_ns(),
            seq: self.seq,
            position,
            arm: arm_of(arm) as u32,
            kind: CommandKind::ServoJp as u32,
            ..Default::default()
        });
        Ok(())
    }

    fn scene(&mut self) -> Result<Scene, SimError> {
        self.control.scene()
    }
}

/// The scripted expert, a little brisker than `sim expert`'s default: a faster approach
/// in free space and shorter pauses; descent, grasp, lift and hold as in `sim expert`.
/// `recoveries`: the fraction of episodes that show a recovery from a closing on air;
/// `press_mm`: how far it presses past the felt contact before closing (MIN, MAX).
pub fn config(
    recoveries: f64,
    press_mm: [f64; 2],
    hold_s: Option<[f64; 2]>,
) -> sim::expert::ExpertConfig {
    let d = sim::expert::ExpertConfig::default();
    sim::expert::ExpertConfig {
        approach_mm_s: [25.0, 35.0],
        pause_s: [0.1, 0.3],
        recoveries,
        press_mm,
        hold_s: hold_s.unwrap_or(d.hold_s),
        ..d
    }
}

/// Builds the expert's rig from a running [`crate::rig::Rig`].
pub fn ring_io(rig: &crate::rig::Rig, control: SocketAddr) -> Result<RingIo, String> {
    let wrench = rig
        .wrench
        .as_ref()
        .ok_or("the expert needs the wrench stream")?
        .handle
        .reader(Start::Next);
    let states = rig
        .arms
        .iter()
        .map(|a| (a.arm, a.state.reader(Start::Next)))
        .collect();
    RingIo::new(control, &rig.command_ring, wrench, states)
}
