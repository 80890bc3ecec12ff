//! Recorded sequences end to end: `synth`, `label`, `check`, `import pencilnet`, the
//! agreement of labels with OpenCV's fisheye projection, and clear errors for bad input.

use std::path::Path;

use crate::common::*;

const LEVELS: [&str; 5] = [
    "light-100",
    "light-050",
    "light-040",
    "light-020",
    "light-010",
];

#[test]
fn synth_gives_a_valid_dataset_whose_labels_gatelight_label_reproduces() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    synth(&data, 50, "100,50,40,20,10", 1);
    let report = ok(&["check", path_str(&data)]);
    assert!(report.contains("ok: no problems found"), "{report}");
    for level in LEVELS {
        let seq = data.join(level);
        assert_eq!(std::fs::read_dir(seq.join("frames")).unwrap().count(), 10);
        let before = std::fs::read(seq.join("labels.jsonl")).unwrap();
        let check = ok(&["label", path_str(&seq), "--check"]);
        assert!(check.contains("0 frames with other gates"), "{check}");
        std::fs::remove_file(seq.join("labels.jsonl")).unwrap();
        ok(&["label", path_str(&seq)]);
        let after = std::fs::read(seq.join("labels.jsonl")).unwrap();
        assert_eq!(
            before, after,
            "{level}: gatelight label must reproduce the labels"
        );
    }
}

#[test]
fn labels_agree_with_opencv_fisheye_projection() {
    let Some(python) = peer_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    synth(&data, 50, "100,50,40,20,10", 2);
    let mut gates = 0;
    for level in LEVELS {
        let (pass, report) = crosscheck(&python, &["labels", path_str(&data.join(level)), "0.01"]);
        assert!(pass, "{level}: {report}");
        gates += report["gates_compared"].as_u64().unwrap();
    }
    assert!(gates > 50, "too few gates compared: {gates}");
}

#[test]
fn synth_is_deterministic_by_seed() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a"),
        dir.path().join("b"),
        dir.path().join("c"),
    );
    synth(&a, 8, "100,10", 11);
    synth(&b, 8, "100,10", 11);
    synth(&c, 8, "100,10", 12);
    for rel in [
        "light-100/poses.csv",
        "light-010/gates.csv",
        "light-010/labels.jsonl",
        "light-010/frames/000002.png",
    ] {
        let x = std::fs::read(a.join(rel)).unwrap();
        assert_eq!(
            x,
            std::fs::read(b.join(rel)).unwrap(),
            "{rel} differs between equal seeds"
        );
        assert_ne!(
            x,
            std::fs::read(c.join(rel)).unwrap(),
            "{rel} equal for other seeds"
        );
    }
}

#[test]
fn same_flights_pairs_the_levels() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    ok(&[
        "synth",
        "--out",
        path_str(&data),
        "--samples",
        "8",
        "--levels",
        "100,10",
        "--same-flights",
    ]);
    let read = |rel: &str| std::fs::read(data.join(rel)).unwrap();
    assert_eq!(read("light-100/poses.csv"), read("light-010/poses.csv"));
    assert_eq!(
        read("light-100/labels.jsonl"),
        read("light-010/labels.jsonl")
    );
    assert_ne!(
        read("light-100/frames/000001.png"),
        read("light-010/frames/000001.png")
    );
}

/// Mean grey level and relative pixel-to-pixel difference of a level's first frames.
fn mean_and_noise(data: &Path, level: &str) -> (f64, f64) {
    let mut mean = 0.0;
    let mut noise = 0.0;
    for f in 0..6 {
        let img = image::open(data.join(level).join("frames").join(format!("{f:06}.png")))
            .unwrap()
            .into_luma8();
        let (w, h) = img.dimensions();
        let px = |x: u32, y: u32| img.get_pixel(x, y)[0] as f64;
        let mut m = 0.0;
        let mut d = 0.0;
        for y in 0..h {
            for x in 1..w {
                m += px(x, y);
                d += (px(x, y) - px(x - 1, y)).abs();
            }
        }
        let n = (w - 1) as f64 * h as f64;
        mean += m / n;
        noise += d / m;
    }
    (mean / 6.0, noise / 6.0)
}

/// `exposure.csv`'s exposure times and gains.
fn exposures(seq: &Path) -> Vec<(f64, f64)> {
    let text = std::fs::read_to_string(seq.join("exposure.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("t_ns,light_percent,exposure_s,gain,wb_r,wb_g,wb_b")
    );
    lines
        .map(|l| {
            let f: Vec<f64> = l.split(',').map(|v| v.parse().unwrap()).collect();
            (f[2], f[3])
        })
        .collect()
}

/// Renders 12 frames at 100 and 10 % (seed 3) with `extra` flags into `data`; the mean
/// and noise of each level.
fn bright_and_dark(data: &Path, extra: &[&str]) -> ((f64, f64), (f64, f64)) {
    let mut args = vec![
        "synth",
        "--out",
        path_str(data),
        "--samples",
        "12",
        "--levels",
        "100,10",
        "--seed",
        "3",
    ];
    args.extend_from_slice(extra);
    ok(&args);
    (
        mean_and_noise(data, "light-100"),
        mean_and_noise(data, "light-010"),
    )
}

#[test]
fn fixed_exposure_dark_frames_are_darker_and_noisier() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    let ((bright, bright_noise), (dark, dark_noise)) =
        bright_and_dark(&data, &["--exposure", "fixed"]);
    assert!(
        dark < 0.6 * bright,
        "10 % light must be darker: {dark} vs {bright}"
    );
    assert!(
        dark_noise > 1.2 * bright_noise,
        "relative noise {dark_noise} vs {bright_noise}"
    );
    assert!(
        exposures(&data.join("light-010"))
            .iter()
            .all(|&(e, g)| e == 0.0025 && g == 1.0)
    );
}

#[test]
fn auto_exposure_brightens_dim_light_with_longer_exposure_and_gain_and_noise() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    // A sensor five times as sensitive as the default in the nominal hall: full light
    // needs a short exposure, so the controller's whole range shows.
    let ((bright, bright_noise), (dark, dark_noise)) =
        bright_and_dark(&data, &["--sensitivity", "3e6", "--variety", "none"]);
    assert!(
        dark > 0.6 * bright,
        "auto-exposure lifts 10 % light: {dark} vs {bright}"
    );
    assert!(
        dark_noise > 1.3 * bright_noise,
        "the gain shows as noise: {dark_noise} vs {bright_noise}"
    );
    let (full, dim) = (
        exposures(&data.join("light-100")),
        exposures(&data.join("light-010")),
    );
    let median = |v: &[(f64, f64)], pick: fn(&(f64, f64)) -> f64| {
        let mut x: Vec<f64> = v.iter().map(pick).collect();
        x.sort_by(f64::total_cmp);
        x[x.len() / 2]
    };
    assert!(
        median(&dim, |s| s.0) > 2.0 * median(&full, |s| s.0),
        "{full:?} {dim:?}"
    );
    assert!(median(&dim, |s| s.1) > 2.0, "{dim:?}");
    assert!(
        dim.iter().all(|&(e, _)| e <= 0.005 + 1e-9),
        "capped at 5 ms: {dim:?}"
    );
    // With the default sensitivity, 10 % light is beyond what 5 ms and a gain of 8 make
    // up for: the camera is at its limits and the frames come out darker.
    let default = dir.path().join("default");
    let ((bright, _), (dark, _)) = bright_and_dark(&default, &[]);
    let dim = exposures(&default.join("light-010"));
    assert!(dim.iter().all(|&(e, g)| e == 0.005 && g == 8.0), "{dim:?}");
    assert!(dark < 0.9 * bright, "{dark} vs {bright}");
}

#[test]
fn the_camera_follows_a_light_step_with_a_lag() {
    let dir = tempfile::tempdir().unwrap();
    let config = gatelight_dataset::synth::SynthConfig {
        samples: 45,
        levels: vec![100.0],
        seed: 5,
        width: 160,
        height: 120,
        frame_rate_hz: 30.0,
        clip_frames: 45,
        race_share: 1.0,
        light_steps: vec![gatelight_dataset::sequence::LightStep {
            from_s: 0.5,
            percent: 10.0,
        }],
        // Sensitive enough that the step stays within the controller's range.
        sensor: gatelight_dataset::synth::sensor::SensorModel {
            electrons_per_unit_s: 3e6,
            ..Default::default()
        },
        ..Default::default()
    };
    gatelight_dataset::synth::render_dataset(&config, dir.path(), &|| {}).unwrap();
    let totals: Vec<f64> = exposures(&dir.path().join("light-100"))
        .iter()
        .map(|(e, g)| e * g)
        .collect();
    // The step is at frame 15; the camera takes several frames to open up.
    let before = totals[14];
    assert!(totals[15] < 2.0 * before, "{totals:?}");
    assert!(
        totals[15..30].windows(2).all(|w| w[1] >= w[0]),
        "{totals:?}"
    );
    assert!(totals[44] > 5.0 * before, "{totals:?}");
}

/// A copy of a rendered sequence to damage.
fn sequence(dir: &Path) -> std::path::PathBuf {
    let data = dir.join("d");
    synth(&data, 6, "100", 4);
    data.join("light-100")
}

fn check_fails_with(seq: &Path, expected: &[&str]) -> String {
    let o = run(&["check", path_str(seq)]);
    let all = format!("{}{}", stdout(&o), stderr(&o));
    assert!(!o.status.success(), "check must fail:\n{all}");
    for e in expected {
        assert!(all.contains(e), "expected `{e}` in:\n{all}");
    }
    all
}

#[test]
fn unknown_keys_in_sequence_toml_stop_with_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let seq = sequence(dir.path());
    let meta = seq.join("sequence.toml");
    let text = std::fs::read_to_string(&meta).unwrap();
    std::fs::write(&meta, text.replace("frame_rate_hz", "frame_rate")).unwrap();
    check_fails_with(&seq, &["sequence.toml", "frame_rate"]);
    std::fs::write(
        &meta,
        text.replace("light_percent = 100.0", "light_percent = 250.0"),
    )
    .unwrap();
    check_fails_with(&seq, &["sequence.toml", "light_percent"]);
}

#[test]
fn bad_pose_rows_are_named_by_file_and_line_and_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let seq = sequence(dir.path());
    let poses = seq.join("poses.csv");
    let text = std::fs::read_to_string(&poses).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    // Line 3 is frame 1: NaN position; line 5 is frame 3: a quaternion of norm 2.
    let mut f: Vec<String> = lines[2].split(',').map(String::from).collect();
    f[1] = "NaN".into();
    lines[2] = f.join(",");
    let mut f: Vec<String> = lines[4].split(',').map(String::from).collect();
    for q in &mut f[4..8] {
        let v: f64 = q.parse().unwrap();
        *q = (2.0 * v).to_string();
    }
    lines[4] = f.join(",");
    std::fs::write(&poses, lines.join("\n") + "\n").unwrap();
    let all = check_fails_with(
        &seq,
        &[
            "poses.csv:3 (frame 1)",
            "not finite",
            "poses.csv:5 (frame 3)",
            "norm 2",
        ],
    );
    assert!(all.contains("2 problems found"), "{all}");
}

#[test]
fn bad_frames_are_named_and_skipped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let seq = sequence(dir.path());
    let frames = seq.join("frames");
    // Truncated, missing, and of the wrong size.
    let f1 = frames.join("000001.png");
    let bytes = std::fs::read(&f1).unwrap();
    std::fs::write(&f1, &bytes[..bytes.len() / 2]).unwrap();
    std::fs::remove_file(frames.join("000002.png")).unwrap();
    write_gray_png(&frames.join("000004.png"), 160, 120, &vec![9; 160 * 120]);
    let all = check_fails_with(
        &seq,
        &[
            "000001.png (frame 1): cannot decode",
            "000002.png (frame 2): missing frame image",
            "000004.png (frame 4): is 160x120, the calibration says 320x240",
        ],
    );
    assert!(all.contains("3 problems found"), "{all}");
    // The stack still replays the rest: the camera names and skips the bad frames.
    let summary = dir.path().join("summary.json");
    let domain = format!("ds{}", std::process::id());
    let o = run(&[
        "run",
        "--recording",
        path_str(&seq),
        "--domain",
        &domain,
        "--cache",
        path_str(&dir.path().join("cache")),
        "--summary-json",
        path_str(&summary),
    ]);
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    for bad in ["000001.png", "000002.png", "000004.png"] {
        assert!(err.contains(bad), "the camera did not name {bad}:\n{err}");
    }
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(s["frames_captured"], 3, "6 frames, 3 of them bad");
    assert_eq!(s["stages"]["camera"]["bad"], 3, "{}", s["stages"]["camera"]);
}

#[test]
fn labels_outside_the_image_are_named_by_line() {
    let dir = tempfile::tempdir().unwrap();
    let seq = sequence(dir.path());
    let labels = seq.join("labels.jsonl");
    let mut lines: Vec<String> = std::fs::read_to_string(&labels)
        .unwrap()
        .lines()
        .map(String::from)
        .collect();
    lines[2] =
        r#"{"frame":2,"gates":[{"id":0,"u":400.0,"v":10.0,"distance":3.0,"orientation":0.1}]}"#
            .into();
    lines[3] = r#"{"frame":3,"gates":[{"id":0,"u":4.0,"v":10.0,"distance":3.0,"orientation":0.1,"colour":"red"}]}"#.into();
    std::fs::write(&labels, lines.join("\n") + "\n").unwrap();
    check_fails_with(
        &seq,
        &[
            "labels.jsonl:3 (frame 2): gate 0: centre (400.00, 10.00) is outside the 320x240 image",
            "labels.jsonl:4",
            "colour",
        ],
    );
}

#[test]
fn pencilnet_layout_imports_and_skips_bad_images() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("pencilnet");
    std::fs::create_dir_all(src.join("images")).unwrap();
    for name in ["a.png", "b.png"] {
        write_gray_png(
            &src.join("images").join(name),
            160,
            120,
            &vec![120; 160 * 120],
        );
    }
    std::fs::write(src.join("images").join("c.png"), b"broken").unwrap();
    std::fs::write(
        src.join("annotations.json"),
        r#"{"a.png": [{"center_x": 80.0, "center_y": 60.0, "distance": 3.5, "yaw_relative": 0.2}],
            "b.png": [],
            "c.png": [{"center_x": 10.0, "center_y": 20.0, "distance": 2.0, "yaw_relative": -0.1}]}"#,
    )
    .unwrap();
    let out = dir.path().join("seq");
    let o = run(&[
        "import",
        "pencilnet",
        path_str(&src),
        "--out",
        path_str(&out),
        "--light",
        "40",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("imported 2 images") && stdout(&o).contains("skipped 1"));
    assert!(stderr(&o).contains("c.png"), "{}", stderr(&o));
    let report = ok(&["check", path_str(&out)]);
    assert!(
        report.contains("ok: no problems found") && report.contains("40%"),
        "{report}"
    );
    let labels = std::fs::read_to_string(out.join("labels.jsonl")).unwrap();
    assert!(
        labels.contains(r#""u":80.0"#) && labels.contains(r#""orientation":0.2"#),
        "{labels}"
    );

    std::fs::write(
        src.join("annotations.json"),
        r#"{"a.png": [{"centre_x": 1}]}"#,
    )
    .unwrap();
    let o = run(&[
        "import",
        "pencilnet",
        path_str(&src),
        "--out",
        path_str(&dir.path().join("x")),
        "--light",
        "40",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("annotations.json"), "{}", stderr(&o));
}

#[test]
fn every_light_and_camera_effect_can_be_switched() {
    let dir = tempfile::tempdir().unwrap();
    let render = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut args = vec![
            "synth",
            "--out",
            path_str(&out),
            "--samples",
            "6",
            "--levels",
            "10",
            "--seed",
            "2",
            "--width",
            "160",
            "--height",
            "120",
        ];
        args.extend_from_slice(extra);
        ok(&args);
        (0..6)
            .map(|f| std::fs::read(out.join(format!("light-010/frames/{f:06}.png"))).unwrap())
            .collect::<Vec<_>>()
    };
    let default = render("default", &[]);
    assert_eq!(
        default,
        render("again", &[]),
        "the same seed renders the same frames"
    );
    for (i, switch) in [
        &["--lighting", "daylight"][..],
        &["--shadows", "false"],
        &["--bloom", "false"],
        &["--exposure", "fixed"],
        &["--white-balance", "fixed"],
        &["--motion-blur", "false"],
        &["--rolling-shutter", "0.03"],
        &["--jpeg-quality", "70"],
        &["--row-noise", "0"],
        &["--hot-pixels", "0"],
        &["--blur-samples", "2"],
        &["--variety", "none"],
        &["--max-race-speed", "3"],
    ]
    .iter()
    .enumerate()
    {
        assert_ne!(
            default,
            render(&format!("v{i}"), switch),
            "{switch:?} changed nothing"
        );
    }
}

#[test]
fn each_variety_part_changes_the_frames_and_leaves_the_flights() {
    let dir = tempfile::tempdir().unwrap();
    let render = |name: &str, variety: &str| {
        let out = dir.path().join(name);
        ok(&[
            "synth",
            "--out",
            path_str(&out),
            "--samples",
            "4",
            "--levels",
            "40",
            "--seed",
            "3",
            "--width",
            "160",
            "--height",
            "120",
            "--variety",
            variety,
        ]);
        out.join("light-040")
    };
    let read = |seq: &Path, rel: &str| std::fs::read(seq.join(rel)).unwrap();
    let frames = |seq: &Path| {
        (0..4)
            .map(|f| read(seq, &format!("frames/{f:06}.png")))
            .collect::<Vec<_>>()
    };
    let none = render("none", "none");
    for part in gatelight_dataset::synth::variety::VARIETY_PARTS {
        let seq = render(part, part);
        assert_ne!(
            frames(&seq),
            frames(&none),
            "variety {part} changed no frame"
        );
        assert_eq!(
            read(&seq, "poses.csv"),
            read(&none, "poses.csv"),
            "{part} moved the flight"
        );
        assert_eq!(
            read(&seq, "gates.csv"),
            read(&none, "gates.csv"),
            "{part} moved the gates"
        );
        let meta = String::from_utf8(read(&seq, "sequence.toml")).unwrap();
        let camera_line = |m: &str| m.lines().find(|l| l.starts_with("fx")).unwrap().to_string();
        let nominal = String::from_utf8(read(&none, "sequence.toml")).unwrap();
        if part == "camera" {
            // A calibration of its own, written with the recording; its labels follow it.
            assert_ne!(camera_line(&meta), camera_line(&nominal));
            assert_ne!(read(&seq, "labels.jsonl"), read(&none, "labels.jsonl"));
            ok(&["label", path_str(&seq), "--check"]);
        } else {
            assert_eq!(camera_line(&meta), camera_line(&nominal), "{part}");
            assert_eq!(
                read(&seq, "labels.jsonl"),
                read(&none, "labels.jsonl"),
                "{part}"
            );
        }
        assert!(meta.contains(&format!("variety {part}")), "{meta}");
    }
}
