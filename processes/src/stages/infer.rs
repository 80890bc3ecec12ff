//! The infer stage: PencilNet on every pencil frame (the CPU fast path), decoded cells
//! above the threshold published as detections with the model version that made them.
//! It never waits for anything but the next frame.

use gatelight_network::spec::normalise_input;
use std::path::PathBuf;

use anyhow::{Context, anyhow};
use candle_core::Device;
use clap::{Args, ValueEnum};
use gatelight_dataset::sequence::Sequence;
use gatelight_ipc::messages::{
    Detection, Detections, FrameHeader, LAYOUT_VERSION, MAX_DETECTIONS, WeightsHeader, fnv1a64,
    now_ns,
};
use gatelight_ipc::{Follow, Sender, SliceReceiver, Stream};
use gatelight_network::detector::Detector;
use gatelight_network::spec::PencilNetConfig;
use gatelight_vision::grid::GridSpec;

use super::weights::{Builder, ModelId, check};
use super::{Stage, StageCommon, check_pencil_frame, event_loop, waitset};
use crate::common::trace::{TraceRow, TraceWriter};

#[derive(Debug, Args, Clone)]
pub struct InferArgs {
    #[command(flatten)]
    pub common: StageCommon,
    /// PencilNet weights (safetensors) to start with; weights published on the weights
    /// service (the learner, `gatelight weights publish`) replace them while running.
    #[arg(long)]
    pub weights: PathBuf,
    /// Cells with a confidence above this are detections.
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f32,
    /// Publish this recording's true labels instead of the network's detections (what
    /// the map would be with a perfect detector; for diagnosis and tests).
    #[arg(long)]
    pub oracle: Option<PathBuf>,
    /// Append one line per frame to this file: the model that ran and its raw output grid
    /// (see stages/trace.rs), for scoring a run afterwards.
    #[arg(long)]
    pub trace: Option<PathBuf>,
    /// Where the network runs: `cpu`, the hand-written fast path; `cuda`, candle's model
    /// on GPU 0 (a binary built with `--features cuda`, the Jetson's), falling back to the
    /// CPU fast path, with a warning, where there is no GPU or no CUDA in the binary.
    #[arg(long, value_enum, default_value_t = DeviceArg::Cpu)]
    pub device: DeviceArg,
    /// Threads per frame on the CPU fast path (its layers' work shared out; the same
    /// detections for any number). 1 leaves the other cores to the other stages.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=16))]
    pub threads: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DeviceArg {
    Cpu,
    Cuda,
}

/// The device `arg` asks for, or the CPU where it cannot be had.
pub fn pick_device(arg: DeviceArg) -> Device {
    match arg {
        DeviceArg::Cpu => Device::Cpu,
        DeviceArg::Cuda => Device::new_cuda(0).unwrap_or_else(|e| {
            tracing::warn!("infer: no CUDA device ({e}); running on the CPU fast path");
            Device::Cpu
        }),
    }
}

/// The weights file as bytes and as the network built from it.
fn load_weights(
    args: &InferArgs,
    config: &PencilNetConfig,
    device: &Device,
) -> anyhow::Result<(Vec<u8>, Detector)> {
    let bytes = std::fs::read(&args.weights)
        .with_context(|| format!("reading the weights {}", args.weights.display()))?;
    let net = Detector::load(&bytes, config, device)
        .with_context(|| format!("loading the weights {}", args.weights.display()))?;
    Ok((bytes, net))
}

fn load_oracle(args: &InferArgs) -> anyhow::Result<Option<Sequence>> {
    args.oracle
        .as_ref()
        .map(|dir| {
            Sequence::open(dir)
                .with_context(|| format!("opening the oracle's recording {}", dir.display()))
        })
        .transpose()
}

/// What the stage would read at its start, read now: the weights (on the CPU) and the
/// oracle's recording.
pub fn check_inputs(args: &InferArgs) -> anyhow::Result<()> {
    load_weights(args, &PencilNetConfig::default(), &Device::Cpu)?;
    load_oracle(args)?;
    Ok(())
}

pub fn run(args: &InferArgs) -> anyhow::Result<()> {
    let config = PencilNetConfig::default();
    let device = pick_device(args.device);
    let (bytes, mut net) = load_weights(args, &config, &device)?;
    net.set_threads(args.threads as usize);
    tracing::info!(
        "infer: PencilNet on {}, {} thread(s)",
        net.device_name(),
        args.threads
    );
    // A file's weights: version 0 of the generation named by its checksum.
    let mut model = ModelId {
        version: 0,
        generation: fnv1a64(&bytes),
    };
    let oracle = load_oracle(args)?;
    // One row, refilled for every frame.
    let mut row = TraceRow {
        seq: 0,
        frame: 0,
        model_version: 0,
        model_generation: 0,
        latency_ns: 0,
        swap: false,
        output: Vec::with_capacity(config.grid.len()),
    };
    let mut trace = match &args.trace {
        Some(p) => Some(TraceWriter::create(p)?),
        None => None,
    };
    let mut stage = Stage::open("infer", &args.common)?;
    stage.stats.model_version = model.version;
    let builder = Builder::start(config, device, args.threads as usize);
    let weights_rx = SliceReceiver::<WeightsHeader>::open(&stage.node, Stream::Weights)?;
    let spec: GridSpec = config.grid;
    let rx = SliceReceiver::<FrameHeader>::open(&stage.node, Stream::Pencil)?;
    let tx = Sender::<Detections>::open(&stage.node, Stream::Detections)?;
    let (mut x, mut y, mut cells) = (
        vec![0f32; spec.width * spec.height],
        vec![0f32; spec.len()],
        Vec::with_capacity(MAX_DETECTIONS),
    );
    let ws = waitset()?;
    let input = ws
        .attach_notification(&rx)
        .map_err(|e| anyhow!("attaching the pencil frames: {e:?}"))?;
    let weights_in = ws
        .attach_notification(&weights_rx)
        .map_err(|e| anyhow!("attaching the weights: {e:?}"))?;
    // Models being built on the builder's thread, and whether one was swapped in since the
    // last frame: the frames of those moments are the swap split of the latency.
    let mut building = 0usize;
    let mut swapped = false;
    let mut follow = Follow::upstream(&["pencil"]);
    let result = event_loop(&mut stage, &ws, |stage, id| {
        // A model built since the last frame goes in now, between two frames.
        while let Some((new, built)) = builder.poll() {
            building = building.saturating_sub(1);
            match built {
                Ok(n) => {
                    net = n;
                    model = new;
                    swapped = true;
                    stage.stats.model_version = new.version;
                    stage.stats.weights_swapped += 1;
                    tracing::info!(
                        "infer: weights version {} (generation {:#x}) in use",
                        new.version,
                        new.generation
                    );
                }
                Err(e) => {
                    stage.stats.weights_rejected += 1;
                    stage.bad_input(format_args!("weights version {}: {e}", new.version))
                }
            }
        }
        // Looked at on every wake-up, not only on the weights' own event: a late joiner's
        // history sample arrives without one.
        if id.has_event_from(&weights_in) {
            weights_rx.clear_events()?;
        }
        if let (Some(w), _) = weights_rx.latest()? {
            let h = *w.user_header();
            match check(&h, w.payload(), model) {
                Ok(()) => {
                    building += 1;
                    builder.build(
                        ModelId {
                            version: h.weights_version,
                            generation: h.generation,
                        },
                        w.payload().to_vec(),
                    )
                }
                Err(e) => {
                    stage.stats.weights_rejected += 1;
                    stage.bad_input(format_args!("weights version {}: {e}", h.weights_version))
                }
            }
        }
        if !id.has_event_from(&input) {
            return Ok(());
        }
        let frame = rx.newest_followed(&mut follow)?;
        stage.foreign_input(&mut follow);
        let Some(frame) = frame else {
            return Ok(());
        };
        let started = now_ns();
        let during_swap = swapped || building > 0;
        swapped = false;
        let h = *frame.user_header();
        stage.frame_in_followed(&mut follow, h.seq);
        if let Err(why) = check_pencil_frame(&h, frame.payload().len(), &spec) {
            stage.refuse(&mut follow, format_args!("{why}"));
            return Ok(());
        }
        normalise_input(frame.payload(), &mut x);
        drop(frame);
        match &oracle {
            Some(seq) => seq.label_detections(h.frame as usize, &spec, MAX_DETECTIONS, &mut cells),
            None => {
                net.forward(&x, &mut y)?;
                spec.decode_into(&y, args.threshold, &mut cells)?;
            }
        }
        let mut out = Detections {
            version: LAYOUT_VERSION,
            count: cells.len().min(MAX_DETECTIONS) as u32,
            seq: h.seq,
            stamps: h.stamps,
            model_version: model.version,
            model_generation: model.generation,
            ..Detections::default()
        };
        for (slot, c) in out.items.iter_mut().zip(&cells) {
            *slot = Detection {
                row: c.row as u32,
                col: c.col as u32,
                confidence: c.confidence,
                u_px: c.u,
                v_px: c.v,
                distance_m: c.distance,
                orientation_rad: c.orientation,
                _reserved: 0,
            };
        }
        out.stamps.infer_ns = now_ns();
        tx.send(&out)?;
        let latency_ns = stage.frame_out_during(started, h.stamps.capture_ns, during_swap);
        if let Some(t) = trace.as_mut() {
            row.seq = h.seq;
            row.frame = h.frame;
            row.model_version = model.version;
            row.model_generation = model.generation;
            row.latency_ns = latency_ns;
            row.swap = during_swap;
            row.output.clone_from(&y);
            t.record(&row)?;
        }
        Ok(())
    });
    if let Some(t) = trace.as_mut() {
        t.flush()?;
    }
    result
}
