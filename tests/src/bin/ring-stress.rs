//! Producer and reader processes for the multi-process ring stress test.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use daq::ring::{Producer, ProducerStatus, Reader, ShmAccess, Start};
use forceact_tests::{Checked64, ReaderReport};
use schemas::clock::mono_now_ns;
use std::io::BufRead;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Parser)]
#[command(about = "Ring stress test processes (used by tests/tests/ring_stress.rs)")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Create the ring, print "ready", wait for "go" on stdin, push at --rate for --secs.
    Produce {
        path: PathBuf,
        #[arg(long, default_value_t = 100_000)]
        rate: u64,
        #[arg(long, default_value_t = 5.0)]
        secs: f64,
        #[arg(long, default_value_t = 4096)]
        capacity: usize,
    },
    /// Attach, print "attached", verify every sample until the producer closes.
    Read {
        path: PathBuf,
        /// Sleep this many microseconds after every --every samples (a slow reader).
        #[arg(long, default_value_t = 0)]
        pause_us: u64,
        #[arg(long, default_value_t = 64)]
        every: u64,
    },
}

fn main() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Produce {
            path,
            rate,
            secs,
            capacity,
        } => produce(path, rate, secs, capacity),
        Cmd::Read {
            path,
            pause_us,
            every,
        } => read(path, pause_us, every),
    }
}

fn produce(path: PathBuf, rate: u64, secs: f64, capacity: usize) -> Result<()> {
    let mut p = Producer::<Checked64>::create(&path, capacity, ShmAccess::default())?;
    let go = Arc::new(AtomicBool::new(false));
    let g = go.clone();
    std::thread::spawn(move || {
        for line in std::io::stdin().lock().lines() {
            if line.map(|l| l.trim() == "go").unwrap_or(false) {
                g.store(true, Ordering::Release);
                return;
            }
        }
    });
    p.beat(mono_now_ns());
    println!("ready");
    // Keep beating while we wait, so a reader sees a live producer.
    while !go.load(Ordering::Acquire) {
        p.beat(mono_now_ns());
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    let start = mono_now_ns();
    let end = start + (secs * 1e9) as u64;
    let mut n = 0u64;
    loop {
        let now = mono_now_ns();
        p.beat(now);
        if now >= end {
            break;
        }
        let due = ((now - start) as u128 * rate as u128 / 1_000_000_000) as u64;
        while n < due {
            p.push(&Checked64::new(n));
            n += 1;
        }
        std::hint::spin_loop();
    }
    let elapsed = (mono_now_ns() - start) as f64 / 1e9;
    println!("{{\"pushed\":{n},\"secs\":{elapsed}}}");
    Ok(())
}

fn read(path: PathBuf, pause_us: u64, every: u64) -> Result<()> {
    let mut r = Reader::<Checked64>::open(&path, Start::Oldest)?;
    println!("attached");
    let mut rep = ReaderReport {
        received: 0,
        lost: 0,
        gaps_reported: 0,
        gaps_seen: 0,
        torn: 0,
        out_of_order: 0,
        next_seq: r.position(),
    };
    loop {
        match r.try_next() {
            Some(got) => {
                let s = got.sample;
                if !s.is_whole() {
                    rep.torn += 1;
                }
                if s.seq < rep.next_seq {
                    rep.out_of_order += 1;
                } else {
                    rep.gaps_seen += s.seq - rep.next_seq;
                }
                rep.gaps_reported += got.lost_before;
                rep.next_seq = s.seq + 1;
                rep.received += 1;
                if pause_us > 0 && rep.received.is_multiple_of(every) {
                    std::thread::sleep(std::time::Duration::from_micros(pause_us));
                }
            }
            None => match r.producer_status(mono_now_ns(), 5_000_000_000) {
                ProducerStatus::Closed if r.backlog() == 0 => break,
                ProducerStatus::Stalled { silent_ns } => {
                    bail!("producer silent for {silent_ns} ns")
                }
                _ => std::thread::yield_now(),
            },
        }
    }
    rep.lost = r.lost_total();
    println!("{}", serde_json::to_string(&rep).context("report")?);
    Ok(())
}
