//! One module per command; each exposes `run(&Args) -> anyhow::Result<ExitCode>`.

pub mod bench;
pub mod bench_camera;
pub mod bench_ipc;
pub mod bench_live;
pub mod bench_model;
pub mod bench_stack;
pub mod calib;
pub mod check;
pub mod detect;
pub mod eval;
pub mod experiment;
pub mod filter;
pub mod import;
pub mod label;
pub mod map;
pub mod monitor;
pub mod run;
pub mod scenario;
pub mod soak;
pub mod synth;
pub mod train;
pub mod weights;
