//! The drone's pose from a PX4 or ArduPilot flight controller over MAVLink 2
//! (docs/SENSORS.md, "Pose from the flight controller").
//!
//! [`PoseProtocol`] is the protocol without a transport: it turns ODOMETRY (or, from an
//! autopilot that does not stream it, LOCAL_POSITION_NED with ATTITUDE_QUATERNION) into
//! [`PoseSample`]s on the local clock, aligns the clocks with TIMESYNC, and says what to
//! send (heartbeats, TIMESYNC requests and answers, MAV_CMD_SET_MESSAGE_INTERVAL).
//! [`MavlinkLink`] carries it: UDP handled here, a datagram at a time, so that a datagram
//! holding no valid message is seen and counted (the crate's own UDP reader skips such
//! bytes silently); TCP and serial through the crate's connections.

use std::collections::VecDeque;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::Arc;
use std::time::Duration;

use mavlink::dialects::common::{
    ATTITUDE_QUATERNION_DATA, COMMAND_LONG_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA,
    MavAutopilot, MavCmd, MavFrame, MavMessage, MavModeFlag, MavState, MavType, ODOMETRY_DATA,
    TIMESYNC_DATA,
};
use mavlink::{MavConnection, MavHeader, MavlinkReader};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::clock::{ClockReport, ClockSync};
use crate::conventions::WorldAlignment;
use crate::track::{PoseSample, UNKNOWN_VARIANCE, Variance};

/// MAV_COMP_ID_ONBOARD_COMPUTER: the component a companion computer speaks as.
pub const COMPANION_COMPONENT: u8 = 191;
/// The messages asked for: ODOMETRY, and the pair an autopilot without it streams.
pub const ODOMETRY_ID: u32 = 331;
pub const LOCAL_POSITION_NED_ID: u32 = 32;
pub const ATTITUDE_QUATERNION_ID: u32 = 31;
/// An attitude further than this from a position in time is not paired with it.
const PAIRING_NS: u64 = 50_000_000;

/// A pose this much older than the newest one is from a restarted autopilot clock, not
/// a late message: no link holds a message back for a second.
const CLOCK_RESTART_NS: u64 = 1_000_000_000;

/// What the protocol made of one message.
#[derive(Debug, Clone, PartialEq)]
pub enum Handled {
    Pose(PoseSample),
    /// Something to send back (an answer to the autopilot's own TIMESYNC request).
    Reply(MavMessage),
    /// Taken in (a clock sample, an attitude waiting for its position, a heartbeat).
    Used,
    /// Not of interest.
    Ignored,
    /// Unusable, with the reason (counted as bad input).
    Bad(String),
    /// A pose no newer than the newest one taken (repeated or reordered on the link, or
    /// a burst of copies): left out, so that every pose passed on is newer than the last.
    Stale {
        remote_ns: u64,
        newest_ns: u64,
    },
}

/// Counts of what came in.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ProtocolCounts {
    pub odometry: u64,
    pub local_position: u64,
    pub attitude: u64,
    pub timesync_replies: u64,
    pub bad: u64,
}

/// The MAVLink pose protocol of one flight controller.
pub struct PoseProtocol {
    alignment: WorldAlignment,
    clock: ClockSync,
    attitudes: VecDeque<(u64, UnitQuaternion<f64>)>,
    /// The autopilot's system and component, from its first message.
    target: Option<(u8, u8)>,
    streams_odometry: bool,
    /// The remote time of the newest pose taken.
    newest_pose_ns: Option<u64>,
    pub counts: ProtocolCounts,
}

impl PoseProtocol {
    pub fn new(alignment: WorldAlignment) -> Self {
        Self {
            alignment,
            clock: ClockSync::new(16),
            attitudes: VecDeque::new(),
            target: None,
            streams_odometry: false,
            newest_pose_ns: None,
            counts: ProtocolCounts::default(),
        }
    }

    pub fn clock(&self) -> Option<ClockReport> {
        self.clock.report()
    }

    /// The autopilot heard from, as (system, component).
    pub fn target(&self) -> Option<(u8, u8)> {
        self.target
    }

    /// The header this side sends with: the vehicle's system id, the companion's
    /// component.
    pub fn header(&self, sequence: u8) -> MavHeader {
        MavHeader {
            system_id: self.target.map_or(1, |t| t.0),
            component_id: COMPANION_COMPONENT,
            sequence,
        }
    }

    pub fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    /// A TIMESYNC request stamped with the local time it leaves at.
    pub fn timesync_request(local_ns: u64) -> MavMessage {
        MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: local_ns as i64,
        })
    }

    /// MAV_CMD_SET_MESSAGE_INTERVAL for ODOMETRY and the position and attitude pair, at
    /// `rate_hz` each (the autopilot streams what it has).
    pub fn interval_requests(&self, rate_hz: f64) -> Vec<MavMessage> {
        let (system, component) = self.target.unwrap_or((1, 1));
        let interval_us = (1e6 / rate_hz.max(1e-3)) as f32;
        [ODOMETRY_ID, LOCAL_POSITION_NED_ID, ATTITUDE_QUATERNION_ID]
            .into_iter()
            .map(|id| {
                MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                    target_system: system,
                    target_component: component,
                    command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                    confirmation: 0,
                    param1: id as f32,
                    param2: interval_us,
                    param3: 0.0,
                    param4: 0.0,
                    param5: 0.0,
                    param6: 0.0,
                    param7: 0.0,
                })
            })
            .collect()
    }

    /// One message from the link, received at `local_ns`.
    pub fn handle(&mut self, header: &MavHeader, msg: &MavMessage, local_ns: u64) -> Handled {
        if header.component_id == COMPANION_COMPONENT {
            // Our own kind (another companion, or an echo): not the autopilot.
            return Handled::Ignored;
        }
        let handled = match msg {
            MavMessage::ODOMETRY(o) => self.odometry(o, local_ns),
            MavMessage::LOCAL_POSITION_NED(p) => self.local_position(p, local_ns),
            MavMessage::ATTITUDE_QUATERNION(a) => self.attitude(a, local_ns),
            MavMessage::TIMESYNC(t) => self.timesync(t, local_ns),
            MavMessage::HEARTBEAT(h) if h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID => {
                Handled::Used
            }
            _ => Handled::Ignored,
        };
        if handled != Handled::Ignored && self.target.is_none() {
            self.target = Some((header.system_id, header.component_id));
        }
        if let Handled::Bad(_) = handled {
            self.counts.bad += 1;
        }
        handled
    }

    /// The newest pose's remote time where a pose of `remote_ns` is no newer; else the
    /// pose is taken as the newest. One more than [`CLOCK_RESTART_NS`] older is the
    /// autopilot's clock started again (a reboot), and is taken.
    fn stale_behind(&mut self, remote_ns: u64) -> Option<u64> {
        match self.newest_pose_ns {
            Some(newest) if remote_ns <= newest && newest - remote_ns <= CLOCK_RESTART_NS => {
                Some(newest)
            }
            _ => {
                self.newest_pose_ns = Some(remote_ns);
                None
            }
        }
    }

    /// The remote time of a message on the local clock (the arrival estimate learns
    /// from every stamped message).
    fn local_time(&mut self, remote_ns: u64, local_ns: u64) -> u64 {
        self.clock.arrival(remote_ns, local_ns);
        self.clock.to_local(remote_ns).unwrap_or(local_ns)
    }

    fn odometry(&mut self, o: &ODOMETRY_DATA, local_ns: u64) -> Handled {
        self.counts.odometry += 1;
        self.streams_odometry = true;
        // The local frames that are NED, or FRD (NED with an arbitrary heading, which
        // the alignment's yaw takes up); the dialect has dropped the older *_NED ones.
        let ned_like = matches!(
            o.frame_id,
            MavFrame::MAV_FRAME_LOCAL_NED | MavFrame::MAV_FRAME_LOCAL_FRD
        );
        if !ned_like {
            return Handled::Bad(format!(
                "ODOMETRY in frame {:?}: only NED and FRD local frames are taken",
                o.frame_id
            ));
        }
        let Some(q) = unit_quaternion(o.q) else {
            return Handled::Bad(format!("ODOMETRY quaternion {:?} is not a rotation", o.q));
        };
        let position = Vector3::new(o.x as f64, o.y as f64, o.z as f64);
        if !position.iter().all(|v| v.is_finite()) {
            return Handled::Bad(format!("ODOMETRY position {position:?} is not finite"));
        }
        let remote_ns = o.time_usec.saturating_mul(1000);
        if let Some(newest_ns) = self.stale_behind(remote_ns) {
            return Handled::Stale {
                remote_ns,
                newest_ns,
            };
        }
        let t_ns = self.local_time(remote_ns, local_ns);
        Handled::Pose(PoseSample {
            t_ns,
            pose: self.alignment.pose_from_ned(position, q),
            variance: self
                .alignment
                .variance_from_ned(diagonal_variance(&o.pose_covariance)),
        })
    }

    fn attitude(&mut self, a: &ATTITUDE_QUATERNION_DATA, local_ns: u64) -> Handled {
        self.counts.attitude += 1;
        let Some(q) = unit_quaternion([a.q1, a.q2, a.q3, a.q4]) else {
            return Handled::Bad(format!(
                "ATTITUDE_QUATERNION ({}, {}, {}, {}) is not a rotation",
                a.q1, a.q2, a.q3, a.q4
            ));
        };
        let remote = a.time_boot_ms as u64 * 1_000_000;
        if self.attitudes.back().is_some_and(|(t, _)| *t >= remote) {
            // Out of order or repeated: the pairing needs them ordered.
            return Handled::Used;
        }
        self.attitudes.push_back((remote, q));
        if self.attitudes.len() > 16 {
            self.attitudes.pop_front();
        }
        let _ = self.local_time(remote, local_ns);
        Handled::Used
    }

    fn local_position(&mut self, p: &LOCAL_POSITION_NED_DATA, local_ns: u64) -> Handled {
        self.counts.local_position += 1;
        if self.streams_odometry {
            // ODOMETRY carries both; the pair would give every pose twice.
            return Handled::Used;
        }
        let remote = p.time_boot_ms as u64 * 1_000_000;
        let position = Vector3::new(p.x as f64, p.y as f64, p.z as f64);
        if !position.iter().all(|v| v.is_finite()) {
            return Handled::Bad(format!("LOCAL_POSITION_NED {position:?} is not finite"));
        }
        let Some(q) = self.attitude_at(remote) else {
            // No attitude near enough yet: the position alone is no pose.
            let _ = self.local_time(remote, local_ns);
            return Handled::Used;
        };
        if let Some(newest_ns) = self.stale_behind(remote) {
            return Handled::Stale {
                remote_ns: remote,
                newest_ns,
            };
        }
        let t_ns = self.local_time(remote, local_ns);
        Handled::Pose(PoseSample {
            t_ns,
            pose: self.alignment.pose_from_ned(position, q),
            variance: UNKNOWN_VARIANCE,
        })
    }

    /// The attitude at a remote time, slerped between the two attitudes around it, or the
    /// nearest one within [`PAIRING_NS`].
    fn attitude_at(&self, remote: u64) -> Option<UnitQuaternion<f64>> {
        let after = self.attitudes.iter().position(|(t, _)| *t >= remote);
        match after {
            Some(0) => {
                let (t, q) = self.attitudes[0];
                (t - remote <= PAIRING_NS).then_some(q)
            }
            Some(i) => {
                let (ta, qa) = self.attitudes[i - 1];
                let (tb, qb) = self.attitudes[i];
                if tb - ta > 2 * PAIRING_NS {
                    return None;
                }
                let s = (remote - ta) as f64 / (tb - ta).max(1) as f64;
                Some(qa.try_slerp(&qb, s, 1e-9).unwrap_or(qa))
            }
            None => {
                let (t, q) = *self.attitudes.back()?;
                (remote - t <= PAIRING_NS).then_some(q)
            }
        }
    }

    fn timesync(&mut self, t: &TIMESYNC_DATA, local_ns: u64) -> Handled {
        if t.tc1 == 0 {
            // The autopilot syncing to us: answer with our time, its stamp mirrored.
            return Handled::Reply(MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: local_ns as i64,
                ts1: t.ts1,
            }));
        }
        if t.tc1 < 0 || t.ts1 < 0 {
            return Handled::Bad(format!(
                "TIMESYNC with negative stamps ({}, {})",
                t.tc1, t.ts1
            ));
        }
        if self.clock.round_trip(t.ts1 as u64, t.tc1 as u64, local_ns) {
            self.counts.timesync_replies += 1;
            Handled::Used
        } else {
            Handled::Bad(format!(
                "TIMESYNC reply to a request from the future (ts1 {})",
                t.ts1
            ))
        }
    }
}

/// A MAVLink quaternion (w, x, y, z) as a rotation, if it is one (norm within 1 %).
fn unit_quaternion(q: [f32; 4]) -> Option<UnitQuaternion<f64>> {
    let q = Quaternion::new(q[0] as f64, q[1] as f64, q[2] as f64, q[3] as f64);
    let n = q.norm();
    (q.coords.iter().all(|v| v.is_finite()) && (n - 1.0).abs() < 0.01)
        .then(|| UnitQuaternion::from_quaternion(q))
}

/// The diagonal of ODOMETRY's upper-triangular 6x6 covariance (NaN first: unknown).
fn diagonal_variance(upper: &[f32; 21]) -> Variance {
    if upper[0].is_nan() {
        return UNKNOWN_VARIANCE;
    }
    // Row r of the upper triangle starts at r * 6 - r * (r - 1) / 2.
    let mut v = [0.0; 6];
    for (r, out) in v.iter_mut().enumerate() {
        let x = upper[r * 6 - r * r.saturating_sub(1) / 2] as f64;
        *out = if x.is_finite() && x >= 0.0 {
            x
        } else {
            f64::NAN
        };
    }
    v
}

/// How a MAVLink connection string failed.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error(
        "`{0}` is not a MAVLink connection (udpin:HOST:PORT, udpout:HOST:PORT, tcpin:, tcpout:, serial:PORT:BAUD)"
    )]
    Address(String),
    #[error("{address}: {source}")]
    Io {
        address: String,
        source: std::io::Error,
    },
    #[error("{address}: the link closed: {reason}")]
    Closed { address: String, reason: String },
}

/// What one receive gave.
// Returned by value once per message and matched at once: a box would allocate for
// every message.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum Received {
    Message(MavHeader, MavMessage),
    /// A datagram (or a stream's bytes) with no valid MAVLink message.
    Garbage(String),
    /// Nothing within the timeout.
    Quiet,
}

enum Transport {
    Udp {
        socket: UdpSocket,
        /// Where to send: the udpout target, or whoever spoke to a udpin socket last.
        peer: Option<SocketAddr>,
        fixed_peer: bool,
        buffer: Vec<u8>,
        parsed: VecDeque<(MavHeader, MavMessage)>,
    },
    Stream {
        connection: Arc<mavlink::Connection<MavMessage>>,
        incoming: std::sync::mpsc::Receiver<Result<(MavHeader, MavMessage), String>>,
    },
}

/// A MAVLink connection by the `mavlink` crate's address strings.
pub struct MavlinkLink {
    address: String,
    transport: Transport,
    sequence: u8,
}

impl MavlinkLink {
    pub fn open(address: &str) -> Result<Self, LinkError> {
        let io = |source| LinkError::Io {
            address: address.to_string(),
            source,
        };
        let resolve = |hostport: &str| -> Result<SocketAddr, LinkError> {
            hostport
                .to_socket_addrs()
                .map_err(io)?
                .next()
                .ok_or_else(|| LinkError::Address(address.to_string()))
        };
        let transport = if let Some(hostport) = address.strip_prefix("udpin:") {
            let socket = UdpSocket::bind(resolve(hostport)?).map_err(io)?;
            Transport::Udp {
                socket,
                peer: None,
                fixed_peer: false,
                buffer: vec![0; 65_536],
                parsed: VecDeque::new(),
            }
        } else if let Some(hostport) = address.strip_prefix("udpout:") {
            let target = resolve(hostport)?;
            let any: SocketAddr = if target.is_ipv4() {
                "0.0.0.0:0"
            } else {
                "[::]:0"
            }
            .parse()
            .map_err(|_| LinkError::Address(address.to_string()))?;
            let socket = UdpSocket::bind(any).map_err(io)?;
            Transport::Udp {
                socket,
                peer: Some(target),
                fixed_peer: true,
                buffer: vec![0; 65_536],
                parsed: VecDeque::new(),
            }
        } else if ["tcpin:", "tcpout:", "serial:"]
            .iter()
            .any(|p| address.starts_with(p))
        {
            let connection = Arc::new(mavlink::connect::<MavMessage>(address).map_err(io)?);
            let (tx, incoming) = std::sync::mpsc::sync_channel(256);
            let reader = connection.clone();
            // The crate's connections block in recv; a thread of their own lets the
            // stage wait with a timeout. It ends when the stage's side goes.
            std::thread::spawn(move || {
                loop {
                    let r = reader.recv().map_err(|e| e.to_string());
                    let closed = matches!(&r, Err(e) if e.contains("UnexpectedEof") || e.contains("BrokenPipe"));
                    if tx.send(r).is_err() || closed {
                        return;
                    }
                }
            });
            Transport::Stream {
                connection,
                incoming,
            }
        } else {
            return Err(LinkError::Address(address.to_string()));
        };
        Ok(Self {
            address: address.to_string(),
            transport,
            sequence: 0,
        })
    }

    pub fn address(&self) -> &str {
        &self.address
    }

    /// The next message, waiting at most `timeout`.
    pub fn recv(&mut self, timeout: Duration) -> Result<Received, LinkError> {
        let address = self.address.clone();
        match &mut self.transport {
            Transport::Udp {
                socket,
                peer,
                fixed_peer,
                buffer,
                parsed,
            } => {
                if let Some((h, m)) = parsed.pop_front() {
                    return Ok(Received::Message(h, m));
                }
                socket
                    .set_read_timeout(Some(timeout.max(Duration::from_micros(100))))
                    .map_err(|source| LinkError::Io {
                        address: address.clone(),
                        source,
                    })?;
                let (n, from) = match socket.recv_from(buffer) {
                    Ok(r) => r,
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                        ) =>
                    {
                        return Ok(Received::Quiet);
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {
                        return Ok(Received::Quiet);
                    }
                    Err(source) => return Err(LinkError::Io { address, source }),
                };
                let mut reader = MavlinkReader::new(&buffer[..n]);
                while let Ok(m) = reader.read_any_message::<MavMessage>() {
                    parsed.push_back(m);
                }
                match parsed.pop_front() {
                    Some((h, m)) => {
                        if !*fixed_peer {
                            *peer = Some(from);
                        }
                        Ok(Received::Message(h, m))
                    }
                    None => Ok(Received::Garbage(format!(
                        "a {n}-byte datagram from {from} holds no valid MAVLink message"
                    ))),
                }
            }
            Transport::Stream { incoming, .. } => match incoming.recv_timeout(timeout) {
                Ok(Ok((h, m))) => Ok(Received::Message(h, m)),
                Ok(Err(reason))
                    if reason.contains("UnexpectedEof") || reason.contains("BrokenPipe") =>
                {
                    Err(LinkError::Closed { address, reason })
                }
                Ok(Err(reason)) => Ok(Received::Garbage(reason)),
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => Ok(Received::Quiet),
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => Err(LinkError::Closed {
                    address,
                    reason: "the reader stopped".into(),
                }),
            },
        }
    }

    /// Sends one message with `header`'s ids (its sequence is the link's own). A udpin
    /// link that has heard nobody yet has nowhere to send and drops it.
    pub fn send(&mut self, header: MavHeader, msg: &MavMessage) -> Result<(), LinkError> {
        let header = MavHeader {
            sequence: self.sequence,
            ..header
        };
        self.sequence = self.sequence.wrapping_add(1);
        let io = |source| LinkError::Io {
            address: self.address.clone(),
            source,
        };
        match &self.transport {
            Transport::Udp { socket, peer, .. } => {
                let Some(peer) = peer else {
                    return Ok(());
                };
                let mut bytes = Vec::with_capacity(280);
                mavlink::write_v2_msg(&mut bytes, header, msg)
                    .map_err(|e| io(std::io::Error::other(e.to_string())))?;
                socket.send_to(&bytes, peer).map_err(io)?;
            }
            Transport::Stream { connection, .. } => {
                connection
                    .send(&header, msg)
                    .map_err(|e| io(std::io::Error::other(e.to_string())))?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(component: u8) -> MavHeader {
        MavHeader {
            system_id: 1,
            component_id: component,
            sequence: 0,
        }
    }

    fn odometry(time_usec: u64, x: f32, q: [f32; 4]) -> MavMessage {
        let mut cov = [0.0f32; 21];
        cov[0] = 0.01; // x
        cov[6] = 0.04; // y
        cov[11] = 0.09; // z
        cov[15] = 0.001; // roll
        cov[18] = 0.002; // pitch
        cov[20] = 0.003; // yaw
        MavMessage::ODOMETRY(ODOMETRY_DATA {
            time_usec,
            frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
            child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
            x,
            y: 2.0,
            z: -1.5,
            q,
            pose_covariance: cov,
            ..ODOMETRY_DATA::default()
        })
    }

    #[test]
    fn a_repeated_or_reordered_pose_is_stale_and_a_restarted_clock_is_taken() {
        let mut p = PoseProtocol::new(WorldAlignment::default());
        let q = [1.0, 0.0, 0.0, 0.0];
        let at = |p: &mut PoseProtocol, usec: u64| p.handle(&header(1), &odometry(usec, 1.0, q), 5);
        assert!(matches!(at(&mut p, 5_000_000), Handled::Pose(_)));
        assert!(matches!(at(&mut p, 5_020_000), Handled::Pose(_)));
        // A copy, then one held back behind the next.
        assert_eq!(
            at(&mut p, 5_020_000),
            Handled::Stale {
                remote_ns: 5_020_000_000,
                newest_ns: 5_020_000_000
            }
        );
        assert!(matches!(at(&mut p, 5_010_000), Handled::Stale { .. }));
        assert!(matches!(at(&mut p, 5_030_000), Handled::Pose(_)));
        // The autopilot rebooted: its clock starts again near zero.
        assert!(matches!(at(&mut p, 40_000), Handled::Pose(_)));
        assert!(matches!(at(&mut p, 30_000), Handled::Stale { .. }));
        assert_eq!(p.counts.bad, 0);
    }

    #[test]
    fn odometry_becomes_a_world_pose_with_its_variance() {
        let mut p = PoseProtocol::new(WorldAlignment::default());
        let h = p.handle(
            &header(1),
            &odometry(2_000_000, 1.0, [1.0, 0.0, 0.0, 0.0]),
            5,
        );
        let Handled::Pose(s) = h else {
            panic!("{h:?}");
        };
        let v = s.pose.translation.vector;
        assert!((v - Vector3::new(2.0, 1.0, 1.5)).norm() < 1e-6, "{v}");
        // North and east swap in the world; the attitude variances stay.
        let want = [0.04, 0.01, 0.09, 0.001, 0.002, 0.003];
        for (a, b) in s.variance.iter().zip(want) {
            assert!((a - b).abs() < 1e-7, "{:?}", s.variance);
        }
        assert_eq!(p.target(), Some((1, 1)));
        assert_eq!(p.counts.odometry, 1);
    }

    #[test]
    fn a_bad_quaternion_or_frame_is_refused_with_its_reason() {
        let mut p = PoseProtocol::new(WorldAlignment::default());
        let h = p.handle(&header(1), &odometry(1, 0.0, [0.0; 4]), 5);
        assert!(
            matches!(&h, Handled::Bad(r) if r.contains("quaternion")),
            "{h:?}"
        );
        let MavMessage::ODOMETRY(mut o) = odometry(1, 0.0, [1.0, 0.0, 0.0, 0.0]) else {
            unreachable!()
        };
        o.frame_id = MavFrame::MAV_FRAME_LOCAL_ENU;
        let h = p.handle(&header(1), &MavMessage::ODOMETRY(o), 5);
        assert!(
            matches!(&h, Handled::Bad(r) if r.contains("MAV_FRAME_LOCAL_ENU")),
            "{h:?}"
        );
        let h = p.handle(&header(1), &odometry(1, f32::NAN, [1.0, 0.0, 0.0, 0.0]), 5);
        assert!(
            matches!(&h, Handled::Bad(r) if r.contains("finite")),
            "{h:?}"
        );
        assert_eq!(p.counts.bad, 3);
    }

    #[test]
    fn timesync_replies_put_autopilot_stamps_on_the_local_clock() {
        let mut p = PoseProtocol::new(WorldAlignment::default());
        // The autopilot's clock is 3 s behind ours; the round trip takes 2 ms.
        let sent = 10_000_000_000u64;
        let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: (sent - 3_000_000_000 + 1_000_000) as i64,
            ts1: sent as i64,
        });
        assert_eq!(
            p.handle(&header(1), &reply, sent + 2_000_000),
            Handled::Used
        );
        let r = p.clock().unwrap();
        assert_eq!(r.offset_ns, -3_000_000_000);
        // A pose stamped 7.5 s on the autopilot is at 10.5 s here, whenever it arrives.
        let h = p.handle(
            &header(1),
            &odometry(7_500_000, 0.0, [1.0, 0.0, 0.0, 0.0]),
            10_600_000_000,
        );
        assert!(
            matches!(h, Handled::Pose(s) if s.t_ns == 10_500_000_000),
            "{h:?}"
        );
    }

    #[test]
    fn the_autopilot_asking_for_our_time_is_answered() {
        let mut p = PoseProtocol::new(WorldAlignment::default());
        let ask = MavMessage::TIMESYNC(TIMESYNC_DATA { tc1: 0, ts1: 42 });
        let Handled::Reply(MavMessage::TIMESYNC(t)) = p.handle(&header(1), &ask, 777) else {
            panic!("no answer");
        };
        assert_eq!((t.tc1, t.ts1), (777, 42));
    }

    #[test]
    fn position_and_attitude_pair_into_a_pose() {
        let mut p = PoseProtocol::new(WorldAlignment::default());
        let att = |ms: u32, yaw: f64| {
            let q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
            MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                time_boot_ms: ms,
                q1: q.w as f32,
                q2: q.i as f32,
                q3: q.j as f32,
                q4: q.k as f32,
                ..ATTITUDE_QUATERNION_DATA::default()
            })
        };
        let pos = |ms: u32| {
            MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: ms,
                x: 1.0,
                ..LOCAL_POSITION_NED_DATA::default()
            })
        };
        assert_eq!(
            p.handle(&header(1), &pos(90), 1),
            Handled::Used,
            "no attitude yet"
        );
        p.handle(&header(1), &att(100, 0.0), 2);
        p.handle(&header(1), &att(120, 0.2), 3);
        let Handled::Pose(s) = p.handle(&header(1), &pos(110), 4) else {
            panic!("no pose");
        };
        // Yaw 0.1 rad east of north in NED; facing north is world +y.
        let fwd = s.pose.rotation * Vector3::x();
        assert!(
            (fwd.x - 0.1f64.sin()).abs() < 1e-6 && (fwd.y - 0.1f64.cos()).abs() < 1e-6,
            "{fwd}"
        );
        assert!(s.variance.iter().all(|v| v.is_nan()));
        // Once ODOMETRY comes, the pair no longer makes poses.
        p.handle(&header(1), &odometry(200_000, 0.0, [1.0, 0.0, 0.0, 0.0]), 5);
        assert_eq!(p.handle(&header(1), &pos(130), 6), Handled::Used);
    }

    #[test]
    fn our_own_component_is_not_the_autopilot() {
        let mut p = PoseProtocol::new(WorldAlignment::default());
        let h = p.handle(
            &header(COMPANION_COMPONENT),
            &odometry(1, 0.0, [1.0, 0.0, 0.0, 0.0]),
            5,
        );
        assert_eq!(h, Handled::Ignored);
        assert_eq!(p.target(), None);
    }

    #[test]
    fn interval_requests_name_the_streams_and_the_rate() {
        let p = PoseProtocol::new(WorldAlignment::default());
        let asks = p.interval_requests(50.0);
        let ids: Vec<_> = asks
            .iter()
            .map(|m| match m {
                MavMessage::COMMAND_LONG(c) => {
                    assert_eq!(c.command, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL);
                    assert_eq!(c.param2, 20_000.0);
                    c.param1 as u32
                }
                other => panic!("{other:?}"),
            })
            .collect();
        assert_eq!(ids, vec![331, 32, 31]);
    }

    #[test]
    fn udp_links_carry_messages_and_count_garbage() {
        let mut server = MavlinkLink::open("udpin:127.0.0.1:0").unwrap();
        let Transport::Udp { socket, .. } = &server.transport else {
            unreachable!()
        };
        let port = socket.local_addr().unwrap().port();
        let mut client = MavlinkLink::open(&format!("udpout:127.0.0.1:{port}")).unwrap();
        client
            .send(header(1), &odometry(5, 0.0, [1.0, 0.0, 0.0, 0.0]))
            .unwrap();
        let got = server.recv(Duration::from_secs(2)).unwrap();
        assert!(
            matches!(got, Received::Message(h, MavMessage::ODOMETRY(_)) if h.component_id == 1),
            "{got:?}"
        );
        // The server now knows its peer and can answer.
        server
            .send(header(COMPANION_COMPONENT), &PoseProtocol::heartbeat())
            .unwrap();
        assert!(matches!(
            client.recv(Duration::from_secs(2)).unwrap(),
            Received::Message(_, MavMessage::HEARTBEAT(_))
        ));
        let raw = UdpSocket::bind("127.0.0.1:0").unwrap();
        raw.send_to(&[0xfd, 1, 2, 3, 0x55, 0xaa], ("127.0.0.1", port))
            .unwrap();
        assert!(matches!(
            server.recv(Duration::from_secs(2)).unwrap(),
            Received::Garbage(r) if r.contains("6-byte datagram")
        ));
        assert!(matches!(
            server.recv(Duration::from_millis(20)).unwrap(),
            Received::Quiet
        ));
        assert!(matches!(
            MavlinkLink::open("bluetooth:1"),
            Err(LinkError::Address(_))
        ));
    }
}
