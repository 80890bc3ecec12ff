//! What the commands and the stages share, so that neither imports the other.
//!
//! - [`signals`]: SIGTERM and SIGINT as a flag every loop polls;
//! - [`waitset`]: the waitset event loops wait on;
//! - [`pacing`]: keeping a frame rate;
//! - [`trace`]: infer's per-frame trace file, written by the stage, scored by scenarios;
//! - [`map_options`]: the gate map's settings as flags;
//! - [`render_cache`]: the shipped weights as a file, cached synthetic recordings;
//! - [`plots`]: the plots' font, size, colours and legend.

pub mod map_options;
pub mod pacing;
pub mod plots;
pub mod render_cache;
pub mod signals;
pub mod trace;
pub mod waitset;
