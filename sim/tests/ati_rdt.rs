//! ATI Net F/T conformance: RDT decoded byte by byte with plain sockets.

mod common;
use common::*;

use std::net::SocketAddr;
use std::time::Duration;

fn req(cmd: u16, count: u32) -> [u8; 8] {
    // Built by hand: u16 0x1234, u16 command, u32 count, all big-endian.
    let mut b = [0u8; 8];
    b[0] = 0x12;
    b[1] = 0x34;
    b[2] = (cmd >> 8) as u8;
    b[3] = cmd as u8;
    b[4..8].copy_from_slice(&count.to_be_bytes());
    b
}

struct Rec {
    rdt: u32,
    ft: u32,
    status: u32,
    counts: [i32; 6],
}

fn decode(b: &[u8]) -> Rec {
    assert_eq!(b.len(), 36);
    let mut counts = [0i32; 6];
    for (i, c) in counts.iter_mut().enumerate() {
        *c = be32(b, 12 + 4 * i) as i32;
    }
    Rec {
        rdt: be32(b, 0),
        ft: be32(b, 4),
        status: be32(b, 8),
        counts,
    }
}

fn ati_sim(quantize: bool) -> (sim::Sim, SocketAddr, SocketAddr, SocketAddr) {
    let mut s = bare();
    s.ati.enabled = true;
    s.ati.quantize = quantize;
    let sim = start(s);
    let p = sim.ports().clone();
    (
        sim,
        p.ati_rdt.unwrap(),
        p.ati_http.unwrap(),
        p.control.unwrap(),
    )
}

#[test]
fn realtime_limited_stream_records_decode() {
    let (_sim, rdt, _, _) = ati_sim(false);
    let c = udp(2000);
    c.send_to(&req(0x0002, 100), rdt).unwrap();
    let mut buf = [0u8; 2048];
    let mut recs = Vec::new();
    while recs.len() < 100 {
        let (n, from) = recv(&c, &mut buf).expect("record within 2 s");
        assert_eq!(from, rdt, "records come from the RDT port");
        assert_eq!(n, 36, "real-time mode: one 36-byte record per datagram");
        recs.push(decode(&buf[..n]));
    }
    for (i, r) in recs.iter().enumerate() {
        assert_eq!(r.rdt, i as u32 + 1, "rdt_sequence counts from 1");
        assert_eq!(r.status, 0);
        // Board weight on the sensor, ~ -1.47 N at 1e6 counts/N, plus noise.
        let fz = r.counts[2] as f64 / 1e6;
        assert!((fz + 1.4715).abs() < 0.2, "Fz {fz}");
    }
    // ft_sequence: internal 7 kHz counter, 7000/800 = 8.75 per record.
    let steps: Vec<u32> = recs
        .windows(2)
        .map(|w| w[1].ft.wrapping_sub(w[0].ft))
        .collect();
    assert!(steps.iter().all(|s| *s == 8 || *s == 9), "{steps:?}");
    let mean = steps.iter().sum::<u32>() as f64 / steps.len() as f64;
    assert!((mean - 8.75).abs() < 0.1, "mean step {mean}");
    // Exactly 100 records, then silence.
    c.set_read_timeout(Some(Duration::from_millis(300)))
        .unwrap();
    assert!(
        recv(&c, &mut buf).is_none(),
        "no record after the requested count"
    );
}

#[test]
fn buffered_mode_packs_records() {
    let (_sim, rdt, http, _) = ati_sim(false);
    // Buffer size 10 by default; set 8 through comm.cgi like a driver would.
    let (st, _) = get(http, "/comm.cgi?comrdtbsiz=8");
    assert_eq!(st, 302);
    let (_, xml) = get(http, "/netftapi2.xml");
    assert!(String::from_utf8_lossy(&xml).contains("<comrdtbsiz>8</comrdtbsiz>"));
    let c = udp(2000);
    c.send_to(&req(0x0003, 20), rdt).unwrap();
    let mut buf = [0u8; 2048];
    let mut sizes = Vec::new();
    let mut seqs = Vec::new();
    while seqs.len() < 20 {
        let (n, _) = recv(&c, &mut buf).expect("datagram");
        assert_eq!(n % 36, 0);
        sizes.push(n / 36);
        for k in 0..n / 36 {
            seqs.push(decode(&buf[36 * k..36 * k + 36]).rdt);
        }
    }
    assert_eq!(
        sizes,
        vec![8, 8, 4],
        "8 records per datagram, last one partial"
    );
    assert_eq!(seqs, (1..=20).collect::<Vec<u32>>());
}

#[test]
fn one_client_at_a_time_and_stop() {
    let (_sim, rdt, _, _) = ati_sim(false);
    let a = udp(1000);
    let b = udp(1000);
    let mut buf = [0u8; 2048];
    a.send_to(&req(0x0002, 0), rdt).unwrap();
    for _ in 0..5 {
        recv(&a, &mut buf).expect("A streams");
    }
    b.send_to(&req(0x0002, 0), rdt).unwrap();
    let (n, _) = recv(&b, &mut buf).expect("B takes over");
    assert_eq!(
        decode(&buf[..n]).rdt,
        1,
        "a new stream restarts rdt_sequence at 1"
    );
    // Whatever A had queued was sent before the switch; after that A gets nothing.
    a.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    drain(&a);
    let mut last = 1;
    for _ in 0..50 {
        let (n, _) = recv(&b, &mut buf).expect("B keeps streaming");
        let r = decode(&buf[..n]);
        assert_eq!(r.rdt, last + 1);
        last = r.rdt;
    }
    a.set_nonblocking(true).unwrap();
    assert!(a.recv_from(&mut buf).is_err(), "A lost the stream");
    // Stop.
    b.send_to(&req(0x0000, 0), rdt).unwrap();
    b.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    drain(&b);
    b.set_read_timeout(Some(Duration::from_millis(300)))
        .unwrap();
    assert!(recv(&b, &mut buf).is_none(), "stopped");
}

#[test]
fn bias_and_calibration_page() {
    let (_sim, rdt, http, _) = ati_sim(false);
    let (st, body) = get(http, "/netftapi2.xml");
    assert_eq!(st, 200);
    let xml = String::from_utf8(body).unwrap();
    for tag in [
        "<cfgcpf>1000000</cfgcpf>",
        "<cfgcpt>1000000</cfgcpt>",
        "<scfgfu>N</scfgfu>",
        "<scfgtu>Nm</scfgtu>",
        "<cfgfu>2</cfgfu>",
        "<cfgtu>3</cfgtu>",
        "<comrdtrate>800</comrdtrate>",
        "<comrdte>1</comrdte>",
        "<setcfgsel>0</setcfgsel>",
        "<cfgcalsel>0</cfgcalsel>",
    ] {
        assert!(xml.contains(tag), "missing {tag} in {xml}");
    }
    assert_eq!(sim::expert::xml_field(&xml, "cfgcpf"), Some(1e6));
    let c = udp(2000);
    c.send_to(&req(0x0042, 1), rdt).unwrap();
    c.send_to(&req(0x0002, 200), rdt).unwrap();
    let mut buf = [0u8; 64];
    let mut sum = 0.0;
    for _ in 0..200 {
        let (n, _) = recv(&c, &mut buf).expect("record");
        sum += decode(&buf[..n]).counts[2] as f64 / 1e6;
    }
    assert!((sum / 200.0).abs() < 0.02, "biased Fz mean {}", sum / 200.0);
    let (_, xml) = get(http, "/netftapi2.xml");
    let xml = String::from_utf8(xml).unwrap();
    assert!(
        !xml.contains("<setbias>0;0;0;0;0;0</setbias>"),
        "bias shows in setbias"
    );
}

#[test]
fn quantised_rate_steps_exactly() {
    let (_sim, rdt, http, _) = ati_sim(true);
    let (_, xml) = get(http, "/netftapi2.xml");
    assert!(String::from_utf8_lossy(&xml).contains("<comrdtrate>875</comrdtrate>"));
    let c = udp(2000);
    c.send_to(&req(0x0002, 30), rdt).unwrap();
    let mut buf = [0u8; 64];
    let mut prev = None;
    for _ in 0..30 {
        let (n, _) = recv(&c, &mut buf).expect("record");
        let r = decode(&buf[..n]);
        if let Some(p) = prev {
            assert_eq!(r.ft.wrapping_sub(p), 8, "7000/8 = 875 Hz: step 8");
        }
        prev = Some(r.ft);
    }
}

#[test]
fn malformed_requests_are_counted_and_ignored() {
    let (_sim, rdt, _, control) = ati_sim(false);
    let c = udp(300);
    c.send_to(&[0x12, 0x34, 0, 2], rdt).unwrap(); // short
    c.send_to(&req(0x0002, 0).map(|b| b ^ 0xff), rdt).unwrap(); // bad header
    c.send_to(&req(0x0077, 0), rdt).unwrap(); // unknown command
    let mut buf = [0u8; 64];
    assert!(recv(&c, &mut buf).is_none(), "nothing streams");
    // Still alive.
    c.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    c.send_to(&req(0x0002, 1), rdt).unwrap();
    let (n, _) = recv(&c, &mut buf).expect("alive");
    assert_eq!(n, 36);
    let (_, st) = get(control, "/stats");
    assert_eq!(json(&st)["ati_malformed"], 3);
}
