//! Offline training: Adam with the authors' L2 penalty, a step schedule, seeded shuffling,
//! early stopping on a validation set with the best weights restored.
//!
//! A continual-learning method plugs in through [`Method`]: it can add loss terms
//! (distillation, replay), see every batch after the step (to fill a buffer) and hear
//! when a task starts, without a copy of this loop.
//!
//! - `config`: [`TrainConfig`] (config/train/*.toml);
//! - `objective`: what a step trains towards ([`Objective`], one type for every method's
//!   terms, [`Batch`], [`StepTerms`], [`Group`]) and the [`Method`] hooks;
//! - `stepper`: one optimisation step ([`CpuStepper`], [`CandleStepper`]);
//! - `model`: [`TrainedModel`], the weights a run learns, with prediction and evaluation;
//! - `augment`: [`mirror_sample`];
//! - `average`: the weights' moving average;
//! - here: the loop with early stopping ([`train`]).

use crate::error::Result;
use candle_core::Tensor;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::data::SampleSet;
use crate::metrics::Metrics;

mod augment;
mod average;
mod config;
mod model;
mod objective;
mod stepper;

pub use augment::mirror_sample;
use average::WeightAverage;
pub use config::{Selection, TrainConfig};
pub use model::TrainedModel;
pub use objective::{
    Batch, Group, Joined, Method, Objective, Plain, Replay, StepTerms, step_groups,
};
pub use stepper::{CandleStepper, CpuStepper, Stepper, stepper};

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
    model: &TrainedModel,
    train: &SampleSet,
    val: &SampleSet,
    config: &TrainConfig,
    method: &mut dyn Method,
    progress: &mut dyn Progress,
) -> Result<TrainReport> {
    if train.is_empty() {
        crate::error::bail!("no training samples");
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
    let best = best.ok_or_else(|| crate::error::Error::Invalid("no epoch ran".into()))?;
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
    use candle_core::Device;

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
