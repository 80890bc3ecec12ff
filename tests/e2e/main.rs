//! The end-to-end tests of the `gatelight` binary, one module per topic (tests/README.md).
//! One test binary, so that the harness runs them side by side: most of them wait on the
//! stack's 30 Hz clock, and cargo runs test binaries one after another.

#[path = "../common/mod.rs"]
mod common;

// The harness starts tests in name order: the soaks, the longest by far, under a name
// that sorts first, so that they start first and the short tests fill the other threads.
#[path = "soak.rs"]
mod a_soak;

mod cli;
mod dataset;
mod detect;
mod experiment;
mod filter;
mod fuzz;
mod learning;
mod map;
mod record;
mod ros2;
mod rosbag;
mod scenario;
mod stack;
