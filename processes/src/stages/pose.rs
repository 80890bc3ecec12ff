//! The pose stage: each detection back-projected into the world with the camera model,
//! the extrinsics and the drone pose of its frame.

use std::path::PathBuf;

use anyhow::{Context, anyhow};
use clap::Args;
use gatelight_dataset::sequence::Sequence;
use gatelight_ipc::messages::{Detections, DronePose, GatePose, GatePoses, LAYOUT_VERSION, now_ns};
use gatelight_ipc::{Receiver, Sender, Stream};
use gatelight_perception::grid::{Detection, GridSpec};
use gatelight_perception::labels::camera_pose;
use gatelight_perception::mapping::back_project;

use super::{PoseRing, Stage, StageCommon, event_loop, waitset};

#[derive(Debug, Args, Clone)]
pub struct PoseArgs {
    #[command(flatten)]
    pub common: StageCommon,
    /// The recording whose camera model and extrinsics apply (its sequence.toml).
    #[arg(long)]
    pub recording: PathBuf,
}

pub fn run(args: &PoseArgs) -> anyhow::Result<()> {
    let seq = Sequence::open(&args.recording)
        .with_context(|| format!("opening the recording {}", args.recording.display()))?;
    let spec = GridSpec::default();
    let camera = seq
        .meta
        .camera
        .scaled(spec.width as u32, spec.height as u32);
    let extrinsics = seq.extrinsics;
    let mut stage = Stage::open("pose", &args.common)?;
    let det_rx = Receiver::<Detections>::open(&stage.node, Stream::Detections)?;
    let pose_rx = Receiver::<DronePose>::open(&stage.node, Stream::DronePose)?;
    let tx = Sender::<GatePoses>::open(&stage.node, Stream::GatePoses)?;
    let mut poses = PoseRing::new();
    let ws = waitset()?;
    let detections = ws
        .attach_notification(&det_rx)
        .map_err(|e| anyhow!("attaching the detections: {e:?}"))?;
    let _drone = ws
        .attach_notification(&pose_rx)
        .map_err(|e| anyhow!("attaching the drone poses: {e:?}"))?;
    event_loop(&mut stage, &ws, |stage, id| {
        // Poses first, so that a detection finds the pose of its frame.
        poses.drain(&pose_rx)?;
        if !id.has_event_from(&detections) {
            return Ok(());
        }
        let Some(d) = det_rx.newest()? else {
            return Ok(());
        };
        let started = now_ns();
        let d = *d.payload();
        stage.frame_in(d.seq);
        let Some(drone_pose) = poses.get(d.seq) else {
            stage.bad_input(format_args!("no drone pose for frame {}", d.seq));
            return Ok(());
        };
        let mut out = GatePoses {
            version: LAYOUT_VERSION,
            seq: d.seq,
            stamps: d.stamps,
            model_version: d.model_version,
            camera_position: camera_pose(drone_pose, &extrinsics).position.into(),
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
            if let Some(o) = back_project(&cell, &camera, &extrinsics, drone_pose) {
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
        out.stamps.pose_ns = now_ns();
        tx.send(&out)?;
        stage.frame_out(started, d.stamps.capture_ns);
        Ok(())
    })
}
