//! Every message of the stack: `#[repr(C)]`, `ZeroCopySend`, with a pinned type name and
//! a version, so that C, C++ and Python clients can read them (layouts in docs/IPC.md).
//! Frames and weights are byte slices with one of these as their user header; the rest
//! are fixed-size.
//!
//! Times are nanoseconds of `CLOCK_MONOTONIC` ([`now_ns`]), one clock for every process
//! on the machine, so stamps from different stages subtract.

use iceoryx2::prelude::ZeroCopySend;

/// The layout version every message carries; a reader refuses another.
pub const LAYOUT_VERSION: u32 = 6;
/// Grid cells of PencilNet's output (3 x 4): at most one detection per cell.
pub const MAX_DETECTIONS: usize = 12;
/// Gates in a map or a recording's truth.
pub const MAX_GATES: usize = 16;

/// Nanoseconds of `CLOCK_MONOTONIC`.
pub fn now_ns() -> u64 {
    // std's Instant is monotonic but opaque; the stages need one number that every
    // process reads off the same clock.
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given; CLOCK_MONOTONIC exists on
    // every Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut t) };
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

/// When a frame was captured and when each stage finished with it (0: not yet).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("gatelight::Stamps")]
pub struct Stamps {
    pub capture_ns: u64,
    pub camera_ns: u64,
    pub pencil_ns: u64,
    pub infer_ns: u64,
    pub pose_ns: u64,
    pub mapper_ns: u64,
}

/// The user header of a frame (camera: raw; pencil: the filtered model input); the
/// payload is `height` rows of `width * channels` bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("gatelight::FrameHeader")]
pub struct FrameHeader {
    pub version: u32,
    pub width: u32,
    pub height: u32,
    /// 1 (gray) or 3 (RGB).
    pub channels: u32,
    /// Frame sequence number, from the camera.
    pub seq: u64,
    pub stamps: Stamps,
    /// Light level of the recording, percent (0 when unknown).
    pub light_percent: f32,
    /// The frame's index in its recording (replays and loops repeat it; `seq` does not).
    pub frame: u32,
}

/// Where a [`DronePose`] came from.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseSource {
    /// The recording's poses.csv, replayed by the file camera.
    Recording = 0,
    /// A flight controller over MAVLink.
    Mavlink = 1,
    /// A ROS 2 pose topic through the bridge (`gatelight stage ros2`).
    Ros2 = 2,
}

/// The drone's pose (world from body, docs/DATA.md) at `stamps.capture_ns`: a frame's
/// capture when the file camera replays a recording, the autopilot's sample time on the
/// local clock when it comes from a flight controller.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("gatelight::DronePose")]
pub struct DronePose {
    pub version: u32,
    /// A [`PoseSource`].
    pub source: u32,
    /// The frame this pose belongs to (the file camera), or the sample's number.
    pub seq: u64,
    pub stamps: Stamps,
    /// Metres.
    pub position: [f64; 3],
    /// Unit quaternion `w, x, y, z`.
    pub orientation: [f64; 4],
    /// Variances of x, y, z (m²) and roll, pitch, yaw (rad²); NaN where unknown.
    pub variance: [f64; 6],
}

/// One detection: a grid cell whose confidence passed the threshold.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("gatelight::Detection")]
pub struct Detection {
    pub row: u32,
    pub col: u32,
    pub confidence: f32,
    /// Gate centre in pixels of the model input.
    pub u_px: f32,
    pub v_px: f32,
    pub distance_m: f32,
    /// Gate yaw relative to the camera, radians.
    pub orientation_rad: f32,
    pub _reserved: u32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("gatelight::Detections")]
pub struct Detections {
    pub version: u32,
    pub count: u32,
    pub seq: u64,
    pub stamps: Stamps,
    /// The weights that produced these (see [`WeightsHeader`]).
    pub model_version: u64,
    pub model_generation: u64,
    pub items: [Detection; MAX_DETECTIONS],
}

/// A detection back-projected into the world.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("gatelight::GatePose")]
pub struct GatePose {
    /// World frame, metres.
    pub position: [f64; 3],
    /// World yaw of the gate's normal, radians.
    pub yaw: f64,
    pub confidence: f32,
    /// Distance from the camera, metres.
    pub range_m: f32,
    /// 1: the distance is the gate outline's fitted to the image (free of the network's
    /// bias to this gate); 0: the network's.
    pub fitted: u32,
    pub _reserved: u32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("gatelight::GatePoses")]
pub struct GatePoses {
    pub version: u32,
    pub count: u32,
    pub seq: u64,
    pub stamps: Stamps,
    pub model_version: u64,
    /// Where the camera was (world, metres): the ray of each gate, along which its
    /// distance is the least certain.
    pub camera_position: [f64; 3],
    /// World from camera (unit quaternion `w, x, y, z`; the optical axis is the camera's
    /// +z): where the camera looked, so the map can tell which gates it should have seen.
    pub camera_orientation: [f64; 4],
    pub items: [GatePose; MAX_DETECTIONS],
}

/// A gate of the map, filtered over its observations.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("gatelight::MapGate")]
pub struct MapGate {
    pub id: u32,
    pub observations: u32,
    pub position: [f64; 3],
    pub yaw: f64,
    /// Variances of x, y, z (m²) and yaw (rad²).
    pub variance: [f64; 4],
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("gatelight::GateMap")]
pub struct GateMap {
    pub version: u32,
    pub count: u32,
    /// The frame whose observations made this update.
    pub seq: u64,
    pub stamps: Stamps,
    pub updates: u64,
    pub items: [MapGate; MAX_GATES],
}

/// A gate of the recording's ground truth.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("gatelight::TruthGate")]
pub struct TruthGate {
    pub id: u32,
    pub _reserved: u32,
    pub position: [f64; 3],
    pub yaw: f64,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("gatelight::Truth")]
pub struct Truth {
    pub version: u32,
    pub count: u32,
    pub seq: u64,
    pub stamps: Stamps,
    pub items: [TruthGate; MAX_GATES],
}

/// The user header of a weights message; the payload is a safetensors file.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("gatelight::WeightsHeader")]
pub struct WeightsHeader {
    pub version: u32,
    pub _reserved: u32,
    /// Increases with every publication of one publisher generation.
    pub weights_version: u64,
    /// Changes when the publisher restarts (its start time), so versions restart safely.
    pub generation: u64,
    /// Payload bytes.
    pub length: u64,
    /// FNV-1a 64 of the payload.
    pub checksum: u64,
    /// Training steps behind these weights.
    pub step: u64,
    pub validation_ap: f64,
    pub validation_loss: f64,
}

/// What a stage reports once a second (and its heartbeat).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("gatelight::StageStats")]
pub struct StageStats {
    pub version: u32,
    pub pid: u32,
    /// The stage's name, NUL-padded ASCII.
    pub stage: [u8; 16],
    pub beat: u64,
    pub sent_ns: u64,
    pub frames_in: u64,
    pub frames_out: u64,
    /// Frames that arrived after a newer one had replaced them, or that were skipped.
    pub dropped: u64,
    /// Bad input skipped (named in the stage's log).
    pub bad: u64,
    /// Processing latency of this stage over its life, nanoseconds.
    pub latency_p50_ns: u64,
    pub latency_p99_ns: u64,
    pub latency_max_ns: u64,
    /// Capture to this stage's output.
    pub since_capture_p50_ns: u64,
    pub since_capture_p99_ns: u64,
    pub since_capture_max_ns: u64,
    pub model_version: u64,
    /// Weights: published (learner), swapped in and rejected (infer).
    pub weights_published: u64,
    pub weights_swapped: u64,
    pub weights_rejected: u64,
    /// Processing latency split: frames with no model being built or swapped in
    /// (`steady`), and frames while one was (`swap`, infer only).
    pub steady_p50_ns: u64,
    pub steady_p99_ns: u64,
    pub steady_max_ns: u64,
    pub swap_frames: u64,
    pub swap_p50_ns: u64,
    pub swap_p99_ns: u64,
    pub swap_max_ns: u64,
    /// Frames with no drone pose close enough in time (pose, learner): detected, not
    /// mapped.
    pub no_pose: u64,
    /// Frame deadlines a live camera missed.
    pub stalls: u64,
    /// A flight controller's clock less the local one (odometry), and its jitter.
    pub clock_offset_ns: i64,
    pub clock_jitter_ns: u64,
}

impl StageStats {
    pub fn stage_name(&self) -> &str {
        let end = self.stage.iter().position(|&b| b == 0).unwrap_or(16);
        std::str::from_utf8(&self.stage[..end]).unwrap_or("?")
    }

    pub fn set_stage_name(&mut self, name: &str) {
        self.stage = [0; 16];
        for (d, s) in self.stage.iter_mut().zip(name.bytes().take(15)) {
            *d = s;
        }
    }
}

/// The filled part of a fixed-size list message: its first `count` items (no more than
/// it holds, whatever `count` a writer put there).
macro_rules! filled_items {
    ($($t:ty => $item:ty),* $(,)?) => {$(
        impl $t {
            pub fn filled(&self) -> &[$item] {
                &self.items[..(self.count as usize).min(self.items.len())]
            }
        }
    )*};
}

filled_items!(
    Detections => Detection,
    GatePoses => GatePose,
    GateMap => MapGate,
    Truth => TruthGate,
);

/// FNV-1a, 64 bit: a checksum any client can compute in a few lines (not a MAC).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_are_the_documented_ones() {
        use std::mem::{offset_of, size_of};
        assert_eq!(size_of::<Stamps>(), 48);
        assert_eq!(size_of::<FrameHeader>(), 80);
        assert_eq!(offset_of!(FrameHeader, seq), 16);
        assert_eq!(offset_of!(FrameHeader, stamps), 24);
        assert_eq!(offset_of!(FrameHeader, light_percent), 72);
        assert_eq!(offset_of!(FrameHeader, frame), 76);
        assert_eq!(size_of::<DronePose>(), 168);
        assert_eq!(offset_of!(DronePose, variance), 120);
        assert_eq!(size_of::<Detection>(), 32);
        assert_eq!(size_of::<Detections>(), 80 + 12 * 32);
        assert_eq!(offset_of!(Detections, items), 80);
        assert_eq!(size_of::<GatePose>(), 48);
        assert_eq!(offset_of!(GatePose, fitted), 40);
        assert_eq!(size_of::<GatePoses>(), 128 + 12 * 48);
        assert_eq!(offset_of!(GatePoses, camera_position), 72);
        assert_eq!(offset_of!(GatePoses, camera_orientation), 96);
        assert_eq!(offset_of!(GatePoses, items), 128);
        assert_eq!(size_of::<MapGate>(), 72);
        assert_eq!(size_of::<GateMap>(), 72 + 16 * 72);
        assert_eq!(offset_of!(GateMap, items), 72);
        assert_eq!(size_of::<TruthGate>(), 40);
        assert_eq!(size_of::<Truth>(), 64 + 16 * 40);
        assert_eq!(size_of::<WeightsHeader>(), 64);
        assert_eq!(size_of::<StageStats>(), 240);
        assert_eq!(offset_of!(StageStats, no_pose), 208);
    }

    #[test]
    fn type_names_are_pinned() {
        // SAFETY: type_name only returns the pinned string.
        unsafe {
            assert_eq!(FrameHeader::type_name(), "gatelight::FrameHeader");
            assert_eq!(GateMap::type_name(), "gatelight::GateMap");
            assert_eq!(WeightsHeader::type_name(), "gatelight::WeightsHeader");
        }
    }

    #[test]
    fn fnv1a64_of_known_strings() {
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_f739_67e8);
    }

    #[test]
    fn stage_names_round_trip_and_truncate() {
        let mut s = StageStats::default();
        s.set_stage_name("infer");
        assert_eq!(s.stage_name(), "infer");
        s.set_stage_name("a-very-long-stage-name");
        assert_eq!(s.stage_name(), "a-very-long-sta");
    }

    #[test]
    fn the_monotonic_clock_moves_forward() {
        let a = now_ns();
        let b = now_ns();
        assert!(b >= a && a > 0);
    }
}
