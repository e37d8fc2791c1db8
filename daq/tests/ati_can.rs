//! The ATI CAN (NETCANOEM) driver on frame sequences: a scripted board answers the
//! driver's requests frame by frame as the protocol says (big-endian, interleaved
//! gauges, three matrix frames per row), so the calibration is read over "CAN", the
//! maths run on the host and samples reach the ring; no CAN interface is needed.
//! Opening an interface that does not exist fails with a message naming it and the fix.

use daq::drivers::ati::can::{
    can_id, opcode, read_calibration, AtiCan, AtiCanConfig, CanBus, CanCalibration, Frame,
};
use daq::ring::{Producer, Start};
use schemas::WrenchSample;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// What the scripted board does, shared with the test.
#[derive(Default)]
struct BoardState {
    gauges: [i16; 6],
    status: u16,
    /// Drop the second gauge frame of every n-th read (0 = never).
    drop_second_every: u64,
    /// Send a frame of another board and a short gauge frame every n-th read.
    noise_every: u64,
    reads: u64,
    active_cal: u8,
    log: Vec<u16>,
}

struct Board {
    base: u8,
    matrix: [[f32; 6]; 6],
    state: Arc<Mutex<BoardState>>,
    out: VecDeque<Frame>,
    sent: Arc<AtomicU64>,
}

impl Board {
    fn reply(&mut self, op: u8, data: &[u8]) {
        self.out.push_back(Frame::new(can_id(self.base, op), data));
    }
}

impl CanBus for Board {
    fn send(&mut self, f: &Frame) -> std::io::Result<()> {
        self.sent.fetch_add(1, Ordering::Relaxed);
        assert_eq!(f.id >> 4, self.base as u16, "request to another base id");
        let op = (f.id & 0xF) as u8;
        let mut st = self.state.lock().unwrap();
        st.log.push(f.id);
        match op {
            opcode::READ_SG => {
                assert_eq!(f.len, 0);
                st.reads += 1;
                let g = st.gauges;
                let mut a = st.status.to_be_bytes().to_vec();
                for k in [0, 2, 4] {
                    a.extend_from_slice(&g[k].to_be_bytes());
                }
                let mut b = Vec::new();
                for k in [1, 3, 5] {
                    b.extend_from_slice(&g[k].to_be_bytes());
                }
                let noise = st.noise_every > 0 && st.reads.is_multiple_of(st.noise_every);
                let drop2 =
                    st.drop_second_every > 0 && st.reads.is_multiple_of(st.drop_second_every);
                drop(st);
                if noise {
                    // Another board's reply, then a short first frame (malformed).
                    self.out
                        .push_back(Frame::new(can_id(self.base ^ 1, 0), &[0; 8]));
                    self.reply(opcode::READ_SG, &a[..5]);
                }
                self.reply(opcode::READ_SG, &a);
                if !drop2 {
                    self.reply(opcode::SG_SECOND, &b);
                }
            }
            opcode::READ_MATRIX => {
                let row = f.data()[0] as usize;
                let r = self.matrix[row];
                drop(st);
                for (k, op) in [opcode::READ_MATRIX, opcode::MATRIX_2, opcode::MATRIX_3]
                    .into_iter()
                    .enumerate()
                {
                    let mut d = r[2 * k].to_be_bytes().to_vec();
                    d.extend_from_slice(&r[2 * k + 1].to_be_bytes());
                    self.reply(op, &d);
                }
            }
            opcode::SERIAL => {
                drop(st);
                self.reply(opcode::SERIAL, b"FT24680\0");
            }
            opcode::FIRMWARE => {
                drop(st);
                self.reply(opcode::FIRMWARE, &[2, 7, 0x01, 0x02]);
            }
            opcode::COUNTS => {
                drop(st);
                let mut d = 1_000_000u32.to_be_bytes().to_vec();
                d.extend_from_slice(&2_000_000u32.to_be_bytes());
                self.reply(opcode::COUNTS, &d);
            }
            opcode::UNITS => {
                drop(st);
                self.reply(opcode::UNITS, &[2, 3]);
            }
            opcode::SET_CALIBRATION => {
                st.active_cal = f.data()[0];
                drop(st);
                self.reply(opcode::SET_CALIBRATION, &f.data()[..1]);
            }
            _ => panic!("unexpected opcode {op:#x}"),
        }
        Ok(())
    }

    fn recv(&mut self, timeout: Duration) -> std::io::Result<Option<Frame>> {
        match self.out.pop_front() {
            Some(f) => Ok(Some(f)),
            None => {
                std::thread::sleep(timeout.min(Duration::from_millis(1)));
                Ok(None)
            }
        }
    }
}

fn matrix() -> [[f32; 6]; 6] {
    // A plausible, non-symmetric matrix: every gauge feeds every axis.
    let mut m = [[0f32; 6]; 6];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = if i == j {
                1000.0 + 10.0 * i as f32
            } else {
                (i as f32 - j as f32) * 3.25
            };
        }
    }
    m
}

fn board(base: u8) -> (Board, Arc<Mutex<BoardState>>) {
    let state = Arc::new(Mutex::new(BoardState::default()));
    (
        Board {
            base,
            matrix: matrix(),
            state: state.clone(),
            out: VecDeque::new(),
            sent: Arc::new(AtomicU64::new(0)),
        },
        state,
    )
}

fn expected(g: [i16; 6]) -> [f64; 6] {
    let m = matrix();
    let mut w = [0.0; 6];
    for i in 0..6 {
        let s: f64 = (0..6).map(|j| m[i][j] as f64 * g[j] as f64).sum();
        w[i] = s / if i < 3 { 1_000_000.0 } else { 2_000_000.0 };
    }
    w
}

#[test]
fn calibration_is_read_over_can_in_protocol_order() {
    let (mut b, st) = board(0x20);
    let c = read_calibration(&mut b, "test", 0x20, Some(3), Duration::from_millis(50)).unwrap();
    assert_eq!(c.matrix, matrix());
    assert_eq!(
        (c.counts_per_force, c.counts_per_torque),
        (1_000_000, 2_000_000)
    );
    assert_eq!((c.force_unit, c.torque_unit), (2, 3));
    assert_eq!(c.serial, "FT24680");
    assert_eq!(c.firmware, (2, 7, 0x0102));
    let st = st.lock().unwrap();
    assert_eq!(st.active_cal, 3);
    // set calibration, serial, firmware, counts, units, then rows 0..5.
    let mut expect = vec![0x206, 0x205, 0x20F, 0x207, 0x208];
    expect.extend([0x202; 6]);
    assert_eq!(st.log, expect);
}

#[test]
fn a_silent_board_is_a_clear_error() {
    struct Silent;
    impl CanBus for Silent {
        fn send(&mut self, _: &Frame) -> std::io::Result<()> {
            Ok(())
        }
        fn recv(&mut self, t: Duration) -> std::io::Result<Option<Frame>> {
            std::thread::sleep(t);
            Ok(None)
        }
    }
    let cfg = AtiCanConfig::new("vcan0", 0x7F);
    let e = AtiCan::start_on(Silent, cfg, Producer::heap(64).unwrap())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("vcan0") && e.contains("0x7F") && e.contains("base id"),
        "{e}"
    );
}

#[test]
fn polling_pushes_calibrated_wrenches_and_counts_faults() {
    let (b, st) = board(0x7F);
    let g = [1200i16, -800, 300, 25000, -32000, 7];
    {
        let mut s = st.lock().unwrap();
        s.gauges = g;
        s.status = 0;
        s.drop_second_every = 10;
        s.noise_every = 7;
    }
    let mut cfg = AtiCanConfig::new("vcan-test", 0x7F);
    cfg.poll_hz = 2000.0;
    cfg.reply_timeout = Duration::from_millis(2);
    let p = Producer::<WrenchSample>::heap(4096).unwrap();
    let mut r = p.handle().reader(Start::Oldest);
    let drv = AtiCan::start_on(b, cfg, p).unwrap();
    assert_eq!(drv.calibration().matrix, matrix());
    std::thread::sleep(Duration::from_millis(300));
    // Tare: the next readings are the bias, after which the same load reads zero.
    drv.request_bias(5);
    std::thread::sleep(Duration::from_millis(100));
    st.lock().unwrap().status = 0x8000;
    std::thread::sleep(Duration::from_millis(50));
    let s = drv.stop().unwrap();
    eprintln!("{s:?}");
    let want = expected(g);
    let mut n = 0u64;
    let mut last_t = 0;
    let mut zeroed = 0;
    let mut flagged = 0;
    while let Some(x) = r.try_next() {
        let w = x.sample;
        assert!(w.t_mono_ns > last_t);
        last_t = w.t_mono_ns;
        let v = [
            w.force[0],
            w.force[1],
            w.force[2],
            w.torque[0],
            w.torque[1],
            w.torque[2],
        ];
        let is_raw = (0..6).all(|k| (v[k] - want[k]).abs() < 1e-9);
        let is_zero = v.iter().all(|x| x.abs() < 1e-9);
        assert!(is_raw || is_zero, "sample {n}: {v:?}");
        if is_zero {
            zeroed += 1;
        }
        if w.status == 0x8000 {
            flagged += 1;
        }
        n += 1;
    }
    assert_eq!(n, s.samples);
    assert!(n > 100, "{n} samples");
    assert!(zeroed > 0 && flagged > 0 && s.status_nonzero == flagged);
    assert_eq!(s.biases, 1);
    // Every 10th read lost its second frame; every 7th had noise.
    let reads = s.requests;
    assert!(
        s.timeouts >= reads / 10 - 2 && s.timeouts <= reads / 10 + 2,
        "{s:?}"
    );
    assert!(s.malformed >= reads / 7 - 2, "{s:?}");
    assert!(s.foreign >= reads / 7 - 2, "{s:?}");
    assert_eq!(s.samples + s.timeouts, s.requests);
}

#[test]
fn an_offline_calibration_skips_the_can_reads() {
    let (b, st) = board(0x10);
    let mut cfg = AtiCanConfig::new("vcan-test", 0x10);
    cfg.calibration = Some(CanCalibration {
        matrix: matrix(),
        counts_per_force: 1_000_000,
        counts_per_torque: 2_000_000,
        force_unit: 2,
        torque_unit: 3,
        serial: String::new(),
        firmware: (0, 0, 0),
    });
    let drv = AtiCan::start_on(b, cfg, Producer::heap(64).unwrap()).unwrap();
    std::thread::sleep(Duration::from_millis(20));
    drv.stop().unwrap();
    assert!(st.lock().unwrap().log.iter().all(|&id| id == 0x100));
}

#[test]
fn a_missing_interface_fails_with_a_clear_message() {
    let e = AtiCan::start(AtiCanConfig::new("can9", 0x7F), Producer::heap(64).unwrap())
        .err()
        .expect("can9 should not exist here")
        .to_string();
    assert!(e.contains("can9") && e.contains("ip link"), "{e}");
    let mut cfg = AtiCanConfig::new("can0", 0x80);
    cfg.poll_hz = 800.0;
    let e = AtiCan::start(cfg, Producer::heap(64).unwrap())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("base id") && e.contains("rig file"), "{e}");
}
