//! `gatelight detect`: the pencil filter and the shipped detector on a recording (with its
//! truth beside) and on loose pictures, colour and gray; a file that is no picture is
//! named, counted and skipped.

use crate::common::*;

fn lines(text: &str) -> Vec<serde_json::Value> {
    text.lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

#[test]
fn a_recording_is_drawn_with_its_detections_beside_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let rec = synth_flight(&dir.path().join("rec"), 12);
    let out = dir.path().join("seen");
    let frames = lines(&ok(&[
        "detect",
        path_str(&rec),
        "--out",
        path_str(&out),
        "--json",
    ]));
    assert_eq!(frames.len(), 12);
    // The shipped weights find the gates the labels have in view, where they are: most
    // true gates have a detection within 10 model-input pixels.
    let (mut truths, mut matched) = (0, 0);
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(f["frame"], k as u64, "{f}");
        let drawn = std::path::PathBuf::from(f["drawn"].as_str().unwrap());
        assert!(drawn.starts_with(&out), "{f}");
        let img = image::open(&drawn).unwrap();
        // The frame, its pencil image and the truth: three 640 x 480 panels.
        assert_eq!((img.width(), img.height()), (1920, 480));
        let detections = f["detections"].as_array().unwrap();
        for t in f["truth"]
            .as_array()
            .expect("a recording with labels has truth")
        {
            truths += 1;
            let near = detections.iter().any(|d| {
                let du = d["u_px"].as_f64().unwrap() - t["u_px"].as_f64().unwrap();
                let dv = d["v_px"].as_f64().unwrap() - t["v_px"].as_f64().unwrap();
                du.hypot(dv) <= 10.0
            });
            matched += usize::from(near);
        }
        for d in detections {
            assert!(d["confidence"].as_f64().unwrap() >= 0.5, "{d}");
        }
    }
    assert!(truths >= 6, "{truths} true gates in view");
    assert!(
        matched * 3 >= truths * 2,
        "{matched} of {truths} true gates detected"
    );

    // Loose pictures: a colour frame, the same frame in gray, and a file that is none.
    let photos = dir.path().join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    let frame = image::open(rec.join("frames/000000.png")).unwrap();
    frame.to_rgb8().save(photos.join("a-colour.png")).unwrap();
    frame.to_luma8().save(photos.join("b-gray.png")).unwrap();
    std::fs::write(photos.join("c-broken.png"), b"not a picture").unwrap();
    let drawn = dir.path().join("drawn");
    let o = run(&[
        "detect",
        path_str(&photos),
        "--out",
        path_str(&drawn),
        "--json",
    ]);
    assert!(!o.status.success(), "a broken picture must fail the run");
    let err = stderr(&o);
    assert!(err.contains("c-broken.png"), "{err}");
    let seen = lines(&stdout(&o));
    assert_eq!(seen.len(), 2, "{seen:?}");
    for f in &seen {
        assert!(f.get("truth").is_none(), "{f}");
        assert!(!f["detections"].as_array().unwrap().is_empty(), "{f}");
        let img = image::open(f["drawn"].as_str().unwrap()).unwrap();
        assert_eq!((img.width(), img.height()), (1280, 480));
    }
    // Gray or colour, the gate is found in the same place.
    let centre = |f: &serde_json::Value| {
        let d = &f["detections"][0];
        (d["u_px"].as_f64().unwrap(), d["v_px"].as_f64().unwrap())
    };
    let ((u0, v0), (u1, v1)) = (centre(&seen[0]), centre(&seen[1]));
    assert!((u0 - u1).hypot(v0 - v1) <= 6.0, "{:?}", (u0, v0, u1, v1));

    // Without --json: a line per frame and the summary.
    let text = ok(&["detect", path_str(&photos.join("a-colour.png"))]);
    let n = seen[0]["detections"].as_array().unwrap().len();
    assert!(
        text.contains(&format!("a-colour.png: {n} detections: (")),
        "{text}"
    );
    assert!(text.contains("1 frames"), "{text}");

    // Pictures and recordings together, in the order given.
    let both = lines(&ok(&[
        "detect",
        path_str(&photos.join("a-colour.png")),
        path_str(&rec),
        "--json",
    ]));
    assert_eq!(both.len(), 13);
    assert!(
        both[0]["image"].as_str().unwrap().ends_with("a-colour.png"),
        "{}",
        both[0]
    );
    assert_eq!(both[1]["frame"], 0);
    assert_eq!(both[0]["detections"], seen[0]["detections"]);
}

#[test]
fn bad_weights_stop_it_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("w.safetensors");
    std::fs::write(&weights, b"garbage").unwrap();
    let o = run(&[
        "detect",
        path_str(dir.path()),
        "--weights",
        path_str(&weights),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("w.safetensors"), "{}", stderr(&o));
}
