//! gatelight-network: PencilNet, the gate detector, in the forms each use needs.
//!
//! - [`spec`]: what the network is, once: its blocks, its shape for a grid, its input;
//! - [`weights`]: weights files (tensor names, checks, safetensors) and the seeded
//!   initialisation;
//! - [`reference`]: the network in candle: what the other forms are tested against, and
//!   what trains and infers on a GPU;
//! - [`inference`]: the CPU inference fast path (batch norm folded, fused kernels);
//! - [`training`]: the CPU training passes, forward and backward written out by hand;
//! - [`direct`]: the inference path's direct convolution on a channels-last layout;
//! - [`winograd`]: the same for the widest layers, in Winograd's F(2x2, 3x3), pool fused;
//! - [`detector`]: what the infer stage runs: the fast path on the CPU, candle on a GPU;
//! - [`kernels`]: the trainer's im2col, GEMM, one-channel convolution and vector loops.
//!
//! Everything before the network (the pencil filter, the camera model, the output grid)
//! is `gatelight-vision`.

pub mod detector;
pub mod direct;
pub mod inference;
pub mod kernels;
pub mod reference;
pub mod spec;
pub mod training;
mod vectors;
pub mod weights;
pub mod winograd;

pub use vectors::kernel_vectors;
