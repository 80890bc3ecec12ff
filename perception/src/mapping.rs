//! From detections to a map: back-projection of a detection into the world (the inverse
//! of the labelling in [`crate::labels`]) and a gate map that associates observations
//! with gates and filters them over time.

use nalgebra::{Matrix3, Point2, Vector3};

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
    /// Where the camera was: with `position` it gives the ray, along which the network's
    /// distance is far less certain than its bearing across it.
    pub camera: Vector3<f64>,
}

impl Observation {
    /// The measurement's covariance: `sigma_range_m` along the ray, the bearing error
    /// times the range across it.
    pub fn covariance(&self, config: &MapConfig) -> Matrix3<f64> {
        let ray = self.position - self.camera;
        let along = if ray.norm() > 1e-9 {
            ray.normalize()
        } else {
            Vector3::z()
        };
        let outer = along * along.transpose();
        let range = self.range.max(0.5);
        let s_along = config.sigma_range_m + config.sigma_range_per_m * range;
        let s_across = config.sigma_bearing_rad * range;
        outer * s_along.powi(2) + (Matrix3::identity() - outer) * s_across.powi(2)
    }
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
        camera: cam.position,
    })
}

/// A gate of the map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MappedGate {
    pub id: u32,
    pub position: Vector3<f64>,
    pub yaw: f64,
    /// Covariance of the position, m².
    pub covariance: Matrix3<f64>,
    /// Variance of the yaw, rad².
    pub yaw_variance: f64,
    pub observations: u32,
    /// The map update (frame) that last observed it.
    pub last_seen: u64,
    /// Bit i: observed i frames ago (the last 64 frames).
    pub recent: u64,
    /// Confirmed once, confirmed for good.
    pub confirmed: bool,
}

impl MappedGate {
    /// Seen often enough to be believed.
    pub fn is_confirmed(&self) -> bool {
        self.confirmed
    }

    /// Records an observation in `frame`, and confirms the gate once it has
    /// `confirm_observations` within `confirm_window_frames`.
    fn seen(&mut self, frame: u64, config: &MapConfig) {
        self.last_seen = frame;
        self.recent |= 1;
        if self.observed_within(config.confirm_window_frames) >= config.confirm_observations {
            self.confirmed = true;
        }
    }

    /// Observations in the last `frames` frames (at most 64).
    fn observed_within(&self, frames: u32) -> u32 {
        let window = if frames >= 64 {
            u64::MAX
        } else {
            (1u64 << frames) - 1
        };
        (self.recent & window).count_ones()
    }

    /// Variances of x, y, z (m²) and yaw (rad²), as the map message carries them.
    pub fn variances(&self) -> [f64; 4] {
        let c = &self.covariance;
        [c[(0, 0)], c[(1, 1)], c[(2, 2)], self.yaw_variance]
    }
}

/// How the map weighs, associates and keeps observations.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapConfig {
    /// An observation farther than this from every gate starts a new gate, metres; one
    /// as near to a gate already observed in the same frame is a second detection of it
    /// and is dropped.
    pub gating_m: f64,
    /// ... and one whose Mahalanobis distance to the gate (its covariance plus the
    /// observation's) is above this is not associated with it (chi-square, 3 degrees of
    /// freedom: 11.3 is the 99 % quantile).
    pub gating_chi2: f64,
    /// Standard deviation of the distance along the ray: a constant and a part per metre.
    pub sigma_range_m: f64,
    pub sigma_range_per_m: f64,
    /// Standard deviation of the bearing, radians.
    pub sigma_bearing_rad: f64,
    pub sigma_yaw_rad: f64,
    /// Observations below this confidence are ignored.
    pub min_confidence: f32,
    /// Observations nearer or farther than these are ignored, metres.
    pub min_range_m: f64,
    pub max_range_m: f64,
    /// A gate is confirmed, and published, once it has this many observations ...
    pub confirm_observations: u32,
    /// ... within this many frames (at most 64): a gate in view is detected in most
    /// frames, scattered false detections fall near one spot in few of them ...
    pub confirm_window_frames: u32,
    /// ... and a gate not yet confirmed is forgotten after this many frames without one
    /// (a false detection rarely repeats in the same place).
    pub tentative_frames: u64,
    /// Two confirmed gates nearer than this are one gate seen twice, metres (real gates
    /// stand at least their outer size apart).
    pub merge_m: f64,
    pub max_gates: usize,
}

/// The noise figures and the range window are the Offline detector's, measured against
/// the truth on six 30 s flights (docs/RESULTS.md, "The stack's gate map"): along the
/// ray 0.5 to 0.7 m at every range, across it about 0.12 rad; beyond 4 m fewer than two
/// detections in three lie within 1.5 m of a gate, below 1 m the distance is biased.
impl Default for MapConfig {
    fn default() -> Self {
        Self {
            gating_m: 2.5,
            gating_chi2: 11.3,
            sigma_range_m: 0.6,
            sigma_range_per_m: 0.0,
            sigma_bearing_rad: 0.12,
            sigma_yaw_rad: 0.3,
            min_confidence: 0.5,
            min_range_m: 1.0,
            max_range_m: 4.0,
            // A third of a second at 30 Hz: a false detection seldom lasts that long.
            confirm_observations: 10,
            confirm_window_frames: 15,
            tentative_frames: 10,
            // About a gate's outer size (2.1 m): two real gates stand farther apart.
            merge_m: 2.0,
            max_gates: 16,
        }
    }
}

/// A map setting that cannot work, named by its key.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("map setting {key}: {why}")]
pub struct MapConfigError {
    pub key: &'static str,
    pub why: &'static str,
}

impl MapConfig {
    /// Every setting the filter divides by or compares with, checked before a map is
    /// made.
    pub fn validate(&self) -> Result<(), MapConfigError> {
        let bad = |key, why| Err(MapConfigError { key, why });
        let positive = |v: f64| v.is_finite() && v > 0.0;
        // False for NaN, as every comparison here must be.
        let non_negative = |v: f64| v >= 0.0;
        if !positive(self.gating_m) {
            return bad("gating_m", "must be a positive distance");
        }
        if !positive(self.gating_chi2) {
            return bad("gating_chi2", "must be positive");
        }
        if !non_negative(self.sigma_range_m)
            || !non_negative(self.sigma_range_per_m)
            || !positive(self.sigma_range_m + self.sigma_range_per_m)
        {
            return bad(
                "sigma_range_m",
                "with sigma_range_per_m, must give a positive distance noise",
            );
        }
        if !positive(self.sigma_bearing_rad) {
            return bad("sigma_bearing_rad", "must be positive");
        }
        if !positive(self.sigma_yaw_rad) {
            return bad("sigma_yaw_rad", "must be positive");
        }
        if !non_negative(self.min_range_m) || !non_negative(self.max_range_m - self.min_range_m) {
            return bad("min_range_m", "must be at least 0 and at most max_range_m");
        }
        if self.confirm_observations == 0 {
            return bad("confirm_observations", "must be at least 1");
        }
        if !(self.confirm_observations..=64).contains(&self.confirm_window_frames) {
            return bad(
                "confirm_window_frames",
                "must be at least confirm_observations and at most 64",
            );
        }
        if self.tentative_frames == 0 {
            return bad("tentative_frames", "must be at least 1");
        }
        if !non_negative(self.merge_m) {
            return bad("merge_m", "must be 0 (no merging) or a distance");
        }
        Ok(())
    }
}

/// Gates as independent static states, each filtered by a Kalman update of its position
/// (a full 3x3 covariance, so views from different directions pin the distance down)
/// and of its yaw (a gate does not move, so there is no prediction step). Yaw lives
/// modulo a half turn: each observation is brought next to the estimate before the
/// update. Gates start tentative and are confirmed by observations in most frames of a
/// short window (`confirm_observations` within `confirm_window_frames`).
#[derive(Debug, Clone, Default)]
pub struct GateMap {
    pub config: MapConfig,
    gates: Vec<MappedGate>,
    next_id: u32,
    frame: u64,
}

impl GateMap {
    pub fn new(config: MapConfig) -> Self {
        Self {
            config,
            gates: Vec::new(),
            next_id: 0,
            frame: 0,
        }
    }

    /// Every gate, tentative ones included.
    pub fn gates(&self) -> &[MappedGate] {
        &self.gates
    }

    pub fn is_confirmed(&self, gate: &MappedGate) -> bool {
        gate.is_confirmed()
    }

    /// The gates seen often enough to be believed.
    pub fn confirmed(&self) -> impl Iterator<Item = &MappedGate> {
        self.gates.iter().filter(|g| self.is_confirmed(g))
    }

    /// Adds one frame's observations (call it for every frame, with none as well: that
    /// is how tentative gates age). Each observation goes to the nearest gate that
    /// passes both gates (one per gate per frame, nearest to the camera first), is
    /// dropped as a second detection of a gate, or starts a tentative gate. Returns how
    /// many it used.
    pub fn update(&mut self, observations: &[Observation]) -> usize {
        self.frame += 1;
        let config = self.config;
        let mut taken = vec![false; self.gates.len()];
        let mut obs: Vec<&Observation> = observations
            .iter()
            .filter(|o| {
                o.confidence >= config.min_confidence
                    && (config.min_range_m..=config.max_range_m).contains(&o.range)
                    && o.position
                        .iter()
                        .chain(o.camera.iter())
                        .all(|v| v.is_finite())
            })
            .collect();
        obs.sort_by(|a, b| a.range.total_cmp(&b.range));
        let sigma_yaw = config.sigma_yaw_rad.powi(2);
        for g in &mut self.gates {
            g.recent <<= 1;
        }
        let mut used = 0;
        for o in obs {
            let r = o.covariance(&config);
            let mut near_any = false;
            let mut best: Option<(usize, f64)> = None;
            for (i, g) in self.gates.iter().enumerate() {
                let e = o.position - g.position;
                if e.norm() > config.gating_m {
                    continue;
                }
                near_any = true;
                if taken[i] {
                    continue;
                }
                let Some(s_inv) = (g.covariance + r).try_inverse() else {
                    continue;
                };
                let d2 = (e.transpose() * s_inv * e)[(0, 0)];
                if d2 <= config.gating_chi2 && best.is_none_or(|(_, b)| d2 < b) {
                    best = Some((i, d2));
                }
            }
            match best {
                Some((i, _)) => {
                    taken[i] = true;
                    let g = &mut self.gates[i];
                    if let Some(s_inv) = (g.covariance + r).try_inverse() {
                        let gain = g.covariance * s_inv;
                        g.position += gain * (o.position - g.position);
                        g.covariance = (Matrix3::identity() - gain) * g.covariance;
                        // Kept symmetric against rounding.
                        g.covariance = (g.covariance + g.covariance.transpose()) * 0.5;
                    }
                    let innovation = wrap_half_turn(o.yaw - g.yaw);
                    let gain = g.yaw_variance / (g.yaw_variance + sigma_yaw);
                    g.yaw = wrap_half_turn(g.yaw + gain * innovation);
                    g.yaw_variance *= 1.0 - gain;
                    g.observations += 1;
                    g.seen(self.frame, &config);
                    used += 1;
                }
                None if !near_any && self.gates.len() < config.max_gates => {
                    let mut gate = MappedGate {
                        id: self.next_id,
                        position: o.position,
                        yaw: o.yaw,
                        covariance: r,
                        yaw_variance: sigma_yaw,
                        observations: 1,
                        last_seen: 0,
                        recent: 0,
                        confirmed: false,
                    };
                    gate.seen(self.frame, &config);
                    self.gates.push(gate);
                    taken.push(true);
                    self.next_id += 1;
                    used += 1;
                }
                None => {}
            }
        }
        let frame = self.frame;
        self.gates
            .retain(|g| g.is_confirmed() || frame - g.last_seen < config.tentative_frames);
        self.merge_confirmed();
        used
    }

    /// Fuses confirmed gates nearer than `merge_m` (one gate mapped twice, from two
    /// sides or before its estimate settled), keeping the older id.
    fn merge_confirmed(&mut self) {
        let c = self.config;
        let mut i = 0;
        while i < self.gates.len() {
            let mut j = i + 1;
            while j < self.gates.len() {
                let (a, b) = (&self.gates[i], &self.gates[j]);
                let both = a.is_confirmed() && b.is_confirmed();
                if both && (a.position - b.position).norm() < c.merge_m {
                    let b = self.gates.remove(j);
                    let a = &mut self.gates[i];
                    if let (Some(ia), Some(ib)) =
                        (a.covariance.try_inverse(), b.covariance.try_inverse())
                    {
                        if let Some(p) = (ia + ib).try_inverse() {
                            a.position = p * (ia * a.position + ib * b.position);
                            a.covariance = p;
                        }
                    }
                    let wa = 1.0 / a.yaw_variance;
                    let wb = 1.0 / b.yaw_variance;
                    let yb = a.yaw + wrap_half_turn(b.yaw - a.yaw);
                    a.yaw = wrap_half_turn((wa * a.yaw + wb * yb) / (wa + wb));
                    a.yaw_variance = 1.0 / (wa + wb);
                    a.observations += b.observations;
                    a.last_seen = a.last_seen.max(b.last_seen);
                    a.recent |= b.recent;
                    a.id = a.id.min(b.id);
                } else {
                    j += 1;
                }
            }
            i += 1;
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
            camera: Vector3::new(x - 3.0, y, 1.5),
        }
    }

    #[test]
    fn the_map_averages_noise_and_keeps_gates_apart() {
        let mut map = GateMap::new(MapConfig::default());
        let noise = [
            0.2, -0.15, 0.1, -0.2, 0.05, 0.15, -0.1, -0.05, 0.12, -0.12, 0.03, -0.03,
        ];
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
        assert_eq!((a.observations, b.observations), (12, 12));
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
        // Along the ray (x here): twelve observations of sigma 0.6 m.
        assert!(
            a.covariance[(0, 0)] < 0.6f64.powi(2) / 6.0,
            "{}",
            a.covariance
        );
        let mapped = map.confirmed().map(|g| g.position).collect::<Vec<_>>();
        assert_eq!(mapped.len(), 2);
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

    fn seen_from(camera: Vector3<f64>, gate: Vector3<f64>, range_error: f64) -> Observation {
        let ray = (gate - camera).normalize();
        let position = gate + ray * range_error;
        Observation {
            position,
            yaw: 0.0,
            confidence: 0.9,
            range: (position - camera).norm(),
            camera,
        }
    }

    #[test]
    fn views_from_two_sides_pin_down_what_one_view_cannot() {
        // The network's distance is the weak part: +0.5 m along every ray. Seen along one
        // direction the error stays; seen from two directions at right angles the
        // bearings, which are right, pin the gate down.
        let gate = Vector3::new(3.0, 0.0, 1.5);
        let mut one_way = GateMap::new(MapConfig::default());
        let mut two_ways = GateMap::new(MapConfig::default());
        for k in 0..12 {
            let along_x = Vector3::new(0.5 + 0.02 * k as f64, 0.0, 1.5);
            let along_y = Vector3::new(3.0, -2.5 + 0.02 * k as f64, 1.5);
            one_way.update(&[seen_from(along_x, gate, 0.5)]);
            let camera = if k % 2 == 0 { along_x } else { along_y };
            two_ways.update(&[seen_from(camera, gate, 0.5)]);
        }
        let e1 = (one_way.confirmed().next().unwrap().position - gate).norm();
        let e2 = (two_ways.confirmed().next().unwrap().position - gate).norm();
        assert!((e1 - 0.5).abs() < 0.05, "one direction: {e1}");
        assert!(e2 < 0.25, "two directions: {e2}");
    }

    #[test]
    fn a_second_detection_of_a_gate_in_one_frame_starts_no_gate() {
        let mut map = GateMap::new(MapConfig::default());
        for _ in 0..12 {
            // Two neighbouring cells fire on one gate, 0.8 m apart once back-projected.
            map.update(&[obs(3.0, 1.0, 0.2), obs(3.0, 1.8, 0.2)]);
        }
        assert_eq!(map.gates().len(), 1, "{:?}", map.gates());
        assert_eq!(map.gates()[0].observations, 12);
    }

    #[test]
    fn a_passing_false_detection_is_never_confirmed_and_is_forgotten() {
        let config = MapConfig::default();
        let mut map = GateMap::new(config);
        for k in 0..40 {
            let mut frame = vec![obs(3.0, 1.0, 0.2)];
            // A few frames of a false detection elsewhere.
            if (5..9).contains(&k) {
                frame.push(obs(3.0, -4.0, 1.0));
            }
            map.update(&frame);
            if k == 9 {
                assert_eq!(map.gates().len(), 2, "the false one is tentative");
                assert!(map.confirmed().all(|g| g.position.y > 0.0));
            }
        }
        assert_eq!(map.gates().len(), 1, "{:?}", map.gates());
        let g = map.confirmed().next().unwrap();
        assert!((g.position - Vector3::new(3.0, 1.0, 1.5)).norm() < 1e-6);
        assert_eq!(g.observations, 40);
    }

    /// Ten observations a frame apart confirm a gate; the same ten two frames apart
    /// (one frame in two, as scattered false detections fall near one spot) do not
    /// within the 15-frame window, however long they go on.
    #[test]
    fn a_gate_is_confirmed_by_observations_in_most_frames_not_by_a_count() {
        let config = MapConfig::default();
        assert_eq!(
            (config.confirm_observations, config.confirm_window_frames),
            (10, 15)
        );
        let mut steady = GateMap::new(config);
        for _ in 0..10 {
            steady.update(&[obs(3.0, 1.0, 0.2)]);
        }
        assert_eq!(steady.confirmed().count(), 1);
        let mut sparse = GateMap::new(config);
        for k in 0..60 {
            let frame = if k % 2 == 0 {
                vec![obs(3.0, 1.0, 0.2)]
            } else {
                vec![]
            };
            sparse.update(&frame);
        }
        assert_eq!(sparse.gates().len(), 1);
        assert_eq!(sparse.gates()[0].observations, 30);
        assert_eq!(sparse.confirmed().count(), 0, "{:?}", sparse.gates());
        // A window as long as the count's gap allows gives the count-only rule back.
        let mut counted = GateMap::new(MapConfig {
            confirm_window_frames: 64,
            ..config
        });
        for k in 0..20 {
            counted.update(&if k % 2 == 0 {
                vec![obs(3.0, 1.0, 0.2)]
            } else {
                vec![]
            });
        }
        assert_eq!(counted.confirmed().count(), 1);
    }

    #[test]
    fn observations_outside_the_range_window_are_ignored() {
        let config = MapConfig::default();
        let mut map = GateMap::new(config);
        let mut near = obs(3.0, 1.0, 0.0);
        near.range = config.min_range_m * 0.9;
        let mut far = obs(3.0, 1.0, 0.0);
        far.range = config.max_range_m * 1.1;
        assert_eq!(map.update(&[near, far]), 0);
        assert!(map.gates().is_empty());
    }

    #[test]
    fn one_gate_mapped_twice_is_merged_once_both_are_confirmed() {
        // Two estimates of one gate that grew apart before either was confirmed (far
        // enough for the Mahalanobis gate, nearer than merge_m): fused into one, the
        // older id kept, the position between them.
        let config = MapConfig {
            gating_m: 1.0,
            ..MapConfig::default()
        };
        let mut map = GateMap::new(config);
        // Both seen in every frame (1.2 m apart: farther than gating_m, so the second is
        // no second detection of the first).
        for _ in 0..config.confirm_observations {
            map.update(&[obs(3.0, 1.0, 0.0), obs(3.0, 2.2, 0.0)]);
        }
        assert_eq!(map.gates().len(), 1, "{:?}", map.gates());
        let g = &map.gates()[0];
        assert_eq!((g.id, g.observations), (0, 2 * config.confirm_observations));
        assert!((g.position.y - 1.6).abs() < 0.05, "{:?}", g.position);
    }

    #[test]
    fn settings_that_cannot_work_are_named() {
        assert_eq!(MapConfig::default().validate(), Ok(()));
        type Spoil = fn(&mut MapConfig);
        let cases: [(&str, Spoil); 7] = [
            ("min_range_m", |c| c.min_range_m = c.max_range_m + 1.0),
            ("gating_m", |c| c.gating_m = 0.0),
            ("sigma_range_m", |c| {
                c.sigma_range_m = 0.0;
                c.sigma_range_per_m = 0.0
            }),
            ("confirm_observations", |c| c.confirm_observations = 0),
            ("confirm_window_frames", |c| c.confirm_window_frames = 9),
            ("confirm_window_frames", |c| c.confirm_window_frames = 65),
            ("merge_m", |c| c.merge_m = f64::NAN),
        ];
        for (key, spoil) in cases {
            let mut c = MapConfig::default();
            spoil(&mut c);
            assert_eq!(c.validate().map_err(|e| e.key), Err(key));
        }
    }
}
