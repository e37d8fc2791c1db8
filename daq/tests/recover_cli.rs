//! `daq recover` never destroys and says what it did in its status, as `host recover`:
//! an existing output is refused without `--force`; random bytes or an empty file are
//! an error (exit 2) with nothing written; a cut recording is recovered with exit 3
//! (losses); a finished one with exit 0.

use std::path::{Path, PathBuf};
use std::process::Command;

struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn daq_recover(input: &Path, output: &Path, force: bool) -> (i32, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_daq"));
    c.arg("recover").arg(input).arg(output);
    if force {
        c.arg("--force");
    }
    let o = c.output().unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr),
    )
}

/// A finished recording of 2,000 messages in small chunks.
fn recording() -> Vec<u8> {
    let mut buf = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .chunk_size(Some(4096))
            .create(&mut buf)
            .unwrap();
        let ch = w.add_channel(0, "/x", "raw", &Default::default()).unwrap();
        for i in 0..2_000u64 {
            let h = mcap::records::MessageHeader {
                channel_id: ch,
                sequence: i as u32,
                log_time: i,
                publish_time: i,
            };
            w.write_to_known_channel(&h, &i.to_le_bytes()).unwrap();
        }
        w.finish().unwrap();
    }
    buf.into_inner()
}

#[test]
fn recover_refuses_to_destroy_and_reports_losses_in_its_status() {
    let d = TempDir(std::env::temp_dir().join(format!("fa-recover-cli-{}", std::process::id())));
    let _ = std::fs::remove_dir_all(&d.0);
    std::fs::create_dir_all(&d.0).unwrap();
    let rec = recording();
    let good = d.0.join("good.mcap");
    std::fs::write(&good, &rec).unwrap();

    // An existing file is not replaced without --force.
    let precious = d.0.join("precious.mcap");
    std::fs::write(&precious, &rec).unwrap();
    let (code, text) = daq_recover(&good, &precious, false);
    assert_eq!(code, 2, "{text}");
    assert!(
        text.contains("exists") && text.contains("--force"),
        "{text}"
    );
    assert_eq!(
        std::fs::read(&precious).unwrap(),
        rec,
        "the existing file is untouched"
    );
    let (code, text) = daq_recover(&good, &precious, true);
    assert_eq!(code, 0, "finished input, nothing lost: {text}");

    // Random bytes and an empty file: an error, and no output file.
    for (name, bytes) in [
        (
            "random",
            (0..5000u32).map(|i| (i * 7 % 251) as u8).collect(),
        ),
        ("empty", Vec::new()),
    ] {
        let input = d.0.join(format!("{name}.mcap"));
        std::fs::write(&input, bytes).unwrap();
        let out = d.0.join(format!("{name}-out.mcap"));
        let (code, text) = daq_recover(&input, &out, false);
        assert_eq!(code, 2, "{name}: {text}");
        assert!(!out.exists(), "{name}: an output was written");
    }

    // Cut in the middle: what was complete is kept, and the status says losses.
    let cut = d.0.join("cut.mcap");
    std::fs::write(&cut, &rec[..rec.len() / 2]).unwrap();
    let out = d.0.join("cut-out.mcap");
    let (code, text) = daq_recover(&cut, &out, false);
    assert_eq!(code, 3, "{text}");
    let fixed = std::fs::read(&out).unwrap();
    let n = mcap::MessageStream::new(&fixed).unwrap().count();
    assert!(n > 500 && n < 2_000, "{n} messages kept");

    // Bytes appended after the footer: a linear read finds every message and a Data
    // End, but the file is not whole (readers seeking from the end refuse it), so the
    // status is 3, not "nothing lost", and the output is a file those readers accept.
    let junk = d.0.join("junk.mcap");
    let mut bytes = rec.clone();
    bytes.extend(b"appended by a careless copy\n");
    std::fs::write(&junk, &bytes).unwrap();
    let out = d.0.join("junk-out.mcap");
    let (code, text) = daq_recover(&junk, &out, false);
    assert_eq!(code, 3, "{text}");
    assert!(
        text.contains("unfinished") && text.contains("closing magic"),
        "{text}"
    );
    let fixed = std::fs::read(&out).unwrap();
    assert!(mcap::Summary::read(&fixed).unwrap().is_some());
    assert_eq!(mcap::MessageStream::new(&fixed).unwrap().count(), 2_000);
}
