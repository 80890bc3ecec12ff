//! The online learner: learns from a stream of labelled frames while the stack flies,
//! and says when its weights are worth publishing. The learner stage is a loop around
//! it (receive a frame, label it, offer it, step within the compute budget, send what it
//! publishes); the unit tests drive it without processes.
//!
//! - One labelled frame in `holdout_every` goes to the held-out slice (a reservoir of the
//!   stream, or its newest frames) and is never trained on.
//! - The others are the current batch: spread evenly over the frames since the last step,
//!   or (with a window) drawn at random from the newest `window` frames, so that a step
//!   sees seconds of the flight and a frame serves several steps.
//! - A step is the method's (DER++, ER or naive fine-tuning): its replay joins the
//!   batch, and the batch goes to its memory afterwards.
//! - Every `publish_every` steps the weights are judged on the held-out slice (gate loss
//!   and AP) and published by the rule: always, or only when they beat the weights infer
//!   runs on the slice as it is now.
//! - A checkpoint (weights, optimiser, every memory, counters) is written every
//!   `checkpoint_every` steps and before each publication, so that a learner killed
//!   between the two resumes past the version it published, never below it.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use candle_core::Tensor;
use gatelight_dataset::collection::{Dataset, DatasetError};
use gatelight_network::inference::InferenceNet;
use gatelight_network::spec::PencilNetConfig;
use gatelight_network::weights::{WeightsError, to_safetensors};
use thiserror::Error;

use crate::checkpoint::{self, CheckpointError, CheckpointMeta};
use crate::data::SampleSet;
use crate::loss::{CELL, LossWeights, gate_loss_grad};
use crate::methods::{Memory, MemoryBuffer, MethodKind, MethodParams, build};
use crate::metrics::MetricsBuilder;
use crate::optim::Schedule;
use crate::train::{
    Batch, Joined, Method, Stepper, TrainConfig, TrainedModel, step_groups, stepper,
};

/// When a candidate replaces the weights infer runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PublishRule {
    /// Every `publish_every` steps.
    Every,
    /// When the held-out slice's loss is lower than that of the weights infer runs,
    /// both measured on the slice as it is now (it changes with the stream, so a loss
    /// remembered from an earlier publication would compare two different sets).
    Improved,
    /// As `Improved`, by the held-out slice's AP (higher than the running weights').
    ImprovedAp,
}

impl PublishRule {
    /// Whether a candidate with held-out `(loss, AP)` replaces the running weights,
    /// whose figures on the same slice are `running` (`None`: not measured, as `Every`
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

/// How the learner learns; the stage's flags.
#[derive(Debug, Clone)]
pub struct OnlineConfig {
    /// DER++, ER or naive fine-tuning.
    pub method: MethodKind,
    /// Frames per step.
    pub batch: usize,
    /// Keep the newest N training frames and draw each batch from them at random.
    pub window: Option<usize>,
    /// Replay memory size.
    pub buffer: usize,
    pub lr: f64,
    pub publish_every: u64,
    pub publish: PublishRule,
    /// One labelled frame in this many is held out.
    pub holdout_every: u64,
    /// Frames in the held-out slice.
    pub holdout: usize,
    /// The held-out slice keeps the newest frames instead of a sample of the stream.
    pub holdout_recent: bool,
    pub seed: u64,
    /// Batch norm learns its statistics from the stream (by default it keeps the
    /// starting weights' running statistics).
    pub train_norms: bool,
    pub loss: LossWeights,
    /// Where to checkpoint and resume from.
    pub checkpoint: Option<PathBuf>,
    /// Steps between checkpoints [default: `publish_every`].
    pub checkpoint_every: Option<u64>,
    /// Labels that may leave gates out (a gate map that has not confirmed every gate
    /// yet): a cell where the deployed weights see a gate with at least this confidence,
    /// and no labelled gate is within a cell of it, takes their output as its label, so
    /// that a gate the labels do not hold yet is neither taught away nor scored as false.
    pub keep_detections_above: Option<f32>,
}

#[derive(Debug, Error)]
pub enum OnlineError {
    #[error(transparent)]
    Learning(#[from] crate::error::Error),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("opening the memory set {path}: {source}", path = path.display())]
    MemorySet { path: PathBuf, source: DatasetError },
    #[error("{what} of {got} values, the network takes {expected}")]
    Size {
        what: &'static str,
        got: usize,
        expected: usize,
    },
}

// Candle and weights errors are `learning`'s own variants; one path for both.
impl From<candle_core::Error> for OnlineError {
    fn from(e: candle_core::Error) -> Self {
        Self::Learning(e.into())
    }
}
impl From<WeightsError> for OnlineError {
    fn from(e: WeightsError) -> Self {
        Self::Learning(e.into())
    }
}

/// Where a frame offered to the learner went.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Offered {
    HeldOut,
    ForTraining,
}

/// What became of a checkpoint found at the start.
#[derive(Debug)]
pub enum Resumed {
    /// No checkpoint configured, or none there yet.
    Fresh,
    /// Resumed at `step` with weights version `weights_version`.
    From {
        step: u64,
        weights_version: u64,
        window_frames: Option<usize>,
    },
    /// It did not fit (another method, a damaged file): moved aside to `moved_to`; the
    /// learner starts again from its weights.
    Rejected { reason: String, moved_to: PathBuf },
}

/// Weights to send to infer.
#[derive(Debug, Clone)]
pub struct Publication {
    pub weights_version: u64,
    /// The publisher's generation: a resumed learner publishes the next version of the
    /// same generation.
    pub generation: u64,
    pub step: u64,
    pub validation_loss: f64,
    pub validation_ap: f64,
    /// safetensors bytes.
    pub bytes: Vec<u8>,
}

/// What one step did.
#[derive(Debug, Default)]
pub struct StepReport {
    pub step: u64,
    pub publication: Option<Publication>,
    /// Judged and not published: the candidate's and the running weights' held-out
    /// `(loss, AP)`.
    pub withheld: Option<((f64, f64), (f64, f64))>,
    pub checkpointed: bool,
    /// The checkpoint due could not be written (a full disk): the learner goes on, the
    /// old checkpoint stays as it was, and a publication of this step waits for a
    /// checkpoint that holds (a learner resumed from the older one would publish its
    /// version again).
    pub checkpoint_failed: Option<CheckpointError>,
}

/// Where `seen` (a network's output grid, `[rows, cols, 5]`, confidence first) has a
/// gate with at least `threshold` confidence, and `labels` has no gate in that cell or
/// the eight around it, the cell's label becomes `seen`'s: labels that may leave gates
/// out keep what the network sees instead of teaching it away. Returns the cells kept.
pub fn keep_unlabelled_detections(
    labels: &mut [f32],
    seen: &[f32],
    cols: usize,
    threshold: f32,
) -> usize {
    let cols = cols.max(1);
    let rows = labels.len() / CELL / cols;
    if rows == 0 || seen.len() != labels.len() {
        return 0;
    }
    let labelled = |r: usize, c: usize, labels: &[f32]| {
        (r.saturating_sub(1)..=(r + 1).min(rows - 1)).any(|rr| {
            (c.saturating_sub(1)..=(c + 1).min(cols - 1))
                .any(|cc| labels[(rr * cols + cc) * CELL] > 0.0)
        })
    };
    let mut keep = Vec::new();
    for r in 0..rows {
        for c in 0..cols {
            let i = (r * cols + c) * CELL;
            if seen[i] >= threshold && !labelled(r, c, labels) {
                keep.push(i);
            }
        }
    }
    for &i in &keep {
        labels[i..i + CELL].copy_from_slice(&seen[i..i + CELL]);
    }
    keep.len()
}

/// Frames kept between two steps without a window, the batch is spread over.
const RECENT_FRAMES: usize = 64;

/// The memories' names in a checkpoint.
const REPLAY: &str = "replay";
const HOLDOUT: &str = "holdout";
const WINDOW: &str = "window";

/// The online learner over a model it trains (borrowed: candle's stepper holds it).
pub struct OnlineLearner<'m> {
    config: OnlineConfig,
    net: PencilNetConfig,
    train: TrainConfig,
    stepper: Box<dyn Stepper + 'm>,
    method: Box<dyn Method>,
    progress: CheckpointMeta,
    held_out: MemoryBuffer,
    window: Option<MemoryBuffer>,
    recent: VecDeque<(Vec<f32>, Vec<f32>)>,
    images: Vec<f32>,
    grids: Vec<f32>,
    joined: Joined,
    /// The weights infer runs: the starting ones, the resumed ones, or the last published.
    deployed: Vec<u8>,
    /// `deployed` ready to run, for `keep_detections_above` (built when first needed).
    deployed_net: Option<InferenceNet>,
    weights_len: usize,
}

impl<'m> OnlineLearner<'m> {
    /// A learner that starts from `model`, whose safetensors bytes `start` are what infer
    /// runs now; `generation` tells this learner's publications from an earlier one's.
    pub fn new(
        model: &'m TrainedModel,
        start: Vec<u8>,
        config: OnlineConfig,
        generation: u64,
    ) -> Result<Self, OnlineError> {
        let net = model.config;
        let train = TrainConfig {
            loss: config.loss,
            batch_size: config.batch,
            schedule: Schedule {
                steps: vec![(0, config.lr)],
            },
            seed: config.seed,
            freeze_norms: !config.train_norms,
            ..TrainConfig::default()
        };
        let stepper = stepper(model, &train)?;
        let params = MethodParams {
            buffer: config.buffer,
            ..MethodParams::default()
        };
        let method = build(config.method, &params, config.batch, config.seed);
        let progress = CheckpointMeta {
            format: checkpoint::FORMAT.into(),
            method: config.method.key().into(),
            step: 0,
            weights_version: 0,
            generation,
            frames: 0,
            published_loss: None,
            memories: Default::default(),
            sequence: None,
        };
        let held_out = MemoryBuffer::new(config.holdout.max(1), config.seed ^ 0x4E1D);
        let window = config
            .window
            .map(|n| MemoryBuffer::new(n.max(config.batch).max(1), config.seed ^ 0x5EED_B47C));
        let weights_len = to_safetensors(&stepper.snapshot()?)?.len();
        Ok(Self {
            config,
            net,
            train,
            stepper,
            method,
            progress,
            held_out,
            window,
            recent: VecDeque::with_capacity(RECENT_FRAMES),
            images: Vec::new(),
            grids: Vec::new(),
            joined: Joined::default(),
            deployed: start,
            deployed_net: None,
            weights_len,
        })
    }

    /// Resumes from the configured checkpoint when there is one. One that does not fit
    /// is moved aside (`.bad`, kept for a look) and the learner starts afresh.
    pub fn resume(&mut self) -> Result<Resumed, OnlineError> {
        let Some(path) = self.config.checkpoint.clone().filter(|p| p.exists()) else {
            return Ok(Resumed::Fresh);
        };
        match self.restore(&path) {
            Ok(()) => {
                self.deployed = to_safetensors(&self.stepper.snapshot()?)?;
                self.deployed_net = None;
                Ok(Resumed::From {
                    step: self.progress.step,
                    weights_version: self.progress.weights_version,
                    window_frames: self.window.as_ref().map(|w| w.reservoir().items().len()),
                })
            }
            Err(e) => {
                let moved_to = path.with_extension("bad");
                let _ = std::fs::rename(&path, &moved_to);
                Ok(Resumed::Rejected {
                    reason: e.to_string(),
                    moved_to,
                })
            }
        }
    }

    fn restore(&mut self, path: &Path) -> Result<(), OnlineError> {
        let mut ck = checkpoint::load(path)?;
        let invalid = |message: String| CheckpointError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        if ck.meta.method != self.progress.method {
            return Err(invalid(format!(
                "it is a checkpoint of {}, this learner runs {}",
                ck.meta.method, self.progress.method
            ))
            .into());
        }
        let replay = ck.memories.remove(REPLAY);
        if self.method.memory().is_some() != replay.is_some() {
            return Err(invalid("its replay memory does not match the method's".into()).into());
        }
        self.stepper.restore(&ck.weights)?;
        self.stepper.restore_optimiser(&ck.optimiser)?;
        if let (Some(m), Some(saved)) = (self.method.memory_mut(), replay) {
            *m = saved;
        }
        if let Some(h) = ck.memories.remove(HOLDOUT) {
            self.held_out = h;
        }
        if let (Some(w), Some(saved)) = (self.window.as_mut(), ck.memories.remove(WINDOW)) {
            *w = saved;
        }
        self.progress = ck.meta;
        Ok(())
    }

    /// Fills the replay memory with up to `buffer` samples of the dataset or recording
    /// `dir` (chosen at random, seeded), each with the outputs of the weights infer runs,
    /// so that the replay also rehearses what was learnt before the flight. Returns how
    /// many, or `None` for a method that keeps no memory. Bad frames are skipped and
    /// returned as messages.
    pub fn seed_memory(&mut self, dir: &Path) -> Result<Option<(usize, Vec<String>)>, OnlineError> {
        use rand::SeedableRng;
        use rand::seq::SliceRandom;
        let Some(memory) = self.method.memory_mut() else {
            return Ok(None);
        };
        let ds = Dataset::open(dir).map_err(|source| OnlineError::MemorySet {
            path: dir.to_path_buf(),
            source,
        })?;
        let mut refs = ds.all_frames();
        refs.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(
            self.config.seed ^ 0x3E3,
        ));
        refs.truncate(self.config.buffer);
        let config = PencilNetConfig::default();
        let mut skipped = Vec::new();
        let set = SampleSet::load(&ds, &refs, config.grid, &mut skipped);
        let mut net = InferenceNet::from_safetensors(&self.deployed, &config)?;
        let mut outputs = vec![0f32; config.grid.len()];
        for i in 0..set.len() {
            let (image, labels) = set.batch_values(&[i]);
            net.forward(&image, &mut outputs)?;
            memory.offer(Memory {
                image,
                labels,
                outputs: outputs.clone(),
            });
        }
        Ok(Some((
            set.len(),
            skipped.iter().map(ToString::to_string).collect(),
        )))
    }

    /// A labelled frame: `image` the network's input, `labels` its label grid.
    pub fn offer(&mut self, image: Vec<f32>, labels: Vec<f32>) -> Result<Offered, OnlineError> {
        let g = self.net.grid;
        let (pixels, cells) = (g.width * g.height, g.len());
        for (what, got, expected) in [
            ("image", image.len(), pixels),
            ("label grid", labels.len(), cells),
        ] {
            if got != expected {
                return Err(OnlineError::Size {
                    what,
                    got,
                    expected,
                });
            }
        }
        let mut labels = labels;
        if let Some(threshold) = self.config.keep_detections_above {
            let net = match &mut self.deployed_net {
                Some(net) => net,
                None => self
                    .deployed_net
                    .insert(InferenceNet::from_safetensors(&self.deployed, &self.net)?),
            };
            let mut seen = vec![0f32; cells];
            net.forward(&image, &mut seen)?;
            keep_unlabelled_detections(&mut labels, &seen, g.cols, threshold);
        }
        self.progress.frames += 1;
        let sample = Memory {
            image,
            labels,
            outputs: Vec::new(),
        };
        if self.progress.frames % self.config.holdout_every.max(2) == 0 {
            if self.config.holdout_recent {
                self.held_out.offer_newest(sample);
            } else {
                self.held_out.offer(sample);
            }
            return Ok(Offered::HeldOut);
        }
        match self.window.as_mut() {
            Some(w) => {
                w.offer_newest(sample);
            }
            None => {
                if self.recent.len() == RECENT_FRAMES {
                    self.recent.pop_front();
                }
                self.recent.push_back((sample.image, sample.labels));
            }
        }
        Ok(Offered::ForTraining)
    }

    /// Whether there are frames enough for a step.
    pub fn ready(&self) -> bool {
        let available = self
            .window
            .as_ref()
            .map_or(self.recent.len(), |w| w.reservoir().items().len());
        available >= self.config.batch
    }

    /// One step on the current batch; judges, publishes and checkpoints when due.
    pub fn step(&mut self) -> Result<StepReport, OnlineError> {
        self.step_with(&mut || {})
    }

    /// [`step`](Self::step), calling `between` after each of its parts (the update, each
    /// judgement, the checkpoint): a stage beats its heartbeat there, so that its
    /// supervisor tells a step slowed by a loaded machine from a hung one part by part.
    pub fn step_with(&mut self, between: &mut dyn FnMut()) -> Result<StepReport, OnlineError> {
        let spec = self.net.grid;
        self.images.clear();
        self.grids.clear();
        if let Some(w) = self.window.as_mut() {
            let drawn = w.draw(self.config.batch);
            self.images.extend_from_slice(&drawn.images);
            self.grids.extend_from_slice(&drawn.labels);
        } else {
            for (im, g) in spread(&self.recent, self.config.batch) {
                self.images.extend_from_slice(im);
                self.grids.extend_from_slice(g);
            }
            self.recent.clear();
        }
        let indices: Vec<usize> = (0..self.grids.len() / spec.len()).collect();
        let batch = Batch {
            images: &self.images,
            grids: &self.grids,
            indices: &indices,
        };
        let terms = self.method.terms(&batch)?;
        let groups = step_groups(&self.images, &self.grids, &terms, &mut self.joined)?;
        self.stepper.step(&groups, self.config.lr)?;
        between();
        self.method
            .after_step(&batch, &self.stepper.outputs()[..self.grids.len()])?;
        self.progress.step += 1;
        let step = self.progress.step;
        let mut report = StepReport {
            step,
            ..StepReport::default()
        };
        let publish_due = step % self.config.publish_every.max(1) == 0;
        let checkpoint_every = self
            .config
            .checkpoint_every
            .unwrap_or(self.config.publish_every)
            .max(1);
        let checkpoint_due = self.config.checkpoint.is_some() && step % checkpoint_every == 0;
        if !(publish_due || checkpoint_due) {
            return Ok(report);
        }
        let snapshot = self.stepper.snapshot()?;
        let before = (self.progress.weights_version, self.progress.published_loss);
        if publish_due {
            let bytes = to_safetensors(&snapshot)?;
            let candidate = self.validate(&bytes)?;
            between();
            let running = match self.config.publish {
                PublishRule::Every => None,
                PublishRule::Improved | PublishRule::ImprovedAp => {
                    let running = self.validate(&self.deployed)?;
                    between();
                    Some(running)
                }
            };
            if self.config.publish.publishes(candidate, running) {
                if candidate.0.is_finite() {
                    self.progress.published_loss = Some(candidate.0);
                }
                self.progress.weights_version += 1;
                report.publication = Some(Publication {
                    weights_version: self.progress.weights_version,
                    generation: self.progress.generation,
                    step,
                    validation_loss: candidate.0,
                    validation_ap: candidate.1,
                    bytes,
                });
            } else {
                report.withheld = Some((candidate, running.unwrap_or((f64::NAN, f64::NAN))));
            }
        }
        if checkpoint_due || report.publication.is_some() {
            let saved = self.save_checkpoint(&snapshot);
            between();
            match saved {
                Ok(()) => report.checkpointed = self.config.checkpoint.is_some(),
                Err(OnlineError::Checkpoint(e)) => {
                    if report.publication.take().is_some() {
                        (self.progress.weights_version, self.progress.published_loss) = before;
                    }
                    report.checkpoint_failed = Some(e);
                }
                Err(e) => return Err(e),
            }
        }
        if let Some(p) = &report.publication {
            self.deployed.clone_from(&p.bytes);
            self.deployed_net = None;
        }
        Ok(report)
    }

    fn save_checkpoint(&self, snapshot: &[(String, Tensor)]) -> Result<(), OnlineError> {
        let Some(path) = &self.config.checkpoint else {
            return Ok(());
        };
        let mut memories = vec![(HOLDOUT, &self.held_out)];
        if let Some(m) = self.method.memory() {
            memories.push((REPLAY, m));
        }
        if let Some(w) = &self.window {
            memories.push((WINDOW, w));
        }
        checkpoint::save(
            path,
            &self.progress,
            snapshot,
            &self.stepper.optimiser_state()?,
            &memories,
        )?;
        Ok(())
    }

    /// The eval-mode gate loss and AP of `weights` on the held-out slice (NaN and 0 while
    /// it is empty: nothing is an improvement then).
    fn validate(&self, weights: &[u8]) -> Result<(f64, f64), OnlineError> {
        let held_out = self.held_out.reservoir().items();
        if held_out.is_empty() {
            return Ok((f64::NAN, 0.0));
        }
        let mut net = InferenceNet::from_safetensors(weights, &self.net)?;
        let spec = self.net.grid;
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
            total += gate_loss_grad(
                &out,
                grid,
                None,
                spec.cols,
                &self.train.loss,
                0.0,
                &mut grad,
            );
            metrics.add(&out, grid);
        }
        Ok((total / held_out.len() as f64, metrics.finish().ap))
    }

    /// Where the learner stands (step, frames, the last published version).
    pub fn progress(&self) -> &CheckpointMeta {
        &self.progress
    }

    /// The size of a weights file of this network, for the weights service's slots.
    pub fn weights_len(&self) -> usize {
        self.weights_len
    }

    /// The method's key (`derpp`, `er`, `naive`).
    pub fn method_key(&self) -> &str {
        &self.progress.method
    }

    /// The held-out slice's frames.
    #[cfg(test)]
    fn held_out(&self) -> &[Memory] {
        self.held_out.reservoir().items()
    }

    /// The sizes of the memories a checkpoint holds, by name.
    #[cfg(test)]
    fn memory_sizes(&self) -> std::collections::BTreeMap<&'static str, usize> {
        let mut out =
            std::collections::BTreeMap::from([(HOLDOUT, self.held_out.reservoir().items().len())]);
        if let Some(m) = self.method.memory() {
            out.insert(REPLAY, m.reservoir().items().len());
        }
        if let Some(w) = &self.window {
            out.insert(WINDOW, w.reservoir().items().len());
        }
        out
    }
}

/// Where a run keeps published version `version` (the learner stage's
/// `--keep-published DIR`), to be scored afterwards on what infer was given.
pub fn published_path(dir: &Path, version: u64) -> PathBuf {
    dir.join(format!("v{version:06}.safetensors"))
}

/// `k` items spread evenly over `recent`, oldest first (all of them if fewer).
fn spread<T>(recent: &VecDeque<T>, k: usize) -> impl Iterator<Item = &T> {
    let n = recent.len();
    let k = k.min(n);
    (0..k).map(move |i| &recent[i * n / k.max(1)])
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use rand::{Rng, SeedableRng};
    use std::collections::BTreeMap;

    fn model() -> TrainedModel {
        TrainedModel::new(PencilNetConfig::default(), 3, &Device::Cpu).unwrap()
    }

    /// A learner starting from `m`'s own weights.
    fn learner<'m>(
        m: &'m TrainedModel,
        method: MethodKind,
        dir: &Path,
        generation: u64,
    ) -> OnlineLearner<'m> {
        OnlineLearner::new(
            m,
            m.to_safetensors().unwrap(),
            config(method, dir),
            generation,
        )
        .unwrap()
    }

    fn config(method: MethodKind, dir: &Path) -> OnlineConfig {
        OnlineConfig {
            method,
            batch: 2,
            window: None,
            buffer: 8,
            lr: 1e-3,
            publish_every: 2,
            publish: PublishRule::Every,
            holdout_every: 3,
            holdout: 4,
            holdout_recent: false,
            seed: 5,
            train_norms: false,
            loss: LossWeights::default(),
            checkpoint: Some(dir.join("learner.ckpt")),
            checkpoint_every: None,
            keep_detections_above: None,
        }
    }

    /// Seeded frames: a random image and one gate in a random cell.
    fn frames(n: usize, seed: u64) -> Vec<(Vec<f32>, Vec<f32>)> {
        let g = PencilNetConfig::default().grid;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let image = (0..g.width * g.height).map(|_| rng.random()).collect();
                let mut labels = vec![0f32; g.len()];
                let cell = rng.random_range(0..g.rows * g.cols);
                labels[cell * 5..cell * 5 + 5].copy_from_slice(&[1.0, 0.5, 0.5, 3.0, 0.1]);
                (image, labels)
            })
            .collect()
    }

    /// Offers `frames` and steps whenever a batch is there; returns the reports.
    fn fly(learner: &mut OnlineLearner<'_>, frames: Vec<(Vec<f32>, Vec<f32>)>) -> Vec<StepReport> {
        let mut reports = Vec::new();
        for (image, labels) in frames {
            learner.offer(image, labels).unwrap();
            if learner.ready() {
                reports.push(learner.step().unwrap());
            }
        }
        reports
    }

    #[test]
    fn a_gate_the_labels_leave_out_keeps_what_the_network_sees() {
        // A 3 x 4 grid: the labels hold one gate at (0, 0); the network sees it one cell
        // off at (0, 1), a second gate at (2, 3) and a weak one at (2, 0).
        let cols = 4;
        let at = |r: usize, c: usize| (r * cols + c) * CELL;
        let mut labels = vec![0f32; 3 * cols * CELL];
        labels[at(0, 0)..at(0, 0) + CELL].copy_from_slice(&[1.0, 0.5, 0.5, 3.0, 0.1]);
        let mut seen = vec![0f32; labels.len()];
        seen[at(0, 1)..at(0, 1) + CELL].copy_from_slice(&[0.9, 0.4, 0.6, 3.2, 0.1]);
        seen[at(2, 3)..at(2, 3) + CELL].copy_from_slice(&[0.8, 0.3, 0.7, 6.0, -0.2]);
        seen[at(2, 0)..at(2, 0) + CELL].copy_from_slice(&[0.3, 0.5, 0.5, 2.0, 0.0]);
        let before = labels.clone();
        assert_eq!(keep_unlabelled_detections(&mut labels, &seen, cols, 0.5), 1);
        assert_eq!(
            &labels[at(2, 3)..at(2, 3) + CELL],
            &seen[at(2, 3)..at(2, 3) + CELL]
        );
        for i in (0..labels.len()).filter(|i| !(at(2, 3)..at(2, 3) + CELL).contains(i)) {
            assert_eq!(labels[i], before[i], "value {i} changed");
        }
    }

    #[test]
    fn a_learner_that_keeps_detections_labels_with_the_deployed_weights() {
        // With an empty label grid and a threshold no output can miss, every cell takes
        // the deployed weights' output; without it the labels stay empty.
        let tmp = tempfile::tempdir().unwrap();
        let model = model();
        let mut config = config(MethodKind::Naive, tmp.path());
        config.holdout_every = 1000;
        config.keep_detections_above = Some(f32::MIN);
        let start = || model.to_safetensors().unwrap();
        let mut learner = OnlineLearner::new(&model, start(), config.clone(), 1).unwrap();
        let (image, labels) = frames(1, 5).remove(0);
        let empty = vec![0f32; labels.len()];
        learner.offer(image.clone(), empty.clone()).unwrap();
        let kept = learner.recent.back().unwrap().1.clone();
        let mut net = InferenceNet::from_safetensors(&learner.deployed, &learner.net).unwrap();
        let mut seen = vec![0f32; labels.len()];
        net.forward(&image, &mut seen).unwrap();
        assert_eq!(kept, seen);
        config.keep_detections_above = None;
        let mut learner = OnlineLearner::new(&model, start(), config, 1).unwrap();
        learner.offer(image, empty.clone()).unwrap();
        assert_eq!(learner.recent.back().unwrap().1, empty);
    }

    #[test]
    fn one_frame_in_n_is_held_out_and_never_trained_on() {
        let tmp = tempfile::tempdir().unwrap();
        let m = model();
        let mut l = learner(&m, MethodKind::Naive, tmp.path(), 1);
        let got: Vec<Offered> = frames(6, 1)
            .into_iter()
            .map(|(i, g)| l.offer(i, g).unwrap())
            .collect();
        use Offered::*;
        assert_eq!(
            got,
            [
                ForTraining,
                ForTraining,
                HeldOut,
                ForTraining,
                ForTraining,
                HeldOut
            ]
        );
        assert_eq!(l.held_out().len(), 2);
        assert_eq!(l.progress().frames, 6);
        let e = l.offer(vec![0.0; 3], vec![0.0; 60]).unwrap_err();
        assert!(e.to_string().contains("image of 3 values"), "{e}");
    }

    /// A checkpoint that cannot be written (here: its folder is a file) fails no step;
    /// the publication due waits, its version unused, until a checkpoint holds again.
    #[test]
    fn a_checkpoint_that_cannot_be_written_holds_back_the_publication_not_the_learning() {
        let tmp = tempfile::tempdir().unwrap();
        let m = model();
        let blocked = tmp.path().join("not-a-folder");
        std::fs::write(&blocked, b"a file").unwrap();
        let mut l = learner(&m, MethodKind::DerPp, &blocked, 11);
        let reports = fly(&mut l, frames(6, 2));
        assert_eq!(reports.len(), 2, "4 training frames, batch 2");
        let failed = reports[1]
            .checkpoint_failed
            .as_ref()
            .expect("the checkpoint failed");
        assert!(
            failed.to_string().contains("not-a-folder/learner.ckpt"),
            "{failed}"
        );
        assert!(
            reports
                .iter()
                .all(|r| r.publication.is_none() && !r.checkpointed)
        );
        assert_eq!((l.progress().step, l.progress().weights_version), (2, 0));
        // The disk has room again: the next publication is version 1.
        std::fs::remove_file(&blocked).unwrap();
        std::fs::create_dir(&blocked).unwrap();
        let reports = fly(&mut l, frames(5, 3));
        let p = reports.last().unwrap();
        assert!(p.checkpointed && p.checkpoint_failed.is_none());
        assert_eq!(p.publication.as_ref().map(|p| p.weights_version), Some(1));
    }

    #[test]
    fn publications_come_every_n_steps_checkpointed_and_a_resume_goes_on_past_them() {
        let tmp = tempfile::tempdir().unwrap();
        let m = model();
        let start = m.to_safetensors().unwrap();
        let mut l = learner(&m, MethodKind::DerPp, tmp.path(), 11);
        assert!(matches!(l.resume().unwrap(), Resumed::Fresh));
        let reports = fly(&mut l, frames(12, 2));
        assert_eq!(reports.len(), 4, "8 training frames, batch 2");
        let published: Vec<(u64, u64)> = reports
            .iter()
            .filter_map(|r| r.publication.as_ref().map(|p| (p.step, p.weights_version)))
            .collect();
        assert_eq!(published, [(2, 1), (4, 2)]);
        let p = reports[3].publication.as_ref().unwrap();
        assert_eq!(p.generation, 11);
        assert!(p.validation_loss.is_finite() && p.bytes != start);
        assert!(reports[3].checkpointed && tmp.path().join("learner.ckpt").exists());
        assert_eq!(l.memory_sizes()[REPLAY], 8);

        // A new learner (the stage restarted) resumes past version 2 of the same generation.
        let m2 = model();
        let mut again = OnlineLearner::new(
            &m2,
            start.clone(),
            config(MethodKind::DerPp, tmp.path()),
            99,
        )
        .unwrap();
        match again.resume().unwrap() {
            Resumed::From {
                step,
                weights_version,
                ..
            } => assert_eq!((step, weights_version), (4, 2)),
            other => panic!("{other:?}"),
        }
        // As at the checkpoint, step 4 at frame 11: the 12th frame came after it.
        assert_eq!(again.progress().frames, 11);
        assert_eq!(
            again.memory_sizes(),
            BTreeMap::from([(HOLDOUT, 3), (REPLAY, 8)])
        );
        let next = fly(&mut again, frames(6, 3));
        let p = next.iter().find_map(|r| r.publication.as_ref()).unwrap();
        assert_eq!((p.step, p.weights_version, p.generation), (6, 3, 11));
    }

    #[test]
    fn the_same_seed_and_frames_give_the_same_weights() {
        let run = || {
            let tmp = tempfile::tempdir().unwrap();
            let m = model();
            let mut l = learner(&m, MethodKind::Er, tmp.path(), 1);
            fly(&mut l, frames(12, 4))
                .into_iter()
                .filter_map(|r| r.publication)
                .map(|p| p.bytes)
                .collect::<Vec<_>>()
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn a_checkpoint_of_another_method_is_moved_aside() {
        let tmp = tempfile::tempdir().unwrap();
        let m = model();
        let mut naive = learner(&m, MethodKind::Naive, tmp.path(), 1);
        fly(&mut naive, frames(6, 5));
        let mut derpp = learner(&m, MethodKind::DerPp, tmp.path(), 1);
        match derpp.resume().unwrap() {
            Resumed::Rejected { reason, moved_to } => {
                assert!(reason.contains("checkpoint of naive"), "{reason}");
                assert!(moved_to.exists());
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(derpp.progress().step, 0);
        assert!(!tmp.path().join("learner.ckpt").exists());
    }

    #[test]
    fn weights_no_better_than_the_running_ones_are_withheld() {
        let tmp = tempfile::tempdir().unwrap();
        let m = model();
        let mut c = config(MethodKind::Naive, tmp.path());
        // No step changes the weights: the candidate ties the running weights.
        c.lr = 0.0;
        c.publish = PublishRule::Improved;
        c.checkpoint = None;
        let mut l = OnlineLearner::new(&m, m.to_safetensors().unwrap(), c, 1).unwrap();
        let reports = fly(&mut l, frames(12, 6));
        assert!(
            reports
                .iter()
                .all(|r| r.publication.is_none() && !r.checkpointed)
        );
        let ((loss, _), (running, _)) = reports[1].withheld.unwrap();
        assert_eq!(loss, running);
    }

    #[test]
    fn each_publish_rule_judges_by_its_own_figure() {
        let (candidate, running) = ((0.5, 0.40), Some((0.6, 0.45)));
        assert!(PublishRule::Every.publishes(candidate, running));
        // Lower loss but lower AP: `Improved` takes it, `ImprovedAp` does not.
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
