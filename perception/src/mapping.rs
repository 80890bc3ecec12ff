//! From detections to a map: back-projection of a detection into the world (the inverse
//! of the labelling in [`crate::labels`]) and a gate map that associates observations
//! with gates and filters them over time.

use nalgebra::{Point2, Vector3};

use crate::camera::{Extrinsics, KannalaBrandt};
use crate::grid::Detection;
use crate::labels::{Pose, camera_pose, wrap_half_turn};

/// A detection in the world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub position: Vector3<f64>,
    /// World yaw of the gate's normal, modulo a half turn (a gate looks the same from
    /// both sides).
    pub yaw: f64,
    pub confidence: f32,
    /// Distance from the camera, metres (the map trusts near gates more).
    pub range: f64,
}

/// Back-projects a detection: the ray through its pixel (in `camera`, the model-input
/// calibration), `distance` along it, then through the extrinsics and the drone pose.
/// `None` when the pixel has no ray (outside the lens model).
pub fn back_project(
    detection: &Detection,
    camera: &KannalaBrandt,
    extrinsics: &Extrinsics,
    drone: &Pose,
) -> Option<Observation> {
    let ray = camera
        .unproject(&Point2::new(detection.u as f64, detection.v as f64))
        .ok()?;
    let distance = detection.distance as f64;
    let cam = camera_pose(drone, extrinsics);
    let position = cam.orientation * (ray * distance) + cam.position;
    Some(Observation {
        position,
        yaw: wrap_half_turn(detection.orientation as f64 + drone.heading()),
        confidence: detection.confidence,
        range: distance,
    })
}

/// A gate of the map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MappedGate {
    pub id: u32,
    pub position: Vector3<f64>,
    pub yaw: f64,
    /// Variances of x, y, z (m²) and yaw (rad²).
    pub variance: [f64; 4],
    pub observations: u32,
}

/// How the map weighs and associates observations.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapConfig {
    /// An observation farther than this from every gate starts a new gate, metres.
    pub gating_m: f64,
    /// Standard deviation of a position observation per metre of range.
    pub sigma_per_m: f64,
    pub sigma_yaw_rad: f64,
    /// Observations below this confidence are ignored.
    pub min_confidence: f32,
    pub max_gates: usize,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            gating_m: 1.5,
            sigma_per_m: 0.15,
            sigma_yaw_rad: 0.3,
            min_confidence: 0.5,
            max_gates: 16,
        }
    }
}

/// Gates as independent static states, each filtered by a Kalman update per coordinate
/// (a gate does not move, so there is no prediction step). Yaw lives modulo a half turn:
/// each observation is brought next to the estimate before the update.
#[derive(Debug, Clone, Default)]
pub struct GateMap {
    pub config: MapConfig,
    gates: Vec<MappedGate>,
    next_id: u32,
}

impl GateMap {
    pub fn new(config: MapConfig) -> Self {
        Self {
            config,
            gates: Vec::new(),
            next_id: 0,
        }
    }

    pub fn gates(&self) -> &[MappedGate] {
        &self.gates
    }

    /// Adds one frame's observations: each goes to the nearest gate within the gating
    /// distance (one observation per gate per frame, nearest first), or starts a gate.
    pub fn update(&mut self, observations: &[Observation]) {
        let mut taken = vec![false; self.gates.len()];
        let mut obs: Vec<&Observation> = observations
            .iter()
            .filter(|o| {
                o.confidence >= self.config.min_confidence
                    && o.position.iter().all(|v| v.is_finite())
            })
            .collect();
        obs.sort_by(|a, b| a.range.total_cmp(&b.range));
        for o in obs {
            let nearest = self
                .gates
                .iter()
                .enumerate()
                .filter(|(i, _)| !taken.get(*i).copied().unwrap_or(false))
                .map(|(i, g)| (i, (g.position - o.position).norm()))
                .filter(|(_, d)| *d <= self.config.gating_m)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let sigma = (self.config.sigma_per_m * o.range.max(0.5)).powi(2);
            let sigma_yaw = self.config.sigma_yaw_rad.powi(2);
            match nearest {
                Some((i, _)) => {
                    taken[i] = true;
                    let g = &mut self.gates[i];
                    for k in 0..3 {
                        let gain = g.variance[k] / (g.variance[k] + sigma);
                        g.position[k] += gain * (o.position[k] - g.position[k]);
                        g.variance[k] *= 1.0 - gain;
                    }
                    let innovation = wrap_half_turn(o.yaw - g.yaw);
                    let gain = g.variance[3] / (g.variance[3] + sigma_yaw);
                    g.yaw = wrap_half_turn(g.yaw + gain * innovation);
                    g.variance[3] *= 1.0 - gain;
                    g.observations += 1;
                }
                None if self.gates.len() < self.config.max_gates => {
                    self.gates.push(MappedGate {
                        id: self.next_id,
                        position: o.position,
                        yaw: o.yaw,
                        variance: [sigma, sigma, sigma, sigma_yaw],
                        observations: 1,
                    });
                    taken.push(true);
                    self.next_id += 1;
                }
                None => {}
            }
        }
    }
}

/// Mean and largest distance from each mapped gate to the nearest true gate; `None`
/// when either list is empty.
pub fn map_error(mapped: &[Vector3<f64>], truth: &[Vector3<f64>]) -> Option<(f64, f64)> {
    if mapped.is_empty() || truth.is_empty() {
        return None;
    }
    let d: Vec<f64> = mapped
        .iter()
        .map(|g| {
            truth
                .iter()
                .map(|t| (g - t).norm())
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    Some((mean, d.iter().copied().fold(0.0, f64::max)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::{GatePose, LabelConfig, label_frame};
    use nalgebra::UnitQuaternion;

    fn drone() -> Pose {
        Pose {
            position: Vector3::new(1.0, -0.5, 1.2),
            orientation: UnitQuaternion::from_euler_angles(0.02, -0.05, 0.4),
        }
    }

    #[test]
    fn back_projection_inverts_the_labelling() {
        let camera = KannalaBrandt::lab_160x120();
        let ext = Extrinsics::lab_default();
        let gates = [
            GatePose {
                id: 0,
                position: Vector3::new(5.0, 1.5, 1.8),
                yaw: 0.7,
            },
            GatePose {
                id: 1,
                position: Vector3::new(4.0, -1.0, 1.0),
                yaw: -1.2,
            },
        ];
        let labels = label_frame(&camera, &ext, &drone(), &gates, &LabelConfig::default());
        assert_eq!(labels.len(), 2, "both gates in view");
        for l in &labels {
            let d = Detection {
                row: 0,
                col: 0,
                confidence: 1.0,
                u: l.u as f32,
                v: l.v as f32,
                distance: l.distance as f32,
                orientation: l.orientation as f32,
            };
            let o = back_project(&d, &camera, &ext, &drone()).unwrap();
            let g = gates.iter().find(|g| g.id == l.id).unwrap();
            // f32 pixels and distance: millimetres.
            assert!(
                (o.position - g.position).norm() < 5e-3,
                "{:?} vs {:?}",
                o.position,
                g.position
            );
            assert!(
                wrap_half_turn(o.yaw - g.yaw).abs() < 1e-5,
                "{} vs {}",
                o.yaw,
                g.yaw
            );
        }
    }

    fn obs(x: f64, y: f64, yaw: f64) -> Observation {
        Observation {
            position: Vector3::new(x, y, 1.5),
            yaw,
            confidence: 0.9,
            range: 3.0,
        }
    }

    #[test]
    fn the_map_averages_noise_and_keeps_gates_apart() {
        let mut map = GateMap::new(MapConfig::default());
        let noise = [0.2, -0.15, 0.1, -0.2, 0.05, 0.15, -0.1, -0.05];
        for (i, n) in noise.iter().enumerate() {
            let yaw_a = wrap_half_turn(
                1.5 + n
                    + if i % 2 == 0 {
                        std::f64::consts::PI
                    } else {
                        0.0
                    },
            );
            map.update(&[obs(2.0 + n, 1.0 - n, yaw_a), obs(6.0 - n, 1.0 + n, 0.3 + n)]);
        }
        assert_eq!(map.gates().len(), 2);
        let a = map.gates().iter().find(|g| g.position.x < 4.0).unwrap();
        let b = map.gates().iter().find(|g| g.position.x > 4.0).unwrap();
        assert_eq!((a.observations, b.observations), (8, 8));
        assert!(
            (a.position - Vector3::new(2.0, 1.0, 1.5)).norm() < 0.05,
            "{:?}",
            a.position
        );
        assert!(
            (b.position - Vector3::new(6.0, 1.0, 1.5)).norm() < 0.05,
            "{:?}",
            b.position
        );
        // Yaw near pi/2 observed from both sides stays one estimate.
        assert!(wrap_half_turn(a.yaw - 1.5).abs() < 0.1, "{}", a.yaw);
        assert!(a.variance[0] < map.config.sigma_per_m.powi(2) * 9.0 / 4.0);
        let mapped = map
            .gates()
            .iter()
            .filter(|g| g.observations >= 2)
            .map(|g| g.position)
            .collect::<Vec<_>>();
        let (mean, max) = map_error(
            &mapped,
            &[Vector3::new(2.0, 1.0, 1.5), Vector3::new(6.0, 1.0, 1.5)],
        )
        .unwrap();
        assert!(mean < 0.05 && max < 0.05, "{mean} {max}");
    }

    #[test]
    fn weak_and_non_finite_observations_are_ignored() {
        let mut map = GateMap::new(MapConfig::default());
        let mut weak = obs(1.0, 1.0, 0.0);
        weak.confidence = 0.1;
        let mut bad = obs(1.0, 1.0, 0.0);
        bad.position.x = f64::NAN;
        map.update(&[weak, bad]);
        assert!(map.gates().is_empty());
    }
}
