//! The pose stage: each detection back-projected into the world with the camera model,
//! the extrinsics and the drone pose at its frame's capture time, interpolated between
//! the two nearest poses of the pose stream. A detection newer than every pose waits
//! (in order) for the pose after it, at most `--max-pose-gap-ms`; a frame with no pose
//! close enough is counted (`no_pose`) and not mapped. With `--range-fit` (the default)
//! each detection's distance, centre and yaw are first refined by fitting the gate's
//! outline to its frame's pencil image (`vision::gate_fit`, docs/MAP.md).

use std::collections::VecDeque;
use std::time::Duration;

use anyhow::{Context, anyhow};
use clap::Args;
use gatelight_ipc::messages::{
    Detections, DronePose, FrameHeader, GatePose, GatePoses, LAYOUT_VERSION, MAX_DETECTIONS, now_ns,
};
use gatelight_ipc::{Follow, Receiver, Sender, SliceReceiver, Stream};
use gatelight_vision::gate_fit::{FitConfig, FrameObserver, GateShape};
use gatelight_vision::grid::{Detection, GridSpec};
use gatelight_vision::map::Observation;

use super::{
    CameraModel, CameraModelArgs, DronePoses, Stage, StageCommon, check_detections,
    check_pencil_frame, drone_pose, event_loop, waitset,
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
    /// Refine each detection by fitting the gate's known outline to its frame's pencil
    /// image (docs/MAP.md, "The gate's size as a range cue"); `false` maps the network's
    /// detections as they come.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub range_fit: bool,
    /// The gates' opening, metres, for the range fit [default: the recording's, or the
    /// paper's 1.5 m] ...
    #[arg(long, requires = "gate_outer_size_m")]
    pub gate_inner_size_m: Option<f64>,
    /// ... and their frame's outer side [default: the recording's, or 2.1 m].
    #[arg(long, requires = "gate_inner_size_m")]
    pub gate_outer_size_m: Option<f64>,
}

/// Detections waiting for a pose: at most this many (a second at 30 Hz).
const WAITING: usize = 32;
/// How often waiting detections are looked at when no pose or detection wakes the stage.
const WAITING_TICK: Duration = Duration::from_millis(10);

/// The pencil images of the newest frames, by sequence number, for the range fit.
#[derive(Default)]
struct PencilFrames {
    frames: VecDeque<(u64, Vec<u8>)>,
}

impl PencilFrames {
    /// Enough for every waiting detection's frame.
    const KEPT: usize = WAITING + 2;

    fn keep(&mut self, seq: u64, pixels: &[u8]) {
        let mut buffer = if self.frames.len() >= Self::KEPT {
            self.frames.pop_front().map(|(_, b)| b).unwrap_or_default()
        } else {
            Vec::new()
        };
        buffer.clear();
        buffer.extend_from_slice(pixels);
        self.frames.push_back((seq, buffer));
    }

    fn get(&self, seq: u64) -> Option<&[u8]> {
        self.frames
            .iter()
            .rev()
            .find(|(s, _)| *s == seq)
            .map(|(_, b)| b.as_slice())
    }
}

struct Projector {
    observer: FrameObserver,
    max_gap_ns: u64,
    cells: Vec<Detection>,
    observations: Vec<Observation>,
}

impl Projector {
    /// The gate poses of `d` if its frame has a pose; `None` while it may still come.
    /// `pencil` is the frame's pencil image when the range fit has it.
    fn project(
        &mut self,
        d: &Detections,
        pencil: Option<&[u8]>,
        poses: &DronePoses,
        now: u64,
    ) -> Option<Result<GatePoses, String>> {
        let sample = match poses.resolve(d.stamps.capture_ns, self.max_gap_ns, now)? {
            Ok(p) => p,
            Err(e) => return Some(Err(format!("no drone pose for frame {}: {e}", d.seq))),
        };
        let drone = drone_pose(&sample);
        self.cells.clear();
        self.cells.extend(d.filled().iter().map(|det| Detection {
            row: det.row as usize,
            col: det.col as usize,
            confidence: det.confidence,
            u: det.u_px,
            v: det.v_px,
            distance: det.distance_m,
            orientation: det.orientation_rad,
        }));
        let camera = self
            .observer
            .observe(&self.cells, pencil, &drone, &mut self.observations);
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
        for (slot, o) in out.items.iter_mut().zip(&self.observations) {
            *slot = GatePose {
                position: [o.position.x, o.position.y, o.position.z],
                yaw: o.yaw,
                confidence: o.confidence,
                range_m: o.range as f32,
                fitted: u32::from(o.fitted),
                _reserved: 0,
            };
            out.count += 1;
        }
        Some(Ok(out))
    }
}

pub fn run(args: &PoseArgs) -> anyhow::Result<()> {
    let CameraModel {
        camera,
        extrinsics,
        gate,
        ..
    } = args.model.load()?;
    let shape = match (args.gate_inner_size_m, args.gate_outer_size_m) {
        (Some(inner), Some(outer)) => GateShape::from_sizes(inner, outer)
            .context("--gate-inner-size-m and --gate-outer-size-m")?,
        _ => gate,
    };
    let spec = GridSpec::default();
    let mut projector = Projector {
        observer: FrameObserver::new(
            camera.scaled(spec.width as u32, spec.height as u32),
            extrinsics,
            args.range_fit.then(|| FitConfig {
                shape,
                ..FitConfig::default()
            }),
        ),
        max_gap_ns: args.max_pose_gap_ms * 1_000_000,
        cells: Vec::with_capacity(MAX_DETECTIONS),
        observations: Vec::with_capacity(MAX_DETECTIONS),
    };
    let mut stage = Stage::open("pose", &args.common)?;
    let det_rx = Receiver::<Detections>::open(&stage.node, Stream::Detections)?;
    let pose_rx = Receiver::<DronePose>::open(&stage.node, Stream::DronePose)?;
    let pencil_rx = match args.range_fit {
        true => Some(SliceReceiver::<FrameHeader>::open(
            &stage.node,
            Stream::Pencil,
        )?),
        false => None,
    };
    let tx = Sender::<GatePoses>::open(&stage.node, Stream::GatePoses)?;
    let mut poses = DronePoses::new();
    let mut pencils = PencilFrames::default();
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
    let (mut follow, mut follow_pencil) =
        (Follow::upstream(&["infer"]), Follow::upstream(&["pencil"]));
    event_loop(&mut stage, &ws, |stage, id| {
        // Poses first, so that a detection finds the pose of its frame; the pencil image
        // too (it is published before the frame's detections).
        poses.drain(&pose_rx, stage)?;
        if let Some(rx) = &pencil_rx {
            let frame = rx.newest_followed(&mut follow_pencil)?;
            stage.foreign_input(&mut follow_pencil);
            if let Some(frame) = frame {
                let h = *frame.user_header();
                match check_pencil_frame(&h, frame.payload().len(), &spec) {
                    Ok(()) if pencils.get(h.seq).is_none() => pencils.keep(h.seq, frame.payload()),
                    Ok(()) => {}
                    Err(why) => stage.refuse(&mut follow_pencil, format_args!("{why}")),
                }
            }
        }
        let d = if id.has_event_from(&detections) {
            let d = det_rx.newest_followed(&mut follow)?;
            stage.foreign_input(&mut follow);
            d
        } else {
            None
        };
        if let Some(d) = d {
            let d = *d.payload();
            stage.frame_in_followed(&mut follow, d.seq);
            if let Err(why) = check_detections(&d, now_ns()) {
                stage.refuse(&mut follow, format_args!("detections {}: {why}", d.seq));
                return Ok(());
            }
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
            let pencil = pencils.get(d.seq);
            let Some(result) = projector.project(&d, pencil, &poses, now_ns()) else {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detections_a_peer_could_not_have_had_from_infer_are_refused() {
        let now = 50_000_000_000;
        let good = Detections {
            version: LAYOUT_VERSION,
            count: 1,
            ..Detections::default()
        };
        assert_eq!(check_detections(&good, now), Ok(()));
        let e = |d: Detections| check_detections(&d, now).unwrap_err();
        assert!(e(Detections { version: 1, ..good }).contains("layout version 1"));
        assert!(e(Detections { count: 99, ..good }).contains("99 detections"));
        let mut future = good;
        future.stamps.capture_ns = now + 5_000_000_000;
        assert!(e(future).contains("5000 ms in the future"));
        let mut nan = good;
        nan.items[0].distance_m = f32::NAN;
        assert!(e(nan).contains("detection 0 is not finite"));
        // Beyond `count`, whatever is there is not looked at.
        let mut tail = good;
        tail.items[1].u_px = f32::INFINITY;
        assert_eq!(check_detections(&tail, now), Ok(()));
    }
}
