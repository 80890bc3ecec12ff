//! The drone's recent poses on one clock, and its pose at any moment between two of them:
//! position interpolated linearly, attitude by slerp, refused across a gap wider than the
//! caller allows (docs/SENSORS.md, "Pose at a frame's capture time").

use std::collections::VecDeque;

use nalgebra::{Isometry3, Translation3};

/// Variances of a pose: position x, y, z (m²) and attitude roll, pitch, yaw (rad²), each
/// NaN where the source gave none.
pub type Variance = [f64; 6];

/// No variance known.
pub const UNKNOWN_VARIANCE: Variance = [f64::NAN; 6];

/// One pose of the drone (world from body) valid at `t_ns` of the local clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    pub t_ns: u64,
    pub pose: Isometry3<f64>,
    pub variance: Variance,
}

/// Why a moment has no pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum NoPose {
    #[error("no pose received yet")]
    Empty,
    #[error("{0} ns before the oldest pose kept")]
    BeforeTrack(u64),
    #[error("the nearest poses are {0} ns apart, more than allowed")]
    Gap(u64),
}

/// What the track says of one moment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Lookup {
    Pose(PoseSample),
    /// Newer than every pose so far: a later sample may still bracket it.
    Later,
    Missing(NoPose),
}

/// A sample that the track would not take.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PushError {
    #[error("the pose at {0} ns is older than every pose kept")]
    TooOld(u64),
    #[error("the pose at {0} ns is not finite or its quaternion is not unit")]
    NotFinite(u64),
}

/// The newest `capacity` poses, ordered by time.
#[derive(Debug, Clone)]
pub struct PoseTrack {
    samples: VecDeque<PoseSample>,
    capacity: usize,
}

impl PoseTrack {
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(2);
        Self {
            samples: VecDeque::with_capacity(capacity),
            capacity,
        }
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn newest(&self) -> Option<&PoseSample> {
        self.samples.back()
    }

    /// Adds a sample in its place by time (one of the same time replaces it); the oldest
    /// goes when the track is full.
    pub fn push(&mut self, sample: PoseSample) -> Result<(), PushError> {
        let p = sample.pose.translation.vector;
        let q = sample.pose.rotation.coords;
        if !(p.iter().all(|v| v.is_finite())
            && q.iter().all(|v| v.is_finite())
            && (q.norm() - 1.0).abs() < 1e-6)
        {
            return Err(PushError::NotFinite(sample.t_ns));
        }
        let at = self.samples.partition_point(|s| s.t_ns < sample.t_ns);
        if at < self.samples.len() && self.samples[at].t_ns == sample.t_ns {
            self.samples[at] = sample;
            return Ok(());
        }
        if at == 0 && self.samples.len() == self.capacity {
            return Err(PushError::TooOld(sample.t_ns));
        }
        self.samples.insert(at, sample);
        if self.samples.len() > self.capacity {
            self.samples.pop_front();
        }
        Ok(())
    }

    /// The pose at `t_ns`: a sample of that time, or the interpolation of the two that
    /// bracket it when they are at most `max_gap_ns` apart.
    pub fn at(&self, t_ns: u64, max_gap_ns: u64) -> Lookup {
        let (Some(first), Some(last)) = (self.samples.front(), self.samples.back()) else {
            return Lookup::Later;
        };
        if t_ns > last.t_ns {
            return Lookup::Later;
        }
        if t_ns < first.t_ns {
            return Lookup::Missing(NoPose::BeforeTrack(first.t_ns - t_ns));
        }
        let after = self.samples.partition_point(|s| s.t_ns < t_ns);
        let b = self.samples[after];
        if b.t_ns == t_ns {
            return Lookup::Pose(b);
        }
        let a = self.samples[after - 1];
        let gap = b.t_ns - a.t_ns;
        if gap > max_gap_ns {
            return Lookup::Missing(NoPose::Gap(gap));
        }
        Lookup::Pose(interpolate(&a, &b, t_ns))
    }

    /// [`PoseTrack::at`] once no later sample can come: `Later` becomes a miss.
    pub fn at_final(&self, t_ns: u64, max_gap_ns: u64) -> Result<PoseSample, NoPose> {
        match self.at(t_ns, max_gap_ns) {
            Lookup::Pose(p) => Ok(p),
            Lookup::Missing(m) => Err(m),
            Lookup::Later => match self.newest() {
                None => Err(NoPose::Empty),
                Some(n) => Err(NoPose::Gap(t_ns - n.t_ns)),
            },
        }
    }
}

/// The pose at `t_ns` between `a` and `b` (`a.t_ns <= t_ns <= b.t_ns`): position linear,
/// attitude along the shorter great arc, variance the larger of the two.
pub fn interpolate(a: &PoseSample, b: &PoseSample, t_ns: u64) -> PoseSample {
    let span = (b.t_ns - a.t_ns) as f64;
    let s = if span > 0.0 {
        (t_ns - a.t_ns) as f64 / span
    } else {
        0.0
    };
    let position = a
        .pose
        .translation
        .vector
        .lerp(&b.pose.translation.vector, s);
    // try_slerp takes the shorter arc (q and -q are one attitude); it gives none only for
    // attitudes a half turn apart, where no arc is shorter: the nearer sample is used.
    let rotation = a
        .pose
        .rotation
        .try_slerp(&b.pose.rotation, s, 1e-9)
        .unwrap_or(if s < 0.5 {
            a.pose.rotation
        } else {
            b.pose.rotation
        });
    let mut variance = [0.0; 6];
    for (v, (x, y)) in variance.iter_mut().zip(a.variance.iter().zip(&b.variance)) {
        *v = if x.is_nan() || y.is_nan() {
            f64::NAN
        } else {
            x.max(*y)
        };
    }
    PoseSample {
        t_ns,
        pose: Isometry3::from_parts(Translation3::from(position), rotation),
        variance,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn sample(t_ns: u64, x: f64, yaw: f64) -> PoseSample {
        PoseSample {
            t_ns,
            pose: Isometry3::from_parts(
                Translation3::new(x, 2.0 * x, 1.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            ),
            variance: [0.01; 6],
        }
    }

    #[test]
    fn a_moment_between_two_poses_is_interpolated() {
        let mut t = PoseTrack::new(8);
        t.push(sample(1_000, 0.0, 0.0)).unwrap();
        t.push(sample(2_000, 1.0, 1.0)).unwrap();
        let Lookup::Pose(p) = t.at(1_250, 10_000) else {
            panic!("no pose");
        };
        let v = p.pose.translation.vector;
        assert!((v - Vector3::new(0.25, 0.5, 1.0)).norm() < 1e-12, "{v}");
        assert!((p.pose.rotation.euler_angles().2 - 0.25).abs() < 1e-12);
        assert_eq!(t.at(2_000, 0), Lookup::Pose(sample(2_000, 1.0, 1.0)));
    }

    #[test]
    fn slerp_takes_the_short_way_round_whatever_the_sign() {
        let a = sample(0, 0.0, 3.0);
        let mut b = sample(100, 0.0, -3.0);
        // The same attitude as the negated quaternion.
        b.pose.rotation =
            UnitQuaternion::new_unchecked(nalgebra::Quaternion::from(-b.pose.rotation.coords));
        let mid = interpolate(&a, &b, 50);
        // 3 and -3 rad are 0.28 rad apart across ±π: the middle is at π.
        let yaw = mid.pose.rotation.euler_angles().2;
        assert!((yaw.abs() - std::f64::consts::PI).abs() < 1e-9, "{yaw}");
    }

    #[test]
    fn a_gap_wider_than_allowed_gives_no_pose() {
        let mut t = PoseTrack::new(8);
        t.push(sample(0, 0.0, 0.0)).unwrap();
        t.push(sample(100_000_000, 1.0, 0.0)).unwrap();
        assert_eq!(
            t.at(50_000_000, 50_000_000),
            Lookup::Missing(NoPose::Gap(100_000_000))
        );
        assert!(matches!(t.at(50_000_000, 100_000_000), Lookup::Pose(_)));
        assert_eq!(t.at(200_000_000, 100_000_000), Lookup::Later);
        assert_eq!(
            t.at_final(200_000_000, 100_000_000),
            Err(NoPose::Gap(100_000_000))
        );
        assert_eq!(PoseTrack::new(4).at_final(1, 1), Err(NoPose::Empty));
    }

    #[test]
    fn samples_keep_their_order_and_the_oldest_go() {
        let mut t = PoseTrack::new(3);
        for ts in [30, 10, 20, 40] {
            t.push(sample(ts, ts as f64, 0.0)).unwrap();
        }
        assert_eq!(t.len(), 3);
        assert_eq!(t.at(10, 100), Lookup::Missing(NoPose::BeforeTrack(10)));
        assert_eq!(t.push(sample(5, 0.0, 0.0)), Err(PushError::TooOld(5)));
        assert!(
            matches!(t.at(25, 100), Lookup::Pose(p) if (p.pose.translation.x - 25.0).abs() < 1e-12)
        );
        let mut bad = sample(50, f64::NAN, 0.0);
        assert_eq!(t.push(bad), Err(PushError::NotFinite(50)));
        bad = sample(50, 0.0, 0.0);
        bad.pose.rotation =
            UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(2.0, 0.0, 0.0, 0.0));
        assert_eq!(t.push(bad), Err(PushError::NotFinite(50)));
    }

    #[test]
    fn unknown_variance_stays_unknown() {
        let a = sample(0, 0.0, 0.0);
        let mut b = sample(10, 0.0, 0.0);
        b.variance[2] = f64::NAN;
        b.variance[0] = 0.5;
        let m = interpolate(&a, &b, 5);
        assert!(m.variance[2].is_nan());
        assert_eq!(m.variance[0], 0.5);
    }
}
