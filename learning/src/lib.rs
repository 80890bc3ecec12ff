//! gatelight-learning: training and judging the detector.
//!
//! - [`loss`]: the gate loss (docs/MODEL.md, "Gate loss"), on candle tensors and with its closed-form
//!   gradient on flat buffers;
//! - [`optim`]: Adam as Keras runs it (on candle variables and on flat buffers), and the
//!   step schedule;
//! - [`data`]: samples in memory, batches, the dataset's content hash;
//! - [`train`]: the training loop with early stopping, its steppers (the CPU fast path,
//!   candle's autograd elsewhere) and the hooks a method plugs into;
//! - [`metrics`]: E_c, E_d, E_theta, the cell-averaged figures, AP and AP_centre.
//!
//! - [`buffer`]: the reservoir (Algorithm R) of the rehearsal methods;
//! - [`checkpoint`]: the online learner's checkpoint (weights, optimiser, memory);
//! - [`methods`]: Offline, Naive, PredKD, FeatKD, ER, DER, DER++;
//! - [`protocol`]: tasks (light levels) learnt in order, judged after each on every task;
//! - [`error_matrix`]: LE, FM and AE of the error matrices;
//! - [`study`]: profiles, orders, one file per run, and the aggregated results;
//! - [`online`]: the online learner of the stack (held-out slice, window, publish rule,
//!   checkpoints), driven by the learner stage;
//! - [`config`]: training configuration files.
//!
//! Errors: [`error::Error`] for training, the methods and the protocol (candle's, a CPU
//! pass's and a weights file's errors as variants); the study, checkpoints and
//! configuration files have their own.
//!
//! Nothing here knows about processes.

pub mod buffer;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod error;
pub mod error_matrix;
pub mod loss;
pub mod methods;
pub mod metrics;
pub mod online;
pub mod optim;
pub mod protocol;
pub mod study;
pub mod train;
