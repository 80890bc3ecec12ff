//! gatelight-perception: everything that turns a camera frame into gate observations.
//!
//! - [`pencil`]: the PencilNet pencil filter and the bilinear resize in front of it;
//! - [`camera`]: the Kannala–Brandt fisheye model, calibration files, extrinsics;
//! - [`labels`]: poses, gate poses and the labels a frame should carry;
//! - [`grid`]: encoding labels into the 3x4x5 output grid and decoding network outputs;
//! - [`pencilnet`]: the detector in candle, its seeded initialisation and weights files;
//! - [`folded`]: the CPU inference fast path (batch norm folded, im2col + GEMM).
//!
//! Back-projection and the gate map come here too; nothing in this
//! crate knows about processes or transport.

pub mod camera;
pub mod folded;
pub mod grid;
pub mod labels;
pub mod pencil;
pub mod pencilnet;
