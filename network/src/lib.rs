//! gatelight-network: PencilNet, the gate detector, in the forms each use needs.
//!
//! - [`spec`]: what the network is, once: its blocks, its shape for a grid, its input;
//! - [`weights`]: weights files (tensor names, checks, safetensors) and the seeded
//!   initialisation;
//! - [`reference`]: the network in candle: what the other forms are tested against, and
//!   what trains and infers on a GPU;
//! - [`inference`]: the CPU inference fast path (batch norm folded, fused kernels);
//! - [`training`]: the CPU training passes, forward and backward written out by hand;
//! - [`detector`]: what the infer stage runs: the fast path on the CPU, candle on a GPU;
//! - [`kernels`]: the im2col, GEMM, direct-convolution and vector loops the fast path and
//!   the trainer share.
//!
//! Everything before the network (the pencil filter, the camera model, the output grid)
//! is `gatelight-vision`.

pub mod detector;
pub mod inference;
pub mod kernels;
pub mod reference;
pub mod spec;
pub mod training;
pub mod weights;
