//! The stack on live sensors, against the real software that stands in for them: the
//! drone's pose from a flight controller over MAVLink on UDP loopback (a sender in the
//! test that behaves as PX4 does: its own boot clock, TIMESYNC answers, ODOMETRY in NED
//! and FRD), while the file camera replays the frames in step.

mod common;

use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use common::*;
use gatelight_ipc::messages::now_ns;
use gatelight_sensors::conventions::WorldAlignment;
use gatelight_sensors::mavlink::dialects::common::{
    MavCmd, MavFrame, MavMessage, ODOMETRY_DATA, TIMESYNC_DATA,
};
use gatelight_sensors::mavlink::{MavHeader, MavlinkReader};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

/// 150 frames, 30 Hz, one continuous flight at full light.
fn recording() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("gatelight-live-{}", std::process::id()));
        synth_flight(&dir, 150)
    })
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

/// The recorded trajectory at `t_ns` of recording time, held at its ends.
fn trajectory_at(poses: &[(u64, Isometry3<f64>)], t_ns: u64) -> Isometry3<f64> {
    let i = poses.partition_point(|(t, _)| *t <= t_ns);
    if i == 0 {
        return poses[0].1;
    }
    if i == poses.len() {
        return poses[i - 1].1;
    }
    let ((ta, a), (tb, b)) = (poses[i - 1], poses[i]);
    let s = (t_ns - ta) as f64 / (tb - ta) as f64;
    Isometry3::from_parts(
        Translation3::from(a.translation.vector.lerp(&b.translation.vector, s)),
        a.rotation.slerp(&b.rotation, s),
    )
}

/// What the simulated autopilot saw and did.
#[derive(Default)]
struct AutopilotLog {
    interval_requests: Vec<(u32, f32)>,
    timesync_answers: u64,
    odometry_sent: u64,
}

/// A flight controller on UDP loopback: its clock is the local one less `boot_ns` (time
/// since its boot), it answers TIMESYNC, records the stream rates asked of it, and
/// streams ODOMETRY (NED world, FRD body) at 100 Hz from the moment it hears the companion
/// until it is stopped: the recorded flight with its first frame at local `start_ns`,
/// held before and after, each pose stamped 2 ms before it is sent (its estimator's
/// delay). While `quiet(t_s)` holds it sends no pose; once, after a second of flight, it
/// sends a datagram of garbage.
struct Autopilot {
    socket: UdpSocket,
    boot_ns: u64,
    log: Arc<Mutex<AutopilotLog>>,
    stop: Arc<AtomicBool>,
}

impl Autopilot {
    fn bind(boot_ns: u64) -> Self {
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(2)))
            .unwrap();
        Self {
            socket,
            boot_ns,
            log: Arc::default(),
            stop: Arc::default(),
        }
    }

    fn port(&self) -> u16 {
        self.socket.local_addr().unwrap().port()
    }

    fn fly(
        &self,
        poses: Vec<(u64, Isometry3<f64>)>,
        start_ns: u64,
        quiet: fn(f64) -> bool,
    ) -> std::thread::JoinHandle<()> {
        let socket = self.socket.try_clone().unwrap();
        let (boot, log, stop) = (self.boot_ns, self.log.clone(), self.stop.clone());
        std::thread::spawn(move || {
            let header = MavHeader {
                system_id: 1,
                component_id: 1,
                sequence: 0,
            };
            let send = |to: SocketAddr, m: &MavMessage| {
                let mut b = Vec::new();
                gatelight_sensors::mavlink::write_v2_msg(&mut b, header, m).unwrap();
                socket.send_to(&b, to).unwrap();
            };
            let first = poses[0].0;
            let (mut companion, mut garbage_sent) = (None::<SocketAddr>, false);
            let mut next_pose = 0;
            let mut buf = [0u8; 2048];
            while !stop.load(Ordering::Relaxed) {
                if let Ok((n, from)) = socket.recv_from(&mut buf) {
                    if companion.is_none() {
                        next_pose = now_ns();
                    }
                    companion = Some(from);
                    let mut r = MavlinkReader::new(&buf[..n]);
                    while let Ok((_, m)) = r.read_any_message::<MavMessage>() {
                        match m {
                            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                                let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
                                    tc1: (now_ns() - boot) as i64,
                                    ts1: t.ts1,
                                });
                                send(from, &reply);
                                log.lock().unwrap().timesync_answers += 1;
                            }
                            MavMessage::COMMAND_LONG(c)
                                if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL =>
                            {
                                log.lock()
                                    .unwrap()
                                    .interval_requests
                                    .push((c.param1 as u32, c.param2));
                            }
                            _ => {}
                        }
                    }
                }
                let (Some(to), now) = (companion, now_ns()) else {
                    continue;
                };
                if now >= next_pose {
                    let held = now - 2_000_000;
                    let t_s = (held as f64 - start_ns as f64) / 1e9;
                    if !quiet(t_s) {
                        let pose = trajectory_at(&poses, (first + held).saturating_sub(start_ns));
                        let (p, q) = WorldAlignment::default().ned_from_pose(&pose);
                        let mut cov = [0.0f32; 21];
                        cov[0] = f32::NAN;
                        let odo = MavMessage::ODOMETRY(ODOMETRY_DATA {
                            time_usec: (held - boot) / 1000,
                            frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
                            child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
                            x: p.x as f32,
                            y: p.y as f32,
                            z: p.z as f32,
                            q: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
                            pose_covariance: cov,
                            velocity_covariance: cov,
                            ..ODOMETRY_DATA::default()
                        });
                        send(to, &odo);
                        log.lock().unwrap().odometry_sent += 1;
                    }
                    next_pose += 10_000_000;
                    if !garbage_sent && t_s > 1.0 {
                        socket.send_to(b"\xfd\x09not mavlink", to).unwrap();
                        garbage_sent = true;
                    }
                }
            }
        })
    }
}

/// The shipped pipeline with the camera's arguments replaced by `camera` (a TOML array's
/// items) and the odometry stage on `udpout:127.0.0.1:PORT` before it.
fn live_pipeline(dir: &Path, port: u16, camera: &str) -> PathBuf {
    pipeline(dir, |t| {
        let shipped = r#"args = ["--recording", "{recording}", "--rate", "realtime"]"#;
        assert!(t.contains(shipped), "the shipped camera stage changed");
        t.replace(shipped, &format!("args = [{camera}]")).replace(
            "[[stage]]\nname = \"camera\"",
            &format!(
                "[[stage]]\nname = \"odometry\"\nargs = [\"--mavlink\", \"udpout:127.0.0.1:{port}\", \"--silence-ms\", \"300\"]\nrestart = \"on-failure\"\n\n[[stage]]\nname = \"camera\""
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

/// Runs the stack with the autopilot; returns the summary.
fn fly(
    test: &str,
    quiet: fn(f64) -> bool,
    camera: fn(u64) -> String,
) -> (serde_json::Value, AutopilotLog, u64, String) {
    let _slot = Slot::take();
    let tmp = tempfile::tempdir().unwrap();
    let d = domain(test);
    let boot_ns = now_ns() - 2_000_000_000;
    let autopilot = Autopilot::bind(boot_ns);
    // Late enough for every stage to be up on a loaded 2-core machine.
    let start_ns = now_ns() + 6_000_000_000;
    let flight = autopilot.fly(recorded_poses(recording()), start_ns, quiet);
    let p = live_pipeline(tmp.path(), autopilot.port(), &camera(start_ns));
    let (s, text) = run_stack(
        &d,
        &p,
        tmp.path(),
        &["--recording".as_ref(), recording().as_os_str()],
    );
    autopilot.stop.store(true, Ordering::Relaxed);
    flight.join().unwrap();
    let log = std::mem::take(&mut *autopilot.log.lock().unwrap());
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

/// The recording's frames through GStreamer (the `files` preset, GRAY8, paced at 30 Hz
/// from `start_ns`) with the poses from the flight controller.
#[cfg(feature = "gstreamer")]
fn gstreamer_files_camera(start_ns: u64) -> String {
    let location = recording().join("frames/%06d.png");
    format!(
        r#""--source", "files", "--location", "{}", "--width", "320", "--height", "240", "--fps", "30", "--format", "gray8", "--start-at-ns", "{start_ns}""#,
        location.display()
    )
}

#[cfg(feature = "gstreamer")]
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
                    ((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2) + (p[2] - t[2]).powi(2)).sqrt()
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
#[cfg(feature = "gstreamer")]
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

#[cfg(feature = "gstreamer")]
#[test]
fn a_test_source_gives_its_rate_in_every_format_and_pencil_takes_each() {
    for (format, width, height) in [("gray8", 1280, 960), ("nv12", 640, 480), ("rgb", 640, 480)] {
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

#[cfg(feature = "gstreamer")]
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

#[cfg(feature = "gstreamer")]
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
#[cfg(feature = "gstreamer")]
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
        err.contains("bad.toml") && err.contains("lab-1440x1080.toml") && err.contains("1440x800"),
        "{err}"
    );
}

#[cfg(feature = "gstreamer")]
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
