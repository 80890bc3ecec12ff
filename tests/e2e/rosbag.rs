//! `gatelight import mcap` on rosbag2 flights written by another implementation
//! (mcap-ros2-support, tools/peers/write_bag.py) from a synthetic recording: the import
//! labels, evaluates and trains exactly as the recording does; compressed and raw images
//! agree; a bag cut short keeps every frame before the cut.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use crate::common::*;

const FRAMES: usize = 60;

/// 60 frames, 30 Hz, one continuous flight at full light.
fn recording() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| shared_flight(FRAMES))
}

/// The bag of the recording with `--image IMAGE --pose POSE`; `None` without the peers.
fn bag(dir: &Path, image: &str, pose: &str) -> Option<PathBuf> {
    let python = peer_python()?;
    let out = dir.join(format!("{image}-{pose}.mcap"));
    let o = Command::new(python)
        .arg(workspace().join("tools/peers/write_bag.py"))
        .arg(recording())
        .arg(&out)
        .args(["--image", image, "--pose", pose])
        .output()
        .expect("python runs");
    assert!(o.status.success(), "write_bag.py failed: {}", stderr(&o));
    Some(out)
}

fn import(bag: &Path, image_topic: &str, pose_topic: &str, out: &Path) -> String {
    let rec = recording();
    ok(&[
        "import",
        "mcap",
        path_str(bag),
        "--image-topic",
        image_topic,
        "--pose-topic",
        pose_topic,
        "--out",
        path_str(out),
        "--like",
        path_str(rec),
        "--gates",
        path_str(&rec.join("gates.csv")),
    ])
}

fn eval_json(data: &Path) -> serde_json::Value {
    let weights = workspace().join("models/pencilnet-synth-night.safetensors");
    let text = ok(&[
        "eval",
        "--data",
        path_str(data),
        "--weights",
        path_str(&weights),
        "--split",
        "all",
        "--json",
    ]);
    serde_json::from_str(&text).expect("eval --json prints JSON")
}

fn rgb(path: &Path) -> image::RgbImage {
    image::open(path).expect("a frame decodes").into_rgb8()
}

#[test]
fn an_imported_bag_labels_evaluates_and_trains_as_the_recording_does() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(bag) = bag(tmp.path(), "raw", "odometry") else {
        return;
    };
    let rec = recording();

    let list = ok(&["import", "mcap", path_str(&bag), "--list", "--json"]);
    let info: serde_json::Value = serde_json::from_str(&list).unwrap();
    let topic = |name: &str| {
        info["topics"]
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["topic"] == name)
            .unwrap_or_else(|| panic!("{name} listed: {list}"))
            .clone()
    };
    assert_eq!(topic("/camera/image_raw")["type"], "sensor_msgs/msg/Image");
    assert_eq!(topic("/camera/image_raw")["count"], FRAMES);
    assert_eq!(topic("/odom")["type"], "nav_msgs/msg/Odometry");
    assert_eq!(topic("/status")["count"], FRAMES / 10);
    let table = ok(&["import", "mcap", path_str(&bag), "--list"]);
    assert!(table.contains("/odom") && table.contains("30.0"), "{table}");

    let out = tmp.path().join("imported");
    let report = import(&bag, "/camera/image_raw", "/odom", &out);
    assert!(report.contains("frames written"), "{report}");
    ok(&["check", path_str(&out)]);
    ok(&["label", path_str(&out)]);
    // Stamps and poses cross the bag exactly, so the labels are the recording's, byte
    // for byte, and so is everything computed from them.
    assert_eq!(
        std::fs::read_to_string(out.join("labels.jsonl")).unwrap(),
        std::fs::read_to_string(rec.join("labels.jsonl")).unwrap()
    );
    for i in [0, FRAMES / 2, FRAMES - 1] {
        let f = format!("frames/{i:06}.png");
        assert_eq!(rgb(&out.join(&f)), rgb(&rec.join(&f)), "{f}");
    }
    let (mine, theirs) = (eval_json(&out), eval_json(rec));
    for key in ["samples", "gates", "AP", "E_c_px", "E_d_m", "E_theta_rad"] {
        assert_eq!(mine[key], theirs[key], "{key}");
    }
    assert!(mine["gates"].as_u64().unwrap() > 0);

    let train = |data: &Path, to: &Path| {
        ok(&[
            "train",
            "--data",
            path_str(data),
            "--out",
            path_str(to),
            "--epochs",
            "1",
        ]);
        std::fs::read(to).unwrap()
    };
    assert!(
        train(&out, &tmp.path().join("a.safetensors"))
            == train(rec, &tmp.path().join("b.safetensors")),
        "training on the import gives other weights than on the recording"
    );
}

#[test]
fn compressed_and_raw_images_agree() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = recording();
    let Some(png) = bag(tmp.path(), "png", "transform") else {
        return;
    };
    let out = tmp.path().join("png");
    import(&png, "/camera/image_raw/compressed", "/vicon/drone", &out);
    let bgr_out = tmp.path().join("bgr");
    import(
        &bag(tmp.path(), "bgr", "pose").unwrap(),
        "/camera/image_raw",
        "/drone/pose",
        &bgr_out,
    );
    for i in 0..FRAMES {
        let f = format!("frames/{i:06}.png");
        assert_eq!(rgb(&out.join(&f)), rgb(&rec.join(&f)), "png {f}");
        assert_eq!(rgb(&bgr_out.join(&f)), rgb(&rec.join(&f)), "bgr8 {f}");
    }

    // JPEG at quality 95 loses a little: a few grey levels per pixel, and about nothing
    // of what the detector finds.
    let jpeg_out = tmp.path().join("jpeg");
    import(
        &bag(tmp.path(), "jpeg", "pose").unwrap(),
        "/camera/image_raw/compressed",
        "/drone/pose",
        &jpeg_out,
    );
    let mut diff = 0.0;
    for i in 0..FRAMES {
        let f = format!("frames/{i:06}.png");
        let (a, b) = (rgb(&jpeg_out.join(&f)), rgb(&rec.join(&f)));
        assert_eq!(a.dimensions(), b.dimensions());
        diff += a
            .as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(x, y)| (*x as f64 - *y as f64).abs())
            .sum::<f64>()
            / a.as_raw().len() as f64;
    }
    let diff = diff / FRAMES as f64;
    assert!(
        diff > 0.0 && diff < 6.0,
        "mean |JPEG - PNG| {diff} grey levels"
    );
    ok(&["label", path_str(&jpeg_out)]);
    let (j, r) = (eval_json(&jpeg_out), eval_json(rec));
    assert_eq!(j["gates"], r["gates"]);
    let ap = |v: &serde_json::Value| v["AP"].as_f64().unwrap();
    assert!(
        (ap(&j) - ap(&r)).abs() < 0.05,
        "AP {} against {}",
        ap(&j),
        ap(&r)
    );

    let mono_out = tmp.path().join("mono");
    import(
        &bag(tmp.path(), "mono", "odometry").unwrap(),
        "/camera/image_raw",
        "/odom",
        &mono_out,
    );
    let frame = image::open(mono_out.join("frames/000000.png")).unwrap();
    assert_eq!(frame.color(), image::ColorType::L8);
    ok(&["check", path_str(&mono_out)]);
}

#[test]
fn a_bag_cut_short_keeps_every_frame_before_the_cut_and_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(bag) = bag(tmp.path(), "raw", "odometry") else {
        return;
    };
    let bytes = std::fs::read(&bag).unwrap();
    let cut = tmp.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let out = tmp.path().join("cut");
    let rec = recording();
    let o = run(&[
        "import",
        "mcap",
        path_str(&cut),
        "--image-topic",
        "/camera/image_raw",
        "--pose-topic",
        "/odom",
        "--out",
        path_str(&out),
        "--like",
        path_str(rec),
    ]);
    assert!(!o.status.success(), "a damaged bag is an error");
    let err = stderr(&o);
    assert!(
        err.contains("cut.mcap") && err.contains("stopped early"),
        "{err}"
    );
    let written: usize = stdout(&o)
        .lines()
        .find_map(|l| l.strip_prefix("frames written"))
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("{}", stdout(&o)));
    assert!(written > 0 && written < FRAMES, "{written}");
    ok(&["check", path_str(&out)]);
    let o = run(&["import", "mcap", path_str(&cut), "--list"]);
    assert!(
        !o.status.success() && stderr(&o).contains("damaged"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn wrong_topics_folders_and_files_are_named_before_anything_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(bag) = bag(tmp.path(), "raw", "pose") else {
        return;
    };
    let out = tmp.path().join("x");
    let args = |image: &str, pose: &str, out: &Path| {
        run(&[
            "import",
            "mcap",
            path_str(&bag),
            "--image-topic",
            image,
            "--pose-topic",
            pose,
            "--out",
            path_str(out),
        ])
    };
    let o = args("/camera/image", "/drone/pose", &out);
    let e = stderr(&o);
    assert!(!o.status.success());
    assert!(
        e.contains("no topic `/camera/image`")
            && e.contains("/camera/image_raw (sensor_msgs/msg/Image)"),
        "{e}"
    );
    let o = args("/camera/image_raw", "/status", &out);
    assert!(
        stderr(&o).contains("`/status` carries `std_msgs/msg/String`"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
    let o = args("/camera/image_raw", "/drone/pose", recording());
    assert!(
        stderr(&o).contains("already holds a recording"),
        "{}",
        stderr(&o)
    );
    let o = run(&["import", "mcap", "/no/such/bag.mcap", "--list"]);
    assert!(stderr(&o).contains("/no/such/bag.mcap"), "{}", stderr(&o));
}

/// The bridge's table of ROS 2 type hashes is what rosbags computes from the message
/// definitions (tools/ros2/type_hashes.py), and that computation gives std_msgs/String
/// the hash rmw_zenoh's design document quotes.
#[test]
fn the_bridges_type_hashes_are_those_rosbags_computes() {
    let Some(python) = peer_python() else {
        return;
    };
    let o = Command::new(python)
        .arg(workspace().join("tools/ros2/type_hashes.py"))
        .output()
        .expect("python runs");
    assert!(o.status.success(), "type_hashes.py failed: {}", stderr(&o));
    let computed: std::collections::BTreeMap<String, String> = stdout(&o)
        .lines()
        .filter_map(|l| l.split_once('\t'))
        .map(|(t, h)| (t.to_string(), h.to_string()))
        .collect();
    assert_eq!(
        computed["std_msgs/msg/String"],
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    );
    for ty in gatelight_sensors::rmw_zenoh::TYPES {
        assert_eq!(
            computed.get(ty.name),
            Some(&ty.rihs01.to_string()),
            "{}",
            ty.name
        );
    }
}
