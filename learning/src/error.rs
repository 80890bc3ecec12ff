//! The error of training, the methods and the study's protocol: candle's own, a CPU pass's
//! and a weights file's kept as their types, and what this crate itself refuses.

use gatelight_network::training::PassError;
use gatelight_network::weights::WeightsError;
use thiserror::Error;

use crate::optim::StateMismatch;

#[derive(Debug, Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Pass(#[from] PassError),
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error(transparent)]
    OptimiserState(#[from] StateMismatch),
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::CheckpointError),
    /// A setting or an input this crate refuses (the message names it).
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Returns an [`Error::Invalid`] with a formatted message.
macro_rules! bail {
    ($($arg:tt)*) => {
        return Err($crate::error::Error::Invalid(format!($($arg)*)))
    };
}
pub(crate) use bail;
