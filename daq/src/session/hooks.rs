//! What a session asks of a simulated world at its episodes' boundaries. The session
//! knows a simulator only through this trait; the built-in one is
//! `crate::simulated::SimEpisodes` (the `sim` feature). A lab's rig has none: the
//! operator resets the tissue and labels the episode.

use schemas::sim_api::{EpisodeSpec, Outcome};

/// Episode hooks of a simulated world, called by the session controller's thread.
pub trait EpisodeHooks: Send {
    /// Resets the world for the episode about to start: tissue pose drawn from the
    /// spec's seed within its ranges, on its material. Called before the F/T tare, so the
    /// tool is off the tissue while the tare is taken.
    fn reset(&mut self, spec: &EpisodeSpec) -> Result<(), String>;
    /// The episode is recording: whatever drives the world's arms by itself (the
    /// scripted expert) starts now. A failure is reported, not fatal.
    fn started(&mut self, spec: &EpisodeSpec);
    /// Something started by [`EpisodeHooks::started`] still drives the arms (the
    /// unattended schedule lets the episode run on for it).
    fn busy(&self) -> bool;
    /// Waits until that has finished (before the next episode, and at quit).
    fn finish(&mut self);
    /// The world's verdict on the running episode, at its stop.
    fn judge(&mut self) -> Result<Outcome, String>;
}
