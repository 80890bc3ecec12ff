//! `gatelight soak` on the stack, shortened for CI: with the learner nothing grows after
//! the warm-up, and a stage that leaks is found and named.

use std::process::Output;

use crate::common::*;
use crate::stack::recording;

/// `gatelight soak` as a user runs it, shortened: the stack with the DER++ learner
/// checkpointing on a looped recording (without it where `learner` is false), every
/// process sampled each second. The learner's window and replay memory are a quarter of
/// the shipped soak's (64 and 50 frames), so that its allocator settles within a
/// CI-sized warm-up.
fn soak(
    name: &str,
    duration: &str,
    warmup: &str,
    learner: bool,
    env: &[(&str, &str)],
) -> (Output, serde_json::Value) {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("soak");
    let text = std::fs::read_to_string(workspace().join("config/pipeline-soak.toml")).unwrap();
    let mut edited = text
        .replace("\"--window\", \"256\"", "\"--window\", \"64\"")
        .replace("\"--buffer\", \"200\"", "\"--buffer\", \"50\"");
    assert_ne!(edited, text);
    if !learner {
        let at = edited.find("[[stage]]\nname = \"learner\"").unwrap();
        let end = at + 1 + edited[at + 1..].find("[[stage]]").unwrap();
        edited.replace_range(at..end, "");
    }
    let pipeline = tmp.path().join("pipeline-soak.toml");
    std::fs::write(&pipeline, edited).unwrap();
    let mut c = bin();
    c.env("RUST_LOG", "warn")
        .args(["soak", "--duration", duration, "--warmup", warmup])
        .arg("--pipeline")
        .arg(&pipeline)
        .args(["--domain", &domain(name), "--recording"])
        .arg(recording())
        .arg("--weights")
        .arg(weights())
        .arg("--out")
        .arg(&out)
        .envs(env.iter().copied());
    let o = c.output().unwrap();
    let report = std::fs::read_to_string(out.join("soak.json"))
        .unwrap_or_else(|e| panic!("no soak.json ({e})\n{}\n{}", stdout(&o), stderr(&o)));
    assert!(
        std::fs::metadata(out.join("resources.png")).unwrap().len() > 10_000,
        "the plot is missing"
    );
    assert!(
        !learner || out.join("state/learner.safetensors").is_file(),
        "no checkpoint"
    );
    (o, serde_json::from_str(&report).unwrap())
}

/// 105 s of the stack with the learner (its memories a quarter of the shipped soak's):
/// after a minute of warm-up no process's resident memory floor rises by more than the
/// tolerance, no descriptor, thread or shared-memory file is added, nothing restarts (the
/// long run's figures: docs/RELIABILITY.md).
#[test]
fn a_105_s_soak_with_the_learner_grows_nothing_after_its_warmup() {
    let _slot = Slot::take();
    let (o, r) = soak("soak", "105s", "60s", true, &[]);
    let text = stdout(&o);
    assert!(o.status.success(), "{text}\n{}", stderr(&o));
    assert!(text.contains("nothing grew after the warm-up"), "{text}");
    assert_eq!(r["passed"], true, "{}", r["grew"]);
    let processes = r["trends"]["processes"].as_array().unwrap();
    let names: Vec<&str> = processes
        .iter()
        .map(|p| p["process"].as_str().unwrap())
        .collect();
    for stage in [
        "supervisor",
        "mapper",
        "pose",
        "infer",
        "pencil",
        "learner",
        "camera",
    ] {
        assert!(names.contains(&stage), "{stage} not sampled: {names:?}");
    }
    for p in processes {
        // Once a second over the 45 s after the warm-up.
        let n = p["samples"].as_u64().unwrap();
        assert!((38..=47).contains(&n), "{p}");
        assert_eq!(p["pids"].as_array().unwrap().len(), 1, "{p}");
    }
    assert!(r["trends"]["domain_files"]["start"].as_f64().unwrap() > 0.0);
    // The camera looped the 150 frames: more than 2,400 frames in 105 s at 30 Hz.
    assert!(
        r["stack"]["frames_captured"].as_u64().unwrap() > 2400,
        "{}",
        r["stack"]
    );
    assert!(
        r["stack"]["weights"]["published"].as_u64().unwrap() >= 1,
        "{}",
        r["stack"]
    );
}

/// A shorter soak of the onboard stages (no learner) with pencil keeping 64 KiB for good
/// at each wake-up (about 2 MiB a second): the soak fails and names pencil's memory.
#[test]
fn a_30_s_soak_finds_a_stage_that_leaks() {
    let _slot = Slot::take();
    let (o, r) = soak(
        "leak",
        "30s",
        "10s",
        false,
        &[("GATELIGHT_FAULT", "pencil:leak:64")],
    );
    assert!(!o.status.success(), "{}", stdout(&o));
    assert_eq!(r["passed"], false);
    let grew: Vec<&str> = r["grew"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| g.as_str().unwrap())
        .collect();
    assert!(
        grew.iter()
            .any(|g| g.starts_with("pencil: resident memory")),
        "{grew:?}"
    );
    assert!(
        stdout(&o).contains("grew: pencil: resident memory"),
        "{}",
        stdout(&o)
    );
}
