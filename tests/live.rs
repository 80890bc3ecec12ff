//! The stack on live sensors, against the real software that stands in for them: the
//! drone's pose from a flight controller over MAVLink on UDP loopback (the stand-in of
//! `gatelight_sensors::autopilot`, which behaves as PX4 does: its own boot clock,
//! TIMESYNC answers, ODOMETRY in NED and FRD, here with one garbage datagram after a
//! second), while the file camera or GStreamer replays the frames in step.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::*;
use gatelight_ipc::messages::now_ns;
use gatelight_sensors::autopilot::{Autopilot, AutopilotLog, Disorder, Flight};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

/// 150 frames, 30 Hz, one continuous flight at full light.
fn recording() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| shared_flight(150))
}

/// The recording's drone poses (poses.csv), as its file camera would give them.
fn recorded_poses(rec: &Path) -> Vec<(u64, Isometry3<f64>)> {
    let text = std::fs::read_to_string(rec.join("poses.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            let q = UnitQuaternion::from_quaternion(Quaternion::new(v[4], v[5], v[6], v[7]));
            (
                v[0] as u64,
                Isometry3::from_parts(Translation3::new(v[1], v[2], v[3]), q),
            )
        })
        .collect()
}

/// The shipped pipeline with the camera's arguments replaced by `camera` (a TOML array's
/// items) and the odometry stage on the MAVLink `connection` before it.
fn live_pipeline(dir: &Path, connection: &str, camera: &str) -> PathBuf {
    pipeline(dir, |t| {
        let shipped = r#"args = ["--recording", "{recording}", "--rate", "realtime"]"#;
        assert!(t.contains(shipped), "the shipped camera stage changed");
        t.replace(shipped, &format!("args = [{camera}]")).replace(
            "[[stage]]\nname = \"camera\"",
            &format!(
                "[[stage]]\nname = \"odometry\"\nargs = [\"--mavlink\", \"{connection}\", \"--silence-ms\", \"300\"]\nrestart = \"on-failure\"\n\n[[stage]]\nname = \"camera\""
            ),
        )
    })
}

/// The file camera with its poses off, its replay starting at `start_ns`.
fn file_camera(start_ns: u64) -> String {
    format!(
        r#""--recording", "{{recording}}", "--rate", "realtime", "--poses", "none", "--start-at-ns", "{start_ns}""#
    )
}

/// The pose stage's frames in, out and without a pose; asserts that every frame that
/// came in is one or the other.
fn pose_frames(s: &serde_json::Value) -> (u64, u64, u64) {
    let pose = &s["stages"]["pose"];
    let (pin, pout, nopose) = (
        pose["frames_in"].as_u64().unwrap(),
        pose["frames_out"].as_u64().unwrap(),
        pose["no_pose"].as_u64().unwrap(),
    );
    assert_eq!(pin, pout + nopose, "{pose}");
    (pin, pout, nopose)
}

/// How the flight controller is reached.
#[derive(Clone, Copy, PartialEq)]
enum Link {
    /// UDP loopback, with one garbage datagram after a second.
    Udp,
    /// A serial line: a pseudo-terminal that socat bridges to the autopilot's UDP port,
    /// standing for the board's UART.
    Serial,
}

/// Whether socat is here to bridge a pseudo-terminal.
fn socat_found() -> bool {
    tool_found("socat", "-V", "socat", "the serial line")
}

/// A socat bridging a pseudo-terminal at `tty` to UDP `port` on loopback, once the
/// terminal is there.
fn serial_bridge(tty: &Path, port: u16) -> std::process::Child {
    let child = std::process::Command::new("socat")
        .arg(format!("pty,rawer,link={}", tty.display()))
        .arg(format!("udp:127.0.0.1:{port}"))
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while !tty.exists() {
        assert!(
            std::time::Instant::now() < deadline,
            "socat made no terminal"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child
}

/// Runs the stack with the autopilot over UDP; returns the summary.
fn fly(
    test: &str,
    quiet: fn(f64) -> bool,
    camera: fn(u64) -> String,
) -> (serde_json::Value, AutopilotLog, u64, String) {
    fly_over(Link::Udp, test, quiet, Disorder::default(), camera)
}

fn fly_over(
    link: Link,
    test: &str,
    quiet: fn(f64) -> bool,
    disorder: Disorder,
    camera: fn(u64) -> String,
) -> (serde_json::Value, AutopilotLog, u64, String) {
    let _slot = Slot::take();
    // Rendered (once) before the clock starts: the replay is due 6 s from now.
    let poses = recorded_poses(recording());
    let tmp = tempfile::tempdir().unwrap();
    let d = domain(test);
    let boot_ns = now_ns() - 2_000_000_000;
    let autopilot = Autopilot::bind(boot_ns).unwrap();
    // Late enough for every stage to be up on a loaded 2-core machine.
    let start_ns = now_ns() + 6_000_000_000;
    let flight = Flight {
        quiet,
        garbage_after_s: (link == Link::Udp).then_some(1.0),
        disorder,
        ..Flight::px4(poses, start_ns)
    };
    let flying = autopilot.fly(flight, now_ns).unwrap();
    let port = autopilot.port().unwrap();
    let tty = tmp.path().join("ttyFC");
    let (connection, mut bridge) = match link {
        Link::Udp => (format!("udpout:127.0.0.1:{port}"), None),
        Link::Serial => (
            format!("serial:{}:921600", tty.display()),
            Some(serial_bridge(&tty, port)),
        ),
    };
    let p = live_pipeline(tmp.path(), &connection, &camera(start_ns));
    let (s, text) = run_stack(
        &d,
        &p,
        tmp.path(),
        &["--recording".as_ref(), recording().as_os_str()],
    );
    autopilot.stop();
    flying.join().unwrap();
    if let Some(b) = bridge.as_mut() {
        let _ = b.kill();
        let _ = b.wait();
    }
    let log = autopilot.log();
    (s, log, boot_ns, text)
}

#[test]
fn poses_from_a_flight_controller_map_the_gates_as_the_recording_does() {
    let (s, log, boot_ns, text) = fly("mavlink", |_| false, file_camera);
    let odo = &s["stages"]["odometry"];
    let pose = &s["stages"]["pose"];
    // The stream rates were asked for: ODOMETRY and the pair, at 100 Hz.
    for id in [331, 32, 31] {
        assert!(
            log.interval_requests.contains(&(id, 10_000.0)),
            "no interval request for {id}: {:?}",
            log.interval_requests
        );
    }
    assert!(log.timesync_answers > 3, "{}", log.timesync_answers);
    // The autopilot's clock is the local one less its boot time: TIMESYNC finds it.
    let offset = odo["clock_offset_ns"].as_i64().unwrap();
    let error_ns = (offset + boot_ns as i64).abs();
    assert!(
        error_ns < 2_000_000,
        "clock offset off by {error_ns} ns: {odo}"
    );
    // The 5 s flight's poses at 100 Hz were published (the autopilot streams on after
    // the stack ends); the one garbage datagram was skipped and counted.
    let published = odo["frames_out"].as_u64().unwrap();
    assert!(
        (500..=log.odometry_sent).contains(&published),
        "{odo} of {}",
        log.odometry_sent
    );
    assert_eq!(odo["bad"], 1, "{odo}");
    assert_eq!(odo["stalls"], 0, "{odo}");
    // Every frame accounted for: mapped, or counted as having no pose.
    assert!(
        s["stages"]["camera"]["frames_out"].as_u64().unwrap() >= 140,
        "{}",
        s["stages"]["camera"]
    );
    let (pin, pout, nopose) = pose_frames(&s);
    assert!(nopose <= 2, "{pose}");
    // As close as the file camera's run (<= 0.3 m with the shipped weights).
    let mean = s["map_error_m"]["mean"].as_f64().unwrap();
    println!(
        "map error {mean:.3} m; pose: {pin} in, {pout} out, {nopose} without a pose; clock offset error {error_ns} ns, jitter {} ns; end to end p50 {} µs, p99 {} µs; pose stage p50 {} µs, p99 {} µs",
        odo["clock_jitter_ns"],
        s["end_to_end_us"]["p50"],
        s["end_to_end_us"]["p99"],
        pose["latency_us"]["p50"],
        pose["latency_us"]["p99"]
    );
    assert!(mean <= 0.3, "map error {mean} m: {}\n{text}", s["map"]);
    assert!(
        text.contains("odometry:"),
        "the table lacks the odometry line:\n{text}"
    );
}

/// The board's UART, as a pseudo-terminal: the crate's serial transport (`serial:PATH:BAUD`)
/// carries the same stream, TIMESYNC included.
#[test]
fn poses_over_a_serial_line_map_the_gates() {
    if !socat_found() {
        return;
    }
    let (s, log, boot_ns, text) = fly_over(
        Link::Serial,
        "serial",
        |_| false,
        Disorder::default(),
        file_camera,
    );
    let odo = &s["stages"]["odometry"];
    assert!(log.timesync_answers > 3, "{}\n{text}", log.timesync_answers);
    assert!(
        log.interval_requests.contains(&(331, 10_000.0)),
        "{:?}",
        log.interval_requests
    );
    let offset = odo["clock_offset_ns"].as_i64().unwrap();
    let error_ns = (offset + boot_ns as i64).abs();
    assert!(
        error_ns < 2_000_000,
        "clock offset off by {error_ns} ns: {odo}"
    );
    assert!(odo["frames_out"].as_u64().unwrap() >= 500, "{odo}");
    assert_eq!(odo["bad"], 0, "{odo}");
    let (pin, pout, nopose) = pose_frames(&s);
    assert!(nopose <= 2, "{}", s["stages"]["pose"]);
    let mean = s["map_error_m"]["mean"].as_f64().unwrap();
    println!(
        "serial: map error {mean:.3} m; pose {pin} in, {pout} out, {nopose} without a pose; clock offset error {error_ns} ns; end to end p50 {} µs",
        s["end_to_end_us"]["p50"]
    );
    assert!(mean <= 0.3, "map error {mean} m: {}\n{text}", s["map"]);
}

#[test]
fn a_silent_flight_controller_is_counted_and_its_frames_are_not_mapped() {
    // Poses for the first 2 s of the 5 s flight, then silence.
    let (s, _, _, text) = fly("silent", |t_s| t_s > 2.0, file_camera);
    let odo = &s["stages"]["odometry"];
    let pose = &s["stages"]["pose"];
    assert!(odo["stalls"].as_u64().unwrap() >= 1, "{odo}");
    let (pin, pout, nopose) = (
        pose["frames_in"].as_u64().unwrap(),
        pose["frames_out"].as_u64().unwrap(),
        pose["no_pose"].as_u64().unwrap(),
    );
    // About 3 s of 30 Hz frames had no pose; none of them was mapped.
    assert!((75..=95).contains(&nopose), "{pose}");
    assert_eq!(pin, pout + nopose, "{pose}");
    assert!(pout <= 65, "{pose}");
    assert!(text.contains("had no drone pose"), "{text}");
}

/// A link that repeats every pose, swaps every seventh with the next and floods 2,000
/// copies at once every second: odometry passes each pose on once and in order, counts
/// every copy and late pose as dropped, and the chain and the map are as on a clean link.
#[test]
fn a_flooding_repeating_reordering_link_is_counted_and_maps_as_a_clean_one() {
    let disorder = Disorder {
        copies: 2,
        swap_every: 7,
        burst: 2000,
    };
    let (s, log, _, text) = fly_over(Link::Udp, "disorder", |_| false, disorder, file_camera);
    let odo = &s["stages"]["odometry"];
    let (published, dropped) = (
        odo["frames_out"].as_u64().unwrap(),
        odo["dropped"].as_u64().unwrap(),
    );
    // No pose passed on twice; the 5 s flight's at 100 Hz all passed (the late ones of a
    // swapped pair left out).
    assert!(published <= log.poses_sent, "{odo} of {log:?}");
    assert!(published >= 500 * 6 / 7, "{odo} of {log:?}");
    // Each copy and each late pose received is counted (loopback can lose datagrams of a
    // burst when the socket's buffer fills).
    assert!(
        published + dropped <= log.odometry_sent && dropped >= published,
        "{odo} of {log:?}"
    );
    assert_eq!(odo["stalls"], 0, "{odo}");
    assert_eq!(odo["restarts"], 0, "{odo}");
    for stage in ["camera", "pencil", "infer", "pose", "mapper"] {
        let st = &s["stages"][stage];
        assert!(st["frames_out"].as_u64().unwrap() >= 140, "{stage}: {st}");
    }
    let (_, _, nopose) = pose_frames(&s);
    assert!(nopose <= 2, "{}", s["stages"]["pose"]);
    let mean = s["map_error_m"]["mean"].as_f64().unwrap();
    println!(
        "odometry: {published} poses passed on, {dropped} dropped of {} datagrams ({} poses)",
        log.odometry_sent, log.poses_sent
    );
    assert!(mean <= 0.3, "map error {mean} m: {}\n{text}", s["map"]);
}

/// What needs the `gstreamer` feature (CI runs these alone with it: `gstreamer::`).
#[cfg(feature = "gstreamer")]
mod gstreamer {
    use super::*;

    /// The recording's frames through GStreamer (the `files` preset, GRAY8, paced at 30 Hz
    /// from `start_ns`) with the poses from the flight controller.
    fn gstreamer_files_camera(start_ns: u64) -> String {
        let location = recording().join("frames/%06d.png");
        format!(
            r#""--source", "files", "--location", "{}", "--width", "320", "--height", "240", "--fps", "30", "--format", "gray8", "--start-at-ns", "{start_ns}""#,
            location.display()
        )
    }

    #[test]
    fn frames_through_gstreamer_and_poses_over_mavlink_map_the_gates() {
        let (s, _, _, text) = fly("gstfiles", |_| false, gstreamer_files_camera);
        let camera = &s["stages"]["camera"];
        let pose = &s["stages"]["pose"];
        assert!(camera["frames_out"].as_u64().unwrap() >= 140, "{camera}");
        assert_eq!(camera["bad"], 0, "{camera}");
        let (pin, pout, nopose) = pose_frames(&s);
        assert!(nopose <= 2, "{pose}");
        // A live camera publishes no truth: the map is held against the recording's gates.
        let truth: Vec<[f64; 3]> = std::fs::read_to_string(recording().join("gates.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| {
                let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
                [v[1], v[2], v[3]]
            })
            .collect();
        let map = s["map"].as_array().unwrap();
        assert!(!map.is_empty(), "nothing mapped: {s}\n{text}");
        let errors: Vec<f64> = map
            .iter()
            .map(|g| {
                let p = [&g["x"], &g["y"], &g["z"]].map(|v| v.as_f64().unwrap());
                truth
                    .iter()
                    .map(|t| {
                        ((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2) + (p[2] - t[2]).powi(2))
                            .sqrt()
                    })
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        println!(
            "gstreamer files: map error {mean:.3} m; pose {pin} in, {pout} out, {nopose} without a pose"
        );
        assert!(mean <= 0.3, "map error {mean} m: {}\n{text}", s["map"]);
    }

    /// The shipped pipeline with a live camera (`camera`: the args' items) and the pose
    /// stage on the lab calibration, run for `seconds`.
    fn run_live_camera(test: &str, camera: &str, seconds: f64) -> (serde_json::Value, String) {
        let _slot = Slot::take();
        let tmp = tempfile::tempdir().unwrap();
        let d = domain(test);
        let cal = workspace().join("config/cameras/lab-1440x1080.toml");
        let p = pipeline(tmp.path(), |t| {
            t.replace(
                r#"args = ["--recording", "{recording}", "--rate", "realtime"]"#,
                &format!("args = [{camera}]"),
            )
            .replace(
                r#"args = ["--recording", "{recording}"]"#,
                &format!(r#"args = ["--calibration", "{}"]"#, cal.display()),
            )
            .replace(
                "name = \"camera\"\n",
                "name = \"camera\"\nmax_restarts = 10\n",
            )
        });
        let seconds = seconds.to_string();
        run_stack(
            &d,
            &p,
            tmp.path(),
            &["--duration".as_ref(), seconds.as_ref()],
        )
    }

    #[test]
    fn a_test_source_gives_its_rate_in_every_format_and_pencil_takes_each() {
        for (format, width, height) in [("gray8", 1280, 960), ("nv12", 640, 480), ("rgb", 640, 480)]
        {
            let camera = format!(
                r#""--source", "test", "--pattern", "ball", "--width", "{width}", "--height", "{height}", "--fps", "60", "--format", "{format}""#
            );
            let (s, text) = run_live_camera(&format!("test-{format}"), &camera, 3.0);
            let cam = &s["stages"]["camera"];
            let pencil = &s["stages"]["pencil"];
            let frames = cam["frames_out"].as_u64().unwrap();
            // 3 s at 60 Hz, less the pipeline's start.
            assert!((120..=190).contains(&frames), "{format}: {cam}\n{text}");
            assert_eq!(cam["restarts"], 0, "{format}: {cam}");
            assert_eq!(
                pencil["bad"], 0,
                "{format}: pencil refused frames: {pencil}"
            );
            assert!(
                pencil["frames_out"].as_u64().unwrap() >= frames * 8 / 10,
                "{format}: {pencil} of {frames}"
            );
            // No flight controller: every detected frame is counted as having no pose.
            let pose = &s["stages"]["pose"];
            assert_eq!(pose["frames_out"], 0, "{format}: {pose}");
        }
    }

    #[test]
    fn a_camera_that_errors_is_restarted_with_gstreamers_message() {
        // identity's error-after stands for a camera unplugged after 30 frames (1 s).
        let camera = r#""--source", "gst", "--launch", "videotestsrc is-live=true ! video/x-raw,format=GRAY8,width=320,height=240,framerate=30/1 ! identity error-after=30 ! appsink name=sink max-buffers=1 drop=true sync=false", "--width", "320", "--height", "240""#;
        let (s, text) = run_live_camera("unplugged", camera, 5.0);
        let cam = &s["stages"]["camera"];
        assert!(cam["restarts"].as_u64().unwrap() >= 1, "{cam}\n{text}");
        // Frames flowed again after the restart.
        assert!(cam["frames_out"].as_u64().unwrap() > 30, "{cam}");
        assert!(text.contains("GStreamer error"), "{text}");
        assert!(
            s["given_up"].as_array().unwrap().is_empty(),
            "{}",
            s["given_up"]
        );
    }

    #[test]
    fn a_stalled_camera_is_counted() {
        // A source that hangs 0.7 s on every frame: each gap is a stall of a 300 ms deadline.
        let camera = r#""--source", "gst", "--launch", "videotestsrc is-live=true ! video/x-raw,format=GRAY8,width=320,height=240,framerate=30/1 ! identity sleep-time=700000 ! appsink name=sink max-buffers=1 drop=true sync=false", "--width", "320", "--height", "240", "--stall-ms", "300""#;
        let (s, text) = run_live_camera("stalled", camera, 3.0);
        let cam = &s["stages"]["camera"];
        let frames = cam["frames_out"].as_u64().unwrap();
        assert!((2..=6).contains(&frames), "{cam}\n{text}");
        assert!(cam["stalls"].as_u64().unwrap() >= 2, "{cam}\n{text}");
        assert_eq!(cam["restarts"], 0, "{cam}");
    }

    /// config/pipeline-live.toml as shipped passes `gatelight run --check`; with the camera
    /// at another aspect ratio than its calibration it stops, naming the calibration file.
    #[test]
    fn the_live_pipeline_is_checked_before_anything_starts() {
        let tmp = tempfile::tempdir().unwrap();
        let shipped = std::fs::read_to_string(workspace().join("config/pipeline-live.toml"))
            .unwrap()
            .replace(
                "config/cameras/",
                &format!("{}/", workspace().join("config/cameras").display()),
            );
        let good = tmp.path().join("live.toml");
        std::fs::write(&good, &shipped).unwrap();
        let out = ok(&["run", "--pipeline", path_str(&good), "--check"]);
        assert!(out.contains("pipeline ok: 6 stages"), "{out}");
        let bad = tmp.path().join("bad.toml");
        std::fs::write(&bad, shipped.replace("\"1080\"", "\"800\"")).unwrap();
        let o = run(&["run", "--pipeline", path_str(&bad), "--check"]);
        let err = stderr(&o);
        assert!(!o.status.success());
        assert!(
            err.contains("bad.toml")
                && err.contains("lab-1440x1080.toml")
                && err.contains("1440x800"),
            "{err}"
        );
    }

    #[test]
    fn bench_camera_times_the_hot_path_against_a_memcpy() {
        let text = ok(&["bench", "camera", "--frames", "20", "--json"]);
        let cases: serde_json::Value = serde_json::from_str(&text).unwrap();
        let cases = cases.as_array().unwrap();
        assert_eq!(cases.len(), 2, "{text}");
        assert_eq!(cases[0]["bytes"], 1280 * 800);
        assert_eq!(cases[1]["bytes"], 1440 * 1080 * 3);
        for c in cases {
            for k in ["publish", "memcpy", "delivery"] {
                assert!(c[k]["p50_us"].as_f64().unwrap() > 0.0, "{k}: {c}");
            }
            assert!(c["p50_ratio"].as_f64().unwrap() > 0.0, "{c}");
        }
    }

    #[test]
    fn bench_live_runs_both_pipelines_on_one_flight() {
        let _slot = Slot::take();
        let tmp = tempfile::tempdir().unwrap();
        let text = ok(&[
            "bench",
            "live",
            "--frames",
            "120",
            "--runs",
            "1",
            "--json",
            "--cache",
            path_str(tmp.path()),
        ]);
        let r: serde_json::Value = serde_json::from_str(&text).unwrap();
        let runs = r["runs"].as_array().unwrap();
        assert_eq!(runs.len(), 2, "{text}");
        assert_eq!(runs[0]["pipeline"], "file camera");
        assert_eq!(runs[1]["pipeline"], "live");
        for run in runs {
            let captured = run["frames_captured"].as_u64().unwrap();
            assert!(captured >= 110, "{run}");
            // Every frame the live pose stage saw was mapped but those at the flight's edges.
            assert!(
                run["frames_mapped"].as_u64().unwrap() >= captured * 8 / 10,
                "{run}"
            );
            assert!(run["end_to_end_us"]["p50"].as_f64().unwrap() > 0.0, "{run}");
            assert!(run["map_error_mean_m"].as_f64().is_some(), "{run}");
        }
        assert!(r["p50_ratio"].as_f64().unwrap() > 0.0, "{text}");
    }
}
