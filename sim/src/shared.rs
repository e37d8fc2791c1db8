//! State the rig's threads share: the episode slot (world + wall-clock anchoring), the
//! latest wrench, the fault board and the device counters. The rig builds it; every
//! device server reads it.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crate::config::Scenario;
use crate::faults::FaultBoard;
use crate::world::{EpisodeSpec, Outcome, World};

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

/// Most ticks one catch-up computes; further behind (the process was suspended) the
/// episode is re-anchored instead of racing through them.
const MAX_CATCH_UP_TICKS: u32 = 200;

impl Slot {
    /// Steps the world until its tick count follows wall-clock time since the episode
    /// started. The physics thread calls it every millisecond; a device thread calls it
    /// before it reads the world, so what it sends is the state of now even when the
    /// physics thread was not scheduled (a busy machine) — two reads a period apart
    /// never report the same tick.
    pub fn catch_up(&mut self) {
        let rate = 1.0 / self.world.dt();
        let target = (self.episode_start.elapsed().as_secs_f64() * rate) as u64;
        let mut n = 0;
        while self.world.tick() < target && n < MAX_CATCH_UP_TICKS {
            self.world.step();
            n += 1;
        }
        if self.world.tick() < target {
            let lag = (target - self.world.tick()) as f64 / rate;
            self.episode_start += Duration::from_secs_f64(lag);
        }
    }

    /// The current tick's time on the emulator's clock (s since `start`, the origin of
    /// the dVRK `Timestamp`).
    pub fn emulator_time(&self, start: Instant) -> f64 {
        self.episode_start
            .saturating_duration_since(start)
            .as_secs_f64()
            + self.world.time()
    }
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
