//! `gatelight map`: the stack's perception chain in one process on a recording, and the
//! map against its gates.

mod common;

use common::*;

/// The default recording of `gatelight run` (150 frames at 30 Hz, seed 7) with the
/// shipped weights: the mapper keeps the near, repeated detections and drops the rest
/// (0.15 m, one gate). Before the range window, confirmation and the ray's covariance (the
/// mapper until 2026-12-13) the map of this flight was 15 gates and 3.00 m off.
#[test]
fn the_shipped_weights_map_the_default_flight() {
    let dir = tempfile::tempdir().unwrap();
    let rec = synth_flight(dir.path(), 150);
    let r: serde_json::Value =
        serde_json::from_str(&ok(&["map", "--recording", path_str(&rec), "--json"])).unwrap();
    assert_eq!(r["frames"], 150);
    let gates = r["gates"].as_array().unwrap();
    let confirmed: Vec<_> = gates.iter().filter(|g| g["confirmed"] == true).collect();
    assert!(!confirmed.is_empty(), "{r}");
    for g in &confirmed {
        assert!(g["observations"].as_u64().unwrap() >= 10, "{g}");
        assert!(g["error_m"].as_f64().unwrap() <= 0.3, "{g}");
    }
    let (mean, max) = (
        r["map_error_m"][0].as_f64().unwrap(),
        r["map_error_m"][1].as_f64().unwrap(),
    );
    assert!(mean <= max && max <= 0.3, "{r}");
    assert!(r["true_gates_found"].as_u64().unwrap() >= 1, "{r}");

    // The old mapper's settings, all of them loosened, give back a map full of false gates:
    // what the defaults remove.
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

    // The table names every gate and the error.
    let text = ok(&["map", "--recording", path_str(&rec)]);
    assert!(text.contains("map against the truth: mean"), "{text}");
    assert!(text.contains("confirmed"), "{text}");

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
