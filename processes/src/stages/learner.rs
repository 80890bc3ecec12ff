//! The learner stage: learns from the stream while the stack runs. Each pencil frame gets
//! its label grid from the truth and the drone pose of its frame (in flight: the map);
//! the newest frames form the current batch, a reservoir of the stream feeds the replay,
//! DER++ (or ER, or naive fine-tuning) steps run under a budget of steps per second, and
//! every N steps the weights go out on the weights service for infer to swap in.

use gatelight_network::spec::input_value;
use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use candle_core::Device;
use clap::{Args, ValueEnum};
use gatelight_dataset::collection::Dataset;
use gatelight_dataset::sequence::write_atomic;
use gatelight_ipc::messages::{
    DronePose, FrameHeader, GateMap, LAYOUT_VERSION, Truth, WeightsHeader, fnv1a64, now_ns,
};
use gatelight_ipc::{Receiver, SliceReceiver, SliceSender, Stream};
use gatelight_learning::checkpoint::{self, CheckpointMeta};
use gatelight_learning::data::SampleSet;
use gatelight_learning::loss::gate_loss_grad;
use gatelight_learning::methods::{Memory, MemoryBuffer, MethodKind, MethodParams, build};
use gatelight_learning::metrics::MetricsBuilder;
use gatelight_learning::optim::Schedule;
use gatelight_learning::train::{
    Batch, Joined, Method, Stepper, TrainConfig, TrainableModel, step_groups, stepper,
};
use gatelight_network::inference::InferenceNet;
use gatelight_network::spec::PencilNetConfig;
use gatelight_network::weights::to_safetensors;
use gatelight_vision::grid::GridSpec;
use gatelight_vision::labels::{GatePose, label_frame};
use nalgebra::Vector3;

use super::{CameraModelArgs, DronePoses, Stage, StageCommon, drone_pose, event_loop, waitset};
use crate::commands::train::read_loss_weights;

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

impl PublishRule {
    /// Whether a candidate with held-out `(loss, AP)` replaces the running weights,
    /// whose figures on the same slice are `running` (`None`: not measured, as `every`
    /// needs none).
    pub fn publishes(self, candidate: (f64, f64), running: Option<(f64, f64)>) -> bool {
        match (self, running) {
            (Self::Every, _) => true,
            (Self::Improved, Some((loss, _))) => candidate.0 < loss,
            (Self::ImprovedAp, Some((_, ap))) => candidate.1 > ap,
            // Nothing to compare with: the running weights were not measured.
            (Self::Improved | Self::ImprovedAp, None) => true,
        }
    }
}

/// Frames kept between two steps, the batch is spread over.
const RECENT_FRAMES: usize = 64;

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

/// Offers up to `count` samples of `dir` (chosen at random, seeded) to `memory`, each
/// with the outputs of the model in `weights`; returns how many.
fn seed_memory(
    memory: &mut MemoryBuffer,
    dir: &std::path::Path,
    weights: &[u8],
    count: usize,
    seed: u64,
) -> anyhow::Result<usize> {
    use rand::SeedableRng;
    use rand::seq::SliceRandom;
    let ds =
        Dataset::open(dir).with_context(|| format!("opening the memory set {}", dir.display()))?;
    let mut refs = ds.all_frames();
    refs.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x3E3));
    refs.truncate(count);
    let config = PencilNetConfig::default();
    let mut skipped = Vec::new();
    let set = SampleSet::load(&ds, &refs, config.grid, &mut skipped);
    for issue in &skipped {
        tracing::warn!("learner: memory set: skipped {issue}");
    }
    let mut net = InferenceNet::from_safetensors(weights, &config)?;
    let mut logits = vec![0f32; config.grid.len()];
    for i in 0..set.len() {
        let (image, labels) = set.batch_values(&[i]);
        net.forward(&image, &mut logits)?;
        memory.offer(Memory {
            image,
            labels,
            logits: logits.clone(),
        });
    }
    Ok(set.len())
}

/// `k` items spread evenly over `recent`, oldest first (all of them if fewer).
fn spread<T>(recent: &VecDeque<T>, k: usize) -> impl Iterator<Item = &T> {
    let n = recent.len();
    let k = k.min(n);
    (0..k).map(move |i| &recent[i * n / k.max(1)])
}

/// The eval-mode gate loss and AP of `weights` on the held-out slice (NaN and 0 while
/// it is empty: nothing is an improvement then).
fn validate(
    weights: &[u8],
    config: &PencilNetConfig,
    held_out: &[Memory],
    loss: &gatelight_learning::loss::LossWeights,
) -> anyhow::Result<(f64, f64)> {
    if held_out.is_empty() {
        return Ok((f64::NAN, 0.0));
    }
    let mut net = InferenceNet::from_safetensors(weights, config)?;
    let spec = config.grid;
    let mut out = vec![0f32; spec.len()];
    let mut grad = vec![0f32; spec.len()];
    let mut metrics = MetricsBuilder::new(spec);
    let mut total = 0.0;
    for Memory {
        image,
        labels: grid,
        ..
    } in held_out
    {
        net.forward(image, &mut out)?;
        total += gate_loss_grad(&out, grid, None, spec.cols, loss, 0.0, &mut grad);
        metrics.add(&out, grid);
    }
    Ok((total / held_out.len() as f64, metrics.finish().ap))
}

/// Restores the stepper and the method from a checkpoint of the same method.
fn resume(
    path: &std::path::Path,
    method_key: &str,
    stepper: &mut dyn Stepper,
    method: &mut dyn Method,
) -> anyhow::Result<(CheckpointMeta, BTreeMap<String, MemoryBuffer>)> {
    let mut ck = checkpoint::load(path)?;
    anyhow::ensure!(
        ck.meta.method == method_key,
        "it is a checkpoint of {}, this learner runs {method_key}",
        ck.meta.method
    );
    stepper.restore(&ck.weights)?;
    stepper.restore_optimiser(&ck.optimiser)?;
    match (method.memory_mut(), ck.memories.remove(REPLAY)) {
        (Some(m), Some(saved)) => *m = saved,
        (None, None) => {}
        _ => anyhow::bail!("its replay memory does not match the method's"),
    }
    Ok((ck.meta, ck.memories))
}

/// The memories' names in a checkpoint.
const REPLAY: &str = "replay";
const HOLDOUT: &str = "holdout";
const WINDOW: &str = "window";

/// Where `--keep-published` puts version `version`.
pub fn published_path(dir: &std::path::Path, version: u64) -> PathBuf {
    dir.join(format!("v{version:06}.safetensors"))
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
    let bytes = std::fs::read(&args.weights)
        .with_context(|| format!("reading the weights {}", args.weights.display()))?;
    let config = PencilNetConfig {
        bn_momentum: 0.01,
        ..PencilNetConfig::default()
    };
    let spec: GridSpec = config.grid;
    let model = TrainableModel::from_safetensors(&bytes, config, &Device::Cpu)
        .with_context(|| format!("loading the weights {}", args.weights.display()))?;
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
    let train = TrainConfig {
        loss,
        batch_size: args.batch,
        schedule: Schedule {
            steps: vec![(0, args.lr)],
        },
        seed: args.seed,
        freeze_norms: !args.train_norms,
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
    let method_key = args
        .method
        .to_possible_value()
        .map_or_else(String::new, |v| v.get_name().to_string());
    // Where the learner stands: what a checkpoint holds besides the tensors.
    let mut progress = CheckpointMeta {
        format: checkpoint::FORMAT.into(),
        method: method_key.clone(),
        step: 0,
        weights_version: 0,
        generation: now_ns(),
        frames: 0,
        published_loss: None,
        memories: Default::default(),
    };
    // The held-out slice: a reservoir of the stream's frames never trained on.
    let mut held_out = MemoryBuffer::new(args.holdout.max(1), args.seed ^ 0x4E1D);
    // `--window`: the newest training frames, each step's batch drawn from them.
    let mut window = args
        .window
        .map(|n| MemoryBuffer::new(n.max(args.batch).max(1), args.seed ^ 0x5EED_B47C));
    let mut resumed = false;
    if let Some(path) = args.checkpoint.as_deref().filter(|p| p.exists()) {
        match resume(path, &method_key, steps_run.as_mut(), method.as_mut()) {
            Ok((meta, mut memories)) => {
                progress = meta;
                if let Some(h) = memories.remove(HOLDOUT) {
                    held_out = h;
                }
                if let (Some(w), Some(saved)) = (window.as_mut(), memories.remove(WINDOW)) {
                    *w = saved;
                }
                resumed = true;
                let window_note = window.as_ref().map_or_else(String::new, |w| {
                    format!(", window {} frames", w.reservoir().items().len())
                });
                tracing::info!(
                    "learner: resumed from {} at step {}{window_note}, weights version {}",
                    path.display(),
                    progress.step,
                    progress.weights_version
                );
            }
            Err(e) => {
                // Kept for a look; the learner starts again from its weights.
                let bad = path.with_extension("bad");
                let _ = std::fs::rename(path, &bad);
                tracing::error!(
                    "learner: checkpoint not used ({e:#}); moved to {}",
                    bad.display()
                );
            }
        }
    }
    if !resumed && let Some(dir) = &args.memory_from {
        match method.memory_mut() {
            Some(memory) => {
                let n = seed_memory(memory, dir, &bytes, args.buffer, args.seed)?;
                tracing::info!(
                    "learner: memory seeded with {n} samples of {}",
                    dir.display()
                );
            }
            None => tracing::info!("learner: {method_key} keeps no memory; --memory-from ignored"),
        }
    }
    let current = to_safetensors(&steps_run.snapshot()?)?;
    let max_len = current.len() + 4096;
    // The weights infer runs, for `--publish improved`: the starting ones, or after a
    // resume the ones resumed with (the last checkpoint's, normally a publication's).
    let mut deployed = if resumed { current } else { bytes };
    let checkpoint_every = args.checkpoint_every.unwrap_or(args.publish_every).max(1);

    let mut stage = Stage::open("learner", &args.common)?;
    let pencil_rx = SliceReceiver::<FrameHeader>::open(&stage.node, Stream::Pencil)?;
    let pose_rx = Receiver::<DronePose>::open(&stage.node, Stream::DronePose)?;
    let truth_rx = Receiver::<Truth>::open(&stage.node, Stream::Truth)?;
    let map_rx = Receiver::<GateMap>::open(&stage.node, Stream::Map)?;
    let weights_tx = SliceSender::<WeightsHeader>::open(&stage.node, Stream::Weights, max_len)?;
    let mut poses = DronePoses::new();
    let mut gates: Vec<GatePose> = Vec::new();
    let mut waiting_for_map = 0u64;
    let mut recent: VecDeque<(Vec<f32>, Vec<f32>)> = VecDeque::with_capacity(RECENT_FRAMES);
    let (mut images, mut grids) = (Vec::new(), Vec::new());
    let mut joined = Joined::default();
    let mut grid = vec![0f32; spec.len()];
    let period = Duration::from_secs_f64(1.0 / args.steps_per_s.max(1e-3));
    let mut next_step = Instant::now();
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
        poses.drain(&pose_rx, stage)?;
        let as_label = |id: u32, position: [f64; 3], yaw: f64| GatePose {
            id,
            position: Vector3::from(position),
            yaw,
        };
        match args.labels {
            LabelSource::Truth => {
                if let (Some(t), _) = truth_rx.latest()? {
                    let t = t.payload();
                    gates = t
                        .filled()
                        .iter()
                        .map(|g| as_label(g.id, g.position, g.yaw))
                        .collect();
                }
            }
            LabelSource::Map => {
                if let (Some(m), _) = map_rx.latest()? {
                    gates = m
                        .payload()
                        .filled()
                        .iter()
                        .map(|g| as_label(g.id, g.position, g.yaw))
                        .collect();
                }
            }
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
        progress.frames += 1;
        stage.frame_out(started, h.stamps.capture_ns);
        let sample = Memory {
            image,
            labels: grid.clone(),
            logits: Vec::new(),
        };
        if progress.frames % args.holdout_every.max(2) == 0 {
            if args.holdout_recent {
                held_out.offer_newest(sample);
            } else {
                held_out.offer(sample);
            }
            return Ok(());
        }
        match window.as_mut() {
            Some(w) => {
                w.offer_newest(sample);
            }
            None => {
                if recent.len() == RECENT_FRAMES {
                    recent.pop_front();
                }
                recent.push_back((sample.image, sample.labels));
            }
        }
        let available = window
            .as_ref()
            .map_or(recent.len(), |w| w.reservoir().items().len());
        if available < args.batch || Instant::now() < next_step {
            return Ok(());
        }
        next_step = Instant::now() + period;
        images.clear();
        grids.clear();
        if let Some(w) = window.as_mut() {
            let drawn = w.draw(args.batch);
            images.extend_from_slice(&drawn.images);
            grids.extend_from_slice(&drawn.labels);
        } else {
            for (im, g) in spread(&recent, args.batch) {
                images.extend_from_slice(im);
                grids.extend_from_slice(g);
            }
            recent.clear();
        }
        let indices: Vec<usize> = (0..grids.len() / spec.len()).collect();
        let batch = Batch {
            images: &images,
            grids: &grids,
            indices: &indices,
        };
        let terms = method.terms(&batch)?;
        let groups = step_groups(&images, &grids, &terms, &mut joined)?;
        steps_run.step(&groups, args.lr)?;
        method.after_step(&batch, &steps_run.outputs()[..grids.len()])?;
        progress.step += 1;
        let steps = progress.step;
        let publish_due = steps % args.publish_every.max(1) == 0;
        let checkpoint_due = args.checkpoint.is_some() && steps % checkpoint_every == 0;
        if !(publish_due || checkpoint_due) {
            return Ok(());
        }
        let snapshot = steps_run.snapshot()?;
        let mut publication = None;
        if publish_due {
            let bytes = to_safetensors(&snapshot)?;
            let (validation_loss, validation_ap) =
                validate(&bytes, &config, held_out.reservoir().items(), &train.loss)?;
            let running = match args.publish {
                PublishRule::Every => None,
                PublishRule::Improved | PublishRule::ImprovedAp => Some(validate(
                    &deployed,
                    &config,
                    held_out.reservoir().items(),
                    &train.loss,
                )?),
            };
            if args
                .publish
                .publishes((validation_loss, validation_ap), running)
            {
                if validation_loss.is_finite() {
                    progress.published_loss = Some(validation_loss);
                }
                progress.weights_version += 1;
                let header = WeightsHeader {
                    version: LAYOUT_VERSION,
                    weights_version: progress.weights_version,
                    generation: progress.generation,
                    length: bytes.len() as u64,
                    checksum: fnv1a64(&bytes),
                    step: steps,
                    validation_ap,
                    validation_loss,
                    ..WeightsHeader::default()
                };
                publication = Some((header, bytes));
            } else {
                let (loss, ap) = running.unwrap_or((f64::NAN, f64::NAN));
                tracing::debug!(
                    "learner: held-out loss {validation_loss:.4}, AP {validation_ap:.3} not better than the running weights' {loss:.4}, {ap:.3}; not published"
                );
            }
        }
        // A publication is checkpointed before it is sent: a learner killed in between
        // then resumes past its version, never below it (infer refuses a version of its
        // generation that is not newer than the one it runs).
        if (checkpoint_due || publication.is_some())
            && let Some(path) = &args.checkpoint
        {
            let mut memories = vec![(HOLDOUT, &held_out)];
            if let Some(m) = method.memory() {
                memories.push((REPLAY, m));
            }
            if let Some(w) = &window {
                memories.push((WINDOW, w));
            }
            checkpoint::save(
                path,
                &progress,
                &snapshot,
                &steps_run.optimiser_state()?,
                &memories,
            )?;
        }
        if let Some((header, bytes)) = publication {
            let version = header.weights_version;
            weights_tx.send_copy(header, &bytes)?;
            stage.stats.model_version = version;
            stage.stats.weights_published += 1;
            // At once, not at the next heartbeat: a learner killed in between would
            // leave the supervisor short of what it published.
            stage.beat()?;
            if let Some(dir) = &args.keep_published {
                let path = published_path(dir, version);
                write_atomic(&path, &bytes)
                    .with_context(|| format!("keeping the weights in {}", path.display()))?;
            }
            tracing::info!(
                "learner: published weights version {version} after {steps} steps (held-out loss {:.4}, AP {:.3})",
                header.validation_loss,
                header.validation_ap
            );
            deployed = bytes;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_publish_rule_judges_by_its_own_figure() {
        let (candidate, running) = ((0.5, 0.40), Some((0.6, 0.45)));
        assert!(PublishRule::Every.publishes(candidate, running));
        // Lower loss but lower AP: `improved` takes it, `improved-ap` does not.
        assert!(PublishRule::Improved.publishes(candidate, running));
        assert!(!PublishRule::ImprovedAp.publishes(candidate, running));
        let (candidate, running) = ((0.7, 0.50), Some((0.6, 0.45)));
        assert!(!PublishRule::Improved.publishes(candidate, running));
        assert!(PublishRule::ImprovedAp.publishes(candidate, running));
        // A tie is no improvement.
        assert!(!PublishRule::ImprovedAp.publishes((0.6, 0.45), running));
        assert!(!PublishRule::Improved.publishes((0.6, 0.45), running));
    }

    #[test]
    fn a_batch_spreads_over_the_frames_since_the_last_step() {
        let recent: VecDeque<u32> = (0..15).collect();
        assert_eq!(
            spread(&recent, 5).copied().collect::<Vec<_>>(),
            [0, 3, 6, 9, 12]
        );
        let few: VecDeque<u32> = (0..3).collect();
        assert_eq!(spread(&few, 8).copied().collect::<Vec<_>>(), [0, 1, 2]);
        assert_eq!(spread(&VecDeque::<u32>::new(), 4).count(), 0);
    }
}
