//! The pose stage: each detection back-projected into the world with the camera model,
//! the extrinsics and the drone pose at its frame's capture time, interpolated between
//! the two nearest poses of the pose stream. A detection newer than every pose waits
//! (in order) for the pose after it, at most `--max-pose-gap-ms`; a frame with no pose
//! close enough is counted (`no_pose`) and not mapped.

use std::collections::VecDeque;
use std::time::Duration;

use anyhow::anyhow;
use clap::Args;
use gatelight_ipc::messages::{Detections, DronePose, GatePose, GatePoses, LAYOUT_VERSION, now_ns};
use gatelight_ipc::{Receiver, Sender, Stream};
use gatelight_vision::camera::{Extrinsics, KannalaBrandt};
use gatelight_vision::grid::{Detection, GridSpec};
use gatelight_vision::labels::camera_pose;
use gatelight_vision::map::back_project;

use super::{
    CameraModel, CameraModelArgs, DronePoses, Stage, StageCommon, drone_pose, event_loop, waitset,
};

#[derive(Debug, Args, Clone)]
pub struct PoseArgs {
    #[command(flatten)]
    pub common: StageCommon,
    #[command(flatten)]
    pub model: CameraModelArgs,
    /// The widest gap between the two poses a frame's pose is interpolated from, and how
    /// long a frame newer than every pose waits for the next one (ms).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    pub max_pose_gap_ms: u64,
}

/// Detections waiting for a pose: at most this many (a second at 30 Hz).
const WAITING: usize = 32;
/// How often waiting detections are looked at when no pose or detection wakes the stage.
const WAITING_TICK: Duration = Duration::from_millis(10);

struct Projector {
    camera: KannalaBrandt,
    extrinsics: Extrinsics,
    max_gap_ns: u64,
}

impl Projector {
    /// The gate poses of `d` if its frame has a pose; `None` while it may still come.
    fn project(
        &self,
        d: &Detections,
        poses: &DronePoses,
        now: u64,
    ) -> Option<Result<GatePoses, String>> {
        let sample = match poses.resolve(d.stamps.capture_ns, self.max_gap_ns, now)? {
            Ok(p) => p,
            Err(e) => return Some(Err(format!("no drone pose for frame {}: {e}", d.seq))),
        };
        let drone = drone_pose(&sample);
        let camera = camera_pose(&drone, &self.extrinsics);
        let q = camera.orientation.quaternion();
        let mut out = GatePoses {
            version: LAYOUT_VERSION,
            seq: d.seq,
            stamps: d.stamps,
            model_version: d.model_version,
            camera_position: camera.position.into(),
            camera_orientation: [q.w, q.i, q.j, q.k],
            ..GatePoses::default()
        };
        let mut n = 0;
        for det in d.filled() {
            let cell = Detection {
                row: det.row as usize,
                col: det.col as usize,
                confidence: det.confidence,
                u: det.u_px,
                v: det.v_px,
                distance: det.distance_m,
                orientation: det.orientation_rad,
            };
            if let Some(o) = back_project(&cell, &self.camera, &self.extrinsics, &drone) {
                out.items[n] = GatePose {
                    position: [o.position.x, o.position.y, o.position.z],
                    yaw: o.yaw,
                    confidence: o.confidence,
                    range_m: o.range as f32,
                };
                n += 1;
            }
        }
        out.count = n as u32;
        Some(Ok(out))
    }
}

pub fn run(args: &PoseArgs) -> anyhow::Result<()> {
    let CameraModel {
        camera, extrinsics, ..
    } = args.model.load()?;
    let spec = GridSpec::default();
    let projector = Projector {
        camera: camera.scaled(spec.width as u32, spec.height as u32),
        extrinsics,
        max_gap_ns: args.max_pose_gap_ms * 1_000_000,
    };
    let mut stage = Stage::open("pose", &args.common)?;
    let det_rx = Receiver::<Detections>::open(&stage.node, Stream::Detections)?;
    let pose_rx = Receiver::<DronePose>::open(&stage.node, Stream::DronePose)?;
    let tx = Sender::<GatePoses>::open(&stage.node, Stream::GatePoses)?;
    let mut poses = DronePoses::new();
    let mut waiting: VecDeque<(Detections, u64)> = VecDeque::new();
    let ws = waitset()?;
    let detections = ws
        .attach_notification(&det_rx)
        .map_err(|e| anyhow!("attaching the detections: {e:?}"))?;
    let _drone = ws
        .attach_notification(&pose_rx)
        .map_err(|e| anyhow!("attaching the drone poses: {e:?}"))?;
    let _waiting_tick = ws
        .attach_interval(WAITING_TICK)
        .map_err(|e| anyhow!("attaching the waiting tick: {e:?}"))?;
    event_loop(&mut stage, &ws, |stage, id| {
        // Poses first, so that a detection finds the pose of its frame.
        poses.drain(&pose_rx, stage)?;
        if id.has_event_from(&detections)
            && let Some(d) = det_rx.newest()?
        {
            let d = *d.payload();
            stage.frame_in(d.seq);
            if waiting.len() == WAITING {
                // The oldest has waited longest: it would be the next to miss.
                let (old, _) = waiting.pop_front().expect("full");
                stage.stats.no_pose += 1;
                tracing::debug!("pose: frame {} waited out", old.seq);
            }
            waiting.push_back((d, now_ns()));
        }
        // In order: a frame waits while the one before it does.
        while let Some((d, started)) = waiting.front().copied() {
            let Some(result) = projector.project(&d, &poses, now_ns()) else {
                break;
            };
            waiting.pop_front();
            match result {
                Ok(mut out) => {
                    out.stamps.pose_ns = now_ns();
                    tx.send(&out)?;
                    stage.frame_out(started, d.stamps.capture_ns);
                }
                Err(why) => {
                    stage.stats.no_pose += 1;
                    tracing::debug!("pose: {why}");
                }
            }
        }
        Ok(())
    })
}
