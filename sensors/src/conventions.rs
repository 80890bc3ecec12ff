//! MAVLink's frames to gatelight's (docs/DATA.md, "Frames"; docs/SENSORS.md,
//! "Frame conventions"). MAVLink's local world is NED (x north, y east, z down) and its
//! body FRD (x forward, y right, z down); gatelight's world is z up (x east and y north
//! when the autopilot's frame is used as it is, the ENU convention of REP 103) and its
//! body FLU (x forward, y left, z up). The conversions are MAVROS's: a NED vector
//! (n, e, d) is (e, n, -d) in ENU, and an FRD vector (x, y, z) is (x, -y, -z) in FLU.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::track::Variance;

/// ENU from NED: swap x and y, negate z (a half turn about (1, 1, 0) / √2).
fn enu_from_ned() -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, 1.0, 0.0, //
        1.0, 0.0, 0.0, //
        0.0, 0.0, -1.0,
    )))
}

/// FRD from FLU (and FLU from FRD): a half turn about x.
fn frd_from_flu() -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::new(
        1.0, 0.0, 0.0, //
        0.0, -1.0, 0.0, //
        0.0, 0.0, -1.0,
    )))
}

/// Where the autopilot's local frame sits in gatelight's world: its ENU version turned by
/// `yaw_rad` about z, then moved by `translation` (identity when the flight controller's
/// local frame is the world, as with a motion-capture feed into PX4).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldAlignment {
    pub yaw_rad: f64,
    pub translation: Vector3<f64>,
}

impl Default for WorldAlignment {
    fn default() -> Self {
        Self {
            yaw_rad: 0.0,
            translation: Vector3::zeros(),
        }
    }
}

impl WorldAlignment {
    fn world_from_enu(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(self.translation),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw_rad),
        )
    }

    /// The drone's pose in gatelight's world (world from FLU body) from MAVLink's NED
    /// position and its quaternion (w, x, y, z) that rotates FRD body to NED.
    pub fn pose_from_ned(
        &self,
        position_ned: Vector3<f64>,
        q_ned_frd: UnitQuaternion<f64>,
    ) -> Isometry3<f64> {
        let q_enu_flu = enu_from_ned() * q_ned_frd * frd_from_flu();
        let enu =
            Isometry3::from_parts(Translation3::from(enu_from_ned() * position_ned), q_enu_flu);
        self.world_from_enu() * enu
    }

    /// The inverse of [`WorldAlignment::pose_from_ned`]: what an autopilot would send for
    /// a world pose (NED position, FRD-to-NED quaternion).
    pub fn ned_from_pose(&self, pose: &Isometry3<f64>) -> (Vector3<f64>, UnitQuaternion<f64>) {
        let enu = self.world_from_enu().inverse() * pose;
        let ned_from_enu = enu_from_ned().inverse();
        let position = ned_from_enu * enu.translation.vector;
        let q = ned_from_enu * enu.rotation * frd_from_flu().inverse();
        (position, q)
    }

    /// Variances of the NED position (x, y, z) and of the FRD attitude (roll, pitch, yaw)
    /// in gatelight's frames. Position: north and east swap, then the alignment's yaw
    /// mixes them (the diagonal of R Σ Rᵀ for a diagonal Σ); the attitude angles about
    /// FLU's axes have the variances of FRD's (signs flip, squares do not).
    pub fn variance_from_ned(&self, ned: Variance) -> Variance {
        let (var_e, var_n, var_d) = (ned[1], ned[0], ned[2]);
        let (s, c) = self.yaw_rad.sin_cos();
        [
            c * c * var_e + s * s * var_n,
            s * s * var_e + c * c * var_n,
            var_d,
            ned[3],
            ned[4],
            ned[5],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn close(a: Vector3<f64>, b: Vector3<f64>) {
        assert!((a - b).norm() < 1e-12, "{a} != {b}");
    }

    fn body_axes(pose: &Isometry3<f64>) -> [Vector3<f64>; 3] {
        let r = pose.rotation;
        [r * Vector3::x(), r * Vector3::y(), r * Vector3::z()]
    }

    #[test]
    fn a_level_drone_facing_north_looks_along_world_y() {
        let a = WorldAlignment::default();
        let p = a.pose_from_ned(Vector3::new(1.0, 2.0, -3.0), UnitQuaternion::identity());
        // 1 m north, 2 m east, 3 m up.
        close(p.translation.vector, Vector3::new(2.0, 1.0, 3.0));
        let [fwd, left, up] = body_axes(&p);
        close(fwd, Vector3::y());
        close(left, -Vector3::x());
        close(up, Vector3::z());
    }

    #[test]
    fn a_drone_facing_east_looks_along_world_x() {
        let a = WorldAlignment::default();
        // Yaw +90° in NED is a turn to the east (about z down).
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, FRAC_PI_2);
        let [fwd, left, up] = body_axes(&a.pose_from_ned(Vector3::zeros(), q));
        close(fwd, Vector3::x());
        close(left, Vector3::y());
        close(up, Vector3::z());
    }

    #[test]
    fn a_roll_of_90_degrees_puts_the_left_wing_up() {
        let a = WorldAlignment::default();
        // Roll +90° about FRD x: the right wing goes down.
        let q = UnitQuaternion::from_euler_angles(FRAC_PI_2, 0.0, 0.0);
        let [fwd, left, up] = body_axes(&a.pose_from_ned(Vector3::zeros(), q));
        close(fwd, Vector3::y());
        close(left, Vector3::z());
        close(up, Vector3::x());
    }

    #[test]
    fn nose_up_pitch_stays_nose_up() {
        let a = WorldAlignment::default();
        // Pitch +30° about FRD y (right): the nose goes up.
        let q = UnitQuaternion::from_euler_angles(0.0, 30f64.to_radians(), 0.0);
        let [fwd, ..] = body_axes(&a.pose_from_ned(Vector3::zeros(), q));
        assert!(fwd.z > 0.49 && fwd.y > 0.86, "{fwd}");
    }

    #[test]
    fn an_alignment_turns_and_moves_the_autopilot_frame() {
        let a = WorldAlignment {
            yaw_rad: FRAC_PI_2,
            translation: Vector3::new(10.0, 0.0, 0.0),
        };
        // 1 m north is world +y in ENU, then turned a quarter to -x, then moved.
        let p = a.pose_from_ned(Vector3::new(1.0, 0.0, 0.0), UnitQuaternion::identity());
        close(p.translation.vector, Vector3::new(9.0, 0.0, 0.0));
        let v = a.variance_from_ned([1.0, 4.0, 9.0, 0.1, 0.2, 0.3]);
        // East (4) turned a quarter lies along world y, north (1) along x.
        assert!(
            (v[0] - 1.0).abs() < 1e-12 && (v[1] - 4.0).abs() < 1e-12,
            "{v:?}"
        );
        assert_eq!(&v[2..], &[9.0, 0.1, 0.2, 0.3]);
    }

    #[test]
    fn ned_and_back_is_the_same_pose() {
        let a = WorldAlignment {
            yaw_rad: 0.7,
            translation: Vector3::new(1.0, -2.0, 0.5),
        };
        let pose = Isometry3::from_parts(
            Translation3::new(3.0, 4.0, 1.5),
            UnitQuaternion::from_euler_angles(0.1, -0.2, 2.5),
        );
        let (p, q) = a.ned_from_pose(&pose);
        let back = a.pose_from_ned(p, q);
        close(back.translation.vector, pose.translation.vector);
        assert!(back.rotation.angle_to(&pose.rotation) < 1e-12);
    }
}
