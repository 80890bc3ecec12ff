//! gatelight-learning: training and judging the detector.
//!
//! - [`loss`]: the gate loss (REFERENCE §3), on candle tensors and with its closed-form
//!   gradient on flat buffers;
//! - [`optim`]: Adam as Keras runs it (on candle variables and on flat buffers), and the
//!   step schedule;
//! - [`data`]: samples in memory, batches, the dataset's content hash;
//! - [`train`]: the training loop with early stopping, its steppers (the CPU fast path,
//!   candle's autograd elsewhere) and the hooks a method plugs into;
//! - [`metrics`]: E_c, E_d, E_theta, the cell-averaged figures, AP and AP_centre.
//!
//! The continual-learning methods (PredKD, FeatKD, ER, DER, DER++), their protocol and
//! the study's reports come here too (issue 5). Nothing here knows about processes.

pub mod data;
pub mod loss;
pub mod metrics;
pub mod optim;
pub mod train;
