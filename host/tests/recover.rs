//! `recover` on a recording cut at many points (as a crash, a kill or a full disk leaves
//! it): never a panic, the output is always a valid finished MCAP, and it holds exactly
//! the messages of every chunk that was complete at the cut. Also: damaged chunks are
//! skipped and counted, and a finished file is recovered losslessly.

use std::io::Cursor;

use host::recover::recover_bytes;
use host::synth::{self, SynthSpec};

/// (end offset of each chunk record, messages in it), walking the framing.
fn chunk_ends(buf: &[u8]) -> Vec<(usize, u64)> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= buf.len() {
        let op = buf[pos];
        let len = u64::from_le_bytes(buf[pos + 1..pos + 9].try_into().unwrap()) as usize;
        let end = pos + 9 + len;
        if op == 0x06 {
            let rec = mcap::parse_record(op, &buf[pos + 9..end]).unwrap();
            let mcap::records::Record::Chunk { header, data } = rec else {
                panic!()
            };
            let n = mcap::read::ChunkReader::new(header, &data)
                .unwrap()
                .filter(|r| matches!(r, Ok(mcap::records::Record::Message { .. })))
                .count() as u64;
            out.push((end, n));
        }
        if op == 0x0F {
            break;
        }
        pos = end;
    }
    out
}

fn messages_in(buf: &[u8]) -> u64 {
    mcap::MessageStream::new(buf)
        .expect("a valid MCAP")
        .map(|m| {
            m.expect("every message reads");
        })
        .count() as u64
}

#[test]
fn cut_anywhere_keeps_every_complete_chunk() {
    let spec = SynthSpec {
        duration_s: 1.0,
        chunk_size: 8 * 1024,
        ..SynthSpec::default()
    };
    let mut cur = Cursor::new(Vec::new());
    synth::write_episode_to(&mut cur, &spec).unwrap();
    let full = cur.into_inner();
    let ends = chunk_ends(&full);
    assert!(ends.len() >= 8, "want many chunks, got {}", ends.len());
    let total: u64 = ends.iter().map(|e| e.1).sum();
    assert_eq!(messages_in(&full), total);

    // Cut points: every 97 bytes, and just before/at/after every chunk end.
    let mut cuts: Vec<usize> = (0..full.len()).step_by(97).collect();
    for (e, _) in &ends {
        cuts.extend([e - 1, *e, e + 1]);
    }
    cuts.push(full.len());
    cuts.sort();
    cuts.dedup();
    let mut checked = 0;
    for cut in cuts {
        let cut = cut.min(full.len());
        let input = &full[..cut];
        let mut out = Cursor::new(Vec::new());
        let r = recover_bytes(input, &mut out);
        if cut < 8 {
            // Not even the magic: recover_bytes still writes a valid (empty) file.
            let _ = r;
            continue;
        }
        let rep = r.unwrap_or_else(|e| panic!("cut at {cut}: {e:#}"));
        let out = out.into_inner();
        let expect: u64 = ends.iter().filter(|e| e.0 <= cut).map(|e| e.1).sum();
        let got = messages_in(&out);
        assert_eq!(got, expect, "cut at {cut} of {}", full.len());
        assert_eq!(rep.messages_kept, expect);
        assert_eq!(
            rep.chunks_kept as usize,
            ends.iter().filter(|e| e.0 <= cut).count()
        );
        if cut < full.len() {
            assert!(!rep.lossless() || expect == total, "cut at {cut}");
        }
        // The output is a finished file with a summary.
        assert!(mcap::Summary::read(&out).unwrap().is_some(), "cut at {cut}");
        checked += 1;
    }
    assert!(checked > 50);
}

#[test]
fn finished_file_is_lossless_and_metadata_survives() {
    let mut cur = Cursor::new(Vec::new());
    synth::write_episode_to(&mut cur, &SynthSpec::default()).unwrap();
    let full = cur.into_inner();
    let mut out = Cursor::new(Vec::new());
    let rep = recover_bytes(&full, &mut out).unwrap();
    assert!(rep.lossless(), "{rep:?}");
    // Every metadata record of the input (session, latency, episode, as daq writes them).
    let written = mcap::Summary::read(&full)
        .unwrap()
        .unwrap()
        .metadata_indexes
        .len();
    assert_eq!(written, 3);
    assert_eq!(rep.metadata_kept, written as u64);
    let out = out.into_inner();
    assert_eq!(messages_in(&out), messages_in(&full));
}

#[test]
fn damaged_chunk_is_skipped_and_counted() {
    let spec = SynthSpec {
        duration_s: 1.0,
        chunk_size: 8 * 1024,
        ..SynthSpec::default()
    };
    let mut cur = Cursor::new(Vec::new());
    synth::write_episode_to(&mut cur, &spec).unwrap();
    let mut buf = cur.into_inner();
    let ends = chunk_ends(&buf);
    // Scribble over the middle of the third chunk's compressed bytes.
    let (e3, n3) = ends[2];
    let (e2, _) = ends[1];
    let mid = (e2 + e3) / 2;
    for b in &mut buf[mid..mid + 64] {
        *b ^= 0x5a;
    }
    let mut out = Cursor::new(Vec::new());
    let rep = recover_bytes(&buf, &mut out).unwrap();
    let total: u64 = ends.iter().map(|e| e.1).sum();
    assert_eq!(rep.chunks_damaged, 1, "{rep:?}");
    assert_eq!(rep.messages_kept, total - n3);
    assert!(!rep.lossless());
    assert_eq!(messages_in(&out.into_inner()), total - n3);
}

#[test]
fn cli_reports_and_exits_3_when_lossy() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("cut.mcap");
    let mut cur = Cursor::new(Vec::new());
    synth::write_episode_to(&mut cur, &SynthSpec::default()).unwrap();
    let full = cur.into_inner();
    std::fs::write(&f, &full[..full.len() * 2 / 3]).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_host"))
        .args(["recover", f.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(3), "{text}");
    assert!(text.contains("lost:"), "{text}");
    let rec = dir.path().join("cut.recovered.mcap");
    let v = std::process::Command::new(env!("CARGO_BIN_EXE_host"))
        .args(["inspect", "--json", rec.to_str().unwrap()])
        .output()
        .unwrap();
    let j: serde_json::Value = serde_json::from_slice(&v.stdout).unwrap();
    assert_eq!(j["finished"], true);
    // Run again: the recovered file is not replaced without --force.
    let before = std::fs::read(&rec).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_host"))
        .args(["recover", f.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{text}");
    assert!(
        text.contains("exists") && text.contains("--force"),
        "{text}"
    );
    assert_eq!(std::fs::read(&rec).unwrap(), before);
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_host"))
        .args(["recover", "--force", f.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(3));
}

/// As `daq recover` (daq/tests/recover_cli.rs): an input with nothing readable is an
/// error, exit 2, and no output file is left where the user asked for a recording.
#[test]
fn nothing_readable_exits_2_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let mut magic_then_noise = b"\x89MCAP0\r\n".to_vec();
    magic_then_noise.extend((0..5000u32).map(|i| (i * 7 % 251) as u8));
    for (name, bytes) in [
        (
            "random",
            (0..5000u32).map(|i| (i * 7 % 251) as u8).collect(),
        ),
        ("empty", Vec::new()),
        ("magic-then-noise", magic_then_noise),
    ] {
        let input = dir.path().join(format!("{name}.mcap"));
        std::fs::write(&input, bytes).unwrap();
        let out = dir.path().join(format!("{name}-out.mcap"));
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_host"))
            .args([
                "recover",
                input.to_str().unwrap(),
                "-o",
                out.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        assert_eq!(o.status.code(), Some(2), "{name}: {text}");
        assert!(!out.exists(), "{name}: an output was written: {text}");
    }
}
