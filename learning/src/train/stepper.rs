//! One optimisation step at a time: the CPU fast path and candle's autograd.

use crate::error::Result;
use std::ops::Range;

use candle_core::{DType, Tensor, Var};
use gatelight_network::spec::PencilNetConfig;
use gatelight_network::training::TrainingNet;
use rayon::prelude::*;

use crate::loss::{LossWeights, gate_loss, gate_loss_grad, gate_loss_with_indicator, mse_grad};
use crate::optim::{Adam, FlatAdam, OptimiserState};

use super::*;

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
pub fn stepper<'m>(model: &'m TrainedModel, config: &TrainConfig) -> Result<Box<dyn Stepper + 'm>> {
    if model.device.is_cpu() {
        Ok(Box::new(CpuStepper::new(model, config)?))
    } else {
        Ok(Box::new(CandleStepper::new(model, config)?))
    }
}

/// Tensors the optimiser updates: everything but the batch-norm running statistics.
pub(super) fn is_trainable(name: &str) -> bool {
    !name.contains("running_")
}

/// Tensors under the L2 penalty: conv and dense kernels and biases.
pub(super) fn is_regularised(name: &str) -> bool {
    name.contains("conv.") || name.starts_with("dense.")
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
pub(super) const SIDE_BY_SIDE: usize = 2;

/// A network with the gradient buffers of its loss terms: what one group's pass needs.
pub(super) struct Lane {
    net: TrainingNet,
    d_out: Vec<f32>,
    d_features: Vec<Vec<f32>>,
    /// The outputs of its groups this step (the main lane's: every group's, in order).
    outputs: Vec<f32>,
}

impl CpuStepper {
    pub fn new(model: &TrainedModel, config: &TrainConfig) -> Result<Self> {
        let net = TrainingNet::from_tensors(&model.snapshot()?, &model.config)?;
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
        self.net.forward_train(&[g.images])?;
        let out = self.net.outputs();
        self.outputs.extend_from_slice(out);
        self.d_out.clear();
        self.d_out.resize(out.len(), 0.0);
        let d = &mut self.d_out[..];
        let mut used = vec![false; self.d_features.len()];
        let mut total = 0.0;
        for o in &g.objectives {
            if let Objective::Gate { target, .. } | Objective::Outputs { target, .. } = *o
                && target.len() != out.len()
            {
                crate::error::bail!(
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
                Objective::Outputs { target, weight } => weight * mse_grad(out, target, weight, d),
                Objective::Features {
                    block,
                    target,
                    weight,
                } => {
                    let feats = self.net.features(block);
                    if feats.is_empty() {
                        crate::error::bail!("PencilNet has no block {block}");
                    }
                    if target.len() != feats.len() {
                        crate::error::bail!(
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
            .backward_with_features(&self.d_out, &d_features, !first)?;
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
                beside.push(Lane::new(TrainingNet::from_tensors(
                    &self.main.net.to_tensors()?,
                    &self.config,
                )?));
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
        Ok(self.main.net.to_tensors()?)
    }

    fn restore(&mut self, snapshot: &[(String, Tensor)]) -> Result<()> {
        Ok(self.main.net.load_tensors(snapshot)?)
    }

    fn optimiser_state(&self) -> Result<OptimiserState> {
        Ok(self.adam.state())
    }

    fn restore_optimiser(&mut self, state: &OptimiserState) -> Result<()> {
        Ok(self.adam.restore(state)?)
    }
}

/// Training through candle's autograd on the model's own variables (the CUDA path).
pub struct CandleStepper<'m> {
    model: &'m TrainedModel,
    adam: Adam,
    regularised: Vec<Var>,
    l2: f64,
    loss: LossWeights,
    outputs: Vec<f32>,
    train_mode: bool,
}

impl<'m> CandleStepper<'m> {
    pub fn new(model: &'m TrainedModel, config: &TrainConfig) -> Result<Self> {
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
                    Objective::Outputs { target, weight } => {
                        let t = Tensor::from_slice(target, out.shape(), dev)?;
                        ((&out - t)?.sqr()?.mean_all()? * weight)?
                    }
                    Objective::Features {
                        block,
                        target,
                        weight,
                    } => {
                        let f = features.blocks.get(block).ok_or_else(|| {
                            crate::error::Error::Invalid(format!("PencilNet has no block {block}"))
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
