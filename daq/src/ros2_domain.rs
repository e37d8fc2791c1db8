//! One DDS participant per ROS domain for the whole rig: both arms and the F/T
//! publisher join the same one, as every node of an rclcpp process shares its context's
//! participant. Each participant runs its own event-loop and discovery threads and
//! announces itself and every endpoint to the domain, so one per driver cost daq a pair
//! of threads per arm for nothing.

use ros2_client::{Context, ContextOptions};
use std::collections::BTreeMap;

/// The participants the rig has joined, by domain id. The drivers keep clones (a
/// `Context` is shared), so a participant lives as long as its last driver.
#[derive(Default)]
pub struct Domains(BTreeMap<u16, Context>);

impl Domains {
    /// The participant of `domain_id`, joined on first use.
    pub fn join(&mut self, domain_id: u16) -> Result<Context, String> {
        if let Some(c) = self.0.get(&domain_id) {
            return Ok(c.clone());
        }
        let c = Context::with_options(ContextOptions::new().domain_id(domain_id))
            .map_err(|e| format!("cannot join DDS domain {domain_id}: {e:?}"))?;
        self.0.insert(domain_id, c.clone());
        Ok(c)
    }
}
