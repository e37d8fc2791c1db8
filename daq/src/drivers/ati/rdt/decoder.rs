//! The RDT decoder: datagram → records → sequence check → counts to N and N·m → host
//! tare → [`WrenchSample`]s in the ring, counted in [`AtiStats`]. Sans-io: the
//! transport thread hands it each datagram with its arrival stamp.

use super::codec::records;
use super::seq::{SeqTracker, SeqVerdict};
use crate::drivers::ati::{inc, AtiStats, Calibration, Tare};
use crate::ring::Producer;
use schemas::WrenchSample;
use std::sync::atomic::Ordering;
use std::sync::Arc;

/// Turns datagrams into [`WrenchSample`]s: the part of the driver between `recv` and
/// `push`, public so it can be tested (and measured) without a socket.
pub struct RdtDecoder {
    scale_force: f64,
    scale_torque: f64,
    tracker: SeqTracker,
    tare: Tare,
    last_status: u32,
    stats: Arc<AtiStats>,
}

impl RdtDecoder {
    pub fn new(cal: &Calibration, stats: Arc<AtiStats>, t_ns: u64) -> Result<Self, String> {
        let (scale_force, scale_torque) = cal.scales()?;
        Ok(RdtDecoder {
            scale_force,
            scale_torque,
            tracker: SeqTracker::new_stream(t_ns),
            tare: Tare::default(),
            last_status: 0,
            stats,
        })
    }

    /// A new stream was requested at `t_ns` (its sequence restarts at 1).
    pub fn new_stream(&mut self, t_ns: u64) {
        self.tracker = SeqTracker::new_stream(t_ns);
    }

    /// Averages the next `samples` records into the host bias.
    pub fn start_host_bias(&mut self, samples: u32) {
        self.tare.start(samples);
    }

    /// Stops subtracting the host bias (and publishes that).
    pub fn clear_host_bias(&mut self) {
        self.tare.clear();
        self.stats.set_bias(&self.tare.bias());
    }

    /// The bias currently subtracted.
    pub fn bias(&self) -> [f64; 6] {
        self.tare.bias()
    }

    /// Handles one datagram that arrived at `t_ns` from the sensor; returns the number
    /// of samples pushed. Never allocates, never panics on any input.
    // Six axes in parallel arrays (counts, scale): indexing is clearer.
    #[allow(clippy::needless_range_loop)]
    #[inline]
    pub fn datagram(&mut self, buf: &[u8], t_ns: u64, out: &mut Producer<WrenchSample>) -> u32 {
        let s = &*self.stats;
        inc(&s.datagrams, 1);
        let Some(recs) = records(buf) else {
            inc(&s.malformed, 1);
            return 0;
        };
        let mut pushed = 0;
        for (i, r) in recs.enumerate() {
            let verdict = self.tracker.check(r.rdt_sequence, t_ns);
            match verdict {
                SeqVerdict::Accept { lost } => inc(&s.lost, lost as u64),
                SeqVerdict::Late => {
                    // Counted lost when a later record came first; it is here after all.
                    inc(&s.late, 1);
                    let _ = s
                        .lost
                        .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |l| l.checked_sub(1));
                }
                SeqVerdict::Resync => inc(&s.resyncs, 1),
                SeqVerdict::Duplicate => {
                    inc(&s.duplicates, 1);
                    continue;
                }
                SeqVerdict::OutOfOrder => {
                    inc(&s.out_of_order, 1);
                    continue;
                }
                SeqVerdict::Implausible => {
                    inc(&s.implausible, 1);
                    continue;
                }
            }
            let mut v = [0.0f64; 6];
            for k in 0..6 {
                let scale = if k < 3 {
                    self.scale_force
                } else {
                    self.scale_torque
                };
                v[k] = r.counts[k] as f64 * scale;
            }
            let (w, biased) = self.tare.apply(&v);
            if biased {
                s.set_bias(&self.tare.bias());
                inc(&s.biases, 1);
            }
            let sample = WrenchSample {
                t_mono_ns: t_ns,
                force: [w[0], w[1], w[2]],
                torque: [w[3], w[4], w[5]],
                rdt_sequence: r.rdt_sequence,
                ft_sequence: r.ft_sequence,
                status: r.status,
                index_in_datagram: i as u32,
            };
            out.push(&sample);
            pushed += 1;
            if r.status != self.last_status {
                self.last_status = r.status;
                inc(&s.status_changes, 1);
                s.status.store(r.status, Ordering::Relaxed);
            }
            if r.status != 0 {
                inc(&s.status_nonzero, 1);
            }
            // The newest record's numbers, not a late one's.
            if verdict != SeqVerdict::Late {
                s.last_rdt_sequence.store(r.rdt_sequence, Ordering::Relaxed);
                s.last_ft_sequence.store(r.ft_sequence, Ordering::Relaxed);
            }
        }
        if pushed > 0 {
            inc(&s.records, pushed as u64);
            s.last_arrival_ns.store(t_ns, Ordering::Relaxed);
        }
        pushed
    }
}

#[cfg(test)]
mod tests {
    use super::super::codec::RECORD_LEN;
    use super::*;
    use crate::drivers::ati::CalibrationSource;

    fn rec(seq: u32, counts: [i32; 6], status: u32) -> [u8; RECORD_LEN] {
        let mut b = [0u8; RECORD_LEN];
        b[0..4].copy_from_slice(&seq.to_be_bytes());
        b[4..8].copy_from_slice(&(seq * 8).to_be_bytes());
        b[8..12].copy_from_slice(&status.to_be_bytes());
        for i in 0..6 {
            b[12 + 4 * i..16 + 4 * i].copy_from_slice(&counts[i].to_be_bytes());
        }
        b
    }

    #[test]
    fn decoder_scales_biases_and_counts() {
        let cal = Calibration {
            counts_per_force: 1000.0,
            counts_per_torque: 100_000.0,
            force_unit: "N".into(),
            torque_unit: "Nmm".into(),
            source: CalibrationSource::Config,
        };
        let stats = Arc::new(AtiStats::default());
        let mut dec = RdtDecoder::new(&cal, stats.clone(), 0).unwrap();
        let mut p = Producer::<WrenchSample>::heap(64).unwrap();
        let mut r = p.handle().reader(crate::ring::Start::Oldest);
        let c = [1500, -2000, 0, 100_000, 0, -50_000];
        let mut dg = Vec::new();
        dg.extend_from_slice(&rec(1, c, 0));
        dg.extend_from_slice(&rec(3, c, 0x8001_0000));
        assert_eq!(dec.datagram(&dg, 42, &mut p), 2);
        let a = r.try_next().unwrap().sample;
        assert_eq!(a.t_mono_ns, 42);
        assert_eq!(a.force, [1.5, -2.0, 0.0]);
        assert!((a.torque[0] - 0.001).abs() < 1e-15);
        assert!((a.torque[2] + 0.0005).abs() < 1e-15);
        let b = r.try_next().unwrap().sample;
        assert_eq!(
            (b.rdt_sequence, b.index_in_datagram, b.status),
            (3, 1, 0x8001_0000)
        );
        assert_eq!(b.ft_sequence, 24);
        let s = stats.snapshot();
        assert_eq!(
            (s.lost, s.records, s.status_nonzero, s.status_changes),
            (1, 2, 1, 1)
        );
        // Malformed lengths are counted, nothing is pushed.
        assert_eq!(dec.datagram(&dg[..40], 43, &mut p), 0);
        assert_eq!(dec.datagram(&[], 43, &mut p), 0);
        assert_eq!(stats.snapshot().malformed, 2);
        // Host bias over two records.
        dec.start_host_bias(2);
        dec.datagram(&rec(4, c, 0), 44, &mut p);
        dec.datagram(&rec(5, c, 0), 45, &mut p);
        dec.datagram(&rec(6, c, 0), 46, &mut p);
        let last = r.latest().unwrap();
        assert_eq!(last.force, [0.0; 3]);
        assert_eq!(stats.snapshot().bias[0], 1.5);
    }

    #[test]
    fn a_record_arriving_after_a_later_one_is_kept_and_not_lost() {
        let stats = Arc::new(AtiStats::default());
        let mut dec = RdtDecoder::new(&Calibration::offline(1e6, 1e6), stats.clone(), 0).unwrap();
        let mut p = Producer::<WrenchSample>::heap(64).unwrap();
        let mut r = p.handle().reader(crate::ring::Start::Oldest);
        let c = [0; 6];
        // 1, 3, 2 (swapped neighbours), 4, then 3 again (a duplicate).
        for (k, seq) in [1u32, 3, 2, 4, 3].into_iter().enumerate() {
            dec.datagram(&rec(seq, c, 0), 10 + k as u64, &mut p);
        }
        let got: Vec<u32> =
            std::iter::from_fn(|| r.try_next().map(|x| x.sample.rdt_sequence)).collect();
        assert_eq!(got, [1, 3, 2, 4], "arrival order, every record once");
        let s = stats.snapshot();
        assert_eq!(
            (
                s.lost,
                s.late,
                s.out_of_order,
                s.duplicates,
                s.last_rdt_sequence
            ),
            (0, 1, 0, 1, 4),
            "{s:?}"
        );
    }

    #[test]
    fn garbage_never_panics() {
        let stats = Arc::new(AtiStats::default());
        let mut dec = RdtDecoder::new(&Calibration::offline(1e6, 1e6), stats.clone(), 0).unwrap();
        let mut p = Producer::<WrenchSample>::heap(64).unwrap();
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut buf = [0u8; 1500];
        for i in 0..20_000u64 {
            let n = (i as usize * 7) % 1500;
            for b in &mut buf[..n] {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                *b = x as u8;
            }
            dec.datagram(&buf[..n], i * 1000, &mut p);
        }
        let s = stats.snapshot();
        assert_eq!(s.datagrams, 20_000);
        assert!(s.malformed > 19_000);
    }
}
