//! The camera stage. The file camera replays a recorded sequence (at its frame rate, as
//! fast as possible, or looped), decoding ahead on a thread so that decoding is not
//! latency, and publishes each frame straight into loaned memory with its drone pose and
//! the truth. A live camera (`--source v4l2|csi|test|files|gst`, the `gstreamer`
//! feature) publishes each GStreamer buffer, copied once into its loan, with the
//! buffer's own capture time (docs/SENSORS.md).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, ValueEnum};
use gatelight_dataset::sequence::{Sequence, load_frame};
use gatelight_ipc::messages::{
    DronePose, FrameHeader, LAYOUT_VERSION, MAX_GATES, PoseSource, Stamps, Truth, TruthGate, now_ns,
};
use gatelight_ipc::{Sender, SliceSender, Stream};
use gatelight_sensors::vio_drift::{DriftError, DriftRates, VioDrift};
use nalgebra::Isometry3;

use super::{Stage, StageCommon, signals};
use crate::common::pacing::{fill_lead, sleep_until};

mod live;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Rate {
    /// At the recording's frame rate.
    Realtime,
    /// As fast as frames decode.
    Max,
}

#[derive(Debug, Args, Clone)]
pub struct CameraArgs {
    #[command(flatten)]
    pub common: StageCommon,
    /// Where the frames come from: a recording (the file camera) or a live camera through
    /// GStreamer, each preset expanding to a pipeline (`--print-pipeline` shows it;
    /// docs/SENSORS.md): `v4l2` (USB/UVC, --device), `csi` (a Jetson CSI sensor through
    /// nvarguscamerasrc and nvvidconv, --sensor-id), `test` (videotestsrc, --pattern),
    /// `files` (PNG images through GStreamer, --location), `gst` (--launch PIPELINE).
    #[arg(long, value_enum, default_value = "recording")]
    pub source: Source,
    /// The recorded sequence (a folder with sequence.toml, frames/, poses.csv, gates.csv).
    #[arg(long, required_if_eq("source", "recording"))]
    pub recording: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "realtime")]
    pub rate: Rate,
    /// Start again at the first frame after the last.
    #[arg(long = "loop")]
    pub looped: bool,
    /// Frames decoded ahead of publication.
    #[arg(long, default_value_t = 4)]
    pub decode_ahead: usize,
    /// Publish the recording's drone poses (`recording`), or leave the pose stream to a
    /// live source such as `gatelight stage odometry` (`none`).
    #[arg(long, value_enum, default_value = "recording")]
    pub poses: PoseFeed,
    /// Start the replay at this CLOCK_MONOTONIC time (ns; `realtime` only): frame i is
    /// due at T + i / rate, so that another replay of the same flight (a MAVLink pose
    /// simulator) runs in step. Frames due before the camera was up are skipped and
    /// counted as dropped.
    #[arg(long, conflicts_with = "looped")]
    pub start_at_ns: Option<u64>,
    #[command(flatten)]
    pub drift: DriftArgs,
    #[command(flatten)]
    pub live: LiveArgs,
}

/// A visual-inertial odometry's drift on the recording's poses: the poses a drone
/// without motion capture would have (docs/SENSORS.md, "VIO drift").
#[derive(Debug, Args, Clone)]
pub struct DriftArgs {
    /// Publish the recording's poses with a seeded VIO drift (the truth stays the truth).
    #[arg(long, value_name = "SEED")]
    pub vio_drift_seed: Option<u64>,
    /// The drift's position walk per axis, m per square-root metre flown.
    #[arg(long, value_name = "M", allow_negative_numbers = true, default_value_t = DriftRates::default().position_m_per_sqrt_m)]
    pub vio_drift_position: f64,
    /// The drift's yaw walk, degrees per square-root metre flown.
    #[arg(long, value_name = "DEG", allow_negative_numbers = true, default_value_t = DriftRates::default().yaw_rad_per_sqrt_m.to_degrees())]
    pub vio_drift_yaw_deg: f64,
    /// The standard deviation of the drift's scale error (0.005 = 0.5 %).
    #[arg(long, value_name = "SIGMA", allow_negative_numbers = true, default_value_t = DriftRates::default().scale_sigma)]
    pub vio_drift_scale: f64,
}

impl DriftArgs {
    pub fn drift(&self) -> Result<Option<VioDrift>, DriftError> {
        let Some(seed) = self.vio_drift_seed else {
            return Ok(None);
        };
        let rates = DriftRates::with_yaw_deg(
            self.vio_drift_position,
            self.vio_drift_yaw_deg,
            self.vio_drift_scale,
        );
        VioDrift::new(rates, seed).map(Some)
    }
}

/// A live camera's settings.
#[derive(Debug, Args, Clone)]
pub struct LiveArgs {
    /// `v4l2`: the video device.
    #[arg(long, default_value = "/dev/video0")]
    pub device: String,
    /// `csi`: the sensor's index.
    #[arg(long, default_value_t = 0)]
    pub sensor_id: u32,
    /// `test`: videotestsrc's pattern (smpte, ball, snow, ...).
    #[arg(long, default_value = "smpte")]
    pub pattern: String,
    /// `files`: the images, as a printf pattern such as `REC/frames/%06d.png`.
    #[arg(long, required_if_eq("source", "files"))]
    pub location: Option<String>,
    /// `gst`: the whole pipeline in gst-launch syntax; it ends in `appsink name=sink`,
    /// or one is added.
    #[arg(long, required_if_eq("source", "gst"))]
    pub launch: Option<String>,
    /// Frame width, height and rate asked of the camera.
    #[arg(long, default_value_t = 1280, value_parser = clap::value_parser!(u32).range(16..=8192))]
    pub width: u32,
    #[arg(long, default_value_t = 800, value_parser = clap::value_parser!(u32).range(16..=8192))]
    pub height: u32,
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub fps: u32,
    /// The pixel format asked of the camera: GRAY8 (what the pencil filter needs, a third
    /// of RGB's bytes), RGB, or NV12 (published by its luma plane, as GRAY8).
    #[arg(long, value_enum, default_value = "gray8")]
    pub format: Format,
    /// No frame for this long counts as a stall (ms) [default: three frame periods, at
    /// least 100 ms].
    #[arg(long)]
    pub stall_ms: Option<u64>,
    /// Print the pipeline the source expands to, and exit.
    #[arg(long)]
    pub print_pipeline: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Source {
    Recording,
    V4l2,
    Csi,
    Test,
    Files,
    Gst,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    Gray8,
    Rgb,
    Nv12,
}

impl CameraArgs {
    /// The live camera's pipeline, for a live source.
    pub fn live_pipeline(&self) -> Option<String> {
        use gatelight_sensors::camera::{Mode, PixelFormat, Preset, pipeline_description};
        let l = &self.live;
        let preset = match self.source {
            Source::Recording => return None,
            Source::V4l2 => Preset::V4l2 {
                device: l.device.clone(),
            },
            Source::Csi => Preset::Csi {
                sensor_id: l.sensor_id,
            },
            Source::Test => Preset::Test {
                pattern: l.pattern.clone(),
            },
            Source::Files => Preset::Files {
                location: l.location.clone().unwrap_or_default(),
            },
            Source::Gst => Preset::Launch(l.launch.clone().unwrap_or_default()),
        };
        let mode = Mode {
            width: l.width,
            height: l.height,
            fps: l.fps,
            format: match l.format {
                Format::Gray8 => PixelFormat::Gray8,
                Format::Rgb => PixelFormat::Rgb,
                Format::Nv12 => PixelFormat::Nv12,
            },
        };
        Some(pipeline_description(&preset, &mode))
    }

    /// What clap cannot check: a live source needs a build with GStreamer.
    pub fn validate(&self) -> Result<(), String> {
        if self.source != Source::Recording && !cfg!(feature = "gstreamer") {
            return Err(format!(
                "`--source {}` needs a gatelight built with the `gstreamer` feature \
                 (cargo build --release --features gstreamer; docs/SENSORS.md)",
                self.source
                    .to_possible_value()
                    .map(|v| v.get_name().to_string())
                    .unwrap_or_default()
            ));
        }
        self.drift
            .drift()
            .map_err(|e| format!("--vio-drift-*: {e}"))?;
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PoseFeed {
    Recording,
    None,
}

/// Sleeps until `when`, beating the stage's heartbeat on the way (a replay that starts
/// at a given time may wait for seconds); returns early on a termination request.
fn wait_beating(when: Instant, stage: &mut Stage, last_beat: &mut Instant) -> anyhow::Result<()> {
    while !signals::terminated() {
        let now = Instant::now();
        if now >= when {
            break;
        }
        if last_beat.elapsed() >= super::HEARTBEAT {
            stage.beat()?;
            *last_beat = now;
        }
        std::thread::sleep((when - now).min(super::HEARTBEAT / 2));
    }
    Ok(())
}

struct Decoded {
    frame: usize,
    rgb: image::RgbImage,
}

/// The file camera's recording.
fn open_recording(args: &CameraArgs) -> anyhow::Result<Sequence> {
    let Some(recording) = &args.recording else {
        anyhow::bail!("the file camera needs --recording");
    };
    Sequence::open(recording)
        .with_context(|| format!("opening the recording {}", recording.display()))
}

/// What the stage would read at its start, read now: a file camera's recording.
pub fn check_inputs(args: &CameraArgs) -> anyhow::Result<()> {
    if args.source == Source::Recording {
        open_recording(args)?;
    }
    Ok(())
}

pub fn run(args: &CameraArgs) -> anyhow::Result<()> {
    args.validate().map_err(anyhow::Error::msg)?;
    if let Some(pipeline) = args.live_pipeline() {
        if args.live.print_pipeline {
            println!("{pipeline}");
            return Ok(());
        }
        return live::run(args, &pipeline);
    }
    let seq = open_recording(args)?;
    let mut drift = args.drift.drift()?;
    let mut stage = Stage::open("camera", &args.common)?;
    let (w, h) = (
        seq.meta.camera.width as usize,
        seq.meta.camera.height as usize,
    );
    let frames_tx = SliceSender::<FrameHeader>::open(&stage.node, Stream::Frames, w * h * 3)?;
    let pose_tx = Sender::<DronePose>::open(&stage.node, Stream::DronePose)?;
    let truth_tx = Sender::<Truth>::open(&stage.node, Stream::Truth)?;
    let period = Duration::from_secs_f64(1.0 / seq.meta.frame_rate_hz.max(1e-3));
    let (tx, rx) = mpsc::sync_channel::<Decoded>(args.decode_ahead.max(1));
    let bad = Arc::new(AtomicU64::new(0));
    let decoder = {
        let seq = seq.clone();
        let bad = bad.clone();
        let looped = args.looped;
        std::thread::spawn(move || {
            loop {
                for frame in 0..seq.frame_count {
                    if seq.bad_frames.contains(&frame) {
                        continue;
                    }
                    let path = seq.frame_path(frame);
                    match load_frame(&path, &seq.meta.camera) {
                        Ok(rgb) => {
                            if tx.send(Decoded { frame, rgb }).is_err() {
                                return;
                            }
                        }
                        Err(e) => {
                            bad.fetch_add(1, Ordering::Relaxed);
                            tracing::warn!("camera: skipped {}: {e}", path.display());
                        }
                    }
                }
                if !looped {
                    return;
                }
            }
        })
    };
    stage.beat()?;
    tracing::info!(
        "camera ready (pid {}): {}",
        std::process::id(),
        seq.dir.display()
    );
    // The start as an Instant: the monotonic clock's ns less the time from now.
    let start = match args.start_at_ns {
        Some(at) => {
            let now = now_ns();
            let now_i = Instant::now();
            if at >= now {
                now_i + Duration::from_nanos(at - now)
            } else {
                now_i
                    .checked_sub(Duration::from_nanos(now - at))
                    .unwrap_or(now_i)
            }
        }
        None => Instant::now(),
    };
    let mut last_beat = Instant::now();
    let mut seq_no: u64 = 0;
    while !signals::terminated() {
        let Ok(d) = rx.recv_timeout(Duration::from_millis(500)) else {
            if decoder.is_finished() {
                break;
            }
            continue;
        };
        if args.start_at_ns.is_some() && args.rate == Rate::Realtime {
            // In step with the clock: a frame whose moment has passed is lost, as a live
            // camera's would be.
            if Instant::now() > start + period * d.frame as u32 + period / 2 {
                stage.stats.dropped += 1;
                continue;
            }
        }
        let bytes = d.rgb.as_raw();
        // The frame goes into its loan ahead of its moment, as a camera's DMA fills a
        // buffer before the frame event: at the moment only the stamp and the send are
        // left, and the copy's memory traffic has settled (docs/BENCHMARKS.md, IPC).
        let loan = if args.rate == Rate::Realtime {
            let index = if args.start_at_ns.is_some() {
                d.frame as u32
            } else {
                seq_no as u32
            };
            let due = start + period * index;
            wait_beating(
                due.checked_sub(fill_lead(period)).unwrap_or(due),
                &mut stage,
                &mut last_beat,
            )?;
            let loan = frames_tx.loan_copy(bytes)?;
            sleep_until(due);
            loan
        } else {
            frames_tx.loan_copy(bytes)?
        };
        let capture = now_ns();
        let stamps = Stamps {
            capture_ns: capture,
            camera_ns: capture,
            ..Stamps::default()
        };
        stage.frame_in(seq_no);
        let header = FrameHeader {
            version: LAYOUT_VERSION,
            width: d.rgb.width(),
            height: d.rgb.height(),
            channels: 3,
            seq: seq_no,
            stamps,
            light_percent: seq.meta.light_at(d.frame as f64 / seq.meta.frame_rate_hz) as f32,
            frame: d.frame as u32,
        };
        // The pose and the truth first: a consumer of the frame finds them waiting.
        let pose = seq.poses.as_ref().and_then(|p| p.get(d.frame));
        let t_ns = pose.map_or(0, |p| p.t_ns);
        if let Some(p) = pose
            && args.poses == PoseFeed::Recording
        {
            let truth = Isometry3::from_parts(p.pose.position.into(), p.pose.orientation);
            let (pose, variance) = match drift.as_mut() {
                Some(d) => (d.apply(&truth), d.variance()),
                // A recording's poses are its truth (motion capture).
                None => (truth, [0.0; 6]),
            };
            let (t, q) = (pose.translation.vector, pose.rotation);
            pose_tx.send(&DronePose {
                version: LAYOUT_VERSION,
                source: PoseSource::Recording as u32,
                seq: seq_no,
                stamps,
                position: [t.x, t.y, t.z],
                orientation: [q.w, q.i, q.j, q.k],
                variance,
            })?;
        }
        let gates = seq.gates.at(t_ns);
        if !gates.is_empty() {
            let mut truth = Truth {
                version: LAYOUT_VERSION,
                count: gates.len().min(MAX_GATES) as u32,
                seq: seq_no,
                stamps,
                ..Truth::default()
            };
            for (slot, g) in truth.items.iter_mut().zip(gates) {
                *slot = TruthGate {
                    id: g.id,
                    _reserved: 0,
                    position: [g.position.x, g.position.y, g.position.z],
                    yaw: g.yaw,
                };
            }
            truth_tx.send(&truth)?;
        }
        loan.send(header)?;
        stage.frame_out(capture, capture);
        seq_no += 1;
        if last_beat.elapsed() >= super::HEARTBEAT {
            stage.stats.bad = bad.load(Ordering::Relaxed);
            stage.beat()?;
            last_beat = Instant::now();
        }
    }
    stage.stats.bad = bad.load(Ordering::Relaxed);
    stage.beat()?;
    // Let the consumers take the last frames before this publisher's memory goes.
    std::thread::sleep(Duration::from_millis(300));
    tracing::info!("camera: {seq_no} frames published");
    if let Some(d) = &drift {
        let s = d.state();
        let o = s.offset_m;
        tracing::info!(
            "camera: VIO drift after {:.0} m flown: offset ({:.2}, {:.2}, {:.2}) m, yaw {:.2} deg, scale {:.4}",
            s.travelled_m,
            o[0],
            o[1],
            o[2],
            s.yaw_error_rad.to_degrees(),
            s.scale
        );
    }
    Ok(())
}
