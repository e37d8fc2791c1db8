//! `daq record --sim`: the simulator's device threads (physics, F/T sender, streamers)
//! take daq's driver priority (`--rt-priority`), so the busy recorder, renderer and
//! policy on the same machine cannot make the simulated hardware late. Read from
//! /proc/<daq>/task, as `chrt -p` would.

mod common;

use common::{ask, start_sim_session};
use std::time::{Duration, Instant};

/// (name, SCHED policy, rt priority) of every thread of process `pid`.
fn threads(pid: u32) -> Vec<(String, u32, u32)> {
    let mut out = Vec::new();
    let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return out;
    };
    for t in dir.flatten() {
        let p = t.path();
        let (Ok(comm), Ok(stat)) = (
            std::fs::read_to_string(p.join("comm")),
            std::fs::read_to_string(p.join("stat")),
        ) else {
            continue;
        };
        // After the parenthesised name: field 3 onwards; rt_priority is 40, policy 41.
        let f: Vec<&str> = stat[stat.rfind(')').unwrap() + 2..].split(' ').collect();
        out.push((
            comm.trim().to_owned(),
            f[41 - 3].parse().unwrap(),
            f[40 - 3].parse().unwrap(),
        ));
    }
    out
}

#[test]
fn the_simulated_devices_run_at_the_driver_priority() {
    let granted = std::thread::spawn(|| schemas::clock::set_thread_realtime(5))
        .join()
        .unwrap();
    if let Err(e) = granted {
        eprintln!("SKIPPED: SCHED_FIFO is refused here ({e}); run as root or with CAP_SYS_NICE");
        return;
    }
    let s = start_sim_session("sim-priority", |c| {
        c.args(["--rt-priority", "12"]);
    });
    let pid = s.daq.0.id();
    let want = ["physics", "sim-ati-rdt", "dvrk-streamerPS"];
    let ok = |t: &[(String, u32, u32)]| {
        want.iter().all(|w| {
            let mine: Vec<_> = t.iter().filter(|(n, ..)| n.starts_with(w)).collect();
            !mine.is_empty() && mine.iter().all(|(_, p, r)| *p == 1 && *r == 12)
        })
    };
    // The control socket is up, so every thread has been spawned; give each its first
    // instructions' worth of time to set its own priority.
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut seen = threads(pid);
    while !ok(&seen) && Instant::now() < deadline {
        std::thread::yield_now();
        seen = threads(pid);
    }
    assert!(ask(&s.sock, "quit").starts_with("ok"));
    assert!(ok(&seen), "not all of {want:?} at SCHED_FIFO 12: {seen:?}");
}
