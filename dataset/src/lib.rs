//! gatelight-dataset: recorded sequences and where they come from.
//!
//! - [`sequence`]: the recorded-sequence format shared by real and synthetic recordings
//!   (docs/DATA.md), its validation and its labelling from poses;
//! - [`collection`]: a dataset of sequences tagged by light level, its seeded split and
//!   a sample loader that skips and counts bad frames;
//! - [`import`]: the PencilNet dataset layout (`images/` + `annotations.json`);
//! - [`rosbag`]: rosbag2 flights in MCAP, listed and imported as recorded sequences;
//! - [`recorder`]: a sequence written frame by frame as a live flight is recorded;
//! - [`synth`]: the synthetic arena renderer behind `gatelight synth`.

pub mod collection;
pub mod import;
pub mod recorder;
pub mod rosbag;
pub mod sequence;
pub mod synth;
