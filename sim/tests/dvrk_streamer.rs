//! sawSocketStreamer conformance with plain UDP sockets.

mod common;
use common::*;

use std::net::{SocketAddr, UdpSocket};
use std::time::Duration;

use serde_json::Value;
use sim::config::StreamerConfig;

/// Starts a sim whose PSM1 streamer sends to `client`.
fn streamer_sim(client: &UdpSocket) -> (sim::Sim, SocketAddr, SocketAddr) {
    let mut s = bare();
    s.dvrk.enabled = true;
    s.dvrk.streamers = vec![StreamerConfig {
        name: "streamerPSM1".into(),
        arm: "PSM1".into(),
        fault_key: "psm1".into(),
        dest: client.local_addr().unwrap().to_string(),
        bind: "127.0.0.1:0".into(),
    }];
    let sim = start(s);
    let local = sim.ports().streamer("streamerPSM1").unwrap().local;
    let control = sim.ports().control.unwrap();
    (sim, local, control)
}

/// Reads datagrams until one with top-level key `key` arrives.
fn wait_for(s: &UdpSocket, key: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let mut b = [0u8; 4096];
    for _ in 0..2000 {
        let (n, _) = recv(s, &mut b).expect("telemetry");
        let v: Value = serde_json::from_slice(&b[..n]).unwrap();
        if let Some(p) = v.get(key) {
            if pred(p) {
                return p.clone();
            }
        }
    }
    panic!("no {key} matching");
}

#[test]
fn telemetry_layout_and_order() {
    let c = udp(2000);
    let (_sim, local, _) = streamer_sim(&c);
    let mut b = [0u8; 4096];
    let mut keys = Vec::new();
    let mut stamps = Vec::new();
    for _ in 0..25 {
        let (n, from) = recv(&c, &mut b).expect("telemetry within 2 s");
        assert_eq!(from, local, "sent from the streamer's own socket");
        let raw = &b[..n];
        assert_eq!(*raw.last().unwrap(), b'\n', "newline-terminated");
        assert!(!raw.contains(&b' '), "compact JSON");
        let text = std::str::from_utf8(raw).unwrap();
        let v: Value = serde_json::from_str(text.trim_end()).unwrap();
        let obj = v.as_object().unwrap();
        assert_eq!(obj.len(), 1, "one read command per datagram");
        let (k, p) = obj.iter().next().unwrap();
        keys.push(k.clone());
        // Payload members in alphabetical order on the wire.
        let inner = &text[k.len() + 4..];
        let mut last = 0;
        for m in p.as_object().unwrap().keys() {
            let at = inner.find(&format!("\"{m}\":")).unwrap();
            assert!(at >= last, "{m} out of order in {text}");
            last = at;
        }
        match k.as_str() {
            "measured_js" | "setpoint_js" => {
                let names: Vec<&str> = p["Name"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|n| n.as_str().unwrap())
                    .collect();
                assert_eq!(
                    names,
                    [
                        "yaw",
                        "pitch",
                        "insertion",
                        "roll",
                        "wrist_pitch",
                        "wrist_yaw"
                    ]
                );
                assert_eq!(p["Position"].as_array().unwrap().len(), 6);
                assert_eq!(p["Valid"], true);
                assert_eq!(p["AutomaticTimestamp"], false);
                if k == "measured_js" {
                    stamps.push(p["Timestamp"].as_f64().unwrap());
                    assert_eq!(p["Velocity"].as_array().unwrap().len(), 6);
                    assert_eq!(p["Effort"].as_array().unwrap().len(), 6);
                }
            }
            "jaw/measured_js" | "jaw/setpoint_js" => {
                assert_eq!(p["Name"], serde_json::json!(["jaw"]));
                assert_eq!(p["Position"].as_array().unwrap().len(), 1);
                if k == "jaw/setpoint_js" {
                    assert!(p["Velocity"].is_null());
                }
            }
            "operating_state" => {
                assert_eq!(p["State"], "ENABLED");
                assert_eq!(p["IsHomed"], true);
                assert_eq!(p["IsBusy"], false);
            }
            other => panic!("unexpected {other}"),
        }
    }
    // Alphabetical order of read commands, repeating each period.
    let order = [
        "jaw/measured_js",
        "jaw/setpoint_js",
        "measured_js",
        "operating_state",
        "setpoint_js",
    ];
    let start = keys.iter().position(|k| k == order[0]).unwrap();
    for (i, k) in keys[start..].iter().enumerate() {
        assert_eq!(k, order[i % 5]);
    }
    // Timestamps: seconds since the emulator started, about 10 ms apart.
    assert!(stamps.windows(2).all(|w| w[1] > w[0]));
    assert!(stamps[0] >= 0.0 && stamps[0] < 30.0);
    let dt = (stamps[stamps.len() - 1] - stamps[0]) / (stamps.len() - 1) as f64;
    assert!(dt > 0.005 && dt < 0.05, "period {dt}");
}

#[test]
fn destination_follows_last_sender() {
    let a = udp(1000);
    let (_sim, local, control) = streamer_sim(&a);
    let mut b = [0u8; 4096];
    recv(&a, &mut b).expect("A gets telemetry first");
    let other = udp(1000);
    // Any datagram, even an unknown command, moves the stream to its sender.
    other.send_to(br#"{"not_a_command":""}"#, local).unwrap();
    let (_, from) = recv(&other, &mut b).expect("telemetry moved to the new sender");
    assert_eq!(from, local);
    a.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    drain(&a);
    for _ in 0..20 {
        recv(&other, &mut b).expect("still streaming to the new sender");
    }
    a.set_nonblocking(true).unwrap();
    assert!(
        a.recv_from(&mut b).is_err(),
        "the old destination gets nothing"
    );
    let (_, st) = get(control, "/stats");
    assert!(json(&st)["dvrk_unknown"].as_u64().unwrap() >= 1);
}

#[test]
fn servo_move_hold_and_fault() {
    let c = udp(2000);
    let (_sim, local, control) = streamer_sim(&c);
    let send = |s: &str| {
        c.send_to(s.as_bytes(), local).unwrap();
    };
    // servo_jp + jaw/servo_jp in one datagram.
    send(r#"{"jaw/servo_jp":{"Goal":[0.5]},"servo_jp":{"Goal":[0.02,-0.01,0.121,0.0,0.0,0.0]}}"#);
    let sp = wait_for(&c, "setpoint_js", |p| {
        p["Position"][0].as_f64() == Some(0.02)
    });
    assert_eq!(sp["Position"][2].as_f64(), Some(0.121));
    wait_for(&c, "measured_js", |p| {
        (p["Position"][0].as_f64().unwrap() - 0.02).abs() < 1e-4
    });
    wait_for(&c, "jaw/measured_js", |p| {
        (p["Position"][0].as_f64().unwrap() - 0.5).abs() < 1e-3
    });
    // Goals beyond the Classic limits are clipped (insertion 0..0.24 m).
    send(r#"{"move_jp":{"Goal":[0.0,0.0,0.3,0.0,0.0,0.0]}}"#);
    wait_for(&c, "operating_state", |p| p["IsBusy"] == true);
    send(r#"{"hold":""}"#);
    wait_for(&c, "operating_state", |p| p["IsBusy"] == false);
    send(r#"{"move_jp":{"Goal":[0.0,0.0,0.3,0.0,0.0,0.0]}}"#);
    let sp = wait_for(&c, "setpoint_js", |p| {
        p["Position"][2].as_f64() == Some(0.24)
    });
    assert_eq!(sp["Position"][2].as_f64(), Some(0.24));
    wait_for(&c, "operating_state", |p| p["IsBusy"] == false);
    // Malformed payloads and garbage are ignored.
    send("this is not json");
    send(r#"{"servo_jp":{"Goal":[1,2,3]}}"#);
    let big = format!(
        r#"{{"servo_jp":{{"Goal":[0.3,0,0.2,0,0,0]}},"pad":"{}"}}"#,
        "x".repeat(1500)
    );
    send(&big); // over the streamer's 1024-byte buffer: truncated, unparsable
    wait_for(&c, "operating_state", |p| p["State"] == "ENABLED");
    let (_, st) = get(control, "/stats");
    assert!(json(&st)["dvrk_malformed"].as_u64().unwrap() >= 3);
    // A jump beyond the PID tracking tolerance (0.5 rad on yaw) faults the arm.
    send(r#"{"servo_jp":{"Goal":[0.8,0.0,0.24,0.0,0.0,0.0]}}"#);
    let os = wait_for(&c, "operating_state", |p| p["State"] == "FAULT");
    assert_eq!(os["SubState"], "FAULT");
    let (_, gt) = get(control, "/state");
    assert_eq!(json(&gt)["arms"][0]["state"], "FAULT");
    // A new episode brings it back.
    let (st, _) = post(control, "/episode/start", r#"{"seed":3}"#);
    assert_eq!(st, 200);
    wait_for(&c, "operating_state", |p| p["State"] == "ENABLED");
}
