//! Bytes from the flight controller's link: every MAVLink message the `mavlink` crate
//! finds in them goes to the pose protocol as in flight; no panic, and every pose that
//! comes out is finite.
#![no_main]

use gatelight_sensors::conventions::WorldAlignment;
use gatelight_sensors::mavlink::MavlinkReader;
use gatelight_sensors::mavlink::dialects::common::MavMessage;
use gatelight_sensors::mavlink_pose::{Handled, PoseProtocol};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut protocol = PoseProtocol::new(WorldAlignment::default());
    let mut reader = MavlinkReader::new(data);
    let mut local_ns = 5_000_000_000u64;
    while let Ok((header, message)) = reader.read_any_message::<MavMessage>() {
        local_ns += 1_000_000;
        if let Handled::Pose(s) = protocol.handle(&header, &message, local_ns) {
            assert!(s.pose.translation.vector.iter().all(|v| v.is_finite()));
            assert!(s.pose.rotation.coords.iter().all(|v| v.is_finite()));
        }
    }
});
