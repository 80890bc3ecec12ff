//! A stand-in flight controller on UDP: it replays a recorded trajectory over MAVLink the
//! way PX4 streams its estimate, so that the odometry stage can be tested and measured
//! without an autopilot (`gatelight bench live`, the live tests). Its clock is the
//! caller's less its own boot time; it answers TIMESYNC, records the stream rates asked
//! of it, and streams ODOMETRY (NED world, FRD body) from the moment it hears the
//! companion computer until it is stopped. What a real autopilot adds (its estimator,
//! serial framing, dropped bytes) only a real one can show (docs/SENSORS.md).

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::Duration;

use mavlink::MavHeader;
use mavlink::dialects::common::{MavCmd, MavFrame, MavMessage, ODOMETRY_DATA, TIMESYNC_DATA};
use nalgebra::Isometry3;

use crate::conventions::WorldAlignment;
use crate::track::{PoseSample, interpolate};

/// What the stand-in saw and did.
#[derive(Debug, Clone, Default)]
pub struct AutopilotLog {
    /// (message id, interval µs) of each MAV_CMD_SET_MESSAGE_INTERVAL.
    pub interval_requests: Vec<(u32, f32)>,
    pub timesync_answers: u64,
    /// ODOMETRY datagrams sent, copies included.
    pub odometry_sent: u64,
    /// Distinct poses sent.
    pub poses_sent: u64,
}

/// What a link does to the stream besides losing it (a radio, a router on a loaded
/// board, a bug upstream): each pose sent `copies` times, every `swap_every`-th pose
/// (0: none) held back and sent after the next, and once a second a burst of `burst`
/// copies of the pose just sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Disorder {
    pub copies: u32,
    pub swap_every: u64,
    pub burst: u32,
}

impl Default for Disorder {
    fn default() -> Self {
        Self {
            copies: 1,
            swap_every: 0,
            burst: 0,
        }
    }
}

/// A recorded trajectory to fly, and how.
#[derive(Debug, Clone)]
pub struct Flight {
    /// (recording time ns, drone pose in gatelight's world and body frames), in order.
    pub poses: Vec<(u64, Isometry3<f64>)>,
    /// The caller's clock at the trajectory's first pose; held before and after.
    pub start_ns: u64,
    /// Poses a second.
    pub rate_hz: f64,
    /// How old each pose is when it is sent (an estimator's delay).
    pub delay_ns: u64,
    /// Seconds of flight (from `start_ns`) in which no pose is sent.
    pub quiet: fn(f64) -> bool,
    /// Send one datagram of garbage after this many seconds of flight.
    pub garbage_after_s: Option<f64>,
    pub disorder: Disorder,
}

impl Flight {
    /// PX4's ODOMETRY stream of `poses`: 100 Hz, each pose 2 ms old, never quiet.
    pub fn px4(poses: Vec<(u64, Isometry3<f64>)>, start_ns: u64) -> Self {
        Self {
            poses,
            start_ns,
            rate_hz: 100.0,
            delay_ns: 2_000_000,
            quiet: |_| false,
            garbage_after_s: None,
            disorder: Disorder::default(),
        }
    }
}

pub struct Autopilot {
    socket: UdpSocket,
    boot_ns: u64,
    log: Arc<Mutex<AutopilotLog>>,
    stop: Arc<AtomicBool>,
}

impl Autopilot {
    /// Binds a port on loopback; the autopilot booted at `boot_ns` of the caller's clock.
    pub fn bind(boot_ns: u64) -> std::io::Result<Self> {
        let socket = UdpSocket::bind("127.0.0.1:0")?;
        socket.set_read_timeout(Some(Duration::from_millis(1)))?;
        Ok(Self {
            socket,
            boot_ns,
            log: Arc::default(),
            stop: Arc::default(),
        })
    }

    pub fn port(&self) -> std::io::Result<u16> {
        Ok(self.socket.local_addr()?.port())
    }

    /// Flies `flight` on a thread of its own until [`Autopilot::stop`]; `now` is the
    /// caller's clock in ns.
    pub fn fly(&self, flight: Flight, now: fn() -> u64) -> std::io::Result<JoinHandle<()>> {
        let socket = self.socket.try_clone()?;
        let (boot, log, stop) = (self.boot_ns, self.log.clone(), self.stop.clone());
        Ok(std::thread::spawn(move || {
            let header = MavHeader {
                system_id: 1,
                component_id: 1,
                sequence: 0,
            };
            // A real autopilot streams on whether or not anyone listens: send errors
            // (the companion gone) are not the stand-in's to handle.
            let send = |to: SocketAddr, m: &MavMessage| {
                let mut b = Vec::new();
                if mavlink::write_v2_msg(&mut b, header, m).is_ok() {
                    let _ = socket.send_to(&b, to);
                }
            };
            let log = |f: &dyn Fn(&mut AutopilotLog)| {
                f(&mut log.lock().unwrap_or_else(PoisonError::into_inner));
            };
            let Some(&(first, _)) = flight.poses.first() else {
                return;
            };
            let period_ns = (1e9 / flight.rate_hz.max(1e-3)) as u64;
            let (mut companion, mut garbage_sent) = (None::<SocketAddr>, false);
            let mut next_pose = 0;
            let (mut poses_sent, mut late, mut last_burst_s) = (0u64, None, None);
            let mut buf = [0u8; 2048];
            while !stop.load(Ordering::Relaxed) {
                if let Ok((n, from)) = socket.recv_from(&mut buf) {
                    if companion.is_none() {
                        next_pose = now();
                    }
                    companion = Some(from);
                    let mut r = mavlink::MavlinkReader::new(&buf[..n]);
                    while let Ok((_, m)) = r.read_any_message::<MavMessage>() {
                        match m {
                            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                                let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
                                    tc1: now().saturating_sub(boot) as i64,
                                    ts1: t.ts1,
                                });
                                send(from, &reply);
                                log(&|l| l.timesync_answers += 1);
                            }
                            MavMessage::COMMAND_LONG(c)
                                if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL =>
                            {
                                log(&|l| l.interval_requests.push((c.param1 as u32, c.param2)));
                            }
                            _ => {}
                        }
                    }
                }
                let (Some(to), t) = (companion, now()) else {
                    continue;
                };
                if t < next_pose {
                    continue;
                }
                next_pose += period_ns;
                let held = t.saturating_sub(flight.delay_ns);
                let t_s = (held as f64 - flight.start_ns as f64) / 1e9;
                if !(flight.quiet)(t_s) {
                    let at = (first + held).saturating_sub(flight.start_ns);
                    let (p, q) =
                        WorldAlignment::default().ned_from_pose(&held_at(&flight.poses, at));
                    // No covariance: MAVLink's NaN in its first element.
                    let mut cov = [0.0f32; 21];
                    cov[0] = f32::NAN;
                    let odometry = MavMessage::ODOMETRY(ODOMETRY_DATA {
                        time_usec: held.saturating_sub(boot) / 1000,
                        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
                        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
                        x: p.x as f32,
                        y: p.y as f32,
                        z: p.z as f32,
                        q: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
                        pose_covariance: cov,
                        velocity_covariance: cov,
                        ..ODOMETRY_DATA::default()
                    });
                    let d = flight.disorder;
                    poses_sent += 1;
                    log(&|l| l.poses_sent += 1);
                    let mut out = Vec::with_capacity(2);
                    if d.swap_every > 0 && poses_sent % d.swap_every == 0 && late.is_none() {
                        late = Some(odometry);
                    } else {
                        out.push(odometry);
                        out.extend(late.take());
                    }
                    let burst = d.burst > 0 && last_burst_s != Some(t_s.floor());
                    if burst {
                        last_burst_s = Some(t_s.floor());
                    }
                    for m in &out {
                        for _ in 0..d.copies.max(1) {
                            send(to, m);
                        }
                        log(&|l| l.odometry_sent += u64::from(d.copies.max(1)));
                    }
                    if let (true, Some(m)) = (burst, out.first()) {
                        for _ in 0..d.burst {
                            send(to, m);
                        }
                        log(&|l| l.odometry_sent += u64::from(d.burst));
                    }
                }
                if let Some(after) = flight.garbage_after_s
                    && !garbage_sent
                    && t_s > after
                {
                    let _ = socket.send_to(b"\xfd\x09not mavlink", to);
                    garbage_sent = true;
                }
            }
        }))
    }

    pub fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }

    pub fn log(&self) -> AutopilotLog {
        self.log
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }
}

/// The trajectory at `t_ns` of recording time (as the pose stage interpolates it), held
/// at its ends.
fn held_at(poses: &[(u64, Isometry3<f64>)], t_ns: u64) -> Isometry3<f64> {
    let i = poses.partition_point(|(t, _)| *t <= t_ns);
    if i == 0 {
        return poses[0].1;
    }
    if i == poses.len() {
        return poses[i - 1].1;
    }
    let sample = |(t_ns, pose): (u64, Isometry3<f64>)| PoseSample {
        t_ns,
        pose,
        variance: [f64::NAN; 6],
    };
    interpolate(&sample(poses[i - 1]), &sample(poses[i]), t_ns).pose
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn the_trajectory_is_held_at_its_ends_and_interpolated_between() {
        let a = Isometry3::from_parts(Translation3::new(0.0, 0.0, 1.0), UnitQuaternion::identity());
        let b = Isometry3::from_parts(
            Translation3::new(2.0, 0.0, 1.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1.0),
        );
        let poses = vec![(100, a), (200, b)];
        assert_eq!(held_at(&poses, 0), a);
        assert_eq!(held_at(&poses, 300), b);
        let mid = held_at(&poses, 150);
        assert!((mid.translation.x - 1.0).abs() < 1e-12);
        assert!((mid.rotation.angle() - 0.5).abs() < 1e-12);
    }
}
