//! Live sources of the onboard stack: cameras through GStreamer (the `gstreamer`
//! feature), the drone's pose from a flight controller over MAVLink, the alignment of
//! its clock with the companion computer's, the pose at any moment between two samples,
//! the conversion of MAVLink's frames to gatelight's, and a model of visual-inertial
//! odometry's drift for flights without motion capture, and ROS 2's wire forms (CDR
//! messages, rmw_zenoh's keys, tokens and attachments).
//! Nothing here knows of processes or iceoryx2; the stages wrap it.

pub mod autopilot;
pub mod camera;
pub mod clock;
pub mod conventions;
pub mod mavlink_pose;
pub mod rmw_zenoh;
pub mod ros_msgs;
pub mod track;
pub mod vio_drift;

/// The MAVLink crate the protocol speaks, for senders such as tests and simulators.
pub use mavlink;
