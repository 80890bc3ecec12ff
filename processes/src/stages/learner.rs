//! The learner stage: learns from the stream while the stack runs. Each pencil frame gets
//! its label grid from the truth and the drone pose of its frame (in flight: the map);
//! the newest frames form the current batch, a reservoir of the stream feeds the replay,
//! DER++ (or ER, or naive fine-tuning) steps run under a budget of steps per second, and
//! every N steps the weights go out on the weights service for infer to swap in.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use candle_core::Device;
use clap::{Args, ValueEnum};
use gatelight_dataset::sequence::write_atomic;
use gatelight_ipc::messages::{
    DronePose, FrameHeader, GateMap, LAYOUT_VERSION, Truth, WeightsHeader, fnv1a64, now_ns,
};
use gatelight_ipc::{Follow, Receiver, SliceReceiver, SliceSender, Stream};
use gatelight_learning::config::read_loss_weights;
use gatelight_learning::methods::MethodKind;
use gatelight_learning::online::{
    self, OnlineConfig, OnlineLearner, Publication, Resumed, published_path,
};
use gatelight_learning::train::{TrainConfig, TrainedModel};
use gatelight_network::spec::{PencilNetConfig, input_value};
use gatelight_vision::grid::GridSpec;
use gatelight_vision::labels::{GatePose, label_frame};
use gatelight_vision::map::MapConfig;
use nalgebra::Vector3;

use super::{CameraModelArgs, DronePoses, Stage, StageCommon, drone_pose, event_loop, waitset};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OnlineMethod {
    Derpp,
    Er,
    Naive,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LabelSource {
    Truth,
    Map,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PublishRule {
    /// Every `--publish-every` steps.
    Every,
    /// When the held-out slice's loss is lower than that of the weights infer runs,
    /// both measured on the slice as it is now (it changes with the stream, so a loss
    /// remembered from an earlier publication would compare two different sets).
    Improved,
    /// As `improved`, by the held-out slice's AP (higher than the running weights').
    ImprovedAp,
}

impl From<PublishRule> for online::PublishRule {
    fn from(rule: PublishRule) -> Self {
        match rule {
            PublishRule::Every => Self::Every,
            PublishRule::Improved => Self::Improved,
            PublishRule::ImprovedAp => Self::ImprovedAp,
        }
    }
}

#[derive(Debug, Args, Clone)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub common: StageCommon,
    /// The camera model and extrinsics that label the frames.
    #[command(flatten)]
    pub model: CameraModelArgs,
    /// The weights to start from (infer's).
    #[arg(long)]
    pub weights: PathBuf,
    #[arg(long, value_enum, default_value = "derpp")]
    pub method: OnlineMethod,
    /// Frames per step, spread evenly over those that came since the last step (or,
    /// with `--window`, drawn from the window).
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Keep the newest N training frames across steps and draw each step's batch from
    /// them at random, so that a step sees seconds of the flight and every frame serves
    /// several steps, rather than the few frames of the last quarter-second.
    #[arg(long)]
    pub window: Option<usize>,
    /// Where the labels come from: the recording's truth, or (in flight) the gate map
    /// projected into each frame with the drone pose (frames before the map's first gate
    /// are left out).
    #[arg(long, value_enum, default_value = "truth")]
    pub labels: LabelSource,
    /// With `--labels map`: where the weights infer runs see a gate (confidence at least
    /// 0.5) that the map does not hold within a cell, the frame's label keeps what they
    /// see, so a gate the map has not confirmed yet is not taught away.
    #[arg(long, action = clap::ArgAction::Set, default_value_t = true)]
    pub map_keeps_detections: bool,
    /// Reservoir size.
    #[arg(long, default_value_t = 200)]
    pub buffer: usize,
    /// Fill the replay memory first from this dataset or recording (what the starting
    /// weights were trained on), each sample with the starting model's outputs, so that
    /// DER++ and ER also rehearse what was learnt before the flight. Naive ignores it.
    #[arg(long)]
    pub memory_from: Option<PathBuf>,
    /// Compute budget: at most this many steps a second.
    #[arg(long, default_value_t = 2.0)]
    pub steps_per_s: f64,
    /// Threads of the learner (the rest of the machine stays with the stack).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Publish the weights every this many steps (with `--publish improved`: look every
    /// this many steps, publish if they beat the running weights).
    #[arg(long, default_value_t = 20)]
    pub publish_every: u64,
    #[arg(long, value_enum, default_value = "every")]
    pub publish: PublishRule,
    /// One labelled frame in this many goes to the held-out slice instead of training.
    #[arg(long, default_value_t = 10)]
    pub holdout_every: u64,
    /// Frames in the held-out slice (a reservoir of the stream).
    #[arg(long, default_value_t = 32)]
    pub holdout: usize,
    /// Keep the newest `--holdout` held-out frames instead of a sample of the whole
    /// stream, so that publishing judges the weights on the light of the moment.
    #[arg(long)]
    pub holdout_recent: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Let batch norm learn its statistics from the stream's batches (by default it
    /// keeps infer's running statistics: the newest frames of a stream are too few and
    /// too alike to normalise by).
    #[arg(long)]
    pub train_norms: bool,
    /// Take the loss's weights from this training configuration (config/train/*.toml,
    /// its `[loss]`), as the starting weights were trained [default: the paper's].
    #[arg(long)]
    pub loss_from: Option<PathBuf>,
    /// Checkpoint everything needed to resume (weights, optimiser, memory with its stored
    /// outputs, counters, generator) to FILE every `--checkpoint-every` steps and before
    /// each publication; a learner that finds FILE at its start resumes from it.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Steps between checkpoints [default: --publish-every].
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// Also write every published version to DIR/vNNNNNN.safetensors (to score a run
    /// afterwards on what infer was given).
    #[arg(long)]
    pub keep_published: Option<PathBuf>,
}

/// The widest gap between two poses a frame's pose is interpolated from.
const POSE_GAP_NS: u64 = 100_000_000;

pub fn run(args: &LearnerArgs) -> anyhow::Result<()> {
    // Before any pool starts: the learner's share of the cores.
    rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.max(1))
        .build_global()
        .with_context(|| format!("building the learner's pool of {} thread(s)", args.threads))?;
    if let Some(dir) = &args.keep_published {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let camera_model = args.model.load()?;
    let (bytes, model, config) = load_weights(args)?;
    let spec: GridSpec = config.grid;
    let mut learner = OnlineLearner::new(&model, bytes, online_config(args)?, now_ns())?;
    start_learning(&mut learner, args)?;
    let max_len = learner.weights_len() + 4096;

    let mut stage = Stage::open("learner", &args.common)?;
    let pencil_rx = SliceReceiver::<FrameHeader>::open(&stage.node, Stream::Pencil)?;
    let pose_rx = Receiver::<DronePose>::open(&stage.node, Stream::DronePose)?;
    let truth_rx = Receiver::<Truth>::open(&stage.node, Stream::Truth)?;
    let map_rx = Receiver::<GateMap>::open(&stage.node, Stream::Map)?;
    let weights_tx = SliceSender::<WeightsHeader>::open(&stage.node, Stream::Weights, max_len)?;
    let mut poses = DronePoses::new();
    let mut gates: Vec<GatePose> = Vec::new();
    let mut waiting_for_map = 0u64;
    let mut grid = vec![0f32; spec.len()];
    let period = Duration::from_secs_f64(1.0 / args.steps_per_s.max(1e-3));
    let mut next_step = Instant::now();
    let mut failed_checkpoints = 0u64;
    let ws = waitset()?;
    let frames = ws
        .attach_notification(&pencil_rx)
        .map_err(|e| anyhow!("attaching the pencil frames: {e:?}"))?;
    let _poses_in = ws
        .attach_notification(&pose_rx)
        .map_err(|e| anyhow!("attaching the drone poses: {e:?}"))?;
    let mut follow = Follow::upstream(&["pencil"]);
    let mut follow_gates = Follow::upstream(match args.labels {
        LabelSource::Truth => &["camera"],
        LabelSource::Map => &["mapper"],
    });
    event_loop(&mut stage, &ws, |stage, id| {
        // A restarted infer gets the current weights (history 1) at the next frame.
        weights_tx.update_connections()?;
        poses.drain(&pose_rx, stage)?;
        update_gates(
            args.labels,
            &truth_rx,
            &map_rx,
            &mut follow_gates,
            &mut gates,
        )?;
        stage.foreign_input(&mut follow_gates);
        if !id.has_event_from(&frames) {
            return Ok(());
        }
        let frame = pencil_rx.newest_followed(&mut follow)?;
        stage.foreign_input(&mut follow);
        let Some(frame) = frame else {
            return Ok(());
        };
        let started = now_ns();
        let h = *frame.user_header();
        stage.frame_in_followed(&mut follow, h.seq);
        // In flight, frames before the map's first gate have no labels worth the name
        // (every cell would say "no gate"): they are left out until it has one.
        if args.labels == LabelSource::Map && gates.is_empty() {
            waiting_for_map += 1;
            return Ok(());
        }
        if waiting_for_map > 0 {
            tracing::info!(
                "learner: the map has its first gate; {waiting_for_map} frames before it left out"
            );
            waiting_for_map = 0;
        }
        // The pencil frame comes after its pose from the file camera; from a flight
        // controller the pose after it may still be on its way, and the frame is not
        // worth waiting for: one without a pose is counted and left out.
        let drone = match poses.track().at_final(h.stamps.capture_ns, POSE_GAP_NS) {
            Ok(p) => drone_pose(&p),
            Err(e) => {
                stage.stats.no_pose += 1;
                tracing::debug!("learner: no drone pose for frame {}: {e}", h.seq);
                return Ok(());
            }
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
            &camera_model.camera,
            &camera_model.extrinsics,
            &drone,
            &gates,
            &camera_model.label,
        );
        spec.encode(
            &labels,
            camera_model.camera.width as usize,
            camera_model.camera.height as usize,
            &mut grid,
        )?;
        let image: Vec<f32> = frame.payload().iter().map(|&v| input_value(v)).collect();
        drop(frame);
        stage.frame_out(started, h.stamps.capture_ns);
        learner.offer(image, grid.clone())?;
        if !learner.ready() || Instant::now() < next_step {
            return Ok(());
        }
        next_step = Instant::now() + period;
        // Beats between the step's parts: a step slowed by a loaded machine is not a hang.
        let mut beat_failed = None;
        let report = learner.step_with(&mut || {
            if let Err(e) = stage.beat() {
                beat_failed.get_or_insert(e);
            }
        })?;
        if let Some(e) = beat_failed {
            return Err(e);
        }
        match &report.checkpoint_failed {
            Some(e) => {
                failed_checkpoints += 1;
                // The first failure and then one in ten: a full disk fails every time.
                if failed_checkpoints % 10 == 1 {
                    tracing::warn!(
                        "learner: checkpoint not written ({failed_checkpoints} so far): \
                         writing {e}; learning goes on, publications wait for a checkpoint"
                    );
                }
            }
            None if report.checkpointed && failed_checkpoints > 0 => {
                tracing::info!(
                    "learner: checkpoints written again after {failed_checkpoints} failed"
                );
                failed_checkpoints = 0;
            }
            None => {}
        }
        if let Some(((loss, ap), (running_loss, running_ap))) = report.withheld {
            tracing::debug!(
                "learner: held-out loss {loss:.4}, AP {ap:.3} not better than the running weights' {running_loss:.4}, {running_ap:.3}; not published"
            );
        }
        if let Some(p) = report.publication {
            publish(&p, &weights_tx, stage, args.keep_published.as_deref())?;
        }
        Ok(())
    })
}

/// The start weights as bytes and as the model the learner trains.
fn load_weights(args: &LearnerArgs) -> anyhow::Result<(Vec<u8>, TrainedModel, PencilNetConfig)> {
    let bytes = std::fs::read(&args.weights)
        .with_context(|| format!("reading the weights {}", args.weights.display()))?;
    let config = PencilNetConfig {
        bn_momentum: 0.01,
        ..PencilNetConfig::default()
    };
    let model = TrainedModel::from_safetensors(&bytes, config, &Device::Cpu)
        .with_context(|| format!("loading the weights {}", args.weights.display()))?;
    Ok((bytes, model, config))
}

/// What the stage would read at its start, read now: the camera model, the weights, the
/// loss file, and that the memory's folder is there.
pub fn check_inputs(args: &LearnerArgs) -> anyhow::Result<()> {
    args.model.load()?;
    load_weights(args)?;
    online_config(args)?;
    if let Some(dir) = &args.memory_from {
        anyhow::ensure!(
            dir.exists(),
            "--memory-from {}: no such folder",
            dir.display()
        );
    }
    Ok(())
}

/// The learner's settings from its flags, the loss from `--loss-from` (or the paper's).
fn online_config(args: &LearnerArgs) -> anyhow::Result<OnlineConfig> {
    let loss = match &args.loss_from {
        Some(path) => read_loss_weights(path)?,
        None => TrainConfig::default().loss,
    };
    tracing::info!(
        "learner: loss weights xy {} obj {} noobj {} distance {} orientation {} ({})",
        loss.xy,
        loss.obj,
        loss.noobj,
        loss.distance,
        loss.orientation,
        args.loss_from
            .as_ref()
            .map_or_else(|| "the paper's".to_string(), |p| p.display().to_string())
    );
    let method = match args.method {
        OnlineMethod::Derpp => MethodKind::DerPp,
        OnlineMethod::Er => MethodKind::Er,
        OnlineMethod::Naive => MethodKind::Naive,
    };
    Ok(OnlineConfig {
        method,
        batch: args.batch,
        window: args.window,
        buffer: args.buffer,
        lr: args.lr,
        publish_every: args.publish_every,
        publish: args.publish.into(),
        holdout_every: args.holdout_every,
        holdout: args.holdout,
        holdout_recent: args.holdout_recent,
        seed: args.seed,
        train_norms: args.train_norms,
        loss,
        checkpoint: args.checkpoint.clone(),
        checkpoint_every: args.checkpoint_every,
        keep_detections_above: (args.labels == LabelSource::Map && args.map_keeps_detections)
            // The confidence from which the map takes a detection.
            .then_some(MapConfig::default().min_confidence),
    })
}

/// Resumes from the checkpoint, or seeds the replay memory (`--memory-from`), and says which.
fn start_learning(learner: &mut OnlineLearner<'_>, args: &LearnerArgs) -> anyhow::Result<()> {
    // What a learner killed while writing its checkpoint left beside it.
    if let Some(path) = &args.checkpoint {
        match gatelight_dataset::sequence::remove_stale_temporaries(path) {
            Ok(0) => {}
            Ok(n) => tracing::info!(
                "learner: removed {n} unfinished checkpoint write(s) beside {}",
                path.display()
            ),
            Err(e) => tracing::warn!(
                "learner: looking for unfinished writes beside {}: {e}",
                path.display()
            ),
        }
    }
    let resumed = match learner.resume()? {
        Resumed::Fresh => false,
        Resumed::From {
            step,
            weights_version,
            window_frames,
        } => {
            let window_note =
                window_frames.map_or_else(String::new, |n| format!(", window {n} frames"));
            tracing::info!(
                "learner: resumed from {} at step {step}{window_note}, weights version {weights_version}",
                args.checkpoint
                    .as_deref()
                    .map_or_else(String::new, |p| p.display().to_string()),
            );
            true
        }
        Resumed::Rejected { reason, moved_to } => {
            tracing::error!(
                "learner: checkpoint not used ({reason}); moved to {}",
                moved_to.display()
            );
            false
        }
    };
    if !resumed && let Some(dir) = &args.memory_from {
        match learner.seed_memory(dir)? {
            Some((n, skipped)) => {
                for issue in &skipped {
                    tracing::warn!("learner: memory set: skipped {issue}");
                }
                tracing::info!(
                    "learner: memory seeded with {n} samples of {}",
                    dir.display()
                );
            }
            None => tracing::info!(
                "learner: {} keeps no memory; --memory-from ignored",
                learner.method_key()
            ),
        }
    }
    Ok(())
}

/// Sends a publication to infer, counts it, and keeps a copy when asked.
fn publish(
    p: &Publication,
    weights_tx: &SliceSender<WeightsHeader>,
    stage: &mut Stage,
    keep_published: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    let version = p.weights_version;
    let header = WeightsHeader {
        version: LAYOUT_VERSION,
        weights_version: version,
        generation: p.generation,
        length: p.bytes.len() as u64,
        checksum: fnv1a64(&p.bytes),
        step: p.step,
        validation_ap: p.validation_ap,
        validation_loss: p.validation_loss,
        ..WeightsHeader::default()
    };
    weights_tx.send_copy(header, &p.bytes)?;
    stage.stats.model_version = version;
    stage.stats.weights_published += 1;
    // At once, not at the next heartbeat: a learner killed in between would
    // leave the supervisor short of what it published.
    stage.beat()?;
    if let Some(dir) = keep_published {
        let path = published_path(dir, version);
        write_atomic(&path, &p.bytes)
            .with_context(|| format!("keeping the weights in {}", path.display()))?;
    }
    tracing::info!(
        "learner: published weights version {version} after {} steps (held-out loss {:.4}, AP {:.3})",
        p.step,
        p.validation_loss,
        p.validation_ap
    );
    Ok(())
}

/// The gates the frames are labelled with: the newest truth, or (in flight) the newest map.
fn update_gates(
    source: LabelSource,
    truth_rx: &Receiver<Truth>,
    map_rx: &Receiver<GateMap>,
    follow: &mut Follow,
    gates: &mut Vec<GatePose>,
) -> anyhow::Result<()> {
    let as_label = |(id, position, yaw): (u32, [f64; 3], f64)| GatePose {
        id,
        position: Vector3::from(position),
        yaw,
    };
    let latest: Option<Vec<GatePose>> = match source {
        LabelSource::Truth => truth_rx.newest_followed(follow)?.map(|t| {
            let gates = t.payload().filled().iter();
            gates.map(|g| as_label((g.id, g.position, g.yaw))).collect()
        }),
        LabelSource::Map => map_rx.newest_followed(follow)?.map(|m| {
            let gates = m.payload().filled().iter();
            gates.map(|g| as_label((g.id, g.position, g.yaw))).collect()
        }),
    };
    if let Some(latest) = latest {
        *gates = latest;
    }
    Ok(())
}
