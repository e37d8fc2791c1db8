//! `validate` and `inspect` through the binary: a good session passes; missing streams,
//! wrong rates, time going backwards, an unfinished file, a label that disagrees with
//! session.json and a foreign file each fail with a message naming the problem.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use host::synth::{self, SynthSpec};
use schemas::msgs::builtin_interfaces::Time;
use schemas::msgs::geometry_msgs::WrenchStamped;
use schemas::msgs::std_msgs::Header;
use schemas::recording::{self as rec, Label};
use schemas::Topic;

fn host(args: &[&str]) -> (i32, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_host"))
        .args(args)
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        ),
    )
}

fn p(x: &Path) -> &str {
    x.to_str().unwrap()
}

#[test]
fn good_session_passes_and_inspect_reports_rates() {
    let dir = tempfile::tempdir().unwrap();
    let specs: Vec<SynthSpec> = (0..2)
        .map(|i| SynthSpec {
            episode: i,
            ..SynthSpec::default()
        })
        .collect();
    let s = synth::write_session(dir.path(), "s", &specs).unwrap();
    let (code, out) = host(&["validate", p(&s)]);
    assert_eq!(code, 0, "{out}");
    assert!(out.contains("3 checked, 0 failed"), "{out}");
    let (code, out) = host(&["inspect", "--json", p(&s.join("s_ep0000.mcap"))]);
    assert_eq!(code, 0, "{out}");
    let j: serde_json::Value = serde_json::from_str(&out).unwrap();
    let rate = |topic: &str| {
        j["channels"]
            .as_object()
            .unwrap()
            .values()
            .find(|c| c["topic"] == topic)
            .unwrap()["rate_hz"]
            .as_f64()
            .unwrap()
    };
    assert!((rate("/ati/wrench") - 800.0).abs() < 0.5);
    assert!((rate("/psm1/measured_js") - 100.0).abs() < 0.1);
    assert!((rate("/camera/left/image/compressed") - 30.0).abs() < 0.1);
    assert_eq!(j["metadata"]["forceact.episode"]["label"], "success");
    let (code, out) = host(&["inspect", p(&s.join("s_ep0001.mcap"))]);
    assert_eq!(code, 0);
    assert!(
        out.contains("/ati/wrench") && out.contains("800.00"),
        "{out}"
    );
}

#[test]
fn failures_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Missing right camera.
    synth::write_episode(
        &d.join("noright.mcap"),
        &SynthSpec {
            omit: vec![Topic::CameraRightCompressed],
            ..SynthSpec::default()
        },
    )
    .unwrap();
    let (code, out) = host(&["validate", p(&d.join("noright.mcap"))]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("missing stream: right camera"), "{out}");

    // Joints at 50 Hz.
    synth::write_episode(
        &d.join("slow.mcap"),
        &SynthSpec {
            joint_period_ns: 20_000_000,
            ..SynthSpec::default()
        },
    )
    .unwrap();
    let (code, out) = host(&["validate", p(&d.join("slow.mcap"))]);
    assert_eq!(code, 1, "{out}");
    assert!(
        out.contains("/psm1/measured_js: rate 50.00 Hz outside"),
        "{out}"
    );

    // Stereo: every right frame 15 ms late.
    synth::write_episode(
        &d.join("stereo.mcap"),
        &SynthSpec {
            late_right_every: 1,
            late_right_ns: 15_000_000,
            ..SynthSpec::default()
        },
    )
    .unwrap();
    let (code, out) = host(&["validate", p(&d.join("stereo.mcap"))]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("stereo pairing"), "{out}");

    // Unfinished.
    let full = std::fs::read(d.join("slow.mcap")).unwrap();
    std::fs::write(d.join("cut.mcap"), &full[..full.len() / 2]).unwrap();
    let (code, out) = host(&["validate", p(&d.join("cut.mcap"))]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("unfinished"), "{out}");

    // Foreign.
    std::fs::write(d.join("foreign.mcap"), b"PK\x03\x04 a zip file").unwrap();
    let (code, out) = host(&["validate", p(&d.join("foreign.mcap"))]);
    assert_eq!(code, 1, "{out}");
    assert!(
        out.contains("foreign.mcap") && out.contains("not an MCAP file"),
        "{out}"
    );

    // Time going backwards on /ati/wrench (written by hand).
    let f = std::fs::File::create(d.join("back.mcap")).unwrap();
    let mut w = mcap::WriteOptions::new()
        .profile("ros2")
        .create(std::io::BufWriter::new(f))
        .unwrap();
    let t = Topic::AtiWrench;
    let sid = w
        .add_schema(
            t.schema_name(),
            t.schema_encoding(),
            t.schema_text().as_bytes(),
        )
        .unwrap();
    let cid = w
        .add_channel(sid, t.name(), t.message_encoding(), &BTreeMap::new())
        .unwrap();
    for (i, ts) in [1_000u64, 2_000, 1_500, 3_000].into_iter().enumerate() {
        let m = WrenchStamped {
            header: Header {
                stamp: Time::from_ns(ts),
                frame_id: String::new(),
            },
            ..Default::default()
        };
        let data = schemas::cdr::to_vec(&m).unwrap();
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: cid,
                sequence: i as u32,
                log_time: ts,
                publish_time: ts,
            },
            &data,
        )
        .unwrap();
    }
    w.finish().unwrap();
    drop(w);
    let (code, out) = host(&["validate", p(&d.join("back.mcap"))]);
    assert_eq!(code, 1, "{out}");
    assert!(
        out.contains("/ati/wrench: log_time goes backwards 1 times"),
        "{out}"
    );
    assert!(out.contains("missing stream: PSM1"), "{out}");
}

#[test]
fn label_disagreeing_with_session_json_fails() {
    let dir = tempfile::tempdir().unwrap();
    let s = synth::write_session(
        dir.path(),
        "s",
        &[SynthSpec {
            label: Label::Failure,
            ..SynthSpec::default()
        }],
    )
    .unwrap();
    let idx_path = s.join(rec::SESSION_INDEX);
    let mut idx: rec::SessionIndex =
        serde_json::from_slice(&std::fs::read(&idx_path).unwrap()).unwrap();
    idx.episodes[0].label = Label::Success;
    idx.episodes.push(rec::EpisodeEntry {
        episode: 9,
        file: "s_ep0009.mcap".into(),
        ..idx.episodes[0].clone()
    });
    std::fs::write(&idx_path, serde_json::to_vec(&idx).unwrap()).unwrap();
    let (code, out) = host(&["validate", p(&s)]);
    assert_eq!(code, 1, "{out}");
    assert!(
        out.contains("label in session.json (success) differs from the file's (failure)"),
        "{out}"
    );
    assert!(out.contains("s_ep0009.mcap, which does not exist"), "{out}");
}

#[test]
fn streams_that_stop_early_fail_validation() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Each stopped at 1.0 s of a 4 s episode: over its own span its rate is perfect.
    for (name, topic) in [
        ("camera", Topic::CameraLeftCompressed),
        ("psm2", Topic::Psm2MeasuredJs),
        ("ft", Topic::AtiWrench),
    ] {
        let f = d.join(format!("{name}.mcap"));
        synth::write_episode(
            &f,
            &SynthSpec {
                duration_s: 4.0,
                stop_at_s: vec![(topic, 1.0)],
                ..SynthSpec::default()
            },
        )
        .unwrap();
        let (code, out) = host(&["validate", p(&f)]);
        assert_eq!(code, 1, "{name}: {out}");
        // From its first sample (within 21 ms of the start) to 1 s, of 4 s.
        let covers = format!("{}: covers 0.0", topic.name());
        assert!(
            out.contains(&covers) && out.contains(" s of the 4.00 s episode"),
            "{name}: {out}"
        );
        assert!(
            out.contains("-0.99 s") || out.contains("-1.00 s"),
            "{name}: {out}"
        );
    }
    // Stopping within the slack (0.5 s) still passes.
    let f = d.join("late.mcap");
    synth::write_episode(
        &f,
        &SynthSpec {
            duration_s: 4.0,
            stop_at_s: vec![(Topic::Psm2MeasuredJs, 3.7)],
            ..SynthSpec::default()
        },
    )
    .unwrap();
    let (code, out) = host(&["validate", p(&f)]);
    assert_eq!(code, 0, "{out}");
}

/// A linear read stops at the Data End record, so bytes appended after the footer, a
/// summary cut short or a summary whose CRC does not match once passed as "finished";
/// readers that seek to the footer from the end (the Python `mcap` library, the Rust
/// crate's `Summary::read`) refuse such files. Each is unfinished to `validate`, and
/// `recover` keeps every message and says the input was not whole (exit 3).
#[test]
fn files_that_do_not_end_in_a_valid_footer_are_unfinished() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let good = d.join("good.mcap");
    synth::write_episode(&good, &SynthSpec::default()).unwrap();
    let full = std::fs::read(&good).unwrap();
    assert!(mcap::Summary::read(&full).unwrap().is_some());
    let n = full.len();
    // The footer's summary_start: the 8 bytes after its opcode and length.
    let footer = n - 8 - 29;
    let summary_start =
        u64::from_le_bytes(full[footer + 9..footer + 17].try_into().unwrap()) as usize;
    assert!(summary_start > 8 && summary_start < footer);

    let mut junk = full.clone();
    junk.extend(b"appended by a careless copy\n");
    let cut = full[..n - 20].to_vec();
    let mut crc = full.clone();
    crc[summary_start + 12] ^= 0x40;
    for (name, bytes, why) in [
        ("junk", junk, "closing magic"),
        ("cut", cut, "closing magic"),
        ("crc", crc, "CRC"),
    ] {
        let f = d.join(format!("{name}.mcap"));
        std::fs::write(&f, &bytes).unwrap();
        let (code, out) = host(&["validate", p(&f)]);
        assert_eq!(code, 1, "{name}: {out}");
        assert!(
            out.contains("unfinished") && out.contains(why),
            "{name}: {out}"
        );

        let (code, out) = host(&["recover", p(&f)]);
        assert_eq!(code, 3, "{name}: not whole, so not 'nothing lost': {out}");
        let fixed = std::fs::read(d.join(format!("{name}.recovered.mcap"))).unwrap();
        assert!(mcap::Summary::read(&fixed).unwrap().is_some(), "{name}");
        assert_eq!(
            mcap::MessageStream::new(&fixed).unwrap().count(),
            mcap::MessageStream::new(&full).unwrap().count(),
            "{name}: every message is after the data, none lost"
        );
    }
    let (code, out) = host(&["validate", p(&good)]);
    assert_eq!(code, 0, "{out}");
}

/// daq writes what a device sent and never delivered as `device_lost:<topic>`; a
/// stream with 10 % lost failed nothing before. Now it fails above `--max-device-loss`
/// (2 % by default) and is a warning below it.
#[test]
fn device_loss_above_the_limit_fails_and_below_it_warns() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // 2 s at 800 Hz is 1,600 F/T samples; at 100 Hz, 200 joint samples.
    let heavy = d.join("heavy.mcap");
    synth::write_episode(
        &heavy,
        &SynthSpec {
            device_lost: vec![(Topic::AtiWrench, 178)],
            ..SynthSpec::default()
        },
    )
    .unwrap();
    let (code, out) = host(&["validate", p(&heavy)]);
    assert_eq!(code, 1, "{out}");
    assert!(
        out.contains("/ati/wrench: the device lost 178 samples") && out.contains("more than 2.0 %"),
        "{out}"
    );
    let (code, out) = host(&["validate", "--max-device-loss", "15", p(&heavy)]);
    assert_eq!(code, 0, "a looser limit passes it: {out}");

    let light = d.join("light.mcap");
    synth::write_episode(
        &light,
        &SynthSpec {
            device_lost: vec![(Topic::Psm1MeasuredJs, 2)],
            ..SynthSpec::default()
        },
    )
    .unwrap();
    let (code, out) = host(&["validate", p(&light)]);
    assert_eq!(code, 0, "{out}");
    assert!(
        out.contains("/psm1/measured_js: the device lost 2 samples"),
        "{out}"
    );
}

/// An episode the recorder ended itself (low disk) is named as cut short.
#[test]
fn an_episode_ended_by_low_disk_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("low.mcap");
    synth::write_episode(
        &f,
        &SynthSpec {
            ended_by: rec::EndedBy::LowDisk,
            ..SynthSpec::default()
        },
    )
    .unwrap();
    let (code, out) = host(&["validate", p(&f)]);
    assert_eq!(code, 0, "{out}");
    assert!(
        out.contains("the recorder ended this episode itself (low_disk)"),
        "{out}"
    );
}

/// A rig with one PSM (its rig file, kept in the recording, has one `[[psm]]`) records
/// no topic of the other arm: validate does not ask for it. The same recording from a
/// rig with both arms, or from a writer that kept no rig file, lacks PSM2 and fails.
#[test]
fn a_one_psm_rig_is_valid_without_the_other_arm() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let rig = |arms: &[&str]| -> String {
        arms.iter()
            .map(|a| format!("[[psm]]\narm = \"{a}\"\nlocal = \"127.0.0.1:48051\"\n"))
            .collect::<String>()
    };
    for (name, rig_toml, ok) in [
        ("one_psm_rig.mcap", Some(rig(&["PSM1"])), true),
        ("two_psm_rig.mcap", Some(rig(&["PSM1", "PSM2"])), false),
        ("no_rig.mcap", None, false),
    ] {
        synth::write_episode(
            &d.join(name),
            &SynthSpec {
                omit: vec![Topic::Psm2MeasuredJs, Topic::Psm2SetpointJs],
                rig_toml,
                ..SynthSpec::default()
            },
        )
        .unwrap();
        let (code, out) = host(&["validate", p(&d.join(name))]);
        if ok {
            assert_eq!(code, 0, "{name}: {out}");
            assert!(!out.contains("PSM2"), "{name}: {out}");
        } else {
            assert_ne!(code, 0, "{name}: {out}");
            assert!(
                out.contains("missing stream: PSM2 (/psm2/measured_js)"),
                "{name}: {out}"
            );
        }
    }
}
