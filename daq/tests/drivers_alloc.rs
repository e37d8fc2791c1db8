//! The drivers' hot paths (datagram → parse → push, command → format) must not
//! allocate: a counting global allocator watches them.

use daq::drivers::ati::rdt::{AtiStats, Calibration, RdtDecoder, RECORD_LEN};
use daq::drivers::dvrk::{format_command, PsmDecoder, PsmRings, PsmStats, MAX_COMMAND};
use daq::ring::{Producer, Start};
use schemas::{Arm, CommandKind, CommandSample, WrenchSample};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

struct Counting;

static ALLOCS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    // Only allocations of the thread under test count: the test harness's own thread
    // allocates now and then while the test runs.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

fn count() {
    if COUNTING.with(Cell::get) {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

// Exactly what the simulator (and the real streamer, §1.4) sends: compact, sorted keys,
// trailing newline.
const TELEMETRY: [&str; 5] = [
    "{\"jaw/measured_js\":{\"AutomaticTimestamp\":false,\"Effort\":[0.021],\"Name\":[\"jaw\"],\"Position\":[0.52],\"Timestamp\":1834.5531427,\"Valid\":true,\"Velocity\":[0.0]}}\n",
    "{\"jaw/setpoint_js\":{\"AutomaticTimestamp\":false,\"Effort\":[0.0],\"Name\":[\"jaw\"],\"Position\":[0.5],\"Timestamp\":1834.5531427,\"Valid\":true,\"Velocity\":null}}\n",
    "{\"measured_js\":{\"AutomaticTimestamp\":false,\"Effort\":[0.012,-0.34,1.9,0.002,0.004,-0.001],\"Name\":[\"yaw\",\"pitch\",\"insertion\",\"roll\",\"wrist_pitch\",\"wrist_yaw\"],\"Position\":[0.1021,-0.2113,0.1204,0.0132,0.0457,-0.0519],\"Timestamp\":1834.5531427,\"Valid\":true,\"Velocity\":[0.0004,-0.0011,0.0000,0.0021,0.0,-0.0006]}}\n",
    "{\"operating_state\":{\"AutomaticTimestamp\":true,\"IsBusy\":false,\"IsHomed\":true,\"State\":\"ENABLED\",\"SubState\":\"TOOL_ENGAGED\",\"Timestamp\":1834.5531427,\"Valid\":true}}\n",
    "{\"setpoint_js\":{\"AutomaticTimestamp\":false,\"Effort\":null,\"Name\":[\"yaw\",\"pitch\",\"insertion\",\"roll\",\"wrist_pitch\",\"wrist_yaw\"],\"Position\":[0.1,-0.2,0.12,0.01,0.04,-0.05],\"Timestamp\":1834.5531427,\"Valid\":true,\"Velocity\":[0.0,0.0,0.0,0.0,0.0,0.0]}}\n",
];

// The next period's measured_js (the Timestamp advanced), alternated with TELEMETRY's.
const MEASURED_NEXT: &str = "{\"measured_js\":{\"AutomaticTimestamp\":false,\"Effort\":[0.012,-0.34,1.9,0.002,0.004,-0.001],\"Name\":[\"yaw\",\"pitch\",\"insertion\",\"roll\",\"wrist_pitch\",\"wrist_yaw\"],\"Position\":[0.1021,-0.2113,0.1204,0.0132,0.0457,-0.0519],\"Timestamp\":1834.5631427,\"Valid\":true,\"Velocity\":[0.0004,-0.0011,0.0000,0.0021,0.0,-0.0006]}}\n";

// Rejected without allocating: garbage, unknown keys, wrong shapes.
const JUNK: [&[u8]; 5] = [
    b"\x01\x02garbage\xff",
    b"{\"measured_cp\":{\"Position\":{\"Rotation\":[[1,0,0],[0,1,0],[0,0,1]]}}}\n",
    b"{\"hold\":\"\"}",
    b"{\"measured_js\":{\"Position\":[1,2,3,4,5,6,7],\"Timestamp\":1.0,\"Valid\":true}}",
    b"",
];

fn rdt_record(seq: u32, out: &mut [u8]) {
    out[0..4].copy_from_slice(&seq.to_be_bytes());
    out[4..8].copy_from_slice(&(seq * 8).to_be_bytes());
    out[8..12].fill(0);
    for i in 0..6 {
        out[12 + 4 * i..16 + 4 * i].copy_from_slice(&((seq as i32) * (i as i32 + 1)).to_be_bytes());
    }
}

// One test function, so no other test thread allocates while we count.
#[test]
fn hot_paths_do_not_allocate() {
    // --- dVRK telemetry ---
    let pstats = Arc::new(PsmStats::default());
    let mut dec = PsmDecoder::new(pstats.clone(), Duration::from_secs(10));
    let mut rings = PsmRings {
        measured: Producer::heap(1024).unwrap(),
        setpoint: Producer::heap(1024).unwrap(),
        state: Producer::heap(1024).unwrap(),
    };
    let mut reader = rings.measured.handle().reader(Start::Next);
    // --- ATI ---
    let astats = Arc::new(AtiStats::default());
    let mut rdt = RdtDecoder::new(&Calibration::offline(1e6, 1e6), astats.clone(), 0).unwrap();
    let mut wrench = Producer::<WrenchSample>::heap(1024).unwrap();
    let mut single = [0u8; RECORD_LEN];
    let mut buffered = [0u8; RECORD_LEN * 10];
    // --- commands ---
    let mut cmd_buf = [0u8; MAX_COMMAND];
    let mut cmd = CommandSample {
        arm: Arm::Psm1 as u32,
        kind: CommandKind::ServoJp as u32,
        position: [0.1, -0.2, 0.12, 0.01, 0.04, -0.05, 0.3],
        ..Default::default()
    };
    rdt.start_host_bias(50);
    COUNTING.with(|c| c.set(true));

    let before = ALLOCS.load(Ordering::Relaxed);
    let mut seq = 0u32;
    for i in 0..10_000u64 {
        let t = 1_000_000_000 + i * 1_000_000;
        for (k, m) in TELEMETRY.iter().enumerate() {
            let m = if k == 2 && i % 2 == 1 {
                MEASURED_NEXT
            } else {
                m
            };
            dec.datagram(m.as_bytes(), t, &mut rings);
            if k == 2 {
                // The same datagram again (duplicated on the wire): dropped, counted.
                dec.datagram(m.as_bytes(), t, &mut rings);
            }
        }
        for j in JUNK {
            dec.datagram(j, t, &mut rings);
        }
        seq += 1;
        rdt_record(seq, &mut single);
        rdt.datagram(&single, t, &mut wrench);
        for k in 0..10 {
            seq += 1;
            rdt_record(seq, &mut buffered[k * RECORD_LEN..(k + 1) * RECORD_LEN]);
        }
        rdt.datagram(&buffered, t, &mut wrench);
        rdt.datagram(&buffered[..50], t, &mut wrench); // malformed length
        cmd.kind = [1, 2, 3][i as usize % 3];
        cmd.position[0] = i as f64 * 1e-5;
        assert!(format_command(&cmd, &mut cmd_buf).is_some());
    }
    let after = ALLOCS.load(Ordering::Relaxed);
    assert_eq!(
        after - before,
        0,
        "hot paths allocated {} times",
        after - before
    );

    let p = pstats.snapshot();
    assert_eq!((p.measured, p.setpoint, p.states), (10_000, 10_000, 10_000));
    assert_eq!(p.stale, 10_000, "every duplicate dropped");
    assert_eq!(
        (p.malformed, p.unknown, p.wrong_shape),
        (20_000, 20_000, 10_000)
    );
    let a = astats.snapshot();
    assert_eq!(
        (a.records, a.lost, a.malformed, a.biases),
        (110_000, 0, 10_000, 1)
    );
    let s = reader.try_next().unwrap().sample;
    assert_eq!(s.position[6], 0.52);

    // And the counter does count: a malformed payload under a known key makes
    // serde_json build its error (the one case that allocates, and is counted).
    let before = ALLOCS.load(Ordering::Relaxed);
    dec.datagram(b"{\"measured_js\":{\"Position\":\"x\"}}", 0, &mut rings);
    assert!(ALLOCS.load(Ordering::Relaxed) > before);
}
