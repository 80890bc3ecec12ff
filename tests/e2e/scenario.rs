//! `gatelight run --scenario`: a short lights-down flight through the real stack, frozen,
//! with DER++ online, and with DER++ on a drifting VIO pose labelled from the gate map,
//! scored per window on the live frames and on a held-out set; a bad scenario stops
//! before anything is rendered or started.

use crate::common::*;

/// The shipped scenario, shortened: 8 s, the light down to 20 % after 4 s.
fn short_scenario(dir: &std::path::Path) -> std::path::PathBuf {
    let text =
        std::fs::read_to_string(workspace().join("config/scenarios/lights-down.toml")).unwrap();
    let start = text.find("[recording]").unwrap();
    let end = text.find("# The VIO drift").unwrap();
    let recording = "[recording]\nseed = 21\nframe_rate_hz = 30.0\nduration_s = 8.0\nlight_steps = [\n    { from_s = 0.0, percent = 100.0 },\n    { from_s = 4.0, percent = 20.0 },\n]\n\n";
    let text = format!("{}{recording}{}", &text[..start], &text[end..])
        .replace("window_s = 10.0", "window_s = 4.0")
        .replace(
            "runs = [\"frozen\", \"naive\", \"derpp\", \"derpp-map\", \"derpp-survey\"]",
            "runs = [\"frozen\", \"derpp\", \"derpp-map\"]",
        )
        .replace("frames = 300", "frames = 30")
        .replace("frames = 200", "frames = 20")
        .replace("\"--steps-per-s\", \"4\"", "\"--steps-per-s\", \"6\"")
        .replace("\"--publish-every\", \"20\"", "\"--publish-every\", \"3\"")
        // Every third step, whatever the AP: the swaps are what this test checks.
        .replace("\"--publish\", \"improved-ap\"", "\"--publish\", \"every\"")
        .replace("name = \"lights-down\"", "name = \"short\"");
    for key in [
        "window_s = 4.0",
        "\"derpp-map\"]",
        "frames = 30",
        "frames = 20",
        "\"6\"",
        "\"3\"",
        "\"every\"",
        "\"short\"",
    ] {
        assert!(text.contains(key), "{key} not set");
    }
    let path = dir.join("short.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_short_lights_down_flight_is_scored_frozen_with_der_plus_plus_and_on_vio() {
    let tmp = tempfile::tempdir().unwrap();
    let scenario = short_scenario(tmp.path());
    // The runs and the start weights from the command line, not the file.
    let text = std::fs::read_to_string(&scenario).unwrap();
    let text = text.replace(
        "runs = [\"frozen\", \"derpp\", \"derpp-map\"]",
        "runs = [\"naive\"]",
    );
    assert!(text.contains("runs = [\"naive\"]"));
    std::fs::write(&scenario, text).unwrap();
    let weights = workspace().join("models/pencilnet-synth-night-100.safetensors");
    let (out, cache, json) = (
        tmp.path().join("out"),
        tmp.path().join("cache"),
        tmp.path().join("summary.json"),
    );
    let o = bin()
        .args([
            "run",
            "--scenario",
            path_str(&scenario),
            "--out",
            path_str(&out),
            "--runs",
            "frozen,derpp,derpp-map",
            "--weights",
            path_str(&weights),
        ])
        .args([
            "--cache",
            path_str(&cache),
            "--summary-json",
            path_str(&json),
        ])
        .args(["--domain", &format!("scn{}", std::process::id())])
        // The learner says at info which loss it trains with.
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    let (text, err) = (stdout(&o), stderr(&o));
    assert!(o.status.success(), "{text}\n{err}");
    assert!(
        text.contains("frozen") && text.contains("derpp") && text.contains("plot:"),
        "{text}"
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let runs = s["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 3);
    assert!(
        !out.join("start-weights.safetensors").exists(),
        "the built-in start weights were used"
    );
    for run in runs {
        let windows = run["windows"].as_array().unwrap();
        assert_eq!(windows.len(), 2, "{run}");
        assert_eq!(windows[0]["light_percent"], 100.0);
        assert_eq!(windows[1]["light_percent"], 20.0);
        for w in windows {
            assert!(w["frames"].as_u64().unwrap() > 60, "{w}");
            let live = w["live_ap"].as_f64().unwrap();
            let held = w["remembered_ap"].as_f64().unwrap();
            assert!(
                (0.0..=1.0).contains(&live) && (0.0..=1.0).contains(&held),
                "{w}"
            );
        }
        assert!(
            run["stack"]["frames_captured"].as_u64().unwrap() >= 240,
            "{run}"
        );
    }
    let (frozen, derpp) = (&runs[0], &runs[1]);
    assert_eq!(frozen["variant"], "frozen");
    assert_eq!(frozen["stack"]["weights"]["published"], 0);
    let fw = frozen["windows"].as_array().unwrap();
    assert_eq!(
        fw[0]["remembered_ap"], fw[1]["remembered_ap"],
        "frozen weights changed"
    );
    assert!(fw.iter().all(|w| w["model_version"] == 0));
    let dw = derpp["stack"]["weights"].clone();
    assert!(dw["published"].as_u64().unwrap() >= 2, "{dw}");
    assert!(dw["swapped"].as_u64().unwrap() >= 1, "{dw}");
    assert_eq!(dw["rejected"], 0, "{dw}");
    assert!(derpp["windows"][1]["model_version"].as_u64().unwrap() >= 1);
    let lat = &derpp["stack"]["infer_latency_us"];
    assert!(lat["steady"]["p99"].as_f64().unwrap() > 0.0, "{lat}");
    assert!(lat["swap_frames"].as_u64().unwrap() >= 1, "{lat}");
    // The scenario's loss reached the learner.
    let loss = std::fs::read_to_string(out.join("derpp/learner-loss.toml")).unwrap();
    assert!(loss.contains("distance = 1.0"), "{loss}");
    assert!(
        err.contains("learner: loss weights xy 5 obj 5 noobj 5 distance 1 orientation 5"),
        "{err}"
    );
    // The run without motion capture flew on the drifting pose and learnt from the map.
    let map_run = &runs[2];
    assert_eq!(map_run["variant"], "derpp-map");
    let mw = &map_run["stack"]["weights"];
    assert!(mw["published"].as_u64().unwrap() >= 1, "{mw}");
    assert!(err.contains("VIO drift after"), "{err}");
    assert!(err.contains("learner: the map has its first gate"), "{err}");
    // The kept versions are the ones infer was given, and the plot is a PNG.
    assert!(out.join("derpp/published/v000001.safetensors").is_file());
    assert!(out.join("derpp/trace.csv").is_file() && out.join("frozen/trace.csv").is_file());
    let png = image::open(out.join("short.png")).unwrap();
    assert_eq!((png.width(), png.height()), (1440, 480));
}

#[test]
fn a_bad_scenario_stops_before_anything_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let scenario = short_scenario(tmp.path());
    let text = std::fs::read_to_string(&scenario).unwrap();
    std::fs::write(&scenario, text.replace("\"derpp-map\"]", "\"dreaming\"]")).unwrap();
    let out = tmp.path().join("out");
    let o = run(&[
        "run",
        "--scenario",
        path_str(&scenario),
        "--out",
        path_str(&out),
    ]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("short.toml") && err.contains("dreaming"),
        "{err}"
    );
    assert!(!out.exists(), "something was written");
    // Start weights that are not there stop it too, naming them.
    let o = run(&[
        "run",
        "--scenario",
        "lights-down",
        "--weights",
        "no-such.safetensors",
        "--out",
        path_str(&out),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no-such.safetensors"), "{}", stderr(&o));
    assert!(!out.exists(), "something was written");
    let o = run(&["run", "--scenario", "lights-up"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("lights-down"), "{}", stderr(&o));
}
