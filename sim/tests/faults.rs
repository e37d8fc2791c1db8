//! Fault injection, set from the scenario and from the control endpoint.

mod common;
use common::*;

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use sim::faults::FaultConfig;

fn start_req(count: u32) -> [u8; 8] {
    let mut b = [0x12, 0x34, 0x00, 0x02, 0, 0, 0, 0];
    b[4..8].copy_from_slice(&count.to_be_bytes());
    b
}

/// Collects (datagram length, first rdt_sequence) for `n` datagrams.
fn collect(c: &std::net::UdpSocket, n: usize) -> Vec<(usize, u32, u32)> {
    let mut b = [0u8; 2048];
    let mut out = Vec::new();
    while out.len() < n {
        let Some((len, _)) = recv(c, &mut b) else {
            break;
        };
        let seq = if len >= 36 { be32(&b, 0) } else { 0 };
        let ft = if len >= 36 { be32(&b, 4) } else { 0 };
        out.push((len, seq, ft));
    }
    out
}

#[test]
fn rdt_loss_duplication_reordering_garbage_from_scenario() {
    let mut s = bare();
    s.ati.enabled = true;
    let mut f = BTreeMap::new();
    f.insert(
        "ati".to_string(),
        FaultConfig {
            loss: 0.1,
            duplicate: 0.1,
            reorder: 0.1,
            garbage: 0.05,
            seed: 3,
            ..Default::default()
        },
    );
    s.faults = f;
    let sim = start(s);
    let c = udp(2000);
    c.send_to(&start_req(0), sim.ports().ati_rdt.unwrap())
        .unwrap();
    let got = collect(&c, 1500);
    assert_eq!(got.len(), 1500);
    let garbage = got.iter().filter(|g| g.0 % 36 != 0).count();
    let recs: Vec<u32> = got.iter().filter(|g| g.0 == 36).map(|g| g.1).collect();
    let mut dup = 0;
    let mut back = 0;
    let mut lost = 0u32;
    for w in recs.windows(2) {
        let d = w[1].wrapping_sub(w[0]) as i32;
        match d {
            0 => dup += 1,
            d if d < 0 => back += 1,
            d => lost += (d - 1) as u32,
        }
    }
    assert!(garbage > 20, "garbage {garbage}");
    assert!(dup > 50, "duplicates {dup}");
    assert!(back > 50, "reordered {back}");
    assert!(lost > 50, "lost {lost}");
}

#[test]
fn rdt_stall_from_control_endpoint() {
    let mut s = bare();
    s.ati.enabled = true;
    let sim = start(s);
    let control = sim.ports().control.unwrap();
    let c = udp(2000);
    c.send_to(&start_req(0), sim.ports().ati_rdt.unwrap())
        .unwrap();
    collect(&c, 50);
    let (st, _) = post(control, "/faults", r#"{"device":"ati","stall_ms":300}"#);
    assert_eq!(st, 200);
    // Find the gap: consecutive records whose arrival is >= 250 ms apart, with
    // rdt_sequence contiguous (frozen box) and ft_sequence jumping (time went on).
    let mut b = [0u8; 64];
    let mut prev: Option<(Instant, u32, u32)> = None;
    let deadline = Instant::now() + Duration::from_secs(5);
    let mut seen = false;
    while Instant::now() < deadline {
        let (n, _) = recv(&c, &mut b).expect("stream resumes after the stall");
        assert_eq!(n, 36);
        let now = Instant::now();
        let (seq, ft) = (be32(&b, 0), be32(&b, 4));
        if let Some((t, s0, f0)) = prev {
            if now - t >= Duration::from_millis(250) {
                assert_eq!(seq, s0 + 1);
                assert!(
                    ft.wrapping_sub(f0) >= 7 * 250,
                    "ft jump {}",
                    ft.wrapping_sub(f0)
                );
                seen = true;
                break;
            }
        }
        prev = Some((now, seq, ft));
    }
    assert!(seen, "no stall observed");
    let (_, f) = get(control, "/faults");
    assert_eq!(json(&f)["ati"]["stall_ms"], 300);
    let (st, _) = post(control, "/faults", r#"{"device":"nope"}"#);
    assert_eq!(st, 400);
    let (st, _) = post(control, "/faults", r#"{"device":"ati","bogus":1}"#);
    assert_eq!(st, 400);
}

#[test]
fn streamer_loss_from_control_endpoint() {
    let c = udp(2000);
    let mut s = bare();
    s.dvrk.enabled = true;
    s.dvrk.streamers = vec![sim::config::StreamerConfig {
        dest: c.local_addr().unwrap().to_string(),
        ..Default::default()
    }];
    let sim = start(s);
    let control = sim.ports().control.unwrap();
    let (st, _) = post(control, "/faults", r#"{"device":"psm1","loss":1.0}"#);
    assert_eq!(st, 200);
    c.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    drain(&c);
    let mut b = [0u8; 2048];
    c.set_read_timeout(Some(Duration::from_millis(300)))
        .unwrap();
    assert!(recv(&c, &mut b).is_none(), "all telemetry lost");
    post(control, "/faults", r#"{"device":"psm1","garbage":1.0}"#);
    c.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let mut junk = 0;
    for _ in 0..20 {
        let (n, _) = recv(&c, &mut b).expect("telemetry back");
        if serde_json::from_slice::<serde_json::Value>(&b[..n]).is_err() {
            junk += 1;
        }
    }
    assert!(junk >= 5, "garbage datagrams interleaved ({junk})");
}
