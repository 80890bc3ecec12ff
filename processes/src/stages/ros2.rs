//! The ROS 2 bridge stage (`gatelight stage ros2`, the `ros2` feature): the stack's map,
//! detections, pencil image and stage health published into a ROS 2 graph over Zenoh in
//! rmw_zenoh's wire format, and a ROS 2 pose topic (nav_msgs/Odometry or
//! geometry_msgs/PoseStamped) taken in as the drone's pose, beside the MAVLink one
//! (docs/ROS2.md). It only reads the stack's streams, so a slow or absent ROS 2 peer
//! costs the chain nothing.
//!
//! What is here is built without Zenoh (arguments, checks, the ROS messages made of
//! the stack's); the session and its loops are in `bridge`.

#[cfg(feature = "ros2")]
mod bridge;

use clap::{Args, ValueEnum};
use gatelight_ipc::messages::{Detections, FrameHeader, GateMap, StageStats};
use gatelight_sensors::rmw_zenoh::{self, Distro};
use gatelight_sensors::ros_msgs::{
    BoundingBox2D, Detection2D, Detection2DArray, DiagnosticArray, DiagnosticStatus, Header, Image,
    KeyValue, ObjectHypothesis, ObjectHypothesisWithPose, Point, Point2D, Pose, Pose2D, PoseArray,
    PoseWithCovariance, RosQuaternion, Time,
};
use gatelight_vision::camera::KannalaBrandt;
use nalgebra::Point2;

use super::{CameraModelArgs, StageCommon};

/// The node the bridge publishes a ROS 2 pose topic's poses from (its own thread).
pub const POSE_NODE: &str = "ros2-pose";

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DistroArg {
    /// No type hash in the keys (`TypeHashNotSupported`).
    Humble,
    /// The types' RIHS01 hashes in the keys: Jazzy, Kilted, Rolling.
    Jazzy,
}

impl From<DistroArg> for Distro {
    fn from(d: DistroArg) -> Self {
        match d {
            DistroArg::Humble => Distro::Humble,
            DistroArg::Jazzy => Distro::Jazzy,
        }
    }
}

/// The pose topic's type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PoseTypeArg {
    /// nav_msgs/msg/Odometry (VIO such as OpenVINS, Isaac ROS; MAVROS's odometry).
    Odometry,
    /// geometry_msgs/msg/PoseStamped (mocap4r2, vrpn clients).
    PoseStamped,
}

#[derive(Debug, Args, Clone)]
pub struct Ros2Args {
    #[command(flatten)]
    pub common: StageCommon,
    /// The camera model the detections are placed with (the pose stage's).
    #[command(flatten)]
    pub model: CameraModelArgs,
    /// Zenoh endpoints to connect to (repeatable): rmw_zenoh's router by default; a peer
    /// that is not up yet is retried, one that goes away is reconnected.
    #[arg(long = "connect", default_value = "tcp/localhost:7447")]
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on (repeatable), as rmw_zenoh's sessions do.
    #[arg(long = "listen", default_value = "tcp/localhost:0")]
    pub listen: Vec<String>,
    /// A Zenoh configuration file (JSON5) instead of the two above, as
    /// `ZENOH_SESSION_CONFIG_URI` gives rmw_zenoh's.
    #[arg(long, conflicts_with_all = ["connect", "listen"])]
    pub zenoh_config: Option<std::path::PathBuf>,
    /// The ROS domain [default: `$ROS_DOMAIN_ID`, else 0].
    #[arg(long, value_parser = clap::value_parser!(u32).range(0..=232))]
    pub ros_domain_id: Option<u32>,
    /// Which distribution's keys to speak.
    #[arg(long, value_enum, default_value = "jazzy")]
    pub distro: DistroArg,
    /// The node's namespace.
    #[arg(long, default_value = "/")]
    pub namespace: String,
    #[arg(long, default_value = "gatelight")]
    pub node_name: String,
    /// The gate map (geometry_msgs/PoseArray, every update).
    #[arg(long, default_value = "/gatelight/gates")]
    pub map_topic: String,
    /// Each frame's detections (vision_msgs/Detection2DArray).
    #[arg(long, default_value = "/gatelight/detections")]
    pub detections_topic: String,
    /// The pencil image (sensor_msgs/Image, mono8, the model input) ...
    #[arg(long, default_value = "/gatelight/pencil")]
    pub image_topic: String,
    /// ... at most this often (Hz; 0: not published).
    #[arg(long, default_value_t = 5.0)]
    pub image_hz: f64,
    /// Stage health (diagnostic_msgs/DiagnosticArray, 1 Hz), with the map's ids and
    /// uncertainties.
    #[arg(long, default_value = "/diagnostics")]
    pub diagnostics_topic: String,
    /// A pose topic to take the drone's pose from (the world frame must be the gates').
    #[arg(long)]
    pub pose_topic: Option<String>,
    #[arg(long, value_enum, default_value = "odometry")]
    pub pose_type: PoseTypeArg,
    /// The map's frame id (the world: REP 103, z up).
    #[arg(long, default_value = "world")]
    pub world_frame: String,
    /// The camera's optical frame id (z forward, x right, y down): the detections' and
    /// the pencil image's.
    #[arg(long, default_value = "gatelight_camera_optical")]
    pub camera_frame: String,
}

impl Ros2Args {
    /// Checks what can be checked before anything starts: the feature, names, rates.
    pub fn validate(&self) -> Result<(), String> {
        self.validate_in(cfg!(feature = "ros2"))
    }

    /// [`Ros2Args::validate`] in a build with the feature or without it.
    fn validate_in(&self, built_with_ros2: bool) -> Result<(), String> {
        if !built_with_ros2 {
            return Err(
                "`gatelight stage ros2` needs a gatelight built with the `ros2` \
                 feature (cargo build --release --features ros2; docs/ROS2.md)"
                    .into(),
            );
        }
        rmw_zenoh::check_name(&self.namespace).map_err(|e| format!("--namespace: {e}"))?;
        rmw_zenoh::check_node_name(&self.node_name).map_err(|e| format!("--node-name: {e}"))?;
        for (flag, topic) in self.topics() {
            rmw_zenoh::check_name(topic).map_err(|e| format!("{flag}: {e}"))?;
        }
        self.domain_id()?;
        if !(self.image_hz.is_finite() && (0.0..=1000.0).contains(&self.image_hz)) {
            return Err(format!(
                "--image-hz {} is not within 0 to 1000",
                self.image_hz
            ));
        }
        Ok(())
    }

    /// `--ros-domain-id`, else `ROS_DOMAIN_ID` as ROS 2 reads it, else 0.
    pub fn domain_id(&self) -> Result<u32, String> {
        if let Some(d) = self.ros_domain_id {
            return Ok(d);
        }
        match std::env::var("ROS_DOMAIN_ID") {
            Ok(v) if !v.trim().is_empty() => match v.trim().parse::<u32>() {
                Ok(d) if d <= 232 => Ok(d),
                _ => Err(format!("ROS_DOMAIN_ID `{v}` is not a domain (0 to 232)")),
            },
            _ => Ok(0),
        }
    }

    fn topics(&self) -> Vec<(&'static str, &str)> {
        let mut t = vec![
            ("--map-topic", self.map_topic.as_str()),
            ("--detections-topic", self.detections_topic.as_str()),
            ("--image-topic", self.image_topic.as_str()),
            ("--diagnostics-topic", self.diagnostics_topic.as_str()),
        ];
        if let Some(p) = &self.pose_topic {
            t.push(("--pose-topic", p.as_str()));
        }
        t
    }
}

pub fn check_inputs(args: &Ros2Args) -> anyhow::Result<()> {
    args.validate().map_err(anyhow::Error::msg)?;
    args.model.load().map(|_| ())
}

pub fn run(args: &Ros2Args) -> anyhow::Result<()> {
    args.validate().map_err(anyhow::Error::msg)?;
    #[cfg(feature = "ros2")]
    return bridge::run(args);
    #[cfg(not(feature = "ros2"))]
    unreachable!("validate refuses a build without the feature")
}

/// The offset of the system clock (ROS time) from the stack's monotonic one, ns.
pub fn system_minus_monotonic_ns() -> i128 {
    let system = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i128)
        .unwrap_or(0);
    system - gatelight_ipc::messages::now_ns() as i128
}

/// A stack time (monotonic ns) as ROS time (the system clock) by `offset_ns`.
pub fn ros_time(monotonic_ns: u64, offset_ns: i128) -> Time {
    Time::from_ns((monotonic_ns as i128 + offset_ns).max(0) as u64)
}

/// The gate map as a PoseArray in the world frame: one pose per confirmed gate, in the
/// map's order (by id); each gate's centre, its normal's yaw as a turn about z.
pub fn pose_array(map: &GateMap, frame_id: &str, stamp: Time) -> PoseArray {
    PoseArray {
        header: Header {
            stamp,
            frame_id: frame_id.into(),
        },
        poses: map
            .filled()
            .iter()
            .map(|g| Pose {
                position: Point {
                    x: g.position[0],
                    y: g.position[1],
                    z: g.position[2],
                },
                orientation: yaw_quaternion(g.yaw),
            })
            .collect(),
    }
}

fn yaw_quaternion(yaw: f64) -> RosQuaternion {
    let (s, c) = (yaw / 2.0).sin_cos();
    RosQuaternion {
        x: 0.0,
        y: 0.0,
        z: s,
        w: c,
    }
}

/// Variance that says "not estimated" (robot_localization's convention for ignored
/// axes): the detections' orientation.
const NOT_ESTIMATED: f64 = 1e9;

/// A frame's detections in the camera's optical frame: each gate centre's pixel in the
/// model input (`bbox.center`; PencilNet predicts a centre, not a box, so the size is 0),
/// its confidence as the score of class `gate`, and the centre's position along its ray
/// at the predicted distance (`camera` is the model input's camera model). The network's
/// yaw is relative to the drone's heading, not a turn in this frame: the orientation is
/// identity with its variances at 1e9 (the map's gates carry the yaw). A detection whose
/// pixel is outside the lens model is left out.
pub fn detection_array(
    d: &Detections,
    camera: &KannalaBrandt,
    frame_id: &str,
    stamp: Time,
) -> Detection2DArray {
    let header = Header {
        stamp,
        frame_id: frame_id.into(),
    };
    let detections = d
        .filled()
        .iter()
        .filter_map(|det| {
            // A pixel outside the lens model has no ray to place its gate on.
            let ray = camera
                .unproject(&Point2::new(det.u_px as f64, det.v_px as f64))
                .ok()?;
            let at = ray * det.distance_m as f64;
            let mut covariance = [[0.0; 6]; 6];
            for (k, row) in covariance.iter_mut().enumerate().skip(3) {
                row[k] = NOT_ESTIMATED;
            }
            Some(Detection2D {
                header: header.clone(),
                results: vec![ObjectHypothesisWithPose {
                    hypothesis: ObjectHypothesis {
                        class_id: "gate".into(),
                        score: det.confidence as f64,
                    },
                    pose: PoseWithCovariance {
                        pose: Pose {
                            position: Point {
                                x: at.x,
                                y: at.y,
                                z: at.z,
                            },
                            orientation: yaw_quaternion(0.0),
                        },
                        covariance,
                    },
                }],
                bbox: BoundingBox2D {
                    center: Pose2D {
                        position: Point2D {
                            x: det.u_px as f64,
                            y: det.v_px as f64,
                        },
                        theta: 0.0,
                    },
                    size_x: 0.0,
                    size_y: 0.0,
                },
                id: format!("{},{}", det.row, det.col),
            })
        })
        .collect();
    Detection2DArray { header, detections }
}

/// A pencil frame (one byte per pixel) as a mono8 image.
pub fn pencil_image(h: &FrameHeader, pixels: &[u8], frame_id: &str, stamp: Time) -> Image {
    Image {
        header: Header {
            stamp,
            frame_id: frame_id.into(),
        },
        height: h.height,
        width: h.width,
        encoding: "mono8".into(),
        is_bigendian: 0,
        step: h.width,
        data: pixels.to_vec(),
    }
}

/// diagnostic_msgs levels.
const OK: u8 = 0;
const WARN: u8 = 1;
const STALE: u8 = 3;

/// A stage whose last heartbeat is older than this is STALE.
pub const STALE_AFTER_NS: u64 = 2_000_000_000;

/// One status per stage from its newest heartbeat (`gatelight/<stage>`: OK; WARN once it
/// has skipped bad input; STALE when its heartbeat is older than 2 s), and one for the map
/// (`gatelight/map`: each gate's id, observations and standard deviations, in the
/// PoseArray's order).
pub fn diagnostics(
    stats: &[StageStats],
    map: Option<&GateMap>,
    now_ns: u64,
    stamp: Time,
) -> DiagnosticArray {
    let kv = |key: &str, value: String| KeyValue {
        key: key.into(),
        value,
    };
    let mut status: Vec<DiagnosticStatus> = stats
        .iter()
        .map(|s| {
            let age = now_ns.saturating_sub(s.sent_ns);
            let (level, message) = if age > STALE_AFTER_NS {
                (STALE, format!("no heartbeat for {} ms", age / 1_000_000))
            } else if s.bad > 0 {
                (WARN, format!("{} bad input(s) skipped", s.bad))
            } else {
                (OK, "running".to_string())
            };
            DiagnosticStatus {
                level,
                name: format!("gatelight/{}", s.stage_name()),
                message,
                hardware_id: format!("pid {}", s.pid),
                values: vec![
                    kv("frames_in", s.frames_in.to_string()),
                    kv("frames_out", s.frames_out.to_string()),
                    kv("dropped", s.dropped.to_string()),
                    kv("bad", s.bad.to_string()),
                    kv("no_pose", s.no_pose.to_string()),
                    kv("latency_p50_us", (s.latency_p50_ns / 1000).to_string()),
                    kv("latency_p99_us", (s.latency_p99_ns / 1000).to_string()),
                    kv(
                        "since_capture_p50_us",
                        (s.since_capture_p50_ns / 1000).to_string(),
                    ),
                ],
            }
        })
        .collect();
    if let Some(m) = map {
        let mut values = vec![kv("updates", m.updates.to_string())];
        for (k, g) in m.filled().iter().enumerate() {
            let sd = |v: f64| v.max(0.0).sqrt();
            values.push(kv(
                &format!("gate{k}"),
                format!(
                    "id {} observations {} sigma_m {:.3} {:.3} {:.3} sigma_yaw_rad {:.3}",
                    g.id,
                    g.observations,
                    sd(g.variance[0]),
                    sd(g.variance[1]),
                    sd(g.variance[2]),
                    sd(g.variance[3])
                ),
            ));
        }
        status.push(DiagnosticStatus {
            level: OK,
            name: "gatelight/map".into(),
            message: format!("{} confirmed gate(s)", m.count),
            hardware_id: String::new(),
            values,
        });
    }
    DiagnosticArray {
        header: Header {
            stamp,
            frame_id: String::new(),
        },
        status,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;
    use gatelight_ipc::messages::{Detection, MapGate};
    use gatelight_sensors::ros_msgs::{decode, encode};

    fn args(extra: &[&str]) -> Result<Ros2Args, String> {
        parsed(extra).and_then(|a| a.validate_in(true).map(|()| a))
    }

    fn parsed(extra: &[&str]) -> Result<Ros2Args, String> {
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            a: Ros2Args,
        }
        let line = ["ros2", "--calibration", "c.toml"]
            .into_iter()
            .chain(extra.iter().copied());
        Cli::try_parse_from(line)
            .map(|c| c.a)
            .map_err(|e| e.to_string())
    }

    #[test]
    fn bad_names_and_rates_are_refused_before_anything_starts() {
        let e = parsed(&[]).unwrap().validate_in(false).unwrap_err();
        assert!(
            e.contains("`ros2` feature") && e.contains("docs/ROS2.md"),
            "{e}"
        );
        let a = args(&[]).unwrap();
        assert_eq!(a.connect, ["tcp/localhost:7447"]);
        assert_eq!(a.map_topic, "/gatelight/gates");
        for (bad, needle) in [
            (vec!["--map-topic", "gates"], "--map-topic"),
            (vec!["--pose-topic", "/odom/"], "--pose-topic"),
            (vec!["--namespace", "/1drone"], "--namespace"),
            (vec!["--node-name", "gate light"], "--node-name"),
            (vec!["--image-hz=-1"], "--image-hz"),
        ] {
            let e = args(&bad).unwrap_err();
            assert!(e.contains(needle), "{bad:?}: {e}");
        }
    }

    fn map() -> GateMap {
        let mut m = GateMap {
            count: 2,
            updates: 9,
            ..GateMap::default()
        };
        m.items[0] = MapGate {
            id: 3,
            observations: 40,
            position: [1.0, 2.0, 1.5],
            yaw: std::f64::consts::FRAC_PI_2,
            variance: [0.01, 0.04, 0.0, 0.0009],
        };
        m.items[1] = MapGate {
            id: 5,
            position: [-4.0, 0.5, 1.4],
            ..MapGate::default()
        };
        m
    }

    #[test]
    fn the_map_is_a_pose_array_of_its_confirmed_gates_that_round_trips_cdr() {
        let a = pose_array(&map(), "world", Time::from_ns(5_000_000_001));
        assert_eq!(a.poses.len(), 2);
        assert_eq!(a.header.stamp, Time { sec: 5, nanosec: 1 });
        let q = a.poses[0].orientation;
        // A quarter turn about z.
        assert!((q.z - q.w).abs() < 1e-12 && q.x == 0.0 && q.y == 0.0);
        assert_eq!(a.poses[1].position.x, -4.0);
        let back: PoseArray = decode(&encode(&a).unwrap()).unwrap();
        assert_eq!(back, a);
    }

    #[test]
    fn detections_lie_along_their_ray_at_their_distance() {
        let camera = KannalaBrandt::lab_160x120();
        let mut d = Detections {
            count: 1,
            ..Detections::default()
        };
        d.items[0] = Detection {
            row: 2,
            col: 3,
            confidence: 0.75,
            u_px: camera.cx as f32,
            v_px: camera.cy as f32,
            distance_m: 3.0,
            orientation_rad: 0.3,
            _reserved: 0,
        };
        let a = detection_array(&d, &camera, "cam", Time::default());
        let det = &a.detections[0];
        let p = det.results[0].pose.pose.position;
        // The principal point's ray is the optical axis (to the pixel's f32 rounding).
        assert!(
            p.x.abs() < 1e-6 && p.y.abs() < 1e-6 && (p.z - 3.0).abs() < 1e-6,
            "{p:?}"
        );
        assert_eq!(det.results[0].hypothesis.score, 0.75);
        assert_eq!(det.id, "2,3");
        assert_eq!(det.bbox.center.position.x, camera.cx as f32 as f64);
        let back: Detection2DArray = decode(&encode(&a).unwrap()).unwrap();
        assert_eq!(back, a);
    }

    #[test]
    fn diagnostics_say_which_stage_is_stale_and_carry_the_maps_uncertainty() {
        let mut fresh = StageStats {
            sent_ns: 10_000_000_000,
            ..StageStats::default()
        };
        fresh.set_stage_name("infer");
        let mut old = StageStats {
            sent_ns: 1_000_000_000,
            bad: 2,
            ..StageStats::default()
        };
        old.set_stage_name("camera");
        let m = map();
        let a = diagnostics(&[fresh, old], Some(&m), 10_500_000_000, Time::default());
        assert_eq!(a.status[0].name, "gatelight/infer");
        assert_eq!(a.status[0].level, OK);
        assert_eq!(a.status[1].level, STALE);
        assert_eq!(a.status[2].name, "gatelight/map");
        assert!(
            a.status[2].values[1]
                .value
                .starts_with("id 3 observations 40 sigma_m 0.100 0.200 0.000 sigma_yaw_rad 0.030"),
            "{:?}",
            a.status[2].values
        );
        let back: DiagnosticArray = decode(&encode(&a).unwrap()).unwrap();
        assert_eq!(back, a);
    }

    #[test]
    fn stack_times_become_ros_times_by_the_clocks_offset() {
        assert_eq!(
            ros_time(1_000, 2_000_000_000),
            Time {
                sec: 2,
                nanosec: 1_000
            }
        );
        let off = system_minus_monotonic_ns();
        // The system clock is past 2020 here.
        assert!(off > 1_577_836_800_000_000_000, "{off}");
    }
}
