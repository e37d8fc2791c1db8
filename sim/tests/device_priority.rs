//! The threads that stand for hardware (physics, F/T sender, streamers) run at the
//! scenario's `rt_priority` under SCHED_FIFO; the renderer stays on the scheduler it was
//! started under.
//! Read back from /proc, as `chrt -p` would.

use sim::{Scenario, Sim};
use std::time::{Duration, Instant};

/// (name, scheduling policy) of every thread of this process.
fn threads() -> Vec<(String, u32)> {
    let mut out = Vec::new();
    for t in std::fs::read_dir("/proc/self/task").unwrap().flatten() {
        let p = t.path();
        let (Ok(comm), Ok(stat)) = (
            std::fs::read_to_string(p.join("comm")),
            std::fs::read_to_string(p.join("stat")),
        ) else {
            continue;
        };
        // Fields after the parenthesised name; `policy` is field 41 of stat(5).
        let rest = &stat[stat.rfind(')').unwrap() + 2..];
        let policy: u32 = rest.split(' ').nth(41 - 3).unwrap().parse().unwrap();
        out.push((comm.trim().to_owned(), policy));
    }
    out
}

#[test]
fn device_threads_take_the_scenario_priority() {
    // Whether this machine grants SCHED_FIFO at all (root or CAP_SYS_NICE).
    let granted = std::thread::spawn(|| schemas::clock::set_thread_realtime(5))
        .join()
        .unwrap();
    if let Err(e) = granted {
        eprintln!("SKIPPED: SCHED_FIFO is refused here ({e}); run as root or with CAP_SYS_NICE");
        return;
    }
    let mut sc = Scenario::ephemeral();
    sc.rt_priority = 7;
    let sim = Sim::start(sc).unwrap();
    let want = ["physics", "sim-ati-rdt", "dvrk-streamerPS"];
    let deadline = Instant::now() + Duration::from_secs(10);
    let seen = loop {
        let t = threads();
        let fifo = |name: &str| t.iter().any(|(n, p)| n.starts_with(name) && *p == 1);
        // A new thread names itself when it first runs: until then it shows its
        // parent's name, so the renderer is waited for too.
        let render = t.iter().any(|(n, _)| n == "camera-render");
        if (render && want.iter().all(|w| fifo(w))) || Instant::now() > deadline {
            break t;
        }
        std::thread::yield_now();
    };
    for w in want {
        assert!(
            seen.iter().any(|(n, p)| n.starts_with(w) && *p == 1),
            "{w} is not SCHED_FIFO: {seen:?}"
        );
    }
    let render: Vec<_> = seen.iter().filter(|(n, _)| n == "camera-render").collect();
    assert!(!render.is_empty(), "no renderer thread: {seen:?}");
    // Whatever the test itself runs under (normal, or `chrt -i`), not the devices' FIFO.
    assert!(render.iter().all(|(_, p)| *p != 1), "{render:?}");
    drop(sim);
}
