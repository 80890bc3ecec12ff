//! The odometry stage: the drone's pose from a flight controller over MAVLink
//! (ODOMETRY, or LOCAL_POSITION_NED with ATTITUDE_QUATERNION), on the local clock
//! through TIMESYNC, in gatelight's frames, published on the pose stream for the pose
//! stage to interpolate at each frame's capture time (docs/SENSORS.md).

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use gatelight_ipc::messages::{DronePose, LAYOUT_VERSION, PoseSource, Stamps, now_ns};
use gatelight_ipc::{Sender, Stream};
use gatelight_sensors::conventions::WorldAlignment;
use gatelight_sensors::mavlink_pose::{Handled, MavlinkLink, PoseProtocol, Received};
use nalgebra::Vector3;

use super::{Stage, StageCommon, signals};

#[derive(Debug, Args, Clone)]
pub struct OdometryArgs {
    #[command(flatten)]
    pub common: StageCommon,
    /// The flight controller's MAVLink connection, as the mavlink crate spells it:
    /// `udpin:0.0.0.0:14540` (listen; PX4 SITL and mavlink-router send here),
    /// `udpout:192.168.1.10:14550`, `tcpout:127.0.0.1:5760`, `serial:/dev/ttyTHS1:921600`.
    #[arg(long)]
    pub mavlink: String,
    /// The rate asked of the autopilot for each pose message
    /// (MAV_CMD_SET_MESSAGE_INTERVAL), Hz.
    #[arg(long, default_value_t = 100.0)]
    pub rate_hz: f64,
    /// TIMESYNC requests per second (0: none; the clocks are then aligned by the
    /// messages' arrival).
    #[arg(long, default_value_t = 2.0)]
    pub timesync_hz: f64,
    /// No pose for this long counts as one silence of the pose stream (ms).
    #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u64).range(1..))]
    pub silence_ms: u64,
    /// The autopilot's local frame in gatelight's world: its ENU version turned by this
    /// yaw about z (degrees) ...
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub world_yaw_deg: f64,
    /// ... then moved by `X,Y,Z` metres.
    #[arg(long, value_parser = parse_xyz, default_value = "0,0,0", allow_negative_numbers = true)]
    pub world_offset: Vector3<f64>,
}

fn parse_xyz(s: &str) -> Result<Vector3<f64>, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("`{s}` is not X,Y,Z: {e}"))?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok(Vector3::new(*x, *y, *z)),
        _ => Err(format!("`{s}` is not three finite numbers X,Y,Z")),
    }
}

/// How often the stream rates are asked for until a pose comes.
const ASK_EVERY: Duration = Duration::from_secs(2);

pub fn run(args: &OdometryArgs) -> anyhow::Result<()> {
    let mut link = MavlinkLink::open(&args.mavlink)
        .with_context(|| format!("opening the MAVLink connection `{}`", args.mavlink))?;
    let mut protocol = PoseProtocol::new(WorldAlignment {
        yaw_rad: args.world_yaw_deg.to_radians(),
        translation: args.world_offset,
    });
    let mut stage = Stage::open("odometry", &args.common)?;
    let pose_tx = Sender::<DronePose>::open(&stage.node, Stream::DronePose)?;
    stage.beat()?;
    tracing::info!(
        "odometry ready (pid {}): MAVLink on {}",
        std::process::id(),
        link.address()
    );
    let timesync_period = (args.timesync_hz > 0.0)
        .then(|| Duration::from_secs_f64(1.0 / args.timesync_hz.min(100.0)));
    let silence = Duration::from_millis(args.silence_ms);
    let mut last_beat = Instant::now();
    let mut last_heartbeat: Option<Instant> = None;
    let mut last_ask: Option<Instant> = None;
    let mut last_timesync: Option<Instant> = None;
    let mut last_pose = Instant::now();
    let mut silent = false;
    let mut published: u64 = 0;
    while !signals::terminated() {
        let now = Instant::now();
        if last_heartbeat.is_none_or(|t| now - t >= Duration::from_secs(1)) {
            link.send(protocol.header(0), &PoseProtocol::heartbeat())?;
            last_heartbeat = Some(now);
        }
        if published == 0 && last_ask.is_none_or(|t| now - t >= ASK_EVERY) {
            for ask in protocol.interval_requests(args.rate_hz) {
                link.send(protocol.header(0), &ask)?;
            }
            last_ask = Some(now);
        }
        if let Some(p) = timesync_period
            && last_timesync.is_none_or(|t| now - t >= p)
        {
            link.send(
                protocol.header(0),
                &PoseProtocol::timesync_request(now_ns()),
            )?;
            last_timesync = Some(now);
        }
        match link.recv(Duration::from_millis(20))? {
            Received::Message(header, msg) => {
                let received = now_ns();
                stage.stats.frames_in += 1;
                match protocol.handle(&header, &msg, received) {
                    Handled::Pose(s) => {
                        let q = s.pose.rotation;
                        let p = s.pose.translation.vector;
                        pose_tx.send(&DronePose {
                            version: LAYOUT_VERSION,
                            source: PoseSource::Mavlink as u32,
                            seq: published,
                            stamps: Stamps {
                                capture_ns: s.t_ns,
                                camera_ns: received,
                                ..Stamps::default()
                            },
                            position: [p.x, p.y, p.z],
                            orientation: [q.w, q.i, q.j, q.k],
                            variance: s.variance,
                        })?;
                        published += 1;
                        // Latency: arrival to publication; since capture: the pose's age.
                        stage.frame_out(received, s.t_ns);
                        last_pose = Instant::now();
                        if silent {
                            tracing::info!("odometry: poses again");
                            silent = false;
                        }
                    }
                    Handled::Reply(m) => link.send(protocol.header(0), &m)?,
                    Handled::Bad(why) => stage.bad_input(why),
                    Handled::Stale {
                        remote_ns,
                        newest_ns,
                    } => {
                        // Repeated or reordered on the link: the pose stream stays ordered.
                        stage.stats.dropped += 1;
                        tracing::debug!(
                            "odometry: a pose of {remote_ns} ns after one of {newest_ns} ns left out"
                        );
                    }
                    Handled::Used | Handled::Ignored => {}
                }
            }
            Received::Garbage(why) => stage.bad_input(why),
            Received::Quiet => {}
        }
        if !silent && last_pose.elapsed() >= silence {
            silent = true;
            stage.stats.stalls += 1;
            tracing::warn!(
                "odometry: no pose from {} for {} ms",
                link.address(),
                args.silence_ms
            );
        }
        if last_beat.elapsed() >= super::HEARTBEAT {
            if let Some(c) = protocol.clock() {
                stage.stats.clock_offset_ns = c.offset_ns;
                stage.stats.clock_jitter_ns = c.jitter_ns;
            }
            stage.beat()?;
            last_beat = Instant::now();
        }
    }
    stage.beat()?;
    if let Some(c) = protocol.clock() {
        tracing::info!(
            "odometry: {published} poses; clock offset {} ns ({:?}, jitter {} ns, {} samples)",
            c.offset_ns,
            c.method,
            c.jitter_ns,
            c.samples
        );
    }
    Ok(())
}
