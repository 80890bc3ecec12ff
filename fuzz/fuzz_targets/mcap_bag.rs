//! A rosbag2 MCAP file imported as `gatelight import mcap` does (images on `/cam`, poses
//! on `/pose`): a recorded sequence or an error naming the bag.
#![no_main]

use gatelight_dataset::rosbag::{Bag, ImportSetup, import};
use gatelight_fuzz::{scratch, scratch_file};
use gatelight_vision::camera::Extrinsics;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = scratch_file("flight.mcap", data);
    let setup = ImportSetup {
        image_topic: "/cam".into(),
        pose_topic: "/pose".into(),
        max_gap_ns: 100_000_000,
        camera: None,
        extrinsics: Extrinsics::lab_default(),
        size: None,
        light_percent: 100.0,
        gate: Default::default(),
        label: Default::default(),
        name: "bag".into(),
    };
    let out = scratch().join("out");
    let _ = std::fs::remove_dir_all(&out);
    let result = Bag::open(&path).and_then(|bag| {
        let info = bag.info()?;
        import(&bag, &info, &out, &setup, |_| {})
    });
    if let Err(e) = result {
        let e = e.to_string();
        assert!(e.contains("flight.mcap"), "{e}");
    }
});
