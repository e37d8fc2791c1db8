//! The running rig: starts the physics thread and the device threads over the shared state
//! ([`crate::shared::Shared`]).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::config::Scenario;
use crate::error::SimError;
use crate::faults::FaultBoard;
use crate::pace::sleep_until;
use crate::ports::Ports;
use crate::shared::{Shared, Slot, Stats};
use crate::world::World;

/// A running simulator. Dropping it stops every thread.
pub struct Sim {
    shared: Arc<Shared>,
    ports: Ports,
    threads: Vec<JoinHandle<()>>,
}

impl Sim {
    /// Binds every enabled device and starts its thread.
    pub fn start(scenario: Scenario) -> Result<Sim, SimError> {
        let world = World::new(&scenario.world, &scenario.episode, &scenario.judge);
        let wrench = world.wrench();
        let shared = Arc::new(Shared {
            slot: Mutex::new(Slot {
                world,
                episode_start: Instant::now(),
                episode_id: 1,
                final_outcome: None,
            }),
            wrench: Mutex::new(wrench),
            start: Instant::now(),
            shutdown: Arc::new(AtomicBool::new(false)),
            faults: FaultBoard::default(),
            stats: Stats::default(),
            scenario: scenario.clone(),
        });
        for (dev, f) in &scenario.faults {
            if !shared.faults.set(dev, f.clone()) {
                return Err(SimError::Config(format!("unknown fault device {dev:?}")));
            }
        }
        let mut sim = Sim {
            shared: shared.clone(),
            ports: Ports {
                ati_rdt: None,
                ati_http: None,
                ati_can: None,
                ati_serial: None,
                streamers: Vec::new(),
                camera: None,
                control: None,
            },
            threads: Vec::new(),
        };
        sim.threads.push(spawn_physics(shared.clone()));
        if scenario.ati.enabled {
            let (t, rdt, http) = crate::ati::spawn(shared.clone())?;
            sim.threads.extend(t);
            sim.ports.ati_rdt = Some(rdt);
            sim.ports.ati_http = Some(http);
        }
        if !scenario.ati.can_addr.is_empty() {
            let (t, addr) = crate::ati::can::spawn(shared.clone())?;
            sim.threads.push(t);
            sim.ports.ati_can = Some(addr);
        }
        if scenario.ati.serial {
            let (t, path) = crate::ati::serial::spawn(shared.clone())?;
            sim.threads.push(t);
            sim.ports.ati_serial = Some(path);
        }
        if scenario.dvrk.enabled {
            for sc in &scenario.dvrk.streamers {
                let (t, port) = crate::dvrk::spawn(shared.clone(), sc)?;
                sim.threads.push(t);
                sim.ports.streamers.push(port);
            }
            for rc in &scenario.dvrk.ros2 {
                #[cfg(feature = "ros2")]
                sim.threads
                    .push(crate::dvrk_ros2::spawn(shared.clone(), rc)?);
                #[cfg(not(feature = "ros2"))]
                return Err(SimError::Config(format!(
                    "{}: ROS 2 arms need the simulator's ros2 feature",
                    rc.arm
                )));
            }
        }
        if scenario.camera.enabled {
            let (t, addr) = crate::camera::spawn(shared.clone())?;
            sim.threads.extend(t);
            sim.ports.camera = Some(addr);
        }
        if scenario.control.enabled {
            let addr = &scenario.control.addr;
            let l = crate::http::bind(addr)?;
            let local = l.local_addr().map_err(|e| SimError::io("local addr", e))?;
            sim.ports.control = Some(local);
            let t = crate::control::spawn(shared.clone(), l, sim.ports.clone());
            sim.threads.push(t);
        }
        tracing::info!(ports = ?sim.ports, "sim started");
        Ok(sim)
    }

    /// Bound addresses.
    pub fn ports(&self) -> &Ports {
        &self.ports
    }

    /// Shared state (for in-process inspection).
    pub fn shared(&self) -> &Arc<Shared> {
        &self.shared
    }

    /// Stops every thread and waits for them.
    pub fn shutdown(&mut self) {
        self.shared.shutdown.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }

    /// Blocks until shutdown is requested (e.g. by a signal handler setting the flag).
    pub fn wait(&self) {
        while !self.shared.shutdown.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Physics: steps the world so that its tick count follows wall-clock time since the
/// episode started. The world only ever advances by whole fixed ticks, so wall-clock
/// jitter changes *when* ticks are computed, never their size.
fn spawn_physics(shared: Arc<Shared>) -> JoinHandle<()> {
    std::thread::Builder::new()
        .name("physics".into())
        .spawn(move || {
            crate::pace::enter_device_thread(shared.scenario.rt_priority);
            // Wake at 1 kHz and catch up to the world's own rate (1.5 kHz by default).
            let t0 = Instant::now();
            let mut k: u64 = 0;
            while !shared.shutdown.load(Ordering::Relaxed) {
                {
                    let mut s = shared.slot();
                    s.catch_up();
                    *shared.wrench.lock().unwrap_or_else(|e| e.into_inner()) = s.world.wrench();
                }
                k += 1;
                let mut next = t0 + Duration::from_micros(k * 1000);
                let now = Instant::now();
                if next + Duration::from_millis(50) < now {
                    // Re-anchor after a long suspension.
                    k = (now - t0).as_micros() as u64 / 1000;
                    next = t0 + Duration::from_micros(k * 1000);
                }
                sleep_until(next);
            }
        })
        .expect("spawn physics")
}
