//! Every parser of what gatelight reads from outside, fed mutations of a valid input
//! (bytes flipped, dropped, inserted, the file cut short) and arbitrary bytes: none may
//! panic, and each error names the file it read. Seeded (proptest's ChaCha stream of a
//! fixed seed), so a run is the same every time; the seeds are the shipped files and a
//! small recording rendered for the test.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::common::*;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed, TestRunner};

/// Cases per parser: enough to reach past the first bytes of every file, few enough for
/// CI (the whole file runs in seconds).
const CASES: u32 = 192;

fn runner() -> TestRunner {
    TestRunner::new(Config {
        cases: CASES,
        rng_seed: RngSeed::Fixed(0x6761_7465),
        failure_persistence: None,
        ..Config::default()
    })
}

/// A valid input changed by a few edits, the file cut short, or arbitrary bytes.
fn mutations(seed: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let edits = prop::collection::vec((any::<prop::sample::Index>(), 0u8..4, any::<u8>()), 1..6);
    let edited = edits.prop_map(move |edits| {
        let mut b = seed.clone();
        for (at, op, byte) in edits {
            if b.is_empty() {
                b.push(byte);
                continue;
            }
            let i = at.index(b.len());
            match op {
                0 => b[i] ^= byte | 1,
                1 => {
                    b.remove(i);
                }
                2 => b.insert(i, byte),
                _ => b.truncate(i),
            }
        }
        b
    });
    prop_oneof![4 => edited, 1 => prop::collection::vec(any::<u8>(), 0..256)]
}

/// Runs `parse` on every mutation of `seed` written to `file`; an error must name the
/// file.
fn fuzz_file(seed: &[u8], file: &str, parse: impl Fn(&Path) -> Result<(), String>) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(file);
    let refused = std::cell::Cell::new(0);
    runner()
        .run(&mutations(seed.to_vec()), |bytes| {
            std::fs::write(&path, &bytes).unwrap();
            if let Err(e) = parse(&path) {
                refused.set(refused.get() + 1);
                prop_assert!(e.contains(file), "the error does not name {file}: {e}");
            }
            Ok(())
        })
        .unwrap();
    eprintln!("{file}: {CASES} inputs, {} refused", refused.get());
}

/// A 3-frame recording of 160x120 frames, for the sequence's files.
fn recording() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("gatelight-fuzz-{}", std::process::id()));
        ok(&[
            "synth",
            "--out",
            path_str(&dir),
            "--samples",
            "3",
            "--levels",
            "100",
            "--seed",
            "3",
            "--width",
            "160",
            "--height",
            "120",
            "--frame-rate",
            "30",
            "--clip-frames",
            "3",
        ]);
        ok(&["label", path_str(&dir.join("light-100"))]);
        dir.join("light-100")
    })
}

/// A copy of the recording `rec` in `dir/seq`.
fn copy_of(rec: &Path, dir: &Path) -> PathBuf {
    let copy = dir.join("seq");
    std::fs::create_dir_all(copy.join("frames")).unwrap();
    for f in ["sequence.toml", "poses.csv", "gates.csv", "labels.jsonl"] {
        std::fs::copy(rec.join(f), copy.join(f)).unwrap();
    }
    for f in std::fs::read_dir(rec.join("frames")).unwrap().flatten() {
        std::fs::copy(f.path(), copy.join("frames").join(f.file_name())).unwrap();
    }
    copy
}

/// With `GATELIGHT_FUZZ_SEEDS=DIR`, writes `bytes` (after the byte `pick` where the
/// cargo-fuzz target's first byte picks a case) to DIR/TARGET/NAME: the seed corpora of
/// fuzz/ are these tests' seeds (`fuzz/seeds/corpus`, docs/RELIABILITY.md).
fn keep_seed(target: &str, name: &str, pick: Option<u8>, bytes: &[u8]) {
    let Some(dir) = std::env::var_os("GATELIGHT_FUZZ_SEEDS") else {
        return;
    };
    let dir = Path::new(&dir).join(target);
    std::fs::create_dir_all(&dir).unwrap();
    let mut seed: Vec<u8> = pick.into_iter().collect();
    seed.extend_from_slice(bytes);
    std::fs::write(dir.join(name), seed).unwrap();
}

fn read(path: impl AsRef<Path>) -> Vec<u8> {
    std::fs::read(path.as_ref()).unwrap_or_else(|e| panic!("{}: {e}", path.as_ref().display()))
}

#[test]
fn every_file_of_a_recorded_sequence() {
    use gatelight_dataset::sequence::Sequence;
    let rec = recording();
    for (i, file) in ["sequence.toml", "poses.csv", "gates.csv", "labels.jsonl"]
        .into_iter()
        .enumerate()
    {
        let seed = read(rec.join(file));
        keep_seed("recorded_sequence", file, Some(i as u8), &seed);
        let dir = tempfile::tempdir().unwrap();
        let copy = copy_of(rec, dir.path());
        runner()
            .run(&mutations(seed), |bytes| {
                std::fs::write(copy.join(file), &bytes).unwrap();
                match Sequence::open(&copy) {
                    Ok(mut s) => {
                        s.check_frames();
                        // Row problems are issues that name their file.
                        for i in &s.issues {
                            prop_assert!(i.to_string().contains("seq"), "{i}");
                        }
                    }
                    Err(e) => {
                        let e = e.to_string();
                        prop_assert!(e.contains(file) || e.contains("seq"), "{e}");
                    }
                }
                Ok(())
            })
            .unwrap();
    }
}

#[test]
fn a_frame_file() {
    use gatelight_dataset::sequence::Sequence;
    let rec = recording();
    let seed = read(rec.join("frames/000001.png"));
    keep_seed("frame_file", "000001.png", None, &seed);
    let dir = tempfile::tempdir().unwrap();
    let copy = copy_of(rec, dir.path());
    runner()
        .run(&mutations(seed), |bytes| {
            std::fs::write(copy.join("frames/000001.png"), &bytes).unwrap();
            let mut s = Sequence::open(&copy).unwrap();
            s.check_frames();
            // A damaged frame is that frame's issue; the others stay good.
            prop_assert!(!s.bad_frames.contains(&0) && !s.bad_frames.contains(&2));
            Ok(())
        })
        .unwrap();
}

#[test]
fn calibrations_in_every_format() {
    use gatelight_vision::camera::Calibration;
    let load = |p: &Path| Calibration::load(p).map(|_| ()).map_err(|e| e.to_string());
    let toml = read(workspace().join("config/cameras/lab-320x240.toml"));
    keep_seed("calibration", "cam.toml", Some(0), &toml);
    fuzz_file(&toml, "cam.toml", load);
    let kalibr = "cam0:\n  camera_model: pinhole\n  distortion_model: equidistant\n  \
         distortion_coeffs: [0.0082426, -0.0038525, 0.0045159, -0.0014883]\n  \
         intrinsics: [636.6533, 636.8863, 718.9655, 538.6638]\n  resolution: [1440, 1080]\n";
    keep_seed("calibration", "camchain.yaml", Some(1), kalibr.as_bytes());
    fuzz_file(kalibr.as_bytes(), "camchain.yaml", load);
    let opencv = "%YAML:1.0\n---\nimage_width: 1440\nimage_height: 1080\nK: !!opencv-matrix\n   \
         rows: 3\n   cols: 3\n   dt: d\n   data: [636.6533, 0., 718.9655, 0., 636.8863, \
         538.6638, 0., 0., 1.]\nD: !!opencv-matrix\n   rows: 4\n   cols: 1\n   dt: d\n   \
         data: [0.0082426, -0.0038525, 0.0045159, -0.0014883]\n";
    keep_seed("calibration", "opencv.yaml", Some(2), opencv.as_bytes());
    fuzz_file(opencv.as_bytes(), "opencv.yaml", load);
}

#[test]
fn configurations() {
    use gatelight::commands::scenario::config::Scenario;
    use gatelight::supervisor::config::Pipeline;
    use gatelight_learning::config::{read_loss_weights, read_train_config};
    use gatelight_learning::study::Profile;
    let text = |p: &Path| String::from_utf8_lossy(&read(p)).into_owned();
    let ws = workspace();
    for (pick, name, file) in [
        (0, "pipeline.toml", "config/pipeline.toml"),
        (0, "pipeline-live.toml", "config/pipeline-live.toml"),
        (1, "train.toml", "config/train/authors.toml"),
        (2, "loss.toml", "config/train/authors.toml"),
        (3, "profile.toml", "config/experiment/ci.toml"),
        (4, "scenario.toml", "config/scenarios/lights-down.toml"),
    ] {
        keep_seed("configuration", name, Some(pick), &read(ws.join(file)));
    }
    fuzz_file(
        &read(ws.join("config/pipeline.toml")),
        "pipeline.toml",
        |p| Pipeline::load(p).map(|_| ()).map_err(|e| e.to_string()),
    );
    fuzz_file(
        &read(ws.join("config/pipeline-live.toml")),
        "live.toml",
        |p| Pipeline::load(p).map(|_| ()).map_err(|e| e.to_string()),
    );
    fuzz_file(
        &read(ws.join("config/train/authors.toml")),
        "train.toml",
        |p| read_train_config(p).map(|_| ()).map_err(|e| e.to_string()),
    );
    fuzz_file(
        &read(ws.join("config/train/authors.toml")),
        "loss.toml",
        |p| read_loss_weights(p).map(|_| ()).map_err(|e| e.to_string()),
    );
    fuzz_file(
        &read(ws.join("config/experiment/ci.toml")),
        "profile.toml",
        |p| {
            Profile::parse(&text(p), &p.display().to_string())
                .map(|_| ())
                .map_err(|e| e.to_string())
        },
    );
    fuzz_file(
        &read(ws.join("config/scenarios/lights-down.toml")),
        "scenario.toml",
        |p| {
            Scenario::parse(&text(p), &p.display().to_string())
                .map(|_| ())
                .map_err(|e| e.to_string())
        },
    );
}

#[test]
fn weights_and_learner_checkpoints() {
    use gatelight_network::detector::Detector;
    use gatelight_network::spec::PencilNetConfig;
    let seed = read(weights());
    keep_seed("weights", "shipped.safetensors", None, &seed);
    let config = PencilNetConfig::default();
    runner()
        .run(&mutations(seed.clone()), |bytes| {
            // An error or a model; never a panic.
            let _ = Detector::load(&bytes, &config, &candle_core::Device::Cpu);
            Ok(())
        })
        .unwrap();
    fuzz_file(&seed, "checkpoint.safetensors", |p| {
        gatelight_learning::checkpoint::load(p)
            .map(|_| ())
            .map_err(|e| e.to_string())
    });
}

#[test]
fn pencilnet_annotations() {
    use gatelight_dataset::import::import_pencilnet;
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src");
    std::fs::create_dir_all(src.join("images")).unwrap();
    write_gray_png(&src.join("images/a.png"), 160, 120, &[90; 160 * 120]);
    let seed = br#"{"a.png": [{"center_x": 80.5, "center_y": 60.1, "distance": 3.2, "yaw_relative": 0.1}]}"#;
    keep_seed("pencilnet_annotations", "annotations.json", None, seed);
    let n = std::cell::Cell::new(0);
    runner()
        .run(&mutations(seed.to_vec()), |bytes| {
            std::fs::write(src.join("annotations.json"), &bytes).unwrap();
            n.set(n.get() + 1);
            let out = dir.path().join(format!("out-{}", n.get()));
            if let Err(e) = import_pencilnet(&src, &out, 100.0, None) {
                let e = e.to_string();
                prop_assert!(e.contains("annotations.json") || e.contains("src"), "{e}");
            }
            Ok(())
        })
        .unwrap();
}

/// A bag of 6 frames and poses, as `tests/e2e/rosbag.rs`'s Python writer lays it out.
fn bag_seed() -> Vec<u8> {
    use gatelight_sensors::ros_msgs::*;
    let mut buf = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new()
            .chunk_size(Some(2048))
            .create(&mut buf)
            .unwrap();
        let img = w.add_schema(Image::TYPE_NAME, "ros2msg", b"").unwrap();
        let pose = w
            .add_schema(PoseStamped::TYPE_NAME, "ros2msg", b"")
            .unwrap();
        let meta = std::collections::BTreeMap::new();
        let cam = w.add_channel(img, "/cam", "cdr", &meta).unwrap();
        let odo = w.add_channel(pose, "/pose", "cdr", &meta).unwrap();
        for i in 0..6u64 {
            let t = 1_000_000_000 + i * 33_000_000;
            let header = Header {
                stamp: Time::from_ns(t),
                frame_id: "f".into(),
            };
            let p = encode(&PoseStamped {
                header: header.clone(),
                pose: Pose {
                    position: Point {
                        x: i as f64,
                        y: 0.0,
                        z: 1.0,
                    },
                    orientation: RosQuaternion {
                        x: 0.0,
                        y: 0.0,
                        z: 0.0,
                        w: 1.0,
                    },
                },
            })
            .unwrap();
            let f = encode(&Image {
                header,
                height: 12,
                width: 16,
                encoding: "mono8".into(),
                is_bigendian: 0,
                step: 16,
                data: (0..192).map(|v| (v + i) as u8).collect(),
            })
            .unwrap();
            for (channel, data) in [(odo, p), (cam, f)] {
                w.write_to_known_channel(
                    &mcap::records::MessageHeader {
                        channel_id: channel,
                        sequence: i as u32,
                        log_time: t,
                        publish_time: t,
                    },
                    &data,
                )
                .unwrap();
            }
        }
        w.finish().unwrap();
    }
    buf.into_inner()
}

#[test]
fn rosbag2_mcap_files() {
    use gatelight_dataset::rosbag::{Bag, ImportSetup, import};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("flight.mcap");
    let setup = ImportSetup::new("/cam", "/pose", "bag");
    let (n, refused) = (std::cell::Cell::new(0), std::cell::Cell::new(0));
    // The import or an error naming the bag.
    let import_or_refuse = |bytes: &[u8]| -> Result<(), String> {
        std::fs::write(&path, bytes).unwrap();
        n.set(n.get() + 1);
        let result = Bag::open(&path).and_then(|bag| {
            let info = bag.info()?;
            let out = dir.path().join(format!("out-{}", n.get()));
            import(&bag, &info, &out, &setup, |_| {})
        });
        match result {
            Ok(_) => Ok(()),
            Err(e) => {
                refused.set(refused.get() + 1);
                let e = e.to_string();
                if e.contains("flight.mcap") {
                    Ok(())
                } else {
                    Err(e)
                }
            }
        }
    };
    let bag = bag_seed();
    keep_seed("mcap_bag", "flight.mcap", None, &bag);
    runner()
        .run(&mutations(bag), |bytes| {
            import_or_refuse(&bytes).map_err(TestCaseError::fail)
        })
        .unwrap();
    eprintln!("flight.mcap: {CASES} inputs, {} refused", refused.get());
    // What fuzz/mcap_bag found, kept as its seeds (a record of 107 TB inside a chunk).
    let findings = workspace().join("fuzz/seeds/corpus/mcap_bag");
    for finding in std::fs::read_dir(&findings).unwrap().flatten() {
        if finding.file_name() != "flight.mcap" {
            let name = finding.path().display().to_string();
            import_or_refuse(&read(finding.path())).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }
}

#[test]
fn ros2_message_payloads() {
    use gatelight_sensors::ros_msgs::*;
    let pose = encode(&Odometry {
        header: Header::default(),
        child_frame_id: "base_link".into(),
        pose: PoseWithCovariance {
            pose: Pose {
                position: Point::default(),
                orientation: RosQuaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                },
            },
            covariance: [[0.0; 6]; 6],
        },
        twist: TwistWithCovariance {
            twist: Twist::default(),
            covariance: [[0.0; 6]; 6],
        },
    })
    .unwrap();
    let image = encode(&Image {
        header: Header::default(),
        height: 4,
        width: 4,
        encoding: "rgb16".into(),
        is_bigendian: 1,
        step: 24,
        data: vec![7; 96],
    })
    .unwrap();
    for (i, ty) in POSE_TYPES.iter().enumerate() {
        keep_seed("ros2_payload", &ty.replace('/', "-"), Some(i as u8), &pose);
        runner()
            .run(&mutations(pose.clone()), |b| {
                let _ = pose_sample(ty, &b);
                Ok(())
            })
            .unwrap();
    }
    for (i, ty) in IMAGE_TYPES.iter().enumerate() {
        let pick = (POSE_TYPES.len() + i) as u8;
        keep_seed("ros2_payload", &ty.replace('/', "-"), Some(pick), &image);
        runner()
            .run(&mutations(image.clone()), |b| {
                let _ = image_pixels(ty, &b);
                Ok(())
            })
            .unwrap();
    }
}

/// The MAVLink a flight controller sends, two ways. Datagrams: valid frames of every
/// message the pose protocol reads, mutated and sent over UDP loopback to the odometry
/// stage's link, whose parser (the `mavlink` crate's) and pose protocol take them as in
/// flight. Fields: each of those messages with arbitrary values (NaN, infinities, times
/// at the ends of their range), framed correctly, straight to the protocol. No panic,
/// and a pose that comes out is finite.
#[test]
fn mavlink_from_the_flight_controller() {
    use gatelight_sensors::conventions::WorldAlignment;
    use gatelight_sensors::mavlink::MavHeader;
    use gatelight_sensors::mavlink::dialects::common::*;
    use gatelight_sensors::mavlink_pose::{Handled, MavlinkLink, PoseProtocol, Received};

    let header = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    let odometry = |t: u64, p: [f32; 3], q: [f32; 4]| {
        MavMessage::ODOMETRY(ODOMETRY_DATA {
            time_usec: t,
            frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
            child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
            x: p[0],
            y: p[1],
            z: p[2],
            q,
            ..ODOMETRY_DATA::default()
        })
    };
    let position = |t: u32, p: [f32; 3]| {
        MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: t,
            x: p[0],
            y: p[1],
            z: p[2],
            ..LOCAL_POSITION_NED_DATA::default()
        })
    };
    let attitude = |t: u32, q: [f32; 4]| {
        MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: t,
            q1: q[0],
            q2: q[1],
            q3: q[2],
            q4: q[3],
            ..ATTITUDE_QUATERNION_DATA::default()
        })
    };
    let timesync = |tc1: i64, ts1: i64| MavMessage::TIMESYNC(TIMESYNC_DATA { tc1, ts1 });
    let frame = |m: &MavMessage| {
        let mut b = Vec::new();
        gatelight_sensors::mavlink::write_v2_msg(&mut b, header, m).unwrap();
        b
    };
    let finite_pose = |h: &Handled| match h {
        Handled::Pose(s) => {
            s.pose.translation.vector.iter().all(|v| v.is_finite())
                && s.pose.rotation.coords.iter().all(|v| v.is_finite())
        }
        _ => true,
    };

    // Datagrams over loopback.
    let mut seed = Vec::new();
    for m in [
        timesync(0, 1_000_000_000),
        odometry(2_000_000, [1.0, 2.0, -1.5], [1.0, 0.0, 0.0, 0.0]),
        attitude(2_000, [1.0, 0.0, 0.0, 0.0]),
        position(2_000, [1.0, 2.0, -1.5]),
    ] {
        seed.extend(frame(&m));
    }
    keep_seed("mavlink", "datagram", None, &seed);
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    // proptest's runner takes an `Fn`: the link, the protocol and the counts are cells.
    let link =
        std::cell::RefCell::new(MavlinkLink::open(&format!("udpin:127.0.0.1:{port}")).unwrap());
    let sender = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let protocol = std::cell::RefCell::new(PoseProtocol::new(WorldAlignment::default()));
    let (messages, garbage, poses) = (
        std::cell::Cell::new(0),
        std::cell::Cell::new(0),
        std::cell::Cell::new(0),
    );
    runner()
        .run(&mutations(seed), |bytes| {
            if bytes.is_empty() {
                return Ok(());
            }
            sender.send_to(&bytes, ("127.0.0.1", port)).unwrap();
            // The datagram is there at once (loopback); then every message it holds,
            // until the link is quiet.
            let mut wait = std::time::Duration::from_secs(2);
            loop {
                let received = link.borrow_mut().recv(wait).unwrap();
                match received {
                    Received::Message(h, m) => {
                        messages.set(messages.get() + 1);
                        let handled = protocol.borrow_mut().handle(&h, &m, 5_000_000_000);
                        poses.set(poses.get() + matches!(handled, Handled::Pose(_)) as u32);
                        prop_assert!(finite_pose(&handled), "{handled:?}");
                    }
                    Received::Garbage(_) => garbage.set(garbage.get() + 1),
                    Received::Quiet => {
                        prop_assert!(
                            wait < std::time::Duration::from_secs(1),
                            "the datagram never came"
                        );
                        break;
                    }
                }
                wait = std::time::Duration::from_millis(1);
            }
            Ok(())
        })
        .unwrap();
    let (messages, garbage, poses) = (messages.get(), garbage.get(), poses.get());
    eprintln!(
        "MAVLink datagrams: {CASES} inputs, {messages} messages taken, {garbage} datagrams of garbage, {poses} poses"
    );
    assert!(messages > 0 && garbage > 0, "{messages} {garbage}");

    // Arbitrary field values, framed correctly.
    let values = (
        any::<u64>(),
        any::<u32>(),
        any::<[f32; 3]>(),
        any::<[f32; 4]>(),
        any::<(i64, i64)>(),
    );
    let protocol = std::cell::RefCell::new(PoseProtocol::new(WorldAlignment::default()));
    runner()
        .run(&values, |(t_us, t_ms, p, q, (tc1, ts1))| {
            for m in [
                timesync(tc1, ts1),
                odometry(t_us, p, q),
                attitude(t_ms, q),
                position(t_ms, p),
            ] {
                // Through the crate's parser, as off the wire.
                let bytes = frame(&m);
                let mut reader = gatelight_sensors::mavlink::MavlinkReader::new(&bytes[..]);
                let (h, parsed) = reader
                    .read_any_message::<MavMessage>()
                    .map_err(|e| TestCaseError::fail(format!("{e:?}")))?;
                let handled = protocol.borrow_mut().handle(&h, &parsed, 5_000_000_000);
                prop_assert!(finite_pose(&handled), "{m:?} gave {handled:?}");
            }
            Ok(())
        })
        .unwrap();
}
