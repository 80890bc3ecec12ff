//! The stage processes (`gatelight stage NAME`): each is a loop over library calls that
//! waits in a WaitSet for its input, publishes its output straight into loaned shared
//! memory, and reports a heartbeat with its statistics.

pub mod camera;
#[cfg(feature = "fault-injection")]
pub(crate) mod fault;
pub mod infer;
pub mod learner;
pub mod mapper;
pub mod odometry;
pub mod pencil;
pub mod pose;
pub mod record;
pub mod ros2;
pub mod weights;

pub use crate::common::signals;
pub use crate::common::waitset::waitset;

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, Subcommand};
use gatelight_dataset::sequence::{META_FILE, Sequence};
use gatelight_ipc::histogram::Histogram;
use gatelight_ipc::messages::{
    Detections, DronePose, FrameHeader, LAYOUT_VERSION, MAX_DETECTIONS, StageStats, now_ns,
};
use gatelight_ipc::{Domain, Follow, Sender, Stream};
use gatelight_sensors::track::{Lookup, NoPose, PoseSample, PoseTrack};
use gatelight_vision::camera::{Calibration, Extrinsics, KannalaBrandt};
use gatelight_vision::gate_fit::GateShape;
use gatelight_vision::grid::GridSpec;
use gatelight_vision::labels::LabelConfig;
use iceoryx2::prelude::*;

/// How often a stage reports (its heartbeat).
pub const HEARTBEAT: Duration = Duration::from_millis(250);

#[derive(Debug, Args, Clone)]
pub struct StageCommon {
    /// The deployment's iceoryx2 domain (a-z, 0-9, `_`, `-`).
    #[arg(long, default_value = "gatelight")]
    pub domain: String,
}

/// Where a stage's camera model and camera-to-body extrinsics come from: the recording
/// the file camera replays, or a live camera's calibration files.
#[derive(Debug, Args, Clone)]
pub struct CameraModelArgs {
    /// The recording whose camera model and extrinsics apply (its sequence.toml).
    #[arg(
        long,
        required_unless_present = "calibration",
        conflicts_with = "calibration"
    )]
    pub recording: Option<PathBuf>,
    /// A live camera's calibration instead: gatelight TOML, a Kalibr camchain
    /// (pinhole-equi) or OpenCV K/D YAML, as `gatelight calib` reads them; at any
    /// resolution of the frames' aspect ratio (it is scaled to the model input).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// The camera-to-body extrinsics: a calibration file's `[extrinsics]` (gatelight
    /// TOML) [default: the calibration file's own, if it has them].
    #[arg(long, requires = "calibration")]
    pub extrinsics: Option<PathBuf>,
}

/// A camera model, its extrinsics and which gates count as visible to it.
pub struct CameraModel {
    pub camera: KannalaBrandt,
    pub extrinsics: Extrinsics,
    /// The recording's own; a live camera's is the default.
    pub label: LabelConfig,
    /// The gates' shape: the recording's own; for a live camera the paper's gates (1.5 m
    /// inside, 2.1 m outside).
    pub gate: GateShape,
}

impl CameraModelArgs {
    pub fn load(&self) -> anyhow::Result<CameraModel> {
        if let Some(rec) = &self.recording {
            let seq = Sequence::open(rec)
                .with_context(|| format!("opening the recording {}", rec.display()))?;
            let gate = seq
                .meta
                .gate
                .shape()
                .with_context(|| format!("{}: [gate]", rec.join(META_FILE).display()))?;
            return Ok(CameraModel {
                camera: seq.meta.camera,
                extrinsics: seq.extrinsics,
                label: seq.meta.label,
                gate,
            });
        }
        let Some(path) = &self.calibration else {
            anyhow::bail!("the camera model needs --recording or --calibration");
        };
        let (camera, extrinsics) =
            Calibration::load_with_extrinsics(path, self.extrinsics.as_deref())?;
        Ok(CameraModel {
            camera,
            extrinsics,
            label: LabelConfig::default(),
            gate: GateShape::default(),
        })
    }
}

#[derive(Debug, Subcommand)]
pub enum StageCommand {
    /// Frames from a recorded sequence (with its drone poses and truth) or from a live
    /// camera through GStreamer (`--source`, the `gstreamer` feature).
    Camera(camera::CameraArgs),
    /// Resize to the model input and pencil-filter every frame.
    Pencil(pencil::PencilArgs),
    /// PencilNet on every pencil frame; publish the detections.
    Infer(infer::InferArgs),
    /// Back-project detections into the world with the drone pose at their frame's
    /// capture, interpolated between the two nearest poses, each first refined by fitting
    /// the gate's outline to its frame's pencil image.
    Pose(pose::PoseArgs),
    /// The drone's pose from a PX4 or ArduPilot flight controller over MAVLink, on the
    /// local clock (TIMESYNC), published for the pose stage.
    Odometry(odometry::OdometryArgs),
    /// Associate and filter gate observations into the gate map.
    Mapper(mapper::MapperArgs),
    /// Learn from the stream (DER++, ER or naive) and publish new weights.
    Learner(learner::LearnerArgs),
    /// Record what the stack sees (frames with the drone pose at their capture) as a
    /// recorded sequence.
    Record(record::RecordArgs),
    /// Bridge to ROS 2 over Zenoh (rmw_zenoh's wire format): the map, detections,
    /// pencil image and stage health out, a pose topic in (the `ros2` feature).
    Ros2(Box<ros2::Ros2Args>),
}

impl StageCommand {
    /// Reads every file the stage would read at its start (weights, recordings,
    /// calibrations, gates, loss settings) with the stage's own loaders: the supervisor
    /// checks a pipeline's inputs this way before it starts any stage.
    pub fn check_inputs(&self) -> anyhow::Result<()> {
        match self {
            StageCommand::Camera(a) => camera::check_inputs(a),
            StageCommand::Infer(a) => infer::check_inputs(a),
            StageCommand::Pose(a) => a.model.load().map(|_| ()),
            StageCommand::Learner(a) => learner::check_inputs(a),
            StageCommand::Record(a) => record::check_inputs(a),
            StageCommand::Ros2(a) => ros2::check_inputs(a),
            StageCommand::Pencil(_) | StageCommand::Odometry(_) | StageCommand::Mapper(_) => Ok(()),
        }
    }
}

pub fn run(cmd: &StageCommand) -> anyhow::Result<std::process::ExitCode> {
    signals::install();
    return_large_buffers();
    match cmd {
        StageCommand::Camera(a) => camera::run(a),
        StageCommand::Pencil(a) => pencil::run(a),
        StageCommand::Infer(a) => infer::run(a),
        StageCommand::Pose(a) => pose::run(a),
        StageCommand::Odometry(a) => odometry::run(a),
        StageCommand::Mapper(a) => mapper::run(a),
        StageCommand::Learner(a) => learner::run(a),
        StageCommand::Record(a) => record::run(a),
        StageCommand::Ros2(a) => ros2::run(a),
    }?;
    Ok(std::process::ExitCode::SUCCESS)
}

/// What every stage has: its node, its statistics and their publisher.
pub struct Stage {
    pub name: &'static str,
    pub node: Node<ipc::Service>,
    stats_tx: Sender<StageStats>,
    pub stats: StageStats,
    latency: Histogram,
    steady: Histogram,
    swap: Histogram,
    since_capture: Histogram,
    last_seq: Option<u64>,
    foreign: u64,
}

/// The widest sequence gap counted as frames dropped: 5.5 minutes at 30 Hz, longer than
/// the supervisor lets a stage hang.
pub const MAX_DROP_GAP: u64 = 10_000;

/// How many foreign samples pass between two warnings of them.
pub const FOREIGN_WARN_EVERY: u64 = 1_000;

impl Stage {
    pub fn open(name: &'static str, common: &StageCommon) -> anyhow::Result<Self> {
        #[cfg(feature = "fault-injection")]
        if let Some(f) = fault::Fault::from_env(name) {
            f.delay_start();
        }
        let domain = Domain::new(&common.domain)?;
        let node = domain
            .node(name)
            .with_context(|| format!("starting stage {name}"))?;
        let stats_tx = Sender::open(&node, Stream::Stats)?;
        let mut stats = StageStats {
            version: LAYOUT_VERSION,
            pid: std::process::id(),
            ..StageStats::default()
        };
        stats.set_stage_name(name);
        Ok(Self {
            name,
            node,
            stats_tx,
            stats,
            latency: Histogram::new(),
            steady: Histogram::new(),
            swap: Histogram::new(),
            since_capture: Histogram::new(),
            last_seq: None,
            foreign: 0,
        })
    }

    /// A frame came in: counts it, and the frames skipped since the last one (a
    /// latest-wins input overwrote them). A step back, or a jump wider than
    /// [`MAX_DROP_GAP`], is a sequence numbered anew (or a peer's garbage), not drops.
    pub fn frame_in(&mut self, seq: u64) {
        self.stats.frames_in += 1;
        if let Some(last) = self.last_seq
            && seq > last
        {
            let gap = seq - last - 1;
            if gap <= MAX_DROP_GAP {
                self.stats.dropped += gap;
            } else {
                tracing::debug!("{}: sequence jumps from {last} to {seq}", self.name);
            }
        }
        self.last_seq = Some(seq);
    }

    /// A sample of a followed input came in (see [`Follow`]): as [`Stage::frame_in`], its
    /// sequence taken anew when the followed publisher changed. (The caller counts the
    /// other publishers' samples with [`Stage::foreign_input`] after every receive.)
    pub fn frame_in_followed(&mut self, follow: &mut Follow, seq: u64) {
        if follow.take_switched() {
            self.last_seq = None;
        }
        self.frame_in(seq);
    }

    /// A followed input's sample is bad: counted, and its publisher no longer followed (a
    /// peer that sends garbage never holds the stream).
    pub fn refuse(&mut self, follow: &mut Follow, what: impl std::fmt::Display) {
        follow.refuse();
        self.bad_input(what);
    }

    /// Counts the samples of publishers `follow` does not follow as bad input, saying so
    /// the first time and every [`FOREIGN_WARN_EVERY`] after.
    pub fn foreign_input(&mut self, follow: &mut Follow) {
        let n = follow.take_foreign();
        if n == 0 {
            return;
        }
        let before = self.foreign;
        self.foreign += n;
        self.stats.bad += n;
        if before == 0 || before / FOREIGN_WARN_EVERY != self.foreign / FOREIGN_WARN_EVERY {
            tracing::warn!(
                "{}: skipped {} sample(s) in all from a publisher other than its upstream \
                 (another process on the domain)",
                self.name,
                self.foreign
            );
        }
    }

    /// A frame went out: its processing started at `started_ns` and it was captured at
    /// `capture_ns`.
    pub fn frame_out(&mut self, started_ns: u64, capture_ns: u64) {
        self.frame_out_during(started_ns, capture_ns, false);
    }

    /// [`Stage::frame_out`], saying whether a model was being built or swapped in while
    /// the frame was processed (its latency goes to the swap split). Returns the latency.
    pub fn frame_out_during(&mut self, started_ns: u64, capture_ns: u64, swap: bool) -> u64 {
        let now = now_ns();
        let latency = now.saturating_sub(started_ns);
        self.stats.frames_out += 1;
        self.latency.record(latency);
        if swap {
            self.stats.swap_frames += 1;
            self.swap.record(latency);
        } else {
            self.steady.record(latency);
        }
        if capture_ns > 0 {
            self.since_capture.record(now.saturating_sub(capture_ns));
        }
        latency
    }

    pub fn bad_input(&mut self, what: impl std::fmt::Display) {
        self.stats.bad += 1;
        tracing::warn!("{}: skipped: {what}", self.name);
    }

    /// Publishes the heartbeat with the statistics so far.
    pub fn beat(&mut self) -> anyhow::Result<()> {
        let s = &mut self.stats;
        s.beat += 1;
        s.sent_ns = now_ns();
        s.latency_p50_ns = self.latency.percentile_ns(0.5);
        s.latency_p99_ns = self.latency.percentile_ns(0.99);
        s.latency_max_ns = self.latency.max_ns();
        s.steady_p50_ns = self.steady.percentile_ns(0.5);
        s.steady_p99_ns = self.steady.percentile_ns(0.99);
        s.steady_max_ns = self.steady.max_ns();
        s.swap_p50_ns = self.swap.percentile_ns(0.5);
        s.swap_p99_ns = self.swap.percentile_ns(0.99);
        s.swap_max_ns = self.swap.max_ns();
        s.since_capture_p50_ns = self.since_capture.percentile_ns(0.5);
        s.since_capture_p99_ns = self.since_capture.percentile_ns(0.99);
        s.since_capture_max_ns = self.since_capture.max_ns();
        self.stats_tx.send(s)?;
        Ok(())
    }
}

/// Keeps every buffer of 1 MiB or more mapped on its own, so that freeing it gives the
/// memory back. glibc otherwise raises its mmap threshold to the size of each large
/// buffer freed (up to 32 MiB), after which buffers of that size come from the heap and
/// stay resident once freed: in a 6-minute soak the learner's checkpoints (38 MB every
/// 10 s) left its resident memory at 136 MiB, against 78 MiB with the threshold held at
/// 1 MiB (docs/RELIABILITY.md). A stage's large buffers are few per frame, so mapping
/// them costs little.
/// glibc's own `MALLOC_MMAP_THRESHOLD_`, where set, wins.
fn return_large_buffers() {
    if std::env::var_os("MALLOC_MMAP_THRESHOLD_").is_some() {
        return;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets an allocator parameter; called before the stage's
    // threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 20);
    }
}

/// Waits on `waitset` until a termination request: `on_wake` runs for each wake-up with
/// the attachment that woke it; every [`HEARTBEAT`] the stage beats. An error of
/// `on_wake` ends the loop and is returned.
pub fn event_loop(
    stage: &mut Stage,
    waitset: &WaitSet<ipc::Service>,
    mut on_wake: impl FnMut(&mut Stage, &WaitSetAttachmentId<ipc::Service>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let tick = waitset
        .attach_interval(HEARTBEAT)
        .map_err(|e| anyhow::anyhow!("attaching the heartbeat: {e:?}"))?;
    stage.beat()?;
    tracing::info!("{} ready (pid {})", stage.name, std::process::id());
    #[cfg(feature = "fault-injection")]
    let (fault, ready) = (
        fault::Fault::from_env(stage.name),
        std::time::Instant::now(),
    );
    let mut failure = None;
    while !signals::terminated() && failure.is_none() {
        #[cfg(feature = "fault-injection")]
        if let Some(f) = fault {
            f.strike(ready);
        }
        let result = waitset.wait_and_process_once_with_timeout(
            |id| {
                let r = if id.has_event_from(&tick) {
                    stage.beat()
                } else {
                    on_wake(stage, &id)
                };
                if let Err(e) = r {
                    failure = Some(e);
                    return CallbackProgression::Stop;
                }
                CallbackProgression::Continue
            },
            HEARTBEAT,
        );
        match result {
            Ok(_) => {}
            // An interrupted wait (a signal) is retried; the flag says whether to stop.
            Err(e) => tracing::debug!("{}: wait: {e:?}", stage.name),
        }
    }
    stage.beat()?;
    match failure {
        Some(e) => Err(e),
        None => {
            tracing::info!("{} stopped", stage.name);
            Ok(())
        }
    }
}

/// The drone's recent poses from the pose stream, by the time they hold (a frame's
/// capture for the file camera, a flight controller's samples on the local clock).
pub struct DronePoses {
    track: PoseTrack,
    follow: Follow,
}

impl DronePoses {
    /// Seconds of poses at a flight controller's fastest stream (250 Hz).
    const KEPT: usize = 1024;

    pub fn new() -> Self {
        Self {
            track: PoseTrack::new(Self::KEPT),
            // The file camera publishes a recording's poses; a flight controller's come
            // from the odometry stage, a ROS 2 pose topic's from the bridge's pose node.
            follow: Follow::upstream(&["camera", "odometry", ros2::POSE_NODE]),
        }
    }

    /// Takes every pending pose of `rx`; one that is not a pose is skipped and counted.
    pub fn drain(
        &mut self,
        rx: &gatelight_ipc::Receiver<DronePose>,
        stage: &mut Stage,
    ) -> anyhow::Result<()> {
        use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
        rx.clear_events()?;
        while let Some(p) = rx.next_followed(&mut self.follow)? {
            let p = *p.payload();
            if p.version != LAYOUT_VERSION {
                stage.refuse(
                    &mut self.follow,
                    format_args!("drone pose {} has layout version {}", p.seq, p.version),
                );
                continue;
            }
            let [w, x, y, z] = p.orientation;
            let q = Quaternion::new(w, x, y, z);
            let sample = PoseSample {
                t_ns: p.stamps.capture_ns,
                pose: Isometry3::from_parts(
                    Translation3::from(p.position),
                    UnitQuaternion::new_unchecked(q),
                ),
                variance: p.variance,
            };
            if let Err(e) = self.track.push(sample) {
                stage.refuse(&mut self.follow, format_args!("drone pose {}: {e}", p.seq));
            }
        }
        stage.foreign_input(&mut self.follow);
        Ok(())
    }

    pub fn track(&self) -> &PoseTrack {
        &self.track
    }

    /// The pose at `t_ns` once it can be told: `None` while a later pose may still come
    /// to bracket it (until `t_ns + max_gap_ns` on the clock, `now_ns`), then the pose or
    /// why there is none.
    pub fn resolve(
        &self,
        t_ns: u64,
        max_gap_ns: u64,
        now_ns: u64,
    ) -> Option<Result<PoseSample, NoPose>> {
        match self.track.at(t_ns, max_gap_ns) {
            Lookup::Pose(p) => Some(Ok(p)),
            Lookup::Later if now_ns < t_ns.saturating_add(max_gap_ns) => None,
            _ => Some(self.track.at_final(t_ns, max_gap_ns)),
        }
    }
}

impl Default for DronePoses {
    fn default() -> Self {
        Self::new()
    }
}

/// How far ahead of the local clock a frame's capture stamp may be (clocks of one board
/// agree far better): a stamp beyond is a peer's garbage.
const FUTURE_SLACK_NS: u64 = 1_000_000_000;

/// Why a detections message cannot be a frame's (its layout, its count, a stamp from the
/// future, a value that is not a number): the pose stage and the ROS 2 bridge refuse it.
pub fn check_detections(d: &Detections, now_ns: u64) -> Result<(), String> {
    if d.version != LAYOUT_VERSION {
        return Err(format!("layout version {}", d.version));
    }
    if d.count as usize > MAX_DETECTIONS {
        return Err(format!(
            "{} detections, at most {MAX_DETECTIONS} fit",
            d.count
        ));
    }
    if d.stamps.capture_ns > now_ns.saturating_add(FUTURE_SLACK_NS) {
        return Err(format!(
            "captured {} ms in the future",
            (d.stamps.capture_ns - now_ns) / 1_000_000
        ));
    }
    for (i, x) in d.filled().iter().enumerate() {
        let values = [
            x.confidence,
            x.u_px,
            x.v_px,
            x.distance_m,
            x.orientation_rad,
        ];
        if !values.iter().all(|v| v.is_finite()) {
            return Err(format!("detection {i} is not finite"));
        }
    }
    Ok(())
}

/// Whether a pencil frame (its header and payload length) is the model input `spec`
/// wants: gray, of the input's size; the reason when not.
pub fn check_pencil_frame(h: &FrameHeader, len: usize, spec: &GridSpec) -> Result<(), String> {
    if (h.width as usize, h.height as usize, h.channels) == (spec.width, spec.height, 1)
        && len == spec.width * spec.height
    {
        Ok(())
    } else {
        Err(format!(
            "pencil frame {} is {}x{}x{}, not {}x{}x1",
            h.seq, h.width, h.height, h.channels, spec.width, spec.height
        ))
    }
}

/// A pose sample as the perception library's pose type.
pub fn drone_pose(s: &PoseSample) -> gatelight_vision::labels::Pose {
    gatelight_vision::labels::Pose {
        position: s.pose.translation.vector,
        orientation: s.pose.rotation,
    }
}
