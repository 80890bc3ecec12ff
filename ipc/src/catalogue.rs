//! Every service of the stack in one place: its name under the domain, its payload and
//! its QoS. Each stream has a paired event service of the same name, so consumers wait
//! in a WaitSet instead of polling.

/// The streams of the stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stream {
    /// Raw camera frames: [`crate::messages::FrameHeader`] + bytes.
    Frames,
    /// Pencil-filtered 160x120 u8 model input: `FrameHeader` + bytes.
    Pencil,
    DronePose,
    /// The recording's gates, when it has them.
    Truth,
    Detections,
    GatePoses,
    Map,
    /// Safetensors bytes with a [`crate::messages::WeightsHeader`].
    Weights,
    /// Every stage's [`crate::messages::StageStats`]: heartbeat and statistics.
    Stats,
}

/// Delivery of one stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples a late subscriber gets on connecting.
    pub history: usize,
    /// Samples a subscriber holds before the oldest is overwritten.
    pub buffer: usize,
    /// Latest-wins: a full buffer overwrites its oldest sample instead of blocking the
    /// publisher.
    pub safe_overflow: bool,
    pub max_publishers: usize,
    pub max_subscribers: usize,
}

impl Stream {
    pub const ALL: [Stream; 9] = [
        Self::Frames,
        Self::Pencil,
        Self::DronePose,
        Self::Truth,
        Self::Detections,
        Self::GatePoses,
        Self::Map,
        Self::Weights,
        Self::Stats,
    ];

    /// The service name (the domain separates deployments, not the name).
    pub fn name(self) -> &'static str {
        match self {
            Self::Frames => "gatelight/frames",
            Self::Pencil => "gatelight/pencil",
            Self::DronePose => "gatelight/drone_pose",
            Self::Truth => "gatelight/truth",
            Self::Detections => "gatelight/detections",
            Self::GatePoses => "gatelight/gate_poses",
            Self::Map => "gatelight/map",
            Self::Weights => "gatelight/weights",
            Self::Stats => "gatelight/stats",
        }
    }

    pub fn qos(self) -> Qos {
        let sensor = Qos {
            history: 0,
            buffer: 1,
            safe_overflow: true,
            max_publishers: 2,
            max_subscribers: 8,
        };
        match self {
            // Poses are looked up by time between two samples, and a flight controller
            // streams them faster than frames come: none of them is dropped.
            Self::DronePose => Qos {
                buffer: 32,
                ..sensor
            },
            // The truth of a frame is matched by sequence number, so a few are kept.
            Self::Truth => Qos {
                buffer: 8,
                ..sensor
            },
            // A stage that starts late gets the current map and weights at once.
            Self::Map => Qos {
                history: 1,
                ..sensor
            },
            Self::Weights => Qos {
                history: 1,
                buffer: 1,
                ..sensor
            },
            // Many stages, one reader (the supervisor): room for a second of them.
            Self::Stats => Qos {
                buffer: 64,
                max_publishers: 16,
                ..sensor
            },
            _ => sensor,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_sensor_streams_are_latest_wins() {
        let mut names: Vec<_> = Stream::ALL.iter().map(|s| s.name()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), Stream::ALL.len());
        for s in [Stream::Frames, Stream::Pencil, Stream::Detections] {
            let q = s.qos();
            assert!(q.safe_overflow && q.buffer == 1 && q.history == 0, "{s:?}");
        }
        assert_eq!(Stream::Weights.qos().history, 1);
        assert_eq!(Stream::Map.qos().history, 1);
    }
}
