//! The F/T daq owns, published to ROS 2 as `geometry_msgs/msg/WrenchStamped`
//! (`[ati] ros2_topic`, netft_rdt_driver's `/netft_data` convention), so a lab's other
//! nodes see the sensor without a second driver on it.
//!
//! A reader of the wrench ring on its own thread: the driver never waits for DDS, and a
//! slow or absent subscriber costs only this thread. Each sample goes out once, in ring
//! order, its header stamped with its arrival time on the wall clock (ROS time) and the
//! rig's `frame_id`; force in N, torque in N·m, as recorded.

use crate::ring::{RingHandle, Start};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, ContextOptions, MessageTypeName, Name, NodeName, NodeOptions, QosProfile,
};
use schemas::clock::{mono_now_ns, wall_now_ns};
use schemas::msgs::builtin_interfaces::Time;
use schemas::msgs::geometry_msgs::{Wrench, WrenchStamped};
use schemas::msgs::std_msgs::Header;
use schemas::WrenchSample;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// A running publisher; dropping it stops and joins its thread.
pub struct WrenchPublisher {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    /// Samples published.
    pub published: Arc<AtomicU64>,
    /// Samples the ring overwrote before this thread read them (not published).
    pub lost: Arc<AtomicU64>,
}

/// `/netft_data` → (namespace, base name).
fn split(topic: &str) -> (String, &str) {
    let t = topic.trim_end_matches('/');
    match t.rsplit_once('/') {
        Some(("", base)) => ("/".to_owned(), base),
        Some((ns, base)) if ns.starts_with('/') => (ns.to_owned(), base),
        Some((ns, base)) => (format!("/{ns}"), base),
        None => ("/".to_owned(), t),
    }
}

/// Checks a topic name as the rig file gives it (`/netft_data`, `ft/wrench`).
pub fn check_topic(topic: &str) -> Result<(), String> {
    let (ns, base) = split(topic);
    Name::new(&ns, base)
        .map(drop)
        .map_err(|e| format!("{topic:?} is not a ROS topic name ({e:?})"))
}

impl WrenchPublisher {
    /// Joins `domain_id` and publishes every sample of `wrench` on `topic`.
    pub fn start(
        topic: &str,
        domain_id: u16,
        frame_id: &str,
        wrench: &RingHandle<WrenchSample>,
    ) -> Result<WrenchPublisher, String> {
        let (ns, base) = split(topic);
        let name = Name::new(&ns, base).map_err(|e| format!("{topic:?}: {e:?}"))?;
        let ctx = Context::with_options(ContextOptions::new().domain_id(domain_id))
            .map_err(|e| format!("cannot join DDS domain {domain_id}: {e:?}"))?;
        let mut node = ctx
            .new_node(
                NodeName::new("/", "forceact_daq_ft").map_err(|e| format!("{e:?}"))?,
                NodeOptions::new().enable_rosout(false),
            )
            .map_err(|e| format!("cannot create the ROS node: {e:?}"))?;
        // Reliable, as netft_rdt_driver's publisher; the window keeps the last 1000
        // samples (over a second at 800 Hz; netft's 100 lost samples to a listener
        // whose process stalled 125 ms on a loaded machine). A full window drops rather
        // than stall (the sample stays in the recording either way).
        let qos = QosProfile::publisher_default()
            .reliability_reliable(WhenFull::Fail)
            .durability(Durability::Volatile)
            .history(History::KeepLast { depth: 1000 });
        let t = node
            .create_topic(
                &name,
                MessageTypeName::new("geometry_msgs", "WrenchStamped"),
                &qos,
            )
            .map_err(|e| format!("topic {topic}: {e:?}"))?;
        let publisher = node
            .create_publisher::<WrenchStamped>(&t, None)
            .map_err(|e| format!("publishing {topic}: {e:?}"))?;
        let mut reader = wrench.reader(Start::Next);
        let stop = Arc::new(AtomicBool::new(false));
        let published = Arc::new(AtomicU64::new(0));
        let lost = Arc::new(AtomicU64::new(0));
        let (s, p, l) = (stop.clone(), published.clone(), lost.clone());
        let frame_id = frame_id.to_owned();
        let thread = std::thread::Builder::new()
            .name("ros2-wrench".into())
            .spawn(move || {
                let _keep = (node, ctx);
                // Arrival stamps are CLOCK_MONOTONIC; ROS time is the wall clock.
                let offset = wall_now_ns() as i128 - mono_now_ns() as i128;
                while !s.load(Ordering::Relaxed) {
                    while let Some(r) = reader.try_next() {
                        l.fetch_add(r.lost_before, Ordering::Relaxed);
                        let w = r.sample;
                        let ns = (w.t_mono_ns as i128 + offset).max(0) as u64;
                        let msg = WrenchStamped {
                            header: Header {
                                stamp: Time::from_ns(ns),
                                frame_id: frame_id.clone(),
                            },
                            wrench: Wrench {
                                force: w.force.into(),
                                torque: w.torque.into(),
                            },
                        };
                        if publisher.publish(msg).is_ok() {
                            p.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    std::thread::sleep(Duration::from_micros(500));
                }
            })
            .map_err(|e| format!("cannot start the publisher thread: {e}"))?;
        Ok(WrenchPublisher {
            stop,
            thread: Some(thread),
            published,
            lost,
        })
    }
}

impl Drop for WrenchPublisher {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topic_names_split_into_namespace_and_base() {
        assert_eq!(split("/netft_data"), ("/".to_owned(), "netft_data"));
        assert_eq!(split("netft_data"), ("/".to_owned(), "netft_data"));
        assert_eq!(split("/lab/ft/wrench"), ("/lab/ft".to_owned(), "wrench"));
        assert_eq!(split("ft/wrench"), ("/ft".to_owned(), "wrench"));
        assert!(check_topic("/netft_data").is_ok());
        assert!(check_topic("/net ft").is_err());
    }
}
