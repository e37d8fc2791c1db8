//! The running rig: shared state, the physics thread and the device threads.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::config::Scenario;
use crate::faults::FaultBoard;
use crate::world::{EpisodeSpec, Outcome, World};
use crate::SimError;

/// Counters of what the devices saw.
#[derive(Debug, Default)]
pub struct Stats {
    /// RDT requests accepted.
    pub ati_requests: AtomicU64,
    /// RDT datagrams that were not a valid request.
    pub ati_malformed: AtomicU64,
    /// RDT records sent.
    pub ati_records: AtomicU64,
    /// dVRK commands dispatched.
    pub dvrk_commands: AtomicU64,
    /// dVRK datagrams that did not parse or had a bad payload.
    pub dvrk_malformed: AtomicU64,
    /// dVRK command names not configured (ignored like the real streamer).
    pub dvrk_unknown: AtomicU64,
    /// Camera frames rendered (per eye pair).
    pub camera_frames: AtomicU64,
    /// Malformed HTTP requests (all servers).
    pub http_malformed: Arc<AtomicU64>,
}

impl Stats {
    /// Snapshot as JSON-friendly numbers.
    pub fn snapshot(&self) -> serde_json::Value {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        serde_json::json!({
            "ati_requests": g(&self.ati_requests),
            "ati_malformed": g(&self.ati_malformed),
            "ati_records": g(&self.ati_records),
            "dvrk_commands": g(&self.dvrk_commands),
            "dvrk_malformed": g(&self.dvrk_malformed),
            "dvrk_unknown": g(&self.dvrk_unknown),
            "camera_frames": g(&self.camera_frames),
            "http_malformed": g(&self.http_malformed),
        })
    }
}

/// The episode slot: the world plus its wall-clock anchoring.
#[derive(Debug)]
pub struct Slot {
    /// The world.
    pub world: World,
    /// Wall-clock instant of tick 0.
    pub episode_start: Instant,
    /// Episode counter (increments at every start).
    pub episode_id: u64,
    /// Outcome frozen when the episode was stopped.
    pub final_outcome: Option<Outcome>,
}

/// State shared by all threads.
#[derive(Debug)]
pub struct Shared {
    /// The scenario the rig was started with.
    pub scenario: Scenario,
    /// World and episode.
    pub slot: Mutex<Slot>,
    /// Latest noise-free sensor wrench (published by the physics thread).
    pub wrench: Mutex<[f64; 6]>,
    /// Emulator start: origin of dVRK `Timestamp`, ATI power-up.
    pub start: Instant,
    /// Set to stop every thread.
    pub shutdown: Arc<AtomicBool>,
    /// Live fault settings.
    pub faults: FaultBoard,
    /// Counters.
    pub stats: Stats,
}

impl Shared {
    /// Locks the slot (a poisoned lock is recovered: the world has no invariants a
    /// panicking reader could break).
    pub fn slot(&self) -> MutexGuard<'_, Slot> {
        self.slot.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Starts a new episode now.
    pub fn start_episode(&self, spec: &EpisodeSpec) -> u64 {
        let mut s = self.slot();
        s.world = World::new(&self.scenario.world, spec, &self.scenario.judge);
        s.episode_start = Instant::now();
        s.episode_id += 1;
        s.final_outcome = None;
        *self.wrench.lock().unwrap_or_else(|e| e.into_inner()) = s.world.wrench();
        s.episode_id
    }

    /// Latest wrench.
    pub fn wrench(&self) -> [f64; 6] {
        *self.wrench.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Addresses the rig is serving on.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Ports {
    /// ATI RDT (UDP).
    pub ati_rdt: Option<SocketAddr>,
    /// ATI HTTP (`/netftapi2.xml`).
    pub ati_http: Option<SocketAddr>,
    /// ATI NETCANOEM board over cannelloni (UDP), when `ati.can_addr` is set.
    pub ati_can: Option<SocketAddr>,
    /// ATI F/T controller's pseudo-terminal (its slave path), when `ati.serial`.
    pub ati_serial: Option<String>,
    /// dVRK streamers.
    pub streamers: Vec<StreamerPort>,
    /// Camera HTTP (`/left`, `/right`).
    pub camera: Option<SocketAddr>,
    /// Control HTTP.
    pub control: Option<SocketAddr>,
}

impl Ports {
    /// The streamer with this name.
    pub fn streamer(&self, name: &str) -> Option<&StreamerPort> {
        self.streamers.iter().find(|s| s.name == name)
    }
}

/// One streamer's addresses.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct StreamerPort {
    /// Component name.
    pub name: String,
    /// Arm.
    pub arm: String,
    /// The streamer's own (source) address: send commands here.
    pub local: SocketAddr,
    /// Initial telemetry destination.
    pub dest: SocketAddr,
}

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

/// Sleeps until `deadline` (absolute), never accumulating drift.
pub fn sleep_until(deadline: Instant) {
    let now = Instant::now();
    if deadline > now {
        std::thread::sleep(deadline - now);
    }
}

/// Physics: steps the world so that its tick count follows wall-clock time since the
/// episode started. The world only ever advances by whole fixed ticks, so wall-clock
/// jitter changes *when* ticks are computed, never their size.
fn spawn_physics(shared: Arc<Shared>) -> JoinHandle<()> {
    std::thread::Builder::new()
        .name("physics".into())
        .spawn(move || {
            // Wake at 1 kHz and catch up to the world's own rate (1.5 kHz by default).
            let t0 = Instant::now();
            let mut k: u64 = 0;
            while !shared.shutdown.load(Ordering::Relaxed) {
                {
                    let mut s = shared.slot();
                    let rate = 1.0 / s.world.dt();
                    let target = (s.episode_start.elapsed().as_secs_f64() * rate) as u64;
                    let mut n = 0;
                    while s.world.tick() < target && n < 200 {
                        s.world.step();
                        n += 1;
                    }
                    if s.world.tick() < target {
                        // Far behind (process was suspended): re-anchor instead of racing.
                        let lag = (target - s.world.tick()) as f64 / rate;
                        s.episode_start += Duration::from_secs_f64(lag);
                    }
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
