//! The live camera (docs/SENSORS.md, "Cameras"), with the `gstreamer` feature: a
//! pipeline from `gatelight_sensors::camera::pipeline_description` (or any pipeline
//! ending in `appsink name=sink`) played, its newest frame handed out mapped. Without
//! the feature this crate is empty.

#[cfg(feature = "gstreamer")]
mod appsink;

#[cfg(feature = "gstreamer")]
pub use appsink::{Frame, GstCamera, Next};
