//! gatelight-learning: training and judging the detector (issues 3 and 5).
//!
//! What belongs here: the gate loss (REFERENCE §3), the optimiser and its step schedule,
//! early stopping, the reservoir buffer, the continual-learning methods (Offline, Naive,
//! PredKD, FeatKD, ER, DER, DER++), the metrics (E_c, E_d, E_theta, AP, LE, FM, AE), the
//! experiment runner and its reports. It reads data through gatelight-dataset and runs
//! the model of gatelight-perception; it knows nothing of processes.
