//! The session's episode hooks on the built-in simulator: its HTTP control endpoint
//! resets and judges the world (typed with `schemas::sim_api`), and the scripted expert
//! drives each episode through daq's command ring unless `--no-expert`.

use super::expert::{self, RingIo};
use crate::rig::Rig;
use crate::session::hooks::EpisodeHooks;
use schemas::sim_api::{EpisodeSpec, EpisodeStart, Outcome, OutcomeReply};
use std::net::SocketAddr;
use std::thread::JoinHandle;
use std::time::Duration;

/// How long one control request may take.
const CONTROL_TIMEOUT: Duration = Duration::from_secs(2);

/// The simulator's episodes, and the expert driving them.
pub struct SimEpisodes {
    control: SocketAddr,
    /// The expert's rig while it is not running an episode.
    idle: Option<RingIo>,
    running: Option<JoinHandle<(RingIo, Result<String, String>)>>,
    /// The expert's ranges.
    expert: sim::expert::ExpertConfig,
}

impl SimEpisodes {
    /// Hooks on the simulator serving `rig`; with `expert`, the scripted expert drives
    /// every episode through the rig's rings with that configuration.
    pub fn new(
        rig: &Rig,
        expert: Option<sim::expert::ExpertConfig>,
    ) -> Result<SimEpisodes, String> {
        let control = rig
            .sim_control()
            .ok_or("the rig is not simulated: no simulator control endpoint")?;
        let idle = match expert {
            Some(_) => Some(expert::ring_io(rig, control)?),
            None => None,
        };
        Ok(SimEpisodes {
            control,
            idle,
            running: None,
            expert: expert.unwrap_or_default(),
        })
    }

    fn request(&self, method: &str, path: &str, body: &[u8]) -> Result<Vec<u8>, String> {
        match sim::http::request(self.control, method, path, body, CONTROL_TIMEOUT) {
            Ok((200, b)) => Ok(b),
            Ok((st, b)) => Err(format!(
                "the simulator answered {method} {path} with {st} {}",
                String::from_utf8_lossy(&b)
            )),
            Err(e) => Err(format!("the simulator did not answer: {e}")),
        }
    }
}

impl EpisodeHooks for SimEpisodes {
    fn reset(&mut self, spec: &EpisodeSpec) -> Result<(), String> {
        let body = EpisodeStart {
            seed: Some(spec.seed),
            material: Some(spec.material),
            ranges: Some(spec.ranges.clone()),
        };
        let body = serde_json::to_vec(&body).map_err(|e| e.to_string())?;
        self.request("POST", "/episode/start", &body).map(drop)
    }

    fn started(&mut self, spec: &EpisodeSpec) {
        let Some(mut io) = self.idle.take() else {
            return;
        };
        let seed = spec.seed;
        let cfg = self.expert.clone();
        io.reset_clock();
        let thread = std::thread::Builder::new()
            .name("expert".into())
            .spawn(move || {
                let r = sim::expert::run_expert(&mut io, seed, &cfg)
                    .map_err(|e| e.to_string())
                    .map(|r| serde_json::to_string(&r).unwrap_or_default());
                (io, r)
            });
        match thread {
            Ok(t) => self.running = Some(t),
            // The RingIo went with the closure: no expert for the rest of the session.
            Err(e) => tracing::warn!("the scripted expert did not start: {e}"),
        }
    }

    fn busy(&self) -> bool {
        self.running.as_ref().is_some_and(|t| !t.is_finished())
    }

    fn finish(&mut self) {
        let Some(t) = self.running.take() else {
            return;
        };
        match t.join() {
            Ok((io, r)) => {
                self.idle = Some(io);
                match r {
                    Ok(r) => tracing::info!("expert: {r}"),
                    Err(r) => tracing::warn!("expert: {r}"),
                }
            }
            Err(_) => tracing::warn!("the expert thread panicked"),
        }
    }

    fn judge(&mut self) -> Result<Outcome, String> {
        let body = self.request("GET", "/outcome", b"")?;
        serde_json::from_slice::<OutcomeReply>(&body)
            .map(|r| r.outcome)
            .map_err(|e| format!("the simulator's /outcome is not an outcome: {e}"))
    }
}
