//! The learner stage: learns from the stream while the stack runs. Each pencil frame gets
//! its label grid from the truth and the drone pose of its frame (in flight: the map);
//! the newest frames form the current batch, a reservoir of the stream feeds the replay,
//! DER++ (or ER, or naive fine-tuning) steps run under a budget of steps per second, and
//! every N steps the weights go out on the weights service for infer to swap in.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use candle_core::Device;
use clap::{Args, ValueEnum};
use gatelight_dataset::sequence::Sequence;
use gatelight_ipc::messages::{
    DronePose, FrameHeader, LAYOUT_VERSION, MAX_GATES, Truth, WeightsHeader, fnv1a64, now_ns,
};
use gatelight_ipc::{Receiver, SliceReceiver, SliceSender, Stream};
use gatelight_learning::methods::{MethodKind, MethodParams, build};
use gatelight_learning::optim::Schedule;
use gatelight_learning::train::{Batch, Joined, TrainConfig, TrainableModel, step_groups, stepper};
use gatelight_perception::grid::GridSpec;
use gatelight_perception::labels::{GatePose, label_frame};
use gatelight_perception::pencilnet::{PencilNetConfig, to_safetensors};
use nalgebra::Vector3;

use super::{PoseRing, Stage, StageCommon, event_loop, waitset};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OnlineMethod {
    Derpp,
    Er,
    Naive,
}

#[derive(Debug, Args, Clone)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub common: StageCommon,
    /// The recording whose camera model and extrinsics label the frames.
    #[arg(long)]
    pub recording: PathBuf,
    /// The weights to start from (infer's).
    #[arg(long)]
    pub weights: PathBuf,
    #[arg(long, value_enum, default_value = "derpp")]
    pub method: OnlineMethod,
    /// Frames per step (the newest ones).
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Reservoir size.
    #[arg(long, default_value_t = 200)]
    pub buffer: usize,
    /// Compute budget: at most this many steps a second.
    #[arg(long, default_value_t = 2.0)]
    pub steps_per_s: f64,
    /// Threads of the learner (the rest of the machine stays with the stack).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Publish the weights every this many steps.
    #[arg(long, default_value_t = 20)]
    pub publish_every: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(args: &LearnerArgs) -> anyhow::Result<()> {
    // Before any pool starts: the learner's share of the cores.
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.max(1))
        .build_global();
    let seq = Sequence::open(&args.recording)
        .with_context(|| format!("opening the recording {}", args.recording.display()))?;
    let bytes = std::fs::read(&args.weights)
        .with_context(|| format!("reading the weights {}", args.weights.display()))?;
    let config = PencilNetConfig {
        bn_momentum: 0.01,
        ..PencilNetConfig::default()
    };
    let spec: GridSpec = config.grid;
    let model = TrainableModel::from_safetensors(&bytes, config, &Device::Cpu)
        .with_context(|| format!("loading the weights {}", args.weights.display()))?;
    let train = TrainConfig {
        batch_size: args.batch,
        schedule: Schedule {
            steps: vec![(0, args.lr)],
        },
        seed: args.seed,
        ..TrainConfig::default()
    };
    let mut steps_run = stepper(&model, &train)?;
    let kind = match args.method {
        OnlineMethod::Derpp => MethodKind::DerPp,
        OnlineMethod::Er => MethodKind::Er,
        OnlineMethod::Naive => MethodKind::Naive,
    };
    let params = MethodParams {
        buffer: args.buffer,
        ..MethodParams::default()
    };
    let mut method = build(kind, &params, args.batch, args.seed);
    let generation = now_ns();
    let max_len = to_safetensors(&steps_run.snapshot()?)?.len() + 4096;

    let mut stage = Stage::open("learner", &args.common)?;
    let pencil_rx = SliceReceiver::<FrameHeader>::open(&stage.node, Stream::Pencil)?;
    let pose_rx = Receiver::<DronePose>::open(&stage.node, Stream::DronePose)?;
    let truth_rx = Receiver::<Truth>::open(&stage.node, Stream::Truth)?;
    let weights_tx = SliceSender::<WeightsHeader>::open(&stage.node, Stream::Weights, max_len)?;
    let mut poses = PoseRing::new();
    let mut gates: Vec<GatePose> = Vec::new();
    let mut recent: VecDeque<(Vec<f32>, Vec<f32>)> = VecDeque::with_capacity(args.batch);
    let (mut images, mut grids) = (Vec::new(), Vec::new());
    let mut joined = Joined::default();
    let mut grid = vec![0f32; spec.len()];
    let period = Duration::from_secs_f64(1.0 / args.steps_per_s.max(1e-3));
    let mut next_step = Instant::now();
    let mut steps: u64 = 0;
    let mut version: u64 = 0;
    let ws = waitset()?;
    let frames = ws
        .attach_notification(&pencil_rx)
        .map_err(|e| anyhow!("attaching the pencil frames: {e:?}"))?;
    let _poses_in = ws
        .attach_notification(&pose_rx)
        .map_err(|e| anyhow!("attaching the drone poses: {e:?}"))?;
    event_loop(&mut stage, &ws, |stage, id| {
        // A restarted infer gets the current weights (history 1) at the next frame.
        weights_tx.update_connections()?;
        poses.drain(&pose_rx)?;
        if let (Some(t), _) = truth_rx.latest()? {
            let t = *t.payload();
            gates = t.items[..(t.count as usize).min(MAX_GATES)]
                .iter()
                .map(|g| GatePose {
                    id: g.id,
                    position: Vector3::from(g.position),
                    yaw: g.yaw,
                })
                .collect();
        }
        if !id.has_event_from(&frames) {
            return Ok(());
        }
        let Some(frame) = pencil_rx.newest()? else {
            return Ok(());
        };
        let started = now_ns();
        let h = *frame.user_header();
        stage.frame_in(h.seq);
        let Some(drone) = poses.get(h.seq) else {
            stage.bad_input(format_args!("no drone pose for frame {}", h.seq));
            return Ok(());
        };
        if frame.payload().len() != spec.width * spec.height {
            stage.bad_input(format_args!(
                "pencil frame {} has {} bytes",
                h.seq,
                frame.payload().len()
            ));
            return Ok(());
        }
        let labels = label_frame(
            &seq.meta.camera,
            &seq.extrinsics,
            drone,
            &gates,
            &seq.meta.label,
        );
        spec.encode(
            &labels,
            seq.meta.camera.width as usize,
            seq.meta.camera.height as usize,
            &mut grid,
        )?;
        let image: Vec<f32> = frame.payload().iter().map(|&v| v as f32 / 255.0).collect();
        drop(frame);
        if recent.len() == args.batch {
            recent.pop_front();
        }
        recent.push_back((image, grid.clone()));
        stage.frame_out(started, h.stamps.capture_ns);
        if recent.len() < args.batch || Instant::now() < next_step {
            return Ok(());
        }
        next_step = Instant::now() + period;
        images.clear();
        grids.clear();
        for (im, g) in &recent {
            images.extend_from_slice(im);
            grids.extend_from_slice(g);
        }
        let indices: Vec<usize> = (0..recent.len()).collect();
        let batch = Batch {
            images: &images,
            grids: &grids,
            indices: &indices,
        };
        let terms = method.terms(&batch)?;
        let groups = step_groups(&images, &grids, &terms, &mut joined)?;
        steps_run.step(&groups, args.lr)?;
        method.after_step(&batch, &steps_run.outputs()[..grids.len()])?;
        steps += 1;
        if steps % args.publish_every.max(1) == 0 {
            let bytes = to_safetensors(&steps_run.snapshot()?)?;
            version += 1;
            let header = WeightsHeader {
                version: LAYOUT_VERSION,
                weights_version: version,
                generation,
                length: bytes.len() as u64,
                checksum: fnv1a64(&bytes),
                step: steps,
                ..WeightsHeader::default()
            };
            weights_tx.send_with(header, bytes.len(), |buf, _| buf.copy_from_slice(&bytes))?;
            stage.stats.model_version = version;
            tracing::info!("learner: published weights version {version} after {steps} steps");
        }
        Ok(())
    })
}
