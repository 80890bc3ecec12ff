//! The file camera: replays a recorded sequence (at its frame rate, as fast as possible,
//! or looped), decoding ahead on a thread so that decoding is not latency, and publishes
//! each frame straight into loaned memory with its drone pose and the truth.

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

use super::{Stage, StageCommon, signals};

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
    /// The recorded sequence (a folder with sequence.toml, frames/, poses.csv, gates.csv).
    #[arg(long)]
    pub recording: PathBuf,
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
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PoseFeed {
    Recording,
    None,
}

/// How long before its moment a frame is written into its loan: half a period, at most
/// 5 ms.
pub fn fill_lead(period: Duration) -> Duration {
    (period / 2).min(Duration::from_millis(5))
}

pub fn sleep_until(when: Instant) {
    if let Some(wait) = when.checked_duration_since(Instant::now()) {
        std::thread::sleep(wait);
    }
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

pub fn run(args: &CameraArgs) -> anyhow::Result<()> {
    let seq = Sequence::open(&args.recording)
        .with_context(|| format!("opening the recording {}", args.recording.display()))?;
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
        args.recording.display()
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
            let q = p.pose.orientation;
            pose_tx.send(&DronePose {
                version: LAYOUT_VERSION,
                source: PoseSource::Recording as u32,
                seq: seq_no,
                stamps,
                position: [p.pose.position.x, p.pose.position.y, p.pose.position.z],
                orientation: [q.w, q.i, q.j, q.k],
                // A recording's poses are its truth (motion capture).
                variance: [0.0; 6],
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
    Ok(())
}
