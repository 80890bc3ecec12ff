//! PencilNet weights and the learner's checkpoints (both safetensors): a model or an
//! error, never a panic; the checkpoint's error names its file.
#![no_main]

use gatelight_fuzz::{names_the_file, scratch_file};
use gatelight_network::detector::Detector;
use gatelight_network::spec::PencilNetConfig;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = Detector::load(data, &PencilNetConfig::default(), &candle_core::Device::Cpu);
    let path = scratch_file("checkpoint.safetensors", data);
    names_the_file(
        gatelight_learning::checkpoint::load(&path),
        "checkpoint.safetensors",
    );
});
