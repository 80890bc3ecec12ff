//! `gatelight bench camera` (the `gstreamer` feature): what the live camera's hot path
//! costs, from an appsink buffer in hand to the frame published on iceoryx2 (one copy
//! into its loan, the send and the notification), against one plain `memcpy` of the same
//! buffer into memory of the process's own, in the same loop: the floor of any design
//! that copies the frame once. Also the time from the buffer's capture stamp to the
//! appsink handing it out (GStreamer's own delivery). Frames come from `videotestsrc`,
//! live at 60 Hz, for a 1280x800 GRAY8 and a 1440x1080 RGB camera.

use std::process::ExitCode;

use clap::Args;

#[derive(Debug, Args)]
pub struct CameraBenchArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Frames per case (at 60 Hz).
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
}

#[cfg(feature = "gstreamer")]
#[derive(Debug, Clone, Copy, serde::Serialize)]
struct Spread {
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
}

#[cfg(feature = "gstreamer")]
#[derive(Debug, serde::Serialize)]
struct Case {
    frame: String,
    bytes: usize,
    frames: usize,
    /// Buffer in hand to frame published (copy into the loan, send, notify).
    publish: Spread,
    /// One memcpy of the same buffer into the process's own memory.
    memcpy: Spread,
    /// publish p50 over memcpy p50.
    p50_ratio: f64,
    /// Capture stamp to the appsink handing the buffer out.
    delivery: Spread,
}

#[cfg(not(feature = "gstreamer"))]
pub fn run(_args: &CameraBenchArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!(
        "bench camera needs a gatelight built with the `gstreamer` feature \
         (cargo build --release --features gstreamer; docs/SENSORS.md)"
    )
}

#[cfg(feature = "gstreamer")]
pub fn run(args: &CameraBenchArgs) -> anyhow::Result<ExitCode> {
    use gatelight_ipc::histogram::Histogram;
    use gatelight_ipc::messages::{FrameHeader, LAYOUT_VERSION, Stamps, now_ns};
    use gatelight_ipc::{Domain, SliceReceiver, SliceSender, Stream};
    use gatelight_live_camera::{GstCamera, Next};
    use gatelight_sensors::camera::{Mode, PixelFormat, Preset};

    let spread = |h: &Histogram| Spread {
        p50_us: h.percentile_ns(0.5) as f64 / 1e3,
        p99_us: h.percentile_ns(0.99) as f64 / 1e3,
        max_us: h.max_ns() as f64 / 1e3,
    };
    let domain = Domain::new(&format!("bench-camera-{}", std::process::id()))?;
    let mut cases = Vec::new();
    for (width, height, format) in [
        (1280, 800, PixelFormat::Gray8),
        (1440, 1080, PixelFormat::Rgb),
    ] {
        let mode = Mode {
            width,
            height,
            fps: 60,
            format,
        };
        let pipeline = gatelight_sensors::camera::pipeline_description(
            &Preset::Test {
                pattern: "ball".into(),
            },
            &mode,
        );
        let bytes = (width * height) as usize * format.published_channels();
        let node = domain.node("camera")?;
        let tx = SliceSender::<FrameHeader>::open(&node, Stream::Frames, bytes)?;
        // A subscriber in the process, so that every frame is delivered to someone.
        let rx = SliceReceiver::<FrameHeader>::open(&node, Stream::Frames)?;
        let mut own = vec![0u8; bytes];
        let (mut publish, mut copy, mut delivery) =
            (Histogram::new(), Histogram::new(), Histogram::new());
        let mut camera = GstCamera::start(&pipeline, None)?;
        let mut n = 0;
        while n < args.frames + 10 {
            let frame = match camera.next(1000)? {
                Next::Frame(f) => f,
                Next::Nothing => continue,
                Next::End => anyhow::bail!("the test source ended"),
            };
            let arrived = now_ns();
            let data = frame.data();
            // The first frames warm the pages of the loans and the buffer pool.
            let measured = n >= 10;
            // Alternate which goes first, so that neither always finds the buffer cold.
            let order = n % 2 == 0;
            for first in [order, !order] {
                let t0 = now_ns();
                if first {
                    let loan = tx.loan_rows(
                        data,
                        frame.row_bytes(),
                        frame.stride(),
                        frame.height as usize,
                    )?;
                    loan.send(FrameHeader {
                        version: LAYOUT_VERSION,
                        width,
                        height,
                        channels: frame.channels,
                        seq: n as u64,
                        stamps: Stamps {
                            capture_ns: frame.capture_ns,
                            ..Stamps::default()
                        },
                        ..FrameHeader::default()
                    })?;
                    if measured {
                        publish.record(now_ns() - t0);
                    }
                } else {
                    let len = own.len().min(data.len());
                    own[..len].copy_from_slice(&data[..len]);
                    std::hint::black_box(&own);
                    if measured {
                        copy.record(now_ns() - t0);
                    }
                }
            }
            if measured && frame.capture_ns > 0 {
                delivery.record(arrived.saturating_sub(frame.capture_ns));
            }
            while rx.next()?.is_some() {}
            n += 1;
        }
        drop(camera);
        let (p, c) = (spread(&publish), spread(&copy));
        cases.push(Case {
            frame: format!("{width}x{height} {format}"),
            bytes,
            frames: args.frames,
            publish: p,
            memcpy: c,
            p50_ratio: p.p50_us / c.p50_us.max(1e-3),
            delivery: spread(&delivery),
        });
    }
    if let Err(e) = domain.tear_down() {
        tracing::warn!("{e}");
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&cases)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{:<18} {:>9} {:>18} {:>18} {:>7} {:>18}",
        "frame", "bytes", "publish p50/p99 µs", "memcpy p50/p99 µs", "ratio", "delivery p50/p99"
    );
    for c in &cases {
        println!(
            "{:<18} {:>9} {:>18} {:>18} {:>7.2} {:>18}",
            c.frame,
            c.bytes,
            format!("{:.0} / {:.0}", c.publish.p50_us, c.publish.p99_us),
            format!("{:.0} / {:.0}", c.memcpy.p50_us, c.memcpy.p99_us),
            c.p50_ratio,
            format!("{:.0} / {:.0}", c.delivery.p50_us, c.delivery.p99_us),
        );
    }
    Ok(ExitCode::SUCCESS)
}
