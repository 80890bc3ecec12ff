//! `gatelight record` as a stage of a running stack: what it writes is a recorded
//! sequence that check, label and eval take as they are; on a full disk it stops, naming
//! the path, with every frame written so far readable.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Duration;

use crate::common::*;

/// 150 frames, 30 Hz, one continuous flight at full light.
fn recording() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| shared_flight(150))
}

/// The shipped pipeline with a record stage writing into `out` with `extra` args.
fn run_recording(test: &str, out: &Path, extra: &str) -> (serde_json::Value, String) {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain(test);
    let p = pipeline(tmp.path(), |t| {
        t.replace(
            "[[stage]]\nname = \"camera\"",
            &format!(
                "[[stage]]\nname = \"record\"\nargs = [\"--out\", \"{}\", \"--like\", \"{{recording}}\"{extra}]\nrestart = \"never\"\n\n[[stage]]\nname = \"camera\"",
                out.display()
            ),
        )
    });
    run_stack(
        &d,
        &p,
        tmp.path(),
        &["--recording".as_ref(), recording().as_os_str()],
    )
}

/// The frames `gatelight check` finds in a sequence, every one of them good.
fn checked_frames(dir: &Path) -> u64 {
    let check = ok(&["check", path_str(dir)]);
    assert!(check.contains("no problems found"), "{check}");
    let name = dir.file_name().unwrap().to_str().unwrap();
    let row = check
        .lines()
        .find(|l| l.starts_with(name))
        .unwrap_or_else(|| panic!("{check}"));
    row.split_whitespace().nth(2).unwrap().parse().unwrap()
}

fn eval_ap(data: &Path) -> f64 {
    let out = ok(&[
        "eval",
        "--data",
        path_str(data),
        "--weights",
        path_str(&weights()),
        "--split",
        "all",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    v["AP"].as_f64().unwrap()
}

#[test]
fn a_recorded_flight_is_checked_labelled_and_evaluated_as_the_recording_is() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("flight");
    let gates = recording().join("gates.csv");
    let (s, text) = run_recording(
        "rec",
        &out,
        &format!(", \"--gates\", \"{}\"", gates.display()),
    );
    let rec = &s["stages"]["record"];
    let written = rec["frames_out"].as_u64().unwrap();
    let camera = s["stages"]["camera"]["frames_out"].as_u64().unwrap();
    // Every frame accounted for: written, dropped (the disk behind) or without a pose.
    assert_eq!(
        rec["frames_in"].as_u64().unwrap(),
        written + rec["dropped"].as_u64().unwrap() + rec["no_pose"].as_u64().unwrap(),
        "{rec}"
    );
    assert!(
        written >= camera * 9 / 10,
        "{written} of {camera} frames: {rec}\n{text}"
    );
    // The existing commands take it as it is.
    assert_eq!(checked_frames(&out), written);
    ok(&["label", path_str(&out)]);
    assert!(out.join("labels.jsonl").is_file());
    // Its poses are the recording's: the same flight, frame by frame.
    let rows = |dir: &Path| -> Vec<Vec<f64>> {
        std::fs::read_to_string(dir.join("poses.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').skip(1).map(|x| x.parse().unwrap()).collect())
            .collect()
    };
    let (mine, theirs) = (rows(&out), rows(recording()));
    assert_eq!(mine.len() as u64, written);
    let matched = mine
        .iter()
        .filter(|r| {
            theirs
                .iter()
                .any(|t| r.iter().zip(t).all(|(a, b)| (a - b).abs() < 1e-12))
        })
        .count();
    assert_eq!(
        matched,
        mine.len(),
        "a recorded pose is not one of the flight's"
    );
    // Judged by the same weights, the recorded flight scores as the recording does.
    let (ap_rec, ap_src) = (eval_ap(&out), eval_ap(recording()));
    println!("recorded {written} of {camera} frames; AP {ap_rec:.3} recorded, {ap_src:.3} source");
    assert!(
        (ap_rec - ap_src).abs() < 0.05,
        "AP {ap_rec} recorded, {ap_src} source"
    );
}

/// A small tmpfs stands for a full disk (the test runs as root in CI; elsewhere the
/// mount is refused and the test says so).
#[test]
fn on_a_full_disk_recording_stops_naming_the_path_and_keeps_what_it_wrote() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(disk) = SmallDisk::mount_or_skip(&tmp.path().join("disk"), 1024) else {
        return;
    };
    let out = disk.0.join("flight");
    // No floor on free space: the disk fills and the write fails.
    let (s, text) = run_recording("full", &out, ", \"--min-free-mb\", \"0\"");
    let rec = &s["stages"]["record"];
    assert!(text.contains("No space left on device"), "{text}");
    for l in text.lines().filter(|l| l.contains("No space")) {
        println!("{l}");
    }
    assert!(
        text.contains(&format!("{}", out.join("frames").display())),
        "the error names no path: {text}"
    );
    let written = rec["frames_out"].as_u64().unwrap();
    assert!(written >= 2, "{rec}");
    // What it listed is a readable sequence: no half-written frame, no temporary file.
    let listed = checked_frames(&out);
    assert!(
        listed >= 1 && listed <= written,
        "{listed} listed, {written} written"
    );
    let tmp_files = temporaries(&out);
    assert!(tmp_files.is_empty(), "{tmp_files:?}");
    // The rest of the stack flew on.
    assert_eq!(
        s["stages"]["camera"]["frames_out"], 150,
        "{}",
        s["stages"]["camera"]
    );
}

/// `gatelight record` killed with SIGKILL at seeded random moments, again and again,
/// while a stack flies a looped recording: every folder a killed recorder left is a
/// recorded sequence that `gatelight check` passes whole, its frames those it listed.
#[test]
fn a_recorder_killed_at_any_moment_leaves_a_readable_sequence() {
    use rand::{Rng, SeedableRng};
    use std::process::Stdio;
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("recordkill");
    let p = pipeline(tmp.path(), |t| {
        t.replace(
            "\"--rate\", \"realtime\"]",
            "\"--rate\", \"realtime\", \"--loop\"]",
        )
    });
    let mut stack = bin()
        .args(["run", "--domain", &d, "--duration", "25", "--recording"])
        .arg(recording())
        .arg("--weights")
        .arg(weights())
        .arg("--pipeline")
        .arg(&p)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_for_pid(&d, "camera");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(29);
    let mut listed = Vec::new();
    for i in 0..8 {
        let out = tmp.path().join(format!("flight-{i}"));
        let mut rec = bin()
            .args(["record", "--domain", &d, "--out", path_str(&out), "--like"])
            .arg(recording())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(rng.random_range(300..2500)));
        kill(rec.id() as i32, libc::SIGKILL);
        let _ = rec.wait();
        listed.push(checked_frames(&out));
    }
    kill(stack.id() as i32, libc::SIGTERM);
    let _ = stack.wait();
    eprintln!("frames each killed recorder left, every one checked: {listed:?}");
    assert!(listed.iter().filter(|&&n| n > 0).count() >= 6, "{listed:?}");
}
