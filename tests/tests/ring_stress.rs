//! Multi-process ring tests: one producer process at 100 kHz for 5 s, two reader
//! processes (one deliberately slow) that check every sample; and a producer killed
//! with SIGKILL, which its reader must notice.

use daq::ring::{Producer, ProducerStatus, Reader, ShmAccess, Start};
use forceact_tests::{shm_path, Checked64, ReaderReport};
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdout, Command, Stdio};

const BIN: &str = env!("CARGO_BIN_EXE_ring-stress");

fn spawn(args: &[&str]) -> (Child, BufReader<ChildStdout>) {
    let mut child = Command::new(BIN)
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn ring-stress");
    let out = BufReader::new(child.stdout.take().unwrap());
    (child, out)
}

fn expect_line(out: &mut BufReader<ChildStdout>, want: &str) {
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    assert_eq!(line.trim(), want, "child said {line:?}");
}

fn last_line(out: &mut BufReader<ChildStdout>) -> String {
    let mut last = String::new();
    for line in out.lines() {
        last = line.unwrap();
    }
    last
}

#[test]
fn two_reader_processes_see_every_sample_whole_or_counted() {
    let path = shm_path("stress");
    let p = path.to_str().unwrap();
    let (mut producer, mut pout) = spawn(&["produce", p, "--rate", "100000", "--secs", "5"]);
    expect_line(&mut pout, "ready");
    let (mut fast, mut fout) = spawn(&["read", p]);
    let (mut slow, mut sout) = spawn(&["read", p, "--pause-us", "1000", "--every", "32"]);
    expect_line(&mut fout, "attached");
    expect_line(&mut sout, "attached");
    writeln!(producer.stdin.as_mut().unwrap(), "go").unwrap();

    let done: serde_json::Value = serde_json::from_str(&last_line(&mut pout)).unwrap();
    assert!(producer.wait().unwrap().success());
    let pushed = done["pushed"].as_u64().unwrap();
    let secs = done["secs"].as_f64().unwrap();
    assert!(secs >= 5.0, "ran {secs} s");
    assert!(pushed as f64 / secs >= 99_000.0, "{pushed} in {secs} s");

    for (name, child, out) in [
        ("fast", &mut fast, &mut fout),
        ("slow", &mut slow, &mut sout),
    ] {
        let rep: ReaderReport = serde_json::from_str(&last_line(out)).unwrap();
        assert!(child.wait().unwrap().success(), "{name} reader failed");
        eprintln!("{name}: {rep:?} of {pushed}");
        assert_eq!(rep.torn, 0, "{name}");
        assert_eq!(rep.out_of_order, 0, "{name}");
        assert_eq!(rep.next_seq, pushed, "{name} did not reach the end");
        assert_eq!(rep.received + rep.lost, pushed, "{name}");
        assert_eq!(rep.gaps_seen, rep.lost, "{name}: lost count != gaps seen");
        assert_eq!(rep.gaps_reported, rep.lost, "{name}");
        if name == "slow" {
            // ~32 samples per ms at most: it must have been lapped, or the test did
            // not exercise loss at all.
            assert!(rep.lost > pushed / 4, "slow reader lost only {}", rep.lost);
        }
    }
}

#[test]
fn a_killed_producer_is_noticed_and_its_ring_can_be_taken_over() {
    let path = shm_path("dead");
    let p = path.to_str().unwrap();
    let (mut producer, mut pout) = spawn(&["produce", p]);
    expect_line(&mut pout, "ready");
    let r = Reader::<Checked64>::open(&path, Start::Next).unwrap();
    let stall_ns = 200_000_000;
    assert_eq!(
        r.producer_status(schemas::clock::mono_now_ns(), stall_ns),
        ProducerStatus::Live
    );
    // The running producer holds the ring.
    assert!(Producer::<Checked64>::create(&path, 64, ShmAccess::default()).is_err());

    producer.kill().unwrap(); // SIGKILL: no destructor runs, the file stays.
    producer.wait().unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    let silent = loop {
        match r.producer_status(schemas::clock::mono_now_ns(), stall_ns) {
            ProducerStatus::Stalled { silent_ns } => break silent_ns,
            ProducerStatus::Closed => panic!("a SIGKILLed producer cannot close its ring"),
            ProducerStatus::Truncated => panic!("nobody truncated the ring"),
            ProducerStatus::Live => {
                assert!(std::time::Instant::now() < deadline, "stall never noticed");
                std::thread::yield_now();
            }
        }
    };
    assert!(silent > stall_ns);
    // Its lock died with it: a new producer replaces the file.
    let mut fresh = Producer::<Checked64>::create(&path, 64, ShmAccess::default()).unwrap();
    fresh.push(&Checked64::new(0));
    let mut r2 = Reader::<Checked64>::open(&path, Start::Oldest).unwrap();
    assert_eq!(r2.try_next().unwrap().sample, Checked64::new(0));
}
