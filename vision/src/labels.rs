//! Gate labels from poses: what a detector should see in a frame, derived the way the
//! paper derived its labels from motion capture (docs/DATA.md, "Conventions").

use nalgebra::{Point2, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::camera::{Extrinsics, KannalaBrandt};

/// A rigid pose mapping body coordinates to world coordinates:
/// `p_world = orientation * p_body + position`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub position: Vector3<f64>,
    pub orientation: UnitQuaternion<f64>,
}

impl Pose {
    pub fn identity() -> Self {
        Self {
            position: Vector3::zeros(),
            orientation: UnitQuaternion::identity(),
        }
    }

    /// Heading: the yaw of the body x axis in the world's horizontal plane.
    pub fn heading(&self) -> f64 {
        let x = self.orientation * Vector3::x();
        x.y.atan2(x.x)
    }
}

/// A gate: the centre of its opening and the yaw of the opening's normal about world z.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GatePose {
    pub id: u32,
    pub position: Vector3<f64>,
    pub yaw: f64,
}

/// One visible gate in one frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GateLabel {
    pub id: u32,
    /// Pixel centre (projection of the gate's 3D centre) in the frame's own resolution.
    pub u: f64,
    pub v: f64,
    /// Range from the camera centre to the gate centre, metres.
    pub distance: f64,
    /// Gate yaw minus drone heading, wrapped to (-pi/2, pi/2], radians.
    pub orientation: f64,
}

/// Which gates count as visible.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelConfig {
    /// Gates nearer than this are not labelled, metres: the drone is passing through
    /// them and the frame shows no gate around the centre.
    #[serde(default = "default_min_range")]
    pub min_range_m: f64,
    /// Gates farther than this from the camera are not labelled, metres.
    pub max_range_m: f64,
}

fn default_min_range() -> f64 {
    0.5
}

impl Default for LabelConfig {
    fn default() -> Self {
        Self {
            min_range_m: default_min_range(),
            max_range_m: 10.0,
        }
    }
}

/// Wraps an angle to (-pi/2, pi/2]: a square gate looks the same after a half turn.
pub fn wrap_half_turn(angle: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, PI};
    // [0, pi), then (pi/2, pi) folds onto (-pi/2, 0).
    let a = angle.rem_euclid(PI);
    if a > FRAC_PI_2 { a - PI } else { a }
}

/// Where the camera is: the world pose of the optical frame for a drone pose.
pub fn camera_pose(drone: &Pose, extrinsics: &Extrinsics) -> Pose {
    Pose {
        position: drone.orientation * extrinsics.translation + drone.position,
        orientation: drone.orientation * extrinsics.rotation,
    }
}

/// A world point in the camera's optical frame.
pub fn world_to_camera(camera: &Pose, p_world: &Vector3<f64>) -> Vector3<f64> {
    camera
        .orientation
        .inverse_transform_vector(&(p_world - camera.position))
}

/// The labels of every visible gate, nearest first.
pub fn label_frame(
    camera: &KannalaBrandt,
    extrinsics: &Extrinsics,
    drone: &Pose,
    gates: &[GatePose],
    config: &LabelConfig,
) -> Vec<GateLabel> {
    let cam_pose = camera_pose(drone, extrinsics);
    let heading = drone.heading();
    let mut labels: Vec<GateLabel> = gates
        .iter()
        .filter_map(|g| {
            let p = world_to_camera(&cam_pose, &g.position);
            let distance = p.norm();
            if distance < config.min_range_m || distance > config.max_range_m {
                return None;
            }
            let px: Point2<f64> = camera.project(&p)?;
            camera.contains(&px).then(|| GateLabel {
                id: g.id,
                u: px.x,
                v: px.y,
                distance,
                orientation: wrap_half_turn(g.yaw - heading),
            })
        })
        .collect();
    labels.sort_by(|a, b| a.distance.total_cmp(&b.distance));
    labels
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    #[test]
    fn wrap_is_half_open_at_minus_half_pi() {
        assert!((wrap_half_turn(FRAC_PI_2) - FRAC_PI_2).abs() < 1e-12);
        assert!((wrap_half_turn(-FRAC_PI_2) - FRAC_PI_2).abs() < 1e-12);
        assert!((wrap_half_turn(PI) - 0.0).abs() < 1e-12);
        assert!((wrap_half_turn(0.3 + PI) - 0.3).abs() < 1e-12);
        assert!((wrap_half_turn(-0.3 - 3.0 * PI) + 0.3).abs() < 1e-12);
        for i in -100..100 {
            let a = wrap_half_turn(i as f64 * 0.1);
            assert!(a > -FRAC_PI_2 && a <= FRAC_PI_2, "{a}");
        }
    }

    fn level_drone_at_origin() -> Pose {
        Pose::identity()
    }

    #[test]
    fn gate_straight_ahead_on_the_optical_axis() {
        let cam = KannalaBrandt::LAB_1440X1080;
        let ext = Extrinsics::lab_default();
        let drone = level_drone_at_origin();
        // The optical axis rises 18° from the camera centre at (0.05, 0, 0.01).
        let d = 4.0;
        let a = 18f64.to_radians();
        let centre = Vector3::new(0.05 + d * a.cos(), 0.0, 0.01 + d * a.sin());
        let gates = [GatePose {
            id: 7,
            position: centre,
            yaw: 0.2,
        }];
        let labels = label_frame(&cam, &ext, &drone, &gates, &LabelConfig::default());
        assert_eq!(labels.len(), 1);
        let l = labels[0];
        assert!((l.u - cam.cx).abs() < 1e-9 && (l.v - cam.cy).abs() < 1e-9);
        assert!((l.distance - d).abs() < 1e-12);
        assert!((l.orientation - 0.2).abs() < 1e-12);
        assert_eq!(l.id, 7);
    }

    #[test]
    fn left_is_left_and_up_is_up() {
        let cam = KannalaBrandt::LAB_1440X1080;
        let ext = Extrinsics::lab_default();
        let drone = level_drone_at_origin();
        let gate = |y: f64, z: f64| GatePose {
            id: 0,
            position: Vector3::new(4.0, y, z),
            yaw: 0.0,
        };
        let l = label_frame(
            &cam,
            &ext,
            &drone,
            &[gate(1.0, 1.3)],
            &LabelConfig::default(),
        );
        let r = label_frame(
            &cam,
            &ext,
            &drone,
            &[gate(-1.0, 1.3)],
            &LabelConfig::default(),
        );
        let high = label_frame(
            &cam,
            &ext,
            &drone,
            &[gate(0.0, 3.0)],
            &LabelConfig::default(),
        );
        assert!(l[0].u < r[0].u, "world +y (left) must be image left");
        assert!(
            high[0].v < l[0].v,
            "higher gates appear higher in the image"
        );
    }

    #[test]
    fn visibility_rules() {
        let cam = KannalaBrandt::LAB_1440X1080;
        let ext = Extrinsics::lab_default();
        let mut drone = level_drone_at_origin();
        let gates = [
            GatePose {
                id: 0,
                position: Vector3::new(-4.0, 0.0, 1.0),
                yaw: 0.0,
            }, // behind
            GatePose {
                id: 1,
                position: Vector3::new(11.0, 0.0, 3.0),
                yaw: 0.0,
            }, // too far
            GatePose {
                id: 2,
                position: Vector3::new(3.0, 0.0, 1.0),
                yaw: 0.0,
            },
            GatePose {
                id: 3,
                position: Vector3::new(6.0, 0.5, 2.0),
                yaw: 0.0,
            },
            GatePose {
                id: 4,
                position: Vector3::new(0.2, 5.0, 1.0),
                yaw: 0.0,
            }, // off to the side
        ];
        let labels = label_frame(&cam, &ext, &drone, &gates, &LabelConfig::default());
        let ids: Vec<u32> = labels.iter().map(|l| l.id).collect();
        assert_eq!(ids, vec![2, 3], "visible gates, nearest first");
        let far = LabelConfig {
            max_range_m: 20.0,
            ..LabelConfig::default()
        };
        let near = LabelConfig {
            min_range_m: 3.5,
            ..LabelConfig::default()
        };
        let ids = |c: &LabelConfig| -> Vec<u32> {
            label_frame(&cam, &ext, &drone, &gates, c)
                .iter()
                .map(|l| l.id)
                .collect()
        };
        assert_eq!(
            ids(&near),
            vec![3],
            "nearer than min_range_m is not labelled"
        );
        assert_eq!(label_frame(&cam, &ext, &drone, &gates, &far).len(), 3);
        // Turn around: now gate 0 is ahead.
        drone.orientation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), PI);
        let labels = label_frame(&cam, &ext, &drone, &gates, &LabelConfig::default());
        assert_eq!(labels.iter().map(|l| l.id).collect::<Vec<_>>(), vec![0]);
        assert!(
            labels[0].orientation.abs() < 1e-12,
            "gate yaw 0 minus heading pi wraps to 0"
        );
    }
}
