//! The onboard stack under its supervisor, with real processes and real iceoryx2 (each
//! test its own domain): end to end, a killed stage, a hung stage, a stage that keeps
//! crashing, SIGTERM to the supervisor, a bad pipeline.

use std::path::{Path, PathBuf};
use std::process::{Child, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use crate::common::*;

/// One recording for every test: 150 frames, 30 Hz, one continuous flight at full light.
pub fn recording() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| shared_flight(150))
}

fn start(domain: &str, pipeline: &Path, summary: &Path, env: &[(&str, &str)]) -> Child {
    let mut c = bin();
    c.env("RUST_LOG", "info")
        .args(["run", "--domain", domain, "--recording"])
        .arg(recording())
        .arg("--weights")
        .arg(weights())
        .arg("--pipeline")
        .arg(pipeline)
        .arg("--summary-json")
        .arg(summary)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    for (k, v) in env {
        c.env(k, v);
    }
    c.spawn().unwrap()
}

fn finish(child: Child) -> Output {
    child.wait_with_output().unwrap()
}

#[test]
fn the_stack_moves_every_frame_through_every_stage_and_cleans_up() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("e2e");
    let p = pipeline(tmp.path(), |t| t);
    let sum = tmp.path().join("summary.json");
    let out = finish(start(&d, &p, &sum, &[]));
    let text = stdout(&out);
    assert!(out.status.success(), "{text}\n{}", stderr(&out));
    let s = summary(&sum);
    assert_eq!(s["frames_captured"], 150);
    for stage in ["camera", "pencil", "infer", "pose", "mapper"] {
        let st = &s["stages"][stage];
        assert!(st["frames_out"].as_u64().unwrap() > 100, "{stage}: {st}");
        assert_eq!(st["restarts"], 0, "{stage}");
        assert!(st["latency_us"]["p50"].as_f64().unwrap() > 0.0, "{stage}");
        assert!(text.contains(stage), "the table lacks {stage}:\n{text}");
    }
    assert!(s["end_to_end_us"]["p50"].as_f64().unwrap() > 0.0);
    assert!(!s["map"].as_array().unwrap().is_empty(), "nothing mapped");
    // The issue's bar. The shipped weights on this flight: 0.15 m in process (`gatelight
    // map`, tests/e2e/map.rs) and through the stack; the first mapper gave 3.00 m.
    let mean = s["map_error_m"]["mean"].as_f64().unwrap();
    assert!(mean <= 0.3, "map error {mean} m: {}", s["map"]);
    assert!(leftovers(&d).is_empty(), "{:?}", leftovers(&d));
    assert!(stage_pids(&d, "infer").is_empty());
}

/// The shipped pipeline with infer's network replaced by the recording's true labels
/// (`--oracle`) and `camera_extra` (TOML array items, each after a comma) added to the
/// camera's arguments.
fn oracle_pipeline(dir: &Path, camera_extra: &str) -> PathBuf {
    let rec = recording().display().to_string();
    let p = pipeline(dir, |t| {
        t.replace(
            r#"args = ["--weights", "{weights}"]"#,
            &format!(r#"args = ["--weights", "{{weights}}", "--oracle", "{rec}"]"#),
        )
        .replace(
            r#"args = ["--recording", "{recording}", "--rate", "realtime"]"#,
            &format!(
                r#"args = ["--recording", "{{recording}}", "--rate", "realtime"{camera_extra}]"#
            ),
        )
    });
    let text = std::fs::read_to_string(&p).unwrap();
    assert!(
        text.contains("--oracle") && text.contains(camera_extra),
        "{text}"
    );
    p
}

/// With the recording's true labels in place of the network, the map is exact: the
/// back-projection and the map are right, and what the shipped weights get wrong is
/// theirs (docs/RESULTS.md).
#[test]
fn with_a_perfect_detector_the_map_converges_to_the_true_gates() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("oracle");
    let p = oracle_pipeline(tmp.path(), "");
    let sum = tmp.path().join("summary.json");
    let out = finish(start(&d, &p, &sum, &[]));
    assert!(out.status.success(), "{}", stderr(&out));
    let s = summary(&sum);
    let mean = s["map_error_m"]["mean"].as_f64().unwrap();
    assert!(mean <= 0.3, "map error {mean} m: {}", s["map"]);
}

/// With a VIO's drift on the camera's poses (`--vio-drift-seed`, the walk made large
/// for a 150-frame flight) the same perfect detector's map follows the drifting pose off
/// the true gates: the poses the stages get are the drifted ones.
#[test]
fn a_drifting_pose_moves_the_perfect_detectors_map() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("drift");
    let p = oracle_pipeline(
        tmp.path(),
        r#", "--vio-drift-seed", "3", "--vio-drift-position", "0.3", "--vio-drift-yaw-deg", "1""#,
    );
    let sum = tmp.path().join("summary.json");
    let out = finish(start(&d, &p, &sum, &[]));
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stderr(&out).contains("VIO drift after"), "{}", stderr(&out));
    let s = summary(&sum);
    assert!(
        !s["map"].as_array().unwrap().is_empty(),
        "nothing mapped: {s}"
    );
    let mean = s["map_error_m"]["mean"].as_f64().unwrap();
    assert!(
        mean > 0.1,
        "map error {mean} m with the pose drifting: {}",
        s["map"]
    );
}

/// The summary of a run in which pencil died once: restarted once, the others never,
/// and the restarted pencil carried frames to the end of the recording.
fn pencil_alone_restarted(s: &serde_json::Value) {
    assert_eq!(s["stages"]["pencil"]["restarts"], 1, "{}", s["stages"]);
    for other in ["camera", "infer", "pose", "mapper"] {
        assert_eq!(s["stages"][other]["restarts"], 0, "{other} stopped too");
    }
    let mapper_in = s["stages"]["mapper"]["frames_in"].as_u64().unwrap();
    assert!(mapper_in > 60, "only {mapper_in} frames reached the mapper");
}

#[test]
fn a_killed_stage_is_restarted_and_frames_flow_again() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("kill");
    let p = pipeline(tmp.path(), |t| t);
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[]);
    let pid = wait_for_pid(&d, "camera");
    let _ = pid;
    std::thread::sleep(Duration::from_millis(1500));
    let pencil = wait_for_pid(&d, "pencil");
    kill(pencil, libc::SIGKILL);
    let out = finish(child);
    assert!(out.status.success(), "{}", stderr(&out));
    pencil_alone_restarted(&summary(&sum));
    assert!(
        stderr(&out).contains("stage pencil ended"),
        "{}",
        stderr(&out)
    );
    assert!(leftovers(&d).is_empty(), "{:?}", leftovers(&d));
}

/// Pids of `name`'s gatelight processes in `domain`, not the wrappers around them.
fn stage_processes(domain: &str, name: &str) -> Vec<i32> {
    stage_pids(domain, name)
        .into_iter()
        .filter(|p| {
            std::fs::read_to_string(format!("/proc/{p}/comm"))
                .is_ok_and(|c| c.trim() == "gatelight")
        })
        .collect()
}

#[test]
fn a_stage_dead_behind_a_wrapper_that_lives_on_is_found_by_its_dead_node() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("deadnode");
    // Runs the stage as a child of its own and, when a signal killed it, stays, as a
    // container shim can: the supervisor's child does not exit. (A clean end it passes
    // on: that is how the supervisor learns that the camera's recording is over.)
    let wrapper = tmp.path().join("fork-wrapper.sh");
    std::fs::write(
        &wrapper,
        "\"$@\" &\nwait $!\nstatus=$?\n[ $status -gt 128 ] && sleep 600\nexit $status\n",
    )
    .unwrap();
    // A heartbeat deadline longer than the run: only the dead node can tell.
    let p = pipeline(tmp.path(), |t| {
        t.replace(
            "heartbeat_timeout_ms = 2000",
            "heartbeat_timeout_ms = 600000",
        )
    });
    let sum = tmp.path().join("summary.json");
    let exec_wrapper = format!("sh {}", path_str(&wrapper));
    let child = start(&d, &p, &sum, &[("GATELIGHT_EXEC_WRAPPER", &exec_wrapper)]);
    wait_for_pid(&d, "camera");
    std::thread::sleep(Duration::from_millis(1500));
    let pencil = stage_processes(&d, "pencil");
    assert_eq!(pencil.len(), 1, "{pencil:?}");
    assert_ne!(
        stage_pids(&d, "pencil").len(),
        1,
        "the wrapper should be a process of its own"
    );
    kill(pencil[0], libc::SIGKILL);
    let out = finish(child);
    let log = stderr(&out);
    assert!(out.status.success(), "{log}");
    assert!(log.contains("is dead by its iceoryx2 node"), "{log}");
    pencil_alone_restarted(&summary(&sum));
    assert!(leftovers(&d).is_empty(), "{:?}", leftovers(&d));
}

#[test]
fn a_hung_stage_is_found_by_its_heartbeat_and_restarted() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("hang");
    let p = pipeline(tmp.path(), |t| {
        t.replace("heartbeat_timeout_ms = 2000", "heartbeat_timeout_ms = 1000")
    });
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[]);
    wait_for_pid(&d, "camera");
    std::thread::sleep(Duration::from_millis(800));
    let pose = wait_for_pid(&d, "pose");
    kill(pose, libc::SIGSTOP);
    let out = finish(child);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("missed its heartbeat"), "{err}");
    let s = summary(&sum);
    assert_eq!(s["stages"]["pose"]["restarts"], 1, "{}", s["stages"]);
    assert!(leftovers(&d).is_empty(), "{:?}", leftovers(&d));
}

/// A restarted stage that takes longer than the heartbeat timeout to open (a learner
/// resuming from a large checkpoint) has the ready timeout for its first beat, as at the
/// start, and is not killed as hung before it could beat.
#[test]
fn a_restarted_stage_slow_to_open_is_given_the_ready_timeout() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("slowstart");
    let p = pipeline(tmp.path(), |t| {
        t.replace("heartbeat_timeout_ms = 2000", "heartbeat_timeout_ms = 1000")
    });
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[("GATELIGHT_FAULT", "pose:slow-start:1800")]);
    wait_for_pid(&d, "camera");
    std::thread::sleep(Duration::from_millis(500));
    kill(wait_for_pid(&d, "pose"), libc::SIGKILL);
    let out = finish(child);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(!err.contains("missed its heartbeat"), "{err}");
    let s = summary(&sum);
    assert_eq!(s["stages"]["pose"]["restarts"], 1, "{}", s["stages"]);
    // The restarted pose served the rest of the flight.
    assert!(
        s["stages"]["pose"]["frames_out"].as_u64().unwrap() > 50,
        "{}",
        s["stages"]["pose"]
    );
}

#[test]
fn a_stage_that_keeps_crashing_is_given_up() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("crash");
    let p = pipeline(tmp.path(), |t| {
        t.replace(
            "name = \"mapper\"\nrestart = \"on-failure\"",
            "name = \"mapper\"\nrestart = \"on-failure\"\nmax_restarts = 2\nbackoff_ms = 20",
        )
    });
    let sum = tmp.path().join("summary.json");
    let out = finish(start(
        &d,
        &p,
        &sum,
        &[("GATELIGHT_FAULT", "mapper:crash:300")],
    ));
    assert!(!out.status.success(), "a given-up stage must fail the run");
    let text = stdout(&out);
    assert!(text.contains("stage mapper was given up"), "{text}");
    let s = summary(&sum);
    assert_eq!(s["given_up"], serde_json::json!(["mapper"]));
    assert_eq!(s["stages"]["mapper"]["restarts"], 2);
    assert!(
        stage_pids(&d, "camera").is_empty(),
        "the others were not stopped"
    );
    assert!(leftovers(&d).is_empty(), "{:?}", leftovers(&d));
}

#[test]
fn sigterm_to_the_supervisor_stops_everything_and_leaves_no_file() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("term");
    let p = pipeline(tmp.path(), |t| t);
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[]);
    wait_for_pid(&d, "camera");
    std::thread::sleep(Duration::from_millis(500));
    let stages: Vec<i32> = ["camera", "pencil", "infer", "pose", "mapper"]
        .iter()
        .flat_map(|s| stage_pids(&d, s))
        .collect();
    assert_eq!(stages.len(), 5);
    kill(child.id() as i32, libc::SIGTERM);
    let out = finish(child);
    assert!(out.status.success(), "{}", stderr(&out));
    for pid in stages {
        assert!(
            !Path::new(&format!("/proc/{pid}/cmdline")).exists()
                || std::fs::read(format!("/proc/{pid}/cmdline"))
                    .unwrap()
                    .is_empty(),
            "stage pid {pid} survived"
        );
    }
    assert!(summary(&sum)["frames_captured"].as_u64().unwrap() < 150);
    assert!(leftovers(&d).is_empty(), "{:?}", leftovers(&d));
}

/// The scheduling policy of process `pid` (field 41 of /proc/PID/stat).
fn sched_policy(pid: i32) -> i64 {
    stat_field(pid, 41)
}

/// A stage with `sched_idle = true` runs under SCHED_IDLE, its threads too; the others
/// keep the normal policy.
#[test]
fn a_stage_with_sched_idle_runs_under_the_idle_policy() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("idle");
    let p = pipeline(tmp.path(), |t| {
        t.replace("name = \"mapper\"", "name = \"mapper\"\nsched_idle = true")
    });
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[]);
    let mapper = wait_for_pid(&d, "mapper");
    let infer = wait_for_pid(&d, "infer");
    assert_eq!(
        sched_policy(mapper),
        libc::SCHED_IDLE as i64,
        "the mapper's policy"
    );
    assert_eq!(
        sched_policy(infer),
        libc::SCHED_OTHER as i64,
        "infer's policy"
    );
    std::thread::sleep(Duration::from_millis(500));
    for task in std::fs::read_dir(format!("/proc/{mapper}/task")).unwrap() {
        let tid: i32 = task.unwrap().file_name().to_string_lossy().parse().unwrap();
        assert_eq!(
            sched_policy(tid),
            libc::SCHED_IDLE as i64,
            "the mapper's thread {tid}"
        );
    }
    kill(child.id() as i32, libc::SIGTERM);
    let out = finish(child);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(leftovers(&d).is_empty(), "{:?}", leftovers(&d));
}

/// kill -9 of the supervisor: every stage follows it down (each dies with its parent),
/// and the next run on the same domain removes what the dead one left and flies clean.
#[test]
fn a_supervisor_killed_with_sigkill_takes_its_stages_down_and_the_next_run_starts_clean() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("kill9");
    let p = pipeline(tmp.path(), |t| t);
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[]);
    wait_for_pid(&d, "camera");
    std::thread::sleep(Duration::from_millis(500));
    let names = ["camera", "pencil", "infer", "pose", "mapper"];
    assert_eq!(names.iter().flat_map(|s| stage_pids(&d, s)).count(), 5);
    kill(child.id() as i32, libc::SIGKILL);
    let out = finish(child);
    assert!(!out.status.success());
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let alive: Vec<i32> = names.iter().flat_map(|s| stage_pids(&d, s)).collect();
        if alive.is_empty() {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "stages {alive:?} outlived their supervisor"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!sum.exists(), "a killed supervisor wrote a summary");
    assert!(
        !leftovers(&d).is_empty(),
        "nothing was left to clean: the test does not test the cleaning"
    );
    let out = finish(start(&d, &p, &sum, &[]));
    assert!(out.status.success(), "{}", stderr(&out));
    let s = summary(&sum);
    assert_eq!(s["frames_captured"], 150);
    assert_eq!(s["stages"]["mapper"]["restarts"], 0);
    assert!(leftovers(&d).is_empty(), "{:?}", leftovers(&d));
}

/// Under systemd (NOTIFY_SOCKET, WATCHDOG_USEC), the supervisor pets the watchdog from
/// its loop, so a loop that sticks stops the pets and systemd kills and restarts it (the
/// unit's `WatchdogSec` and `Restart=`, which tests/deploy.rs verifies with
/// systemd-analyze). Here the loop is stuck on purpose: the pets stop.
#[test]
fn a_stuck_supervisor_stops_petting_the_watchdog() {
    use std::os::unix::net::UnixDatagram;
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("watchdog");
    let p = pipeline(tmp.path(), |t| t);
    let socket_path = tmp.path().join("notify.sock");
    let socket = UnixDatagram::bind(&socket_path).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let mut child = bin()
        .args([
            "run",
            "--domain",
            &d,
            "--pipeline",
            path_str(&p),
            "--recording",
        ])
        .arg(recording())
        .arg("--weights")
        .arg(weights())
        .env("NOTIFY_SOCKET", &socket_path)
        .env("WATCHDOG_USEC", "200000")
        .env("GATELIGHT_FAULT", "supervisor:hang:1500")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // (when, message) of every datagram until 4 s after READY=1.
    let mut got: Vec<(Instant, String)> = Vec::new();
    let mut buf = [0u8; 4096];
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut ready: Option<Instant> = None;
    while ready.is_none_or(|r| r.elapsed() < Duration::from_secs(4)) {
        assert!(Instant::now() < deadline, "no READY=1: {got:?}");
        if let Ok(n) = socket.recv(&mut buf) {
            for m in String::from_utf8_lossy(&buf[..n]).lines() {
                if m == "READY=1" && ready.is_none() {
                    ready = Some(Instant::now());
                }
                got.push((Instant::now(), m.to_string()));
            }
        }
    }
    kill(child.id() as i32, libc::SIGKILL);
    let _ = child.wait();
    let pets: Vec<Instant> = got
        .iter()
        .filter(|(_, m)| m == "WATCHDOG=1")
        .map(|(t, _)| *t)
        .collect();
    let last = *pets.last().expect("the watchdog was petted");
    // Petted at half the 200 ms period while the loop ran, then never again.
    assert!(pets.len() >= 4, "{} pets before the hang", pets.len());
    let silent = last.elapsed();
    assert!(
        silent >= Duration::from_millis(1500),
        "the last pet came {silent:?} before the end: the stuck loop kept petting"
    );
    // Its stages follow the killed supervisor down, as after any kill -9.
    let deadline = Instant::now() + Duration::from_secs(5);
    while !stage_pids(&d, "camera").is_empty() {
        assert!(
            Instant::now() < deadline,
            "the camera outlived its supervisor"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // What the dead run left goes, as the next run on the domain would remove it.
    let domain = gatelight_ipc::Domain::new(&d).unwrap();
    domain.scan().unwrap();
    domain.tear_down().unwrap();
    assert!(leftovers(&d).is_empty(), "{:?}", leftovers(&d));
}

/// Another local user can neither read any file of a running stack's domain nor join
/// it: the test (as root, as in CI) drops to `nobody` for a monitor and for reading each
/// of the domain's files.
#[test]
fn another_user_can_neither_read_nor_join_a_running_domain() {
    use std::os::unix::fs::PermissionsExt;
    use std::os::unix::process::CommandExt;
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI runs as root and must run this test"
        );
        eprintln!("not root: cannot drop to another user, the test needs to");
        return;
    }
    const NOBODY: u32 = 65534;
    // A copy of the binary that `nobody` may run (the build folder may be closed to it).
    let bin_dir = std::env::temp_dir().join(format!("gatelight-nobody-{}", std::process::id()));
    std::fs::create_dir_all(&bin_dir).unwrap();
    std::fs::set_permissions(&bin_dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let exe = bin_dir.join("gatelight");
    std::fs::copy(env!("CARGO_BIN_EXE_gatelight"), &exe).unwrap();
    std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755)).unwrap();

    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("owner");
    let p = pipeline(tmp.path(), |t| t);
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[]);
    wait_for_pid(&d, "camera");
    std::thread::sleep(Duration::from_millis(500));
    let as_nobody = |program: &Path, args: &[&str]| {
        std::process::Command::new(program)
            .args(args)
            .uid(NOBODY)
            .gid(NOBODY)
            .env("HOME", "/")
            .output()
            .unwrap()
    };
    let monitor = as_nobody(&exe, &["monitor", "--domain", &d]);
    assert!(
        !monitor.status.success() && stderr(&monitor).contains("creating node"),
        "nobody joined the domain: {}",
        stderr(&monitor)
    );
    let files = leftovers(&d);
    assert!(files.len() > 10, "{files:?}");
    for f in &files {
        if f.is_dir() {
            continue;
        }
        let o = as_nobody(Path::new("/bin/cat"), &[f.to_str().unwrap()]);
        assert!(!o.status.success(), "nobody read {}", f.display());
    }
    let out = finish(child);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(leftovers(&d).is_empty(), "{:?}", leftovers(&d));
    let _ = std::fs::remove_dir_all(&bin_dir);
}

#[test]
fn a_bad_pipeline_stops_before_anything_starts() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("bad");
    let p = pipeline(tmp.path(), |t| t.replace("grace_ms", "grace_period_ms"));
    let sum = tmp.path().join("summary.json");
    let out = finish(start(&d, &p, &sum, &[]));
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(
        err.contains("pipeline.toml") && err.contains("grace_period_ms"),
        "{err}"
    );
    assert!(stage_pids(&d, "mapper").is_empty());
    assert!(!sum.exists());
    // A stage argument its stage would refuse: refused before any stage starts.
    let p = pipeline(tmp.path(), |t| {
        t.replace(
            "args = [\"--weights\", \"{weights}\"]",
            "args = [\"--weights\", \"{weights}\", \"--threads\", \"0\"]",
        )
    });
    let out = finish(start(&d, &p, &sum, &[]));
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(
        err.contains("stage `infer`") && err.contains("--threads"),
        "{err}"
    );
    assert!(!err.contains(" ready (pid"), "a stage started: {err}");
    assert!(stage_pids(&d, "mapper").is_empty());
    assert!(!sum.exists());
}

/// A weights file that is not one, a recording that is not there, a calibration a stage
/// cannot read: the run stops before any stage starts, naming the stage and the file.
#[test]
fn files_a_pipeline_names_are_read_before_anything_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let garbage = tmp.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"not weights at all").unwrap();
    let p = pipeline(tmp.path(), |t| t);
    let run_with = |extra: &[&str]| {
        let d = domain("inputs");
        let o = bin()
            .env("RUST_LOG", "info")
            .args(["run", "--domain", &d, "--pipeline", path_str(&p)])
            .args(extra)
            .output()
            .unwrap();
        let err = stderr(&o);
        assert!(!o.status.success(), "{err}");
        assert!(!err.contains(" ready (pid"), "a stage started: {err}");
        assert!(leftovers(&d).is_empty(), "{:?}", leftovers(&d));
        err
    };
    let rec = recording().to_str().unwrap();
    let err = run_with(&["--weights", path_str(&garbage), "--recording", rec]);
    assert!(
        err.contains("stage infer cannot start") && err.contains("garbage.safetensors"),
        "{err}"
    );
    let err = run_with(&["--recording", "/no/such/recording"]);
    assert!(
        err.contains("cannot start") && err.contains("/no/such/recording"),
        "{err}"
    );
    let bad_cal = tmp.path().join("bad.toml");
    std::fs::write(&bad_cal, "[camera]\nmodel = 3\n").unwrap();
    let p2 = pipeline(tmp.path(), |t| {
        t.replace(
            "args = [\"--recording\", \"{recording}\"]",
            &format!("args = [\"--calibration\", \"{}\"]", bad_cal.display()),
        )
    });
    assert!(
        std::fs::read_to_string(&p2).unwrap().contains("bad.toml"),
        "the pose stage's arguments were not replaced"
    );
    let d = domain("inputs-cal");
    let o = bin()
        .args([
            "run",
            "--domain",
            &d,
            "--pipeline",
            path_str(&p2),
            "--recording",
            rec,
        ])
        .output()
        .unwrap();
    let err = stderr(&o);
    assert!(!o.status.success());
    assert!(
        err.contains("stage pose cannot start") && err.contains("bad.toml"),
        "{err}"
    );
}

/// `gatelight weights publish` into a running stack: bad weights (wrong checksum,
/// truncated, NaN) are rejected while detections go on; good ones are swapped in.
#[test]
fn new_weights_are_checked_and_swapped_in_while_frames_flow() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("swap");
    // On two threads: a swapped-in model is built for them too.
    let p = pipeline(tmp.path(), |t| {
        t.replace(
            "args = [\"--weights\", \"{weights}\"]",
            "args = [\"--weights\", \"{weights}\", \"--threads\", \"2\"]",
        )
    });
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[]);
    wait_for_pid(&d, "camera");
    let good = std::fs::read(weights()).unwrap();
    let truncated = tmp.path().join("truncated.safetensors");
    std::fs::write(&truncated, &good[..good.len() - 100]).unwrap();
    let nan = tmp.path().join("nan.safetensors");
    let mut bytes = good.clone();
    let header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    bytes[8 + header..8 + header + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(&nan, &bytes).unwrap();
    // The same values under a transposed shape: a well-formed file of the wrong model.
    let shape = tmp.path().join("shape.safetensors");
    let text = String::from_utf8_lossy(&good[8..8 + header]).into_owned();
    let from = "\"block2.conv.weight\":{\"dtype\":\"F32\",\"shape\":[32,16,3,3]";
    assert!(text.contains(from), "{text}");
    let swapped = text.replace(from, &from.replace("[32,16,3,3]", "[16,32,3,3]"));
    let mut bytes = good[..8].to_vec();
    bytes.extend_from_slice(swapped.as_bytes());
    bytes.extend_from_slice(&good[8 + header..]);
    std::fs::write(&shape, &bytes).unwrap();
    let publish = |file: &Path, version: &str, extra: &[&str]| {
        let mut args = vec![
            "weights",
            "publish",
            path_str(file),
            "--domain",
            &d,
            "--version",
            version,
            "--generation",
            "77",
            "--hold-s",
            "0.5",
        ];
        args.extend_from_slice(extra);
        ok(&args)
    };
    publish(&weights(), "1", &["--bad-checksum"]);
    publish(&truncated, "2", &[]);
    publish(&nan, "3", &[]);
    publish(&shape, "4", &[]);
    publish(&weights(), "5", &[]);
    let out = finish(child);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("2 thread(s)"), "{err}");
    assert!(err.contains("weights version 1: checksum"), "{err}");
    assert!(err.contains("weights version 2:"), "{err}");
    assert!(err.contains("weights version 3:"), "{err}");
    assert!(err.contains("weights version 4:"), "{err}");
    assert!(
        err.contains("weights version 5 (generation 0x4d) in use"),
        "{err}"
    );
    let s = summary(&sum);
    let infer = &s["stages"]["infer"];
    assert_eq!(infer["model_version"], 5, "{infer}");
    assert_eq!(infer["bad"], 4, "{infer}");
    assert_eq!(s["weights"]["rejected"], 4, "{}", s["weights"]);
    assert_eq!(s["weights"]["swapped"], 1, "{}", s["weights"]);
    assert_eq!(infer["restarts"], 0);
    assert!(infer["frames_out"].as_u64().unwrap() > 100, "{infer}");
}

#[test]
fn the_monitor_shows_every_running_stage() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("monitor");
    let p = pipeline(tmp.path(), |t| t);
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[]);
    wait_for_pid(&d, "camera");
    let text = ok(&["monitor", "--plain", "--domain", &d, "--seconds", "2.5"]);
    let out = finish(child);
    assert!(out.status.success(), "{}", stderr(&out));
    for stage in ["camera", "pencil", "infer", "pose", "mapper"] {
        let line = text
            .lines()
            .rev()
            .find(|l| l.starts_with(&format!("{stage} ")))
            .unwrap_or_else(|| panic!("no line for {stage}:\n{text}"));
        let fps: f64 = line
            .split_whitespace()
            .find_map(|w| w.strip_prefix("fps="))
            .unwrap()
            .parse()
            .unwrap();
        assert!(fps > 10.0, "{stage} at {fps} fps at 30 Hz:\n{text}");
    }
    assert!(text.contains("model=0"), "infer's model version:\n{text}");
}

/// docs/IPC.md's Python client (examples/python/print_map.py, the `iceoryx2` package from
/// PyPI) reads the live map: its layout is the one the mapper publishes, and the last
/// map it prints is the one the supervisor reports.
#[test]
fn the_python_example_prints_the_live_map() {
    let Some(python) = peer_python() else {
        return;
    };
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("python");
    let p = pipeline(tmp.path(), |t| t);
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[]);
    // After the mapper has made the service with its QoS: the client only opens it.
    wait_for_pid(&d, "mapper");
    std::thread::sleep(Duration::from_millis(500));
    let client = std::process::Command::new(&python)
        .arg(workspace().join("examples/python/print_map.py"))
        .args(["--domain", &d])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = finish(child);
    assert!(out.status.success(), "{}", stderr(&out));
    kill(client.id() as i32, libc::SIGINT);
    let printed = client.wait_with_output().unwrap();
    let text = stdout(&printed);
    assert!(printed.status.success(), "{text}\n{}", stderr(&printed));
    let _ = gatelight_ipc::Domain::new(&d).unwrap().tear_down();

    let maps: Vec<&str> = text.split("map after frame ").skip(1).collect();
    assert!(
        maps.len() >= 10,
        "{} maps in a 5 s flight:\n{text}",
        maps.len()
    );
    let seqs: Vec<u64> = maps
        .iter()
        .map(|m| m.split(':').next().unwrap().parse().unwrap())
        .collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    // The last map, gate by gate, against the summary's.
    let last: Vec<Vec<f64>> = maps[maps.len() - 1]
        .lines()
        .skip(1)
        .map(|l| {
            l.split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-'))
                .filter(|w| !w.is_empty() && *w != "-")
                .map(|w| w.parse().unwrap())
                .collect()
        })
        .collect();
    let mut last = last;
    last.sort_by(|a, b| a[0].total_cmp(&b[0]));
    let s = summary(&sum);
    let mut map = s["map"].as_array().unwrap().clone();
    map.sort_by_key(|g| g["id"].as_u64());
    assert!(!map.is_empty(), "nothing mapped");
    assert_eq!(last.len(), map.len(), "{text}\n{map:?}");
    for (got, want) in last.iter().zip(&map) {
        // id, x, y, z, yaw, observations
        assert_eq!(got[0], want["id"].as_f64().unwrap(), "{got:?} {want}");
        for (i, k) in ["x", "y", "z", "yaw"].iter().enumerate() {
            let w = want[*k].as_f64().unwrap();
            assert!(
                (got[i + 1] - w).abs() <= 0.006,
                "{k}: {got:?} against {want}"
            );
        }
        assert_eq!(
            got[5],
            want["observations"].as_f64().unwrap(),
            "{got:?} {want}"
        );
    }
}

/// A consumer slower than the camera (infer at 100 ms a frame against 30 Hz) only loses
/// frames: the camera keeps its rate, the drops are counted, and nothing queues up.
#[test]
fn a_slow_consumer_never_slows_the_camera() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("slow");
    let p = pipeline(tmp.path(), |t| t);
    let sum = tmp.path().join("summary.json");
    let out = finish(start(
        &d,
        &p,
        &sum,
        &[("GATELIGHT_FAULT", "infer:slow:100")],
    ));
    assert!(out.status.success(), "{}", stderr(&out));
    let s = summary(&sum);
    assert_eq!(
        s["frames_captured"], 150,
        "the camera published every frame"
    );
    let infer = &s["stages"]["infer"];
    let (inn, dropped) = (
        infer["frames_in"].as_u64().unwrap(),
        infer["dropped"].as_u64().unwrap(),
    );
    assert!(
        dropped >= 60,
        "infer took {inn} frames and dropped only {dropped}"
    );
    assert!(inn + dropped >= 140, "{infer}");
    // Had the camera waited for infer, infer would have dropped nothing.
}

/// The shipped pipeline with a small, quick learner, before the camera (which starts
/// last).
fn with_learner(t: String) -> String {
    let learner = "[[stage]]\nname = \"learner\"\nargs = [\"--recording\", \"{recording}\", \"--weights\", \"{weights}\", \"--batch\", \"4\", \"--buffer\", \"16\", \"--steps-per-s\", \"4\", \"--publish-every\", \"2\"]\nrestart = \"on-failure\"\n\n";
    let cam = t.rfind("[[stage]]\nname = \"camera\"").unwrap();
    format!("{}{learner}{}", &t[..cam], &t[cam..])
}

/// The learner in the stack: it labels the stream from the truth and the drone poses,
/// steps DER++ under its budget, publishes weights, and infer swaps them in without
/// missing frames.
#[test]
fn the_learner_publishes_weights_that_infer_swaps_in() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("learn");
    let p = pipeline(tmp.path(), with_learner);
    let sum = tmp.path().join("summary.json");
    let out = finish(start(&d, &p, &sum, &[]));
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    let s = summary(&sum);
    let learner = &s["stages"]["learner"];
    // It takes the newest frame after each step, so how many it takes depends on how
    // long its steps run on this machine; every frame is taken or counted as dropped.
    let (taken, dropped) = (
        learner["frames_in"].as_u64().unwrap(),
        learner["dropped"].as_u64().unwrap(),
    );
    assert!(taken >= 16 && taken + dropped >= 140, "{learner}");
    assert!(
        learner["model_version"].as_u64().unwrap() >= 2,
        "{learner}\n{err}"
    );
    let infer = &s["stages"]["infer"];
    assert!(
        infer["model_version"].as_u64().unwrap() >= 1,
        "infer never swapped: {infer}\n{err}"
    );
    assert_eq!(infer["bad"], 0, "{infer}");
    assert_eq!(infer["restarts"], 0);
    assert!(err.contains("in use"), "{err}");
    assert!(infer["frames_out"].as_u64().unwrap() > 100, "{infer}");
}

/// A restarted infer gets the current weights from the service's history (published
/// once, before the restart) instead of starting over from its file.
#[test]
fn a_restarted_infer_gets_the_current_weights() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("rejoin");
    let p = pipeline(tmp.path(), |t| t);
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[]);
    wait_for_pid(&d, "camera");
    let w = weights();
    let mut publisher = bin()
        .args(["weights", "publish", path_str(&w), "--domain", &d])
        .args(["--version", "5", "--generation", "9", "--hold-s", "8"])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1000));
    kill(wait_for_pid(&d, "infer"), libc::SIGKILL);
    let out = finish(child);
    kill(publisher.id() as i32, libc::SIGTERM);
    publisher.wait().unwrap();
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    let s = summary(&sum);
    assert_eq!(s["stages"]["infer"]["restarts"], 1, "{}", s["stages"]);
    let restarted = err
        .find("stage infer restarted")
        .expect("the restart is logged");
    assert!(
        err[restarted..].contains("weights version 5 (generation 0x9) in use"),
        "the restarted infer never took the published weights:\n{}",
        &err[restarted..]
    );
    assert_eq!(s["stages"]["infer"]["model_version"], 5);
}

/// kill -9 of the learner: infer serves on with the weights it has, the supervisor
/// restarts the learner, which resumes from its checkpoint (step, memory, optimiser,
/// the same publisher generation) and publishes the next versions; the versions infer
/// used, frame by frame, only go up.
#[test]
fn a_killed_learner_resumes_from_its_checkpoint_and_infer_serves_on() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("resume");
    let ckpt = tmp.path().join("learner.ckpt");
    let trace = tmp.path().join("trace.csv");
    let (ck, tr) = (path_str(&ckpt).to_string(), path_str(&trace).to_string());
    let p = pipeline(tmp.path(), |t| {
        let t = with_learner(t)
            .replace(
                "\"--steps-per-s\", \"4\", \"--publish-every\", \"2\"",
                &format!("\"--steps-per-s\", \"8\", \"--publish-every\", \"1\", \"--window\", \"32\", \"--checkpoint\", \"{ck}\""),
            )
            .replace(
                "args = [\"--weights\", \"{weights}\"]",
                &format!("args = [\"--weights\", \"{{weights}}\", \"--trace\", \"{tr}\"]"),
            );
        assert!(t.contains("--checkpoint") && t.contains("--trace"), "{t}");
        t
    });
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[]);
    let learner = wait_for_pid(&d, "learner");
    let deadline = Instant::now() + Duration::from_secs(20);
    while !ckpt.exists() {
        assert!(Instant::now() < deadline, "no checkpoint was written");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(300));
    kill(learner, libc::SIGKILL);
    let out = finish(child);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    let s = summary(&sum);
    assert_eq!(s["stages"]["learner"]["restarts"], 1, "{}", s["stages"]);
    assert_eq!(s["stages"]["infer"]["restarts"], 0, "{}", s["stages"]);
    assert_eq!(s["stages"]["infer"]["bad"], 0, "{}", s["stages"]);
    let at = err
        .find("learner: resumed from")
        .unwrap_or_else(|| panic!("the learner did not resume:\n{err}"));
    let line = err[at..].lines().next().unwrap();
    let resumed_version: u64 = line
        .rsplit("weights version ")
        .next()
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{line}"));
    assert!(resumed_version >= 1, "{line}");
    assert!(!line.contains("at step 0,"), "{line}");
    // The training window came back with the checkpoint: a step needs a batch (4) in it,
    // and it keeps at most 32.
    let window: usize = line
        .split(", window ")
        .nth(1)
        .and_then(|w| w.split(' ').next()?.parse().ok())
        .unwrap_or_else(|| panic!("no window in {line}"));
    assert!((4..=32).contains(&window), "{line}");
    // Infer took later versions of the same generation.
    let rows = std::fs::read_to_string(&trace).unwrap();
    let versions: Vec<(u64, u64)> = rows
        .lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((f.get(3)?.parse().ok()?, f.get(2)?.parse().ok()?))
        })
        .collect();
    assert!(versions.len() > 100, "{} traced frames", versions.len());
    let learnt: Vec<&(u64, u64)> = versions.iter().filter(|(_, v)| *v > 0).collect();
    assert!(
        learnt
            .windows(2)
            .all(|w| w[0].0 == w[1].0 && w[0].1 <= w[1].1),
        "versions went down or the generation changed: {learnt:?}"
    );
    let last = versions.last().unwrap().1;
    assert!(
        last > resumed_version,
        "infer ended on version {last}, the learner resumed at {resumed_version}\n{err}"
    );
    assert!(
        s["weights"]["published"].as_u64().unwrap() >= last,
        "{}",
        s["weights"]
    );
    assert_eq!(s["weights"]["rejected"], 0);
    assert!(
        s["weights"]["swapped"].as_u64().unwrap() >= 2,
        "{}",
        s["weights"]
    );
}

/// In flight there is no truth: the learner labels frames from the gate map (here built
/// from a perfect detector, so its gates are the true ones) and publishes only weights
/// that beat the running ones on its held-out slice, with the held-out figures in the
/// header; its loss is the shipped training configuration's (`--loss-from`).
#[test]
fn the_learner_labels_from_the_map_and_publishes_on_improvement() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("maplabels");
    let rec = recording().display().to_string();
    let p = pipeline(tmp.path(), |t| {
        with_learner(t)
            .replace(
                "\"--publish-every\", \"2\"",
                &format!(
                    "\"--publish-every\", \"2\", \"--labels\", \"map\", \"--publish\", \"improved\", \"--holdout-every\", \"3\", \"--holdout-recent\", \"--window\", \"16\", \"--loss-from\", \"{}\"",
                    workspace().join("config/train/synth-offline.toml").display()
                ),
            )
            .replace(
                "args = [\"--weights\", \"{weights}\"]",
                &format!("args = [\"--weights\", \"{{weights}}\", \"--oracle\", \"{rec}\"]"),
            )
    });
    let sum = tmp.path().join("summary.json");
    let out = finish(start(&d, &p, &sum, &[]));
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    let s = summary(&sum);
    let published = s["weights"]["published"].as_u64().unwrap();
    assert!(published >= 1, "nothing published: {}\n{err}", s["weights"]);
    assert_eq!(
        s["stages"]["learner"]["bad"], 0,
        "{}",
        s["stages"]["learner"]
    );
    // Gates in the held-out labels (projected from the map): the figures are real.
    let aps: Vec<f64> = err
        .lines()
        .filter(|l| l.contains("learner: published weights version"))
        .filter_map(|l| l.rsplit("AP ").next()?.trim_end_matches(')').parse().ok())
        .collect();
    assert!(!aps.is_empty(), "{err}");
    assert!(aps.iter().all(|ap| *ap > 0.0), "held-out AP {aps:?}");
    assert!(
        err.contains("loss weights xy 5 obj 5 noobj 5 distance 1 orientation 5"),
        "{err}"
    );
}

/// A learner told to take its loss from a file it cannot use stops at once, naming it.
#[test]
fn a_learner_with_a_bad_loss_file_stops_naming_it() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("loss.toml");
    std::fs::write(&bad, "[loss]\nxy = \"five\"\n").unwrap();
    let without = tmp.path().join("schedule-only.toml");
    std::fs::write(&without, "max_epochs = 3\n").unwrap();
    for file in [bad.clone(), without, tmp.path().join("missing.toml")] {
        let o = bin()
            .args([
                "stage",
                "learner",
                "--domain",
                &domain("badloss"),
                "--recording",
            ])
            .arg(recording())
            .arg("--weights")
            .arg(weights())
            .arg("--loss-from")
            .arg(&file)
            .output()
            .unwrap();
        assert!(!o.status.success());
        let err = stderr(&o);
        assert!(err.contains(&file.display().to_string()), "{err}");
    }
}

/// Joins the running stack's domain once frames flow and, until `stop`, sends on every
/// service the stages read what a buggy or hostile peer would: wrong layouts, counts and
/// dimensions, NaN, stamps from the future, sequence numbers that jump and go back, and
/// well-formed messages of gates that are not there. Returns how many it sent.
fn hostile_peer(domain: &str, stop: &std::sync::atomic::AtomicBool) -> u64 {
    use gatelight_ipc::messages::*;
    use gatelight_ipc::{Domain, Receiver, Sender, SliceSender, Stream};
    use std::sync::atomic::Ordering;

    let d = Domain::new(domain).unwrap();
    let node = d.node("peer").unwrap();
    // Frames flow once the mapper has had one: every stage's upstream has published.
    let stats = Receiver::<StageStats>::open(&node, Stream::Stats).unwrap();
    let started = Instant::now();
    'wait: while !stop.load(Ordering::Relaxed) {
        while let Some(s) = stats.next().unwrap() {
            if s.payload().stage_name() == "mapper" && s.payload().frames_in > 0 {
                break 'wait;
            }
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "no frame reached the mapper"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let detections = Sender::<Detections>::open(&node, Stream::Detections).unwrap();
    let gate_poses = Sender::<GatePoses>::open(&node, Stream::GatePoses).unwrap();
    let drone = Sender::<DronePose>::open(&node, Stream::DronePose).unwrap();
    let map = Sender::<GateMap>::open(&node, Stream::Map).unwrap();
    let truth = Sender::<Truth>::open(&node, Stream::Truth).unwrap();
    let frames = SliceSender::<FrameHeader>::open(&node, Stream::Frames, 64).unwrap();
    let pencil = SliceSender::<FrameHeader>::open(&node, Stream::Pencil, 64).unwrap();
    let mut sent = 0u64;
    let mut k = 0u64;
    while !stop.load(Ordering::Relaxed) {
        k += 1;
        let now = now_ns();
        // Jumps far ahead, then back.
        let seq = if k % 2 == 0 { u64::MAX - k } else { k };
        let stamps = Stamps {
            capture_ns: if k % 3 == 0 {
                now + 3_600_000_000_000
            } else {
                now
            },
            ..Stamps::default()
        };
        let mut det = Detections {
            version: if k % 5 == 0 { 999 } else { LAYOUT_VERSION },
            count: if k % 7 == 0 { 10_000 } else { 1 },
            seq,
            stamps,
            ..Detections::default()
        };
        det.items[0] = Detection {
            row: 2,
            col: 3,
            confidence: if k % 4 == 0 { f32::NAN } else { 0.99 },
            u_px: 80.0,
            v_px: 60.0,
            distance_m: 2.0,
            ..Detection::default()
        };
        detections.send(&det).unwrap();
        let mut gp = GatePoses {
            version: if k % 5 == 0 { 1 } else { LAYOUT_VERSION },
            count: if k % 7 == 0 { u32::MAX } else { 1 },
            seq,
            stamps,
            camera_position: [100.0, 100.0, 1.5],
            camera_orientation: [1.0, 0.0, 0.0, 0.0],
            ..GatePoses::default()
        };
        gp.items[0] = GatePose {
            position: [101.0, 100.0, if k % 4 == 0 { f64::NAN } else { 1.5 }],
            confidence: 0.99,
            range_m: 1.0,
            ..GatePose::default()
        };
        gate_poses.send(&gp).unwrap();
        drone
            .send(&DronePose {
                version: if k % 5 == 0 { 0 } else { LAYOUT_VERSION },
                seq,
                stamps,
                position: [50.0, if k % 4 == 0 { f64::INFINITY } else { 50.0 }, 1.0],
                orientation: if k % 3 == 1 {
                    [2.0, 0.0, 0.0, 0.0]
                } else {
                    [1.0, 0.0, 0.0, 0.0]
                },
                ..DronePose::default()
            })
            .unwrap();
        let mut m = GateMap {
            version: LAYOUT_VERSION,
            count: 1,
            seq,
            ..GateMap::default()
        };
        m.items[0].position = [100.0, 100.0, 1.5];
        map.send(&m).unwrap();
        let mut t = Truth {
            version: LAYOUT_VERSION,
            count: 1,
            seq,
            ..Truth::default()
        };
        t.items[0].position = [100.0, 100.0, 1.5];
        truth.send(&t).unwrap();
        // Absurd sizes for the bytes that come, and a pixel format of 7 channels.
        let header = FrameHeader {
            version: if k % 5 == 0 { 3 } else { LAYOUT_VERSION },
            seq,
            width: if k % 2 == 0 { 1_000_000 } else { 8 },
            height: 8,
            channels: if k % 3 == 0 { 7 } else { 1 },
            stamps,
            ..FrameHeader::default()
        };
        frames.send_copy(header, &[7; 64]).unwrap();
        pencil.send_copy(header, &[7; 64]).unwrap();
        sent += 7;
        std::thread::sleep(Duration::from_millis(1));
    }
    sent
}

/// A peer on the domain sending malformed and foreign messages on every service the
/// stages read, at about a thousand a second each, while a perfect detector flies: the
/// map is the one without it, every stage counts what it skipped, and no counter holds
/// more than the flight's frames (a peer's sequence number once made the drop counts
/// wrap to 10^19).
#[test]
fn a_hostile_peer_on_the_domain_changes_neither_the_map_nor_the_counts() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("hostile");
    let p = oracle_pipeline(tmp.path(), "");
    let sum = tmp.path().join("summary.json");
    let child = start(&d, &p, &sum, &[]);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let peer = {
        let (d, stop) = (d.clone(), stop.clone());
        std::thread::spawn(move || hostile_peer(&d, &stop))
    };
    let out = finish(child);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let sent = peer.join().expect("the peer ran");
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(sent > 1_000, "the peer sent only {sent} messages");
    let s = summary(&sum);
    let mean = s["map_error_m"]["mean"].as_f64().unwrap();
    // The same flight without the peer.
    let clean_sum = tmp.path().join("clean.json");
    let clean = finish(start(&domain("hostile-clean"), &p, &clean_sum, &[]));
    assert!(clean.status.success(), "{}", stderr(&clean));
    let c = summary(&clean_sum);
    let clean_mean = c["map_error_m"]["mean"].as_f64().unwrap();
    assert_eq!(
        s["map"].as_array().unwrap().len(),
        c["map"].as_array().unwrap().len(),
        "with the peer: {}\nwithout: {}",
        s["map"],
        c["map"]
    );
    assert!(
        (mean - clean_mean).abs() <= 0.005,
        "map error {mean} m with the peer, {clean_mean} m without: {}",
        s["map"]
    );
    for g in s["map"].as_array().unwrap() {
        let (x, y) = (g["x"].as_f64().unwrap(), g["y"].as_f64().unwrap());
        assert!(
            x.abs() < 20.0 && y.abs() < 20.0,
            "a peer's gate in the map: {g}"
        );
    }
    let frames = s["frames_captured"].as_u64().unwrap();
    assert_eq!(frames, 150);
    for stage in ["pencil", "infer", "pose", "mapper"] {
        let st = &s["stages"][stage];
        for key in ["frames_in", "frames_out", "dropped"] {
            let n = st[key].as_u64().unwrap();
            assert!(n <= frames, "{stage} {key} = {n} for {frames} frames: {st}");
        }
        assert!(
            st["frames_out"].as_u64().unwrap() > 100,
            "{stage} stopped serving: {st}"
        );
        assert!(
            st["bad"].as_u64().unwrap() > 100,
            "{stage} did not count the peer's messages: {st}"
        );
        assert_eq!(st["restarts"], 0, "{stage}");
    }
    eprintln!(
        "the peer sent {sent} messages; map error {mean:.4} m ({clean_mean:.4} m without it); \
         skipped as bad: {}",
        ["pencil", "infer", "pose", "mapper"]
            .map(|st| format!("{st} {}", s["stages"][st]["bad"]))
            .join(", ")
    );
    // The peer outlived the supervisor, whose last act (removing the domain's node
    // counter) waits for no node to be alive: the peer's side does it.
    gatelight_ipc::Domain::new(&d).unwrap().tear_down().unwrap();
    assert!(leftovers(&d).is_empty(), "{:?}", leftovers(&d));
}

/// The learner checkpointing at every step, killed with SIGKILL at seeded random moments
/// over and over while the stack flies a looped recording: after every kill the
/// checkpoint on disk loads whole, and each restarted learner resumes from it.
#[test]
fn a_learner_killed_at_any_moment_leaves_a_checkpoint_that_loads() {
    use rand::{Rng, SeedableRng};
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain("ckptkill");
    let ckpt = tmp.path().join("learner.ckpt");
    let ck = path_str(&ckpt).to_string();
    let p = pipeline(tmp.path(), |t| {
        let t = with_learner(t)
            .replace(
                "\"--steps-per-s\", \"4\", \"--publish-every\", \"2\"]\nrestart = \"on-failure\"",
                &format!("\"--steps-per-s\", \"8\", \"--publish-every\", \"2\", \"--checkpoint-every\", \"1\", \"--checkpoint\", \"{ck}\"]\nrestart = \"on-failure\"\nmax_restarts = 20\nbackoff_ms = 20"),
            )
            .replace("\"--rate\", \"realtime\"]", "\"--rate\", \"realtime\", \"--loop\"]");
        assert!(
            t.contains("--checkpoint-every") && t.contains("--loop"),
            "{t}"
        );
        t
    });
    let sum = tmp.path().join("summary.json");
    let mut c = bin();
    c.env("RUST_LOG", "info")
        .args(["run", "--domain", &d, "--duration", "30", "--recording"])
        .arg(recording())
        .arg("--weights")
        .arg(weights())
        .arg("--pipeline")
        .arg(&p)
        .arg("--summary-json")
        .arg(&sum)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let child = c.spawn().unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(23);
    let mut learner = wait_for_pid(&d, "learner");
    let mut steps = Vec::new();
    let kills = 8;
    for _ in 0..kills {
        // The first checkpoint of this incarnation (or of the run), then a random moment.
        let deadline = Instant::now() + Duration::from_secs(15);
        while !ckpt.exists() {
            assert!(Instant::now() < deadline, "no checkpoint was written");
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(rng.random_range(200..1500)));
        kill(learner, libc::SIGKILL);
        let loaded = gatelight_learning::checkpoint::load(&ckpt)
            .unwrap_or_else(|e| panic!("the checkpoint left by the kill does not load: {e}"));
        steps.push(loaded.meta.step);
        let deadline = Instant::now() + Duration::from_secs(15);
        learner = loop {
            if let Some(&p) = stage_pids(&d, "learner").iter().find(|&&p| p != learner) {
                break p;
            }
            assert!(Instant::now() < deadline, "the learner was not restarted");
            std::thread::sleep(Duration::from_millis(20));
        };
    }
    let out = finish(child);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    eprintln!("{kills} kills; the checkpoints they left were at steps {steps:?}");
    assert!(!err.contains("checkpoint not used"), "{err}");
    assert_eq!(err.matches("learner: resumed from").count(), kills, "{err}");
    // Training went on across the kills.
    assert!(steps.windows(2).all(|w| w[0] <= w[1]), "{steps:?}");
    assert!(steps.last() > steps.first(), "{steps:?}");
    let s = summary(&sum);
    assert_eq!(s["stages"]["learner"]["restarts"], kills, "{}", s["stages"]);
    assert_eq!(s["stages"]["infer"]["restarts"], 0, "{}", s["stages"]);
    // A kill mid-write leaves a temporary folder; the next learner removes it at its start,
    // so at most the last incarnation's (stopped by SIGTERM between writes: none) is left.
    let tmp_files = temporaries(tmp.path());
    assert!(tmp_files.is_empty(), "{tmp_files:?}");
    eprintln!(
        "unfinished writes removed at restarts: {}",
        err.matches("unfinished checkpoint write").count()
    );
}

/// The learner's checkpoint on a full disk (a tmpfs holding an earlier run's checkpoint
/// and a file that fills the rest): the learner resumes from the old checkpoint, says
/// that it cannot write one naming the path and the full disk, learns on without
/// publishing (a publication waits for a checkpoint), the onboard stages fly every frame,
/// and the old checkpoint is as it was, nothing temporary beside it.
#[test]
fn the_learner_on_a_full_disk_names_it_and_the_stack_flies_on() {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let Some(disk) = SmallDisk::mount_or_skip(&tmp.path().join("disk"), 8 * 1024) else {
        return;
    };
    let ckpt = disk.0.join("learner.ckpt");
    let ck = path_str(&ckpt).to_string();
    let p = pipeline(tmp.path(), |t| {
        with_learner(t).replace(
            "\"--publish-every\", \"2\"]",
            &format!("\"--publish-every\", \"2\", \"--checkpoint\", \"{ck}\"]"),
        )
    });
    // An earlier flight leaves its checkpoint on the disk.
    let sum = tmp.path().join("first.json");
    let out = finish(start(&domain("fullckpt1"), &p, &sum, &[]));
    assert!(out.status.success(), "{}", stderr(&out));
    let old = std::fs::read(&ckpt).expect("the first flight checkpointed");
    // Then the disk fills up.
    disk.fill();
    let sum = tmp.path().join("summary.json");
    let out = finish(start(&domain("fullckpt2"), &p, &sum, &[]));
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("learner: resumed from"), "{err}");
    let line = err
        .lines()
        .find(|l| l.contains("checkpoint not written"))
        .unwrap_or_else(|| panic!("the learner did not say so:\n{err}"));
    println!("{line}");
    assert!(
        line.contains(&ck) && line.contains("No space left on device"),
        "{line}"
    );
    let s = summary(&sum);
    assert_eq!(s["stages"]["learner"]["restarts"], 0, "{}", s["stages"]);
    assert!(
        s["given_up"].as_array().unwrap().is_empty(),
        "{}",
        s["given_up"]
    );
    assert_eq!(s["weights"]["published"], 0, "{}", s["weights"]);
    // Every stage served the flight to its end (a loaded machine drops a frame now and
    // then, latest-wins, and counts it), none restarted.
    assert_eq!(
        s["stages"]["camera"]["frames_out"], 150,
        "{}",
        s["stages"]["camera"]
    );
    for stage in ["pencil", "infer", "pose", "mapper"] {
        let st = &s["stages"][stage];
        assert!(st["frames_out"].as_u64().unwrap() >= 140, "{stage}: {st}");
        assert_eq!(st["restarts"], 0, "{stage}: {st}");
    }
    assert_eq!(
        std::fs::read(&ckpt).unwrap(),
        old,
        "the old checkpoint changed"
    );
    let left = temporaries(&disk.0);
    assert!(left.is_empty(), "{left:?}");
}
