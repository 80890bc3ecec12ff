//! The Jetson deployment, on this machine: deploy/jetson/install.sh into a staging root,
//! the unit checked by `systemd-analyze verify`, and the unit's own command run the way
//! systemd runs it (NOTIFY_SOCKET, WATCHDOG_USEC) with the board's pipeline: READY=1 once
//! the stages are up, the watchdog petted, STOPPING=1 on SIGTERM, the camera pinned and
//! real-time, infer falling back from CUDA to the CPU, nothing left behind. A pipeline
//! naming a CPU that does not exist stops before anything runs.

mod common;

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;

const UNIT: &str = "deploy/jetson/gatelight.service";

/// install.sh into `root` with the binary under test (`extra`: more of its options).
fn install(root: &Path, extra: &[&str]) {
    let out = Command::new(workspace().join("deploy/jetson/install.sh"))
        .args(["--root", path_str(root), "--no-recording"])
        .args(extra)
        .env("GATELIGHT_BIN", env!("CARGO_BIN_EXE_gatelight"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
}

/// The unit's absolute paths moved into the staging root.
fn staged(text: &str, root: &Path) -> String {
    let r = path_str(root);
    text.replace("/opt/gatelight", &format!("{r}/opt/gatelight"))
        .replace("/etc/gatelight", &format!("{r}/etc/gatelight"))
        .replace("/var/lib/gatelight", &format!("{r}/var/lib/gatelight"))
}

/// ExecStart= of a unit, its continuation lines joined, split into words.
fn exec_start(unit: &str) -> Vec<String> {
    let joined = unit.replace("\\\n", " ");
    let line = joined
        .lines()
        .find_map(|l| l.strip_prefix("ExecStart="))
        .expect("the unit has an ExecStart");
    line.split_whitespace().map(String::from).collect()
}

/// The board's pipelines name cores 0 to 5; this machine may have fewer, so each is
/// taken modulo the cores here (everything else as shipped).
fn on_these_cores(pipeline: &str) -> String {
    let cores = std::thread::available_parallelism().unwrap().get();
    pipeline
        .lines()
        .map(|l| match l.strip_prefix("cpus = [") {
            Some(list) => {
                let cpus: Vec<String> = list
                    .trim_end_matches(']')
                    .split(',')
                    .map(|c| (c.trim().parse::<usize>().unwrap() % cores).to_string())
                    .collect();
                format!("cpus = [{}]\n", cpus.join(", "))
            }
            None => format!("{l}\n"),
        })
        .collect()
}

/// Whether `systemd-analyze` is here to run.
fn systemd_analyze_found() -> bool {
    tool_found("systemd-analyze", "--version", "systemd", "the unit")
}

#[test]
fn the_installed_unit_verifies() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    install(&root, &[]);
    for f in [
        "opt/gatelight/bin/gatelight",
        "opt/gatelight/bin/gatelight-check-shm",
        "opt/gatelight/models/pencilnet-synth-night.safetensors",
        "etc/gatelight/pipeline.toml",
        "etc/gatelight/camera.toml",
        "etc/systemd/system/gatelight.service",
    ] {
        assert!(root.join(f).is_file(), "install.sh left out {f}");
    }
    if !systemd_analyze_found() {
        return;
    }
    let unit = std::fs::read_to_string(root.join("etc/systemd/system/gatelight.service")).unwrap();
    let verify = |text: &str| {
        let path = tmp.path().join("gatelight.service");
        std::fs::write(&path, text).unwrap();
        Command::new("systemd-analyze")
            .arg("verify")
            .arg(&path)
            .output()
            .unwrap()
    };
    let out = verify(&staged(&unit, &root));
    let said = format!("{}{}", stdout(&out), stderr(&out));
    assert!(out.status.success() && said.trim().is_empty(), "{said}");
    // The check is real: a unit whose binary is missing and a misspelt key are caught.
    let out = verify(&staged(&unit, &root).replace("bin/gatelight ", "bin/gatelite "));
    assert!(!out.status.success(), "{}", stderr(&out));
    let out = verify(&staged(&unit, &root).replace("WatchdogSec", "WatchdogSecs"));
    assert!(stderr(&out).contains("WatchdogSecs"), "{}", stderr(&out));
}

fn cpus_allowed(pid: i32) -> String {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .unwrap()
        .trim()
        .to_string()
}

fn realtime_allowed() -> bool {
    Command::new("chrt")
        .args(["-f", "1", "true"])
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

#[test]
fn the_units_command_runs_as_systemd_runs_it() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    install(&root, &["--replay"]);
    // A short looped recording where the unit expects one.
    let flight = synth_flight(&tmp.path().join("synth"), 90);
    let state = root.join("var/lib/gatelight");
    std::fs::rename(flight, state.join("recording")).unwrap();
    let pipeline = root.join("etc/gatelight/pipeline.toml");
    let text = std::fs::read_to_string(&pipeline).unwrap();
    std::fs::write(&pipeline, on_these_cores(&text)).unwrap();
    let cores = std::thread::available_parallelism().unwrap().get();

    let unit = std::fs::read_to_string(workspace().join(UNIT)).unwrap();
    let domain = format!("deploy{}", std::process::id());
    let args: Vec<String> = exec_start(&staged(&unit, &root))
        .into_iter()
        .map(|a| if a == "gatelight" { domain.clone() } else { a })
        .collect();
    assert!(args.contains(&domain), "{args:?}");
    let socket_path = tmp.path().join("notify.sock");
    let socket = UnixDatagram::bind(&socket_path).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let log = tmp.path().join("stderr.log");
    let mut child = Command::new(&args[0])
        .args(&args[1..])
        .env("NOTIFY_SOCKET", &socket_path)
        .env("WATCHDOG_USEC", "300000")
        .env("XDG_CACHE_HOME", tmp.path().join("cache"))
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let log_text = || std::fs::read_to_string(&log).unwrap_or_default();

    if !realtime_allowed() {
        // Without CAP_SYS_NICE the pipeline's SCHED_FIFO cannot be had: the run stops
        // at once and says why.
        let status = child.wait().unwrap();
        assert!(!status.success());
        assert!(log_text().contains("real-time priority"), "{}", log_text());
        return;
    }

    let mut messages: Vec<String> = Vec::new();
    let mut buf = [0u8; 4096];
    // One datagram if one comes within the socket's timeout; whether one came.
    let mut receive = |messages: &mut Vec<String>| match socket.recv(&mut buf) {
        Ok(n) => {
            messages.extend(String::from_utf8_lossy(&buf[..n]).lines().map(String::from));
            true
        }
        Err(_) => false,
    };
    let deadline = Instant::now() + Duration::from_secs(90);
    while !messages.iter().any(|m| m == "READY=1") {
        assert!(
            Instant::now() < deadline,
            "no READY=1 from the supervisor: {messages:?}\n{}",
            log_text()
        );
        assert!(child.try_wait().unwrap().is_none(), "{}", log_text());
        receive(&mut messages);
    }
    assert!(
        messages
            .iter()
            .any(|m| m.starts_with("STATUS=6 stages running")),
        "{messages:?}"
    );
    let pets_before = messages.iter().filter(|m| *m == "WATCHDOG=1").count();
    let until = Instant::now() + Duration::from_secs(2);
    while Instant::now() < until {
        receive(&mut messages);
    }
    let pets = messages.iter().filter(|m| *m == "WATCHDOG=1").count() - pets_before;
    // Every 150 ms at half the 300 ms period: some 13 in 2 s.
    assert!(pets >= 6, "{pets} watchdog pets in 2 s: {messages:?}");

    let camera = wait_for_pid(&domain, "camera");
    assert_eq!(stat_field(camera, 41), libc::SCHED_FIFO as i64, "policy");
    assert_eq!(stat_field(camera, 40), 70, "rt_priority");
    assert_eq!(cpus_allowed(camera), (1 % cores).to_string());
    let pose = wait_for_pid(&domain, "pose");
    assert_eq!(stat_field(pose, 41), libc::SCHED_OTHER as i64);
    // Pose keeps the niceness it inherits (the test's own, 0 unless run under `nice`).
    // SAFETY: getpriority reads this process's niceness.
    let own = unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) };
    assert_eq!(stat_field(pose, 19), own as i64, "pose's niceness");
    let learner = wait_for_pid(&domain, "learner");
    assert_eq!(stat_field(learner, 19), 10, "the learner's niceness");
    assert!(
        log_text().contains("no CUDA device"),
        "infer did not say it fell back to the CPU:\n{}",
        log_text()
    );

    kill(child.id() as i32, libc::SIGTERM);
    let status = child.wait().unwrap();
    assert!(status.success(), "{}", log_text());
    while receive(&mut messages) {}
    assert!(
        messages.iter().any(|m| m.starts_with("STOPPING=1")),
        "{messages:?}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(state.join("last-run.json")).unwrap())
            .unwrap();
    for stage in ["camera", "pencil", "infer", "pose", "mapper", "learner"] {
        assert!(summary["stages"][stage].is_object(), "{stage}: {summary}");
    }
    assert!(summary["stages"]["infer"]["frames_out"].as_u64().unwrap() > 0);
    assert!(leftovers(&domain).is_empty(), "{:?}", leftovers(&domain));
}

#[test]
fn a_stage_on_a_cpu_that_does_not_exist_stops_the_run_at_once() {
    let tmp = tempfile::tempdir().unwrap();
    let flight = synth_flight(&tmp.path().join("synth"), 90);
    let text = std::fs::read_to_string(workspace().join("config/pipeline.toml")).unwrap();
    let pipeline = tmp.path().join("pipeline.toml");
    std::fs::write(
        &pipeline,
        text.replace("name = \"pencil\"", "name = \"pencil\"\ncpus = [1023]"),
    )
    .unwrap();
    let domain = format!("deploycpu{}", std::process::id());
    let started = Instant::now();
    let out = run(&[
        "run",
        "--domain",
        &domain,
        "--pipeline",
        path_str(&pipeline),
        "--recording",
        path_str(&flight),
        "--weights",
        path_str(&workspace().join("models/pencilnet-synth-night.safetensors")),
    ]);
    assert!(!out.status.success());
    let e = stderr(&out);
    assert!(e.contains("stage pencil on cpus [1023]"), "{e}");
    assert!(started.elapsed() < Duration::from_secs(20));
    // The stages already started were stopped, and nothing of the domain is left.
    for stage in ["mapper", "pose", "infer"] {
        assert!(stage_pids(&domain, stage).is_empty(), "{stage} survived");
    }
    assert!(leftovers(&domain).is_empty(), "{:?}", leftovers(&domain));
}

/// The board's live pipeline as install.sh puts it: a gatelight without the `gstreamer`
/// feature refuses it before anything starts, and says what to build.
#[cfg(not(feature = "gstreamer"))]
#[test]
fn the_boards_live_pipeline_needs_the_gstreamer_feature() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    install(&root, &[]);
    let pipeline = root.join("etc/gatelight/pipeline.toml");
    let out = run(&["run", "--pipeline", path_str(&pipeline), "--check"]);
    assert!(!out.status.success());
    let e = stderr(&out);
    assert!(
        e.contains("`--source csi` needs") && e.contains("gstreamer"),
        "{e}"
    );
}

/// What needs the `gstreamer` feature (CI runs these alone with it: `gstreamer::`).
#[cfg(feature = "gstreamer")]
mod gstreamer {
    use super::*;

    /// The board's live pipeline as install.sh puts it, run here for 4 s as the unit runs it
    /// (real-time priorities, pinned cores, the learner on the installed calibration with its
    /// memory from the recording) with what only the board has swapped for what stands in for
    /// it: the CSI camera for GStreamer's test source at the same size, rate and format, the
    /// UART for a UDP port no flight controller sends to. Every stage runs and stays up; the
    /// frames are detected, counted as having no pose, and not mapped.
    #[test]
    fn the_boards_live_pipeline_runs_on_stand_in_sensors() {
        let _slot = Slot::take();
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().join("root");
        install(&root, &[]);
        let flight = synth_flight(&tmp.path().join("synth"), 30);
        let pipeline = root.join("etc/gatelight/pipeline.toml");
        let shipped = std::fs::read_to_string(&pipeline).unwrap();
        let out = run(&["run", "--pipeline", path_str(&pipeline), "--check"]);
        assert!(
            !out.status.success(),
            "the board's calibration path is its own"
        );
        let staged_text = staged(&shipped, &root);
        std::fs::write(&pipeline, &staged_text).unwrap();
        let out = ok(&["run", "--pipeline", path_str(&pipeline), "--check"]);
        assert!(out.contains("pipeline ok: 7 stages"), "{out}");
        let mut text = staged_text.clone();
        for (board, stand_in) in [
            (
                r#""--source", "csi", "--sensor-id", "0""#,
                r#""--source", "test""#,
            ),
            ("serial:/dev/ttyTHS0:921600", "udpin:127.0.0.1:0"),
        ] {
            assert!(
                text.contains(board),
                "the board's pipeline changed: {board}"
            );
            text = text.replace(board, stand_in);
        }
        if !realtime_allowed() {
            text = text.replace("realtime_priority", "# realtime_priority");
        }
        std::fs::write(&pipeline, on_these_cores(&text)).unwrap();
        let d = domain("jetsonlive");
        let (s, log) = run_stack(
            &d,
            &pipeline,
            tmp.path(),
            &[
                "--recording".as_ref(),
                flight.as_os_str(),
                "--state-dir".as_ref(),
                tmp.path().join("state").as_os_str(),
                "--duration".as_ref(),
                "4".as_ref(),
            ],
        );
        for stage in [
            "camera", "pencil", "infer", "pose", "mapper", "learner", "odometry",
        ] {
            assert_eq!(s["stages"][stage]["restarts"], 0, "{stage}: {s}\n{log}");
        }
        // 1440x1080 GRAY8 at 60 Hz for 4 s, less the start.
        let frames = s["stages"]["camera"]["frames_out"].as_u64().unwrap();
        assert!(frames >= 120, "{}", s["stages"]["camera"]);
        assert!(s["stages"]["infer"]["frames_out"].as_u64().unwrap() > 0);
        let pose = &s["stages"]["pose"];
        assert!(pose["no_pose"].as_u64().unwrap() > 0, "{pose}");
        assert_eq!(pose["frames_out"], 0, "{pose}");
        assert!(s["map"].as_array().unwrap().is_empty(), "{}", s["map"]);
        assert!(log.contains("learner:"), "{log}");
        println!(
            "{frames} frames captured, {} detected, {} without a pose; learner: {}",
            s["stages"]["infer"]["frames_out"], pose["no_pose"], s["stages"]["learner"]
        );
    }
}
