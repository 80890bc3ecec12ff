//! Offline training: Adam with the authors' L2 penalty, a step schedule, seeded shuffling,
//! early stopping on a validation set with the best weights restored.
//!
//! A continual-learning method plugs in through [`Method`]: it can add loss terms
//! (distillation, replay), see every batch after the step (to fill a buffer) and hear
//! when a task starts, without a copy of this loop.

use gatelight_network::spec::normalise_input;
use std::ops::Range;

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use gatelight_network::inference::InferenceNet;
use gatelight_network::reference::ReferenceNet;
use gatelight_network::spec::PencilNetConfig;
use gatelight_network::training::TrainingNet;
use gatelight_network::weights::{named_tensors, to_safetensors};
use gatelight_vision::grid::GridSpec;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::data::SampleSet;
use crate::loss::{LossWeights, gate_loss, gate_loss_grad, gate_loss_with_indicator, mse_grad};
use crate::metrics::{Metrics, MetricsBuilder};
use crate::optim::{Adam, AdamConfig, FlatAdam, OptimiserState, Schedule};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub max_epochs: usize,
    /// Epochs without a better validation loss before stopping.
    pub patience: usize,
    pub batch_size: usize,
    pub schedule: Schedule,
    /// Keras's L2 regulariser on conv and dense kernels and biases (added to the loss).
    pub l2: f64,
    pub loss: LossWeights,
    pub adam: AdamConfig,
    pub seed: u64,
    /// Mirror each training sample left-right with probability 1/2 (image and labels:
    /// columns reversed, `cx -> 1 - cx`, orientation negated). Not in the paper; off by
    /// default.
    #[serde(default)]
    pub hflip: bool,
    /// What early stopping keeps: the lowest validation loss (the paper) or the highest
    /// validation AP.
    #[serde(default)]
    pub select: Selection,
    /// Batch norm normalises with its running statistics and keeps them (inference's
    /// network is the one trained): for online learning from small, correlated batches.
    #[serde(default)]
    pub freeze_norms: bool,
    /// Validate and keep an exponential moving average of the weights (Polyak
    /// averaging, updated after every step with this decay, batch-norm statistics
    /// included) instead of the weights of the last step. Not in the paper; off by default.
    #[serde(default)]
    pub ema_decay: Option<f64>,
}

/// The criterion of early stopping and of the weights kept.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Selection {
    #[default]
    Loss,
    Ap,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            max_epochs: 100,
            patience: 5,
            batch_size: 32,
            schedule: Schedule::authors(),
            l2: 2e-4,
            loss: LossWeights::default(),
            adam: AdamConfig::default(),
            seed: 0,
            hflip: false,
            select: Selection::Loss,
            freeze_norms: false,
            ema_decay: None,
        }
    }
}

/// An exponential moving average of every tensor of the model: `a = d a + (1 - d) w`.
struct WeightAverage {
    decay: f32,
    tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
    device: Device,
}

impl WeightAverage {
    fn new(decay: f64, start: &[(String, Tensor)]) -> Result<Self> {
        if !(0.0..1.0).contains(&decay) {
            candle_core::bail!("ema_decay {decay} is not within [0, 1)");
        }
        let tensors = start
            .iter()
            .map(|(n, t)| Ok((n.clone(), t.dims().to_vec(), t.flatten_all()?.to_vec1()?)))
            .collect::<Result<_>>()?;
        Ok(Self {
            decay: decay as f32,
            tensors,
            device: start
                .first()
                .map_or(Device::Cpu, |(_, t)| t.device().clone()),
        })
    }

    fn update(&mut self, now: &[(String, Tensor)]) -> Result<()> {
        let d = self.decay;
        for ((name, _, a), (n, t)) in self.tensors.iter_mut().zip(now) {
            if name != n {
                candle_core::bail!("weights changed order: {name} against {n}");
            }
            for (a, w) in a.iter_mut().zip(t.flatten_all()?.to_vec1::<f32>()?) {
                *a = d * *a + (1.0 - d) * w;
            }
        }
        Ok(())
    }

    fn snapshot(&self) -> Result<Vec<(String, Tensor)>> {
        self.tensors
            .iter()
            .map(|(n, dims, v)| {
                Ok((
                    n.clone(),
                    Tensor::from_slice(v, dims.as_slice(), &self.device)?,
                ))
            })
            .collect()
    }
}

/// A training batch as a method sees it: images `[n, H, W]` in [0, 1] and label grids
/// `[n, rows, cols, 5]`, flat.
pub struct Batch<'a> {
    pub images: &'a [f32],
    pub grids: &'a [f32],
    /// Indices into the training set.
    pub indices: &'a [usize],
}

/// What replayed samples are trained towards.
pub enum ReplayTarget {
    /// Label grids, under the gate loss (ER, DER++'s second term).
    Labels(Vec<f32>),
    /// Stored outputs, under the mean squared difference (DER's logit replay).
    Outputs(Vec<f32>),
}

/// Samples a method adds to a step.
pub struct Replay {
    pub images: Vec<f32>,
    pub target: ReplayTarget,
    pub weight: f64,
    /// Joined to the current batch: one forward pass, one set of batch statistics and
    /// one mean loss over both (ER; needs `Labels`, and the weight of the current batch).
    /// Otherwise the samples get their own forward pass (DER, DER++).
    pub joined: bool,
}

/// Further terms on the current batch (distillation).
pub enum CurrentTerm {
    /// The gate loss towards `target` (`[n, rows, cols, 5]`) with `indicator`
    /// (`[n, rows, cols]`) as the object indicator (PredKD).
    Gate {
        target: Vec<f32>,
        indicator: Option<Vec<f32>>,
        weight: f64,
    },
    /// The mean squared difference of block `block`'s output to `target` (FeatKD).
    Features {
        block: usize,
        target: Vec<f32>,
        weight: f64,
    },
}

/// What a method adds to one step.
#[derive(Default)]
pub struct StepTerms {
    pub current: Vec<CurrentTerm>,
    pub replays: Vec<Replay>,
}

/// Hooks of a continual-learning method; the defaults are plain fine-tuning.
pub trait Method {
    /// Called before training on task `task` (0-based) starts, with the model as the
    /// previous task left it (distillation takes its teacher here).
    fn start_task(&mut self, _task: usize, _model: &TrainableModel) -> Result<()> {
        Ok(())
    }
    /// Extra terms and replayed samples for this step.
    fn terms(&mut self, _batch: &Batch<'_>) -> Result<StepTerms> {
        Ok(StepTerms::default())
    }
    /// Called after the update with the batch's train-mode outputs of this step's
    /// forward pass (before the update), to offer the batch to a replay buffer.
    fn after_step(&mut self, _batch: &Batch<'_>, _outputs: &[f32]) -> Result<()> {
        Ok(())
    }
    /// The rehearsal memory, for methods that keep one (what a checkpoint must hold).
    fn memory(&self) -> Option<&crate::methods::MemoryBuffer> {
        None
    }
    fn memory_mut(&mut self) -> Option<&mut crate::methods::MemoryBuffer> {
        None
    }
}

/// Plain training (offline, or naive fine-tuning).
pub struct Plain;
impl Method for Plain {}

/// What one group of a step is trained towards.
pub enum Objective<'a> {
    /// The gate loss against label grids; `indicator` (`n * rows * cols`) replaces the
    /// labels' confidence as the object indicator.
    Gate {
        target: &'a [f32],
        indicator: Option<&'a [f32]>,
        weight: f64,
    },
    /// The mean squared difference to stored outputs.
    Match { target: &'a [f32], weight: f64 },
    /// The mean squared difference of block `block`'s output (`[n, C, H, W]`) to
    /// `target`.
    Features {
        block: usize,
        target: &'a [f32],
        weight: f64,
    },
}

/// Images that go through the network together (one set of batch statistics), and what
/// they are trained towards.
pub struct Group<'a> {
    pub images: &'a [f32],
    pub objectives: Vec<Objective<'a>>,
}

/// One optimisation step at a time: forward passes of every group, the gradient of all
/// their objectives, the L2 penalty, Adam.
pub trait Stepper {
    /// Returns the weighted loss of the objectives (without the L2 penalty).
    fn step(&mut self, groups: &[Group<'_>], lr: f64) -> Result<f64>;
    /// Train-mode outputs of the last step, groups in order, `[n, rows, cols, 5]`.
    fn outputs(&self) -> &[f32];
    fn snapshot(&self) -> Result<Vec<(String, Tensor)>>;
    fn restore(&mut self, snapshot: &[(String, Tensor)]) -> Result<()>;
    /// The optimiser's step count and moments (for a checkpoint).
    fn optimiser_state(&self) -> Result<OptimiserState>;
    fn restore_optimiser(&mut self, state: &OptimiserState) -> Result<()>;
}

/// The fast path on the CPU ([`CpuStepper`]), candle's autograd elsewhere.
pub fn stepper<'m>(
    model: &'m TrainableModel,
    config: &TrainConfig,
) -> Result<Box<dyn Stepper + 'm>> {
    if model.device.is_cpu() {
        Ok(Box::new(CpuStepper::new(model, config)?))
    } else {
        Ok(Box::new(CandleStepper::new(model, config)?))
    }
}

/// Tensors the optimiser updates: everything but the batch-norm running statistics.
fn is_trainable(name: &str) -> bool {
    !name.contains("running_")
}

/// Tensors under the L2 penalty: conv and dense kernels and biases.
fn is_regularised(name: &str) -> bool {
    name.contains("conv.") || name.starts_with("dense.")
}

fn msg(e: impl std::fmt::Display) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

/// Training on the CPU with the hand-written passes of [`TrainingNet`] and a flat Adam.
pub struct CpuStepper {
    main: Lane,
    /// Copies of the network for the groups beside the first (see [`Self::step`]), made
    /// at the first step that has them.
    beside: Vec<Lane>,
    parallel_groups: bool,
    config: PencilNetConfig,
    adam: FlatAdam,
    trainable: Vec<Range<usize>>,
    regularised: Vec<Range<usize>>,
    l2: f32,
    loss: LossWeights,
    cols: usize,
}

/// Groups of a step that run side by side, each on its own copy of the network. On two
/// cores two beat one after the other (DER++'s step 2.87x the plain one against 3.00x,
/// docs/BENCHMARKS.md); three were no faster (2.84x) for another copy's buffers.
const SIDE_BY_SIDE: usize = 2;

/// A network with the gradient buffers of its loss terms: what one group's pass needs.
struct Lane {
    net: TrainingNet,
    d_out: Vec<f32>,
    d_features: Vec<Vec<f32>>,
    /// The outputs of its groups this step (the main lane's: every group's, in order).
    outputs: Vec<f32>,
}

impl CpuStepper {
    pub fn new(model: &TrainableModel, config: &TrainConfig) -> Result<Self> {
        let net = TrainingNet::from_tensors(&model.snapshot()?, &model.config).map_err(msg)?;
        let ranges = |keep: fn(&str) -> bool| {
            net.slots()
                .iter()
                .filter(|s| keep(&s.name))
                .map(|s| s.range.clone())
                .collect()
        };
        let (trainable, regularised) = (ranges(is_trainable), ranges(is_regularised));
        let g = model.config.grid;
        let mut net = net;
        net.set_frozen_norms(config.freeze_norms);
        Ok(Self {
            adam: FlatAdam::new(net.params().len(), config.adam),
            main: Lane::new(net),
            beside: Vec::new(),
            parallel_groups: true,
            config: model.config,
            trainable,
            regularised,
            l2: config.l2 as f32,
            loss: config.loss,
            cols: g.cols,
        })
    }

    /// Whether a step of several groups runs its first two side by side (the default;
    /// see [`Self::step`]). Off: one after the other, as the tests compare.
    pub fn set_parallel_groups(&mut self, on: bool) {
        self.parallel_groups = on;
    }

    fn max_side_by_side(&self) -> usize {
        if self.parallel_groups && rayon::current_num_threads() >= 2 {
            SIDE_BY_SIDE
        } else {
            1
        }
    }

    /// The gradients the last step applied (its L2 term included), laid out as
    /// [`TrainingNet::params`].
    pub fn gradients(&self) -> &[f32] {
        self.main.net.grads()
    }
}

impl Lane {
    fn new(net: TrainingNet) -> Self {
        Self {
            net,
            d_out: Vec::new(),
            d_features: Vec::new(),
            outputs: Vec::new(),
        }
    }

    /// Forward and backward pass of one group, its gradients added to the net's
    /// (`first`: starts them from zero) and its outputs to the lane's. Returns the
    /// group's weighted loss.
    fn pass(&mut self, g: &Group<'_>, first: bool, loss: &LossWeights, cols: usize) -> Result<f64> {
        self.net.forward_train(&[g.images]).map_err(msg)?;
        let out = self.net.outputs();
        self.outputs.extend_from_slice(out);
        self.d_out.clear();
        self.d_out.resize(out.len(), 0.0);
        let d = &mut self.d_out[..];
        let mut used = vec![false; self.d_features.len()];
        let mut total = 0.0;
        for o in &g.objectives {
            if let Objective::Gate { target, .. } | Objective::Match { target, .. } = *o
                && target.len() != out.len()
            {
                candle_core::bail!(
                    "a target of {} values for a group of {} outputs",
                    target.len(),
                    out.len()
                );
            }
            total += match *o {
                Objective::Gate {
                    target,
                    indicator,
                    weight,
                } => weight * gate_loss_grad(out, target, indicator, cols, loss, weight, d),
                Objective::Match { target, weight } => weight * mse_grad(out, target, weight, d),
                Objective::Features {
                    block,
                    target,
                    weight,
                } => {
                    let feats = self.net.features(block);
                    if feats.is_empty() {
                        candle_core::bail!("PencilNet has no block {block}");
                    }
                    if target.len() != feats.len() {
                        candle_core::bail!(
                            "block {block}'s target has {} values, the features {}",
                            target.len(),
                            feats.len()
                        );
                    }
                    if self.d_features.len() <= block {
                        self.d_features.resize(block + 1, Vec::new());
                        used.resize(block + 1, false);
                    }
                    let df = &mut self.d_features[block];
                    if !used[block] {
                        df.clear();
                        df.resize(feats.len(), 0.0);
                        used[block] = true;
                    }
                    weight * mse_grad(feats, target, weight, df)
                }
            };
        }
        let d_features: Vec<Option<&[f32]>> = self
            .d_features
            .iter()
            .zip(&used)
            .map(|(d, &u)| u.then_some(d.as_slice()))
            .collect();
        self.net
            .backward_with_features(&self.d_out, &d_features, !first)
            .map_err(msg)?;
        Ok(total)
    }
}

impl Stepper for CpuStepper {
    /// One group at a time, each with its own batch statistics: the function of one
    /// pass over all of them, with the buffers (and the cache) of one group. With two
    /// threads or more, the first [`SIDE_BY_SIDE`] groups (DER++'s batch and its first
    /// replay) run side by side on copies of the network, which fills the parts of a
    /// pass that one group cannot spread over the threads; the copies' gradients and
    /// batch statistics are then added in the order one pass after the other would add
    /// them.
    fn step(&mut self, groups: &[Group<'_>], lr: f64) -> Result<f64> {
        self.main.outputs.clear();
        let (loss, cols) = (self.loss, self.cols);
        let mut total = 0.0;
        let mut done = 0;
        let side_by_side = groups.len().min(self.max_side_by_side());
        if side_by_side >= 2 {
            let mut beside = std::mem::take(&mut self.beside);
            while beside.len() < side_by_side - 1 {
                beside.push(Lane::new(
                    TrainingNet::from_tensors(&self.main.net.to_tensors()?, &self.config)
                        .map_err(msg)?,
                ));
            }
            for lane in &mut beside {
                lane.net.copy_state_from(&self.main.net);
                lane.outputs.clear();
            }
            let main = &mut self.main;
            let (a, rest) = rayon::join(
                || main.pass(&groups[0], true, &loss, cols),
                || {
                    beside
                        .par_iter_mut()
                        .zip(&groups[1..side_by_side])
                        .map(|(lane, g)| lane.pass(g, true, &loss, cols))
                        .collect::<Vec<Result<f64>>>()
                },
            );
            total += a?;
            for (lane, r) in beside.iter().zip(rest) {
                total += r?;
                self.main.net.absorb_pass(&lane.net);
                self.main.outputs.extend_from_slice(&lane.outputs);
            }
            self.beside = beside;
            done = side_by_side;
        }
        for (i, g) in groups.iter().enumerate().skip(done) {
            total += self.main.pass(g, i == 0, &loss, cols)?;
        }
        let (params, grads) = self.main.net.params_and_grads_mut();
        if self.l2 > 0.0 {
            // Keras's coupled L2: the gradient of l2 * sum(w^2).
            for r in &self.regularised {
                for i in r.clone() {
                    grads[i] += 2.0 * self.l2 * params[i];
                }
            }
        }
        self.adam.apply(params, grads, &self.trainable, lr);
        Ok(total)
    }

    fn outputs(&self) -> &[f32] {
        &self.main.outputs
    }

    fn snapshot(&self) -> Result<Vec<(String, Tensor)>> {
        self.main.net.to_tensors()
    }

    fn restore(&mut self, snapshot: &[(String, Tensor)]) -> Result<()> {
        self.main.net.load_tensors(snapshot).map_err(msg)
    }

    fn optimiser_state(&self) -> Result<OptimiserState> {
        Ok(self.adam.state())
    }

    fn restore_optimiser(&mut self, state: &OptimiserState) -> Result<()> {
        self.adam.restore(state).map_err(msg)
    }
}

/// Training through candle's autograd on the model's own variables (the CUDA path).
pub struct CandleStepper<'m> {
    model: &'m TrainableModel,
    adam: Adam,
    regularised: Vec<Var>,
    l2: f64,
    loss: LossWeights,
    outputs: Vec<f32>,
    train_mode: bool,
}

impl<'m> CandleStepper<'m> {
    pub fn new(model: &'m TrainableModel, config: &TrainConfig) -> Result<Self> {
        Ok(Self {
            adam: Adam::new(model.trainable()?, config.adam, config.schedule.lr_at(0))?,
            regularised: model.regularised()?,
            model,
            l2: config.l2,
            loss: config.loss,
            outputs: Vec::new(),
            train_mode: !config.freeze_norms,
        })
    }
}

impl Stepper for CandleStepper<'_> {
    fn step(&mut self, groups: &[Group<'_>], lr: f64) -> Result<f64> {
        let m = self.model;
        let g = m.config.grid;
        let dev = &m.device;
        self.outputs.clear();
        let mut loss = Tensor::zeros((), DType::F32, dev)?;
        for group in groups {
            let n = group.images.len() / (g.width * g.height);
            let x = Tensor::from_slice(group.images, (n, 1, g.height, g.width), dev)?;
            let keep = group
                .objectives
                .iter()
                .any(|o| matches!(o, Objective::Features { .. }));
            let features = m.net.forward_features(&x, self.train_mode, keep)?;
            let out = features.output;
            for o in &group.objectives {
                let term = match *o {
                    Objective::Gate {
                        target,
                        indicator,
                        weight,
                    } => {
                        let t = Tensor::from_slice(target, (n, g.rows, g.cols, 5), dev)?;
                        let l = match indicator {
                            None => gate_loss(&out, &t, &self.loss)?,
                            Some(i) => {
                                let i = Tensor::from_slice(i, (n, g.rows, g.cols), dev)?;
                                gate_loss_with_indicator(&out, &t, &i, &self.loss)?
                            }
                        };
                        (l * weight)?
                    }
                    Objective::Match { target, weight } => {
                        let t = Tensor::from_slice(target, out.shape(), dev)?;
                        ((&out - t)?.sqr()?.mean_all()? * weight)?
                    }
                    Objective::Features {
                        block,
                        target,
                        weight,
                    } => {
                        let f = features.blocks.get(block).ok_or_else(|| {
                            candle_core::Error::Msg(format!("PencilNet has no block {block}"))
                        })?;
                        let t = Tensor::from_slice(target, f.shape(), dev)?;
                        ((f - t)?.sqr()?.mean_all()? * weight)?
                    }
                };
                loss = (loss + term)?;
            }
            self.outputs.extend(out.flatten_all()?.to_vec1::<f32>()?);
        }
        let task = loss.to_scalar::<f32>()? as f64;
        if self.l2 > 0.0 {
            let mut penalty = Tensor::zeros((), DType::F32, dev)?;
            for v in &self.regularised {
                penalty = (penalty + v.as_tensor().sqr()?.sum_all()?)?;
            }
            loss = (loss + (penalty * self.l2)?)?;
        }
        self.adam.set_learning_rate(lr);
        self.adam.backward_step(&loss)?;
        Ok(task)
    }

    fn outputs(&self) -> &[f32] {
        &self.outputs
    }

    fn snapshot(&self) -> Result<Vec<(String, Tensor)>> {
        self.model.snapshot()
    }

    fn restore(&mut self, snapshot: &[(String, Tensor)]) -> Result<()> {
        self.model.restore(snapshot)
    }

    fn optimiser_state(&self) -> Result<OptimiserState> {
        self.adam.state()
    }

    fn restore_optimiser(&mut self, state: &OptimiserState) -> Result<()> {
        self.adam.restore(state)
    }
}

/// The model with its variables.
pub struct TrainableModel {
    pub varmap: VarMap,
    pub net: ReferenceNet,
    pub config: PencilNetConfig,
    pub device: Device,
}

impl TrainableModel {
    pub fn new(config: PencilNetConfig, seed: u64, device: &Device) -> Result<Self> {
        let varmap = config.init_varmap(seed, device)?;
        Self::from_varmap(varmap, config, device)
    }

    fn from_varmap(varmap: VarMap, config: PencilNetConfig, device: &Device) -> Result<Self> {
        let net = ReferenceNet::new(VarBuilder::from_varmap(&varmap, DType::F32, device), config)?;
        Ok(Self {
            varmap,
            net,
            config,
            device: device.clone(),
        })
    }

    /// From safetensors bytes, as trainable variables.
    pub fn from_safetensors(
        bytes: &[u8],
        config: PencilNetConfig,
        device: &Device,
    ) -> Result<Self> {
        let loaded = candle_core::safetensors::load_buffer(bytes, device)?;
        let varmap = VarMap::new();
        {
            let mut data = varmap
                .data()
                .lock()
                .map_err(|_| candle_core::Error::Msg("varmap lock poisoned".into()))?;
            for (name, shape) in config.tensor_shapes() {
                let t = loaded.get(&name).ok_or_else(|| {
                    candle_core::Error::Msg(format!("weights lack tensor `{name}`"))
                })?;
                if t.dims() != shape.as_slice() {
                    candle_core::bail!(
                        "tensor `{name}` has shape {:?}, expected {shape:?}",
                        t.dims()
                    );
                }
                data.insert(name, Var::from_tensor(&t.to_dtype(DType::F32)?)?);
            }
        }
        Self::from_varmap(varmap, config, device)
    }

    fn var(&self, name: &str) -> Result<Var> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("varmap lock poisoned".into()))?;
        data.get(name)
            .cloned()
            .ok_or_else(|| candle_core::Error::Msg(format!("no variable {name}")))
    }

    /// Trainable variables (everything but the batch-norm running statistics).
    pub fn trainable(&self) -> Result<Vec<Var>> {
        self.config
            .tensor_shapes()
            .iter()
            .filter(|(n, _)| is_trainable(n))
            .map(|(n, _)| self.var(n))
            .collect()
    }

    /// Conv and dense kernels and biases, the ones the L2 penalty covers.
    pub fn regularised(&self) -> Result<Vec<Var>> {
        self.config
            .tensor_shapes()
            .iter()
            .filter(|(n, _)| is_regularised(n))
            .map(|(n, _)| self.var(n))
            .collect()
    }

    /// An owned copy of every tensor (it does not follow later updates).
    pub fn snapshot(&self) -> Result<Vec<(String, Tensor)>> {
        named_tensors(&self.varmap, &self.config)
    }

    pub fn restore(&self, snapshot: &[(String, Tensor)]) -> Result<()> {
        for (name, t) in snapshot {
            self.var(name)?.set(t)?;
        }
        Ok(())
    }

    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        to_safetensors(&self.snapshot()?)
    }

    /// Eval-mode outputs for every sample, in order: the folded fast path on the CPU,
    /// candle's ops elsewhere.
    pub fn predict(&self, set: &SampleSet, batch_size: usize) -> Result<Vec<f32>> {
        let g = self.config.grid;
        let mut out = Vec::with_capacity(set.len() * g.len());
        if self.device.is_cpu() {
            let mut fast = InferenceNet::from_tensors(&self.snapshot()?, &self.config)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
            let mut x = vec![0f32; g.width * g.height];
            let mut y = vec![0f32; g.len()];
            for p in &set.pencil {
                normalise_input(p, &mut x);
                fast.forward(&x, &mut y)
                    .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
                out.extend_from_slice(&y);
            }
            return Ok(out);
        }
        let idx: Vec<usize> = (0..set.len()).collect();
        for chunk in idx.chunks(batch_size.max(1)) {
            let (x, _) = set.batch(chunk, &g, &self.device)?;
            out.extend(
                self.net
                    .forward_t(&x, false)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            );
        }
        Ok(out)
    }

    /// Mean gate loss (eval mode) and metrics on a set.
    pub fn evaluate(
        &self,
        set: &SampleSet,
        loss: &LossWeights,
        batch_size: usize,
    ) -> Result<(f64, Metrics)> {
        let g = self.config.grid;
        let preds = self.predict(set, batch_size)?;
        let n = set.len();
        let mut builder = MetricsBuilder::new(g);
        for (i, out) in preds.chunks_exact(g.len()).enumerate() {
            builder.add(out, &set.grids[i]);
        }
        let l = if n == 0 {
            0.0
        } else {
            let p = Tensor::from_vec(preds, (n, g.rows, g.cols, 5), &self.device)?;
            let labels: Vec<f32> = set.grids.iter().flatten().copied().collect();
            let t = Tensor::from_vec(labels, (n, g.rows, g.cols, 5), &self.device)?;
            gate_loss(&p, &t, loss)?.to_scalar::<f32>()? as f64
        };
        Ok((l, builder.finish()))
    }
}

/// Mirrors one sample left-right in place: the image's columns, and the label grid's
/// columns with `cx -> 1 - cx` and the orientation negated (gate yaw relative to the
/// heading changes sign in a mirror). An empty cell stays empty.
pub fn mirror_sample(image: &mut [f32], grid: &mut [f32], spec: &GridSpec) {
    for row in image.chunks_exact_mut(spec.width) {
        row.reverse();
    }
    let c = gatelight_vision::grid::CHANNELS;
    for r in 0..spec.rows {
        let cells = &mut grid[r * spec.cols * c..(r + 1) * spec.cols * c];
        for j in 0..spec.cols / 2 {
            for ch in 0..c {
                cells.swap(j * c + ch, (spec.cols - 1 - j) * c + ch);
            }
        }
        for cell in cells.chunks_exact_mut(c) {
            if cell[0] > 0.0 {
                cell[1] = 1.0 - cell[1];
                cell[4] = -cell[4];
            }
        }
    }
}

/// Buffers of the current batch with its joined replays (ER), reused across steps.
#[derive(Default)]
pub struct Joined {
    images: Vec<f32>,
    grids: Vec<f32>,
}

/// The groups of one step: the current batch (with any joined replay and the method's
/// terms on it) first, then each other replay in its own group.
pub fn step_groups<'a>(
    images: &'a [f32],
    grids: &'a [f32],
    terms: &'a StepTerms,
    joined: &'a mut Joined,
) -> Result<Vec<Group<'a>>> {
    joined.images.clear();
    joined.grids.clear();
    for r in terms.replays.iter().filter(|r| r.joined) {
        let ReplayTarget::Labels(t) = &r.target else {
            candle_core::bail!("a joined replay needs labels");
        };
        if joined.images.is_empty() {
            joined.images.extend_from_slice(images);
            joined.grids.extend_from_slice(grids);
        }
        joined.images.extend_from_slice(&r.images);
        joined.grids.extend_from_slice(t);
    }
    let joined: &'a Joined = joined;
    let (first_images, first_grids) = if joined.images.is_empty() {
        (images, grids)
    } else {
        (&joined.images[..], &joined.grids[..])
    };
    let mut first = vec![Objective::Gate {
        target: first_grids,
        indicator: None,
        weight: 1.0,
    }];
    for t in &terms.current {
        first.push(match t {
            CurrentTerm::Gate {
                target,
                indicator,
                weight,
            } => Objective::Gate {
                target,
                indicator: indicator.as_deref(),
                weight: *weight,
            },
            CurrentTerm::Features {
                block,
                target,
                weight,
            } => Objective::Features {
                block: *block,
                target,
                weight: *weight,
            },
        });
    }
    let mut groups = vec![Group {
        images: first_images,
        objectives: first,
    }];
    for r in terms.replays.iter().filter(|r| !r.joined) {
        groups.push(Group {
            images: &r.images,
            objectives: vec![match &r.target {
                ReplayTarget::Labels(t) => Objective::Gate {
                    target: t,
                    indicator: None,
                    weight: r.weight,
                },
                ReplayTarget::Outputs(t) => Objective::Match {
                    target: t,
                    weight: r.weight,
                },
            }],
        });
    }
    Ok(groups)
}

/// What one epoch did.
#[derive(Debug, Clone, Serialize)]
pub struct EpochReport {
    pub epoch: usize,
    pub lr: f64,
    pub train_loss: f64,
    pub val_loss: f64,
    pub val_ap: f64,
    pub best: bool,
}

/// What a training run did.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub epochs_run: usize,
    pub best_epoch: usize,
    pub best_val_loss: f64,
    pub stopped_early: bool,
    pub epochs: Vec<EpochReport>,
}

/// The best epoch so far by the selection criterion (`score`, lower is better).
struct Best {
    score: f64,
    loss: f64,
    epoch: usize,
    weights: Vec<(String, Tensor)>,
}

/// Progress callbacks: after each batch (epoch, batch, batches, loss), after each epoch.
pub trait Progress {
    fn batch(&mut self, _epoch: usize, _batch: usize, _batches: usize, _loss: f64) {}
    fn epoch(&mut self, _report: &EpochReport) {}
}

pub struct Silent;
impl Progress for Silent {}

/// Trains `model` on `train` with early stopping on `val`, and restores the best weights.
/// A fresh optimiser per call, as per task in the paper's protocol.
pub fn train(
    model: &TrainableModel,
    train: &SampleSet,
    val: &SampleSet,
    config: &TrainConfig,
    method: &mut dyn Method,
    progress: &mut dyn Progress,
) -> Result<TrainReport> {
    if train.is_empty() {
        candle_core::bail!("no training samples");
    }
    let mut stepper = stepper(model, config)?;
    let mut average = match config.ema_decay {
        Some(d) => Some(WeightAverage::new(d, &stepper.snapshot()?)?),
        None => None,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x5EED_5A3B_1E5D);
    let mut flips = ChaCha8Rng::seed_from_u64(config.seed ^ 0xF11F_5EED);
    let (mut images, mut grids) = (Vec::new(), Vec::new());
    let mut joined = Joined::default();
    let mut order: Vec<usize> = (0..train.len()).collect();
    let batches = train.len().div_ceil(config.batch_size);
    let mut best: Option<Best> = None;
    let mut epochs = Vec::new();
    let mut stopped_early = false;
    for epoch in 0..config.max_epochs {
        let lr = config.schedule.lr_at(epoch);
        order.shuffle(&mut rng);
        let mut sum = 0.0;
        for (b, idx) in order.chunks(config.batch_size).enumerate() {
            train.fill_batch(idx, &mut images, &mut grids);
            if config.hflip {
                let g = model.config.grid;
                for i in 0..idx.len() {
                    if flips.random::<bool>() {
                        let px = g.width * g.height;
                        mirror_sample(
                            &mut images[i * px..(i + 1) * px],
                            &mut grids[i * g.len()..(i + 1) * g.len()],
                            &g,
                        );
                    }
                }
            }
            let batch = Batch {
                images: &images,
                grids: &grids,
                indices: idx,
            };
            let terms = method.terms(&batch)?;
            let groups = step_groups(&images, &grids, &terms, &mut joined)?;
            let task_loss = stepper.step(&groups, lr)?;
            method.after_step(&batch, &stepper.outputs()[..grids.len()])?;
            if let Some(a) = average.as_mut() {
                a.update(&stepper.snapshot()?)?;
            }
            sum += task_loss;
            progress.batch(epoch, b, batches, task_loss);
        }
        // What is validated and kept: the averaged weights, or the last step's.
        let weights = match &average {
            Some(a) => a.snapshot()?,
            None => stepper.snapshot()?,
        };
        model.restore(&weights)?;
        let (val_loss, val_metrics) = if val.is_empty() {
            (sum / batches as f64, Metrics::default())
        } else {
            model.evaluate(val, &config.loss, 64)?
        };
        // Lower is better.
        let score = match config.select {
            Selection::Loss => val_loss,
            Selection::Ap if val.is_empty() => val_loss,
            Selection::Ap => -val_metrics.ap,
        };
        let improved = best.as_ref().is_none_or(|b| score < b.score);
        if improved {
            best = Some(Best {
                score,
                loss: val_loss,
                epoch,
                weights,
            });
        }
        let report = EpochReport {
            epoch,
            lr,
            train_loss: sum / batches as f64,
            val_loss,
            val_ap: val_metrics.ap,
            best: improved,
        };
        progress.epoch(&report);
        epochs.push(report);
        if let Some(b) = &best
            && epoch - b.epoch >= config.patience
        {
            stopped_early = true;
            break;
        }
    }
    let best = best.ok_or_else(|| candle_core::Error::Msg("no epoch ran".into()))?;
    model.restore(&best.weights)?;
    Ok(TrainReport {
        epochs_run: epochs.len(),
        best_epoch: best.epoch,
        best_val_loss: best.loss,
        stopped_early,
        epochs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tensors(values: &[f32]) -> Vec<(String, Tensor)> {
        vec![(
            "w".into(),
            Tensor::from_slice(values, (2, 2), &Device::Cpu).unwrap(),
        )]
    }

    #[test]
    fn the_weight_average_moves_a_fraction_towards_each_step() {
        let mut a = WeightAverage::new(0.75, &tensors(&[0.0, 4.0, -8.0, 1.0])).unwrap();
        a.update(&tensors(&[4.0, 4.0, 8.0, 1.0])).unwrap();
        let got = a.snapshot().unwrap();
        assert_eq!(got[0].1.dims(), &[2, 2]);
        let v: Vec<f32> = got[0].1.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(v, [1.0, 4.0, -4.0, 1.0]);
        a.update(&tensors(&[1.0, 0.0, -4.0, 1.0])).unwrap();
        let v: Vec<f32> = a.snapshot().unwrap()[0]
            .1
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(v, [1.0, 3.0, -4.0, 1.0]);
    }

    #[test]
    fn a_decay_outside_zero_to_one_or_renamed_weights_are_refused() {
        for d in [1.0, 1.5, -0.1, f64::NAN] {
            assert!(WeightAverage::new(d, &tensors(&[0.0; 4])).is_err(), "{d}");
        }
        let mut a = WeightAverage::new(0.5, &tensors(&[0.0; 4])).unwrap();
        let renamed = vec![("v".to_string(), tensors(&[0.0; 4]).remove(0).1)];
        assert!(a.update(&renamed).is_err());
    }
}
