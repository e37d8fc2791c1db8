//! ROS 2 side of `schemas`: CDR bytes derived by hand, round trips of every message,
//! schema texts in rosbag2 form, the topic table and the record conversions.

use schemas::cdr::{self, CdrError};
use schemas::clock::WallOffset;
use schemas::convert::{self, FrameError, FrameMessage, RdtCounters};
use schemas::msgs::builtin_interfaces::Time;
use schemas::msgs::diagnostic_msgs::{DiagnosticArray, DiagnosticStatus, KeyValue};
use schemas::msgs::forceact_msgs::{ArmState, AtiStatus, CommandSent, EpisodeEvent};
use schemas::msgs::geometry_msgs::{Vector3, Wrench, WrenchStamped};
use schemas::msgs::sensor_msgs::{CompressedImage, Image, JointState};
use schemas::msgs::std_msgs::Header;
use schemas::msgs::RosMessage;
use schemas::ros2msg;
use schemas::samples;
use schemas::Topic;
use serde::{de::DeserializeOwned, Serialize};
use std::fmt::Debug;

fn header(sec: i32, nanosec: u32, frame_id: &str) -> Header {
    Header {
        stamp: Time { sec, nanosec },
        frame_id: frame_id.to_owned(),
    }
}

// ---------------------------------------------------------------------------------------
// Exact bytes, derived by hand from the CDR rules (XCDR1 / CORBA CDR, little-endian):
// primitives aligned to their size, counted from the first byte after the 4-byte
// encapsulation header; strings = uint32 length including the NUL, bytes, NUL;
// sequences = uint32 count then the elements; padding bytes are 0.
// Offsets in the comments are BODY offsets (add 4 for the offset in the buffer).
// ---------------------------------------------------------------------------------------

#[test]
fn wrench_stamped_exact_bytes() {
    let msg = WrenchStamped {
        header: header(1_700_000_000, 123_456_789, "ati_ft"),
        wrench: Wrench {
            force: Vector3 {
                x: 1.0,
                y: 2.0,
                z: 3.0,
            },
            torque: Vector3 {
                x: -0.5,
                y: 4.0,
                z: 0.25,
            },
        },
    };
    let mut expected: Vec<u8> = Vec::new();
    // encapsulation header: representation id CDR_LE = 00 01, options 00 00
    expected.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
    // body 0..4: header.stamp.sec = 1_700_000_000 = 0x6553F100 as int32 LE
    expected.extend_from_slice(&[0x00, 0xF1, 0x53, 0x65]);
    // body 4..8: header.stamp.nanosec = 123_456_789 = 0x075BCD15 as uint32 LE
    expected.extend_from_slice(&[0x15, 0xCD, 0x5B, 0x07]);
    // body 8..12: frame_id length = 7 ("ati_ft" + NUL) as uint32 LE (8 is 4-aligned)
    expected.extend_from_slice(&[0x07, 0x00, 0x00, 0x00]);
    // body 12..19: 'a' 't' 'i' '_' 'f' 't' NUL
    expected.extend_from_slice(&[0x61, 0x74, 0x69, 0x5F, 0x66, 0x74, 0x00]);
    // body 19..24: 5 padding bytes, so that the first float64 starts 8-aligned at 24
    expected.extend_from_slice(&[0x00; 5]);
    // body 24..32: force.x = 1.0 = 0x3FF0000000000000 as float64 LE
    expected.extend_from_slice(&[0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xF0, 0x3F]);
    // body 32..40: force.y = 2.0 = 0x4000000000000000
    expected.extend_from_slice(&[0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x40]);
    // body 40..48: force.z = 3.0 = 0x4008000000000000
    expected.extend_from_slice(&[0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x08, 0x40]);
    // body 48..56: torque.x = -0.5 = 0xBFE0000000000000
    expected.extend_from_slice(&[0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xE0, 0xBF]);
    // body 56..64: torque.y = 4.0 = 0x4010000000000000
    expected.extend_from_slice(&[0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x10, 0x40]);
    // body 64..72: torque.z = 0.25 = 0x3FD0000000000000
    expected.extend_from_slice(&[0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xD0, 0x3F]);
    assert_eq!(expected.len(), 4 + 72);

    let mut out = Vec::new();
    cdr::encode(&msg, &mut out).unwrap();
    assert_eq!(out, expected);
    assert_eq!(cdr::decode::<WrenchStamped>(&expected).unwrap(), msg);
}

#[test]
fn joint_state_exact_bytes() {
    let msg = JointState {
        header: header(1, 2, ""),
        name: vec!["outer_yaw".into(), "outer_insertion".into()],
        position: vec![0.5, -1.0],
        velocity: vec![2.0],
        effort: vec![],
    };
    let mut expected: Vec<u8> = Vec::new();
    // encapsulation header: CDR_LE, options 0
    expected.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
    // body 0..4: header.stamp.sec = 1 as int32 LE
    expected.extend_from_slice(&[0x01, 0x00, 0x00, 0x00]);
    // body 4..8: header.stamp.nanosec = 2 as uint32 LE
    expected.extend_from_slice(&[0x02, 0x00, 0x00, 0x00]);
    // body 8..12: frame_id length = 1 (empty string: only the NUL)
    expected.extend_from_slice(&[0x01, 0x00, 0x00, 0x00]);
    // body 12..13: NUL
    expected.push(0x00);
    // body 13..16: 3 padding bytes, the next uint32 (name count) must be 4-aligned
    expected.extend_from_slice(&[0x00; 3]);
    // body 16..20: name count = 2
    expected.extend_from_slice(&[0x02, 0x00, 0x00, 0x00]);
    // body 20..24: name[0] length = 10 ("outer_yaw" + NUL)
    expected.extend_from_slice(&[0x0A, 0x00, 0x00, 0x00]);
    // body 24..34: "outer_yaw" NUL
    expected.extend_from_slice(b"outer_yaw\0");
    // body 34..36: 2 padding bytes, name[1]'s length must be 4-aligned (36)
    expected.extend_from_slice(&[0x00; 2]);
    // body 36..40: name[1] length = 16 ("outer_insertion" + NUL)
    expected.extend_from_slice(&[0x10, 0x00, 0x00, 0x00]);
    // body 40..56: "outer_insertion" NUL (56 is already 4-aligned: no padding)
    expected.extend_from_slice(b"outer_insertion\0");
    // body 56..60: position count = 2
    expected.extend_from_slice(&[0x02, 0x00, 0x00, 0x00]);
    // body 60..64: 4 padding bytes, float64 elements must start 8-aligned (64)
    expected.extend_from_slice(&[0x00; 4]);
    // body 64..72: position[0] = 0.5 = 0x3FE0000000000000 as float64 LE
    expected.extend_from_slice(&[0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xE0, 0x3F]);
    // body 72..80: position[1] = -1.0 = 0xBFF0000000000000
    expected.extend_from_slice(&[0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xF0, 0xBF]);
    // body 80..84: velocity count = 1
    expected.extend_from_slice(&[0x01, 0x00, 0x00, 0x00]);
    // body 84..88: 4 padding bytes to 8-align velocity[0]
    expected.extend_from_slice(&[0x00; 4]);
    // body 88..96: velocity[0] = 2.0 = 0x4000000000000000
    expected.extend_from_slice(&[0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x40]);
    // body 96..100: effort count = 0 (no elements, so no padding after it)
    expected.extend_from_slice(&[0x00, 0x00, 0x00, 0x00]);
    assert_eq!(expected.len(), 4 + 100);

    let mut out = Vec::new();
    cdr::encode(&msg, &mut out).unwrap();
    assert_eq!(out, expected);
    assert_eq!(cdr::decode::<JointState>(&expected).unwrap(), msg);
}

#[test]
fn big_endian_payload_decodes() {
    // CDR_BE header, then sec = 1 and nanosec = 2 as big-endian uint32s.
    let payload = [0x00, 0x00, 0x00, 0x00, 0, 0, 0, 1, 0, 0, 0, 2];
    assert_eq!(
        cdr::decode::<Time>(&payload).unwrap(),
        Time { sec: 1, nanosec: 2 }
    );
}

// ---------------------------------------------------------------------------------------
// Decode errors.
// ---------------------------------------------------------------------------------------

#[test]
fn decode_rejects_short_truncated_and_unknown() {
    let msg = WrenchStamped {
        header: header(5, 6, "ati_ft"),
        ..Default::default()
    };
    let bytes = cdr::to_vec(&msg).unwrap();

    // Shorter than the encapsulation header.
    for len in 0..4 {
        let err = cdr::decode::<WrenchStamped>(&bytes[..len]).unwrap_err();
        assert!(
            matches!(err, CdrError::TooShort { len: l } if l == len),
            "{err}"
        );
        assert!(err.to_string().contains("too short"), "{err}");
    }

    // Header fine, body cut in the middle of the wrench.
    let err = cdr::decode::<WrenchStamped>(&bytes[..40]).unwrap_err();
    assert!(
        matches!(err, CdrError::Body(cdr_encoding::Error::Eof)),
        "{err:?}"
    );
    assert!(err.to_string().contains("end of input"), "{err}");

    // Representation ids other than plain CDR: PL_CDR_LE (0x0003), CDR2_LE (0x0007).
    for id in [0x0003u16, 0x0007] {
        let mut bad = bytes.clone();
        bad[..2].copy_from_slice(&id.to_be_bytes());
        let err = cdr::decode::<WrenchStamped>(&bad).unwrap_err();
        assert!(
            matches!(err, CdrError::UnknownRepresentation { id: i } if i == id),
            "{err:?}"
        );
        assert!(err.to_string().contains(&format!("{id:#06x}")), "{err}");
    }
}

#[test]
fn encode_reuses_the_callers_buffer() {
    let mut out = Vec::with_capacity(256);
    let ptr = out.as_ptr();
    let a = WrenchStamped {
        header: header(1, 2, "ati_ft"),
        ..Default::default()
    };
    cdr::encode(&a, &mut out).unwrap();
    let first = out.clone();
    cdr::encode(&a, &mut out).unwrap();
    assert_eq!(out, first, "encode replaces, it does not append");
    assert_eq!(
        out.as_ptr(),
        ptr,
        "no reallocation while the capacity suffices"
    );
    assert_eq!(out.capacity(), 256);

    // encode_append keeps alignment relative to its own payload start.
    let mut two = Vec::new();
    cdr::encode_append(&a, &mut two).unwrap();
    two.push(0xAA); // misalign the second payload on purpose
    cdr::encode_append(&a, &mut two).unwrap();
    assert_eq!(&two[first.len() + 1..], &first[..]);
}

// ---------------------------------------------------------------------------------------
// Round trips of every message type.
// ---------------------------------------------------------------------------------------

fn round_trip<T: Serialize + DeserializeOwned + PartialEq + Debug + RosMessage>(msg: T) {
    let bytes = cdr::to_vec(&msg).unwrap();
    assert_eq!(&bytes[..4], &cdr::HEADER_LE);
    let back: T = cdr::decode(&bytes).unwrap();
    assert_eq!(back, msg, "{}", T::TYPE_NAME);
    assert!(
        ros2msg::schema_text(T::TYPE_NAME).is_some(),
        "{}",
        T::TYPE_NAME
    );
}

#[test]
fn every_message_round_trips() {
    round_trip(Time {
        sec: -3,
        nanosec: 999_999_999,
    });
    round_trip(header(7, 8, "camera_left_optical"));
    round_trip(Vector3 {
        x: 1.5,
        y: -2.5,
        z: f64::MAX,
    });
    round_trip(Wrench {
        force: [1.0, 2.0, 3.0].into(),
        torque: [4.0, 5.0, 6.0].into(),
    });
    round_trip(WrenchStamped {
        header: header(1, 2, "x"),
        wrench: Wrench {
            force: [0.1, 0.2, 0.3].into(),
            torque: [0.4, 0.5, 0.6].into(),
        },
    });
    round_trip(JointState {
        header: header(1, 2, ""),
        name: samples::PSM_JOINT_NAMES
            .iter()
            .map(|s| s.to_string())
            .collect(),
        position: vec![0.1; 7],
        velocity: vec![0.2; 7],
        effort: vec![0.3; 7],
    });
    round_trip(JointState::default());
    round_trip(CompressedImage {
        header: header(3, 4, "cam"),
        format: "jpeg".into(),
        data: vec![0xFF, 0xD8, 0xFF, 0xE0, 1, 2, 3],
    });
    round_trip(Image {
        header: header(3, 4, "cam"),
        height: 2,
        width: 3,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: 9,
        data: (0..18).collect(),
    });
    round_trip(KeyValue::new("lost", 3));
    let status = DiagnosticStatus {
        level: DiagnosticStatus::WARN,
        name: "daq: ati".into(),
        message: "3 samples lost".into(),
        hardware_id: "ati-netft-192.168.1.1".into(),
        values: vec![KeyValue::new("lost", 3), KeyValue::new("rate_hz", 800.0)],
    };
    round_trip(status.clone());
    round_trip(DiagnosticArray {
        header: header(9, 10, ""),
        status: vec![status.clone(), DiagnosticStatus::default()],
    });
    round_trip(AtiStatus {
        header: header(1, 1, "ati_ft"),
        rdt_sequence: 10,
        ft_sequence: 20,
        status: 0x8000_0000,
        lost: 1,
        duplicated: 2,
        out_of_order: u64::MAX,
    });
    round_trip(EpisodeEvent {
        header: header(1, 1, ""),
        episode: 4,
        event: "start".into(),
    });
    round_trip(ArmState {
        header: header(1, 1, ""),
        arm: "PSM1".into(),
        operating_state: "ENABLED".into(),
        is_homed: true,
        is_busy: false,
    });
    round_trip(CommandSent {
        header: header(1, 1, ""),
        arm: "PSM2".into(),
        command: "servo_jp".into(),
        seq: 42,
        position: vec![0.0, 0.1, 0.12, 0.3, 0.4, 0.5, 0.6],
        inference_ns: 12_345_678,
        deadline_misses: 1,
    });
}

#[test]
fn borrowed_images_encode_like_owned() {
    let wall = WallOffset {
        offset_ns: 0,
        uncertainty_ns: 0,
    };
    let jpeg = [0xFF, 0xD8, 0xFF, 0xD9];
    let meta = samples::FrameMeta {
        t_mono_ns: 1_000_000_123,
        width: 2,
        height: 1,
        encoding: samples::FrameEncoding::Jpeg as u32,
        ..Default::default()
    };
    let FrameMessage::Compressed(c) = convert::frame_message(&meta, &jpeg, "cam", wall).unwrap()
    else {
        panic!("jpeg must be compressed")
    };
    assert_eq!(
        cdr::to_vec(&c).unwrap(),
        cdr::to_vec(&c.into_owned()).unwrap()
    );
    let owned: CompressedImage = cdr::decode(&cdr::to_vec(&c).unwrap()).unwrap();
    assert_eq!(owned.format, "jpeg");
    assert_eq!(owned.data, jpeg);
    assert_eq!(
        owned.header.stamp,
        Time {
            sec: 1,
            nanosec: 123
        }
    );

    let yuyv = [1u8, 2, 3, 4];
    let meta = samples::FrameMeta {
        encoding: samples::FrameEncoding::Yuyv as u32,
        ..meta
    };
    let FrameMessage::Raw(r) = convert::frame_message(&meta, &yuyv, "cam", wall).unwrap() else {
        panic!("yuyv must be raw")
    };
    assert_eq!(
        cdr::to_vec(&r).unwrap(),
        cdr::to_vec(&r.into_owned()).unwrap()
    );
    assert_eq!(
        (r.encoding, r.step, r.width, r.height),
        ("yuv422_yuy2", 4, 2, 1)
    );

    let rgb = [0u8; 6];
    let meta = samples::FrameMeta {
        encoding: samples::FrameEncoding::Rgb8 as u32,
        ..meta
    };
    let FrameMessage::Raw(r) = convert::frame_message(&meta, &rgb, "cam", wall).unwrap() else {
        panic!("rgb8 must be raw")
    };
    assert_eq!((r.encoding, r.step), ("rgb8", 6));
    assert_eq!(
        convert::frame_message(&meta, &rgb[..5], "cam", wall),
        Err(FrameError::WrongSize {
            width: 2,
            height: 1,
            expected: 6,
            got: 5
        })
    );
    let meta = samples::FrameMeta {
        encoding: 9,
        ..meta
    };
    assert_eq!(
        convert::frame_message(&meta, &rgb, "cam", wall),
        Err(FrameError::UnknownEncoding(9))
    );
}

// ---------------------------------------------------------------------------------------
// Schema texts.
// ---------------------------------------------------------------------------------------

const EQ80: &str =
    "================================================================================";

#[test]
fn wrench_stamped_schema_text_in_rosbag2_form() {
    assert_eq!(EQ80.len(), 80);
    assert!(EQ80.bytes().all(|b| b == b'='));
    assert_eq!(ros2msg::DELIMITER, EQ80);
    // rosbag2's get_full_text: depth first, each type's dependencies in sorted order
    // (a std::set): geometry_msgs/Wrench < std_msgs/Header.
    let expected = format!(
        "std_msgs/Header header\nWrench wrench\n\
         \n{EQ80}\nMSG: geometry_msgs/Wrench\nVector3  force\nVector3  torque\n\
         \n{EQ80}\nMSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n\
         \n{EQ80}\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n\
         \n{EQ80}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    );
    let text = ros2msg::schema_text("geometry_msgs/msg/WrenchStamped").unwrap();
    assert_eq!(text, expected);
    assert_eq!(Topic::AtiWrench.schema_text(), expected);
    assert_eq!(
        ros2msg::schema_text("geometry_msgs/WrenchStamped").unwrap(),
        expected
    );

    let mut deps: Vec<&str> = text
        .lines()
        .filter_map(|l| l.strip_prefix("MSG: "))
        .collect();
    deps.sort();
    assert_eq!(
        deps,
        [
            "builtin_interfaces/Time",
            "geometry_msgs/Vector3",
            "geometry_msgs/Wrench",
            "std_msgs/Header"
        ]
    );
    assert_eq!(text.matches(EQ80).count(), 4);
}

#[test]
fn every_schema_lists_each_dependency_once_and_only_known_types() {
    for (name, _) in ros2msg::DEFINITIONS {
        let text = ros2msg::schema_text(name).unwrap();
        let deps: Vec<&str> = text
            .lines()
            .filter_map(|l| l.strip_prefix("MSG: "))
            .collect();
        for d in &deps {
            assert!(!d.contains("/msg/"), "{name}: {d}");
            assert_eq!(deps.iter().filter(|x| *x == d).count(), 1, "{name}: {d}");
            assert!(ros2msg::definition(d).is_some(), "{name}: {d}");
        }
        // Every delimiter line is exactly 80 '=' and is followed by a MSG: line.
        let lines: Vec<&str> = text.lines().collect();
        for (i, l) in lines.iter().enumerate() {
            if l.starts_with('=') {
                assert_eq!(*l, EQ80);
                assert!(lines[i + 1].starts_with("MSG: "));
            }
        }
    }
    let diag = ros2msg::schema_text("diagnostic_msgs/msg/DiagnosticArray").unwrap();
    for d in [
        "MSG: diagnostic_msgs/DiagnosticStatus",
        "MSG: diagnostic_msgs/KeyValue",
        "MSG: std_msgs/Header",
        "MSG: builtin_interfaces/Time",
    ] {
        assert!(diag.contains(d), "{d}");
    }
    let own = ros2msg::schema_text("forceact_msgs/msg/CommandSent").unwrap();
    assert!(own.starts_with(ros2msg::COMMAND_SENT));
    assert!(own.contains("MSG: std_msgs/Header\n"));
    assert_eq!(own.matches(EQ80).count(), 2, "Header and Time only");
    assert!(ros2msg::schema_text("nope_msgs/msg/Nope").is_none());
}

#[test]
fn own_msg_files_declare_the_struct_fields_in_order() {
    // Field lines of the .msg files (comments and constants skipped) against the serde
    // structs' declared order.
    fn fields(text: &str) -> Vec<(String, String)> {
        text.lines()
            .map(|l| l.split('#').next().unwrap().trim())
            .filter(|l| !l.is_empty() && !l.contains('='))
            .map(|l| {
                let mut it = l.split_whitespace();
                (it.next().unwrap().into(), it.next().unwrap().into())
            })
            .collect()
    }
    let h = ("std_msgs/Header".to_string(), "header".to_string());
    let f = |v: &[(&str, &str)]| -> Vec<(String, String)> {
        std::iter::once(h.clone())
            .chain(v.iter().map(|(a, b)| (a.to_string(), b.to_string())))
            .collect()
    };
    assert_eq!(
        fields(ros2msg::ATI_STATUS),
        f(&[
            ("uint32", "rdt_sequence"),
            ("uint32", "ft_sequence"),
            ("uint32", "status"),
            ("uint64", "lost"),
            ("uint64", "duplicated"),
            ("uint64", "out_of_order"),
        ])
    );
    assert_eq!(
        fields(ros2msg::EPISODE_EVENT),
        f(&[("uint32", "episode"), ("string", "event")])
    );
    assert_eq!(
        fields(ros2msg::ARM_STATE),
        f(&[
            ("string", "arm"),
            ("string", "operating_state"),
            ("bool", "is_homed"),
            ("bool", "is_busy"),
        ])
    );
    assert_eq!(
        fields(ros2msg::COMMAND_SENT),
        f(&[
            ("string", "arm"),
            ("string", "command"),
            ("uint64", "seq"),
            ("float64[]", "position"),
            ("uint64", "inference_ns"),
            ("uint32", "deadline_misses"),
        ])
    );
    // And the encoded size agrees with those types: header (4+4+4+1 -> 13, pad to 16),
    // arm "PSM1" (4+5 -> 25, pad 28), command "hold" (4+5 -> 37, pad to 40), seq 40..48,
    // position count 48..52 (empty), inference_ns pad to 56..64, misses 64..68.
    let c = CommandSent {
        header: header(0, 0, ""),
        arm: "PSM1".into(),
        command: "hold".into(),
        ..Default::default()
    };
    assert_eq!(cdr::to_vec(&c).unwrap().len(), 4 + 68);
}

// ---------------------------------------------------------------------------------------
// Topic table.
// ---------------------------------------------------------------------------------------

#[test]
fn topic_table_is_complete_and_consistent() {
    let names: Vec<&str> = Topic::ALL.iter().map(|t| t.name()).collect();
    for required in [
        "/ati/wrench",
        "/ati/status",
        "/psm1/measured_js",
        "/psm2/measured_js",
        "/psm1/setpoint_js",
        "/psm2/setpoint_js",
        "/psm1/operating_state",
        "/psm2/operating_state",
        "/camera/left/image/compressed",
        "/camera/right/image/compressed",
        "/episode",
        "/psm1/servo_jp",
        "/psm2/servo_jp",
        "/diagnostics",
    ] {
        assert!(names.contains(&required), "{required}");
    }
    for (i, t) in Topic::ALL.iter().enumerate() {
        assert_eq!(Topic::from_name(t.name()), Some(*t));
        assert!(
            !names[i + 1..].contains(&t.name()),
            "duplicate {}",
            t.name()
        );
        assert!(t.schema_name().contains("/msg/"));
        assert!(t
            .schema_text()
            .starts_with(ros2msg::definition(t.schema_name()).unwrap()));
        assert_eq!(t.schema_encoding(), "ros2msg");
        assert_eq!(t.message_encoding(), "cdr");
        let md = t.channel_metadata();
        assert_eq!(
            md.get("offered_qos_profiles").map(String::as_str),
            Some(schemas::topics::QOS_PROFILES)
        );
    }
    assert_eq!(Topic::AtiWrench.schema_name(), WrenchStamped::TYPE_NAME);
    assert_eq!(
        Topic::Psm2SetpointJs.schema_name(),
        "sensor_msgs/msg/JointState"
    );
    assert_eq!(
        Topic::Psm1ServoJp.schema_name(),
        "forceact_msgs/msg/CommandSent"
    );
    assert_eq!(
        Topic::joints(samples::Arm::Psm2, samples::JointKind::Setpoint),
        Topic::Psm2SetpointJs
    );
    assert_eq!(
        Topic::camera(samples::Eye::Right, true).name(),
        "/camera/right/image/compressed"
    );
}

#[test]
fn qos_profiles_have_rosbag2s_keys_in_order() {
    for q in [
        schemas::topics::QOS_PROFILES,
        schemas::topics::QOS_PROFILES_V9,
    ] {
        let keys: Vec<&str> = q
            .lines()
            .map(|l| l.trim_start_matches("- ").trim_start())
            .filter_map(|l| l.split(':').next())
            .collect();
        assert_eq!(
            keys,
            [
                "history",
                "depth",
                "reliability",
                "durability",
                "deadline",
                "sec",
                "nsec",
                "lifespan",
                "sec",
                "nsec",
                "liveliness",
                "liveliness_lease_duration",
                "sec",
                "nsec",
                "avoid_ros_namespace_conventions"
            ]
        );
        assert!(q.starts_with("- history: "));
        assert!(
            !q.ends_with('\n'),
            "yaml-cpp's Dump adds no trailing newline"
        );
        // Nested maps indented by 4, top-level keys by 2 (yaml-cpp block style).
        assert!(q.contains("\n  deadline:\n    sec: 9223372036\n    nsec: 854775807\n"));
    }
}

// ---------------------------------------------------------------------------------------
// Conversions.
// ---------------------------------------------------------------------------------------

fn wall() -> WallOffset {
    WallOffset {
        offset_ns: 1_700_000_000_000_000_000,
        uncertainty_ns: 10,
    }
}

#[test]
fn wrench_and_status_conversions() {
    let s = samples::WrenchSample {
        t_mono_ns: 5_250_000_000,
        force: [1.0, 2.0, 3.0],
        torque: [0.1, 0.2, 0.3],
        rdt_sequence: 7,
        ft_sequence: 70,
        status: 0,
        index_in_datagram: 0,
    };
    let m = convert::wrench_stamped(&s, "ati_ft", wall());
    let wall_ns = wall().to_wall_ns(s.t_mono_ns);
    assert_eq!(m.header.stamp, Time::from_ns(wall_ns));
    assert_eq!(
        m.header.stamp,
        Time {
            sec: 1_700_000_005,
            nanosec: 250_000_000
        }
    );
    assert_eq!(m.header.stamp.to_ns(), wall_ns);
    assert_eq!(m.header.frame_id, "ati_ft");
    assert_eq!(
        m.wrench.force,
        Vector3 {
            x: 1.0,
            y: 2.0,
            z: 3.0
        }
    );
    assert_eq!(
        m.wrench.torque,
        Vector3 {
            x: 0.1,
            y: 0.2,
            z: 0.3
        }
    );

    let mut reused = m.clone();
    let s2 = samples::WrenchSample {
        t_mono_ns: 6_000_000_000,
        ..s
    };
    let cap = reused.header.frame_id.capacity();
    convert::wrench_stamped_into(&mut reused, &s2, "ati_ft", wall());
    assert_eq!(reused, convert::wrench_stamped(&s2, "ati_ft", wall()));
    assert_eq!(reused.header.frame_id.capacity(), cap);

    let st = convert::ati_status(
        &s,
        RdtCounters {
            lost: 1,
            duplicated: 2,
            out_of_order: 3,
        },
        "ati_ft",
        wall(),
    );
    assert_eq!(
        (
            st.rdt_sequence,
            st.ft_sequence,
            st.lost,
            st.duplicated,
            st.out_of_order
        ),
        (7, 70, 1, 2, 3)
    );
    assert_eq!(st.header, m.header);
}

#[test]
fn joint_state_conversion() {
    let mut s = samples::JointSample {
        t_mono_ns: 1,
        kind: samples::JointKind::Measured as u32,
        valid: 1,
        ..Default::default()
    };
    for i in 0..samples::PSM_JOINTS {
        s.position[i] = i as f64;
        s.velocity[i] = 10.0 + i as f64;
        s.effort[i] = 20.0 + i as f64;
    }
    let m = convert::joint_state(&s, wall());
    assert_eq!(m.name, samples::PSM_JOINT_NAMES);
    assert_eq!(m.position, s.position);
    assert_eq!(m.velocity, s.velocity);
    assert_eq!(m.effort, s.effort);
    assert_eq!(m.header.frame_id, "");
    let mut reused = m.clone();
    let name_ptr = reused.name[0].as_ptr();
    convert::joint_state_into(&mut reused, &s, wall());
    assert_eq!(reused, m);
    assert_eq!(reused.name[0].as_ptr(), name_ptr, "names are not rebuilt");
    round_trip(m);
}

#[test]
fn event_arm_and_command_conversions() {
    let e = samples::EpisodeEvent {
        t_mono_ns: 2,
        episode: 3,
        kind: samples::EpisodeEventKind::LabelFailure as u32,
    };
    let m = convert::episode_event(&e, wall());
    assert_eq!((m.episode, m.event.as_str()), (3, "failure"));
    let unknown = samples::EpisodeEvent { kind: 77, ..e };
    assert_eq!(convert::episode_event(&unknown, wall()).event, "unknown");

    let a = samples::ArmStateSample {
        t_mono_ns: 2,
        state: samples::OperatingState::Fault as u32,
        is_homed: 1,
        is_busy: 0,
        valid: 1,
    };
    let m = convert::arm_state(&a, samples::Arm::Psm2, wall());
    assert_eq!(
        (
            m.arm.as_str(),
            m.operating_state.as_str(),
            m.is_homed,
            m.is_busy
        ),
        ("PSM2", "FAULT", true, false)
    );
    let a0 = samples::ArmStateSample { state: 0, ..a };
    assert_eq!(
        convert::arm_state(&a0, samples::Arm::Psm1, wall()).operating_state,
        "UNKNOWN"
    );

    let c = samples::CommandSample {
        t_mono_ns: 3,
        seq: 9,
        position: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7],
        arm: samples::Arm::Psm1 as u32,
        kind: samples::CommandKind::ServoJp as u32,
        inference_ns: 1234,
        deadline_misses: 2,
        _reserved: 0,
    };
    let m = convert::command_sent(&c, wall());
    assert_eq!(
        (
            m.arm.as_str(),
            m.command.as_str(),
            m.seq,
            m.inference_ns,
            m.deadline_misses
        ),
        ("PSM1", "servo_jp", 9, 1234, 2)
    );
    assert_eq!(m.position, c.position);
    assert_eq!(m.header.stamp, convert::stamp(3, wall()));
    let hold = samples::CommandSample {
        kind: samples::CommandKind::Hold as u32,
        ..c
    };
    let m = convert::command_sent(&hold, wall());
    assert_eq!(m.command, "hold");
    assert!(m.position.is_empty());
    let mv = samples::CommandSample {
        kind: samples::CommandKind::MoveJp as u32,
        ..c
    };
    assert_eq!(convert::command_sent(&mv, wall()).command, "move_jp");

    let d = convert::diagnostic_status(
        DiagnosticStatus::ERROR,
        "daq: psm1",
        "no data",
        "dvrk-psm1",
        [("age_ms".to_string(), "1500".to_string())],
    );
    assert_eq!(d.level, 2);
    assert_eq!(d.values, [KeyValue::new("age_ms", 1500)]);
}
