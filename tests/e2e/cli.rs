//! The commands a new user runs first: `run`, `calib`, `bench filter`, `bench stack`,
//! `--help`.

use crate::common::*;

/// `gatelight run` with nothing but a cache folder: the embedded default (a rendered
/// recording, the shipped weights built in) through the whole stack, and its table.
#[test]
fn run_with_no_arguments_runs_the_stack_on_the_default_recording() {
    let dir = tempfile::tempdir().unwrap();
    let domain = format!("cli{}", std::process::id());
    let text = ok(&[
        "run",
        "--frames",
        "30",
        "--cache",
        path_str(dir.path()),
        "--domain",
        &domain,
    ]);
    for needle in [
        "camera",
        "pencil",
        "infer",
        "pose",
        "mapper",
        "end to end",
        "map",
    ] {
        assert!(text.contains(needle), "the table lacks `{needle}`:\n{text}");
    }
    // Cached under its kind, length and a hash of its settings.
    let cached: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("recording-30-"))
        })
        .collect();
    assert_eq!(cached.len(), 1, "{cached:?}");
    assert!(cached[0].join("light-100/sequence.toml").is_file());
    assert!(cached[0].join("complete").is_file());
    assert!(
        dir.path()
            .join("pencilnet-synth-night.safetensors")
            .is_file()
    );
}

#[test]
fn calib_converts_kalibr_and_scales() {
    let dir = tempfile::tempdir().unwrap();
    let yaml = dir.path().join("camchain.yaml");
    std::fs::write(
        &yaml,
        "cam0:\n  camera_model: pinhole\n  distortion_model: equidistant\n  \
         distortion_coeffs: [0.0082426, -0.0038525, 0.0045159, -0.0014883]\n  \
         intrinsics: [636.6533, 636.8863, 718.9655, 538.6638]\n  resolution: [1440, 1080]\n",
    )
    .unwrap();
    let out = dir.path().join("cam.toml");
    ok(&[
        "calib",
        path_str(&yaml),
        "--scale",
        "160x120",
        "--out",
        path_str(&out),
    ]);
    let text = std::fs::read_to_string(&out).unwrap();
    let value: toml::Value = toml::from_str(&text).unwrap();
    let fx = value["camera"]["fx"].as_float().unwrap();
    assert!((fx - 636.6533 / 9.0).abs() < 1e-9, "{text}");
    // And the TOML reads back.
    let again = ok(&["calib", path_str(&out)]);
    assert!(again.contains("width = 160"), "{again}");
    let bad = dir.path().join("cam.txt");
    std::fs::write(&bad, "x").unwrap();
    let o = run(&["calib", path_str(&bad)]);
    assert!(!o.status.success() && stderr(&o).contains("cam.txt"));
}

#[test]
fn bench_filter_reports_every_size() {
    let text = ok(&[
        "bench",
        "filter",
        "--no-peer",
        "--iterations",
        "20",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let cases = v["cases"].as_array().unwrap();
    let inputs: Vec<&str> = cases.iter().map(|c| c["input"].as_str().unwrap()).collect();
    assert_eq!(
        inputs,
        [
            "RGB8 160x120",
            "RGB8 320x240 -> 160x120",
            "RGB8 1440x1080 -> 160x120"
        ]
    );
    assert!(
        cases
            .iter()
            .all(|c| c["gatelight_fps"].as_f64().unwrap() > 0.0)
    );
    assert!(v["peer_error"].as_str().unwrap().contains("--no-peer"));
}

/// `bench stack` on a 30-frame default flight cached in `cache`, one warm pass, with
/// `extra` arguments: its JSON report.
fn bench_stack_json(cache: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "bench",
        "stack",
        "--frames",
        "30",
        "--warm-passes",
        "1",
        "--json",
    ];
    args.extend(["--cache", path_str(cache)]);
    args.extend(extra);
    serde_json::from_str(&ok(&args)).unwrap()
}

/// `bench stack`: the default flight through the real stack and the same work warm, one
/// row per stage with figures from both, the end-to-end latency of every run.
#[test]
fn bench_stack_sets_each_stage_in_the_stack_against_its_work_warm() {
    let dir = tempfile::tempdir().unwrap();
    let v = bench_stack_json(dir.path(), &["--runs", "2"]);
    let stages: Vec<&str> = v["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["stage"].as_str().unwrap())
        .collect();
    assert_eq!(stages, ["pencil", "infer", "pose", "mapper"]);
    for s in v["stages"].as_array().unwrap() {
        let in_stack = s["in_stack_p50_us"].as_array().unwrap();
        assert_eq!(in_stack.len(), 2, "{s}");
        assert!(in_stack.iter().all(|x| x.as_f64().unwrap() > 0.0), "{s}");
        assert!(s["warm_p50_us"].as_f64().unwrap() > 0.0, "{s}");
        assert!(s["ratio"].as_f64().unwrap() > 0.0, "{s}");
    }
    assert_eq!(v["end_to_end_p50_us"].as_array().unwrap().len(), 2);
    assert_eq!(v["frames"], 30);
    // No learner, no weights of its own: no second warm pass.
    assert!(v.get("last_weights").is_none(), "{v}");
    assert!(v["stages"][0].get("warm_last_weights_p50_us").is_none());
}

/// `bench stack --pipeline` with the learner beside the chain (the soak's pipeline, its
/// camera looping the flight, publishing every other step) for `--duration`: the warm
/// work measured again with the weights infer ended with; a pipeline without the
/// measured stages is refused by name before anything starts.
#[test]
fn bench_stack_runs_a_given_pipeline_and_refuses_one_without_the_chain() {
    let dir = tempfile::tempdir().unwrap();
    let soak =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/pipeline-soak.toml");
    let pipeline = std::fs::read_to_string(&soak).unwrap();
    let often = "\"--publish-every\", \"2\"";
    let publishing = pipeline
        .replace("\"--publish-every\", \"20\"", often)
        .replace("\"--steps-per-s\", \"2\"", "\"--steps-per-s\", \"8\"");
    assert!(
        publishing.contains(often),
        "the soak's learner arguments moved"
    );
    let publishing_path = dir.path().join("soak-publishing.toml");
    std::fs::write(&publishing_path, publishing).unwrap();
    let v = bench_stack_json(
        dir.path(),
        &[
            "--pipeline",
            path_str(&publishing_path),
            "--duration",
            "8s",
            "--runs",
            "1",
        ],
    );
    assert!(
        v["pipeline"]
            .as_str()
            .unwrap()
            .ends_with("soak-publishing.toml")
    );
    let last = v["last_weights"]
        .as_str()
        .expect("infer ran learnt weights");
    assert!(last.ends_with(".safetensors"), "{last}");
    for s in v["stages"].as_array().unwrap() {
        assert!(s["in_stack_p50_us"][0].as_f64().unwrap() > 0.0, "{s}");
        assert!(s["warm_last_weights_p50_us"].as_f64().unwrap() > 0.0, "{s}");
        assert!(s["ratio_last_weights"].as_f64().unwrap() > 0.0, "{s}");
    }
    let chainless = dir.path().join("chainless.toml");
    // The soak's pipeline less its pose stage.
    let pose = "[[stage]]\nname = \"pose\"\nargs = [\"--recording\", \"{recording}\"]\nrestart = \"on-failure\"\n";
    assert!(
        pipeline.contains(pose),
        "the soak pipeline's pose stage moved"
    );
    std::fs::write(&chainless, pipeline.replace(pose, "")).unwrap();
    let o = run(&[
        "bench",
        "stack",
        "--pipeline",
        path_str(&chainless),
        "--cache",
        path_str(dir.path()),
    ]);
    let err = stderr(&o);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("no pose stage"), "{err}");
}

#[test]
fn help_explains_every_command() {
    let text = ok(&["--help"]);
    for cmd in [
        "run",
        "synth",
        "label",
        "check",
        "filter",
        "import",
        "calib",
        "bench",
        "experiment",
    ] {
        assert!(text.contains(cmd), "--help lacks {cmd}:\n{text}");
    }
}

#[test]
fn shipped_calibrations_load() {
    let dir = workspace().join("config").join("cameras");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let text = ok(&["calib", path_str(&p)]);
        assert!(text.contains("kannala-brandt"), "{}: {text}", p.display());
        n += 1;
    }
    assert!(n >= 2);
}

#[test]
fn bench_model_reports_every_figure() {
    let text = ok(&[
        "bench",
        "model",
        "--no-peer",
        "--infer-iterations",
        "5",
        "--train-iterations",
        "1",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    for key in [
        "infer_b1_p50_ms",
        "infer_b1_p99_ms",
        "infer_b1_t1_p50_ms",
        "train_b32_p50_ms",
        "derpp_b32_p50_ms",
        "train_b32_paired_p50_ms",
        "derpp_over_train",
        "train_peak_rss_mb",
    ] {
        assert!(v[key].as_f64().unwrap() > 0.0, "{key}: {text}");
    }
    assert!(v["peer_error"].as_str().unwrap().contains("--no-peer"));
    assert!(!v["host"]["cpu"].as_str().unwrap().is_empty(), "{text}");
    assert_eq!(v["host"]["kernels"], expected_kernels(), "{text}");
}

/// Whether this CPU has AVX2 and FMA (the 8-lane kernels with fused multiply-adds).
#[cfg(target_arch = "x86_64")]
fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// The kernels this CPU should run, as the test process sees its features.
fn expected_kernels() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        let avx512 = std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512cd")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx512vl");
        if avx512 {
            "avx512"
        } else if has_avx2_fma() {
            "avx2"
        } else {
            "scalar"
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        "neon"
    }
}

/// `GATELIGHT_NO_AVX512` keeps the 8-lane kernels on any CPU, and says so.
#[cfg(target_arch = "x86_64")]
#[test]
fn bench_model_without_avx512_runs_the_8_lane_kernels() {
    let o = bin()
        .args([
            "bench",
            "model",
            "--no-peer",
            "--infer-iterations",
            "3",
            "--train-iterations",
            "1",
            "--json",
        ])
        .env("GATELIGHT_NO_AVX512", "1")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let want = if has_avx2_fma() { "avx2" } else { "scalar" };
    assert_eq!(v["host"]["kernels"], want);
}

#[test]
fn bench_ipc_measures_both_transports_and_sizes() {
    let text = ok(&["bench", "ipc", "--frames", "20", "--rate", "200", "--json"]);
    let cases: serde_json::Value = serde_json::from_str(&text).unwrap();
    let cases = cases.as_array().unwrap();
    assert_eq!(cases.len(), 2);
    assert_eq!(cases[1]["bytes"], 1440 * 1080 * 3);
    // The socket is a stream and loses nothing. The frames stream is latest-wins, as in
    // the stack: a frame that comes while the receiver is not scheduled overwrites the
    // one before (on a loaded machine, now and then), and the report accounts for every
    // frame sent.
    let every_frame_counted = |c: &serde_json::Value| {
        let (got, lost) = (&c["iceoryx2"]["received"], &c["iceoryx2"]["lost"]);
        assert!(got.as_u64().unwrap() >= 1, "{c}");
        assert_eq!(got.as_u64().unwrap() + lost.as_u64().unwrap(), 20, "{c}");
        assert_eq!(c["unix_socket"]["received"], 20, "{c}");
        assert_eq!(c["unix_socket"]["lost"], 0, "{c}");
    };
    for c in cases {
        every_frame_counted(c);
        for t in ["iceoryx2", "unix_socket"] {
            assert!(c[t]["p50_us"].as_f64().unwrap() > 0.0, "{t}: {c}");
        }
        assert!(c["p50_ratio"].as_f64().unwrap() > 0.0);
        assert_eq!(c["copied_at_send"], false, "{c}");
    }
    // The old way, each frame copied into its loan as it is sent: every frame accounted for.
    let text = ok(&[
        "bench",
        "ipc",
        "--frames",
        "20",
        "--rate",
        "200",
        "--json",
        "--copy-at-send",
    ]);
    let cases: serde_json::Value = serde_json::from_str(&text).unwrap();
    for c in cases.as_array().unwrap() {
        every_frame_counted(c);
        assert_eq!(c["copied_at_send"], true, "{c}");
    }
}

#[cfg(not(feature = "gstreamer"))]
#[test]
fn live_cameras_without_gstreamer_say_how_to_get_it() {
    for args in [
        &["bench", "camera"][..],
        &["stage", "camera", "--domain", "nogst", "--source", "test"][..],
    ] {
        let o = run(args);
        assert!(!o.status.success(), "{args:?}");
        let err = stderr(&o);
        assert!(err.contains("`gstreamer` feature"), "{args:?}: {err}");
    }
}

/// The stack's stamps, pose lookups, heartbeats and timeouts read `CLOCK_MONOTONIC` (and
/// the autopilot's boot clock through TIMESYNC), never the wall clock: a board whose
/// clock GPS or NTP sets mid-flight changes nothing. This keeps it so: no source file of
/// the workspace may read the wall clock, but for the ROS 2 bridge's conversion at its
/// boundary: ROS time (header stamps, rmw_zenoh's attachment) is the system clock by
/// definition, and the bridge moves stamps between it and the stack's clock there.
#[test]
fn no_source_reads_the_wall_clock() {
    fn walk(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
    let mut files = Vec::new();
    for krate in [
        "ipc",
        "vision",
        "network",
        "learning",
        "dataset",
        "sensors",
        "processes",
    ] {
        walk(&workspace().join(krate).join("src"), &mut files);
    }
    assert!(files.len() > 50, "{} source files found", files.len());
    // Spelt in pieces so that this file does not name them.
    let wall = [
        ["System", "Time"].concat(),
        ["CLOCK_", "REALTIME"].concat(),
        ["UNIX_", "EPOCH"].concat(),
    ];
    let boundary = workspace().join("processes/src/stages/ros2.rs");
    for f in files {
        if f == boundary {
            continue;
        }
        let text = std::fs::read_to_string(&f).unwrap();
        for w in &wall {
            assert!(
                !text.contains(w.as_str()),
                "{} reads the wall clock ({w})",
                f.display()
            );
        }
    }
}
