//! `gatelight experiment` end to end with the `ci` profile: every method and order runs,
//! the report has its tables and plots, a re-run skips what is finished, a lost run is
//! redone alone, and bad input stops before anything starts.

use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::common::*;

fn study(args: &[&str]) -> std::process::Output {
    let mut c = bin();
    c.env("RUST_LOG", "info").args(["experiment"]).args(args);
    c.output().expect("the gatelight binary runs")
}

fn succeed(args: &[&str]) -> (String, String) {
    let o = study(args);
    assert!(
        o.status.success(),
        "experiment {args:?} failed\nstdout:\n{}\nstderr:\n{}",
        stdout(&o),
        stderr(&o)
    );
    (stdout(&o), stderr(&o))
}

/// The ci study, run once for the tests that start from a finished one (read only), with
/// how long it took in `whole_s`.
fn ci_study() -> PathBuf {
    shared_output("study-ci", |dir| {
        let started = std::time::Instant::now();
        succeed(&["--profile", "ci", "--out", path_str(dir)]);
        let whole = started.elapsed().as_secs_f64();
        std::fs::write(dir.join("whole_s"), whole.to_string()).unwrap();
    })
}

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn run_files(dir: &Path) -> Vec<(String, String)> {
    let mut v: Vec<(String, String)> = std::fs::read_dir(dir.join("runs"))
        .unwrap()
        .map(|e| {
            let p = e.unwrap().path();
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read_to_string(&p).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn the_ci_study_runs_every_method_resumes_and_reports() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("study");
    let d = path_str(&dir);
    let (out, _) = succeed(&["--profile", "ci", "--out", d]);
    for label in ["Offline", "Naive", "PredKD", "FeatKD", "ER", "DER", "DER++"] {
        assert!(out.contains(label), "the summary lacks {label}:\n{out}");
    }
    // 6 methods x 2 orders, and Offline once for both.
    let files = run_files(&dir);
    assert_eq!(
        files.len(),
        13,
        "{:?}",
        files.iter().map(|f| &f.0).collect::<Vec<_>>()
    );
    assert!(files.iter().any(|f| f.0 == "joint-offline-seed0.json"));
    assert!(files.iter().any(|f| f.0 == "d2b-derpp-seed0.json"));

    let results: serde_json::Value = json(&dir.join("results.json"));
    let orders = results["orders"].as_array().unwrap();
    assert_eq!(orders.len(), 2);
    assert_eq!(orders[0]["order"], "b2d");
    assert_eq!(
        orders[0]["levels"],
        serde_json::json!([100.0, 50.0, 40.0, 20.0, 10.0])
    );
    assert_eq!(
        orders[1]["levels"],
        serde_json::json!([10.0, 20.0, 40.0, 50.0, 100.0])
    );
    for o in orders {
        let methods = o["methods"].as_array().unwrap();
        assert_eq!(methods.len(), 7);
        for m in methods {
            let name = m["method"].as_str().unwrap();
            for key in ["E_c_px", "E_d_m", "E_theta_rad", "AP"] {
                assert!(m["final"][key]["mean"].is_number(), "{name} final {key}");
                assert_eq!(m["AE"][key].as_array().unwrap().len(), 5, "{name} AE {key}");
            }
            let matrix = m["seeds"][0]["matrices"]["E_c_px"].as_array().unwrap();
            if name == "offline" {
                assert_eq!(matrix.len(), 1);
                assert!(m["LE"].as_object().unwrap().is_empty());
            } else {
                assert_eq!(matrix.len(), 5, "{name}: one row per task");
                assert!(matrix.iter().all(|r| r.as_array().unwrap().len() == 5));
                assert!(m["LE"]["E_c_px"]["mean"].is_number(), "{name} LE");
                assert!(m["FM"]["AP"]["mean"].is_number(), "{name} FM");
            }
        }
    }
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    for needle in [
        "Bright-to-Dark",
        "Dark-to-Bright",
        "Learning error (LE) and forgetting (FM)",
        "0.055 / 0.184 / 0.081 / 0.5",
        "The paper's findings on this data",
        "plots/ae-d2b-AP.png",
    ] {
        assert!(report.contains(needle), "report.md lacks `{needle}`");
    }
    for order in ["b2d", "d2b"] {
        for key in ["E_c_cells", "E_d_cells", "E_theta_cells", "AP"] {
            let png = dir.join("plots").join(format!("ae-{order}-{key}.png"));
            let img = image::open(&png).unwrap_or_else(|e| panic!("{}: {e}", png.display()));
            assert_eq!((img.width(), img.height()), (720, 480));
        }
    }

    // A re-run finds everything finished and leaves the runs as they were.
    let (_, log) = succeed(&["--profile", "ci", "--out", d]);
    assert!(log.contains("13 finished, 0 to go"), "{log}");
    assert_eq!(run_files(&dir), files);

    // A lost run is redone alone, and the same seed gives the same figures.
    let lost = dir.join("runs").join("b2d-er-seed0.json");
    let before: serde_json::Value = json(&lost);
    std::fs::remove_file(&lost).unwrap();
    let (_, log) = succeed(&["--profile", "ci", "--out", d]);
    assert!(log.contains("12 finished, 1 to go"), "{log}");
    let after: serde_json::Value = json(&lost);
    assert_eq!(before["result"]["matrix"], after["result"]["matrix"]);
    assert_eq!(before["result"]["final"], after["result"]["final"]);

    // One run on its own, as a cluster array task would start it.
    let (out, _) = succeed(&[
        "run",
        "--profile",
        "ci",
        "--out",
        d,
        "--order",
        "b2d",
        "--method",
        "der",
        "--seed",
        "0",
    ]);
    assert!(out.contains("is finished"), "{out}");
    let (out, _) = succeed(&[
        "run",
        "--profile",
        "ci",
        "--out",
        d,
        "--order",
        "100-10",
        "--method",
        "derpp",
        "--seed",
        "1",
    ]);
    assert!(out.contains("100-10-derpp-seed1.json"), "{out}");
    let (out, _) = succeed(&["report", d]);
    assert!(out.contains("report.md"), "{out}");
    let results: serde_json::Value = json(&dir.join("results.json"));
    assert_eq!(
        results["orders"].as_array().unwrap().len(),
        3,
        "the custom order is reported"
    );

    // Another profile on the same folder is refused.
    let o = study(&["--profile", "lite", "--out", d, "--methods", "naive"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("was started with profile `ci`"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn a_bad_profile_or_argument_stops_before_anything_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.toml");
    let ci = std::fs::read_to_string(workspace().join("config/experiment/ci.toml")).unwrap();
    std::fs::write(&bad, ci.replace("seeds = 1", "seeds = 1\nepochs = 3")).unwrap();
    let dir = tmp.path().join("study");
    let o = study(&["--profile", path_str(&bad), "--out", path_str(&dir)]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(err.contains("bad.toml") && err.contains("epochs"), "{err}");
    assert!(!dir.exists(), "a bad profile created the study folder");

    for (args, needle) in [
        (vec!["--methods", "naive,lwf"], "`lwf` is not a method"),
        (vec!["--orders", "b2d,up"], "`up` is not an order"),
        (vec!["--orders", "100-100"], "`100-100` is not an order"),
    ] {
        let mut all = vec!["--profile", "ci", "--out", path_str(&dir)];
        all.extend(args);
        let o = study(&all);
        assert!(!o.status.success());
        assert!(stderr(&o).contains(needle), "{all:?}: {}", stderr(&o));
        assert!(
            !dir.join("data").exists(),
            "{all:?} rendered data before failing"
        );
    }
}

/// deploy/slurm/submit.sh against a stand-in `sbatch` that runs each job at once (the
/// array's tasks one after another, with the variables Slurm would set): the scripts
/// must render, run every run of the list and report.
#[test]
fn the_slurm_scripts_run_the_whole_study() {
    let tmp = tempfile::tempdir().unwrap();
    let fake = tmp.path().join("bin");
    std::fs::create_dir_all(&fake).unwrap();
    let sbatch = fake.join("sbatch");
    std::fs::write(
        &sbatch,
        r#"#!/usr/bin/env bash
set -euo pipefail
wrap= array= exports= script= cpus=1
for a in "$@"; do
  case $a in
    --wrap=*) wrap=${a#--wrap=} ;;
    --array=*) array=${a#--array=} ;;
    --export=*) exports=${a#--export=} ;;
    --cpus-per-task=*) cpus=${a#--cpus-per-task=} ;;
    --*) ;;
    *) script=$a ;;
  esac
done
IFS=, read -ra kv <<< "$exports"
for v in "${kv[@]}"; do [[ $v == ALL ]] || export "$v"; done
export SLURM_CPUS_PER_TASK=$cpus
if [[ -n $wrap ]]; then
  bash -c "$wrap" >> "$FAKE_SLURM_LOG" 2>&1
elif [[ -n $array ]]; then
  for ((i = ${array%-*}; i <= ${array#*-}; i++)); do
    SLURM_ARRAY_TASK_ID=$i bash "$script" >> "$FAKE_SLURM_LOG" 2>&1
  done
fi
echo $RANDOM
"#,
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&sbatch, std::fs::Permissions::from_mode(0o755)).unwrap();
    let dir = tmp.path().join("study");
    let log = tmp.path().join("slurm.log");
    let path = format!(
        "{}:{}",
        fake.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let o = std::process::Command::new("bash")
        .arg(workspace().join("deploy/slurm/submit.sh"))
        .args(["ci", path_str(&dir)])
        .env("PATH", path)
        .env("GATELIGHT", env!("CARGO_BIN_EXE_gatelight"))
        .env("SBATCH_ARGS", "")
        .env("CPUS", "1")
        .env("FAKE_SLURM_LOG", &log)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let slurm_log = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(
        o.status.success(),
        "submit.sh failed:\n{}\n{}\n{slurm_log}",
        stdout(&o),
        stderr(&o)
    );
    assert!(stdout(&o).contains("13 runs in array"), "{}", stdout(&o));
    assert_eq!(run_files(&dir).len(), 13, "{slurm_log}");
    assert!(dir.join("report.md").exists(), "{slurm_log}");
}

#[test]
fn the_transfer_matrix_trains_one_detector_per_level_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("study");
    let d = path_str(&dir);
    let transfer = |extra: &[&str]| {
        let mut args = vec![
            "transfer",
            "--profile",
            "ci",
            "--out",
            d,
            "--levels",
            "100,10",
        ];
        args.extend_from_slice(extra);
        study(&args)
    };
    let ok = |o: std::process::Output| {
        assert!(o.status.success(), "{}", stderr(&o));
        (stdout(&o), stderr(&o))
    };
    let (out, _) = ok(transfer(&["--seeds", "2"]));
    assert!(
        out.contains("trained on") && out.contains("keeps: 10 %"),
        "{out}"
    );
    let m = json(&dir.join("transfer.json"));
    assert_eq!(m["levels"], serde_json::json!([100.0, 10.0]));
    assert_eq!(m["seeds"], serde_json::json!([0, 1]));
    for key in ["ap", "E_d_m"] {
        let rows = m[key].as_array().unwrap();
        assert_eq!(rows.len(), 2, "{key}");
        for row in rows {
            for c in row.as_array().unwrap() {
                assert!(c["mean"].as_f64().unwrap().is_finite(), "{key}: {c}");
            }
        }
    }
    let row = json(&dir.join("transfer/train-100-seed0.json"));
    assert_eq!(row["row"]["train_level"], 100.0);
    assert_eq!(row["row"]["levels"], serde_json::json!([100.0, 10.0]));
    let png = std::fs::read(dir.join("plots/transfer.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert!(
        std::fs::read_to_string(dir.join("transfer.md"))
            .unwrap()
            .contains("| 10 % |")
    );
    // A re-run trains nothing and writes the same matrix; a lost row is trained alone.
    let before = std::fs::read_to_string(dir.join("transfer/train-010-seed1.json")).unwrap();
    std::fs::remove_file(dir.join("transfer/train-100-seed1.json")).unwrap();
    let (_, err) = ok(transfer(&["--seeds", "2"]));
    assert!(err.contains("4 detectors, 3 finished, 1 to train"), "{err}");
    let after = std::fs::read_to_string(dir.join("transfer/train-010-seed1.json")).unwrap();
    assert_eq!(before, after);
    let again = json(&dir.join("transfer.json"));
    assert_eq!(again, m, "the same seed trains the same detector");
    // By default the levels fly the same flights, split by the same frames.
    assert!(dir.join("transfer-data/light-010/frames").is_dir());
    assert_eq!(
        std::fs::read(dir.join("transfer-data/light-100/poses.csv")).unwrap(),
        std::fs::read(dir.join("transfer-data/light-010/poses.csv")).unwrap()
    );
    // The study's own data, where each level flies its own layouts: only on request.
    let (out, _) = ok(transfer(&["--independent-flights"]));
    assert!(out.contains("trained on"), "{out}");
    assert!(
        dir.join("transfer-independent/train-010-seed0.json")
            .is_file()
    );
    assert!(dir.join("transfer-independent.md").is_file());
    let o = transfer(&["--data", path_str(&dir.join("data"))]);
    assert!(
        !o.status.success() && stderr(&o).contains("--same-flights"),
        "{}",
        stderr(&o)
    );
}

/// A run file's figures, its timings (`seconds`, of the run and of each task) left out:
/// a resumed study times its runs anew.
fn figures(files: Vec<(String, String)>) -> Vec<(String, serde_json::Value)> {
    fn untimed(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                m.remove("seconds");
                m.values_mut().for_each(untimed);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(untimed),
            _ => {}
        }
    }
    files
        .into_iter()
        .map(|(name, text)| {
            let mut v: serde_json::Value = serde_json::from_str(&text)
                .unwrap_or_else(|e| panic!("{name} does not parse: {e}"));
            assert!(v["result"].is_object(), "{name} has no result");
            untimed(&mut v);
            (name, v)
        })
        .collect()
}

/// The ci study killed with SIGKILL at four seeded random moments and resumed after
/// each kill: at every kill each run file there parses, and the study ends
/// with the figures of an uninterrupted run, its report whole.
#[test]
fn a_study_killed_at_any_moment_resumes_to_the_same_figures() {
    use rand::{Rng, SeedableRng};
    let tmp = tempfile::tempdir().unwrap();
    let reference = ci_study();
    let whole = Duration::from_secs_f64(
        std::fs::read_to_string(reference.join("whole_s"))
            .unwrap()
            .parse()
            .unwrap(),
    );
    let expected = figures(run_files(&reference));

    let dir = tmp.path().join("killed");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31);
    let mut finished_at_kills = Vec::new();
    for _ in 0..4 {
        let mut child = bin()
            .args(["experiment", "--profile", "ci", "--out", path_str(&dir)])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(whole.mul_f64(rng.random_range(0.02..0.3)));
        kill(child.id() as i32, libc::SIGKILL);
        let _ = child.wait();
        let runs = if dir.join("runs").is_dir() {
            figures(run_files(&dir)).len()
        } else {
            0
        };
        finished_at_kills.push(runs);
    }
    eprintln!("run files at each kill: {finished_at_kills:?}");
    assert!(
        finished_at_kills.windows(2).all(|w| w[0] <= w[1]),
        "{finished_at_kills:?}"
    );
    let (out, _) = succeed(&["--profile", "ci", "--out", path_str(&dir)]);
    assert!(out.contains("DER++"), "{out}");
    assert_eq!(figures(run_files(&dir)), expected);
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert_eq!(
        report,
        std::fs::read_to_string(reference.join("report.md")).unwrap()
    );
}

/// A run killed between its tasks (SIGKILL as soon as its checkpoint appears in
/// `partial/`) goes on from the task after the checkpoint's and ends with the run file of
/// one straight through; the checkpoint is removed once the run file is there.
#[test]
fn a_run_killed_between_its_tasks_goes_on_from_its_checkpoint() {
    let reference = ci_study();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("study");
    let run = [
        "run",
        "--profile",
        "ci",
        "--out",
        path_str(&dir),
        "--order",
        "d2b",
        "--method",
        "derpp",
        "--seed",
        "0",
    ];
    succeed(&["prepare", "--profile", "ci", "--out", path_str(&dir)]);
    let checkpoint = dir.join("partial").join("d2b-derpp-seed0.safetensors");
    // The kill may come after the run has ended (and removed its checkpoint): then again.
    let caught = (0..20).any(|_| {
        let mut child = bin()
            .arg("experiment")
            .args(run)
            .arg("--force")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        while !checkpoint.exists() && child.try_wait().unwrap().is_none() {
            std::thread::sleep(Duration::from_micros(200));
        }
        kill(child.id() as i32, libc::SIGKILL);
        let _ = child.wait();
        checkpoint.exists()
    });
    assert!(caught, "no kill found the run between two of its tasks");
    let (_, err) = succeed(&run);
    assert!(err.contains("going on after"), "{err}");
    assert!(!checkpoint.exists(), "the checkpoint is left after the run");
    let name = "d2b-derpp-seed0.json";
    let expected: Vec<_> = figures(run_files(&reference))
        .into_iter()
        .filter(|(n, _)| n == name)
        .collect();
    assert_eq!(expected.len(), 1);
    assert_eq!(figures(run_files(&dir)), expected);
}

/// A study resumed on a full disk (a tmpfs holding a finished study less three of its
/// runs): it fails naming the run file it could not write and the full disk, and every
/// run file already there is as it was, nothing temporary beside them.
#[test]
fn a_study_on_a_full_disk_names_the_file_and_keeps_what_it_had() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(disk) = SmallDisk::mount_or_skip(&tmp.path().join("disk"), 32 * 1024) else {
        return;
    };
    let dir = disk.0.join("study");
    let copied = std::process::Command::new("cp")
        .arg("-r")
        .arg(ci_study())
        .arg(&dir)
        .status()
        .unwrap();
    assert!(copied.success());
    for lost in [
        "b2d-derpp-seed0.json",
        "d2b-er-seed0.json",
        "d2b-derpp-seed0.json",
    ] {
        std::fs::remove_file(dir.join("runs").join(lost)).unwrap();
    }
    let kept = run_files(&dir);
    disk.fill();
    let o = study(&["--profile", "ci", "--out", path_str(&dir)]);
    let err = stderr(&o);
    assert!(!o.status.success(), "{err}");
    println!("{}", err.lines().last().unwrap_or_default());
    assert!(err.contains("No space left on device"), "{err}");
    assert!(
        err.contains(path_str(&dir)),
        "the error names no path: {err}"
    );
    assert_eq!(run_files(&dir), kept, "a run file already there changed");
    let tmp_files = temporaries(&dir.join("runs"));
    assert!(tmp_files.is_empty(), "{tmp_files:?}");
}
