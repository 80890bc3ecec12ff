//! A training run's configuration (config/train/*.toml).

use serde::{Deserialize, Serialize};

use crate::loss::LossWeights;
use crate::optim::{AdamConfig, Schedule};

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
