//! `gatelight map`: the stack's perception chain in one process on a recording, and the
//! map against its gates.

use crate::common::*;

/// The default recording of `gatelight run` (150 frames at 30 Hz, seed 7) with the
/// shipped weights: the mapper keeps the near, repeated detections and drops the rest
/// (0.15 m, one gate). Without the range window, the confirmation rules and the ray's
/// covariance the map of this flight has many false gates (below).
#[test]
fn the_shipped_weights_map_the_default_flight() {
    let dir = tempfile::tempdir().unwrap();
    let rec = shared_flight(150);
    let r: serde_json::Value =
        serde_json::from_str(&ok(&["map", "--recording", path_str(&rec), "--json"])).unwrap();
    assert_eq!(r["frames"], 150);
    let gates = r["gates"].as_array().unwrap();
    let confirmed: Vec<_> = gates.iter().filter(|g| g["confirmed"] == true).collect();
    assert!(!confirmed.is_empty(), "{r}");
    for g in &confirmed {
        assert!(g["observations"].as_u64().unwrap() >= 10, "{g}");
        assert!(g["error_m"].as_f64().unwrap() <= 0.3, "{g}");
        // The network's offsets across the rays as the fitted views measure them (h, v).
        let lateral = g["lateral_bias_m"].as_array().unwrap();
        assert!(
            lateral.len() == 2 && lateral.iter().all(|v| v.as_f64().unwrap().is_finite()),
            "{g}"
        );
    }
    let (mean, max) = (
        r["map_error_m"][0].as_f64().unwrap(),
        r["map_error_m"][1].as_f64().unwrap(),
    );
    assert!(mean <= max && max <= 0.3, "{r}");
    assert!(r["true_gates_found"].as_u64().unwrap() >= 1, "{r}");

    // Every rule loosened (no range window, 3 observations confirm, no merging, a wide
    // gate, no baseline, no loss of support) gives back a map full of false gates: what the
    // defaults remove.
    let loose: serde_json::Value = serde_json::from_str(&ok(&[
        "map",
        "--recording",
        path_str(&rec),
        "--json",
        "--min-range-m",
        "0",
        "--max-range-m",
        "inf",
        "--confirm-observations",
        "3",
        "--merge-m",
        "0",
        "--gating-m",
        "1.5",
        "--confirm-baseline-m",
        "0",
        "--lost-after-frames",
        "0",
    ]))
    .unwrap();
    let n = |v: &serde_json::Value| {
        v["gates"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|g| g["confirmed"] == true)
            .count()
    };
    assert!(n(&loose) > n(&r) + 2, "{} vs {}", n(&loose), n(&r));
    assert!(
        loose["map_error_m"][0].as_f64().unwrap() > 3.0 * mean,
        "{loose}"
    );

    // The table names every gate and the error; the plot and the history show each
    // confirmed gate converge, and the history ends where the report does; their folder
    // is made for them.
    let out = dir.path().join("plots");
    let (png, csv) = (out.join("map.png"), out.join("history.csv"));
    let text = ok(&[
        "map",
        "--recording",
        path_str(&rec),
        "--plot",
        path_str(&png),
        "--history",
        path_str(&csv),
    ]);
    assert!(text.contains("map against the truth: mean"), "{text}");
    assert!(text.contains("confirmed"), "{text}");
    let plot = image::open(&png).unwrap();
    assert_eq!((plot.width(), plot.height()), (1440, 480));
    let history = std::fs::read_to_string(&csv).unwrap();
    let mut lines = history.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    for g in &confirmed {
        let id = g["id"].to_string();
        let mine: Vec<&Vec<&str>> = rows.iter().filter(|r| r[col("id")] == id).collect();
        let last = mine.last().unwrap();
        assert_eq!(last[col("frame")], "149", "{last:?}");
        assert_eq!(last[col("confirmed")], "true");
        let error: f64 = last[col("error_m")].parse().unwrap();
        assert!(
            (error - g["error_m"].as_f64().unwrap()).abs() < 1e-9,
            "{last:?} vs {g}"
        );
        // Each gate's uncertainty goes out with it, and it shrinks as views come in.
        let sigma = |r: &Vec<&str>| r[col("sigma_max_m")].parse::<f64>().unwrap();
        assert!(sigma(last) < sigma(mine[0]), "{:?} .. {last:?}", mine[0]);
        let sd = g["sigma_m"].as_array().unwrap();
        assert_eq!(sd.len(), 3);
        assert!(sd.iter().all(|v| v.as_f64().unwrap() > 0.0), "{g}");
        assert!(g["views"].as_u64().unwrap() >= 2, "{g}");
    }

    // A reader that goes away (`gatelight map ... | head`) ends the report quietly.
    let mut child = bin()
        .args(["map", "--recording", path_str(&rec), "--json"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    let err = stderr(&o);
    assert!(!err.contains("panicked"), "{err}");
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(o.status.signal(), Some(libc::SIGPIPE), "{:?}", o.status);
}

#[test]
fn map_settings_that_cannot_work_stop_it_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    // Checked before the recording is read: this one does not exist.
    let rec = dir.path().join("nowhere");
    for (args, flag) in [
        (
            ["--min-range-m", "5", "--max-range-m", "1"],
            "--min-range-m",
        ),
        (
            ["--confirm-observations", "0", "--merge-m", "1"],
            "--confirm-observations",
        ),
        (
            ["--view-correlation", "2", "--merge-m", "1"],
            "--view-correlation",
        ),
        (
            ["--gate-height-min-m", "5", "--gate-height-max-m", "1"],
            "--gate-height-min-m",
        ),
        (["--max-views", "1", "--merge-m", "1"], "--max-views"),
        (
            ["--candidate-frames", "5", "--merge-m", "1"],
            "--candidate-frames",
        ),
        (
            [
                "--sigma-lateral-bias-m=-0.1",
                "--merge-m",
                "1",
                "--max-views=64",
            ],
            "--sigma-lateral-bias-m",
        ),
    ] {
        let mut all = vec!["map", "--recording", path_str(&rec)];
        all.extend(args);
        let o = run(&all);
        assert!(!o.status.success());
        let err = stderr(&o);
        assert!(err.contains(flag), "{err}");
        assert!(!err.contains("nowhere"), "the settings come first: {err}");
    }
}

#[test]
fn a_recording_without_poses_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let rec = synth_flight(dir.path(), 12);
    std::fs::remove_file(rec.join("poses.csv")).unwrap();
    let o = run(&["map", "--recording", path_str(&rec)]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(err.contains("poses.csv"), "{err}");
    assert!(err.contains(path_str(&rec)), "{err}");
}

/// Confirmed gates of a `gatelight map` report, and the report.
fn map_report(rec: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["map", "--recording", path_str(rec), "--json"];
    args.extend_from_slice(extra);
    serde_json::from_str(&ok(&args)).unwrap()
}

/// A perfect detector (the recording's labels) maps the gates where they stand; with
/// stated detector errors laid over it the map degrades, the same way for the same seed;
/// false detections scattered at random are never confirmed as gates.
#[test]
fn the_oracle_maps_the_gates_exactly_and_stated_errors_degrade_it() {
    let rec = shared_flight(150);
    let perfect = map_report(&rec, &["--detector", "oracle"]);
    let (mean, max) = (
        perfect["map_error_m"][0].as_f64().unwrap(),
        perfect["map_error_m"][1].as_f64().unwrap(),
    );
    assert!(
        max < 0.005,
        "the oracle's map is off by {mean} / {max} m: {perfect}"
    );
    assert!(
        perfect["true_gates_found"].as_u64().unwrap() >= 1,
        "{perfect}"
    );

    let noisy_args = [
        "--detector",
        "oracle",
        "--noise-centre-px",
        "2",
        "--noise-distance-m",
        "0.5",
        "--false-per-frame",
        "0.5",
        "--noise-seed",
        "3",
    ];
    let noisy = map_report(&rec, &noisy_args);
    assert_eq!(
        noisy,
        map_report(&rec, &noisy_args),
        "the seed repeats the run"
    );
    let other_seed = map_report(&rec, &[&noisy_args[..8], &["--noise-seed", "4"]].concat());
    assert_ne!(noisy["gates"], other_seed["gates"]);
    // About 75 false detections over 150 frames, on top of the true ones.
    let extra = noisy["detections"].as_u64().unwrap() - perfect["detections"].as_u64().unwrap();
    assert!((40..=110).contains(&extra), "{extra} false detections");
    let noisy_mean = noisy["map_error_m"][0].as_f64().unwrap();
    assert!(noisy_mean > max, "noise did not move the map: {noisy}");
    for g in noisy["gates"].as_array().unwrap() {
        if g["confirmed"] == true {
            assert!(
                g["error_m"].as_f64().unwrap() <= 0.5,
                "a false gate confirmed: {g}"
            );
        }
    }

    // Half the detections missed: about half of them reach the map.
    let missed = map_report(&rec, &["--detector", "oracle", "--miss-rate", "0.5"]);
    let (all, kept) = (
        perfect["detections"].as_u64().unwrap() as f64,
        missed["detections"].as_u64().unwrap() as f64,
    );
    assert!(
        (0.35..=0.65).contains(&(kept / all)),
        "{kept} of {all} kept"
    );
}

#[test]
fn bad_detector_noise_stops_it_naming_the_setting() {
    let dir = tempfile::tempdir().unwrap();
    let rec = synth_flight(dir.path(), 30);
    let o = run(&[
        "map",
        "--recording",
        path_str(&rec),
        "--noise-distance-m=-1",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("distance_m"), "{}", stderr(&o));
    let o = run(&["map", "--recording", path_str(&rec), "--miss-rate", "1.5"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("miss_rate"), "{}", stderr(&o));
}

/// The rows of an `--observations` CSV: (true range, range, refined).
fn observation_rows(path: &std::path::Path) -> Vec<(f64, f64, bool)> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| head.iter().position(|h| *h == name).unwrap();
    let (t, r, f) = (col("true_range_m"), col("range_m"), col("refined"));
    lines
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            (v[t].parse().unwrap(), v[r].parse().unwrap(), v[f] == "true")
        })
        .collect()
}

/// The gate's outline fitted to the pencil image moves the network's detections nearer
/// their true range (docs/MAP.md, "The gate's size as a range cue"), and is off on
/// request.
#[test]
fn the_range_fit_brings_near_detections_to_their_true_range() {
    let dir = tempfile::tempdir().unwrap();
    let rec = shared_flight(150);
    let (on, off) = (dir.path().join("on.csv"), dir.path().join("off.csv"));
    let fitted = map_report(&rec, &["--observations", path_str(&on)]);
    let plain = map_report(
        &rec,
        &["--range-fit", "false", "--observations", path_str(&off)],
    );
    assert_eq!(plain["refined"], 0, "{plain}");
    assert!(fitted["refined"].as_u64().unwrap() > 0, "{fitted}");
    assert_eq!(
        fitted["detections"], plain["detections"],
        "the fit makes no detection"
    );
    let near = |rows: &[(f64, f64, bool)], refined_only: bool| {
        let e: Vec<f64> = rows
            .iter()
            .filter(|(t, _, f)| (1.0..3.0).contains(t) && (*f || !refined_only))
            .map(|(t, r, _)| (r - t).abs())
            .collect();
        (e.iter().sum::<f64>() / e.len().max(1) as f64, e.len())
    };
    let (moved, n_moved) = near(&observation_rows(&on), true);
    let (network, n) = near(&observation_rows(&off), false);
    assert!(
        n_moved >= 5 && n >= 10,
        "{n_moved} moved of {n} near detections"
    );
    assert!(
        moved < 0.75 * network,
        "moved detections {moved:.2} m from their range, the network's {network:.2} m"
    );
}

#[test]
fn a_gate_without_a_frame_stops_the_pose_stage_naming_its_flags() {
    let dir = tempfile::tempdir().unwrap();
    let rec = synth_flight(dir.path(), 10);
    let o = run(&[
        "stage",
        "pose",
        "--recording",
        path_str(&rec),
        "--gate-inner-size-m",
        "2.0",
        "--gate-outer-size-m",
        "1.5",
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("--gate-inner-size-m") && e.contains("outer larger"),
        "{e}"
    );
}

/// A stack run's infer trace (`stage infer --trace`) replayed by `gatelight map
/// --detections-trace` gives the map the stack published: the frames and outputs that
/// flew, through the same pose and mapper code, so that runs with an online learner can be
/// mapped again exactly. A trace of another grid is refused, naming the file and frame.
#[test]
fn a_stack_runs_trace_maps_again_as_the_stack_mapped() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let rec = shared_flight(150);
    let trace = tmp.path().join("trace.csv");
    let p = pipeline(tmp.path(), |t| {
        t.replace(
            "args = [\"--weights\", \"{weights}\"]",
            &format!(
                "args = [\"--weights\", \"{{weights}}\", \"--trace\", \"{}\"]",
                path_str(&trace)
            ),
        )
    });
    let (s, text) = run_stack(
        &domain("map-trace"),
        &p,
        tmp.path(),
        &["--recording".as_ref(), rec.as_os_str()],
    );
    let trace_text = std::fs::read_to_string(&trace).unwrap();
    let traced = trace_text.lines().count();
    assert!(traced >= 100, "{traced} traced frames\n{text}");
    let r = map_report(&rec, &["--detections-trace", path_str(&trace)]);
    assert_eq!(r["frames"], traced, "{r}");
    let stages = &s["stages"];
    let passed_on = stages["pose"]["dropped"] == 0
        && stages["mapper"]["dropped"] == 0
        && stages["pose"]["frames_in"] == stages["infer"]["frames_out"];
    let (stack, replay) = (&s["map_error_m"], &r["map_error_m"]);
    assert!(!stack.is_null(), "{s}");
    if passed_on {
        // Every traced frame reached the map: the same map to the last bit.
        assert_eq!(stack["mean"], replay[0], "{s}\n{r}");
        assert_eq!(stack["max"], replay[1], "{s}\n{r}");
        let confirmed = r["gates"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|g| g["confirmed"] == true)
            .count();
        assert_eq!(s["map"].as_array().unwrap().len(), confirmed, "{s}\n{r}");
    } else {
        // A frame dropped between infer and the map (a loaded machine) moves it a little.
        let d = (stack["mean"].as_f64().unwrap() - replay[0].as_f64().unwrap()).abs();
        assert!(d < 0.05, "{stages}\n{s}\n{r}");
    }

    // Refused, naming the file and the frame: a trace of another grid, and one of another
    // recording (a frame this one does not have).
    let (seq, rest) = trace_text.lines().next().unwrap().split_once(',').unwrap();
    let (_, rest) = rest.split_once(',').unwrap();
    let bad = tmp.path().join("bad.csv");
    for (text, why) in [
        (
            "0,3,0,1,100,0,0.5,0.25\n".to_string(),
            ["frame 3", "2 outputs"],
        ),
        (
            format!("{seq},99999,{rest}\n"),
            ["frame 99999", "another recording"],
        ),
    ] {
        std::fs::write(&bad, text).unwrap();
        let o = run(&[
            "map",
            "--recording",
            path_str(&rec),
            "--detections-trace",
            path_str(&bad),
        ]);
        assert!(!o.status.success());
        let e = stderr(&o);
        assert!(
            e.contains("bad.csv") && why.iter().all(|w| e.contains(w)),
            "{e}"
        );
    }
}
