//! The bridge's Zenoh session: a peer as rmw_zenoh's sessions are (connecting to the
//! router, listening on loopback, no multicast scouting), one liveliness token for the
//! node and one per endpoint, and a publisher per topic that drops rather than blocks
//! (CongestionControl::Drop): a slow or gone subscriber never holds the stage up, and
//! the stage only reads the stack's latest-wins streams.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use gatelight_ipc::messages::{
    Detections, DronePose, FrameHeader, GateMap, LAYOUT_VERSION, PoseSource, StageStats, Stamps,
    now_ns,
};
use gatelight_ipc::{Domain, Follow, Receiver, Sender, SliceReceiver, Stream};
use gatelight_sensors::rmw_zenoh::{
    self, Attachment, DETECTION_2D_ARRAY, DIAGNOSTIC_ARRAY, Distro, EntityKind, IMAGE,
    NodeIdentity, ODOMETRY, POSE_ARRAY, POSE_STAMPED, Qos, RosType,
};
use gatelight_sensors::ros_msgs::{self, RosMessage};
use gatelight_vision::grid::GridSpec;
use zenoh::Wait;
use zenoh::handlers::RingChannel;
use zenoh::qos::CongestionControl;

use super::{
    POSE_NODE, PoseTypeArg, Ros2Args, detection_array, diagnostics, pencil_image, pose_array,
    ros_time, system_minus_monotonic_ns,
};
use crate::stages::{Stage, check_detections, check_pencil_frame, event_loop, signals, waitset};

/// Poses a pose subscriber holds before the oldest is dropped (a second at 100 Hz is
/// far more than the stage falls behind).
const POSE_QUEUE: usize = 128;
/// How often diagnostics go out (diagnostic_aggregator's 1 Hz).
const DIAGNOSTICS_EVERY: Duration = Duration::from_secs(1);

/// A ROS 2 publisher: its key, its liveliness token and its sequence of samples.
struct RosPublisher {
    publisher: zenoh::pubsub::Publisher<'static>,
    gid: [u8; 16],
    sequence: i64,
    _token: zenoh::liveliness::LivelinessToken,
    /// Samples Zenoh refused (a closed session), counted as the stage's `dropped`; one
    /// dropped under congestion is not seen here: Zenoh drops it quietly, as a
    /// latest-wins queue does.
    failed: u64,
}

impl RosPublisher {
    fn put<T: RosMessage>(&mut self, message: &T) -> anyhow::Result<()> {
        let payload = ros_msgs::encode(message)?;
        self.sequence += 1;
        let attachment = Attachment {
            sequence_number: self.sequence,
            source_timestamp_ns: (now_ns() as i128 + system_minus_monotonic_ns()) as i64,
            gid: self.gid,
        };
        if let Err(e) = self
            .publisher
            .put(payload)
            .attachment(attachment.encode().to_vec())
            .wait()
        {
            self.failed += 1;
            tracing::debug!(
                "ros2: a sample on {} failed: {e}",
                self.publisher.key_expr()
            );
        }
        Ok(())
    }
}

struct Graph {
    session: zenoh::Session,
    node: NodeIdentity,
    distro: Distro,
    next_entity: u32,
    _node_token: zenoh::liveliness::LivelinessToken,
}

impl Graph {
    fn open(args: &Ros2Args) -> anyhow::Result<Self> {
        let config = session_config(args)?;
        let session = zenoh::open(config)
            .wait()
            .map_err(|e| anyhow!("opening the Zenoh session: {e}"))?;
        let node = NodeIdentity {
            domain: args.domain_id().map_err(anyhow::Error::msg)?,
            zid: session.zid().to_string(),
            namespace: args.namespace.clone(),
            name: args.node_name.clone(),
        };
        let token = session
            .liveliness()
            .declare_token(node.node_token())
            .wait()
            .map_err(|e| anyhow!("declaring the node's liveliness token: {e}"))?;
        Ok(Self {
            session,
            node,
            distro: args.distro.into(),
            next_entity: 10,
            _node_token: token,
        })
    }

    fn endpoint(
        &mut self,
        kind: EntityKind,
        topic: &str,
        ty: &RosType,
        qos: Qos,
    ) -> anyhow::Result<(String, [u8; 16], zenoh::liveliness::LivelinessToken)> {
        let id = self.next_entity;
        self.next_entity += 1;
        let token = self
            .node
            .endpoint_token(id, kind, topic, ty, self.distro, qos);
        let gid = rmw_zenoh::gid(&token);
        let declared = self
            .session
            .liveliness()
            .declare_token(token.clone())
            .wait()
            .map_err(|e| anyhow!("declaring the liveliness token {token}: {e}"))?;
        let key = rmw_zenoh::topic_key(self.node.domain, topic, ty, self.distro);
        Ok((key, gid, declared))
    }

    fn publisher(&mut self, topic: &str, ty: &RosType, qos: Qos) -> anyhow::Result<RosPublisher> {
        let (key, gid, token) = self.endpoint(EntityKind::Publisher, topic, ty, qos)?;
        let publisher = self
            .session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow!("declaring the publisher on {key}: {e}"))?;
        Ok(RosPublisher {
            publisher,
            gid,
            sequence: 0,
            _token: token,
            failed: 0,
        })
    }
}

fn session_config(args: &Ros2Args) -> anyhow::Result<zenoh::Config> {
    if let Some(path) = &args.zenoh_config {
        return zenoh::Config::from_file(path)
            .map_err(|e| anyhow!("reading the Zenoh configuration {}: {e}", path.display()));
    }
    let mut c = zenoh::Config::default();
    let list = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
    for (key, value) in [
        ("mode", "\"peer\"".to_string()),
        ("connect/endpoints", list(&args.connect)),
        ("listen/endpoints", list(&args.listen)),
        // A router or peer that is not up yet is retried for ever, in the background,
        // soon enough that a restarted router is back within a second.
        ("connect/timeout_ms", "-1".into()),
        ("connect/exit_on_failure", "false".into()),
        (
            "connect/retry",
            r#"{"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}"#.into(),
        ),
        ("scouting/multicast/enabled", "false".into()),
    ] {
        c.insert_json5(key, &value)
            .map_err(|e| anyhow!("the Zenoh setting {key} = {value}: {e}"))?;
    }
    Ok(c)
}

/// What the pose thread counted, for the stage's statistics.
#[derive(Default)]
struct PoseCounts {
    received: AtomicU64,
    published: AtomicU64,
    bad: AtomicU64,
}

pub fn run(args: &Ros2Args) -> anyhow::Result<()> {
    let model = args.model.load()?;
    let spec = GridSpec::default();
    let camera = model.camera.scaled(spec.width as u32, spec.height as u32);
    let mut graph = Graph::open(args)?;
    let sensor = Qos {
        reliable: false,
        transient_local: false,
        depth: 1,
    };
    let state = Qos {
        reliable: true,
        transient_local: false,
        depth: 1,
    };
    let mut map_pub = graph.publisher(&args.map_topic, &POSE_ARRAY, state)?;
    let mut det_pub = graph.publisher(&args.detections_topic, &DETECTION_2D_ARRAY, sensor)?;
    let mut image_pub = (args.image_hz > 0.0)
        .then(|| graph.publisher(&args.image_topic, &IMAGE, sensor))
        .transpose()?;
    let mut diag_pub = graph.publisher(
        &args.diagnostics_topic,
        &DIAGNOSTIC_ARRAY,
        Qos {
            reliable: true,
            transient_local: false,
            depth: 10,
        },
    )?;
    let counts = Arc::new(PoseCounts::default());
    let pose_thread = match &args.pose_topic {
        Some(topic) => {
            let ty = match args.pose_type {
                PoseTypeArg::Odometry => ODOMETRY,
                PoseTypeArg::PoseStamped => POSE_STAMPED,
            };
            let (key, _, token) = graph.endpoint(
                EntityKind::Subscription,
                topic,
                &ty,
                Qos {
                    reliable: false,
                    transient_local: false,
                    depth: POSE_QUEUE as u32,
                },
            )?;
            let subscriber = graph
                .session
                .declare_subscriber(key.clone())
                .with(RingChannel::new(POSE_QUEUE))
                .wait()
                .map_err(|e| anyhow!("subscribing to {key}: {e}"))?;
            let (domain, counts) = (args.common.domain.clone(), counts.clone());
            let topic = topic.clone();
            Some(
                std::thread::Builder::new()
                    .name(POSE_NODE.into())
                    .spawn(move || {
                        let _token = token;
                        pose_loop(&domain, &topic, ty.name, &subscriber, &counts)
                    })
                    .context("starting the pose thread")?,
            )
        }
        None => None,
    };
    tracing::info!(
        "ros2: node {}{} on ROS domain {} ({:?}), Zenoh session {}",
        args.namespace.trim_end_matches('/'),
        format_args!("/{}", args.node_name),
        graph.node.domain,
        graph.distro,
        graph.node.zid
    );

    let mut stage = Stage::open("ros2", &args.common)?;
    let map_rx = Receiver::<GateMap>::open(&stage.node, Stream::Map)?;
    let det_rx = Receiver::<Detections>::open(&stage.node, Stream::Detections)?;
    let stats_rx = Receiver::<StageStats>::open(&stage.node, Stream::Stats)?;
    let pencil_rx = image_pub
        .is_some()
        .then(|| SliceReceiver::<FrameHeader>::open(&stage.node, Stream::Pencil))
        .transpose()?;
    let ws = waitset()?;
    let map_in = ws
        .attach_notification(&map_rx)
        .map_err(|e| anyhow!("attaching the map: {e:?}"))?;
    let det_in = ws
        .attach_notification(&det_rx)
        .map_err(|e| anyhow!("attaching the detections: {e:?}"))?;
    let pencil_in = pencil_rx
        .as_ref()
        .map(|rx| ws.attach_notification(rx))
        .transpose()
        .map_err(|e| anyhow!("attaching the pencil frames: {e:?}"))?;
    let _diag_tick = ws
        .attach_interval(DIAGNOSTICS_EVERY)
        .map_err(|e| anyhow!("attaching the diagnostics tick: {e:?}"))?;
    let image_period = (args.image_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / args.image_hz));
    let mut last_image: Option<Instant> = None;
    let mut last_diag = Instant::now();
    let mut newest_stats: Vec<StageStats> = Vec::new();
    let mut newest_map: Option<GateMap> = None;
    let (mut follow_map, mut follow_det, mut follow_pencil) = (
        Follow::upstream(&["mapper"]),
        Follow::upstream(&["infer"]),
        Follow::upstream(&["pencil"]),
    );
    let mut offset = system_minus_monotonic_ns();
    let (mut pose_bad_counted, mut failed_counted) = (0, 0);
    let result = event_loop(&mut stage, &ws, |stage, id| {
        // Every heartbeat the stack sends, kept per stage (the supervisor reads them too).
        while let Some(s) = stats_rx.next()? {
            let s = *s.payload();
            match newest_stats
                .iter_mut()
                .find(|o| o.stage_name() == s.stage_name())
            {
                Some(o) => *o = s,
                None => newest_stats.push(s),
            }
        }
        stats_rx.clear_events()?;
        if id.has_event_from(&map_in)
            && let Some(m) = map_rx.newest_followed(&mut follow_map)?
        {
            let m = *m.payload();
            stage.frame_in_followed(&mut follow_map, m.seq);
            if m.version != LAYOUT_VERSION || m.count as usize > m.items.len() {
                stage.refuse(&mut follow_map, format_args!("map {}: not a map", m.seq));
            } else {
                let started = now_ns();
                map_pub.put(&pose_array(
                    &m,
                    &args.world_frame,
                    ros_time(m.stamps.capture_ns, offset),
                ))?;
                newest_map = Some(m);
                stage.frame_out(started, m.stamps.capture_ns);
            }
        }
        stage.foreign_input(&mut follow_map);
        if id.has_event_from(&det_in)
            && let Some(d) = det_rx.newest_followed(&mut follow_det)?
        {
            let d = *d.payload();
            if let Err(why) = check_detections(&d, now_ns()) {
                stage.refuse(&mut follow_det, format_args!("detections {}: {why}", d.seq));
            } else {
                det_pub.put(&detection_array(
                    &d,
                    &camera,
                    &args.camera_frame,
                    ros_time(d.stamps.capture_ns, offset),
                ))?;
            }
        }
        stage.foreign_input(&mut follow_det);
        if let (Some(rx), Some(guard), Some(image), Some(period)) = (
            pencil_rx.as_ref(),
            pencil_in.as_ref(),
            image_pub.as_mut(),
            image_period,
        ) && id.has_event_from(guard)
            && let Some(f) = rx.newest_followed(&mut follow_pencil)?
            && last_image.is_none_or(|t| t.elapsed() >= period)
        {
            let h = *f.user_header();
            match check_pencil_frame(&h, f.payload().len(), &spec) {
                Ok(()) => {
                    image.put(&pencil_image(
                        &h,
                        f.payload(),
                        &args.camera_frame,
                        ros_time(h.stamps.capture_ns, offset),
                    ))?;
                    last_image = Some(Instant::now());
                }
                Err(why) => stage.refuse(&mut follow_pencil, format_args!("{why}")),
            }
        }
        stage.foreign_input(&mut follow_pencil);
        if last_diag.elapsed() >= DIAGNOSTICS_EVERY.mul_f64(0.9) {
            offset = system_minus_monotonic_ns();
            let now = now_ns();
            diag_pub.put(&diagnostics(
                &newest_stats,
                newest_map.as_ref(),
                now,
                ros_time(now, offset),
            ))?;
            last_diag = Instant::now();
            // The pose topic's bad samples and the publishers' failures, in the stage's.
            let pose_bad = counts.bad.load(Ordering::Relaxed);
            stage.stats.bad += pose_bad - pose_bad_counted;
            pose_bad_counted = pose_bad;
            let failed: u64 = [&map_pub, &det_pub, &diag_pub]
                .into_iter()
                .chain(image_pub.as_ref())
                .map(|p| p.failed)
                .sum();
            stage.stats.dropped += failed - failed_counted;
            failed_counted = failed;
        }
        Ok(())
    });
    if let Some(t) = pose_thread {
        match t.join() {
            Ok(r) => r?,
            Err(_) => anyhow::bail!("the pose thread panicked"),
        }
    }
    tracing::info!(
        "ros2: {} map(s), {} pose(s) in, {} published, {} bad",
        map_pub.sequence,
        counts.received.load(Ordering::Relaxed),
        counts.published.load(Ordering::Relaxed),
        counts.bad.load(Ordering::Relaxed)
    );
    result
}

/// Takes the pose topic's samples in until the stage stops: each decoded, its header
/// stamp (ROS time) moved onto the stack's clock, published on the drone-pose stream for
/// the pose stage to interpolate at each frame's capture; a sample that does not decode
/// is counted and skipped.
fn pose_loop(
    domain: &str,
    topic: &str,
    type_name: &'static str,
    subscriber: &zenoh::pubsub::Subscriber<
        zenoh::handlers::RingChannelHandler<zenoh::sample::Sample>,
    >,
    counts: &PoseCounts,
) -> anyhow::Result<()> {
    let node = Domain::new(domain)?
        .node(POSE_NODE)
        .context("starting the bridge's pose node")?;
    let tx = Sender::<DronePose>::open(&node, Stream::DronePose)?;
    let mut seq = 0u64;
    let mut bad_logged = 0u64;
    while !signals::terminated() {
        let sample = match subscriber.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(s)) => s,
            Ok(None) => continue,
            Err(e) => anyhow::bail!("the pose subscription on {topic} ended: {e}"),
        };
        counts.received.fetch_add(1, Ordering::Relaxed);
        let payload = sample.payload().to_bytes();
        let s = match ros_msgs::pose_sample(type_name, &payload) {
            Ok(s) => s,
            Err(e) => {
                let n = counts.bad.fetch_add(1, Ordering::Relaxed) + 1;
                if n - bad_logged >= 100 || bad_logged == 0 {
                    tracing::warn!("ros2: skipped a {type_name} on {topic}: {e} ({n} in all)");
                    bad_logged = n;
                }
                continue;
            }
        };
        let local_ns = s.t_ns as i128 - system_minus_monotonic_ns();
        let Ok(local_ns) = u64::try_from(local_ns) else {
            counts.bad.fetch_add(1, Ordering::Relaxed);
            tracing::warn!("ros2: a pose on {topic} stamped before the stack's clock began");
            continue;
        };
        let q = s.pose.rotation;
        let p = s.pose.translation.vector;
        tx.send(&DronePose {
            version: LAYOUT_VERSION,
            source: PoseSource::Ros2 as u32,
            seq,
            stamps: Stamps {
                capture_ns: local_ns,
                camera_ns: now_ns(),
                ..Stamps::default()
            },
            position: [p.x, p.y, p.z],
            orientation: [q.w, q.i, q.j, q.k],
            variance: s.variance,
        })?;
        seq += 1;
        counts.published.fetch_add(1, Ordering::Relaxed);
    }
    Ok(())
}
