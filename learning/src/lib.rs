//! gatelight-learning: training and judging the detector.
//!
//! - [`loss`]: the gate loss (REFERENCE §3);
//! - [`optim`]: Adam as Keras runs it, and the step schedule;
//! - [`data`]: samples in memory, batches, the dataset's content hash;
//! - [`train`]: the training loop with early stopping and the hooks a method plugs into;
//! - [`metrics`]: E_c, E_d, E_theta, the cell-averaged figures, AP and AP_centre.
//!
//! The continual-learning methods (PredKD, FeatKD, ER, DER, DER++), their protocol and
//! the study's reports come here too (issue 5). Nothing here knows about processes.

pub mod data;
pub mod loss;
pub mod metrics;
pub mod optim;
pub mod train;
