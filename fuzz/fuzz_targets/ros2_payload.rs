//! A ROS 2 message's CDR payload as each pose and image type `gatelight import mcap`
//! reads (the first byte picks): a decoded message or an error, never a panic.
#![no_main]

use gatelight_fuzz::pick;
use gatelight_sensors::ros_msgs::{IMAGE_TYPES, POSE_TYPES, image_pixels, pose_sample};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((which, bytes)) = pick(data, POSE_TYPES.len() + IMAGE_TYPES.len()) else {
        return;
    };
    match POSE_TYPES.get(which) {
        Some(ty) => {
            let _ = pose_sample(ty, bytes);
        }
        None => {
            let _ = image_pixels(IMAGE_TYPES[which - POSE_TYPES.len()], bytes);
        }
    }
});
