//! `gatelight train` and `gatelight eval` end to end, and an independent recomputation
//! of the metrics from `--predictions-out`.

use crate::common::*;

#[test]
fn train_then_eval_and_the_metrics_recompute_independently() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    synth(&data, 60, "100,10", 8);
    let weights = dir.path().join("w").join("pencilnet.safetensors");
    let text = ok(&[
        "train",
        "--data",
        path_str(&data),
        "--out",
        path_str(&weights),
        "--epochs",
        "2",
        "--batch-size",
        "16",
        "--bn-momentum",
        "0.9",
        "--seed",
        "3",
    ]);
    assert!(
        text.contains("training on 42 samples, validating on 6"),
        "{text}"
    );
    let prov: serde_json::Value =
        serde_json::from_slice(&std::fs::read(weights.with_extension("json")).unwrap()).unwrap();
    assert_eq!(prov["epochs_run"], 2);
    assert!(prov["data_hash"].as_str().unwrap().starts_with("sha256:"));
    assert_eq!(prov["config"]["seed"], 3);

    let preds = dir.path().join("pred.jsonl");
    let json = ok(&[
        "eval",
        "--data",
        path_str(&data),
        "--weights",
        path_str(&weights),
        "--json",
        "--predictions-out",
        path_str(&preds),
    ]);
    let ours: serde_json::Value = serde_json::from_str(&json).unwrap();
    for key in [
        "samples",
        "gates",
        "params",
        "E_c_px",
        "E_d_m",
        "E_theta_rad",
        "AP",
        "AP_centre",
        "per_level",
    ] {
        assert!(!ours[key].is_null(), "eval --json lacks {key}: {json}");
    }
    assert_eq!(ours["samples"], 12);
    assert_eq!(ours["params"], 31_580);
    assert_eq!(std::fs::read_to_string(&preds).unwrap().lines().count(), 12);

    let Some(python) = peer_python() else { return };
    // Python's safetensors reads the weights with the documented names and shapes.
    let read = format!(
        "from safetensors.numpy import load_file\n\
         import json\n\
         w = load_file({:?})\n\
         print(json.dumps({{k: list(v.shape) for k, v in w.items()}}))",
        path_str(&weights)
    );
    let o = std::process::Command::new(&python)
        .args(["-c", &read])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let shapes: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(shapes.as_object().unwrap().len(), 6 * 6 + 2);
    assert_eq!(
        shapes["block1.conv.weight"],
        serde_json::json!([16, 3, 3, 3])
    );
    assert_eq!(shapes["block2.bn.running_var"], serde_json::json!([32]));
    assert_eq!(shapes["dense.weight"], serde_json::json!([60, 240]));
    let script = workspace().join("tools").join("peers").join("metrics.py");
    let o = std::process::Command::new(&python)
        .arg(script)
        .arg(&preds)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let theirs: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let close = |a: &serde_json::Value, b: &serde_json::Value, what: &str| {
        let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
        assert!(
            (a - b).abs() <= 1e-5 * a.abs().max(1.0),
            "{what}: gatelight {a} vs numpy {b}"
        );
    };
    let keys = [
        "samples",
        "gates",
        "E_c_px",
        "E_d_m",
        "E_theta_rad",
        "E_c_cells",
        "AP",
        "AP_centre",
    ];
    for key in keys {
        close(&ours[key], &theirs[key], key);
    }
    for level in ["100", "10"] {
        for key in keys {
            close(
                &ours["per_level"][level][key],
                &theirs["per_level"][level][key],
                &format!("{level}% {key}"),
            );
        }
    }
}

#[test]
fn bad_weights_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    synth(&data, 5, "100", 1);
    let weights = dir.path().join("broken.safetensors");
    std::fs::write(&weights, b"not safetensors").unwrap();
    let o = run(&[
        "eval",
        "--data",
        path_str(&data),
        "--weights",
        path_str(&weights),
        "--split",
        "all",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("broken.safetensors"), "{}", stderr(&o));
    let o = run(&[
        "train",
        "--data",
        path_str(&data),
        "--out",
        path_str(&weights),
        "--schedule",
        "fast",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("--schedule `fast`"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn shipped_weights_run_and_their_provenance_matches_the_docs() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let weights = root.join("models").join("pencilnet-synth.safetensors");
    let bytes = std::fs::read(&weights).unwrap();
    let config = gatelight_network::spec::PencilNetConfig::default();
    // The inference fast path accepts the file (names, sizes, finite values).
    let mut folded =
        gatelight_network::inference::InferenceNet::from_safetensors(&bytes, &config).unwrap();
    let mut out = vec![0f32; 60];
    folded.forward(&vec![0.2; 120 * 160], &mut out).unwrap();
    assert!(out.iter().all(|v| v.is_finite()));
    let provenance: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("models").join("pencilnet-synth.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(provenance["train_samples"], 4735);
    assert_eq!(provenance["config"]["hflip"], false);
    let ap = provenance["final_validation"]["AP"].as_f64().unwrap();
    let readme = std::fs::read_to_string(root.join("models").join("README.md")).unwrap();
    assert!(
        (ap - 0.797).abs() < 5e-4,
        "validation AP {ap}: docs/RESULTS.md quotes 0.797"
    );
    assert!(readme.contains("config/train/synth-offline.toml"));
    let shipped: toml::Value = toml::from_str(
        &std::fs::read_to_string(root.join("config/train/synth-offline.toml")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        shipped["max_epochs"].as_integer(),
        provenance["config"]["max_epochs"].as_i64()
    );
    for term in ["xy", "obj", "noobj", "distance", "orientation"] {
        assert_eq!(
            shipped["loss"][term].as_float(),
            provenance["config"]["loss"][term].as_f64(),
            "the shipped config's loss ({term}) is the one the weights were trained with"
        );
    }
}

#[test]
fn the_night_weights_run_and_their_provenance_matches_the_docs() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let bytes = std::fs::read(root.join("models/pencilnet-synth-night.safetensors")).unwrap();
    let config = gatelight_network::spec::PencilNetConfig::default();
    let mut net =
        gatelight_network::inference::InferenceNet::from_safetensors(&bytes, &config).unwrap();
    let mut out = vec![0f32; 60];
    net.forward(&vec![0.2; 120 * 160], &mut out).unwrap();
    assert!(out.iter().all(|v| v.is_finite()));
    let provenance: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("models/pencilnet-synth-night.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(provenance["train_samples"], 14195);
    assert_eq!(provenance["best_epoch"], 26);
    let readme = std::fs::read_to_string(root.join("models/README.md")).unwrap();
    let quoted = |provenance: &serde_json::Value| {
        let ap = provenance["final_validation"]["AP"].as_f64().unwrap();
        assert!(
            readme.contains(&format!("validation AP {ap:.3}")),
            "models/README.md quotes another validation AP than {ap:.3}"
        );
    };
    quoted(&provenance);
    let full_light: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("models/pencilnet-synth-night-100.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(full_light["levels"], serde_json::json!([100.0]));
    assert_eq!(full_light["train_samples"], 5679);
    quoted(&full_light);
    let bytes = std::fs::read(root.join("models/pencilnet-synth-night-100.safetensors")).unwrap();
    gatelight_network::inference::InferenceNet::from_safetensors(&bytes, &config).unwrap();
}

/// `gatelight train` killed with SIGKILL at seeded random moments, over and over, into
/// the folder of an earlier run's weights: what is left is always the old weights or the
/// new ones, each loading, and a weights file never lacks its provenance record (the
/// record is written first and names the bytes it describes by their SHA-256).
#[test]
fn train_killed_at_any_moment_leaves_weights_that_load_with_their_record() {
    use gatelight_learning::data::bytes_hash;
    use gatelight_network::detector::Detector;
    use gatelight_network::spec::PencilNetConfig;
    use rand::{Rng, SeedableRng};

    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    synth(&data, 60, "100", 8);
    let weights = dir.path().join("w.safetensors");
    let record = weights.with_extension("json");
    let train = |seed: &str| {
        let mut c = bin();
        c.args([
            "train",
            "--data",
            path_str(&data),
            "--out",
            path_str(&weights),
        ])
        .args(["--epochs", "1", "--batch-size", "16", "--seed", seed])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null());
        c
    };
    let hashes = || {
        let w = std::fs::read(&weights).expect("the weights are there");
        Detector::load(&w, &PencilNetConfig::default(), &candle_core::Device::Cpu)
            .expect("the weights load");
        let r: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&record).expect("the record is there"))
                .expect("the record parses");
        (
            bytes_hash(&w),
            r["weights_sha256"].as_str().unwrap().to_string(),
        )
    };
    // The new run's bytes, known from a whole run (training is deterministic).
    let started = std::time::Instant::now();
    assert!(train("2").status().unwrap().success());
    let whole = started.elapsed();
    let new = hashes();
    assert_eq!(new.0, new.1);
    assert!(train("1").status().unwrap().success());
    let old = hashes();
    assert_ne!(old.0, new.0);

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(19);
    let (mut olds, mut news, mut between) = (0, 0, 0);
    for _ in 0..16 {
        let after = whole.mul_f64(rng.random_range(0.0..1.2));
        let mut child = train("2").spawn().unwrap();
        std::thread::sleep(after);
        kill(child.id() as i32, libc::SIGKILL);
        let _ = child.wait();
        let (w, r) = hashes();
        match (w == old.0, r == old.0) {
            (true, true) => olds += 1,
            (false, false) => {
                assert_eq!((&w, &r), (&new.0, &new.0));
                news += 1;
            }
            // Killed between the record and the weights: the old weights, the new record.
            (true, false) => {
                assert_eq!(r, new.0);
                between += 1;
            }
            (false, true) => panic!("new weights with the old record"),
        }
        if (&w, &r) != (&old.0, &old.0) {
            // Back to the old pair for the next kill.
            assert!(train("1").status().unwrap().success());
        }
    }
    eprintln!("16 kills: {olds} left the old pair, {news} the new, {between} in between");
    assert_eq!(olds + news + between, 16);
}

/// `gatelight train` onto a disk with room for one weights file, where an earlier run's
/// weights already are: the run fails naming the weights' path and the full disk, and
/// the earlier weights are as they were, no temporary file beside them.
#[test]
fn train_on_a_full_disk_fails_naming_the_path_and_keeps_the_old_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(disk) = SmallDisk::mount_or_skip(&tmp.path().join("disk"), 256) else {
        return;
    };
    let data = tmp.path().join("d");
    synth(&data, 60, "100", 8);
    let weights = disk.0.join("w.safetensors");
    let train = |seed: &str| {
        run(&[
            "train",
            "--data",
            path_str(&data),
            "--out",
            path_str(&weights),
            "--epochs",
            "1",
            "--batch-size",
            "16",
            "--seed",
            seed,
        ])
    };
    let first = train("1");
    assert!(first.status.success(), "{}", stderr(&first));
    let old = std::fs::read(&weights).unwrap();
    let again = train("2");
    let err = stderr(&again);
    assert!(
        !again.status.success(),
        "a full disk took a second weights file"
    );
    assert!(
        err.contains("No space left on device") && err.contains(path_str(&weights)),
        "{err}"
    );
    assert_eq!(
        std::fs::read(&weights).unwrap(),
        old,
        "the old weights changed"
    );
    let left = temporaries(&disk.0);
    assert!(left.is_empty(), "{left:?}");
}
