//! A rosbag2 MCAP file imported as `gatelight import mcap` does (images on `/cam`, poses
//! on `/pose`): a recorded sequence or an error naming the bag.
#![no_main]

use gatelight_dataset::rosbag::{Bag, ImportSetup, import};
use gatelight_fuzz::{scratch, scratch_file};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = scratch_file("flight.mcap", data);
    let setup = ImportSetup::new("/cam", "/pose", "bag");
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
