//! Seeded fault injection per device: loss, duplication, reordering, stalls, garbage
//! datagrams, and a device that stops sending.

use std::collections::BTreeMap;
use std::net::{SocketAddr, UdpSocket};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Device names faults can be attached to.
pub const DEVICES: [&str; 6] = [
    "ati",
    "psm1",
    "psm2",
    "psm1_teleop",
    "psm2_teleop",
    "camera",
];

/// Faults of one device. All probabilities are per outgoing datagram (or frame).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FaultConfig {
    /// Probability that a datagram is dropped.
    pub loss: f64,
    /// Probability that a datagram is sent twice.
    pub duplicate: f64,
    /// Probability that a datagram is held back and sent after the next one.
    pub reorder: f64,
    /// Probability that a garbage datagram (random bytes) is sent before a datagram.
    pub garbage: f64,
    /// Length of a stall (nothing sent, nothing processed), ms. 0 = none.
    pub stall_ms: u64,
    /// When the first stall begins, seconds after the config is applied.
    pub stall_at_s: f64,
    /// Repeat the stall with this period, s (0 = once).
    pub stall_every_s: f64,
    /// The device stops sending altogether (e.g. a camera that stops).
    pub stopped: bool,
    /// Seed of this device's fault RNG.
    pub seed: u64,
}

impl FaultConfig {
    /// True if nothing is injected.
    pub fn is_clean(&self) -> bool {
        *self
            == FaultConfig {
                seed: self.seed,
                ..FaultConfig::default()
            }
    }
}

/// The faults drawn for one MJPEG part ([`Injector::part_faults`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PartFaults {
    pub garbage: bool,
    pub duplicate: bool,
    pub reorder: bool,
}

/// Shared, live-updatable fault settings of all devices.
#[derive(Debug, Default)]
pub struct FaultBoard {
    inner: Mutex<BTreeMap<String, (u64, FaultConfig)>>,
}

impl FaultBoard {
    /// Sets the faults of a device; returns false for an unknown device name.
    pub fn set(&self, device: &str, cfg: FaultConfig) -> bool {
        if !DEVICES.contains(&device) {
            return false;
        }
        let mut m = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        let e = m
            .entry(device.to_string())
            .or_insert((0, FaultConfig::default()));
        e.0 += 1;
        e.1 = cfg;
        true
    }

    /// Current settings of every device that has any.
    pub fn all(&self) -> BTreeMap<String, FaultConfig> {
        let m = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        m.iter().map(|(k, v)| (k.clone(), v.1.clone())).collect()
    }

    fn get(&self, device: &str) -> (u64, FaultConfig) {
        let m = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        m.get(device)
            .cloned()
            .unwrap_or((0, FaultConfig::default()))
    }
}

/// The per-device injector, owned by the device's thread.
#[derive(Debug)]
pub struct Injector {
    device: &'static str,
    generation: u64,
    cfg: FaultConfig,
    rng: ChaCha8Rng,
    held: Option<(Vec<u8>, SocketAddr)>,
    next_stall: Option<Instant>,
    stall_until: Option<Instant>,
    garbage: Vec<u8>,
    /// Datagrams dropped so far.
    pub dropped: u64,
}

impl Injector {
    /// A clean injector for `device` (one of [`DEVICES`]).
    pub fn new(device: &'static str) -> Injector {
        Injector {
            device,
            generation: 0,
            cfg: FaultConfig::default(),
            rng: ChaCha8Rng::seed_from_u64(0),
            held: None,
            next_stall: None,
            stall_until: None,
            garbage: Vec::with_capacity(64),
            dropped: 0,
        }
    }

    /// Picks up new settings from the board; call once per device loop iteration.
    pub fn refresh(&mut self, board: &FaultBoard, now: Instant) {
        let (gen, cfg) = board.get(self.device);
        if gen != self.generation {
            self.generation = gen;
            self.rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ fnv(self.device));
            self.next_stall = if cfg.stall_ms > 0 {
                now.checked_add(secs(cfg.stall_at_s))
            } else {
                None
            };
            self.stall_until = None;
            self.cfg = cfg;
        }
    }

    /// True while the device must stay silent (stopped or inside a stall).
    pub fn silent(&mut self, now: Instant) -> bool {
        if self.cfg.stopped {
            return true;
        }
        if let Some(until) = self.stall_until {
            if now < until {
                return true;
            }
            self.stall_until = None;
        }
        if let Some(at) = self.next_stall {
            if now >= at {
                let until = at.checked_add(Duration::from_millis(self.cfg.stall_ms.min(1 << 40)));
                self.stall_until = until;
                self.next_stall = if self.cfg.stall_every_s > 0.0 {
                    at.checked_add(secs(self.cfg.stall_every_s))
                } else {
                    None
                };
                return until.is_none_or(|u| now < u);
            }
        }
        false
    }

    /// What happens to the next part of an MJPEG stream (camera): a garbage part before
    /// it, the part sent twice, or held back and sent after the next one. Loss and
    /// stalls act where frames are made, for both eyes at once.
    pub fn part_faults(&mut self) -> PartFaults {
        let p = |rng: &mut ChaCha8Rng, v: f64| v > 0.0 && rng.random_bool(v.clamp(0.0, 1.0));
        PartFaults {
            garbage: p(&mut self.rng, self.cfg.garbage),
            duplicate: p(&mut self.rng, self.cfg.duplicate),
            reorder: p(&mut self.rng, self.cfg.reorder),
        }
    }

    /// Random bytes of 1-4 KiB, for a garbage part.
    pub fn garbage_bytes(&mut self) -> Vec<u8> {
        let n = self.rng.random_range(1024..4096usize);
        (0..n).map(|_| self.rng.random()).collect()
    }

    /// Whether a frame (camera) should be dropped.
    pub fn drop_frame(&mut self) -> bool {
        self.cfg.loss > 0.0 && self.rng.random_bool(self.cfg.loss.clamp(0.0, 1.0))
    }

    /// Sends `buf` to `dest` through the configured faults. Errors are ignored like the
    /// real devices do (UDP, nobody may be listening).
    pub fn send_to(&mut self, sock: &UdpSocket, buf: &[u8], dest: SocketAddr) {
        if self.cfg.is_clean() {
            let _ = sock.send_to(buf, dest);
            return;
        }
        let p = |rng: &mut ChaCha8Rng, v: f64| v > 0.0 && rng.random_bool(v.clamp(0.0, 1.0));
        if p(&mut self.rng, self.cfg.garbage) {
            let n = self.rng.random_range(1..64usize);
            self.garbage.clear();
            for _ in 0..n {
                self.garbage.push(self.rng.random());
            }
            let _ = sock.send_to(&self.garbage, dest);
        }
        if p(&mut self.rng, self.cfg.loss) {
            self.dropped += 1;
            return;
        }
        if self.held.is_none() && p(&mut self.rng, self.cfg.reorder) {
            self.held = Some((buf.to_vec(), dest));
            return;
        }
        let _ = sock.send_to(buf, dest);
        if p(&mut self.rng, self.cfg.duplicate) {
            let _ = sock.send_to(buf, dest);
        }
        if let Some((b, d)) = self.held.take() {
            let _ = sock.send_to(&b, d);
        }
    }
}

/// Seconds from an untrusted number: NaN and negatives → 0, capped at ~11 days.
fn secs(v: f64) -> Duration {
    if v > 0.0 {
        Duration::from_secs_f64(v.min(1e6))
    } else {
        Duration::ZERO
    }
}

fn fnv(s: &str) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}
