//! The live status of a session, shared by the parts that update it (the recorder,
//! ten times a second; the session controller, at every episode change) and the views
//! that show it (the terminal monitor, the status line, the control socket's `status`),
//! and the channel on which those views send commands back to the session.
//!
//! It lives apart from every one of them so that none imports another to reach it.

use schemas::control::{Command, Reply, SessionState};
use std::collections::VecDeque;
use std::sync::mpsc::Sender;

/// A command for the session, and where its reply goes (`None`: show it as a message).
pub type CommandTx = Sender<(Command, Option<Sender<Reply>>)>;

/// One stream as the monitor shows it.
#[derive(Clone, Debug, Default)]
pub struct StreamLive {
    pub name: String,
    pub expected_hz: f64,
    pub rate_hz: f64,
    /// Samples the recorder lost (it fell behind the ring).
    pub recorder_lost: u64,
    /// Samples the device's sequence numbers say were lost on the wire.
    pub device_lost: u64,
    /// Datagrams rejected by the driver (malformed, foreign, duplicate...).
    pub rejected: u64,
    pub latest: String,
    /// Arrival jitter over the last second: p50, p99, max, µs.
    pub jitter_us: [f64; 3],
}

/// Everything the monitor shows.
#[derive(Clone, Debug, Default)]
pub struct Live {
    pub session: String,
    pub session_dir: String,
    pub streams: Vec<StreamLive>,
    /// |F| history, N (10 Hz, last 120).
    pub force: VecDeque<f64>,
    pub disk_free: Option<u64>,
    pub bytes_written: u64,
    pub state: SessionState,
    pub episode: Option<u32>,
    pub episode_since_s: f64,
    pub episodes_done: u32,
    pub last_label: String,
    pub message: String,
    pub cameras: Vec<(String, f64)>,
    pub command_ring: String,
    pub unattended: bool,
}

impl Live {
    pub fn push_force(&mut self, f: f64) {
        if self.force.len() >= 120 {
            self.force.pop_front();
        }
        self.force.push_back(f);
    }

    /// The one-line status printed without a terminal.
    pub fn status_line(&self) -> String {
        let mut s = match self.episode {
            Some(e) if self.state == SessionState::Recording => {
                format!("ep {e} REC {:5.1}s", self.episode_since_s)
            }
            _ => format!("{} ({} done)", self.state.as_str(), self.episodes_done),
        };
        for st in &self.streams {
            // Commands have no expected rate: they come as fast as the runner sends.
            let expected = if st.expected_hz > 0.0 {
                format!("/{:.0}", st.expected_hz)
            } else {
                String::new()
            };
            s.push_str(&format!(
                " | {} {:.1}{expected} Hz lost {}+{}",
                st.name, st.rate_hz, st.recorder_lost, st.device_lost
            ));
        }
        s.push_str(&format!(
            " | {:.1} MB written | disk {} free",
            self.bytes_written as f64 / 1e6,
            self.disk_free.map_or("?".into(), human_bytes)
        ));
        s
    }
}

/// Bytes as `1.2 GB` / `340 MB`.
pub fn human_bytes(b: u64) -> String {
    let b = b as f64;
    if b >= 1e9 {
        format!("{:.1} GB", b / 1e9)
    } else {
        format!("{:.0} MB", b / 1e6)
    }
}
