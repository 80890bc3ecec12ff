//! Offline training: Adam with the authors' L2 penalty, a step schedule, seeded shuffling,
//! early stopping on a validation set with the best weights restored.
//!
//! A continual-learning method plugs in through [`Method`]: it can add loss terms
//! (distillation, replay), see every batch after the step (to fill a buffer) and hear
//! when a task starts, without a copy of this loop.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use gatelight_perception::folded::FoldedPencilNet;
use gatelight_perception::pencilnet::{PencilNet, PencilNetConfig, named_tensors, to_safetensors};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::data::SampleSet;
use crate::loss::{LossWeights, gate_loss};
use crate::metrics::{Metrics, MetricsBuilder};
use crate::optim::{Adam, AdamConfig, Schedule};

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
        }
    }
}

/// A training batch as a method sees it.
pub struct Batch<'a> {
    pub x: &'a Tensor,
    pub y: &'a Tensor,
    /// Indices into the training set.
    pub indices: &'a [usize],
}

/// Hooks of a continual-learning method; the defaults are plain fine-tuning.
pub trait Method {
    /// Extra loss for this step, given the model's train-mode output on the batch.
    fn extra_loss(
        &mut self,
        _model: &TrainableModel,
        _batch: &Batch<'_>,
        _output: &Tensor,
    ) -> Result<Option<Tensor>> {
        Ok(None)
    }
    /// Called after the update (e.g. to offer the batch to a replay buffer).
    fn after_step(
        &mut self,
        _model: &TrainableModel,
        _batch: &Batch<'_>,
        _output: &Tensor,
    ) -> Result<()> {
        Ok(())
    }
}

/// Plain training (offline, or naive fine-tuning).
pub struct Plain;
impl Method for Plain {}

/// The model with its variables.
pub struct TrainableModel {
    pub varmap: VarMap,
    pub net: PencilNet,
    pub config: PencilNetConfig,
    pub device: Device,
}

impl TrainableModel {
    pub fn new(config: PencilNetConfig, seed: u64, device: &Device) -> Result<Self> {
        let varmap = config.init_varmap(seed, device)?;
        Self::from_varmap(varmap, config, device)
    }

    fn from_varmap(varmap: VarMap, config: PencilNetConfig, device: &Device) -> Result<Self> {
        let net = PencilNet::new(VarBuilder::from_varmap(&varmap, DType::F32, device), config)?;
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
            .filter(|(n, _)| !n.contains("running_"))
            .map(|(n, _)| self.var(n))
            .collect()
    }

    /// Conv and dense kernels and biases, the ones the L2 penalty covers.
    pub fn regularised(&self) -> Result<Vec<Var>> {
        self.config
            .tensor_shapes()
            .iter()
            .filter(|(n, _)| n.contains("conv.") || n.starts_with("dense."))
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
            let mut fast = FoldedPencilNet::from_tensors(&self.snapshot()?, &self.config)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
            let mut x = vec![0f32; g.width * g.height];
            let mut y = vec![0f32; g.len()];
            for p in &set.pencil {
                for (d, s) in x.iter_mut().zip(p) {
                    *d = *s as f32 / 255.0;
                }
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

/// What one epoch did.
#[derive(Debug, Clone, Serialize)]
pub struct EpochReport {
    pub epoch: usize,
    pub lr: f64,
    pub train_loss: f64,
    pub val_loss: f64,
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

/// The best epoch so far: validation loss, epoch, weights.
struct Best(f64, usize, Vec<(String, Tensor)>);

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
    let grid = model.config.grid;
    let mut adam = Adam::new(model.trainable()?, config.adam, config.schedule.lr_at(0))?;
    let regularised = model.regularised()?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x5EED_5A3B_1E5D);
    let mut order: Vec<usize> = (0..train.len()).collect();
    let batches = train.len().div_ceil(config.batch_size);
    let mut best: Option<Best> = None;
    let mut epochs = Vec::new();
    let mut stopped_early = false;
    for epoch in 0..config.max_epochs {
        let lr = config.schedule.lr_at(epoch);
        adam.set_learning_rate(lr);
        order.shuffle(&mut rng);
        let mut sum = 0.0;
        for (b, idx) in order.chunks(config.batch_size).enumerate() {
            let (x, y) = train.batch(idx, &grid, &model.device)?;
            let batch = Batch {
                x: &x,
                y: &y,
                indices: idx,
            };
            let out = model.net.forward_t(&x, true)?;
            let mut loss = gate_loss(&out, &y, &config.loss)?;
            if let Some(extra) = method.extra_loss(model, &batch, &out)? {
                loss = (loss + extra)?;
            }
            let task_loss = loss.to_scalar::<f32>()? as f64;
            if config.l2 > 0.0 {
                let mut penalty = Tensor::zeros((), DType::F32, &model.device)?;
                for v in &regularised {
                    penalty = (penalty + v.as_tensor().sqr()?.sum_all()?)?;
                }
                loss = (loss + (penalty * config.l2)?)?;
            }
            adam.backward_step(&loss)?;
            method.after_step(model, &batch, &out.detach())?;
            sum += task_loss;
            progress.batch(epoch, b, batches, task_loss);
        }
        let (val_loss, _) = if val.is_empty() {
            (sum / batches as f64, Metrics::default())
        } else {
            model.evaluate(val, &config.loss, 64)?
        };
        let improved = best.as_ref().is_none_or(|b| val_loss < b.0);
        if improved {
            best = Some(Best(val_loss, epoch, model.snapshot()?));
        }
        let report = EpochReport {
            epoch,
            lr,
            train_loss: sum / batches as f64,
            val_loss,
            best: improved,
        };
        progress.epoch(&report);
        epochs.push(report);
        if let Some(Best(_, best_epoch, _)) = &best
            && epoch - best_epoch >= config.patience
        {
            stopped_early = true;
            break;
        }
    }
    let Best(best_val_loss, best_epoch, snapshot) =
        best.ok_or_else(|| candle_core::Error::Msg("no epoch ran".into()))?;
    model.restore(&snapshot)?;
    Ok(TrainReport {
        epochs_run: epochs.len(),
        best_epoch,
        best_val_loss,
        stopped_early,
        epochs,
    })
}
