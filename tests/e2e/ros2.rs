//! The ROS 2 bridge (`gatelight stage ros2`, the `ros2` feature) against a ROS 2 graph's
//! side without ROS: tools/ros2/peer.py, a Zenoh peer (eclipse-zenoh) that decodes with
//! rosbags' CDR and type store, listening on loopback where rmw_zenoh's router would be.
//! It reads the map, detections, pencil image and diagnostics, asks the graph's liveliness
//! tokens, and publishes the flight's poses as nav_msgs/Odometry, which drive the stack's
//! pose stage in place of the recording's.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use crate::common::*;
use gatelight_ipc::messages::now_ns;
use gatelight_sensors::rmw_zenoh;

/// 150 frames, 30 Hz, one continuous flight at full light.
fn recording() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| shared_flight(150))
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap()
}

/// The shipped pipeline with the file camera's poses off and its replay at `start_ns`,
/// and the bridge before it with `bridge` (a TOML array's items).
fn bridged_pipeline(dir: &Path, start_ns: u64, bridge: &str) -> PathBuf {
    pipeline_with_stage(dir, "ros2", bridge, |t| {
        let shipped = r#"args = ["--recording", "{recording}", "--rate", "realtime"]"#;
        assert!(t.contains(shipped), "the shipped camera stage changed");
        t.replace(
            shipped,
            &format!(
                r#"args = ["--recording", "{{recording}}", "--rate", "realtime", "--poses", "none", "--start-at-ns", "{start_ns}"]"#
            ),
        )
    })
}

#[test]
fn the_map_reaches_a_ros_2_graph_and_its_poses_drive_the_stack() {
    let Some(python) = peer_python() else {
        return;
    };
    let _slot = Slot::alone();
    let rec = recording();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("ros2");
    let port = free_port();
    // Late enough for every stage to be up on a loaded 2-core machine.
    let start_ns = now_ns() + 6_000_000_000;
    let report = tmp.path().join("report.json");
    let garbage = 3;
    let mut peer = Command::new(&python);
    peer.arg(workspace().join("tools/ros2/peer.py"))
        .args(["--listen", &format!("tcp/127.0.0.1:{port}")])
        .args(["--seconds", "12.5", "--tokens-at", "5.5"])
        .arg("--out")
        .arg(&report)
        .arg("--poses")
        .arg(rec.join("poses.csv"))
        .args(["--start-ns", &start_ns.to_string()])
        .args(["--garbage", &garbage.to_string()]);
    // The graph comes up after the stack: the bridge, already retrying, connects to it.
    let peer = std::thread::spawn(move || {
        std::thread::sleep(std::time::Duration::from_millis(2500));
        peer.spawn().unwrap().wait().unwrap()
    });
    let bridge = format!(
        r#""--recording", "{{recording}}", "--connect", "tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0", "--pose-topic", "/odom", "--image-hz", "10""#
    );
    let p = bridged_pipeline(tmp.path(), start_ns, &bridge);
    let (s, text) = run_stack(
        &d,
        &p,
        tmp.path(),
        &["--recording".as_ref(), rec.as_os_str()],
    );
    assert!(peer.join().unwrap().success(), "the peer failed");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();

    // The poses came over ROS 2: the pose stage mapped (nearly) every frame with them,
    // and the garbage payloads were skipped and counted.
    assert_eq!(r["published"]["poses"], 150, "{}", r["published"]);
    let pose = &s["stages"]["pose"];
    let (pout, nopose) = (
        pose["frames_out"].as_u64().unwrap(),
        pose["no_pose"].as_u64().unwrap(),
    );
    assert!(pout >= 140 && nopose <= 2, "{pose}\n{text}");
    assert_eq!(
        s["stages"]["ros2"]["bad"], garbage,
        "{}",
        s["stages"]["ros2"]
    );
    let mean = s["map_error_m"]["mean"].as_f64().unwrap();
    assert!(mean <= 0.3, "map error {mean} m: {}\n{text}", s["map"]);

    // The map a ROS 2 planner reads is the supervisor's, under rmw_zenoh's key for Jazzy.
    let map = &r["map"];
    assert_eq!(map["faults"], serde_json::json!([]), "{map}");
    assert_eq!(
        map["keys"],
        serde_json::json!([format!(
            "0/gatelight/gates/geometry_msgs::msg::dds_::PoseArray_/{}",
            rmw_zenoh::POSE_ARRAY.rihs01
        )])
    );
    let theirs = map["last"]["poses"].as_array().unwrap();
    let ours = s["map"].as_array().unwrap();
    assert!(!ours.is_empty());
    assert_eq!(theirs.len(), ours.len(), "{theirs:?} against {ours:?}");
    for (t, o) in theirs.iter().zip(ours) {
        let t: Vec<f64> = t
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        for (k, axis) in ["x", "y", "z"].into_iter().enumerate() {
            let want = o[axis].as_f64().unwrap();
            assert!((t[k] - want).abs() < 1e-9, "{axis}: {t:?} against {o}");
        }
        let yaw = o["yaw"].as_f64().unwrap();
        assert!((t[3] - (yaw / 2.0).sin()).abs() < 1e-9 && (t[4] - (yaw / 2.0).cos()).abs() < 1e-9);
    }
    assert_eq!(map["last"]["frame_id"], "world");

    // Detections, the pencil image at its rate and the diagnostics, each decoded.
    for kind in ["detections", "image", "diagnostics"] {
        assert_eq!(
            r[kind]["faults"],
            serde_json::json!([]),
            "{kind}: {}",
            r[kind]
        );
    }
    assert!(
        r["detections"]["count"].as_u64().unwrap() >= 100,
        "{}",
        r["detections"]
    );
    let image = &r["image"];
    let images = image["count"].as_u64().unwrap();
    assert!(
        (25..=60).contains(&images),
        "{images} images at 10 Hz over a 5 s flight"
    );
    assert_eq!(image["last"]["encoding"], "mono8");
    assert_eq!(image["last"]["bytes"], 160 * 120);
    let names: Vec<&str> = r["diagnostics"]["last"]["status"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    for want in [
        "gatelight/camera",
        "gatelight/infer",
        "gatelight/mapper",
        "gatelight/map",
    ] {
        assert!(names.contains(&want), "{want} not in {names:?}");
    }

    // The node and its endpoints are in the graph, as `ros2 node list` and `ros2 topic
    // list` find them under rmw_zenoh.
    let tokens: Vec<&str> = r["tokens"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap())
        .collect();
    let has = |end: &str| {
        tokens
            .iter()
            .any(|t| t.starts_with("@ros2_lv/0/") && t.ends_with(end))
    };
    assert!(has("/0/0/NN/%/%/gatelight"), "{tokens:#?}");
    for (topic, ty) in [
        ("%gatelight%gates", rmw_zenoh::POSE_ARRAY),
        ("%gatelight%detections", rmw_zenoh::DETECTION_2D_ARRAY),
        ("%gatelight%pencil", rmw_zenoh::IMAGE),
        ("%diagnostics", rmw_zenoh::DIAGNOSTIC_ARRAY),
    ] {
        let middle = format!("/MP/%/%/gatelight/{topic}/{}/{}/", ty.dds_name(), ty.rihs01);
        assert!(
            tokens.iter().any(|t| t.contains(&middle)),
            "{middle} not in {tokens:#?}"
        );
    }
    let odom = format!(
        "/MS/%/%/gatelight/%odom/nav_msgs::msg::dds_::Odometry_/{}/",
        rmw_zenoh::ODOMETRY.rihs01
    );
    assert!(
        tokens.iter().any(|t| t.contains(&odom)),
        "{odom} not in {tokens:#?}"
    );
    println!(
        "ros2: map error {mean:.3} m; {} maps, {} detections, {images} images, {} diagnostics on the peer; pose {pout} out, {nopose} without a pose",
        map["count"], r["detections"]["count"], r["diagnostics"]["count"]
    );
}

/// No ROS 2 peer at all: the bridge retries in the background, and the chain maps as it
/// does without the bridge.
#[test]
fn an_absent_ros_2_graph_costs_the_stack_nothing() {
    let _slot = Slot::take();
    let rec = recording();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("ros2-absent");
    let port = free_port();
    let p = pipeline_with_stage(
        tmp.path(),
        "ros2",
        &format!(
            r#""--recording", "{{recording}}", "--connect", "tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0""#
        ),
        |t| t,
    );
    let (s, text) = run_stack(
        &d,
        &p,
        tmp.path(),
        &["--recording".as_ref(), rec.as_os_str()],
    );
    let bridge = &s["stages"]["ros2"];
    assert_eq!(bridge["restarts"], 0, "{bridge}\n{text}");
    assert!(bridge["frames_out"].as_u64().unwrap() >= 100, "{bridge}");
    let mean = s["map_error_m"]["mean"].as_f64().unwrap();
    assert!(mean <= 0.3, "map error {mean} m: {}\n{text}", s["map"]);
}

/// A bridge with a bad name stops before anything starts, naming the flag.
#[test]
fn a_bad_topic_name_stops_the_pipeline_before_it_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let p = pipeline_with_stage(
        tmp.path(),
        "ros2",
        r#""--recording", "{recording}", "--map-topic", "gates""#,
        |t| t,
    );
    let o = check_pipeline(&p, recording());
    let e = stderr(&o);
    assert!(!o.status.success());
    assert!(e.contains("--map-topic") && e.contains("`gates`"), "{e}");
}
