//! A camera calibration in each format gatelight reads (the first byte picks the file
//! name, which picks the format): gatelight TOML, Kalibr's camchain YAML, OpenCV's YAML.
#![no_main]

use gatelight_fuzz::{names_the_file, pick, scratch_file};
use gatelight_vision::camera::Calibration;
use libfuzzer_sys::fuzz_target;

const FILES: [&str; 3] = ["cam.toml", "camchain.yaml", "opencv.yaml"];

fuzz_target!(|data: &[u8]| {
    let Some((which, bytes)) = pick(data, FILES.len()) else {
        return;
    };
    let path = scratch_file(FILES[which], bytes);
    names_the_file(Calibration::load(&path), FILES[which]);
});
