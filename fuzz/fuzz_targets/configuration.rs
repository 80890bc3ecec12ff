//! Every TOML configuration (the first byte picks): a pipeline, a training
//! configuration, its loss weights, a study profile, a scenario.
#![no_main]

use gatelight::commands::scenario::config::Scenario;
use gatelight::supervisor::config::Pipeline;
use gatelight_fuzz::{names_the_file, pick, scratch_file};
use gatelight_learning::config::{read_loss_weights, read_train_config};
use gatelight_learning::study::Profile;
use libfuzzer_sys::fuzz_target;

const FILES: [&str; 5] = [
    "pipeline.toml",
    "train.toml",
    "loss.toml",
    "profile.toml",
    "scenario.toml",
];

fuzz_target!(|data: &[u8]| {
    let Some((which, bytes)) = pick(data, FILES.len()) else {
        return;
    };
    let file = FILES[which];
    let path = scratch_file(file, bytes);
    let text = String::from_utf8_lossy(bytes);
    let origin = path.display().to_string();
    match which {
        0 => names_the_file(Pipeline::load(&path), file),
        1 => names_the_file(read_train_config(&path), file),
        2 => names_the_file(read_loss_weights(&path), file),
        3 => names_the_file(Profile::parse(&text, &origin), file),
        _ => names_the_file(Scenario::parse(&text, &origin), file),
    }
});
