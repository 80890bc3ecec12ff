//! The live camera: each GStreamer buffer copied once into its loan and published with
//! the buffer's capture time; a stall (no frame within the deadline) counted, a pipeline
//! error (an unplugged camera) ending the stage with GStreamer's message, for the
//! supervisor to restart by its policy.

use super::CameraArgs;

#[cfg(not(feature = "gstreamer"))]
pub fn run(_args: &CameraArgs, _pipeline: &str) -> anyhow::Result<()> {
    anyhow::bail!("this gatelight was built without the `gstreamer` feature (docs/SENSORS.md)")
}

#[cfg(feature = "gstreamer")]
pub fn run(args: &CameraArgs, pipeline: &str) -> anyhow::Result<()> {
    use std::time::{Duration, Instant};

    use anyhow::Context;
    use gatelight_ipc::messages::{FrameHeader, LAYOUT_VERSION, Stamps, now_ns};
    use gatelight_ipc::{SliceSender, Stream};
    use gatelight_live_camera::{GstCamera, Next};

    use super::super::{HEARTBEAT, Stage, signals};

    let l = &args.live;
    let start_at = args.start_at_ns;
    let mut camera = GstCamera::start(pipeline, start_at)
        .with_context(|| format!("starting the camera pipeline `{pipeline}`"))?;
    let mut stage = Stage::open("camera", &args.common)?;
    // The largest frame the mode can give: RGB at the asked size (a `gst` pipeline may
    // give any size; a larger frame is refused by name).
    let capacity = l.width as usize * l.height as usize * 3;
    let frames_tx = SliceSender::<FrameHeader>::open(&stage.node, Stream::Frames, capacity)?;
    let period_ms = 1000 / l.fps.max(1) as u64;
    let stall = Duration::from_millis(l.stall_ms.unwrap_or((3 * period_ms).max(100)));
    stage.beat()?;
    tracing::info!("camera ready (pid {}): {pipeline}", std::process::id());
    let mut last_beat = Instant::now();
    let mut last_frame = Instant::now();
    let mut stalled = false;
    let mut seq_no: u64 = 0;
    while !signals::terminated() {
        if last_beat.elapsed() >= HEARTBEAT {
            stage.beat()?;
            last_beat = Instant::now();
        }
        // A replay that starts later is not stalled before its start.
        let waiting_for_start = start_at.is_some_and(|t| now_ns() < t);
        let next = camera
            .next(20)
            .map_err(|e| anyhow::anyhow!("camera: {e}"))?;
        let frame = match next {
            Next::Frame(f) => f,
            Next::End => {
                tracing::info!("camera: the source ended");
                break;
            }
            Next::Nothing => {
                if !stalled && !waiting_for_start && last_frame.elapsed() >= stall {
                    stalled = true;
                    stage.stats.stalls += 1;
                    tracing::warn!("camera: no frame for {} ms", stall.as_millis());
                }
                continue;
            }
        };
        let arrived = now_ns();
        last_frame = Instant::now();
        stalled = false;
        stage.frame_in(seq_no);
        let len = frame.height as usize * frame.row_bytes();
        if len > capacity {
            stage.bad_input(format_args!(
                "a {}x{} frame of {} channel(s) is larger than the {}x{} RGB the camera was set up for",
                frame.width, frame.height, frame.channels, l.width, l.height
            ));
            continue;
        }
        // The buffer's own capture time; one without a time is stamped on arrival.
        let capture = if frame.capture_ns > 0 {
            frame.capture_ns.min(arrived)
        } else {
            arrived
        };
        let header = FrameHeader {
            version: LAYOUT_VERSION,
            width: frame.width,
            height: frame.height,
            channels: frame.channels,
            seq: seq_no,
            stamps: Stamps {
                capture_ns: capture,
                ..Stamps::default()
            },
            light_percent: 0.0,
            frame: seq_no as u32,
        };
        // One copy, straight into the loan (row by row when GStreamer padded the rows).
        let loan = frames_tx.loan_rows(
            frame.data(),
            frame.row_bytes(),
            frame.stride(),
            frame.height as usize,
        )?;
        let mut header = header;
        header.stamps.camera_ns = now_ns();
        loan.send(header)?;
        // Latency: the buffer's arrival to its publication.
        stage.frame_out(arrived, capture);
        seq_no += 1;
    }
    stage.beat()?;
    std::thread::sleep(Duration::from_millis(300));
    tracing::info!("camera: {seq_no} frames published");
    Ok(())
}
