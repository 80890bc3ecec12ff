//! The record stage (and `gatelight record`): what the stack sees, written as a recorded
//! sequence (docs/DATA.md) that `gatelight check`, `label`, `train`, `eval` and `run
//! --recording` take as they are: each frame at full or a chosen size with the drone's
//! pose at its capture time. It never slows the chain: frames go to a writer thread
//! through a short queue, and a frame that finds it full is dropped and counted. Its
//! disk use is bounded (`--max-mb`, `--min-free-mb`); a write error (a full disk) stops
//! it with a message naming the path, every frame written so far readable.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::mpsc::{self, SyncSender, TrySendError};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use clap::Args;
use gatelight_dataset::recorder::{RecordError, RecordingSpec, SequenceWriter, free_bytes};
use gatelight_dataset::sequence::{Provenance, Sequence, SequenceMeta, TimedPose};
use gatelight_ipc::messages::{DronePose, FrameHeader, LAYOUT_VERSION, now_ns};
use gatelight_ipc::{Follow, Receiver, SliceReceiver, Stream};
use gatelight_vision::camera::{Calibration, Extrinsics, KannalaBrandt};

use super::{DronePoses, Stage, StageCommon, drone_pose, event_loop, waitset};
use crate::cli::Size;

#[derive(Debug, Args, Clone)]
pub struct RecordArgs {
    #[command(flatten)]
    pub common: StageCommon,
    /// The folder of the new recorded sequence (created; one that holds a recording is
    /// refused).
    #[arg(long)]
    pub out: PathBuf,
    /// The camera's calibration (gatelight TOML, Kalibr camchain, OpenCV K/D), scaled to
    /// the stored size, with its extrinsics (or --extrinsics)...
    #[arg(long, required_unless_present = "like", conflicts_with = "like")]
    pub calibration: Option<PathBuf>,
    /// ... a calibration file whose `[extrinsics]` apply.
    #[arg(long, requires = "calibration")]
    pub extrinsics: Option<PathBuf>,
    /// Or the calibration, extrinsics, gate geometry and labelling range of a recorded
    /// sequence (a replayed flight).
    #[arg(long)]
    pub like: Option<PathBuf>,
    /// Store frames at this size (e.g. 320x240, the dataset's) [default: as they come].
    #[arg(long)]
    pub size: Option<Size>,
    /// The gates a team measured (gates.csv, docs/DATA.md), copied in for `gatelight
    /// label`.
    #[arg(long)]
    pub gates: Option<PathBuf>,
    /// The hall's light level to note in sequence.toml, percent of full (docs/DATA.md)
    /// [default: the --like recording's, else 100].
    #[arg(long)]
    pub light_percent: Option<f64>,
    /// Stop recording once the frames take this many MB.
    #[arg(long, default_value_t = 4096)]
    pub max_mb: u64,
    /// Stop recording when the disk has less than this many MB free.
    #[arg(long, default_value_t = 256)]
    pub min_free_mb: u64,
    /// The widest gap between the two poses a frame's pose is interpolated from (ms).
    #[arg(long, default_value_t = 100)]
    pub max_pose_gap_ms: u64,
}

/// Frames queued for the writer: a short queue, so that a slow disk drops frames instead
/// of holding memory.
const QUEUE: usize = 4;
/// Frames waiting for the pose after their capture.
const WAITING: usize = 16;

struct Pending {
    pixels: Vec<u8>,
    width: u32,
    height: u32,
    channels: u32,
    capture_ns: u64,
}

/// The writer thread's queue and its end: the frames written and why it stopped early.
type Writer = (
    SyncSender<(Pending, TimedPose)>,
    std::thread::JoinHandle<(usize, Option<WriterEnd>)>,
);

enum WriterEnd {
    /// The bound (bytes or free space) was reached: recording stopped, not failed.
    Bounded(String),
    Failed(RecordError),
}

/// What the recording takes from its calibration or the recording it is like.
struct Setup {
    light_percent: f64,
    camera: KannalaBrandt,
    extrinsics: Extrinsics,
    gate: gatelight_dataset::sequence::GateGeometry,
    label: gatelight_vision::labels::LabelConfig,
}

/// What the stage would read at its start, read now: the calibration (or the recording
/// it is like) and the gates.
pub fn check_inputs(args: &RecordArgs) -> anyhow::Result<()> {
    setup(args)?;
    if let Some(g) = &args.gates {
        gatelight_dataset::sequence::check_gates_file(g).map_err(anyhow::Error::msg)?;
    }
    Ok(())
}

/// The calibration, read before anything is recorded: a bad file stops the stage at once.
fn setup(args: &RecordArgs) -> anyhow::Result<Setup> {
    let mut light = 100.0;
    let (camera, extrinsics, gate, label): (KannalaBrandt, Extrinsics, _, _) =
        if let Some(like) = &args.like {
            let seq = Sequence::open(like)
                .with_context(|| format!("opening the recording {}", like.display()))?;
            light = seq.meta.light_percent;
            (
                seq.meta.camera,
                seq.extrinsics,
                seq.meta.gate,
                seq.meta.label,
            )
        } else {
            let path = args
                .calibration
                .as_ref()
                .context("record needs --calibration or --like")?;
            let (camera, extrinsics) =
                Calibration::load_with_extrinsics(path, args.extrinsics.as_deref())?;
            (camera, extrinsics, Default::default(), Default::default())
        };
    Ok(Setup {
        light_percent: args.light_percent.unwrap_or(light),
        camera,
        extrinsics,
        gate,
        label,
    })
}

/// The sequence.toml of the recording: the calibration scaled to the stored size.
fn recording_meta(
    args: &RecordArgs,
    setup: &Setup,
    frame: (u32, u32),
) -> anyhow::Result<SequenceMeta> {
    let spec = RecordingSpec {
        name: args
            .out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "flight".into()),
        light_percent: setup.light_percent,
        camera: setup.camera,
        extrinsics: setup.extrinsics,
        gate: setup.gate,
        label: setup.label,
        provenance: Provenance {
            source: "recorded".into(),
            tool: format!("gatelight record {}", env!("CARGO_PKG_VERSION")),
            seed: None,
            notes: None,
        },
    };
    Ok(spec.meta(frame, args.size.map(|s| (s.width, s.height)))?)
}

fn spawn_writer(mut writer: SequenceWriter, max_bytes: u64, min_free: u64) -> Writer {
    let (tx, rx) = mpsc::sync_channel::<(Pending, TimedPose)>(QUEUE);
    let handle = std::thread::spawn(move || {
        let mut last_free_check = Instant::now() - Duration::from_secs(10);
        let mut end = None;
        for (f, pose) in rx {
            if writer.bytes() >= max_bytes {
                end = Some(WriterEnd::Bounded(format!(
                    "the frames take {} MB, the bound (--max-mb)",
                    writer.bytes() / 1_000_000
                )));
                break;
            }
            if last_free_check.elapsed() >= Duration::from_secs(1) {
                last_free_check = Instant::now();
                if let Some(free) = free_bytes(writer.dir())
                    && free < min_free
                {
                    end = Some(WriterEnd::Bounded(format!(
                        "{} MB left on the disk of {} (--min-free-mb)",
                        free / 1_000_000,
                        writer.dir().display()
                    )));
                    break;
                }
            }
            if let Err(e) = writer.append(f.pixels, f.width, f.height, f.channels, pose) {
                end = Some(WriterEnd::Failed(e));
                break;
            }
        }
        let frames = writer.frames();
        // The listing of what was written, whatever ended the recording.
        match writer.finish() {
            Ok(_) => (frames, end),
            Err(e) => (frames, end.or(Some(WriterEnd::Failed(e)))),
        }
    });
    (tx, handle)
}

pub fn run(args: &RecordArgs) -> anyhow::Result<()> {
    let setup = setup(args)?;
    anyhow::ensure!(
        setup.light_percent > 0.0 && setup.light_percent <= 100.0,
        "--light-percent {} is not within (0, 100]",
        setup.light_percent
    );
    if args
        .out
        .join(gatelight_dataset::sequence::META_FILE)
        .exists()
    {
        return Err(RecordError::Exists(args.out.clone()).into());
    }
    let mut stage = Stage::open("record", &args.common)?;
    let frames_rx = SliceReceiver::<FrameHeader>::open(&stage.node, Stream::Frames)?;
    let pose_rx = Receiver::<DronePose>::open(&stage.node, Stream::DronePose)?;
    let mut poses = DronePoses::new();
    let max_gap = args.max_pose_gap_ms * 1_000_000;
    let mut writer: Option<Writer> = None;
    let mut waiting: VecDeque<Pending> = VecDeque::new();
    let mut stopped = false;
    let ws = waitset()?;
    let frames = ws
        .attach_notification(&frames_rx)
        .map_err(|e| anyhow!("attaching the frames: {e:?}"))?;
    let _poses = ws
        .attach_notification(&pose_rx)
        .map_err(|e| anyhow!("attaching the drone poses: {e:?}"))?;
    let _tick = ws
        .attach_interval(Duration::from_millis(10))
        .map_err(|e| anyhow!("attaching the waiting tick: {e:?}"))?;
    let mut follow = Follow::upstream(&["camera"]);
    let result = event_loop(&mut stage, &ws, |stage, id| {
        poses.drain(&pose_rx, stage)?;
        let f = if id.has_event_from(&frames) {
            let f = frames_rx.newest_followed(&mut follow)?;
            stage.foreign_input(&mut follow);
            f
        } else {
            None
        };
        if let Some(f) = f {
            let h = *f.user_header();
            stage.frame_in_followed(&mut follow, h.seq);
            let len = h.width as usize * h.height as usize * h.channels as usize;
            if h.version != LAYOUT_VERSION
                || !matches!(h.channels, 1 | 3)
                || f.payload().len() != len
            {
                stage.refuse(
                    &mut follow,
                    format_args!(
                        "frame {}: layout {}, {} channel(s), {} bytes",
                        h.seq,
                        h.version,
                        h.channels,
                        f.payload().len()
                    ),
                );
            } else if stopped {
                stage.stats.dropped += 1;
            } else {
                if writer.is_none() {
                    let meta = recording_meta(args, &setup, (h.width, h.height))?;
                    let w = SequenceWriter::create(&args.out, meta)?;
                    if let Some(g) = &args.gates {
                        let to = args.out.join(gatelight_dataset::sequence::GATES_FILE);
                        std::fs::read(g)
                            .and_then(|b| gatelight_dataset::sequence::write_atomic(&to, &b))
                            .with_context(|| {
                                format!("copying the gates {} to {}", g.display(), to.display())
                            })?;
                    }
                    tracing::info!("record: writing {}", args.out.display());
                    writer = Some(spawn_writer(
                        w,
                        args.max_mb * 1_000_000,
                        args.min_free_mb * 1_000_000,
                    ));
                }
                if waiting.len() == WAITING {
                    waiting.pop_front();
                    stage.stats.no_pose += 1;
                }
                waiting.push_back(Pending {
                    pixels: f.payload().to_vec(),
                    width: h.width,
                    height: h.height,
                    channels: h.channels,
                    capture_ns: h.stamps.capture_ns,
                });
            }
        }
        let Some((tx, _)) = &writer else {
            return Ok(());
        };
        while let Some(p) = waiting.front() {
            let t = p.capture_ns;
            let Some(sample) = poses.resolve(t, max_gap, now_ns()) else {
                break;
            };
            let p = waiting.pop_front().expect("front");
            let Ok(sample) = sample else {
                stage.stats.no_pose += 1;
                continue;
            };
            let pose = TimedPose {
                t_ns: t,
                pose: drone_pose(&sample),
            };
            match tx.try_send((p, pose)) {
                Ok(()) => stage.frame_out(now_ns(), t),
                // The disk is behind: this frame is lost, the chain is not slowed.
                Err(TrySendError::Full(_)) => stage.stats.dropped += 1,
                Err(TrySendError::Disconnected(_)) => {
                    stopped = true;
                    stage.stats.dropped += 1;
                    waiting.clear();
                    // The writer ended: a bound reached or a write error.
                    return Err(anyhow!("the writer ended"));
                }
            }
        }
        Ok(())
    });
    let Some((tx, handle)) = writer else {
        result?;
        tracing::info!("record: no frame came; nothing written");
        return Ok(());
    };
    drop(tx);
    let (written, end) = handle
        .join()
        .map_err(|_| anyhow!("the recording's writer panicked"))?;
    stage.beat()?;
    match end {
        Some(WriterEnd::Failed(e)) => Err(anyhow::Error::new(e).context(format!(
            "recording stopped after {written} frames; {} holds every one of them",
            args.out.display()
        ))),
        Some(WriterEnd::Bounded(why)) => {
            tracing::warn!(
                "record: stopped after {written} frames: {why}; {} holds them",
                args.out.display()
            );
            Ok(())
        }
        None => {
            result?;
            tracing::info!("record: {written} frames in {}", args.out.display());
            Ok(())
        }
    }
}
